"""Folder layouts on disk, shared by the loaders and the synthetic stand-in.

The synthetic stand-in is written in exactly these layouts, so the loaders cannot tell it from
the real data. ``data/README.md`` documents them for users.

EndoVis'15 (frames extracted from the challenge videos, labels from Du et al.'s release)::

    <root>/Tracking_Robotic_Training/Training/Dataset{1..4}/Raw/img_000001_raw.png ...
    <root>/Tracking_Robotic_Testing/Dataset{1..6}/Raw/img_0001.png ...
    <root>/EndoVisPoseAnnotation/train_labels/train{1..4}_labels.json
    <root>/EndoVisPoseAnnotation/test_labels/test{1..6}_labels.json

The label folder can also live elsewhere (``labels_dir``), as the release does. A JSON entry's
``filename`` is an absolute path on the annotators' machine; only its part from
``Tracking_Robotic_...`` on (or, failing that, ``DatasetN/Raw/<name>``) is used to find the frame.

RMIT (one folder per sequence, one annotation text file per sequence)::

    <root>/seq{1..3}/<fname>            frames named as in the annotation file
    <root>/seq{1..3}_annotations.txt    lines "fname x1 y1 x2 y2 x3 y3 x4 y4"
"""
from __future__ import annotations

import os

ENDOVIS_LABELS_SUBDIR = "EndoVisPoseAnnotation"
ENDOVIS_SPLIT_DIRS = {
    "train": os.path.join("Tracking_Robotic_Training", "Training"),
    "test": "Tracking_Robotic_Testing",
}


def endovis_labels_dir(root: str) -> str:
    """Default label folder of an EndoVis root."""
    return os.path.join(root, ENDOVIS_LABELS_SUBDIR)


def endovis_label_file(labels_dir: str, split: str, sequence: int) -> str:
    """``<labels_dir>/{split}_labels/{split}{sequence}_labels.json``."""
    return os.path.join(labels_dir, f"{split}_labels", f"{split}{sequence}_labels.json")


def endovis_frame_name(split: str, frame_index: int) -> str:
    """File name of a frame: train ``img_000001_raw.png``, test ``img_0001.png`` (1-based)."""
    if split == "train":
        return f"img_{frame_index:06d}_raw.png"
    return f"img_{frame_index:04d}.png"


def endovis_frame_dir(root: str, split: str, sequence: int) -> str:
    """``<root>/<split dir>/Dataset{sequence}/Raw``."""
    return os.path.join(root, ENDOVIS_SPLIT_DIRS[split], f"Dataset{sequence}", "Raw")


def endovis_frame_path(root: str, split: str, sequence: int, frame_index: int) -> str:
    """Path of one EndoVis frame image."""
    return os.path.join(
        endovis_frame_dir(root, split, sequence), endovis_frame_name(split, frame_index)
    )


def rmit_frame_dir(root: str, sequence: int) -> str:
    """``<root>/seq{sequence}``."""
    return os.path.join(root, f"seq{sequence}")


def rmit_annotation_file(root: str, sequence: int) -> str:
    """``<root>/seq{sequence}_annotations.txt``."""
    return os.path.join(root, f"seq{sequence}_annotations.txt")


REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def default_synthetic_root(dataset: str, profile: str) -> str:
    """Where the synthetic stand-in of ``dataset`` at ``profile`` lives when no root is given.

    ``$SSL_POSE_DATA_DIR/synthetic/<dataset>-<profile>`` if that variable is set, else
    ``<repository>/data/synthetic/<dataset>-<profile>`` (ignored by git).
    """
    base = os.environ.get("SSL_POSE_DATA_DIR") or os.path.join(REPO_ROOT, "data")
    return os.path.join(base, "synthetic", f"{dataset}-{profile}")

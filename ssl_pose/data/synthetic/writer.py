"""Writes the synthetic stand-in to disk in the real datasets' layouts (ssl_pose.data.layout).

EndoVis labels are written exactly like Du et al.'s release: one JSON list per sequence, one
entry per frame in order, ``json.dumps(..., indent=4, sort_keys=True)`` plus a newline (the
release files are byte-identical to that serialisation), ``"class": "image"``, the annotations
of a labelled frame per instrument in joint order, training coordinates as full-precision
floats and test coordinates as whole numbers written as floats (``386.0``), as in the release.
``filename`` carries an absolute-looking prefix that ends in the release's relative path.

RMIT annotation files have one line per frame, ``fname x1 y1 x2 y2 x3 y3 x4 y4`` with the
points tip1, tip2, shaft, end as (x, y), two decimals; ``-1`` for every coordinate of an
unlabelled line.

Frames are PNG (lossless, so they decode identically everywhere). Rendering is split into
chunks of frames over a spawn-based process pool (safe when TensorFlow is loaded).
"""
from __future__ import annotations

import functools
import json
import logging
import multiprocessing
import os
import time

import cv2
import numpy as np

from ssl_pose.config import ENDOVIS, ENDOVIS_SPEC, RMIT, RMIT_SPEC
from ssl_pose.data import layout
from ssl_pose.data.synthetic import endovis_scene, rmit_scene
from ssl_pose.data.synthetic.profiles import ENDOVIS_SIZES, RMIT_SIZES, check_profile
from ssl_pose.jsonfile import write_json

GENERATOR_VERSION = 2
MARKER_FILE = ".ssl_pose_synthetic.json"
FILENAME_PREFIX = "/synthetic/MICCAI_tool"
JSON_CLASSES = ("LeftClasperPoint", "RightClasperPoint", "HeadPoint", "ShaftPoint", "EndPoint")
_CHUNK = 24
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # fast; noisy frames barely compress further
_log = logging.getLogger(__name__)


def rmit_frame_name(frame_index: int) -> str:
    """File name of RMIT frame ``frame_index`` (1-based): ``img_00001.png``."""
    return f"img_{frame_index:05d}.png"


@functools.lru_cache(maxsize=16)
def _endovis_plan(split: str, sequence: int, profile: str, seed: int):
    return endovis_scene.plan_sequence(split, sequence, profile, seed)


@functools.lru_cache(maxsize=8)
def _rmit_plan(sequence: int, profile: str, seed: int):
    return rmit_scene.plan_sequence(sequence, profile, seed)


def endovis_label_entries(split: str, sequence: int, profile: str, seed: int) -> list[dict]:
    """The JSON entries of one EndoVis sequence (one dict per frame, in frame order)."""
    plan = _endovis_plan(split, sequence, profile, seed)
    relative = "/".join([layout.ENDOVIS_SPLIT_DIRS[split].replace(os.sep, "/"),
                         f"Dataset{sequence}", "Raw"])
    labelled = set(plan.labelled.tolist())
    width, height = ENDOVIS_SPEC.frame_size[1], ENDOVIS_SPEC.frame_size[0]
    entries = []
    for frame in range(plan.frames):
        annotations = []
        if frame in labelled:
            keypoints = endovis_scene.frame_keypoints(plan, frame)
            for tool, joints in zip(plan.tool_ids, keypoints):
                for name, (x, y) in zip(JSON_CLASSES, joints):
                    if np.isnan(x):
                        continue
                    if split == "test":
                        x, y = min(round(x), width - 1), min(round(y), height - 1)
                    annotations.append({"class": name, "id": tool, "x": float(x), "y": float(y)})
        name = layout.endovis_frame_name(split, frame + 1)
        entries.append({"annotations": annotations, "class": "image",
                        "filename": f"{FILENAME_PREFIX}/{relative}/{name}"})
    return entries


def rmit_annotation_lines(sequence: int, profile: str, seed: int) -> list[str]:
    """The lines of one RMIT annotation file (without newlines), in frame order."""
    plan = _rmit_plan(sequence, profile, seed)
    lines = []
    for frame in range(plan.frames):
        keypoints = rmit_scene.frame_keypoints(plan, frame)
        if keypoints is None:
            coords = " ".join(["-1"] * (2 * RMIT_SPEC.num_joints))
        else:
            coords = " ".join(f"{v:.2f}" for v in keypoints.reshape(-1))
        lines.append(f"{rmit_frame_name(frame + 1)} {coords}")
    return lines


def _render_chunk(job: tuple) -> int:
    """Worker: renders and writes frames [start, stop) of one sequence; returns the count."""
    dataset, profile, seed, split, sequence, start, stop, root = job
    for frame in range(start, stop):
        if dataset == ENDOVIS:
            image = endovis_scene.render_frame(
                _endovis_plan(split, sequence, profile, seed), frame, seed)
            path = layout.endovis_frame_path(root, split, sequence, frame + 1)
        else:
            image = rmit_scene.render_frame(_rmit_plan(sequence, profile, seed), frame, seed)
            path = os.path.join(layout.rmit_frame_dir(root, sequence), rmit_frame_name(frame + 1))
        if not cv2.imwrite(path, np.ascontiguousarray(image[..., ::-1]), _PNG):
            raise OSError(f"could not write frame {path}")
    return stop - start


def _render_all(jobs: list[tuple], workers: int | None, what: str) -> None:
    total = sum(job[6] - job[5] for job in jobs)
    workers = workers or (1 if total <= 2 * _CHUNK else min(2, os.cpu_count() or 1))
    started, done, last_report = time.monotonic(), 0, 0.0
    if workers == 1:
        results = map(_render_chunk, jobs)
        pool = None
    else:
        pool = multiprocessing.get_context("spawn").Pool(workers)
        results = pool.imap_unordered(_render_chunk, jobs)
    try:
        for count in results:
            done += count
            elapsed = time.monotonic() - started
            if elapsed - last_report >= 10.0 or done == total:
                last_report = elapsed
                _log.info("%s: %d/%d frames written, %.1f s", what, done, total, elapsed)
    finally:
        if pool is not None:
            pool.close()
            pool.join()


def _chunks(dataset, profile, seed, split, sequence, frames, root):
    return [(dataset, profile, seed, split, sequence, s, min(s + _CHUNK, frames), root)
            for s in range(0, frames, _CHUNK)]


def write_marker(root: str, dataset: str, profile: str, seed: int) -> None:
    """Records (generator version, dataset, profile, seed) in ``root``, and as ``files`` the
    relative paths ('/'-separated, sorted) of every file under ``root``: what the generator
    wrote, so that a later replacement can tell them from files someone added. Written last."""
    marker = dict(marker_content(dataset, profile, seed), files=_files_under(root))
    write_json(os.path.join(root, MARKER_FILE), marker, sort_keys=True)


def add_to_marker(root: str, path: str) -> None:
    """Adds ``path`` (a file inside ``root`` that a command wrote after the data, such as a
    contact sheet) to the marker's ``files``, so that replacing ``root`` may remove it."""
    marker = read_marker(root)
    relative = os.path.relpath(os.path.abspath(path), os.path.abspath(root)).replace(os.sep, "/")
    marker["files"] = sorted(set(marker.get("files", [])) | {relative})
    write_json(os.path.join(root, MARKER_FILE), marker, sort_keys=True)


def _files_under(root: str) -> list[str]:
    """Relative paths ('/'-separated, sorted) of the files and symbolic links under ``root``,
    the marker excepted."""
    found = []
    for folder, dirs, files in os.walk(root):
        links = [d for d in dirs if os.path.islink(os.path.join(folder, d))]
        for name in files + links:
            relative = os.path.relpath(os.path.join(folder, name), root).replace(os.sep, "/")
            if relative != MARKER_FILE:
                found.append(relative)
    return sorted(found)


def files_not_written(root: str) -> list[str] | None:
    """The files under the synthetic output ``root`` that its marker does not list (sorted
    relative paths), i.e. files the generator did not write; None when the marker lists no
    files (written before the generator kept the list)."""
    listed = read_marker(root).get("files")
    if listed is None:
        return None
    return sorted(set(_files_under(root)) - set(listed))


def marker_settings(marker: dict | None) -> dict | None:
    """The settings part of a marker (``marker_content``'s keys), without its file list."""
    return None if marker is None else {k: v for k, v in marker.items() if k != "files"}


def marker_content(dataset: str, profile: str, seed: int) -> dict:
    """The settings the marker of a complete synthetic output with these settings holds."""
    return {"dataset": dataset, "generator_version": GENERATOR_VERSION, "profile": profile,
            "seed": int(seed)}


def read_marker(root: str) -> dict | None:
    """The marker of ``root``, or None when there is none (not a complete synthetic output)."""
    path = os.path.join(root, MARKER_FILE)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def write_endovis_labels(root: str, profile: str, seed: int) -> None:
    """Writes only the ten EndoVis label files of ``profile``/``seed`` under ``root``."""
    check_profile(profile)
    labels_dir = layout.endovis_labels_dir(root)
    for split, sequences in ENDOVIS_SIZES[profile].items():
        os.makedirs(os.path.join(labels_dir, f"{split}_labels"), exist_ok=True)
        for sequence in sequences:
            entries = endovis_label_entries(split, sequence, profile, seed)
            with open(layout.endovis_label_file(labels_dir, split, sequence), "w") as f:
                f.write(json.dumps(entries, indent=4, sort_keys=True) + "\n")


def write_rmit_annotations(root: str, profile: str, seed: int) -> None:
    """Writes only the three RMIT annotation files of ``profile``/``seed`` under ``root``."""
    check_profile(profile)
    os.makedirs(root, exist_ok=True)
    for sequence in RMIT_SIZES[profile]:
        lines = rmit_annotation_lines(sequence, profile, seed)
        with open(layout.rmit_annotation_file(root, sequence), "w") as f:
            f.write("\n".join(lines) + "\n")


def generate_endovis(root: str, profile: str = "quick", seed: int = 0,
                     workers: int | None = None) -> str:
    """Writes the synthetic EndoVis stand-in (all 4 training and 6 test sequences) into ``root``.

    Frames at ``layout.endovis_frame_path``, labels at ``layout.endovis_label_file(
    layout.endovis_labels_dir(root), ...)``, sizes from ``profiles.ENDOVIS_SIZES[profile]``,
    and the marker file last. ``workers``: rendering processes (default 2, 1 for tiny jobs).
    Returns ``root``.
    """
    write_endovis_labels(root, profile, seed)
    jobs = []
    for split, sequences in ENDOVIS_SIZES[profile].items():
        for sequence, (frames, _) in sequences.items():
            os.makedirs(layout.endovis_frame_dir(root, split, sequence), exist_ok=True)
            jobs += _chunks(ENDOVIS, profile, seed, split, sequence, frames, root)
    _render_all(jobs, workers, f"synthetic EndoVis ({profile})")
    write_marker(root, ENDOVIS, profile, seed)
    return root


def generate_rmit(root: str, profile: str = "quick", seed: int = 0,
                  workers: int | None = None) -> str:
    """Writes the synthetic RMIT stand-in (3 sequences) into ``root``.

    Frames in ``layout.rmit_frame_dir``, named as in the annotation files
    (``layout.rmit_annotation_file``), sizes from ``profiles.RMIT_SIZES[profile]``, and the
    marker file last. Returns ``root``.
    """
    write_rmit_annotations(root, profile, seed)
    jobs = []
    for sequence, (frames, _, _) in RMIT_SIZES[profile].items():
        os.makedirs(layout.rmit_frame_dir(root, sequence), exist_ok=True)
        jobs += _chunks(RMIT, profile, seed, "train", sequence, frames, root)
    _render_all(jobs, workers, f"synthetic RMIT ({profile})")
    write_marker(root, RMIT, profile, seed)
    return root

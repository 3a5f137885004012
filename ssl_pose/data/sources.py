"""Where a run's frames come from: a real data root, or the synthetic stand-in by default.

Every command that reads data (train, evaluate, pseudo_label, tables, figures) resolves its
flags through ``resolve_source`` so that "no data root given" means the same thing everywhere:
the synthetic stand-in of the chosen profile, generated on first use and labelled as synthetic
in every output. Whether data are synthetic is read from the data, not from the flags: a folder
holding the stand-in's marker (written by ``experiments.make_synthetic`` and on first use) is
labelled SYNTHETIC also when given as a data root (:func:`describe_data`, the one labelling of a
data source that logs, results headers and tables use).

A source may hold out a validation split (``validation_fraction``, ``records.split_validation``):
then ``load_split(source, "train")`` leaves those labelled frames out, so every reader of the
training split (labelled stream, random-swap partners, unlabelled stream) goes without them, and
``load_split(source, "validation")`` returns them.
"""
from __future__ import annotations

import dataclasses
import os

from ssl_pose import config
from ssl_pose.data import layout
from ssl_pose.data.records import FrameRecord, check_validation_fraction, split_validation

SPLITS = ("train", "validation", "test")


@dataclasses.dataclass(frozen=True)
class DataSource:
    """A resolved data location.

    Attributes:
      dataset: "endovis" or "rmit".
      root: folder with the frames (``ssl_pose.data.layout``); None for labels only.
      labels_dir: EndoVis label folder (``train_labels/``, ``test_labels/``); None for RMIT.
      synthetic: whether this is the synthetic stand-in.
      description: one line for logs and table headers.
      validation_fraction: share of each training sequence's labelled frames held out as the
        validation split; 0 holds out none (the train split has all of them).
    """

    dataset: str
    root: str | None
    labels_dir: str | None
    synthetic: bool
    description: str
    validation_fraction: float = 0.0

    def __post_init__(self):
        if self.validation_fraction:
            check_validation_fraction(self.validation_fraction)

    @property
    def label(self) -> str:
        """How results headers name the data: "SYNTHETIC data" or "real data"."""
        return "SYNTHETIC data" if self.synthetic else "real data"


def describe_data(dataset: str, root: str | None, labels_dir: str | None = None
                  ) -> tuple[bool, str]:
    """``(synthetic, description)`` of the data of ``dataset`` at ``root`` (frames; None for
    labels only) and ``labels_dir`` (EndoVis labels; default ``<root>/EndoVisPoseAnnotation``).

    ``synthetic`` is whether ``root`` (without frames: the folder above ``labels_dir``) holds
    the synthetic stand-in's marker; the description then names its profile and seed
    ("SYNTHETIC stand-in (profile smoke, seed 0) at ROOT"), else the folders ("RMIT data at
    ROOT", "EndoVis labels at LABELS, frames at ROOT").
    """
    from ssl_pose.data.synthetic import read_marker

    marked = root if root is not None else os.path.dirname(os.path.abspath(labels_dir))
    marker = read_marker(marked) if os.path.isdir(marked) else None
    if marker is not None:
        return True, (f"SYNTHETIC stand-in (profile {marker.get('profile')}, seed "
                      f"{marker.get('seed')}) at {marked}")
    if dataset == config.RMIT:
        return False, f"RMIT data at {root}"
    labels = labels_dir or layout.endovis_labels_dir(root)
    where = f"frames at {root}" if root else "no frames"
    return False, f"EndoVis labels at {labels}, {where}"


def resolve_source(dataset: str, data_root: str | None = None, labels_dir: str | None = None,
                   profile: str = "quick", seed: int = 0) -> DataSource:
    """Resolve the data flags of a command.

    ``data_root`` given: the real (or any user) data in the layouts of data/README.md; for
    EndoVis the labels default to ``<data_root>/EndoVisPoseAnnotation``. Only ``labels_dir``
    given (EndoVis): labels without frames (oracle evaluation, Table 1). Neither: the
    synthetic stand-in of ``profile``, generated on first use.
    """
    config.get_spec(dataset)
    if data_root is None and labels_dir is None:
        from ssl_pose.data.synthetic import ensure_synthetic

        data_root = ensure_synthetic(dataset, profile=profile, seed=seed)
    if dataset == config.RMIT and data_root is None:
        raise ValueError("RMIT needs --data_root (its labels live beside the frames); "
                         "see data/README.md")
    labels = (labels_dir or layout.endovis_labels_dir(data_root)
              if dataset == config.ENDOVIS else None)
    return DataSource(dataset, data_root, labels, *describe_data(dataset, data_root, labels))


def load_split(source: DataSource, split: str) -> tuple[list[FrameRecord], object]:
    """The records of ``split`` (one of SPLITS) and the loader's summary.

    "train": the training split without the held-out validation frames (all of it when
    ``source.validation_fraction`` is 0); "validation": the held-out labelled frames; "test":
    the test split. The summary is that of the loaded label files (for "train" and
    "validation": of the whole training split).

    Raises ValueError for an unknown split, or "validation" from a source holding none out.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    if split == "test":
        return _load_labels(source, "test")
    if split == "validation" and not source.validation_fraction:
        raise ValueError(f"{source.description} holds out no validation split: give a "
                         "validation_fraction in (0, 1)")
    records, summary = _load_labels(source, "train")
    if not source.validation_fraction:
        return records, summary
    training, validation = split_validation(records, source.validation_fraction)
    return (training if split == "train" else validation), summary


def _load_labels(source: DataSource, split: str) -> tuple[list[FrameRecord], object]:
    """All records of the dataset's own ``split`` ("train" or "test") and the summary."""
    if source.dataset == config.ENDOVIS:
        from ssl_pose.data.endovis import load_endovis_split

        return load_endovis_split(source.labels_dir, split, root=source.root)
    from ssl_pose.data.rmit import load_rmit_split

    return load_rmit_split(source.root, split)

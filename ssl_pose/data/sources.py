"""Where a run's frames come from: a real data root, or the synthetic stand-in by default.

Every command that reads data (train, evaluate, pseudo_label, tables, figures) resolves its
flags through ``resolve_source`` so that "no data root given" means the same thing everywhere:
the synthetic stand-in of the chosen profile, generated on first use and labelled as synthetic
in every output.
"""
from __future__ import annotations

import dataclasses

from ssl_pose import config
from ssl_pose.data import layout
from ssl_pose.data.records import FrameRecord


@dataclasses.dataclass(frozen=True)
class DataSource:
    """A resolved data location.

    Attributes:
      dataset: "endovis" or "rmit".
      root: folder with the frames (``ssl_pose.data.layout``); None for labels only.
      labels_dir: EndoVis label folder (``train_labels/``, ``test_labels/``); None for RMIT.
      synthetic: whether this is the synthetic stand-in.
      description: one line for logs and table headers.
    """

    dataset: str
    root: str | None
    labels_dir: str | None
    synthetic: bool
    description: str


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

        root = ensure_synthetic(dataset, profile=profile, seed=seed)
        labels = layout.endovis_labels_dir(root) if dataset == config.ENDOVIS else None
        return DataSource(dataset, root, labels, True,
                          f"SYNTHETIC stand-in (profile {profile}, seed {seed}) at {root}")
    if dataset == config.RMIT:
        if data_root is None:
            raise ValueError("RMIT needs --data_root (its labels live beside the frames); "
                             "see data/README.md")
        return DataSource(dataset, data_root, None, False, f"RMIT data at {data_root}")
    labels = labels_dir or layout.endovis_labels_dir(data_root)
    where = f"frames at {data_root}" if data_root else "no frames"
    return DataSource(dataset, data_root, labels, False, f"EndoVis labels at {labels}, {where}")


def load_split(source: DataSource, split: str) -> tuple[list[FrameRecord], object]:
    """All records of ``split`` ("train" or "test") and the loader's summary."""
    if source.dataset == config.ENDOVIS:
        from ssl_pose.data.endovis import load_endovis_split

        return load_endovis_split(source.labels_dir, split, root=source.root)
    from ssl_pose.data.rmit import load_rmit_split

    return load_rmit_split(source.root, split)

"""The per-frame record every loader produces and every later stage consumes."""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class FrameRecord:
    """One video frame and its pose labels.

    Attributes:
      dataset: "endovis" or "rmit".
      split: "train" or "test".
      sequence: sequence number (1-based, as in the datasets' folder names).
      frame_index: 1-based frame number within the sequence (the k-th JSON entry / video frame).
      image_path: path of the frame image on disk.
      keypoints: float32 ``(n_instruments, n_joints, 2)`` (x, y) in original-frame pixels, joints
        in ``DatasetSpec.joint_names`` order; NaN for a joint that is not annotated.
        ``(0, n_joints, 2)`` for an unlabelled frame.
      instrument_ids: one id per instrument row (EndoVis "tool1", "tool2", "tool4"; RMIT "tool").
      labelled: whether the frame carries pose labels (unlabelled frames feed the SSL methods).
    """

    dataset: str
    split: str
    sequence: int
    frame_index: int
    image_path: str
    keypoints: np.ndarray
    instrument_ids: tuple[str, ...]
    labelled: bool

    @property
    def num_instruments(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def key(self) -> str:
        """A stable identifier, e.g. ``train3/000017`` (used for pseudo-label files)."""
        return f"{self.split}{self.sequence}/{self.frame_index:06d}"


def select_joints(records, full_spec, spec) -> list[FrameRecord]:
    """``records`` (keypoints in ``full_spec``'s joint order) with only ``spec``'s joints.

    ``spec`` is ``config.with_joints(full_spec, ...)``; the records' keypoints become
    ``(n_instruments, spec.num_joints, 2)``.
    """
    if spec.joint_names == full_spec.joint_names:
        return list(records)
    columns = [full_spec.joint_index(n) for n in spec.joint_names]
    return [dataclasses.replace(r, keypoints=r.keypoints[:, columns]) for r in records]

"""The per-frame record every loader produces and every later stage consumes."""
from __future__ import annotations

import dataclasses
import math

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


def validation_size(n_labelled: int, fraction: float) -> int:
    """Labelled frames of one sequence that the validation split holds: ``ceil(fraction * n)``.

    Rounded up so that every sequence with a labelled frame contributes at least one. The
    product is rounded to 6 decimals first, so float noise cannot add a frame (0.7 * 10 is 7).
    """
    check_validation_fraction(fraction)
    return math.ceil(round(fraction * n_labelled, 6))


def check_validation_fraction(fraction: float) -> None:
    """Raise ValueError unless ``0 < fraction < 1``."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(
            f"validation_fraction must be in (0, 1): the share of each training sequence's "
            f"labelled frames held out for validation (e.g. 0.1), got {fraction}")


def split_validation(records, fraction: float) -> tuple[list[FrameRecord], list[FrameRecord]]:
    """``(training, validation)``: a held-out validation split of one split's records.

    The validation split is, per sequence, the first ``validation_size(n, fraction)`` of its n
    labelled frames in frame order: one contiguous block. A block, not every k-th labelled frame,
    because labelled frames are a few video frames apart (EndoVis: mostly every 5th, some
    consecutive) and neighbours are near-duplicates: interleaved validation frames would each have
    an almost identical training frame, so selecting on them would reward memorisation. The block
    touches training frames only at its one boundary. It sits at the start of the sequence, the
    part farthest from the test frames (RMIT's test half directly follows its train half), so
    the selection does not look at near-duplicates of test frames either. The choice depends on
    sequence and frame numbers only: the same records always give the same split.

    ``training`` keeps every other record in its order, unlabelled frames included (also those
    inside the block: their images, without labels, may still feed the unlabelled stream).
    ``validation`` holds labelled records only, in record order.

    Raises ValueError for a fraction outside (0, 1), or when no labelled frame would be left
    for training.
    """
    records = list(records)
    by_sequence: dict[int, list[FrameRecord]] = {}
    for r in sorted((r for r in records if r.labelled), key=lambda r: (r.sequence, r.frame_index)):
        by_sequence.setdefault(r.sequence, []).append(r)
    held = {id(r) for frames in by_sequence.values()
            for r in frames[: validation_size(len(frames), fraction)]}
    training = [r for r in records if id(r) not in held]
    if by_sequence and not any(r.labelled for r in training):
        raise ValueError(
            f"validation_fraction {fraction} holds out all {len(held)} labelled frames "
            f"(sequences {sorted(by_sequence)}, ceil(fraction * n) per sequence): none is left "
            "to train on; lower it, or train without --best_split=validation")
    return training, [r for r in records if id(r) in held]

"""RMIT (Sznitman et al.'s retinal microsurgery instrument tracking) annotations -> FrameRecords.

One text file per sequence (``layout.rmit_annotation_file``), one line per frame in video order:
``fname x1 y1 x2 y2 x3 y3 x4 y4``. Which point is which joint, and whether a pair is (x, y) or
(row, col), are settings (``RmitFormat``) because the original code is inconsistent about both
(docs/method.md section 1): its bounding-box helper drops the first point as "the shaft" while the
paper drops the end point, and its heatmap script passes ``(x1, y1)`` to a Gaussian that expects
``(row, col)``. The defaults follow the paper: points in the order tip1, tip2, shaft, end, each
stored as (x, y).

Rules, each counted in the LoadSummary (``RMIT_QUIRKS``):

- A line whose first coordinate is ``-1`` is an unannotated frame: kept as an unlabelled record.
- A point stored as ``-1 -1`` (not the first coordinate of the line) is a missing joint: NaN.
- A point outside the 640 x 480 frame is clipped to the nearest pixel centre inside it, i.e. x
  to [0, 639] and y to [0, 479] (pixel centres at integer coordinates, ssl_pose/coords.py).

Split (``rmit_split_index``): per sequence the first half of the frames train and the rest test,
following the paper's counts (Table 1): with ``n`` labelled lines, the train part ends right after
the ``floor(n / 2)``-th labelled line, so it holds the first ``floor(n / 2)`` labelled frames and
the unannotated lines before them; everything after goes to test. (The original's split script
used ``n // 2 + 1``, which does not reproduce Table 1.)

Crops for Table 2 (``rmit_bounding_box``, ``crop_to_box``): the supplementary's box around tips
and shaft, resized to a square.
"""
from __future__ import annotations

import dataclasses
import math
import os
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from ssl_pose import config, coords
from ssl_pose.data import layout
from ssl_pose.data.records import FrameRecord
from ssl_pose.data.summary import LoadSummary

SPEC = config.RMIT_SPEC
SPLITS = ("train", "test")
INSTRUMENT_ID = "tool"
ABSENT = -1.0
README_HINT = "see data/README.md"
BOX_JOINTS = ("Tip1", "Tip2", "Shaft")

RMIT_QUIRKS = {
    "unannotated_line": "lines whose first coordinate is -1: kept as unlabelled frames",
    "missing_joint": "points stored as -1 -1 in an annotated line: left NaN",
    "clipped_to_frame": "points outside the 640x480 frame: clipped to [0, 639] x [0, 479]",
}


@dataclasses.dataclass(frozen=True)
class RmitFormat:
    """How the eight numbers of an annotation line map to joints.

    Attributes:
      joint_columns: the joint name of each of the four points, in file order; a permutation of
        ``RMIT_SPEC.joint_names``. Default: tip1, tip2, shaft, end (the paper's naming).
      coordinate_order: "xy" when each point is stored as (x, y) = (column, row), "yx" when as
        (row, column). Default "xy".
    """

    joint_columns: tuple[str, ...] = SPEC.joint_names
    coordinate_order: str = "xy"

    def __post_init__(self):
        if sorted(self.joint_columns) != sorted(SPEC.joint_names):
            raise ValueError(
                f"RmitFormat.joint_columns {self.joint_columns} must name each of "
                f"{SPEC.joint_names} once"
            )
        if self.coordinate_order not in ("xy", "yx"):
            raise ValueError(
                f"RmitFormat.coordinate_order {self.coordinate_order!r}; expected 'xy' or 'yx'"
            )


def rmit_split_index(labelled: Sequence[bool]) -> int:
    """Number of leading lines of a sequence that belong to train (see the module docstring).

    ``labelled`` holds one flag per line in file order. The result is one past the
    ``floor(n / 2)``-th labelled line (n = number of labelled lines), or 0 when that is 0.
    """
    flags = np.asarray(labelled, dtype=bool)
    half = int(flags.sum()) // 2
    if half == 0:
        return 0
    return int(np.flatnonzero(flags)[half - 1]) + 1


def load_rmit_split(
    root: str,
    split: str,
    sequences=None,
    fmt: RmitFormat = RmitFormat(),
) -> tuple[list[FrameRecord], LoadSummary]:
    """Reads the annotation files of one split into per-frame records.

    Args:
      root: RMIT root (``layout.py``: ``seq{n}_annotations.txt`` and ``seq{n}/`` frame folders).
      split: "train" or "test" (see ``rmit_split_index``).
      sequences: sequence numbers (default 1, 2, 3).
      fmt: column-to-joint mapping and coordinate order.

    Returns:
      (records, summary). keypoints float32 ``(1, 4, 2)`` (x, y) original-frame pixels, joints in
      ``RMIT_SPEC.joint_names`` order (NaN = missing) and instrument_ids ``("tool",)`` for a
      labelled frame; ``(0, 4, 2)`` and ``()`` for an unannotated one. frame_index is the 1-based
      line number within the sequence's file; image_path is ``<root>/seq{n}/<fname>``.

    Raises:
      ValueError: unknown split or sequence, or a line that is not ``fname`` + 8 numbers.
      FileNotFoundError: missing root or annotation file.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown RMIT split {split!r}; expected one of {SPLITS}")
    sequences = tuple(SPEC.train_sequences if sequences is None else sequences)
    unknown = [s for s in sequences if s not in SPEC.train_sequences]
    if unknown:
        raise ValueError(
            f"unknown RMIT sequence(s) {unknown}; expected some of {SPEC.train_sequences}"
        )
    expected = ", ".join(
        os.path.basename(layout.rmit_annotation_file("", s)) for s in SPEC.train_sequences
    )
    if not os.path.isdir(root):
        raise FileNotFoundError(
            f"RMIT root {root} does not exist; expected it to hold {expected} and the frame "
            f"folders seq1/ seq2/ seq3/ ({README_HINT})"
        )
    summary = LoadSummary(f"RMIT {split} annotations from {root}", RMIT_QUIRKS)
    records = []
    for sequence in sequences:
        path = layout.rmit_annotation_file(root, sequence)
        if not os.path.isfile(path):
            raise FileNotFoundError(
                f"RMIT annotation file {path} not found; the root is expected to hold {expected} "
                f"({README_HINT})"
            )
        rows = _read_lines(path, fmt)
        cut = rmit_split_index([kp is not None for _, kp in rows])
        chosen = range(cut) if split == "train" else range(cut, len(rows))
        for i in chosen:
            fname, keypoints = rows[i]
            records.append(_record(root, split, sequence, i + 1, fname, keypoints, summary))
    summary.frames = len(records)
    summary.labelled = sum(r.labelled for r in records)
    return records, summary


def _read_lines(path: str, fmt: RmitFormat) -> list[tuple[str, np.ndarray | None]]:
    """(fname, (4, 2) float64 (x, y) in spec order with ABSENT points, or None if unannotated)."""
    order = [fmt.joint_columns.index(name) for name in SPEC.joint_names]
    rows = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            fields = line.split()
            if not fields:
                continue
            try:
                if len(fields) != 9:
                    raise ValueError
                values = np.array([float(v) for v in fields[1:]]).reshape(4, 2)
            except ValueError:
                raise ValueError(
                    f"{path}:{lineno}: expected 'fname x1 y1 x2 y2 x3 y3 x4 y4' "
                    f"(a name and 8 numbers), got {line.strip()!r} ({README_HINT})"
                ) from None
            if values[0, 0] == ABSENT:
                rows.append((fields[0], None))
                continue
            if fmt.coordinate_order == "yx":
                values = values[:, ::-1]
            rows.append((fields[0], values[order]))
    return rows


def _record(root, split, sequence, frame_index, fname, keypoints, summary) -> FrameRecord:
    where = f"{split}{sequence}/{frame_index:06d}"
    if keypoints is None:
        summary.count("unannotated_line", where)
        kp = np.zeros((0, SPEC.num_joints, 2), np.float32)
        ids: tuple[str, ...] = ()
    else:
        absent = np.all(keypoints == ABSENT, axis=1)
        summary.count("missing_joint", where, int(absent.sum()))
        height, width = SPEC.frame_size
        clipped = np.clip(keypoints, 0.0, [width - 1.0, height - 1.0])
        summary.count(
            "clipped_to_frame", where, int(np.any(clipped != keypoints, axis=1)[~absent].sum())
        )
        clipped[absent] = np.nan
        kp = clipped[None].astype(np.float32)
        ids = (INSTRUMENT_ID,)
    return FrameRecord(
        dataset=config.RMIT,
        split=split,
        sequence=sequence,
        frame_index=frame_index,
        image_path=os.path.join(layout.rmit_frame_dir(root, sequence), fname),
        keypoints=kp,
        instrument_ids=ids,
        labelled=keypoints is not None,
    )


def rmit_bounding_box(
    keypoints_xy, alpha: float = 1.0, joints: Sequence[str] = BOX_JOINTS
) -> tuple[float, float, float, float]:
    """The supplementary's box around a joint set J (default tips and shaft, end excluded).

    ``x_min = min x - D``, ``x_max = max x + D`` (same for y) over the joints of J, with
    ``D = alpha * max(max x - min x, max y - min y)``.

    Args:
      keypoints_xy: ``(4, 2)`` (x, y) original-frame pixels in ``RMIT_SPEC.joint_names`` order;
        NaN joints of J are left out.
      alpha: the scaling of D (the paper uses 1).
      joints: names of the joints of J.

    Returns:
      (x_min, y_min, x_max, y_max) in original-frame pixels (may extend beyond the frame).
    """
    kp = np.asarray(keypoints_xy, dtype=np.float64)
    if kp.shape != (SPEC.num_joints, 2):
        raise ValueError(f"keypoints_xy must have shape ({SPEC.num_joints}, 2), got {kp.shape}")
    points = kp[[SPEC.joint_index(name) for name in joints]]
    points = points[~np.isnan(points).any(axis=1)]
    if not len(points):
        raise ValueError(f"no annotated joint among {tuple(joints)}: cannot make a box")
    lo, hi = points.min(axis=0), points.max(axis=0)
    d = alpha * float(np.max(hi - lo))
    return (float(lo[0] - d), float(lo[1] - d), float(hi[0] + d), float(hi[1] + d))


class RmitCrop(NamedTuple):
    """A square crop of a frame and its keypoints.

    image: ``(size, size[, C])`` same dtype as the frame. keypoints: ``(..., 2)`` float64 (x, y)
    in crop pixels (pixel-centre convention; joints outside the box fall outside
    ``[0, size - 1]``). window: ``(x0, y0, x1, y1)`` integer frame-pixel window that was cut
    (x1, y1 exclusive), to map crop predictions back with ``coords.input_to_frame`` + offset.
    """

    image: np.ndarray
    keypoints: np.ndarray
    window: tuple[int, int, int, int]


def crop_window(box, frame_size) -> tuple[int, int, int, int]:
    """The integer pixel window ``(x0, y0, x1, y1)`` (x1, y1 exclusive) that ``box`` overlaps.

    Pixel k spans [k - 0.5, k + 0.5]: columns ``floor(x_min + 0.5) .. ceil(x_max + 0.5) - 1``,
    rows likewise, clipped to the frame of ``frame_size`` (height, width). Raises ValueError
    when the box does not overlap the frame.
    """
    height, width = frame_size
    x_min, y_min, x_max, y_max = box
    x0 = max(0, math.floor(x_min + 0.5))
    y0 = max(0, math.floor(y_min + 0.5))
    x1 = min(width, math.ceil(x_max + 0.5))
    y1 = min(height, math.ceil(y_max + 0.5))
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"box {tuple(box)} does not overlap the {width}x{height} frame")
    return x0, y0, x1, y1


def crop_to_box(image, keypoints_xy, box, size: int = 128) -> RmitCrop:
    """Cuts ``box`` out of a frame and resizes it to ``size x size`` (Table 2 uses 128).

    The window is the set of pixels the box overlaps (pixel k spans [k - 0.5, k + 0.5]):
    columns ``floor(x_min + 0.5) .. ceil(x_max + 0.5) - 1``, rows likewise. A box leaving the frame
    is clipped to it: only the part inside the frame is cut, and that rectangle is resized to the
    square as it is (each axis scaled on its own, as for any box, since the paper's boxes are not
    square either). Bilinear resize (OpenCV, pixel-centre aligned). Keypoints go through the same
    window offset and the pixel-centre mapping of ``ssl_pose.coords``.

    Args:
      image: ``(H, W)`` or ``(H, W, C)`` frame.
      keypoints_xy: ``(..., 2)`` (x, y) original-frame pixels (NaN stays NaN).
      box: (x_min, y_min, x_max, y_max) original-frame pixels, e.g. from rmit_bounding_box.
      size: side of the square output, pixels.

    Raises:
      ValueError: the box does not overlap the frame.
    """
    x0, y0, x1, y1 = crop_window(box, image.shape[:2])
    crop = cv2.resize(image[y0:y1, x0:x1], (size, size), interpolation=cv2.INTER_LINEAR)
    local = np.asarray(keypoints_xy, dtype=np.float64) - np.array([x0, y0], dtype=np.float64)
    kp = coords.frame_to_input(local, (y1 - y0, x1 - x0), (size, size))
    return RmitCrop(crop, kp, (x0, y0, x1, y1))

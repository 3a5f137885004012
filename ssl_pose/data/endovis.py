"""EndoVis'15 pose labels (Du et al.'s EndoVisPoseAnnotation JSON files) -> FrameRecords.

One JSON file per sequence (``layout.endovis_label_file``) holds a list with one entry per video
frame, in video order: ``{"filename": ".../Dataset1/Raw/img_000001_raw.png", "class": "image",
"annotations": [{"class": "HeadPoint", "id": "tool1", "x": 412.0, "y": 300.5}, ...]}``. The k-th
entry (1-based) is frame k of the video; an entry with no pose annotation is an unlabelled frame.

The real files have quirks (docs/method.md section 1). Each is handled by a fixed rule and counted
in the returned LoadSummary (``ENDOVIS_QUIRKS`` names and describes them):

- ``TrackedPoint`` annotations are not pose joints: ignored.
- A labelled frame may lack joints of an instrument: those joints are NaN.
- A joint given twice for one instrument. When another instrument of the frame lacks that joint
  the id was mistyped (train1 frames 130 and 180: tool1 carries two right claspers / two end
  points while tool2 has none, and one copy lies among tool2's joints): the instrument keeps the
  copy nearest to its own other joints and the other copy goes to the instrument lacking it
  (nearest such instrument if several). Otherwise (train2 frame 410, test5 frame 70: copies
  1-2 px apart) the first copy is kept and the rest dropped. Nearness everywhere in this module
  is the distance from a point to the closest annotated joint of an instrument.
- An annotation with no ``"id"`` key (test5: 128, test6: 74) belongs to the instrument of the
  frame that lacks that joint; if several lack it, to the nearest of them; if the frame has no
  identified instrument, the id-less annotations form one instrument with id ``"unidentified"``;
  if every instrument already has that joint, it is dropped. (In the real files every id-less
  annotation is an EndPoint of tool1's instrument, which lacks its end point.) The original code
  assigned them to tool1 when x >= 360 and failed otherwise; that rule is not used.
- Keys beyond class/id/x/y (one ``"occluded": true`` in train4) are ignored.
- A point outside the 720 x 576 frame is clipped to the nearest pixel centre inside it, i.e. x
  to [0, 719] and y to [0, 575] (pixel centres sit at integer coordinates, ssl_pose/coords.py).
  The real files have none.
- An entry whose file-name number differs from its position keeps its position as frame_index
  (frames are numbered by video order). The real files have none.

Anything else that does not fit the format (not a list, an entry without "annotations", an
unknown joint class, a non-numeric coordinate) is an error naming the file and entry.
"""
from __future__ import annotations

import json
import os
import re

import numpy as np

from ssl_pose import config
from ssl_pose.data import layout
from ssl_pose.data.records import FrameRecord
from ssl_pose.data.summary import LoadSummary, sequence_counts

SPEC = config.ENDOVIS_SPEC
SPLITS = ("train", "test")
SPLIT_SEQUENCES = {"train": SPEC.train_sequences, "test": SPEC.test_sequences}
# JSON class name -> joint index in SPEC.joint_names order.
JOINT_CLASSES = {f"{name}Point": i for i, name in enumerate(SPEC.joint_names)}
IGNORED_CLASSES = ("TrackedPoint",)
ANNOTATION_KEYS = ("class", "id", "x", "y")
UNIDENTIFIED_ID = "unidentified"
README_HINT = "see data/README.md"

ENDOVIS_QUIRKS = {
    "tracked_point_ignored": "TrackedPoint annotations, not a pose joint: ignored",
    "missing_joint": "joints absent from an instrument of a labelled frame: left NaN",
    "duplicate_joint_reassigned": (
        "joint given twice for one instrument while another instrument lacks it: "
        "the copy nearer the other instrument moved to it"
    ),
    "duplicate_joint_dropped": (
        "joint given twice for one instrument: first copy kept, rest dropped"
    ),
    "idless_assigned": 'annotations without "id": given to the one instrument lacking that joint',
    "idless_assigned_nearest": (
        'annotations without "id", several instruments lack that joint: given to the nearest'
    ),
    "idless_new_instrument": (
        f'annotations without "id" in a frame without identified instruments: '
        f'instrument "{UNIDENTIFIED_ID}" created'
    ),
    "idless_dropped": 'annotations without "id" whose joint every instrument has: dropped',
    "extra_key": "annotations with keys beyond class/id/x/y (e.g. occluded): extra keys ignored",
    "clipped_to_frame": "annotations outside the 720x576 frame: clipped to [0, 719] x [0, 575]",
    "filename_number_mismatch": "entries whose file-name number differs from their position",
}

_FRAME_NUMBER = re.compile(r"img_(\d+)")


def expected_label_files(split: str) -> list[str]:
    """Label file names of ``split``, relative to the label folder."""
    _check_split(split)
    return [
        os.path.relpath(layout.endovis_label_file("", split, s))
        for s in SPLIT_SEQUENCES[split]
    ]


def load_endovis_split(
    labels_dir: str,
    split: str,
    root: str | None = None,
    sequences=None,
) -> tuple[list[FrameRecord], LoadSummary]:
    """Reads the label files of one split into per-frame records.

    Args:
      labels_dir: folder holding ``train_labels/`` and ``test_labels/`` (the release's layout).
      split: "train" or "test".
      root: EndoVis root with the extracted frames (``layout.py``); when given, image_path is
        ``layout.endovis_frame_path(root, split, sequence, k)``; when None, it is the JSON
        filename's tail from ``Tracking_Robotic_...`` on (relative; see ``_filename_tail``).
      sequences: sequence numbers to read (default: all of the split).

    Returns:
      (records, summary): one FrameRecord per JSON entry, sequence by sequence in entry order.
      keypoints float32 ``(n_instruments, 5, 2)`` (x, y) original-frame pixels, NaN = missing
      joint; instrument_ids sorted; labelled = the entry has a pose annotation.

    Raises:
      ValueError: unknown split or sequence, malformed JSON (file, line, column) or an entry that
        does not fit the format.
      FileNotFoundError: missing label folder or file (names the expected files).
    """
    _check_split(split)
    sequences = tuple(SPLIT_SEQUENCES[split] if sequences is None else sequences)
    unknown = [s for s in sequences if s not in SPLIT_SEQUENCES[split]]
    if unknown:
        raise ValueError(
            f"unknown EndoVis {split} sequence(s) {unknown}; expected some of "
            f"{SPLIT_SEQUENCES[split]}"
        )
    if not os.path.isdir(labels_dir):
        raise FileNotFoundError(
            f"EndoVis label folder {labels_dir} does not exist; expected it to hold "
            f"{', '.join(expected_label_files(split))} ({README_HINT})"
        )
    summary = LoadSummary(f"EndoVis {split} labels from {labels_dir}", ENDOVIS_QUIRKS)
    records = []
    for sequence in sequences:
        path = layout.endovis_label_file(labels_dir, split, sequence)
        entries = _read_json(path, split)
        for position, entry in enumerate(entries, start=1):
            records.append(
                _entry_record(entry, path, split, sequence, position, root, summary)
            )
    summary.frames = len(records)
    summary.labelled = sum(r.labelled for r in records)
    return records, summary


def endovis_sequence_counts(records) -> dict[int, tuple[int, int]]:
    """``{sequence: (labelled, total)}`` of the records of one split (Table 1's cells)."""
    return sequence_counts(records)


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"unknown EndoVis split {split!r}; expected one of {SPLITS}")


def _read_json(path: str, split: str) -> list:
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"EndoVis label file {path} not found; the label folder is expected to hold "
            f"{', '.join(expected_label_files(split))} ({README_HINT})"
        )
    with open(path, encoding="utf-8") as f:
        try:
            entries = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(
                f"{path}: malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}"
            ) from None
    if not isinstance(entries, list):
        raise ValueError(
            f"{path}: expected a JSON list with one entry per frame, got "
            f"{type(entries).__name__} ({README_HINT})"
        )
    return entries


def _filename_tail(filename: str) -> str:
    """The part of an annotator's absolute path that locates the frame under an EndoVis root.

    From ``Tracking_Robotic_...`` on when present, else ``DatasetN/Raw/<name>``, else the name.
    """
    parts = filename.replace("\\", "/").split("/")
    for i, part in enumerate(parts):
        if part.startswith("Tracking_Robotic_"):
            return os.path.join(*parts[i:])
    for i, part in enumerate(parts):
        if part.startswith("Dataset"):
            return os.path.join(*parts[i:])
    return parts[-1]


def _nearest_distance(point: np.ndarray, joints: np.ndarray, skip: int | None = None) -> float:
    """Distance from ``point`` (2,) to the closest non-NaN row of ``joints`` (5, 2); inf if none."""
    rows = joints if skip is None else np.delete(joints, skip, axis=0)
    d = np.linalg.norm(rows - point, axis=1)
    d = d[~np.isnan(d)]
    return float(d.min()) if d.size else float("inf")


def _entry_record(entry, path, split, sequence, position, root, summary) -> FrameRecord:
    where = f"{split}{sequence}/{position:06d}"
    if not isinstance(entry, dict) or not isinstance(entry.get("annotations"), list):
        raise ValueError(
            f"{path}: entry {position} has no 'annotations' list ({README_HINT})"
        )
    filename = str(entry.get("filename", ""))
    number = _FRAME_NUMBER.search(os.path.basename(filename))
    if number and int(number.group(1)) != position:
        summary.count("filename_number_mismatch", where)

    points_by_id: dict[str, list[list[np.ndarray]]] = {}  # id -> per joint, the copies
    idless: list[tuple[int, np.ndarray]] = []
    for ann in entry["annotations"]:
        joint, point, tool = _parse_annotation(ann, path, position, where, summary)
        if joint is None:
            continue
        if tool is None:
            idless.append((joint, point))
        else:
            points_by_id.setdefault(tool, [[] for _ in SPEC.joint_names])[joint].append(point)

    instruments = {t: np.full((SPEC.num_joints, 2), np.nan) for t in points_by_id}
    for tool, per_joint in points_by_id.items():
        for joint, copies in enumerate(per_joint):
            if copies:
                instruments[tool][joint] = copies[0]
    for tool in sorted(points_by_id):
        for joint, copies in enumerate(points_by_id[tool]):
            if len(copies) > 1:
                _resolve_duplicate(instruments, tool, joint, copies, where, summary)
    for joint, point in idless:
        _assign_idless(instruments, joint, point, where, summary)

    ids = tuple(sorted(instruments))
    if ids:
        keypoints = np.stack([instruments[t] for t in ids]).astype(np.float32)
        summary.count("missing_joint", where, int(np.isnan(keypoints[..., 0]).sum()))
    else:
        keypoints = np.zeros((0, SPEC.num_joints, 2), np.float32)
    if root is None:
        image_path = (
            _filename_tail(filename) if filename else layout.endovis_frame_name(split, position)
        )
    else:
        image_path = layout.endovis_frame_path(root, split, sequence, position)
    return FrameRecord(
        dataset=config.ENDOVIS,
        split=split,
        sequence=sequence,
        frame_index=position,
        image_path=image_path,
        keypoints=keypoints,
        instrument_ids=ids,
        labelled=bool(ids),
    )


def _parse_annotation(ann, path, position, where, summary):
    """(joint index or None if ignored, (x, y) clipped, tool id or None)."""
    if not isinstance(ann, dict) or "class" not in ann:
        raise ValueError(f"{path}: entry {position} has an annotation without 'class': {ann!r}")
    cls = ann["class"]
    if cls in IGNORED_CLASSES:
        summary.count("tracked_point_ignored", where)
        return None, None, None
    if cls not in JOINT_CLASSES:
        raise ValueError(
            f"{path}: entry {position} has unknown annotation class {cls!r}; expected one of "
            f"{list(JOINT_CLASSES) + list(IGNORED_CLASSES)} ({README_HINT})"
        )
    try:
        point = np.array([float(ann["x"]), float(ann["y"])])
    except (KeyError, TypeError, ValueError):
        raise ValueError(
            f"{path}: entry {position} has a {cls} without numeric 'x' and 'y': {ann!r}"
        ) from None
    if not np.all(np.isfinite(point)):
        raise ValueError(f"{path}: entry {position} has a non-finite {cls} position: {ann!r}")
    if any(k not in ANNOTATION_KEYS for k in ann):
        summary.count("extra_key", where)
    height, width = SPEC.frame_size
    clipped = np.clip(point, 0.0, [width - 1.0, height - 1.0])
    if np.any(clipped != point):
        summary.count("clipped_to_frame", where)
    tool = ann.get("id")
    return JOINT_CLASSES[cls], clipped, (None if tool is None else str(tool))


def _lacking(instruments, joint, exclude=None) -> list[str]:
    return [
        t for t in sorted(instruments)
        if t != exclude and np.isnan(instruments[t][joint, 0])
    ]


def _nearest_tool(instruments, tools, point, joint) -> str:
    distances = [_nearest_distance(point, instruments[t], skip=joint) for t in tools]
    return tools[int(np.argmin(distances))]


def _resolve_duplicate(instruments, tool, joint, copies, where, summary) -> None:
    """Several copies of one joint for ``tool`` (see the module docstring for the rule)."""
    lacking = _lacking(instruments, joint, exclude=tool)
    if not lacking:
        summary.count("duplicate_joint_dropped", where, len(copies) - 1)
        return
    own = [_nearest_distance(c, instruments[tool], skip=joint) for c in copies]
    keep = int(np.argmin(own))
    instruments[tool][joint] = copies[keep]
    for i, copy in enumerate(copies):
        if i == keep:
            continue
        if lacking:
            other = _nearest_tool(instruments, lacking, copy, joint)
            instruments[other][joint] = copy
            lacking.remove(other)
            summary.count("duplicate_joint_reassigned", where)
        else:
            summary.count("duplicate_joint_dropped", where)


def _assign_idless(instruments, joint, point, where, summary) -> None:
    """An annotation without an id (see the module docstring for the rule)."""
    if not instruments:
        instruments[UNIDENTIFIED_ID] = np.full((SPEC.num_joints, 2), np.nan)
        instruments[UNIDENTIFIED_ID][joint] = point
        summary.count("idless_new_instrument", where)
        return
    lacking = _lacking(instruments, joint)
    if not lacking:
        summary.count("idless_dropped", where)
        return
    if len(lacking) == 1:
        summary.count("idless_assigned", where)
    else:
        summary.count("idless_assigned_nearest", where)
    instruments[_nearest_tool(instruments, lacking, point, joint)][joint] = point

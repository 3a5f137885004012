"""Two networks side by side on the same frames: metrics, map differences, TV and parses.

``evaluate_pair`` consumes batches holding both networks' output maps of the same frames and
evaluates each side with ``ssl_pose.evaluation.evaluate`` (same post-processing, same metric
rule), in lock step, so every batch is produced once and neither side's maps are held for the
whole split. The rest compares the two ``EvaluationResult``s:

- ``metric_rows``: every group / joint / metric of side A beside side B, difference B - A;
- ``compare_frames``: per frame, the mean squared difference of the two maps, both TVs and
  how far the two parses are apart (``parse_displacement``);
- ``distribution``: min / quartiles / max / mean of a per-frame quantity;
- ``most_disagreeing``: the frames whose parses disagree most.

Every difference is side B minus side A. Coordinates are (x, y) original-frame pixels.
"""
from __future__ import annotations

import dataclasses
import queue
import threading
from typing import Iterable

import numpy as np
from scipy import optimize

from ssl_pose import config, evaluation, metrics
from ssl_pose.data.records import FrameRecord

COUNTS = ("tp", "fp", "fn")
_END = object()


@dataclasses.dataclass(frozen=True, eq=False)
class PairResult:
    """Both sides' evaluations of one split and the per-frame map differences.

    Attributes:
      a, b: ``evaluation.EvaluationResult`` of each side; their ``frames`` are the same
        records in the same order.
      map_msd: ``(len(a.frames),)`` float64, per frame the mean over pixels and channels of
        ``(maps_b - maps_a) ** 2``, in the order of ``a.frames``.
    """

    a: evaluation.EvaluationResult
    b: evaluation.EvaluationResult
    map_msd: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class FrameComparison:
    """One frame seen by both sides (``compare_frames``)."""

    record: FrameRecord
    tv_a: float
    tv_b: float
    map_msd: float
    max_displacement_px: float  # largest matched joint distance, NaN if no joint matched
    mean_displacement_px: float  # mean matched joint distance, NaN if no joint matched
    unmatched_joints: int  # joints one parse has and the other has no partner for
    instruments_a: np.ndarray  # (n_a, J, 2) frame px, NaN missing
    instruments_b: np.ndarray  # (n_b, J, 2)

    @property
    def tv_difference(self) -> float:
        """TV of side B minus TV of side A."""
        return self.tv_b - self.tv_a


def mean_squared_difference(maps_a: np.ndarray, maps_b: np.ndarray) -> np.ndarray:
    """Per frame, the mean over pixels and channels of ``(maps_b - maps_a) ** 2``.

    ``maps_a``, ``maps_b``: ``(N, H, W, C)`` of equal shape. Returns ``(N,)`` float64.
    """
    a, b = np.asarray(maps_a, np.float64), np.asarray(maps_b, np.float64)
    if a.shape != b.shape or a.ndim != 4:
        raise ValueError(f"mean_squared_difference: expected two (N, H, W, C) arrays of equal "
                         f"shape, got {a.shape} and {b.shape}")
    return ((b - a) ** 2).mean(axis=(1, 2, 3))


def evaluate_pair(batches: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                  records: list[FrameRecord], spec: config.DatasetSpec, input_size,
                  settings: evaluation.EvalSettings = evaluation.EvalSettings(),
                  windows: np.ndarray | None = None) -> PairResult:
    """Evaluates two networks' maps of the same frames with the same settings.

    Args:
      batches: iterable of ``(index (B,), maps_a (B, H, W, C), maps_b (B, H, W, C), targets
        (B, H, W, C) or None)`` numpy arrays, as ``evaluation.evaluate`` takes for one side.
      records, spec, input_size, settings, windows: as ``evaluation.evaluate``.
    Returns:
      A PairResult.

    Side B is evaluated in a second thread fed through a queue of at most two batches, so
    each batch is made once and memory does not grow with the split.
    """
    to_b: queue.Queue = queue.Queue(maxsize=2)
    msd: dict[int, float] = {}
    outcome: dict = {}

    def side_b():
        while (item := to_b.get()) is not _END:
            yield item

    def run_b():
        try:
            outcome["b"] = evaluation.evaluate(side_b(), records, spec, input_size, settings,
                                               windows=windows)
        except BaseException as e:  # re-raised in the caller's thread
            outcome["error"] = e
            while to_b.get() is not _END:  # keep the producer from blocking on a full queue
                pass

    def side_a():
        for index, maps_a, maps_b, targets in batches:
            msd.update(zip((int(i) for i in index), mean_squared_difference(maps_a, maps_b)))
            to_b.put((index, maps_b, targets))
            yield index, maps_a, targets

    thread = threading.Thread(target=run_b, name="evaluate side B", daemon=True)
    thread.start()
    try:
        result_a = evaluation.evaluate(side_a(), records, spec, input_size, settings,
                                       windows=windows)
    finally:
        to_b.put(_END)
        thread.join()
    if "error" in outcome:
        raise outcome["error"]
    return PairResult(result_a, outcome["b"], np.array([msd[i] for i in sorted(msd)]))


def parse_displacement(instruments_a: np.ndarray, instruments_b: np.ndarray
                       ) -> tuple[float, float, int]:
    """How far two parses of one frame are apart.

    Per joint type, the joints parse A found are matched to those parse B found by the
    Hungarian algorithm on squared distance (as the paper's metric matches predictions to
    labels, without its threshold).

    Args:
      instruments_a, instruments_b: ``(n_a, J, 2)`` and ``(n_b, J, 2)`` parsed instruments
        (``n`` may be 0) in one pixel frame, NaN for a joint not found.
    Returns:
      (largest matched distance, mean matched distance, number of joints without a partner
      of their type in the other parse); the distances are NaN when no joint matched.
    """
    a = np.asarray(instruments_a, np.float64)
    b = np.asarray(instruments_b, np.float64)
    if a.ndim != 3 or b.ndim != 3 or a.shape[1:] != b.shape[1:] or a.shape[2] != 2:
        raise ValueError(f"parse_displacement: expected (n_a, J, 2) and (n_b, J, 2) "
                         f"instruments, got shapes {a.shape} and {b.shape}")
    distances, unmatched = [], 0
    for j in range(a.shape[1]):
        pa = a[:, j][~np.isnan(a[:, j]).any(axis=1)]
        pb = b[:, j][~np.isnan(b[:, j]).any(axis=1)]
        if len(pa) and len(pb):
            d = np.linalg.norm(pa[:, None] - pb[None], axis=-1)
            rows, cols = optimize.linear_sum_assignment(d ** 2)
            distances.extend(d[rows, cols])
        unmatched += abs(len(pa) - len(pb))
    if not distances:
        return float("nan"), float("nan"), unmatched
    return float(np.max(distances)), float(np.mean(distances)), unmatched


def compare_frames(pair: PairResult) -> list[FrameComparison]:
    """One FrameComparison per frame both sides evaluated, in record order."""
    if len(pair.a.frames) != len(pair.b.frames) or len(pair.map_msd) != len(pair.a.frames):
        raise ValueError(f"the sides evaluated {len(pair.a.frames)} and {len(pair.b.frames)} "
                         f"frames with {len(pair.map_msd)} map differences: expected equal")
    out = []
    for fa, fb, msd in zip(pair.a.frames, pair.b.frames, pair.map_msd):
        if fa.record is not fb.record:
            raise ValueError(f"frame {fa.record.image_path} of side A meets "
                             f"{fb.record.image_path} of side B: expected the same records")
        largest, mean, unmatched = parse_displacement(fa.instruments, fb.instruments)
        out.append(FrameComparison(fa.record, fa.tv, fb.tv, float(msd), largest, mean,
                                   unmatched, fa.instruments, fb.instruments))
    return out


def most_disagreeing(frames: list[FrameComparison], count: int) -> list[FrameComparison]:
    """The ``count`` frames whose parses disagree most, most first.

    A joint only one side found counts more than any distance: frames are ordered by
    ``unmatched_joints``, then by ``max_displacement_px`` (a frame without matched joints
    last among equals), both descending.
    """
    def key(f):
        largest = -1.0 if np.isnan(f.max_displacement_px) else f.max_displacement_px
        return f.unmatched_joints, largest

    return sorted(frames, key=key, reverse=True)[:count]


def distribution(values) -> dict[str, float]:
    """``min``, ``q1``, ``median``, ``q3``, ``max`` and ``mean`` of the finite ``values``
    (linear-interpolated quantiles); every entry NaN when none is finite."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    names = ("min", "q1", "median", "q3", "max")
    if not len(v):
        return {n: float("nan") for n in names + ("mean",)}
    out = dict(zip(names, (float(q) for q in np.quantile(v, [0, 0.25, 0.5, 0.75, 1]))))
    out["mean"] = float(v.mean())
    return out


def metric_rows(groups_a: dict, groups_b: dict) -> list[dict]:
    """Side A's and side B's value of every metric, one row per group, joint and metric.

    ``groups_a``, ``groups_b``: ``EvaluationResult.groups`` of each side. Rows are
    ``{"group", "joint", "metric", "a", "b", "difference"}`` (difference = b - a) for
    ``metrics.METRIC_NAMES`` and, on joint rows, the counts ``COUNTS``; groups and joints in
    side A's order. Raises ValueError when the sides hold different groups or joints.
    """
    if {g: list(t) for g, t in groups_a.items()} != {g: list(t) for g, t in groups_b.items()}:
        raise ValueError(f"the sides' metric tables differ in groups or joints: "
                         f"{ {g: list(t) for g, t in groups_a.items()} } vs "
                         f"{ {g: list(t) for g, t in groups_b.items()} }")
    rows = []
    for group, table in groups_a.items():
        for joint, values in table.items():
            names = metrics.METRIC_NAMES + tuple(c for c in COUNTS if c in values)
            for name in names:
                a, b = values[name], groups_b[group][joint][name]
                rows.append({"group": group, "joint": joint, "metric": name, "a": a, "b": b,
                             "difference": b - a})
    return rows

"""Detection metrics of the paper (docs/method.md section 8) and the map MSE of Tables 4 and 7.

Per joint type: precision, recall, F1, RMSE over true positives, and two MAEs, with a distance
threshold T = ``spec.threshold_px`` in ORIGINAL-frame pixels. Every coordinate here is (x, y)
original-frame pixels; NaN marks a missing joint (a NaN ground-truth joint is not a ground-truth
joint, a NaN predicted joint is not a prediction).

Three matching rules, per frame and joint type:

``paper`` (default)
    Hungarian matching of the ground-truth joints to the predicted joints on squared distance;
    a matched pair is a TP if its distance < T, else an FP; FN += max(0, n_instruments -
    n_predicted), n_instruments = instruments annotated in the frame (rows of the ground truth
    with at least one joint), n_predicted = predicted instruments that have this joint.
    Predictions left unmatched are not counted.
``strict``
    As ``paper``, and every unmatched prediction is an FP as well.
``original``
    The original evaluate.py, whose published EndoVis numbers the paper's rule does not
    reproduce (see ``_original_frame`` for each behaviour and what is approximated). For a
    single-instrument dataset it is the ``paper`` rule below (the original RMIT evaluation).

Single-instrument datasets (``spec.max_instruments == 1``, RMIT): the paper reports precision =
recall = fraction of frames whose joint lies within T (Tables 3 and 10; the original's RMIT
evaluation counted exactly that). Section 8's EndoVis rule taken literally would give recall 1
whenever a joint is predicted, however far off, because a far match is only an FP. So for these
datasets a match at distance >= T is an FP and also an FN (the joint was not found), under
every rule; with one prediction per frame and joint, precision = recall = fraction within T.

RMSE = sqrt(sum of squared TP distances / TP) (pixels). MAE ("mae") is the mean distance of
every matched pair, TP or not: the paper reports MAE for the RMIT crops of Table 2, where the
ground-truth box rules out false detections, so its MAE covers every annotated joint (one
without a prediction has no distance and is left out; the single-instrument post-processing
predicts every joint). "mae_tp" is the mean distance of the TPs only, beside it. A ratio with a
zero denominator is NaN; F1 is 0 when precision + recall is 0.
"""
from __future__ import annotations

import dataclasses
import fractions
import math

import numpy as np
from scipy import optimize

from ssl_pose import coords

RULES = ("paper", "strict", "original")
METRIC_NAMES = ("precision", "recall", "f1", "rmse", "mae", "mae_tp")
AVERAGE_ROW = "Avr"
# Cost the original gave a padded (missing) joint of two parsed instruments (``_original_frame``).
_ORIGINAL_MISSING_COST = 10000.0


@dataclasses.dataclass(frozen=True, eq=False)
class JointCounts:
    """Per-joint accumulators; ``a + b`` adds two of them (e.g. over frames or groups).

    Attributes (all ``(num_joints,)``):
      tp, fp, fn: int64 counts.
      sq_error: float64 sum of squared TP distances, frame px^2.
      abs_error: float64 sum of TP distances, frame px.
      matched: int64 count of matched (ground truth, prediction) pairs, TP or not.
      matched_abs_error: float64 sum of the distances of those pairs, frame px.
    """

    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray
    sq_error: np.ndarray
    abs_error: np.ndarray
    matched: np.ndarray
    matched_abs_error: np.ndarray

    @classmethod
    def zeros(cls, num_joints: int) -> "JointCounts":
        i, f = np.zeros(num_joints, np.int64), np.zeros(num_joints, np.float64)
        return cls(i, i.copy(), i.copy(), f, f.copy(), i.copy(), f.copy())

    def __add__(self, other: "JointCounts") -> "JointCounts":
        return JointCounts(*(getattr(self, f.name) + getattr(other, f.name)
                             for f in dataclasses.fields(self)))

    @property
    def precision(self) -> np.ndarray:
        return _ratio(self.tp, self.tp + self.fp)

    @property
    def recall(self) -> np.ndarray:
        return _ratio(self.tp, self.tp + self.fn)

    @property
    def f1(self) -> np.ndarray:
        p, r = self.precision, self.recall
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(p + r == 0, 0.0, 2 * p * r / (p + r))

    @property
    def rmse(self) -> np.ndarray:
        return np.sqrt(_ratio(self.sq_error, self.tp))

    @property
    def mae(self) -> np.ndarray:
        """Mean distance of every matched pair (the paper's MAE of Table 2)."""
        return _ratio(self.matched_abs_error, self.matched)

    @property
    def mae_tp(self) -> np.ndarray:
        """Mean distance of the TPs only."""
        return _ratio(self.abs_error, self.tp)


def _ratio(num, den) -> np.ndarray:
    num, den = np.asarray(num, np.float64), np.asarray(den, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1), np.nan)


def _check_frame(array, num_joints: int, what: str) -> np.ndarray:
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 3 or array.shape[1:] != (num_joints, 2):
        raise ValueError(f"{what}: expected shape (n_instruments, {num_joints}, 2), "
                         f"got {array.shape}")
    return array


def _match(gt_xy: np.ndarray, pred_xy: np.ndarray, cost: np.ndarray | None = None):
    """Hungarian match of (n_g, 2) to (n_p, 2) on squared distance: squared cost of each pair."""
    if cost is None:
        cost = ((gt_xy[:, None, :] - pred_xy[None, :, :]) ** 2).sum(-1)
    if cost.size == 0:
        return np.zeros(0)
    rows, cols = optimize.linear_sum_assignment(cost)
    return cost[rows, cols]


def _count(counts: JointCounts, j: int, matched_sq: np.ndarray, threshold: float,
           far_is_miss: bool = False) -> None:
    dist = np.sqrt(matched_sq)
    tp = dist < threshold
    counts.tp[j] += tp.sum()
    counts.fp[j] += (~tp).sum()
    if far_is_miss:
        counts.fn[j] += (~tp).sum()
    counts.sq_error[j] += matched_sq[tp].sum()
    counts.abs_error[j] += dist[tp].sum()
    counts.matched[j] += len(dist)
    counts.matched_abs_error[j] += dist.sum()


def _paper_frame(pred, gt, spec, strict: bool) -> JointCounts:
    counts = JointCounts.zeros(spec.num_joints)
    n_instruments = int(np.isfinite(gt).all(-1).any(-1).sum())
    for j in range(spec.num_joints):
        g = gt[np.isfinite(gt[:, j]).all(-1), j]
        p = pred[np.isfinite(pred[:, j]).all(-1), j]
        matched = _match(g, p)
        _count(counts, j, matched, spec.threshold_px, far_is_miss=spec.max_instruments == 1)
        counts.fn[j] += max(0, n_instruments - len(p))
        if strict:
            counts.fp[j] += len(p) - len(matched)
    return counts


def _label_map_peak(value: float, frame_len: int, input_len: int) -> float:
    """Input pixel of the first maximum, along one axis, of a Gaussian label map rendered at
    frame resolution around ``value`` (frame px) and resized bilinearly to ``input_len``.

    The maximum is the input pixel whose centre maps nearest to ``value``
    (``coords.frame_to_input``). Exactly halfway between two pixels both hold the same value
    and OpenCV's minMaxLoc, scanning in raster order, returns the first, lower one: the
    halfway coordinate is rounded down, decided on the exact rational coordinate (for the
    whole-pixel EndoVis labels, x or y congruent to 4 modulo 9 land halfway). Exact for
    whole-pixel joints, every label of the released EndoVis test files; for a fractional joint
    very near halfway (most training-file labels are fractional, which matters when this rule
    evaluates a validation split) the resized map's maximum can be the other pixel, which is
    not modelled.
    """
    half = fractions.Fraction(1, 2)
    u = (fractions.Fraction(value) + half) * fractions.Fraction(input_len, frame_len) - half
    return float(math.ceil(u - half))


def _original_gt(gt, spec) -> tuple[list[np.ndarray], int]:
    """Ground truth as the original saw it: per joint the (x, y) frame px of the present ones,
    and the instrument count. The label maps are those of the original's input,
    ``spec.input_size`` (256 x 320 for EndoVis), whatever size the evaluated maps have: the
    original trained and evaluated at that size only."""
    count = int(np.isfinite(gt).all(-1).sum()) // spec.num_joints
    h, w = spec.input_size
    (fh, fw), first_two = spec.frame_size, gt[:2]
    q = np.full(first_two.shape, np.nan)
    for idx in zip(*np.nonzero(np.isfinite(first_two))):
        frame_len, input_len = (fw, w) if idx[-1] == 0 else (fh, h)
        q[idx] = _label_map_peak(first_two[idx], frame_len, input_len)
    q = np.clip(q, 0, [w - 1, h - 1])
    present = np.isfinite(gt[:2]).all(-1) & (q != 0).all(-1)
    xy = coords.input_to_frame(q, spec.frame_size, spec.input_size)
    return [xy[present[:, j], j] for j in range(spec.num_joints)], count


def _two_pose_missing_cost(poses: list[np.ndarray], j: int) -> float:
    """Squared cost (frame px^2) of a missing slot ``j`` when two instruments are parsed: 0 if
    pose ``j``'s slot 0 is missing too, else ``_ORIGINAL_MISSING_COST`` (``_original_frame``).
    Slots ``j >= 2`` are never missing, so their cost is never used."""
    if j < len(poses) and np.isnan(poses[j][0]).any():
        return 0.0
    return _ORIGINAL_MISSING_COST


def _original_frame(pred, gt, spec, fallback) -> JointCounts:
    """One frame under the original evaluate.py's rule.

    Reproduced behaviours (docs/method.md section 8):
      * ground truth: the first arg-max (raster order) of each instrument's label map, rendered
        at frame resolution and resized bilinearly, present only if neither coordinate of that
        arg-max is 0. Computed from the keypoints: each joint of the first two instruments (the
        original's label maps had 10 channels, 2 x 5 joints) goes to the input pixel of that
        arg-max (``_label_map_peak``: the nearest one, halfway rounded down), clipped to the
        map, dropped if its x or y is 0, and mapped back with ``input_to_frame``;
      * instrument count = (number of annotated joints in the frame) // num_joints;
      * parsed instruments: the original only formed one from a chain of the last two limbs
        (Head, Shaft, End for EndoVis), so predictions lacking any of those joints are dropped;
        each remaining pose lists its present joints in order, padded at the FRONT with missing
        entries (a lone left clasper moves into the right clasper's slot; with both claspers
        missing, slots 0 and 1 are empty);
      * one parsed instrument: joint 0 is matched against all num_joints slots of the pose
        (a missing slot costs 0 px); each joint k >= 1 against a cost matrix whose second
        column stayed 0, so whenever it is present it can match at 0 px (a TP however far off);
        FN += count - 1 for k >= 1;
      * two parsed instruments: joint k is matched against the two poses' slot k. A missing
        slot raised an exception whose handler looked at the pair of the poses' slot-0 joints
        and took its element k, i.e. pose k's slot 0: the missing slot kept the cost matrix's
        initial 0 (a TP at 0 px) when that joint was missing too, else cost 100 px (10000
        px^2). So the first pose's missing joint 0 and the second pose's missing joint 1 (its
        joint 0 is then missing as well) always cost 0 px; the second pose's missing joint 0
        costs 0 px only if the first pose lacks joint 0 too, and the first pose's missing
        joint 1 only if the second pose lacks joint 0. Only slots 0 and 1 can be missing;
      * 0 or more than 2 parsed instruments: joint k < num_limbs is predicted by the endpoints
        of the first kept pair of limb k (``fallback[k][0]``; only the first endpoint when the
        limb has a single pair), the last joint (End) never; ``fallback=None`` predicts nothing.
      * FN += max(0, count - number of predictions of the joint); matched pairs are TP if
        distance < T, else FP; unmatched predictions are not counted; the MAE ("mae") is over
        every matched pair, as the original's.
    Not reproduced: the original's raster-order candidate pick (see
    ``ssl_pose.postprocess.multi.top_k_candidates``; "first pair" is the pair of the most
    confident joint_a candidate here), and the label maps' sums where an instrument has a joint
    twice or a frame has more than two instruments. The instruments counted are this package's
    parse (``PostprocessSettings``), not the original's: it keeps at most ``max_instruments``
    (two for EndoVis) and drops limb pairs below ``min_limb_score``, where the original kept
    every Hungarian pair, so spurious peaks could chain into a third instrument. The fallback
    for more than two parsed instruments is therefore reached only with ``max_instruments``
    above two; the fallback for none is reached as in the original.
    """
    counts = JointCounts.zeros(spec.num_joints)
    gt_joints, count = _original_gt(gt, spec)
    chain = sorted({j for limb in spec.limbs[-2:] for j in limb})
    parsed = [row for row in pred if np.isfinite(row[chain]).all()]
    poses = []
    for row in parsed:
        present = row[np.isfinite(row).all(-1)]
        pad = np.full((spec.num_joints - len(present), 2), np.nan)
        poses.append(np.concatenate([pad, present]))
    for j in range(spec.num_joints):
        g = gt_joints[j]
        if len(poses) == 1:
            pose = poses[0]
            if j == 0:
                cols = pose
                missing_cost = 0.0
            else:
                cols = pose[j:j + 1] if np.isfinite(pose[j]).all() else np.zeros((0, 2))
                missing_cost = None
            n_pred = spec.num_joints if j == 0 else 1
        elif len(poses) == 2:
            cols, n_pred = np.stack([poses[0][j], poses[1][j]]), 2
            missing_cost = _two_pose_missing_cost(poses, j)
        else:
            pairs = (fallback[j] if fallback is not None and j < len(fallback)
                     else np.zeros((0, 2, 2)))
            cols = (pairs[0] if len(pairs) >= 2 else pairs[0, :1] if len(pairs) == 1
                    else np.zeros((0, 2)))
            missing_cost, n_pred = None, len(cols)
        cost = ((g[:, None, :] - cols[None, :, :]) ** 2).sum(-1)
        if missing_cost is not None:
            cost = np.where(np.isnan(cost), missing_cost, cost)
        if len(poses) == 1 and j > 0 and len(cols):
            cost = np.concatenate([cost, np.zeros((len(g), 1))], axis=1)
        _count(counts, j, _match(g, cols, cost), spec.threshold_px)
        counts.fn[j] += max(0, count - n_pred)
    return counts


def evaluate_frame(prediction, ground_truth, spec, rule: str = "paper",
                   fallback=None) -> JointCounts:
    """Counts of one frame.

    Args:
      prediction: ``(n_pred, num_joints, 2)`` predicted instruments, (x, y) frame px, NaN missing.
      ground_truth: ``(n_gt, num_joints, 2)`` annotated instruments, same units.
      spec: the DatasetSpec (``threshold_px``, joints, limbs, sizes).
      rule: "paper", "strict" or "original" (module docstring).
      fallback: ``original`` rule only: the frame's kept limb pairs, one ``(n, 2, 2)`` array
        of (joint_a, joint_b) endpoints per limb (``MultiParse.limb_pairs_xy``), used when the
        frame has 0 or more than 2 parsed instruments.
    """
    if rule not in RULES:
        raise ValueError(f"unknown evaluation rule {rule!r}; expected one of {RULES}")
    pred = _check_frame(prediction, spec.num_joints, "prediction")
    gt = _check_frame(ground_truth, spec.num_joints, "ground truth")
    if rule == "original" and spec.max_instruments > 1:
        return _original_frame(pred, gt, spec, fallback)
    return _paper_frame(pred, gt, spec, strict=rule == "strict")


def evaluate_frames(predictions, ground_truths, spec, rule: str = "paper",
                    fallbacks=None) -> JointCounts:
    """Counts summed over frames: ``predictions[i]`` and ``ground_truths[i]`` as in
    ``evaluate_frame``; ``fallbacks`` (``original`` rule) one entry per frame or None."""
    if len(predictions) != len(ground_truths):
        raise ValueError(f"{len(predictions)} predictions for {len(ground_truths)} "
                         "ground-truth frames")
    if fallbacks is not None and len(fallbacks) != len(predictions):
        raise ValueError(f"{len(fallbacks)} fallbacks for {len(predictions)} frames")
    total = JointCounts.zeros(spec.num_joints)
    for i, (pred, gt) in enumerate(zip(predictions, ground_truths)):
        total = total + evaluate_frame(pred, gt, spec, rule,
                                       None if fallbacks is None else fallbacks[i])
    return total


def sequence_groups(spec) -> dict[str, tuple[int, ...]]:
    """Test-sequence groups of the paper's tables: "seen", "unseen" (if any), "all"."""
    groups = {"seen": spec.seen_test_sequences}
    if spec.unseen_test_sequences:
        groups["unseen"] = spec.unseen_test_sequences
    groups["all"] = spec.test_sequences
    return groups


def evaluate_groups(predictions, ground_truths, sequences, spec, rule: str = "paper",
                    fallbacks=None) -> dict[str, JointCounts]:
    """``evaluate_frames`` per ``sequence_groups`` group; ``sequences[i]`` is frame i's sequence."""
    if len(sequences) != len(predictions):
        raise ValueError(f"{len(sequences)} sequence numbers for {len(predictions)} frames")
    per_frame = [evaluate_frame(p, g, spec, rule, None if fallbacks is None else fallbacks[i])
                 for i, (p, g) in enumerate(zip(predictions, ground_truths))]
    out = {}
    for name, members in sequence_groups(spec).items():
        total = JointCounts.zeros(spec.num_joints)
        for s, c in zip(sequences, per_frame):
            if s in members:
                total = total + c
        out[name] = total
    return out


def summarize(counts: JointCounts, spec) -> dict[str, dict[str, float]]:
    """``{joint name: {metric: value}, "Avr": ...}`` with metrics METRIC_NAMES (plus tp/fp/fn
    per joint). "Avr" is the mean of the per-joint values, as the paper's tables (NaN if any
    joint's value is NaN)."""
    table = {}
    values = {m: getattr(counts, m) for m in METRIC_NAMES}
    for j, name in enumerate(spec.joint_names):
        row = {m: float(values[m][j]) for m in METRIC_NAMES}
        row.update(tp=int(counts.tp[j]), fp=int(counts.fp[j]), fn=int(counts.fn[j]))
        table[name] = row
    table[AVERAGE_ROW] = {m: float(np.mean(values[m])) for m in METRIC_NAMES}
    return table


def frame_map_mse(pred_maps, target_maps) -> np.ndarray:
    """Each frame's mean squared error of raw output maps against target maps, over its pixels
    and channels: float64 ``(N,)`` for arrays ``(N, H, W, C)`` (or ``(1,)`` for one frame
    ``(H, W, C)``) of equal shape. Tables 4 and 7 report its mean over a split's frames
    (``map_mse``)."""
    pred, target = np.asarray(pred_maps, np.float64), np.asarray(target_maps, np.float64)
    if pred.shape != target.shape or pred.ndim not in (3, 4):
        raise ValueError(f"map_mse: expected equal (N, H, W, C) or (H, W, C) shapes, got "
                         f"{pred.shape} and {target.shape}")
    if pred.ndim == 3:
        pred, target = pred[None], target[None]
    return ((pred - target) ** 2).mean(axis=(1, 2, 3))


def map_mse(pred_maps, target_maps) -> float:
    """Tables 4 and 7: the mean over frames of ``frame_map_mse``."""
    return float(frame_map_mse(pred_maps, target_maps).mean())

"""Multi-instrument parse (EndoVis): joint peaks, limb line integrals, Hungarian, chaining.

docs/method.md section 5. One frame's raw network output ``(H, W, num_joints + num_limbs)`` at
input resolution goes through, in order:

  blur_joint_maps -> peak_thresholds / nms_peaks -> top_k_candidates -> high_boost (only in
  the uncertain TV band) -> limb_scores -> assign_limbs -> parse_instruments

Each step's docstring says where it departs from the original implementation and why. Candidate
positions are integer (row, col) pixels of the maps until the very end, where they are mapped
to (x, y) original-frame pixels with ``ssl_pose.coords.input_to_frame``.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from scipy import optimize

from ssl_pose.postprocess.common import (
    Instrument, blur_flushed, check_maps, flushed_copy, gaussian_blur, resolve_sizes, to_frame)
from ssl_pose.postprocess.settings import PostprocessSettings


@dataclasses.dataclass(frozen=True, eq=False)
class Candidates:
    """Peaks of one joint channel, most confident first.

    Attributes:
      rows_cols: int64 ``(n, 2)`` (row, col) map pixels.
      confidence: float32 ``(n,)`` blurred map value at each peak, non-increasing.
    """

    rows_cols: np.ndarray
    confidence: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class LimbPairs:
    """The kept Hungarian pairs of one limb ``(joint_a, joint_b)``.

    Attributes:
      index_a / index_b: int64 ``(n,)`` candidate indices into the two joints' Candidates,
        ordered by ``index_a`` (the most confident joint_a candidate first).
      score: float64 ``(n,)`` line-integral score of each pair (>= ``min_limb_score``).
    """

    index_a: np.ndarray
    index_b: np.ndarray
    score: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class MultiParse:
    """Everything ``parse_multi_detailed`` found in one frame.

    Attributes:
      instruments: the parsed instruments, best first (what ``parse_multi`` returns).
      candidates: one Candidates per joint channel.
      limb_pairs: one LimbPairs per limb of ``spec.limbs``.
      limb_pairs_xy: per limb, float64 ``(n, 2, 2)``: the (joint_a, joint_b) endpoints of each
        kept pair in (x, y) original-frame pixels, in LimbPairs order (the input of the
        ``original`` evaluation rule's fallback, ``ssl_pose.metrics``).
    """

    instruments: list[Instrument]
    candidates: list[Candidates]
    limb_pairs: list[LimbPairs]
    limb_pairs_xy: list[np.ndarray]


def blur_joint_maps(joint_maps: np.ndarray, settings: PostprocessSettings,
                    channels: slice = slice(None)) -> np.ndarray:
    """Gaussian blur (21x21, OpenCV's sigma 3.5 by default) of the ``(H, W, J)`` float32 joint
    maps ``joint_maps[..., channels]`` (a slice of a whole output: no copy of it first).

    As the original (its kernel size was written ``T + 1`` with the metric threshold T = 20),
    except the border: zeros beyond the edge by default instead of OpenCV's mirror, which pulls
    peaks near the edge onto it (``PostprocessSettings.blur_border``).
    """
    return gaussian_blur(joint_maps, settings.multi_blur_ksize, settings, channels)


def peak_thresholds(blurred: np.ndarray, settings: PostprocessSettings) -> np.ndarray:
    """Per-channel peak thresholds ``min(max(4 * mean(map_c), base_c), 0.3)``, float32 ``(J,)``.

    As the original, on the blurred maps; ``settings.nms_base_thresholds`` needs one value per
    joint channel.
    """
    base = np.asarray(settings.nms_base_thresholds, dtype=np.float32)
    if base.shape != (blurred.shape[-1],):
        raise ValueError(
            f"PostprocessSettings.nms_base_thresholds has {base.size} values; expected one per "
            f"joint channel ({blurred.shape[-1]})")
    pixels = blurred.reshape(-1, blurred.shape[-1])
    means = (np.ones(len(pixels), np.float32) @ pixels) / len(pixels)
    return np.minimum(np.maximum(settings.nms_mean_factor * means, base),
                      settings.nms_max_threshold)


def nms_peaks(blurred: np.ndarray, settings: PostprocessSettings) -> np.ndarray:
    """Thresholded local maxima of contiguous ``(H, W, J)`` blurred joint maps.

    A peak is a pixel equal to the ``nms_window`` x ``nms_window`` maximum filter of its channel
    (``cv2.dilate`` with a rectangular kernel, identical to the original's
    ``scipy.ndimage.maximum_filter``; the window spans offsets ``[-w/2, w/2 - 1]`` and ignores
    what lies beyond the edge) and at or above its channel's ``peak_thresholds``. As the
    original.

    Computed in two stages with the same result: a peak is also the maximum of its 3 x 3
    neighbourhood, so the pixels that are that and pass the threshold (a few per instrument on
    network output) are found with a 3 x 3 filter, and only their own windows are compared.
    Beyond ``_MAX_WINDOW_CHECKS`` of them (plateaus), the full filter is used.

    Returns:
      int64 flat indices into ``blurred`` (C order; ``np.unravel_index`` gives (row, col,
      channel)), increasing.
    """
    thresholds = peak_thresholds(blurred, settings)
    window = settings.nms_window
    if window > 3:
        flat = _thresholded_maxima(blurred, np.ones((3, 3), np.uint8), thresholds)
        if len(flat) <= _MAX_WINDOW_CHECKS:
            return flat[_window_max(blurred, flat, window) == blurred.reshape(-1)[flat]]
    return _thresholded_maxima(blurred, np.ones((window, window), np.uint8), thresholds)


# More 3 x 3 maxima than this are checked with the full maximum filter (a window check gathers
# nms_window ** 2 values per pixel).
_MAX_WINDOW_CHECKS = 512


def _thresholded_maxima(blurred: np.ndarray, kernel: np.ndarray,
                        thresholds: np.ndarray) -> np.ndarray:
    """Flat indices (increasing) of the pixels of ``(H, W, J)`` ``blurred`` equal to their
    channel's maximum filter by ``kernel`` and at or above their channel's threshold."""
    local_max = cv2.dilate(blurred, kernel).reshape(blurred.shape)
    # Thresholded first: the sub-threshold background (zeros of rendered targets) equals its
    # own maximum filter, and indexing all of it would cost more than the filter.
    return np.flatnonzero((blurred >= thresholds) & (blurred == local_max))


def _window_max(blurred: np.ndarray, flat: np.ndarray, window: int) -> np.ndarray:
    """The ``window`` x ``window`` maximum filter of ``(H, W, J)`` ``blurred`` (offsets
    ``[-window/2, window/2 - 1]``, clipped to the map) at the flat indices ``flat``."""
    h, w = blurred.shape[:2]
    rows, cols, channels = np.unravel_index(flat, blurred.shape)
    offsets = np.arange(window) - window // 2
    r = np.clip(rows[:, None] + offsets, 0, h - 1)[:, :, None]
    c = np.clip(cols[:, None] + offsets, 0, w - 1)[:, None, :]
    return blurred[r, c, channels[:, None, None]].reshape(len(flat), window * window).max(axis=1)


def top_k_candidates(blurred: np.ndarray, peaks: np.ndarray,
                     settings: PostprocessSettings) -> list[Candidates]:
    """Up to ``max_candidates`` peaks per channel, taken by confidence, each position once.

    ``peaks`` are ``nms_peaks`` flat indices into ``blurred`` ``(H, W, J)``.

    Departure from the original: it picked candidates from the binary peak mask in raster order
    (every peak had value 1), zeroing a 10x10 window after each pick and stopping at (0, 0); near
    the top or left border that window was empty, so one peak could be picked repeatedly, and
    the k = 5 picks were the top-most peaks rather than the strongest. Here peaks are sorted by
    their blurred value (ties in raster order) and taken once each. Equal values on a plateau
    can make several adjacent pixels peaks; a peak closer than ``nms_window // 2`` (Chebyshev
    distance) to an already-taken one is skipped. Two peaks of different value are never that
    close (each would lie in the other's window), so this only merges ties.
    """
    radius = settings.nms_window // 2
    num_joints = blurred.shape[-1]
    flat = np.asarray(peaks, dtype=np.int64)
    values = blurred.reshape(-1)[flat]
    channel = flat % num_joints
    order = np.lexsort((-values, channel))
    pixel = flat[order] // num_joints
    rows_cols = np.stack([pixel // blurred.shape[1], pixel % blurred.shape[1]], axis=-1)
    values, channel = values[order], channel[order]
    out = []
    for c in range(num_joints):
        rc, conf = rows_cols[channel == c], values[channel == c]
        taken: list[int] = []
        for i in range(len(rc)):
            if len(taken) == settings.max_candidates:
                break
            if taken and (np.abs(rc[taken] - rc[i]).max(axis=1) < radius).any():
                continue
            taken.append(i)
        out.append(Candidates(rows_cols=rc[taken].reshape(-1, 2).astype(np.int64),
                              confidence=conf[taken]))
    return out


def high_boost(limb_maps: np.ndarray, tv: float | None, settings: PostprocessSettings,
               channels: slice = slice(None)) -> np.ndarray:
    """``m + (m - blur21(m))`` of the ``(H, W, L)`` connection maps ``m = limb_maps[...,
    channels]`` (a slice of a whole output: no copy of it first) when ``low < tv < high``.

    ``tv`` is the total variation of the raw output (``ssl_pose.confidence``); ``None`` means no
    TV gating (the paper's plain post-processing of Table 5); outside the band ``m`` is
    returned unchanged (``limb_maps`` itself, or a view of its channels). As the original; the
    band is ``settings.tv_boost_band`` and is given for 256 x 320 x 9 outputs (rescale it for
    other resolutions).
    """
    low, high = settings.tv_boost_band
    if tv is None or not low < tv < high:
        return limb_maps if channels == slice(None) else limb_maps[..., channels]
    boosted = flushed_copy(limb_maps, channels)
    blurred = blur_flushed(boosted, settings.boost_blur_ksize, settings)
    cv2.addWeighted(boosted, 2.0, blurred, -1.0, 0.0, dst=boosted)
    return boosted


def limb_scores(rows_cols_a: np.ndarray, rows_cols_b: np.ndarray, limb_map: np.ndarray,
                settings: PostprocessSettings) -> np.ndarray:
    """Line integral of one connection map between every pair of candidates, ``(n_a, n_b)``.

    The score of pair (a, b) is the mean of ``limb_map`` at ``max(min_limb_samples,
    ceil(|ab|) + 1)`` evenly spaced points from a to b (both included), bilinearly interpolated
    at (row, col). Every sample lies inside the map because both endpoints do.

    Departure from the original: it sampled ``|d row| + 1`` points along one axis only (a limb
    parallel to the other axis got one sample), indexed the map with the (x, y) of OpenCV's
    minMaxLoc as (row, col), summed instead of averaging (favouring long limbs) and scored a
    pair -200 as soon as one sample fell outside the map. On clean two-instrument maps that
    pairs most limbs wrongly.
    """
    return all_limb_scores([rows_cols_a], [rows_cols_b], limb_map[..., None], settings)[0]


def all_limb_scores(rows_cols_a: list[np.ndarray], rows_cols_b: list[np.ndarray],
                    limb_maps: np.ndarray, settings: PostprocessSettings) -> list[np.ndarray]:
    """``limb_scores`` of every limb in one vectorised pass: entry ``i`` is the float64
    ``(n_a_i, n_b_i)`` score matrix of ``rows_cols_a[i]`` x ``rows_cols_b[i]`` (int ``(n, 2)``
    (row, col) map pixels) on the connection map ``limb_maps[..., i]`` of ``(H, W, L)``."""
    shapes = [(len(a), len(b)) for a, b in zip(rows_cols_a, rows_cols_b)]
    a = np.concatenate([np.repeat(np.asarray(ra, np.float64).reshape(-1, 2), n_b, axis=0)
                        for ra, (_, n_b) in zip(rows_cols_a, shapes)])
    b = np.concatenate([np.tile(np.asarray(rb, np.float64).reshape(-1, 2), (n_a, 1))
                        for rb, (n_a, _) in zip(rows_cols_b, shapes)])
    channel = np.repeat(np.arange(len(shapes)), [n_a * n_b for n_a, n_b in shapes])
    lengths = np.hypot(*(b - a).T)
    counts = np.maximum(settings.min_limb_samples, np.ceil(lengths).astype(np.int64) + 1)
    pair = np.repeat(np.arange(len(counts)), counts)
    step = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    t = (step / (counts[pair] - 1))[:, None]
    points = a[pair] + t * (b[pair] - a[pair])
    values = _bilinear(limb_maps, points, channel[pair])
    means = np.bincount(pair, weights=values, minlength=len(counts)) / counts
    ends = np.cumsum([n_a * n_b for n_a, n_b in shapes])
    return [m.reshape(shape) for m, shape in zip(np.split(means, ends[:-1]), shapes)]


def _bilinear(maps: np.ndarray, rows_cols: np.ndarray, channel: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``(H, W, C)`` ``maps`` at float ``(n, 2)`` (row, col) inside
    them, sample ``k`` in channel ``channel[k]``."""
    h, w = maps.shape[:2]
    r0 = np.clip(np.floor(rows_cols[:, 0]).astype(np.int64), 0, h - 1)
    c0 = np.clip(np.floor(rows_cols[:, 1]).astype(np.int64), 0, w - 1)
    r1, c1 = np.minimum(r0 + 1, h - 1), np.minimum(c0 + 1, w - 1)
    fr, fc = rows_cols[:, 0] - r0, rows_cols[:, 1] - c0
    top = maps[r0, c0, channel] * (1 - fc) + maps[r0, c1, channel] * fc
    bottom = maps[r1, c0, channel] * (1 - fc) + maps[r1, c1, channel] * fc
    return top * (1 - fr) + bottom * fr


def assign_limbs(scores: np.ndarray, settings: PostprocessSettings) -> LimbPairs:
    """Hungarian assignment maximising the total limb score, dropping pairs below the minimum.

    ``scipy.optimize.linear_sum_assignment(scores, maximize=True)`` as the original (which
    negated the scores); departure: the original kept every assigned pair however low its
    score, so every candidate was paired with something. Pairs scoring below
    ``settings.min_limb_score`` are dropped here.
    """
    if scores.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return LimbPairs(empty, empty, np.zeros(0, dtype=np.float64))
    rows, cols = optimize.linear_sum_assignment(scores, maximize=True)
    keep = scores[rows, cols] >= settings.min_limb_score
    return LimbPairs(rows[keep].astype(np.int64), cols[keep].astype(np.int64),
                     scores[rows, cols][keep].astype(np.float64))


def parse_instruments(candidates: list[Candidates], scores: list[np.ndarray],
                      limb_pairs: list[LimbPairs], spec,
                      settings: PostprocessSettings) -> list[tuple[np.ndarray, float]]:
    """Chain the kept limb pairs into instruments through their shared candidates.

    ``settings.parse == "paper"`` (default) is the paper's parse (section "Post-processing":
    "the instrument is parsed"; docs/method.md section 5, step 7):

    1. Every candidate is a node and every kept pair an edge; an instrument is a connected
       component holding at least one pair. Because the skeleton is a tree and each limb's
       assignment is one-to-one, a component holds at most one candidate per joint, and each
       candidate belongs to at most one instrument. For EndoVis this is the paper's chaining:
       (Shaft, End) with (Head, Shaft) through the shaft, then the claspers through the head.
       A candidate in no kept pair forms no instrument.
    2. Instruments are ranked by score = sum of their candidates' confidences + sum of the
       limb scores of their pairs, and the best ``settings.max_instruments or
       spec.max_instruments`` are kept (two for EndoVis: the paper does not say which two; the
       most confident are taken).

    ``settings.parse == "extended"`` goes beyond the paper in two ways (``_extend``): an
    instrument of at least two candidates that lacks joint b of a limb whose joint a it has
    takes the best-scoring candidate of b, which another instrument may already hold (two
    touching instruments then share it; on perfect maps of the real EndoVis test labels the
    paper's parse loses about 70 claspers of touching instruments); and a lone candidate
    forms a one-joint instrument (ranked low).

    Departures from the original: it only formed an instrument from a (Shaft, End) pair chained
    to a (Head, Shaft) pair, so an instrument whose end or shaft was missed vanished with all its
    other joints (here any chain of limbs counts); it fell back to unparsed limb endpoints when
    it found 0 or more than 2 instruments (here: what the parse found, at most two).

    Args:
      candidates: one Candidates per joint.
      scores: per limb, its ``(n_a, n_b)`` limb_scores matrix.
      limb_pairs: per limb, its kept one-to-one pairs (assign_limbs).

    Returns:
      best first, (joint -> candidate index, int64 ``(J,)``, -1 for missing; score) tuples.
    """
    parts = _components(candidates, limb_pairs, spec)
    if settings.parse == "extended":
        _extend(parts, scores, limb_pairs, spec, settings)
        kept = [r for r in parts.index if r not in parts.absorbed]
    else:
        kept = [r for r in parts.index if parts.size[r] >= 2]
    limit = settings.max_instruments or spec.max_instruments
    ranked = sorted(kept, key=lambda r: -parts.total[r])[:limit]
    return [(parts.index[r], parts.total[r]) for r in ranked]


@dataclasses.dataclass
class _Components:
    """Connected components of the candidate graph (``parse_instruments``), keyed by root node.

    Nodes are candidates numbered joint by joint (``offsets[j] + i`` is candidate i of joint
    j). ``index[r]``: int64 ``(J,)`` candidate per joint, -1 missing; ``total[r]``: score;
    ``size[r]``: number of own candidates; ``roots``: root of every node; ``node_score``:
    confidence of every node; ``absorbed``: roots of lone candidates an extension took.
    """

    offsets: np.ndarray
    roots: np.ndarray
    node_score: np.ndarray
    index: dict
    total: dict
    size: dict
    absorbed: set


def _components(candidates: list[Candidates], limb_pairs: list[LimbPairs], spec) -> _Components:
    """The components of the graph of candidates joined by the kept limb pairs (union-find)."""
    sizes = [len(c.confidence) for c in candidates]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    parent = np.arange(offsets[-1])

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for (ja, jb), pairs in zip(spec.limbs, limb_pairs):
        for ia, ib in zip(pairs.index_a, pairs.index_b):
            parent[root(offsets[ja] + ia)] = root(offsets[jb] + ib)
    roots = np.array([root(i) for i in range(offsets[-1])], dtype=np.int64)
    joint_of = np.repeat(np.arange(len(candidates)), sizes)
    node_score = np.concatenate([c.confidence for c in candidates]).astype(np.float64)
    parts = _Components(offsets, roots, node_score, {}, {}, {}, set())
    for r in np.unique(roots):
        members = np.nonzero(roots == r)[0]
        parts.index[r] = np.full(len(candidates), -1, dtype=np.int64)
        parts.index[r][joint_of[members]] = members - offsets[joint_of[members]]
        parts.total[r] = float(node_score[members].sum())
        parts.size[r] = len(members)
    for (ja, _), pairs in zip(spec.limbs, limb_pairs):
        for ia, s in zip(pairs.index_a, pairs.score):
            parts.total[roots[offsets[ja] + ia]] += float(s)
    return parts


def _extend(parts: _Components, scores: list[np.ndarray], limb_pairs: list[LimbPairs], spec,
            settings: PostprocessSettings) -> None:
    """The "extended" parse's extension through touching joints, in place.

    When two instruments touch (closed claspers of crossing instruments, shafts crossing),
    their two peaks merge into one, which the one-to-one assignment gives to one instrument
    only, cutting the other in pieces. So an instrument of at least two candidates that has
    joint a of a limb but lacks its joint b takes the best-scoring candidate of b (line
    integral from its own a, ``>= min_limb_score``), except one that already forms a kept pair
    with that a (it belongs to the instrument that a came from). A lone candidate taken this
    way joins the instrument (``parts.absorbed``) and adds its confidence; a candidate of
    another instrument is shared by both (it adds its limb score only). This repeats until
    nothing changes, so a shared shaft can still reach its own end. Lone candidates never
    start an extension (a spurious peak cannot grow a phantom instrument).
    """
    grown = [r for r in parts.index if parts.size[r] >= 2]
    changed = True
    while changed:
        changed = False
        for (ja, jb), matrix, pairs in zip(spec.limbs, scores, limb_pairs):
            for j_self, j_other, m, kept_self, kept_other in (
                    (ja, jb, matrix, pairs.index_a, pairs.index_b),
                    (jb, ja, matrix.T, pairs.index_b, pairs.index_a)):
                if m.shape[1] == 0:
                    continue
                for r in grown:
                    x = parts.index[r][j_self]
                    if x < 0 or parts.index[r][j_other] >= 0:
                        continue
                    row = m[x].copy()
                    row[kept_other[kept_self == x]] = -np.inf
                    y = int(np.argmax(row))
                    if row[y] < settings.min_limb_score:
                        continue
                    parts.index[r][j_other] = y
                    parts.total[r] += float(row[y])
                    node = parts.offsets[j_other] + y
                    owner = parts.roots[node]
                    if parts.size[owner] == 1 and owner not in parts.absorbed:
                        parts.absorbed.add(owner)
                        parts.total[r] += float(parts.node_score[node])
                    changed = True


def parse_multi_detailed(maps, tv: float | None, spec,
                         settings: PostprocessSettings = PostprocessSettings(),
                         input_size=None, frame_size=None) -> MultiParse:
    """``parse_multi`` plus its intermediate candidates and limb pairs (see MultiParse)."""
    maps = check_maps(maps, spec.num_maps, f"parse_multi({spec.name})")
    input_size, frame_size = resolve_sizes(maps, spec, input_size, frame_size)
    nj = spec.num_joints
    blurred = blur_joint_maps(maps, settings, slice(0, nj))
    candidates = top_k_candidates(blurred, nms_peaks(blurred, settings), settings)
    limb_maps = high_boost(maps, tv, settings, slice(nj, None))
    scores = all_limb_scores([candidates[ja].rows_cols for ja, _ in spec.limbs],
                             [candidates[jb].rows_cols for _, jb in spec.limbs], limb_maps,
                             settings)
    limb_pairs = [assign_limbs(m, settings) for m in scores]
    frame_xy = [to_frame(c.rows_cols, input_size, frame_size) for c in candidates]
    instruments = []
    for index, score in parse_instruments(candidates, scores, limb_pairs, spec, settings):
        keypoints = np.full((nj, 2), np.nan)
        found = index >= 0
        keypoints[found] = [frame_xy[j][index[j]] for j in np.nonzero(found)[0]]
        instruments.append(Instrument(keypoints=keypoints, score=score))
    pairs_xy = [
        np.stack([frame_xy[ja][p.index_a], frame_xy[jb][p.index_b]], axis=1).reshape(-1, 2, 2)
        for (ja, jb), p in zip(spec.limbs, limb_pairs)]
    return MultiParse(instruments, candidates, limb_pairs, pairs_xy)


def parse_multi(maps, tv: float | None, spec, settings: PostprocessSettings = PostprocessSettings(),
                input_size=None, frame_size=None) -> list[Instrument]:
    """Instruments of one frame from its raw network output.

    Args:
      maps: float ``(H, W, spec.num_maps)`` raw network output at input resolution (joint maps
        then connection maps, ``DatasetSpec`` channel order); finite values.
      tv: total variation of the raw output (docs/method.md section 4), which gates the high-boost
        of the connection maps (``settings.tv_boost_band``); None: no gating.
      spec: the DatasetSpec (joints, limbs, frame size, max instruments).
      settings: the PostprocessSettings.
      input_size: (height, width) of the maps; defaults to (and must equal) ``maps.shape[:2]``.
      frame_size: (height, width) the coordinates are mapped to; default ``spec.frame_size``.

    Returns:
      at most ``settings.max_instruments or spec.max_instruments`` Instruments, best first:
      keypoints float64 ``(num_joints, 2)`` (x, y) original-frame pixels, NaN for joints not
      found; score as ``parse_instruments``. An empty list when no instrument is found (with
      the paper's parse: no limb pair is kept).

    Raises:
      ValueError: maps not ``(H, W, spec.num_maps)`` or not finite.
    """
    return parse_multi_detailed(maps, tv, spec, settings, input_size, frame_size).instruments

"""Instrument identities across the frames of a video, and a median filter along each track.

The paper estimates each frame on its own and has no temporal smoothing; this module serves
the optional ``--smooth=N`` of ``experiments.predict`` only. Poses are float arrays
``(I, J, 2)`` per frame: I instruments, J joints, (x, y) in frame pixels, NaN for a joint that
was not found.

- ``assign_tracks``: a track id per instrument per frame. Each frame's instruments are matched
  to the previous frame's by the Hungarian algorithm on their mean joint distance (over the
  joints found in both); an instrument left unmatched starts a new track.
- ``smooth_tracks``: each joint's (x, y) replaced by the median over a centred window of
  frames of its track's positions.
"""
from __future__ import annotations

import warnings

import numpy as np
from scipy import optimize

_NO_MATCH = 1e12  # a cost the assignment never prefers: instruments without a shared joint


def _check_poses(frames: list[np.ndarray]) -> list[np.ndarray]:
    """``frames`` as float64 arrays ``(I_t, J, 2)`` with one J; ValueError otherwise."""
    arrays = [np.asarray(f, dtype=np.float64).reshape(-1, *np.shape(f)[1:]) for f in frames]
    joints = {a.shape[1:] for a in arrays if a.size}
    if any(a.ndim != 3 or a.shape[2:] != (2,) for a in arrays if a.size) or len(joints) > 1:
        raise ValueError(f"poses must be (instruments, joints, 2) arrays with one joint count, "
                         f"got shapes {sorted({a.shape for a in arrays})}")
    return arrays


def mean_joint_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(len(a), len(b))`` mean Euclidean distance in pixels between instruments of
    ``a (n, J, 2)`` and ``b (m, J, 2)`` over the joints found in both; NaN for a pair without
    such a joint."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)  # (n, m, J), NaN where either is missing
    found = ~np.isnan(d)
    with np.errstate(invalid="ignore"):
        return np.where(found.any(-1), np.nansum(d, -1) / np.maximum(found.sum(-1), 1), np.nan)


def assign_tracks(frames: list[np.ndarray], max_distance: float | None = None
                  ) -> list[np.ndarray]:
    """Track ids of every frame's instruments.

    Args:
      frames: per frame a float array ``(I_t, J, 2)`` of its instruments in frame pixels, NaN
        for a missing joint (``I_t`` may be 0).
      max_distance: if given, a pair further apart than this (mean joint distance, pixels) is
        never matched.
    Returns:
      Per frame an int64 array ``(I_t,)``: the track id of each instrument. Frame t's
      instruments are matched one-to-one to frame t-1's by the Hungarian algorithm on
      ``mean_joint_distance`` (pairs without a shared joint are not matched) and take their
      ids; the others get new ids, numbered from 0 in order of first appearance.
    """
    poses = _check_poses(frames)
    ids, previous, previous_ids, next_id = [], np.zeros((0, 1, 2)), np.zeros(0, np.int64), 0
    for current in poses:
        track = np.full(len(current), -1, dtype=np.int64)
        if len(current) and len(previous):
            d = mean_joint_distance(previous, current)
            with np.errstate(invalid="ignore"):
                allowed = ~np.isnan(d) & (d <= (np.inf if max_distance is None
                                                else max_distance))
            rows, cols = optimize.linear_sum_assignment(np.where(allowed, d, _NO_MATCH))
            keep = allowed[rows, cols]
            track[cols[keep]] = previous_ids[rows[keep]]
        for i in np.flatnonzero(track < 0):
            track[i], next_id = next_id, next_id + 1
        ids.append(track)
        previous, previous_ids = current, track
    return ids


def smooth_tracks(frames: list[np.ndarray], track_ids: list[np.ndarray], window: int
                  ) -> list[np.ndarray]:
    """Median-filtered poses: the same shapes as ``frames``.

    Each found joint of instrument i in frame t becomes the median, per coordinate, of the
    positions of that joint of track ``track_ids[t][i]`` in frames ``t - window // 2`` to
    ``t + window // 2`` (NaN and absent frames ignored; the window is cut at the video's ends).
    A joint missing in frame t stays missing. ``window`` is an odd number of frames >= 1
    (1 returns the poses unchanged); ValueError otherwise, or when ``track_ids`` does not match
    ``frames``.
    """
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) \
            or window < 1 or window % 2 == 0:
        raise ValueError(f"the smoothing window must be an odd number of frames >= 1, "
                         f"got {window!r}")
    poses = _check_poses(frames)
    if len(track_ids) != len(poses) or any(
            np.shape(t) != (len(p),) for t, p in zip(track_ids, poses)):
        raise ValueError("track_ids must hold one id per instrument of every frame")
    joints = next((p.shape[1] for p in poses if p.size), 0)
    smoothed = [p.copy() for p in poses]
    for track in np.unique(np.concatenate([np.asarray(t) for t in track_ids] or [[]])):
        series = np.full((len(poses), joints, 2), np.nan)
        where = [(t, int(np.flatnonzero(ids == track)[0])) for t, ids in enumerate(track_ids)
                 if np.any(ids == track)]
        for t, i in where:
            series[t] = poses[t][i]
        medians = _sliding_nanmedian(series, window)
        for t, i in where:
            found = ~np.isnan(poses[t][i])
            smoothed[t][i][found] = medians[t][found]
    return smoothed


def _sliding_nanmedian(series: np.ndarray, window: int) -> np.ndarray:
    """``series (T, ...)`` -> the NaN-ignoring median over frames ``t - window // 2 ..
    t + window // 2`` for each t (NaN where the window holds no value)."""
    half = window // 2
    padded = np.pad(series, [(half, half)] + [(0, 0)] * (series.ndim - 1),
                    constant_values=np.nan)
    views = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows give NaN
        return np.nanmedian(views, axis=-1)

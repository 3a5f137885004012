"""Evaluation: output maps of a test split -> parsed instruments -> metrics and a TV report.

``evaluate`` consumes batches of raw output maps (from a network, or the rendered ground-truth
maps in oracle mode; ``ssl_pose.predictor.Predictor`` makes them) in record order,
post-processes every frame (``parse_maps``), and returns an
``EvaluationResult`` holding the per-group metrics under one rule, the map MSE of Tables 4 and
7, and one ``FrameResult`` per frame (parsed instruments in original-frame pixels, TV and the
frame's error) for the predictions file and the TV report.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, Iterable

import numpy as np
from scipy import optimize

from ssl_pose import config, confidence, metrics
from ssl_pose.postprocess import PostprocessSettings, parse_frame
from ssl_pose.data.records import FrameRecord


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """How a split is evaluated.

    Attributes:
      rule: metric rule, one of ``ssl_pose.metrics.RULES``.
      postprocess: post-processing settings, stated for the dataset's own paper input; moved
        to the evaluated resolution by ``scaled_postprocess`` (its TV band always).
      scale_postprocess_sizes: also scale the blur kernels and NMS window (pixels of the maps)
        there, for networks run at another resolution than the paper's.
      tv_boost: gate the high-boost of the connection maps by the output's TV (the paper's
        modified post-processing of Table 6); False parses without it (Table 5).
    """

    rule: str = "paper"
    postprocess: PostprocessSettings = PostprocessSettings()
    scale_postprocess_sizes: bool = True
    tv_boost: bool = True


@dataclasses.dataclass(frozen=True, eq=False)
class ParsedFrame:
    """The parse of one frame's output maps (``parse_maps``).

    ``instruments``: float64 ``(n, J, 2)`` (x, y) original-frame pixels, NaN for joints not
    found, best first; ``scores``: ``(n,)``; ``limb_pairs``: the multi parse's
    ``MultiParse.limb_pairs_xy`` (the ``original`` metric rule's fallback), None for the
    single parse; ``nonfinite``: the maps held NaN or Inf (a diverged or overflowing
    network), so nothing was parsed and ``instruments`` is empty.
    """

    instruments: np.ndarray
    scores: np.ndarray
    limb_pairs: list | None
    nonfinite: bool = False


def parse_maps(maps: np.ndarray, tv: float, spec: config.DatasetSpec,
               post: PostprocessSettings, tv_boost: bool, input_size,
               window=None, frame_size=None) -> ParsedFrame:
    """Parses one frame's raw ``(H, W, C)`` output maps at ``input_size`` into frame pixels.

    ``post``: the settings at ``input_size`` (``scaled_postprocess``); ``tv``: the maps' total
    variation, which gates the connection-map high-boost when ``tv_boost`` (the multi parse
    only); ``window``: the (x0, y0, x1, y1) frame-pixel crop the maps cover, None for the
    whole frame; ``frame_size``: (height, width) of that whole frame, None for the dataset's
    (``spec.frame_size``). Maps holding NaN or Inf give an empty parse marked ``nonfinite``
    (the caller counts it) instead of an error, so one such frame never ends a long run.
    """
    if not np.isfinite(maps).all():
        return ParsedFrame(np.zeros((0, spec.num_joints, 2)), np.zeros(0), None, nonfinite=True)
    frame_size, offset = frame_size or spec.frame_size, np.zeros(2)
    if window is not None:
        x0, y0, x1, y1 = window
        frame_size, offset = (y1 - y0, x1 - x0), np.array([x0, y0], np.float64)
    instruments, pairs = parse_frame(maps, float(tv) if tv_boost else None, spec, post,
                                     input_size, frame_size)
    keypoints = (np.stack([x.keypoints for x in instruments]) + offset if instruments
                 else np.zeros((0, spec.num_joints, 2)))
    return ParsedFrame(keypoints, np.array([x.score for x in instruments]), pairs)


@dataclasses.dataclass(frozen=True, eq=False)
class FrameResult:
    """One evaluated frame."""

    record: FrameRecord
    instruments: np.ndarray  # (n_pred, J, 2) frame px, NaN missing
    scores: np.ndarray  # (n_pred,)
    tv: float
    error_px: float  # mean distance of the frame's matched joints (NaN if none matched)
    missed: int  # annotated joints with no prediction of their type


@dataclasses.dataclass(frozen=True, eq=False)
class EvaluationResult:
    """Metrics of a split: ``groups[name]`` is ``metrics.summarize`` of that sequence group;
    ``postprocess`` the settings the frames were parsed with (after ``scaled_postprocess``);
    ``shared_joints`` the sum of ``shared_joints`` over the frames; ``skipped`` the frames
    not evaluated (unreadable, or not in any batch); ``nonfinite`` the evaluated frames whose
    maps held NaN or Inf, parsed as no detection (their labels count as misses, their maps
    enter the map MSE, which is then not finite)."""

    rule: str
    groups: dict
    map_mse: float
    frames: list
    skipped: int
    postprocess: PostprocessSettings
    shared_joints: int
    nonfinite: int = 0


def postprocess_for_joints(settings: PostprocessSettings,
                           spec: config.DatasetSpec) -> PostprocessSettings:
    """``settings`` with one NMS base threshold per joint of ``spec``.

    The base thresholds are stated per joint of the full EndoVis layout (``ENDOVIS_SPEC``); a
    spec of some EndoVis joints only (``--joints``) gets the values of the joints it keeps.
    Settings that hold one value per joint of ``spec`` already are returned unchanged.
    """
    base, full = settings.nms_base_thresholds, config.ENDOVIS_SPEC.joint_names
    if len(base) == spec.num_joints or spec.name != config.ENDOVIS_SPEC.name \
            or len(base) != len(full):
        return settings
    return dataclasses.replace(
        settings, nms_base_thresholds=tuple(base[full.index(n)] for n in spec.joint_names))


def scaled_postprocess(settings: PostprocessSettings, spec: config.DatasetSpec, input_size,
                       scale_sizes: bool, crops: bool = False) -> PostprocessSettings:
    """``settings`` moved from the outputs they are stated for to ``input_size`` outputs, with
    the base thresholds of ``spec``'s joints (``postprocess_for_joints``).

    The paper states the kernel sizes, the NMS window and the TV band for each dataset's own
    paper input (``confidence.paper_output_size``: EndoVis 256 x 320, RMIT 288 x 384, Table 2's
    128 x 128 crops with ``crops``), so at that size ``settings`` are returned unchanged. At
    another size the TV band follows ``confidence.scale_tv_threshold`` from that size, and with
    ``scale_sizes`` every blur kernel and the NMS window are multiplied by the same factor,
    ``sqrt(input area / paper area)``, then rounded to the nearest integer (halves up): a kernel
    size that is even becomes the next odd one, the window is at least 2.
    """
    settings = postprocess_for_joints(settings, spec)
    reference = confidence.paper_output_size(spec, crops)
    size = tuple(int(v) for v in input_size)
    if size == reference:
        return settings
    band = tuple(confidence.scale_tv_threshold(t, from_size=reference, to_size=size)
                 for t in settings.tv_boost_band)
    changes = {"tv_boost_band": band}
    if scale_sizes:
        ratio = math.sqrt(size[0] * size[1] / (reference[0] * reference[1]))
        odd = lambda k: math.floor(k * ratio + 0.5) // 2 * 2 + 1  # noqa: E731
        changes.update(single_blur_ksize=odd(settings.single_blur_ksize),
                       multi_blur_ksize=odd(settings.multi_blur_ksize),
                       boost_blur_ksize=odd(settings.boost_blur_ksize),
                       nms_window=max(2, math.floor(settings.nms_window * ratio + 0.5)))
    return dataclasses.replace(settings, **changes)


def shared_joints(instruments: np.ndarray) -> int:
    """Joints that two or more of a frame's ``(n, J, 2)`` instruments hold at one position:
    per joint type, the found positions minus the distinct ones (0 when no joint is shared)."""
    count = 0
    for j in range(instruments.shape[1] if instruments.ndim == 3 else 0):
        found = instruments[:, j][~np.isnan(instruments[:, j]).any(axis=1)]
        count += len(found) - len(np.unique(found, axis=0))
    return count


def frame_error(prediction: np.ndarray, ground_truth: np.ndarray) -> tuple[float, int]:
    """(mean matched distance in frame px, number of annotated joints without a prediction).

    Per joint type, annotated joints are matched to predicted ones by the Hungarian algorithm
    (as the paper's metric, without its threshold); the error is the mean over all matches.
    """
    distances, missed = [], 0
    for j in range(ground_truth.shape[1]):
        g = ground_truth[:, j][~np.isnan(ground_truth[:, j]).any(axis=1)]
        p = prediction[:, j][~np.isnan(prediction[:, j]).any(axis=1)] if len(prediction) else []
        if not len(g):
            continue
        if not len(p):
            missed += len(g)
            continue
        d = np.linalg.norm(g[:, None] - p[None], axis=-1)
        rows, cols = optimize.linear_sum_assignment(d ** 2)
        distances.extend(d[rows, cols])
        missed += len(g) - len(rows)
    return (float(np.mean(distances)) if distances else float("nan")), missed


def evaluate(batches: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
             records: list[FrameRecord], spec: config.DatasetSpec, input_size,
             settings: EvalSettings = EvalSettings(),
             on_batch: Callable[[int], None] | None = None,
             windows: np.ndarray | None = None) -> EvaluationResult:
    """Evaluate batches of output maps against the records' labels.

    Args:
      batches: iterable of ``(index (B,), maps (B, H, W, C), targets (B, H, W, C) or None)``
        numpy arrays: ``records[index[i]]`` is the frame of ``maps[i]``; maps at
        ``input_size``, raw network output (or oracle maps).
      records: the evaluated (labelled) frames. A record that no batch covers (a frame the
        pipeline skipped: ``pipeline.FrameTable.evaluated_records`` lists those after the
        table's rows) counts as skipped, and its labels as misses.
      spec: the dataset spec.
      input_size: (height, width) of the maps.
      settings: EvalSettings.
      on_batch: called with the batch size after each batch (progress).
      windows: ``(len(records), 4)`` crop windows (x0, y0, x1, y1) in frame pixels when the
        maps are of bounding-box crops (``pipeline.CropSettings``, Table 2): predictions are
        mapped through the crop's own scale and offset back to original-frame pixels, and the
        post-processing is scaled from the crops' paper size.
    """
    if settings.rule not in metrics.RULES:
        raise ValueError(f"unknown metric rule {settings.rule!r}; expected one of {metrics.RULES}")
    post = scaled_postprocess(settings.postprocess, spec, input_size,
                              settings.scale_postprocess_sizes, crops=windows is not None)
    by_index: dict[int, FrameResult] = {}
    fallbacks: dict[int, list] = {}
    sq_sum, mse_frames, nonfinite = 0.0, 0, 0
    for index, maps, target_maps in batches:
        tvs = confidence.total_variation_np(maps)
        for i, row in enumerate(np.asarray(index)):
            record = records[int(row)]
            window = None if windows is None else windows[int(row)]
            parsed = parse_maps(maps[i], tvs[i], spec, post, settings.tv_boost, input_size, window)
            nonfinite += parsed.nonfinite
            if parsed.limb_pairs is not None:
                fallbacks[int(row)] = parsed.limb_pairs
            error, missed = frame_error(parsed.instruments, record.keypoints)
            by_index[int(row)] = FrameResult(record, parsed.instruments, parsed.scores,
                                             float(tvs[i]), error, missed)
        if target_maps is not None:
            sq_sum += float(metrics.frame_map_mse(maps, target_maps).sum())
            mse_frames += len(maps)
        if on_batch is not None:
            on_batch(len(maps))
    frames = [by_index[i] for i in sorted(by_index)]
    covered = set(by_index)
    empty = np.zeros((0, spec.num_joints, 2))
    preds = [by_index[i].instruments if i in covered else empty for i in range(len(records))]
    gts = [r.keypoints for r in records]
    seqs = [r.sequence for r in records]
    fb = None
    if settings.rule == "original":
        fb = [fallbacks.get(i, [np.zeros((0, 2, 2))] * spec.num_limbs) for i in range(len(records))]
    counts = metrics.evaluate_groups(preds, gts, seqs, spec, settings.rule, fb)
    groups = {name: metrics.summarize(c, spec) for name, c in counts.items()
              if any(s in metrics.sequence_groups(spec)[name] for s in seqs)}
    skipped = len(records) - len(covered)
    mse = sq_sum / mse_frames if mse_frames else float("nan")
    shared = sum(shared_joints(f.instruments) for f in frames)
    return EvaluationResult(settings.rule, groups, mse, frames, skipped, post, shared,
                            nonfinite)


def tv_report(frames: list[FrameResult], bins: int = 4) -> list[dict]:
    """Mean frame error and miss count per TV quantile bin, lowest TV first.

    The paper's claim is that low TV means low confidence: the error should fall (and misses
    drop) from the first bin to the last. Frames whose TV is not finite (non-finite maps,
    ``EvaluationResult.nonfinite``) have no place among the quantiles and are left out.
    """
    frames = [f for f in frames if np.isfinite(f.tv)]
    if not frames:
        return []
    tv = np.array([f.tv for f in frames])
    edges = np.quantile(tv, np.linspace(0, 1, bins + 1))
    which = np.clip(np.searchsorted(edges, tv, side="right") - 1, 0, bins - 1)
    rows = []
    for b in range(bins):
        members = [f for f, w in zip(frames, which) if w == b]
        errors = np.array([f.error_px for f in members], dtype=np.float64)
        rows.append({
            "bin": b + 1, "tv_low": float(edges[b]), "tv_high": float(edges[b + 1]),
            "frames": len(members),
            "mean_error_px": (float(np.nanmean(errors)) if np.isfinite(errors).any()
                              else float("nan")),
            "missed_joints": int(sum(f.missed for f in members)),
        })
    return rows

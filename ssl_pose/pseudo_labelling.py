"""Pseudo-label generation (Yalniz et al. 2019 style, docs/method.md section 6).

A supervised model (a ``Predictor``) predicts every unlabelled training frame; a prediction (all
its raw output maps) is kept as a soft target when its total variation (TV, low = flat maps =
low confidence, ``ssl_pose.confidence``) passes the confidence rule. ``write_pseudo_labels``
writes the kept maps and their index to a folder in the format of ``ssl_pose.data.pseudo_labels``
(data/README.md, "Pseudo-label folders"), which the training pipeline's "pseudo" stream reads
(``ssl_pose.training.pseudo_label``, the loss side). It writes into a sibling folder and puts it
in place when complete, so an interrupted run leaves the earlier folder (if any) as it was.

Confidence rules (:class:`ConfidenceRule`), thresholds stated for the dataset's own paper output
size (``confidence.paper_output_size``: EndoVis 256 x 320, RMIT 288 x 384):

- ``paper`` (default): TV > 1000 for multi-instrument frames, TV > 400 for single-instrument
  ones. An unlabelled frame's instrument count is unknown, so it is taken from the
  post-processing parse of the prediction itself (the Predictor's, whose TV gates the
  connection-map high-boost): two or more parsed instruments = multi (EndoVis); fewer, and
  every RMIT frame (one instrument by the single-instrument parse), = single. With the
  paper's parse a lone joint peak is no instrument.
- ``original``: the original code's ``TV > 1000 or 400 < TV < 700``, without a count.

At another output size every threshold is moved with ``confidence.scale_tv_threshold`` (TV of a
fixed-shape peak is linear in the image scale): e.g. EndoVis's 1000 at 256 x 320 is 125 at
32 x 40.
"""
from __future__ import annotations

import dataclasses
import os
import shutil
from typing import Callable

import numpy as np

from ssl_pose import config, confidence
from ssl_pose.data import pipeline, pseudo_labels
from ssl_pose.data.sources import DataSource
from ssl_pose.folders import partial_folder, remove_dead_leftovers, replace_folder
from ssl_pose.postprocess import parses_multi
from ssl_pose.predictor import Predictor

RULES = ("paper", "original")


@dataclasses.dataclass(frozen=True)
class ConfidenceRule:
    """Which predictions become pseudo labels (module docstring); thresholds at
    ``reference_size`` (height, width) outputs: the dataset's paper output size
    (``confidence.paper_output_size``), EndoVis's 256 x 320 unless given."""

    rule: str = "paper"
    multi_threshold: float = 1000.0
    single_threshold: float = 400.0
    band: tuple[float, float] = (400.0, 700.0)
    reference_size: tuple[int, int] = config.ENDOVIS_SPEC.input_size

    def __post_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"unknown confidence rule {self.rule!r}; expected one of {RULES}")
        if not self.band[0] < self.band[1]:
            raise ValueError(f"the TV band must be (low, high) with low < high, got {self.band}")

    def scaled(self, output_size) -> "ConfidenceRule":
        """The same rule with every threshold moved to ``output_size`` (height, width)."""
        scale = lambda t: confidence.scale_tv_threshold(  # noqa: E731
            t, from_size=tuple(self.reference_size), to_size=tuple(output_size))
        return ConfidenceRule(self.rule, scale(self.multi_threshold),
                              scale(self.single_threshold),
                              (scale(self.band[0]), scale(self.band[1])), tuple(output_size))

    def is_confident(self, tv: float, n_instruments: int) -> bool:
        """Whether a prediction of total variation ``tv`` with ``n_instruments`` parsed
        instruments is kept (thresholds as stored: call :meth:`scaled` first)."""
        if self.rule == "original":
            return tv > self.multi_threshold or self.band[0] < tv < self.band[1]
        threshold = self.multi_threshold if n_instruments >= 2 else self.single_threshold
        return tv > threshold


@dataclasses.dataclass(frozen=True)
class PseudoLabelling:
    """What ``write_pseudo_labels`` did: ``kept`` the PseudoLabel of each kept frame (table
    order), ``tv`` the TV of every predicted frame (table order), ``index`` the path of the
    written pseudo_labels.json."""

    kept: list
    tv: list
    index: str


class NoConfidentFrames(ValueError):
    """No predicted frame passed the confidence rule, so no pseudo-label folder was written."""


def distribution(values) -> str:
    """``n, min / 25% / median / 75% / max`` of the values (``n=0`` when empty)."""
    values = np.asarray(values, np.float64)
    if not len(values):
        return "n=0"
    q = np.percentile(values, [0, 25, 50, 75, 100])
    return f"n={len(values)}, min {q[0]:.1f} / 25% {q[1]:.1f} / median {q[2]:.1f} / " \
           f"75% {q[3]:.1f} / max {q[4]:.1f}"


def check_output_folder(folder: str) -> None:
    """ValueError unless ``folder`` is absent, empty or a pseudo-label folder (its index): the
    writer replaces it whole, and must not remove files it did not write."""
    if os.path.isdir(folder) and os.listdir(folder) and not os.path.isfile(
            os.path.join(folder, pseudo_labels.INDEX_NAME)):
        raise ValueError(f"{folder} holds files but no {pseudo_labels.INDEX_NAME}: not a "
                         "pseudo-label folder, so it is not replaced; name another --output "
                         "(data/README.md, 'Pseudo-label folders')")
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise ValueError(f"{folder} is a file, not a folder")


def write_pseudo_labels(predictor: Predictor, table: pipeline.FrameTable, rule: ConfidenceRule,
                        folder: str, source: DataSource,
                        on_batch: Callable[[int, int], None] | None = None) -> PseudoLabelling:
    """Predicts ``table``'s frames and writes the confident ones to the pseudo-label ``folder``.

    ``rule``: thresholds at its ``reference_size``, moved to the predictor's input size here;
    the instrument count of the ``paper`` rule is the number of instruments the predictor
    parses. Every kept frame's maps (float16, at the input size) go to
    ``pseudo_labels.map_file_name``; the index records the rule, both threshold sets, the
    checkpoint (``predictor.checkpoint``) and ``source``. ``on_batch(frames, kept)`` is called
    after each batch with its size and the frames kept so far (progress).

    The folder is written as ``ssl_pose.folders.partial_folder(folder)`` and renamed to
    ``folder`` when complete, replacing an earlier pseudo-label folder there
    (``check_output_folder`` first); what a killed earlier writer left beside ``folder`` is
    removed first (``folders.remove_dead_leftovers``) and named on stdout.
    NoConfidentFrames, with nothing written, when no frame is confident: the TV distribution
    and the thresholds at this size name why.
    """
    folder = os.path.abspath(folder)
    check_output_folder(folder)
    for path in remove_dead_leftovers(folder):
        print(f"removed {path}, left by a pseudo-labelling run that was killed")
    partial = partial_folder(folder)
    try:
        result = _write(predictor, table, rule, partial, source, on_batch)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if not result.kept:
        shutil.rmtree(partial, ignore_errors=True)
        scaled = rule.scaled(predictor.input_size)
        raise NoConfidentFrames(
            f"no frame passed the confidence rule '{rule.rule}' (kept 0 of {len(result.tv)}), "
            f"so nothing was written to {folder}; TV of the frames: {distribution(result.tv)}; "
            f"thresholds at {predictor.input_size[0]}x{predictor.input_size[1]}: multi "
            f"{scaled.multi_threshold:.1f}, single {scaled.single_threshold:.1f}, band "
            f"{scaled.band[0]:.1f}..{scaled.band[1]:.1f} (--multi_threshold, "
            f"--single_threshold, --band_low, --band_high are given at the paper size)")
    replace_folder(partial, folder)
    return PseudoLabelling(result.kept, result.tv,
                           os.path.join(folder, os.path.basename(result.index)))


def _write(predictor, table, rule, folder, source, on_batch) -> PseudoLabelling:
    """``write_pseudo_labels``' work, into ``folder`` as it is."""
    scaled = rule.scaled(predictor.input_size)
    spec = predictor.spec
    os.makedirs(folder, exist_ok=True)
    kept, all_tv = [], []
    for index, prediction in predictor.predictions(table):
        for row, maps, tv, parsed in zip(index, prediction.maps, prediction.tv,
                                         prediction.frames):
            all_tv.append(float(tv))
            if not scaled.is_confident(float(tv), len(parsed.instruments)):
                continue
            record = table.records[int(row)]
            name = pseudo_labels.map_file_name(record.split, record.sequence, record.frame_index)
            path = os.path.join(folder, name)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "wb") as f:
                f.write(pseudo_labels.encode_maps(maps))
            kept.append(pseudo_labels.PseudoLabel(
                spec.name, record.split, record.sequence, record.frame_index,
                record.image_path, float(tv), name))
        if on_batch is not None:
            on_batch(len(prediction.maps), len(kept))
    settings = {
        "checkpoint": predictor.checkpoint, "rule": rule.rule,
        "reference_size": list(rule.reference_size),
        "thresholds": {"multi": rule.multi_threshold, "single": rule.single_threshold,
                       "band": list(rule.band)},
        "scaled_thresholds": {"multi": scaled.multi_threshold,
                              "single": scaled.single_threshold, "band": list(scaled.band)},
        "instrument_count": (f"post-processing parse '{predictor.settings.postprocess.parse}'"
                             if parses_multi(spec) else "single-instrument dataset"),
        "data": source.description, "synthetic": source.synthetic,
        "frames_predicted": len(all_tv), "frames_kept": len(kept),
    }
    size = predictor.input_size
    path = pseudo_labels.write_index(folder, kept, (size[0], size[1], spec.num_maps), size,
                                     settings)
    return PseudoLabelling(kept, all_tv, path)

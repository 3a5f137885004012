"""Pseudo-labelling (Yalniz et al. 2019 style, docs/method.md section 6): confidence rule and loss.

The method: train the supervised model; predict every unlabelled training frame; keep the
prediction (all raw output maps) as a soft target when its total variation (TV, low = flat maps
= low confidence, ``ssl_pose.confidence``) passes the confidence rule; train from scratch on
batches of ``int(0.8 * batch)`` labelled + the rest pseudo-labelled samples, every sample
supervised. ``experiments.pseudo_label`` does the prediction and writes the folder
(``ssl_pose.data.pseudo_labels``); the input pipeline's "pseudo" stream reads it.

Confidence rules (:class:`ConfidenceRule`), thresholds stated for the dataset's own paper output
size (``confidence.paper_output_size``: EndoVis 256 x 320, RMIT 288 x 384):

- ``paper`` (default): TV > 1000 for multi-instrument frames, TV > 400 for single-instrument
  ones. An unlabelled frame's instrument count is unknown, so it is taken from the
  post-processing parse of the prediction itself: two or more parsed instruments = multi
  (EndoVis); fewer, and every RMIT frame, = single.
- ``original``: the original code's ``TV > 1000 or 400 < TV < 700``, without a count.

At another output size every threshold is moved with ``confidence.scale_tv_threshold`` (TV of a
fixed-shape peak is linear in the image scale): e.g. EndoVis's 1000 at 256 x 320 is 125 at
32 x 40.

The loss side: the pipeline marks labelled and pseudo-labelled samples ``label_mask = 1``, so
the loss is the supervised masked MSE over every sample of the batch. With
``pseudo_label.zero_unlabelled_targets`` (the original code's behaviour), the pipeline instead
feeds every unlabelled frame with zero targets, also with ``label_mask = 1``. Pseudo targets
and zero targets get the training label noise as labelled targets do (one per-sample offset
``U(-label_noise, label_noise)`` on every pixel, ``ssl_pose.data.pipeline``), as the original's
zero targets did: the zero targets are therefore not exactly zero.
"""
from __future__ import annotations

import dataclasses

from ssl_pose import config, confidence
from ssl_pose.training import methods
from ssl_pose.training.supervised import SupervisedTask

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


class PseudoLabelTask(SupervisedTask):
    """Supervised loss over every ``label_mask = 1`` sample: labelled and pseudo-labelled."""

    method = methods.get(methods.PSEUDO_LABEL)

"""Pseudo-labelling (Yalniz et al. 2019 style, REFERENCE.md section 6): the loss side.

The data side does the work: the input pipeline mixes ``int(0.8 * batch)`` labelled samples with
pseudo-labelled ones, whose targets are the kept soft predictions of a supervised model (see
``ssl_pose.data.pseudo_labels`` and ``experiments.pseudo_label``), and marks every one of them
``label_mask = 1``. So the loss is the supervised masked MSE, now over every sample of the batch.

With ``pseudo_label.zero_unlabelled_targets`` (the original code's behaviour), the pipeline
instead feeds all unlabelled frames with all-zero targets, also with ``label_mask = 1``.
"""
from __future__ import annotations

from ssl_pose.training.supervised import SupervisedTask


class PseudoLabelTask(SupervisedTask):
    """Supervised loss over every ``label_mask = 1`` sample: labelled and pseudo-labelled."""

    name = "pseudo_label"

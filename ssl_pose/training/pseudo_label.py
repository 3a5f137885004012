"""Pseudo-labelling (Yalniz et al. 2019 style, docs/method.md section 6): the loss.

The method: train the supervised model; predict every unlabelled training frame; keep the
prediction (all raw output maps) as a soft target when its total variation passes the
confidence rule (``ssl_pose.pseudo_labelling``, which writes the folder that
``ssl_pose.data.pseudo_labels`` describes; ``experiments.pseudo_label`` runs it); train from
scratch on batches of ``int(0.8 * batch)`` labelled + the rest pseudo-labelled samples, every
sample supervised. The input pipeline's "pseudo" stream reads the folder.

The loss side: the pipeline marks labelled and pseudo-labelled samples ``label_mask = 1``, so
the loss is the supervised masked MSE over every sample of the batch. With
``pseudo_label.zero_unlabelled_targets`` (the original code's behaviour), the pipeline instead
feeds every unlabelled frame with zero targets, also with ``label_mask = 1``. Pseudo targets
and zero targets get the training label noise as labelled targets do (one per-sample offset
``U(-label_noise, label_noise)`` on every pixel, ``ssl_pose.data.pipeline``), as the original's
zero targets did: the zero targets are therefore not exactly zero.
"""
from __future__ import annotations

from ssl_pose.training import methods
from ssl_pose.training.supervised import SupervisedTask


class PseudoLabelTask(SupervisedTask):
    """Supervised loss over every ``label_mask = 1`` sample: labelled and pseudo-labelled."""

    method = methods.get(methods.PSEUDO_LABEL)

"""Supervised training: the masked MSE over labelled samples (docs/method.md section 6)."""
from __future__ import annotations

import tensorflow as tf

from ssl_pose.training import methods
from ssl_pose.training.task import TOTAL, Task


class SupervisedTask(Task):
    """Loss = mean over labelled samples (``label_mask = 1``) of each sample's MSE between the
    output maps and the (noisy) targets, times ``loop.loss_scale_factor``."""

    method = methods.get(methods.SUPERVISED)

    def compute_losses(self, model, batch, step, seed):
        predictions = tf.cast(model(batch["image"], training=True), tf.float32)
        supervised = self.supervised_loss(predictions, batch)
        return {"supervised": supervised, TOTAL: supervised}, predictions

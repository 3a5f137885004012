"""The method interface: one training loop, four methods that differ only in their loss.

In the spirit of TF Model Garden's ``Task``: a :class:`Task` builds whatever state its method
needs besides the student model (mean teacher's teacher), computes the loss terms of one
replica's batch, and performs any update that follows the optimizer step (the teacher's EMA).
The loop (``ssl_pose.training.loop``) owns everything else: optimizer, gradient tape, RLReLU
slope, distribution, checkpoints, summaries.

Distribution contract: ``compute_losses`` runs inside ``strategy.run`` on one replica's share of
the global batch. Every returned term is that replica's *contribution* to the global value,
normalised by global counts (``global_sum`` all-reduces over replicas), so summing the terms over
replicas gives the loss of the whole global batch and the all-reduced (summed) gradients are the
gradients of that loss: a mirrored run follows the single-device run with the same global batch.

Batches are dicts ``{"image": (B, H, W, 3) float32 in [-1, 1], "targets": (B, H, W, C) float32,
"label_mask": (B,) float32}``, ``label_mask`` 1 for supervised (labelled or pseudo-labelled)
samples, 0 for unlabelled ones (whose targets are zeros and unused).
"""
from __future__ import annotations

import tensorflow as tf

from ssl_pose.training.methods import Method
from ssl_pose.training.settings import TrainSettings

TOTAL = "total"


def global_sum(value: tf.Tensor) -> tf.Tensor:
    """Sum of ``value`` over all replicas in sync (identity without a distribution strategy)."""
    return tf.distribute.get_replica_context().all_reduce(tf.distribute.ReduceOp.SUM, value)


def per_sample_mse(a: tf.Tensor, b: tf.Tensor) -> tf.Tensor:
    """Mean squared difference over H, W, C of each sample: (B, H, W, C) x2 -> (B,) float32."""
    d = tf.cast(a, tf.float32) - tf.cast(b, tf.float32)
    return tf.reduce_mean(tf.square(d), axis=[1, 2, 3])


def masked_mean(values: tf.Tensor, mask: tf.Tensor) -> tf.Tensor:
    """This replica's share of the global ``sum(mask * values) / sum(mask)`` (0 if no mask).

    ``values`` and ``mask`` are (B,); the denominator counts masked samples of all replicas.
    """
    mask = tf.cast(mask, tf.float32)
    return tf.math.divide_no_nan(tf.reduce_sum(values * mask), global_sum(tf.reduce_sum(mask)))


def batch_mean(values: tf.Tensor) -> tf.Tensor:
    """This replica's share of the global mean of the (B,) ``values`` over all samples."""
    count = tf.cast(tf.shape(values)[0], tf.float32)
    return tf.math.divide_no_nan(tf.reduce_sum(values), global_sum(count))


class Task:
    """A training method. Subclasses implement ``compute_losses`` (and may extend the rest).

    Lifecycle (all called by the loop): ``build(model, model_fn)`` once, inside the strategy's
    scope, before the checkpoint is restored; then per step, inside the train step's
    ``tf.function``: ``compute_losses`` (replica context, under the gradient tape), the
    optimizer step, ``after_optimizer_step`` (cross-replica context).

    ``method``: the subclass's registry row (``ssl_pose.training.methods``: name, input
    stream, settings section, whether it uses unlabelled data); None on this base class.
    """

    method: Method | None = None

    def __init__(self, settings: TrainSettings):
        self.settings = settings

    @property
    def method_settings(self):
        """The method's own settings: the ``TrainSettings`` field ``method.settings_section``
        (None for a method without a section)."""
        section = self.method.settings_section
        return None if section is None else getattr(self.settings, section)

    def build(self, model, model_fn) -> None:
        """Create method state. ``model_fn()`` builds a fresh model of the student's architecture
        (default: nothing)."""
        return None

    def checkpoint_items(self) -> dict:
        """Extra trackables (name -> object) for the training checkpoint."""
        return {}

    def slope_models(self, model) -> list:
        """Models whose shared RLReLU slope the loop sets each step (student first)."""
        return [model]

    def supervised_loss(self, predictions, batch) -> tf.Tensor:
        """Masked MSE: mean over ``label_mask = 1`` samples of each sample's MSE, times
        ``loop.loss_scale_factor`` (1.0 = the paper; 1.25 = the original's batch / n_labelled
        for batch 5, docs/method.md section 6)."""
        mse = per_sample_mse(predictions, batch["targets"])
        return self.settings.loop.loss_scale_factor * masked_mean(mse, batch["label_mask"])

    def compute_losses(self, model, batch, step, seed) -> tuple[dict, tf.Tensor]:
        """Loss terms of one replica's batch and the training-mode predictions.

        Args:
          model: the student; call it with ``training=True``.
          batch: the replica's batch dict (module docstring).
          step: int64 scalar, optimizer steps already taken (0 on the first step).
          seed: int32 (2,) seed for stateless random ops of this step and replica.
        Returns:
          (terms, predictions): terms maps names to float32 scalars and includes ``"total"``,
          the loss to minimise; predictions are the float32 (B, H, W, C) output maps.
        """
        raise NotImplementedError

    def scalars(self, step) -> dict:
        """Extra float32 scalars to log for ``step`` (e.g. the ramp-up weight)."""
        return {}

    def after_optimizer_step(self) -> None:
        """Called in cross-replica context after every optimizer step (default: nothing)."""
        return None

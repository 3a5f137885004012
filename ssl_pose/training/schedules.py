"""Ramp-up and learning-rate schedules.

* :func:`sigmoid_rampup` is the consistency weight schedule of Oliver et al. (2018) that the paper
  uses for mean teacher: ``exp(-5 (1 - t/T)^2)`` for ``t < T``, then 1.
* :func:`learning_rate_schedule` builds the optimizer's learning rate from OptimizerSettings:
  constant by default (the paper), optional cosine or step decay and linear warm-up.
"""
from __future__ import annotations

import keras
import tensorflow as tf

from ssl_pose.training.settings import OptimizerSettings


def sigmoid_rampup(step, rampup_steps: int) -> tf.Tensor:
    """``exp(-5 (1 - t/T)^2)`` clipped to 1 for ``t >= T`` (float32 scalar; T <= 0 gives 1).

    ``step`` (scalar, any numeric dtype) is the number of optimizer steps already taken, so the
    first step has weight ``exp(-5)``.
    """
    if rampup_steps <= 0:
        return tf.constant(1.0, tf.float32)
    t = tf.minimum(tf.cast(step, tf.float32), float(rampup_steps)) / float(rampup_steps)
    return tf.exp(-5.0 * tf.square(1.0 - t))


@keras.saving.register_keras_serializable(package="ssl_pose")
class WarmupDecay(keras.optimizers.schedules.LearningRateSchedule):
    """Linear warm-up over ``warmup_steps`` followed by constant, cosine or step decay.

    lr(s) = base * min(1, (s + 1) / warmup) * decay(s - warmup), with decay 1 (constant),
    ``final + (1 - final) * 0.5 (1 + cos(pi * min(s, D) / D))`` (cosine over D steps) or
    ``rate ** floor(s / D)`` (step). ``s`` is the optimizer's iteration count.
    """

    def __init__(self, base, schedule="constant", decay_steps=1, decay_rate=0.1,
                 final_fraction=0.0, warmup_steps=0):
        self.base = float(base)
        self.schedule = schedule
        self.decay_steps = int(max(decay_steps, 1))
        self.decay_rate = float(decay_rate)
        self.final_fraction = float(final_fraction)
        self.warmup_steps = int(warmup_steps)

    def __call__(self, step):
        s = tf.cast(step, tf.float32)
        warm = tf.constant(1.0)
        if self.warmup_steps > 0:
            warm = tf.minimum(1.0, (s + 1.0) / float(self.warmup_steps))
            s = tf.maximum(s - float(self.warmup_steps), 0.0)
        d = float(self.decay_steps)
        if self.schedule == "cosine":
            cos = 0.5 * (1.0 + tf.cos(tf.constant(3.141592653589793) * tf.minimum(s, d) / d))
            factor = self.final_fraction + (1.0 - self.final_fraction) * cos
        elif self.schedule == "step":
            factor = tf.pow(self.decay_rate, tf.floor(s / d))
        else:
            factor = tf.constant(1.0)
        return self.base * warm * factor

    def get_config(self):
        return {
            "base": self.base, "schedule": self.schedule, "decay_steps": self.decay_steps,
            "decay_rate": self.decay_rate, "final_fraction": self.final_fraction,
            "warmup_steps": self.warmup_steps,
        }


def learning_rate_schedule(settings: OptimizerSettings, iterations: int):
    """A float (constant schedule, no warm-up) or a :class:`WarmupDecay` for ``settings``.

    ``decay_steps=None`` means all ``iterations`` (cosine) or ``iterations // 3`` (step); a
    constant schedule does not use it (:func:`schedule_uses_iterations`).
    """
    if settings.schedule == "constant" and settings.warmup_steps == 0:
        return settings.learning_rate
    decay_steps = settings.decay_steps
    if decay_steps is None:
        decay_steps = iterations if settings.schedule == "cosine" else max(iterations // 3, 1)
    return WarmupDecay(
        settings.learning_rate, settings.schedule, decay_steps, settings.decay_rate,
        settings.final_fraction, settings.warmup_steps,
    )


def schedule_uses_iterations(settings: OptimizerSettings) -> bool:
    """Whether :func:`learning_rate_schedule` of ``settings`` depends on the run's iterations:
    a cosine or step decay without ``decay_steps`` (then derived from the iterations)."""
    return settings.schedule != "constant" and settings.decay_steps is None


def current_learning_rate(optimizer) -> float:
    """The learning rate ``optimizer`` applies at its next step (Python float)."""
    lr = optimizer.learning_rate
    return float(lr.numpy() if hasattr(lr, "numpy") else lr)

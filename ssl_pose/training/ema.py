"""Exponential moving averages of a model's weights (mean teacher, weight averaging).

``shadow <- decay * shadow + (1 - decay) * source`` over every weight of the source model,
trainable and non-trainable (Keras ``model.weights``; random-seed state is not a weight and is
not averaged). The shadow starts as a copy of the source.
"""
from __future__ import annotations

import tensorflow as tf


class WeightEMA:
    """An EMA of ``source.weights`` held in the weights of ``target`` (same architecture).

    ``target`` may be a second model (mean teacher: the teacher *is* the average) or None, in
    which case plain shadow variables are created (weight averaging). Create it inside the
    distribution strategy's scope so the shadow variables are mirrored like the model's.
    """

    def __init__(self, source, decay: float, target=None, name: str = "ema"):
        self.source = source
        self.decay = float(decay)
        self.target = target
        src = source.weights
        if target is not None:
            shadow = target.weights
            if [tuple(v.shape) for v in shadow] != [tuple(v.shape) for v in src]:
                raise ValueError("EMA target model does not have the source model's weights")
            self.shadow = [v.value if hasattr(v, "value") else v for v in shadow]
        else:
            self.shadow = [
                tf.Variable(tf.zeros(v.shape, v.dtype), trainable=False, name=f"{name}_{i}")
                for i, v in enumerate(src)
            ]
        self.copy_from_source()

    def _source(self):
        return [v.value if hasattr(v, "value") else v for v in self.source.weights]

    def copy_from_source(self) -> None:
        """shadow <- source (the start of the average)."""
        for s, v in zip(self.shadow, self._source()):
            s.assign(v)

    def update(self) -> None:
        """One EMA step; call after each optimizer step, in cross-replica context (inside the
        train step's tf.function but outside ``strategy.run``): every replica holds identical
        weights after the all-reduced update, so one assignment updates all copies."""
        d = self.decay
        for s, v in zip(self.shadow, self._source()):
            s.assign(d * s + (1.0 - d) * tf.cast(v, s.dtype))

    def swap(self) -> None:
        """Exchange the source's weights with the shadow's (call twice to undo)."""
        for s, v in zip(self.shadow, self._source()):
            tmp = tf.identity(v)
            v.assign(s)
            s.assign(tmp)

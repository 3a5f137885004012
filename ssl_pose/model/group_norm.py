"""Group normalisation as one XLA-compiled function: the statistics and the normalisation, one
multiply-add per element, fused into a few passes over the activation, in the forward pass and
in its gradient.

``GroupNorm`` is ``keras.layers.GroupNormalization`` (same weights ``gamma`` and ``beta``, same
config, same checkpoint) with its ``call`` replaced; its output equals Keras' to float rounding
(``tests/test_group_norm.py``). Keras' own layer runs a chain of separate TensorFlow kernels,
each of which reads and writes the whole activation, and its gradient more of them; on a CPU
that chain costs more than the convolution before it (README.md, "Speed").

The statistics are Keras': in float32 whatever the input dtype, the mean, then the mean of the
squared deviations from it (two reductions, which XLA fuses; the one-pass ``E[x^2] - E[x]^2``
was no faster and loses precision to a large mean). As in Keras, no gradient flows through the
mean inside the variance, where it is zero.
"""
from __future__ import annotations

import keras
import tensorflow as tf


@tf.function(jit_compile=True, autograph=False, reduce_retracing=True)
def group_norm(x, gamma, beta, groups: int, epsilon: float):
    """Group normalisation of ``x`` (batch, H, W, C) over ``groups`` groups of C / groups channels.

    Each (image, group) is normalised over its H * W * C / groups values with the biased
    variance plus ``epsilon``, then scaled by ``gamma`` and shifted by ``beta`` (both (C,)).
    Returns float32 (batch, H, W, C). ``groups`` must divide C.
    """
    shape = tf.shape(x)
    per_channel = [1, 1, groups, shape[3] // groups]
    grouped = tf.reshape(tf.cast(x, tf.float32), [shape[0], shape[1] * shape[2], *per_channel[2:]])
    mean = tf.reduce_mean(grouped, axis=[1, 3], keepdims=True)
    deviation = grouped - tf.stop_gradient(mean)
    variance = tf.reduce_mean(tf.square(deviation), axis=[1, 3], keepdims=True)
    scale = tf.math.rsqrt(variance + epsilon) * tf.reshape(tf.cast(gamma, tf.float32), per_channel)
    offset = tf.reshape(tf.cast(beta, tf.float32), per_channel) - mean * scale
    return tf.reshape(grouped * scale + offset, shape)


_FIXED = {"axis": -1, "center": True, "scale": True}


class GroupNorm(keras.layers.GroupNormalization):
    """``keras.layers.GroupNormalization`` over the last axis, with scale and offset, computed by
    ``group_norm`` (module docstring). Output dtype: the layer's compute dtype."""

    def __init__(self, groups: int = 32, epsilon: float = 1e-3, **kwargs):
        other = {k: v for k, v in kwargs.items() if k in _FIXED and v != _FIXED[k]}
        if other:
            raise ValueError(f"GroupNorm computes only {_FIXED}, got {other}")
        super().__init__(groups=groups, epsilon=epsilon, **{**kwargs, **_FIXED})

    def call(self, inputs):
        outputs = group_norm(inputs, tf.convert_to_tensor(self.gamma),
                             tf.convert_to_tensor(self.beta), groups=self.groups,
                             epsilon=float(self.epsilon))
        return tf.cast(outputs, self.compute_dtype)

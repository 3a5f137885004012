"""GroupNorm: Keras' group normalisation computed by one XLA function (hand values on a tiny
grid, Keras' layer, a float64 reference, gradients, bfloat16, weights and config)."""
import keras
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.model.group_norm import GroupNorm, group_norm

EPSILON = 1e-6


def reference(x, gamma, beta, groups, epsilon=EPSILON):
    """Group normalisation in float64 numpy, written out from its definition."""
    b, h, w, c = x.shape
    g = x.astype(np.float64).reshape(b, h * w, groups, c // groups)
    mean = g.mean(axis=(1, 3), keepdims=True)
    var = ((g - mean) ** 2).mean(axis=(1, 3), keepdims=True)
    out = (g - mean) / np.sqrt(var + epsilon)
    return out.reshape(x.shape) * gamma + beta


def layer_pair(shape, groups, seed=0):
    """A GroupNorm and a Keras GroupNormalization with the same random gamma and beta."""
    rng = np.random.default_rng(seed)
    gamma = rng.uniform(0.5, 1.5, shape[-1]).astype(np.float32)
    beta = rng.uniform(-0.5, 0.5, shape[-1]).astype(np.float32)
    ours = GroupNorm(groups, epsilon=EPSILON)
    keras_layer = keras.layers.GroupNormalization(groups, epsilon=EPSILON)
    for layer in (ours, keras_layer):
        layer.build(shape)
        layer.gamma.assign(gamma)
        layer.beta.assign(beta)
    return ours, keras_layer, gamma, beta


def test_a_tiny_grid_gives_the_hand_computed_values():
    # Two groups of two channels over two pixels. Group 0 holds -1, 1, 1, -1 (mean 0,
    # variance 1), group 1 holds 2, 2, 4, 4 (mean 3, variance 1): both normalise to +-1.
    x = np.array([[[[-1, 1, 2, 2], [1, -1, 4, 4]]]], np.float32)
    gamma = np.array([1, 2, 3, 1], np.float32)
    beta = np.array([0, 0.5, 0, -1], np.float32)
    unit = 1 / np.sqrt(1 + EPSILON)
    expected = np.array([[[[-unit, 2 * unit + 0.5, -3 * unit, -unit - 1],
                           [unit, -2 * unit + 0.5, 3 * unit, unit - 1]]]])
    out = group_norm(x, gamma, beta, groups=2, epsilon=EPSILON)
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("shape, groups, offset", [((2, 24, 20, 16), 4, 0.5),
                                                   ((1, 64, 80, 64), 32, 0.5),
                                                   ((3, 8, 10, 6), 6, 40.0)])
def test_forward_and_gradients_equal_keras_group_normalization(shape, groups, offset):
    ours, keras_layer, gamma, beta = layer_pair(shape, groups)
    rng = np.random.default_rng(1)
    x = tf.constant((rng.normal(0, 2, shape) + offset).astype(np.float32))
    weights = tf.constant(rng.normal(0, 1, shape).astype(np.float32))

    def forward_and_gradients(layer):
        with tf.GradientTape() as tape:
            tape.watch(x)
            out = layer(x)
            loss = tf.reduce_sum(out * weights)
        return out.numpy(), tape.gradient(loss, [x, layer.gamma, layer.beta])

    (ours_out, ours_grads), (keras_out, keras_grads) = map(forward_and_gradients,
                                                           (ours, keras_layer))
    exact = reference(x.numpy(), gamma, beta, groups)
    assert np.abs(ours_out - exact).max() <= 1e-5
    np.testing.assert_allclose(ours_out, keras_out, rtol=1e-5, atol=1e-5)
    for mine, theirs in zip(ours_grads, keras_grads):
        scale = np.abs(theirs.numpy()).max()
        np.testing.assert_allclose(mine.numpy(), theirs.numpy(), atol=1e-4 * scale)


def test_under_mixed_bfloat16_the_output_is_bfloat16_and_the_statistics_float32():
    shape = (2, 16, 16, 8)
    ours, _, gamma, beta = layer_pair(shape, 4)
    rng = np.random.default_rng(2)
    x = (rng.normal(0, 1, shape) * 3 + 100).astype(np.float32)
    mixed = GroupNorm(4, epsilon=EPSILON, dtype="mixed_bfloat16")
    mixed.build(shape)
    mixed.set_weights(ours.get_weights())
    out = mixed(tf.cast(x, tf.bfloat16))
    assert out.dtype == tf.bfloat16 and mixed.gamma.dtype == "float32"
    # bfloat16 inputs near 100 carry 0.5 steps, about 0.17 of the standard deviation 3.
    exact = reference(tf.cast(tf.cast(x, tf.bfloat16), tf.float32).numpy(), gamma, beta, 4)
    np.testing.assert_allclose(tf.cast(out, tf.float32).numpy(), exact, atol=0.05)


def test_weights_config_and_refusals_are_those_of_keras_group_normalization():
    layer = GroupNorm(4, epsilon=EPSILON, name="down_0.norm1")
    layer.build((None, 8, 8, 16))
    assert [(w.path, tuple(w.shape)) for w in layer.weights] == [
        ("down_0.norm1/gamma", (16,)), ("down_0.norm1/beta", (16,))]
    assert isinstance(layer, keras.layers.GroupNormalization)
    copy = GroupNorm.from_config(layer.get_config())
    assert (copy.groups, copy.epsilon, copy.name) == (4, EPSILON, "down_0.norm1")
    with pytest.raises(ValueError, match="GroupNorm computes only .*axis.*got {'axis': 1}"):
        GroupNorm(4, axis=1)

"""DAU-Net: parameter counts, structure, activations (RLReLU slopes), model directories."""
import os

import keras
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.model import (RLReLU, attention_model, build_dau_net, check_input_size,
                            sample_rlrelu_slope, set_rlrelu_slope)
from ssl_pose.run_dir import build_from_model_dir, load_model, restore_weights, save_model_config
from ssl_pose.model.layers import RLRELU_INFERENCE_SLOPE

TINY = dict(base_features=8, depth=3, num_outputs=9, dropout=0.0)


def _images(n=1, height=16, width=24, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, height, width, 3)).astype(np.float32)


def _source(model, name):
    """Names of the layers feeding layer ``name``."""
    inputs = model.get_layer(name).input
    inputs = inputs if isinstance(inputs, list) else [inputs]
    return [t._keras_history.operation.name for t in inputs]


@pytest.mark.parametrize("num_outputs, expected", [(9, 2_096_491), (4, 2_096_166)])
def test_paper_parameter_counts(num_outputs, expected):
    assert build_dau_net(64, 3, num_outputs).count_params() == expected


def test_output_shape_and_dtype_on_any_divisible_size():
    model = build_dau_net(**TINY)
    assert model.input_shape == (None, None, None, 3)
    for height, width in ((16, 24), (8, 12)):
        out = model(_images(2, height, width), training=False)
        assert out.shape == (2, height, width, 9)
        assert out.dtype == tf.float32


def test_order_of_operations():
    model = build_dau_net(base_features=8, depth=3, num_outputs=9, dropout=0.1)
    assert _source(model, "down_0.conv1") == ["input_check"]
    assert _source(model, "down_0.dropout1") == ["down_0.conv1"]
    assert _source(model, "down_0.norm1") == ["down_0.dropout1"]
    assert _source(model, "down_0.act1") == ["down_0.norm1"]
    assert _source(model, "down_1.conv1") == ["down_0.pool"]
    assert _source(model, "up_1.upconv") == ["down_2.act2"]
    assert _source(model, "up_1.upconv_act") == ["up_1.upconv"]
    assert _source(model, "up_1.concat") == ["down_1.act2", "up_1.upconv_act"]
    assert _source(model, "up_1.attention.conv1") == ["up_1.concat"]
    assert _source(model, "up_1.attention.dropout2") == ["up_1.attention.act2"]
    assert _source(model, "up_1.attention.gate") == ["up_1.attention.conv3"]
    assert _source(model, "up_1.attend") == ["up_1.concat", "up_1.attention.gate"]
    assert _source(model, "up_1.conv1") == ["up_1.attend"]
    assert _source(model, "output") == ["up_0.act2"]
    conv = model.get_layer("up_0.conv1")
    assert (conv.filters, model.get_layer("up_0.upconv").filters) == (8, 8)
    assert model.get_layer("up_1.attention.conv2").filters == 3  # round(sqrt(8))
    assert model.get_layer("up_1.upconv").padding == "valid"
    assert model.get_layer("down_2.norm1").groups == 32
    assert model.get_layer("down_0.norm1").groups == 8
    assert model.get_layer("output").activation.__name__ == "linear"


def test_initialisers():
    model = build_dau_net(base_features=8, depth=3, num_outputs=9)
    np.testing.assert_array_equal(model.get_layer("down_1.conv1").bias.numpy(), np.float32(0.1))
    np.testing.assert_array_equal(model.get_layer("up_0.attention.conv1").bias.numpy(), 0.0)
    kernel = model.get_layer("down_2.conv2").kernel.numpy()  # f = 32: stddev sqrt(2/288)
    stddev = np.sqrt(2 / (9 * 32))
    assert np.abs(kernel).max() <= 2 * stddev + 1e-6
    assert kernel.std() == pytest.approx(stddev * 0.88, rel=0.1)  # truncation at 2 sigma
    output = model.get_layer("output").kernel.numpy()
    assert np.abs(output).max() <= 2 * np.sqrt(2 / (9 * 16)) + 1e-6


def test_without_attention_drops_exactly_the_gates():
    with_gates = build_dau_net(**TINY)
    plain = build_dau_net(**TINY, attention=False)
    assert not [layer for layer in plain.layers if "attention" in layer.name]
    # Gate of up_1 (concat 32 ch): 9*32*8+8 + 9*8*3+3 + 3+1 = 2535; up_0 (16 ch): 1383.
    assert with_gates.count_params() - plain.count_params() == 2535 + 1383
    assert plain(_images(), training=False).shape == (1, 16, 24, 9)


def test_dilation_applies_to_main_convs_only():
    model = build_dau_net(**TINY, dilation=2)
    assert model.get_layer("down_1.conv2").dilation_rate == (2, 2)
    assert model.get_layer("up_0.conv1").dilation_rate == (2, 2)
    assert model.get_layer("up_0.attention.conv1").dilation_rate == (1, 1)
    assert model(_images(), training=False).shape == (1, 16, 24, 9)


def test_l2_regularises_every_kernel():
    model = build_dau_net(**TINY, l2=1e-3)
    kernels = [w for w in model.trainable_weights if w.path.endswith("kernel")]
    assert len(kernels) == 19  # 6 down, 6 up (incl. transposed), 6 attention, 1 output
    expected = 1e-3 * sum(float(tf.reduce_sum(tf.square(k))) for k in kernels)
    assert float(tf.add_n(model.losses)) == pytest.approx(expected, rel=1e-5)
    assert build_dau_net(**TINY).losses == []


def test_mixed_precision_output_is_float32():
    keras.mixed_precision.set_global_policy("mixed_float16")
    try:
        model = build_dau_net(**TINY)
        assert model.get_layer("down_0.conv1").compute_dtype == "float16"
        out = model(_images(), training=True)
    finally:
        keras.mixed_precision.set_global_policy("float32")
    assert out.dtype == tf.float32
    assert np.isfinite(out.numpy()).all()


@pytest.mark.parametrize("kwargs, message", [
    (dict(depth=1), r"depth must be an integer >= 2, got 1"),
    (dict(base_features=0), r"base_features must be an integer >= 1, got 0"),
    (dict(base_features=2.5), r"base_features must be an integer >= 1, got 2.5"),
    (dict(base_features=True), r"base_features must be an integer >= 1, got True"),
    (dict(activation="gelu"), r"unknown activation 'gelu'; expected one of \('relu'"),
    (dict(rlrelu_mode="layer"), r"unknown rlrelu_mode 'layer'"),
    (dict(dropout=1.0), r"dropout must be a rate in \[0, 1\), got 1.0"),
    (dict(l2=-1.0), r"l2 must be a weight >= 0"),
    (dict(dilation=0), r"dilation must be an integer >= 1"),
    (dict(base_features=48), r"base_features=48 gives 48 channels at level 0"),
])
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        build_dau_net(**kwargs)


def test_check_input_size():
    check_input_size(256, 320, 3)
    check_input_size(16, 24, 4)
    with pytest.raises(ValueError, match=r"250x320 \(height x width\) is not divisible by 4"):
        check_input_size(250, 320, 3)
    with pytest.raises(ValueError, match=r"16x20 .* divisible by 8 = 2\*\*\(depth-1\)"):
        check_input_size(16, 20, 4)
    with pytest.raises(ValueError, match="input height must be an integer >= 1"):
        check_input_size(0, 320, 3)
    model = build_dau_net(base_features=4, depth=3, num_outputs=4)
    with pytest.raises(ValueError, match=r"15x24 \(height x width\) is not divisible by 4"):
        model(np.zeros((1, 15, 24, 3), np.float32))


def _activation_probe(model):
    """A model returning (input, output) of every RLReLU / LeakyReLU / ReLU layer."""
    kinds = (RLReLU, keras.layers.ReLU, keras.layers.LeakyReLU)
    layers = [layer for layer in model.layers if isinstance(layer, kinds)]
    return layers, keras.Model(model.input, [(layer.input, layer.output) for layer in layers])


def _negative_slopes(pairs):
    """Per activation layer: out / in at the inputs < -1e-3."""
    slopes = []
    for x, y in pairs:
        x, y = np.asarray(x), np.asarray(y)
        negative = x < -1e-3
        assert negative.sum() > 10
        slopes.append(y[negative] / x[negative])
    return slopes


def test_shared_rlrelu_slope_reaches_every_layer_in_training_only():
    model = build_dau_net(base_features=4, depth=3, num_outputs=4, dropout=0.0)
    layers, probe = _activation_probe(model)
    assert len(layers) == 6 + 2 * 5 and all(isinstance(l, RLReLU) for l in layers)
    set_rlrelu_slope(model, 0.25)
    for slopes in _negative_slopes(probe(_images(), training=True)):
        np.testing.assert_allclose(slopes, 0.25, rtol=1e-4)
    for slopes in _negative_slopes(probe(_images(), training=False)):
        np.testing.assert_allclose(slopes, RLRELU_INFERENCE_SLOPE, rtol=1e-4)


def test_sample_rlrelu_slope_in_tf_function_is_not_a_weight():
    model = build_dau_net(base_features=4, depth=3, num_outputs=4, dropout=0.0)
    count = model.count_params()
    rng = tf.random.Generator.from_seed(1)
    x = _images()

    @tf.function
    def step():
        slope = sample_rlrelu_slope(model, rng)
        return slope, model(x, training=True)

    draws = []
    for _ in range(5):
        slope, _ = step()
        draws.append(float(slope))
        assert model.get_layer("up_0.act2").slope.value.numpy() == pytest.approx(draws[-1])
    assert all(3.0 <= 1.0 / a <= 8.0 for a in draws)
    assert len(set(draws)) == 5
    assert model.count_params() == count
    assert not [w for w in model.weights if "slope" in w.path]


def test_other_activations_have_no_slope_to_draw():
    for activation in ("relu", "lrelu"):
        model = build_dau_net(base_features=4, depth=2, num_outputs=4, activation=activation)
        assert sample_rlrelu_slope(model) is None
    model = build_dau_net(base_features=4, depth=2, num_outputs=4, dropout=0.0,
                          activation="lrelu")
    for slopes in _negative_slopes(_activation_probe(model)[1](_images(), training=True)):
        np.testing.assert_allclose(slopes, 0.2, rtol=1e-4)


def test_per_element_rlrelu_slopes_vary_within_range():
    model = build_dau_net(base_features=4, depth=2, num_outputs=4, dropout=0.0,
                          rlrelu_mode="per_element")
    assert sample_rlrelu_slope(model) is None
    _, probe = _activation_probe(model)
    slopes = np.concatenate(_negative_slopes(probe(_images(), training=True)))
    assert slopes.min() >= 1 / 8 - 1e-5 and slopes.max() <= 1 / 3 + 1e-5
    assert slopes.std() > 0.03  # uniform 1/U(3, 8) has std ~0.055
    inference = np.concatenate(_negative_slopes(probe(_images(), training=False)))
    np.testing.assert_allclose(inference, RLRELU_INFERENCE_SLOPE, rtol=1e-4)


def test_rlrelu_layer_formula():
    layer = RLReLU()
    x = tf.constant([-2.0, 0.0, 3.0])
    np.testing.assert_allclose(layer(x, training=False).numpy(), [-2 / 5.5, 0.0, 3.0], rtol=1e-6)
    layer.slope.assign(0.125)
    np.testing.assert_allclose(layer(x, training=True).numpy(), [-0.25, 0.0, 3.0], rtol=1e-6)


def test_attention_model_outputs_the_gates():
    model = build_dau_net(**TINY)
    maps = attention_model(model)(_images(), training=False)
    assert sorted(maps) == ["up_0", "up_1"]
    assert maps["up_0"].shape == (1, 16, 24, 1) and maps["up_1"].shape == (1, 8, 12, 1)
    values = np.asarray(maps["up_0"])
    assert values.min() > 0 and values.max() < 1
    probe = keras.Model(model.input, [model.get_layer("up_0.concat").output,
                                       model.get_layer("up_0.attend").output])
    concat, attended = probe(_images(), training=False)
    np.testing.assert_allclose(attended, np.asarray(concat) * values, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="no attention gates"):
        attention_model(build_dau_net(**TINY, attention=False))


def test_model_dir_round_trip_from_a_training_checkpoint(tmp_path):
    config = dict(TINY, base_features=4)
    save_model_config(str(tmp_path), config)
    model = build_from_model_dir(str(tmp_path))
    optimizer = keras.optimizers.Adam(1e-3)
    optimizer.build(model.trainable_variables)
    checkpoint = tf.train.Checkpoint(model=model, optimizer=optimizer, step=tf.Variable(3))
    prefix = checkpoint.save(os.path.join(str(tmp_path), "ckpt"))

    restored, used = load_model(str(tmp_path))
    assert used == prefix
    x = _images()
    np.testing.assert_array_equal(restored(x, training=False), model(x, training=False))
    other = build_from_model_dir(str(tmp_path))
    assert restore_weights(other, prefix) == prefix
    np.testing.assert_array_equal(other(x, training=False), model(x, training=False))


def test_model_dir_errors(tmp_path):
    with pytest.raises(ValueError, match=r"no model_config.json in .*README.md"):
        build_from_model_dir(str(tmp_path))
    with pytest.raises(ValueError, match=r"unknown model config keys \['width'\]"):
        save_model_config(str(tmp_path), {"width": 3})
    (tmp_path / "model_config.json").write_text('{"depth": 3, "colour": 1}')
    with pytest.raises(ValueError, match="keys among"):
        build_from_model_dir(str(tmp_path))
    model = build_dau_net(base_features=4, depth=2, num_outputs=4)
    with pytest.raises(ValueError, match=r"no checkpoint in directory"):
        restore_weights(model, str(tmp_path))
    with pytest.raises(ValueError, match=r"checkpoint '.*nothing' does not exist"):
        restore_weights(model, str(tmp_path / "nothing"))

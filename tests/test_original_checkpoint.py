"""Original TF1 checkpoints: a TF1 graph of the spec, saved by tf.compat.v1.train.Saver, loads.

The reference network below is written from REFERENCE.md section 3 with TF1 ops (conv2d,
conv2d_transpose, group norm written out, RLReLU at the inference slope, sigmoid attention) in
graph mode, with the original variable names; the Keras model must reproduce its output.
"""
import math

import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.model import build_dau_net, load_original_checkpoint, restore_weights
from ssl_pose.model.original_checkpoint import CheckpointMismatchError, infer_original_config

BASE, DEPTH, OUTPUTS, HEIGHT, WIDTH = 8, 3, 9, 16, 24
V1 = tf.compat.v1


def _original_arrays(seed=0):
    """Random values for every original variable name (no scope), shapes from the spec."""
    rng = np.random.default_rng(seed)
    arrays = {}

    def conv(name_w, name_b, size, c_in, c_out, transposed=False):
        shape = (size, size, c_out, c_in) if transposed else (size, size, c_in, c_out)
        arrays[name_w] = rng.normal(0, math.sqrt(2 / (size * size * c_in)), shape)
        arrays[name_b] = rng.normal(0, 0.1, (c_out,))

    norms, gates = [], []
    c_in = 3
    for level in range(DEPTH):
        f = BASE * 2**level
        for i in (1, 2):
            conv(f"down_conv_{level}/w{i}", f"down_conv_{level}/b{i}", 3, c_in, f)
            norms.append(f)
            c_in = f
    for level in reversed(range(DEPTH - 1)):
        f = BASE * 2 ** (level + 1)
        conv(f"up_conv_{level}/wd", f"up_conv_{level}/bd", 2, f, f // 2, transposed=True)
        gates += [(3, f, BASE), (3, BASE, round(math.sqrt(BASE))), (1, round(math.sqrt(BASE)), 1)]
        conv(f"up_conv_{level}/w1", f"up_conv_{level}/b1", 3, f, f // 2)
        conv(f"up_conv_{level}/w2", f"up_conv_{level}/b2", 3, f // 2, f // 2)
        norms += [f // 2, f // 2]
    conv("output_map/weight", "output_map/bias", 1, 2 * BASE // 2, OUTPUTS)
    for k, channels in enumerate(norms):
        scope = "GroupNorm" if k == 0 else f"GroupNorm_{k}"
        arrays[f"{scope}/gamma"] = rng.uniform(0.5, 1.5, (channels,))
        arrays[f"{scope}/beta"] = rng.normal(0, 0.2, (channels,))
    for k, (size, c_in, c_out) in enumerate(gates):
        scope = "Conv" if k == 0 else f"Conv_{k}"
        conv(f"{scope}/weights", f"{scope}/biases", size, c_in, c_out)
    return {name: value.astype(np.float32) for name, value in arrays.items()}


def _rlrelu(x):
    return tf.nn.relu(x) - (1 / 5.5) * tf.nn.relu(-x)


def _group_norm(x, gamma, beta):
    _, h, w, c = x.shape
    groups = min(32, c)
    grouped = tf.reshape(x, [-1, h, w, groups, c // groups])
    mean, var = tf.nn.moments(grouped, [1, 2, 4], keepdims=True)
    normalised = tf.reshape((grouped - mean) / tf.sqrt(var + 1e-6), [-1, h, w, c])
    return normalised * gamma + beta


def _original_forward(v, x):
    """The original network (inference) on placeholder ``x`` with variables ``v[name]``."""
    norm_index, gate_index = iter(range(100)), iter(range(100))

    def conv(x, w, b):
        return tf.nn.conv2d(x, v[w], strides=1, padding="SAME") + v[b]

    def block(x, scope):
        for i in (1, 2):
            x = conv(x, f"{scope}/w{i}", f"{scope}/b{i}")
            k = next(norm_index)
            name = "GroupNorm" if k == 0 else f"GroupNorm_{k}"
            x = _rlrelu(_group_norm(x, v[f"{name}/gamma"], v[f"{name}/beta"]))
        return x

    def gate_conv(x):
        k = next(gate_index)
        name = "Conv" if k == 0 else f"Conv_{k}"
        return conv(x, f"{name}/weights", f"{name}/biases")

    skips = []
    for level in range(DEPTH):
        x = block(x, f"down_conv_{level}")
        if level < DEPTH - 1:
            skips.append(x)
            x = tf.nn.max_pool2d(x, 2, 2, "SAME")
    for level in reversed(range(DEPTH - 1)):
        _, h, w, _ = x.shape
        wd = v[f"up_conv_{level}/wd"]
        up = tf.nn.conv2d_transpose(
            x, wd, output_shape=[tf.shape(x)[0], 2 * h, 2 * w, wd.shape[2]], strides=2,
            padding="VALID") + v[f"up_conv_{level}/bd"]
        x = tf.concat([skips[level], _rlrelu(up)], axis=-1)
        gate = tf.sigmoid(gate_conv(_rlrelu(gate_conv(_rlrelu(gate_conv(x))))))
        x = block(x * gate, f"up_conv_{level}")
    return conv(x, "output_map/weight", "output_map/bias")


def _save_tf1(prefix, arrays, images=None, scope="dau-net/", extra=()):
    """Saves ``arrays`` as TF1 variables ``scope + name`` (plus optimizer slots and ``extra``).

    With ``images``, also runs the original network on them and returns its output.
    """
    with tf.Graph().as_default():
        variables = {scope + name: V1.get_variable(scope + name, initializer=value)
                     for name, value in arrays.items()}
        some = scope + "down_conv_0/w1"
        for name in (some + "/Adam", some + "/Adam_1", "Adam/" + some, "beta1_power",
                     "beta2_power", *extra):
            shape = arrays["down_conv_0/w1"].shape if "/w1" in name else ()
            variables[name] = V1.get_variable(name, initializer=np.ones(shape, np.float32))
        output = None
        if images is not None:
            x = V1.placeholder(tf.float32, [None, *images.shape[1:]])
            by_name = {name: variables[scope + name] for name in arrays}
            output_op = _original_forward(by_name, x)
        with V1.Session() as session:
            session.run(V1.global_variables_initializer())
            if images is not None:
                output = session.run(output_op, {x: images})
            V1.train.Saver(variables).save(session, prefix)
    return output


def _images():
    return np.random.default_rng(7).uniform(-1, 1, (2, HEIGHT, WIDTH, 3)).astype(np.float32)


def _model():
    return build_dau_net(BASE, DEPTH, OUTPUTS, dropout=0.1)


@pytest.mark.parametrize("scope", ["dau-net/", ""])
def test_original_network_is_reproduced(tmp_path, scope):
    prefix = str(tmp_path / "model.ckpt-200")
    images = _images()
    expected = _save_tf1(prefix, _original_arrays(), images, scope=scope,
                         extra=("dau-net_1/down_conv_0/w1", "global_step"))
    model = _model()
    report = load_original_checkpoint(model, prefix)
    actual = model(images, training=False).numpy()
    assert np.abs(expected).max() > 0.5  # a meaningful comparison, not two near-zero maps
    np.testing.assert_allclose(actual, expected, atol=1e-4, rtol=1e-4)

    assert len(report.loaded) == len(model.weights) == 58
    assert report.loaded["up_0.attention.conv3/kernel"] == scope + "Conv_5/weights"
    assert report.loaded["up_0.norm2/gamma"] == scope + "GroupNorm_9/gamma"
    assert report.scoped == bool(scope)
    assert sorted(report.ignored["optimizer"]) == sorted(
        ["Adam/" + scope + "down_conv_0/w1", scope + "down_conv_0/w1/Adam",
         scope + "down_conv_0/w1/Adam_1", "beta1_power", "beta2_power"])
    assert report.ignored["other"] == ("dau-net_1/down_conv_0/w1", "global_step")
    assert "loaded 58 weights" in report.summary()


def test_loads_the_moving_averages_when_asked(tmp_path):
    prefix = str(tmp_path / "ckpt")
    raw = _original_arrays(seed=0)
    ema = _original_arrays(seed=1)
    both = {**raw, **{name + "/ExponentialMovingAverage": value for name, value in ema.items()}}
    _save_tf1(prefix, both)
    model = _model()
    report = load_original_checkpoint(model, prefix, use_ema=True)
    np.testing.assert_array_equal(model.get_layer("up_1.conv2").kernel, ema["up_conv_1/w2"])
    np.testing.assert_array_equal(model.get_layer("down_0.norm1").beta, ema["GroupNorm/beta"])
    assert len(report.ignored["raw weights"]) == 58
    load_original_checkpoint(model, prefix)
    np.testing.assert_array_equal(model.get_layer("up_1.conv2").kernel, raw["up_conv_1/w2"])


def test_one_error_lists_every_missing_and_misshapen_tensor(tmp_path):
    prefix = str(tmp_path / "ckpt")
    arrays = _original_arrays()
    del arrays["GroupNorm_3/beta"], arrays["Conv_4/biases"]
    arrays["up_conv_0/wd"] = np.zeros((2, 2, 16, 8), np.float32)  # in/out swapped
    _save_tf1(prefix, arrays)
    model = _model()
    before = model.get_layer("down_0.conv1").kernel.numpy()
    with pytest.raises(CheckpointMismatchError) as error:
        load_original_checkpoint(model, prefix)
    message = str(error.value)
    assert "2 model weights not found" in message
    assert "down_1.norm2/beta <- dau-net/GroupNorm_3/beta" in message
    assert "up_0.attention.conv2/bias <- dau-net/Conv_4/biases" in message
    assert ("1 tensors with a different shape:\n  dau-net/up_conv_0/wd: checkpoint "
            "(2, 2, 16, 8), model up_0.upconv/kernel (2, 2, 8, 16)") in message
    np.testing.assert_array_equal(model.get_layer("down_0.conv1").kernel, before)


def test_wrong_architecture_is_reported(tmp_path):
    prefix = str(tmp_path / "ckpt")
    _save_tf1(prefix, _original_arrays())
    with pytest.raises(CheckpointMismatchError, match=r"tensors with a different shape"):
        load_original_checkpoint(build_dau_net(16, DEPTH, OUTPUTS), prefix)
    with pytest.raises(CheckpointMismatchError, match=r"down_conv_3/w1"):
        load_original_checkpoint(build_dau_net(BASE, 4, OUTPUTS), prefix)
    assert infer_original_config(prefix) == {
        "base_features": BASE, "depth": DEPTH, "num_outputs": OUTPUTS}
    assert infer_original_config(str(tmp_path)) == infer_original_config(prefix)


def test_bad_paths(tmp_path):
    model = build_dau_net(4, 2, 4)
    with pytest.raises(ValueError, match=r"checkpoint '.*absent' does not exist.*README.md"):
        load_original_checkpoint(model, str(tmp_path / "absent"))
    with pytest.raises(ValueError, match=r"no checkpoint in directory"):
        load_original_checkpoint(model, str(tmp_path))
    junk = tmp_path / "junk.index"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"junk' is not a readable TF checkpoint"):
        load_original_checkpoint(model, str(tmp_path / "junk"))


def test_checkpoint_kinds_are_told_apart(tmp_path):
    tf1 = str(tmp_path / "tf1")
    _save_tf1(tf1, _original_arrays())
    with pytest.raises(ValueError, match=r"TF1 name-based checkpoint.*convert_checkpoint"):
        restore_weights(_model(), tf1)
    tf2 = tf.train.Checkpoint(model=_model()).write(str(tmp_path / "tf2"))
    with pytest.raises(CheckpointMismatchError, match=r"TF2 object-based checkpoint"):
        load_original_checkpoint(_model(), tf2)

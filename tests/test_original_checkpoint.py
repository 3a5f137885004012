"""Original TF1 checkpoints: a TF1 graph of the spec, saved by tf.compat.v1.train.Saver, loads.

The reference network (tests/original_tf1.py) is written from docs/method.md section 3 with TF1
ops in graph mode, with the original variable names; the Keras model must reproduce its output.
"""
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.model import build_dau_net, load_original_checkpoint
from ssl_pose.run_dir import restore_weights
from ssl_pose.model.original_checkpoint import CheckpointMismatchError, infer_original_config

from original_tf1 import original_arrays, save_tf1

BASE, DEPTH, OUTPUTS, HEIGHT, WIDTH = 8, 3, 9, 16, 24


def _images():
    return np.random.default_rng(7).uniform(-1, 1, (2, HEIGHT, WIDTH, 3)).astype(np.float32)


def _model():
    return build_dau_net(BASE, DEPTH, OUTPUTS, dropout=0.1)


@pytest.mark.parametrize("scope", ["dau-net/", ""])
def test_original_network_is_reproduced(tmp_path, scope):
    prefix = str(tmp_path / "model.ckpt-200")
    images = _images()
    expected = save_tf1(prefix, original_arrays(BASE, DEPTH, OUTPUTS), images, scope=scope,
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
    raw = original_arrays(BASE, DEPTH, OUTPUTS, seed=0)
    ema = original_arrays(BASE, DEPTH, OUTPUTS, seed=1)
    both = {**raw, **{name + "/ExponentialMovingAverage": value for name, value in ema.items()}}
    save_tf1(prefix, both)
    model = _model()
    report = load_original_checkpoint(model, prefix, use_ema=True)
    np.testing.assert_array_equal(model.get_layer("up_1.conv2").kernel, ema["up_conv_1/w2"])
    np.testing.assert_array_equal(model.get_layer("down_0.norm1").beta, ema["GroupNorm/beta"])
    assert len(report.ignored["raw weights"]) == 58
    load_original_checkpoint(model, prefix)
    np.testing.assert_array_equal(model.get_layer("up_1.conv2").kernel, raw["up_conv_1/w2"])


def test_one_error_lists_every_missing_and_misshapen_tensor(tmp_path):
    prefix = str(tmp_path / "ckpt")
    arrays = original_arrays(BASE, DEPTH, OUTPUTS)
    del arrays["GroupNorm_3/beta"], arrays["Conv_4/biases"]
    arrays["up_conv_0/wd"] = np.zeros((2, 2, 16, 8), np.float32)  # in/out swapped
    save_tf1(prefix, arrays)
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
    save_tf1(prefix, original_arrays(BASE, DEPTH, OUTPUTS))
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
    save_tf1(tf1, original_arrays(BASE, DEPTH, OUTPUTS))
    with pytest.raises(ValueError, match=r"TF1 name-based checkpoint.*convert_checkpoint"):
        restore_weights(_model(), tf1)
    tf2 = tf.train.Checkpoint(model=_model()).write(str(tmp_path / "tf2"))
    with pytest.raises(CheckpointMismatchError, match=r"TF2 object-based checkpoint"):
        load_original_checkpoint(_model(), tf2)

"""Forward FLOP counts: hand-counted on a two-layer model, and DAU-Net-64-3's known figure."""
import keras
import pytest

from ssl_pose.model.dau_net import build_dau_net
from ssl_pose.model.flops import forward_flops


def _two_layer_model():
    """Any-size input -> 3x3 conv (3 -> 2 channels, bias) -> 2x2 stride-2 transpose (no bias)."""
    x = inputs = keras.Input((None, None, 3))
    x = keras.layers.Conv2D(2, 3, padding="same")(x)
    x = keras.layers.ReLU()(x)
    x = keras.layers.Conv2DTranspose(1, 2, strides=2, use_bias=False)(x)
    return keras.Model(inputs, x)


def test_two_layers_on_a_4_by_5_frame():
    # conv: 4*5 outputs x 2 channels x (3*3*3) multiply-adds x 2 + 4*5*2 bias adds = 2200;
    # transpose: 4*5 inputs x 2 channels x (2*2) x 1 channel x 2 = 320.
    assert forward_flops(_two_layer_model(), 4, 5) == 2200 + 320


def test_flops_scale_with_the_frame_area():
    model = _two_layer_model()
    assert forward_flops(model, 8, 10) == 4 * forward_flops(model, 4, 5)


@pytest.mark.slow
def test_dau_net_64_3_at_256_by_320_is_82_5_gflop():
    model = build_dau_net(base_features=64, depth=3, num_outputs=9)
    assert forward_flops(model, 256, 320) / 1e9 == pytest.approx(82.5, abs=0.1)

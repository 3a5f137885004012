"""Target rendering: hand-computed values on tiny grids.

The tiny spec has frame 16 x 20 and input 8 x 10, so one input pixel is 2 frame pixels and
input pixel centre ``c`` sits at frame ``2 c + 0.5``; sigma is 2 frame px (one input pixel).
"""
import dataclasses
import math

import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.config import ENDOVIS_SPEC, RMIT_SPEC
from ssl_pose.data.targets import render_targets

SPEC = dataclasses.replace(ENDOVIS_SPEC, frame_size=(16, 20), sigma=2.0)
SIZE = (8, 10)
NAN = float("nan")
HEAD, SHAFT, END = 2, 3, 4
HEAD_SHAFT, SHAFT_END = 5 + 2, 5 + 3  # channels of limbs (2, 3) and (3, 4)


def _instrument(**joints):
    """(5, 2) keypoints with the named joints set and the others NaN."""
    kp = np.full((5, 2), np.nan, np.float32)
    for name, xy in joints.items():
        kp[SPEC.joint_index(name)] = xy
    return kp


def _render(*instruments, spec=SPEC, size=SIZE, scale=None):
    return render_targets(np.stack(instruments), spec, size, scale=scale).numpy()


def test_lone_keypoint_on_pixel_centre_is_one_and_exp_minus_one_at_sigma():
    maps = _render(_instrument(LeftClasper=(3.0, 4.0)))
    assert maps.shape == (8, 10, 9)
    assert maps[4, 3, 0] == pytest.approx(1.0, abs=1e-7)
    # One input pixel away = 2 frame px = one sigma, in x and in y.
    assert maps[4, 4, 0] == pytest.approx(math.exp(-1.0), rel=1e-5)
    assert maps[5, 3, 0] == pytest.approx(math.exp(-1.0), rel=1e-5)
    # Diagonal neighbour: d^2 = 8 frame px^2 -> exp(-2).
    assert maps[5, 4, 0] == pytest.approx(math.exp(-2.0), rel=1e-5)
    assert np.all(maps[..., 1:] == 0.0)


def test_peak_at_each_keypoint():
    kp = _instrument(
        LeftClasper=(1.0, 1.0), RightClasper=(8.0, 1.0), Head=(4.0, 3.0), Shaft=(6.0, 5.0),
        End=(9.0, 7.0),
    )
    maps = _render(kp)
    for j in range(5):
        row, col = np.unravel_index(np.argmax(maps[..., j]), maps.shape[:2])
        assert (col, row) == tuple(kp[j].astype(int))


def test_connection_map_perpendicular_gaussian_inside_disk_zero_outside():
    # Head (2, 4) -> Shaft (8, 4) input px = frame (4.5, 8.5) -> (16.5, 8.5): length 12, midpoint
    # frame (10.5, 8.5) = input (5, 4), disk radius floor(12 / 2) + 2 // 2 = 7 frame px.
    maps = _render(_instrument(Head=(2.0, 4.0), Shaft=(8.0, 4.0)))
    limb = maps[..., HEAD_SHAFT]
    assert limb[4, 5] == pytest.approx(1.0)  # on the line
    assert limb[5, 5] == pytest.approx(math.exp(-1.0), rel=1e-5)  # 2 frame px off the line
    assert limb[6, 5] == pytest.approx(math.exp(-4.0), rel=1e-5)  # 4 frame px off, 4 <= 7
    assert limb[4, 8] == pytest.approx(1.0)  # 6 frame px from the midpoint: inside
    assert limb[4, 9] == 0.0  # 8 frame px from the midpoint: outside the disk
    assert limb[0, 5] == 0.0  # 8 frame px off the line: outside the disk
    assert limb[4, 1] == 0.0  # 8 frame px on the other side
    # Only that limb is drawn: the others lack an endpoint.
    assert np.all(np.delete(maps[..., 5:], HEAD_SHAFT - 5, axis=-1) == 0.0)


def test_diagonal_limb_uses_perpendicular_distance():
    # Limb along x = y from input (2, 2) to (6, 6): frame (4.5, 4.5) -> (12.5, 12.5), length
    # 8 sqrt(2), midpoint input (4, 4), disk radius floor(4 sqrt(2)) + 1 = 6 frame px.
    # Pixel (x, y) lies 2 |x - y| / sqrt(2) frame px off the line.
    maps = _render(_instrument(Shaft=(2.0, 2.0), End=(6.0, 6.0)))
    limb = maps[..., SHAFT_END]
    assert limb[3, 3] == pytest.approx(1.0)
    assert limb[3, 4] == pytest.approx(math.exp(-2.0 / 4.0), rel=1e-5)  # d^2 = 2
    assert limb[3, 5] == pytest.approx(math.exp(-8.0 / 4.0), rel=1e-5)  # d^2 = 8
    assert limb[6, 6] == pytest.approx(1.0)  # 4 sqrt(2) = 5.66 frame px from the midpoint
    assert limb[7, 7] == 0.0  # 6 sqrt(2) = 8.49 frame px from the midpoint


def test_two_instruments_sum_where_maps_overlap():
    maps = _render(_instrument(LeftClasper=(3.0, 4.0)), _instrument(LeftClasper=(4.0, 4.0)))
    assert maps[4, 3, 0] == pytest.approx(1.0 + math.exp(-1.0), rel=1e-5)
    assert maps[4, 4, 0] == pytest.approx(1.0 + math.exp(-1.0), rel=1e-5)
    assert maps[4, 5, 0] == pytest.approx(math.exp(-1.0) + math.exp(-4.0), rel=1e-5)


def test_two_instruments_limbs_join_only_joints_of_the_same_instrument():
    # Instrument A: Shaft (1, 1), End (1, 6) (vertical). Instrument B: Shaft (8, 1), End (8, 6).
    maps = _render(
        _instrument(Shaft=(1.0, 1.0), End=(1.0, 6.0)), _instrument(Shaft=(8.0, 1.0), End=(8.0, 6.0))
    )
    limb = maps[..., SHAFT_END]
    assert limb[3, 1] == pytest.approx(1.0, rel=1e-5)
    assert limb[3, 8] == pytest.approx(1.0, rel=1e-5)
    assert limb[1, 4] == 0.0  # no limb between the two instruments' shafts


def test_missing_joint_map_zero_and_other_limbs_still_drawn():
    maps = _render(
        _instrument(
            LeftClasper=(1.0, 2.0), RightClasper=(1.0, 6.0), Shaft=(5.0, 4.0), End=(9.0, 4.0)
        )
    )
    assert np.all(maps[..., HEAD] == 0.0)
    assert np.all(maps[..., 5:8] == 0.0)  # the three limbs touching the Head
    assert maps[4, 7, SHAFT_END] == pytest.approx(1.0)


def test_degenerate_limb_contributes_nothing():
    maps = _render(_instrument(Shaft=(4.0, 4.0), End=(4.0, 4.0)))
    assert np.all(maps[..., SHAFT_END] == 0.0)
    assert maps[4, 4, SHAFT] == pytest.approx(1.0)


def test_padded_all_nan_instrument_contributes_nothing():
    kp = _instrument(LeftClasper=(3.0, 4.0), Head=(2.0, 4.0), Shaft=(8.0, 4.0))
    padded = _render(kp, np.full((5, 2), np.nan, np.float32), np.full((5, 2), np.nan, np.float32))
    np.testing.assert_array_equal(padded, _render(kp))
    assert np.all(np.isfinite(padded))


def test_batch_single_and_graph_mode_agree():
    a = _instrument(LeftClasper=(3.0, 4.0), Head=(2.0, 4.0), Shaft=(8.0, 4.0))
    b = _instrument(End=(7.5, 2.25), Shaft=(1.0, 1.0))
    singles = np.stack([_render(a, b), _render(b, a * np.nan)])
    batch = np.stack([np.stack([a, b]), np.stack([b, a * np.nan])])
    np.testing.assert_allclose(render_targets(batch, SPEC, SIZE).numpy(), singles, atol=1e-6)
    graph = tf.function(lambda k: render_targets(k, SPEC, SIZE))
    np.testing.assert_allclose(graph(batch).numpy(), singles, atol=1e-6)
    # Unknown batch size inside a tf.data map.
    ds = tf.data.Dataset.from_tensor_slices(batch).map(lambda k: render_targets(k, SPEC, SIZE))
    np.testing.assert_allclose(np.stack(list(ds.as_numpy_iterator())), singles, atol=1e-6)


def test_scale_argument_overrides_frame_over_input():
    kp = _instrument(LeftClasper=(3.0, 4.0))
    # s = (1, 1): one input pixel is one frame pixel -> exp(-1 / sigma^2) = exp(-1/4).
    unit = _render(kp, scale=(1.0, 1.0))
    assert unit[4, 3, 0] == pytest.approx(1.0)
    assert unit[4, 4, 0] == pytest.approx(math.exp(-0.25), rel=1e-5)
    # Anisotropic s = (2, 1): one sigma along x, half a sigma along y.
    aniso = _render(kp, scale=(2.0, 1.0))
    assert aniso[4, 4, 0] == pytest.approx(math.exp(-1.0), rel=1e-5)
    assert aniso[5, 3, 0] == pytest.approx(math.exp(-0.25), rel=1e-5)
    # One scale per batch element.
    scales = [[1.0, 1.0], [2.0, 1.0]]
    both = render_targets(np.stack([kp[None], kp[None]]), SPEC, SIZE, scale=scales)
    np.testing.assert_allclose(both.numpy(), np.stack([unit, aniso]), atol=1e-6)


def test_rmit_spec_has_joint_maps_only_and_full_size_peak():
    kp = np.full((1, 4, 2), np.nan, np.float32)
    kp[0, 2] = (100.0, 50.0)
    maps = render_targets(kp, RMIT_SPEC, RMIT_SPEC.input_size).numpy()
    assert maps.shape == (288, 384, 4)
    assert np.unravel_index(np.argmax(maps[..., 2]), maps.shape[:2]) == (50, 100)
    # Frame 640 x 480 over input 384 x 288: s = 5/3; 3 input px = 5 frame px -> exp(-25/400).
    assert maps[50, 103, 2] == pytest.approx(math.exp(-25.0 / 400.0), rel=1e-5)


def test_wrong_joint_count_is_rejected():
    with pytest.raises(ValueError, match=r"\(\.\.\., instruments, 5, 2\)"):
        render_targets(np.zeros((1, 4, 2), np.float32), SPEC, SIZE)

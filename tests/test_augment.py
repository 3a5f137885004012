"""Augmentation ops and policies on tiny 32 x 64 samples.

The tiny spec renders targets with frame = input (scale 1) and sigma 3 px, so a joint map's
peak sits exactly on its keypoint; "keypoints move with the pixels" is checked by rendering
targets, applying an op to (image, maps, keypoints) and finding the transformed maps' peak at
each transformed keypoint.
"""
import dataclasses
import math

import cv2
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.config import ENDOVIS_SPEC, with_joints
from ssl_pose.data import augment
from ssl_pose.data.augment import geometric, photometric, policies, swap
from ssl_pose.data.targets import render_targets

H, W = 32, 64
SPEC = dataclasses.replace(ENDOVIS_SPEC, frame_size=(H, W), sigma=3.0)
NAN = np.nan
# Instrument entering from the right: claspers at x = 30, shaft and end to the right.
RIGHT_TOOL = [(30, 10), (30, 16), (34, 13), (42, 14), (52, 16)]
# Instrument entering from the left: claspers at x = 14, shaft and end to the left.
LEFT_TOOL = [(14, 18), (14, 24), (10, 21), (6, 22), (2, 24)]


def _keypoints(*tools):
    kp = np.full((3, 5, 2), NAN, np.float32)
    for i, tool in enumerate(tools):
        kp[i] = tool
    return kp


def _sample(*tools, image=None, seed=0):
    kp = _keypoints(*tools)
    if image is None:
        image = np.random.RandomState(seed).uniform(-1, 1, (H, W, 3)).astype(np.float32)
    return {
        "image": tf.constant(image, tf.float32),
        "maps": render_targets(kp, SPEC, (H, W)),
        "keypoints": tf.constant(kp),
    }


def _np(sample):
    return {k: v.numpy() for k, v in sample.items()}


def _seed(n):
    return tf.constant([n, 7], tf.int64)


def assert_peaks_follow(sample, min_joints=1):
    """Every finite keypoint has a joint-map peak (> 0.5) within 1 px; returns their count."""
    maps, kp = sample["maps"].numpy(), sample["keypoints"].numpy()
    checked = 0
    for i, j in zip(*np.nonzero(np.all(np.isfinite(kp), axis=-1))):
        x, y = kp[i, j]
        r, c = int(round(y)), int(round(x))
        r0, c0 = max(r - 3, 0), max(c - 3, 0)
        window = maps[r0:r + 4, c0:c + 4, j]
        pr, pc = np.unravel_index(np.argmax(window), window.shape)
        assert window[pr, pc] > 0.5, (i, j, kp[i, j])
        peak = (pc + c0, pr + r0)
        assert abs(peak[0] - x) <= 1.0 and abs(peak[1] - y) <= 1.0, (i, j, kp[i, j], peak)
        checked += 1
    assert checked >= min_joints
    return checked


# ----------------------------------------------------------------------------- geometric


def test_hflip_mirrors_columns_and_keypoints_and_is_an_involution():
    s = _sample(RIGHT_TOOL)
    out = augment.hflip(s)
    np.testing.assert_array_equal(out["image"].numpy(), s["image"].numpy()[:, ::-1])
    np.testing.assert_array_equal(out["keypoints"].numpy()[0, 0], [W - 1 - 30, 10])
    # Joint channels are not exchanged: LeftClasper stays channel 0.
    assert out["keypoints"].numpy()[0, 0, 0] == 33.0
    assert_peaks_follow(out, min_joints=5)
    twice = _np(augment.hflip(out))
    for key, value in _np(s).items():
        np.testing.assert_array_equal(twice[key], value)


def test_vflip_mirrors_rows_and_keypoints_and_is_an_involution():
    s = _sample(RIGHT_TOOL)
    out = augment.vflip(s)
    np.testing.assert_array_equal(out["maps"].numpy(), s["maps"].numpy()[::-1])
    np.testing.assert_array_equal(out["keypoints"].numpy()[0, 3], [42, H - 1 - 14])
    assert_peaks_follow(out, min_joints=5)
    twice = _np(augment.vflip(out))
    for key, value in _np(s).items():
        np.testing.assert_array_equal(twice[key], value)


def test_shift_moves_pixels_right_and_down_with_black_and_zero_fill():
    image = np.arange(H * W * 3, dtype=np.float32).reshape(H, W, 3) / (H * W * 3)
    s = _sample(RIGHT_TOOL, image=image)
    out = augment.shift(s, 3, -2)
    got = out["image"].numpy()
    np.testing.assert_array_equal(got[0:H - 2, 3:], image[2:, :W - 3])
    assert np.all(got[:, :3] == -1.0) and np.all(got[H - 2:] == -1.0)  # black
    maps = out["maps"].numpy()
    np.testing.assert_array_equal(maps[0:H - 2, 3:], s["maps"].numpy()[2:, :W - 3])
    assert np.all(maps[:, :3] == 0.0) and np.all(maps[H - 2:] == 0.0)
    np.testing.assert_array_equal(out["keypoints"].numpy()[0, 0], [33, 8])
    assert_peaks_follow(out, min_joints=5)


def test_shift_sets_keypoints_leaving_the_frame_to_nan():
    s = _sample([(1, 1), (62, 30), (20, 0), (30, 10), (40, 12)])
    kp = augment.shift(s, -2, 0)["keypoints"].numpy()[0]
    assert np.all(np.isnan(kp[0]))  # x = -1 < -0.5
    np.testing.assert_array_equal(kp[1], [60, 30])
    kp = augment.shift(s, 0, -1)["keypoints"].numpy()[0]
    assert np.all(np.isnan(kp[2]))  # y = -1


def test_translate_draws_integer_shifts_in_minus5_to_4_and_peaks_follow():
    s = _sample(RIGHT_TOOL)
    offsets = set()
    for n in range(40):
        out = augment.translate(s, _seed(n))
        d = out["keypoints"].numpy()[0, 2] - np.array(RIGHT_TOOL[2], np.float32)
        assert np.all(d == np.round(d))
        offsets.update(d.astype(int).tolist())
        if n < 3:
            assert_peaks_follow(out, min_joints=5)
    assert offsets == set(range(-5, 5))


def test_rotate_by_90_on_a_square_image_is_rot90_counter_clockwise():
    img = np.random.RandomState(3).uniform(-1, 1, (8, 8, 3)).astype(np.float32)
    kp = np.full((1, 5, 2), NAN, np.float32)
    kp[0, 0] = (7, 0)  # the top-right corner; a counter-clockwise quarter turn takes it top-left
    s = {"image": tf.constant(img), "maps": tf.constant(img[..., :1]), "keypoints": tf.constant(kp)}
    out = augment.rotate_by(s, 90)
    np.testing.assert_allclose(out["image"].numpy(), np.rot90(img), atol=1e-5)
    np.testing.assert_allclose(out["keypoints"].numpy()[0, 0], [0, 0], atol=1e-5)


def test_rotate_moves_peaks_with_keypoints_and_drops_keypoints_leaving_the_frame():
    s = _sample(RIGHT_TOOL, LEFT_TOOL)
    for degrees in (-20, 13, 19):
        assert_peaks_follow(augment.rotate_by(s, degrees), min_joints=9)
    # A joint near the corner leaves the frame under rotation about the centre (31.5, 15.5).
    corner = _sample([(63, 0), (30, 16), (34, 13), (42, 14), (52, 16)])
    kp = augment.rotate_by(corner, 10)["keypoints"].numpy()[0]
    assert np.all(np.isnan(kp[0])) and np.all(np.isfinite(kp[1:]))


def test_rotate20_and_rotate10_draw_angles_in_their_ranges():
    s = _sample(RIGHT_TOOL)
    end = np.array(RIGHT_TOOL[4], np.float32) - (31.5, 15.5)
    for op, limit in ((augment.rotate20, 20), (augment.rotate10, 10)):
        angles = set()
        for n in range(30):
            moved = op(s, _seed(n))["keypoints"].numpy()[0, 4] - (31.5, 15.5)
            # Counter-clockwise as displayed: angle = atan2(-y', x') - atan2(-y, x).
            a = math.degrees(math.atan2(-moved[1], moved[0]) - math.atan2(-end[1], end[0]))
            assert abs(a - round(a)) < 1e-2
            angles.add(round(a))
        assert min(angles) >= -limit and max(angles) <= limit - 1 and len(angles) > 10
    assert_peaks_follow(augment.rotate20(s, _seed(1)), min_joints=5)


def test_warp_by_constant_displacement_is_a_shift():
    s = _sample(RIGHT_TOOL)
    field = tf.concat([tf.ones([H, W, 1]), tf.zeros([H, W, 1])], axis=-1)  # d = (1, 0)
    out = augment.warp_by_displacement(s, field)
    # Output q shows the input at q + d: everything moves one pixel left.
    np.testing.assert_allclose(out["image"].numpy()[:, :-1], s["image"].numpy()[:, 1:], atol=1e-6)
    assert np.all(out["image"].numpy()[:, -1] == -1.0) and np.all(out["maps"].numpy()[:, -1] == 0)
    np.testing.assert_allclose(out["keypoints"].numpy()[0, 0], [29, 10], atol=1e-6)


def test_elastic_field_has_the_documented_scale_and_warps_maps_with_the_image():
    field = geometric.elastic_displacement(_seed(1), 128, 128).numpy()
    # alpha * G_sigma * U(-1, 1): std ~ alpha * sqrt(1/3) / (2 sqrt(pi) sigma) = 1.38 px.
    assert field.shape == (128, 128, 2)
    assert 0.9 < field[16:-16, 16:-16].std() < 1.9
    s = _sample(RIGHT_TOOL, LEFT_TOOL)
    out = augment.elastic(s, _seed(2))
    assert not np.allclose(out["image"].numpy(), s["image"].numpy())
    assert not np.allclose(out["maps"].numpy(), s["maps"].numpy())
    assert_peaks_follow(out, min_joints=10)


def test_elastic_keypoints_solve_the_inverse_warp():
    s = _sample(RIGHT_TOOL, LEFT_TOOL)
    field = geometric.elastic_displacement(_seed(2), H, W)
    moved = augment.warp_by_displacement(s, field)["keypoints"].numpy()
    found = np.all(np.isfinite(moved), axis=-1)
    q = moved[found]
    d = geometric.bilinear_sample(field, tf.constant(q[:, 0]), tf.constant(q[:, 1])).numpy()
    # The output at q shows the input at q + d(q), which must be the original keypoint.
    np.testing.assert_allclose(q + d, s["keypoints"].numpy()[found], atol=0.05)
    assert found.sum() == 10


# ----------------------------------------------------------------------------- swapping


def test_split_column_rules():
    w = tf.constant(W)
    # Two instruments: midpoint between clasper positions 30 and 14.
    assert swap.split_column(tf.constant(_keypoints(RIGHT_TOOL, LEFT_TOOL)), w).numpy() == 22
    # One instrument, shaft to the right: 20 px left of the claspers.
    assert swap.split_column(tf.constant(_keypoints(RIGHT_TOOL)), w).numpy() == 10
    # One instrument, shaft to the left: 20 px right of its claspers.
    assert swap.split_column(tf.constant(_keypoints(LEFT_TOOL)), w).numpy() == 34
    # Only the right clasper annotated, shaft missing: End decides the side.
    tool = [(NAN, NAN), (40, 10), (NAN, NAN), (NAN, NAN), (20, 10)]
    assert swap.split_column(tf.constant(_keypoints(tool)), w).numpy() == 60
    # No clasper annotated: the frame centre.
    assert swap.split_column(tf.constant(_keypoints()), w).numpy() == 32
    # Three instruments (claspers 10, 14, 50): the widest gap.
    third = [(10, 5)] + [(NAN, NAN)] * 4
    kp = _keypoints(LEFT_TOOL, third, [(50, 5)] + [(NAN, NAN)] * 4)
    assert swap.split_column(tf.constant(kp), w).numpy() == 32
    # Clipped to the frame.
    near_edge = [(5, 10), (5, 16), (9, 13), (20, 14), (30, 16)]
    assert swap.split_column(tf.constant(_keypoints(near_edge)), w).numpy() == 0


def test_split_column_of_a_joint_subset_uses_the_joints_it_has():
    w = tf.constant(W)
    names = ENDOVIS_SPEC.joint_names
    # LeftClasper and End only: the clasper at 30, End to its right -> 20 px left, 10.
    subset = ("LeftClasper", "End")
    columns = [names.index(n) for n in subset]
    kp = _keypoints(RIGHT_TOOL)[:, columns]
    assert swap.split_column(tf.constant(kp), w, subset).numpy() == 10
    # Two instruments: the midpoint of their LeftClasper x (30 and 14).
    kp = _keypoints(RIGHT_TOOL, LEFT_TOOL)[:, columns]
    assert swap.split_column(tf.constant(kp), w, subset).numpy() == 22
    # A clasper without any shaft-side joint: the split is at the clasper.
    kp = _keypoints(RIGHT_TOOL)[:, [names.index("RightClasper")]]
    assert swap.split_column(tf.constant(kp), w, ("RightClasper",)).numpy() == 30
    # No clasper among the joints: the frame centre, as for frames without clasper labels.
    no_clasper = ("Head", "Shaft", "End")
    kp = _keypoints(RIGHT_TOOL)[:, [names.index(n) for n in no_clasper]]
    assert swap.split_column(tf.constant(kp), w, no_clasper).numpy() == 32
    with pytest.raises(ValueError, match="keypoints hold 3 joints but joint_names names 5"):
        swap.split_column(tf.constant(kp), w)


def test_swap_ops_of_a_joint_subset_cut_where_the_full_layout_would():
    """Training on some EndoVis joints: swap sides and random swapping place their cut from the
    joints kept, the maps rendered for those joints only."""
    subset = ("LeftClasper", "RightClasper", "Shaft")
    spec = with_joints(SPEC, subset)
    columns = [ENDOVIS_SPEC.joint_index(n) for n in subset]
    full, part = _sample(RIGHT_TOOL, LEFT_TOOL), {}
    part["image"] = full["image"]
    part["keypoints"] = tf.constant(_keypoints(RIGHT_TOOL, LEFT_TOOL)[:, columns])
    part["maps"] = render_targets(part["keypoints"].numpy(), spec, (H, W))
    rolled = augment.swap_sides(part, joint_names=subset)
    np.testing.assert_array_equal(rolled["image"].numpy(),
                                  augment.swap_sides(full)["image"].numpy())
    np.testing.assert_array_equal(rolled["keypoints"].numpy(),
                                  augment.swap_sides(full)["keypoints"].numpy()[:, columns])
    policy = augment.Policy("swap_only", (("swap_sides", "random_swap"),))
    partner = {**part, "image": -part["image"]}
    drawn = set()
    for n in range(6):
        drawn.add(int(policies.stage_choices(policy, _seed(n))["stage1"]))
        out = augment.apply_policy(part, policy, _seed(n), partner=partner, joint_names=subset)
        assert out["keypoints"].shape == (3, 3, 2) and out["maps"].shape == part["maps"].shape
    assert drawn == {0, 1}


def test_swap_sides_rolls_the_right_part_first():
    s = _sample(RIGHT_TOOL, LEFT_TOOL)  # split 22
    out = augment.swap_sides(s)
    img = s["image"].numpy()
    rolled = np.concatenate([img[:, 22:], img[:, :22]], axis=1)
    np.testing.assert_array_equal(out["image"].numpy(), rolled)
    kp = out["keypoints"].numpy()
    np.testing.assert_array_equal(kp[0, :, 0], np.array(RIGHT_TOOL)[:, 0] - 22)
    np.testing.assert_array_equal(kp[1, :, 0], np.array(LEFT_TOOL)[:, 0] + W - 22)
    assert_peaks_follow(out, min_joints=10)


def _column_image(tag):
    """Channel 0 = column index / 100, channels 1, 2 = the frame's tag (constant colour)."""
    img = np.full((H, W, 3), tag, np.float32)
    img[..., 0] = np.arange(W) / 100.0
    return img


def _swap_cases(sample, partner):
    """random_swap outputs keyed by which frame gave the left part."""
    cases = {}
    for n in range(20):
        out = augment.random_swap(sample, partner, _seed(n))
        left = "sample_left" if out["image"].numpy()[0, 0, 1] == 0.5 else "partner_left"
        cases.setdefault(left, out)
    assert set(cases) == {"sample_left", "partner_left"}
    return cases


def test_random_swap_joins_complementary_parts_crop_and_pad():
    # Sample: two instruments, split 22. Partner: one instrument with its shaft right, split 10.
    a = _sample(RIGHT_TOOL, LEFT_TOOL, image=_column_image(0.5))
    b = _sample([(t[0] + 10, t[1]) for t in RIGHT_TOOL], image=_column_image(-0.5))  # split 20
    cases = _swap_cases(a, b)
    cols = np.arange(W) / 100.0

    # Sample left [0, 22) + partner right [20, 64): 66 columns, crop 1 at each outer edge.
    out = cases["sample_left"]
    img, maps = out["image"].numpy(), out["maps"].numpy()
    np.testing.assert_allclose(img[0, :21, 0], cols[1:22])
    assert np.all(img[:, :21, 1:] == 0.5)
    np.testing.assert_allclose(img[0, 21:, 0], cols[20:63])
    assert np.all(img[:, 21:, 1:] == -0.5)
    np.testing.assert_array_equal(maps[:, :21], a["maps"].numpy()[:, 1:22])
    np.testing.assert_array_equal(maps[:, 21:], b["maps"].numpy()[:, 20:63])
    kp = out["keypoints"].numpy()
    np.testing.assert_array_equal(kp[0], np.array(LEFT_TOOL, np.float32) - [1, 0])  # the sample's
    np.testing.assert_array_equal(kp[1, :, 0], np.array(RIGHT_TOOL)[:, 0] + 10 - 20 + 21)
    assert np.all(np.isnan(kp[2]))
    assert_peaks_follow(out, min_joints=10)

    # Partner left [0, 20) + sample right [22, 64): 62 columns, 2 zero columns in the middle.
    out = cases["partner_left"]
    img, maps = out["image"].numpy(), out["maps"].numpy()
    np.testing.assert_allclose(img[0, :20, 0], cols[:20])
    assert np.all(img[:, :20, 1:] == -0.5)
    assert np.all(img[:, 20:22] == -1.0) and np.all(maps[:, 20:22] == 0.0)  # black, zero maps
    np.testing.assert_allclose(img[0, 22:, 0], cols[22:])
    assert np.all(img[:, 22:, 1:] == 0.5)
    np.testing.assert_array_equal(maps[:, 22:], a["maps"].numpy()[:, 22:])
    kp = out["keypoints"].numpy()
    np.testing.assert_array_equal(kp[0], np.array(RIGHT_TOOL, np.float32))  # the sample's tool
    assert np.all(np.isnan(kp[1:]))  # the partner's tool lay in its cut-away right part
    assert_peaks_follow(out, min_joints=5)


def test_random_swap_zero_pads_the_middle_when_parts_are_short():
    a = _sample(RIGHT_TOOL, image=_column_image(0.5))  # split 10
    b = _sample(LEFT_TOOL, image=_column_image(-0.5))  # split 34
    out = _swap_cases(a, b)["sample_left"]  # [0, 10) + zeros(24) + [34, 64)
    img = out["image"].numpy()
    assert np.all(img[:, :10, 1:] == 0.5)
    assert np.all(img[:, 10:34] == -1.0) and np.all(out["maps"].numpy()[:, 10:34] == 0.0)
    assert np.all(img[:, 34:, 1:] == -0.5)
    # Both tools were cut away (a's lies right of 10, b's left of 34): no keypoint survives.
    assert np.all(np.isnan(out["keypoints"].numpy()))


# ----------------------------------------------------------------------------- photometric

PHOTOMETRIC = [
    "brightness", "contrast", "saturation", "histogram_equalization", "blur", "gaussian_noise",
    "pepper", "salt", "speckle", "random_erasing",
]


@pytest.mark.parametrize("name", PHOTOMETRIC)
def test_photometric_ops_change_only_the_image_and_stay_in_range(name):
    s = _sample(RIGHT_TOOL, LEFT_TOOL)
    op = policies.OPS[name]
    out = op(s, _seed(1))
    np.testing.assert_array_equal(out["maps"].numpy(), s["maps"].numpy())
    np.testing.assert_array_equal(out["keypoints"].numpy(), s["keypoints"].numpy())
    img = out["image"].numpy()
    assert img.shape == (H, W, 3) and img.min() >= -1.0 and img.max() <= 1.0
    assert not np.allclose(img, s["image"].numpy(), atol=1e-3)
    np.testing.assert_array_equal(op(s, _seed(1))["image"].numpy(), img)


def _image_sample(image):
    """A sample of any image size (maps and keypoints are not read by photometric ops)."""
    kp = np.full((1, 5, 2), NAN, np.float32)
    h, w = image.shape[:2]
    return {"image": tf.constant(image, tf.float32), "maps": tf.zeros([h, w, 1]),
            "keypoints": tf.constant(kp)}


def _levels(image):
    return (np.asarray(image, np.float64) + 1.0) * 127.5


def _drawn_factor(n):
    """The enhance factor f ~ U(0.7, 1) an op draws from ``_seed(n)`` (its own stateless draw)."""
    return float(tf.random.stateless_uniform([], _seed(n), minval=0.7, maxval=1.0))


def test_brightness_contrast_saturation_scale_by_the_drawn_factor():
    img = np.random.RandomState(0).uniform(-1, 1, (H, W, 3)).astype(np.float32)
    u = _levels(img)
    luma = u @ np.array([0.299, 0.587, 0.114])  # ITU-R 601, as PIL
    factors = [_drawn_factor(n) for n in range(6)]
    assert all(0.7 <= f <= 1.0 for f in factors) and np.ptp(factors) > 0.05
    for n, f in enumerate(factors):
        s = _sample(image=img)
        # PIL Brightness: blend with black; Contrast: with the mean luma; Color: with each
        # pixel's luma. f <= 1 keeps every blend inside [0, 255]: nothing is clipped.
        expected = {"brightness": f * u,
                    "contrast": luma.mean() + f * (u - luma.mean()),
                    "saturation": luma[..., None] + f * (u - luma[..., None])}
        for name, want in expected.items():
            got = _levels(policies.OPS[name](s, _seed(n))["image"].numpy())
            np.testing.assert_allclose(got, want, atol=2e-3, err_msg=f"{name} seed {n}")


def test_histogram_equalization_is_opencvs_and_flattens_the_cdf():
    rng = np.random.RandomState(1)
    # A skewed histogram: levels concentrated near black (CDF far from linear).
    levels = np.clip(255 * rng.uniform(0, 1, (H, W, 3)) ** 3, 0, 255).round().astype(np.uint8)
    out = photometric.histogram_equalization(_image_sample(levels / 127.5 - 1.0))["image"]
    out = _levels(out.numpy())
    for c in range(3):
        want = cv2.equalizeHist(np.ascontiguousarray(levels[..., c]))
        np.testing.assert_allclose(out[..., c], want, atol=1e-3, err_msg=f"channel {c}")

    def cdf_gap(values):
        """Largest |CDF(v) - v / 255| over the levels present above the lowest, the CDF being
        that of the values above the lowest level (equalisation maps the lowest to 0)."""
        v = np.sort(values.ravel())
        v = v[v > v[0]]
        at = np.unique(v)
        return np.max(np.abs(np.searchsorted(v, at, side="right") / v.size - at / 255.0))

    for c in range(3):
        assert cdf_gap(levels[..., c].astype(np.float64)) > 0.3
        # Equalised: linear up to the rounding of the lookup table to whole levels.
        assert cdf_gap(out[..., c]) <= 0.5 / 255 + 1e-9


def _laplacian_variance(image):
    """Variance of the 4-neighbour Laplacian over the interior pixels of each channel."""
    lap = (image[:-2, 1:-1] + image[2:, 1:-1] + image[1:-1, :-2] + image[1:-1, 2:]
           - 4 * image[1:-1, 1:-1])
    return float(np.var(lap))


def test_blur_is_opencvs_gaussian_and_lowers_the_laplacian_variance_by_the_kernels_factor():
    img = np.random.RandomState(2).uniform(-1, 1, (96, 96, 3)).astype(np.float32)
    laplacian = np.array([[0, 1, 0], [1, -4, 1], [0, 1, 0]], np.float64)
    sizes = set()
    for n in range(6):
        size = 5 if int(tf.random.stateless_uniform([], _seed(n), 0, 2, tf.int32)) else 3
        sizes.add(size)
        out = photometric.blur(_image_sample(img), _seed(n))["image"].numpy()
        sigma = {3: 0.8, 5: 1.1}[size]
        want = cv2.GaussianBlur(img, (size, size), sigma, borderType=cv2.BORDER_REFLECT_101)
        np.testing.assert_allclose(out, want, atol=1e-5, err_msg=f"seed {n}: {size}x{size}")
        # White noise of variance v: Laplacian variance v * sum(L^2) before the blur, and
        # v * sum((L * G)^2) after (G the 2-D kernel), interior pixels only.
        g = cv2.getGaussianKernel(size, sigma)
        lg = cv2.filter2D(np.pad(laplacian, size), -1, g @ g.T, borderType=cv2.BORDER_CONSTANT)
        factor = np.sum(lg ** 2) / np.sum(laplacian ** 2)
        ratio = _laplacian_variance(out[4:-4, 4:-4]) / _laplacian_variance(img[4:-4, 4:-4])
        assert ratio == pytest.approx(factor, rel=0.1), (size, ratio, factor)
    assert sizes == {3, 5}


def test_gaussian_noise_is_additive_with_the_stated_std():
    img = np.zeros((128, 128, 3), np.float32)  # mid grey: 0.05-std noise is never clipped
    noise = photometric.gaussian_noise(_image_sample(img), _seed(4))["image"].numpy() - img
    assert noise.std() == pytest.approx(0.05, rel=0.03)  # 49,152 values: SE 0.3 %
    assert abs(noise.mean()) < 0.002
    assert abs(np.corrcoef(noise[:, :-1].ravel(), noise[:, 1:].ravel())[0, 1]) < 0.03
    # Additive: the same draw on a brighter image moves it by the same amounts.
    bright = photometric.gaussian_noise(_image_sample(img + 0.5), _seed(4))["image"].numpy()
    np.testing.assert_allclose(bright - 0.5, noise, atol=1e-6)


@pytest.mark.parametrize("name, value", [("pepper", -1.0), ("salt", 1.0)])
def test_pepper_and_salt_set_five_percent_of_the_values_to_the_extreme(name, value):
    img = np.random.RandomState(5).uniform(-0.9, 0.9, (128, 128, 3)).astype(np.float32)
    out = policies.OPS[name](_image_sample(img), _seed(5))["image"].numpy()
    hit = out != img
    np.testing.assert_array_equal(out[hit], value)
    # 49,152 values, each hit with probability 0.05: SE 0.1 %.
    assert hit.mean() == pytest.approx(0.05, abs=0.004)
    # Each channel value independently: a pixel has some channel hit with 1 - 0.95^3.
    assert hit.any(axis=-1).mean() == pytest.approx(1 - 0.95 ** 3, abs=0.008)


def test_speckle_is_multiplicative_with_the_stated_std():
    unit = np.empty((128, 128, 3), np.float32)
    unit[:, :64], unit[:, 64:] = 0.2, 0.6  # [0, 1] intensities; 0.6 * (1 + n) < 1 up to 6.7 std
    unit[0, 0] = 0.0
    out = photometric.speckle(_image_sample(unit * 2 - 1), _seed(6))["image"].numpy()
    out_unit = (out + 1) / 2
    for band in (slice(0, 64), slice(64, 128)):
        v = unit[1:, band]
        relative = (out_unit[1:, band] - v) / v  # n of v + v * n
        assert relative.std() == pytest.approx(0.1, rel=0.04)
        assert abs(relative.mean()) < 0.004
    # Multiplicative: the absolute change scales with the intensity (0.6 / 0.2 = 3), and black
    # stays black.
    dark, light = (np.std(out_unit[1:, b] - unit[1:, b]) for b in (slice(0, 64), slice(64, 128)))
    assert light / dark == pytest.approx(3.0, rel=0.06)
    assert out[0, 0].tolist() == [-1.0, -1.0, -1.0]


def _erasing_draws(n, h, w):
    """(rect height, rect width, top, left, area fraction, aspect) random erasing draws from
    ``_seed(n)``: its four split seeds, area ~ U(0.02, 0.4) * h * w, aspect ~ U(0.3, 1/0.3),
    sides sqrt(area * aspect) x sqrt(area / aspect) rounded and clipped to the frame."""
    s_area, s_aspect, s_pos, _ = tf.unstack(tf.random.experimental.stateless_split(_seed(n), 4))
    fraction = float(tf.random.stateless_uniform([], s_area, 0.02, 0.4))
    aspect = float(tf.random.stateless_uniform([], s_aspect, 0.3, 1 / 0.3))
    area = fraction * h * w
    rh = int(min(max(round(math.sqrt(area * aspect)), 1), h))
    rw = int(min(max(round(math.sqrt(area / aspect)), 1), w))
    pos = tf.random.stateless_uniform([2], s_pos).numpy()
    return rh, rw, int(pos[0] * (h - rh + 1)), int(pos[1] * (w - rw + 1)), fraction, aspect


def test_random_erasing_fills_a_rectangle_of_the_drawn_size_with_uniform_noise():
    h, w = 64, 128
    img = np.zeros((h, w, 3), np.float32)
    fractions, aspects = [], []
    for n in range(12):
        rh, rw, top, left, fraction, aspect = _erasing_draws(n, h, w)
        fractions.append(fraction)
        aspects.append(aspect)
        out = photometric.random_erasing(_image_sample(img), _seed(n))["image"].numpy()
        erased = np.any(out != 0.0, axis=-1)
        want = np.zeros((h, w), bool)
        want[top:top + rh, left:left + rw] = True
        np.testing.assert_array_equal(erased, want, err_msg=f"seed {n}")
        fill = out[want]
        assert fill.min() >= -1.0 and fill.max() <= 1.0
        if fill.size >= 500:  # uniform on [-1, 1]: mean 0, std 1 / sqrt(3)
            assert abs(fill.mean()) < 0.1 and fill.std() == pytest.approx(3 ** -0.5, rel=0.1)
        # Unless clipped to the frame, the rectangle has the drawn area and aspect ratio.
        if rh < h and rw < w:
            assert rh * rw == pytest.approx(fraction * h * w, rel=1 / min(rh, rw))
            assert rh / rw == pytest.approx(aspect, rel=1 / min(rh, rw))
    assert 0.02 <= min(fractions) and max(fractions) <= 0.4 and np.ptp(fractions) > 0.2
    assert 0.3 <= min(aspects) and max(aspects) <= 1 / 0.3


# ----------------------------------------------------------------------------- policies


def test_unknown_policy_lists_the_names():
    with pytest.raises(ValueError, match="endovis_elastic.*rmit_heavy.*geometric"):
        augment.apply_policy(_sample(RIGHT_TOOL), "heavy", _seed(0))


def test_random_swap_policy_requires_a_partner():
    assert augment.policy_needs_partner("endovis")
    assert not augment.policy_needs_partner("endovis_elastic")
    assert not augment.policy_needs_partner("endovis_no_random_swap")
    assert not augment.policy_needs_partner("endovis_heavy")
    with pytest.raises(ValueError, match="needs a partner"):
        augment.apply_policy(_sample(RIGHT_TOOL), "endovis", _seed(0))


def test_none_policy_is_identity_and_stage_choices_cover_the_stages():
    s = _sample(RIGHT_TOOL)
    assert augment.apply_policy(s, "none", _seed(0)) is s
    assert augment.stage_choices("none", _seed(0)) == {}
    seen = {1: set(), 2: set(), 3: set()}
    for n in range(60):
        choices = augment.stage_choices("rmit_heavy", _seed(n))
        for k in (1, 2, 3):
            seen[k].add(int(choices[f"stage{k}"]))
    assert seen == {1: set(range(3)), 2: set(range(3)), 3: set(range(11))}


@pytest.mark.slow
def test_policy_dispatch_under_tf_function_is_deterministic_and_tracks_keypoints():
    s = _sample(RIGHT_TOOL, LEFT_TOOL)
    partner = _sample([(t[0] + 10, t[1]) for t in RIGHT_TOOL], seed=1)
    # "endovis" runs in graph mode in the tf.data test below.
    for name, graph in (("rmit_heavy", True), ("endovis", False), ("endovis_elastic", False),
                        ("geometric", False)):
        def run(x, p, seed, name=name):
            return augment.apply_policy(x, name, seed, p)

        run = tf.function(run) if graph else run
        first = _np(run(s, partner, _seed(4)))
        again = _np(run(s, partner, _seed(4)))
        for key in first:
            np.testing.assert_array_equal(first[key], again[key])
        outputs = [first] + [_np(run(s, partner, _seed(n))) for n in (5, 6, 7)]
        assert any(not np.array_equal(o["image"], first["image"]) for o in outputs[1:])
        for o in outputs:
            assert_peaks_follow({k: tf.constant(v) for k, v in o.items()}, min_joints=1)


@pytest.mark.slow
def test_uses_partner_matches_the_random_swap_draw_in_a_tf_data_map():
    a = _sample(RIGHT_TOOL, image=np.full((H, W, 3), 0.5, np.float32))
    # Interpolating a's 0.5 with the black fill never exceeds 0.5: values > 0.6 are b's.
    b = _sample(LEFT_TOOL, image=np.full((H, W, 3), 0.9, np.float32))
    stage2 = policies.policy_stages("endovis")[1]

    def augment_one(seed):
        partner = augment.lazy_partner("endovis", seed, lambda: b, a)
        out = augment.apply_policy(a, "endovis", seed, partner)
        return out["image"], augment.uses_partner("endovis", seed)

    seeds = tf.stack([tf.range(20, dtype=tf.int64), tf.fill([20], tf.constant(7, tf.int64))], 1)
    results = list(tf.data.Dataset.from_tensor_slices(seeds).map(augment_one).as_numpy_iterator())
    drawn = 0
    for (image, used), seed in zip(results, seeds):
        choice = int(augment.stage_choices("endovis", seed)["stage2"])
        assert bool(used) == (stage2[choice] == "random_swap")
        assert bool(used) == bool(np.any(image > 0.6))  # partner pixels present
        drawn += bool(used)
    assert 0 < drawn < 20


@pytest.mark.slow
def test_ops_accept_unknown_static_image_size():
    signature = {
        "image": tf.TensorSpec([None, None, 3], tf.float32),
        "maps": tf.TensorSpec([None, None, 9], tf.float32),
        "keypoints": tf.TensorSpec([3, 5, 2], tf.float32),
    }
    s = _sample(RIGHT_TOOL, LEFT_TOOL)
    names = ("translate", "rotate20", "elastic", "swap_sides", "blur", "histogram_equalization",
             "random_erasing")

    @tf.function(input_signature=[signature])
    def graph(x):
        return [policies.OPS[name](x, _seed(2)) for name in names]

    for name, got in zip(names, graph(s)):
        want = _np(policies.OPS[name](s, _seed(2)))
        for key in want:
            np.testing.assert_allclose(got[key].numpy(), want[key], atol=1e-5, err_msg=name)


def test_policy_without_keypoint_ops_drops_the_swaps():
    reduced = augment.policy_without_keypoint_ops("endovis")
    assert reduced.stages == (("none", "hflip", "vflip"), ("translate", "rotate20", "none"))
    assert not augment.policy_needs_partner(reduced)
    assert augment.policy_without_keypoint_ops("rmit_heavy") is augment.POLICIES["rmit_heavy"]
    empty_kp = np.full((3, 5, 2), NAN, np.float32)
    s = {"image": tf.zeros([H, W, 3]), "maps": tf.zeros([H, W, 9]),
         "keypoints": tf.constant(empty_kp)}
    out = augment.apply_policy(s, reduced, _seed(3))
    assert out["image"].shape == (H, W, 3) and np.all(np.isnan(out["keypoints"].numpy()))


def test_policy_rejects_unknown_ops():
    with pytest.raises(ValueError, match="unknown ops \\['twirl'\\]"):
        augment.Policy("mine", (("none", "twirl"),))


@pytest.mark.parametrize("name", ["translate", "rotate20", "rotate10", "elastic", "random_swap"])
def test_random_geometric_ops_are_deterministic_given_the_seed(name):
    s = _sample(RIGHT_TOOL, LEFT_TOOL)
    partner = _sample([(t[0] + 10, t[1]) for t in RIGHT_TOOL], seed=1)

    def run(n):
        if name == "random_swap":
            return _np(augment.random_swap(s, partner, _seed(n)))
        return _np(policies.OPS[name](s, _seed(n)))

    first = run(1)
    for key, value in run(1).items():
        np.testing.assert_array_equal(value, first[key])
    assert any(not np.array_equal(run(n)["image"], first["image"]) for n in (2, 3, 4))


@pytest.mark.slow
def test_the_preview_command_titles_stand_in_frames_synthetic(run_in_process, monkeypatch,
                                                              smoke_endovis_root, tmp_path):
    from ssl_pose import viz

    proc = run_in_process("preview_augment", f"--output={tmp_path / 'preview.jpg'}",
                          expect_ok=False)
    assert proc.returncode == 1 and "expected a .png file name" in proc.stderr
    drawn, sheet = [], viz.contact_sheet

    def recording_sheet(images, columns, captions=None, **kwargs):
        drawn.extend(captions)
        return sheet(images, columns, captions, **kwargs)

    monkeypatch.setattr(viz, "contact_sheet", recording_sheet)
    output = tmp_path / "preview.png"
    proc = run_in_process("preview_augment", f"--data_root={smoke_endovis_root}",
                          "--samples=1", "--ops=hflip", f"--output={output}")
    assert "(1 ops x 1 frames, SYNTHETIC stand-in" in proc.stdout
    assert drawn == ["SYNTHETIC frame 1: input", "SYNTHETIC frame 1: hflip"]
    grid = cv2.imread(str(output))
    assert grid is not None and grid.shape[1] > grid.shape[0]  # two tiles side by side

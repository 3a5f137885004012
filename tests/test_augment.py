"""Augmentation ops and policies on tiny 32 x 64 samples.

The tiny spec renders targets with frame = input (scale 1) and sigma 3 px, so a joint map's
peak sits exactly on its keypoint; "keypoints move with the pixels" is checked by rendering
targets, applying an op to (image, maps, keypoints) and finding the transformed maps' peak at
each transformed keypoint.
"""
import dataclasses
import math

import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.config import ENDOVIS_SPEC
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


def test_enhance_factors_follow_pil_definitions():
    img = np.random.RandomState(0).uniform(-1, 1, (H, W, 3)).astype(np.float32)
    s = _sample(image=img)
    u = (img + 1) * 127.5
    for n in range(3):
        got = (photometric.brightness(s, _seed(n))["image"].numpy() + 1) * 127.5
        f = got[u > 10] / u[u > 10]
        assert np.ptp(f) < 1e-4 and 0.7 <= f.mean() <= 1.0
        luma = u @ np.array([0.299, 0.587, 0.114], np.float32)
        got = (photometric.contrast(s, _seed(n))["image"].numpy() + 1) * 127.5
        f = (got - luma.mean()) / (u - luma.mean())
        assert np.ptp(f[np.abs(u - luma.mean()) > 10]) < 1e-3 and 0.7 <= np.median(f) <= 1.0
    gray = np.repeat(img[..., :1], 3, axis=-1)
    out = photometric.saturation(_sample(image=gray), _seed(0))["image"].numpy()
    np.testing.assert_allclose(out, gray, atol=1e-5)


def test_histogram_equalization_hand_computed_lut_and_constant_channel():
    levels = np.array([10, 10, 10, 20, 30, 40], np.float32)
    img = np.stack([levels, levels[::-1], np.full(6, 100.0)], axis=-1)[None] / 127.5 - 1.0
    kp = np.full((1, 5, 2), NAN, np.float32)
    s = {"image": tf.constant(img), "maps": tf.zeros([1, 6, 1]), "keypoints": tf.constant(kp)}
    out = (photometric.histogram_equalization(s)["image"].numpy()[0] + 1.0) * 127.5
    # cdf(10, 20, 30, 40) = 3, 4, 5, 6, cdf_min = 3: lut = 255 * (0, 1, 2, 3) / 3.
    np.testing.assert_allclose(out[:, 0], [0, 0, 0, 85, 170, 255], atol=1e-3)
    np.testing.assert_allclose(out[:, 1], [255, 170, 85, 0, 0, 0], atol=1e-3)
    np.testing.assert_allclose(out[:, 2], 100.0, atol=1e-3)


def test_blur_is_opencv_gaussian_3x3_or_5x5():
    img = -np.ones((H, W, 3), np.float32)
    img[16, 32] = 1.0
    centres = set()
    for n in range(8):
        out = photometric.blur(_sample(image=img), _seed(n))["image"].numpy()
        centres.add(round(float(out[16, 32, 0]), 4))
        np.testing.assert_allclose((out + 1).sum(axis=(0, 1)), 2.0, rtol=1e-5)  # mass kept
    # 1-D centre weights: 3x3 sigma 0.8 -> 1 / (1 + 2 e^{-1/1.28}); 5x5 sigma 1.1 ->
    # 1 / (1 + 2 e^{-1/2.42} + 2 e^{-4/2.42}); the impulse keeps 2 * c^2 above -1.
    c3 = 1 / (1 + 2 * math.exp(-1 / 1.28))
    c5 = 1 / (1 + 2 * math.exp(-1 / 2.42) + 2 * math.exp(-4 / 2.42))
    assert centres == {round(-1 + 2 * c3 ** 2, 4), round(-1 + 2 * c5 ** 2, 4)}


def test_pepper_and_salt_set_about_five_percent_of_values():
    s = _sample(image=np.zeros((H, W, 3), np.float32))
    for op, value in ((photometric.pepper, -1.0), (photometric.salt, 1.0)):
        img = op(s, _seed(3))["image"].numpy()
        changed = img != 0.0
        assert np.all(img[changed] == value)
        assert 0.03 < changed.mean() < 0.07


def test_random_erasing_fills_one_rectangle_with_noise():
    s = _sample(image=np.zeros((H, W, 3), np.float32))
    for n in range(5):
        img = photometric.random_erasing(s, _seed(n))["image"].numpy()
        rows, cols = np.nonzero(np.any(img != 0.0, axis=-1))
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        assert np.all(img[r0:r1, c0:c1] != 0.0)  # a full rectangle of noise
        assert 0.02 * H * W * 0.5 <= (r1 - r0) * (c1 - c0) <= 0.4 * H * W * 1.5


# ----------------------------------------------------------------------------- policies


def test_unknown_policy_lists_the_names():
    with pytest.raises(ValueError, match="endovis_elastic.*rmit_heavy.*geometric"):
        augment.apply_policy(_sample(RIGHT_TOOL), "heavy", _seed(0))


def test_random_swap_policy_requires_a_partner():
    assert augment.policy_needs_partner("endovis")
    assert not augment.policy_needs_partner("endovis_elastic")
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

"""Post-processing: settings, each multi-instrument step on tiny hand-made maps, the parsers."""
import dataclasses

import cv2
import numpy as np
import pytest
from scipy import ndimage

from ssl_pose.config import ENDOVIS_SPEC, RMIT_SPEC, with_joints
from ssl_pose.data.targets import render_targets
from ssl_pose.evaluation import scaled_postprocess, shared_joints
from ssl_pose.postprocess import PostprocessSettings, parse_multi, parse_single, postprocess
from ssl_pose.postprocess import multi
from ssl_pose.postprocess.common import flushed_copy
from ssl_pose.postprocess.multi import Candidates

SETTINGS = PostprocessSettings()
# 2x downscale both axes: map pixel (row r, col c) -> frame (x, y) = (2c + 0.5, 2r + 0.5).
TINY_RMIT = dataclasses.replace(RMIT_SPEC, frame_size=(20, 40), input_size=(10, 20))


def _peak_maps(shape, peaks):
    """Float32 zeros with value v at each (row, col, channel, v)."""
    maps = np.zeros(shape, np.float32)
    for r, c, ch, v in peaks:
        maps[r, c, ch] = v
    return maps


def _gaussian(shape, row, col, sigma=4.0):
    rr, cc = np.mgrid[:shape[0], :shape[1]]
    return np.exp(-((rr - row) ** 2 + (cc - col) ** 2) / sigma ** 2).astype(np.float32)


def _sizes(settings):
    return (settings.single_blur_ksize, settings.multi_blur_ksize, settings.boost_blur_ksize,
            settings.nms_window, settings.tv_boost_band)


# The paper's post-processing at each dataset's own paper input (section "Post-processing"):
# EndoVis 256 x 320: 21 x 21 blurs, 20 x 20 NMS window, uncertain TV band 700-1000; RMIT
# 288 x 384 and Table 2's 128 x 128 crops: the 5 x 5 blur. No pick window exists (candidates
# are taken by confidence). The fields a dataset does not use keep the defaults.
@pytest.mark.parametrize("spec, size, crops", [
    (ENDOVIS_SPEC, (256, 320), False), (RMIT_SPEC, (288, 384), False),
    (RMIT_SPEC, (128, 128), True)])
def test_each_dataset_at_its_paper_size_gets_the_papers_post_processing(spec, size, crops):
    resolved = scaled_postprocess(PostprocessSettings(), spec, size, True, crops)
    assert _sizes(resolved) == (5, 21, 21, 20, (700.0, 1000.0))
    # sigma 0 lets OpenCV derive 3.5 for a 21 kernel (1.1 for 5), as the paper's code.
    np.testing.assert_allclose(cv2.getGaussianKernel(21, resolved.blur_sigma),
                               cv2.getGaussianKernel(21, 3.5))


# At another size, every length is multiplied by sqrt(area / paper area), rounded half up,
# an even kernel size then made odd; the TV band is multiplied by the same factor.
@pytest.mark.parametrize("spec, size, crops, expected", [
    # EndoVis 128 x 160: factor 1/2. 5 -> 2.5 -> 3; 21 -> 10.5 -> 11; 20 -> 10; 350, 500.
    (ENDOVIS_SPEC, (128, 160), False, (3, 11, 11, 10, (350.0, 500.0))),
    # RMIT 96 x 128: factor 1/3. 5 -> 1.67 -> 2 -> 3; 21 -> 7; 20 -> 6.67 -> 7.
    (RMIT_SPEC, (96, 128), False, (3, 7, 7, 7, (700 / 3, 1000 / 3))),
    # Crops 32 x 32: factor 1/4. 5 -> 1.25 -> 1; 21 -> 5.25 -> 5; 20 -> 5; 175, 250.
    (RMIT_SPEC, (32, 32), True, (1, 5, 5, 5, (175.0, 250.0))),
    # RMIT 256 x 320 is not RMIT's paper size: factor f = sqrt(81920 / 110592) = 0.8607.
    # 5 -> 4.30 -> 4 -> 5; 21 -> 18.07 -> 18 -> 19; 20 -> 17.2 -> 17.
    (RMIT_SPEC, (256, 320), False,
     (5, 19, 19, 17, (700 * (81920 / 110592) ** 0.5, 1000 * (81920 / 110592) ** 0.5)))])
def test_other_sizes_scale_from_the_datasets_own_paper_size(spec, size, crops, expected):
    resolved = scaled_postprocess(PostprocessSettings(), spec, size, True, crops)
    assert _sizes(resolved)[:4] == expected[:4]
    np.testing.assert_allclose(resolved.tv_boost_band, expected[4], rtol=1e-5)
    kept = scaled_postprocess(PostprocessSettings(), spec, size, False, crops)
    assert _sizes(kept)[:4] == (5, 21, 21, 20) and kept.tv_boost_band == resolved.tv_boost_band


def test_a_joint_subset_keeps_the_base_thresholds_of_its_joints():
    """The base thresholds are stated per EndoVis joint (LeftClasper 0.2, the others 0.1)."""
    spec = with_joints(ENDOVIS_SPEC, ["LeftClasper", "Shaft", "End"])
    assert scaled_postprocess(SETTINGS, spec, (256, 320), True).nms_base_thresholds == (
        0.2, 0.1, 0.1)
    custom = PostprocessSettings(nms_base_thresholds=(0.5, 0.15, 0.2, 0.3, 0.4))
    pair = with_joints(ENDOVIS_SPEC, ["RightClasper", "End"])
    assert scaled_postprocess(custom, pair, (128, 160), True).nms_base_thresholds == (0.15, 0.4)
    # Settings that already hold one value per joint, and the full layout, stay as given.
    three = PostprocessSettings(nms_base_thresholds=(0.3, 0.25, 0.05))
    assert scaled_postprocess(three, spec, (256, 320), True).nms_base_thresholds == (
        0.3, 0.25, 0.05)
    assert scaled_postprocess(custom, ENDOVIS_SPEC, (256, 320), True) == custom


def test_a_joint_subset_with_limbs_is_parsed_into_its_instruments():
    """Head, Shaft and End keep two limbs, so their frames take the multi-instrument parse."""
    spec = with_joints(ENDOVIS_SPEC, ["Head", "Shaft", "End"])
    assert spec.num_limbs == 2
    # (x, y) in the 256 x 320 maps' pixels: one instrument from the right, one from the left.
    tools = np.array([[(200, 100), (250, 120), (310, 150)],
                      [(110, 180), (60, 190), (10, 220)]], np.float32)
    maps = render_targets(tools, spec, spec.input_size).numpy()
    found = postprocess(maps, spec, scaled_postprocess(SETTINGS, spec, spec.input_size, True))
    assert len(found) == 2
    # Back in 576 x 720 frame pixels, 2.25 per map pixel: at the maps' own peaks.
    got = sorted((instrument.keypoints for instrument in found), key=lambda k: k[0, 0])
    np.testing.assert_allclose(np.stack(got), (tools[::-1] + 0.5) * 2.25 - 0.5, atol=1e-6)


@pytest.mark.parametrize("field, value, message", [
    ("multi_blur_ksize", 20, "odd"), ("nms_window", 0, ">= 1"), ("min_limb_samples", 1, ">= 2"),
    ("blur_border", "wrap", "constant"),
    ("tv_boost_band", (1000.0, 700.0), "low <= high"), ("max_instruments", 0, ">= 1"),
    ("parse", "greedy", r"parse='greedy': expected one of \('paper', 'extended'\)")])
def test_bad_settings_are_refused(field, value, message):
    with pytest.raises(ValueError, match=message):
        PostprocessSettings(**{field: value})


def test_parse_single_maps_the_argmax_to_frame_pixels():
    maps = _peak_maps((10, 20, 4),
                      [(3, 7, 0, 1.0), (0, 0, 1, 1.0), (9, 19, 2, 1.0), (5, 10, 3, 1.0)])
    (instrument,) = parse_single(maps, TINY_RMIT)
    np.testing.assert_allclose(instrument.keypoints,
                               [[14.5, 6.5], [0.5, 0.5], [38.5, 18.5], [20.5, 10.5]])
    assert instrument.keypoints.dtype == np.float64


@pytest.mark.parametrize("maps, message", [
    (np.zeros((10, 20)), r"\(height, width, 4\), got \(10, 20\)"),
    (np.zeros((10, 20, 3)), r"\(height, width, 4\), got \(10, 20, 3\)"),
    (np.full((10, 20, 4), np.nan), "NaN or Inf")])
def test_parse_single_refuses_bad_maps(maps, message):
    with pytest.raises(ValueError, match=message):
        parse_single(maps, TINY_RMIT)


def test_input_size_must_match_the_maps():
    with pytest.raises(ValueError, match=r"input_size=\(11, 20\) does not match"):
        parse_single(np.zeros((10, 20, 4)), TINY_RMIT, input_size=(11, 20))


def test_peak_thresholds_follow_the_formula():
    blurred = np.zeros((10, 10, 5), np.float32)
    blurred[..., 0] = 0.01  # 4 * 0.01 < base 0.2 -> 0.2
    blurred[..., 1] = 0.1   # 4 * 0.1 = 0.4 -> capped at 0.3
    blurred[..., 2] = 0.06  # 4 * 0.06 = 0.24 > base 0.1 -> 0.24
    np.testing.assert_allclose(multi.peak_thresholds(blurred, SETTINGS),
                               [0.2, 0.3, 0.24, 0.1, 0.1], rtol=1e-6)


def test_nms_keeps_separate_peaks_and_drops_weak_or_dominated_ones():
    maps = np.zeros((60, 60, 5), np.float32)
    maps[..., 0] = _gaussian((60, 60), 10, 10) + _gaussian((60, 60), 10, 45)  # 35 px apart: both
    maps[30, 30, 1], maps[30, 36, 1] = 1.0, 0.6  # 6 px apart: the weaker one is suppressed
    maps[..., 2] = 0.05 * _gaussian((60, 60), 30, 30)  # below the 0.1 threshold: none
    rows, cols, channels = np.unravel_index(multi.nms_peaks(maps, SETTINGS), maps.shape)
    assert sorted(zip(rows.tolist(), cols.tolist(), channels.tolist())) == [
        (10, 10, 0), (10, 45, 0), (30, 30, 1)]


@pytest.mark.parametrize("window", [2, 3, 4, 20, 21])
def test_nms_matches_scipys_maximum_filter(window):
    # An independent reference: scipy's maximum filter (the original's; its even windows span
    # offsets [-w/2, w/2 - 1] like cv2.dilate's) on smooth noise, a quantised copy with
    # plateaus and a constant map (more 3 x 3 maxima than the two-stage search checks).
    rng = np.random.default_rng(window)
    smooth = cv2.GaussianBlur(rng.normal(size=(48, 64, 5)).astype(np.float32), (0, 0), 2.0) * 8
    settings = PostprocessSettings(nms_window=window)
    for maps in (smooth, np.round(smooth * 4) / 4, np.full((48, 64, 5), 0.5, np.float32)):
        is_max = maps == ndimage.maximum_filter(maps, size=(window, window, 1), mode="reflect")
        expected = np.flatnonzero(is_max & (maps >= multi.peak_thresholds(maps, settings)))
        assert len(expected) > 0
        np.testing.assert_array_equal(multi.nms_peaks(maps, settings), expected)


def test_top_k_takes_the_most_confident_once_each():
    blurred = np.zeros((40, 200, 1), np.float32)
    values = [0.3, 0.9, 0.5, 0.7, 0.2, 0.8, 0.6]  # 7 peaks 25 px apart, raster order
    for i, v in enumerate(values):
        blurred[5, 10 + 25 * i, 0] = v
    blurred[30, 100, 0] = blurred[30, 101, 0] = 0.95  # a plateau of two equal peaks
    peaks = np.flatnonzero(blurred)
    (c,) = multi.top_k_candidates(blurred, peaks, SETTINGS)
    np.testing.assert_allclose(c.confidence, [0.95, 0.9, 0.8, 0.7, 0.6])
    assert c.rows_cols.tolist() == [[30, 100], [5, 35], [5, 135], [5, 85], [5, 160]]


def test_high_boost_only_inside_the_band():
    maps = np.zeros((41, 41, 1), np.float32)
    maps[20, 20, 0] = 1.0
    assert multi.high_boost(maps, None, SETTINGS) is maps
    assert multi.high_boost(maps, 700.0, SETTINGS) is maps  # open interval
    boosted = multi.high_boost(maps, 800.0, SETTINGS)
    centre = cv2.getGaussianKernel(21, 0)[10, 0] ** 2  # the 2-D kernel's centre weight
    assert boosted[20, 20, 0] == pytest.approx(2.0 - centre, rel=1e-5)
    flat = np.full((41, 41, 1), 0.5, np.float32)
    assert multi.high_boost(flat, 800.0, SETTINGS)[20, 20, 0] == pytest.approx(0.5, rel=1e-5)


def test_the_filters_on_channel_slices_equal_them_on_copies():
    rng = np.random.default_rng(0)
    maps = rng.normal(0.0, 0.3, (40, 48, 9)).astype(np.float32)
    maps[::3, ::5] = 1e-35  # below 1e-30: counts as 0 (and keeps the blur out of subnormals)
    for tv, settings in ((None, SETTINGS), (800.0, SETTINGS),
                         (800.0, PostprocessSettings(boost_blur_ksize=5))):
        blurred = multi.blur_joint_maps(maps, settings, slice(0, 5))
        limbs = multi.high_boost(maps, tv, settings, slice(5, None))
        np.testing.assert_array_equal(blurred,
                                      multi.blur_joint_maps(maps[..., :5].copy(), settings))
        np.testing.assert_array_equal(limbs, multi.high_boost(maps[..., 5:].copy(), tv, settings))
        assert (blurred.flags.c_contiguous and blurred.shape == (40, 48, 5)
                and limbs.shape == (40, 48, 4))


def test_flushed_copy_zeroes_magnitudes_below_1e_30_of_the_chosen_channels():
    maps = np.full((3, 4, 6), 0.5, np.float32)
    maps[0, 0, 4] = 1e-31
    maps[0, 1, 4] = -1e-38
    maps[0, 2, 4] = np.nextafter(np.float32(1e-30), np.float32(0))
    maps[0, 3, 4] = 1e-30
    maps[1, 0, 5] = -1e-30
    out = flushed_copy(maps[:, ::-1], slice(3, None))  # a non-contiguous view
    assert out.shape == (3, 4, 3) and out.flags.c_contiguous and out.dtype == np.float32
    assert out[0, ::-1, 1].tolist() == [0.0, 0.0, 0.0, np.float32(1e-30)]
    assert out[1, -1, 2] == np.float32(-1e-30) and np.count_nonzero(out == 0.5) == out.size - 5
    assert maps[0, 0, 4] == np.float32(1e-31)  # the input is not modified


def test_all_limb_scores_equal_one_limb_at_a_time():
    rng = np.random.default_rng(3)
    limb_maps = rng.random((30, 40, 3)).astype(np.float32)
    ends_a = [rng.integers(0, 30, (n, 2)) for n in (3, 0, 2)]
    ends_b = [rng.integers(0, 30, (n, 2)) for n in (4, 2, 1)]
    together = multi.all_limb_scores(ends_a, ends_b, limb_maps, SETTINGS)
    assert [m.shape for m in together] == [(3, 4), (0, 2), (2, 1)]
    for i, m in enumerate(together):
        alone = multi.limb_scores(ends_a[i], ends_b[i], limb_maps[..., i], SETTINGS)
        np.testing.assert_array_equal(m, alone)
    # An independent line integral: scipy's bilinear interpolation at evenly spaced points.
    a, b = ends_a[2][1].astype(float), ends_b[2][0].astype(float)
    count = max(2, int(np.ceil(np.linalg.norm(b - a))) + 1)
    points = np.linspace(a, b, count).T
    expected = ndimage.map_coordinates(limb_maps[..., 2].astype(np.float64), points, order=1).mean()
    assert together[2][1, 0] == pytest.approx(expected, rel=1e-6)


def test_limb_scores_sample_along_the_segment_in_row_col_order():
    limb_map = np.zeros((12, 24), np.float32)
    limb_map[5, 2:21] = 1.0  # a horizontal limb on row 5, columns 2..20
    a = np.array([[5, 2], [2, 10]])      # (row, col)
    b = np.array([[5, 20], [9, 10]])
    scores = multi.limb_scores(a, b, limb_map, SETTINGS)
    assert scores[0, 0] == pytest.approx(1.0)  # along the line: every sample is 1
    # Vertical segment rows 2..9 at column 10: 8 samples (length 7 -> ceil + 1), one on row 5.
    assert scores[1, 1] == pytest.approx(1 / 8)
    assert multi.limb_scores(a, np.zeros((0, 2), int), limb_map, SETTINGS).shape == (2, 0)


def test_limb_scores_interpolate_between_pixels():
    limb_map = np.zeros((3, 3), np.float32)
    limb_map[1, 1] = 1.0
    # (0, 0) -> (2, 2): 4 samples at t = 0, 1/3, 2/3, 1; bilinear values 0, 4/9, 4/9, 0.
    score = multi.limb_scores(np.array([[0, 0]]), np.array([[2, 2]]), limb_map, SETTINGS)
    assert score[0, 0] == pytest.approx((4 / 9 + 4 / 9) / 4)


def test_assign_limbs_maximises_and_drops_weak_pairs():
    pairs = multi.assign_limbs(np.array([[0.9, 0.5], [0.6, 0.05]]), SETTINGS)
    assert (pairs.index_a.tolist(), pairs.index_b.tolist()) == ([0, 1], [1, 0])  # 1.1 > 0.95
    pairs = multi.assign_limbs(np.array([[0.9, 0.0], [0.0, 0.05]]), SETTINGS)
    assert (pairs.index_a.tolist(), pairs.index_b.tolist(), pairs.score.tolist()) == (
        [0], [0], [0.9])
    assert multi.assign_limbs(np.zeros((0, 3)), SETTINGS).index_a.size == 0


def _render(instruments_xy, shape=(256, 320), spec=ENDOVIS_SPEC):
    """Target-like maps from (I, 5, 2) (x, y) map-pixel keypoints (NaN = missing): Gaussians
    of sigma 8 at the joints, a line Gaussian along each limb segment."""
    rr, cc = np.mgrid[:shape[0], :shape[1]].astype(np.float32)
    maps = np.zeros(shape + (spec.num_maps,), np.float32)
    for xy in instruments_xy:
        for j, (x, y) in enumerate(xy):
            if np.isfinite(x):
                maps[..., j] += np.exp(-((cc - x) ** 2 + (rr - y) ** 2) / 64.0)
        for k, (a, b) in enumerate(spec.limbs):
            if np.isfinite(xy[[a, b]]).all():
                p, q = xy[a], xy[b]
                t = np.clip(((cc - p[0]) * (q[0] - p[0]) + (rr - p[1]) * (q[1] - p[1]))
                            / ((q - p) ** 2).sum(), 0, 1)
                d2 = (cc - p[0] - t * (q[0] - p[0])) ** 2 + (rr - p[1] - t * (q[1] - p[1])) ** 2
                maps[..., spec.num_joints + k] += np.exp(-d2 / 64.0)
    return maps


# Two instruments entering from the left and right, joints at integer map pixels (x, y).
LEFT = np.array([[100, 60], [100, 80], [80, 70], [50, 70], [15, 70]], float)
RIGHT = np.array([[220, 180], [220, 200], [240, 190], [270, 190], [300, 190]], float)


def _to_map_px(keypoints):
    s = 720 / 320  # EndoVis frame px per map px, both axes
    return (keypoints + 0.5) / s - 0.5


def test_parse_multi_recovers_two_instruments():
    found = parse_multi(_render([LEFT, RIGHT]), None, ENDOVIS_SPEC)
    assert len(found) == 2
    got = sorted((_to_map_px(i.keypoints) for i in found), key=lambda k: k[0, 0])
    np.testing.assert_allclose(got[0], LEFT, atol=1e-6)
    np.testing.assert_allclose(got[1], RIGHT, atol=1e-6)
    assert found[0].score >= found[1].score > 0


EXTENDED = PostprocessSettings(parse="extended")
# Two instruments whose claspers touch: their clasper peaks merge into one per clasper joint.
TOUCHING_A = np.array([[150, 100], [150, 110], [120, 105], [80, 105], [15, 105]], float)
TOUCHING_B = np.array([[152, 101], [152, 111], [185, 106], [230, 106], [300, 106]], float)


def test_the_papers_parse_gives_a_merged_joint_to_one_instrument_only():
    found = parse_multi(_render([TOUCHING_A, TOUCHING_B]), None, ENDOVIS_SPEC)
    assert len(found) == 2
    got = sorted((_to_map_px(i.keypoints) for i in found), key=lambda k: k[4, 0])
    for kp, truth in zip(got, (TOUCHING_A, TOUCHING_B)):  # head, shaft, end of each
        np.testing.assert_allclose(kp[2:], truth[2:], atol=1e-6)
    claspers = np.stack([kp[:2] for kp in got])  # (2 instruments, 2 claspers, 2)
    assert np.isfinite(claspers).all(axis=-1).sum(axis=0).tolist() == [1, 1]
    assert shared_joints(np.stack([i.keypoints for i in found])) == 0


def test_the_extended_parse_shares_the_merged_claspers_of_touching_instruments():
    found = parse_multi(_render([TOUCHING_A, TOUCHING_B]), None, ENDOVIS_SPEC, EXTENDED)
    assert len(found) == 2
    for instrument in found:  # both keep both claspers, at the one merged peak
        kp = _to_map_px(instrument.keypoints)
        assert np.isfinite(kp).all()
        np.testing.assert_allclose(kp[:2], [[151, 100], [151, 110]], atol=1.5)
    assert shared_joints(np.stack([i.keypoints for i in found])) == 2


def test_parse_multi_keeps_an_instrument_without_claspers_or_end():
    partial = RIGHT.copy()
    partial[[0, 1, 4]] = np.nan
    for settings in (SETTINGS, EXTENDED):
        found = parse_multi(_render([partial]), None, ENDOVIS_SPEC, settings)
        assert len(found) == 1
        kp = _to_map_px(found[0].keypoints)
        assert np.isnan(kp[[0, 1, 4]]).all()
        np.testing.assert_allclose(kp[2:4], RIGHT[2:4], atol=1e-6)


def test_parse_multi_keeps_the_two_most_confident_instruments():
    third = LEFT + [0, 120]
    maps = _render([LEFT, RIGHT]) + 0.6 * _render([third])  # the third is weaker
    found = parse_multi(maps, None, ENDOVIS_SPEC)
    got = sorted((_to_map_px(i.keypoints) for i in found), key=lambda k: k[0, 0])
    assert len(got) == 2
    np.testing.assert_allclose(got[0], LEFT, atol=1e-6)
    np.testing.assert_allclose(got[1], RIGHT, atol=1e-6)
    assert len(parse_multi(maps, None, ENDOVIS_SPEC, PostprocessSettings(max_instruments=3))) == 3


def _lone_end():
    lone = np.full((5, 2), np.nan)
    lone[4] = [300, 40]
    return lone


def test_a_lone_joint_is_no_instrument_in_the_papers_parse():
    assert parse_multi(_render([_lone_end()]), None, ENDOVIS_SPEC) == []
    (found,) = parse_multi(_render([_lone_end()]), None, ENDOVIS_SPEC, EXTENDED)
    assert np.isnan(found.keypoints[:4]).all()
    np.testing.assert_allclose(_to_map_px(found.keypoints[4]), [300, 40], atol=1e-6)


def test_a_weak_spurious_blob_beside_an_instrument_counts_in_the_extended_parse_only():
    maps = _render([LEFT]) + 0.5 * _render([_lone_end()])
    (found,) = parse_multi(maps, None, ENDOVIS_SPEC)
    np.testing.assert_allclose(_to_map_px(found.keypoints), LEFT, atol=1e-6)
    assert len(parse_multi(maps, None, ENDOVIS_SPEC, EXTENDED)) == 2


def test_shared_joints_counts_positions_held_twice_per_joint_type():
    nan = np.nan
    instruments = np.array([
        [[1, 2], [3, 4], [nan, nan]],
        [[1, 2], [3, 5], [nan, nan]],   # joint 0 shared with the first
        [[1, 2], [3, 4], [nan, nan]]])  # joint 0 held a third time, joint 1 a second time
    assert shared_joints(instruments) == 3
    assert shared_joints(instruments[:1]) == 0 and shared_joints(np.zeros((0, 3, 2))) == 0


@pytest.mark.parametrize("border, column", [("constant", 4), ("reflect101", 0)])
def test_the_blur_border_decides_where_an_edge_peak_lands(border, column):
    maps = _gaussian((40, 60), 20, 3, sigma=8.0)[..., None]
    blurred = multi.blur_joint_maps(maps, PostprocessSettings(blur_border=border))
    # Zeros beyond the edge pull the peak at column 3 one pixel inwards; the mirror image of
    # the peak (OpenCV's default, the original's) pulls it onto the edge.
    assert np.unravel_index(blurred[..., 0].argmax(), (40, 60)) == (20, column)


def test_an_empty_frame_gives_no_instruments():
    assert parse_multi(np.zeros((256, 320, 9), np.float32), 800.0, ENDOVIS_SPEC) == []


@pytest.mark.parametrize("maps, message", [
    (np.zeros((256, 320, 5)), r"\(height, width, 9\), got \(256, 320, 5\)"),
    (np.zeros((1, 256, 320, 9)), r"\(height, width, 9\), got \(1, 256, 320, 9\)"),
    (np.full((8, 8, 9), np.inf), "NaN or Inf")])
def test_parse_multi_refuses_bad_maps(maps, message):
    with pytest.raises(ValueError, match=message):
        parse_multi(maps, None, ENDOVIS_SPEC)


def test_postprocess_dispatches_on_the_spec():
    rmit_maps = _peak_maps((10, 20, 4), [(3, 7, c, 1.0) for c in range(4)])
    (single,) = postprocess(rmit_maps, TINY_RMIT)
    np.testing.assert_allclose(single.keypoints, [[14.5, 6.5]] * 4)
    assert len(postprocess(_render([LEFT, RIGHT]), ENDOVIS_SPEC, tv=800.0)) == 2
    one = dataclasses.replace(ENDOVIS_SPEC, max_instruments=1)
    (arg_max,) = postprocess(_render([LEFT]), one)  # a one-instrument spec takes the arg-max
    np.testing.assert_allclose(_to_map_px(arg_max.keypoints), LEFT, atol=1e-6)


def test_parse_instruments_ranks_by_score():
    cands = [Candidates(np.array([[0, 0]]), np.array([0.9], np.float32)),
             Candidates(np.array([[0, 5], [9, 9]]), np.array([0.5, 0.4], np.float32))]
    spec = dataclasses.replace(ENDOVIS_SPEC, joint_names=("A", "B"), limbs=((0, 1),))
    scores = [np.array([[0.05, 0.8]])]
    pairs = [multi.assign_limbs(scores[0], SETTINGS)]
    # A0-B1 scores 0.9 + 0.4 + 0.8 = 2.1; the lone B0 (0.5) is an instrument in the
    # extended parse only, ranked after it.
    ranked = multi.parse_instruments(cands, scores, pairs, spec, SETTINGS)
    assert [(r[0].tolist(), round(r[1], 6)) for r in ranked] == [([0, 1], 2.1)]
    ranked = multi.parse_instruments(cands, scores, pairs, spec, EXTENDED)
    assert [(r[0].tolist(), round(r[1], 6)) for r in ranked] == [([0, 1], 2.1), ([-1, 0], 0.5)]

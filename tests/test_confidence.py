"""Total-variation confidence: hand-computed values, tf.image parity, threshold scaling."""
import math

import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.config import ENDOVIS_SPEC, RMIT_SPEC
from ssl_pose.confidence import (
    paper_output_size, scale_tv_threshold, total_variation, total_variation_np)
from ssl_pose.pseudo_labelling import ConfidenceRule

# One 3x3 image, two channels. Channel 0: vertical |3|+|4|+|5| + |-2|+|-4|+|-6| = 24,
# horizontal (1+1) + (2+2) + (0+0) = 6, so 30; channel 1 is constant (0).
IMAGE = np.stack(
    [np.array([[0, 1, 2], [3, 5, 7], [1, 1, 1]], np.float32), np.full((3, 3), 4, np.float32)],
    axis=-1,
)


def test_hand_computed_single_image():
    assert float(total_variation(IMAGE)) == 30.0
    assert float(total_variation_np(IMAGE)) == 30.0
    assert total_variation(IMAGE).shape == ()


def test_batched_gives_one_value_per_image():
    batch = np.stack([IMAGE, 2 * IMAGE, np.zeros_like(IMAGE)])
    np.testing.assert_array_equal(total_variation(batch).numpy(), [30.0, 60.0, 0.0])
    np.testing.assert_array_equal(total_variation_np(batch), [30.0, 60.0, 0.0])


def test_matches_tf_image_total_variation():
    maps = np.random.default_rng(0).normal(size=(3, 7, 9, 4)).astype(np.float32)
    expected = tf.image.total_variation(tf.constant(maps)).numpy()
    np.testing.assert_allclose(total_variation(maps).numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(total_variation_np(maps), expected, rtol=1e-5)
    expected_one = float(tf.image.total_variation(tf.constant(maps[1])))
    assert float(total_variation(maps[1])) == pytest.approx(expected_one, rel=1e-6)


def test_works_in_tf_function():
    fn = tf.function(total_variation, input_signature=[tf.TensorSpec([None, None, None, 2])])
    np.testing.assert_array_equal(fn(IMAGE[np.newaxis]).numpy(), [30.0])


def test_bad_rank_is_rejected():
    with pytest.raises(ValueError, match=r"\(H, W, C\) or \(B, H, W, C\).*\(3, 3\)"):
        total_variation(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="got shape"):
        total_variation_np(np.zeros((1, 1, 3, 3, 1)))


def _blob(height, width, sigma_frac=0.1, centre=(0.45, 0.55)):
    """exp(-d^2/sigma^2) with centre and sigma in frame units (fractions of the height)."""
    rows = (np.arange(height) + 0.5) / height
    cols = (np.arange(width) + 0.5) / height
    d2 = (rows[:, None] - centre[0]) ** 2 + (cols[None, :] - centre[1] * width / height) ** 2
    return np.exp(-d2 / sigma_frac**2)[..., None]


def test_blob_tv_is_linear_in_scale_and_threshold_scaling_follows():
    small, large = total_variation_np(_blob(64, 80)), total_variation_np(_blob(128, 160))
    # Continuous TV of exp(-r^2/s^2) is 4 sqrt(pi) s (s in pixels): 6.4 px and 12.8 px here.
    assert small == pytest.approx(4 * math.sqrt(math.pi) * 6.4, rel=0.02)
    assert large == pytest.approx(4 * math.sqrt(math.pi) * 12.8, rel=0.02)
    assert large / small == pytest.approx(2.0, rel=0.01)
    factor = scale_tv_threshold(1.0, from_size=(64, 80), to_size=(128, 160))
    assert factor == 2.0
    assert small * factor == pytest.approx(large, rel=0.01)


def test_paper_output_sizes_are_each_datasets_own():
    assert paper_output_size(ENDOVIS_SPEC) == (256, 320)
    assert paper_output_size(RMIT_SPEC) == (288, 384)
    assert paper_output_size(RMIT_SPEC, crops=True) == (128, 128)


def test_threshold_scaling_from_each_datasets_paper_size():
    endovis, rmit = paper_output_size(ENDOVIS_SPEC), paper_output_size(RMIT_SPEC)
    assert scale_tv_threshold(1000, from_size=endovis, to_size=(128, 160)) == 500.0
    assert scale_tv_threshold(1000, from_size=endovis, to_size=(256, 320)) == 1000.0
    # RMIT's 400 is stated for 288 x 384: unchanged there, halved at 144 x 192.
    assert scale_tv_threshold(400, from_size=rmit, to_size=(288, 384)) == 400.0
    assert scale_tv_threshold(400, from_size=rmit, to_size=(144, 192)) == 200.0
    # Non-proportional: sqrt of the area ratio, here sqrt(2) and 1.
    assert scale_tv_threshold(700, endovis, (512, 320)) == pytest.approx(700 * math.sqrt(2))
    assert scale_tv_threshold(400, endovis, (128, 640)) == pytest.approx(400.0)


def test_pseudo_label_thresholds_of_each_dataset_at_its_paper_size():
    # The paper: confident when TV > 1000 (multi-instrument EndoVis frames) or > 400 (single).
    for spec in (ENDOVIS_SPEC, RMIT_SPEC):
        size = paper_output_size(spec)
        rule = ConfidenceRule(reference_size=size).scaled(size)
        assert (rule.multi_threshold, rule.single_threshold) == (1000.0, 400.0)
    rmit = ConfidenceRule(reference_size=paper_output_size(RMIT_SPEC)).scaled((96, 128))
    assert rmit.single_threshold == pytest.approx(400 / 3)


def test_threshold_scaling_bad_sizes():
    with pytest.raises(ValueError, match="needs from_size"):
        scale_tv_threshold(1000, to_size=(256, 320))
    with pytest.raises(ValueError, match="needs to_size"):
        scale_tv_threshold(1000, from_size=(256, 320))
    with pytest.raises(ValueError, match=r"to_size must be \(height, width\).*\(256,\)"):
        scale_tv_threshold(1000, from_size=(256, 320), to_size=(256,))
    with pytest.raises(ValueError, match="from_size"):
        scale_tv_threshold(1000, from_size=(0, 320), to_size=(256, 320))

"""Detection metrics under the paper / strict / original rules, on hand-computed frames."""
import cv2
import numpy as np
import pytest

from ssl_pose import metrics
from ssl_pose.config import ENDOVIS_SPEC, RMIT_SPEC

SPEC = ENDOVIS_SPEC  # T = 20 frame px, 5 joints, 2.25 frame px per input px
NAN = np.nan


def on_grid(k):
    """The frame x (or y) of input pixel k: ground truth the original's arg-max sees exactly."""
    return (k + 0.5) * 2.25 - 0.5


# One instrument, every joint on an input-pixel centre, joints > 20 px apart.
GT1 = np.array([[[on_grid(40), on_grid(40)], [on_grid(40), on_grid(60)], [on_grid(80), on_grid(50)],
                 [on_grid(120), on_grid(50)], [on_grid(160), on_grid(50)]]])
GT2 = np.concatenate([GT1, GT1 + [0.0, on_grid(150) - on_grid(40)]])  # a second one, lower


def counts(pred, gt, rule="paper", **kw):
    return metrics.evaluate_frame(np.asarray(pred, float), np.asarray(gt, float), SPEC, rule, **kw)


@pytest.mark.parametrize("rule", ["paper", "strict"])
def test_true_positive_errors(rule):
    c = counts(GT1 + [3.0, 4.0], GT1, rule)  # every joint 5 px off
    assert c.tp.tolist() == [1] * 5 and c.fp.tolist() == [0] * 5 and c.fn.tolist() == [0] * 5
    np.testing.assert_allclose(c.sq_error, 25.0)
    np.testing.assert_allclose(c.rmse, 5.0)
    np.testing.assert_allclose(c.mae, 5.0)
    np.testing.assert_allclose(c.f1, 1.0)


def test_far_prediction_is_a_false_positive():
    c = counts(GT1 + [12.0, 16.0], GT1)  # 20 px: not < T
    assert c.tp.tolist() == [0] * 5 and c.fp.tolist() == [1] * 5 and c.fn.tolist() == [0] * 5
    np.testing.assert_allclose(c.precision, 0.0)
    assert np.isnan(c.recall).all() and np.isnan(c.rmse).all()  # 0 / 0


def test_missing_prediction_is_a_false_negative():
    pred = GT1.copy()
    pred[0, 4] = NAN
    c = counts(pred, GT1)
    assert c.tp.tolist() == [1, 1, 1, 1, 0] and c.fn.tolist() == [0, 0, 0, 0, 1]
    c = counts(np.zeros((0, 5, 2)), GT2)  # nothing predicted: one FN per instrument and joint
    assert c.fn.tolist() == [2] * 5 and c.tp.sum() == 0 and c.fp.sum() == 0


def test_swapped_instruments_are_matched_by_hungarian():
    c = counts(GT2[::-1] + [1.0, 0.0], GT2)
    assert c.tp.tolist() == [2] * 5 and c.fp.sum() == 0 and c.fn.sum() == 0
    np.testing.assert_allclose(c.sq_error, 2.0)


def test_more_predictions_than_instruments():
    pred = np.concatenate([GT1, GT1 + [200.0, 200.0]])
    paper, strict = counts(pred, GT1, "paper"), counts(pred, GT1, "strict")
    assert paper.tp.tolist() == [1] * 5 and paper.fp.tolist() == [0] * 5  # unmatched not counted
    assert strict.tp.tolist() == [1] * 5 and strict.fp.tolist() == [1] * 5
    assert paper.fn.sum() == strict.fn.sum() == 0


def test_a_nan_ground_truth_joint_is_not_a_ground_truth_joint():
    gt = GT1.copy()
    gt[0, 4] = NAN
    paper, strict = counts(GT1, gt, "paper"), counts(GT1, gt, "strict")
    assert paper.tp[4] == 0 and paper.fp[4] == 0 and paper.fn[4] == 0
    assert strict.fp[4] == 1
    # Not predicted either: FN = instruments annotated in the frame (1) - predictions (0).
    pred = GT1.copy()
    pred[0, 4] = NAN
    assert counts(pred, gt).fn[4] == 1


def test_original_rule_one_parsed_instrument_far_off():
    pred = GT1 + [on_grid(100) - on_grid(0), 0.0]  # 225 px to the right
    paper, original = counts(pred, GT1, "paper"), counts(pred, GT1, "original")
    assert paper.tp.sum() == 0 and paper.fp.tolist() == [1] * 5
    # Joints 1-4 meet the cost matrix's zero column: TPs at 0 px. Joint 0 is matched against
    # all five predicted joints; the nearest is still 225 px away: FP.
    assert original.tp.tolist() == [0, 1, 1, 1, 1] and original.fp.tolist() == [1, 0, 0, 0, 0]
    np.testing.assert_allclose(original.sq_error, 0.0)
    # The MAE is over every matched pair, as the original's: joint 0's FP counts.
    np.testing.assert_allclose(original.mae, [225.0, 0, 0, 0, 0])
    assert np.isnan(original.mae_tp[0])


def test_original_rule_matches_joint_0_against_every_slot():
    pred = GT1.copy()
    pred[0, 0] = GT1[0, 2]  # the left clasper predicted at the head
    pred[0, 2] = GT1[0, 0] + [2.25, 0.0]  # the head predicted next to the left clasper
    c = counts(pred, GT1, "original")
    assert c.tp[0] == 1 and c.sq_error[0] == pytest.approx(2.25 ** 2)


# Two instruments predicted exactly (GT2), one pose lacking claspers. The original pads a pose
# at the FRONT, so a pose without its right clasper reads (missing, left, head, shaft, end).
# With two poses, joint k's cost matrix is (2 GT joints) x (pose 0 slot k, pose 1 slot k). A
# missing slot raises in the cost loop; the handler tests the length of element k of the zipped
# slot-0 pair (pose 0 slot 0, pose 1 slot 0), i.e. pose k's slot 0: if that is missing too it
# skips, leaving the matrix's initial 0 px (a TP at 0 px), else it writes 10000 px^2 (an FP).
# GT left claspers sit 45 px (20 input px) above the right ones; instrument 1 is 247.5 px lower.
@pytest.mark.parametrize("pose, lacks, tp, fp_px", [
    # fp_px: per joint, the distance of its one FP (None: no FP).
    # Pose 0 lacks LC: (missing, RC0, ...). Joint 0: pose 0 slot 0 missing -> 0 px: GT LC0
    # takes the missing slot at 0 px, GT LC1 the exact LC1: TP, TP. Joint 1: RC0, RC1 exact.
    (0, [0], [2, 2, 2, 2, 2], [None] * 5),
    # Pose 1 lacks LC: joint 0's handler sees pose 0 slot 0 present -> 100 px: GT LC1 FP.
    (1, [0], [1, 2, 2, 2, 2], [100.0, None, None, None, None]),
    # Pose 0 lacks RC: (missing, LC0, ...). Joint 0: pose 0 slot 0 missing -> 0 px: TP, TP.
    # Joint 1: nothing missing; GT RC0 can only take LC0 (45 px, FP), GT RC1 the exact RC1.
    (0, [1], [2, 1, 2, 2, 2], [None, 45.0, None, None, None]),
    # Pose 1 lacks RC: (missing, LC1, ...). Joint 0: pose 0 slot 0 present -> 100 px: GT LC1
    # FP. Joint 1: GT RC1 takes LC1 at 45 px: FP.
    (1, [1], [1, 1, 2, 2, 2], [100.0, 45.0, None, None, None]),
    # Pose 1 lacks both: slots 0, 1 missing. Joint 0: pose 0 slot 0 present -> 100 px: FP.
    # Joint 1: pose 1 slot 0 missing -> 0 px: GT RC1 TP at 0 px.
    (1, [0, 1], [1, 2, 2, 2, 2], [100.0, None, None, None, None]),
    # Pose 0 lacks both. Joint 0: pose 0 slot 0 missing -> 0 px: TP. Joint 1: pose 1 slot 0
    # present -> 100 px: GT RC0 FP.
    (0, [0, 1], [2, 1, 2, 2, 2], [None, 100.0, None, None, None]),
])
def test_original_rule_missing_clasper_slots_of_two_instruments(pose, lacks, tp, fp_px):
    pred = GT2.copy()
    pred[pose, lacks] = NAN
    c = counts(pred, GT2, "original")
    assert c.tp.tolist() == tp and c.fn.sum() == 0
    assert c.fp.tolist() == [int(d is not None) for d in fp_px]
    np.testing.assert_allclose(c.sq_error, 0.0)  # every TP at 0 px
    # The MAE covers every matched pair: the FP's distance over the two matches.
    np.testing.assert_allclose(c.mae, [(d or 0.0) / 2 for d in fp_px])


def _label_map_peaks(gt):
    """(n, 5, 2) input pixels of the first maximum (cv2.minMaxLoc) of each joint's label map as
    the original built it: exp(-d^2 / 20^2) rendered at 720 x 576, float32, resized bilinearly
    to 320 x 256."""
    rows, cols = np.mgrid[0:576, 0:720].astype(np.float64)
    peaks = np.zeros(gt.shape)
    for idx in np.ndindex(gt.shape[:2]):
        x, y = gt[idx]
        label = np.exp(-((cols - x) ** 2 + (rows - y) ** 2) / 400.0).astype(np.float32)
        peaks[idx] = cv2.minMaxLoc(cv2.resize(label, (320, 256)))[3]
    return peaks


def test_original_ground_truth_is_the_first_maximum_of_the_resized_label_map():
    # Whole-pixel joints, x and y = 4 (mod 9) for most: (x + 0.5) / 2.25 - 0.5 = 4m + 1.5 lands
    # halfway between input pixels 4m + 1 and 4m + 2, where the resized map holds equal values.
    gt = np.array([[[94, 184], [130, 229], [400, 274], [454, 301], [715, 571]],  # all 4 mod 9
                   [[95, 400], [13, 14], [300, 454], [463, 311], [500, 22]]], float)
    peaks = _label_map_peaks(gt)
    v = gt.astype(int)
    ties = v % 9 == 4
    assert ties.sum() == 15
    # Halfway = (v + 1/2) * 4/9 - 1/2 = (8v - 5) / 18. At a tie minMaxLoc returns the first,
    # lower pixel (8v - 5) // 18, elsewhere the nearest one (8v - 5 + 9) // 18.
    np.testing.assert_array_equal(peaks[ties], (8 * v[ties] - 5) // 18)
    np.testing.assert_array_equal(peaks[~ties], (8 * v[~ties] - 5 + 9) // 18)
    # Predicting exactly those pixels is a TP at 0 px under the original rule (two parsed
    # instruments: joint k is matched slot by slot); each rounded-up tie would cost 2.25 px.
    c = counts((peaks + 0.5) * 2.25 - 0.5, gt, "original")
    assert c.tp.tolist() == [2] * 5
    np.testing.assert_array_equal(c.sq_error, 0.0)


def test_original_ground_truth_tie_decides_a_true_positive():
    # GT head at x = 94: halfway 41.5, the original's arg-max is input column 41 (frame
    # (41 + 0.5) * 2.25 - 0.5 = 92.875). A head predicted 8 input px left of it, at column 33
    # (frame 74.875), is 8 * 2.25 = 18 px away: TP; from column 42 it would be 20.25 px: FP.
    gt = GT2.copy()
    gt[0, 2, 0] = 94.0
    pred = GT2.copy()
    pred[0, 2, 0] = (33 + 0.5) * 2.25 - 0.5
    c = counts(pred, gt, "original")
    assert c.tp.tolist() == [2, 2, 2, 2, 2] and c.fp.sum() == 0
    assert c.sq_error[2] == pytest.approx(18.0 ** 2)


def test_original_rule_fallback_never_predicts_the_end():
    limb_pairs = [GT1[0, [a, b]][None] for a, b in SPEC.limbs]  # one pair per limb, exact
    c = counts(np.zeros((0, 5, 2)), GT1, "original", fallback=limb_pairs)
    # One pair per limb: joint k gets only the first endpoint of limb k's pair: LC, RC, Head,
    # Shaft; End nothing.
    assert c.tp.tolist() == [1, 1, 1, 1, 0] and c.fn.tolist() == [0, 0, 0, 0, 1]
    two = [np.concatenate([p, p + 100.0]) for p in limb_pairs]  # two pairs: both endpoints
    c = counts(np.zeros((0, 5, 2)), GT1, "original", fallback=two)
    # Joint 2 is predicted by the (Head, Shaft) pair's endpoints: the head matches.
    assert c.tp.tolist() == [1, 1, 1, 1, 0] and c.fn[4] == 1
    assert counts(np.zeros((0, 5, 2)), GT1, "original").fn.tolist() == [1] * 5


def test_original_rule_ground_truth_and_instrument_count():
    gt = GT2.copy()
    gt[1, 4] = NAN  # 9 annotated joints: the original counts 9 // 5 = 1 instrument
    c = counts(np.zeros((0, 5, 2)), gt, "original")
    assert c.fn.tolist() == [1] * 5
    assert counts(np.zeros((0, 5, 2)), gt, "paper").fn.tolist() == [2] * 5
    gt = GT1.copy()
    gt[0, 0] = [0.4, 300.0]  # rounds to input column 0: the original's arg-max test drops it
    c = counts(GT1, gt, "original")
    assert c.tp[0] == 0 and c.fp[0] == 0


def test_rmit_precision_equals_recall_equals_fraction_within_t():
    gt = np.array([[[100.0, 100.0], [200.0, 100.0], [300.0, 100.0], [400.0, 100.0]]])
    offsets = [0.0, 5.0, 14.9, 30.0]  # joint 0 within T = 15 in 3 of 4 frames
    preds = [gt + [dx, 0.0] for dx in offsets]
    for rule in metrics.RULES:
        c = metrics.evaluate_frames(preds, [gt] * 4, RMIT_SPEC, rule)
        assert c.tp.tolist() == [3] * 4 and c.fp.tolist() == [1] * 4 and c.fn.tolist() == [1] * 4
        np.testing.assert_allclose(c.precision, 0.75)
        np.testing.assert_allclose(c.recall, 0.75)
        np.testing.assert_allclose(c.rmse, np.sqrt((0 + 25 + 14.9 ** 2) / 3))


def test_mae_covers_every_annotated_joint_and_mae_tp_the_true_positives():
    # Table 2's case: one instrument, every joint predicted; the 30 px joint is not a TP.
    gt = np.array([[[100.0, 100.0], [200.0, 100.0], [300.0, 100.0], [400.0, 100.0]]])
    preds = [gt + [dx, 0.0] for dx in (0.0, 5.0, 14.9, 30.0)]
    c = metrics.evaluate_frames(preds, [gt] * 4, RMIT_SPEC)
    np.testing.assert_allclose(c.mae, (0 + 5 + 14.9 + 30) / 4)
    np.testing.assert_allclose(c.mae_tp, (0 + 5 + 14.9) / 3)
    table = metrics.summarize(c, RMIT_SPEC)
    assert table["Tip1"]["mae"] == pytest.approx(12.475)
    assert table["Tip1"]["mae_tp"] == pytest.approx(19.9 / 3)
    assert table[metrics.AVERAGE_ROW]["mae"] == pytest.approx(12.475)
    # An unpredicted joint has no distance: it is in neither.
    missing = gt.copy()
    missing[0, 0] = NAN
    c = metrics.evaluate_frames(preds + [missing], [gt] * 5, RMIT_SPEC)
    assert c.matched[0] == 4 and c.fn[0] == 2
    np.testing.assert_allclose(c.mae[0], 12.475)


def test_counts_add_and_summarize_with_the_average_row():
    a = counts(GT1, GT1)
    b = counts(GT1 + [12.0, 16.0], GT1)
    total = metrics.evaluate_frames([GT1, GT1 + [12.0, 16.0]], [GT1, GT1], SPEC)
    assert (total.tp == (a + b).tp).all() and (total.fp == (a + b).fp).all()
    table = metrics.summarize(total, SPEC)
    assert table["Head"]["precision"] == 0.5 and table["Head"]["recall"] == 1.0
    assert table["Head"]["f1"] == pytest.approx(2 / 3)
    assert table[metrics.AVERAGE_ROW]["f1"] == pytest.approx(2 / 3)
    assert (table["End"]["tp"], table["End"]["fp"], table["End"]["fn"]) == (1, 1, 0)


def test_groups_follow_the_seen_and_unseen_sequences():
    groups = metrics.evaluate_groups([GT1, GT1 + 100.0], [GT1, GT1], [2, 5], SPEC)
    assert groups["seen"].tp.tolist() == [1] * 5 and groups["seen"].fp.sum() == 0
    assert groups["unseen"].fp.tolist() == [1] * 5 and groups["unseen"].tp.sum() == 0
    assert groups["all"].tp.tolist() == [1] * 5 and groups["all"].fp.tolist() == [1] * 5
    assert list(metrics.sequence_groups(RMIT_SPEC)) == ["seen", "all"]


def test_map_mse_is_the_mean_of_per_frame_means():
    pred = np.zeros((2, 2, 2, 1))
    target = np.ones((2, 2, 2, 1))
    target[1, 0] = 0.0  # frame 1: half the pixels differ
    np.testing.assert_allclose(metrics.frame_map_mse(pred, target), [1.0, 0.5])
    assert metrics.map_mse(pred, target) == pytest.approx(0.75)
    assert metrics.frame_map_mse(pred[0], target[0]).tolist() == [1.0]
    with pytest.raises(ValueError, match="equal"):
        metrics.map_mse(pred, target[:1])


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="unknown evaluation rule 'du'"):
        counts(GT1, GT1, "du")
    with pytest.raises(ValueError, match=r"\(n_instruments, 5, 2\), got \(5, 2\)"):
        counts(GT1[0], GT1)
    with pytest.raises(ValueError, match="1 predictions for 2"):
        metrics.evaluate_frames([GT1], [GT1, GT1], SPEC)

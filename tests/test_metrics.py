"""Detection metrics under the paper / strict / original rules, on hand-computed frames."""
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


def test_original_rule_matches_joint_0_against_every_slot():
    pred = GT1.copy()
    pred[0, 0] = GT1[0, 2]  # the left clasper predicted at the head
    pred[0, 2] = GT1[0, 0] + [2.25, 0.0]  # the head predicted next to the left clasper
    c = counts(pred, GT1, "original")
    assert c.tp[0] == 1 and c.sq_error[0] == pytest.approx(2.25 ** 2)


def test_original_rule_pads_missing_joints_at_the_front():
    pred = GT2.copy()
    pred[0, 1] = NAN  # instrument 0 lacks its right clasper: its left one moves into slot 1
    c = counts(pred, GT2, "original")
    # Joint 0: GT clasper of instrument 0 meets the padded slot (10000 px^2): FP; the other TP.
    # Joint 1: GT right clasper 0 meets the shifted left clasper 0 (45 px away): FP; other TP.
    assert c.tp.tolist() == [1, 1, 2, 2, 2] and c.fp.tolist() == [1, 1, 0, 0, 0]
    assert c.fn.sum() == 0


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
    assert metrics.map_mse(pred, target) == pytest.approx(0.75)
    with pytest.raises(ValueError, match="equal"):
        metrics.map_mse(pred, target[:1])


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="unknown evaluation rule 'du'"):
        counts(GT1, GT1, "du")
    with pytest.raises(ValueError, match=r"\(n_instruments, 5, 2\), got \(5, 2\)"):
        counts(GT1[0], GT1)
    with pytest.raises(ValueError, match="1 predictions for 2"):
        metrics.evaluate_frames([GT1], [GT1, GT1], SPEC)

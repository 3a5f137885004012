"""Track ids and median smoothing (ssl_pose.tracking) on hand-made poses of a few frames."""
import numpy as np
import pytest

from ssl_pose import tracking

N = np.nan


def instrument(x, y, joints=2):
    """An instrument whose joints lie at (x, y), (x + 10, y), ..."""
    return [[x + 10 * j, y] for j in range(joints)]


def test_mean_joint_distance_uses_only_joints_found_in_both():
    a = np.array([[[0, 0], [10, 0], [N, N]]], float)
    b = np.array([[[3, 4], [N, N], [5, 5]], [[N, N], [N, N], [1, 1]]], float)
    d = tracking.mean_joint_distance(a, b)
    assert d.shape == (1, 2)
    assert d[0, 0] == pytest.approx(5.0)  # only joint 0 is in both: |(3, 4)| = 5
    assert np.isnan(d[0, 1])  # no joint in common


def test_ids_follow_the_instruments_when_the_parse_order_swaps():
    frames = [np.array([instrument(0, 0), instrument(100, 0)], float),
              np.array([instrument(102, 1), instrument(1, 2)], float),  # order swapped
              np.array([instrument(3, 2), instrument(104, 0)], float)]
    ids = tracking.assign_tracks(frames)
    assert [list(i) for i in ids] == [[0, 1], [1, 0], [0, 1]]


def test_unmatched_and_reappearing_instruments_get_new_ids():
    frames = [np.array([instrument(0, 0)], float),
              np.zeros((0, 2, 2)),  # nothing found: the track ends
              np.array([instrument(0, 0), instrument(50, 50)], float),
              np.array([[[N, N], [N, N]], instrument(51, 50)], float)]
    ids = tracking.assign_tracks(frames)
    assert [list(i) for i in ids] == [[0], [], [1, 2], [3, 2]]


def test_max_distance_refuses_far_matches():
    frames = [np.array([instrument(0, 0)], float), np.array([instrument(300, 0)], float)]
    assert [list(i) for i in tracking.assign_tracks(frames)] == [[0], [0]]
    assert [list(i) for i in tracking.assign_tracks(frames, max_distance=100)] == [[0], [1]]


def test_median_over_the_centred_window_of_each_track():
    # one instrument, one joint: x = 0, 1, 50 (an outlier), 3, 4; y = 10 throughout
    xs = [0, 1, 50, 3, 4]
    frames = [np.array([[[x, 10]]], float) for x in xs]
    ids = tracking.assign_tracks(frames, max_distance=1e6)
    out = tracking.smooth_tracks(frames, ids, 3)
    # windows (cut at the ends): [0,1] [0,1,50] [1,50,3] [50,3,4] [3,4]
    assert [o[0, 0, 0] for o in out] == [0.5, 1.0, 3.0, 4.0, 3.5]
    assert all(o[0, 0, 1] == 10 for o in out)
    assert all(np.array_equal(o, f) for o, f in zip(tracking.smooth_tracks(frames, ids, 1),
                                                   frames))


def test_smoothing_keeps_tracks_apart_and_missing_joints_missing():
    frames = [np.array([[[0, 0], [10, 0]], [[100, 0], [110, 0]]], float),
              np.array([[[102, 0], [N, N]], [[2, 0], [12, 0]]], float),
              np.array([[[4, 0], [14, 0]], [[104, 0], [114, 0]]], float)]
    ids = tracking.assign_tracks(frames)
    out = tracking.smooth_tracks(frames, ids, 3)
    # middle frame: instrument 0 is track 1 (x 100, 102, 104 -> 102); its joint 1 stays NaN
    assert out[1][0, 0].tolist() == [102, 0]
    assert np.isnan(out[1][0, 1]).all()
    # track 1's joint 1 in frames 0, 1, 2 is 110, NaN, 114; the end windows hold two frames
    assert out[0][1, 1].tolist() == [110, 0]
    assert out[2][1, 1].tolist() == [114, 0]  # the NaN of frame 1 is ignored
    assert out[2][1, 0].tolist() == [103, 0]  # median of 102 and 104
    assert out[1][1].tolist() == [[2, 0], [12, 0]]  # track 0: medians of 0,2,4 / 10,12,14
    assert frames[1][0, 0].tolist() == [102, 0]  # the input is not modified


@pytest.mark.parametrize("window", [0, 2, -1, 3.0, True])
def test_window_must_be_an_odd_count(window):
    frames = [np.zeros((1, 2, 2))]
    with pytest.raises(ValueError, match="odd number of frames"):
        tracking.smooth_tracks(frames, [np.array([0])], window)


def test_mismatched_inputs_are_refused():
    with pytest.raises(ValueError, match="one joint count"):
        tracking.assign_tracks([np.zeros((1, 2, 2)), np.zeros((1, 3, 2))])
    with pytest.raises(ValueError, match="one id per instrument"):
        tracking.smooth_tracks([np.zeros((2, 2, 2))], [np.array([0])], 3)

"""evaluation.evaluate on hand-made maps: a frame whose maps hold NaN or Inf is parsed as no
detection and counted, never an error that ends the evaluation."""
import numpy as np
import pytest

from ssl_pose import config, evaluation
from ssl_pose.data.records import FrameRecord

SPEC = config.RMIT_SPEC  # single instrument: arg-max parse
SIZE = (48, 64)  # maps; the 480 x 640 frame is 10 frame px per map px
SCALE = SPEC.frame_size[0] / SIZE[0]


def _record(index: int, cells) -> FrameRecord:
    """A labelled frame whose joints sit at the centres of the map pixels ``cells`` (row, col):
    frame px = (map px + 0.5) * scale - 0.5, pixel centres at integers (ssl_pose.coords)."""
    xy = np.array([[(c + 0.5) * SCALE - 0.5, (r + 0.5) * SCALE - 0.5] for r, c in cells],
                  np.float32)
    return FrameRecord("rmit", "test", 1, index + 1, f"frame{index}.png", xy[None],
                       ("tool",), True)


def _maps(cells) -> np.ndarray:
    """Float32 maps with a unit Gaussian blob on each joint channel at its cell."""
    maps = np.zeros(SIZE + (SPEC.num_maps,), np.float32)
    rows, cols = np.mgrid[:SIZE[0], :SIZE[1]]
    for channel, (r, c) in enumerate(cells):
        maps[..., channel] = np.exp(-((rows - r) ** 2 + (cols - c) ** 2) / 4.0)
    return maps


CELLS = [(10, 12), (12, 20), (24, 30), (36, 44)]  # Tip1, Tip2, Shaft, End


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_frame_with_nonfinite_maps_counts_as_missed_and_the_rest_is_evaluated(bad):
    records = [_record(0, CELLS), _record(1, CELLS)]
    good, broken = _maps(CELLS), _maps(CELLS)
    broken[5, 5, 1] = bad
    batches = [(np.array([0, 1]), np.stack([good, broken]), np.stack([good, good]))]
    result = evaluation.evaluate(batches, records, SPEC, SIZE,
                                 evaluation.EvalSettings(rule="paper"))
    assert (result.nonfinite, result.skipped, len(result.frames)) == (1, 0, 2)
    first, second = result.frames
    np.testing.assert_allclose(first.instruments[0], records[0].keypoints[0], atol=1e-6)
    assert first.missed == 0
    assert second.instruments.shape == (0, SPEC.num_joints, 2)
    assert second.missed == SPEC.num_joints
    for joint in SPEC.joint_names:  # one frame found, one missed
        assert result.groups["all"][joint]["recall"] == pytest.approx(0.5)
        assert result.groups["all"][joint]["precision"] == pytest.approx(1.0)
    assert not np.isfinite(result.map_mse)  # the broken maps enter the MSE as they are
    report = evaluation.tv_report(result.frames, bins=2)
    assert sum(row["frames"] for row in report) == 1  # the frame without a finite TV is out


def test_finite_maps_count_no_nonfinite_frame():
    batches = [(np.array([0]), _maps(CELLS)[None], _maps(CELLS)[None])]
    result = evaluation.evaluate(batches, [_record(0, CELLS)], SPEC, SIZE)
    assert (result.nonfinite, result.map_mse) == (0, 0.0)

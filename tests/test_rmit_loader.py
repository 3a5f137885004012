"""RMIT loader: the paper's split counts, format settings, quirks, errors, boxes and crops."""
import os

import numpy as np
import pytest

from ssl_pose.data import layout, rmit


def write_sequence(root, sequence, labelled_flags, point=(100, 200)):
    """One line per flag: an annotated line (four points near ``point``) or a -1 line."""
    lines = []
    for k, flag in enumerate(labelled_flags, start=1):
        if flag:
            x, y = point
            nums = [x, y, x + 1, y + 1, x + 2, y + 2, x + 3, y + 3]
        else:
            nums = [-1] * 8
        lines.append(" ".join([f"frame{k:04d}.png"] + [str(v) for v in nums]))
    with open(layout.rmit_annotation_file(str(root), sequence), "w") as f:
        f.write("\n".join(lines) + "\n")


def counts(records):
    out = {}
    for r in records:
        c = out.setdefault(r.sequence, [0, 0])
        c[0] += r.labelled
        c[1] += 1
    return {k: tuple(v) for k, v in out.items()}


def test_paper_sequence_sizes_give_table1(tmp_path):
    write_sequence(tmp_path, 1, [True] * 402)
    write_sequence(tmp_path, 2, [True] * 222)
    # 547 lines, 531 labelled: 6 unannotated lines inside the first 271, 10 after.
    seq3 = [True] * 547
    for i in list(range(9, 15)) + list(range(299, 309)):
        seq3[i] = False
    write_sequence(tmp_path, 3, seq3)
    train, s_train = rmit.load_rmit_split(str(tmp_path), "train")
    test, s_test = rmit.load_rmit_split(str(tmp_path), "test")
    assert counts(train) == {1: (201, 201), 2: (111, 111), 3: (265, 271)}
    assert counts(test) == {1: (201, 201), 2: (111, 111), 3: (266, 276)}
    assert (s_train.labelled, s_train.frames) == (577, 583)
    assert (s_test.labelled, s_test.frames) == (578, 588)
    assert s_train.counts["unannotated_line"] == 6 and s_test.counts["unannotated_line"] == 10
    assert test[0].frame_index == 202 and test[0].key == "test1/000202"


def test_split_rule_on_a_tiny_sequence():
    # L U L U L L U: 4 labelled -> train ends after the 2nd labelled line (index 2).
    flags = [True, False, True, False, True, True, False]
    assert rmit.rmit_split_index(flags) == 3
    assert rmit.rmit_split_index([True, True, True]) == 1  # floor(3 / 2) = 1
    assert rmit.rmit_split_index([False, True]) == 0


def test_unlabelled_record_and_paths(tmp_path):
    write_sequence(tmp_path, 1, [False, True, True, True])
    records, _ = rmit.load_rmit_split(str(tmp_path), "train", sequences=[1])
    assert [r.labelled for r in records] == [False, True]
    assert records[0].keypoints.shape == (0, 4, 2) and records[0].instrument_ids == ()
    assert records[1].keypoints.shape == (1, 4, 2) and records[1].keypoints.dtype == np.float32
    assert records[1].instrument_ids == ("tool",)
    assert records[1].image_path == os.path.join(str(tmp_path), "seq1", "frame0002.png")


def one_line(tmp_path, text, fmt=rmit.RmitFormat()):
    with open(layout.rmit_annotation_file(str(tmp_path), 1), "w") as f:
        f.write(text + "\n" + text.replace("a.png", "b.png") + "\n")
    records, summary = rmit.load_rmit_split(str(tmp_path), "train", sequences=[1], fmt=fmt)
    return records[0].keypoints[0], summary


def test_default_format_is_tip1_tip2_shaft_end_as_xy(tmp_path):
    kp, _ = one_line(tmp_path, "a.png 1 2 3 4 5 6 7 8")
    np.testing.assert_array_equal(kp, [[1, 2], [3, 4], [5, 6], [7, 8]])


def test_column_mapping_and_yx_order(tmp_path):
    fmt = rmit.RmitFormat(joint_columns=("Shaft", "Tip1", "Tip2", "End"), coordinate_order="yx")
    kp, _ = one_line(tmp_path, "a.png 1 2 3 4 5 6 7 8", fmt)
    # Tip1 is the 2nd point (3, 4) stored as (row, col) -> (x, y) = (4, 3).
    np.testing.assert_array_equal(kp, [[4, 3], [6, 5], [2, 1], [8, 7]])


def test_missing_point_nan_and_clipping_counted(tmp_path):
    kp, summary = one_line(tmp_path, "a.png 1 2 -1 -1 700 -4 7 8")
    assert np.isnan(kp[1]).all()
    np.testing.assert_array_equal(kp[2], [639, 0])
    assert summary.counts["missing_joint"] == 1 and summary.counts["clipped_to_frame"] == 1


def test_bad_format_settings_are_rejected():
    with pytest.raises(ValueError, match="must name each of"):
        rmit.RmitFormat(joint_columns=("Tip1", "Tip1", "Shaft", "End"))
    with pytest.raises(ValueError, match="coordinate_order 'rc'"):
        rmit.RmitFormat(coordinate_order="rc")


def test_bad_line_names_file_and_line(tmp_path):
    path = layout.rmit_annotation_file(str(tmp_path), 1)
    with open(path, "w") as f:
        f.write("a.png 1 2 3 4 5 6 7 8\nb.png 1 2 3\n")
    with pytest.raises(ValueError, match=r"seq1_annotations\.txt:2: expected 'fname x1 y1"):
        rmit.load_rmit_split(str(tmp_path), "train", sequences=[1])


def test_missing_root_file_and_unknown_split(tmp_path):
    with pytest.raises(FileNotFoundError,
                       match=r"nope does not exist.*seq1_annotations\.txt.*data/README\.md"):
        rmit.load_rmit_split(str(tmp_path / "nope"), "train")
    with pytest.raises(FileNotFoundError,
                       match=r"seq2_annotations\.txt not found.*data/README\.md"):
        rmit.load_rmit_split(str(tmp_path), "train", sequences=[2])
    with pytest.raises(ValueError, match=r"unknown RMIT split 'val'.*'train', 'test'"):
        rmit.load_rmit_split(str(tmp_path), "val")
    with pytest.raises(ValueError, match=r"sequence\(s\) \[4\]"):
        rmit.load_rmit_split(str(tmp_path), "test", sequences=[4])


def test_bounding_box_hand_computed():
    kp = np.array([[10, 20], [14, 26], [30, 22], [100, 100]], float)
    # Tips and shaft: x 10..30, y 20..26 -> D = max(20, 6) = 20; the end point is ignored.
    assert rmit.rmit_bounding_box(kp) == (-10.0, 0.0, 50.0, 46.0)
    assert rmit.rmit_bounding_box(kp, alpha=0.5) == (0.0, 10.0, 40.0, 36.0)
    kp[1] = np.nan
    assert rmit.rmit_bounding_box(kp) == (-10.0, 0.0, 50.0, 42.0)
    with pytest.raises(ValueError, match="no annotated joint"):
        rmit.rmit_bounding_box(np.full((4, 2), np.nan))


def test_crop_window_and_keypoints_without_resize():
    image = np.arange(10 * 12, dtype=np.uint8).reshape(10, 12)
    # Pixels overlapped by x in [2, 5.4] are columns 2..5, by y in [3, 6] rows 3..6.
    out = rmit.crop_to_box(image, np.array([[3.0, 4.0]]), (2.0, 3.0, 5.4, 6.0), size=4)
    assert out.window == (2, 3, 6, 7)
    np.testing.assert_array_equal(out.image, image[3:7, 2:6])
    np.testing.assert_allclose(out.keypoints, [[1.0, 1.0]])


def test_crop_resize_keeps_pixel_centres_aligned():
    ramp = np.tile(np.arange(12, dtype=np.float32), (10, 1))  # value = x
    out = rmit.crop_to_box(ramp, np.array([[2.75, np.nan]]), (2.0, 3.0, 5.4, 6.0), size=8)
    # Crop column j samples frame x = 2 + (j + 0.5) * 0.5 - 0.5: column 2 -> 2.75.
    np.testing.assert_allclose(out.image[0, 2], 2.75, atol=1e-5)
    np.testing.assert_allclose(out.keypoints[0, 0], 2.0)
    assert np.isnan(out.keypoints[0, 1])


def test_box_leaving_the_frame_is_clipped():
    image = np.zeros((10, 12, 3), np.uint8)
    out = rmit.crop_to_box(image, np.zeros((1, 2)), (-5.0, -5.0, 3.2, 2.0), size=6)
    assert out.window == (0, 0, 4, 3) and out.image.shape == (6, 6, 3)
    with pytest.raises(ValueError, match="does not overlap the 12x10 frame"):
        rmit.crop_to_box(image, np.zeros((1, 2)), (20.0, 1.0, 30.0, 5.0))

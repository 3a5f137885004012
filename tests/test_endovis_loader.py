"""EndoVis label loader: Table 1 counts and quirk counts on the real files, each rule on tiny
JSON."""
import json
import logging
import os

import numpy as np
import pytest
from absl import logging as absl_logging

from ssl_pose.data import endovis, layout

PAPER_COUNTS = {
    ("train", 1): (210, 1107), ("train", 2): (240, 1125),
    ("train", 3): (252, 1124), ("train", 4): (238, 1123),
    ("test", 1): (80, 370), ("test", 2): (76, 375), ("test", 3): (76, 375),
    ("test", 4): (76, 375), ("test", 5): (301, 1500), ("test", 6): (301, 1500),
}


@pytest.fixture(scope="module")
def real(endovis_labels_dir):
    return {s: endovis.load_endovis_split(endovis_labels_dir, s) for s in ("train", "test")}


def test_real_counts_equal_table1(real):
    counts = {}
    for split, (records, _) in real.items():
        counts.update({(split, s): c for s, c in endovis.endovis_sequence_counts(records).items()})
    assert counts == PAPER_COUNTS
    with pytest.raises(ValueError, match="several splits"):
        endovis.endovis_sequence_counts(real["train"][0] + real["test"][0])
    assert real["train"][1].labelled == 940 and real["train"][1].frames == 4479
    assert real["test"][1].labelled == 910 and real["test"][1].frames == 4495


def test_real_quirk_counts(real):
    # Counted by hand from the files (docs/method.md section 1 and a direct read of the JSON).
    train, test = real["train"][1].counts, real["test"][1].counts
    assert train["tracked_point_ignored"] == 420 + 235 + 249 + 225
    assert test["tracked_point_ignored"] == 160 + 76 + 71 + 76
    assert train["extra_key"] == 1 and real["train"][1].examples["extra_key"] == ["train4/000837"]
    assert test["extra_key"] == 0
    # train1 130/180: tool1 twice, tool2 lacking; train2 410 and test5 70: near-identical copies.
    assert train["duplicate_joint_reassigned"] == 2
    assert train["duplicate_joint_dropped"] == 1 and test["duplicate_joint_dropped"] == 1
    assert test["idless_assigned"] == 128 + 74
    for name in ("idless_assigned_nearest", "idless_dropped", "idless_new_instrument"):
        assert train[name] == 0 and test[name] == 0
    # NaN joints: train2 1, train3 1, train4 3; test4 2, test5 6, test6 15.
    assert train["missing_joint"] == 5 and test["missing_joint"] == 23
    assert train["clipped_to_frame"] == 0 and test["clipped_to_frame"] == 0


def test_real_idless_annotations_become_tool1_end_points(real, endovis_labels_dir):
    by_key = {r.key: r for r in real["test"][0]}
    end = endovis.SPEC.joint_index("End")
    found = {5: 0, 6: 0}
    three_ids = 0
    for seq in (5, 6):
        entries = json.load(open(layout.endovis_label_file(endovis_labels_dir, "test", seq)))
        for k, entry in enumerate(entries, start=1):
            ids = {a.get("id") for a in entry["annotations"]}
            three_ids += len(ids) == 3
            for ann in entry["annotations"]:
                if "id" in ann:
                    continue
                found[seq] += 1
                record = by_key[f"test{seq}/{k:06d}"]
                assert ann["class"] == "EndPoint"
                row = record.instrument_ids.index("tool1")
                np.testing.assert_array_equal(record.keypoints[row, end], [ann["x"], ann["y"]])
    assert found == {5: 128, 6: 74}
    # Those frames carry three id values (tool1, tool4, none) but two instruments.
    assert three_ids == 202
    assert max(r.num_instruments for r in real["test"][0]) == 2


def test_real_records_shapes_and_paths(real, endovis_labels_dir):
    records = real["train"][0]
    first = records[0]
    assert first.key == "train1/000001" and not first.labelled
    assert first.keypoints.shape == (0, 5, 2) and first.keypoints.dtype == np.float32
    assert first.image_path == os.path.join(
        "Tracking_Robotic_Training", "Training", "Dataset1", "Raw", "img_000001_raw.png")
    labelled = [r for r in records if r.labelled]
    assert all(r.keypoints.shape[1:] == (5, 2) for r in labelled)
    assert all(list(r.instrument_ids) == sorted(r.instrument_ids) for r in labelled)
    test_records, _ = endovis.load_endovis_split(endovis_labels_dir, "test", root="/r",
                                                 sequences=[2])
    assert test_records[4].image_path == "/r/Tracking_Robotic_Testing/Dataset2/Raw/img_0005.png"


# ---- tiny hand-written files ----

def ann(cls, x, y, tool="tool1", **extra):
    a = {"class": f"{cls}Point", "x": x, "y": y, **extra}
    if tool is not None:
        a["id"] = tool
    return a


def full_tool(tool, x0, y=100.0):
    """Five joints of one instrument at x0, x0+10, ..., all at height y."""
    names = ("LeftClasper", "RightClasper", "Head", "Shaft", "End")
    return [ann(n, x0 + 10.0 * i, y, tool) for i, n in enumerate(names)]


def write_labels(tmp_path, entries, split="train", sequence=1, raw=None):
    path = layout.endovis_label_file(str(tmp_path), split, sequence)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    doc = [
        {"filename": f"/x/Dataset{sequence}/Raw/{layout.endovis_frame_name(split, k + 1)}",
         "class": "image", "annotations": a}
        for k, a in enumerate(entries)
    ]
    with open(path, "w") as f:
        f.write(raw if raw is not None else json.dumps(doc))
    return str(tmp_path)


def load_one(tmp_path, entries, **kw):
    d = write_labels(tmp_path, entries)
    return endovis.load_endovis_split(d, "train", sequences=[1], **kw)


def test_missing_joint_is_nan_and_counted(tmp_path):
    anns = full_tool("tool1", 100)[:4]  # no End
    records, summary = load_one(tmp_path, [anns, []])
    r = records[0]
    assert r.labelled and r.instrument_ids == ("tool1",)
    assert np.isnan(r.keypoints[0, 4]).all()
    np.testing.assert_array_equal(r.keypoints[0, 3], [130.0, 100.0])
    assert summary.counts["missing_joint"] == 1
    assert not records[1].labelled and records[1].frame_index == 2


def test_tracked_point_ignored_and_only_tracked_frame_unlabelled(tmp_path):
    records, summary = load_one(
        tmp_path, [full_tool("tool2", 50) + [ann("Tracked", 1, 1, "tool2")],
                   [ann("Tracked", 1, 1)]])
    assert records[0].keypoints.shape == (1, 5, 2)
    assert not records[1].labelled and records[1].keypoints.shape == (0, 5, 2)
    assert summary.counts["tracked_point_ignored"] == 2


def test_duplicate_joint_keeps_first_when_no_instrument_lacks_it(tmp_path):
    anns = full_tool("tool1", 100) + [ann("Head", 121.0, 101.0)]
    records, summary = load_one(tmp_path, [anns])
    np.testing.assert_array_equal(records[0].keypoints[0, 2], [120.0, 100.0])
    assert summary.counts["duplicate_joint_dropped"] == 1


def test_duplicate_joint_moves_to_the_instrument_lacking_it(tmp_path):
    # tool1 at x 100..140, tool2 at x 400..440 lacks End; tool1's End appears twice and the
    # first copy lies among tool2's joints.
    tool2 = full_tool("tool2", 400)[:4]
    anns = (full_tool("tool1", 100)[:4] + [ann("End", 450.0, 100.0), ann("End", 140.0, 100.0)]
            + tool2)
    records, summary = load_one(tmp_path, [anns])
    kp = records[0].keypoints
    assert records[0].instrument_ids == ("tool1", "tool2")
    np.testing.assert_array_equal(kp[0, 4], [140.0, 100.0])
    np.testing.assert_array_equal(kp[1, 4], [450.0, 100.0])
    assert summary.counts["duplicate_joint_reassigned"] == 1
    assert summary.counts["missing_joint"] == 0


def test_idless_goes_to_the_instrument_lacking_that_joint(tmp_path):
    anns = full_tool("tool1", 100)[:4] + full_tool("tool4", 300) + [ann("End", 600.0, 5.0, None)]
    records, summary = load_one(tmp_path, [anns])
    # Far from tool1 and right of x = 360 would not matter: tool1 is the one lacking End.
    np.testing.assert_array_equal(records[0].keypoints[0, 4], [600.0, 5.0])
    assert summary.counts["idless_assigned"] == 1


def test_idless_ambiguous_goes_to_the_nearest_instrument(tmp_path):
    anns = (full_tool("tool1", 100)[:4] + full_tool("tool2", 400)[:4]
            + [ann("End", 445.0, 100.0, None)])
    records, summary = load_one(tmp_path, [anns])
    kp = records[0].keypoints
    assert np.isnan(kp[0, 4]).all()
    np.testing.assert_array_equal(kp[1, 4], [445.0, 100.0])
    assert summary.counts["idless_assigned_nearest"] == 1 and summary.counts["missing_joint"] == 1


def test_idless_dropped_when_every_instrument_has_the_joint(tmp_path):
    records, summary = load_one(tmp_path, [full_tool("tool1", 100) + [ann("End", 9.0, 9.0, None)]])
    np.testing.assert_array_equal(records[0].keypoints[0, 4], [140.0, 100.0])
    assert summary.counts["idless_dropped"] == 1


def test_idless_only_frame_makes_one_unidentified_instrument(tmp_path):
    anns = [ann("Head", 10.0, 20.0, None), ann("Shaft", 30.0, 40.0, None)]
    records, summary = load_one(tmp_path, [anns])
    r = records[0]
    assert r.instrument_ids == ("unidentified",)
    np.testing.assert_array_equal(r.keypoints[0, 2:4], [[10.0, 20.0], [30.0, 40.0]])
    assert summary.counts["idless_new_instrument"] == 1 and summary.counts["idless_assigned"] == 1


def test_extra_key_counted_and_point_kept(tmp_path):
    anns = full_tool("tool1", 100)
    anns[1]["occluded"] = True
    records, summary = load_one(tmp_path, [anns])
    np.testing.assert_array_equal(records[0].keypoints[0, 1], [110.0, 100.0])
    assert summary.counts["extra_key"] == 1


def test_outside_points_clipped_to_last_pixel_centre(tmp_path):
    anns = full_tool("tool1", 100)
    anns[0].update(x=-3.0, y=600.0)
    anns[4].update(x=719.5)
    records, summary = load_one(tmp_path, [anns])
    np.testing.assert_array_equal(records[0].keypoints[0, 0], [0.0, 575.0])
    np.testing.assert_array_equal(records[0].keypoints[0, 4], [719.0, 100.0])
    assert summary.counts["clipped_to_frame"] == 2


def test_instrument_ids_sorted_and_image_paths(tmp_path):
    anns = full_tool("tool4", 300) + full_tool("tool1", 100)
    records, _ = load_one(tmp_path, [anns, []], root="/data/endovis")
    assert records[0].instrument_ids == ("tool1", "tool4")
    np.testing.assert_array_equal(records[0].keypoints[:, 0, 0], [100.0, 300.0])
    assert records[1].image_path == (
        "/data/endovis/Tracking_Robotic_Training/Training/Dataset1/Raw/img_000002_raw.png")
    records, _ = load_one(tmp_path, [anns])
    assert records[0].image_path == os.path.join("Dataset1", "Raw", "img_000001_raw.png")


def test_filename_number_mismatch_counted_position_used(tmp_path):
    raw = json.dumps([{"filename": "/x/img_000007_raw.png", "annotations": []}])
    d = write_labels(tmp_path, [], raw=raw)
    records, summary = endovis.load_endovis_split(d, "train", sequences=[1])
    assert records[0].frame_index == 1 and summary.counts["filename_number_mismatch"] == 1


def test_summary_block_and_log_lines(tmp_path, caplog):
    _, summary = load_one(tmp_path, [full_tool("tool1", 100) + [ann("Head", 1.0, 1.0)], []])
    text = str(summary)
    assert text.splitlines()[0].endswith(": 1 labelled / 2 frames")
    assert "  duplicate_joint_dropped: 1  (" in text and "train1/000001" in text
    assert len(text.splitlines()) == 1 + len(endovis.ENDOVIS_QUIRKS)
    # absl's own level follows its --verbosity flag once any test has parsed flags in-process
    was = absl_logging.get_verbosity()
    absl_logging.set_verbosity(absl_logging.INFO)
    try:
        with caplog.at_level(logging.INFO):
            summary.log()
    finally:
        absl_logging.set_verbosity(was)
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 1 + len(endovis.ENDOVIS_QUIRKS)
    assert any("idless_dropped: 0" in m for m in messages)


# ---- errors ----

def test_missing_folder_names_path_files_and_readme(tmp_path):
    missing = str(tmp_path / "nope")
    with pytest.raises(FileNotFoundError) as e:
        endovis.load_endovis_split(missing, "test")
    msg = str(e.value)
    assert missing in msg and "test_labels/test6_labels.json" in msg and "data/README.md" in msg


def test_missing_file_names_path_files_and_readme(tmp_path):
    d = write_labels(tmp_path, [[]], sequence=1)
    with pytest.raises(FileNotFoundError) as e:
        endovis.load_endovis_split(d, "train", sequences=[1, 2])
    msg = str(e.value)
    assert layout.endovis_label_file(d, "train", 2) in msg
    assert "train_labels/train4_labels.json" in msg and "data/README.md" in msg


def test_malformed_json_names_file_line_and_column(tmp_path):
    d = write_labels(tmp_path, [], raw='[\n  {"annotations": [],\n   "class" "image"}\n]')
    with pytest.raises(ValueError,
                       match=r"train1_labels\.json: malformed JSON at line 3, column 12"):
        endovis.load_endovis_split(d, "train", sequences=[1])


def test_unknown_split_and_sequence_list_choices(tmp_path):
    with pytest.raises(ValueError, match=r"unknown EndoVis split 'val'.*'train', 'test'"):
        endovis.load_endovis_split(str(tmp_path), "val")
    with pytest.raises(ValueError, match=r"sequence\(s\) \[5\].*\(1, 2, 3, 4\)"):
        endovis.load_endovis_split(str(tmp_path), "train", sequences=[5])


def test_unknown_class_is_an_error_naming_file_and_entry(tmp_path):
    d = write_labels(tmp_path, [[], [{"class": "TipPoint", "id": "tool1", "x": 1, "y": 2}]])
    with pytest.raises(ValueError,
                       match=r"train1_labels\.json: entry 2 has unknown annotation class "
                             r"'TipPoint'"):
        endovis.load_endovis_split(d, "train", sequences=[1])

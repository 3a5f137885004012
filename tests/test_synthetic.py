"""Synthetic stand-in: layout, label format, counts, determinism, drawing, regeneration."""
import json
import os
import shutil

import cv2
import numpy as np
import pytest

from experiments import make_synthetic
from ssl_pose import config, viz
from ssl_pose.data import layout
from ssl_pose.data.synthetic import (
    ENDOVIS_SIZES, MARKER_FILE, RMIT_SIZES, endovis_scene, ensure_synthetic, read_marker,
    rmit_frame_name, writer)
from ssl_pose.data.synthetic.profiles import (
    check_profile, endovis_labelled_frames, rmit_unlabelled_lines)

JOINT_CLASSES = {f"{n}Point" for n in config.ENDOVIS_SPEC.joint_names}
EH, EW = config.ENDOVIS_SPEC.frame_size
RH, RW = config.RMIT_SPEC.frame_size


@pytest.fixture(scope="module")
def endovis_root(smoke_endovis_root):
    """The session's smoke stand-in: ensure_synthetic's output, the generator at seed 0."""
    return smoke_endovis_root


@pytest.fixture(scope="module")
def rmit_root(smoke_rmit_root):
    """The session's smoke stand-in: ensure_synthetic's output, the generator at seed 0."""
    return smoke_rmit_root


def _entries(root, split, seq):
    with open(layout.endovis_label_file(layout.endovis_labels_dir(root), split, seq)) as f:
        return json.load(f)


def _rmit_lines(root, seq):
    with open(layout.rmit_annotation_file(root, seq)) as f:
        return [line.split() for line in f.read().splitlines()]


def test_paper_profile_is_table_1():
    labelled_total = {s: {q: (l, n) for q, (n, l) in seqs.items()}
                      for s, seqs in ENDOVIS_SIZES["paper"].items()}
    assert labelled_total == {
        "train": {1: (210, 1107), 2: (240, 1125), 3: (252, 1124), 4: (238, 1123)},
        "test": {1: (80, 370), 2: (76, 375), 3: (76, 375), 4: (76, 375), 5: (301, 1500),
                 6: (301, 1500)},
    }
    from ssl_pose.data.rmit import rmit_split_index

    halves = {}
    for seq, (lines, first, second) in RMIT_SIZES["paper"].items():
        flags = np.ones(lines, bool)
        flags[rmit_unlabelled_lines(lines, first, second)] = False
        cut = rmit_split_index(flags)
        halves[seq] = ((int(flags[:cut].sum()), cut), (int(flags[cut:].sum()), lines - cut))
    assert halves == {1: ((201, 201), (201, 201)), 2: ((111, 111), (111, 111)),
                      3: ((265, 271), (266, 276))}


def test_labelled_frames_spread_evenly():
    np.testing.assert_array_equal(endovis_labelled_frames(10, 2), [2, 7])
    np.testing.assert_array_equal(endovis_labelled_frames(5, 5), [0, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="labelled=6"):
        endovis_labelled_frames(5, 6)
    with pytest.raises(ValueError, match="unknown synthetic profile 'huge'"):
        check_profile("huge")


def test_endovis_layout_and_counts(endovis_root):
    for split, seqs in ENDOVIS_SIZES["smoke"].items():
        for seq, (frames, labelled) in seqs.items():
            entries = _entries(endovis_root, split, seq)
            assert len(entries) == frames
            assert sum(bool(e["annotations"]) for e in entries) == labelled
            names = sorted(os.listdir(layout.endovis_frame_dir(endovis_root, split, seq)))
            expected = [layout.endovis_frame_name(split, k) for k in range(1, frames + 1)]
            assert names == expected
            tail = "/".join([layout.ENDOVIS_SPLIT_DIRS[split].replace(os.sep, "/"),
                             f"Dataset{seq}", "Raw"])
            for k, e in enumerate(entries, start=1):
                assert e["filename"].endswith(f"/{tail}/{layout.endovis_frame_name(split, k)}")
    image = cv2.imread(layout.endovis_frame_path(endovis_root, "test", 5, 1))
    assert image.shape == (EH, EW, 3)
    assert read_marker(endovis_root)["profile"] == "smoke"


def test_endovis_json_like_the_release(endovis_root, endovis_labels_dir):
    real_path = layout.endovis_label_file(endovis_labels_dir, "test", 1)
    with open(real_path) as f:
        real_text = f.read()
    # The release is exactly this serialisation; so are the synthetic files.
    assert json.dumps(json.loads(real_text), indent=4, sort_keys=True) + "\n" == real_text
    for split, seqs in ENDOVIS_SIZES["smoke"].items():
        for seq in seqs:
            path = layout.endovis_label_file(layout.endovis_labels_dir(endovis_root), split, seq)
            with open(path) as f:
                text = f.read()
            entries = json.loads(text)
            assert json.dumps(entries, indent=4, sort_keys=True) + "\n" == text
            ids = set()
            for e in entries:
                assert set(e) == {"annotations", "class", "filename"} and e["class"] == "image"
                for a in e["annotations"]:
                    assert set(a) == {"class", "id", "x", "y"}
                    assert a["class"] in JOINT_CLASSES
                    assert isinstance(a["x"], float) and isinstance(a["y"], float)
                    assert 0 <= a["x"] <= EW - 1 and 0 <= a["y"] <= EH - 1
                    if split == "test":
                        assert a["x"] == int(a["x"]) and a["y"] == int(a["y"])
                    ids.add(a["id"])
            allowed = {"tool1", "tool4"} if split == "test" and seq >= 5 else {"tool1", "tool2"}
            assert ids and ids <= allowed


def test_rmit_files(rmit_root):
    for seq, (lines, first, second) in RMIT_SIZES["smoke"].items():
        rows = _rmit_lines(rmit_root, seq)
        assert len(rows) == lines
        assert [r[0] for r in rows] == [rmit_frame_name(k) for k in range(1, lines + 1)]
        assert sorted(os.listdir(layout.rmit_frame_dir(rmit_root, seq))) == [r[0] for r in rows]
        absent = [i for i, r in enumerate(rows) if r[1] == "-1"]
        assert absent == rmit_unlabelled_lines(lines, first, second).tolist()
        assert len(absent) == first + second
        for r in rows:
            assert len(r) == 9
            if r[1] != "-1":
                xy = np.array(r[1:], float).reshape(4, 2)
                assert (xy[:, 0] >= 0).all() and (xy[:, 0] <= RW - 1).all()
                assert (xy[:, 1] >= 0).all() and (xy[:, 1] <= RH - 1).all()
            else:
                assert r[1:] == ["-1"] * 8


def test_labels_deterministic_in_seed(tmp_path):
    texts = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        writer.write_endovis_labels(str(tmp_path / name), "smoke", seed)
        writer.write_rmit_annotations(str(tmp_path / name), "smoke", seed)
        files = [layout.endovis_label_file(layout.endovis_labels_dir(str(tmp_path / name)),
                                           "train", 1),
                 layout.rmit_annotation_file(str(tmp_path / name), 3)]
        texts[name] = [open(p, "rb").read() for p in files]
    assert texts["a"] == texts["b"]
    assert texts["a"][0] != texts["c"][0] and texts["a"][1] != texts["c"][1]


def _saturation(image_bgr):
    return cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)[..., 1].astype(float)


def _far_from_tools(shape, polylines, distance):
    mask = np.ones(shape, np.uint8)
    for pts in polylines:
        pts = np.round(pts).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(mask, [pts], False, 0, 2 * distance)
    return mask.astype(bool)


def test_endovis_instrument_drawn_at_keypoints(endovis_root):
    """Metal is grey, tissue red: the shaft point sits on low-saturation pixels, while tissue
    far from every instrument is more than twice as saturated (median)."""
    checked = 0
    for split, seqs in ENDOVIS_SIZES["smoke"].items():
        for seq in seqs:
            plan = endovis_scene.plan_sequence(split, seq, "smoke", 0)
            for frame in plan.labelled:
                kp = endovis_scene.frame_keypoints(plan, frame)
                sat = _saturation(cv2.imread(
                    layout.endovis_frame_path(endovis_root, split, seq, frame + 1)))
                lines = []
                for inst in kp:
                    pts = inst[[0, 2, 1, 2, 3, 4]]
                    lines.append(pts[~np.isnan(pts).any(1)])
                # Include the shaft beyond the end point up to the border.
                for k, pose in enumerate(endovis_scene._poses(plan, frame)):
                    lines.append(np.stack([pose.shaft_point,
                                           pose.shaft_point + 1500 * pose.outward]))
                tissue = np.median(sat[_far_from_tools(sat.shape, lines, 70)])
                for inst in kp:
                    x, y = inst[3]
                    if np.isnan(x):
                        continue
                    xi, yi = int(round(x)), int(round(y))
                    patch = sat[max(yi - 3, 0):yi + 4, max(xi - 3, 0):xi + 4]
                    assert np.median(patch) < 0.5 * tissue, (split, seq, frame)
                    checked += 1
    assert checked >= 10


def test_rmit_instrument_drawn_at_keypoints(rmit_root):
    """The middle of the shaft-end segment lies on the grey shaft, less saturated than the
    orange fundus far from the instrument."""
    checked = 0
    for seq in RMIT_SIZES["smoke"]:
        for k, row in enumerate(_rmit_lines(rmit_root, seq)):
            if row[1] == "-1":
                continue
            xy = np.array(row[1:], float).reshape(4, 2)
            img = cv2.imread(os.path.join(layout.rmit_frame_dir(rmit_root, seq), row[0]))
            sat = _saturation(img)
            shaft, end = xy[2], xy[3]
            direction = (end - shaft) / np.linalg.norm(end - shaft)
            far = _far_from_tools(sat.shape, [xy[[0, 2, 1, 2, 3]],
                                              np.stack([shaft, shaft + 1500 * direction])], 50)
            bright = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) > 60  # inside the field of view
            tissue = np.median(sat[far & bright])
            x, y = np.round((shaft + end) / 2).astype(int)
            assert np.median(sat[y - 2:y + 3, x - 2:x + 3]) < 0.5 * tissue, (seq, k)
            checked += 1
    assert checked >= 10


def test_unseen_geometry_differs_from_training():
    train = [g for s in (1, 2, 3, 4)
             for g in endovis_scene.plan_sequence("train", s, "smoke", 0).geometries]
    unseen = [g for s in (5, 6)
              for g in endovis_scene.plan_sequence("test", s, "smoke", 0).geometries]
    seen_test = endovis_scene.plan_sequence("test", 2, "smoke", 0).geometries
    assert {g.name for g in train} == {g.name for g in seen_test} == {"needle_driver"}
    assert {g.name for g in unseen} == {"curved_grasper"}
    assert min(g.jaw_length for g in unseen) > max(g.jaw_length for g in train)
    assert max(g.shaft_radius for g in unseen) < min(g.shaft_radius for g in train)
    assert max(max(g.shaft_color) for g in unseen) < min(min(g.shaft_color) for g in train)
    assert all(g.jaw_curve > 0 for g in unseen) and all(g.jaw_curve == 0 for g in train)


@pytest.mark.slow
def test_ensure_synthetic_reuses_and_regenerates(tmp_path, smoke_rmit_root):
    root = str(tmp_path / "rmit-smoke")
    shutil.copytree(smoke_rmit_root, root)  # as ensure_synthetic generated it (conftest)
    assert ensure_synthetic("rmit", "smoke", root=root, seed=0) == root
    sentinel = os.path.join(root, "sentinel")
    open(sentinel, "w").close()
    ensure_synthetic("rmit", "smoke", root=root, seed=0)
    assert os.path.exists(sentinel)  # reused
    marker_path = os.path.join(root, MARKER_FILE)
    marker = read_marker(root)
    marker["generator_version"] = -1
    with open(marker_path, "w") as f:
        json.dump(marker, f)
    # A file the generator did not write blocks the regeneration, and nothing is deleted.
    with pytest.raises(ValueError, match=rf"{root} holds 1 file\(s\) the synthetic-data "
                                         r"generator did not write \(sentinel\); refusing"):
        ensure_synthetic("rmit", "smoke", root=root, seed=0)
    assert os.path.exists(sentinel) and read_marker(root)["generator_version"] == -1
    os.remove(sentinel)
    ensure_synthetic("rmit", "smoke", root=root, seed=0)
    assert read_marker(root)["generator_version"] == writer.GENERATOR_VERSION  # regenerated
    assert sorted(p for p in os.listdir(tmp_path)) == ["rmit-smoke"]  # no partial folders

    other = tmp_path / "user-data"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(ValueError, match="holds no synthetic-data marker"):
        ensure_synthetic("rmit", "smoke", root=str(other))
    with pytest.raises(ValueError, match="unknown dataset 'mri'"):
        ensure_synthetic("mri", "smoke", root=str(tmp_path / "x"))


def test_the_data_say_whether_they_are_synthetic(endovis_root, rmit_root, tmp_path):
    from ssl_pose.data import sources

    assert sources.describe_data("rmit", rmit_root) == (
        True, f"SYNTHETIC stand-in (profile smoke, seed 0) at {rmit_root}")
    # labels only: the marker of the folder holding them
    labels = layout.endovis_labels_dir(endovis_root)
    assert sources.describe_data("endovis", None, labels) == (
        True, f"SYNTHETIC stand-in (profile smoke, seed 0) at {endovis_root}")
    assert sources.describe_data("rmit", str(tmp_path)) == (False, f"RMIT data at {tmp_path}")
    assert sources.describe_data("endovis", str(tmp_path)) == (
        False, f"EndoVis labels at {tmp_path / 'EndoVisPoseAnnotation'}, frames at {tmp_path}")
    given = sources.resolve_source("rmit", data_root=rmit_root)
    assert given.synthetic and given.label == "SYNTHETIC data"
    assert sources.resolve_source("rmit", data_root=str(tmp_path)).label == "real data"


def test_marker_lists_what_the_generator_wrote(rmit_root):
    files = read_marker(rmit_root)["files"]
    walked = sorted(os.path.relpath(os.path.join(d, f), rmit_root).replace(os.sep, "/")
                    for d, _, fs in os.walk(rmit_root) for f in fs if f != MARKER_FILE)
    assert files == walked
    frames = sum(n for n, _, _ in RMIT_SIZES["smoke"].values())
    assert len([f for f in files if f.endswith(".png")]) == frames
    assert writer.files_not_written(rmit_root) == []


def test_a_marker_without_a_file_list_is_not_replaced(tmp_path, rmit_root):
    root = tmp_path / "old"
    shutil.copytree(rmit_root, root)
    marker = read_marker(str(root))
    del marker["files"]
    (root / MARKER_FILE).write_text(json.dumps(marker))
    assert writer.files_not_written(str(root)) is None
    with pytest.raises(ValueError, match="whose marker does not list the generator's files"):
        ensure_synthetic("rmit", "smoke", root=str(root), seed=1)
    assert read_marker(str(root))["seed"] == 0


@pytest.mark.slow
def test_make_synthetic_replaces_its_own_output_only(tmp_path, run_in_process):
    output = tmp_path / "rmit"
    args = ("--dataset=rmit", "--profile=smoke", f"--output={output}")
    run_in_process("make_synthetic", *args)
    assert "contact_sheet.png" in read_marker(str(output))["files"]
    run_in_process("make_synthetic", *args, "--seed=1")  # replaces data and sheet
    assert read_marker(str(output))["seed"] == 1
    assert sorted(os.listdir(tmp_path)) == ["rmit"]
    for name in ("a.txt", "b.txt", "c.txt", "d.txt"):
        (output / name).write_text("the user's")
    proc = run_in_process("make_synthetic", *args, expect_ok=False)
    assert proc.returncode == 1
    assert (f"--output={output} holds 4 file(s) the synthetic-data generator did not write "
            "(a.txt, b.txt, c.txt and 1 more); refusing to replace it") in proc.stderr
    assert read_marker(str(output))["seed"] == 1
    assert (output / "d.txt").read_text() == "the user's"


def test_make_synthetic_output_check(tmp_path, rmit_root):
    make_synthetic.check_output(str(tmp_path / "new"))
    make_synthetic.check_output(rmit_root)
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(ValueError, match="holds no synthetic-data marker"):
        make_synthetic.check_output(str(tmp_path))
    with pytest.raises(ValueError, match="is a file"):
        make_synthetic.check_output(str(tmp_path / "f.txt"))


def test_the_contact_sheet_path_is_checked_before_work(tmp_path, run_in_process):
    output = tmp_path / "rmit"
    make_synthetic.check_contact_sheet(str(output / "contact_sheet.png"), str(output))
    make_synthetic.check_contact_sheet(str(tmp_path / "new" / "sheet.png"), str(output))
    theirs = tmp_path / "sheet.png"
    theirs.write_text("the user's")
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    for path, message in [
            (theirs, r" exists and was not written for --output; remove it or give another"),
            (tmp_path / "sheet.txt", r": expected a \.png file name"),
            (a_file / "sheet.png", rf": {a_file} is a file, so the sheet's folder cannot be made")]:
        with pytest.raises(ValueError, match=rf"--contact_sheet={path}{message}"):
            make_synthetic.check_contact_sheet(str(path), str(output))
    proc = run_in_process("make_synthetic", "--dataset=rmit", "--profile=smoke",
                          f"--output={output}", f"--contact_sheet={theirs}", expect_ok=False)
    assert proc.returncode == 1 and "exists and was not written for --output" in proc.stderr
    assert not output.exists() and theirs.read_text() == "the user's"


@pytest.mark.parametrize("target, message", [
    ("user", "is not empty and holds no synthetic-data marker (.ssl_pose_synthetic.json); "
             "refusing to replace it"),
    ("user/notes.txt", "is a file; expected a folder"),
])
def test_make_synthetic_refuses_a_folder_it_did_not_write(tmp_path, run_in_process, target,
                                                          message):
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.txt").write_text("the user's")
    output = tmp_path / target
    proc = run_in_process("make_synthetic", "--dataset=rmit", "--profile=smoke",
                          f"--output={output}", expect_ok=False)
    assert proc.returncode == 1
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"experiments.make_synthetic: --output={output} {message}"), line
    assert sorted(os.listdir(tmp_path)) == ["user"]  # no partial or set-aside folder
    assert os.listdir(user) == ["notes.txt"] and (user / "notes.txt").read_text() == "the user's"


def test_loaders_read_the_output(endovis_root, rmit_root):
    from ssl_pose.data.endovis import load_endovis_split
    from ssl_pose.data.rmit import load_rmit_split

    for split, seqs in ENDOVIS_SIZES["smoke"].items():
        records, summary = load_endovis_split(
            layout.endovis_labels_dir(endovis_root), split, root=endovis_root)
        assert summary.frames == sum(n for n, _ in seqs.values())
        assert summary.labelled == sum(l for _, l in seqs.values())
        # Only joints outside the frame are left out on purpose; no other quirk.
        assert set(summary.counts) <= {"missing_joint"}
        assert all(os.path.isfile(r.image_path) for r in records)
    rmit_unlabelled = 0
    for split in ("train", "test"):
        records, summary = load_rmit_split(rmit_root, split)
        assert set(summary.counts) <= {"unannotated_line"}
        rmit_unlabelled += summary.counts["unannotated_line"]
        assert all(os.path.isfile(r.image_path) for r in records)
    assert rmit_unlabelled == sum(a + b for _, a, b in RMIT_SIZES["smoke"].values())


def test_draw_skeleton_and_contact_sheet():
    spec = config.ENDOVIS_SPEC
    image = np.zeros((40, 60, 3), np.uint8)
    kp = np.full((1, 5, 2), np.nan)
    kp[0, spec.joint_index("LeftClasper")] = (10, 10)
    kp[0, spec.joint_index("Head")] = (40, 30)
    out = viz.draw_skeleton(image, kp, spec)
    assert tuple(out[10, 10]) == viz.RED
    assert tuple(out[30, 40]) == viz.GREEN
    assert tuple(out[20, 25]) == (255, 255, 255)  # on the limb LeftClasper-Head
    assert out[5:15, 50:60].max() == 0 and image.max() == 0
    assert tuple(viz.draw_skeleton(image, kp, spec, bgr=True)[10, 10]) == viz.BLUE
    with pytest.raises(ValueError, match=r"\(n_instruments, 5, 2\)"):
        viz.draw_skeleton(image, np.zeros((1, 4, 2)), spec)
    sheet = viz.contact_sheet([np.full((10, 20, 3), 7, np.uint8)] * 3, columns=2, gap=4)
    assert sheet.shape == (24, 44, 3)
    assert sheet[0, 20:24].max() == 0 and sheet[14, 0, 0] == 7

"""experiments.compare_checkpoints: our checkpoints against the original code's, side by side.

The original-format checkpoints are written by an independent TF1 graph with the original
variable names (tests/original_tf1.py); "ours" holds the same weights as a TF2 model directory.
Expected values are computed from the TF1 graph's own output maps and from the labels.
"""
import csv
import json
import os
import shutil

import numpy as np
import pytest
import tensorflow as tf

from ssl_pose import config, metrics
from ssl_pose.data import pipeline, sources
from ssl_pose.model import build_dau_net, load_original_checkpoint
from ssl_pose.run_dir import save_model_config

from original_tf1 import original_arrays, save_tf1

BASE, DEPTH, OUTPUTS, HEIGHT, WIDTH = 4, 3, 9, 32, 40
SIZE_FLAGS = [f"--input_height={HEIGHT}", f"--input_width={WIDTH}", "--batch_size=16"]
METRIC_COLUMNS = ["group", "joint", "metric", "a", "b", "difference"]
FRAME_COLUMNS = ["split", "sequence", "frame", "tv_a", "tv_b", "tv_difference", "map_msd",
                 "max_displacement_px", "mean_displacement_px", "unmatched_joints",
                 "instruments_a", "instruments_b"]


def _constant_arrays(arrays, value):
    """``arrays`` with the output conv zeroed and its bias ``value``: every map is ``value``."""
    out = dict(arrays)
    out["output_map/weight"] = np.zeros_like(arrays["output_map/weight"])
    out["output_map/bias"] = np.full_like(arrays["output_map/bias"], value)
    return out


def _ours_from(original_prefix, folder, input_size=None):
    """A model directory of ours holding the weights of an original checkpoint."""
    cfg = dict(base_features=BASE, depth=DEPTH, num_outputs=OUTPUTS)
    model = build_dau_net(**cfg)
    load_original_checkpoint(model, original_prefix)
    os.makedirs(folder, exist_ok=True)
    save_model_config(folder, cfg)
    if input_size:  # the two entries of a training run's settings.json that commands read
        with open(os.path.join(folder, "settings.json"), "w") as f:
            json.dump({"dataset": "endovis", "data": {"input_size": list(input_size)}}, f)
    tf.train.Checkpoint(model=model).save(os.path.join(folder, "ckpt"))
    return folder


def _test_frames(root):
    """(records, eval images (N, H, W, 3), target maps (N, H, W, 9)) of the labelled test split."""
    spec = config.ENDOVIS_SPEC
    source = sources.resolve_source("endovis", data_root=root)
    records = [r for r in sources.load_split(source, "test")[0] if r.labelled]
    table = pipeline.make_frame_table(records, spec, (HEIGHT, WIDTH))
    batches = list(pipeline.build_eval_dataset(spec, table, (HEIGHT, WIDTH), 64))
    images = np.concatenate([b["image"].numpy() for b in batches])
    targets = np.concatenate([b["targets"].numpy() for b in batches])
    return list(table.records), images, targets


@pytest.fixture(scope="module")
def models(tmp_path_factory, smoke_endovis_root):
    """Checkpoints and the TF1 graph's maps of side A's weights on the test frames."""
    folder = tmp_path_factory.mktemp("checkpoints")
    arrays = original_arrays(BASE, DEPTH, OUTPUTS, seed=3)
    records, images, targets = _test_frames(smoke_endovis_root)
    original = str(folder / "original" / "model.ckpt-100")
    maps = save_tf1(original, arrays, images)
    constant = str(folder / "constant" / "model.ckpt-100")
    save_tf1(constant, _constant_arrays(arrays, -1.0))
    rmit = str(folder / "rmit" / "model.ckpt-100")
    save_tf1(rmit, original_arrays(BASE, DEPTH, 4))
    return {"original": original, "constant": constant, "rmit": rmit,
            "ours": _ours_from(original, str(folder / "ours")),
            "ours_small": _ours_from(original, str(folder / "ours_small"), (32, 40)),
            "ours_large": _ours_from(original, str(folder / "ours_large"), (64, 80)),
            "maps": maps, "targets": targets, "records": records}


def _compare(run_command, args, smoke_root, expect_ok=True):
    """Runs the command in a subprocess, as a user does."""
    return run_command("compare_checkpoints", "--dataset=endovis", f"--data_root={smoke_root}",
                       *SIZE_FLAGS, *args, env={"TF_CPP_MIN_LOG_LEVEL": "2"},
                       expect_ok=expect_ok)


def _compare_here(run_in_process, args, smoke_root, expect_ok=True):
    """Runs the command in this process (``run_in_process``)."""
    return run_in_process("compare_checkpoints", "--dataset=endovis",
                          f"--data_root={smoke_root}", *args, expect_ok=expect_ok)


def _metric_cells(folder):
    with open(folder / "comparison_metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == METRIC_COLUMNS
    return {(r["group"], r["joint"], r["metric"]): r for r in rows}


def _frame_rows(folder):
    with open(folder / "comparison_frames.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == FRAME_COLUMNS
    return rows


def _tv(maps):
    """Anisotropic TV of each (H, W, C) map, summed over channels, written out here."""
    maps = np.asarray(maps, np.float64)
    return (np.abs(np.diff(maps, axis=1)).sum(axis=(1, 2, 3))
            + np.abs(np.diff(maps, axis=2)).sum(axis=(1, 2, 3)))


@pytest.mark.slow
def test_the_same_weights_ours_and_original_agree(models, smoke_endovis_root, tmp_path,
                                                   run_command):
    out, overlays = tmp_path / "compare", tmp_path / "overlays"
    proc = _compare(run_command, [f"--checkpoint={models['ours']}",
                     f"--original_checkpoint={models['original']}", f"--output_dir={out}",
                     f"--overlays={overlays}", "--disagreements=3"], smoke_endovis_root)
    assert f"A: checkpoint {models['ours']}" in proc.stdout
    assert f"B: original checkpoint {models['original']}" in proc.stdout
    assert "input 32 x 40 (--input_height/--input_width)" in proc.stdout
    assert sorted(os.listdir(out)) == ["comparison.json", "comparison.md",
                                       "comparison_frames.csv", "comparison_metrics.csv"]
    cells = _metric_cells(out)
    spec = config.ENDOVIS_SPEC
    groups = {g for g, _, _ in cells}
    assert groups == {"seen", "unseen", "all"}
    assert {j for _, j, _ in cells} == set(spec.joint_names) | {"Avr"}
    assert {m for _, _, m in cells} == set(metrics.METRIC_NAMES) | {"tp", "fp", "fn"}
    for row in cells.values():  # identical columns, NaN where both are undefined
        assert row["a"] == row["b"], row
    assert sum(float(cells[("all", j, "fn")]["a"]) for j in spec.joint_names) > 0

    frames = _frame_rows(out)
    records = models["records"]
    assert [(int(r["sequence"]), int(r["frame"])) for r in frames] == [
        (r.sequence, r.frame_index) for r in records]
    np.testing.assert_allclose([float(r["map_msd"]) for r in frames], 0, atol=1e-10)
    np.testing.assert_allclose([float(r["tv_a"]) for r in frames], _tv(models["maps"]),
                               rtol=1e-4)
    assert all(r["tv_a"] == r["tv_b"] and int(r["unmatched_joints"]) == 0 for r in frames)
    assert all(r["instruments_a"] == r["instruments_b"] for r in frames)

    summary = json.loads((out / "comparison.json").read_text())
    assert summary["difference"] == "B - A" and summary["frames"] == len(records)
    tv = _tv(models["maps"])
    expected = dict(zip(("min", "q1", "median", "q3", "max"),
                        np.quantile(tv, [0, 0.25, 0.5, 0.75, 1])))
    for name, value in expected.items():
        assert summary["maps_and_tv"]["tv_a"][name] == pytest.approx(value, rel=1e-4)
        assert summary["maps_and_tv"]["tv_difference"][name] == 0
    assert len(summary["disagreements"]) == 3
    assert len(summary["frames_compared"]) == len(records)
    text = (out / "comparison.md").read_text()
    assert "| joint | precision A | precision B |" in text and "## The 3 frames" in text
    assert "Mean squared difference of the maps: 0" in text
    assert text in proc.stdout
    assert sorted(os.listdir(overlays))[0].startswith("01_test") and len(os.listdir(overlays)) == 3


@pytest.mark.slow
def test_a_network_against_a_constant_one(models, smoke_endovis_root, tmp_path, run_in_process):
    """B's maps are all -1: no peaks, so B finds nothing, its TV is 0 and the map difference
    is the mean of (maps_A + 1) ** 2, computed here from the TF1 graph's maps."""
    out, overlays = tmp_path / "compare", tmp_path / "overlays"
    _compare_here(run_in_process, [f"--original_checkpoint={models['original']}",
                                   f"--original_checkpoint_b={models['constant']}",
                                   f"--output_dir={out}", f"--overlays={overlays}",
                                   "--disagreements=2", "--parse=extended", *SIZE_FLAGS],
                  smoke_endovis_root)
    spec, records = config.ENDOVIS_SPEC, models["records"]
    assert json.loads((out / "comparison.json").read_text())["postprocess"]["parse"] == "extended"
    cells = _metric_cells(out)
    groups = metrics.sequence_groups(spec)
    for group in ("seen", "unseen", "all"):
        instruments = sum(len(r.keypoints) for r in records if r.sequence in groups[group])
        for joint in spec.joint_names:
            assert float(cells[(group, joint, "recall")]["b"]) == 0
            assert float(cells[(group, joint, "tp")]["b"]) == 0
            assert float(cells[(group, joint, "fn")]["b"]) == instruments
            fn = cells[(group, joint, "fn")]
            assert float(fn["difference"]) == instruments - float(fn["a"])

    summary = json.loads((out / "comparison.json").read_text())
    maps = models["maps"].astype(np.float64)
    msd = ((maps + 1.0) ** 2).mean(axis=(1, 2, 3))
    stats = summary["maps_and_tv"]
    assert stats["map_msd"]["mean"] == pytest.approx(msd.mean(), rel=1e-5)
    assert stats["map_mse_b"] == pytest.approx(((models["targets"] + 1.0) ** 2).mean(), rel=1e-5)
    assert all(v == 0 for v in stats["tv_b"].values())
    tv = _tv(models["maps"])
    for name, q in (("q1", 0.75), ("median", 0.5), ("q3", 0.25)):
        assert stats["tv_difference"][name] == pytest.approx(-np.quantile(tv, q), rel=1e-4)
    frames = _frame_rows(out)
    assert all(r["instruments_b"] == "0" and r["max_displacement_px"] == "nan" for r in frames)
    assert any(r["instruments_a"] != "0" for r in frames)
    worst = summary["disagreements"]
    assert worst[0]["unmatched_joints"] == max(int(r["unmatched_joints"]) for r in frames) > 0
    assert len(os.listdir(overlays)) == 2


@pytest.mark.slow
def test_bad_input_fails_before_work_with_one_reason(models, smoke_endovis_root, tmp_path,
                                                     run_in_process):
    def error(*args):
        """The one-line usage error of the command with ARGS (its stderr after the name)."""
        proc = _compare_here(run_in_process, [f"--output_dir={tmp_path / 'out'}", *args],
                             smoke_endovis_root, expect_ok=False)
        assert proc.returncode == 1
        (line,) = proc.stderr.strip().splitlines()
        prefix = "experiments.compare_checkpoints: "
        assert line.startswith(prefix), line
        return line[len(prefix):]

    ours, original = f"--checkpoint={models['ours']}", f"--original_checkpoint={models['original']}"
    assert error(ours).startswith("give exactly two of --checkpoint, --original_checkpoint, "
                                  "--checkpoint_b, --original_checkpoint_b (got --checkpoint)")
    missing = tmp_path / "nope"
    assert error(ours, f"--checkpoint_b={missing}") == (
        f"--checkpoint_b={missing} (side B): no such checkpoint directory or prefix")
    assert error(f"--checkpoint={models['original']}", original).startswith(
        f"--checkpoint={models['original']} (side A) does not load: ")
    assert "TF1 name-based checkpoint" in error(f"--checkpoint={models['original']}", original)
    assert error(ours, f"--original_checkpoint={models['rmit']}").startswith(
        "--original_checkpoint (side B): the model has 4 output maps; endovis")
    assert error(f"--checkpoint={models['ours_small']}",
                 f"--checkpoint_b={models['ours_large']}") == (
        "the runs were trained at different input sizes (A 32 x 40, B 64 x 80): give "
        "--input_height/--input_width to compare them at one size")
    assert error(f"--checkpoint={models['ours_small']}", f"--checkpoint_b={models['ours_large']}",
                 "--dataset=rmit") == (
        "the runs do not match the dataset rmit (side A on endovis, side B on endovis): compare "
        "models of one dataset (omit --dataset to use the runs')")
    assert error(ours, original, "--input_height=30", "--input_width=40").startswith(
        "--checkpoint (side A): input size 30x40 (height x width) is not divisible by 4")
    assert error(ours, original, "--oracle") == (
        "--oracle is an experiments.evaluate flag that compare_checkpoints does not use")
    assert error(ours, original, "--disagreements=0") == "--disagreements=0: expected >= 1"
    truncated = tmp_path / "truncated"
    shutil.copytree(models["ours"], truncated)
    (truncated / "model_config.json").write_text('{"base_features": ')
    assert error(f"--checkpoint={truncated}", original).startswith(
        f"--checkpoint={truncated} (side A) does not load: {truncated / 'model_config.json'} "
        "is not valid JSON")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert error(ours, original, f"--output_dir={blocker / 'out'}").startswith(
        f"{blocker / 'out'}: cannot write there")
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "comparison.md").write_text("an earlier comparison")
    assert error(ours, original, f"--output_dir={earlier}") == (
        f"{earlier} already holds comparison.md: pass --overwrite to replace them")
    (earlier / "old.png").write_bytes(b"")
    assert error(ours, original, f"--overlays={earlier}", f"--output_dir={tmp_path / 'new'}") == (
        f"{earlier} already holds old.png: pass --overwrite to replace them")
    assert (earlier / "comparison.md").read_text() == "an earlier comparison"
    assert not (tmp_path / "out").exists() or not os.listdir(tmp_path / "out")


@pytest.mark.slow
def test_an_error_is_one_line_on_the_command_line(smoke_endovis_root, tmp_path, run_command):
    proc = _compare(run_command,
                    [f"--checkpoint={tmp_path / 'a'}", f"--checkpoint_b={tmp_path / 'b'}"],
                    smoke_endovis_root, expect_ok=False)
    assert proc.returncode != 0
    assert f"--checkpoint={tmp_path / 'a'} (side A): no such checkpoint directory or prefix" \
        in proc.stderr
    assert "Traceback" not in proc.stderr


def test_parse_displacement_matches_each_joint_type_by_hand():
    from ssl_pose.comparison import parse_displacement

    nan = np.nan
    a = np.array([[[0, 0], [10, 0]]], float)  # one instrument, two joints
    b = np.array([[[3, 4], [nan, nan]], [[100, 100], [10, 1]]], float)
    # joint 0: (0, 0) pairs with (3, 4) at 5 px, (100, 100) has no partner; joint 1: 1 px
    assert parse_displacement(a, b) == (5.0, 3.0, 1)
    largest, mean, unmatched = parse_displacement(a, np.zeros((0, 2, 2)))
    assert np.isnan(largest) and np.isnan(mean) and unmatched == 2
    with pytest.raises(ValueError, match=r"\(n_a, J, 2\) and \(n_b, J, 2\).*\(1, 2, 2\) and "
                                         r"\(1, 3, 2\)"):
        parse_displacement(a, np.zeros((1, 3, 2)))


def test_pair_evaluation_differences_and_a_failing_source():
    from ssl_pose import comparison, evaluation
    from ssl_pose.data.records import FrameRecord

    spec = config.ENDOVIS_SPEC
    records = [FrameRecord("endovis", "test", 1, k, "x.png", np.zeros((0, 5, 2), np.float32),
                           (), True) for k in range(3)]
    maps_a = np.zeros((3, 16, 20, 9), np.float32)
    maps_b = maps_a.copy()
    maps_b[1, 4, 5, :5] = 1.0  # five channels, one unit peak each: TV 5 * 4, MSD 5 / (16*20*9)
    pair = comparison.evaluate_pair([(np.arange(3), maps_a, maps_b, None)], records, spec,
                                    (16, 20), evaluation.EvalSettings())
    np.testing.assert_allclose(pair.map_msd, [0, 5 / (16 * 20 * 9), 0])
    frames = comparison.compare_frames(pair)
    assert [f.tv_difference for f in frames] == [0, pytest.approx(20.0), 0]
    assert [f.record for f in frames] == records

    def failing():
        yield np.arange(1), maps_a[:1], maps_b[:1], None
        raise OSError("frame source gone")

    with pytest.raises(OSError, match="frame source gone"):
        comparison.evaluate_pair(failing(), records, spec, (16, 20))

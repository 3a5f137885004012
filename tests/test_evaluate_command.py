"""The evaluate command end to end: a checkpoint's evaluation in a child process as a user
runs it, the oracle's and the refusals of bad flags in this process (``run_in_process``)."""
import json
import os
import shutil

import numpy as np
import pytest

from ssl_pose import config, metrics
from ssl_pose.data import sources
from ssl_pose.data.records import FrameRecord


@pytest.fixture
def evaluate(run_command, run_in_process, synthetic_data_dir):
    """``evaluate(args, expect_ok=True, child=False)``: the evaluate command, reading the
    smoke stand-in through ``SSL_POSE_DATA_DIR``, in this process or a child one."""
    def run(args, expect_ok=True, child=False):
        env = {"SSL_POSE_DATA_DIR": synthetic_data_dir}
        if child:
            return run_command("evaluate", *args, expect_ok=expect_ok, timeout=300,
                               env={**env, "TF_CPP_MIN_LOG_LEVEL": "2"})
        return run_in_process("evaluate", *args, expect_ok=expect_ok, env=env)
    return run


@pytest.mark.slow
def test_oracle_predictions_file_recomputes_the_printed_metrics(synthetic_data_dir, evaluate,
                                                                tmp_path):
    out, pred = tmp_path / "eval", tmp_path / "pred.json"
    proc = evaluate(["--dataset=endovis", "--oracle", "--profile=smoke", f"--output_dir={out}",
                     f"--predictions={pred}", "--input_height=64", "--input_width=80"])
    assert "Prec.  Rec.   F1     RMSE" in proc.stdout and "SYNTHETIC data" in proc.stdout
    assert "mean error by TV quartile" in proc.stdout
    summary = json.loads((out / "metrics.json").read_text())
    assert set(summary["groups"]) == {"seen", "unseen", "all"} and summary["synthetic"]
    # 64 x 80 is a quarter of EndoVis's 256 x 320 per side: 21 -> 5.25 -> 5, 20 -> 5,
    # 5 -> 1.25 -> 1, TV band 700..1000 -> 175..250; the paper's parse shares no joint.
    post = summary["postprocess"]
    assert (post["multi_blur_ksize"], post["boost_blur_ksize"], post["nms_window"],
            post["single_blur_ksize"]) == (5, 5, 5, 1)
    assert post["tv_boost_band"] == [175.0, 250.0] and post["paper_size"] == [256, 320]
    assert post["parse"] == "paper" and summary["shared_joints"] == 0
    assert (out / "metrics.csv").read_text().startswith("group,joint,precision")
    # Recompute from the predictions file and the labels alone.
    spec = config.ENDOVIS_SPEC
    frames = json.loads(pred.read_text())["frames"]
    source = sources.resolve_source("endovis", data_root=os.path.join(
        synthetic_data_dir, "synthetic", "endovis-smoke"))
    records = {(r.sequence, r.frame_index): r for r in sources.load_split(source, "test")[0]
               if r.labelled}
    assert len(frames) == len(records)
    preds, gts, seqs = [], [], []
    for f in frames:
        joints = [[[np.nan, np.nan] if inst["joints"][n] is None else inst["joints"][n]
                   for n in spec.joint_names] for inst in f["instruments"]]
        preds.append(np.array(joints, np.float64).reshape(-1, spec.num_joints, 2))
        gts.append(records[(f["sequence"], f["frame"])].keypoints)
        seqs.append(f["sequence"])
    counts = metrics.evaluate_groups(preds, gts, seqs, spec)
    for group, c in counts.items():
        recomputed = metrics.summarize(c, spec)
        for joint in spec.joint_names:
            assert recomputed[joint]["f1"] == pytest.approx(summary["groups"][group][joint]["f1"])


@pytest.mark.slow
def test_checkpoint_evaluation_writes_overlays_and_tv_report(tiny_endovis_run, evaluate,
                                                             tmp_path):
    out, overlays = tmp_path / "eval", tmp_path / "overlays"
    proc = evaluate(["--dataset=endovis", f"--checkpoint={tiny_endovis_run}", "--profile=smoke",
                     "--input_height=32", "--input_width=40", f"--output_dir={out}",
                     f"--overlays={overlays}", "--metric_rule=strict", "--parse=extended"],
                    child=True)
    assert "rule 'strict'" in proc.stdout and "parse 'extended'" in proc.stdout
    summary = json.loads((out / "metrics.json").read_text())
    # 32 x 40 is an eighth of 256 x 320 per side: 21 -> 2.6 -> 3, 20 -> 2.5 -> 3.
    post = summary["postprocess"]
    assert (post["multi_blur_ksize"], post["nms_window"], post["parse"]) == (3, 3, "extended")
    assert post["tv_boost_band"] == [87.5, 125.0]
    n_frames = summary["frames"]
    assert len(os.listdir(overlays)) == n_frames > 0
    rows = (out / "tv_report.csv").read_text().splitlines()
    assert rows[0].startswith("split,sequence,frame,tv,error_px") and len(rows) == n_frames + 1


@pytest.mark.slow
def test_bad_flags_fail_before_work_with_the_reason(evaluate, tmp_path):
    proc = evaluate(["--oracle", f"--checkpoint={tmp_path}"], expect_ok=False)
    assert proc.returncode != 0 and "exactly one of --checkpoint" in proc.stderr
    proc = evaluate([f"--checkpoint={tmp_path / 'nope'}"], expect_ok=False)
    assert proc.returncode != 0 and "no such checkpoint" in proc.stderr


def _truncated_copy(run, folder):
    """A copy of the run directory ``run`` whose model_config.json lost its second half."""
    shutil.copytree(run, folder)
    path = folder / "model_config.json"
    text = path.read_text()
    path.write_text(text[:len(text) // 2])
    return folder


def _evaluate_here(run_in_process, *args):
    """The evaluate command in this process, expected to refuse ARGS."""
    return run_in_process("evaluate", *args, expect_ok=False)


def test_model_and_size_faults_are_one_line_before_the_data_are_read(tiny_endovis_run,
                                                                     run_in_process, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    truncated = _truncated_copy(tiny_endovis_run, tmp_path / "truncated")
    # a --data_root that does not exist: reading the data first would fail on it instead
    data = f"--data_root={tmp_path / 'no_data'}"
    run = f"--checkpoint={tiny_endovis_run}"
    settings_json = os.path.join(tiny_endovis_run, "settings.json")
    cases = [
        ([f"--checkpoint={empty}"], f"no checkpoint in directory '{empty}': expected a "
                                    "'checkpoint' state file"),
        ([f"--checkpoint={truncated}"], f"{truncated / 'model_config.json'} is not valid JSON"),
        ([run, "--input_height=30", "--input_width=40"],
         "--input_height=30 --input_width=40 differ from the input size 32 x 40 the model of "
         f"{tiny_endovis_run} was trained at ({settings_json})"),
        ([run, "--input_height=64", "--input_width=80"], "differ from the input size 32 x 40"),
        ([run, "--input_height=32"], "give both --input_height and --input_width, or neither"),
    ]
    for args, message in cases:
        proc = _evaluate_here(run_in_process, *args, data, f"--output_dir={tmp_path / 'out'}")
        assert proc.returncode == 1, (args, proc.stdout, proc.stderr)
        (line,) = proc.stderr.strip().splitlines()
        assert line.startswith("experiments.evaluate: ") and message in line, (args, line)
        assert "labelled frames" not in proc.stdout
    assert not (tmp_path / "out").exists()


def test_a_depth_that_cannot_take_the_input_size_is_refused_before_the_data(tiny_endovis_run,
                                                                           run_in_process,
                                                                           tmp_path):
    # without settings.json (a converted checkpoint's folder) any size may be asked for
    converted = tmp_path / "converted"
    shutil.copytree(tiny_endovis_run, converted)
    (converted / "settings.json").unlink()
    proc = _evaluate_here(run_in_process, f"--checkpoint={converted}", "--input_height=30",
                          "--input_width=40", f"--data_root={tmp_path / 'no_data'}")
    assert proc.returncode == 1 and "labelled frames" not in proc.stdout
    assert ("input size 30x40 (height x width) is not divisible by 4 = 2**(depth-1) for depth 3"
            in proc.stderr)


@pytest.mark.slow
def test_a_stand_in_given_as_data_root_is_labelled_synthetic(smoke_endovis_root, evaluate,
                                                             tmp_path):
    out = tmp_path / "eval"
    proc = evaluate(["--oracle", f"--data_root={smoke_endovis_root}", "--input_height=32",
                     "--input_width=40", f"--output_dir={out}"])
    assert (f"labelled frames from SYNTHETIC stand-in (profile smoke, seed 0) at "
            f"{smoke_endovis_root}") in proc.stdout
    assert "rule 'paper', SYNTHETIC data:" in proc.stdout and "real" not in proc.stdout
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["synthetic"] is True and summary["source"].startswith("SYNTHETIC stand-in")


def test_tv_gating_switch_hands_the_parser_the_tv_or_none(monkeypatch):
    """Table 5 parses without the TV-gated high-boost (tv None), Table 6 with the frame's TV."""
    from ssl_pose import evaluation, postprocess

    seen = []
    real = postprocess.parse_multi_detailed

    def spy(maps, tv, *args):
        seen.append(tv)
        return real(maps, tv, *args)

    monkeypatch.setattr(postprocess, "parse_multi_detailed", spy)
    spec = config.ENDOVIS_SPEC
    maps = np.zeros((1, 64, 80, 9), np.float32)
    maps[0, 10, 10, :5] = 1.0  # TV = 5 channels x 4 unit steps
    record = FrameRecord("endovis", "test", 1, 1, "x.png",
                                 np.zeros((0, 5, 2), np.float32), (), True)
    for gated in (True, False):
        evaluation.evaluate([(np.array([0]), maps, None)], [record], spec, (64, 80),
                            evaluation.EvalSettings(tv_boost=gated))
    assert seen == [pytest.approx(20.0), None]


def _crop_oracle_distances(records, joints):
    """(frames, joints) distance, frame px, of each joint to the oracle's prediction on 32 x 32
    bounding-box crops, derived from the labels alone: the supplementary's box (D = the larger
    side of the joints' extent, alpha = 1) widened to the pixels it overlaps and clipped to the
    640 x 480 frame; the oracle map peaks at the crop pixel nearest to the joint, which maps
    back through the window's own per-axis scale (pixel-centre alignment)."""
    rows = []
    for r in records:
        xy = r.keypoints[0, [config.RMIT_SPEC.joint_index(n) for n in joints]].astype(np.float64)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        d = (hi - lo).max()
        x0, y0 = np.maximum(0, np.floor(lo - d + 0.5))
        x1, y1 = np.minimum([640, 480], np.ceil(hi + d + 0.5))
        size, origin = np.array([x1 - x0, y1 - y0]), np.array([x0, y0])
        u = (xy - origin + 0.5) * 32 / size - 0.5
        assert (np.abs(u % 1 - 0.5) > 1e-6).all()  # no halfway joint: the nearest is unique
        predicted = (np.round(u) + 0.5) * size / 32 - 0.5 + origin
        rows.append(np.linalg.norm(predicted - xy, axis=1))
    return np.array(rows)


@pytest.mark.slow
def test_rmit_crop_oracle_on_three_points(synthetic_data_dir, evaluate, tmp_path):
    out = tmp_path / "eval"
    proc = evaluate(["--dataset=rmit", "--oracle", "--profile=smoke", "--rmit_crops",
                     "--joints=Tip1,Tip2,Shaft", "--input_height=32", "--input_width=32",
                     f"--output_dir={out}"])
    summary = json.loads((out / "metrics.json").read_text())
    joints = ["Tip1", "Tip2", "Shaft"]
    assert summary["joints"] == joints and summary["rmit_crops"]
    # Crops of 32 x 32 are a quarter of the paper's 128 x 128 per side: 5 -> 1.25 -> 1.
    assert summary["postprocess"]["paper_size"] == [128, 128]
    assert summary["postprocess"]["single_blur_ksize"] == 1
    assert set(summary["groups"]["all"]) == {"Tip1", "Tip2", "Shaft", "Avr"}
    assert "Tip1" in proc.stdout and "End" not in proc.stdout.split("Precision / Recall")[1]
    source = sources.resolve_source("rmit", data_root=os.path.join(
        synthetic_data_dir, "synthetic", "rmit-smoke"))
    records = [r for r in sources.load_split(source, "test")[0] if r.labelled]
    dist = _crop_oracle_distances(records, joints)
    assert summary["frames"] == len(records) == len(dist)
    table = summary["groups"]["all"]
    for j, name in enumerate(joints):
        d = dist[:, j]
        tp = d < 15.0
        assert table[name]["tp"] == tp.sum() and table[name]["fn"] == (~tp).sum()
        assert table[name]["precision"] == pytest.approx(tp.mean())
        assert table[name]["recall"] == pytest.approx(tp.mean())
        assert table[name]["rmse"] == pytest.approx(np.sqrt((d[tp] ** 2).mean()))
        assert table[name]["mae"] == pytest.approx(d.mean())  # every joint (Table 2)
        assert table[name]["mae_tp"] == pytest.approx(d[tp].mean())
    assert table["Avr"]["mae"] == pytest.approx(dist.mean(axis=0).mean())

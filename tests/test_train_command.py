"""`python -m experiments.train` as a user runs it: a short run on the smoke stand-in (a child
process), resumed through a flagfile, and every bad input refused with its reason before
training; the pseudo-label command that feeds it."""
import json
import os
import shutil

import numpy as np
import pytest

from ssl_pose.data import sources
from ssl_pose.training import settings as S
from ssl_pose.training.data import training_dataset_fn

TINY = ["--profile=smoke", "--base_features=4", "--depth=2", "--input_height=32",
        "--input_width=40", "--log_every=1", "--augment=none"]


def _env(data_dir):
    return {"SSL_POSE_DATA_DIR": data_dir, "TF_CPP_MIN_LOG_LEVEL": "3"}


@pytest.fixture(scope="module")
def train(run_command, run_in_process, synthetic_data_dir):
    """``train(args, in_process=False) -> stdout``: the train command on the smoke stand-in,
    in a child process as a user runs it, or in this one; the test fails unless it exits with
    status 0."""
    def run(args, in_process=False):
        if in_process:
            return run_in_process("train", *args, env=_env(synthetic_data_dir)).stdout
        return run_command("train", *args, env=_env(synthetic_data_dir), timeout=300).stdout
    return run


@pytest.fixture(scope="module")
def sup_run(train, tmp_path_factory):
    """A 2-step supervised run (a child process), then resumed to 4 steps from a flagfile (in
    this process)."""
    model_dir = tmp_path_factory.mktemp("run") / "supervised"
    first = train([*TINY, "--iterations=2", f"--model_dir={model_dir}"])
    flagfile = model_dir.parent / "flags.txt"
    flagfile.write_text("\n".join([*TINY, "--iterations=4",
                                   f"--model_dir={model_dir}"]) + "\n")
    second = train([f"--flagfile={flagfile}"], in_process=True)
    return model_dir, first, second


@pytest.mark.slow
def test_run_writes_resolved_settings_and_resumes(sup_run):
    model_dir, first, second = sup_run
    assert "SYNTHETIC" in first and "completed at step 2" in first
    assert "completed at step 4" in second and "step 3/4" in second and "step 1/4" not in second
    settings = json.loads((model_dir / "settings.json").read_text())
    # dataset-dependent defaults resolved to the paper's EndoVis values
    assert settings["model"]["dropout"] == 0.1
    assert settings["data"]["augment"] == "none"  # the flag
    assert settings["data"]["input_size"] == [32, 40]
    assert settings["loop"]["checkpoint_every"] == 200
    assert settings["method"] == "supervised" and settings["loop"]["batch_size"] == 5
    assert settings["mean_teacher"] == {"ema_decay": 0.95, "consistency": 1.0,
                                        "rampup_steps": 20_000}
    assert settings["data"]["data_root"].endswith("endovis-smoke")
    # no periodic evaluation: nothing held out, all 5 smoke labelled frames train
    assert settings["data"]["validation_frames"] == 0 and "held out" not in first
    assert "supervised on endovis: 5 labelled" in first
    assert (model_dir / "ckpt-4.index").is_file() and (model_dir / "ckpt-2.index").is_file()
    assert os.listdir(model_dir / "train")


@pytest.mark.slow
def test_selection_run_holds_out_and_evaluates_the_validation_split(train, tmp_path):
    model_dir = tmp_path / "selected"
    out = train([*TINY, "--iterations=2", "--eval_every=1", "--best_metric=map_mse",
                 "--best_mode=min", f"--model_dir={model_dir}"], in_process=True)
    # smoke: 2, 1, 1, 1 labelled frames per training sequence; ceil(0.1 * n) = 1 each
    assert ("validation split: 4 labelled training frames held out of training "
            "(train1: 1, train2: 1, train3: 1, train4: 1)") in out
    assert "supervised on endovis: 1 labelled" in out
    assert "step 2 evaluation: " in out and "seen/f1=" in out and "unseen/" not in out
    settings = json.loads((model_dir / "settings.json").read_text())
    assert settings["loop"]["best_split"] == "validation"
    assert settings["data"]["validation_fraction"] == 0.1
    assert settings["data"]["validation_frames"] == 4
    best = json.loads((model_dir / "best" / "best.json").read_text())
    assert best["metric"] == "map_mse" and best["step"] in (1, 2)


@pytest.mark.slow
def test_bad_inputs_fail_before_training_with_the_reason(sup_run, synthetic_data_dir, tmp_path,
                                                         run_in_process):
    model_dir, _, _ = sup_run
    fresh = str(tmp_path / "fresh")
    cases = [
        (["--method=bogus"], "unknown method 'bogus'"),
        (["--dataset=kitti"], "value should be one of <endovis|rmit>"),
        (["--method=mean_teacher", "--batch_size=1"], "batch_size=1 is too small"),
        (["--method=vat", "--batch_size=2", "--labelled_fraction=0.4"],
         "= 0 labelled + 2 unlabelled"),
        (["--params_override=vat.epsilom=0.1"],
         "unknown setting 'vat.epsilom'; did you mean vat.epsilon?"),
        (["--vat_epsilon=0.5", "--params_override=vat.epsilon=0.1"],
         "--params_override sets vat.epsilon, and so does --vat_epsilon"),
        (["--method=pseudo_label"], "needs a pseudo-label folder"),
        (["--method=pseudo_label", f"--pseudo_label_dir={tmp_path / 'none'}"], "is not a folder"),
        (["--base_features=8", f"--model_dir={model_dir}"], "different architecture"),
        (["--distribute=multi_worker"], "needs the TF_CONFIG"),
        (["--input_height=31"], "expected multiples of 2"),
        (["--validation_fraction=0"], "validation_fraction must be in (0, 1)"),
        (["--validation_fraction=1"], "validation_fraction must be in (0, 1)"),
        (["--dropout=1.5"], "dropout must be in [0, 1) (model.dropout, --dropout), got 1.5"),
        (["--dropout=-0.1"], "dropout must be in [0, 1) (model.dropout, --dropout), got -0.1"),
        (["--base_features=0"], "base_features must be >= 1 (model.base_features, "
                                "--base_features), got 0"),
        (["--depth=0"], "depth must be >= 1 (model.depth, --depth), got 0"),
        (["--input_height=-32"], "input_size must be >= 1 (data.input_size, --input_height, "
                                 "--input_width), got (-32, 40)"),
        (["--labelled_fraction=1.5"], "labelled_fraction must be in (0, 1) "
                                      "(data.labelled_fraction, --labelled_fraction), got 1.5"),
        (["--loss_scale_factor=-1"], "loss_scale_factor must be > 0"),
        (["--eval_every=1", "--best_metric=unseen/f1"],
         "--best_metric=unseen/f1 is not among the results of evaluating the validation split"),
    ]
    multi_worker = ["--distribute=multi_worker"]
    cases += [(multi_worker, "TF_CONFIG is not JSON", "{cluster"),
              (multi_worker, "task index 1 is not in 0..0",
               '{"cluster": {"worker": ["a:1"]}, "task": {"type": "worker", "index": 1}}')]
    for args, expected, *tf_config in cases:
        env = {**_env(synthetic_data_dir), "TF_CONFIG": tf_config[0] if tf_config else None}
        proc = run_in_process("train", *TINY, f"--model_dir={fresh}", "--iterations=1", *args,
                              env=env, expect_ok=False)
        assert proc.returncode == 1 and expected in proc.stderr, (args, proc.stderr[-2000:])
        assert proc.stderr.count("\n") == 1, proc.stderr  # one line
    assert not os.path.exists(fresh)  # nothing was trained or written
    assert not (model_dir / "ckpt-5.index").exists()


@pytest.mark.slow
def test_pseudo_label_command_writes_a_folder_the_pipeline_reads(tiny_endovis_run,
                                                                synthetic_data_dir,
                                                                smoke_endovis_root, tmp_path,
                                                                run_command, run_in_process):
    from ssl_pose.data import pseudo_labels

    model_dir = tiny_endovis_run
    folder = tmp_path / "pseudo"
    env = _env(synthetic_data_dir)
    # thresholds of 0 keep every frame: the barely trained network's TV is not meaningful
    proc = run_command("pseudo_label", f"--checkpoint={model_dir}", f"--output={folder}",
                       "--profile=smoke", "--multi_threshold=0", "--single_threshold=0",
                       env=env, timeout=300)
    labels, header = pseudo_labels.read_index(str(folder))
    assert "kept 16 of 16 frames" in proc.stdout and len(labels) == 16  # smoke: 16 unlabelled
    assert header["map_shape"] == [32, 40, 9] and header["settings"]["rule"] == "paper"
    assert header["settings"]["scaled_thresholds"]["band"] == [50.0, 87.5]
    maps = pseudo_labels.decode_maps((folder / labels[0].file).read_bytes(), (32, 40, 9))
    from ssl_pose.confidence import total_variation_np

    assert total_variation_np(maps) == pytest.approx(labels[0].tv, rel=1e-2)
    again = run_in_process("pseudo_label", f"--checkpoint={model_dir}", f"--output={folder}",
                           env=env, expect_ok=False)
    assert again.returncode != 0 and "pass --overwrite" in again.stderr
    # the training input of --method=pseudo_label: 4 labelled + 1 pseudo-labelled, all mask 1,
    # the pseudo target being one of the written maps
    settings = S.resolve(S.TrainSettings(
        method="pseudo_label", data=S.DataSettings(input_size=(32, 40), augment="none",
                                                   label_noise=0.0),
        pseudo_label=S.PseudoLabelSettings(folder=str(folder))))
    source = sources.resolve_source("endovis", data_root=smoke_endovis_root)
    dataset_fn, info = training_dataset_fn(settings, source)
    assert info["others"] == "16 pseudo-labelled"
    batch = next(iter(dataset_fn(0)))
    np.testing.assert_array_equal(batch["label_mask"].numpy(), [1, 1, 1, 1, 1])
    stored = [pseudo_labels.decode_maps((folder / label.file).read_bytes(), (32, 40, 9))
              for label in labels]
    assert any(np.array_equal(batch["targets"][4].numpy(), m) for m in stored)


def test_pseudo_label_names_a_truncated_model_config(tiny_endovis_run, tmp_path,
                                                     run_in_process):
    model_dir = tmp_path / "run"
    shutil.copytree(tiny_endovis_run, model_dir)
    config_file = model_dir / "model_config.json"
    config_file.write_text(config_file.read_text()[:40])
    proc = run_in_process("pseudo_label", f"--checkpoint={model_dir}",
                          f"--output={tmp_path / 'pseudo'}",
                          f"--data_root={tmp_path / 'no_data'}", expect_ok=False)
    assert proc.returncode == 1
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"experiments.pseudo_label: {config_file} is not valid JSON"), line
    assert not (tmp_path / "pseudo").exists()


@pytest.mark.parametrize("value, message", [
    (None, "needs the TF_CONFIG environment variable: expected {\"cluster\""),
    ('{"cluster": {"worker": ["a:1"]}', "TF_CONFIG is not JSON (Expecting ',' delimiter"),
    ('["a:1"]', "TF_CONFIG has no cluster of task types with their addresses"),
    ('{"cluster": {"worker": []}, "task": {"type": "worker", "index": 0}}',
     "TF_CONFIG has no cluster of task types"),
    ('{"cluster": {"worker": ["a:1"]}, "task": {"type": "chief", "index": 0}}',
     "task type 'chief' is not one of the cluster's ['worker']"),
    ('{"cluster": {"worker": ["a:1", "b:1"]}, "task": {"type": "worker", "index": 2}}',
     "task index 2 is not in 0..1, the 2 worker address(es) of the cluster"),
    ('{"cluster": {"worker": ["a:1"]}, "task": {"type": "worker"}}', "task index None"),
])
def test_a_multi_worker_tf_config_is_checked_and_its_fault_named(value, message):
    from experiments.train import check_tf_config

    with pytest.raises(ValueError) as caught:
        check_tf_config(value)
    assert message in str(caught.value)
    good = '{"cluster": {"worker": ["a:1", "b:1"]}, "task": {"type": "worker", "index": 1}}'
    assert check_tf_config(good)["task"] == {"type": "worker", "index": 1}

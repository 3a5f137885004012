"""Resuming a run with other settings: the train command and ``loop.train`` compare them with the
run's settings.json before anything is written, refuse a difference with one line naming it,
accept the free ones, and record a deliberate change (--allow_changes) at the step resumed from.

Every test works on a copy of the session's tiny EndoVis run (supervised, base_features 4,
depth 3, 32 x 40, no augmentation, 3 iterations, a checkpoint at step 3)."""
import dataclasses
import json
import shutil

import pytest

from ssl_pose.run_dir import MODEL_CONFIG_FILE, SETTINGS_FILE, read_settings, recorded_run
from ssl_pose.training import loop, resume
from ssl_pose.training import settings as S

TINY_STEP = 3  # the tiny run's iterations and its one checkpoint


@pytest.fixture
def run_copy(tiny_endovis_run, tmp_path):
    """A copy of the tiny run to resume (the session's own stays untouched)."""
    return shutil.copytree(tiny_endovis_run, tmp_path / "run")


@pytest.fixture
def train(run_in_process, run_copy, smoke_endovis_root):
    """``train(*flags, expect_ok=False)``: the train command on ``run_copy`` with the tiny run's
    own settings plus ``flags``."""
    def run(*extra, expect_ok=False):
        return run_in_process(
            "train", f"--data_root={smoke_endovis_root}", "--input_height=32",
            "--input_width=40", "--base_features=4", "--augment=none", "--checkpoint_every=3",
            f"--iterations={TINY_STEP}", f"--model_dir={run_copy}", *extra,
            expect_ok=expect_ok)
    return run


def _one_line_error(proc) -> str:
    """The usage error of a refused command: exit status 1 and one line on stderr."""
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("experiments.train: ")
    assert "training frames" not in proc.stdout  # refused before the data were loaded
    return line


def test_a_changed_method_and_learning_rate_are_refused_before_settings_json_changes(
        train, run_copy):
    path = run_copy / SETTINGS_FILE
    before, mtime = path.read_bytes(), path.stat().st_mtime_ns
    line = _one_line_error(train("--method=mean_teacher", "--learning_rate=0.5"))
    assert "method (--method): 'supervised' -> 'mean_teacher'" in line
    assert "optimizer.learning_rate (--learning_rate): 0.001 -> 0.5" in line
    # the method decides what the checkpoint holds (mean teacher's teacher): no permission
    # resumes it, so only the learning rate is offered
    assert ("to change optimizer.learning_rate from that checkpoint on, add "
            "--allow_changes=optimizer.learning_rate; method cannot change in a resumed run, as "
            "such settings decide what the checkpoint holds") in line
    assert path.read_bytes() == before and path.stat().st_mtime_ns == mtime


def test_allow_changes_refuses_a_setting_that_decides_the_checkpoint(train, run_copy):
    path = run_copy / SETTINGS_FILE
    before = path.read_bytes()
    line = _one_line_error(train("--method=mean_teacher", "--allow_changes=method"))
    assert ("--allow_changes names method, which a resumed run cannot change: such settings "
            "decide what the checkpoint holds") in line
    assert "Train a new run in another --model_dir" in line
    assert path.read_bytes() == before


@pytest.mark.parametrize("names, fixed", [
    (["model.dropout", "loop.seed"], "model.dropout"),
    (["dataset"], "dataset"),
])
def test_the_network_and_dataset_are_never_allowed_to_change(names, fixed):
    with pytest.raises(ValueError, match=rf"--allow_changes names {fixed}, which a resumed run "
                                         "cannot change"):
        resume.check_allowed_names(names)


@pytest.mark.parametrize("section, field, value, refused", [
    ("loop", "precision", "mixed_float16", True),  # adds the loss scale to the optimizer
    ("loop", "precision", "mixed_bfloat16", False),  # same variables, float32 weights
    ("optimizer", "weight_average_decay", 0.999, True),  # adds the average's variables
])
def test_a_change_is_refused_only_when_it_changes_what_the_checkpoint_holds(
        run_copy, section, field, value, refused):
    values, _ = read_settings(str(run_copy))
    assert (values["loop"]["precision"], values["optimizer"]["weight_average_decay"]) == (
        "float32", None)
    settings = S.from_dict(values)
    changed = dataclasses.replace(settings, **{section: dataclasses.replace(
        getattr(settings, section), **{field: value})})
    name = f"{section}.{field}"
    if refused:
        with pytest.raises(resume.SettingsChangedError,
                           match=rf"{name} cannot change in a resumed run"):
            resume.check_resume(str(run_copy), changed, [name])
    else:
        accepted = resume.check_resume(str(run_copy), changed, [name])
        assert [(c.path, c.old, c.new) for c in accepted.changes] == [(name, "float32", value)]


@pytest.mark.parametrize("flag, expected", [
    ("--learning_rate=0.002", "optimizer.learning_rate (--learning_rate): 0.001 -> 0.002"),
    ("--seed=7", "loop.seed (--seed): 0 -> 7"),
    ("--augment=endovis", "data.augment (--augment): 'none' -> 'endovis'"),
    ("--label_noise=0.05", "data.label_noise (--label_noise): 0.01 -> 0.05"),
])
def test_each_changed_setting_is_refused_with_old_and_new(train, flag, expected):
    line = _one_line_error(train(flag))
    assert expected in line
    assert line.count(" -> ") == 1  # nothing else differs from the record


def test_allow_changes_resumes_and_records_each_change_at_the_step_resumed_from(train, run_copy):
    recorded = json.loads((run_copy / SETTINGS_FILE).read_text())
    # the run is complete at step 3, so the command resumes, restores and trains no step
    out = train("--allow_changes=optimizer.learning_rate", "--learning_rate=0.002",
                "--log_every=7", expect_ok=True).stdout
    assert f"completed at step {TINY_STEP}" in out
    settings = json.loads((run_copy / SETTINGS_FILE).read_text())
    assert settings["optimizer"]["learning_rate"] == 0.002
    # log_every is free: it needed no permission, and is recorded too
    assert sorted(settings.pop("changes"), key=lambda c: c["setting"]) == [
        {"step": TINY_STEP, "setting": "loop.log_every", "old": 100, "new": 7},
        {"step": TINY_STEP, "setting": "optimizer.learning_rate", "old": 0.001, "new": 0.002}]
    recorded["optimizer"]["learning_rate"] = 0.002
    recorded["loop"]["log_every"] = 7
    assert settings == recorded
    run = recorded_run(str(run_copy))  # what evaluate, export, ... read: unchanged by the record
    assert (run.dataset, run.input_size) == ("endovis", (32, 40))


def test_holding_out_a_validation_split_on_resume_is_refused_before_the_data_load(
        train, run_copy):
    """The tiny run trained on every labelled frame: periodic evaluation on a validation split
    would change the frames it trains on, so no --allow_changes can resume it that way."""
    path = run_copy / SETTINGS_FILE
    before = path.read_bytes()
    line = _one_line_error(train(f"--iterations={TINY_STEP + 3}", "--eval_every=3",
                                 "--allow_changes=loop.eval_every"))
    assert (f"'{run_copy}' holds a run that trained on every labelled training frame, and "
            "periodic evaluation on a validation split (--eval_every with "
            "--best_split=validation) would hold some of them out: resume it without "
            "--eval_every, or with --best_split=test") in line
    assert path.read_bytes() == before


def test_allow_changes_refuses_an_unknown_name_listing_the_valid_ones(train):
    line = _one_line_error(train("--allow_changes=learning_rate", "--learning_rate=0.002"))
    assert "unknown setting(s) learning_rate (--learning_rate sets optimizer.learning_rate)" in line
    assert "valid names: optimizer.learning_rate, optimizer.beta_1," in line  # not model.*


def test_allow_changes_refuses_a_name_that_did_not_change(train, run_copy):
    line = _one_line_error(train("--allow_changes=optimizer.learning_rate,loop.seed",
                                 "--learning_rate=0.002"))
    assert "--allow_changes names loop.seed, which the run" in line
    assert "optimizer.learning_rate" not in line.split("which")[0]
    assert "changes" not in json.loads((run_copy / SETTINGS_FILE).read_text())


def test_allow_changes_refuses_a_run_directory_without_a_run_to_resume(train, tmp_path):
    fresh = tmp_path / "fresh"
    line = _one_line_error(train("--allow_changes=loop.seed", "--seed=7",
                                 f"--model_dir={fresh}"))
    assert f"but '{fresh}' holds no checkpoint, so no run to resume" in line
    assert not fresh.exists()


def test_a_truncated_settings_json_is_named(train, run_copy):
    path = run_copy / SETTINGS_FILE
    path.write_text(path.read_text()[:40])
    line = _one_line_error(train())
    assert f"cannot read {path} (JSONDecodeError" in line
    assert "expected the JSON object of every setting" in line


def test_a_truncated_model_config_json_is_named(train, run_copy):
    path = run_copy / MODEL_CONFIG_FILE
    path.write_text(path.read_text()[:20])
    line = _one_line_error(train())
    assert f"cannot resume the run in '{run_copy}': {path} is not valid JSON" in line


def test_loop_train_refuses_other_settings_before_writing(run_copy):
    path = run_copy / SETTINGS_FILE
    recorded = S.from_dict(json.loads(path.read_text()))
    before = path.read_bytes()
    other = dataclasses.replace(recorded, loop=dataclasses.replace(recorded.loop, seed=7))

    def no_data(start):
        raise AssertionError("the data were asked for")

    with pytest.raises(resume.SettingsChangedError, match=r"loop\.seed \(--seed\): 0 -> 7"):
        loop.train(other, no_data, str(run_copy))
    assert path.read_bytes() == before


def _run_with_schedule(run_copy, schedule, decay_steps):
    """The copy's settings.json rewritten as if the run had this learning-rate schedule;
    returns those settings."""
    path = run_copy / SETTINGS_FILE
    values = json.loads(path.read_text())
    values["optimizer"].update(schedule=schedule, decay_steps=decay_steps)
    path.write_text(json.dumps(values))
    return S.from_dict(values)


# cosine decays over all iterations and step every iterations // 3 unless decay_steps is given
@pytest.mark.parametrize("schedule, decay_steps, refused", [
    ("constant", None, False), ("cosine", None, True), ("step", None, True),
    ("cosine", 10, False), ("step", 10, False)])
def test_more_iterations_need_the_flag_only_when_the_schedule_depends_on_them(
        run_copy, schedule, decay_steps, refused):
    recorded = _run_with_schedule(run_copy, schedule, decay_steps)
    longer = dataclasses.replace(recorded, loop=dataclasses.replace(recorded.loop, iterations=5))
    if refused:
        with pytest.raises(resume.SettingsChangedError,
                           match=r"loop\.iterations \(--iterations\): 3 -> 5"):
            resume.check_resume(str(run_copy), longer)
        found = resume.check_resume(str(run_copy), longer, ["loop.iterations"])
    else:
        found = resume.check_resume(str(run_copy), longer)
    assert found.records(TINY_STEP) == [
        {"step": TINY_STEP, "setting": "loop.iterations", "old": 3, "new": 5}]


def test_an_allowed_learning_rate_and_seed_take_effect_over_the_restored_state(run_copy):
    """The checkpoint holds the optimizer's constant learning rate and the loop's generator;
    a change accepted at resumption replaces them, so the record describes what the next steps
    do. Without a change, both are the restored values."""
    import tensorflow as tf

    recorded = S.from_dict(json.loads((run_copy / SETTINGS_FILE).read_text()))
    changed = dataclasses.replace(
        recorded, optimizer=dataclasses.replace(recorded.optimizer, learning_rate=0.25),
        loop=dataclasses.replace(recorded.loop, seed=recorded.loop.seed + 5))
    accepted = resume.check_resume(str(run_copy), changed,
                                   ["optimizer.learning_rate", "loop.seed"])

    def trainer(settings, accepted):  # as a non-chief worker: restores, writes nothing
        return loop.Trainer(settings, str(run_copy), tf.distribute.get_strategy(), False,
                            loop.model_config(settings), None, accepted)

    resumed = trainer(changed, accepted)
    assert float(resumed.optimizer.learning_rate.numpy()) == 0.25
    fresh = tf.random.Generator.from_seed(recorded.loop.seed + 5)
    assert (resumed.generator.state.numpy() == fresh.state.numpy()).all()
    same = trainer(recorded, resume.check_resume(str(run_copy), recorded, []))
    assert float(same.optimizer.learning_rate.numpy()) == pytest.approx(
        recorded.optimizer.learning_rate)
    assert not (same.generator.state.numpy() == fresh.state.numpy()).all()
    restored = tf.train.load_checkpoint(tf.train.latest_checkpoint(str(run_copy)))
    rng_key = next(k for k in restored.get_variable_to_shape_map() if k.startswith("rng/"))
    assert (same.generator.state.numpy() == restored.get_tensor(rng_key)).all()

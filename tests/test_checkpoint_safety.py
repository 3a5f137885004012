"""Training checkpoints that are always good: no non-finite state is saved, the checkpoint
whose weights diverged is not named (nor resumed from) after a NaN, and a truncated
checkpoint is skipped on resume and reported by evaluate as one line."""
import json
import os
import shutil

import keras
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.model import build_dau_net
from ssl_pose.run_dir import load_model_config
from ssl_pose.training import checkpointing, loop
from ssl_pose.training import settings as S


def forward(prefix):
    """The inference-mode output of ``prefix``'s weights (a model rebuilt from its folder's
    model_config.json) on a fixed input in [0, 1]: independent of the training loop."""
    model = build_dau_net(**load_model_config(os.path.dirname(prefix)))
    tf.train.Checkpoint(model=model).restore(prefix).expect_partial()
    image = np.random.default_rng(0).uniform(size=(1, 32, 40, 3)).astype(np.float32)
    return model, np.asarray(model(image, training=False))


def all_finite(model):
    return all(np.isfinite(w.numpy()).all() for w in model.weights)


@pytest.mark.slow
def test_nan_names_the_checkpoint_before_the_one_that_diverged(run_in_process, tmp_path,
                                                                 smoke_endovis_root,
                                                                 tiny_endovis_run):
    """The tiny run (3 steps at lr 1e-3, ckpt-3) resumed with lr 1e27 (a deliberate change):
    ckpt-4's weights are finite but make the loss of step 5 NaN, so ckpt-3 is the last good
    checkpoint, and it evaluates."""
    run = shutil.copytree(tiny_endovis_run, tmp_path / "run")
    proc = run_in_process(
        "train", f"--data_root={smoke_endovis_root}", f"--model_dir={run}", "--input_height=32",
        "--input_width=40", "--base_features=4", "--augment=none", "--checkpoint_every=1",
        "--iterations=5", "--learning_rate=1e27", "--allow_changes=optimizer.learning_rate",
        expect_ok=False)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    error = proc.stdout.strip().splitlines()[-1]
    assert error.startswith("error: loss term 'supervised' is nan at step 5")
    assert f"the last good checkpoint is {run}/ckpt-3 ({run}/ckpt-4, whose weights" in error
    assert tf.train.latest_checkpoint(str(run)) == f"{run}/ckpt-3"
    assert tf.train.get_checkpoint_state(str(run)).all_model_checkpoint_paths == [
        f"{run}/ckpt-3"]
    good, good_out = forward(f"{run}/ckpt-3")
    diverged, diverged_out = forward(f"{run}/ckpt-4")
    assert all_finite(good) and np.isfinite(good_out).all()
    assert all_finite(diverged) and not np.isfinite(diverged_out).all()
    run_in_process("evaluate", f"--checkpoint={run}/ckpt-3", f"--data_root={smoke_endovis_root}",
                   f"--output_dir={tmp_path / 'eval'}")
    assert (tmp_path / "eval" / "metrics.json").is_file()


def small_saver(directory, **items):
    """(model, a CheckpointSaver in ``directory`` of a small Keras model, its Adam state and
    ``items``)."""
    model = keras.Sequential([keras.Input((2,)), keras.layers.Dense(3, name="dense")], name="net")
    optimizer = keras.optimizers.Adam()
    optimizer.build(model.trainable_variables)
    return model, checkpointing.CheckpointSaver(
        str(directory), tf.train.Checkpoint(model=model, optimizer=optimizer, **items))


def test_save_refuses_a_planted_inf_and_names_the_variable(tmp_path):
    """A NaN / Inf in a weight, an optimizer moment or a plain tf.Variable: nothing is written
    and the error names the variable; a finite state saves."""
    extra = tf.Variable([1.0, 2.0], name="extra")
    model, saver = small_saver(tmp_path, extra=extra,
                               counter=tf.Variable(7, dtype=tf.int64, name="counter"))
    moment = next(v for v in saver.checkpoint.optimizer.variables if "momentum" in v.path)
    for variable, value, name in ((model.weights[0], np.inf, "net/dense/kernel"),
                                  (moment, np.nan, moment.path), (extra, -np.inf, "extra")):
        original = variable.numpy()
        variable.assign(np.full_like(original, value))
        with pytest.raises(checkpointing.NonFiniteStateError,
                           match=rf"non-finite at step 4 \({name}\); it was not saved"):
            saver.save(4)
        assert os.listdir(tmp_path) == []
        variable.assign(original)
    assert saver.save(4) == str(tmp_path / "ckpt-4")


def test_untrusted_steps_after_a_failure():
    """A failure at step 5: the weights after step 4 made it; when step 4 was not saved (so
    its state was not checked), the update of step 4 from step 3's weights may have, too."""
    assert loop._untrusted_steps(5, {2, 4}, from_loss=True) == {4}
    assert loop._untrusted_steps(5, {2, 3}, from_loss=True) == {4, 3}
    assert loop._untrusted_steps(5, {3}, from_loss=False) == {4}


def test_nan_right_after_the_only_checkpoint_leaves_no_good_one(tmp_path):
    """As at --learning_rate=1e30: ckpt-1 is saved (finite) and the loss of step 2, from its
    weights, is NaN; it leaves the state file, which then names none, and stays on disk."""
    _, saver = small_saver(tmp_path)
    saver.save(1)
    nan = float("nan")
    with pytest.raises(loop.NonFiniteLossError) as error:
        loop._check_finite(2, {"supervised": nan, "total": nan}, saver)
    assert str(error.value) == (
        "loss term 'supervised' is nan at step 2 (all non-finite terms: {'supervised': nan, "
        "'total': nan}); training stopped; no good checkpoint remains "
        f"({tmp_path}/ckpt-1, whose weights led to it, is kept on disk but no longer the "
        "latest checkpoint; a resume starts from step 0)")
    assert tf.train.latest_checkpoint(str(tmp_path)) is None
    assert (tmp_path / "ckpt-1.index").is_file()
    assert saver.save(1) == str(tmp_path / "ckpt-1")


def test_state_refused_at_a_save_drops_the_checkpoint_before(tmp_path):
    """ckpt-1 and ckpt-2 written, then the save of step 3 finds an Inf: ckpt-2's weights
    made it, so ckpt-1 becomes the latest and the run ends with the variable's name."""
    model, saver = small_saver(tmp_path)
    saver.save(1)
    saver.save(2)
    model.weights[1].assign([np.inf, 0.0, 0.0])
    with pytest.raises(checkpointing.NonFiniteStateError) as refused:
        saver.save(3)
    error = loop._diverged(3, str(refused.value), saver, from_loss=False)
    assert str(error) == (
        "the training state is non-finite at step 3 (net/dense/bias); it was not saved; "
        f"training stopped; the last good checkpoint is {tmp_path}/ckpt-1 ({tmp_path}/ckpt-2, "
        "whose weights led to it, is kept on disk but no longer the latest checkpoint)")
    assert saver.checkpoints == [f"{tmp_path}/ckpt-1"]


def truncate(prefix):
    data = f"{prefix}.data-00000-of-00001"
    with open(data, "r+b") as f:
        f.truncate(os.path.getsize(data) // 2)


@pytest.fixture(scope="module")
def two_checkpoint_template(tiny_endovis_run, tmp_path_factory):
    """A copy of the tiny run with a second, newer checkpoint ckpt-4 of other values (every
    float variable + 1, the loop's random state + 1, step 4), made by a Trainer that restored
    ckpt-3: (run folder, its settings, ckpt-3's values of the step, the random state and every
    float variable). Tests work on copies."""
    run = str(tmp_path_factory.mktemp("template") / "run")
    shutil.copytree(tiny_endovis_run, run)
    with open(os.path.join(run, "settings.json")) as f:
        settings = S.resolve(S.from_dict(json.load(f)))
    trainer = new_trainer(settings, run)
    assert trainer.start == 3 and trainer.saver.checkpoints == [f"{run}/ckpt-3"]
    good = state_values(trainer)
    for _, v in trainer.saver.variables:
        v.assign_add(tf.ones_like(v))
    trainer.generator.state.assign_add(tf.ones_like(trainer.generator.state))
    trainer.step.assign(4)
    trainer.saver.save(4)
    return run, settings, good


@pytest.fixture
def two_checkpoint_run(two_checkpoint_template, tmp_path):
    """A copy of ``two_checkpoint_template`` (the state file names checkpoints relative to
    the folder, so the copy's name its own files)."""
    template, settings, good = two_checkpoint_template
    run = str(tmp_path / "run")
    shutil.copytree(template, run)
    return run, settings, good


def state_values(trainer):
    """The step, the loop's random state and every float variable of ``trainer`` (arrays)."""
    return [trainer.step.numpy(), trainer.generator.state.numpy(),
            *(v.numpy() for _, v in trainer.saver.variables)]


def new_trainer(settings, run):
    return loop.Trainer(settings, run, tf.distribute.get_strategy(), True,
                        loop.model_config(settings), None)


@pytest.mark.slow
def test_resume_skips_a_truncated_latest_checkpoint(two_checkpoint_run, capsys):
    run, settings, good = two_checkpoint_run
    truncate(f"{run}/ckpt-4")
    trainer = new_trainer(settings, run)
    out = capsys.readouterr().out
    assert out == (f"skipped checkpoint {run}/ckpt-4: unreadable (IndexError: Read less bytes "
                   "than requested)\n")
    assert trainer.start == 3
    for value, resumed in zip(good, state_values(trainer), strict=True):
        np.testing.assert_array_equal(resumed, value)
    assert trainer.saver.checkpoints == [f"{run}/ckpt-3"]
    trainer.saver.save(5)
    assert trainer.saver.checkpoints == [f"{run}/ckpt-3", f"{run}/ckpt-5"]
    assert tf.train.latest_checkpoint(run) == f"{run}/ckpt-5"


@pytest.mark.slow
def test_no_readable_checkpoint_is_one_error_naming_them(two_checkpoint_run, capsys):
    run, settings, _ = two_checkpoint_run
    truncate(f"{run}/ckpt-4")
    truncate(f"{run}/ckpt-3")
    with pytest.raises(checkpointing.UnreadableCheckpointError) as error:
        new_trainer(settings, run)
    message = str(error.value)
    assert "\n" not in message
    assert message.startswith(f"no checkpoint of {run} can be read: {run}/ckpt-4, "
                              f"{run}/ckpt-3 (")
    assert len(capsys.readouterr().out.splitlines()) == 2


@pytest.mark.slow
@pytest.mark.parametrize("command", ["evaluate", "export"])
def test_a_truncated_checkpoint_is_one_line_naming_it(command, two_checkpoint_run,
                                                      run_in_process, tmp_path,
                                                      smoke_endovis_root):
    run, _, _ = two_checkpoint_run
    truncate(f"{run}/ckpt-4")
    output = {"evaluate": (f"--data_root={smoke_endovis_root}",
                           f"--output_dir={tmp_path / 'eval'}"),
              "export": (f"--output={tmp_path / 'export'}",)}[command]
    proc = run_in_process(command, f"--checkpoint={run}/ckpt-4", *output, expect_ok=False)
    assert proc.returncode == 1
    assert proc.stderr.strip() == (
        f"experiments.{command}: checkpoint '{run}/ckpt-4' is unreadable (IndexError: Read "
        f"less bytes than requested): its {run}/ckpt-4.index or {run}/ckpt-4.data-* file is "
        "truncated or corrupt; give another checkpoint of the run (see README.md, 'Training')")

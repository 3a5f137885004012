"""The training loop: exact resume, crash-safe checkpoints, clean stop on signals, non-finite
losses, best checkpoint, architecture guard, mixed precision, progress output."""
import dataclasses
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import keras
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.data import sources
from ssl_pose.data.pipeline import SKIPPED_KEY
from ssl_pose.model import build_dau_net
from ssl_pose.run_dir import load_model, load_model_config, restore_weights
from ssl_pose.training import NonFiniteLossError, model_config, train
from ssl_pose.training import settings as S
from ssl_pose.training.data import training_dataset_fn
from ssl_pose.training.loop import _make_optimizer
from ssl_pose.training.progress import Progress

H, W, BATCH = 32, 40, 5


@pytest.fixture(scope="module")
def source(smoke_endovis_root):
    return sources.resolve_source("endovis", data_root=smoke_endovis_root)


def pipeline_fn(settings, source, nan_at_step=None, on_step=None):
    """The run's real input pipeline on the smoke stand-in. ``nan_at_step`` puts NaN into the
    targets of that (0-based) step's batch; ``on_step(step)`` runs in Python as each batch is
    made (ahead of training, by the prefetch depth)."""
    fn = training_dataset_fn(S.resolve(settings), source)[0]

    def wrapped(start):
        ds = fn(start).enumerate(start)

        def edit(step, batch):
            if nan_at_step is not None:
                bad = tf.equal(step, nan_at_step)
                batch = dict(batch, targets=tf.where(bad, batch["targets"] * np.nan,
                                                     batch["targets"]))
            if on_step is not None:
                tf.py_function(on_step, [step], [])
            return batch

        return ds.map(edit)

    return wrapped


def tiny_settings(method="supervised", iterations=6, dropout=0.1, precision="float32",
                  **loop):
    return S.TrainSettings(
        method=method,
        model=S.ModelSettings(base_features=4, depth=2, dropout=dropout),
        data=S.DataSettings(input_size=(H, W), augment="none"),
        optimizer=S.OptimizerSettings(learning_rate=3e-3),
        loop=S.LoopSettings(iterations=iterations, batch_size=BATCH, log_every=1000,
                            summary_every=2, image_summary_every=3, precision=precision,
                            **loop),
    )


def quiet():
    return io.StringIO()


def read_run(model_dir, config):
    student, teacher = build_dau_net(**config), build_dau_net(**config)
    optimizer = keras.optimizers.Adam()
    optimizer.build(student.trainable_variables)
    ckpt = tf.train.Checkpoint(model=student, teacher=teacher, optimizer=optimizer)
    ckpt.restore(tf.train.latest_checkpoint(model_dir)).expect_partial()
    return ([w.numpy() for w in student.weights + teacher.weights],
            int(optimizer.iterations.numpy()))


@pytest.mark.slow
def test_resumed_run_ends_with_identical_weights(source, tmp_path):
    """With deterministic ops, 6 steps in one go == 3 steps, stop, resume to 6 (dropout,
    RLReLU slope draws, optimizer state and teacher all restored)."""
    settings = tiny_settings("mean_teacher", iterations=6, deterministic=True,
                             checkpoint_every=100)
    data = pipeline_fn(settings, source)
    whole = train(settings, data, str(tmp_path / "a"), progress_stream=quiet())
    part = train(settings, data, str(tmp_path / "b"), stop_at_step=3, progress_stream=quiet())
    assert (part.status, part.step) == ("interrupted", 3)
    rest = train(settings, data, str(tmp_path / "b"), progress_stream=quiet())
    assert (rest.status, rest.start_step, rest.step) == ("completed", 3, 6)
    assert [h["total"] for h in part.history + rest.history] == [h["total"] for h in whole.history]
    config = model_config(S.resolve(settings))
    weights_a, iterations_a = read_run(str(tmp_path / "a"), config)
    weights_b, iterations_b = read_run(str(tmp_path / "b"), config)
    assert iterations_a == iterations_b == 6
    for a, b in zip(weights_a, weights_b):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_samples_the_pipeline_skipped_are_reported_as_they_happen_and_counted(source, tmp_path):
    """The stream counts the samples its error skipping dropped before each sample
    (pipeline.SKIPPED_KEY): here 3 before step 3's batch."""
    settings = tiny_settings(iterations=4, checkpoint_every=100)
    fn = pipeline_fn(settings, source)

    def with_skips(start):
        def edit(step, batch):
            dropped = tf.one_hot(2, BATCH, on_value=3, off_value=0, dtype=tf.int64)
            return dict(batch, **{SKIPPED_KEY: tf.where(tf.equal(step, 2), dropped,
                                                        batch[SKIPPED_KEY])})
        return fn(start).enumerate(start).map(edit)

    out = io.StringIO()
    result = train(settings, with_skips, str(tmp_path), progress_stream=out)
    assert (result.status, result.skipped_samples) == ("completed", 3)
    assert ("step 3: 3 training sample(s) could not be made and were skipped (3 in this run; "
            "TensorFlow's warning names the error)") in out.getvalue()


@pytest.mark.slow
def test_nan_loss_stops_with_step_and_term_and_keeps_last_good_checkpoint(source, tmp_path):
    """The loss of step 5 comes from the weights of ckpt-4, so ckpt-2 is the last good one."""
    settings = tiny_settings(iterations=10, checkpoint_every=2)
    with pytest.raises(NonFiniteLossError, match=r"'supervised' is nan at step 5.*last good "
                       r"checkpoint is \S*ckpt-2 \(\S*ckpt-4, whose weights led to it"):
        train(settings, pipeline_fn(settings, source, nan_at_step=4), str(tmp_path),
              progress_stream=quiet())
    assert tf.train.latest_checkpoint(str(tmp_path)).endswith("ckpt-2")
    model = build_dau_net(**model_config(S.resolve(settings)))
    restore_weights(model, str(tmp_path))
    assert all(np.all(np.isfinite(w.numpy())) for w in model.weights)


@pytest.mark.slow
def test_sigterm_checkpoints_its_step_and_stops_cleanly(source, tmp_path):
    """The checkpoint written on SIGTERM holds the step reached (what a resumed run starts
    from: test_resumed_run_ends_with_identical_weights) and the weights."""
    def send_sigterm(step):
        if int(step) == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    settings = tiny_settings(iterations=40, checkpoint_every=100)
    out = io.StringIO()
    result = train(settings, pipeline_fn(settings, source, on_step=send_sigterm), str(tmp_path),
                   progress_stream=out)
    assert result.status == "interrupted" and 1 <= result.step < 40
    assert result.checkpoint == str(tmp_path / f"ckpt-{result.step}")
    assert "SIGTERM received" in out.getvalue()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    reader = tf.train.load_checkpoint(result.checkpoint)
    assert reader.get_tensor("step/.ATTRIBUTES/VARIABLE_VALUE") == result.step
    model, prefix = load_model(str(tmp_path))
    assert prefix == result.checkpoint and len(model.weights) > 0


@pytest.mark.slow
def test_sigkill_during_training_leaves_a_loadable_latest_checkpoint(smoke_endovis_root,
                                                                     tmp_path, repo_root):
    script = textwrap.dedent(f'''
        from ssl_pose.data import sources
        from ssl_pose.training import settings as S, train
        from ssl_pose.training.data import training_dataset_fn
        settings = S.resolve(S.TrainSettings(
            model=S.ModelSettings(base_features=4, depth=2),
            data=S.DataSettings(input_size=({H}, {W}), augment="none"),
            loop=S.LoopSettings(iterations=100000, batch_size={BATCH}, checkpoint_every=1,
                                max_checkpoints=2, log_every=1)))
        source = sources.resolve_source("endovis", data_root={smoke_endovis_root!r})
        train(settings, training_dataset_fn(settings, source)[0], {str(tmp_path)!r})
    ''')
    stderr = open(tmp_path / "stderr.txt", "w+")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=repo_root,
                            stdout=subprocess.DEVNULL, stderr=stderr,
                            env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3"})
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            latest = tf.train.latest_checkpoint(str(tmp_path))
            if latest is not None and int(latest.rsplit("-", 1)[1]) >= 3:
                break
            time.sleep(0.05)
        else:
            stderr.seek(0)
            pytest.fail(f"the training subprocess wrote no third checkpoint (exit code "
                        f"{proc.poll()}):\n{stderr.read()[-3000:]}")
        time.sleep(0.137)  # land somewhere inside the next checkpoint writes
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        stderr.close()
    model, prefix = load_model(str(tmp_path))
    assert prefix == tf.train.latest_checkpoint(str(tmp_path))
    assert len(model.weights) > 0


@pytest.mark.slow
def test_best_checkpoint_keeps_the_best_evaluation(source, tmp_path):
    scores = {2: 0.5, 4: 0.9, 6: 0.7}
    seen = []

    def evaluate_fn(model, step):
        seen.append(step)
        return {"score": scores[step], "other": 1.0}

    settings = tiny_settings(iterations=6, checkpoint_every=2, max_checkpoints=5, eval_every=2,
                             best_metric="score", best_mode="max")
    result = train(settings, pipeline_fn(settings, source), str(tmp_path),
                   evaluate_fn=evaluate_fn, progress_stream=quiet())
    assert seen == [2, 4, 6]
    assert result.best == {"metric": "score", "value": 0.9, "step": 4}
    with open(tmp_path / "best" / "best.json") as f:
        assert json.load(f) == {"metric": "score", "mode": "max", "value": 0.9, "step": 4}
    best, _ = load_model(str(tmp_path / "best"))
    at4 = build_dau_net(**model_config(S.resolve(settings)))
    restore_weights(at4, str(tmp_path / "ckpt-4"))
    for a, b in zip(best.weights, at4.weights):
        np.testing.assert_array_equal(a.numpy(), b.numpy())


@pytest.mark.slow
def test_model_dir_of_another_architecture_is_refused_before_training(source, tmp_path,
                                                                       tiny_endovis_run):
    run = tmp_path / "run"
    shutil.copytree(tiny_endovis_run, run)
    files = sorted(os.listdir(run))
    recorded = load_model_config(str(run))["base_features"]
    other = tiny_settings(iterations=2)
    other = dataclasses.replace(other, model=dataclasses.replace(other.model,
                                                                 base_features=2 * recorded))
    with pytest.raises(ValueError, match=rf"different architecture.*base_features.*"
                                         rf"\({recorded}, {2 * recorded}\)"):
        train(other, pipeline_fn(other, source), str(run), progress_stream=quiet())
    assert sorted(os.listdir(run)) == files


@pytest.mark.slow
def test_mixed_bfloat16_trains_with_float32_losses_and_outputs(source, tmp_path):
    settings = tiny_settings("vat", iterations=3, precision="mixed_bfloat16")
    result = train(settings, pipeline_fn(settings, source), str(tmp_path),
                   progress_stream=quiet())
    assert result.step == 3
    assert all(np.isfinite(v) for h in result.history for v in h.values())
    assert keras.mixed_precision.global_policy().name == "float32"  # restored after building
    keras.mixed_precision.set_global_policy("mixed_bfloat16")
    try:
        model = build_dau_net(**model_config(S.resolve(settings)))
    finally:
        keras.mixed_precision.set_global_policy("float32")
    restore_weights(model, str(tmp_path))
    assert model.layers[1].compute_dtype == "bfloat16"
    assert model(tf.zeros([1, H, W, 3])).dtype == tf.float32


def test_mixed_float16_uses_loss_scaling():
    settings = S.resolve(tiny_settings(precision="mixed_float16"))
    assert isinstance(_make_optimizer(settings), keras.optimizers.LossScaleOptimizer)
    assert not isinstance(_make_optimizer(S.resolve(tiny_settings())),
                          keras.optimizers.LossScaleOptimizer)


def test_progress_plain_lines_when_not_a_terminal():
    out = io.StringIO()
    progress = Progress(10, start=0, stream=out, log_every=5, is_tty=False)
    for step in range(1, 11):
        progress.update(step, {"total": 0.5 / step})
    lines = out.getvalue().splitlines()
    assert [line.split()[1] for line in lines] == ["5/10", "10/10"]
    assert "it/s" in lines[0] and "ETA" in lines[0] and lines[1].endswith("total=0.05")


def test_progress_redraws_one_line_on_a_terminal():
    out = io.StringIO()
    progress = Progress(4, stream=out, is_tty=True, width=4)
    progress.update(4, {"total": 1.0})
    assert out.getvalue().startswith("\r[====] 4/4 ")


@pytest.mark.slow
def test_weight_average_is_evaluated_and_exported(source, tmp_path):
    """decay 0.5, one step: average = 0.5 * initial + 0.5 * trained weights; evaluation sees
    the average, the training checkpoint keeps the trained weights."""
    base = tiny_settings(iterations=1, eval_every=1)
    settings = dataclasses.replace(base, optimizer=dataclasses.replace(
        base.optimizer, weight_average_decay=0.5))
    config = model_config(S.resolve(settings))
    keras.utils.set_random_seed(settings.loop.seed)
    initial = [w.numpy() for w in build_dau_net(**config).weights]
    evaluated = []
    train(settings, pipeline_fn(settings, source), str(tmp_path),
          evaluate_fn=lambda model, step: evaluated.append(
              [w.numpy() for w in model.weights]) or {},
          progress_stream=quiet())
    trained = build_dau_net(**config)
    restore_weights(trained, str(tmp_path))
    averaged, _ = load_model(str(tmp_path / "averaged"))
    for w0, w1, avg, seen in zip(initial, trained.weights, averaged.weights, evaluated[0]):
        np.testing.assert_allclose(avg.numpy(), 0.5 * w0 + 0.5 * w1.numpy(), rtol=1e-6,
                                   atol=1e-7)
        np.testing.assert_array_equal(seen, avg.numpy())
    assert not all(np.array_equal(a, b.numpy()) for a, b in zip(initial, trained.weights))


def test_a_checkpoint_lacking_part_of_the_training_state_is_refused_by_name(tmp_path):
    """A checkpoint of an older layout (here: without the dropout seed) does not resume: one
    error that names the checkpoint and the state it lacks, instead of TensorFlow's assertion."""
    from ssl_pose.training.checkpointing import CheckpointSaver, IncompatibleCheckpointError

    weight = tf.Variable(1.0, name="weight")
    CheckpointSaver(str(tmp_path), tf.train.Checkpoint(weight=weight), 1).save(5)
    seed = tf.Variable([0, 0], name="dropout_seed_value")
    saver = CheckpointSaver(str(tmp_path), tf.train.Checkpoint(weight=weight, seed=seed), 1)
    with pytest.raises(IncompatibleCheckpointError,
                       match=r"cannot resume from .*ckpt-5: .*\(dropout_seed_value:0\)"):
        saver.restore_latest()

"""The training loop: exact resume, crash-safe checkpoints, clean stop on signals, non-finite
losses, best checkpoint, architecture guard, mixed precision, progress output."""
import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import keras
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.model import build_dau_net, load_model, restore_weights
from ssl_pose.training import NonFiniteLossError, model_config, train
from ssl_pose.training import settings as S
from ssl_pose.training.progress import Progress

H, W, BATCH = 32, 40, 5
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

DATASET_SOURCE = '''
import numpy as np
import tensorflow as tf

def blob_dataset_fn(H, W, BATCH, labelled=4, channels=9, nan_at_step=None, on_step=None):
    """Element k = batch of step start + k: random images, a fixed Gaussian blob target for
    the first ``labelled`` samples (mask 1), zeros / mask 0 for the rest. ``nan_at_step``
    puts NaN in that step's targets; ``on_step(step)`` is called (in Python) per batch."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    blob = np.exp(-((yy - 16) ** 2 + (xx - 20) ** 2) / 25.0)
    mask = np.array([1.0] * labelled + [0.0] * (BATCH - labelled), np.float32)
    targets = np.tile(blob[None, :, :, None], [BATCH, 1, 1, channels]) * mask[:, None, None, None]

    def fn(start):
        def make(step):
            seed = tf.stack([tf.constant(7, tf.int64), step])
            image = tf.random.stateless_uniform([BATCH, H, W, 3], seed, minval=-1.0, maxval=1.0)
            t = tf.constant(targets)
            if nan_at_step is not None:
                t = tf.where(tf.equal(step, nan_at_step), t * np.nan, t)
            if on_step is not None:
                tf.py_function(on_step, [step], [])
            return {"image": image, "targets": t, "label_mask": tf.constant(mask)}
        return tf.data.Dataset.range(start, 10**9).map(make)
    return fn
'''
exec(DATASET_SOURCE)


def tiny_settings(method="supervised", iterations=6, dropout=0.1, precision="float32",
                  **loop):
    return S.TrainSettings(
        method=method,
        model=S.ModelSettings(base_features=4, depth=2, dropout=dropout),
        data=S.DataSettings(input_size=(H, W)),
        optimizer=S.OptimizerSettings(learning_rate=3e-3),
        loop=S.LoopSettings(iterations=iterations, batch_size=BATCH, log_every=1000,
                            summary_every=2, image_summary_every=3, precision=precision,
                            **loop),
    )


def dataset(**kw):
    return blob_dataset_fn(H, W, BATCH, **kw)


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


def test_resumed_run_ends_with_identical_weights(tmp_path):
    """With deterministic ops, 6 steps in one go == 3 steps, stop, resume to 6 (dropout,
    RLReLU slope draws, optimizer state and teacher all restored)."""
    settings = tiny_settings("mean_teacher", iterations=6, deterministic=True,
                             checkpoint_every=100)
    whole = train(settings, dataset(), str(tmp_path / "a"), progress_stream=quiet())
    part = train(settings, dataset(), str(tmp_path / "b"), stop_at_step=3,
                 progress_stream=quiet())
    assert (part.status, part.step) == ("interrupted", 3)
    rest = train(settings, dataset(), str(tmp_path / "b"), progress_stream=quiet())
    assert (rest.status, rest.start_step, rest.step) == ("completed", 3, 6)
    assert [h["total"] for h in part.history + rest.history] == [h["total"] for h in whole.history]
    config = model_config(S.resolve(settings))
    weights_a, iterations_a = read_run(str(tmp_path / "a"), config)
    weights_b, iterations_b = read_run(str(tmp_path / "b"), config)
    assert iterations_a == iterations_b == 6
    for a, b in zip(weights_a, weights_b):
        np.testing.assert_array_equal(a, b)


def test_nan_loss_stops_with_step_and_term_and_keeps_last_checkpoint(tmp_path):
    settings = tiny_settings(iterations=10, checkpoint_every=2)
    with pytest.raises(NonFiniteLossError, match=r"'supervised' is nan at step 5.*ckpt-4"):
        train(settings, dataset(nan_at_step=4), str(tmp_path), progress_stream=quiet())
    assert tf.train.latest_checkpoint(str(tmp_path)).endswith("ckpt-4")
    model = build_dau_net(**model_config(S.resolve(settings)))
    restore_weights(model, str(tmp_path))
    assert all(np.all(np.isfinite(w.numpy())) for w in model.weights)


def test_sigterm_checkpoints_and_stops_cleanly_then_resumes(tmp_path):
    def send_sigterm(step):
        if int(step) == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    settings = tiny_settings(iterations=40, checkpoint_every=100)
    out = io.StringIO()
    result = train(settings, dataset(on_step=send_sigterm), str(tmp_path), progress_stream=out)
    assert result.status == "interrupted" and 1 <= result.step < 40
    assert result.checkpoint == str(tmp_path / f"ckpt-{result.step}")
    assert "SIGTERM received" in out.getvalue()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    again = train(dataclasses.replace(settings, loop=dataclasses.replace(
        settings.loop, iterations=result.step + 2)), dataset(), str(tmp_path),
        progress_stream=quiet())
    assert (again.start_step, again.step, again.status) == (result.step, result.step + 2,
                                                            "completed")


def test_sigkill_during_training_leaves_a_loadable_latest_checkpoint(tmp_path):
    script = DATASET_SOURCE + textwrap.dedent(f'''
        from ssl_pose.training import settings as S, train
        settings = S.TrainSettings(
            model=S.ModelSettings(base_features=4, depth=2),
            data=S.DataSettings(input_size=({H}, {W})),
            loop=S.LoopSettings(iterations=100000, batch_size={BATCH}, checkpoint_every=1,
                                max_checkpoints=2, log_every=1))
        train(settings, blob_dataset_fn({H}, {W}, {BATCH}), {str(tmp_path)!r})
    ''')
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, env={**os.environ,
                                                            "TF_CPP_MIN_LOG_LEVEL": "3"})
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            latest = tf.train.latest_checkpoint(str(tmp_path))
            if latest is not None and int(latest.rsplit("-", 1)[1]) >= 3:
                break
            time.sleep(0.05)
        else:
            pytest.fail("the training subprocess wrote no checkpoint within 90 s")
        time.sleep(0.137)  # land somewhere inside the next checkpoint writes
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    model, prefix = load_model(str(tmp_path))
    assert prefix == tf.train.latest_checkpoint(str(tmp_path))
    assert len(model.weights) > 0


def test_best_checkpoint_keeps_the_best_evaluation(tmp_path):
    scores = {2: 0.5, 4: 0.9, 6: 0.7}
    seen = []

    def evaluate_fn(model, step):
        seen.append(step)
        return {"score": scores[step], "other": 1.0}

    settings = tiny_settings(iterations=6, checkpoint_every=2, max_checkpoints=5, eval_every=2,
                             best_metric="score", best_mode="max")
    result = train(settings, dataset(), str(tmp_path), evaluate_fn=evaluate_fn,
                   progress_stream=quiet())
    assert seen == [2, 4, 6]
    assert result.best == {"metric": "score", "value": 0.9, "step": 4}
    with open(tmp_path / "best" / "best.json") as f:
        assert json.load(f) == {"metric": "score", "mode": "max", "value": 0.9, "step": 4}
    best, _ = load_model(str(tmp_path / "best"))
    at4 = build_dau_net(**model_config(S.resolve(settings)))
    restore_weights(at4, str(tmp_path / "ckpt-4"))
    for a, b in zip(best.weights, at4.weights):
        np.testing.assert_array_equal(a.numpy(), b.numpy())


def test_model_dir_of_another_architecture_is_refused_before_training(tmp_path):
    train(tiny_settings(iterations=1), dataset(), str(tmp_path), progress_stream=quiet())
    other = tiny_settings(iterations=2)
    other = dataclasses.replace(other, model=dataclasses.replace(other.model, base_features=8))
    with pytest.raises(ValueError, match=r"different architecture.*base_features.*\(4, 8\)"):
        train(other, dataset(), str(tmp_path), progress_stream=quiet())
    assert tf.train.latest_checkpoint(str(tmp_path)).endswith("ckpt-1")


@pytest.mark.parametrize("precision,steps", [("mixed_bfloat16", 3), ("mixed_float16", 1)])
def test_mixed_precision_trains_with_float32_losses(precision, steps, tmp_path):
    result = train(tiny_settings("vat", iterations=steps, precision=precision), dataset(),
                   str(tmp_path), progress_stream=quiet())
    assert result.step == steps
    assert all(np.isfinite(v) for h in result.history for v in h.values())
    assert keras.mixed_precision.global_policy().name == "float32"
    reader = tf.train.load_checkpoint(result.checkpoint)
    names = reader.get_variable_to_shape_map()
    if precision == "mixed_float16":
        assert any("loss_scale" in n or "dynamic_scale" in n for n in names), sorted(names)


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

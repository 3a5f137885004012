"""The run directory's lock (``ssl_pose.run_lock``), the removal of a dead run's temporary
checkpoint files, and the checks that training can write its run directory: the lock module in
this process, then the train command on the smoke stand-in (one real training process, killed
with SIGKILL, for the stale lock)."""
import errno
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import uuid

import keras
import numpy as np
import pytest
import tensorflow as tf
from tensorflow.python.lib.io import file_io

from ssl_pose import run_lock
from ssl_pose.model import build_dau_net
from ssl_pose.run_dir import load_model_config
from ssl_pose.run_lock import LOCK_FILE, RunDirError, RunLock, RunLockedError
from ssl_pose.training import checkpointing, loop
from ssl_pose.training import settings as S

HOST = socket.gethostname()
STARTUP_TIMEOUT = 300  # seconds the training child may take to take the lock


def tiny_flags(data_root, model_dir, *more):
    return [f"--data_root={data_root}", "--input_height=32", "--input_width=40",
            "--base_features=4", "--depth=3", f"--model_dir={model_dir}", *more]


def record(path):
    with open(path) as f:
        return json.load(f)


def dead_pid():
    """The pid of a process that has ended (and been reaped)."""
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


# --- the lock -------------------------------------------------------------------------------
def test_lock_records_pid_host_start_and_command_and_release_removes_it(tmp_path):
    run = tmp_path / "new" / "run"
    lock = RunLock(str(run), command="python -m experiments.train --seed=1")
    assert lock.acquire() is None
    holder = record(run / LOCK_FILE)
    assert (holder["pid"], holder["host"], holder["command"]) == (
        os.getpid(), HOST, "python -m experiments.train --seed=1")
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", holder["since"])
    (tmp_path / "new" / "kept").mkdir()
    lock.release()
    assert os.listdir(tmp_path / "new") == ["kept"]  # "run", made by acquire, empty: removed


def test_a_second_lock_is_refused_naming_the_holder(tmp_path):
    with RunLock(str(tmp_path), command="first") as first:
        first.acquire()
        with pytest.raises(RunLockedError) as refused:
            RunLock(str(tmp_path), command="second").acquire()
        assert record(tmp_path / LOCK_FILE)["command"] == "first"
    message = str(refused.value)
    assert f"pid {os.getpid()} on host {HOST} since " in message
    assert "in use by a training run" in message and "(first)" in message
    assert "\n" not in message


def test_a_stale_lock_of_a_dead_pid_on_this_host_is_taken_over(tmp_path):
    pid = dead_pid()
    (tmp_path / LOCK_FILE).write_text(json.dumps(
        {"pid": pid, "host": HOST, "since": "2026-01-02T03:04:05Z", "command": "old"}))
    lock = RunLock(str(tmp_path), command="new")
    note = lock.acquire()
    assert note == (f"took over the stale lock {tmp_path / LOCK_FILE} of pid {pid} on host "
                    f"{HOST} since 2026-01-02T03:04:05Z (old): that process is no longer "
                    "running")
    assert record(tmp_path / LOCK_FILE)["pid"] == os.getpid()
    lock.release()


def test_a_free_lock_naming_a_live_pid_of_this_host_is_taken_over_as_a_reused_pid(tmp_path):
    (tmp_path / LOCK_FILE).write_text(json.dumps(
        {"pid": os.getppid(), "host": HOST, "since": "2026-01-02T03:04:05Z", "command": "old"}))
    with RunLock(str(tmp_path)) as lock:
        assert lock.acquire().endswith(
            f"of pid {os.getppid()} on host {HOST} since 2026-01-02T03:04:05Z (old): that "
            "process is running but no longer holds the lock (a reused pid)")


def test_a_lock_left_by_another_host_is_refused_and_kept(tmp_path):
    left = {"pid": os.getpid(), "host": "elsewhere.example.org",
            "since": "2026-01-02T03:04:05Z", "command": "old"}
    (tmp_path / LOCK_FILE).write_text(json.dumps(left))
    with pytest.raises(RunLockedError, match=re.escape(
            f"pid {os.getpid()} on host elsewhere.example.org since 2026-01-02T03:04:05Z")) as e:
        RunLock(str(tmp_path)).acquire()
    assert f"if that run has ended, remove {tmp_path / LOCK_FILE} and run again" in str(e.value)
    assert record(tmp_path / LOCK_FILE) == left
    (tmp_path / LOCK_FILE).unlink()
    with RunLock(str(tmp_path)) as lock:
        assert lock.acquire() is None


def test_the_lock_is_released_when_the_block_raises(tmp_path):
    with pytest.raises(RuntimeError, match="boom"):
        with RunLock(str(tmp_path)) as lock:
            lock.acquire()
            raise RuntimeError("boom")
    assert not (tmp_path / LOCK_FILE).exists()
    with RunLock(str(tmp_path)) as again:
        assert again.acquire() is None  # no stale lock to take over


def test_a_non_chief_worker_takes_no_lock_and_writes_nothing(tmp_path):
    run = tmp_path / "run"
    assert loop.hold_run_dir(str(run), S.TrainSettings(), chief=False) is None
    assert not run.exists()


def test_train_refuses_a_lock_of_another_folder(tmp_path):
    os.makedirs(tmp_path / "b")
    with RunLock(str(tmp_path / "a")) as lock:
        lock.acquire()
        with pytest.raises(ValueError, match=r"train\(lock=\.\.\.\) must be the held lock of "
                                             r"model_dir '.*/b'; got the held lock of '.*/a'"):
            loop.train(S.TrainSettings(), lambda start: None, str(tmp_path / "b"), lock=lock)


# --- leftovers of interrupted saves ---------------------------------------------------------
def test_only_the_temporary_names_of_checkpoint_saves_are_removed(tmp_path):
    hex32 = uuid.uuid4().hex
    (tmp_path / "ckpt-3_temp").mkdir()
    (tmp_path / "ckpt-3_temp" / "part-00000-of-00001.index").write_text("x")
    (tmp_path / "ckpt-12_temp").mkdir()
    (tmp_path / f"checkpoint.tmp{hex32}").write_text("")
    kept = ["checkpoint", "checkpoint.tmpXYZ", f"checkpoint.tmp{hex32[:-1]}", "ckpt-3.index",
            "ckpt-4_temp", "ckpt-x_temp", "mine_temp", "ckpt-5_temp.bak", "notes.txt"]
    for name in kept:
        if name.endswith("_temp") and name != "ckpt-4_temp":  # ckpt-4_temp: a file
            (tmp_path / name).mkdir()
        else:
            (tmp_path / name).write_text("")
    (tmp_path / "elsewhere").mkdir()
    os.symlink(tmp_path / "elsewhere", tmp_path / "ckpt-6_temp")
    assert checkpointing.remove_leftovers(str(tmp_path)) == [
        f"checkpoint.tmp{hex32}", "ckpt-12_temp/", "ckpt-3_temp/"]
    assert sorted(os.listdir(tmp_path)) == sorted([*kept, "elsewhere", "ckpt-6_temp"])
    assert checkpointing.remove_leftovers(str(tmp_path / "absent")) == []


class _Interrupted(BaseException):
    """Stands for a kill in the middle of a save."""


def test_the_state_file_tensorflow_leaves_when_interrupted_is_a_leftover(tmp_path,
                                                                         monkeypatch):
    def killed(*args, **kwargs):
        raise _Interrupted

    manager = tf.train.CheckpointManager(tf.train.Checkpoint(v=tf.Variable(1.0)),
                                         str(tmp_path), max_to_keep=1, checkpoint_name="ckpt")
    monkeypatch.setattr(file_io, "rename", killed)
    with pytest.raises(_Interrupted):
        manager.save(checkpoint_number=7)
    monkeypatch.undo()
    left = [n for n in os.listdir(tmp_path) if n.startswith("checkpoint.tmp")]
    assert len(left) == 1
    assert checkpointing.remove_leftovers(str(tmp_path)) == left
    assert sorted(os.listdir(tmp_path)) == ["ckpt-7.data-00000-of-00001", "ckpt-7.index"]


# --- writable folders and free space --------------------------------------------------------
def refuse_probes_in(folder, monkeypatch):
    """Makes the probe file fail (permission denied) in ``folder`` only."""
    mkstemp = run_lock.tempfile.mkstemp

    def probe(dir, prefix):
        if os.path.abspath(dir) == os.path.abspath(folder):
            raise PermissionError(errno.EACCES, "Permission denied", dir)
        return mkstemp(dir=dir, prefix=prefix)

    monkeypatch.setattr(run_lock.tempfile, "mkstemp", probe)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a read-only folder")
def test_a_read_only_folder_is_refused(tmp_path):
    tmp_path.chmod(0o555)
    try:
        with pytest.raises(RunDirError, match=f"cannot write in '{tmp_path}'"):
            run_lock.check_writable(str(tmp_path))
    finally:
        tmp_path.chmod(0o755)


def test_a_folder_that_cannot_be_written_is_refused_and_one_to_be_made_probes_its_parent(
        tmp_path, monkeypatch):
    refuse_probes_in(tmp_path, monkeypatch)
    with pytest.raises(RunDirError, match=re.escape(
            f"cannot write in '{tmp_path}': Permission denied; training writes")):
        run_lock.check_writable(str(tmp_path))
    with pytest.raises(RunDirError, match=re.escape(
            f"cannot write in '{tmp_path}/a/b' (in '{tmp_path}', where it is made)")):
        run_lock.check_writable(str(tmp_path / "a" / "b"))
    assert os.listdir(tmp_path) == []


def test_best_folder_is_checked_when_a_best_metric_is_kept(tmp_path, monkeypatch):
    (tmp_path / "best").mkdir()
    refuse_probes_in(tmp_path / "best", monkeypatch)
    settings = S.TrainSettings(loop=S.LoopSettings(eval_every=1, best_metric="seen/f1"))
    with pytest.raises(RunDirError, match=f"cannot write in '{tmp_path / 'best'}'"):
        loop.hold_run_dir(str(tmp_path), settings, chief=True)
    assert sorted(os.listdir(tmp_path)) == ["best"]  # refused before the lock
    with loop.hold_run_dir(str(tmp_path), S.TrainSettings(), chief=True):
        pass  # without a best metric, best/ is not written


@pytest.mark.slow
def test_a_read_only_run_directory_is_a_usage_error_before_loading_data(
        run_in_process, smoke_endovis_root, tmp_path, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    refuse_probes_in(run, monkeypatch)  # chmod does not stop root, who runs these tests here
    proc = run_in_process("train", *tiny_flags(smoke_endovis_root, run, "--iterations=1"),
                          expect_ok=False)
    assert proc.returncode == 1
    assert proc.stderr == (f"experiments.train: cannot write in '{run}': Permission denied; "
                           "training writes its checkpoints there: give a writable run "
                           "directory or change its permissions\n")
    assert proc.stdout == "" and os.listdir(run) == []


def test_checkpoint_bytes_counts_every_variable_it_reaches():
    checkpoint = tf.train.Checkpoint(
        a=tf.Variable(tf.zeros([10])),                                  # 10 float32: 40
        nested=tf.train.Checkpoint(step=tf.Variable(0, dtype=tf.int64)),  # 1 int64: 8
        keras=keras.Variable(np.zeros((2, 3), np.float16)))               # 6 float16: 12
    assert checkpointing.checkpoint_bytes(checkpoint) == 60


def test_free_space_below_the_need_is_refused_with_both_figures(tmp_path, monkeypatch):
    usage = run_lock.shutil.disk_usage(tmp_path)
    monkeypatch.setattr(run_lock.shutil, "disk_usage",
                        lambda path: usage._replace(free=999))
    run_lock.check_free_space(str(tmp_path), 999)
    with pytest.raises(RunDirError, match=re.escape(
            f"not enough free disk space in '{tmp_path}' for a checkpoint: about 1000 bytes "
            "are needed, 999 are free")):
        run_lock.check_free_space(str(tmp_path), 1000)


@pytest.mark.slow
def test_the_free_space_needed_counts_best_and_averaged_weights(
        run_in_process, smoke_endovis_root, tmp_path, monkeypatch):
    run = tmp_path / "run"
    usage = run_lock.shutil.disk_usage(tmp_path)
    monkeypatch.setattr(run_lock.shutil, "disk_usage", lambda path: usage._replace(free=1000))
    proc = run_in_process("train", *tiny_flags(
        smoke_endovis_root, run, "--iterations=2", "--eval_every=1", "--best_metric=map_mse",
        "--best_mode=min", "--weight_average_decay=0.9"), expect_ok=False)
    assert proc.returncode == 1
    message = proc.stderr.strip()
    assert (f"not enough free disk space in '{run}' for a checkpoint, best/ and averaged/: "
            "about ") in message
    model = build_dau_net(**load_model_config(str(run)))
    weights = sum(w.numpy().nbytes for w in model.weights)
    trainable = sum(w.numpy().nbytes for w in model.trainable_weights)
    # training state (weights, two Adam moments, the average's shadow) + best/ + averaged/
    need = int(re.search(r"about (\d+) bytes", message).group(1))
    assert need >= weights + 2 * trainable + trainable + 2 * weights
    assert tf.train.latest_checkpoint(str(run)) is None


# --- two trainings, one run directory -------------------------------------------------------
def wait_for_lock_of(child, path):
    """Waits until the process ``child`` holds the lock file ``path``."""
    deadline = time.monotonic() + STARTUP_TIMEOUT
    while time.monotonic() < deadline:
        assert child.poll() is None, f"the training child ended with status {child.returncode}"
        holder = run_lock.read_holder(path)
        if holder is not None and holder.get("pid") == child.pid:
            return
        time.sleep(0.05)
    raise AssertionError(f"the training child did not take {path} in {STARTUP_TIMEOUT} s")


@pytest.mark.slow
def test_a_live_run_refuses_a_second_and_a_killed_one_is_taken_over(
        run_in_process, smoke_endovis_root, repo_root, tmp_path, monkeypatch):
    """One training child holds the run directory; a second run is refused naming it; after a
    SIGKILL, the same command again takes over the stale lock and removes the planted leftovers
    of interrupted saves and nothing else. That run is stopped before its first step by a full
    disk (``shutil.disk_usage`` made to say 1000 bytes free), so the test trains nothing."""
    run = tmp_path / "run"
    lock_file = str(run / LOCK_FILE)
    flags = tiny_flags(smoke_endovis_root, run, "--iterations=100000", "--checkpoint_every=100000")
    with open(tmp_path / "first.log", "w") as log:
        first = subprocess.Popen([sys.executable, "-m", "experiments.train", *flags],
                                 cwd=repo_root, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for_lock_of(first, lock_file)
        second = run_in_process("train", *flags, expect_ok=False)
        assert first.poll() is None, "the first run ended before the second was refused"
        first.send_signal(signal.SIGKILL)
        first.wait()
    finally:
        first.kill()
    assert second.returncode == 1 and second.stdout == ""
    assert re.fullmatch(
        rf"experiments\.train: run directory '{run}' is in use by a training run: pid "
        rf"{first.pid} on host {re.escape(HOST)} since \S+ \(.*--iterations=100000.*\); wait "
        r"for it to end, stop it, or give another run directory", second.stderr.strip())

    assert run_lock.read_holder(lock_file)["pid"] == first.pid  # left behind by the kill
    hex32 = uuid.uuid4().hex
    (run / "ckpt-3_temp").mkdir()
    (run / "ckpt-3_temp" / "part-00000-of-00001.index").write_text("x")
    for name in (f"checkpoint.tmp{hex32}", "checkpoint.tmpXYZ", "notes.txt"):
        (run / name).write_text("")
    usage = run_lock.shutil.disk_usage(tmp_path)
    monkeypatch.setattr(run_lock.shutil, "disk_usage", lambda path: usage._replace(free=1000))
    third = run_in_process("train", *flags, expect_ok=False)
    lines = third.stdout.splitlines()
    assert lines[0].startswith(f"took over the stale lock {lock_file} of pid {first.pid} on "
                               f"host {HOST} since ")
    assert lines[0].endswith(": that process is no longer running")
    assert lines[1] == (f"removed what an interrupted run left of its checkpoint saves in "
                        f"{run}: checkpoint.tmp{hex32}, ckpt-3_temp/")
    names = set(os.listdir(run))
    assert {"checkpoint.tmpXYZ", "notes.txt"} <= names
    assert not names & {"ckpt-3_temp", f"checkpoint.tmp{hex32}", LOCK_FILE}

    assert third.returncode == 1
    message = third.stderr.strip()
    assert re.fullmatch(rf"experiments\.train: not enough free disk space in '{run}' for a "
                        r"checkpoint: about \d+ bytes are needed, 1000 are free; .*", message)
    model = build_dau_net(**load_model_config(str(run)))
    weights_and_adam_moments = 3 * sum(w.numpy().nbytes for w in model.trainable_weights)
    assert int(re.search(r"about (\d+) bytes", message).group(1)) >= weights_and_adam_moments
    assert tf.train.latest_checkpoint(str(run)) is None and "step 1" not in third.stdout

"""Training checkpoints: the latest ones for resuming, and the best one by a chosen metric.

A training checkpoint (``tf.train.Checkpoint``) holds the model (attribute ``model``, so
``ssl_pose.run_dir.restore_weights`` reads it), the optimizer (Adam moments, iteration count, loss
scale), the step, the ``tf.random.Generator`` of the loop, the models' random-seed states
(dropout), the student's per-step dropout seed (``dropout_seed``), and the method's state (mean
teacher's ``teacher``) and, when enabled, the weight average. It does **not** hold a tf.data
iterator: the input pipeline is rebuilt with ``dataset_fn(start_step)``, whose element k is the
batch of global step ``start_step + k``, so the step alone restores the input position.

``tf.train.CheckpointManager`` writes the data and index files of a checkpoint first and then
replaces the ``checkpoint`` state file atomically (write to a temporary file, rename), so a
process killed mid-write leaves the previous checkpoint as the latest loadable one. Files that
are cut short afterwards (a full disk, a copy interrupted) are skipped on resume in favour of
the newest checkpoint that reads (``CheckpointSaver.restore_latest``). No checkpoint holds a
NaN / Inf: saving checks every floating-point variable first.

Multi-worker training: every worker saves (saving may involve collective reads), the chief into
the model directory, the others into a temporary folder that is deleted afterwards.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile

import keras
import tensorflow as tf
# the CheckpointManager's own (atomic) writer of its state file, names relative to the folder
from tensorflow.python.checkpoint.checkpoint_management import update_checkpoint_state_internal

from ssl_pose.jsonfile import write_json
from ssl_pose.run_dir import (BEST_DIR, BEST_STATE, CHECKPOINT_PREFIX, MODEL_CONFIG_FILE,
                               READ_ERRORS, load_model_config, read_error, save_model_config)

STATE_FILE = "checkpoint"  # tf.train.CheckpointManager's state file: the latest and the kept


class IncompatibleCheckpointError(ValueError):
    """A model directory's latest checkpoint cannot restore this run's training state."""


def check_model_dir(model_dir: str, model_config: dict) -> None:
    """Raise ValueError if ``model_dir`` holds a checkpoint of another architecture.

    Compares ``model_config`` (``build_dau_net`` keyword arguments) with the directory's
    ``model_config.json``; a directory without checkpoints or without that file passes, and
    one with checkpoints and an unreadable file is refused (ValueError naming it).
    """
    if not os.path.isdir(model_dir) or tf.train.latest_checkpoint(model_dir) is None:
        return
    if not os.path.isfile(os.path.join(model_dir, MODEL_CONFIG_FILE)):
        return
    try:
        saved = load_model_config(model_dir)
    except ValueError as e:
        raise ValueError(f"cannot resume the run in {model_dir!r}: {e}") from None
    ours = json.loads(json.dumps(model_config))
    if saved != ours:
        diff = {k: (saved.get(k), ours.get(k)) for k in sorted(set(saved) | set(ours))
                if saved.get(k) != ours.get(k)}
        raise ValueError(
            f"model_dir {model_dir!r} holds a checkpoint of a different architecture: "
            f"(saved, requested) = {diff}. Use another --model_dir, or the saved settings "
            "to resume (see README.md, 'Training')"
        )


class NonFiniteStateError(RuntimeError):
    """The state of a checkpoint about to be saved holds NaN / Inf; nothing was written.

    ``step``: the step of the refused save; ``names``: the non-finite variables' names."""

    def __init__(self, step: int, names: list[str]):
        self.step, self.names = step, names
        shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        super().__init__(f"the training state is non-finite at step {step} ({shown}); "
                         "it was not saved")


class UnreadableCheckpointError(ValueError):
    """None of a model directory's checkpoints can be read (truncated or corrupt files)."""


def float_variables(checkpoint: tf.train.Checkpoint) -> list[tuple[str, tf.Variable]]:
    """(name, variable) of every floating-point variable reachable from ``checkpoint``: the
    part of a training state that can hold NaN / Inf. A Keras variable is named by its path
    and given as its backing ``tf.Variable``."""
    found = []
    for item in tf.train.TrackableView(checkpoint).descendants():
        name = item.path if isinstance(item, keras.Variable) else None
        if isinstance(item, keras.Variable):
            item = item.value
        if isinstance(item, tf.Variable) and item.dtype.is_floating:
            found.append((name or item.name.split(":")[0], item))
    return found


def nonfinite_names(variables: list[tuple[str, tf.Variable]]) -> list[str]:
    """Names of the (name, variable) pairs ``variables`` holding NaN or Inf ([] when all are
    finite).

    The common case costs one reduction over the variables' per-variable flags and one read
    back to the host; the names are looked up only when some value is non-finite."""
    if not variables:
        return []
    flags = tf.stack([tf.reduce_all(tf.math.is_finite(v)) for _, v in variables])
    if bool(tf.reduce_all(flags)):
        return []
    return [name for (name, _), ok in zip(variables, flags.numpy()) if not ok]


def checkpoint_step(prefix: str) -> int:
    """The step of a training checkpoint prefix ``.../ckpt-<step>``."""
    return int(prefix.rsplit("-", 1)[1])


class CheckpointSaver:
    """A ``tf.train.CheckpointManager`` over ``directory`` that also works on non-chief workers.

    Saving refuses a non-finite state (``NonFiniteStateError``), so every checkpoint written
    holds finite weights and optimizer state. Restoring falls back past unreadable checkpoints
    (``restore_latest``), and ``forget`` takes checkpoints out of the ``checkpoint`` state file
    (the newest kept one becomes the latest); the files themselves stay on disk in both cases,
    for inspection, and a later save of the same step overwrites them.

    Args:
      directory: where checkpoints live (the chief writes here).
      checkpoint: the ``tf.train.Checkpoint`` to save / restore.
      max_to_keep: how many recent checkpoints the chief keeps.
      is_chief: False on non-chief workers of a multi-worker run (they save to a temporary
        folder, deleted after each save, and restore from ``directory``).
    """

    def __init__(self, directory: str, checkpoint: tf.train.Checkpoint, max_to_keep: int = 3,
                 is_chief: bool = True):
        self.directory = directory
        self.checkpoint = checkpoint
        self.is_chief = is_chief
        self.max_to_keep = max_to_keep
        if is_chief:
            self._open_manager()

    def _open_manager(self) -> None:
        """(Re)reads the ``checkpoint`` state file into a new CheckpointManager."""
        self.manager = tf.train.CheckpointManager(
            self.checkpoint, self.directory, max_to_keep=self.max_to_keep,
            checkpoint_name=CHECKPOINT_PREFIX)

    @property
    def variables(self) -> list[tuple[str, tf.Variable]]:
        """(name, variable) of the checkpoint's floating-point variables, as they are now
        (``float_variables``; a variable created after this saver is included)."""
        return float_variables(self.checkpoint)

    @property
    def latest(self) -> str | None:
        """Prefix of the latest checkpoint in ``directory`` (None if there is none)."""
        return tf.train.latest_checkpoint(self.directory)

    @property
    def checkpoints(self) -> list[str]:
        """Prefixes of the checkpoints the ``checkpoint`` state file lists, oldest first (the
        latest last)."""
        state = tf.train.get_checkpoint_state(self.directory)
        if state is None or not state.model_checkpoint_path:
            return []
        paths = list(state.all_model_checkpoint_paths)
        if state.model_checkpoint_path not in paths:
            paths.append(state.model_checkpoint_path)
        return paths

    def restore_latest(self, report=print) -> str | None:
        """Restore the newest readable checkpoint if there is one; returns its prefix or None.

        The checkpoints of the state file are tried newest first; each one that cannot be read
        (a truncated or corrupt file) is skipped with one line to ``report`` naming it and the
        error, and the chief then takes the skipped ones out of the state file (``forget``),
        so that later saves and ``max_to_keep`` go on from the one restored. The restore that
        succeeds assigns every variable of the state (``assert_existing_objects_matched``) and
        supersedes the deferred restorations a failed one queued, so whatever a failed read
        left, the variables hold exactly the restored checkpoint's values.

        Raises UnreadableCheckpointError naming the files when none reads, and
        IncompatibleCheckpointError when one lacks part of this run's training state (e.g.
        one written by another version of ssl-pose)."""
        candidates = self.checkpoints
        skipped = []
        for prefix in reversed(candidates):
            try:
                self.checkpoint.restore(prefix).assert_existing_objects_matched()
            except READ_ERRORS as e:
                report(f"skipped checkpoint {prefix}: unreadable ({read_error(e)})")
                skipped.append(prefix)
                continue
            except AssertionError as e:
                raise _incompatible(prefix, e) from None
            if skipped:
                self.forget(skipped)
            return prefix
        if candidates:
            raise UnreadableCheckpointError(
                f"no checkpoint of {self.directory} can be read: {', '.join(skipped)} (a "
                "prefix's .index or .data-* file is truncated or corrupt); give a new "
                "--model_dir, or remove the 'checkpoint' file there to start from step 0")
        return None

    def forget(self, prefixes: list[str]) -> str | None:
        """Takes ``prefixes`` out of the ``checkpoint`` state file (chief only; their files stay
        on disk); returns the latest checkpoint left, None when none is (the state file is then
        removed, and a run in ``directory`` starts from step 0)."""
        if not self.is_chief:
            return self.latest
        state = tf.train.get_checkpoint_state(self.directory)
        paths = list(state.all_model_checkpoint_paths)
        times = (list(state.all_model_checkpoint_timestamps)
                 or [state.last_preserved_timestamp] * len(paths))
        dropped = {os.path.basename(p) for p in prefixes}
        kept = [(p, t) for p, t in zip(paths, times) if os.path.basename(p) not in dropped]
        if kept:
            update_checkpoint_state_internal(
                os.path.abspath(self.directory), os.path.abspath(kept[-1][0]),
                [os.path.abspath(p) for p, _ in kept], save_relative_paths=True,
                all_model_checkpoint_timestamps=[t for _, t in kept],
                last_preserved_timestamp=state.last_preserved_timestamp)
        else:
            os.remove(os.path.join(self.directory, STATE_FILE))
        self._open_manager()
        return self.latest

    def save(self, step: int) -> str:
        """Save at ``step`` (checkpoint number = step); returns the written prefix.

        Raises NonFiniteStateError, writing nothing, when a variable holds NaN / Inf."""
        bad = nonfinite_names(self.variables)
        if bad:
            raise NonFiniteStateError(step, bad)
        if self.is_chief:
            return self.manager.save(checkpoint_number=step)
        tmp = tempfile.mkdtemp(prefix="ssl_pose_worker_ckpt_")
        try:
            tf.train.CheckpointManager(self.checkpoint, tmp, max_to_keep=1).save(step)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return ""


def _incompatible(prefix: str, error: AssertionError) -> IncompatibleCheckpointError:
    """The error for a checkpoint ``prefix`` lacking part of the training state."""
    missing = re.findall(r"<tf\.Variable '([^']+)'", str(error))
    return IncompatibleCheckpointError(
        f"cannot resume from {prefix}: it lacks part of this run's training state "
        f"({', '.join(missing) or 'see TensorFlow: ' + str(error)[:200]}); it was "
        "written by another version of ssl-pose or for other settings. Its weights "
        "still load (evaluate, export); to train, give a new --model_dir "
        "(README.md, 'Training')")


class BestCheckpoint:
    """Keeps the model of the best evaluation so far under ``model_dir/best``.

    ``metric`` is a key of the dict ``evaluate_fn`` returns and ``mode`` "max" or "min". The best
    value and its step are stored in ``best/best.json`` (so a resumed run continues the
    comparison), the model config in ``best/model_config.json`` and the weights as a
    ``tf.train.Checkpoint(model=...)``, so ``ssl_pose.run_dir.load_model(model_dir + '/best')``
    loads it.
    """

    def __init__(self, model_dir: str, model, model_config: dict, metric: str, mode: str = "max",
                 is_chief: bool = True):
        if mode not in ("max", "min"):
            raise ValueError(f"best checkpoint mode must be 'max' or 'min', got {mode!r}")
        self.directory = os.path.join(model_dir, BEST_DIR)
        self.metric = metric
        self.mode = mode
        self.model_config = model_config
        self.saver = CheckpointSaver(self.directory, tf.train.Checkpoint(model=model),
                                     max_to_keep=1, is_chief=is_chief)
        self.is_chief = is_chief
        self.best_value, self.best_step = self._read_state()

    def _state_path(self) -> str:
        return os.path.join(self.directory, BEST_STATE)

    def _read_state(self):
        path = self._state_path()
        if not os.path.isfile(path):
            return None, None
        with open(path) as f:
            state = json.load(f)
        if state.get("metric") != self.metric or state.get("mode") != self.mode:
            return None, None
        return state["value"], state["step"]

    def is_better(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if self.best_value is None:
            return True
        return value > self.best_value if self.mode == "max" else value < self.best_value

    def update(self, step: int, metrics: dict) -> bool:
        """Save the model if ``metrics[metric]`` beats the best so far; returns whether it did.

        Raises KeyError naming the metric and the available keys if it is missing.
        """
        if self.metric not in metrics:
            raise KeyError(
                f"best-checkpoint metric {self.metric!r} not among the evaluation results "
                f"{sorted(metrics)}")
        value = float(metrics[self.metric])
        if not self.is_better(value):
            return False
        self.saver.save(step)
        self.best_value, self.best_step = value, step
        if self.is_chief:
            save_model_config(self.directory, self.model_config)
            write_json(self._state_path(), {"metric": self.metric, "mode": self.mode,
                                            "value": value, "step": step})
        return True


# What a ``tf.train.CheckpointManager`` save writes temporarily (TensorFlow 2.21 source): the
# sharded save's folder ``<prefix>_temp`` (``functional_saver``, renamed into ``<prefix>.index``
# and ``<prefix>.data-*`` and removed when the save completes) and the state file's
# ``checkpoint.tmp<uuid4 hex>`` (``file_io.atomic_write_string_to_file``, renamed to
# ``checkpoint``).
_LEFTOVER_FOLDER = re.compile(rf"{re.escape(CHECKPOINT_PREFIX)}-\d+_temp")
_LEFTOVER_FILE = re.compile(r"checkpoint\.tmp[0-9a-f]{32}")


def remove_leftovers(directory: str) -> list[str]:
    """Removes from ``directory`` what an interrupted checkpoint save left there: folders
    ``ckpt-<N>_temp`` and files ``checkpoint.tmp<32 hex digits>``, the exact names
    ``tf.train.CheckpointManager`` writes temporarily (see above; symbolic links and anything
    else are left alone). Only for a directory no live run is saving into (one whose run lock
    this process holds). Returns the names removed, sorted, a folder's with a trailing "/";
    [] when ``directory`` does not exist."""
    if not os.path.isdir(directory):
        return []
    removed = []
    for entry in sorted(os.scandir(directory), key=lambda e: e.name):
        if entry.is_symlink():
            continue
        if entry.is_dir() and _LEFTOVER_FOLDER.fullmatch(entry.name):
            shutil.rmtree(entry.path)
            removed.append(entry.name + "/")
        elif entry.is_file() and _LEFTOVER_FILE.fullmatch(entry.name):
            os.remove(entry.path)
            removed.append(entry.name)
    return removed


def checkpoint_bytes(checkpoint: tf.train.Checkpoint) -> int:
    """The bytes of the variable values ``checkpoint`` saves (every ``tf.Variable`` and Keras
    variable it reaches): the size of its data file, which its index file adds little to."""
    variables = [obj for obj in tf.train.TrackableView(checkpoint).descendants()
                 if isinstance(obj, (tf.Variable, keras.Variable))]
    return sum(int(tf.size(v)) * tf.as_dtype(v.dtype).size for v in variables)

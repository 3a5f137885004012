"""Training checkpoints: the latest ones for resuming, and the best one by a chosen metric.

A training checkpoint (``tf.train.Checkpoint``) holds the model (attribute ``model``, so
``ssl_pose.run_dir.restore_weights`` reads it), the optimizer (Adam moments, iteration count, loss
scale), the step, the ``tf.random.Generator`` of the loop, the models' random-seed states
(dropout), the student's per-step dropout seed (``dropout_seed``), and the method's state (mean teacher's ``teacher``) and, when enabled, the weight
average. It does **not** hold a tf.data iterator: the input pipeline is rebuilt with
``dataset_fn(start_step)``, whose element k is the batch of global step ``start_step + k``, so the
step alone restores the input position.

``tf.train.CheckpointManager`` writes the data and index files of a checkpoint first and then
replaces the ``checkpoint`` state file atomically (write to a temporary file, rename), so a
process killed mid-write leaves the previous checkpoint as the latest loadable one.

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

import tensorflow as tf

from ssl_pose.jsonfile import write_json
from ssl_pose.run_dir import (BEST_DIR, BEST_STATE, CHECKPOINT_PREFIX, MODEL_CONFIG_FILE,
                               load_model_config, save_model_config)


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


class CheckpointSaver:
    """A ``tf.train.CheckpointManager`` over ``directory`` that also works on non-chief workers.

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
            self.manager = tf.train.CheckpointManager(
                checkpoint, directory, max_to_keep=max_to_keep, checkpoint_name=CHECKPOINT_PREFIX)

    @property
    def latest(self) -> str | None:
        """Prefix of the latest checkpoint in ``directory`` (None if there is none)."""
        return tf.train.latest_checkpoint(self.directory)

    def restore_latest(self) -> str | None:
        """Restore the latest checkpoint if there is one; returns its prefix or None.

        Raises IncompatibleCheckpointError when the checkpoint lacks part of this run's
        training state (e.g. one written by another version of ssl-pose)."""
        prefix = self.latest
        if prefix is not None:
            try:
                self.checkpoint.restore(prefix).assert_existing_objects_matched()
            except AssertionError as e:
                missing = re.findall(r"<tf\.Variable '([^']+)'", str(e))
                raise IncompatibleCheckpointError(
                    f"cannot resume from {prefix}: it lacks part of this run's training state "
                    f"({', '.join(missing) or 'see TensorFlow: ' + str(e)[:200]}); it was "
                    "written by another version of ssl-pose or for other settings. Its weights "
                    "still load (evaluate, export); to train, give a new --model_dir "
                    "(README.md, 'Training')") from None
        return prefix

    def save(self, step: int) -> str:
        """Save at ``step`` (checkpoint number = step); returns the written prefix."""
        if self.is_chief:
            return self.manager.save(checkpoint_number=step)
        tmp = tempfile.mkdtemp(prefix="ssl_pose_worker_ckpt_")
        try:
            tf.train.CheckpointManager(self.checkpoint, tmp, max_to_keep=1).save(step)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return ""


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

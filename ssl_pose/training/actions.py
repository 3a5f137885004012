"""The training loop's periodic work (summaries, evaluation, checkpoints) as a list of actions.

After every optimizer step the loop builds one ``StepOutcome`` and runs, in list order, each
``PeriodicAction`` that is due: every ``every`` steps, and also on the last step of the call
(the end of training, ``stop_at_step`` or a stop signal) when ``at_last``.

The actions the loop runs, each a callable ``(outcome) -> None`` below: scalar summaries,
image summaries, evaluation (with the best checkpoint), the training checkpoint, the report of
a stop signal and, at the end of training, the weight average's export.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import threading
from typing import Any, Callable

import tensorflow as tf

from ssl_pose.run_dir import AVERAGED_DIR, save_model_config
from ssl_pose.training.checkpointing import BestCheckpoint, CheckpointSaver
from ssl_pose.training.ema import WeightEMA
from ssl_pose.training.progress import Progress, format_losses
from ssl_pose.training.schedules import current_learning_rate
from ssl_pose.training.summaries import TrainingSummaries
from ssl_pose.training.task import Task


@dataclasses.dataclass(frozen=True)
class StepOutcome:
    """What the actions see of one finished step.

    ``step``: optimizer steps done in total (1 after the first); ``values``: the step's loss
    terms (floats); ``batch``: the step's batch on the first replica (dict of tensors);
    ``last``: no step follows in this call.
    """

    step: int
    values: dict[str, float]
    batch: dict[str, Any]
    last: bool


@dataclasses.dataclass(frozen=True)
class PeriodicAction:
    """``run(outcome)`` every ``every`` steps (0: never on a schedule) and, with ``at_last``, on
    the last step of the call."""

    name: str
    every: int
    run: Callable[[StepOutcome], None]
    at_last: bool = False

    def due(self, outcome: StepOutcome) -> bool:
        """Whether the action runs after ``outcome``'s step."""
        scheduled = self.every > 0 and outcome.step % self.every == 0
        return scheduled or (self.at_last and outcome.last)


def run_due(actions: list[PeriodicAction], outcome: StepOutcome) -> list[str]:
    """Runs the due ``actions`` in order; returns the names of those that ran."""
    ran = []
    for action in actions:
        if action.due(outcome):
            action.run(outcome)
            ran.append(action.name)
    return ran


class ScalarSummaries:
    """Writes the step's loss terms (``loss/<term>``), the learning rate, the task's scalars of
    the step (``method/<name>``, at the step index the step used) and the TV statistics of the
    batch's inference-mode outputs."""

    def __init__(self, summaries: TrainingSummaries, optimizer, task: Task):
        self.summaries, self.optimizer, self.task = summaries, optimizer, task

    def __call__(self, outcome: StepOutcome) -> None:
        scalars = {f"loss/{k}": v for k, v in outcome.values.items()}
        scalars["learning_rate"] = current_learning_rate(self.optimizer)
        scalars.update({f"method/{k}": float(v)
                        for k, v in self.task.scalars(outcome.step - 1).items()})
        self.summaries.scalars(outcome.step, scalars)
        self.summaries.batch_scalars(outcome.step, outcome.batch)


class ImageSummaries:
    """Writes the input, target, predicted and attention images of the step's batch."""

    def __init__(self, summaries: TrainingSummaries):
        self.summaries = summaries

    def __call__(self, outcome: StepOutcome) -> None:
        self.summaries.images(outcome.step, outcome.batch)


class Evaluate:
    """Calls ``evaluate_fn(model, step)`` with the weight average swapped in when one is kept
    (``average``, else None), offers the metrics to ``best`` (a BestCheckpoint, or None), then
    writes them as ``eval/<name>`` summaries and one console line."""

    def __init__(self, evaluate_fn: Callable, model, average: WeightEMA | None,
                 best: BestCheckpoint | None, summaries: TrainingSummaries, progress: Progress):
        self.evaluate_fn, self.model, self.average = evaluate_fn, model, average
        self.best, self.summaries, self.progress = best, summaries, progress

    def __call__(self, outcome: StepOutcome) -> None:
        metrics = self._evaluate(outcome.step)
        self.summaries.scalars(outcome.step, {f"eval/{k}": v for k, v in metrics.items()})
        self.progress.message(f"step {outcome.step} evaluation: {format_losses(metrics)}")

    def _evaluate(self, step: int) -> dict[str, float]:
        if self.average is not None:
            self.average.swap()
        try:
            metrics = {k: float(v) for k, v in self.evaluate_fn(self.model, step).items()}
            if self.best is not None:
                self.best.update(step, metrics)
        finally:
            if self.average is not None:
                self.average.swap()
        return metrics


class SaveCheckpoint:
    """Writes the training checkpoint ``ckpt-<step>`` through ``saver``, which refuses a
    non-finite training state (``NonFiniteStateError``, reported by the loop)."""

    def __init__(self, saver: CheckpointSaver):
        self.saver = saver

    def __call__(self, outcome: StepOutcome) -> None:
        self.saver.save(outcome.step)


class SignalStop:
    """A clean stop on SIGINT / SIGTERM.

    Within ``listening()`` those signals set ``received`` (the signal's name) instead of killing
    the process, and a second SIGINT interrupts at once. The loop makes the step that sees
    ``received`` when it ends the call's last, so the checkpoint action writes its checkpoint;
    a signal that arrives during a step's actions therefore stops the loop after the next
    step. Run as an action on the last step, it reports the stop.
    """

    def __init__(self, progress: Progress):
        self.progress = progress
        self.received: str | None = None

    @contextlib.contextmanager
    def listening(self):
        """Catch SIGINT / SIGTERM within the block (only on the main thread, where Python
        delivers signals); the previous handlers are restored after."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

    def _handle(self, signum, frame) -> None:
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.received = signal.Signals(signum).name

    def __call__(self, outcome: StepOutcome) -> None:
        if self.received is not None:
            self.progress.message(f"{self.received} received: checkpoint written at step "
                                  f"{outcome.step}; run again with the same model_dir to resume")


class ExportWeightAverage:
    """Once training reaches ``iterations``, writes the weight average as
    ``model_dir/averaged`` (a checkpoint of the model with the averaged weights, loadable with
    ``run_dir.load_model``)."""

    def __init__(self, model_dir: str, model, average: WeightEMA, config: dict,
                 iterations: int):
        self.model_dir, self.model, self.average = model_dir, model, average
        self.config, self.iterations = config, iterations

    def __call__(self, outcome: StepOutcome) -> None:
        if outcome.step < self.iterations:
            return
        directory = os.path.join(self.model_dir, AVERAGED_DIR)
        self.average.swap()
        try:
            CheckpointSaver(directory, tf.train.Checkpoint(model=self.model), 1).save(
                outcome.step)
        finally:
            self.average.swap()
        save_model_config(directory, self.config)

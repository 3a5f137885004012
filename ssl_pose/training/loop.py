"""The training loop shared by every method: a custom ``tf.GradientTape`` step, not ``fit``.

One optimizer step (``train_step``, a ``tf.function``):

1. draw the step's RLReLU slope ``a = 1 / U(3, 8)`` from the loop's ``tf.random.Generator`` and
   set it in every network of the method (one draw per step, shared by all forward passes and
   all replicas; inference always uses 1/5.5); draw the student's dropout seed
   (``set_dropout_seed``: all its forward passes of the step share their masks, each replica
   its own; mean teacher's teacher keeps independent masks); and draw the step's seed for
   stateless noise (VAT's d), folded with the replica id;
2. on every replica (``strategy.run``): the method's loss terms under a gradient tape (plus
   Keras regularisation losses as ``l2``), the loss scaled for mixed_float16, gradients, and
   ``optimizer.apply_gradients`` (which all-reduces them by summation);
3. the method's post-step update (mean teacher's EMA), the weight average if enabled, step + 1.

A :class:`Trainer` (after TF Model Garden's ``base_trainer``) builds the run's state (model,
optimizer, task, checkpoint, weight average), restores the latest checkpoint in ``model_dir``
and owns ``train_step``. Around the step (eagerly): non-finite loss detection, progress, then
the periodic actions (``ssl_pose.training.actions``, in this order: summaries, images,
evaluation with a best checkpoint, checkpoints, the report of a SIGINT / SIGTERM, which stops
the loop cleanly, and the weight average's export at the end of training). Resumption needs
no input state: ``dataset_fn(start_step)`` must yield the batch of global step
``start_step + k`` as element k.
The chief holds ``model_dir`` for the whole call (``hold_run_dir``: its lock, taken after
checking that its folders can be written, and the removal of a dead run's temporary checkpoint
files) and, once the training state is built, checks that its disk can hold one more
checkpoint of it.
Dropout, label noise and augmentation belong to training only: evaluation calls the model with
``training=False``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys
from typing import Callable, Iterable

import keras
import numpy as np
import tensorflow as tf

from ssl_pose import hardware, run_lock
from ssl_pose.data.pipeline import SKIPPED_KEY
from ssl_pose.model import (
    build_dau_net,
    dropout_seed_variables,
    set_dropout_seed,
    set_rlrelu_slope,
)
from ssl_pose.model.layers import draw_rlrelu_slope
from ssl_pose.run_dir import AVERAGED_DIR, BEST_DIR, save_model_config, write_settings
from ssl_pose.training import checkpointing
from ssl_pose.training.actions import (
    Evaluate,
    ExportWeightAverage,
    ImageSummaries,
    PeriodicAction,
    SaveCheckpoint,
    ScalarSummaries,
    SignalStop,
    StepOutcome,
    run_due,
)
from ssl_pose.training.ema import WeightEMA
from ssl_pose.training.methods import make_task
from ssl_pose.training.optimizer import Adam
from ssl_pose.training.progress import Progress
from ssl_pose.training.resume import Resume, check_resume
from ssl_pose.training.schedules import learning_rate_schedule
from ssl_pose.training.settings import TrainSettings, resolve
from ssl_pose.training.summaries import TrainingSummaries
from ssl_pose.training.task import TOTAL


COMPLETED = "completed"
INTERRUPTED = "interrupted"


class NonFiniteLossError(RuntimeError):
    """A loss term or the training state became NaN or Inf; training stopped, without writing
    a checkpoint, and the message names the step, the loss term (or variables) and the last
    good checkpoint (``_diverged``)."""


@dataclasses.dataclass
class TrainResult:
    """Outcome of :func:`train`.

    ``status`` is "completed" (reached ``loop.iterations``) or "interrupted" (signal or
    ``stop_at_step``); ``step`` the optimizer steps done in total; ``history`` the loss terms
    of every step of this call (floats); ``checkpoint`` the latest checkpoint prefix;
    ``skipped_samples`` the training samples of this call that could not be made (an
    unreadable file; ``ssl_pose.data.pipeline.SKIPPED_KEY``), so that the later ones moved
    forward.
    """

    status: str
    step: int
    start_step: int
    history: list
    checkpoint: str | None
    best: dict | None = None
    skipped_samples: int = 0


def model_config(settings: TrainSettings) -> dict:
    """The ``build_dau_net`` keyword arguments of resolved ``settings``."""
    m = settings.model
    return {
        "base_features": m.base_features, "depth": m.depth,
        "num_outputs": settings.spec.num_maps, "dropout": float(m.dropout),
        "attention": m.attention, "activation": m.activation, "dilation": m.dilation,
        "l2": float(m.l2),
    }


def is_chief(strategy: tf.distribute.Strategy) -> bool:
    """Whether this process writes checkpoints and summaries (always, without multi-worker)."""
    resolver = getattr(strategy, "cluster_resolver", None)
    if resolver is None or not resolver.task_type:
        return True
    if resolver.task_type == "chief":
        return True
    has_chief = "chief" in resolver.cluster_spec().as_dict()
    return resolver.task_type == "worker" and resolver.task_id == 0 and not has_chief


@contextlib.contextmanager
def _precision_policy(precision: str):
    """Builds layers under the Keras dtype policy ``precision``, then restores the old one."""
    old = keras.mixed_precision.global_policy()
    keras.mixed_precision.set_global_policy(precision)
    try:
        yield
    finally:
        keras.mixed_precision.set_global_policy(old)


def _make_optimizer(settings: TrainSettings):
    o = settings.optimizer
    optimizer = Adam(
        learning_rate=learning_rate_schedule(o, settings.loop.iterations),
        beta_1=o.beta_1, beta_2=o.beta_2, epsilon=o.epsilon)
    if settings.loop.precision == "mixed_float16":
        optimizer = keras.optimizers.LossScaleOptimizer(optimizer)
    return optimizer


def _seed_states(models) -> list:
    """Random-seed state variables (dropout's SeedGenerators) of ``models``: not weights, but
    needed in the checkpoint for an exactly reproducible resume."""
    states = []
    for m in models:
        weights = {id(v) for v in m.weights}
        states.extend(v for v in m.variables if id(v) not in weights)
    return states


def _check_finite(step: int, values: dict, saver) -> None:
    """Raises NonFiniteLossError (``_diverged``) when a loss term of ``step`` is NaN / Inf."""
    bad = {k: v for k, v in values.items() if not math.isfinite(v)}
    if bad:
        term = next(iter(k for k in values if k in bad and k != TOTAL), TOTAL)
        raise _diverged(step, f"loss term {term!r} is {bad[term]} at step {step} (all "
                        f"non-finite terms: {bad})", saver, from_loss=True)


def _untrusted_steps(step: int, saved: set[int], from_loss: bool) -> set[int]:
    """The steps whose checkpoints may hold the weights that diverged at ``step``.

    The loss of step N + 1, and the update it applies, are computed from the weights after
    step N, so after a non-finite loss or state at ``step`` its previous step's checkpoint is
    not good even though its values are finite. A non-finite loss can also come from weights
    made non-finite by the previous step's update without a loss showing it yet; a save
    would have caught that, so when no checkpoint of ``step - 1`` was written (``saved``:
    the steps of the checkpoints kept), the one of ``step - 2`` is not trusted either."""
    if from_loss and step - 1 not in saved:
        return {step - 1, step - 2}
    return {step - 1}


def _diverged(step: int, what: str, saver, from_loss: bool) -> NonFiniteLossError:
    """The error ending a run whose loss (``from_loss``) or state became non-finite at
    ``step`` (``what`` says which), after taking the checkpoints of ``_untrusted_steps`` out
    of the ``checkpoint`` state file, so that a resume starts from the last good checkpoint
    rather than from weights that diverge again. Their files are kept on disk for
    inspection (a resume that reaches their step overwrites them); when no good checkpoint
    remains, the state file goes and a resume starts from step 0."""
    saved = {checkpointing.checkpoint_step(p): p for p in saver.checkpoints}
    dropped = [saved[s] for s in sorted(_untrusted_steps(step, set(saved), from_loss))
               if s in saved]
    good = saver.forget(dropped) if dropped else saver.latest
    note = (f"{', '.join(dropped)}, whose weights led to it, is kept on disk but no longer "
            "the latest checkpoint" if dropped else "")
    if good:
        tail = f"the last good checkpoint is {good}" + (f" ({note})" if note else "")
    else:
        tail = ("no good checkpoint remains (" + (f"{note}; a resume starts from step 0)"
                                                  if note else "none was written)"))
    return NonFiniteLossError(f"{what}; training stopped; {tail}")


def train(settings: TrainSettings, dataset_fn: Callable[[int], tf.data.Dataset],
          model_dir: str, *, evaluate_fn: Callable | None = None,
          strategy: tf.distribute.Strategy | None = None, model_fn: Callable | None = None,
          stop_at_step: int | None = None, progress_stream=None,
          allow_changes: Iterable[str] = (),
          lock: run_lock.RunLock | None = None) -> TrainResult:
    """Train (or resume training) one model; see the module docstring for the step.

    Args:
      settings: the run's settings (resolved here with ``settings.resolve``).
      dataset_fn: ``start_step -> tf.data.Dataset`` of global batch dicts (``image``,
        ``targets``, ``label_mask``, see ``ssl_pose.training.task``) whose element k is the
        batch of global step ``start_step + k``; it must last until ``loop.iterations``.
      model_dir: run directory: ``settings.json``, ``model_config.json``, checkpoints
        ``ckpt-<step>``, ``best/``, ``train/`` summaries. Resumes from its latest checkpoint.
      evaluate_fn: ``(model, step) -> {name: float}`` called every ``loop.eval_every`` steps
        with the model in inference mode (weight average swapped in when enabled); results are
        logged (``eval/<name>``) and ``loop.best_metric`` selects the best checkpoint.
      strategy: a ``tf.distribute`` strategy (default: the current / default one). The global
        batch is split across its replicas.
      model_fn: builds the network (default ``build_dau_net(**model_config(settings))``).
      stop_at_step: stop (with a checkpoint) once this many steps are done, as after a signal.
      progress_stream: where the progress goes (default stdout).
      allow_changes: dotted setting names that may differ from those ``model_dir``'s
        settings.json records when resuming (``ssl_pose.training.resume``); each must differ,
        and settings.json records the change at the step resumed from.
      lock: ``model_dir``'s lock, taken by the caller with ``hold_run_dir``; without it the
        chief takes it for the call (``hold_run_dir``, its notes on ``progress_stream``).
    Seeds Python, NumPy and TF's global RNGs with ``loop.seed`` (``keras.utils.set_random_seed``)
    before building the model; ``loop.deterministic`` enables deterministic TF ops for the call.
    Returns:
      TrainResult.
    Raises:
      ValueError for an environment whose convolutions assume frozen weights
      (``hardware.check_weights_can_train``) or cannot train a dilated network
      (``hardware.check_dilation_can_train``), invalid settings, a model_dir of another
      architecture or one whose
      run has other settings than ``settings`` beyond ``allow_changes``
      (``resume.check_resume``), all before anything is written; run_lock.RunDirError (a
      ValueError) for a model_dir another run holds, that cannot be written, or whose disk
      cannot hold a checkpoint (before the first step); NonFiniteLossError on a NaN / Inf
      loss or training state (the last good checkpoint is kept, see ``_diverged``);
      UnreadableCheckpointError (``checkpointing``) when no checkpoint of ``model_dir`` reads;
      RuntimeError if the dataset ends early.
    """
    hardware.check_weights_can_train()
    settings = resolve(settings)
    hardware.check_dilation_can_train(settings.model.dilation)
    loop = settings.loop
    strategy = strategy or tf.distribute.get_strategy()
    chief = is_chief(strategy)
    config = model_config(settings)
    checkpointing.check_model_dir(model_dir, config)
    with _held_for_the_call(lock, model_dir, settings, chief, progress_stream), \
            _op_determinism(loop.deterministic):
        resume = check_resume(model_dir, settings, allow_changes)
        return _train(settings, dataset_fn, model_dir, evaluate_fn, strategy, chief, config,
                      model_fn, stop_at_step, progress_stream, resume)


def hold_run_dir(model_dir: str, settings: TrainSettings, chief: bool,
                 stream=None) -> run_lock.RunLock | None:
    """Takes ``model_dir`` for one training run, before anything is written there: checks that
    training can write its folders (``run_lock.check_writable``: the run directory, and its
    ``best/`` / ``averaged/`` when ``settings`` keep them), takes its lock
    (``ssl_pose.run_lock``), then removes what an interrupted run left of its checkpoint saves
    (``checkpointing.remove_leftovers``, in the run directory, ``best/`` and ``averaged/``). A
    stale lock taken over and the files removed are one line each on ``stream`` (default
    stdout).

    Returns the held RunLock (leaving a ``with`` block on it releases it), or None when
    ``chief`` is False: a non-chief worker writes nothing in ``model_dir``. Raises
    run_lock.RunDirError naming the path when it is locked or cannot be written.
    """
    if not chief:
        return None
    for folder in _written_folders(model_dir, settings):
        run_lock.check_writable(folder)
    lock = run_lock.RunLock(model_dir)
    note = lock.acquire()
    try:
        removed = [os.path.join(sub, name) for sub in ("", BEST_DIR, AVERAGED_DIR)
                   for name in checkpointing.remove_leftovers(os.path.join(model_dir, sub))]
    except BaseException:
        lock.release()
        raise
    stream = stream or sys.stdout
    if note:
        print(note, file=stream)
    if removed:
        print(f"removed what an interrupted run left of its checkpoint saves in {model_dir}: "
              f"{', '.join(removed)}", file=stream)
    return lock


def _written_folders(model_dir: str, settings: TrainSettings) -> list[str]:
    """The folders a training run of ``settings`` writes in ``model_dir``."""
    folders = [model_dir]
    if settings.loop.best_metric:
        folders.append(os.path.join(model_dir, BEST_DIR))
    if settings.optimizer.weight_average_decay is not None:
        folders.append(os.path.join(model_dir, AVERAGED_DIR))
    return folders


def _held_for_the_call(lock: run_lock.RunLock | None, model_dir: str,
                       settings: TrainSettings, chief: bool, stream):
    """What ``train`` holds ``model_dir`` with: nothing more when the caller holds ``lock``
    (ValueError when it is another folder's or no longer held), else the lock of
    ``hold_run_dir`` (nothing on a non-chief worker)."""
    if lock is None:
        return hold_run_dir(model_dir, settings, chief, stream) or contextlib.nullcontext()
    if not lock.held or os.path.realpath(lock.directory) != os.path.realpath(model_dir):
        raise ValueError(f"train(lock=...) must be the held lock of model_dir {model_dir!r}; "
                         f"got the {'held' if lock.held else 'released'} lock of "
                         f"{lock.directory!r}")
    return contextlib.nullcontext()


@contextlib.contextmanager
def _op_determinism(enabled: bool):
    """Deterministic TF ops within the block (a process-wide TF setting, restored after)."""
    from tensorflow.python.framework import config as tf_config

    was = tf_config.is_op_determinism_enabled()
    if enabled and not was:
        tf.config.experimental.enable_op_determinism()
    try:
        yield
    finally:
        if enabled and not was:
            tf_config.disable_op_determinism()


def _write_run_files(model_dir: str, settings: TrainSettings, config: dict,
                     changes: list) -> None:
    """``model_dir``'s ``model_config.json`` and ``settings.json`` with its ``changes`` at
    resumptions (``run_dir.write_settings``; the folder made if needed)."""
    os.makedirs(model_dir, exist_ok=True)
    save_model_config(model_dir, config)
    write_settings(model_dir, settings.to_dict(), changes)


class Trainer:
    """One run's training state and its optimizer step (after TF Model Garden's
    ``base_trainer``).

    Construction refuses an environment whose convolutions assume frozen weights (ValueError,
    ``hardware.check_weights_can_train``), seeds Python, NumPy and TF's global RNGs with
    ``loop.seed``, then builds, in
    this order (which fixes every initial value): the task, and, in the strategy's scope under
    the precision policy, the student, the optimizer, the task's state, the step counter and
    the weight average (``average``, None when off); then the loop's ``tf.random.Generator``
    and the checkpoint of all of them, restores the latest checkpoint of ``model_dir``, and
    then writes the run files (chief only): settings.json records ``resume``'s changes
    (``resume.Resume``, from ``check_resume``) at the step restored, so a restore that fails
    leaves it as it was; a new run (nothing restored) records none.

    Attributes the loop and its actions use: ``model`` (the student), ``optimizer``, ``task``,
    ``average``, ``saver`` (the training checkpoint's CheckpointSaver), ``strategy``, ``chief``,
    ``model_dir``, ``config`` (the model's ``build_dau_net`` arguments), ``start`` (the step
    restored, 0 for a new run) and ``train_step(batch)``, the ``tf.function`` of one optimizer
    step on a distributed global batch, returning its loss terms.
    """

    def __init__(self, settings: TrainSettings, model_dir: str, strategy, chief: bool,
                 config: dict, model_fn: Callable | None, resume: Resume = Resume()):
        hardware.check_weights_can_train()
        loop = settings.loop
        keras.utils.set_random_seed(loop.seed)
        self.strategy, self.chief = strategy, chief
        self.model_dir, self.config = model_dir, config
        self.task = make_task(settings)
        with _precision_policy(loop.precision), strategy.scope():
            self._build(settings, model_fn or (lambda: build_dau_net(**config)))
        self.generator = tf.random.Generator.from_seed(loop.seed)
        self.slope_models = self.task.slope_models(self.model)
        self.saver = checkpointing.CheckpointSaver(model_dir, self._checkpoint(),
                                                   loop.max_checkpoints, is_chief=chief)
        restored = self.saver.restore_latest()
        if restored:
            self._apply_settings_over_restored_state(settings, resume)
        self.start = int(self.step.numpy())
        if chief:
            _write_run_files(model_dir, settings, config,
                             resume.records(self.start) if restored else [])
        self.train_step = tf.function(self._train_step, autograph=False)

    def _apply_settings_over_restored_state(self, settings: TrainSettings,
                                            resume: Resume) -> None:
        """After a restore, puts back the settings of this call that the checkpoint also
        holds, so a change accepted at resumption (``resume``) takes effect from the step
        resumed from: a constant learning rate (a Keras optimizer variable) and, when
        ``loop.seed`` changed, the loop's generator, reseeded from the new seed (the step's
        RLReLU slope, the student's dropout masks and VAT's noise are drawn from it; the
        teacher's own dropout seed state continues). Without a change both are the values
        restored."""
        rate = learning_rate_schedule(settings.optimizer, settings.loop.iterations)
        if isinstance(rate, float):
            self.optimizer.learning_rate = rate
        if any(change.path == "loop.seed" for change in resume.changes):
            self.generator.reset_from_seed(settings.loop.seed)

    def _build(self, settings: TrainSettings, model_fn: Callable) -> None:
        """The variables: student, optimizer, task state, step counter, weight average."""
        self.model = model_fn()
        self.optimizer = _make_optimizer(settings)
        self.optimizer.build(self.model.trainable_variables)
        self.task.build(self.model, model_fn)
        self.step = tf.Variable(0, dtype=tf.int64, trainable=False, name="step")
        decay = settings.optimizer.weight_average_decay
        self.average = (WeightEMA(self.model, decay, name="average")
                        if decay is not None else None)

    def _checkpoint(self) -> tf.train.Checkpoint:
        """Everything an exact resume needs: weights, optimizer, step, the loop's generator,
        dropout seed states, the task's state and the weight average."""
        items = dict(model=self.model, optimizer=self.optimizer, step=self.step,
                     rng=self.generator, seed_states=_seed_states(self.slope_models),
                     dropout_seed=dropout_seed_variables(self.model),
                     **self.task.checkpoint_items())
        if self.average is not None:
            items["weight_average"] = self.average.shadow
        return tf.train.Checkpoint(**items)

    def _train_step(self, batch) -> dict:
        """One optimizer step on the distributed global ``batch`` (module docstring); returns
        the loss terms summed over replicas (float32 scalars)."""
        step = self.step.read_value()
        slope = draw_rlrelu_slope(self.generator)
        for m in self.slope_models:
            set_rlrelu_slope(m, slope)
        set_dropout_seed(self.model, self.generator.make_seeds(1)[:, 0])
        seeds = self.generator.make_seeds(1)[:, 0]
        terms = self.strategy.run(self._replica_step, args=(batch, step, seeds))
        totals = {k: self.strategy.reduce(tf.distribute.ReduceOp.SUM, v, axis=None)
                  for k, v in terms.items()}
        self.task.after_optimizer_step()
        if self.average is not None:
            self.average.update()
        self.step.assign_add(1)
        return totals

    def _replica_step(self, batch, step, seeds) -> dict:
        """One replica's loss terms (with ``l2``, the Keras regularisation losses, when the
        model has any), gradients and ``apply_gradients``."""
        ctx = tf.distribute.get_replica_context()
        seed = tf.random.experimental.stateless_fold_in(seeds, ctx.replica_id_in_sync_group)
        variables = self.model.trainable_variables
        with tf.GradientTape() as tape:
            terms, _ = self.task.compute_losses(self.model, batch, step, seed)
            terms = dict(terms)
            total = terms[TOTAL]
            if self.model.losses:
                l2 = tf.add_n([tf.cast(x, tf.float32) for x in self.model.losses])
                terms["l2"] = l2 / ctx.num_replicas_in_sync
                total = total + terms["l2"]
            terms[TOTAL] = total
            scaled = (self.optimizer.scale_loss(total) if hasattr(self.optimizer, "scale_loss")
                      else total)
        grads = tape.gradient(scaled, variables)
        self.optimizer.apply_gradients(zip(grads, variables))
        return terms


def _periodic_actions(settings: TrainSettings, trainer: Trainer, summaries: TrainingSummaries,
                      progress: Progress, stop: SignalStop, evaluate_fn: Callable | None,
                      best: checkpointing.BestCheckpoint | None) -> list[PeriodicAction]:
    """The actions after each step, in the order they run (``ssl_pose.training.actions``):
    evaluation only with an ``evaluate_fn``, the weight average's export only when one is kept
    and this process is the chief."""
    loop = settings.loop
    actions = [
        PeriodicAction("summaries", loop.summary_every,
                       ScalarSummaries(summaries, trainer.optimizer, trainer.task)),
        PeriodicAction("images", loop.image_summary_every, ImageSummaries(summaries))]
    if evaluate_fn is not None:
        actions.append(PeriodicAction("evaluation", loop.eval_every, Evaluate(
            evaluate_fn, trainer.model, trainer.average, best, summaries, progress)))
    actions += [
        PeriodicAction("checkpoint", loop.checkpoint_every, SaveCheckpoint(trainer.saver),
                       at_last=True),
        PeriodicAction("signal stop", 0, stop, at_last=True)]
    if trainer.average is not None and trainer.chief:
        actions.append(PeriodicAction("weight average", 0, ExportWeightAverage(
            trainer.model_dir, trainer.model, trainer.average, trainer.config, loop.iterations),
            at_last=True))
    return actions


def _skipped_samples(strategy, batch) -> int:
    """The samples the input pipeline dropped before those of ``batch`` (its ``SKIPPED_KEY``
    summed over replicas; 0 for a dataset without it)."""
    if not isinstance(batch, dict) or SKIPPED_KEY not in batch:
        return 0
    return int(sum(np.sum(t) for t in strategy.experimental_local_results(batch[SKIPPED_KEY])))


def _run_steps(trainer: Trainer, dataset_fn, end: int, iterations: int,
               actions: list[PeriodicAction], progress: Progress,
               stop: SignalStop) -> tuple[list, int]:
    """Trains from ``trainer.start`` to step ``end`` (or to the step that sees a stop signal),
    running the due ``actions`` after each step; returns the loss terms of every step and the
    number of training samples the input pipeline skipped, each reported as it happens."""
    strategy = trainer.strategy
    iterator = iter(strategy.experimental_distribute_dataset(dataset_fn(trainer.start)))
    history = []
    skipped = 0
    step = trainer.start
    with stop.listening():
        while step < end:
            try:
                batch = next(iterator)
            except StopIteration:
                raise RuntimeError(
                    f"the training dataset ended after step {step}, before "
                    f"iterations={iterations}; dataset_fn must repeat") from None
            dropped = _skipped_samples(strategy, batch)
            if dropped:
                skipped += dropped
                progress.message(
                    f"step {step + 1}: {dropped} training sample(s) could not be made and were "
                    f"skipped ({skipped} in this run; TensorFlow's warning names the error)")
            values = {k: float(v) for k, v in trainer.train_step(batch).items()}
            step += 1
            _check_finite(step, values, trainer.saver)
            history.append(values)
            progress.update(step, values)
            outcome = StepOutcome(step, values, strategy.experimental_local_results(batch)[0],
                                  last=step == end or stop.received is not None)
            try:
                run_due(actions, outcome)
            except checkpointing.NonFiniteStateError as e:
                raise _diverged(step, str(e), trainer.saver, from_loss=False) from None
            if outcome.last:
                break
    return history, skipped


def _bytes_to_save(trainer: Trainer, best) -> tuple[int, str]:
    """``(bytes, what)``: the room the run's saves take at once, a training checkpoint plus
    the model's weights for ``best/`` (when ``best`` keeps it) and ``averaged/`` (when the run
    averages its weights), and those saves in words."""
    need = checkpointing.checkpoint_bytes(trainer.saver.checkpoint)
    model = checkpointing.checkpoint_bytes(tf.train.Checkpoint(model=trainer.model))
    extra = [name for name, kept in ((f"{BEST_DIR}/", best is not None),
                                     (f"{AVERAGED_DIR}/", trainer.average is not None)) if kept]
    names = ["a checkpoint", *extra]
    what = names[0] if not extra else f"{', '.join(names[:-1])} and {names[-1]}"
    return need + model * len(extra), what


def _train(settings, dataset_fn, model_dir, evaluate_fn, strategy, chief, config, model_fn,
           stop_at_step, progress_stream, resume) -> TrainResult:
    loop = settings.loop
    trainer = Trainer(settings, model_dir, strategy, chief, config, model_fn, resume)
    best = (checkpointing.BestCheckpoint(model_dir, trainer.model, config, loop.best_metric,
                                         loop.best_mode, is_chief=chief)
            if loop.best_metric and evaluate_fn is not None else None)
    if chief:
        run_lock.check_free_space(model_dir, *_bytes_to_save(trainer, best))
    summaries = TrainingSummaries(model_dir, trainer.model, settings.spec, enabled=chief)
    progress = Progress(loop.iterations, trainer.start, progress_stream, loop.log_every)
    stop = SignalStop(progress)
    actions = _periodic_actions(settings, trainer, summaries, progress, stop, evaluate_fn, best)
    end = loop.iterations if stop_at_step is None else min(loop.iterations, stop_at_step)
    history, skipped = [], 0
    if trainer.start < end:
        history, skipped = _run_steps(trainer, dataset_fn, end, loop.iterations, actions,
                                      progress, stop)
        progress.close()
    summaries.flush()
    step = trainer.start + len(history)
    best_info = ({"metric": best.metric, "value": best.best_value, "step": best.best_step}
                 if best is not None else None)
    return TrainResult(COMPLETED if step >= loop.iterations else INTERRUPTED, step,
                       trainer.start, history, trainer.saver.latest, best_info, skipped)

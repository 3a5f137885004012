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

Around it (eagerly): non-finite loss detection, progress, summaries, periodic evaluation with a
best checkpoint, periodic checkpoints, clean stop on SIGINT / SIGTERM, and resumption from the
latest checkpoint in ``model_dir`` (the input position comes from the step alone:
``dataset_fn(start_step)`` must yield the batch of global step ``start_step + k`` as element k).
Dropout, label noise and augmentation belong to training only: evaluation calls the model with
``training=False``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import signal
import threading
from typing import Callable

import keras
import tensorflow as tf

from ssl_pose.model import (
    build_dau_net,
    dropout_seed_variables,
    set_dropout_seed,
    set_rlrelu_slope,
)
from ssl_pose.model.layers import draw_rlrelu_slope
from ssl_pose.run_dir import AVERAGED_DIR, save_model_config, write_settings
from ssl_pose.training import checkpointing
from ssl_pose.training.ema import WeightEMA
from ssl_pose.training.progress import Progress, format_losses
from ssl_pose.training.schedules import current_learning_rate, learning_rate_schedule
from ssl_pose.training.settings import TrainSettings, resolve
from ssl_pose.training.summaries import TrainingSummaries
from ssl_pose.training.task import TOTAL, Task


COMPLETED = "completed"
INTERRUPTED = "interrupted"


class NonFiniteLossError(RuntimeError):
    """A loss term became NaN or Inf; training stopped without writing a checkpoint."""


@dataclasses.dataclass
class TrainResult:
    """Outcome of :func:`train`.

    ``status`` is "completed" (reached ``loop.iterations``) or "interrupted" (signal or
    ``stop_at_step``); ``step`` the optimizer steps done in total; ``history`` the loss terms
    of every step of this call (floats); ``checkpoint`` the latest checkpoint prefix.
    """

    status: str
    step: int
    start_step: int
    history: list
    checkpoint: str | None
    best: dict | None = None


def model_config(settings: TrainSettings) -> dict:
    """The ``build_dau_net`` keyword arguments of resolved ``settings``."""
    m = settings.model
    return {
        "base_features": m.base_features, "depth": m.depth,
        "num_outputs": settings.spec.num_maps, "dropout": float(m.dropout),
        "attention": m.attention, "activation": m.activation, "dilation": m.dilation,
        "l2": float(m.l2),
    }


def make_task(settings: TrainSettings) -> Task:
    """The Task of ``settings.method``."""
    from ssl_pose.training.mean_teacher import MeanTeacherTask
    from ssl_pose.training.pseudo_label import PseudoLabelTask
    from ssl_pose.training.supervised import SupervisedTask
    from ssl_pose.training.vat import VATTask

    tasks = {"supervised": SupervisedTask, "mean_teacher": MeanTeacherTask, "vat": VATTask,
             "pseudo_label": PseudoLabelTask}
    return tasks[settings.method](settings)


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
def _stop_on_signals(flag: dict):
    """Within the block, SIGINT / SIGTERM set ``flag['signal']`` instead of killing the
    process (the loop then checkpoints and returns); a second SIGINT interrupts at once."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if flag.get("signal") is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        flag["signal"] = signal.Signals(signum).name

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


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
    optimizer = keras.optimizers.Adam(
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
    bad = {k: v for k, v in values.items() if not math.isfinite(v)}
    if bad:
        term = next(iter(k for k in values if k in bad and k != TOTAL), TOTAL)
        raise NonFiniteLossError(
            f"loss term {term!r} is {bad[term]} at step {step} (all non-finite terms: {bad}); "
            f"training stopped without saving; the last good checkpoint is "
            f"{saver.latest or 'none (no checkpoint was written yet)'}")


def train(settings: TrainSettings, dataset_fn: Callable[[int], tf.data.Dataset],
          model_dir: str, *, evaluate_fn: Callable | None = None,
          strategy: tf.distribute.Strategy | None = None, model_fn: Callable | None = None,
          stop_at_step: int | None = None, progress_stream=None) -> TrainResult:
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
    Seeds Python, NumPy and TF's global RNGs with ``loop.seed`` (``keras.utils.set_random_seed``)
    before building the model; ``loop.deterministic`` enables deterministic TF ops for the call.
    Returns:
      TrainResult.
    Raises:
      ValueError for invalid settings or a model_dir of another architecture (before any
      training); NonFiniteLossError on a NaN / Inf loss (the last checkpoint is kept);
      RuntimeError if the dataset ends early.
    """
    settings = resolve(settings)
    loop = settings.loop
    strategy = strategy or tf.distribute.get_strategy()
    chief = is_chief(strategy)
    config = model_config(settings)
    checkpointing.check_model_dir(model_dir, config)
    with _op_determinism(loop.deterministic):
        return _train(settings, dataset_fn, model_dir, evaluate_fn, strategy, chief, config,
                      model_fn, stop_at_step, progress_stream)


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


def _train(settings, dataset_fn, model_dir, evaluate_fn, strategy, chief, config, model_fn,
           stop_at_step, progress_stream) -> TrainResult:
    loop = settings.loop
    keras.utils.set_random_seed(loop.seed)
    model_fn = model_fn or (lambda: build_dau_net(**config))

    if chief:
        os.makedirs(model_dir, exist_ok=True)
        save_model_config(model_dir, config)
        write_settings(model_dir, settings.to_dict())

    task = make_task(settings)
    with _precision_policy(loop.precision), strategy.scope():
        model = model_fn()
        optimizer = _make_optimizer(settings)
        optimizer.build(model.trainable_variables)
        task.build(model, model_fn)
        step_var = tf.Variable(0, dtype=tf.int64, trainable=False, name="step")
        average = (WeightEMA(model, settings.optimizer.weight_average_decay, name="average")
                   if settings.optimizer.weight_average_decay is not None else None)
    generator = tf.random.Generator.from_seed(loop.seed)
    slope_models = task.slope_models(model)
    items = dict(model=model, optimizer=optimizer, step=step_var, rng=generator,
                 seed_states=_seed_states(slope_models),
                 dropout_seed=dropout_seed_variables(model), **task.checkpoint_items())
    if average is not None:
        items["weight_average"] = average.shadow
    saver = checkpointing.CheckpointSaver(model_dir, tf.train.Checkpoint(**items),
                                          loop.max_checkpoints, is_chief=chief)
    saver.restore_latest()
    start = int(step_var.numpy())
    best = (checkpointing.BestCheckpoint(model_dir, model, config, loop.best_metric,
                                         loop.best_mode, is_chief=chief)
            if loop.best_metric and evaluate_fn is not None else None)
    summaries = TrainingSummaries(model_dir, model, settings.spec, enabled=chief)

    @tf.function(autograph=False)
    def train_step(batch):
        step = step_var.read_value()
        slope = draw_rlrelu_slope(generator)
        for m in slope_models:
            set_rlrelu_slope(m, slope)
        set_dropout_seed(model, generator.make_seeds(1)[:, 0])
        seeds = generator.make_seeds(1)[:, 0]
        terms = strategy.run(_replica_step, args=(batch, step, seeds))
        totals = {k: strategy.reduce(tf.distribute.ReduceOp.SUM, v, axis=None)
                  for k, v in terms.items()}
        task.after_optimizer_step()
        if average is not None:
            average.update()
        step_var.assign_add(1)
        return totals

    def _replica_step(batch, step, seeds):
        ctx = tf.distribute.get_replica_context()
        seed = tf.random.experimental.stateless_fold_in(seeds, ctx.replica_id_in_sync_group)
        variables = model.trainable_variables
        with tf.GradientTape() as tape:
            terms, _ = task.compute_losses(model, batch, step, seed)
            terms = dict(terms)
            total = terms[TOTAL]
            if model.losses:
                l2 = tf.add_n([tf.cast(x, tf.float32) for x in model.losses])
                terms["l2"] = l2 / ctx.num_replicas_in_sync
                total = total + terms["l2"]
            terms[TOTAL] = total
            scaled = optimizer.scale_loss(total) if hasattr(optimizer, "scale_loss") else total
        grads = tape.gradient(scaled, variables)
        optimizer.apply_gradients(zip(grads, variables))
        return terms

    def evaluate(step: int) -> dict:
        if average is not None:
            average.swap()
        try:
            metrics = {k: float(v) for k, v in evaluate_fn(model, step).items()}
            if best is not None:
                best.update(step, metrics)
        finally:
            if average is not None:
                average.swap()
        summaries.scalars(step, {f"eval/{k}": v for k, v in metrics.items()})
        return metrics

    end = loop.iterations if stop_at_step is None else min(loop.iterations, stop_at_step)
    history = []
    status = COMPLETED if start >= loop.iterations else INTERRUPTED
    progress = Progress(loop.iterations, start, progress_stream, loop.log_every)
    step = start
    flag: dict = {}
    if start < end:
        dataset = strategy.experimental_distribute_dataset(dataset_fn(start))
        iterator = iter(dataset)
        with _stop_on_signals(flag):
            while step < end:
                try:
                    batch = next(iterator)
                except StopIteration:
                    raise RuntimeError(
                        f"the training dataset ended after step {step}, before "
                        f"iterations={loop.iterations}; dataset_fn must repeat") from None
                values = {k: float(v) for k, v in train_step(batch).items()}
                step += 1
                _check_finite(step, values, saver)
                history.append(values)
                progress.update(step, values)
                local = strategy.experimental_local_results(batch)[0]
                if step % loop.summary_every == 0:
                    scalars = {f"loss/{k}": v for k, v in values.items()}
                    scalars["learning_rate"] = current_learning_rate(optimizer)
                    scalars.update({f"method/{k}": float(v)
                                    for k, v in task.scalars(step - 1).items()})
                    summaries.scalars(step, scalars)
                    summaries.batch_scalars(step, local)
                if step % loop.image_summary_every == 0:
                    summaries.images(step, local)
                if evaluate_fn is not None and loop.eval_every and step % loop.eval_every == 0:
                    metrics = evaluate(step)
                    progress.message(f"step {step} evaluation: {format_losses(metrics)}")
                if step % loop.checkpoint_every == 0 or step == end or flag:
                    saver.save(step)
                if flag:
                    progress.message(f"{flag['signal']} received: checkpoint written at step "
                                     f"{step}; run again with the same model_dir to resume")
                    break
        progress.close()
        status = COMPLETED if step >= loop.iterations else INTERRUPTED
        if status == COMPLETED and average is not None and chief:
            _save_average(model_dir, model, average, config, step)
    summaries.flush()
    best_info = ({"metric": best.metric, "value": best.best_value, "step": best.best_step}
                 if best is not None else None)
    return TrainResult(status, step, start, history, saver.latest, best_info)


def _save_average(model_dir: str, model, average: WeightEMA, config: dict, step: int) -> None:
    """Write the weight average as ``model_dir/averaged`` (loadable with ``load_model``)."""
    directory = os.path.join(model_dir, AVERAGED_DIR)
    average.swap()
    try:
        checkpointing.CheckpointSaver(directory, tf.train.Checkpoint(model=model), 1).save(step)
    finally:
        average.swap()
    save_model_config(directory, config)

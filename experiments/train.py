r"""Train DAU-Net supervised or with one of the paper's semi-supervised methods.

    python -m experiments.train --dataset=endovis --method=supervised --model_dir=runs/sup
    python -m experiments.train --dataset=endovis --method=mean_teacher --consistency=0.1 ...
    python -m experiments.train --dataset=endovis --method=vat --vat_epsilon=0.1 ...
    python -m experiments.train --dataset=endovis --method=pseudo_label \
        --pseudo_label_dir=runs/sup/pseudo ...
    python -m experiments.train --flagfile=runs/sup/flags.txt
    python -m experiments.train --method=vat --params_override=vat.epsilon=0.1,loop.iterations=200

Methods (docs/method.md section 6; README.md, "Training"): supervised (labelled frames only);
mean_teacher and vat (batches of int(0.8 * batch) labelled + the rest unlabelled frames);
pseudo_label (the rest from a pseudo-label folder written by ``experiments.pseudo_label``, or,
with --zero_unlabelled_targets, every unlabelled frame with zero targets plus the label noise, as
the original code did).

Defaults are the paper's: Adam 1e-3 constant, 50,000 iterations, batch 5, DAU-Net-64-3, the
dataset's input size, dropout and augmentation policy (flags left unset mean "the paper's value
for --dataset"). The settings flags are the TrainSettings fields' (ssl_pose/training/settings.py
holds each one's flag, default and valid values); --params_override=section.field=value,... sets
fields by name, and a field given both by its flag and by an override is an error. Without
--data_root the synthetic stand-in (--profile) is used, and the run is labelled SYNTHETIC.

The run directory (--model_dir) receives settings.json (every resolved setting),
model_config.json, checkpoints every --checkpoint_every steps and on SIGINT / SIGTERM, and
TensorBoard summaries under train/. Running again with the same --model_dir resumes from its
latest checkpoint (step, optimizer state, random state; the input position follows from the
step). A run is resumed only with the settings its settings.json records: any other
difference is refused before anything is written or loaded, listing each as
``name (--flag): old -> new``, except the free ones (the logging, summary and checkpoint
intervals, --max_checkpoints; --iterations while the learning-rate schedule does not depend on
it; ``ssl_pose.training.resume``). --allow_changes=optimizer.learning_rate,loop.seed changes the
named settings deliberately: each must differ, and settings.json records every change as
{step, setting, old, new} under "changes" at the step resumed from.

--eval_every evaluates --best_split periodically and --best_metric keeps the best
checkpoint under model_dir/best. The default split, validation, is held out of the training
frames (--validation_fraction of each training sequence's labelled frames, a contiguous block,
``ssl_pose.data.records.split_validation``); --best_split=test selects by test-set results, as
the original did: label anything made from such a checkpoint accordingly. Without
--eval_every nothing is held out and training uses every labelled frame.

One run at a time per --model_dir: from before the data are loaded until it exits, whatever
the exit, a run holds the lock file model_dir/train.lock (``ssl_pose.run_lock``: the holder's
pid, host, start time and command, under an flock the system frees when the process dies).
A second run is refused, naming the holder. A lock left by a killed run of this host is
taken over with a note; one written on another host is refused, as this host cannot tell
whether that run still lives: remove the file once it is known to have ended. Taking the lock
removes what interrupted checkpoint saves left (``ckpt-<N>_temp/``, ``checkpoint.tmp<hex>``).
A run directory (or its best/ / averaged/) that cannot be written, or a disk without room for
one more checkpoint, is a usage error before the first step. With --distribute=multi_worker
the chief alone takes the lock.

Exit status: 0 when --iterations are done, 2 when stopped by SIGINT / SIGTERM (checkpoint
written; run again to resume), 3 when a loss or the training state became NaN / Inf (nothing
non-finite is ever saved). The message names the step, the loss term (or variables) and the
last good checkpoint: not the one of the step before, whose weights gave the non-finite
value, which is taken out of the 'checkpoint' state file (its files stay on disk), so running
again resumes from the good one, or from step 0 when none remains. On resume, a latest
checkpoint whose files are truncated is skipped with one line naming it, and the newest one
that reads is used; exit status 1 when none reads. Viewing the summaries needs TensorBoard
(``pip install tensorboard``), which training itself does not.

--distribute=mirrored uses every local GPU (tf.distribute.MirroredStrategy);
--distribute=multi_worker runs one process per machine configured by TF_CONFIG
(MultiWorkerMirroredStrategy). --batch_size is the global batch in both cases.
"""
from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import os

from absl import app, flags, logging

from ssl_pose import cli, hardware
from ssl_pose.training import settings as S
from ssl_pose.training import settings_flags

FLAGS = flags.FLAGS


def define_flags(flag_values: flags.FlagValues = FLAGS) -> None:
    """Defines the command's flags in ``flag_values`` (the global FLAGS when run as a command);
    run() calls it, so importing the module defines none.

    The training settings' flags (and --params_override) come from the TrainSettings fields
    (``ssl_pose.training.settings_flags``); the ones below are the command's own.
    """
    if "zero_unlabelled_targets" in flag_values:  # already defined in this process
        return
    fv = {"flag_values": flag_values}
    settings_flags.define_flags(flag_values)
    flags.adopt_module_key_flags(settings_flags, **fv)
    flags.DEFINE_string("endovis_labels", None, "EndoVis label folder, if not under --data_root.",
                        **fv)
    flags.DEFINE_string("profile", "quick", "Synthetic stand-in profile used without --data_root.",
                        **fv)
    flags.DEFINE_string("model_dir", None, "Run directory (default runs/<dataset>-<method>).", **fv)
    flags.DEFINE_integer("eval_batch_size", 8, "Frames per evaluation batch.", **fv)
    flags.DEFINE_enum("distribute", "none", ["none", "mirrored", "multi_worker"],
                      "tf.distribute strategy (README.md, 'Multi-GPU and multi-machine training').",
                      **fv)


def settings_from_flags() -> S.TrainSettings:
    """Resolved TrainSettings of the parsed flags and --params_override; ValueError for
    inconsistent values."""
    settings = S.resolve(settings_flags.settings_from_flags(FLAGS))
    folder = settings.pseudo_label.folder
    if settings.method == S.PSEUDO_LABEL and folder and not os.path.isdir(folder):
        raise ValueError(f"pseudo_label.folder (--pseudo_label_dir) {folder!r} is not a folder; "
                         "write one with `python -m experiments.pseudo_label`")
    if settings.loop.best_metric and not settings.loop.eval_every:
        raise ValueError("--best_metric needs --eval_every > 0")
    return settings


TF_CONFIG_DOC = "README.md, 'Multi-GPU and multi-machine training'"
TF_CONFIG_EXAMPLE = '{"cluster": {"worker": ["host1:port", ...]}, "task": {"type": "worker", ' \
    '"index": i}}'


def check_tf_config(text: str | None) -> dict:
    """The parsed value of the TF_CONFIG environment variable of a multi-worker run: a cluster
    of task types, each a non-empty list of addresses, and this process's task, whose type is
    one of them and whose index is in range. ValueError naming the variable and what was
    expected otherwise."""
    expected = f"expected {TF_CONFIG_EXAMPLE} ({TF_CONFIG_DOC})"
    if not text:
        raise ValueError(f"--distribute=multi_worker needs the TF_CONFIG environment variable: "
                         f"{expected}")
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"TF_CONFIG is not JSON ({e}): {expected}") from None
    cluster = value.get("cluster") if isinstance(value, dict) else None
    if not isinstance(cluster, dict) or not cluster or not all(
            isinstance(addresses, list) and addresses for addresses in cluster.values()):
        raise ValueError(f"TF_CONFIG has no cluster of task types with their addresses: "
                         f"{expected}")
    task = value.get("task")
    kind = task.get("type") if isinstance(task, dict) else None
    if kind not in cluster:
        raise ValueError(f"TF_CONFIG's task type {kind!r} is not one of the cluster's "
                         f"{sorted(cluster)}: {expected}")
    index, count = task.get("index"), len(cluster[kind])
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < count:
        raise ValueError(f"TF_CONFIG's task index {index!r} is not in 0..{count - 1}, the "
                         f"{count} {kind} address(es) of the cluster")
    return value


def make_strategy(name: str):
    """The tf.distribute strategy of --distribute (created before any other TF work);
    ValueError for a multi-worker run without a usable TF_CONFIG (``check_tf_config``)."""
    import tensorflow as tf

    if name == "mirrored":
        return tf.distribute.MirroredStrategy()
    if name == "multi_worker":
        check_tf_config(os.environ.get("TF_CONFIG"))
        return tf.distribute.MultiWorkerMirroredStrategy()
    return tf.distribute.get_strategy()


def filled_after_loading(data_root: str | None) -> tuple[str, ...]:
    """The settings ``main`` fills in only once the data are loaded, which the resume check
    before loading leaves out (``loop.train`` checks them): the held-out frame count, and the
    data root when ``data_root`` (--data_root) is None (the synthetic stand-in's folder)."""
    return ("data.validation_frames",) + (() if data_root else ("data.data_root",))


def held_out_line(records) -> str:
    """The log line naming how many labelled training frames were held out, per sequence."""
    counts = collections.Counter(r.sequence for r in records)
    per_sequence = ", ".join(f"train{s}: {counts[s]}" for s in sorted(counts))
    return (f"validation split: {len(records)} labelled training frames held out of training "
            f"({per_sequence})")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    logging.set_verbosity(logging.WARNING)
    try:
        hardware.check_weights_can_train()
        settings = settings_from_flags()
        hardware.check_dilation_can_train(settings.model.dilation)
        strategy = make_strategy(FLAGS.distribute)
    except ValueError as e:
        raise app.UsageError(str(e)) from None

    from ssl_pose.model import check_input_size
    from ssl_pose.training import checkpointing, loop

    model_dir = FLAGS.model_dir or os.path.join("runs", f"{settings.dataset}-{settings.method}")
    try:
        check_input_size(*settings.data.input_size, settings.model.depth)
        checkpointing.check_model_dir(model_dir, loop.model_config(settings))
        lock = loop.hold_run_dir(model_dir, settings, loop.is_chief(strategy))
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    with lock or contextlib.nullcontext():
        return load_and_train(settings, strategy, model_dir, lock)


def load_and_train(settings, strategy, model_dir: str, lock) -> int:
    """Loads the training data and trains into ``model_dir``, which this process holds with
    ``lock`` (``loop.hold_run_dir``; None on a non-chief worker); returns the exit status."""
    from ssl_pose import run_lock
    from ssl_pose.data import sources
    from ssl_pose.training import checkpointing, loop, resume
    from ssl_pose.training.data import training_dataset_fn
    from ssl_pose.training.periodic_evaluation import PeriodicEvaluation

    try:
        resume.check_resume(model_dir, settings, FLAGS.allow_changes,
                            unknown=filled_after_loading(FLAGS.data_root))
        source = sources.resolve_source(settings.dataset, FLAGS.data_root, FLAGS.endovis_labels,
                                        FLAGS.profile, seed=0)
        if source.root is None:
            raise ValueError("training needs the frames: give --data_root (data/README.md)")
        if settings.holds_out_validation:
            source = dataclasses.replace(
                source, validation_fraction=settings.data.validation_fraction)
        held_out = (sources.load_split(source, "validation")[0]
                    if settings.holds_out_validation else [])
        dataset_fn, info = training_dataset_fn(settings, source)
        evaluate_fn = (PeriodicEvaluation(settings, source, FLAGS.eval_batch_size)
                       if settings.loop.eval_every else None)
        if evaluate_fn is not None and settings.loop.best_metric not in (
                None, *evaluate_fn.metric_names):
            raise ValueError(
                f"--best_metric={settings.loop.best_metric} is not among the results of "
                f"evaluating the {settings.loop.best_split} split: "
                f"{', '.join(evaluate_fn.metric_names)}")
    except (ValueError, FileNotFoundError) as e:
        raise app.UsageError(str(e)) from None
    settings = dataclasses.replace(settings, data=dataclasses.replace(
        settings.data, data_root=source.root, validation_frames=len(held_out)))
    if held_out:
        print(held_out_line(held_out))
    elif evaluate_fn is not None:
        print("periodic evaluation on the test split (the original's practice): a checkpoint "
              "selected by it is selected by test-set results; label results accordingly")
    print(f"{settings.method} on {settings.dataset}: {info['labelled']} labelled + "
          f"{info['others']} training frames ({info['stream']} stream) from "
          f"{source.description}; {strategy.num_replicas_in_sync} replica(s); "
          f"model_dir {model_dir}")
    try:
        result = loop.train(settings, dataset_fn, model_dir, evaluate_fn=evaluate_fn,
                            strategy=strategy, allow_changes=FLAGS.allow_changes, lock=lock)
    except run_lock.RunDirError as e:
        raise app.UsageError(str(e)) from None
    except loop.NonFiniteLossError as e:
        print(f"error: {e}")
        return 3
    except (checkpointing.IncompatibleCheckpointError,
            checkpointing.UnreadableCheckpointError) as e:
        print(f"error: {e}")
        return 1
    except resume.SettingsChangedError as e:  # a field compared only once the data are loaded
        raise app.UsageError(str(e)) from None
    print(f"{result.status} at step {result.step}; latest checkpoint {result.checkpoint}"
          + (f"; best {result.best}" if result.best else "")
          + (f"; {result.skipped_samples} training sample(s) skipped (unreadable)"
             if result.skipped_samples else ""))
    return 0 if result.status == loop.COMPLETED else 2


def run():
    define_flags()
    cli.run(main)


if __name__ == "__main__":
    run()

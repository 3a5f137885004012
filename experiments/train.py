r"""Train DAU-Net supervised or with one of the paper's semi-supervised methods.

    python -m experiments.train --dataset=endovis --method=supervised --model_dir=runs/sup
    python -m experiments.train --dataset=endovis --method=mean_teacher --consistency=0.1 ...
    python -m experiments.train --dataset=endovis --method=vat --vat_epsilon=0.1 ...
    python -m experiments.train --dataset=endovis --method=pseudo_label \
        --pseudo_label_dir=runs/sup/pseudo ...
    python -m experiments.train --flagfile=runs/sup/flags.txt

Methods (docs/method.md section 6; README.md, "Training"): supervised (labelled frames only);
mean_teacher and vat (batches of int(0.8 * batch) labelled + the rest unlabelled frames);
pseudo_label (the rest from a pseudo-label folder written by ``experiments.pseudo_label``, or,
with --zero_unlabelled_targets, every unlabelled frame with zero targets plus the label noise, as
the original code did).

Defaults are the paper's: Adam 1e-3 constant, 50,000 iterations, batch 5, DAU-Net-64-3, the
dataset's input size, dropout and augmentation policy (flags left unset mean "the paper's value
for --dataset"). Without --data_root the synthetic stand-in (--profile) is used, and the run is
labelled SYNTHETIC.

The run directory (--model_dir) receives settings.json (every resolved setting),
model_config.json, checkpoints every --checkpoint_every steps and on SIGINT / SIGTERM, and
TensorBoard summaries under train/. Running again with the same --model_dir resumes from its
latest checkpoint (step, optimizer state, random state; the input position follows from the
step). --eval_every evaluates --best_split periodically and --best_metric keeps the best
checkpoint under model_dir/best. The default split, validation, is held out of the training
frames (--validation_fraction of each training sequence's labelled frames, a contiguous block,
``ssl_pose.data.records.split_validation``); --best_split=test selects by test-set results, as
the original did: label anything made from such a checkpoint accordingly. Without
--eval_every nothing is held out and training uses every labelled frame.

Exit status: 0 when --iterations are done, 2 when stopped by SIGINT / SIGTERM (checkpoint
written; run again to resume), 3 when a loss became NaN / Inf (the step and loss term are
printed; the last good checkpoint is kept). Viewing the summaries needs TensorBoard
(``pip install tensorboard``), which training itself does not.

--distribute=mirrored uses every local GPU (tf.distribute.MirroredStrategy);
--distribute=multi_worker runs one process per machine configured by TF_CONFIG
(MultiWorkerMirroredStrategy). --batch_size is the global batch in both cases.
"""
from __future__ import annotations

import collections
import dataclasses
import os

from absl import app, flags, logging

from ssl_pose import config
from ssl_pose.training import settings as S

FLAGS = flags.FLAGS

def define_flags() -> None:
    """Defines the command's flags; run() calls it, so importing the module defines none."""
    if "zero_unlabelled_targets" in FLAGS:  # already defined in this process
        return
    # Data.
    flags.DEFINE_enum("dataset", config.ENDOVIS, list(config.DATASETS), "Dataset to train on.")
    flags.DEFINE_string("data_root", None, "Dataset root (data/README.md); default: the synthetic "
                        "stand-in of --profile.")
    flags.DEFINE_string("endovis_labels", None, "EndoVis label folder, if not under --data_root.")
    flags.DEFINE_string("profile", "quick", "Synthetic stand-in profile used without --data_root.")
    flags.DEFINE_integer("input_height", None, "Network input height (default: the dataset's).")
    flags.DEFINE_integer("input_width", None, "Network input width (default: the dataset's).")
    flags.DEFINE_string("augment", None, "Augmentation policy (ssl_pose.data.augment; default: the "
                        "dataset's paper policy; 'none' disables).")
    flags.DEFINE_float("label_noise", 0.01, "Half-width of the uniform per-sample label noise.")
    flags.DEFINE_float("labelled_fraction", 0.8, "Labelled share of semi-supervised batches.")
    flags.DEFINE_list("joints", None, "Train on these joints only, e.g. Tip1,Tip2,Shaft (RMIT's "
                      "3-point annotation, Tables 2 and 10); default: all.")
    flags.DEFINE_bool("rmit_crops", False, "RMIT: train on the supplementary's ground-truth "
                      "bounding-box crops (Table 2), 128 x 128 unless --input_height/width.")
    # Method.
    flags.DEFINE_string("method", "supervised", f"One of {', '.join(S.METHODS)}.")
    flags.DEFINE_float("loss_scale_factor", 1.0, "Factor on the supervised loss (the original's "
                       "batch / n_labelled is 1.25 for batch 5).")
    flags.DEFINE_float("ema_decay", 0.95, "Mean teacher: EMA decay of the teacher weights.")
    flags.DEFINE_float("consistency", 1.0, "Mean teacher: maximum consistency weight xi.")
    flags.DEFINE_integer("rampup_steps", 20_000, "Mean teacher: sigmoid ramp-up length T.")
    flags.DEFINE_float("vat_epsilon", 1.0, "VAT: perturbation norm epsilon.")
    flags.DEFINE_float("vat_xi", 1e-6, "VAT: finite-difference step xi of "
                       "--vat_power_method=original.")
    flags.DEFINE_integer("vat_power_iterations", 1, "VAT: power iterations.")
    flags.DEFINE_enum("vat_power_method", S.VATSettings.power_method, list(S.VAT_POWER_METHODS),
                      "VAT: 'exact' (J^T J u by a jvp and a vjp, shared dropout masks) or "
                      "'original' (finite difference with --vat_xi, own masks per pass).")
    flags.DEFINE_string("pseudo_label_dir", None, "Pseudo-labelling: folder written by "
                        "experiments.pseudo_label.")
    flags.DEFINE_bool("zero_unlabelled_targets", False, "Pseudo-labelling as the original code "
                      "did: every unlabelled frame with zero targets plus the label "
                      "noise, no pseudo-label folder.")
    # Model.
    flags.DEFINE_integer("base_features", 64, "DAU-Net base features.")
    flags.DEFINE_integer("depth", 3, "DAU-Net resolution levels.")
    flags.DEFINE_float("dropout", None, "Dropout rate (default: 0.1 EndoVis, 0.3 RMIT).")
    flags.DEFINE_enum("activation", "rlrelu", ["rlrelu", "lrelu", "relu"], "Activation.")
    flags.DEFINE_bool("attention", True, "Attention gates (False: plain U-Net skips).")
    flags.DEFINE_integer("dilation", 1, "Dilation rate of the main convolutions.")
    flags.DEFINE_float("l2", 0.0, "L2 kernel regularisation weight.")
    # Optimisation.
    flags.DEFINE_integer("batch_size", 5, "Global batch size.")
    flags.DEFINE_integer("iterations", 50_000, "Optimizer steps.")
    flags.DEFINE_float("learning_rate", 1e-3, "Adam learning rate.")
    flags.DEFINE_enum("lr_schedule", "constant", list(S.LR_SCHEDULES), "Learning-rate schedule.")
    flags.DEFINE_integer("lr_decay_steps", None, "Cosine length / step interval of the decay.")
    flags.DEFINE_float("lr_decay_rate", 0.1, "Step decay factor.")
    flags.DEFINE_float("lr_final_fraction", 0.0, "Cosine: final learning rate / initial.")
    flags.DEFINE_integer("warmup_steps", 0, "Linear learning-rate warm-up steps.")
    flags.DEFINE_float("weight_average_decay", None, "EMA decay of an averaged copy of the weights "
                       "used for evaluation and written to model_dir/averaged (off by default).")
    flags.DEFINE_enum("precision", "float32", [*S.PRECISIONS, S.AUTO], "Keras dtype policy; "
                      "mixed_float16 adds loss scaling; auto: mixed_float16 on a GPU, "
                      "mixed_bfloat16 on a CPU with native bfloat16 (AMX / AVX512-BF16), "
                      "else float32.")
    flags.DEFINE_integer("seed", 0, "Seed of initialisation, input pipeline and training noise.")
    flags.DEFINE_bool("deterministic", False, "Deterministic TF ops (reproducible, slower).")
    # Run.
    flags.DEFINE_string("model_dir", None, "Run directory (default runs/<dataset>-<method>).")
    flags.DEFINE_integer("checkpoint_every", None, "Checkpoint interval (default 200, VAT 250).")
    flags.DEFINE_integer("max_checkpoints", 3, "Recent checkpoints kept.")
    flags.DEFINE_integer("eval_every", 0, "Evaluate --best_split every N steps (0: never; then "
                         "training uses every labelled frame).")
    flags.DEFINE_enum("best_split", S.LoopSettings.best_split, list(S.BEST_SPLITS),
                      "Split of --eval_every / --best_metric: validation (held out of the "
                      "training frames) or test (selection by test-set results, the original's "
                      "practice; label results made so).")
    flags.DEFINE_float("validation_fraction", S.DataSettings.validation_fraction,
                       "Share of each training sequence's labelled frames held out as the "
                       "validation split (a contiguous block at its start; ceil(fraction * n) "
                       "frames) when --eval_every evaluates on it.")
    flags.DEFINE_integer("eval_batch_size", 8, "Frames per evaluation batch.")
    flags.DEFINE_string("best_metric", None, "Evaluation key selecting model_dir/best, e.g. map_mse "
                        "or seen/f1 (see the evaluation log lines).")
    flags.DEFINE_enum("best_mode", "max", ["max", "min"], "Whether larger --best_metric is better.")
    flags.DEFINE_integer("summary_every", 100, "Scalar summary interval.")
    flags.DEFINE_integer("image_summary_every", 1000, "Image summary interval.")
    flags.DEFINE_integer("log_every", 100, "Console line interval when stdout is not a terminal.")
    flags.DEFINE_enum("distribute", "none", ["none", "mirrored", "multi_worker"],
                      "tf.distribute strategy (README.md, 'Multi-GPU and multi-machine training').")


def settings_from_flags() -> S.TrainSettings:
    """Resolved TrainSettings of the parsed flags; ValueError for inconsistent values."""
    size = (FLAGS.input_height, FLAGS.input_width)
    if (size[0] is None) != (size[1] is None):
        raise ValueError("give both --input_height and --input_width, or neither")
    settings = S.TrainSettings(
        dataset=FLAGS.dataset, method=FLAGS.method,
        model=S.ModelSettings(base_features=FLAGS.base_features, depth=FLAGS.depth,
                              dropout=FLAGS.dropout, attention=FLAGS.attention,
                              activation=FLAGS.activation, dilation=FLAGS.dilation, l2=FLAGS.l2),
        optimizer=S.OptimizerSettings(
            learning_rate=FLAGS.learning_rate, schedule=FLAGS.lr_schedule,
            decay_steps=FLAGS.lr_decay_steps, decay_rate=FLAGS.lr_decay_rate,
            final_fraction=FLAGS.lr_final_fraction, warmup_steps=FLAGS.warmup_steps,
            weight_average_decay=FLAGS.weight_average_decay),
        data=S.DataSettings(data_root=FLAGS.data_root,
                            input_size=None if size[0] is None else size,
                            augment=FLAGS.augment, label_noise=FLAGS.label_noise,
                            labelled_fraction=FLAGS.labelled_fraction,
                            joints=tuple(FLAGS.joints) if FLAGS.joints else None,
                            rmit_crops=FLAGS.rmit_crops,
                            validation_fraction=FLAGS.validation_fraction),
        loop=S.LoopSettings(
            iterations=FLAGS.iterations, batch_size=FLAGS.batch_size,
            loss_scale_factor=FLAGS.loss_scale_factor, checkpoint_every=FLAGS.checkpoint_every,
            max_checkpoints=FLAGS.max_checkpoints, eval_every=FLAGS.eval_every,
            best_metric=FLAGS.best_metric, best_mode=FLAGS.best_mode,
            best_split=FLAGS.best_split,
            summary_every=FLAGS.summary_every, image_summary_every=FLAGS.image_summary_every,
            log_every=FLAGS.log_every, seed=FLAGS.seed, deterministic=FLAGS.deterministic,
            precision=FLAGS.precision),
        mean_teacher=S.MeanTeacherSettings(ema_decay=FLAGS.ema_decay,
                                           consistency=FLAGS.consistency,
                                           rampup_steps=FLAGS.rampup_steps),
        vat=S.VATSettings(epsilon=FLAGS.vat_epsilon, xi=FLAGS.vat_xi,
                          power_iterations=FLAGS.vat_power_iterations,
                          power_method=FLAGS.vat_power_method),
        pseudo_label=S.PseudoLabelSettings(
            folder=os.path.abspath(FLAGS.pseudo_label_dir) if FLAGS.pseudo_label_dir else None,
            zero_unlabelled_targets=FLAGS.zero_unlabelled_targets),
    )
    settings = S.resolve(settings)
    if settings.method == S.PSEUDO_LABEL and settings.pseudo_label.folder:
        if not os.path.isdir(settings.pseudo_label.folder):
            raise ValueError(f"--pseudo_label_dir={FLAGS.pseudo_label_dir!r} is not a folder; "
                             "write one with `python -m experiments.pseudo_label`")
    if FLAGS.best_metric and not FLAGS.eval_every:
        raise ValueError("--best_metric needs --eval_every > 0")
    return settings


def make_strategy(name: str):
    """The tf.distribute strategy of --distribute (created before any other TF work)."""
    import tensorflow as tf

    if name == "mirrored":
        return tf.distribute.MirroredStrategy()
    if name == "multi_worker":
        if not os.environ.get("TF_CONFIG"):
            raise ValueError("--distribute=multi_worker needs the TF_CONFIG environment "
                             "variable (README.md, 'Multi-GPU and multi-machine training')")
        return tf.distribute.MultiWorkerMirroredStrategy()
    return tf.distribute.get_strategy()


class PeriodicEvaluation:
    """``(model, step) -> metrics`` over the labelled frames of ``settings.loop.best_split`` of
    ``source``: ``map_mse`` (Tables 4 / 7) and ``<group>/<metric>`` of the joint average ("Avr")
    under the paper's rule.

    ``records``: the evaluated frames (readable ones), in evaluation order. ``metric_names``:
    the keys a call returns. The groups are the test-sequence groups of the paper's tables
    that hold a frame of the split; validation frames come from training sequences, so their
    groups are "seen" and "all" (same frames), never "unseen".
    """

    def __init__(self, settings: S.TrainSettings, source, batch_size: int):
        from ssl_pose import metrics
        from ssl_pose.data import pipeline, sources
        from ssl_pose.data.records import select_joints

        self.split = settings.loop.best_split
        self.spec, self.size = settings.spec, tuple(settings.data.input_size)
        records, _ = sources.load_split(source, self.split)
        records = select_joints([r for r in records if r.labelled],
                                config.get_spec(settings.dataset), self.spec)
        crop = pipeline.CropSettings() if settings.data.rmit_crops else None
        self.table = pipeline.make_frame_table(records, self.spec, self.size,
                                               f"labelled {self.split} frames", crop=crop)
        self.records = self.table.records
        self.data = pipeline.build_eval_dataset(self.spec, self.table, self.size, batch_size)
        groups = [name for name, members in metrics.sequence_groups(self.spec).items()
                  if any(r.sequence in members for r in self.records)]
        self.metric_names = ["map_mse"] + [f"{g}/{m}" for g in groups
                                           for m in metrics.METRIC_NAMES]

    def __call__(self, model, step) -> dict:
        from ssl_pose import evaluation

        batches = ((b["index"].numpy(), model(b["image"], training=False).numpy(),
                    b["targets"].numpy()) for b in self.data)
        result = evaluation.evaluate(batches, list(self.records), self.spec, self.size,
                                     skipped=len(self.table.skipped))
        metrics = {"map_mse": result.map_mse}
        for group, rows in result.groups.items():
            for name, value in rows["Avr"].items():
                metrics[f"{group}/{name}"] = value
        return metrics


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
        settings = settings_from_flags()
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    strategy = make_strategy(FLAGS.distribute)

    from ssl_pose.data import sources
    from ssl_pose.model import check_input_size
    from ssl_pose.training import checkpointing, loop
    from ssl_pose.training.data import training_dataset_fn

    model_dir = FLAGS.model_dir or os.path.join("runs", f"{settings.dataset}-{settings.method}")
    try:
        check_input_size(*settings.data.input_size, settings.model.depth)
        checkpointing.check_model_dir(model_dir, loop.model_config(settings))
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
                            strategy=strategy)
    except loop.NonFiniteLossError as e:
        print(f"error: {e}")
        return 3
    except checkpointing.IncompatibleCheckpointError as e:
        print(f"error: {e}")
        return 1
    print(f"{result.status} at step {result.step}; latest checkpoint {result.checkpoint}"
          + (f"; best {result.best}" if result.best else ""))
    return 0 if result.status == loop.COMPLETED else 2


def run():
    define_flags()
    app.run(main)


if __name__ == "__main__":
    run()

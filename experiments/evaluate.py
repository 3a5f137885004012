"""Evaluate a model (or the ground-truth maps) on a test split, as the paper's tables do.

    python -m experiments.evaluate --dataset=endovis --checkpoint=MODEL_DIR \
        [--data_root=DIR] [--metric_rule=paper|strict|original] [--output_dir=DIR] \
        [--predictions=FILE] [--overlays=DIR] [--parse=paper|extended]
    python -m experiments.evaluate --dataset=endovis --original_checkpoint=PREFIX ...
    python -m experiments.evaluate --dataset=endovis --oracle --endovis_labels=DIR \
        [--oracle_noise=0.05]

Runs the network over the labelled test frames (batched), post-processes each frame
(single-instrument arg-max for RMIT, multi-instrument parsing for EndoVis), and prints per-joint
tables shaped like the paper's (EndoVis: Table 5, precision / recall / F1 / RMSE for seen and
unseen instruments; RMIT: Table 3, precision / recall / RMSE). Writes ``metrics.json``,
``metrics.csv`` and ``tv_report.csv`` (per-frame TV with the frame's error) into
--output_dir, and prints the mean error per TV quartile (low TV = low confidence).
The network (or oracle), its post-processing and the evaluation are an
``ssl_pose.predictor.Predictor``'s; this command resolves the flags and writes the files.

The post-processing is the paper's, with its kernel sizes, NMS window and TV band moved from
the dataset's paper input size to the evaluated one (``evaluation.scaled_postprocess``);
``--parse=extended`` forms EndoVis instruments with the extended parse instead of the paper's
(``PostprocessSettings.parse``). ``metrics.json`` records the settings that ran under
``postprocess`` and the joints two parsed instruments share under ``shared_joints``.

``--oracle`` replaces the network by the ground-truth maps rendered from the labels (it needs
only the labels) to check the post-processing and metrics end to end; ``--oracle_noise=S`` adds
Gaussian noise of standard deviation S to those maps first.

``--split=validation`` evaluates the labelled training frames a run held out for checkpoint
selection (``ssl_pose.data.records.split_validation``; the train command's --best_split).

Before reading a frame the command checks the flags (for a training run's model:
--input_height / --input_width, when given, are the size it trained at) and loads the model (a
checkpoint in the folder, a readable model_config.json, a depth that takes the input size).

Without --data_root / --endovis_labels the synthetic stand-in (--profile) is used. The results
header says SYNTHETIC data whenever the data hold the stand-in's marker, a --data_root written
by ``experiments.make_synthetic`` included (``ssl_pose.data.sources.describe_data``). The paper's
metric rule does not reproduce the EndoVis numbers the original code computed; use
--metric_rule=original to compare with those (README.md, "Metric rules").
"""
from __future__ import annotations

import csv
import dataclasses
import os
import sys

from absl import app, flags

from ssl_pose import cli, hardware
from ssl_pose.jsonfile import write_json

FLAGS = flags.FLAGS


def define_flags() -> None:
    """Defines the command's flags; run() calls it, so importing the module defines none."""
    if "oracle" in FLAGS:  # already defined in this process
        return
    from ssl_pose.postprocess.settings import PARSES, PostprocessSettings

    from ssl_pose import config

    flags.DEFINE_enum("dataset", None, list(config.DATASETS), "Dataset to evaluate on "
                      "(default: the --checkpoint run's, from its settings.json; else endovis).")
    flags.DEFINE_string("checkpoint", None, "Our checkpoint: a model dir or a checkpoint prefix.")
    flags.DEFINE_string("original_checkpoint", None, "A TF1 checkpoint of the original repository.")
    flags.DEFINE_bool("original_ema", False, "With --original_checkpoint: load the EMA weights.")
    flags.DEFINE_bool("oracle", False, "Evaluate the rendered ground-truth maps instead of a "
                      "model.")
    flags.DEFINE_float("oracle_noise", 0.0, "Std of Gaussian noise added to the oracle maps.")
    flags.DEFINE_string("data_root", None, "Dataset root (data/README.md); default synthetic.")
    flags.DEFINE_string("endovis_labels", None, "EndoVis label folder "
                        "(train_labels/, test_labels/).")
    flags.DEFINE_string("profile", "quick", "Synthetic stand-in profile used without a data root.")
    flags.DEFINE_enum("split", "test", ["train", "validation", "test"], "Split to evaluate; "
                      "validation: the labelled training frames held out by --validation_fraction.")
    flags.DEFINE_float("validation_fraction", None, "With --split=validation: the share of each "
                       "training sequence's labelled frames held out; default: the one the "
                       "--checkpoint run held out, else the train command's default.")
    flags.DEFINE_enum("metric_rule", "paper", ["paper", "strict", "original"], "Matching rule.")
    flags.DEFINE_bool("rmit_crops", False, "RMIT: evaluate on the supplementary's ground-truth "
                      "bounding-box crops (Table 2); errors still in original-frame pixels.")
    flags.DEFINE_list("joints", None, "Evaluate only these joints, e.g. Tip1,Tip2,Shaft (RMIT's "
                      "3-point annotation, Tables 2 and 10); default: the --checkpoint run's, "
                      "else all of the dataset's.")
    flags.DEFINE_bool("tv_boost", True, "High-boost the connection maps of frames whose TV is "
                      "in the uncertain band (the paper's Table 6 post-processing); "
                      "false: Table 5's.")
    flags.DEFINE_enum("parse", PostprocessSettings.parse, list(PARSES),
                      "How EndoVis instruments are formed: "
                      "'paper' (each candidate joint in at most one instrument) or 'extended' "
                      "(touching instruments may share a joint; a lone joint is an instrument).")
    flags.DEFINE_integer("input_height", None, "Network input height; default: the model's run "
                         "settings (a run's model is evaluated at that size only), else the "
                         "paper's size for the dataset.", lower_bound=1)
    flags.DEFINE_integer("input_width", None, "Network input width (as --input_height).",
                         lower_bound=1)
    flags.DEFINE_integer("batch_size", 8, "Frames per network batch.")
    flags.DEFINE_string("output_dir", None, "Where metrics.json / metrics.csv / tv_report.csv go; "
                        "default <checkpoint dir>/eval_<split>, or results/eval for --oracle.")
    flags.DEFINE_string("predictions", None, "Write every frame's parsed instruments to this JSON.")
    flags.DEFINE_string("overlays", None, "Write frames with the parsed skeletons drawn here.")
    flags.DEFINE_integer("seed", 0, "Seed of the oracle noise.")


def _check_flags():
    chosen = [n for n in ("checkpoint", "original_checkpoint") if getattr(FLAGS, n)]
    if FLAGS.oracle:
        chosen.append("oracle")
    if len(chosen) != 1:
        raise app.UsageError("give exactly one of --checkpoint, --original_checkpoint, --oracle "
                             f"(got {chosen or 'none'})")
    if FLAGS.oracle_noise < 0:
        raise app.UsageError(f"--oracle_noise={FLAGS.oracle_noise}: expected >= 0")
    if FLAGS.batch_size < 1:
        raise app.UsageError(f"--batch_size={FLAGS.batch_size}: expected >= 1")
    for name in ("checkpoint", "original_checkpoint"):
        path = getattr(FLAGS, name)
        if path and not (os.path.exists(path) or os.path.exists(path + ".index")):
            raise app.UsageError(f"--{name}={path}: no such checkpoint directory or prefix")


def _recorded_run():
    """(the --checkpoint run's ``RecordedRun`` or None, the dataset to evaluate on);
    UsageError when its settings.json is unreadable or --dataset names another dataset than
    the run trained on."""
    from ssl_pose import config
    from ssl_pose.run_dir import recorded_run, run_dataset

    if not FLAGS.checkpoint:
        return None, FLAGS.dataset or config.ENDOVIS
    try:
        return (recorded_run(FLAGS.checkpoint),
                run_dataset(FLAGS.checkpoint, FLAGS.dataset, config.ENDOVIS))
    except ValueError as e:
        raise app.UsageError(str(e)) from None


def _input_size(run, spec) -> tuple[int, int]:
    """The network input (height, width), pixels: --input_height / --input_width, else the size
    ``run`` (the --checkpoint run's ``RecordedRun``, or None) trained at, else the paper's for
    ``spec``. UsageError when only one of the two flags is given or they differ from the size
    the run recorded (its network was trained at that size)."""
    from ssl_pose.run_dir import SETTINGS_FILE

    given = (FLAGS.input_height, FLAGS.input_width)
    if given == (None, None):
        return run.input_size if run is not None else spec.input_size
    if None in given:
        raise app.UsageError("give both --input_height and --input_width, or neither")
    if run is not None and given != run.input_size:
        raise app.UsageError(
            f"--input_height={given[0]} --input_width={given[1]} differ from the input size "
            f"{run.input_size[0]} x {run.input_size[1]} the model of {FLAGS.checkpoint} was "
            f"trained at ({os.path.join(run.directory, SETTINGS_FILE)}); omit them or give "
            "that size")
    return given


def _validation_fraction(run) -> float:
    """The held-out share of --split=validation (see the flag); notes when ``run`` (the
    --checkpoint run's ``RecordedRun``, or None) trained on those frames (it held none out)."""
    from ssl_pose.training.settings import DataSettings

    if FLAGS.validation_fraction is not None:
        return FLAGS.validation_fraction
    if run is not None and run.data.get("validation_frames"):
        return run.data["validation_fraction"]
    if run is not None:
        print(f"note: the run of {FLAGS.checkpoint} held out no validation frames: it trained "
              "on the frames of this validation split")
    return DataSettings.validation_fraction


def _predictor(spec, input_size, settings):
    """The ``Predictor`` of --checkpoint, --original_checkpoint or --oracle, and its
    description; UsageError when the model does not suit ``spec`` or ``input_size``."""
    from ssl_pose.predictor import Predictor

    if FLAGS.oracle:
        described = "oracle (rendered ground-truth maps" + (
            f" + N(0, {FLAGS.oracle_noise}^2) noise)" if FLAGS.oracle_noise else ")")
        return Predictor.oracle(spec, input_size, settings, FLAGS.batch_size,
                                FLAGS.oracle_noise, FLAGS.seed), described
    try:
        if FLAGS.checkpoint:
            predictor = Predictor.from_run_dir(FLAGS.checkpoint, spec, input_size, settings,
                                               FLAGS.batch_size)
            return predictor, f"checkpoint {predictor.checkpoint}"
        return (Predictor.from_original_checkpoint(FLAGS.original_checkpoint, spec, input_size,
                                                   settings, FLAGS.batch_size,
                                                   FLAGS.original_ema),
                f"original checkpoint {FLAGS.original_checkpoint}")
    except ValueError as e:
        raise app.UsageError(str(e)) from None


def format_table(result, spec) -> str:
    """The paper's table shape: EndoVis P/R/F1/RMSE per group (Table 5), RMIT P/R/RMSE (Table 3)."""
    names = list(spec.joint_names) + ["Avr"]
    pct = lambda v: "  -  " if v != v else f"{100 * v:5.1f}"  # noqa: E731
    px = lambda v: "  -  " if v != v else f"{v:5.2f}"  # noqa: E731
    lines = []
    if spec.max_instruments == 1:
        table = result.groups["all"]
        lines.append(f"{'':14} Precision / Recall / Pixel error (RMSE), "
                     f"T = {spec.threshold_px:g} px")
        for n in names:
            r = table[n]
            lines.append(f"{n:14} {pct(r['precision'])} / {pct(r['recall'])} / {px(r['rmse'])}")
        return "\n".join(lines)
    groups = [g for g in ("seen", "unseen") if g in result.groups] or ["all"]
    header = f"{'':14}" + "".join(f"| {g:^31} " for g in groups)
    lines += [header, f"{'':14}" + "| Prec.  Rec.   F1     RMSE   " * len(groups)]
    for n in names:
        row = f"{n:14}"
        for g in groups:
            r = result.groups[g][n]
            row += (f"| {pct(r['precision'])}  {pct(r['recall'])}  {pct(r['f1'])}  "
                    f"{px(r['rmse'])}  ")
        lines.append(row)
    return "\n".join(lines)


def postprocess_record(result, spec) -> dict:
    """The post-processing settings ``result`` was parsed with, for metrics.json: every field
    of ``PostprocessSettings`` (sizes in pixels of the evaluated maps) and ``paper_size``, the
    (height, width) the paper states them for (they were scaled from it to the input size)."""
    import dataclasses

    from ssl_pose import confidence

    record = dataclasses.asdict(result.postprocess)
    record["paper_size"] = list(confidence.paper_output_size(spec, FLAGS.rmit_crops))
    return record


def _write_outputs(result, spec, source, described, output_dir, report):
    from ssl_pose import metrics

    os.makedirs(output_dir, exist_ok=True)
    summary = {"dataset": spec.name, "split": FLAGS.split, "source": source.description,
               "synthetic": source.synthetic, "evaluated": described, "rule": result.rule,
               "tv_boost": FLAGS.tv_boost, "joints": list(spec.joint_names),
               "rmit_crops": FLAGS.rmit_crops,
               "frames": len(result.frames), "skipped_frames": result.skipped,
               "nonfinite_frames": result.nonfinite,
               "map_mse": result.map_mse, "postprocess": postprocess_record(result, spec),
               "shared_joints": result.shared_joints, "groups": result.groups,
               "tv_report": report}
    write_json(os.path.join(output_dir, "metrics.json"), summary, indent=1)
    with open(os.path.join(output_dir, "metrics.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["group", "joint", *metrics.METRIC_NAMES])
        for group, table in result.groups.items():
            for joint, r in table.items():
                w.writerow([group, joint] + [r[m] for m in metrics.METRIC_NAMES])
    with open(os.path.join(output_dir, "tv_report.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["split", "sequence", "frame", "tv", "error_px", "missed_joints",
                    "instruments"])
        for fr in result.frames:
            w.writerow([fr.record.split, fr.record.sequence, fr.record.frame_index,
                        f"{fr.tv:.3f}", f"{fr.error_px:.3f}", fr.missed, len(fr.instruments)])


def _write_predictions(result, spec, path):
    from ssl_pose.predictions import instrument_entry, predictions_file

    frames = []
    for fr in result.frames:
        instruments = [instrument_entry(kp, score, spec)
                       for kp, score in zip(fr.instruments, fr.scores)]
        frames.append({"split": fr.record.split, "sequence": fr.record.sequence,
                       "frame": fr.record.frame_index, "image_path": fr.record.image_path,
                       "tv": fr.tv, "instruments": instruments})
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_json(path, predictions_file(spec, frames), indent=1)


def _write_overlays(result, spec, folder):
    import cv2

    from ssl_pose import viz

    os.makedirs(folder, exist_ok=True)
    written = missing = 0
    for fr in result.frames:
        image = cv2.imread(fr.record.image_path, cv2.IMREAD_COLOR)
        if image is None:
            missing += 1
            continue
        name = f"{fr.record.split}{fr.record.sequence}_{fr.record.frame_index:06d}.png"
        cv2.imwrite(os.path.join(folder, name), viz.draw_prediction(image, fr.instruments, spec))
        written += 1
    print(f"overlays: {written} frames written to {folder}"
          + (f" ({missing} frames had no readable image)" if missing else ""))


def main(argv):
    del argv
    _check_flags()
    from ssl_pose import config, evaluation
    from ssl_pose.data import pipeline, sources
    from ssl_pose.data.records import select_joints
    from ssl_pose.postprocess import PostprocessSettings
    from ssl_pose.training.progress import Progress

    run, dataset = _recorded_run()
    joints = FLAGS.joints or (run.joints if run is not None else None)
    full_spec = config.get_spec(dataset)
    spec = config.with_joints(full_spec, joints) if joints else full_spec
    if FLAGS.rmit_crops and spec.name != config.RMIT:
        raise app.UsageError("--rmit_crops exists for --dataset=rmit only")
    input_size = _input_size(run, spec)
    settings = evaluation.EvalSettings(rule=FLAGS.metric_rule, tv_boost=FLAGS.tv_boost,
                                       postprocess=PostprocessSettings(parse=FLAGS.parse))
    predictor, described = _predictor(spec, input_size, settings)
    source = sources.resolve_source(dataset, FLAGS.data_root, FLAGS.endovis_labels,
                                    FLAGS.profile)
    if source.root is None and not FLAGS.oracle:
        raise app.UsageError("evaluating a network needs the frames: give --data_root "
                             "(see data/README.md), or use --oracle for labels only")
    if FLAGS.split == "validation":
        try:
            source = dataclasses.replace(source, validation_fraction=_validation_fraction(run))
        except ValueError as e:
            raise app.UsageError(str(e)) from None
    records, summary = sources.load_split(source, FLAGS.split)
    records = select_joints([r for r in records if r.labelled], full_spec, spec)
    print(f"{spec.name} {FLAGS.split}: {len(records)} labelled frames from {source.description}")
    crop = pipeline.CropSettings() if FLAGS.rmit_crops else None
    table = pipeline.make_frame_table(records, spec, input_size, f"{FLAGS.split} frames",
                                      scan=not FLAGS.oracle, crop=crop)
    progress = Progress(len(table), log_every=max(len(table) // 10, 1))
    done = [0]

    def on_batch(n):
        done[0] += n
        progress.update(done[0], {})

    result = predictor.evaluate(table, on_batch=on_batch)
    progress.close()
    print(f"\n{spec.name} {FLAGS.split}, {described}, rule '{result.rule}', {source.label}:")
    print(format_table(result, spec))
    print(f"map MSE {result.map_mse:.6f}; frames skipped {result.skipped}; parse "
          f"'{FLAGS.parse}', joints shared by two instruments {result.shared_joints}")
    if result.nonfinite:
        print(f"warning: {result.nonfinite} of {len(result.frames)} frames had NaN or Inf in "
              "their output maps (a diverged or overflowing network): parsed as no detection, "
              "so their labels count as misses and the map MSE is not finite")
    report = evaluation.tv_report(result.frames)
    print("mean error by TV quartile (low TV = low confidence):")
    for row in report:
        print(f"  Q{row['bin']} TV {row['tv_low']:9.1f}..{row['tv_high']:9.1f}: "
              f"{row['frames']:4d} frames, mean error {row['mean_error_px']:6.2f} px, "
              f"{row['missed_joints']} joints missed")
    output_dir = FLAGS.output_dir
    if output_dir is None:
        if FLAGS.checkpoint:
            from ssl_pose.run_dir import model_dir_of

            output_dir = os.path.join(model_dir_of(FLAGS.checkpoint), f"eval_{FLAGS.split}")
        else:
            output_dir = os.path.join("results", "eval")
    _write_outputs(result, spec, source, described, output_dir, report)
    print(f"wrote {output_dir}/metrics.json, metrics.csv, tv_report.csv")
    if FLAGS.predictions:
        _write_predictions(result, spec, FLAGS.predictions)
        print(f"wrote {FLAGS.predictions}")
    if FLAGS.overlays:
        _write_overlays(result, spec, FLAGS.overlays)
    return 0


def run():
    define_flags()
    cli.run(main, setup=hardware.assume_frozen_weights)


if __name__ == "__main__":
    sys.exit(run())

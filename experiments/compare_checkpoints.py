"""Compare two checkpoints (ours or the original code's) side by side on the same test frames.

    python -m experiments.compare_checkpoints --dataset=endovis --checkpoint=OURS
        --original_checkpoint=PATH/model.ckpt-50000 [--data_root=DIR] [--metric_rule=paper]
        [--output_dir=DIR] [--overlays=DIR] [--disagreements=8] [--overwrite]
    python -m experiments.compare_checkpoints --checkpoint=RUN_1 --checkpoint_b=RUN_2 ...
    python -m experiments.compare_checkpoints --original_checkpoint=P1
        --original_checkpoint_b=P2 --original_ema_b ...

The two sides are the two of --checkpoint, --original_checkpoint, --checkpoint_b and
--original_checkpoint_b that are given, A first in that order: ``--checkpoint=X
--original_checkpoint=Y`` compares ours (A) with the original's (B). ``--original_ema`` loads the
moving averages of --original_checkpoint, ``--original_ema_b`` those of --original_checkpoint_b.

The data, post-processing and metric flags are those of experiments.evaluate (``--dataset``,
``--data_root``, ``--endovis_labels``, ``--profile``, ``--split``, ``--metric_rule``,
``--tv_boost``, ``--joints``, ``--rmit_crops``, ``--input_height``/``--input_width``,
``--batch_size``); both networks run over the same frames, batch by batch, and are evaluated
with the same post-processing and rule. The dataset is --dataset, else the one the runs recorded
(an error if a run trained on another), else endovis. The input size is the flags', else the
one both runs recorded (an error if they recorded different ones), else the dataset's.

Prints and writes to --output_dir (default results/compare): ``comparison.md`` (the tables
printed), ``comparison.json`` (everything), ``comparison_metrics.csv`` (group, joint, metric, a,
b, difference) and ``comparison_frames.csv`` (one row per frame: TVs, map difference, parse
displacement). Differences are B - A. ``--overlays=DIR`` draws the --disagreements frames whose
parses differ most: A's joints as discs with white limbs, B's as crosses with magenta limbs,
each joint in its colour (Fig. 7), with a legend.

Every check runs before any frame is read: both checkpoints exist and load, both networks have
the dataset's number of output maps and accept the input size, the output folder is writable,
and no earlier comparison there is overwritten without --overwrite.
"""
from __future__ import annotations

import csv
import dataclasses
import glob
import math
import os
import sys
import tempfile

from absl import app, flags, logging

from experiments import evaluate
from ssl_pose import cli
from ssl_pose.jsonfile import write_json

FLAGS = flags.FLAGS
OUTPUT_FILES = ("comparison.md", "comparison.json", "comparison_metrics.csv",
                "comparison_frames.csv")
FRAME_COLUMNS = ("split", "sequence", "frame", "tv_a", "tv_b", "tv_difference", "map_msd",
                 "max_displacement_px", "mean_displacement_px", "unmatched_joints",
                 "instruments_a", "instruments_b")
# (flag naming the checkpoint, whether it is an original TF1 checkpoint, its EMA flag)
CHECKPOINT_FLAGS = (("checkpoint", False, None), ("original_checkpoint", True, "original_ema"),
                    ("checkpoint_b", False, None),
                    ("original_checkpoint_b", True, "original_ema_b"))
# experiments.evaluate flags that have no meaning when two networks are compared
_UNUSED_FLAGS = ("oracle", "oracle_noise", "predictions", "seed")
B_LIMB_COLOUR = (255, 0, 255)  # RGB magenta: no joint has it


def define_flags() -> None:
    """experiments.evaluate's flags plus the second side's and the comparison's own."""
    evaluate.define_flags()
    if "checkpoint_b" in FLAGS:  # already defined in this process
        return
    flags.DEFINE_string("checkpoint_b", None, "Side B, ours: a model dir or a checkpoint "
                        "prefix (when --checkpoint and --original_checkpoint are not both given).")
    flags.DEFINE_string("original_checkpoint_b", None, "Side B, a TF1 checkpoint of the original "
                        "repository.")
    flags.DEFINE_bool("original_ema_b", False, "With --original_checkpoint_b: load the EMA "
                      "weights.")
    flags.DEFINE_integer("disagreements", 8, "How many frames whose parses differ most are "
                         "listed (and drawn with --overlays).")
    flags.DEFINE_bool("overwrite", False, "Replace the outputs of an earlier comparison in "
                      "--output_dir / --overlays.")


@dataclasses.dataclass(frozen=True)
class Side:
    """One compared network: its flag, path and whether it is an original TF1 checkpoint."""

    name: str  # "A" or "B"
    flag: str
    path: str
    original: bool
    ema: bool

    @property
    def described(self) -> str:
        kind = "original checkpoint" if self.original else "checkpoint"
        return f"{kind} {self.path}" + (" (EMA weights)" if self.ema else "")

    @property
    def short(self) -> str:
        """The checkpoint's last two path components, for captions."""
        parts = os.path.normpath(self.path).split(os.sep)
        return ("original " if self.original else "ours ") + "/".join(parts[-2:])


def _sides() -> tuple[Side, Side]:
    given = [(flag, original, ema) for flag, original, ema in CHECKPOINT_FLAGS
             if getattr(FLAGS, flag)]
    if len(given) != 2:
        names = ", ".join(f"--{f}" for f, _, _ in CHECKPOINT_FLAGS)
        got = ", ".join(f"--{f}" for f, _, _ in given) or "none"
        raise app.UsageError(f"give exactly two of {names} (got {got})")
    return tuple(Side(name, flag, getattr(FLAGS, flag), original,
                      bool(ema and getattr(FLAGS, ema)))
                 for name, (flag, original, ema) in zip("AB", given))


def _check_flags() -> tuple[Side, Side]:
    """The two sides; UsageError naming the flag for anything invalid."""
    for name in _UNUSED_FLAGS:
        if FLAGS[name].present:
            raise app.UsageError(f"--{name} is an experiments.evaluate flag that compare_"
                                 "checkpoints does not use")
    for name in ("disagreements", "batch_size"):
        if getattr(FLAGS, name) < 1:
            raise app.UsageError(f"--{name}={getattr(FLAGS, name)}: expected >= 1")
    for flag, _, ema in CHECKPOINT_FLAGS:
        if ema and getattr(FLAGS, ema) and not getattr(FLAGS, flag):
            raise app.UsageError(f"--{ema} needs --{flag}")
    sides = _sides()
    for side in sides:
        if not (os.path.exists(side.path) or os.path.exists(side.path + ".index")):
            raise app.UsageError(f"--{side.flag}={side.path} (side {side.name}): no such "
                                 "checkpoint directory or prefix")
    return sides


def _check_output(folder: str, names: tuple[str, ...] | None) -> None:
    """``folder`` can be created and written; it holds none of ``names`` (None: no PNG)."""
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise app.UsageError(f"{folder}: cannot write there ({e.strerror or e})") from None
    if FLAGS.overwrite:
        return
    existing = [n for n in names if os.path.exists(os.path.join(folder, n))] if names else \
        sorted(os.path.basename(p) for p in glob.glob(os.path.join(folder, "*.png")))
    if existing:
        raise app.UsageError(f"{folder} already holds {', '.join(existing[:3])}"
                             f"{' ...' if len(existing) > 3 else ''}: pass --overwrite to "
                             "replace them")


def _load(side: Side):
    """(Keras model, depth, recorded input size or None); UsageError naming the side."""
    from ssl_pose.model import build_dau_net, load_original_checkpoint
    from ssl_pose.model.original_checkpoint import infer_original_config
    from ssl_pose.run_dir import load_model, model_depth, recorded_run

    try:
        if not side.original:
            model, _ = load_model(side.path)
            depth = model_depth(side.path)
            run = recorded_run(side.path)
            return model, depth, run.input_size if run is not None else None
        cfg = infer_original_config(side.path)
        model = build_dau_net(**cfg)
        logging.info("%s", load_original_checkpoint(model, side.path, side.ema).summary())
        return model, cfg["depth"], None
    except (ValueError, AssertionError) as e:
        raise app.UsageError(f"--{side.flag}={side.path} (side {side.name}) does not load: "
                             f"{e}") from None


def _dataset(sides) -> str:
    """The dataset of the comparison: --dataset, else the one the sides' runs recorded, else
    endovis; UsageError when a side's run trained on another one."""
    from ssl_pose import config
    from ssl_pose.run_dir import recorded_run

    recorded = {}
    for side in sides:
        if side.original:
            continue
        try:
            run = recorded_run(side.path)
        except ValueError as e:
            raise app.UsageError(f"--{side.flag} (side {side.name}): {e}") from None
        if run is not None:
            recorded[side.name] = run.dataset
    chosen = FLAGS.dataset or next(iter(recorded.values()), config.ENDOVIS)
    other = {name: dataset for name, dataset in recorded.items() if dataset != chosen}
    if other:
        trained = ", ".join(f"side {n} on {d}" for n, d in sorted(recorded.items()))
        raise app.UsageError(f"the runs do not match the dataset {chosen} ({trained}): compare "
                             "models of one dataset (omit --dataset to use the runs')")
    return chosen


def _input_size(sides, recorded, spec) -> tuple[tuple[int, int], str]:
    """(height, width) both networks run at and where it came from."""
    if FLAGS.input_height is not None and FLAGS.input_width is not None:
        return (FLAGS.input_height, FLAGS.input_width), "--input_height/--input_width"
    if FLAGS.input_height is not None or FLAGS.input_width is not None:
        raise app.UsageError("give both --input_height and --input_width, or neither")
    known = {s.name: size for s, size in zip(sides, recorded) if size}
    if len(set(known.values())) > 1:
        raise app.UsageError(f"the runs were trained at different input sizes (A "
                             f"{known['A'][0]} x {known['A'][1]}, B {known['B'][0]} x "
                             f"{known['B'][1]}): give --input_height/--input_width to compare "
                             "them at one size")
    if known:
        return tuple(next(iter(known.values()))), f"recorded by {' and '.join(known)}'s run"
    return spec.input_size, f"the {spec.name} default"


def _predictor(model):
    import tensorflow as tf

    @tf.function(reduce_retracing=True)
    def predict(images):
        return tf.cast(model(images, training=False), tf.float32)

    return predict


def _batches(spec, table, input_size, predictors, channels):
    """Yield (index, maps A, maps B, targets) numpy batches; ``channels[k]`` are side k's
    output channels holding ``spec``'s maps. Shows the frames done on a progress line."""
    from ssl_pose.data import pipeline
    from ssl_pose.training.progress import Progress

    progress, done = Progress(len(table), log_every=max(len(table) // 10, 1)), 0
    for batch in pipeline.build_eval_dataset(spec, table, input_size, FLAGS.batch_size):
        maps = [p(batch["image"]).numpy()[..., c] for p, c in zip(predictors, channels)]
        done += len(maps[0])
        progress.update(done, {})
        yield batch["index"].numpy(), maps[0], maps[1], batch["targets"].numpy()
    progress.close()


def _number(v, digits: int) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _markdown(header: dict, rows: list[dict], stats: dict, worst, spec) -> str:
    """The report printed and written as comparison.md."""
    lines = [f"# {header['dataset']} {header['split']}: A vs B", "",
             f"- A: {header['a']}", f"- B: {header['b']}",
             f"- {header['frames']} frames ({header['data']}), input {header['input_size'][0]} "
             f"x {header['input_size'][1]} ({header['input_size_from']}), metric rule "
             f"'{header['rule']}', TV-gated boost {'on' if header['tv_boost'] else 'off'}, "
             f"T = {spec.threshold_px:g} px; differences are B - A", ""]
    cell = {(r["group"], r["joint"], r["metric"]): r for r in rows}
    shown = ("precision", "recall", "f1", "rmse") if spec.max_instruments > 1 else \
        ("precision", "recall", "rmse")
    for group in dict.fromkeys(r["group"] for r in rows):
        lines += [f"## {group}: " + " / ".join(shown) + " (%, RMSE px), A | B", "",
                  "| joint | " + " | ".join(f"{m} A | {m} B" for m in shown) + " |",
                  "| --- |" + " ---: | ---: |" * len(shown)]
        for joint in dict.fromkeys(r["joint"] for r in rows if r["group"] == group):
            values = []
            for m in shown:
                r = cell[(group, joint, m)]
                scale, digits = (1, 2) if m == "rmse" else (100, 1)
                values += [_number(r[side] * scale, digits) for side in ("a", "b")]
            lines.append(f"| {joint} | " + " | ".join(values) + " |")
        lines.append("")
    lines += ["## Maps and TV", "",
              f"Mean squared difference of the maps: {stats['map_msd']['mean']:.6g} (map MSE "
              f"against the targets: A {stats['map_mse_a']:.6g}, B {stats['map_mse_b']:.6g})", "",
              "| per frame | min | Q1 | median | Q3 | max | mean |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for key, label in (("tv_a", "TV A"), ("tv_b", "TV B"), ("tv_difference", "TV B - A"),
                       ("map_msd", "map MSD")):
        d = stats[key]
        digits = 6 if key == "map_msd" else 1
        lines.append(f"| {label} | " + " | ".join(_number(d[q], digits) for q in
                                                  ("min", "q1", "median", "q3", "max", "mean"))
                     + " |")
    lines += ["", f"## The {len(worst)} frames whose parses disagree most", "",
              "| sequence | frame | joints in one parse only | max displacement px | mean px "
              "| instruments A | instruments B |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for f in worst:
        lines.append(f"| {f.record.sequence} | {f.record.frame_index} | {f.unmatched_joints} | "
                     f"{_number(f.max_displacement_px, 2)} | {_number(f.mean_displacement_px, 2)}"
                     f" | {len(f.instruments_a)} | {len(f.instruments_b)} |")
    return "\n".join(lines) + "\n"


def _frame_values(f) -> list:
    """A FrameComparison as the FRAME_COLUMNS values (NaN: no joint matched)."""
    return [f.record.split, f.record.sequence, f.record.frame_index, f.tv_a, f.tv_b,
            f.tv_difference, f.map_msd, f.max_displacement_px, f.mean_displacement_px,
            f.unmatched_joints, len(f.instruments_a), len(f.instruments_b)]


def _write(folder, text, summary, rows, frames) -> None:
    with open(os.path.join(folder, "comparison.md"), "w") as f:
        f.write(text)
    write_json(os.path.join(folder, "comparison.json"), summary, indent=1)
    with open(os.path.join(folder, "comparison_metrics.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, ["group", "joint", "metric", "a", "b", "difference"])
        w.writeheader()
        w.writerows(rows)
    with open(os.path.join(folder, "comparison_frames.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FRAME_COLUMNS)
        w.writerows(_frame_values(fr) for fr in frames)


def _overlay(frame, sides, spec):
    """uint8 RGB: the frame with A's skeletons as discs and white limbs, B's as crosses and
    magenta limbs, and a legend; None if the frame's image cannot be read."""
    import cv2
    import numpy as np

    from ssl_pose import figures, viz

    image = cv2.imread(frame.record.image_path, cv2.IMREAD_COLOR)
    if image is None:
        return None
    image = np.ascontiguousarray(image[..., ::-1])
    width = max(1, figures.marker_scale(image) // 2)
    for inst in frame.instruments_b:
        for a, b in viz.drawing_limbs(spec):
            if not (np.isnan(inst[a]).any() or np.isnan(inst[b]).any()):
                cv2.line(image, tuple(int(round(v)) for v in inst[a]),
                         tuple(int(round(v)) for v in inst[b]), B_LIMB_COLOUR, width, cv2.LINE_AA)
    drawn = figures.prediction_overlay(image, frame.instruments_a, frame.instruments_b, spec)
    drawn = figures.title_bar(drawn, f"seq {frame.record.sequence} frame "
                              f"{frame.record.frame_index}: {frame.unmatched_joints} joints in one "
                              f"parse only, max displacement "
                              f"{_number(frame.max_displacement_px, 1)} px")
    drawn = figures.title_bar(drawn, f"B (crosses, magenta limbs): {sides[1].short}")
    drawn = figures.title_bar(drawn, f"A (discs, white limbs): {sides[0].short}")
    return np.concatenate([drawn, figures.joint_legend(spec, drawn.shape[1])], axis=0)


def _write_overlays(worst, sides, spec, folder) -> None:
    import cv2
    import numpy as np

    written = 0
    for rank, frame in enumerate(worst, 1):
        rgb = _overlay(frame, sides, spec)
        if rgb is None:
            continue
        name = (f"{rank:02d}_{frame.record.split}{frame.record.sequence}_"
                f"{frame.record.frame_index:06d}.png")
        cv2.imwrite(os.path.join(folder, name), np.ascontiguousarray(rgb[..., ::-1]))
        written += 1
    print(f"overlays: {written} of the {len(worst)} most disagreeing frames written to {folder}")


def _networks(sides, full_spec, spec):
    """(predict functions, output channels, input size, where the size came from) of both
    sides, every check done; UsageError naming the side otherwise."""
    from ssl_pose.model import check_input_size
    from ssl_pose.predictor import output_channels

    loaded = [_load(s) for s in sides]
    channels = []
    for side, (model, _, _) in zip(sides, loaded):
        try:
            channels.append(output_channels(full_spec, spec, int(model.output_shape[-1])))
        except ValueError as e:
            raise app.UsageError(f"--{side.flag} (side {side.name}): {e}") from None
    input_size, size_from = _input_size(sides, [r for _, _, r in loaded], spec)
    for side, (_, depth, _) in zip(sides, loaded):
        try:
            check_input_size(input_size[0], input_size[1], depth)
        except ValueError as e:
            raise app.UsageError(f"--{side.flag} (side {side.name}): {e}") from None
    return [_predictor(m) for m, _, _ in loaded], channels, input_size, size_from


def _frame_table(full_spec, spec, input_size):
    """(data source, frame table) of the labelled frames of --split."""
    from ssl_pose.data import pipeline, sources
    from ssl_pose.data.records import select_joints

    source = sources.resolve_source(full_spec.name, FLAGS.data_root, FLAGS.endovis_labels,
                                    FLAGS.profile)
    if source.root is None:
        raise app.UsageError("comparing networks needs the frames: give --data_root "
                             "(see data/README.md)")
    records, _ = sources.load_split(source, FLAGS.split)
    records = select_joints([r for r in records if r.labelled], full_spec, spec)
    print(f"{spec.name} {FLAGS.split}: {len(records)} labelled frames from {source.description}")
    crop = pipeline.CropSettings() if FLAGS.rmit_crops else None
    return source, pipeline.make_frame_table(records, spec, input_size,
                                             f"{FLAGS.split} frames", crop=crop)


def _report(pair, sides, spec, source, input_size, size_from, output_dir):
    """Prints the comparison and writes its files; returns the most disagreeing frames."""
    from ssl_pose import comparison

    frames = comparison.compare_frames(pair)
    worst = comparison.most_disagreeing(frames, FLAGS.disagreements)
    rows = comparison.metric_rows(pair.a.groups, pair.b.groups)
    stats = {key: comparison.distribution([getattr(f, key) for f in frames])
             for key in ("tv_a", "tv_b", "tv_difference", "map_msd")}
    stats.update(map_mse_a=pair.a.map_mse, map_mse_b=pair.b.map_mse)
    header = {"dataset": spec.name, "split": FLAGS.split, "data": source.description,
              "synthetic": source.synthetic, "a": sides[0].described, "b": sides[1].described,
              "rule": pair.a.rule, "tv_boost": FLAGS.tv_boost,
              "postprocess": evaluate.postprocess_record(pair.a, spec),
              "joints": list(spec.joint_names),
              "rmit_crops": FLAGS.rmit_crops, "input_size": list(input_size),
              "input_size_from": size_from, "frames": len(frames),
              "skipped_frames": pair.a.skipped,
              "nonfinite_frames": {"a": pair.a.nonfinite, "b": pair.b.nonfinite}}
    text = _markdown(header, rows, stats, worst, spec)
    print("\n" + text)
    summary = {**header, "difference": "B - A", "metrics": rows, "maps_and_tv": stats,
               "disagreements": [dict(zip(FRAME_COLUMNS, _frame_values(f))) for f in worst],
               "frames_compared": [dict(zip(FRAME_COLUMNS, _frame_values(f))) for f in frames]}
    _write(output_dir, text, summary, rows, frames)
    print(f"wrote {output_dir}/" + ", ".join(OUTPUT_FILES))
    return worst


def main(argv):
    del argv
    sides = _check_flags()
    output_dir = FLAGS.output_dir or os.path.join("results", "compare")
    _check_output(output_dir, OUTPUT_FILES)
    if FLAGS.overlays:
        _check_output(FLAGS.overlays, None)
    from ssl_pose import comparison, config, evaluation
    from ssl_pose.postprocess import PostprocessSettings

    full_spec = config.get_spec(_dataset(sides))
    spec = config.with_joints(full_spec, FLAGS.joints) if FLAGS.joints else full_spec
    if FLAGS.rmit_crops and spec.name != config.RMIT:
        raise app.UsageError("--rmit_crops exists for --dataset=rmit only")
    predictors, channels, input_size, size_from = _networks(sides, full_spec, spec)
    for side in sides:
        print(f"{side.name}: {side.described}")
    print(f"input {input_size[0]} x {input_size[1]} ({size_from})")
    source, table = _frame_table(full_spec, spec, input_size)
    settings = evaluation.EvalSettings(rule=FLAGS.metric_rule, tv_boost=FLAGS.tv_boost,
                                       postprocess=PostprocessSettings(parse=FLAGS.parse))
    print(f"post-processing: parse '{FLAGS.parse}', TV-gated high-boost "
          f"{'on' if FLAGS.tv_boost else 'off'}, metric rule '{FLAGS.metric_rule}'")
    pair = comparison.evaluate_pair(_batches(spec, table, input_size, predictors, channels),
                                    table.evaluated_records, spec, input_size, settings,
                                    windows=table.windows)
    worst = _report(pair, sides, spec, source, input_size, size_from, output_dir)
    if FLAGS.overlays:
        _write_overlays(worst, sides, spec, FLAGS.overlays)
    return 0


def run():
    define_flags()
    cli.run(main)


if __name__ == "__main__":
    sys.exit(run())

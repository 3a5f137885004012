"""Draw PNG analogues of the paper's figures from the models the tables train.

    python -m experiments.figures [--profile=quick|smoke|paper] [--results_dir=results]
        [--data_root=DIR] [--endovis_root=DIR] [--rmit_root=DIR] [--endovis_labels=DIR]
        [--output_dir=<results_dir>/figures] [--frames=6] [--force]

The models are the tables' own runs, obtained through the same cached runner and run specs:
the supervised EndoVis baseline of Tables 4-6 and 9, and RMIT's DAU-Net-64-3 of Table 3, each
evaluated with the paper's metric rule and post-processing (the evaluation of Tables 3 and 6).
A model a table has trained is reused from <results_dir>/runs/; a missing one is trained and
evaluated first (as ``make table5`` would). The data and results flags are those of
experiments.tables.

Written into --output_dir:

- fig4_attention.png: EndoVis test frames (two-instrument frames preferred, seen and unseen
  sequences), each beside the sigmoid map of every attention gate, upsampled to the frame and
  blended over it as a heat map (inferno: dark = gate closed, bright = open), like Fig. 4.
- fig6_random_swap.png: random swapping of labelled training frames (Fig. 6): each row the first
  frame, the second (shown BGR) and the result, whose part from the second frame is shown BGR;
  last row: one result's target maps.
- fig7_labels.png: a training frame of RMIT (a) and of EndoVis (b) with its labels in the
  paper's joint colours (Fig. 7).
- fig_predictions_endovis.png, fig_predictions_rmit.png: predicted skeletons on --frames test
  frames (EndoVis: half from the unseen-instrument sequences), the labels as crosses.
- fig_tv_vs_error.png: per-frame error against the output's TV from each evaluation's
  tv_report.csv, with the mean error per TV quartile: the paper's claim that low TV means low
  confidence and larger errors.

Every sheet's title names the model as trained at the profile and the data (SYNTHETIC or real).
"""
from __future__ import annotations

import csv
import os
import sys

from absl import app, flags

from experiments import tables as table_command
from ssl_pose import cli, config

FLAGS = flags.FLAGS


def define_flags() -> None:
    """Defines the command's flags (the data and results flags of experiments.tables, and its
    own); run() calls it, so importing the module defines none."""
    table_command.define_flags()
    if "frames" in FLAGS:  # already defined in this process
        return
    for name in ("profile", "results_dir", "data_root", "endovis_root", "rmit_root",
                 "endovis_labels", "force"):
        flags.declare_key_flag(name, flag_values=FLAGS)
    flags.DEFINE_string("output_dir", None, "Where the PNGs go; default <results_dir>/figures.")
    flags.DEFINE_integer("frames", 6, "Test frames per prediction sheet.")
    flags.DEFINE_integer("seed", 0, "Seed of the random swapping examples.")

TV_REPORT = "tv_report.csv"
SWAP_EXAMPLES = 3
ATTENTION_FRAMES = 3
TILE_WIDTH = 360


def _check_flags():
    if FLAGS.table is not None:
        raise app.UsageError("--table belongs to experiments.tables; experiments.figures draws "
                             "every figure")
    if FLAGS.frames < 1:
        raise app.UsageError(f"--frames={FLAGS.frames}: expected >= 1")
    for name in ("results_dir", "output_dir"):
        path = getattr(FLAGS, name)
        if path is not None and os.path.exists(path) and not os.path.isdir(path):
            raise app.UsageError(f"--{name}={path} exists and is not a folder")
    data = table_command.data_config(FLAGS.profile, FLAGS.data_root, FLAGS.endovis_root,
                                     FLAGS.rmit_root, FLAGS.endovis_labels)
    try:
        data.check(config.DATASETS)
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    return data


def evaluated_run(runner, run_spec):
    """(ResolvedRun, path of its tv_report.csv): trains and evaluates the run if not cached."""
    from ssl_pose.reproduction.runs import EvalSpec

    evaluation = EvalSpec("paper")
    runner.evaluate(run_spec, evaluation)
    resolved = runner.resolve(run_spec)
    report = os.path.join(resolved.directory, evaluation.folder, TV_REPORT)
    if not os.path.isfile(report):
        raise ValueError(f"the evaluation of {resolved.key} wrote no {report}; run it again "
                         "with --force (README.md, 'Figures')")
    return resolved, report


def read_tv_report(path: str) -> list[dict]:
    """Rows of a tv_report.csv as dicts with int sequence and float tv / error_px."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path} lists no frames: the evaluation found no labelled test frame")
    missing = {"sequence", "tv", "error_px"} - set(rows[0])
    if missing:
        raise ValueError(f"{path} lacks the columns {sorted(missing)} (written by "
                         "experiments.evaluate)")
    return [{"sequence": int(r["sequence"]), "tv": float(r["tv"]),
             "error_px": float(r["error_px"])} for r in rows]


def spread(items: list, count: int) -> list:
    """``count`` items evenly spaced through ``items`` (all of them if there are fewer)."""
    import numpy as np

    if len(items) <= count:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, count).round()]


def pick_frames(records, count: int, groups: dict[str, tuple[int, ...]] | None = None) -> list:
    """Up to ``count`` labelled frames with instruments, spread through the sequences, frames
    with two or more instruments first; with ``groups`` (name -> sequences) shared out among
    the groups that have frames."""
    labelled = [r for r in records if r.labelled and r.num_instruments]
    if not labelled:
        raise ValueError("no labelled frame with an instrument to draw")
    pools = ([[r for r in labelled if r.sequence in seqs] for seqs in groups.values()]
             if groups else [labelled])
    pools = [p for p in pools if p]
    chosen = []
    for k, pool in enumerate(pools):
        share = count // len(pools) + (1 if k < count % len(pools) else 0)
        several = spread([r for r in pool if r.num_instruments >= 2], share)
        chosen += several + spread([r for r in pool if r.num_instruments < 2],
                                   share - len(several))
    return sorted(chosen, key=lambda r: (r.sequence, r.frame_index))


def read_rgb(path: str):
    """uint8 RGB frame of ``path``; ValueError naming it when unreadable."""
    import cv2

    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read the frame {path}")
    return image[..., ::-1].copy()


def network_inputs(records, spec, input_size, what):
    """(FrameTable, float32 (N, H, W, 3) network inputs in [-1, 1]) of ``records``."""
    import numpy as np
    import tensorflow as tf

    from ssl_pose.data import pipeline

    table = pipeline.make_frame_table(records, spec, input_size, what)
    images = np.stack([table.load_image(tf.constant(p)).numpy() for p in table.paths])
    return table, images


def _sequence_note(record, spec) -> str:
    unseen = record.sequence in spec.unseen_test_sequences
    return f"seq {record.sequence}{' (unseen)' if unseen else ''} #{record.frame_index}"


def attention_figure(model, records, spec, input_size, title):
    """Fig. 4: frames beside each attention gate's map."""
    from ssl_pose import figures, viz
    from ssl_pose.model import attention_model

    table, images = network_inputs(records, spec, input_size, "attention frames")
    gates = attention_model(model)(images, training=False)
    names = sorted(gates, reverse=True)  # up_<depth-2> (coarsest) .. up_0 (input resolution)
    tiles, captions = [], []
    for i, record in enumerate(table.records):
        row_tiles, row_captions = figures.attention_row(
            read_rgb(record.image_path), {n: gates[n][i].numpy() for n in names},
            _sequence_note(record, spec))
        tiles += row_tiles
        captions += row_captions
    sheet = viz.contact_sheet(tiles, 1 + len(names), captions, TILE_WIDTH)
    return figures.title_bar(sheet, title)


def swap_with_origin(sample, partner, seed):
    """(``augment.random_swap(sample, partner, seed)``, bool (H, W) True where its pixel came
    from ``partner``).

    The origin comes from the same swap (same keypoints, same seed, hence the same cut) of a
    constant 1 frame with a constant 0 frame: zero-padded columns (-1) belong to neither.
    """
    import tensorflow as tf

    from ssl_pose.data import augment

    swapped = augment.random_swap(sample, partner, seed)
    ones = tf.ones_like(sample["image"])
    origin = augment.random_swap(dict(sample, image=ones), dict(partner, image=0 * ones), seed)
    return swapped, origin["image"].numpy()[..., 0] == 0.0


def swap_figure(records, spec, seed, title):
    """Fig. 6: random swapping of pairs of labelled training frames at the paper's input size."""
    import numpy as np
    import tensorflow as tf

    from ssl_pose import figures, viz
    from ssl_pose.data import targets

    chosen = pick_frames(records, 2 * SWAP_EXAMPLES)
    chosen = chosen[::2] + chosen[1::2]  # pair frames from different parts of the split
    if len(chosen) < 2:
        raise ValueError("random swapping needs two labelled training frames")
    table, images = network_inputs(chosen, spec, spec.input_size, "random swap frames")

    def sample(row, image):
        kp = tf.constant(table.keypoints[row])
        return {"image": tf.constant(image), "maps": targets.render_targets(
            kp, spec, spec.input_size), "keypoints": kp}

    tiles, captions, last = [], [], None
    for k in range(min(SWAP_EXAMPLES, len(table) // 2)):
        a, b = 2 * k, 2 * k + 1
        swapped, from_second = swap_with_origin(sample(a, images[a]), sample(b, images[b]),
                                                tf.constant([seed, k], tf.int64))
        result = viz.to_uint8_rgb(swapped["image"].numpy())
        tiles += [viz.to_uint8_rgb(images[a]), viz.to_uint8_rgb(images[b])[..., ::-1],
                  figures.swap_provenance(result, from_second)]
        captions += ["first frame (RGB)", "second frame (shown BGR)", "random swap"]
        last = (result, swapped["maps"].numpy())
    result, maps = last
    black = np.zeros_like(result)
    tiles += [viz.overlay_maps(result, maps, spec), viz.overlay_maps(black, maps, spec, 1.0),
              viz.overlay_maps(black, np.concatenate(
                  [0 * maps[..., : spec.num_joints], maps[..., spec.num_joints:]], -1),
                  spec, 1.0)]
    captions += ["last result (RGB) + targets", "its joint maps", "its connection maps"]
    return figures.title_bar(viz.contact_sheet(tiles, 3, captions, TILE_WIDTH), title)


def labels_figure(rmit_records, endovis_records, title):
    """Fig. 7: a labelled training frame of each dataset in the paper's joint colours."""
    from ssl_pose import figures, viz

    tiles = []
    for records, dataset in ((rmit_records, config.RMIT), (endovis_records, config.ENDOVIS)):
        record = pick_frames(records, 1)[0]
        tiles.append(figures.label_figure(read_rgb(record.image_path), record.keypoints,
                                          config.get_spec(dataset)))
    captions = ["(a) RMIT", "(b) EndoVis"]
    return figures.title_bar(viz.contact_sheet(tiles, 2, captions, TILE_WIDTH * 4 // 3), title)


def predictions_figure(predictor, records, count, title):
    """Predicted skeletons on test frames, the labels as crosses: the predictor's parse
    (the paper's post-processing, the settings of the run's eval-paper evaluation)."""
    from ssl_pose import figures, metrics, viz
    from ssl_pose.data import pipeline

    spec = predictor.spec
    groups = metrics.sequence_groups(spec)
    groups.pop("all")
    chosen = pick_frames(records, count, groups)
    table = pipeline.make_frame_table(chosen, spec, predictor.input_size, "prediction frames")
    tiles, captions = [], []
    for frame in predictor.evaluate(table).frames:
        tiles.append(figures.prediction_overlay(read_rgb(frame.record.image_path),
                                                frame.instruments, frame.record.keypoints, spec))
        error = "no match" if frame.error_px != frame.error_px else f"{frame.error_px:.1f} px"
        captions.append(f"{_sequence_note(frame.record, spec)}: {error}")
    columns = min(3, len(tiles))
    return figures.title_bar(viz.contact_sheet(tiles, columns, captions, TILE_WIDTH), title)


def tv_panel(rows, spec, title) -> dict:
    """A ``figures.tv_error_plot`` panel from tv_report rows: EndoVis coloured seen / unseen."""
    import numpy as np

    def group(sequence):
        if not spec.unseen_test_sequences:
            return "test frames"
        if sequence in spec.unseen_test_sequences:
            return f"unseen (seq {', '.join(map(str, spec.unseen_test_sequences))})"
        return f"seen (seq {', '.join(map(str, spec.seen_test_sequences))})"

    return {"title": title, "tv": np.array([r["tv"] for r in rows]),
            "error_px": np.array([r["error_px"] for r in rows]),
            "group": np.array([group(r["sequence"]) for r in rows])}


def write_png(path: str, rgb) -> None:
    import cv2
    import numpy as np

    if not cv2.imwrite(path, np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write {path}")
    print(f"wrote {path} ({rgb.shape[1]}x{rgb.shape[0]})", flush=True)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    data = _check_flags()
    output_dir = FLAGS.output_dir or os.path.join(FLAGS.results_dir, "figures")

    from ssl_pose import evaluation, figures
    from ssl_pose.data import sources
    from ssl_pose.predictor import Predictor
    from ssl_pose.reproduction.runs import CommandError, Runner
    from ssl_pose.reproduction.tables import ENDOVIS_SUPERVISED, RMIT_64

    try:
        runner = Runner(FLAGS.results_dir, data, force=FLAGS.force)
    except ValueError as e:  # an environment the training commands refuse
        raise app.UsageError(str(e)) from None
    try:
        runs = {config.ENDOVIS: evaluated_run(runner, ENDOVIS_SUPERVISED),
                config.RMIT: evaluated_run(runner, RMIT_64)}
    except (CommandError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    os.makedirs(output_dir, exist_ok=True)
    splits, predictors, titles, labels, panels = {}, {}, {}, {}, []
    for dataset, (resolved, report) in runs.items():
        source = sources.resolve_source(
            dataset, data.root(dataset),
            data.endovis_labels if dataset == config.ENDOVIS else None,
            profile=data.profile.synthetic_profile or "quick")
        splits[dataset] = {s: sources.load_split(source, s)[0] for s in ("train", "test")}
        predictors[dataset] = Predictor.from_run_dir(
            resolved.directory, config.get_spec(dataset), resolved.input_size,
            evaluation.EvalSettings(rule="paper"))
        labels[dataset] = source.label
        titles[dataset] = (f"{dataset}: {resolved.model_name} (profile {data.profile.name}, "
                           f"{source.label})")
        panels.append(tv_panel(read_tv_report(report), config.get_spec(dataset),
                               titles[dataset]))
    endovis = config.ENDOVIS_SPEC
    attention_frames = pick_frames(splits["endovis"]["test"], ATTENTION_FRAMES,
                                   {"seen": endovis.seen_test_sequences,
                                    "unseen": endovis.unseen_test_sequences})
    outputs = {
        "fig4_attention.png": lambda: attention_figure(
            predictors["endovis"].model, attention_frames, endovis,
            predictors["endovis"].input_size,
            f"Fig. 4 analogue: attention gates, {titles['endovis']}"),
        "fig6_random_swap.png": lambda: swap_figure(
            splits["endovis"]["train"], endovis, FLAGS.seed,
            f"Fig. 6 analogue: random swapping, EndoVis training frames ({labels['endovis']})"),
        "fig7_labels.png": lambda: labels_figure(
            splits["rmit"]["train"], splits["endovis"]["train"],
            f"Fig. 7 analogue: training labels ({' / '.join(sorted(set(labels.values())))})"),
        "fig_predictions_endovis.png": lambda: predictions_figure(
            predictors["endovis"], splits["endovis"]["test"], FLAGS.frames,
            f"Predictions (discs) and labels (crosses), {titles['endovis']}"),
        "fig_predictions_rmit.png": lambda: predictions_figure(
            predictors["rmit"], splits["rmit"]["test"], FLAGS.frames,
            f"Predictions (discs) and labels (crosses), {titles['rmit']}"),
        "fig_tv_vs_error.png": lambda: figures.tv_error_plot(panels),
    }
    for name, draw in outputs.items():
        write_png(os.path.join(output_dir, name), draw())
    return 0


def run():
    define_flags()
    cli.run(main)


if __name__ == "__main__":
    run()

r"""Make pseudo labels: predict every unlabelled training frame and keep the confident ones.

    python -m experiments.pseudo_label --checkpoint=runs/endovis-supervised \
        --output=runs/pseudo [--rule=paper|original] [--parse=paper|extended] [--data_root=DIR]
    python -m experiments.train --method=pseudo_label --pseudo_label_dir=runs/pseudo ...

Runs the model (a training run directory, or a checkpoint prefix inside one) over every
unlabelled frame of the training split, computes each prediction's total variation (TV) and
keeps the frame when the confidence rule passes (README.md, "Pseudo-labelling"):

- ``paper`` (default): TV > 1000 for frames the post-processing parses as multi-instrument
  (two or more instruments), TV > 400 otherwise (and for every RMIT frame); the parse is the
  paper's by default (``--parse``), in which a lone joint peak is no instrument;
- ``original``: the original code's ``TV > 1000 or 400 < TV < 700``.

Thresholds are given for the dataset's paper outputs (EndoVis 256 x 320, RMIT 288 x 384) and
moved to the run's input size with ``ssl_pose.confidence.scale_tv_threshold`` (linear in the
image scale), as are the post-processing sizes (``ssl_pose.evaluation.scaled_postprocess``).
Kept predictions (all raw output maps, float16, at input resolution) and ``pseudo_labels.json``
are written to --output in the format of ``ssl_pose.data.pseudo_labels`` (data/README.md,
"Pseudo-label folders"). Prints how many frames were kept and the TV distribution of all and of
the kept frames.

The prediction, the rule and the folder are ``ssl_pose.pseudo_labelling.write_pseudo_labels``
with an ``ssl_pose.predictor.Predictor``; this command resolves the flags and prints.
"""
from __future__ import annotations

import os

from absl import app, flags, logging

from ssl_pose import cli, hardware

FLAGS = flags.FLAGS

def define_flags() -> None:
    """Defines the command's flags; run() calls it, so importing the module defines none."""
    if "single_threshold" in FLAGS:  # already defined in this process
        return
    from ssl_pose.postprocess.settings import PARSES, PostprocessSettings
    from ssl_pose.pseudo_labelling import RULES, ConfidenceRule

    flags.DEFINE_string("checkpoint", None, "Supervised model: run directory or checkpoint prefix.")
    flags.DEFINE_string("output", None, "Pseudo-label folder to write.")
    flags.DEFINE_bool("overwrite", False, "Replace an existing pseudo-label folder at --output.")
    from ssl_pose import config

    flags.DEFINE_enum("dataset", None, list(config.DATASETS), "Dataset of the unlabelled "
                      "frames (default: the --checkpoint run's, from its settings.json; else "
                      "endovis).")
    flags.DEFINE_string("data_root", None, "Dataset root (data/README.md); default: the synthetic "
                        "stand-in of --profile.")
    flags.DEFINE_string("endovis_labels", None, "EndoVis label folder, if not under --data_root.")
    flags.DEFINE_string("profile", "quick", "Synthetic stand-in profile used without --data_root.")
    flags.DEFINE_integer("input_height", None, "Network input height (default: the run's).")
    flags.DEFINE_integer("input_width", None, "Network input width (default: the run's).")
    flags.DEFINE_integer("batch_size", 8, "Frames per network batch.")
    flags.DEFINE_enum("rule", ConfidenceRule.rule, list(RULES), "Confidence rule.")
    flags.DEFINE_enum("parse", PostprocessSettings.parse, list(PARSES), "Parse that counts the "
                      "instruments of an EndoVis prediction (evaluate's --parse).")
    # The TV thresholds are stated at the dataset's paper size (EndoVis 256 x 320, RMIT 288 x 384).
    flags.DEFINE_float("multi_threshold", ConfidenceRule.multi_threshold, "TV threshold of "
                       "multi-instrument frames at the paper size (the 'original' rule: its "
                       "TV > threshold branch).")
    flags.DEFINE_float("single_threshold", ConfidenceRule.single_threshold, "TV threshold "
                       "of single-instrument frames at the paper size (paper rule).")
    flags.DEFINE_float("band_low", ConfidenceRule.band[0], "'original' rule: lower end of "
                       "its TV band at the paper size.")
    flags.DEFINE_float("band_high", ConfidenceRule.band[1], "'original' rule: upper end of "
                       "its TV band at the paper size.")


def _check_flags():
    if not FLAGS.checkpoint:
        raise app.UsageError("--checkpoint is required (a training run directory)")
    if not FLAGS.output:
        raise app.UsageError("--output is required (the pseudo-label folder to write)")
    from ssl_pose.data import pseudo_labels
    from ssl_pose.pseudo_labelling import check_output_folder

    index = os.path.join(FLAGS.output, pseudo_labels.INDEX_NAME)
    if os.path.exists(index) and not FLAGS.overwrite:
        raise app.UsageError(f"{index} exists; pass --overwrite to replace that folder")
    try:
        check_output_folder(FLAGS.output)
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    if (FLAGS.input_height is None) != (FLAGS.input_width is None):
        raise app.UsageError("give both --input_height and --input_width, or neither")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    _check_flags()
    logging.set_verbosity(logging.WARNING)
    from ssl_pose import config, confidence, evaluation
    from ssl_pose.data import pipeline, sources
    from ssl_pose.postprocess import PostprocessSettings
    from ssl_pose.predictor import Predictor
    from ssl_pose.pseudo_labelling import (ConfidenceRule, NoConfidentFrames, distribution,
                                          write_pseudo_labels)
    from ssl_pose.run_dir import run_dataset
    from ssl_pose.training.progress import Progress

    try:
        spec = config.get_spec(run_dataset(FLAGS.checkpoint, FLAGS.dataset, config.ENDOVIS))
        rule = ConfidenceRule(FLAGS.rule, FLAGS.multi_threshold, FLAGS.single_threshold,
                              (FLAGS.band_low, FLAGS.band_high), confidence.paper_output_size(spec))
        size = ((FLAGS.input_height, FLAGS.input_width) if FLAGS.input_height is not None
                else None)
        settings = evaluation.EvalSettings(postprocess=PostprocessSettings(parse=FLAGS.parse))
        predictor = Predictor.from_run_dir(FLAGS.checkpoint, spec, size, settings,
                                           FLAGS.batch_size)
        source = sources.resolve_source(spec.name, FLAGS.data_root, FLAGS.endovis_labels,
                                        FLAGS.profile)
        if source.root is None:
            raise ValueError("pseudo-labelling needs the frames: give --data_root "
                             "(data/README.md)")
        records, _ = sources.load_split(source, "train")
        unlabelled = [r for r in records if not r.labelled]
        if not unlabelled:
            raise ValueError(f"{source.description} has no unlabelled training frames")
        size = predictor.input_size
        table = pipeline.make_frame_table(unlabelled, spec, size, "unlabelled training frames")
    except (ValueError, FileNotFoundError) as e:
        raise app.UsageError(str(e)) from None
    scaled = rule.scaled(size)
    print(f"pseudo-labelling {len(table)} unlabelled {spec.name} training frames from "
          f"{source.description} with {predictor.checkpoint} at {size[0]}x{size[1]}; rule "
          f"'{rule.rule}', parse '{FLAGS.parse}', "
          f"thresholds at this size: multi {scaled.multi_threshold:.1f}, single "
          f"{scaled.single_threshold:.1f}, band {scaled.band[0]:.1f}..{scaled.band[1]:.1f}")
    progress = Progress(len(table), log_every=max(len(table) // 10, 1))
    done = [0]

    def on_batch(frames, kept):
        done[0] += frames
        progress.update(done[0], {"kept": kept})

    try:
        result = write_pseudo_labels(predictor, table, rule, FLAGS.output, source, on_batch)
    except NoConfidentFrames as e:
        raise app.UsageError(str(e)) from None
    finally:
        progress.close()
    kept, all_tv = result.kept, result.tv
    print(f"kept {len(kept)} of {len(all_tv)} frames ({100 * len(kept) / len(all_tv):.1f}%)")
    print(f"TV of all frames:  {distribution(all_tv)}")
    print(f"TV of kept frames: {distribution([k.tv for k in kept])}")
    print(f"wrote {result.index}")
    return 0


def run():
    define_flags()
    cli.run(main, setup=hardware.assume_frozen_weights)


if __name__ == "__main__":
    run()

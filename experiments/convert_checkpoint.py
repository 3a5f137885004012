"""Converts a TF1 checkpoint of the original implementation into an ssl-pose model directory.

  python -m experiments.convert_checkpoint --original=PATH --output=DIR
      [--dataset=endovis|rmit] [--base_features=N] [--depth=N] [--num_outputs=N] [--ema]

--original is a checkpoint prefix written by the original repo's tf.train.Saver
(e.g. .../model.ckpt-50000) or a directory holding one (its latest). Variable names are those
of docs/method.md section 3, with or without the "dau-net/" scope; optimizer state is ignored.
--ema loads the ExponentialMovingAverage copies (the teacher of a mean-teacher run) instead.

--base_features, --depth and --num_outputs default to what the checkpoint's shapes say;
given, they must match it. The dataset is the one whose number of maps the checkpoint's output
has (EndoVis 9, RMIT 4; ssl_pose.config); --dataset, if given, must agree, and is needed only
for another number (a network of a joint subset). It is recorded in conversion.json, where
evaluate / predict / export take it from, and sets the dropout rate recorded for fine-tuning
(the paper's: 0.1 EndoVis, 0.3 RMIT); the activation is the paper's RLReLU.

Writes to DIR, a new or empty folder: a tf.train.Checkpoint(model=...) (ckpt-1),
model_config.json (the build_dau_net arguments, so train / evaluate / export can rebuild the
network from DIR alone) and conversion.json (source, what was loaded and ignored). Any other
DIR is refused before the checkpoint is read, so a conversion never replaces a file: one this
command wrote before (its conversion.json; convert again into a new folder) as much as one it
did not (e.g. DIR being the TF1 checkpoint's own folder). See README.md.
"""
from __future__ import annotations

import os

import tensorflow as tf
from absl import app, flags, logging

from ssl_pose import cli, config as ssl_config
from ssl_pose.jsonfile import write_json
from ssl_pose.model import build_dau_net, load_original_checkpoint
from ssl_pose.run_dir import CONVERSION_FILE, MODEL_CONFIG_FILE, save_model_config
from ssl_pose.run_lock import nearest_existing
from ssl_pose.model.original_checkpoint import infer_original_config, open_original_checkpoint


def check_output(output_dir: str) -> None:
    """ValueError naming ``output_dir`` unless ``convert`` may write it: absent or an empty
    folder, and not under a file. A non-empty folder is refused whoever wrote it: a
    conversion never replaces files, its own earlier output (with conversion.json) included."""
    target = os.path.abspath(output_dir)
    existing = nearest_existing(target)
    if not os.path.isdir(existing):
        where = "is a file" if existing == target else f"lies under {existing!r}, a file"
        raise ValueError(f"--output {output_dir!r} {where}, not a folder: expected a new or "
                         "empty directory (see README.md)")
    if existing == target and os.listdir(target):
        if os.path.isfile(os.path.join(target, CONVERSION_FILE)):
            raise ValueError(f"--output {output_dir!r} already holds a model converted before "
                             f"({CONVERSION_FILE}); a conversion never replaces one: choose a "
                             "new --output directory (see README.md)")
        raise ValueError(f"--output {output_dir!r} exists and is not empty, and is not a folder "
                         f"this command wrote (no {CONVERSION_FILE}); nothing in it is "
                         "replaced: choose a new or empty --output directory (see README.md)")


def dataset_of_outputs(num_outputs: int, dataset: str | None, original: str) -> str:
    """The dataset of a network of ``original`` with ``num_outputs`` output maps: the one
    with that many maps (``DatasetSpec.num_maps``: EndoVis 9, RMIT 4), else ``dataset``.
    ``dataset`` is None or a known name. ValueError naming ``original`` when ``dataset``
    contradicts the map count, or when no dataset has that many maps and ``dataset`` is None."""
    counts = ", ".join(f"{name} {spec.num_maps}" for name, spec in ssl_config.SPECS.items())
    matching = [name for name, spec in ssl_config.SPECS.items() if spec.num_maps == num_outputs]
    if not matching:
        if dataset is None:
            raise ValueError(f"{original!r} has {num_outputs} output maps, no dataset's number "
                             f"({counts}): give --dataset, the dataset whose joint subset it "
                             "predicts (see README.md)")
        return dataset
    (inferred,) = matching
    if dataset is not None and dataset != inferred:
        raise ValueError(f"--dataset={dataset} but {original!r} has {num_outputs} output maps, "
                         f"{inferred}'s number ({counts}): omit --dataset or give {inferred} "
                         "(see README.md)")
    return inferred


def convert(original: str, output_dir: str, dataset: str | None = None,
            base_features: int | None = None, depth: int | None = None,
            num_outputs: int | None = None, use_ema: bool = False) -> str:
    """Converts ``original`` into the model directory ``output_dir``; returns the new prefix.

    ``dataset`` (recorded in conversion.json, its dropout rate in model_config.json) defaults
    to the one the checkpoint's number of output maps says (``dataset_of_outputs``). Raises
    ValueError (unknown dataset or one the map count contradicts, missing / unreadable
    checkpoint, ``output_dir`` not a new or empty folder: ``check_output``) before any model
    is built or file written, and CheckpointMismatchError listing every tensor that does not
    fit.
    """
    if dataset is not None:
        ssl_config.get_spec(dataset)
    check_output(output_dir)
    open_original_checkpoint(original)
    inferred = infer_original_config(original)
    dataset = dataset_of_outputs(inferred["num_outputs"], dataset, original)
    spec = ssl_config.get_spec(dataset)
    model_config = {
        "base_features": base_features if base_features is not None else inferred["base_features"],
        "depth": depth if depth is not None else inferred["depth"],
        "num_outputs": num_outputs if num_outputs is not None else inferred["num_outputs"],
        "dropout": spec.dropout,
        "activation": "rlrelu",
    }
    if inferred["num_outputs"] != spec.num_maps:
        logging.warning("%d output maps, but %s has %d channels (%s then limbs)",
                        inferred["num_outputs"], dataset, spec.num_maps, spec.joint_names)
    model = build_dau_net(**model_config)
    report = load_original_checkpoint(model, original, use_ema=use_ema)
    logging.info("%s", report.summary())

    save_model_config(output_dir, model_config)
    prefix = tf.train.Checkpoint(model=model).save(os.path.join(output_dir, "ckpt"))
    write_json(os.path.join(output_dir, CONVERSION_FILE),
               {"original": os.path.abspath(original), "use_ema": use_ema, "dataset": dataset,
                "checkpoint": os.path.basename(prefix), "loaded": report.loaded,
                "ignored": {k: list(v) for k, v in report.ignored.items()}}, sort_keys=True)
    return prefix


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> None:
    """Defines this command's flags in ``flag_values`` (the global FLAGS when run as a command)."""
    fv = {"flag_values": flag_values}
    flags.DEFINE_string("original", None, "Original TF1 checkpoint prefix or directory.", **fv)
    flags.DEFINE_string("output", None, "Model directory to write (new or empty).", **fv)
    flags.DEFINE_enum("dataset", None, list(ssl_config.DATASETS),
                      "Dataset of the network, recorded in conversion.json, its dropout rate in "
                      "model_config.json (default: the one with the checkpoint's number of "
                      "output maps, EndoVis 9, RMIT 4).", **fv)
    flags.DEFINE_integer("base_features", None, "Base features (default: from the checkpoint).",
                         lower_bound=1, **fv)
    flags.DEFINE_integer("depth", None, "Resolution levels (default: from the checkpoint).",
                         lower_bound=2, **fv)
    flags.DEFINE_integer("num_outputs", None, "Output maps (default: from the checkpoint).",
                         lower_bound=1, **fv)
    flags.DEFINE_bool("ema", False, "Load the ExponentialMovingAverage copies.", **fv)
    flags.mark_flags_as_required(["original", "output"], **fv)


def run(flag_values: flags.FlagValues) -> str:
    """Runs the conversion the parsed ``flag_values`` ask for; UsageError for bad input."""
    fv = flag_values
    try:
        prefix = convert(fv.original, fv.output, fv.dataset, fv.base_features, fv.depth,
                         fv.num_outputs, fv.ema)
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    print(f"wrote {prefix} and {os.path.join(fv.output, MODEL_CONFIG_FILE)}")
    return prefix


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    run(flags.FLAGS)


if __name__ == "__main__":
    define_flags()
    cli.run(main)

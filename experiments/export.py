"""Exports a trained DAU-Net as a SavedModel that takes raw uint8 frames.

  python -m experiments.export --checkpoint=DIR_OR_PREFIX --output=DIR
      [--input_height=H --input_width=W] [--dataset=endovis|rmit]

--checkpoint is a model directory (its latest checkpoint; model_config.json beside it, as
written by training or experiments.convert_checkpoint) or one checkpoint prefix in such a
directory (ssl_pose.run_dir). The dataset and the network input size are the run's own, from
its settings.json (for best/ and averaged/, the run's above them): a model trained at 128 x 160
is exported at 128 x 160. --dataset, if given, must agree. A converted original checkpoint has
no settings.json: then the dataset its conversion.json records (else --dataset, default
endovis) gives the paper's input size (EndoVis 256 x 320, RMIT 288 x 384). --input_height /
--input_width override the size; both sides must be multiples of 2**(depth-1).

The "serving_default" signature takes `frames`: uint8 RGB, [H, W, 3] or [B, H, W, 3], any H, W.
It makes the network inputs as training and the predict command do
(ssl_pose.data.images.network_input: bilinear resize with half-pixel centres to the input size,
rounded to 8 bits, then (v - 127.5) / 127.5 in [-1, 1]), runs the network in inference mode and
returns
  maps:            float32 [B, input_height, input_width, C]  raw output maps (joints, limbs)
  total_variation: float32 [B]                                TV confidence of each frame
Map coordinates are input-resolution pixels (ssl_pose.coords.input_to_frame maps them back).
DIR/assets.extra/export_config.json records the input size, model config, dataset channel
names, source checkpoint and where the input size came from. See README.md.
"""
from __future__ import annotations

import os

import tensorflow as tf
from absl import app, flags

from ssl_pose import cli, config as ssl_config
from ssl_pose.confidence import total_variation
from ssl_pose.data.images import network_input
from ssl_pose.jsonfile import write_json
from ssl_pose.model import check_input_size
from ssl_pose.run_dir import (load_model, load_model_config, model_depth, model_dir_of,
                              recorded_run, resolve_checkpoint, run_dataset)

EXPORT_CONFIG = os.path.join("assets.extra", "export_config.json")


class FrameServer(tf.Module):
    """uint8 frames -> {"maps", "total_variation"} of ``model`` at ``input_size`` (module doc)."""

    def __init__(self, model, input_size: tuple[int, int]):
        super().__init__(name="frame_server")
        self.model = model
        self.input_size = tuple(int(v) for v in input_size)

    @tf.function(input_signature=[tf.TensorSpec(shape=None, dtype=tf.uint8, name="frames")])
    def serve(self, frames):
        shape = tf.shape(frames)
        rank = tf.size(shape)
        valid = tf.logical_and(tf.logical_or(tf.equal(rank, 3), tf.equal(rank, 4)),
                               tf.equal(shape[-1], 3))
        check = tf.debugging.Assert(
            valid, ["frames must be uint8 [H, W, 3] or [B, H, W, 3]; got shape", shape])
        with tf.control_dependencies([check]):
            batch = tf.reshape(frames, tf.concat([[-1], shape[-3:]], axis=0))
        batch = tf.ensure_shape(batch, [None, None, None, 3])
        maps = tf.cast(self.model(network_input(batch, self.input_size), training=False),
                       tf.float32)
        return {"maps": maps, "total_variation": total_variation(maps)}


def export(checkpoint: str, output_dir: str, input_size: tuple[int, int] | None = None,
           dataset: str | None = None) -> str:
    """Writes the SavedModel of ``checkpoint`` (directory or prefix) to ``output_dir``.

    ``input_size`` is (height, width) of the network input; default the size the run trained
    at, or, without a settings.json, the paper's for ``dataset``. ``dataset`` defaults to the
    run's (module doc). Raises ValueError (unknown dataset or one the run was not trained on,
    missing / unsuitable checkpoint or config, input size not divisible by 2**(depth-1),
    non-empty ``output_dir``) before building the model. Returns what it wrote to
    ``export_config.json``.
    """
    if os.path.isdir(output_dir) and os.listdir(output_dir):
        raise ValueError(f"--output {output_dir!r} exists and is not empty; choose a new "
                         "directory (see README.md)")
    prefix = resolve_checkpoint(checkpoint)
    run = recorded_run(checkpoint)
    spec = ssl_config.get_spec(run_dataset(checkpoint, dataset, ssl_config.ENDOVIS))
    if run is not None and run.joints:
        spec = ssl_config.with_joints(spec, run.joints)
    if input_size is not None:
        (height, width), size_source = input_size, "--input_height / --input_width"
    elif run is not None:
        (height, width), size_source = run.input_size, f"trained size ({run.directory})"
    else:
        (height, width), size_source = spec.input_size, f"paper size of {spec.name}"
    model_config = load_model_config(model_dir_of(checkpoint))
    check_input_size(height, width, model_depth(checkpoint))

    model, _ = load_model(prefix)
    server = FrameServer(model, (height, width))
    tf.saved_model.save(server, output_dir,
                        signatures={"serving_default": server.serve.get_concrete_function()})
    channels = (list(spec.joint_names) + [f"{spec.joint_names[a]}-{spec.joint_names[b]}"
                                          for a, b in spec.limbs])
    metadata = {
        "input_size": [height, width],
        "model_config": model_config,
        "checkpoint": os.path.abspath(prefix),
        "dataset": spec.name,
        "input_size_source": size_source,
        "channels": channels if len(channels) == model.output_shape[-1] else None,
        "normalisation": "(v - 127.5) / 127.5 after bilinear resize rounded to 8 bits",
    }
    path = os.path.join(output_dir, EXPORT_CONFIG)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_json(path, metadata, sort_keys=True)
    return metadata


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> None:
    """Defines this command's flags in ``flag_values`` (the global FLAGS when run as a command)."""
    fv = {"flag_values": flag_values}
    flags.DEFINE_string("checkpoint", None, "Model directory or checkpoint prefix.", **fv)
    flags.DEFINE_string("output", None, "SavedModel directory to write (new or empty).", **fv)
    flags.DEFINE_integer("input_height", None, "Network input height (default: the run's "
                         "trained size; without settings.json, --dataset's paper size).",
                         lower_bound=1, **fv)
    flags.DEFINE_integer("input_width", None, "Network input width (default: as "
                         "--input_height).", lower_bound=1, **fv)
    flags.DEFINE_enum("dataset", None, list(ssl_config.DATASETS),
                      "Dataset of the model, for the channel names (default: the run's, from "
                      "its settings.json, or a converted original checkpoint's, from its "
                      "conversion.json; else endovis).", **fv)
    flags.mark_flags_as_required(["checkpoint", "output"], **fv)


def run(flag_values: flags.FlagValues) -> str:
    """Runs the export the parsed ``flag_values`` ask for; UsageError for bad input."""
    fv = flag_values
    if (fv.input_height is None) != (fv.input_width is None):
        raise app.UsageError("give both --input_height and --input_width, or neither "
                             "(see README.md)")
    size = None if fv.input_height is None else (fv.input_height, fv.input_width)
    try:
        written = export(fv.checkpoint, fv.output, size, fv.dataset)
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    height, width = written["input_size"]
    print(f"wrote SavedModel to {fv.output}: {written['dataset']}, input {height} x {width} "
          f"({written['input_size_source']})")
    return fv.output


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    run(flags.FLAGS)


if __name__ == "__main__":
    define_flags()
    cli.run(main)

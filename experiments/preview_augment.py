"""Write a PNG grid of augmented training samples with their targets overlaid.

    python -m experiments.preview_augment --dataset=endovis [--data_root=DIR] \
        [--output=results/augment_preview.png] [--ops=all] [--samples=3]

For each of --samples labelled frames: the frame as the network sees it (after resize), then the
same frame after each geometric and photometric op (and random swapping with another frame) with its
target maps blended on top in the joint colours of the paper's Fig. 7, connection maps in white.
Check that the maps stay on the instrument after every op. Without --data_root the synthetic
stand-in (--profile) is used.
"""
from __future__ import annotations

import os

from absl import app, flags

from ssl_pose import cli

FLAGS = flags.FLAGS


def define_flags():
    from ssl_pose import config

    flags.DEFINE_enum("dataset", config.ENDOVIS, list(config.DATASETS), "Dataset.")
    flags.DEFINE_string("data_root", None, "Dataset root; default: the synthetic stand-in.")
    flags.DEFINE_string("profile", "quick", "Synthetic profile used without --data_root.")
    flags.DEFINE_string("output", os.path.join("results", "augment_preview.png"), "PNG to write.")
    flags.DEFINE_list("ops", ["all"], "Ops to show (names of ssl_pose.data.augment.OPS plus "
                      "random_swap), or 'all'.")
    flags.DEFINE_integer("samples", 3, "Number of frames (rows).")
    flags.DEFINE_integer("seed", 0, "Seed of the random op parameters.")


def preview_grid(spec, table, ops, samples, seed, input_size, columns=5, synthetic=False):
    """uint8 RGB grid, maps overlaid: per frame 'input' then each op, ``columns`` per row;
    each caption starts with SYNTHETIC when ``synthetic`` (frames of the stand-in)."""
    import tensorflow as tf

    from ssl_pose import viz
    from ssl_pose.data import augment, targets

    def load(row):
        kp = tf.constant(table.keypoints[row])
        return {"image": table.load_image(tf.constant(table.paths[row])),
                "maps": targets.render_targets(kp, spec, input_size), "keypoints": kp}

    tiles, captions = [], []
    for r in range(min(samples, len(table))):
        sample = load(r)
        partner = load((r + 1) % len(table))
        for k, op in enumerate(["input"] + ops):
            s = tf.constant([seed, r * 100 + k], tf.int64)
            if op == "input":
                out = sample
            elif op == augment.policies.RANDOM_SWAP:
                out = augment.random_swap(sample, partner, s)
            else:
                out = augment.OPS[op](sample, s)
            rgb = viz.to_uint8_rgb(out["image"].numpy())
            tiles.append(viz.overlay_maps(rgb, out["maps"].numpy(), spec))
            captions.append(f"{'SYNTHETIC ' if synthetic else ''}frame {r + 1}: {op}")
    return viz.contact_sheet(tiles, columns=min(columns, len(tiles)), captions=captions,
                             tile_width=max(input_size[1], 240))


def main(argv):
    del argv
    import cv2

    from ssl_pose import config
    from ssl_pose.data import augment, pipeline, sources

    spec = config.get_spec(FLAGS.dataset)
    known = [op for op in augment.OPS if op != "none"] + [augment.policies.RANDOM_SWAP]
    if spec.name == config.RMIT:
        known.remove(augment.policies.RANDOM_SWAP)
    ops = known if FLAGS.ops == ["all"] else FLAGS.ops
    unknown = [op for op in ops if op not in known]
    if unknown:
        raise app.UsageError(f"unknown ops {unknown}; expected some of {known}")
    if FLAGS.samples < 1:
        raise app.UsageError(f"--samples={FLAGS.samples}: expected >= 1")
    if not FLAGS.output.lower().endswith(".png"):
        raise app.UsageError(f"--output={FLAGS.output}: expected a .png file name")
    source = sources.resolve_source(FLAGS.dataset, FLAGS.data_root, profile=FLAGS.profile)
    records, _ = sources.load_split(source, "train")
    labelled = [r for r in records if r.labelled and r.num_instruments]
    # Prefer frames with two instruments first: they show random swapping best.
    labelled.sort(key=lambda r: -r.num_instruments)
    table = pipeline.make_frame_table(labelled[: FLAGS.samples + 1], spec, spec.input_size)
    grid = preview_grid(spec, table, ops, FLAGS.samples, FLAGS.seed, spec.input_size,
                        synthetic=source.synthetic)
    os.makedirs(os.path.dirname(os.path.abspath(FLAGS.output)), exist_ok=True)
    if not cv2.imwrite(FLAGS.output, grid[..., ::-1]):
        raise OSError(f"could not write {FLAGS.output} (a writable folder is needed)")
    print(f"wrote {FLAGS.output} ({len(ops)} ops x {min(FLAGS.samples, len(table))} frames, "
          f"{source.description})")


if __name__ == "__main__":
    define_flags()
    cli.run(main)

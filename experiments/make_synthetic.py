"""Writes the synthetic stand-in of EndoVis or RMIT and a contact sheet of labelled frames.

    python -m experiments.make_synthetic --dataset=endovis --output=data/synthetic/endovis-quick \
        [--profile=quick] [--seed=0] [--contact_sheet=PATH]

The data are written in the real datasets' layouts (data/README.md), so every loader and
command reads them like the real ones; profiles: smoke (a few frames per sequence), quick
(CPU training runs), paper (the real frame counts of Table 1). Prints the labelled / total
frames per sequence (read back through the dataset loaders) and the time taken, and saves a
contact sheet (default <output>/contact_sheet.png) of sample labelled frames with their
keypoints drawn (Fig. 7 colours). --output must be new, empty, or a previous synthetic output
holding only what was written for it (its marker file lists those files), which is replaced;
anything else is refused before work starts, so the command never deletes or overwrites a file
it did not write. A --contact_sheet outside --output must be a new .png file.
"""
from __future__ import annotations

import os
import time

import cv2
import numpy as np
from absl import app, flags

from ssl_pose import cli, config, viz
from ssl_pose.data import layout
from ssl_pose.data.synthetic import PROFILES, check_replaceable, generate_atomically
from ssl_pose.data.synthetic.writer import add_to_marker
from ssl_pose.run_lock import nearest_existing

FLAGS = flags.FLAGS


def define_flags():
    """Defines the command's flags (only when run as a program, so importing this module for
    its functions never clashes with another command's flags)."""
    flags.DEFINE_enum("dataset", None, list(config.DATASETS), "Which dataset to synthesise.")
    flags.DEFINE_string("output", None, "Folder to write (the dataset root).")
    flags.DEFINE_enum("profile", "quick", list(PROFILES),
                      "Size profile (ssl_pose/data/synthetic/profiles.py).")
    flags.DEFINE_integer("seed", 0, "Seed; the same seed gives identical data.")
    flags.DEFINE_string("contact_sheet", None,
                        "Contact sheet PNG (default <output>/contact_sheet.png).")
    flags.DEFINE_integer("workers", None, "Rendering processes (default 2; 1 for tiny profiles).")
    flags.mark_flags_as_required(["dataset", "output"])


def check_output(path: str) -> None:
    """Raises ValueError (naming ``--output``) unless the generator may write ``path``: a new
    or empty folder, or a previous synthetic output holding only what was written for it
    (``ssl_pose.data.synthetic.check_replaceable``)."""
    check_replaceable(path, name=f"--output={path}")


def check_contact_sheet(path: str, output: str) -> None:
    """Raises ValueError (naming ``--contact_sheet``) unless the sheet may be written at
    ``path``: a ``.png`` file name whose folders are folders or can be made, and either inside
    ``output`` (new, or replaced with it) or not an existing file, which this command did not
    write."""
    name = f"--contact_sheet={path}"
    if not path.lower().endswith(".png"):
        raise ValueError(f"{name}: expected a .png file name")
    path = os.path.abspath(path)
    parent = nearest_existing(os.path.dirname(path))
    if not os.path.isdir(parent):
        raise ValueError(f"{name}: {parent} is a file, so the sheet's folder cannot be made")
    if os.path.exists(path) and not path.startswith(output + os.sep):
        raise ValueError(f"{name} exists and was not written for --output; remove it or give "
                         "another path (the command never overwrites a file it did not write)")


def load_records(dataset: str, root: str):
    """(train records, test records) read back through the dataset loaders, with summaries."""
    if dataset == config.ENDOVIS:
        from ssl_pose.data.endovis import load_endovis_split

        labels = layout.endovis_labels_dir(root)
        return [load_endovis_split(labels, s, root=root) for s in ("train", "test")]
    from ssl_pose.data.rmit import load_rmit_split

    return [load_rmit_split(root, s) for s in ("train", "test")]


def sample_records(dataset: str, splits) -> list:
    """Labelled frames for the sheet: for EndoVis one per training and test sequence (the
    unseen-geometry test 5-6 included) plus the two-instrument frames of train1 and test1 with
    the closest tools (crossing); for RMIT three per sequence and split."""
    picks = []
    for records, _ in splits:
        by_seq: dict[int, list] = {}
        for r in records:
            if r.labelled:
                by_seq.setdefault(r.sequence, []).append(r)
        for seq, rs in sorted(by_seq.items()):
            count = 1 if dataset == config.ENDOVIS else 2
            picks += [rs[int(i)] for i in np.linspace(0, len(rs) - 1, count + 2)[1:-1]]
            two = [r for r in rs if r.num_instruments == 2]
            if dataset == config.ENDOVIS and seq == 1 and two:
                closest = min(two, key=_tool_gap)
                if all(closest is not p for p in picks):
                    picks.append(closest)
    return picks


def _tool_gap(record) -> float:
    """Distance between the two instruments' heads (NaN-safe), small for crossing tools."""
    head = config.ENDOVIS_SPEC.joint_index("Head")
    a, b = record.keypoints[0, head], record.keypoints[1, head]
    gap = float(np.hypot(*(a - b)))
    return gap if np.isfinite(gap) else 1e9


def make_contact_sheet(dataset: str, records, path: str) -> None:
    """Draws the records' keypoints on their frames and saves a 3-column sheet at ``path``."""
    spec = config.get_spec(dataset)
    images, captions = [], []
    for r in records:
        image = cv2.imread(r.image_path, cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"frame {r.image_path} could not be read")
        images.append(viz.draw_skeleton(image, r.keypoints, spec, bgr=True))
        captions.append(f"SYNTHETIC {r.split}{r.sequence} frame {r.frame_index}")
    sheet = viz.contact_sheet(images, columns=3, captions=captions, tile_width=480)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not cv2.imwrite(path, sheet):
        raise OSError(f"could not write the contact sheet {path}")


def main(argv):
    del argv
    output = os.path.abspath(FLAGS.output)
    sheet = FLAGS.contact_sheet or os.path.join(output, "contact_sheet.png")
    try:
        check_output(output)
        check_contact_sheet(sheet, output)
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    started = time.monotonic()
    generate_atomically(FLAGS.dataset, output, FLAGS.profile, FLAGS.seed, workers=FLAGS.workers)
    elapsed = time.monotonic() - started
    splits = load_records(FLAGS.dataset, output)
    print(f"synthetic {FLAGS.dataset}, profile {FLAGS.profile}, seed {FLAGS.seed}: {output}")
    for split, (records, _) in zip(("train", "test"), splits):
        counts: dict[int, list[int]] = {}
        for r in records:
            c = counts.setdefault(r.sequence, [0, 0])
            c[0] += int(r.labelled)
            c[1] += 1
        cells = ", ".join(f"seq{s} {c[0]}/{c[1]}" for s, c in sorted(counts.items()))
        print(f"  {split} (labelled/total): {cells}")
    print(f"  generated in {elapsed:.1f} s")
    make_contact_sheet(FLAGS.dataset, sample_records(FLAGS.dataset, splits), sheet)
    if os.path.abspath(sheet).startswith(output + os.sep):
        add_to_marker(output, sheet)  # written for the output, so replacing it may remove it
    print(f"  contact sheet: {sheet}")


if __name__ == "__main__":
    define_flags()
    cli.run(main)

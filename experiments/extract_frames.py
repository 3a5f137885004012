"""Extracts numbered frames from the EndoVis'15 challenge videos, matching the pose-label entries.

Frame k of a video (1-based, in decoding order) is written as a PNG named like the k-th entry of
the label JSON: train ``img_000001_raw.png``, test ``img_0001.png`` (ssl_pose/data/layout.py).

One video:

  python -m experiments.extract_frames --video=PATH --output=DIR --split=train [--first=1]

  writes DIR/<name of frame first>, DIR/<name of frame first+1>, ...

The whole challenge download (see data/README.md):

  python -m experiments.extract_frames --endovis_videos=DIR --split=train --output=ROOT
      [--video_glob=Video.avi] [--endovis_labels=LABELS] [--overwrite]

  DIR is the download's folder holding Dataset1/, Dataset2/, ... (Tracking_Robotic_Training/
  Training for train, Tracking_Robotic_Testing for test); each DatasetN/ must hold exactly one
  file matching --video_glob (default Video.avi). Frames of DatasetN go to
  ROOT/<split dir>/DatasetN/Raw/, the layout the EndoVis loader expects. With --endovis_labels
  the frame count of every sequence is checked against its label file's entries.

An output folder that already holds frame images is left alone unless --overwrite is given, in
which case those frames are deleted first.

Each video's frames written are reported against the frame count its container announces
(OpenCV's ``CAP_PROP_FRAME_COUNT``). When they differ (a truncated or damaged file: the decoder
stops early) the command stops with exit status 1 after that video, keeping the frames it
wrote, unless --allow_partial accepts such a video with a warning.
"""
from __future__ import annotations

import fnmatch
import glob
import json
import os
import sys

import cv2
from absl import app, flags, logging

from ssl_pose import cli, config
from ssl_pose.data import layout

FLAGS = flags.FLAGS


def define_flags():
    """Defines the flags (only when run as a program, so that importing this module for its
    functions never clashes with the flags of other entry points)."""
    flags.DEFINE_string("video", None, "One video file to extract.")
    flags.DEFINE_string(
        "endovis_videos", None,
        "Folder holding the challenge download's Dataset1/, Dataset2/, ... of one split.")
    flags.DEFINE_string(
        "output", None, "Frame folder (--video) or EndoVis root (--endovis_videos).")
    flags.DEFINE_enum("split", None, ["train", "test"], "Split, which fixes the frame names.")
    flags.DEFINE_integer("first", 1, "Frame number given to the first video frame (--video only).")
    flags.DEFINE_string("video_glob", "Video.avi", "Video file name pattern inside each DatasetN/.")
    flags.DEFINE_string(
        "endovis_labels", None,
        "Optional label folder to check frame counts against (--endovis_videos).")
    flags.DEFINE_bool("overwrite", False, "Delete and replace frames already in the output folder.")
    flags.DEFINE_bool("allow_partial", False, "Accept a video that decodes to a frame count other "
                      "than its container announces (e.g. a truncated file), with a warning.")


SPLIT_SEQUENCES = {"train": config.ENDOVIS_SPEC.train_sequences,
                   "test": config.ENDOVIS_SPEC.test_sequences}
README_HINT = "see data/README.md"
# Frame names of a split, as a glob: the same digits layout.endovis_frame_name writes.
FRAME_GLOBS = {"train": "img_" + "[0-9]" * 6 + "_raw.png", "test": "img_" + "[0-9]" * 4 + ".png"}


def existing_frames(output_dir: str, split: str) -> list[str]:
    """Frame images of ``split``'s naming already in ``output_dir`` (sorted paths)."""
    return sorted(glob.glob(os.path.join(glob.escape(output_dir), FRAME_GLOBS[split])))


def find_endovis_videos(videos_dir: str, split: str, video_glob: str) -> dict[int, str]:
    """``{sequence: video path}`` for every ``DatasetN/`` of ``split`` found in ``videos_dir``.

    Raises FileNotFoundError when no DatasetN/ folder is there, and when a DatasetN/ holds no
    file (or more than one) matching ``video_glob``.
    """
    found = {}
    for sequence in SPLIT_SEQUENCES[split]:
        folder = os.path.join(videos_dir, f"Dataset{sequence}")
        if not os.path.isdir(folder):
            continue
        matches = sorted(n for n in os.listdir(folder) if fnmatch.fnmatch(n, video_glob))
        if len(matches) != 1:
            raise FileNotFoundError(
                f"{folder} holds {len(matches)} files matching --video_glob={video_glob!r} "
                f"({matches}); expected exactly one video ({README_HINT})"
            )
        found[sequence] = os.path.join(folder, matches[0])
    if not found:
        names = ", ".join(f"Dataset{s}/" for s in SPLIT_SEQUENCES[split])
        raise FileNotFoundError(
            f"no {names} folder in {videos_dir}; expected the {split} folder of the EndoVis'15 "
            f"download ({README_HINT})"
        )
    return found


def check_output(output_dir: str, split: str, overwrite: bool) -> None:
    """Refuses an output folder that holds frames (or deletes them when ``overwrite``)."""
    existing = existing_frames(output_dir, split)
    if existing and not overwrite:
        raise FileExistsError(
            f"{output_dir} already holds {len(existing)} frame images (e.g. "
            f"{os.path.basename(existing[0])}); pass --overwrite to replace them"
        )
    for path in existing:
        os.remove(path)


def open_video(video_path: str) -> cv2.VideoCapture:
    """An opened OpenCV capture of ``video_path``; FileNotFoundError / OSError when impossible."""
    if not os.path.isfile(video_path):
        raise FileNotFoundError(f"video {video_path} not found ({README_HINT})")
    capture = cv2.VideoCapture(video_path)
    if not capture.isOpened():
        raise OSError(
            f"OpenCV cannot open the video {video_path} (not a video, or a codec this OpenCV "
            f"build lacks; {README_HINT})"
        )
    return capture


class PartialVideoError(OSError):
    """A video decoded to another number of frames than its container announces."""


def extract_video(video_path: str, output_dir: str, split: str, first: int = 1,
                  label: str = "", allow_partial: bool = False) -> int:
    """Writes every frame of ``video_path`` to ``output_dir`` as PNG; returns the count.

    Frame k (1-based) becomes ``layout.endovis_frame_name(split, first + k - 1)``. Pixels are
    written as decoded (BGR, as OpenCV reads and writes them). A progress line goes to stderr,
    ending with the frames written against the count the container announces
    (``CAP_PROP_FRAME_COUNT``; 0 or less: unknown). Call ``check_output`` first: this function
    overwrites files of the same name.

    Raises:
      FileNotFoundError / OSError: the video is missing or OpenCV cannot open or decode it, or
        a frame cannot be written.
      PartialVideoError: the frames decoded are not the announced count (the frames written are
        kept); with ``allow_partial`` a warning is logged instead.
    """
    capture = open_video(video_path)
    os.makedirs(output_dir, exist_ok=True)
    expected = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    label = label or os.path.basename(video_path)
    count = 0
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            count += 1
            path = os.path.join(output_dir, layout.endovis_frame_name(split, first + count - 1))
            if not cv2.imwrite(path, frame):
                raise OSError(f"could not write {path}")
            if count % 25 == 0:
                sys.stderr.write(f"\r{label}: {count}/{expected if expected > 0 else '?'} frames")
                sys.stderr.flush()
    finally:
        capture.release()
    announced = f" (its container announces {expected})" if expected > 0 else ""
    sys.stderr.write(f"\r{label}: {count} frames written to {output_dir}{announced}\n")
    if count == 0:
        raise OSError(f"OpenCV opened {video_path} but decoded no frame ({README_HINT})")
    if expected > 0 and count != expected:
        check_frame_count(video_path, output_dir, count, expected, allow_partial)
    return count


def check_frame_count(video_path: str, output_dir: str, count: int, expected: int,
                      allow_partial: bool) -> None:
    """PartialVideoError for ``count`` frames decoded of ``expected`` announced, or with
    ``allow_partial`` a logged warning."""
    message = (f"{video_path} decoded to {count} frames but its container announces "
               f"{expected} (a truncated or damaged file?)")
    if allow_partial:
        logging.warning("%s; --allow_partial keeps the %d frames in %s", message, count,
                        output_dir)
        return
    raise PartialVideoError(f"{message}; the {count} frames written to {output_dir} are kept: "
                            "pass --overwrite --allow_partial to accept them, or replace the "
                            "video")


def label_entry_count(labels_dir: str, split: str, sequence: int) -> int:
    """Number of entries (frames) in one label file; UsageError naming the file when it is
    missing or not a JSON list."""
    path = layout.endovis_label_file(labels_dir, split, sequence)
    try:
        with open(path, encoding="utf-8") as f:
            entries = json.load(f)
    except OSError as e:
        raise app.UsageError(f"--endovis_labels={labels_dir}: cannot read {path} "
                             f"({e.strerror}); expected the EndoVis pose labels "
                             f"({README_HINT})") from None
    except ValueError as e:
        raise app.UsageError(f"--endovis_labels={labels_dir}: {path} is not JSON ({e})") from None
    if not isinstance(entries, list):
        raise app.UsageError(f"--endovis_labels={labels_dir}: {path} holds no list of frames")
    return len(entries)


def main(argv):
    del argv
    try:
        run()
    except OSError as e:  # missing or unreadable video or folder, or frames in the way
        sys.exit(f"error: {e}")


def run():
    """Extraction as the flags ask."""
    if (FLAGS.video is None) == (FLAGS.endovis_videos is None):
        raise app.UsageError("give exactly one of --video or --endovis_videos")
    if FLAGS.output is None or FLAGS.split is None:
        raise app.UsageError("--output and --split are required")
    if FLAGS.first < 1:
        raise app.UsageError(f"--first must be >= 1, got {FLAGS.first}")
    if FLAGS.video is not None:
        open_video(FLAGS.video).release()
        check_output(FLAGS.output, FLAGS.split, FLAGS.overwrite)
        extract_video(FLAGS.video, FLAGS.output, FLAGS.split, FLAGS.first,
                      allow_partial=FLAGS.allow_partial)
        return
    videos = find_endovis_videos(FLAGS.endovis_videos, FLAGS.split, FLAGS.video_glob)
    missing = [s for s in SPLIT_SEQUENCES[FLAGS.split] if s not in videos]
    if missing:
        logging.warning("no Dataset folder for %s sequence(s) %s in %s", FLAGS.split, missing,
                        FLAGS.endovis_videos)
    for video in videos.values():
        open_video(video).release()
    targets = {s: layout.endovis_frame_dir(FLAGS.output, FLAGS.split, s) for s in videos}
    for out in targets.values():
        check_output(out, FLAGS.split, FLAGS.overwrite)
    label_entries = {s: label_entry_count(FLAGS.endovis_labels, FLAGS.split, s)
                     for s in videos} if FLAGS.endovis_labels else {}
    for sequence, video in videos.items():
        count = extract_video(video, targets[sequence], FLAGS.split,
                              label=f"{FLAGS.split} Dataset{sequence}",
                              allow_partial=FLAGS.allow_partial)
        if FLAGS.endovis_labels:
            entries = label_entries[sequence]
            if entries != count:
                logging.warning("%s Dataset%d: %d frames extracted but the label file has %d "
                                "entries; frames and labels will not line up", FLAGS.split,
                                sequence, count, entries)


if __name__ == "__main__":
    define_flags()
    cli.run(main)

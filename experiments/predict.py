"""Pose estimation on your own video, frame folder or glob of frames.

    python -m experiments.predict --checkpoint=RUN --input=VIDEO_OR_FOLDER --output=DIR \
        [--dataset=endovis|rmit] [--batch_size=8] [--overlay_video=FILE.mp4] [--smooth=N] \
        [--resume | --overwrite]
    python -m experiments.predict --original_checkpoint=PREFIX [--original_ema] ...

Every frame is resized to the network's input size (the run's, or --input_height /
--input_width; the paper's for --original_checkpoint), predicted in batches, and its maps are
parsed as the dataset's evaluation parses them (--dataset: RMIT single instrument, EndoVis
multi-instrument; default the run's) into instruments in the frame's own pixels (the one pixel
mapping of ``ssl_pose.coords``). Decoding, inference and parsing run at once
(``ssl_pose.video_prediction``); a progress line gives frames per second.

Writes into --output (``ssl_pose.pose_output`` describes the folder): ``poses.json`` (the
schema of ``evaluate --predictions``, plus each frame's TV band and each joint's map value),
``poses.csv`` (one row per frame, instrument and joint: x, y in frame pixels and the joint's
map value, with the frame's TV and its band: confident / uncertain / low, or nonfinite for maps
holding NaN or Inf, the bands of ``ssl_pose.video_prediction``), ``skipped.csv`` (frames that
could not be decoded, or read within the frame count a video announces, its last frames too:
skipped, counted in the summary line and listed there), and ``chunks/``, the per-chunk results
the pose files are assembled from. --overlay_video writes the parsed skeletons drawn on the
frames, at their own size, with the frame's TV and band (``viz.draw_prediction``, as evaluate's
--overlays); it has one frame per decoded frame and shows the poses of the pose files: with
--smooth, the smoothed ones (the input is decoded a second time to draw them at the end).

An interrupted run (Ctrl-C, SIGTERM, or killed) continues with --resume after the last chunk
written, with the settings of then (the marker's; refused otherwise): for a folder given as
--checkpoint or --original_checkpoint, the checkpoint it resolved to then (its latest), so a
folder whose training has saved a later checkpoint since is refused: give the prefix of then.
Exit status: 0 when every frame is done, 2 when stopped by SIGINT / SIGTERM (the chunks written
are kept; run again with --resume), as for training. An existing output folder is refused
unless --resume or --overwrite is given, and only a folder this command wrote (its
``predict.json``): --overwrite removes only this command's files there. Likewise an existing
--overlay_video file is refused, and the input video always: only the overlay video that the
folder's marker names (an earlier run's) is replaced, at the end of a run with --resume or
--overwrite.

--smooth=N (odd, off by default) replaces each joint by its median over N frames along its
instrument's track (identities kept across frames by Hungarian matching, ``ssl_pose.tracking``)
when the pose files are assembled; the per-frame positions stay in ``joints_raw`` (JSON) and
``x_raw``, ``y_raw`` (CSV). The paper estimates every frame on its own and has no temporal
smoothing.
"""
from __future__ import annotations

import os
import signal
import sys
import time

from absl import app, flags

from ssl_pose import cli, hardware

FLAGS = flags.FLAGS
MAX_BATCH = 256
README = "README.md, 'Pose estimation on a video'"


def define_flags() -> None:
    """Defines the command's flags; run() calls it, so importing the module defines none."""
    from ssl_pose import config

    flags.DEFINE_string("checkpoint", None, "Our checkpoint: a run or model dir, or a prefix.")
    flags.DEFINE_string("original_checkpoint", None, "A TF1 checkpoint of the original code.")
    flags.DEFINE_bool("original_ema", False, "With --original_checkpoint: load the EMA weights.")
    flags.DEFINE_string("input", None, "A video file (anything OpenCV reads), a folder of frame "
                        "images or a glob of them (quote it).")
    flags.DEFINE_string("output", None, "Output folder (poses.csv, poses.json, skipped.csv).")
    flags.DEFINE_enum("dataset", None, list(config.DATASETS), "Post-processing: rmit (single "
                      "instrument) or endovis (multi-instrument); default: the --checkpoint "
                      "run's, else endovis.")
    flags.DEFINE_integer("batch_size", 8, f"Frames per network batch (1 to {MAX_BATCH}).")
    flags.DEFINE_integer("chunk_size", 100, "Frames per chunk written (the unit of --resume).")
    flags.DEFINE_integer("input_height", None, "Network input height; default: the run's, "
                         "else the paper's size for the dataset.")
    flags.DEFINE_integer("input_width", None, "Network input width (as --input_height).")
    flags.DEFINE_string("overlay_video", None, "Write the frames with the skeletons drawn to "
                        "this new .mp4 file (or the one an earlier run of --output wrote).")
    flags.DEFINE_integer("smooth", 0, "Median over this odd number of frames along each "
                         "instrument's track; 0: off (the paper has no smoothing).")
    flags.DEFINE_bool("resume", False, "Continue the run in --output after its last chunk.")
    flags.DEFINE_bool("overwrite", False, "Replace the files of an earlier run in --output.")


def _check_flags() -> None:
    chosen = [n for n in ("checkpoint", "original_checkpoint") if getattr(FLAGS, n)]
    if len(chosen) != 1:
        raise app.UsageError("give exactly one of --checkpoint, --original_checkpoint "
                             f"(got {chosen or 'none'})")
    for name in ("input", "output"):
        if not getattr(FLAGS, name):
            raise app.UsageError(f"--{name} is required")
    if not 1 <= FLAGS.batch_size <= MAX_BATCH:
        raise app.UsageError(f"--batch_size={FLAGS.batch_size}: expected 1 to {MAX_BATCH}")
    if FLAGS.chunk_size < 1:
        raise app.UsageError(f"--chunk_size={FLAGS.chunk_size}: expected >= 1")
    if FLAGS.smooth and (FLAGS.smooth < 3 or FLAGS.smooth % 2 == 0):
        raise app.UsageError(f"--smooth={FLAGS.smooth}: expected 0 (off) or an odd number of "
                             "frames >= 3")
    if (FLAGS.input_height is None) != (FLAGS.input_width is None):
        raise app.UsageError("give both --input_height and --input_width, or neither")
    if FLAGS.resume and FLAGS.overwrite:
        raise app.UsageError("give --resume or --overwrite, not both")
    if FLAGS.overlay_video:
        _check_overlay_path(FLAGS.overlay_video)


def _check_overlay_path(path: str) -> None:
    """UsageError naming ``path`` unless --overlay_video may be written there: a .mp4 name in
    a writable folder, not the --input video, and no file there or at its partial file
    (``_partial_overlay``) but the overlay video that the marker of --output names (written by
    an earlier run of that folder, which --resume or --overwrite then replaces)."""
    from ssl_pose import pose_output

    if not path.lower().endswith(".mp4"):
        raise app.UsageError(f"--overlay_video={path}: expected a .mp4 file name")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK | os.X_OK):
        raise app.UsageError(f"--overlay_video={path}: {folder} is not a writable folder")
    if (os.path.isfile(path) and os.path.isfile(FLAGS.input)
            and os.path.samefile(path, FLAGS.input)):
        raise app.UsageError(f"--overlay_video={path} is the --input video: name another file "
                             f"({README})")
    ours = pose_output.recorded_settings(FLAGS.output).get("overlay_video")
    for existing in (path, _partial_overlay(path)):
        if os.path.lexists(existing) and os.path.abspath(path) != ours:
            raise app.UsageError(
                f"--overlay_video={path}: {existing} exists and is not an overlay video this "
                f"command wrote for --output={FLAGS.output}, so it is not replaced: name a new "
                f"file ({README})")


def _partial_overlay(path: str) -> str:
    """The file the overlay video ``path`` is written to before it is renamed to ``path``."""
    return f"{path}.partial.mp4"


def _predictor():
    """The ``Predictor`` of --checkpoint or --original_checkpoint; ValueError when it does not
    load or does not suit the dataset or input size."""
    from ssl_pose import config
    from ssl_pose.predictor import Predictor
    from ssl_pose.run_dir import run_dataset

    size = None if FLAGS.input_height is None else (FLAGS.input_height, FLAGS.input_width)
    path = FLAGS.checkpoint or FLAGS.original_checkpoint
    if not (os.path.exists(path) or os.path.exists(path + ".index")):
        flag = "checkpoint" if FLAGS.checkpoint else "original_checkpoint"
        raise ValueError(f"--{flag}={path}: no such checkpoint directory or prefix")
    if FLAGS.checkpoint:
        spec = config.get_spec(run_dataset(FLAGS.checkpoint, FLAGS.dataset, config.ENDOVIS))
        return Predictor.from_run_dir(FLAGS.checkpoint, spec, size, batch_size=FLAGS.batch_size)
    spec = config.get_spec(FLAGS.dataset or config.ENDOVIS)
    return Predictor.from_original_checkpoint(FLAGS.original_checkpoint, spec, size,
                                              batch_size=FLAGS.batch_size,
                                              ema=FLAGS.original_ema)


def _settings(predictor) -> dict:
    """What fixes the poses of a folder, recorded in its marker and compared by --resume: for
    the checkpoint, the prefix loaded (``predictor.checkpoint``), not the folder given, whose
    latest checkpoint changes while training goes on."""
    absolute = lambda p: None if p is None else os.path.abspath(p)  # noqa: E731
    loaded = os.path.abspath(predictor.checkpoint)
    return {"input": absolute(FLAGS.input), "checkpoint": loaded if FLAGS.checkpoint else None,
            "original_checkpoint": loaded if FLAGS.original_checkpoint else None,
            "original_ema": FLAGS.original_ema, "dataset": predictor.spec.name,
            "input_size": list(predictor.input_size), "chunk_size": FLAGS.chunk_size,
            "overlay_video": absolute(FLAGS.overlay_video)}


def _prepare_folder(settings: dict) -> int:
    """Readies --output for the run and returns the first frame to predict: after the last
    chunk written with --resume (UsageError when the settings differ), else 0."""
    from ssl_pose import pose_output

    folder = FLAGS.output
    if FLAGS.resume and pose_output.is_marked(folder):
        changed = pose_output.changed_settings(folder, settings)
        if changed:
            listed = "; ".join(f"{k}: {a!r} then, {b!r} now{_resolved(k, b)}"
                               for k, (a, b) in changed.items())
            raise app.UsageError(f"--resume: {folder} was written with other settings ({listed}); "
                                 "give the same settings, or --overwrite to start again "
                                 f"({README})")
        pose_output.remove_leftovers(folder)
        chunks = pose_output.written_chunks(folder)
        return chunks[-1][1] + 1 if chunks else 0
    if FLAGS.overwrite and pose_output.is_marked(folder):
        removed = pose_output.remove_own_files(folder)
        print(f"--overwrite: removed {removed} files of the earlier run in {folder}")
    pose_output.write_marker(folder, settings)
    return 0


def _resolved(setting: str, value) -> str:
    """``", which --FLAG=GIVEN resolves to"`` for the checkpoint prefix ``value`` of a
    checkpoint setting when its flag gave another path (a folder: its latest checkpoint);
    "" for another setting or the prefix itself."""
    given = getattr(FLAGS, setting) if setting in ("checkpoint", "original_checkpoint") else None
    if value is None or given is None or os.path.abspath(given) == value:
        return ""
    return f", which --{setting}={given} resolves to"


class _Interrupted(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C's KeyboardInterrupt."""


def _raise_interrupted(signum, frame):
    raise _Interrupted()


def _predict(source, predictor, start: int):
    """Runs the pipeline from frame ``start`` into the chunks; returns the frames done."""
    from ssl_pose import pose_output, video, video_prediction
    from ssl_pose.training.progress import Progress

    fps = video.video_fps(source) if FLAGS.overlay_video else None
    writer = pose_output.ChunkWriter(FLAGS.output, FLAGS.chunk_size, start, fps)
    total = source.announced or 0
    progress = Progress(total, start, log_every=max(total // 10, FLAGS.batch_size),
                        unit="frames", label="frame")
    done = [0]

    def sink(frame, entry):
        if entry is None:
            writer.add(frame.index, None, {"frame": frame.index, "image_path": frame.path,
                                           "reason": frame.problem})
        else:
            overlay = None if fps is None else _overlay(frame.image, entry, predictor.spec)
            writer.add(frame.index, entry, overlay=overlay)
        done[0] += 1
        progress.update(frame.index + 1, {})

    video_prediction.run(source, start, predictor, sink, FLAGS.batch_size)
    writer.finish()
    progress.close()
    return done[0]


def _overlay(image, entry: dict, spec, caption_end: str = ""):
    """Decoded frame ``image`` with the skeletons of frame entry ``entry`` and its TV band drawn
    (``viz.draw_prediction``)."""
    from ssl_pose import pose_output, viz

    return viz.draw_prediction(image, pose_output.keypoints_of(entry, spec), spec,
                               f"TV {entry['tv']:.0f} {entry['tv_band']}{caption_end}")


def _write_overlay(source, fill) -> int:
    """Writes --overlay_video at ``source``'s frame rate, ``fill(writer)`` giving its frames
    (written beside, then renamed); returns the frame count. No file when there is no frame."""
    from ssl_pose import video

    tmp = _partial_overlay(FLAGS.overlay_video)
    writer = video.VideoWriter(tmp, video.video_fps(source))
    fill(writer)
    writer.close()
    if writer.frames:
        os.replace(tmp, FLAGS.overlay_video)
    return writer.frames


def _draw_smoothed(writer, source, frames: list[dict], spec) -> None:
    """Writes ``source``'s frames, decoded again, with the smoothed poses of the assembled
    ``frames``; a frame without an entry (skipped) is left out, as from the chunks' segments."""
    entries = {entry["frame"]: entry for entry in frames}
    for frame in source.read(0):
        entry = entries.get(frame.index)
        if entry is not None and frame.image is not None:
            writer.write(_overlay(frame.image, entry, spec, f", median of {FLAGS.smooth}"))


def _header(source, predictor) -> dict:
    """The head of poses.json: input, model, sizes, TV band thresholds, smoothing, the frame
    count announced (``pose_output.assemble`` adds the count read)."""
    from ssl_pose.video_prediction import TVBands

    bands = TVBands.of(predictor)
    return {"input": os.path.abspath(FLAGS.input), "input_kind": source.kind,
            "model": predictor.checkpoint, "input_size": list(predictor.input_size),
            "tv_bands": {"confident_multi": bands.rule.multi_threshold,
                         "confident_single": bands.rule.single_threshold,
                         "uncertain_above": bands.uncertain_above},
            "smooth": FLAGS.smooth, "frames_announced": source.announced}


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    _check_flags()
    from ssl_pose import pose_output, video

    try:
        source = video.open_frames(FLAGS.input)
        pose_output.check_folder(FLAGS.output, FLAGS.overwrite, FLAGS.resume)
        predictor = _predictor()
    except (ValueError, OSError) as e:
        raise app.UsageError(str(e)) from None
    start = _prepare_folder(_settings(predictor))
    print(f"{source.kind} {FLAGS.input}: {source.announced or '?'} frames"
          + (f", resuming after frame {start - 1}" if start else "")
          + f"; {predictor.spec.name} poses at {predictor.input_size[0]}x"
            f"{predictor.input_size[1]} from {predictor.checkpoint}")
    previous = signal.signal(signal.SIGTERM, _raise_interrupted)
    began = time.monotonic()
    try:
        done = _predict(source, predictor, start)
    except KeyboardInterrupt:
        chunks = pose_output.written_chunks(FLAGS.output)
        last = chunks[-1][1] if chunks else -1
        print(f"\ninterrupted: frames 0 to {last} are written; run again with --resume to "
              f"continue after frame {last}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)
    seconds = time.monotonic() - began
    return _finish(source, predictor, done, seconds)


def _finish(source, predictor, done: int, seconds: float) -> int:
    """Assembles the pose files and the overlay video and prints the summary line."""
    from ssl_pose import pose_output, video

    frames, skipped, segments = pose_output.assemble(FLAGS.output, predictor.spec, FLAGS.smooth,
                                                     _header(source, predictor))
    read = len(frames) + len(skipped)
    if FLAGS.overlay_video:
        if FLAGS.smooth:  # the chunks' segments hold the per-frame poses
            count = _write_overlay(source, lambda writer: _draw_smoothed(
                writer, source, frames, predictor.spec))
        else:
            count = _write_overlay(source, lambda writer: video.copy_frames(segments, writer))
        if not count:
            print(f"overlay: no frame to write; {FLAGS.overlay_video} not written")
        else:
            smoothed = f" (poses smoothed over {FLAGS.smooth} frames)" if FLAGS.smooth else ""
            print(f"overlay: {count} frames written to {FLAGS.overlay_video}{smoothed}")
    if source.kind == "video" and source.announced is not None and read != source.announced:
        print(f"note: the container of {FLAGS.input} announced {source.announced} frames; "
              f"{read} were read")
    listed = ", ".join(str(s["frame"]) for s in skipped[:10]) + (" ..." if len(skipped) > 10
                                                                 else "")
    nonfinite = sum(f["tv_band"] == "nonfinite" for f in frames)
    if nonfinite:
        print(f"warning: {nonfinite} of {len(frames)} frames had NaN or Inf in their output maps "
              "(a diverged or overflowing network): no instrument, band 'nonfinite'")
    print(f"{len(frames)} frames predicted, {len(skipped)} skipped"
          + (f" (frames {listed}; {pose_output.SKIPPED_CSV})" if skipped else "")
          + f"; {done / seconds if seconds > 0 else float('nan'):.1f} frames/s this run; "
            f"wrote {FLAGS.output}/{pose_output.POSES_CSV}, {pose_output.POSES_JSON}")
    return 0


def run():
    define_flags()
    cli.run(main, setup=hardware.assume_frozen_weights)


if __name__ == "__main__":
    sys.exit(run())

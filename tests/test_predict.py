"""The predict command: poses of a video, frame folder or glob in the frames' own pixels.

The inputs are the labelled frames of the EndoVis smoke stand-in (576 x 720) resized to
300 x 200 (width x height), so their keypoints are known in the resized frames' pixels: a
bilinear resize aligns pixel centres, x' = (x + 0.5) * 300 / 720 - 0.5, y' = (y + 0.5) *
200 / 576 - 0.5."""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from scipy import optimize

from ssl_pose import config, hardware, pose_output
from ssl_pose.data import sources
from ssl_pose.data.targets import render_targets
from ssl_pose.predictor import Predictor
from ssl_pose.video_prediction import TVBands, frame_entry, map_values

WIDTH, HEIGHT = 300, 200
CSV_HEADER = ["frame", "image_path", "tv", "tv_band", "instrument", "score", "joint", "x", "y",
              "map_value"]


@pytest.fixture(scope="module")
def known_frames(smoke_endovis_root):
    """(12 BGR frames of 200 x 300, their keypoints ``(I, 5, 2)`` in those frames' pixels)."""
    source = sources.resolve_source(config.ENDOVIS, data_root=smoke_endovis_root)
    records = [r for split in ("train", "test") for r in sources.load_split(source, split)[0]
               if r.labelled][:12]
    assert len(records) == 12
    frames = []
    for r in records:
        image = cv2.imread(r.image_path)
        assert image.shape[:2] == (576, 720)
        frames.append(cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_LINEAR))
    keypoints = [(r.keypoints.astype(np.float64) + 0.5) * [WIDTH / 720, HEIGHT / 576] - 0.5
                 for r in records]
    return frames, keypoints


def write_video(path, frames, fps=10):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (WIDTH, HEIGHT))
    for frame in frames:
        writer.write(frame)
    writer.release()
    return str(path)


def read_video(path):
    """(frame count read, (width, height) of the frames) of a video file."""
    capture = cv2.VideoCapture(str(path))
    count, size = 0, None
    ok, image = capture.read()
    while ok:
        count, size = count + 1, (image.shape[1], image.shape[0])
        ok, image = capture.read()
    capture.release()
    return count, size


def poses(folder):
    return json.loads((folder / "poses.json").read_text())


def frame_folder(path, images, broken=()):
    """``path`` (a new folder) holding ``f{i}.png`` per BGR image, those at the indices
    ``broken`` written as bytes OpenCV cannot decode; returns ``path``."""
    path.mkdir()
    for i, image in enumerate(images):
        if i in broken:
            (path / f"f{i}.png").write_bytes(b"not a png at all")
        else:
            cv2.imwrite(str(path / f"f{i}.png"), image)
    return path


def as_array(instruments, field="joints"):
    names = config.ENDOVIS_SPEC.joint_names
    return np.array([[np.nan, np.nan] if inst[field][n] is None else inst[field][n]
                     for inst in instruments for n in names]).reshape(-1, len(names), 2)


# Where the parse cannot give a joint back whatever the pixel mapping: within the blur's half
# width (8 input px of 192 x 288 for the 21-px kernel at 256 x 320, about 8 frame px here) of
# the border, where the zero border pulls the blurred peak inwards; and two joints of a type
# closer than 2 sigma (sigma 20 px of the 576 x 720 frame, 8.3 px here), whose peaks merge.
BORDER, MERGE = 8.0, 2 * 20 * WIDTH / 720


def _clear_of_the_border(keypoints):
    x, y = keypoints[..., 0], keypoints[..., 1]
    return (x >= BORDER) & (x <= WIDTH - 1 - BORDER) & (y >= BORDER) & (y <= HEIGHT - 1 - BORDER)


def _merging(keypoints):
    """Whether two instruments of ``(I, J, 2)`` hold joints of one type closer than MERGE."""
    d = np.linalg.norm(keypoints[:, None] - keypoints[None], axis=-1)  # (I, I, J)
    return bool((d[~np.eye(len(keypoints), dtype=bool)] < MERGE).any())


INPUT = (192, 288)  # network input (height, width): about one input pixel per frame pixel


def render_in_order(monkeypatch, keypoints):
    """Replaces the network's maps by the maps rendered at INPUT from ``keypoints`` (one
    ``(I, J, 2)`` array per decoded frame, frame pixels), taken in order, with peaks as wide
    as the network learnt them (sigma 20 px of the 576 x 720 frames)."""
    pending = iter(keypoints)

    def rendered_maps(self, images):
        assert images.shape[1:] == (*INPUT, 3)
        maps = []
        for _ in range(len(images)):
            at_input = (next(pending) + 0.5) * [INPUT[1] / WIDTH, INPUT[0] / HEIGHT] - 0.5
            maps.append(render_targets(at_input.astype(np.float32), config.ENDOVIS_SPEC,
                                       INPUT).numpy())
        return np.stack(maps)

    monkeypatch.setattr(Predictor, "maps", rendered_maps)


def assert_found_where_known(frames, keypoints):
    """Each frame entry's instruments are the known ``(I, J, 2)`` keypoints within a pixel
    (joints near the border and frames whose peaks merge aside); most frames are compared."""
    compared = 0
    for frame, known in zip(frames, keypoints, strict=True):
        assert frame["frame_size"] == [HEIGHT, WIDTH]
        if _merging(known):
            continue
        found = as_array(frame["instruments"])
        assert found.shape == known.shape
        error = np.nanmean(np.linalg.norm(known[:, None] - found[None], axis=-1), axis=-1)
        rows, cols = optimize.linear_sum_assignment(error)
        distance = np.linalg.norm(known[rows] - found[cols], axis=-1)
        assert np.all(distance[_clear_of_the_border(known[rows])] < 1.0), (frame["frame"],
                                                                           distance)
        compared += 1
    assert compared >= 0.8 * len(frames)


@pytest.mark.slow
def test_poses_of_a_resized_video_are_its_known_keypoints_and_csv_equals_json(
        tiny_endovis_run, known_frames, tmp_path, monkeypatch, run_in_process):
    # The parse of the maps rendered from the known keypoints at the input size must give the
    # keypoints back in the 300 x 200 frames' pixels.
    frames, keypoints = known_frames
    video = write_video(tmp_path / "clip.avi", frames)
    render_in_order(monkeypatch, keypoints)
    out = tmp_path / "out"
    proc = run_in_process("predict", f"--checkpoint={tiny_endovis_run}", f"--input={video}",
                          f"--output={out}", f"--input_height={INPUT[0]}",
                          f"--input_width={INPUT[1]}", "--batch_size=5", "--chunk_size=5")
    assert "12 frames predicted, 0 skipped" in proc.stdout
    result = poses(out)
    assert [f["frame"] for f in result["frames"]] == list(range(12))
    assert all(f["image_path"] is None and f["tv_band"] in ("confident", "uncertain", "low")
               for f in result["frames"])
    assert_found_where_known(result["frames"], keypoints)
    assert sorted(os.listdir(out / "chunks")) == ["000000-000004.json", "000005-000009.json",
                                                  "000010-000011.json"]

    with open(out / "poses.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == CSV_HEADER
    names = config.ENDOVIS_SPEC.joint_names
    expected = [(fr["frame"], i, n) for fr in result["frames"]
                for i, _ in enumerate(fr["instruments"]) for n in names]
    assert [(int(r[0]), int(r[4]), r[6]) for r in rows[1:]] == expected
    by_key = {(fr["frame"], i): (fr, inst) for fr in result["frames"]
              for i, inst in enumerate(fr["instruments"])}
    for r in rows[1:]:
        frame, inst = by_key[int(r[0]), int(r[4])]
        xy, value = inst["joints"][r[6]], inst["map_value"][r[6]]
        assert float(r[2]) == frame["tv"] and r[3] == frame["tv_band"]
        assert float(r[5]) == inst["score"]
        if xy is None:
            assert r[7:10] == ["", "", ""] and value is None
        else:
            assert [float(r[7]), float(r[8])] == xy and float(r[9]) == value
            assert value > 0.5  # a joint found at a peak of its rendered map (peak value 1)


@pytest.mark.slow
def test_predict_hands_its_batch_1_convolutions_reordered_filters_and_gives_the_same_poses(
        tiny_endovis_run, known_frames, tmp_path, run_command, batch1_filter_layouts):
    # `python -m experiments.predict` assumes frozen weights (hardware.assume_frozen_weights).
    # Without that, TensorFlow passes a batch-1 float32 convolution its filter in the plain
    # HWIO layout ("cdba" in oneDNN's log). 9 frames at batch 8: a batch of 8, then one of 1.
    frames, _ = known_frames
    video = write_video(tmp_path / "nine.avi", frames[:9])
    layouts, results = {}, {}
    for setting in (None, "0"):  # None: the command's own choice
        out = tmp_path / f"out-{setting}"
        proc = run_command("predict", f"--checkpoint={tiny_endovis_run}", f"--input={video}",
                           f"--output={out}", "--batch_size=8",
                           env={"ONEDNN_VERBOSE": "1", hardware.FROZEN_WEIGHTS_ENV: setting})
        assert "9 frames predicted, 0 skipped" in proc.stdout
        layouts[setting] = batch1_filter_layouts(proc.stdout)
        results[setting] = poses(out)["frames"]
    assert "cdba" in layouts["0"]
    assert layouts[None] and "cdba" not in layouts[None]
    assert [f["frame"] for f in results[None]] == [f["frame"] for f in results["0"]]
    for a, b in zip(results[None], results["0"]):
        assert a["tv"] == pytest.approx(b["tv"], rel=1e-5)
        np.testing.assert_allclose(as_array(a["instruments"]), as_array(b["instruments"]),
                                   atol=1e-3)


def test_tv_bands_are_the_papers_thresholds_moved_to_the_input_size():
    # 32 x 40 is an eighth of EndoVis's 256 x 320 per side: 1000 -> 125, 400 -> 50, 700 -> 87.5.
    bands = TVBands.of(Predictor.oracle(config.ENDOVIS_SPEC, (32, 40)))
    assert (bands.rule.multi_threshold, bands.rule.single_threshold,
            bands.uncertain_above) == (125.0, 50.0, 87.5)
    assert [bands.band(tv, 2) for tv in (126, 125, 88, 87.5)] == [
        "confident", "uncertain", "uncertain", "low"]
    assert [bands.band(tv, n) for tv, n in ((51, 1), (50, 1), (51, 0), (100, 1))] == [
        "confident", "low", "confident", "confident"]


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_frame_with_nonfinite_maps_gets_no_instrument_and_its_own_band(bad):
    from ssl_pose import confidence
    from ssl_pose.video import Frame

    predictor = Predictor.oracle(config.ENDOVIS_SPEC, (32, 40))
    maps = np.zeros((1, 32, 40, config.ENDOVIS_SPEC.num_maps), np.float32)
    maps[0, 3, 4, 2] = bad
    tvs = confidence.total_variation_np(maps)
    (parsed,) = predictor.parse(maps, tvs)
    frame = Frame(0, np.zeros((HEIGHT, WIDTH, 3), np.uint8))
    entry = frame_entry(frame, maps[0], tvs[0], parsed, TVBands.of(predictor), predictor)
    assert parsed.nonfinite and entry["instruments"] == []
    assert entry["tv_band"] == "nonfinite" and not np.isfinite(entry["tv"])
    assert TVBands.of(predictor).band(float("nan"), 0) == "nonfinite"


def test_map_value_is_the_joints_map_at_the_nearest_input_pixel():
    maps = np.zeros((4, 5, 3), np.float32)
    maps[1, 3, 0], maps[2, 0, 1] = 0.7, 0.4
    # A 40 x 50 frame on a 4 x 5 input: frame (x, y) = (35, 15) is input ((35.5 / 10) - 0.5,
    # (15.5 / 10) - 0.5) = (3.05, 1.05) -> pixel (row 1, col 3); (2, 24) -> (-0.3, 1.95) ->
    # (row 2, col 0).
    instruments = np.array([[[35.0, 15.0], [2.0, 24.0], [np.nan, np.nan]]])
    values = map_values(maps, instruments, (40, 50), (4, 5))
    assert values.shape == (1, 3)
    assert values[0, 0] == pytest.approx(0.7) and values[0, 1] == pytest.approx(0.4)
    assert np.isnan(values[0, 2])


def _entry(index, xs):
    """A frame entry whose instruments have only a Head, at (x, 50) for each x of ``xs``."""
    names = config.ENDOVIS_SPEC.joint_names
    instruments = [{"joints": {n: ([x, 50.0] if n == "Head" else None) for n in names},
                    "score": 1.0, "map_value": {n: (0.9 if n == "Head" else None)
                                                for n in names}} for x in xs]
    return {"frame": index, "image_path": None, "frame_size": [HEIGHT, WIDTH], "tv": 10.0,
            "tv_band": "low", "instruments": instruments}


def test_smoothing_is_a_median_along_each_track_and_keeps_the_raw_poses(tmp_path):
    # Instrument A at x = 10, 12, 30, 14 and B at x = 200, 210, 205, 190; B comes first in
    # frame 2. Medians over 3 frames (cut at the ends): A 11, 12, 14, 22; B 205, 205, 205, 197.5.
    pose_output.write_marker(str(tmp_path), {})
    writer = pose_output.ChunkWriter(str(tmp_path), 3, 0)
    for t, xs in enumerate([(10, 200), (12, 210), (205, 30), (14, 190)]):
        writer.add(t, _entry(t, xs))
    writer.finish()
    pose_output.assemble(str(tmp_path), config.ENDOVIS_SPEC, 3, {})
    frames = poses(tmp_path)["frames"]
    heads = [[inst["joints"]["Head"][0] for inst in f["instruments"]] for f in frames]
    assert heads == [[11, 205], [12, 205], [205, 14], [22, 197.5]]
    raw = [[inst["joints_raw"]["Head"][0] for inst in f["instruments"]] for f in frames]
    assert raw == [[10, 200], [12, 210], [205, 30], [14, 190]]
    tracks = [[inst["track"] for inst in f["instruments"]] for f in frames]
    assert tracks[0] == tracks[1] == tracks[3] == tracks[2][::-1]
    with open(tmp_path / "poses.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == CSV_HEADER + ["track", "x_raw", "y_raw"]
    head = [(int(r["frame"]), float(r["x"]), float(r["x_raw"])) for r in rows
            if r["joint"] == "Head"]
    assert head[4:6] == [(2, 205.0, 205.0), (2, 14.0, 30.0)]


@pytest.mark.slow
def test_a_killed_run_resumes_after_its_last_chunk_and_gives_the_same_poses(
        tiny_endovis_run, known_frames, tmp_path, repo_root, run_in_process, kill_when):
    frames, _ = known_frames
    video = write_video(tmp_path / "loop.avi", frames * 4)  # 48 frames
    model = [f"--checkpoint={tiny_endovis_run}", f"--input={video}", "--chunk_size=4",
             "--batch_size=2"]
    killed = tmp_path / "killed"
    overlay = tmp_path / "killed.mp4"
    child = subprocess.Popen([sys.executable, "-m", "experiments.predict", *model,
                              f"--output={killed}", f"--overlay_video={overlay}"],
                             cwd=repo_root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    first = killed / "chunks" / "000000-000003.json"
    kill_when(child, first.exists)
    written = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns)
               for p in (killed / "chunks").glob("*-*.*")}
    chunks = sorted(n for n in written if n.endswith(".json"))
    assert 1 <= len(chunks) < 12 and not (killed / "poses.json").exists()

    proc = run_in_process("predict", *model, f"--output={killed}",
                          f"--overlay_video={overlay}", "--resume")
    assert f"resuming after frame {4 * len(chunks) - 1}" in proc.stdout
    assert "48 frames predicted, 0 skipped" in proc.stdout
    assert {n: written[n] for n in written} == {
        p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (killed / "chunks").iterdir()
        if p.name in written}
    assert read_video(overlay) == (48, (WIDTH, HEIGHT))

    whole = tmp_path / "whole"
    run_in_process("predict", *model, f"--output={whole}", "--smooth=3")
    resumed, reference = poses(killed)["frames"], poses(whole)["frames"]
    assert [f["frame"] for f in resumed] == [f["frame"] for f in reference] == list(range(48))
    for a, b in zip(resumed, reference):
        assert a["tv"] == pytest.approx(b["tv"], rel=1e-5)
        np.testing.assert_allclose(as_array(a["instruments"]),
                                   as_array(b["instruments"], "joints_raw"), atol=1e-3)


@pytest.mark.slow
def test_resume_refuses_a_run_folder_whose_latest_checkpoint_is_another_now(
        tiny_endovis_run, known_frames, tmp_path, run_in_process):
    """The marker records the checkpoint the run folder resolved to; once training has saved a
    later one there, --resume with the folder is refused before any frame, naming both, and
    --resume with the prefix of then finishes with the weights of then."""
    import tensorflow as tf

    run = tmp_path / "run"
    shutil.copytree(tiny_endovis_run, run)
    then = tf.train.latest_checkpoint(str(run))
    video = write_video(tmp_path / "clip.avi", known_frames[0][:6])
    out = tmp_path / "out"
    args = [f"--input={video}", f"--output={out}", "--chunk_size=3", "--resume"]
    run_in_process("predict", f"--checkpoint={run}", *args[:-1])
    assert json.loads((out / "predict.json").read_text())["settings"]["checkpoint"] == then
    for name in ("000003-000005.json", "../poses.json", "../poses.csv", "../skipped.csv"):
        (out / "chunks" / name).unlink()  # as a run killed after its first chunk leaves it

    now = str(run / "ckpt-1000")  # training went on in the run folder
    for path in run.glob(os.path.basename(then) + ".*"):
        shutil.copy(path, now + path.suffix)
    (run / "checkpoint").write_text('model_checkpoint_path: "ckpt-1000"\n')
    proc = run_in_process("predict", f"--checkpoint={run}", *args, expect_ok=False)
    assert proc.returncode == 1 and (f"--resume: {out} was written with other settings "
                                     f"(checkpoint: {then!r} then, {now!r} now, which "
                                     f"--checkpoint={run} resolves to)") in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert os.listdir(out / "chunks") == ["000000-000002.json"]

    proc = run_in_process("predict", f"--checkpoint={then}", *args)
    assert "resuming after frame 2" in proc.stdout and "6 frames predicted" in proc.stdout
    assert poses(out)["model"] == then


@pytest.mark.slow
def test_an_undecodable_frame_is_skipped_counted_and_listed(tiny_endovis_run, known_frames,
                                                            tmp_path, monkeypatch,
                                                            run_in_process):
    frames, keypoints = known_frames
    folder = frame_folder(tmp_path / "frames", frames[:5], broken=(2,))
    render_in_order(monkeypatch, keypoints[:2] + keypoints[3:5])
    proc = run_in_process("predict", f"--checkpoint={tiny_endovis_run}", "--batch_size=2",
                          f"--input_height={INPUT[0]}", f"--input_width={INPUT[1]}",
                          f"--input={folder}", f"--output={tmp_path / 'out'}")
    assert "4 frames predicted, 1 skipped (frames 2; skipped.csv)" in proc.stdout
    with open(tmp_path / "out" / "skipped.csv", newline="") as f:
        assert list(csv.reader(f)) == [["frame", "image_path", "reason"],
                                       ["2", str(folder / "f2.png"),
                                        "OpenCV cannot decode the file"]]
    result = poses(tmp_path / "out")
    assert [s["frame"] for s in result["skipped"]] == [2]
    assert [(f["frame"], f["image_path"]) for f in result["frames"]] == [
        (i, str(folder / f"f{i}.png")) for i in (0, 1, 3, 4)]
    # the frames after the skipped one keep their own poses
    assert_found_where_known(result["frames"], keypoints[:2] + keypoints[3:5])


@pytest.mark.slow
def test_the_overlay_of_a_smoothed_run_draws_the_smoothed_poses(
        tiny_endovis_run, known_frames, tmp_path, monkeypatch, run_in_process):
    """One instrument, the fourth decodable frame 40 px off to the right: the median over 3
    frames puts it back, and the overlay video draws the poses of poses.json (smoothed), frame
    by frame, without the undecodable frame."""
    from ssl_pose import viz

    folder = frame_folder(tmp_path / "frames", known_frames[0][:6], broken=(2,))
    tool = np.array([[[100.0, 60.0], [116.0, 62.0], [110.0, 80.0], [140.0, 110.0],
                      [180.0, 150.0]]])
    shifts = [0.0, 0.0, 40.0, 0.0, 0.0]  # decodable frames 0, 1, 3, 4, 5
    render_in_order(monkeypatch, [tool + [dx, 0.0] for dx in shifts])
    drawn = []
    draw = viz.draw_prediction

    def recording(image, instruments, spec, caption=None):
        drawn.append((np.array(instruments), caption))
        return draw(image, instruments, spec, caption)

    monkeypatch.setattr(viz, "draw_prediction", recording)
    overlay = tmp_path / "overlay.mp4"
    proc = run_in_process("predict", f"--checkpoint={tiny_endovis_run}", "--batch_size=2",
                          f"--input_height={INPUT[0]}", f"--input_width={INPUT[1]}",
                          f"--input={folder}", f"--output={tmp_path / 'out'}", "--smooth=3",
                          f"--overlay_video={overlay}")
    assert f"overlay: 5 frames written to {overlay} (poses smoothed over 3 frames)" in proc.stdout
    assert read_video(overlay) == (5, (WIDTH, HEIGHT))
    result = poses(tmp_path / "out")["frames"]
    assert [f["frame"] for f in result] == [0, 1, 3, 4, 5]
    final = drawn[-5:]  # after the chunks' per-frame overlays, the video's own
    for (instruments, caption), entry in zip(final, result):
        np.testing.assert_array_equal(instruments, as_array(entry["instruments"]))
        assert caption.endswith(", median of 3")
    smoothed, raw = (as_array(result[2]["instruments"], field) for field in ("joints",
                                                                              "joints_raw"))
    np.testing.assert_allclose(raw, tool + [40.0, 0.0], atol=1.0)
    np.testing.assert_allclose(smoothed, tool, atol=1.0)


@pytest.mark.slow
def test_batches_of_undecodable_frames_only_are_skipped(tiny_endovis_run, known_frames,
                                                        tmp_path, run_in_process):
    """The last batch of undecodable frames only (a truncated input's tail), and an input of
    nothing else, which leaves no frame for the overlay video."""
    tail = frame_folder(tmp_path / "tail", known_frames[0][:3], broken=(2,))
    proc = run_in_process("predict", f"--checkpoint={tiny_endovis_run}", f"--input={tail}",
                          "--batch_size=2", f"--output={tmp_path / 'tail-out'}")
    assert "2 frames predicted, 1 skipped (frames 2; skipped.csv)" in proc.stdout

    broken = frame_folder(tmp_path / "broken", known_frames[0][:2], broken=(0, 1))
    overlay = tmp_path / "overlay.mp4"
    proc = run_in_process("predict", f"--checkpoint={tiny_endovis_run}", f"--input={broken}",
                          f"--output={tmp_path / 'broken-out'}", f"--overlay_video={overlay}")
    assert "0 frames predicted, 2 skipped (frames 0, 1; skipped.csv)" in proc.stdout
    assert f"overlay: no frame to write; {overlay} not written" in proc.stdout
    assert not overlay.exists() and not list(tmp_path.glob("*.partial.mp4"))


@pytest.mark.slow
def test_sigterm_stops_after_the_chunks_written_and_resume_finishes_the_video(
        tiny_endovis_run, known_frames, tmp_path, monkeypatch, run_in_process):
    frames, keypoints = known_frames
    video = write_video(tmp_path / "clip.avi", frames)
    out = tmp_path / "out"
    render_in_order(monkeypatch, keypoints)
    rendered, calls = Predictor.maps, [0]

    def terminated_at_the_third_batch(self, images):
        calls[0] += 1
        if calls[0] == 3:  # frames 4 and 5, once frames 0 to 3 are written
            deadline = time.monotonic() + 60
            while not (out / "chunks" / "000000-000003.json").exists():
                assert time.monotonic() < deadline
                time.sleep(0.01)
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises in this (the main) thread at once
        return rendered(self, images)

    monkeypatch.setattr(Predictor, "maps", terminated_at_the_third_batch)
    args = [f"--checkpoint={tiny_endovis_run}", f"--input={video}", f"--output={out}",
            f"--input_height={INPUT[0]}", f"--input_width={INPUT[1]}", "--batch_size=2",
            "--chunk_size=4"]
    handler = signal.getsignal(signal.SIGTERM)
    proc = run_in_process("predict", *args, expect_ok=False)
    assert proc.returncode == 2
    assert ("interrupted: frames 0 to 3 are written; run again with --resume to continue "
            "after frame 3") in proc.stderr
    assert os.listdir(out / "chunks") == ["000000-000003.json"]
    assert signal.getsignal(signal.SIGTERM) is handler  # put back
    proc = run_in_process("predict", *args, "--resume")
    assert "resuming after frame 3" in proc.stdout and "12 frames predicted" in proc.stdout
    assert_found_where_known(poses(out)["frames"], keypoints)


def corrupt_mjpg_frame(path, index):
    """Overwrites 1000 bytes inside the JPEG of frame ``index`` of an MJPG video with zeros."""
    data = bytearray(open(path, "rb").read())
    starts = [i for i in range(len(data) - 2) if data[i:i + 3] == b"\xff\xd8\xff"]
    data[starts[index] + 200:starts[index] + 1200] = bytes(1000)
    open(path, "wb").write(bytes(data))


@pytest.mark.slow
def test_a_corrupted_video_frame_is_skipped_and_the_frames_after_it_kept(
        tiny_endovis_run, known_frames, tmp_path, monkeypatch, run_in_process):
    frames, keypoints = known_frames
    video = write_video(tmp_path / "clip.avi", frames)
    corrupt_mjpg_frame(video, 5)
    kept = keypoints[:5] + keypoints[6:]
    render_in_order(monkeypatch, kept)
    proc = run_in_process("predict", f"--checkpoint={tiny_endovis_run}", f"--input={video}",
                          f"--input_height={INPUT[0]}", f"--input_width={INPUT[1]}",
                          f"--output={tmp_path / 'out'}")
    assert "11 frames predicted, 1 skipped (frames 5; skipped.csv)" in proc.stdout
    result = poses(tmp_path / "out")
    assert [(s["frame"], s["reason"]) for s in result["skipped"]] == [
        (5, "OpenCV cannot read the frame")]
    assert [f["frame"] for f in result["frames"]] == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11]
    assert (result["frames_announced"], result["frames_read"]) == (12, 12)
    assert_found_where_known(result["frames"], kept)


@pytest.mark.slow
def test_corrupted_frames_at_the_end_of_a_video_are_skipped_not_dropped(
        tiny_endovis_run, known_frames, tmp_path, monkeypatch, run_in_process):
    # No frame is read after the last two, but the container announces 12 frames.
    frames, keypoints = known_frames
    video = write_video(tmp_path / "clip.avi", frames)
    for index in (10, 11):
        corrupt_mjpg_frame(video, index)
    render_in_order(monkeypatch, keypoints[:10])
    out = tmp_path / "out"
    proc = run_in_process("predict", f"--checkpoint={tiny_endovis_run}", f"--input={video}",
                          f"--input_height={INPUT[0]}", f"--input_width={INPUT[1]}",
                          f"--output={out}")
    assert "10 frames predicted, 2 skipped (frames 10, 11; skipped.csv)" in proc.stdout
    assert "announced" not in proc.stdout  # no note: every announced frame is accounted for
    with open(out / "skipped.csv", newline="") as f:
        assert list(csv.reader(f)) == [["frame", "image_path", "reason"],
                                       ["10", "", "OpenCV cannot read the frame"],
                                       ["11", "", "OpenCV cannot read the frame"]]
    result = poses(out)
    assert [(s["frame"], s["reason"]) for s in result["skipped"]] == [
        (10, "OpenCV cannot read the frame"), (11, "OpenCV cannot read the frame")]
    assert [f["frame"] for f in result["frames"]] == list(range(10))
    assert (result["frames_announced"], result["frames_read"]) == (12, 12)
    assert_found_where_known(result["frames"], keypoints[:10])


@pytest.mark.slow
def test_an_output_folder_is_refused_unless_ours_and_overwrite_removes_only_our_files(
        tiny_endovis_run, known_frames, tmp_path, monkeypatch, run_in_process):
    frames, keypoints = known_frames
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(frames[:2]):
        cv2.imwrite(str(folder / f"f{i}.jpg"), frame)
    render_in_order(monkeypatch, keypoints[:2] * 2)  # two runs
    args = [f"--checkpoint={tiny_endovis_run}", f"--input={folder / '*.jpg'}",
            f"--input_height={INPUT[0]}", f"--input_width={INPUT[1]}"]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    proc = run_in_process("predict", *args, f"--output={foreign}", "--overwrite",
                          expect_ok=False)
    assert proc.returncode == 1 and "holds files but no predict.json" in proc.stderr
    assert os.listdir(foreign) == ["notes.txt"]
    under = foreign / "notes.txt" / "poses"
    proc = run_in_process("predict", *args, f"--output={under}", expect_ok=False)
    assert proc.returncode == 1 and (f"--output={under} lies under {foreign / 'notes.txt'}, a "
                                     "file, not a folder") in proc.stderr, proc.stderr

    out = tmp_path / "out"
    run_in_process("predict", *args, f"--output={out}")
    (out / "notes.txt").write_text("mine")
    stale = out / "chunks" / "000100-000199.json"
    stale.write_text("{}")
    proc = run_in_process("predict", *args, f"--output={out}", expect_ok=False)
    assert proc.returncode == 1 and "pass --resume to continue it or --overwrite" in proc.stderr
    proc = run_in_process("predict", *args, f"--output={out}", "--overwrite")
    assert "removed 6 files of the earlier run" in proc.stdout  # marker, 3 pose files, 2 chunks
    assert (out / "notes.txt").read_text() == "mine" and not stale.exists()
    assert sorted(os.listdir(out)) == ["chunks", "notes.txt", "poses.csv", "poses.json",
                                       "predict.json", "skipped.csv"]
    assert [f["image_path"] for f in poses(out)["frames"]] == [str(folder / "f0.jpg"),
                                                               str(folder / "f1.jpg")]


@pytest.mark.slow
def test_an_existing_overlay_video_is_refused_unless_this_command_wrote_it(
        tiny_endovis_run, known_frames, tmp_path, run_in_process):
    """A file at --overlay_video or at its partial file that the output's marker does not name
    is refused before any frame and kept; the overlay an earlier run of the output wrote is
    replaced with --overwrite, but not when it is the input video."""
    video = write_video(tmp_path / "clip.avi", known_frames[0][:3])
    out, overlay = tmp_path / "out", tmp_path / "overlay.mp4"
    args = [f"--checkpoint={tiny_endovis_run}", f"--output={out}", f"--overlay_video={overlay}"]
    for stranger in (overlay, tmp_path / "overlay.mp4.partial.mp4"):
        stranger.write_bytes(b"mine")
        proc = run_in_process("predict", *args, f"--input={video}", expect_ok=False)
        assert proc.returncode == 1 and (
            f"--overlay_video={overlay}: {stranger} exists and is not an overlay video this "
            f"command wrote for --output={out}, so it is not replaced") in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert stranger.read_bytes() == b"mine" and not out.exists()
        stranger.unlink()

    run_in_process("predict", *args, f"--input={video}")
    first = overlay.stat().st_ino
    proc = run_in_process("predict", *args, f"--input={video}", "--overwrite")
    assert f"overlay: 3 frames written to {overlay}" in proc.stdout
    assert overlay.stat().st_ino != first and read_video(overlay) == (3, (WIDTH, HEIGHT))
    written = overlay.read_bytes()
    proc = run_in_process("predict", *args, f"--input={overlay}", "--overwrite",
                          expect_ok=False)
    assert proc.returncode == 1 and (f"--overlay_video={overlay} is the --input video: name "
                                     "another file") in proc.stderr
    assert overlay.read_bytes() == written


@pytest.mark.parametrize("flags, message", [
    (["--batch_size=0"], "--batch_size=0: expected 1 to 256"),
    (["--smooth=4"], "--smooth=4: expected 0 (off) or an odd number of frames >= 3"),
    (["--input={tmp}/missing.mp4"], "no such video file, frame folder or glob"),
    (["--input={tmp}/notes.txt"], "OpenCV cannot open"),
    (["--dataset=rmit"], "--dataset=rmit but the model of"),
    (["--overlay_video={tmp}/overlay.avi"], "expected a .mp4 file name"),
    (["--resume", "--overwrite"], "give --resume or --overwrite, not both"),
])
def test_bad_flags_are_one_usage_error_before_any_frame(tiny_endovis_run, known_frames,
                                                        tmp_path, run_in_process, flags,
                                                        message):
    video = write_video(tmp_path / "clip.avi", known_frames[0][:2])
    (tmp_path / "notes.txt").write_text("not a video")
    given = [f.format(tmp=tmp_path) for f in flags]
    base = [f"--checkpoint={tiny_endovis_run}", f"--output={tmp_path / 'out'}"]
    if not any(f.startswith("--input=") for f in given):
        base.append(f"--input={video}")
    proc = run_in_process("predict", *base, *given, expect_ok=False)
    assert proc.returncode == 1 and message in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_an_original_checkpoint_predicts_with_its_network(known_frames, tmp_path,
                                                          run_in_process):
    from original_tf1 import original_arrays, save_tf1

    from ssl_pose.model import build_dau_net, load_original_checkpoint

    prefix = str(tmp_path / "original" / "model.ckpt-100")
    save_tf1(prefix, original_arrays(4, 3, 9, seed=3))
    video = write_video(tmp_path / "clip.avi", known_frames[0][:3])
    run_in_process("predict", f"--original_checkpoint={prefix}", f"--input={video}",
                   f"--output={tmp_path / 'out'}", "--input_height=32", "--input_width=40")
    result = poses(tmp_path / "out")
    assert result["model"] == prefix and len(result["frames"]) == 3
    # its folder: the latest checkpoint there, which the marker and poses.json name
    run_in_process("predict", f"--original_checkpoint={tmp_path / 'original'}",
                   f"--input={video}", f"--output={tmp_path / 'out-folder'}",
                   "--input_height=32", "--input_width=40")
    marker = json.loads((tmp_path / "out-folder" / "predict.json").read_text())
    assert marker["settings"]["original_checkpoint"] == prefix
    assert poses(tmp_path / "out-folder")["model"] == prefix
    # Each frame's TV, computed here: the decoded frame resized by OpenCV (bilinear, pixel
    # centres aligned), (v - 127.5) / 127.5, the original network, the anisotropic TV.
    model = build_dau_net(base_features=4, depth=3, num_outputs=9)
    load_original_checkpoint(model, prefix)
    capture = cv2.VideoCapture(video)
    for frame in result["frames"]:
        ok, image = capture.read()
        x = cv2.resize(image[..., ::-1], (40, 32), interpolation=cv2.INTER_LINEAR)
        maps = model((x[None].astype(np.float32) - 127.5) / 127.5, training=False).numpy()[0]
        tv = np.abs(np.diff(maps, axis=0)).sum() + np.abs(np.diff(maps, axis=1)).sum()
        assert frame["tv"] == pytest.approx(tv, rel=1e-2)
    capture.release()


def test_progress_counts_frames_per_second_in_its_own_words():
    import io

    from ssl_pose.training.progress import Progress

    out = io.StringIO()
    progress = Progress(10, stream=out, log_every=5, is_tty=False, unit="frames",
                        label="frame")
    for step in range(1, 11):
        progress.update(step, {})
    lines = out.getvalue().splitlines()
    assert [line.split()[:2] for line in lines] == [["frame", "5/10"], ["frame", "10/10"]]
    assert all(line.split()[3] == "frames/s" for line in lines)
    unknown = Progress(0, stream=out, is_tty=False, log_every=1)  # a video of unknown length
    assert unknown.line(1, {}, now=0.0) == "1/0 ? it/s ETA ? "
    assert unknown.line(3, {}, now=1.0).endswith("2.00 it/s ETA ? ")

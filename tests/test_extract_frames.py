"""Frame extraction: a tiny MJPG video becomes numbered PNG frames matching the label names."""
import os

import cv2
import numpy as np
import pytest

from experiments import extract_frames
from ssl_pose.data import layout


def frames():
    """Five 48x64 BGR frames: a bright square moving right on a grey level that grows."""
    out = []
    for k in range(5):
        f = np.full((48, 64, 3), 40 * k + 20, np.uint8)
        f[10:30, 8 * k:8 * k + 20] = (250, 200, 30)
        out.append(f)
    return out


def write_video(path, images):
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (64, 48))
    assert writer.isOpened()
    for image in images:
        writer.write(image)
    writer.release()


@pytest.fixture()
def video(tmp_path):
    path = str(tmp_path / "Video.avi")
    write_video(path, frames())
    return path


def test_extracts_numbered_frames_close_to_the_video(tmp_path, video):
    out = str(tmp_path / "raw")
    extract_frames.check_output(out, "test", overwrite=False)
    assert extract_frames.extract_video(video, out, "test") == 5
    assert sorted(os.listdir(out)) == [f"img_000{k}.png" for k in range(1, 6)]
    for k, expected in enumerate(frames(), start=1):
        got = cv2.imread(os.path.join(out, layout.endovis_frame_name("test", k)))
        assert got.shape == (48, 64, 3)
        # MJPG is lossy: the mean error stays within a few grey levels.
        assert np.abs(got.astype(int) - expected.astype(int)).mean() < 6


def test_first_offsets_train_names(tmp_path, video):
    out = str(tmp_path / "raw")
    extract_frames.extract_video(video, out, "train", first=3)
    assert sorted(os.listdir(out)) == [f"img_00000{k}_raw.png" for k in range(3, 8)]


def test_refuses_to_overwrite_unless_asked(tmp_path, video):
    out = str(tmp_path / "raw")
    extract_frames.extract_video(video, out, "test")
    with open(os.path.join(out, "notes.txt"), "w") as f:
        f.write("kept")
    with pytest.raises(FileExistsError,
                       match=r"holds 5 frame images \(e\.g\. img_0001\.png\).*--overwrite"):
        extract_frames.check_output(out, "test", overwrite=False)
    extract_frames.check_output(out, "test", overwrite=True)
    assert os.listdir(out) == ["notes.txt"]


def _decodable_frames(path):
    """How many frames OpenCV decodes from ``path`` before it stops."""
    capture = cv2.VideoCapture(path)
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    return count


def test_a_truncated_video_fails_unless_partial_frames_are_allowed(tmp_path, run_in_process,
                                                                   caplog):
    video = tmp_path / "Video.avi"
    write_video(str(video), frames() * 4)  # 20 frames announced
    data = video.read_bytes()
    video.write_bytes(data[:len(data) * 11 // 20])
    decodable = _decodable_frames(str(video))
    assert 0 < decodable < 20
    out = tmp_path / "raw"
    proc = run_in_process("extract_frames", f"--video={video}", f"--output={out}", "--split=test",
                          expect_ok=False)
    assert proc.returncode == 1
    assert (f"{decodable} frames written to {out} (its container announces 20)"
            in proc.stderr)
    assert proc.stderr.strip().splitlines()[-1] == (
        f"error: {video} decoded to {decodable} frames but its container announces 20 (a "
        f"truncated or damaged file?); the {decodable} frames written to {out} are kept: pass "
        "--overwrite --allow_partial to accept them, or replace the video")
    assert len(os.listdir(out)) == decodable
    accepted = run_in_process("extract_frames", f"--video={video}", f"--output={out}",
                              "--split=test", "--overwrite", "--allow_partial")
    assert len(os.listdir(out)) == decodable and "error" not in accepted.stderr
    assert f"--allow_partial keeps the {decodable} frames in {out}" in caplog.text


def test_a_whole_video_passes_the_frame_count_check(tmp_path, video):
    out = tmp_path / "raw"
    assert extract_frames.extract_video(video, str(out), "test") == 5  # announces 5 too


def test_unopenable_video_is_a_clear_error(tmp_path):
    bad = tmp_path / "Video.avi"
    bad.write_text("not a video")
    with pytest.raises(OSError, match=r"OpenCV cannot open the video .*Video\.avi"):
        extract_frames.extract_video(str(bad), str(tmp_path / "raw"), "test")
    with pytest.raises(FileNotFoundError, match=r"video .*missing\.avi not found"):
        extract_frames.extract_video(str(tmp_path / "missing.avi"), str(tmp_path / "raw"), "test")


def test_find_videos_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no Dataset1/, .*Dataset4/ folder in"):
        extract_frames.find_endovis_videos(str(tmp_path), "train", "Video.avi")
    os.makedirs(tmp_path / "Dataset2")
    with pytest.raises(FileNotFoundError,
                       match=r"Dataset2 holds 0 files matching --video_glob='Video\.avi'"):
        extract_frames.find_endovis_videos(str(tmp_path), "train", "Video.avi")


@pytest.mark.slow
def test_cli_walks_the_download_into_the_loader_layout(tmp_path, run_command):
    videos = tmp_path / "Tracking_Robotic_Testing"
    os.makedirs(videos / "Dataset2")
    write_video(str(videos / "Dataset2" / "clip.avi"), frames())
    root = tmp_path / "endovis"
    args = [f"--endovis_videos={videos}", "--split=test", f"--output={root}", "--video_glob=*.avi"]
    result = run_command("extract_frames", *args)
    assert "test Dataset2: 5 frames written" in result.stderr
    frame_dir = layout.endovis_frame_dir(str(root), "test", 2)
    assert sorted(os.listdir(frame_dir)) == [f"img_000{k}.png" for k in range(1, 6)]
    again = run_command("extract_frames", *args, expect_ok=False)
    assert again.returncode != 0 and "pass --overwrite" in again.stderr


def test_the_label_folder_is_read_before_any_frame_is_written(tmp_path, run_in_process):
    videos = tmp_path / "Tracking_Robotic_Testing"
    os.makedirs(videos / "Dataset2")
    write_video(str(videos / "Dataset2" / "Video.avi"), frames())
    labels, root = tmp_path / "labels", tmp_path / "endovis"
    labels.mkdir()
    args = [f"--endovis_videos={videos}", "--split=test", f"--output={root}",
            f"--endovis_labels={labels}"]
    proc = run_in_process("extract_frames", *args, expect_ok=False)
    missing = layout.endovis_label_file(str(labels), "test", 2)
    assert proc.returncode == 1 and (f"--endovis_labels={labels}: cannot read {missing} (No "
                                     "such file or directory)") in proc.stderr, proc.stderr
    assert not root.exists()
    os.makedirs(os.path.dirname(missing), exist_ok=True)
    with open(missing, "w") as f:
        f.write('[{"filename": "img_0001.png"}, {"filename": "img_0002.png"}]')
    run_in_process("extract_frames", *args)
    assert len(os.listdir(layout.endovis_frame_dir(str(root), "test", 2))) == 5

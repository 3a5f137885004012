import cv2
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.data import images


@pytest.fixture
def frames(tmp_path):
    """A good PNG, a good JPEG, a truncated PNG, an empty file, a text file, a missing path."""
    image = np.zeros((6, 8, 3), np.uint8)
    image[:, 4:] = (10, 200, 30)  # BGR on disk
    good_png, good_jpg = tmp_path / "a.png", tmp_path / "b.jpg"
    cv2.imwrite(str(good_png), image)
    cv2.imwrite(str(good_jpg), image)
    truncated = tmp_path / "c.png"
    truncated.write_bytes(good_png.read_bytes()[:-20])
    empty = tmp_path / "d.png"
    empty.write_bytes(b"")
    text = tmp_path / "e.png"
    text.write_text("not an image at all")
    return [str(p) for p in (good_png, good_jpg, truncated, empty, text, tmp_path / "f.png")]


def test_scan_reports_each_bad_file_with_its_reason(frames):
    problems = images.scan_images(frames)
    assert [(p.path, p.reason) for p in problems] == [
        (frames[2], "PNG is truncated (no IEND chunk)"),
        (frames[3], "file is empty"),
        (frames[4], "not a PNG, JPEG or BMP file"),
        (frames[5], "file does not exist"),
    ]


def test_load_frame_is_rgb_in_unit_range_at_input_size(frames):
    image = images.load_frame(tf.constant(frames[0]), (3, 4)).numpy()
    assert image.shape == (3, 4, 3)
    # Left half black -> -1; right half RGB (30, 200, 10) -> (v - 127.5) / 127.5.
    np.testing.assert_allclose(image[0, 0], [-1, -1, -1])
    np.testing.assert_allclose(image[0, 3], (np.array([30, 200, 10]) - 127.5) / 127.5, atol=1e-6)

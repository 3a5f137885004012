"""Frame files: a cheap integrity scan before a run, and decode + resize + normalise in TF.

A long run must never die on one bad frame nor drop one silently. ``scan_images`` checks every
file before work starts (exists, non-empty, a PNG/JPEG/BMP signature, and for PNG/JPEG the end
marker, which catches truncated writes) without decoding; the pipeline then skips what it
reports, counted and logged. Anything the scan cannot see (a corrupt body) is dropped at decode
time by ``tf.data`` ``ignore_errors`` with a logged warning naming the error.
"""
from __future__ import annotations

import dataclasses
import os

import tensorflow as tf

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"
_JPEG_SIGNATURE = b"\xff\xd8"
_JPEG_END = b"\xff\xd9"
_BMP_SIGNATURE = b"BM"


@dataclasses.dataclass(frozen=True)
class ImageProblem:
    """A frame file that a run skips, and why."""

    path: str
    reason: str


def check_image_file(path: str) -> str | None:
    """Reason why ``path`` is not a readable PNG/JPEG/BMP frame, or None when it looks fine."""
    try:
        size = os.path.getsize(path)
    except OSError:
        return "file does not exist"
    if size == 0:
        return "file is empty"
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(max(0, size - 16))
        tail = f.read()
    if head.startswith(_PNG_SIGNATURE):
        return None if _PNG_END in tail else "PNG is truncated (no IEND chunk)"
    if head.startswith(_JPEG_SIGNATURE):
        return None if _JPEG_END in tail else "JPEG is truncated (no end-of-image marker)"
    if head.startswith(_BMP_SIGNATURE):
        return None
    return "not a PNG, JPEG or BMP file"


def scan_images(paths) -> list[ImageProblem]:
    """Check every path with :func:`check_image_file`; the problems found, in input order."""
    problems = []
    for path in paths:
        reason = check_image_file(path)
        if reason is not None:
            problems.append(ImageProblem(path, reason))
    return problems


def load_frame(path: tf.Tensor, input_size: tuple[int, int]) -> tf.Tensor:
    """Read one frame file and return float32 ``(H, W, 3)`` RGB in [-1, 1] at ``input_size``.

    Bilinear resize with half-pixel centres (as OpenCV's ``INTER_LINEAR``, REFERENCE.md section
    2), then ``(v - 127.5) / 127.5``. Grey or RGBA files are converted to RGB.
    """
    image = tf.io.decode_image(tf.io.read_file(path), channels=3, expand_animations=False)
    return normalise(resize(image, input_size))


def resize(image: tf.Tensor, input_size: tuple[int, int]) -> tf.Tensor:
    """Bilinear resize of ``(..., h, w, c)`` to ``input_size`` (height, width), float32."""
    return tf.image.resize(image, input_size, method="bilinear", antialias=False)


def normalise(image: tf.Tensor) -> tf.Tensor:
    """Pixel values 0..255 -> [-1, 1] as ``(v - 127.5) / 127.5``, float32."""
    return (tf.cast(image, tf.float32) - 127.5) / 127.5

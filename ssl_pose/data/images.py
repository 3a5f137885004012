"""Frame files: an integrity scan before a run, a resized-frame cache, decode + normalise in TF.

A long run must never die on one bad frame nor drop one silently. ``scan_images`` checks every
file before work starts (exists, non-empty, a PNG/JPEG/BMP signature, and for PNG/JPEG the end
marker, which catches truncated writes) without decoding; the pipeline then skips what it
reports, counted and logged. Anything the scan cannot see (a corrupt body) is dropped at decode
time by ``tf.data`` ``ignore_errors`` with a logged warning naming the error.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os

import numpy as np
import tensorflow as tf
from absl import logging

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


def load_frame(path: tf.Tensor, input_size: tuple[int, int], window=None) -> tf.Tensor:
    """Read one frame file and return float32 ``(H, W, 3)`` RGB in [-1, 1] at ``input_size``.

    Bilinear resize with half-pixel centres (as OpenCV's ``INTER_LINEAR``, docs/method.md section
    2), rounded to 8 bits as OpenCV's resize of a uint8 frame is (so cached and uncached frames
    are identical, see ``cache_frames``), then ``(v - 127.5) / 127.5``. Grey or RGBA files are
    converted to RGB. ``window`` (x0, y0, x1, y1), x1 / y1 exclusive: cut that pixel window
    out of the frame before resizing (RMIT bounding-box crops, Table 2).
    """
    return normalise(_decoded(path, input_size, window))


def _decoded(path, input_size, window=None) -> tf.Tensor:
    """uint8 ``(H, W, 3)``: decode, cut ``window`` if given, resize, round."""
    image = tf.io.decode_image(tf.io.read_file(path), channels=3, expand_animations=False)
    if window is not None:
        w = tf.cast(window, tf.int32)
        image = image[w[1]:w[3], w[0]:w[2]]
    return _to_uint8(resize(image, input_size))


def network_input(image, input_size: tuple[int, int]) -> tf.Tensor:
    """Decoded uint8 RGB ``(..., h, w, 3)`` frames -> float32 network inputs at ``input_size``
    in [-1, 1], as ``load_frame`` makes them from a file (resize, round to 8 bits, normalise)."""
    return normalise(_to_uint8(resize(image, input_size)))


def resize(image: tf.Tensor, input_size: tuple[int, int]) -> tf.Tensor:
    """Bilinear resize of ``(..., h, w, c)`` to ``input_size`` (height, width), float32."""
    return tf.image.resize(image, input_size, method="bilinear", antialias=False)


def normalise(image: tf.Tensor) -> tf.Tensor:
    """Pixel values 0..255 -> [-1, 1] as ``(v - 127.5) / 127.5``, float32."""
    return (tf.cast(image, tf.float32) - 127.5) / 127.5


CACHE_ENV = "SSL_POSE_CACHE_DIR"
_CACHE_VERSION = 1


def default_cache_dir() -> str:
    """``$SSL_POSE_CACHE_DIR``, else ``~/.cache/ssl_pose/frames``."""
    return os.environ.get(CACHE_ENV) or os.path.join(
        os.path.expanduser("~"), ".cache", "ssl_pose", "frames")


def cache_file(path: str, input_size, cache_dir: str, window=None) -> str:
    """Where the resized frame of ``path`` lives in the cache (keyed by path, size, mtime and
    the cut ``window``, if any)."""
    stat = os.stat(path)
    cut = "" if window is None else "|" + ",".join(str(int(v)) for v in window)
    key = f"{os.path.abspath(path)}|{stat.st_size}|{stat.st_mtime_ns}|{_CACHE_VERSION}{cut}"
    digest = hashlib.sha1(key.encode()).hexdigest()
    h, w = input_size
    return os.path.join(cache_dir, f"{h}x{w}", digest[:2], digest[2:] + ".u8")


def cache_frames(paths, input_size, cache_dir: str, what: str = "frames", windows=None):
    """Decode and resize every frame once into a raw uint8 cache; (cache paths, problems).

    Frames are stored as raw ``(H, W, 3)`` uint8 at ``input_size`` (what ``load_frame``
    computes before normalising), so training reads them with ``tf.io.decode_raw`` instead of
    decoding a full-size PNG per sample. Entries are keyed by the source path, size and
    modification time and written atomically; frames that fail to decode are returned as
    problems (and get no cache path). Missing entries are built in parallel with tf.data.
    ``windows``: one (x0, y0, x1, y1) pixel window per frame to cut before resizing.
    """
    paths = list(paths)
    windows = None if windows is None else np.asarray(windows, np.int64).reshape(-1, 4)
    targets = [cache_file(p, input_size, cache_dir, None if windows is None else windows[i])
               for i, p in enumerate(paths)]
    todo = [i for i, t in enumerate(targets) if not os.path.exists(t)]
    failed = set()
    if todo:
        logging.info("caching %d of %d %s at %dx%d in %s", len(todo), len(paths), what,
                     input_size[0], input_size[1], cache_dir)
        size = tuple(int(v) for v in input_size)

        cuts = np.zeros((len(paths), 4), np.int64) if windows is None else windows

        def decode(i, path, window):
            return i, _decoded(path, size, None if windows is None else window)

        ds = tf.data.Dataset.from_tensor_slices((tf.constant(todo, tf.int64),
                                                 tf.constant([paths[i] for i in todo]),
                                                 tf.constant(cuts[todo])))
        ds = ds.map(decode, num_parallel_calls=tf.data.AUTOTUNE).ignore_errors(log_warning=True)
        done = set()
        for i, pixels in ds.as_numpy_iterator():
            os.makedirs(os.path.dirname(targets[i]), exist_ok=True)
            tmp = f"{targets[i]}.tmp{os.getpid()}"
            with open(tmp, "wb") as f:
                f.write(pixels.tobytes())
            os.replace(tmp, targets[i])
            done.add(int(i))
        failed = set(todo) - done
    problems = [ImageProblem(paths[i], "image could not be decoded") for i in sorted(failed)]
    return [None if i in failed else t for i, t in enumerate(targets)], problems


def load_cached_frame(path: tf.Tensor, input_size: tuple[int, int]) -> tf.Tensor:
    """A frame from :func:`cache_frames`' cache: float32 ``(H, W, 3)`` in [-1, 1]."""
    h, w = input_size
    pixels = tf.reshape(tf.io.decode_raw(tf.io.read_file(path), tf.uint8), (h, w, 3))
    return normalise(pixels)


def _to_uint8(image: tf.Tensor) -> tf.Tensor:
    """Round a resized 0..255 float image to uint8, as OpenCV's resize of a uint8 frame."""
    return tf.cast(tf.clip_by_value(tf.round(image), 0.0, 255.0), tf.uint8)

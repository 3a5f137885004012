"""Frames of a user's video, frame folder or glob, decoded in order, and an overlay video.

``open_frames(path)`` takes a video file (anything OpenCV's ``VideoCapture`` reads), a folder
of frame images (its image files, sorted by name) or a glob of image files (sorted), and
returns a ``FrameSource``. Frame ``i`` (0-based) is the i-th frame in decoding order (video) or
the i-th file of the sorted list. ``FrameSource.read(start)`` yields a ``Frame`` per frame from
``start`` on: its pixels as OpenCV decodes them (uint8 ``(H, W, 3)`` BGR), or None with the
reason when that frame cannot be decoded, so that a caller skips it knowingly.
"""
from __future__ import annotations

import dataclasses
import glob
import os
from typing import Iterator

import cv2
import numpy as np

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
GLOB_CHARACTERS = "*?["
MAX_FAILED_GRABS = 25  # failed grabs in a row that end a video (``_read_video``)


@dataclasses.dataclass(frozen=True)
class Frame:
    """Frame ``index`` of a source: ``image`` uint8 ``(H, W, 3)`` BGR, or None and ``problem``
    (why it could not be decoded); ``path`` its file for a folder or glob, None for a video."""

    index: int
    image: np.ndarray | None
    path: str | None = None
    problem: str = ""


class FrameSource:
    """The frames of one input (module docstring).

    ``kind``: "video", "folder" or "glob"; ``paths``: the frame files (folder, glob), None for
    a video; ``announced``: the frame count the video container announces, or the number of
    files; None when a container announces none.
    """

    def __init__(self, path: str, kind: str, paths: list[str] | None = None,
                 announced: int | None = None):
        self.path, self.kind, self.paths, self.announced = path, kind, paths, announced

    def read(self, start: int = 0) -> Iterator[Frame]:
        """``Frame`` ``start``, ``start + 1``, ... to the last one."""
        if self.paths is not None:
            for index in range(start, len(self.paths)):
                yield _read_file(index, self.paths[index])
            return
        yield from _read_video(self.path, start)


def _read_file(index: int, path: str) -> Frame:
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    return Frame(index, image, path, "" if image is not None else
                 "OpenCV cannot decode the file")


def open_capture(path: str) -> cv2.VideoCapture:
    """An opened ``cv2.VideoCapture`` of ``path``; OSError naming it when OpenCV cannot open it."""
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
        capture.release()
        raise OSError(f"OpenCV cannot open {path} as a video (not a video, or a codec this "
                      "OpenCV build lacks)")
    return capture


def _read_video(path: str, start: int) -> Iterator[Frame]:
    """Frames of a video in decoding order from ``start``: the frames before it are grabbed
    (demuxed) and not decoded. A frame that OpenCV cannot grab or decode is yielded without an
    image; the next grab reads the frame after it. The video ends at the first failed grab at
    or past the frame count the container announces, or after ``MAX_FAILED_GRABS`` failed
    grabs in a row; every failed grab before that, within the announced count, is a frame
    that cannot be read, the last ones of the video too (a damaged end, or a container that
    announces more frames than it holds)."""
    capture = open_capture(path)
    announced = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    try:
        index, failed = 0, []
        while True:
            if not capture.grab():
                if index >= announced or len(failed) >= MAX_FAILED_GRABS:
                    yield from _unreadable(failed, start)
                    return
                failed.append(index)
                index += 1
                continue
            yield from _unreadable(failed, start)
            failed = []
            if index >= start:
                ok, image = capture.retrieve()
                decoded = ok and image is not None
                yield Frame(index, image if decoded else None, None,
                            "" if decoded else "OpenCV cannot decode the frame")
            index += 1
    finally:
        capture.release()


def _unreadable(indices: list[int], start: int) -> Iterator[Frame]:
    """A ``Frame`` without an image for each video frame of ``indices`` from ``start`` on,
    whose grab failed."""
    for i in indices:
        if i >= start:
            yield Frame(i, None, None, "OpenCV cannot read the frame")


def frame_files(pattern: str) -> list[str]:
    """The image files (``IMAGE_EXTENSIONS``, any case) of a folder, or matched by a glob,
    sorted by path."""
    paths = (glob.glob(os.path.join(glob.escape(pattern), "*")) if os.path.isdir(pattern)
             else glob.glob(pattern))
    return sorted(p for p in paths if os.path.isfile(p)
                  and os.path.splitext(p)[1].lower() in IMAGE_EXTENSIONS)


def open_frames(path: str) -> FrameSource:
    """The ``FrameSource`` of ``path``: a folder, a glob (a path that does not exist and
    holds one of ``*?[``) or a video file. ValueError naming ``path`` when it does not exist,
    cannot be read, or a folder or glob holds no image file; OSError when OpenCV cannot
    open the video."""
    if os.path.isdir(path) or (not os.path.exists(path)
                               and any(c in path for c in GLOB_CHARACTERS)):
        kind = "folder" if os.path.isdir(path) else "glob"
        paths = frame_files(path)
        if not paths:
            raise ValueError(f"--input={path}: the {kind} holds no image file "
                             f"({', '.join(IMAGE_EXTENSIONS)})")
        return FrameSource(path, kind, paths, len(paths))
    if not os.path.isfile(path):
        raise ValueError(f"--input={path}: no such video file, frame folder or glob")
    if not os.access(path, os.R_OK):
        raise ValueError(f"--input={path}: the file is not readable")
    capture = open_capture(path)
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    capture.release()
    return FrameSource(path, "video", None, count if count > 0 else None)


def video_fps(source: FrameSource, default: float = 25.0) -> float:
    """The frame rate a video announces, else ``default`` (folders, globs, none announced)."""
    if source.kind != "video":
        return default
    capture = open_capture(source.path)
    fps = capture.get(cv2.CAP_PROP_FPS)
    capture.release()
    return float(fps) if fps and fps > 0 else default


class VideoWriter:
    """A video written frame by frame (uint8 BGR ``(H, W, 3)``) with the ``fourcc`` codec
    ("mp4v" for .mp4, "MJPG" for .avi); frames of another size than the first are resized to
    it. ``close`` releases the file."""

    def __init__(self, path: str, fps: float, fourcc: str = "mp4v"):
        self.path, self.fps, self.fourcc = path, fps, fourcc
        self._writer, self.size, self.frames = None, None, 0

    def write(self, image: np.ndarray) -> None:
        if self._writer is None:
            self.size = (image.shape[1], image.shape[0])
            self._writer = cv2.VideoWriter(self.path, cv2.VideoWriter_fourcc(*self.fourcc),
                                           self.fps, self.size)
            if not self._writer.isOpened():
                raise OSError(f"OpenCV cannot write the video {self.path}")
        if (image.shape[1], image.shape[0]) != self.size:
            image = cv2.resize(image, self.size, interpolation=cv2.INTER_AREA)
        self._writer.write(np.ascontiguousarray(image))
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()


def copy_frames(paths: list[str], writer: VideoWriter) -> int:
    """Writes every frame of the videos ``paths``, in order, to ``writer``; returns the count."""
    count = 0
    for path in paths:
        capture = open_capture(path)
        try:
            ok, image = capture.read()
            while ok:
                writer.write(image)
                count += 1
                ok, image = capture.read()
        finally:
            capture.release()
    return count

"""What the single- and multi-instrument parsers share: the result type, input checks, blur."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from ssl_pose import coords
from ssl_pose.postprocess.settings import BLUR_BORDERS, PostprocessSettings


@dataclasses.dataclass(frozen=True, eq=False)
class Instrument:
    """One parsed instrument.

    Attributes:
      keypoints: float64 ``(n_joints, 2)`` (x, y) in ORIGINAL-frame pixels, joints in
        ``DatasetSpec.joint_names`` order, NaN for a joint the parse did not find.
      score: the parse's confidence (see the parser that made it); larger is better.
    """

    keypoints: np.ndarray
    score: float


def check_maps(maps, num_channels: int, what: str) -> np.ndarray:
    """``maps`` as a float32 ``(H, W, num_channels)`` array, or a ValueError saying why not."""
    maps = np.asarray(maps)
    if maps.ndim != 3 or maps.shape[-1] != num_channels:
        raise ValueError(
            f"{what}: expected maps of shape (height, width, {num_channels}), got {maps.shape}")
    if not np.issubdtype(maps.dtype, np.number):
        raise ValueError(f"{what}: expected numeric maps, got dtype {maps.dtype}")
    maps = maps.astype(np.float32, copy=False)
    if not np.isfinite(maps).all():
        raise ValueError(f"{what}: maps contain NaN or Inf "
                         f"({np.count_nonzero(~np.isfinite(maps))} values)")
    return maps


def resolve_sizes(maps: np.ndarray, spec, input_size, frame_size):
    """(input_size, frame_size) as (height, width); input_size must be the maps' own size."""
    if input_size is None:
        input_size = maps.shape[:2]
    elif tuple(input_size) != maps.shape[:2]:
        raise ValueError(f"input_size={tuple(input_size)} does not match the maps' size "
                         f"{maps.shape[:2]}")
    return tuple(input_size), tuple(spec.frame_size if frame_size is None else frame_size)


# Magnitudes below this are set to 0 before blurring: far below any threshold, and it keeps the
# blur out of subnormal floats (rendered target maps hold many; they make OpenCV ~50x slower).
_FLUSH_BELOW = np.float32(1e-30)
_LARGEST_FLUSHED = float(np.nextafter(_FLUSH_BELOW, np.float32(0)))


def flushed_copy(maps, channels: slice = slice(None)) -> np.ndarray:
    """A C-contiguous float32 copy of ``maps[..., channels]`` of ``(H, W, C)`` maps, with values
    of magnitude below 1e-30 set to 0.

    OpenCV gathers the channels (``cv2.mixChannels``, about twice as fast as numpy's strided
    copy of a channel slice) and finds the small values (``cv2.inRange``; network outputs
    seldom hold any, rendered targets many).
    """
    maps = np.asarray(maps, dtype=np.float32)
    picked = range(maps.shape[-1])[channels]
    out = np.empty(maps.shape[:2] + (len(picked),), np.float32)
    if out.size == 0:
        return out
    cv2.mixChannels([maps], [out], [index for pair in enumerate(picked) for index in pair[::-1]])
    rows = out.reshape(out.shape[0], -1)
    small = cv2.inRange(rows, -_LARGEST_FLUSHED, _LARGEST_FLUSHED)
    if cv2.countNonZero(small):
        rows[small != 0] = 0.0
    return out


def blur_flushed(src: np.ndarray, ksize: int, settings: PostprocessSettings) -> np.ndarray:
    """OpenCV Gaussian blur of every channel of a ``flushed_copy`` ``(H, W, C)``, with the sigma
    and border of ``settings``."""
    out = cv2.GaussianBlur(src, (ksize, ksize), settings.blur_sigma,
                           borderType=BLUR_BORDERS[settings.blur_border])
    return out.reshape(src.shape)


def gaussian_blur(maps: np.ndarray, ksize: int, settings: PostprocessSettings,
                  channels: slice = slice(None)) -> np.ndarray:
    """``blur_flushed`` of ``flushed_copy(maps, channels)``: values of magnitude below 1e-30
    count as 0; ``maps`` is not modified."""
    return blur_flushed(flushed_copy(maps, channels), ksize, settings)


def to_frame(rows_cols: np.ndarray, input_size, frame_size) -> np.ndarray:
    """Map ``(..., 2)`` (row, col) map pixels to (x, y) original-frame pixels (float64)."""
    rc = np.asarray(rows_cols, dtype=np.float64)
    return coords.input_to_frame(rc[..., ::-1], frame_size, input_size)

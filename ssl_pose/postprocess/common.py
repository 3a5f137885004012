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
        raise ValueError(f"{what}: maps contain NaN or Inf ({np.count_nonzero(~np.isfinite(maps))} values)")
    return maps


def resolve_sizes(maps: np.ndarray, spec, input_size, frame_size):
    """(input_size, frame_size) as (height, width); input_size must be the maps' own size."""
    if input_size is None:
        input_size = maps.shape[:2]
    elif tuple(input_size) != maps.shape[:2]:
        raise ValueError(f"input_size={tuple(input_size)} does not match the maps' size {maps.shape[:2]}")
    return tuple(input_size), tuple(spec.frame_size if frame_size is None else frame_size)


# Magnitudes below this are set to 0 before blurring: far below any threshold, and it keeps the
# blur out of subnormal floats (rendered target maps hold many; they make OpenCV ~10x slower).
_FLUSH_BELOW = 1e-30


def flushed_copy(maps) -> np.ndarray:
    """A C-contiguous float32 copy of ``maps`` with values of magnitude below 1e-30 set to 0."""
    out = np.array(maps, dtype=np.float32, order="C")
    out[np.abs(out) < _FLUSH_BELOW] = 0.0
    return out


def blur_flushed(src: np.ndarray, ksize: int, settings: PostprocessSettings) -> np.ndarray:
    """OpenCV Gaussian blur of every channel of a ``flushed_copy`` ``(H, W, C)``, with the sigma
    and border of ``settings``."""
    out = cv2.GaussianBlur(src, (ksize, ksize), settings.blur_sigma,
                           borderType=BLUR_BORDERS[settings.blur_border])
    return out.reshape(src.shape)


def gaussian_blur(maps: np.ndarray, ksize: int, settings: PostprocessSettings) -> np.ndarray:
    """``blur_flushed`` of ``flushed_copy(maps)``: values of magnitude below 1e-30 count as 0;
    ``maps`` is not modified."""
    return blur_flushed(flushed_copy(maps), ksize, settings)


def to_frame(rows_cols: np.ndarray, input_size, frame_size) -> np.ndarray:
    """Map ``(..., 2)`` (row, col) map pixels to (x, y) original-frame pixels (float64)."""
    rc = np.asarray(rows_cols, dtype=np.float64)
    return coords.input_to_frame(rc[..., ::-1], frame_size, input_size)

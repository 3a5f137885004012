"""The one pair of mappings between original-frame and network-input pixel coordinates.

OpenCV's and tf.image's bilinear resize align pixel centres, so a point ``x`` of the original
frame sits at ``(x + 0.5) / s - 0.5`` in an image downscaled by ``s`` and a prediction ``x'``
maps back to ``(x' + 0.5) * s - 0.5`` (docs/method.md section 2). Targets, predictions and metrics
all go through these two functions; ``s`` is per axis: ``frame_size / input_size``.

Coordinates are ``(x, y)`` = (column, row) in pixels, last axis of size 2. NaN (a missing joint)
stays NaN.
"""
from __future__ import annotations

import numpy as np


def scale_factors(frame_size: tuple[int, int], input_size: tuple[int, int]) -> np.ndarray:
    """Per-axis scale ``(s_x, s_y)`` from input pixels to frame pixels.

    Args:
      frame_size: (height, width) of the original frame.
      input_size: (height, width) of the network input.
    """
    (fh, fw), (ih, iw) = frame_size, input_size
    return np.array([fw / iw, fh / ih], dtype=np.float64)


def frame_to_input(xy, frame_size, input_size) -> np.ndarray:
    """Map ``(..., 2)`` (x, y) original-frame pixels to network-input pixels."""
    s = scale_factors(frame_size, input_size)
    return (np.asarray(xy, dtype=np.float64) + 0.5) / s - 0.5


def input_to_frame(xy, frame_size, input_size) -> np.ndarray:
    """Map ``(..., 2)`` (x, y) network-input pixels back to original-frame pixels."""
    s = scale_factors(frame_size, input_size)
    return (np.asarray(xy, dtype=np.float64) + 0.5) * s - 0.5

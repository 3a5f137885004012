"""Single-instrument parse (RMIT): blur each joint map, take its arg-max (docs/method.md s. 5)."""
from __future__ import annotations

import numpy as np

from ssl_pose.postprocess.common import (
    Instrument,
    check_maps,
    gaussian_blur,
    resolve_sizes,
    to_frame,
)
from ssl_pose.postprocess.settings import PostprocessSettings


def parse_single(maps, spec, settings: PostprocessSettings = PostprocessSettings(),
                 input_size=None, frame_size=None) -> list[Instrument]:
    """The one instrument of a frame: per joint, the arg-max pixel of its blurred map.

    Args:
      maps: float ``(H, W, C)`` network output at input resolution; ``C`` is
        ``spec.num_joints`` or ``spec.num_maps`` (connection maps, if any, are ignored).
      spec: the DatasetSpec.
      settings: ``single_blur_ksize``, ``blur_sigma``, ``blur_border`` are used (5x5,
        OpenCV's sigma 1.1, zeros beyond the edge).
      input_size: (height, width) of the maps; defaults to (and must equal) ``maps.shape[:2]``.
      frame_size: (height, width) of the frame the coordinates are mapped to; defaults to
        ``spec.frame_size`` (pass the crop size to get crop pixels).

    Returns:
      ``[Instrument]`` with every joint present, keypoints (x, y) in frame pixels (pixel-centre
      mapping ``ssl_pose.coords.input_to_frame``) and score = mean of the joints' blurred peak
      values. Ties of the arg-max go to the first pixel in raster order, as OpenCV's minMaxLoc.
    """
    maps = np.asarray(maps)
    channels = (spec.num_maps if maps.ndim == 3 and maps.shape[-1] == spec.num_maps
                else spec.num_joints)
    maps = check_maps(maps, channels, f"parse_single({spec.name})")
    input_size, frame_size = resolve_sizes(maps, spec, input_size, frame_size)
    blurred = gaussian_blur(maps, settings.single_blur_ksize, settings, slice(0, spec.num_joints))
    h, w, j = blurred.shape
    flat = blurred.reshape(h * w, j)
    best = flat.argmax(axis=0)
    peaks = flat[best, np.arange(j)]
    rows_cols = np.stack([best // w, best % w], axis=-1)
    return [Instrument(keypoints=to_frame(rows_cols, input_size, frame_size),
                       score=float(peaks.mean()))]

"""Total-variation confidence of output maps (docs/method.md section 4).

``V(y) = sum_c sum_ij |y[i+1,j,c] - y[i,j,c]| + |y[i,j+1,c] - y[i,j,c]|``: the anisotropic total
variation of one image over all its channels, computed on the raw network output at network
resolution (equal to ``tf.image.total_variation``). Low TV means flat maps, i.e. low confidence.

The absolute thresholds are stated for each dataset's own paper outputs
(``paper_output_size``): 1000 (multi-instrument frames) and 400 (single-instrument frames), the
paper's, and the original code's 700 (the lower end of the uncertain band), for EndoVis's
256 x 320 x 9 outputs; 400 for RMIT's 288 x 384 x 4. The TV of a fixed-shape peak
(a blob whose size is a fixed fraction of the frame) grows linearly with the image scale: its
pixel differences shrink as 1/s while their number grows as s**2. ``scale_tv_threshold``
applies that rule to move a threshold to another output size. Thresholds are not rescaled for a
different channel count.
"""
from __future__ import annotations

import math

import numpy as np
import tensorflow as tf

from ssl_pose import config


def paper_output_size(spec: config.DatasetSpec, crops: bool = False) -> tuple[int, int]:
    """(height, width) of the outputs for which the paper states ``spec``'s post-processing
    sizes and TV thresholds: the dataset's paper input (``spec.input_size``: EndoVis 256 x 320,
    RMIT 288 x 384), or Table 2's bounding-box crops (128 x 128) with ``crops``."""
    return tuple(config.CROP_INPUT_SIZE) if crops else tuple(spec.input_size)


def _rank_error(shape) -> ValueError:
    return ValueError(f"total variation expects maps of shape (H, W, C) or (B, H, W, C), "
                      f"got shape {tuple(shape)}")


def total_variation(maps) -> tf.Tensor:
    """Anisotropic TV of (B, H, W, C) maps -> float32 (B,), or of (H, W, C) -> float32 scalar.

    Sums absolute vertical and horizontal neighbour differences over all channels; works
    eagerly and inside ``tf.function`` (the rank must be static).
    """
    maps = tf.convert_to_tensor(maps)
    rank = maps.shape.rank
    if rank not in (3, 4):
        raise _rank_error(maps.shape)
    maps = tf.cast(maps, tf.float32)
    batched = maps if rank == 4 else maps[tf.newaxis]
    vertical = tf.reduce_sum(tf.abs(batched[:, 1:] - batched[:, :-1]), axis=[1, 2, 3])
    horizontal = tf.reduce_sum(tf.abs(batched[:, :, 1:] - batched[:, :, :-1]), axis=[1, 2, 3])
    tv = vertical + horizontal
    return tv if rank == 4 else tv[0]


def total_variation_np(maps) -> np.ndarray | np.float64:
    """NumPy twin of ``total_variation``: (B, H, W, C) -> float64 (B,), (H, W, C) -> float64."""
    maps = np.asarray(maps, dtype=np.float64)
    if maps.ndim not in (3, 4):
        raise _rank_error(maps.shape)
    axes = tuple(range(maps.ndim - 3, maps.ndim))
    vertical = np.abs(np.diff(maps, axis=-3)).sum(axis=axes)
    horizontal = np.abs(np.diff(maps, axis=-2)).sum(axis=axes)
    return vertical + horizontal


def scale_tv_threshold(threshold: float, from_size=None, to_size=None) -> float:
    """Moves a TV threshold set for ``from_size`` outputs to ``to_size`` outputs.

    Sizes are (height, width) in output pixels; ``from_size`` is the size the threshold is
    stated for (``paper_output_size`` for the paper's), ``to_size`` the outputs' own. The factor
    is the side-length ratio ``to / from`` (TV of a fixed-shape peak is linear in the image
    scale); for sizes of different aspect ratios it is ``sqrt(to_area / from_area)``, the
    geometric mean of the two side ratios (which equals the side ratio for proportional sizes).
    """
    for name, size in (("from_size", from_size), ("to_size", to_size)):
        if size is None:
            raise ValueError(f"scale_tv_threshold needs {name}=(height, width) of the outputs")
    for name, size in (("from_size", from_size), ("to_size", to_size)):
        if len(size) != 2 or any(not isinstance(v, (int, np.integer)) or v < 2 for v in size):
            raise ValueError(f"{name} must be (height, width) with integers >= 2, got {size!r}")
    factor = math.sqrt((to_size[0] * to_size[1]) / (from_size[0] * from_size[1]))
    return float(threshold) * factor

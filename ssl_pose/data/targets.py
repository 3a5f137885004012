"""Target maps rendered on the fly from keypoints (docs/method.md section 2).

One joint map per joint and one connection map per limb (``spec.limbs``), in that channel order,
rendered directly at the network input size. Every distance is measured in ORIGINAL-frame
pixels: the centre of input pixel ``(x, y)`` sits at ``((x + 0.5) * s_x - 0.5,
(y + 0.5) * s_y - 0.5)`` in the frame (the pixel-centre convention of ``ssl_pose.coords``), so
``sigma`` keeps its published meaning (20 frame px) at any input size.

Pure TensorFlow, vectorised over pixels, instruments and limbs: usable eagerly, inside a
``tf.function`` or a ``tf.data`` map, and in exported graphs.
"""
from __future__ import annotations

import math

import tensorflow as tf

from ssl_pose import coords
from ssl_pose.config import DatasetSpec


def render_targets(keypoints, spec: DatasetSpec, input_size, scale=None) -> tf.Tensor:
    """Render the joint and connection maps of one frame or a batch of frames.

    Joint map of joint j: ``sum_i exp(-d_ij^2 / sigma^2)`` with ``d_ij`` the distance from the
    pixel centre to joint j of instrument i (``sigma^2``, not ``2 sigma^2``: peak 1, value
    ``exp(-1)`` at one sigma). Connection map of limb ``(p1, p2)``: ``sum_i exp(-d^2 / sigma^2)``
    with ``d`` the perpendicular distance to the line through ``p1`` and ``p2`` of the same
    instrument i, kept only where the distance to the limb's midpoint is at most
    ``floor(|p1 p2| / 2) + floor(sigma / 2)`` (the disk boundary belongs to the disk).
    A limb with a missing endpoint contributes nothing (the instrument's other limbs still do);
    a degenerate limb (``p1 == p2``, no direction) contributes nothing either.

    Defects of the original implementation that are deliberately NOT reproduced:
      * its disk mask compared the centre ``(x, y)`` against ``(row, col)`` grid coordinates,
        erasing most of many connection maps; here the disk is tested in ``(x, y)``;
      * it paired joints into limbs by annotation order; here limbs join joints of the same
        instrument (row ``i`` of ``keypoints``, i.e. the same tool id);
      * it drew no limb at all for an instrument with a missing joint; here only the limbs
        touching the missing joint are absent.
    The original also rendered at full resolution into float32 ``.npy`` files and resized them
    bilinearly to the input size; these maps are rendered directly at the input size.

    Args:
      keypoints: float32 ``(..., I, J, 2)``, ``(x, y)`` in INPUT-resolution pixels of
        ``input_size``; NaN marks a missing joint, an all-NaN row a padded (absent) instrument.
        ``J`` must equal ``spec.num_joints``.
      spec: the dataset spec (joints, limbs, ``sigma`` in frame px, ``frame_size``).
      input_size: ``(height, width)`` of the maps, pixels.
      scale: optional per-axis ``(s_x, s_y)`` frame pixels per input pixel, shape ``(2,)`` or
        ``(..., 2)`` matching the batch dimensions of ``keypoints``. Default
        ``spec.frame_size / input_size``; pass it when a crop rather than the whole frame was
        resized to ``input_size`` (RMIT bounding-box crops).

    Returns:
      float32 ``(..., H, W, spec.num_maps)``: joint maps then connection maps.

    Raises:
      ValueError: if the keypoint shape does not match the spec or ``input_size`` is invalid.
    """
    keypoints = tf.convert_to_tensor(keypoints, tf.float32)
    shape = keypoints.shape
    if shape.rank is None or shape.rank < 3 or shape[-1] != 2 or shape[-2] != spec.num_joints:
        raise ValueError(
            f"keypoints must have shape (..., instruments, {spec.num_joints}, 2) for "
            f"{spec.name}; got {shape} (see ssl_pose/data/targets.py)"
        )
    height, width = (int(v) for v in input_size)
    if height <= 0 or width <= 0:
        raise ValueError(f"input_size must be positive (height, width); got {input_size}")
    if scale is None:
        scale = coords.scale_factors(spec.frame_size, (height, width))
    scale = tf.cast(tf.convert_to_tensor(scale), tf.float32)

    batch_shape = tf.shape(keypoints)[:-3]
    flat = tf.reshape(keypoints, tf.concat([[-1], tf.shape(keypoints)[-3:]], axis=0))
    flat_scale = tf.reshape(
        tf.broadcast_to(scale, tf.concat([batch_shape, [2]], axis=0)), [-1, 2]
    )
    # Keypoints and pixel centres in frame pixels; flat: (N, I, J, 2), grids (N, W) and (N, H).
    frame_kp = (flat + 0.5) * flat_scale[:, None, None, :] - 0.5
    grid_x = (tf.range(width, dtype=tf.float32)[None, :] + 0.5) * flat_scale[:, :1] - 0.5
    grid_y = (tf.range(height, dtype=tf.float32)[None, :] + 0.5) * flat_scale[:, 1:] - 0.5

    maps = [_joint_maps(frame_kp, grid_x, grid_y, spec.sigma)]
    if spec.limbs:
        maps.append(_connection_maps(frame_kp, grid_x, grid_y, spec.limbs, spec.sigma))
    maps = tf.concat(maps, axis=-1)
    return tf.reshape(maps, tf.concat([batch_shape, [height, width, spec.num_maps]], axis=0))


def _joint_maps(frame_kp, grid_x, grid_y, sigma):
    """Separable Gaussians summed over instruments: (N, I, J, 2) -> (N, H, W, J)."""
    inv_var = 1.0 / (sigma * sigma)
    gx = tf.exp(-tf.square(grid_x[:, None, None, :] - frame_kp[..., 0:1]) * inv_var)
    gy = tf.exp(-tf.square(grid_y[:, None, None, :] - frame_kp[..., 1:2]) * inv_var)
    gx = tf.where(tf.math.is_nan(gx), 0.0, gx)  # a missing joint draws nothing
    gy = tf.where(tf.math.is_nan(gy), 0.0, gy)
    return tf.einsum("nijh,nijw->nhwj", gy, gx)


def _connection_maps(frame_kp, grid_x, grid_y, limbs, sigma):
    """Masked line Gaussians summed over instruments: (N, I, J, 2) -> (N, H, W, L)."""
    first = tf.gather(frame_kp, [a for a, _ in limbs], axis=2)  # (N, I, L, 2)
    second = tf.gather(frame_kp, [b for _, b in limbs], axis=2)
    delta = second - first
    length = tf.norm(delta, axis=-1)  # NaN when an endpoint is missing
    valid = tf.math.is_finite(length) & (length > 0.0)
    safe_length = tf.where(valid, length, 1.0)
    radius = tf.floor(safe_length / 2.0) + float(math.floor(sigma / 2.0))
    mid = (first + second) / 2.0

    def expand(t):  # (N, I, L) -> (N, I, L, 1, 1)
        return t[..., None, None]

    px = grid_x[:, None, None, None, :]  # (N, 1, 1, 1, W)
    py = grid_y[:, None, None, :, None]  # (N, 1, 1, H, 1)
    cross = expand(delta[..., 0]) * (py - expand(first[..., 1])) - expand(delta[..., 1]) * (
        px - expand(first[..., 0])
    )
    perp_sq = tf.square(cross) / tf.square(expand(safe_length))
    value = tf.exp(-perp_sq / (sigma * sigma))
    in_disk = (
        tf.square(px - expand(mid[..., 0])) + tf.square(py - expand(mid[..., 1]))
        <= tf.square(expand(radius))
    )
    keep = in_disk & expand(valid)
    value = tf.where(keep, value, 0.0)  # (N, I, L, H, W)
    return tf.transpose(tf.reduce_sum(value, axis=1), [0, 2, 3, 1])

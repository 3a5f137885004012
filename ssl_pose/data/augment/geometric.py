"""Geometric augmentation ops: image, target maps and keypoints move together.

A sample is a dict ``{"image": float32 (H, W, 3) in [-1, 1], "maps": float32 (H, W, C),
"keypoints": float32 (I, J, 2)}``; keypoints are ``(x, y)`` in network-input pixels (pixel
centres at integers), NaN for a missing joint or a padded instrument. Other keys pass through.
Every op is ``op(sample, seed) -> sample`` with ``seed`` an int32/int64 shape-[2] tensor for the
stateless random ops (deterministic given the seed); the ops that draw nothing ignore it. Each
random op draws its parameters and calls a deterministic core (``shift``, ``rotate_by``,
``warp_by_displacement``) that is public for reuse and testing.

Fill: where an op exposes pixels from outside the frame, the image is black (-1 here, i.e.
8-bit 0: the original augmented 8-bit images before scaling them to [-1, 1]) and the maps 0.

A keypoint is inside the frame while its nearest pixel is, i.e. ``-0.5 <= x < W - 0.5`` and
``-0.5 <= y < H - 0.5``; a joint moved outside becomes NaN (both coordinates). The maps are
transformed as images (never re-rendered), so a Gaussian whose centre left the frame keeps its
visible tail.
"""
from __future__ import annotations

import math

import tensorflow as tf

TRANSLATE_RANGE = (-5, 4)  # integer px per axis at network resolution, both ends included
ELASTIC_ALPHA = 34.0
ELASTIC_SIGMA = 4.0
ELASTIC_TRUNCATE = 4.0  # Gaussian kernel radius in sigmas (scipy.ndimage's default)
ELASTIC_INVERSE_STEPS = 10
BLACK = -1.0  # image fill value: 8-bit black in [-1, 1] units


def replace(sample, image=None, maps=None, keypoints=None):
    """A copy of ``sample`` with the given entries replaced, keeping their static shapes."""
    out = dict(sample)
    for key, value in (("image", image), ("maps", maps), ("keypoints", keypoints)):
        if value is not None:
            out[key] = tf.ensure_shape(value, sample[key].shape)
    return out


def frame_size(sample):
    """Dynamic ``(height, width)`` int32 scalars of the sample's image."""
    shape = tf.shape(sample["image"])
    return shape[0], shape[1]


def nan_outside(keypoints, height, width):
    """Set to NaN every joint whose nearest pixel lies outside an ``height x width`` frame."""
    h = tf.cast(height, tf.float32)
    w = tf.cast(width, tf.float32)
    x, y = keypoints[..., 0], keypoints[..., 1]
    inside = (x >= -0.5) & (x < w - 0.5) & (y >= -0.5) & (y < h - 0.5)
    return tf.where(inside[..., None], keypoints, float("nan"))


def identity(sample, seed=None):
    """The "none" op."""
    del seed
    return sample


def hflip(sample, seed=None):
    """Mirror left-right: column ``x`` goes to ``W - 1 - x``.

    Joint channels are not exchanged (the left clasper stays in the LeftClasper channel), as in
    the original.
    """
    del seed
    _, width = frame_size(sample)
    kp = sample["keypoints"]
    x = tf.cast(width - 1, tf.float32) - kp[..., 0]
    return replace(
        sample,
        image=tf.reverse(sample["image"], axis=[1]),
        maps=tf.reverse(sample["maps"], axis=[1]),
        keypoints=tf.stack([x, kp[..., 1]], axis=-1),
    )


def vflip(sample, seed=None):
    """Mirror top-bottom: row ``y`` goes to ``H - 1 - y``; joint channels are not exchanged."""
    del seed
    height, _ = frame_size(sample)
    kp = sample["keypoints"]
    y = tf.cast(height - 1, tf.float32) - kp[..., 1]
    return replace(
        sample,
        image=tf.reverse(sample["image"], axis=[0]),
        maps=tf.reverse(sample["maps"], axis=[0]),
        keypoints=tf.stack([kp[..., 0], y], axis=-1),
    )


def shift(sample, dx, dy):
    """Translate by integer ``(dx, dy)`` px (right, down), filling black / zero maps.

    Output pixel ``(x, y)`` shows input pixel ``(x - dx, y - dy)``; keypoints move by
    ``(dx, dy)`` and become NaN when they leave the frame.
    """
    dx = tf.cast(dx, tf.int32)
    dy = tf.cast(dy, tf.int32)
    height, width = frame_size(sample)

    def move(t, fill):
        pad_y, pad_x = tf.abs(dy), tf.abs(dx)
        padded = tf.pad(t, [[pad_y, pad_y], [pad_x, pad_x], [0, 0]], constant_values=fill)
        return tf.slice(padded, [pad_y - dy, pad_x - dx, 0], [height, width, -1])

    offset = tf.cast(tf.stack([dx, dy]), tf.float32)
    kp = nan_outside(sample["keypoints"] + offset, height, width)
    image = move(sample["image"], BLACK)
    return replace(sample, image=image, maps=move(sample["maps"], 0.0), keypoints=kp)


def translate(sample, seed):
    """Random integer shift, uniform in ``TRANSLATE_RANGE`` ([-5, 4]) px per axis."""
    low, high = TRANSLATE_RANGE
    d = tf.random.stateless_uniform([2], seed, minval=low, maxval=high + 1, dtype=tf.int32)
    return shift(sample, d[0], d[1])


def bilinear_sample(values, src_x, src_y):
    """Sample ``values`` (H, W, C) at float pixel positions ``src_x``, ``src_y`` (same shape S).

    Bilinear interpolation between pixel centres; neighbours outside the image count as zero
    (zero padding). Returns ``S + (C,)``.
    """
    shape = tf.shape(values)
    height, width = shape[0], shape[1]
    flat = tf.reshape(values, [height * width, shape[2]])
    x0 = tf.floor(src_x)
    y0 = tf.floor(src_y)
    wx1 = src_x - x0
    wy1 = src_y - y0
    x0 = tf.cast(x0, tf.int32)
    y0 = tf.cast(y0, tf.int32)
    result = 0.0
    for oy, wy in ((0, 1.0 - wy1), (1, wy1)):
        for ox, wx in ((0, 1.0 - wx1), (1, wx1)):
            xi, yi = x0 + ox, y0 + oy
            valid = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
            index = tf.clip_by_value(yi, 0, height - 1) * width + tf.clip_by_value(xi, 0, width - 1)
            weight = tf.where(valid, wx * wy, 0.0)
            result += tf.gather(flat, index) * weight[..., None]
    return result


def _warp(sample, src_x, src_y):
    """Resample image and maps together at ``(src_x, src_y)`` (H, W) source positions.

    Outside the frame the image is black and the maps zero (the image is sampled as
    ``image - BLACK``, whose fill is 0).
    """
    image, maps = sample["image"], sample["maps"]
    channels = tf.shape(image)[-1]
    both = bilinear_sample(tf.concat([image - BLACK, maps], axis=-1), src_x, src_y)
    return both[..., :channels] + BLACK, both[..., channels:]


def _pixel_grid(height, width):
    ys, xs = tf.meshgrid(
        tf.range(height, dtype=tf.float32), tf.range(width, dtype=tf.float32), indexing="ij"
    )
    return xs, ys


def rotate_by(sample, degrees):
    """Rotate by ``degrees`` about the image centre ``((W - 1) / 2, (H - 1) / 2)``.

    Positive angles turn the content counter-clockwise as displayed (y down), like OpenCV's
    ``getRotationMatrix2D``. Image and maps are resampled together, bilinearly, by TF's
    projective-transform kernel (black / zero fill; pixel ``(x, y)`` is the centre of column x,
    row y, as everywhere here); keypoints are rotated analytically and become NaN when they
    leave the frame.
    """
    theta = tf.cast(degrees, tf.float32) * (math.pi / 180.0)
    cos, sin = tf.cos(theta), tf.sin(theta)
    height, width = frame_size(sample)
    cx = (tf.cast(width, tf.float32) - 1.0) / 2.0
    cy = (tf.cast(height, tf.float32) - 1.0) / 2.0
    # Output q shows input c + R(-theta) (q - c): x_in = a0 x + a1 y + a2, y_in = b0 x + b1 y + b2.
    transform = tf.stack([cos, -sin, cx - cos * cx + sin * cy,
                          sin, cos, cy - sin * cx - cos * cy, 0.0, 0.0])
    image, maps = sample["image"], sample["maps"]
    channels = tf.shape(image)[-1]
    both = tf.raw_ops.ImageProjectiveTransformV3(
        images=tf.concat([image - BLACK, maps], axis=-1)[None], transforms=transform[None],
        output_shape=tf.stack([height, width]), fill_value=0.0, interpolation="BILINEAR",
        fill_mode="CONSTANT")[0]
    kx = sample["keypoints"][..., 0] - cx
    ky = sample["keypoints"][..., 1] - cy
    kp = tf.stack([cx + cos * kx + sin * ky, cy - sin * kx + cos * ky], axis=-1)
    return replace(sample, image=both[..., :channels] + BLACK, maps=both[..., channels:],
                   keypoints=nan_outside(kp, height, width))


def rotate(sample, seed, max_degrees):
    """Random rotation by an integer angle uniform in ``[-max_degrees, max_degrees - 1]``."""
    angle = tf.random.stateless_uniform(
        [], seed, minval=-max_degrees, maxval=max_degrees, dtype=tf.int32
    )
    return rotate_by(sample, angle)


def rotate20(sample, seed):
    """EndoVis rotation: integer degrees in [-20, 19]."""
    return rotate(sample, seed, 20)


def rotate10(sample, seed):
    """RMIT rotation: integer degrees in [-10, 9]."""
    return rotate(sample, seed, 10)


def _gaussian_kernel(sigma, truncate):
    radius = int(truncate * sigma + 0.5)
    t = tf.range(-radius, radius + 1, dtype=tf.float32)
    k = tf.exp(-0.5 * tf.square(t / sigma))
    return k / tf.reduce_sum(k)


def elastic_displacement(seed, height, width, alpha=ELASTIC_ALPHA, sigma=ELASTIC_SIGMA):
    """Simard et al.'s random field: ``alpha * G_sigma * U(-1, 1)``, float32 (H, W, 2) (dx, dy).

    The Gaussian is truncated at ``ELASTIC_TRUNCATE`` sigmas with zero padding at the border
    (scipy's ``gaussian_filter(mode="constant")``, which the original used).
    """
    noise = tf.random.stateless_uniform([2, height, width, 1], seed, minval=-1.0, maxval=1.0)
    k = _gaussian_kernel(sigma, ELASTIC_TRUNCATE)
    size = tf.shape(k)[0]
    smooth = tf.nn.conv2d(noise, tf.reshape(k, [size, 1, 1, 1]), 1, "SAME")
    smooth = tf.nn.conv2d(smooth, tf.reshape(k, [1, size, 1, 1]), 1, "SAME")
    return alpha * tf.transpose(smooth[..., 0], [1, 2, 0])


def warp_by_displacement(sample, displacement):
    """Warp with a dense field: output pixel ``q`` shows the input at ``q + d(q)``.

    Image and maps share the field and are sampled bilinearly (black / zero fill), the field in
    network-input px (the original warped after the resize too). A keypoint ``p``
    moves to the ``q`` solving ``q + d(q) = p``, approximated by ``ELASTIC_INVERSE_STEPS``
    fixed-point steps ``q <- p - d(q)`` from ``q = p`` (the first step is the usual first-order
    inverse ``p - d(p)``). The iteration contracts where the warp is locally invertible (for
    alpha 34, sigma 4 the field's gradient is typically about 0.3 and reaches about 1 only in
    rare spots); ``d`` at a keypoint is interpolated bilinearly, clamped at the border.
    """
    height, width = frame_size(sample)
    xs, ys = _pixel_grid(height, width)
    image, maps = _warp(sample, xs + displacement[..., 0], ys + displacement[..., 1])
    kp = sample["keypoints"]
    missing = tf.reduce_any(tf.math.is_nan(kp), axis=-1, keepdims=True)
    target = tf.where(missing, 0.0, kp)
    wmax = tf.cast(width - 1, tf.float32)
    hmax = tf.cast(height - 1, tf.float32)

    def step(moved):
        qx = tf.clip_by_value(moved[..., 0], 0.0, wmax)
        qy = tf.clip_by_value(moved[..., 1], 0.0, hmax)
        return target - bilinear_sample(displacement, qx, qy)

    _, moved = tf.while_loop(
        lambda i, _: i < ELASTIC_INVERSE_STEPS,
        lambda i, moved: (i + 1, step(moved)),
        (tf.constant(0), target),
    )
    moved = tf.where(missing, float("nan"), moved)
    return replace(sample, image=image, maps=maps, keypoints=nan_outside(moved, height, width))


def elastic(sample, seed):
    """Elastic displacement (alpha 34, sigma 4) of image AND maps with one shared field.

    The original warped only the image (and drew a new field per colour channel); here image,
    maps and keypoints follow the same field.
    """
    height, width = frame_size(sample)
    return warp_by_displacement(sample, elastic_displacement(seed, height, width))

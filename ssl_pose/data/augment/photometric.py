"""Photometric augmentation ops: they change the image only, never the maps or keypoints.

Same sample and ``op(sample, seed) -> sample`` contract as ``geometric``. The image is float32
in [-1, 1] (``(v - 127.5) / 127.5`` of 8-bit RGB); the ops work on ``u = (x + 1) * 127.5`` in
[0, 255] where 8-bit semantics matter and clip the result back into [-1, 1].

Magnitudes (the paper names the ops but gives no magnitudes):
  * brightness, contrast, saturation: PIL ``ImageEnhance`` Brightness / Contrast / Color with a
    factor ``U(0.7, 1)``, as in the original (blend towards black, towards the mean luma, towards
    the per-pixel luma; ITU-R 601 luma ``0.299 R + 0.587 G + 0.114 B``), without 8-bit rounding.
  * histogram equalisation: OpenCV's ``equalizeHist`` formula applied to each RGB channel of the
    image quantised to 256 levels (the original equalised the luma of YUV instead).
  * blur: Gaussian 3x3 or 5x5 (equally likely) of sigma 0.8 / 1.1 px, the sigma OpenCV derives
    from the size (``0.3 * ((size - 1) / 2 - 1) + 0.8``), and reflect-101 borders: OpenCV's
    ``GaussianBlur`` with that sigma given (given sigma 0, OpenCV uses the binomial kernels
    [1, 2, 1] / 4 and [1, 4, 6, 4, 1] / 16 at these sizes instead). The original used a PIL
    sharpness blend.
  * Gaussian noise: additive, std ``GAUSSIAN_NOISE_STD`` = 0.05 in [-1, 1] units (6.4 grey
    levels); speckle: ``u + u * n`` on [0, 1] intensities with ``n ~ N(0, 0.1^2)``
    (scikit-image's default variance 0.01); pepper / salt: each value independently set to -1 /
    +1 with probability 0.05 (the original's 5% of the values). The original's Gaussian and
    speckle noise were ``0.0005 * std(image)``, a no-op at 8 bits, so they are not copied.
  * random erasing (Zhong et al. 2017, their defaults): a rectangle of area fraction
    ``U(0.02, 0.4)`` and aspect ratio ``U(0.3, 1 / 0.3)``, clipped to the frame, at a uniform
    position where it fits, filled with uniform noise in [-1, 1]. The target maps and
    keypoints are left untouched, as in the paper (the erased joints stay labelled).
"""
from __future__ import annotations

import tensorflow as tf

from ssl_pose.data.augment.geometric import frame_size, replace

ENHANCE_RANGE = (0.7, 1.0)
GAUSSIAN_NOISE_STD = 0.05
SPECKLE_STD = 0.1
PEPPER_FRACTION = 0.05
SALT_FRACTION = 0.05
ERASE_AREA_RANGE = (0.02, 0.4)
ERASE_ASPECT_MIN = 0.3
_LUMA = (0.299, 0.587, 0.114)


def _to_levels(image):
    return (image + 1.0) * 127.5


def _from_levels(levels):
    return tf.clip_by_value(levels / 127.5 - 1.0, -1.0, 1.0)


def _with_image(sample, image):
    return replace(sample, image=tf.clip_by_value(image, -1.0, 1.0))


def _factor(seed):
    low, high = ENHANCE_RANGE
    return tf.random.stateless_uniform([], seed, minval=low, maxval=high)


def _luma(levels):
    return tf.reduce_sum(levels * tf.constant(_LUMA), axis=-1, keepdims=True)


def brightness(sample, seed):
    """PIL Brightness: ``f * u`` with ``f ~ U(0.7, 1)``."""
    return _with_image(sample, _from_levels(_factor(seed) * _to_levels(sample["image"])))


def contrast(sample, seed):
    """PIL Contrast: ``m + f * (u - m)``, ``m`` the image's mean luma, ``f ~ U(0.7, 1)``."""
    u = _to_levels(sample["image"])
    mean = tf.reduce_mean(_luma(u))
    return _with_image(sample, _from_levels(mean + _factor(seed) * (u - mean)))


def saturation(sample, seed):
    """PIL Color: ``g + f * (u - g)``, ``g`` the pixel's luma, ``f ~ U(0.7, 1)``."""
    u = _to_levels(sample["image"])
    gray = _luma(u)
    return _with_image(sample, _from_levels(gray + _factor(seed) * (u - gray)))


def histogram_equalization(sample, seed=None):
    """Per-channel histogram equalisation of the image quantised to levels 0..255.

    ``lut[i] = round(255 * (cdf[i] - cdf_min) / (n - cdf_min))`` (OpenCV ``equalizeHist``); a
    constant channel is left unchanged.
    """
    del seed
    image = sample["image"]
    levels = tf.cast(tf.clip_by_value(tf.round(_to_levels(image)), 0.0, 255.0), tf.int32)
    channels = tf.shape(image)[-1]
    offset = tf.range(channels) * 256
    flat = tf.reshape(levels + offset, [-1])
    hist = tf.reshape(
        tf.math.bincount(flat, minlength=256 * channels, maxlength=256 * channels), [channels, 256]
    )
    cdf = tf.cast(tf.cumsum(hist, axis=1), tf.float32)
    total = tf.cast(tf.size(flat) // channels, tf.float32)
    cdf_min = tf.reduce_min(tf.where(hist > 0, cdf, total), axis=1, keepdims=True)
    span = total - cdf_min
    lut = tf.round(255.0 * (cdf - cdf_min) / tf.where(span > 0, span, 1.0))
    identity = tf.broadcast_to(tf.range(256, dtype=tf.float32), tf.shape(lut))
    lut = tf.where(span > 0, tf.clip_by_value(lut, 0.0, 255.0), identity)
    equalised = tf.gather(tf.reshape(lut, [-1]), levels + offset)
    return _with_image(sample, _from_levels(equalised))


def _blur_kernel(size):
    """The normalised 1-D Gaussian of ``size`` taps and OpenCV's sigma for that size, zero-padded
    to length 5."""
    sigma = 0.3 * ((size - 1) * 0.5 - 1.0) + 0.8
    t = tf.range(-(size // 2), size // 2 + 1, dtype=tf.float32)
    k = tf.exp(-tf.square(t) / (2.0 * sigma * sigma))
    pad = (5 - size) // 2
    return tf.pad(k / tf.reduce_sum(k), [[pad, pad]])


def blur(sample, seed):
    """Gaussian blur, 3x3 or 5x5 with equal probability, reflect-101 borders."""
    use_five = tf.random.stateless_uniform([], seed, minval=0, maxval=2, dtype=tf.int32) > 0
    k = tf.where(use_five, _blur_kernel(5), _blur_kernel(3))
    image = sample["image"]
    channels = image.shape[-1] or 3
    padded = tf.pad(image[None], [[0, 0], [2, 2], [2, 2], [0, 0]], mode="REFLECT")
    kx = tf.tile(tf.reshape(k, [1, 5, 1, 1]), [1, 1, channels, 1])
    ky = tf.tile(tf.reshape(k, [5, 1, 1, 1]), [1, 1, channels, 1])
    out = tf.nn.depthwise_conv2d(padded, kx, [1, 1, 1, 1], "VALID")
    out = tf.nn.depthwise_conv2d(out, ky, [1, 1, 1, 1], "VALID")
    return _with_image(sample, out[0])


def gaussian_noise(sample, seed):
    """Additive Gaussian noise, std ``GAUSSIAN_NOISE_STD`` in [-1, 1] units."""
    image = sample["image"]
    noise = tf.random.stateless_normal(tf.shape(image), seed, stddev=GAUSSIAN_NOISE_STD)
    return _with_image(sample, image + noise)


def speckle(sample, seed):
    """Multiplicative noise ``v + v * n`` on [0, 1] intensities, ``n ~ N(0, SPECKLE_STD^2)``."""
    image = sample["image"]
    unit = (image + 1.0) / 2.0
    noise = tf.random.stateless_normal(tf.shape(image), seed, stddev=SPECKLE_STD)
    return _with_image(sample, (unit + unit * noise) * 2.0 - 1.0)


def _impulse(sample, seed, fraction, value):
    image = sample["image"]
    hit = tf.random.stateless_uniform(tf.shape(image), seed) < fraction
    return _with_image(sample, tf.where(hit, value, image))


def pepper(sample, seed):
    """Each value independently set to -1 (black) with probability ``PEPPER_FRACTION``."""
    return _impulse(sample, seed, PEPPER_FRACTION, -1.0)


def salt(sample, seed):
    """Each value independently set to +1 (white) with probability ``SALT_FRACTION``."""
    return _impulse(sample, seed, SALT_FRACTION, 1.0)


def random_erasing(sample, seed):
    """Zhong et al.'s random erasing: one noise-filled rectangle; maps and keypoints untouched."""
    image = sample["image"]
    height, width = frame_size(sample)
    h_f = tf.cast(height, tf.float32)
    w_f = tf.cast(width, tf.float32)
    s_area, s_aspect, s_pos, s_fill = tf.unstack(tf.random.experimental.stateless_split(seed, 4))
    area = tf.random.stateless_uniform([], s_area, *ERASE_AREA_RANGE) * h_f * w_f
    aspect = tf.random.stateless_uniform([], s_aspect, ERASE_ASPECT_MIN, 1.0 / ERASE_ASPECT_MIN)
    rect_h = tf.clip_by_value(tf.round(tf.sqrt(area * aspect)), 1.0, h_f)
    rect_w = tf.clip_by_value(tf.round(tf.sqrt(area / aspect)), 1.0, w_f)
    pos = tf.random.stateless_uniform([2], s_pos)
    top = tf.cast(tf.floor(pos[0] * (h_f - rect_h + 1.0)), tf.int32)
    left = tf.cast(tf.floor(pos[1] * (w_f - rect_w + 1.0)), tf.int32)
    rows = tf.range(height)[:, None]
    cols = tf.range(width)[None, :]
    inside = (
        (rows >= top) & (rows < top + tf.cast(rect_h, tf.int32))
        & (cols >= left) & (cols < left + tf.cast(rect_w, tf.int32))
    )
    fill = tf.random.stateless_uniform(tf.shape(image), s_fill, minval=-1.0, maxval=1.0)
    return _with_image(sample, tf.where(inside[..., None], fill, image))

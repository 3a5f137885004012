"""Procedural noise fields and camera effects shared by both synthetic scenes.

Every function takes a ``numpy.random.Generator`` (or is deterministic) and returns float32
arrays; images are ``(height, width, 3)`` RGB in [0, 1] unless stated otherwise.
"""
from __future__ import annotations

import functools

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth noise of unit-ish variance with features about ``cell`` px wide.

    A grid of standard-normal values, one per ``cell`` px, upsampled with bicubic interpolation.
    Returns float32 ``shape`` = (height, width).
    """
    height, width = shape
    cell = max(float(cell), 1.0)
    grid_h = int(np.ceil(height / cell)) + 3
    grid_w = int(np.ceil(width / cell)) + 3
    grid = rng.standard_normal((grid_h, grid_w)).astype(np.float32)
    big = cv2.resize(grid, (int(grid_w * cell), int(grid_h * cell)), interpolation=cv2.INTER_CUBIC)
    off = int(cell)
    return np.ascontiguousarray(big[off:off + height, off:off + width])


def fbm(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cell: float,
    octaves: int,
    persistence: float = 0.5,
) -> np.ndarray:
    """Fractal (multi-octave) value noise: octave k has cell ``cell / 2**k``, weight
    ``persistence**k``. Normalised by the weight sum; float32 ``shape``, roughly in [-1.5, 1.5]."""
    total = np.zeros(shape, np.float32)
    weight_sum = 0.0
    amp = 1.0
    for k in range(octaves):
        total += amp * value_noise(rng, shape, cell / 2 ** k)
        weight_sum += amp
        amp *= persistence
    return total / np.float32(weight_sum)


def ridges(noise: np.ndarray, sharpness: float) -> np.ndarray:
    """Ridged transform of a zero-mean noise field: ``(1 - |n|)**sharpness`` in [0, 1]; thin
    bright crests where the noise crosses zero (tissue folds, vessels)."""
    return np.clip(1.0 - np.abs(noise), 0.0, 1.0) ** np.float32(sharpness)


def shade_height(
    height_field: np.ndarray,
    relief: float,
    light: tuple[float, float, float],
    shininess: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Lambertian and Blinn-Phong terms of a height field lit from ``light`` (viewer on +z).

    Args:
      height_field: float32 (H, W), arbitrary units.
      relief: slope gain applied to the Sobel gradients.
      light: direction towards the light (need not be unit length).
      shininess: Blinn-Phong exponent of the specular lobe.
    Returns:
      (diffuse, specular), float32 (H, W) in [0, 1].
    """
    gx = cv2.Sobel(height_field, cv2.CV_32F, 1, 0, ksize=3) * np.float32(relief)
    gy = cv2.Sobel(height_field, cv2.CV_32F, 0, 1, ksize=3) * np.float32(relief)
    inv_norm = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
    nx, ny, nz = -gx * inv_norm, -gy * inv_norm, inv_norm
    lx, ly, lz = np.asarray(light, np.float32) / np.linalg.norm(light)
    diffuse = np.clip(nx * lx + ny * ly + nz * lz, 0.0, 1.0)
    hx, hy, hz = np.array([lx, ly, lz + 1.0], np.float32) / np.linalg.norm([lx, ly, lz + 1.0])
    specular = np.clip(nx * hx + ny * hy + nz * hz, 0.0, 1.0) ** np.float32(shininess)
    return diffuse.astype(np.float32), specular.astype(np.float32)


def radial_falloff(
    shape: tuple[int, int], centre: tuple[float, float], radius: float, power: float = 2.0
) -> np.ndarray:
    """``exp(-(r / radius)**power)`` with r the distance to ``centre`` (x, y); float32 (H, W)."""
    height, width = shape
    ys = (np.arange(height, dtype=np.float32) - np.float32(centre[1]))[:, None]
    xs = (np.arange(width, dtype=np.float32) - np.float32(centre[0]))[None, :]
    r = np.sqrt(xs * xs + ys * ys) / np.float32(radius)
    return np.exp(-(r ** np.float32(power))).astype(np.float32)


def motion_kernel(dx: float, dy: float) -> np.ndarray | None:
    """Normalised line kernel for a linear motion of (dx, dy) px during the exposure, or None
    when the motion is shorter than 1.5 px (no visible blur)."""
    length = float(np.hypot(dx, dy))
    if length < 1.5:
        return None
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    ux, uy = dx / length, dy / length
    half = (length - 1.0) / 2.0
    p0 = (int(round(c - ux * half)), int(round(c - uy * half)))
    p1 = (int(round(c + ux * half)), int(round(c + uy * half)))
    cv2.line(kernel, p0, p1, 1.0, 1, cv2.LINE_AA)
    return kernel / kernel.sum()


_NOISE_PAD = 64


@functools.lru_cache(maxsize=4)
def _noise_bank(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed standard-normal fields (luminance, 2x2-blotch colour) a little larger than a frame."""
    rng = np.random.default_rng(20191210)
    lum = rng.standard_normal((height + _NOISE_PAD, width + _NOISE_PAD), dtype=np.float32)
    small = rng.standard_normal(((height + _NOISE_PAD) // 2 + 1, (width + _NOISE_PAD) // 2 + 1, 3),
                                dtype=np.float32)
    chroma = cv2.resize(small, (small.shape[1] * 2, small.shape[0] * 2),
                        interpolation=cv2.INTER_NEAREST)
    return lum, chroma


def sensor_noise(
    rng: np.random.Generator, image: np.ndarray, sigma: float, chroma_sigma: float
) -> np.ndarray:
    """Adds luminance noise N(0, sigma) per pixel and coarser colour noise (2x2 px blotches,
    N(0, chroma_sigma) per channel) to a float32 RGB image; returns a new array.

    The noise is a crop, at an offset and sign drawn from ``rng``, of a fixed noise bank, which
    is much cheaper than drawing a fresh field per frame and looks the same.
    """
    height, width = image.shape[:2]
    lum, chroma = _noise_bank(height, width)
    oy, ox = (int(v) for v in rng.integers(0, _NOISE_PAD, 2))
    cy, cx = (2 * int(v) for v in rng.integers(0, _NOISE_PAD // 2, 2))
    sign = np.float32(1.0 if rng.random() < 0.5 else -1.0)
    noise = lum[oy:oy + height, ox:ox + width, None] * (sign * np.float32(sigma))
    noise = noise + chroma[cy:cy + height, cx:cx + width] * np.float32(chroma_sigma)
    return image + noise


def smooth_process(
    rng: np.random.Generator, length: int, correlation: float, count: int = 1
) -> np.ndarray:
    """Smooth random signals over ``length`` time steps: white noise filtered with a Gaussian of
    standard deviation ``correlation`` steps, rescaled to zero mean and unit standard deviation.

    Returns float64 ``(count, length)``.
    """
    pad = int(4 * correlation) + 1
    white = rng.standard_normal((count, length + 2 * pad))
    smooth = gaussian_filter1d(white, correlation, axis=1, mode="wrap")[:, pad:pad + length]
    smooth -= smooth.mean(axis=1, keepdims=True)
    std = smooth.std(axis=1, keepdims=True)
    return smooth / np.where(std > 0, std, 1.0)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """float [0, 1] image -> uint8 with rounding and clipping."""
    return np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)

"""Articulated instrument geometry and its metallic rendering onto a premultiplied layer.

An instrument is a shaft (a long cylinder from outside the view to the shaft point), an
optional wrist (shaft point to head point) and two jaws (head point to the two tips). All
coordinates are (x, y) in frame pixels, float.

Jaw naming follows the EndoVis release (checked against its labels): looking from the head
towards the tips, the *left* jaw is the one on the left in the image (x right, y down), i.e.
the jaw at angle ``heading - opening / 2``.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

RGB = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class ToolGeometry:
    """Shape and material of one instrument family (lengths and radii in frame pixels).

    Attributes:
      name: family name (e.g. "needle_driver").
      shaft_radius: shaft radius at the shaft point.
      shaft_taper: relative radius growth per 100 px towards the image border (perspective).
      shaft_color / wrist_color / jaw_color: base RGB albedo in [0, 1].
      shaft_gloss: strength of the specular streak along the shaft.
      ring_length: length of the dark band at the shaft end (0: none).
      wrist_length: distance shaft point -> head point (0: no wrist, jaws start at the shaft).
      wrist_radius: wrist radius.
      jaw_length: distance head point -> tip (straight-line, also for curved jaws).
      jaw_base_radius / jaw_tip_radius: jaw radius at the head and at the tip.
      jaw_curve: outward bow of each jaw as a fraction of its length (0: straight).
      max_opening: largest full angle between the jaws, radians.
    """

    name: str
    shaft_radius: float
    shaft_taper: float
    shaft_color: RGB
    shaft_gloss: float
    ring_length: float
    wrist_length: float
    wrist_radius: float
    wrist_color: RGB
    jaw_length: float
    jaw_base_radius: float
    jaw_tip_radius: float
    jaw_curve: float
    jaw_color: RGB
    max_opening: float

    def jittered(self, rng: np.random.Generator, amount: float) -> "ToolGeometry":
        """A copy with every length, radius and the opening scaled by ``1 + U(-amount, amount)``
        (one instrument of the family, slightly different from its siblings)."""
        names = ("shaft_radius", "wrist_length", "wrist_radius", "jaw_length",
                 "jaw_base_radius", "jaw_tip_radius", "max_opening")
        factors = 1.0 + rng.uniform(-amount, amount, len(names))
        return dataclasses.replace(
            self, **{n: float(getattr(self, n) * f) for n, f in zip(names, factors)}
        )


@dataclasses.dataclass(frozen=True)
class ToolPose:
    """One instrument in one frame (frame px).

    Attributes:
      shaft_point: where the shaft ends and the wrist starts.
      outward: unit vector from the shaft point along the shaft, out of the view.
      head: head point (wrist joint where the jaws meet).
      left_tip / right_tip: jaw tips.
    """

    shaft_point: np.ndarray
    outward: np.ndarray
    head: np.ndarray
    left_tip: np.ndarray
    right_tip: np.ndarray


def articulate(
    geometry: ToolGeometry,
    shaft_point: np.ndarray,
    shaft_angle: float,
    bend: float,
    opening: float,
) -> ToolPose:
    """Pose from joint angles.

    Args:
      shaft_point: (x, y) of the shaft point.
      shaft_angle: direction of the shaft *into* the view (from the border to the shaft point),
        radians, image convention (x right, y down).
      bend: wrist angle relative to the shaft direction, radians.
      opening: full jaw opening angle, radians (clipped to [0, max_opening]).
    """
    s = np.asarray(shaft_point, np.float64)
    heading = shaft_angle + bend
    head = s + geometry.wrist_length * np.array([np.cos(heading), np.sin(heading)])
    half = 0.5 * float(np.clip(opening, 0.0, geometry.max_opening))
    left = head + geometry.jaw_length * np.array([np.cos(heading - half), np.sin(heading - half)])
    right = head + geometry.jaw_length * np.array([np.cos(heading + half), np.sin(heading + half)])
    outward = -np.array([np.cos(shaft_angle), np.sin(shaft_angle)])
    return ToolPose(s, outward, head, left, right)


class Layer:
    """A premultiplied RGBA layer the size of a frame: ``rgb`` (H, W, 3) and ``alpha`` (H, W),
    float32. Parts are composited front-to-back with ``over`` in draw order (later on top)."""

    def __init__(self, height: int, width: int):
        self.rgb = np.zeros((height, width, 3), np.float32)
        self.alpha = np.zeros((height, width), np.float32)

    def blurred(self, kernel: np.ndarray | None) -> "Layer":
        """The layer convolved with a motion kernel (premultiplied, so colours stay correct)."""
        if kernel is None:
            return self
        out = Layer(0, 0)
        out.rgb = cv2.filter2D(self.rgb, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        out.alpha = cv2.filter2D(self.alpha, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        return out

    def composite_onto(self, background: np.ndarray) -> np.ndarray:
        """``layer over background`` for a float32 RGB background of the same size."""
        return self.rgb + background * (1.0 - self.alpha[..., None])


def draw_capsule(
    layer: Layer,
    p0: np.ndarray,
    p1: np.ndarray,
    r0: float,
    r1: float,
    color: RGB,
    gloss: float,
    stripe_period: float = 0.0,
) -> None:
    """Draws a shaded metal cylinder (a capsule tapering from radius r0 at p0 to r1 at p1).

    Shading across the cylinder: diffuse ``0.3 + 0.7 * nz**1.5`` with nz the normal's view
    component, a specular streak near the axis (strength ``gloss``), a thin rim highlight and
    a reddish environment reflection at the rims. ``stripe_period`` > 0 adds bands across the
    axis (cable grooves of a wrist). Only pixels near the capsule are computed; anti-aliased
    edges.
    """
    height, width = layer.alpha.shape
    p0 = np.asarray(p0, np.float64)
    p1 = np.asarray(p1, np.float64)
    rmax = max(r0, r1) + 2.0
    x_lo = max(int(np.floor(min(p0[0], p1[0]) - rmax)), 0)
    x_hi = min(int(np.ceil(max(p0[0], p1[0]) + rmax)) + 1, width)
    y_lo = max(int(np.floor(min(p0[1], p1[1]) - rmax)), 0)
    y_hi = min(int(np.ceil(max(p0[1], p1[1]) + rmax)) + 1, height)
    if x_lo >= x_hi or y_lo >= y_hi:
        return
    d = p1 - p0
    length = float(np.hypot(*d))
    if length < 1e-6:  # a disc
        length, ux, uy = 1e-6, 1.0, 0.0
    else:
        ux, uy = d / length
    # Candidate pixels: a rasterised thick line covering the capsule (cheap for long, thin
    # diagonal parts whose bounding box is mostly empty).
    cover = np.zeros((y_hi - y_lo, x_hi - x_lo), np.uint8)
    origin = np.array([x_lo, y_lo], np.float64)
    a = tuple(int(v) for v in np.round((p0 - origin) * 4))
    b = tuple(int(v) for v in np.round((p1 - origin) * 4))
    cv2.line(cover, a, b, 1, int(2 * rmax + 3), cv2.LINE_8, shift=2)
    rows, cols = np.nonzero(cover)
    if rows.size == 0:
        return
    xs = (cols + x_lo).astype(np.float32) - np.float32(p0[0])
    ys = (rows + y_lo).astype(np.float32) - np.float32(p0[1])
    along = xs * np.float32(ux) + ys * np.float32(uy)
    across = ys * np.float32(ux) - xs * np.float32(uy)
    t = np.clip(along / np.float32(length), 0.0, 1.0)
    dist = np.sqrt((along - t * np.float32(length)) ** 2 + across ** 2)
    radius = np.float32(r0) + np.float32(r1 - r0) * t
    alpha = np.clip(radius - dist + 0.5, 0.0, 1.0)
    keep = alpha > 0
    if not keep.any():
        return
    rows, cols = rows[keep] + y_lo, cols[keep] + x_lo
    alpha, along, across, radius = alpha[keep], along[keep], across[keep], radius[keep]
    u = np.clip(across / radius, -1.0, 1.0)
    nz = np.sqrt(1.0 - u * u)
    diffuse = 0.3 + 0.7 * nz ** 1.5
    if stripe_period > 0:
        diffuse = diffuse * (0.8 + 0.2 * np.cos(along * np.float32(2 * np.pi / stripe_period)))
    streak = gloss * (np.exp(-((u - 0.3) / 0.16) ** 2) + 0.35 * np.exp(-((u + 0.72) / 0.07) ** 2))
    rim = (1.0 - nz) ** 2
    base = np.asarray(color, np.float32)
    rgb = (diffuse[:, None] * base + streak[:, None]
           + rim[:, None] * np.array([0.10, 0.02, 0.02], np.float32))
    a = alpha[:, None]
    layer.rgb[rows, cols] = rgb * a + layer.rgb[rows, cols] * (1.0 - a)
    layer.alpha[rows, cols] = alpha + layer.alpha[rows, cols] * (1.0 - alpha)


def draw_tool(layer: Layer, geometry: ToolGeometry, pose: ToolPose, reach: float) -> None:
    """Draws one instrument: shaft from ``reach`` px outside the shaft point, dark ring, wrist,
    hinge pin and both jaws (curved when ``geometry.jaw_curve`` > 0)."""
    g = geometry
    s = pose.shaft_point
    far = s + pose.outward * reach
    far_radius = g.shaft_radius * (1.0 + g.shaft_taper * reach / 100.0)
    draw_capsule(layer, far, s, far_radius, g.shaft_radius, g.shaft_color, g.shaft_gloss)
    if g.ring_length > 0:
        ring_end = s + pose.outward * g.ring_length
        draw_capsule(layer, ring_end, s, g.shaft_radius * 1.02, g.shaft_radius * 1.02,
                     (0.07, 0.07, 0.08), 0.25)
    if g.wrist_length > 0:
        draw_capsule(layer, s, pose.head, g.wrist_radius, g.wrist_radius * 0.9, g.wrist_color,
                     0.7, stripe_period=7.0)
    for tip in (pose.left_tip, pose.right_tip):
        _draw_jaw(layer, g, pose.head, tip)
    draw_capsule(layer, pose.head, pose.head, g.jaw_base_radius * 1.1, g.jaw_base_radius * 1.1,
                 g.wrist_color, 0.6)


def _draw_jaw(layer: Layer, g: ToolGeometry, head: np.ndarray, tip: np.ndarray):
    """A straight jaw, or (jaw_curve > 0) one bowed to the instrument's right like a curved
    dissector (both jaws bow the same way)."""
    if g.jaw_curve <= 0:
        draw_capsule(layer, head, tip, g.jaw_base_radius, g.jaw_tip_radius, g.jaw_color, 0.8)
        return
    chord = tip - head
    mid = head + 0.5 * chord + g.jaw_curve * np.array([-chord[1], chord[0]])
    r_mid = 0.5 * (g.jaw_base_radius + g.jaw_tip_radius)
    draw_capsule(layer, head, mid, g.jaw_base_radius, r_mid, g.jaw_color, 0.8)
    draw_capsule(layer, mid, tip, r_mid, g.jaw_tip_radius, g.jaw_color, 0.8)

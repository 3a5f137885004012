"""RMIT-like retinal microsurgery scenes: fundus, vessel tree, circular view, one forceps.

Like :mod:`endovis_scene`, a sequence is planned once (:func:`plan_sequence`) and frames are
rendered independently (:func:`render_frame`); time runs on the paper timeline of the
sequence. The forceps enters through the border of the circular field of view; its joints
(ssl_pose.config.RMIT_SPEC order) are tip1 (the left tip, looking from the shaft towards the
tips), tip2, shaft (where the tips split from the shaft) and end (a point on the shaft
``end_distance`` px back towards the border, kept inside the view). On the unlabelled lines
of a profile the instrument is pulled out of the view; the frames next to them show it
entering or leaving near the border.
"""
from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from ssl_pose.config import RMIT_SPEC
from ssl_pose.data.synthetic import textures
from ssl_pose.data.synthetic.instruments import Layer, ToolGeometry, articulate, draw_tool
from ssl_pose.data.synthetic.profiles import RMIT_SIZES, rmit_unlabelled_lines

HEIGHT, WIDTH = RMIT_SPEC.frame_size
_MARGIN = 120  # fundus canvas margin for eye movement, px
_DATASET_CODE = 2

FORCEPS = ToolGeometry(
    name="vitreoretinal_forceps", shaft_radius=10.0, shaft_taper=0.04,
    shaft_color=(0.62, 0.63, 0.66), shaft_gloss=0.6, ring_length=0.0,
    wrist_length=0.0, wrist_radius=0.0, wrist_color=(0.7, 0.7, 0.72),
    jaw_length=55.0, jaw_base_radius=5.5, jaw_tip_radius=1.8, jaw_curve=0.0,
    jaw_color=(0.70, 0.70, 0.72), max_opening=0.45,
)


@dataclasses.dataclass(frozen=True, eq=False)
class SequencePlan:
    """Everything needed to render and label one RMIT sequence (arrays indexed by frame).

    Attributes:
      sequence / frames: sequence number and number of lines (frames).
      unlabelled: sorted 0-based indices of the lines written as ``-1`` (instrument out).
      geometry: the forceps of this sequence.
      shaft_point: (frames, 2); shaft_angle, opening: (frames,); previous_shaft_point: one
        real frame earlier (motion blur).
      end_distance: distance shaft -> end joint along the shaft, px.
      fov_centre / fov_radius: circular field of view.
      camera: (frames, 2) eye-movement drift (px); brightness: (frames,) global gain;
      tint: (frames, 3) colour gains; glare: (frames, 3) light-pipe glare x, y, strength.
      scene_seed: seed of the static fundus texture.
    """

    sequence: int
    frames: int
    unlabelled: np.ndarray
    geometry: ToolGeometry
    shaft_point: np.ndarray
    shaft_angle: np.ndarray
    opening: np.ndarray
    previous_shaft_point: np.ndarray
    end_distance: float
    fov_centre: tuple[float, float]
    fov_radius: float
    camera: np.ndarray
    brightness: np.ndarray
    tint: np.ndarray
    glare: np.ndarray
    scene_seed: int


def _rng(seed: int, sequence: int, *extra: int) -> np.random.Generator:
    return np.random.default_rng([seed, _DATASET_CODE, 0, sequence, *extra])


def plan_sequence(sequence: int, profile: str, seed: int) -> SequencePlan:
    """Plans RMIT sequence ``sequence`` of ``profile``; deterministic in (seed, sequence)."""
    frames, first, second = RMIT_SIZES[profile][sequence]
    timeline = RMIT_SIZES["paper"][sequence][0]
    rng = _rng(seed, sequence)
    times = np.linspace(0.0, timeline - 1.0, frames) if frames > 1 else np.zeros(1)
    unlabelled = rmit_unlabelled_lines(frames, first, second)
    geometry = FORCEPS.jittered(rng, 0.1)
    fov_centre = (WIDTH / 2 + rng.uniform(-20, 20), HEIGHT / 2 + rng.uniform(-15, 15))
    fov_radius = float(rng.uniform(255, 290))

    def sample(values, at):
        return np.interp(at, np.arange(timeline), values)

    proc = textures.smooth_process(rng, timeline, rng.uniform(25, 40), count=4)
    entry = rng.uniform(0, 2 * np.pi)  # direction from the view centre to the entry side
    angle = entry + np.pi + 0.35 * np.tanh(proc[0])  # shaft direction into the view
    # Visible shaft run from the entry side and sideways offset, both smooth in time.
    depth = 0.55 * fov_radius + 0.22 * fov_radius * np.tanh(proc[1] / 1.3)
    lateral = 0.3 * fov_radius * np.tanh(proc[2] / 1.3)
    presence = _presence(frames, unlabelled)
    ex, ey = np.cos(entry), np.sin(entry)

    def shaft_points(at):
        d = sample(depth, at) * presence
        lat = sample(lateral, at)
        radial = fov_radius - d
        return np.stack([fov_centre[0] + ex * radial - ey * lat,
                         fov_centre[1] + ey * radial + ex * lat], -1)

    opening = geometry.max_opening * np.clip(
        0.5 + 0.5 * textures.smooth_process(rng, timeline, 10.0)[0], 0.0, 1.0)

    cam = textures.smooth_process(rng, timeline, 50.0, count=2)
    light = textures.smooth_process(rng, timeline, 30.0, count=6)
    glare_angle = rng.uniform(0, 2 * np.pi) + 0.6 * light[3]
    glare = np.stack([
        fov_centre[0] + 0.55 * fov_radius * np.cos(glare_angle),
        fov_centre[1] + 0.55 * fov_radius * np.sin(glare_angle),
        np.clip(0.35 + 0.3 * light[4], 0.0, 0.9),
    ], -1)
    return SequencePlan(
        sequence=sequence, frames=frames, unlabelled=unlabelled, geometry=geometry,
        shaft_point=shaft_points(times), shaft_angle=sample(angle, times),
        opening=sample(opening, times), previous_shaft_point=shaft_points(times - 1.0),
        end_distance=float(rng.uniform(110, 170)),
        fov_centre=fov_centre, fov_radius=fov_radius,
        camera=np.stack([sample(40 * np.tanh(cam[0] / 1.5), times),
                         sample(30 * np.tanh(cam[1] / 1.5), times)], -1),
        brightness=sample(1.0 + 0.18 * np.tanh(light[0]), times),
        tint=np.stack([sample(1.0 + 0.07 * np.tanh(light[k]), times) for k in (1, 2, 5)], -1),
        glare=np.stack([sample(glare[:, k], times) for k in range(3)], -1),
        scene_seed=int(rng.integers(2 ** 31)),
    )


def _presence(frames: int, unlabelled: np.ndarray) -> np.ndarray:
    """Per-frame factor on the visible shaft run: 0 on the unlabelled lines (instrument out of
    view), rising with a cosine ramp to 1 within 6 frames of them (never below 0.35 on a
    labelled frame, so that the shaft and end joints stay in view)."""
    if len(unlabelled) == 0:
        return np.ones(frames)
    index = np.arange(frames)
    gap = np.min(np.abs(index[:, None] - unlabelled[None, :]), axis=1)
    ramp = 0.35 + 0.65 * (0.5 - 0.5 * np.cos(np.pi * np.clip((gap - 1) / 5.0, 0.0, 1.0)))
    return np.where(gap == 0, 0.0, ramp)


def _inside_view(plan: SequencePlan, p: np.ndarray, margin: float) -> bool:
    dx, dy = p[0] - plan.fov_centre[0], p[1] - plan.fov_centre[1]
    return bool(np.hypot(dx, dy) <= plan.fov_radius - margin
                and margin <= p[0] <= WIDTH - 1 - margin and margin <= p[1] <= HEIGHT - 1 - margin)


def _view_exit(plan: SequencePlan, point: np.ndarray, direction: np.ndarray) -> float:
    """Distance from ``point`` along unit ``direction`` to the edge of the visible area (the
    field-of-view circle intersected with the frame)."""
    c = np.asarray(plan.fov_centre)
    f = point - c
    b = float(f @ direction)
    disc = b * b - (float(f @ f) - plan.fov_radius ** 2)
    run = -b + np.sqrt(max(disc, 0.0))
    for axis, bound in ((0, WIDTH - 1.0), (1, HEIGHT - 1.0)):
        d = direction[axis]
        if d > 1e-9:
            run = min(run, (bound - point[axis]) / d)
        elif d < -1e-9:
            run = min(run, -point[axis] / d)
    return float(run)


def _pose(plan: SequencePlan, frame: int, previous: bool = False):
    pts = plan.previous_shaft_point if previous else plan.shaft_point
    return articulate(plan.geometry, pts[frame], plan.shaft_angle[frame], 0.0,
                      plan.opening[frame])


def frame_keypoints(plan: SequencePlan, frame: int) -> np.ndarray | None:
    """Keypoints of one frame: float64 (4, 2) in RMIT_SPEC order (tip1, tip2, shaft, end),
    frame px; None on an unlabelled line (instrument out of view)."""
    if frame in set(plan.unlabelled.tolist()):
        return None
    pose = _pose(plan, frame)
    run = _view_exit(plan, pose.shaft_point, pose.outward)
    end = pose.shaft_point + pose.outward * max(min(plan.end_distance, run - 12.0), 0.0)
    return np.stack([pose.left_tip, pose.right_tip, pose.shaft_point, end])


@functools.lru_cache(maxsize=2)
def _fundus(scene_seed: int) -> np.ndarray:
    """Static fundus canvas (RGB float32, margin included): orange-red choroid texture, a
    branching vessel tree from an optic disc (inside the canvas for some seeds)."""
    rng = np.random.default_rng(scene_seed)
    shape = (HEIGHT + 2 * _MARGIN, WIDTH + 2 * _MARGIN)
    h, w = shape
    tone = textures.fbm(rng, shape, 220, 3)
    choroid = textures.ridges(textures.fbm(rng, shape, 22, 3), 3.0)
    base = np.array([0.80, 0.36, 0.12], np.float32) * rng.uniform(0.92, 1.08, 3).astype(np.float32)
    colour = base * (0.85 + 0.18 * tone[..., None]) * (0.9 + 0.12 * choroid[..., None])
    colour[..., 1] *= 1.0 + 0.1 * textures.fbm(rng, shape, 90, 2)

    disc = np.array([rng.uniform(0.25, 0.75) * w, rng.uniform(0.25, 0.75) * h])
    if rng.random() < 0.5:  # optic disc outside the canvas: only vessels reach the view
        side = rng.uniform(0, 2 * np.pi)
        disc = np.array([w / 2, h / 2]) + 0.75 * np.array([w * np.cos(side), h * np.sin(side)])
    disc_r = float(rng.uniform(38, 55))
    glow = textures.radial_falloff(shape, tuple(disc), disc_r, 4.0)
    halo = textures.radial_falloff(shape, tuple(disc), 2.2 * disc_r, 2.0)
    colour = colour * (1.0 + 0.25 * halo[..., None])
    colour += (np.array([0.98, 0.86, 0.55], np.float32) - colour) * glow[..., None]

    vessels = np.zeros(shape, np.float32)
    reflex = np.zeros(shape, np.float32)
    for k in range(rng.integers(5, 8)):
        heading = 2 * np.pi * k / 6 + rng.uniform(-0.4, 0.4)
        _grow_vessel(rng, vessels, reflex, disc + disc_r * 0.4 * np.array(
            [np.cos(heading), np.sin(heading)]), heading, 9.0, 0)
    vessels = cv2.GaussianBlur(np.minimum(vessels, 1.0), (0, 0), 1.2)
    reflex = cv2.GaussianBlur(reflex, (0, 0), 1.0)
    dark = np.array([0.42, 0.06, 0.05], np.float32)
    colour += (dark - colour) * (0.75 * vessels[..., None])
    colour += 0.15 * reflex[..., None]
    return colour.astype(np.float32)


def _grow_vessel(rng, vessels, reflex, start, heading, width, depth):
    """Draws a curving vessel starting ``width`` px wide as a random walk from ``start``,
    tapering along its length, and recursively its branches, each thinner (0.7x) than the
    vessel at the branching point; stops below 1.2 px."""
    point = np.asarray(start, np.float64)
    curvature = rng.normal(0, 0.02)
    for _ in range(int(rng.uniform(30, 60))):
        curvature = 0.9 * curvature + rng.normal(0, 0.025)
        heading += curvature
        nxt = point + 10.0 * np.array([np.cos(heading), np.sin(heading)])
        p0 = tuple(int(v) for v in np.round(point * 4))
        p1 = tuple(int(v) for v in np.round(nxt * 4))
        cv2.line(vessels, p0, p1, 1.0, max(int(round(width)), 1), cv2.LINE_AA, shift=2)
        if width >= 5:
            cv2.line(reflex, p0, p1, 1.0, 1, cv2.LINE_AA, shift=2)
        point = nxt
        width *= 0.985
        if width < 1.2:
            return
        if depth < 4 and width > 2.2 and rng.random() < 0.06:
            branch = heading + rng.choice([-1, 1]) * rng.uniform(0.5, 1.1)
            _grow_vessel(rng, vessels, reflex, point, branch, width * 0.7, depth + 1)
            width *= 0.92


@functools.lru_cache(maxsize=4)
def _view(centre: tuple[float, float], radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Illumination falloff inside the field of view and the anti-aliased circular aperture,
    both float32 (H, W, 1)."""
    falloff = textures.radial_falloff((HEIGHT, WIDTH), centre, radius * 1.05, 3.0)
    ys = np.arange(HEIGHT, dtype=np.float32)[:, None] - np.float32(centre[1])
    xs = np.arange(WIDTH, dtype=np.float32)[None, :] - np.float32(centre[0])
    aperture = np.clip((radius - np.sqrt(xs * xs + ys * ys)) / 6.0, 0.0, 1.0)
    return (0.35 + 0.75 * falloff)[..., None], aperture[..., None]


def render_frame(plan: SequencePlan, frame: int, seed: int) -> np.ndarray:
    """Renders frame ``frame`` (0-based) of ``plan``: uint8 RGB (480, 640, 3)."""
    rng = _rng(seed, plan.sequence, frame + 1)
    canvas = _fundus(plan.scene_seed)
    dx, dy = plan.camera[frame]
    x0 = int(round(_MARGIN + dx))
    y0 = int(round(_MARGIN + dy))
    image = canvas[y0:y0 + HEIGHT, x0:x0 + WIDTH].copy()

    gx, gy, strength = plan.glare[frame]
    view, aperture = _view(plan.fov_centre, plan.fov_radius)
    image *= view
    if frame not in set(plan.unlabelled.tolist()):
        layer = Layer(HEIGHT, WIDTH)
        pose, previous = _pose(plan, frame), _pose(plan, frame, previous=True)
        draw_tool(layer, plan.geometry, pose, reach=900.0)
        layer = layer.blurred(textures.motion_kernel(*(1.5 * (pose.shaft_point
                                                              - previous.shaft_point))))
        shadow = cv2.GaussianBlur(
            cv2.warpAffine(layer.alpha, np.float32([[1, 0, -18], [0, 1, 22]]), (WIDTH, HEIGHT)),
            (0, 0), 6.0)
        image *= 1.0 - 0.5 * shadow[..., None]
        image = layer.composite_onto(image)
    glare = cv2.resize(textures.radial_falloff((HEIGHT // 4, WIDTH // 4), (gx / 4, gy / 4), 22.5),
                       (WIDTH, HEIGHT), interpolation=cv2.INTER_LINEAR)
    image += (strength * glare)[..., None] * np.array([1.0, 0.92, 0.75], np.float32)
    image *= (plan.brightness[frame] * plan.tint[frame]).astype(np.float32)

    image = image * aperture + 0.015 * (1.0 - aperture)
    image = cv2.GaussianBlur(image, (0, 0), 0.8)
    image = textures.sensor_noise(rng, image, 0.014, 0.01)
    return textures.to_uint8(image)

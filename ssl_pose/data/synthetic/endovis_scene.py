"""EndoVis-like laparoscopic scenes: wet tissue, one or two articulated instruments, motion.

A sequence is planned once (:func:`plan_sequence`: instruments, smooth trajectories, camera
drift, smoke events), then any frame can be rendered independently (:func:`render_frame`),
which is what lets the writer split a sequence across worker processes.

Time runs on the *paper timeline* of the sequence (its real frame count, docs/method.md section
1); a profile with fewer frames samples that timeline evenly, so a small profile still covers
the whole range of motion, while motion blur always uses the displacement over one real frame.

Instruments: training and test sequences 1-4 use the ``needle_driver`` family (grey shaft,
short straight jaws); test sequences 5-6 use ``curved_grasper`` (black, thinner shaft, long
curved jaws), never seen in training, as EndoVis test 5-6 contain other instruments.
Tool ids follow the release's: tool1 enters from the right, tool2 from the left (train 1 and
test 1, the release's two-instrument sequences of tool1 and tool2); test 5-6 use tool1 and
tool4. Departure: train 3, whose release labels tool1 only, has tool2 too here, out of the view
for the middle third of the sequence, so the stand-in has more two-instrument training frames
than the release (data/README.md).
"""
from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from ssl_pose.config import ENDOVIS_SPEC
from ssl_pose.data.synthetic import textures
from ssl_pose.data.synthetic.instruments import Layer, ToolGeometry, articulate, draw_tool
from ssl_pose.data.synthetic.profiles import ENDOVIS_SIZES, endovis_labelled_frames

HEIGHT, WIDTH = ENDOVIS_SPEC.frame_size
_MARGIN = 80  # tissue canvas margin for camera drift, px
_DATASET_CODE = 1
_SPLIT_CODES = {"train": 0, "test": 1}

TRAINING_TOOL = ToolGeometry(
    name="needle_driver", shaft_radius=22.0, shaft_taper=0.06,
    shaft_color=(0.55, 0.56, 0.59), shaft_gloss=0.55, ring_length=16.0,
    wrist_length=52.0, wrist_radius=16.0, wrist_color=(0.70, 0.70, 0.72),
    jaw_length=58.0, jaw_base_radius=10.5, jaw_tip_radius=4.0, jaw_curve=0.0,
    jaw_color=(0.66, 0.66, 0.68), max_opening=0.8,
)
UNSEEN_TOOL = ToolGeometry(
    name="curved_grasper", shaft_radius=17.0, shaft_taper=0.06,
    shaft_color=(0.09, 0.09, 0.10), shaft_gloss=0.35, ring_length=0.0,
    wrist_length=40.0, wrist_radius=13.0, wrist_color=(0.42, 0.42, 0.44),
    jaw_length=88.0, jaw_base_radius=8.0, jaw_tip_radius=2.5, jaw_curve=0.15,
    jaw_color=(0.80, 0.77, 0.68), max_opening=0.55,
)


def tool_ids(split: str, sequence: int) -> tuple[str, ...]:
    """Instrument ids of a sequence, first the one entering from the right."""
    if split == "test" and sequence in ENDOVIS_SPEC.unseen_test_sequences:
        return ("tool1", "tool4")
    if sequence == 1 or (split == "train" and sequence == 3):
        return ("tool1", "tool2")
    return ("tool1",)


def tool_family(split: str, sequence: int) -> ToolGeometry:
    """The instrument family of a sequence (unseen geometry only in test 5-6)."""
    if split == "test" and sequence in ENDOVIS_SPEC.unseen_test_sequences:
        return UNSEEN_TOOL
    return TRAINING_TOOL


@dataclasses.dataclass(frozen=True, eq=False)
class SequencePlan:
    """Everything needed to render and label one sequence (arrays indexed by frame, 0-based).

    Attributes:
      split / sequence / frames: which sequence and how many frames.
      labelled: sorted 0-based indices of the labelled frames.
      tool_ids: one id per instrument, draw order back to front follows ``draw_order``.
      geometries: one ToolGeometry per instrument.
      shaft_point: (n_tools, frames, 2); shaft_angle, bend, opening: (n_tools, frames).
      previous_*: the same one real frame earlier (motion blur).
      end_inset: per instrument, how far inside the border the EndPoint sits, px.
      draw_order: instrument indices back to front.
      camera: (frames, 4) drift dx, dy (px), rotation (deg), zoom.
      smoke: (frames,) smoke opacity; defocus: (frames,) Gaussian blur sigma (0: sharp).
      gain: (frames,) light flicker; scene_seed: seed of the static textures.
      light_centre: vignetting centre (x, y); grade: RGB gains of the camera.
    """

    split: str
    sequence: int
    frames: int
    labelled: np.ndarray
    tool_ids: tuple[str, ...]
    geometries: tuple[ToolGeometry, ...]
    shaft_point: np.ndarray
    shaft_angle: np.ndarray
    bend: np.ndarray
    opening: np.ndarray
    previous_shaft_point: np.ndarray
    previous_shaft_angle: np.ndarray
    previous_bend: np.ndarray
    end_inset: np.ndarray
    draw_order: tuple[int, ...]
    camera: np.ndarray
    smoke: np.ndarray
    defocus: np.ndarray
    gain: np.ndarray
    scene_seed: int
    light_centre: tuple[float, float]
    grade: tuple[float, float, float]


def _rng(seed: int, split: str, sequence: int, *extra: int) -> np.random.Generator:
    return np.random.default_rng([seed, _DATASET_CODE, _SPLIT_CODES[split], sequence, *extra])


def plan_sequence(split: str, sequence: int, profile: str, seed: int) -> SequencePlan:
    """Plans sequence ``split{sequence}`` of ``profile``; deterministic in
    (seed, split, sequence)."""
    frames, n_labelled = ENDOVIS_SIZES[profile][split][sequence]
    timeline = ENDOVIS_SIZES["paper"][split][sequence][0]
    rng = _rng(seed, split, sequence)
    times = np.linspace(0.0, timeline - 1.0, frames) if frames > 1 else np.zeros(1)
    ids = tool_ids(split, sequence)
    family = tool_family(split, sequence)
    geometries = tuple(family.jittered(rng, 0.08) for _ in ids)

    def sample(values: np.ndarray, at: np.ndarray) -> np.ndarray:
        return np.interp(at, np.arange(timeline), values)

    n_tools = len(ids)
    pts, angles, bends, opens, pts0, angles0, bends0 = ([] for _ in range(7))
    for k in range(n_tools):
        from_right = k == 0
        proc = textures.smooth_process(rng, timeline, rng.uniform(25, 45), count=5)
        fast = textures.smooth_process(rng, timeline, rng.uniform(6, 12), count=1)[0]
        cx = WIDTH * (0.62 if from_right else 0.38) + rng.uniform(-30, 30)
        cy = HEIGHT * 0.5 + rng.uniform(-50, 50)
        x = cx + 0.17 * WIDTH * np.tanh(proc[0] / 1.3)
        y = cy + 0.22 * HEIGHT * np.tanh(proc[1] / 1.3)
        base_angle = (np.pi if from_right else 0.0) + rng.uniform(-0.6, 0.6)
        direction = -1.0 if from_right else 1.0
        angle = base_angle + direction * 0.3 * np.tanh(proc[2]) + 0.002 * (y - cy) * direction
        bend = 0.45 * np.tanh(proc[3] / 1.2)
        opening = geometries[k].max_opening * np.clip(0.45 + 0.55 * fast, 0.0, 1.0)
        if split == "train" and sequence == 3 and k == 1:
            x, y = _retract(x, y, angle, timeline)
        pts.append(np.stack([sample(x, times), sample(y, times)], -1))
        pts0.append(np.stack([sample(x, times - 1), sample(y, times - 1)], -1))
        angles.append(sample(angle, times))
        angles0.append(sample(angle, times - 1))
        bends.append(sample(bend, times))
        bends0.append(sample(bend, times - 1))
        opens.append(sample(opening, times))

    cam = textures.smooth_process(rng, timeline, 60.0, count=4)
    camera = np.stack([
        sample(30.0 * np.tanh(cam[0] / 1.5), times),
        sample(25.0 * np.tanh(cam[1] / 1.5), times),
        sample(1.5 * np.tanh(cam[2]), times),
        sample(1.0 + 0.035 * np.tanh(cam[3]), times),
    ], -1)
    smoke = np.zeros(timeline)
    for _ in range(rng.integers(0, 3)):
        centre, width = rng.uniform(0, timeline), rng.uniform(15, 60)
        smoke += rng.uniform(0.3, 0.6) * np.exp(-(((np.arange(timeline) - centre) / width) ** 2))
    smoke = sample(np.clip(smoke, 0.0, 0.7), times)
    defocus = np.where(rng.random(frames) < 0.05, rng.uniform(1.2, 2.5, frames), 0.0)
    defocus = np.maximum(defocus, np.where(smoke > 0.05, 3.0 * smoke, 0.0))
    gain = 1.0 + 0.03 * sample(textures.smooth_process(rng, timeline, 5.0)[0], times)
    order = tuple(int(i) for i in rng.permutation(n_tools))
    return SequencePlan(
        split=split, sequence=sequence, frames=frames,
        labelled=endovis_labelled_frames(frames, n_labelled),
        tool_ids=ids, geometries=geometries,
        shaft_point=np.stack(pts), shaft_angle=np.stack(angles), bend=np.stack(bends),
        opening=np.stack(opens), previous_shaft_point=np.stack(pts0),
        previous_shaft_angle=np.stack(angles0), previous_bend=np.stack(bends0),
        end_inset=rng.uniform(8.0, 24.0, n_tools), draw_order=order, camera=camera,
        smoke=smoke, defocus=defocus, gain=gain,
        scene_seed=int(rng.integers(2 ** 31)),
        light_centre=(WIDTH / 2 + rng.uniform(-60, 60), HEIGHT / 2 + rng.uniform(-40, 40)),
        grade=tuple(float(v) for v in rng.uniform(0.94, 1.06, 3)),
    )


def _retract(x, y, angle, timeline):
    """Pulls an instrument out of the view (along its shaft) for the middle third of the
    timeline, with 40-frame ramps."""
    t = np.arange(timeline)
    lo, hi, ramp = timeline / 3.0, 2.0 * timeline / 3.0, 40.0
    w = np.clip(np.minimum(t - lo, hi - t) / ramp, 0.0, 1.0)
    w = 0.5 - 0.5 * np.cos(np.pi * w)
    distance = 700.0 * w
    return x - distance * np.cos(angle), y - distance * np.sin(angle)


def _poses(plan: SequencePlan, frame: int, previous: bool = False):
    pts = plan.previous_shaft_point if previous else plan.shaft_point
    angles = plan.previous_shaft_angle if previous else plan.shaft_angle
    bends = plan.previous_bend if previous else plan.bend
    return [
        articulate(g, pts[k, frame], angles[k, frame], bends[k, frame], plan.opening[k, frame])
        for k, g in enumerate(plan.geometries)
    ]


def _inside(p: np.ndarray) -> bool:
    return bool(0.0 <= p[0] <= WIDTH - 1 and 0.0 <= p[1] <= HEIGHT - 1)


def _border_exit(point: np.ndarray, direction: np.ndarray) -> float:
    """Distance from an inside ``point`` along unit ``direction`` to the frame border."""
    distances = []
    for axis, bound in ((0, WIDTH - 1.0), (1, HEIGHT - 1.0)):
        d = direction[axis]
        if d > 1e-9:
            distances.append((bound - point[axis]) / d)
        elif d < -1e-9:
            distances.append(-point[axis] / d)
    return min(distances)


def _reach(pose) -> float:
    """Shaft length to draw from the shaft point: just past the frame border."""
    if _inside(pose.shaft_point):
        return _border_exit(pose.shaft_point, pose.outward) + 60.0
    return 1200.0


def frame_keypoints(plan: SequencePlan, frame: int) -> np.ndarray:
    """Keypoints of one frame: float64 (n_tools, 5, 2), joints in ENDOVIS_SPEC order, frame px;
    NaN for a joint outside the frame. The EndPoint is where the shaft leaves the frame, moved
    ``end_inset`` px back along the shaft (only when the shaft point is inside the frame)."""
    out = np.full((len(plan.tool_ids), ENDOVIS_SPEC.num_joints, 2), np.nan)
    for k, pose in enumerate(_poses(plan, frame)):
        joints = [pose.left_tip, pose.right_tip, pose.head, pose.shaft_point]
        for j, p in enumerate(joints):
            if _inside(p):
                out[k, j] = p
        if _inside(pose.shaft_point):
            run = _border_exit(pose.shaft_point, pose.outward)
            out[k, 4] = pose.shaft_point + pose.outward * max(run - plan.end_inset[k], 0.0)
    return out


@functools.lru_cache(maxsize=2)
def _tissue(scene_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Static tissue canvas (RGB float32, margin included) and a low-res smoke field."""
    rng = np.random.default_rng(scene_seed)
    shape = (HEIGHT + 2 * _MARGIN, WIDTH + 2 * _MARGIN)
    big = textures.fbm(rng, shape, 300, 3)
    folds = textures.ridges(textures.fbm(rng, shape, 170, 3), 2.5)
    creases = cv2.GaussianBlur(textures.ridges(textures.fbm(rng, shape, 120, 3), 7.0), (0, 0), 2.0)
    fine = textures.fbm(rng, shape, 14, 2)
    height_field = 1.4 * big + 0.55 * folds - 0.35 * creases
    diffuse, spec = textures.shade_height(height_field, 7.0, (0.2, -0.3, 1.0), 35.0)
    grain, _ = textures.shade_height(fine, 2.0, (0.2, -0.3, 1.0), 1.0)
    tone = np.clip(0.5 + 0.6 * textures.fbm(rng, shape, 200, 3), 0.0, 1.0)[..., None]
    fat = np.clip((textures.fbm(rng, shape, 150, 4) - 0.5) * 2.5, 0.0, 1.0)[..., None]
    capillaries = textures.ridges(
        textures.fbm(rng, shape, 40, 2) + 0.5 * textures.fbm(rng, shape, 300, 2), 40.0)[..., None]
    palette = rng.uniform(0.92, 1.08, 3).astype(np.float32)
    dark = np.array([0.55, 0.12, 0.13], np.float32) * palette
    pink = np.array([0.92, 0.50, 0.48], np.float32) * palette
    fat_col = np.array([0.93, 0.78, 0.55], np.float32)
    colour = dark + (pink - dark) * tone
    colour += (fat_col - colour) * (0.6 * fat * rng.uniform(0.2, 1.0))
    colour += (np.array([0.40, 0.04, 0.06], np.float32) - colour) * (
        0.4 * creases[..., None] + 0.25 * capillaries)
    wet = np.clip((textures.fbm(rng, shape, 90, 3) - 0.1) * 2.5, 0.0, 1.0)
    shading = (0.35 + 0.75 * diffuse) * (0.85 + 0.15 * grain)
    canvas = colour * shading[..., None] + (1.1 * spec * wet)[..., None] * np.array(
        [1.0, 0.96, 0.94], np.float32)
    smoke = textures.fbm(rng, (shape[0] // 4 + 60, shape[1] // 4 + 60), 30, 4)
    return canvas.astype(np.float32), smoke


def render_frame(plan: SequencePlan, frame: int, seed: int) -> np.ndarray:
    """Renders frame ``frame`` (0-based) of ``plan``: uint8 RGB (576, 720, 3)."""
    rng = _rng(seed, plan.split, plan.sequence, frame + 1)
    canvas, smoke_field = _tissue(plan.scene_seed)
    dx, dy, rot, zoom = plan.camera[frame]
    centre = (canvas.shape[1] / 2.0 + dx, canvas.shape[0] / 2.0 + dy)
    m = cv2.getRotationMatrix2D(centre, float(rot), float(zoom))
    m[:, 2] += (WIDTH / 2.0 - centre[0], HEIGHT / 2.0 - centre[1])
    tissue = cv2.warpAffine(canvas, m, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT)

    poses, previous = _poses(plan, frame), _poses(plan, frame, previous=True)
    layers = []
    for k in plan.draw_order:
        layer = Layer(HEIGHT, WIDTH)
        draw_tool(layer, plan.geometries[k], poses[k], reach=_reach(poses[k]))
        motion = poses[k].head - previous[k].head
        layers.append(layer.blurred(textures.motion_kernel(*(1.2 * motion))))
    occupancy = np.zeros((HEIGHT, WIDTH), np.float32)
    for layer in layers:
        occupancy = occupancy + layer.alpha * (1.0 - occupancy)
    tissue *= 1.0 - 0.55 * _shadow(occupancy)[..., None]
    image = tissue
    for layer in layers:
        image = layer.composite_onto(image)

    light = _light(plan.light_centre)
    image *= (0.12 + light * np.float32(plan.gain[frame]))[..., None] * np.asarray(
        plan.grade, np.float32)
    if plan.smoke[frame] > 0.01:
        image = _add_smoke(image, smoke_field, frame, plan.smoke[frame])
    if plan.defocus[frame] > 0:
        image = cv2.GaussianBlur(image, (0, 0), float(plan.defocus[frame]))
    image = textures.sensor_noise(rng, image, 0.012, 0.008)
    return textures.to_uint8(image)


@functools.lru_cache(maxsize=4)
def _light(centre: tuple[float, float]) -> np.ndarray:
    """Endoscope light falloff (vignetting) around ``centre``, float32 (H, W) in [0, 1]."""
    return textures.radial_falloff((HEIGHT, WIDTH), centre, 0.55 * WIDTH, 2.2)


def _shadow(occupancy: np.ndarray) -> np.ndarray:
    """Soft shadow of the instruments on the tissue: the occupancy shifted away from the light
    (down-right, 12 px) and blurred, computed at quarter resolution."""
    small = cv2.resize(occupancy, (WIDTH // 4, HEIGHT // 4), interpolation=cv2.INTER_AREA)
    shifted = cv2.warpAffine(small, np.float32([[1, 0, 3], [0, 1, 4]]), small.shape[::-1])
    soft = cv2.GaussianBlur(shifted, (0, 0), 2.5)
    return cv2.resize(soft, (WIDTH, HEIGHT), interpolation=cv2.INTER_LINEAR)


def _add_smoke(image: np.ndarray, field: np.ndarray, frame: int, opacity: float) -> np.ndarray:
    """Blends drifting whitish smoke (a low-res noise field scrolled with time) into the image."""
    fh, fw = field.shape
    ox = int(frame * 0.7) % 50
    oy = int(frame * 0.4) % 50
    crop = field[oy:oy + fh - 60, ox:ox + fw - 60]
    density = cv2.resize(crop, (WIDTH, HEIGHT), interpolation=cv2.INTER_LINEAR)
    alpha = (opacity * np.clip(0.55 + 0.6 * density, 0.0, 1.0))[..., None]
    return image * (1.0 - alpha) + alpha * np.array([0.78, 0.72, 0.70], np.float32)

"""Drawing of the paper's figures from arrays: each function returns a uint8 RGB image.

Analogues of the paper's Fig. 4 (attention maps), Fig. 6 (random swapping), Fig. 7 (training
labels), predicted skeletons beside the ground truth, and the per-frame error against the
output's total variation (the TV confidence claim). Nothing here reads files or runs a model;
``experiments.figures`` gathers the arrays. Joint colours are the paper's (``ssl_pose.viz``).
"""
from __future__ import annotations

import cv2
import numpy as np

from ssl_pose import viz
from ssl_pose.config import DatasetSpec

HEAT_COLORMAP = cv2.COLORMAP_INFERNO  # brightness rises monotonically with the value
GROUP_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")  # matplotlib hex colours


def _check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must be uint8 (H, W, 3), got {image.dtype} {image.shape}")
    return image


def heat_map(values: np.ndarray, size: tuple[int, int],
             value_range: tuple[float, float] = (0.0, 1.0)) -> np.ndarray:
    """A 2-D map as a uint8 RGB heat map (inferno: dark = low, bright yellow = high).

    Args:
      values: float (h, w) or (h, w, 1); ``value_range`` maps to the ends of the colour scale
        (values outside are clipped).
      size: (height, width) of the result; the map is resized bilinearly with pixel centres
        aligned (``cv2.INTER_LINEAR``), so a map at 1 / 2**l of a frame's resolution lands on
        the frame pixels it was computed from.
      value_range: (low, high), low < high.
    Returns:
      uint8 (height, width, 3) RGB.
    """
    values = np.asarray(values, np.float32)
    if values.ndim == 3 and values.shape[-1] == 1:
        values = values[..., 0]
    if values.ndim != 2:
        raise ValueError(f"values must be a (h, w) map, got shape {values.shape}")
    low, high = value_range
    if not high > low:
        raise ValueError(f"value_range must be (low, high) with low < high, got {value_range}")
    height, width = size
    resized = cv2.resize(values, (width, height), interpolation=cv2.INTER_LINEAR)
    scaled = np.clip((resized - low) / (high - low), 0.0, 1.0)
    grey = np.round(scaled * 255.0).astype(np.uint8)
    return cv2.applyColorMap(grey, HEAT_COLORMAP)[..., ::-1].copy()


def attention_overlay(image: np.ndarray, attention: np.ndarray, alpha: float = 0.6,
                      value_range: tuple[float, float] = (0.0, 1.0)) -> np.ndarray:
    """An attention map (any resolution covering the whole frame) blended over the frame.

    Args:
      image: uint8 (H, W, 3) RGB frame.
      attention: float (h, w[, 1]) sigmoid map of one gate, covering the same field of view.
      alpha: opacity of the heat map in [0, 1].
      value_range: the values shown darkest and brightest (the sigmoid's (0, 1) by default).
    Returns:
      uint8 (H, W, 3) RGB: ``(1 - alpha) * image + alpha * heat_map``.
    """
    image = _check_image(image)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    heat = heat_map(attention, image.shape[:2], value_range).astype(np.float32)
    out = (1.0 - alpha) * image.astype(np.float32) + alpha * heat
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def attention_row(image: np.ndarray, gates: dict[str, np.ndarray],
                  caption: str = "") -> tuple[list[np.ndarray], list[str]]:
    """Tiles of one frame for Fig. 4: the frame, then each gate's map blended over it.

    Args:
      image: uint8 (H, W, 3) RGB frame.
      gates: gate name -> float (h, w[, 1]) sigmoid map (``ssl_pose.model.attention_model``
        outputs of this frame), shown in the given order.
      caption: caption of the frame tile.
    Returns:
      (tiles, captions) for ``viz.contact_sheet``; a gate's caption gives its resolution and
      its value range.
    """
    tiles, captions = [_check_image(image)], [caption]
    for name, gate in gates.items():
        gate = np.asarray(gate, np.float32)
        tiles.append(attention_overlay(image, gate))
        captions.append(f"{name} {gate.shape[0]}x{gate.shape[1]}: "
                        f"{gate.min():.2f}..{gate.max():.2f}")
    return tiles, captions


def swap_provenance(image: np.ndarray, from_second: np.ndarray) -> np.ndarray:
    """Fig. 6's view of a randomly swapped frame: the second frame's part in BGR.

    Args:
      image: uint8 (H, W, 3) RGB result of random swapping.
      from_second: bool (H, W) or (W,) (per column), True where the pixel came from the
        partner (second) frame.
    Returns:
      uint8 (H, W, 3): the first frame's part as it is (RGB), the second's with its colour
      channels reversed, as the paper shows them.
    """
    image = _check_image(image)
    mask = np.asarray(from_second, bool)
    if mask.shape == image.shape[1:2]:
        mask = np.broadcast_to(mask[None, :], image.shape[:2])
    if mask.shape != image.shape[:2]:
        raise ValueError(f"from_second of shape {mask.shape} does not fit an image of shape "
                         f"{image.shape}")
    return np.where(mask[..., None], image[..., ::-1], image)


def joint_legend(spec: DatasetSpec, width: int, height: int = 28) -> np.ndarray:
    """A strip naming each joint beside a disc of its colour (Fig. 7's caption as a picture).

    Returns uint8 (height, width, 3) RGB on black.
    """
    strip = np.zeros((height, width, 3), np.uint8)
    step = width / spec.num_joints
    for j, name in enumerate(spec.joint_names):
        x = int(j * step) + 12
        cv2.circle(strip, (x, height // 2), 7, viz.JOINT_COLOURS[spec.name][name], -1,
                   cv2.LINE_AA)
        cv2.putText(strip, name, (x + 11, height // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return strip


def title_bar(image: np.ndarray, text: str, height: int = 30) -> np.ndarray:
    """``image`` with a black strip holding ``text`` (white) on top: uint8 (height + H, W, 3)."""
    image = _check_image(image)
    strip = np.zeros((height, image.shape[1], 3), np.uint8)
    cv2.putText(strip, text, (8, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255),
                1, cv2.LINE_AA)
    return np.concatenate([strip, image], axis=0)


def marker_scale(image: np.ndarray) -> int:
    """Disc radius (px) for drawing on ``image`` so joints stay visible at a ~360 px tile."""
    return max(3, int(round(image.shape[1] / 110)))


def label_figure(image: np.ndarray, keypoints: np.ndarray, spec: DatasetSpec) -> np.ndarray:
    """A training frame with its labels in the paper's joint colours, a legend below (Fig. 7).

    Args:
      image: uint8 (H, W, 3) RGB frame.
      keypoints: (n_instruments, J, 2) (x, y) in the image's pixels, NaN = not annotated.
    Returns:
      uint8 (H + 28, W, 3) RGB.
    """
    image = _check_image(image)
    radius = marker_scale(image)
    drawn = viz.draw_skeleton(image, keypoints, spec, radius=radius,
                              thickness=max(1, radius // 2))
    return np.concatenate([drawn, joint_legend(spec, image.shape[1])], axis=0)


def prediction_overlay(image: np.ndarray, predicted: np.ndarray, ground_truth: np.ndarray,
                       spec: DatasetSpec) -> np.ndarray:
    """Predicted skeletons (discs and limbs) with the ground truth as small crosses on top.

    Args:
      image: uint8 (H, W, 3) RGB frame.
      predicted: (n_pred, J, 2) parsed instruments, (x, y) in the image's pixels, NaN missing.
      ground_truth: (n_gt, J, 2) labels in the same pixels, NaN = not annotated.
    Returns:
      uint8 (H, W, 3) RGB. Every annotated joint gets a cross in its joint colour outlined in
      black, so a prediction on the spot shows as a cross inside a disc of the same colour.
    """
    image = _check_image(image)
    radius = marker_scale(image)
    out = viz.draw_skeleton(image, np.asarray(predicted, np.float64).reshape(-1, spec.num_joints,
                                                                              2),
                            spec, radius=radius, thickness=max(1, radius // 2))
    gt = np.asarray(ground_truth, np.float64).reshape(-1, spec.num_joints, 2)
    size = 3 * radius
    colours = [viz.JOINT_COLOURS[spec.name][n] for n in spec.joint_names]
    for inst in gt:
        for j, (x, y) in enumerate(inst):
            if np.isnan(x) or np.isnan(y):
                continue
            centre = (int(round(x)), int(round(y)))
            cv2.drawMarker(out, centre, (0, 0, 0), cv2.MARKER_CROSS, size, 4, cv2.LINE_AA)
            cv2.drawMarker(out, centre, colours[j], cv2.MARKER_CROSS, size, 2, cv2.LINE_AA)
    return out


def quartile_means(tv: np.ndarray, error: np.ndarray,
                   bins: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(median TV, mean error) of each TV quantile bin, lowest TV first.

    Bins as ``ssl_pose.evaluation.tv_report`` (quantile edges, the top edge inclusive); the
    mean ignores NaN errors (frames without a matched joint); a bin without a finite error
    gives NaN.
    """
    tv, error = np.asarray(tv, np.float64), np.asarray(error, np.float64)
    if tv.shape != error.shape or tv.ndim != 1 or not len(tv):
        raise ValueError(f"tv and error must be equal non-empty 1-D arrays, got {tv.shape} "
                         f"and {error.shape}")
    edges = np.quantile(tv, np.linspace(0, 1, bins + 1))
    which = np.clip(np.searchsorted(edges, tv, side="right") - 1, 0, bins - 1)
    centres, means = np.full(bins, np.nan), np.full(bins, np.nan)
    for b in range(bins):
        inside = which == b
        if inside.any():
            centres[b] = np.median(tv[inside])
        finite = inside & np.isfinite(error)
        if finite.any():
            means[b] = error[finite].mean()
    return centres, means


def tv_error_plot(panels: list[dict], size: tuple[int, int] = (480, 1100),
                  dpi: int = 100) -> np.ndarray:
    """Per-frame error against TV, one panel per dataset, as a uint8 RGB image (matplotlib).

    Args:
      panels: one dict per panel with ``title`` (str), ``tv`` and ``error_px`` (float (N,)
        per-frame TV of the output maps and mean matched-joint error in original-frame
        pixels, NaN when no joint matched) and ``group`` ((N,) str: the colour series, e.g.
        "seen" / "unseen"). Frames with a NaN error are counted in the legend but not drawn.
      size: (height, width) of the image in pixels.
    Returns:
      uint8 (height, width, 3) RGB: linear axes labelled "total variation of the output maps"
      and "mean joint error (px)", one colour per group, and the mean error per TV quartile
      (over all groups) as a black line.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not panels:
        raise ValueError("tv_error_plot needs at least one panel")
    height, width = size
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, panel in zip(axes, panels):
        tv = np.asarray(panel["tv"], np.float64)
        error = np.asarray(panel["error_px"], np.float64)
        group = np.asarray(panel["group"]).astype(str)
        if not (tv.shape == error.shape == group.shape) or tv.ndim != 1 or not len(tv):
            raise ValueError(f"panel {panel.get('title')!r}: tv, error_px and group must be "
                             f"equal non-empty 1-D arrays, got {tv.shape}, {error.shape}, "
                             f"{group.shape}")
        for k, name in enumerate(dict.fromkeys(group)):
            members = group == name
            shown = members & np.isfinite(error)
            hidden = int(members.sum() - shown.sum())
            label = f"{name} ({int(shown.sum())} frames" + (
                f", {hidden} without a match not shown)" if hidden else ")")
            ax.scatter(tv[shown], error[shown], s=14, alpha=0.6, label=label,
                       color=GROUP_COLOURS[k % len(GROUP_COLOURS)], edgecolors="none")
        centres, means = quartile_means(tv, error)
        ax.plot(centres, means, "k-o", lw=2, ms=5, label="mean error per TV quartile")
        ax.set_xlabel("total variation of the output maps")
        ax.set_ylabel("mean joint error (px, original frame)")
        ax.set_title(panel["title"], fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.suptitle("Per-frame error against TV (low TV = low confidence = larger error expected)",
                 fontsize=11)
    fig.tight_layout()
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[..., :3])

"""Drawing of keypoints and skeletons on frames, and contact sheets of several frames.

Colours follow Fig. 7 of the paper: EndoVis claspers red and blue, head green, shaft yellow,
end cyan; RMIT tips cyan and blue, shaft green, end red. They are given in RGB; pass
``bgr=True`` when drawing on an OpenCV (BGR) image.
"""
from __future__ import annotations

import cv2
import numpy as np

from ssl_pose.config import DatasetSpec

RED, GREEN, BLUE = (255, 0, 0), (0, 255, 0), (0, 0, 255)
YELLOW, CYAN = (255, 255, 0), (0, 255, 255)
JOINT_COLOURS = {
    "endovis": {"LeftClasper": RED, "RightClasper": BLUE, "Head": GREEN, "Shaft": YELLOW,
                "End": CYAN},
    "rmit": {"Tip1": CYAN, "Tip2": BLUE, "Shaft": GREEN, "End": RED},
}
# Lines drawn for a dataset without connection maps (RMIT): tips to shaft, shaft to end.
_DRAWN_LINES = {"rmit": (("Tip1", "Shaft"), ("Tip2", "Shaft"), ("Shaft", "End"))}


def drawing_limbs(spec: DatasetSpec) -> tuple[tuple[int, int], ...]:
    """Joint index pairs joined by a line: the spec's limbs, or for RMIT tips-shaft-end."""
    if spec.limbs:
        return spec.limbs
    return tuple((spec.joint_index(a), spec.joint_index(b))
                 for a, b in _DRAWN_LINES.get(spec.name, ()))


def draw_skeleton(
    image: np.ndarray,
    keypoints: np.ndarray,
    spec: DatasetSpec,
    bgr: bool = False,
    radius: int = 5,
    thickness: int = 2,
) -> np.ndarray:
    """Draws instruments' joints (filled discs, one colour per joint) and limbs (white lines).

    Args:
      image: uint8 (H, W, 3), RGB (or BGR with ``bgr=True``); not modified.
      keypoints: (n_instruments, n_joints, 2) (x, y) in the image's pixels, joints in
        ``spec.joint_names`` order; NaN joints are skipped (and their limbs).
      spec: the dataset spec naming the joints.
    Returns:
      A new uint8 image with the drawing.
    """
    keypoints = np.asarray(keypoints, np.float64)
    if keypoints.ndim != 3 or keypoints.shape[1:] != (spec.num_joints, 2):
        raise ValueError(
            f"keypoints must be (n_instruments, {spec.num_joints}, 2) for {spec.name}, "
            f"got shape {keypoints.shape}")
    out = np.ascontiguousarray(image, np.uint8).copy()
    colours = [JOINT_COLOURS[spec.name][n] for n in spec.joint_names]
    if bgr:
        colours = [c[::-1] for c in colours]
    lines = drawing_limbs(spec)

    def pt(p):
        return int(round(p[0] * 16)), int(round(p[1] * 16))

    for inst in keypoints:
        for a, b in lines:
            if not (np.isnan(inst[a]).any() or np.isnan(inst[b]).any()):
                cv2.line(out, pt(inst[a]), pt(inst[b]), (255, 255, 255), thickness,
                         cv2.LINE_AA, shift=4)
        for j, p in enumerate(inst):
            if not np.isnan(p).any():
                cv2.circle(out, pt(p), radius * 16, (0, 0, 0), -1, cv2.LINE_AA, shift=4)
                cv2.circle(out, pt(p), (radius - 1) * 16, colours[j], -1, cv2.LINE_AA, shift=4)
    return out


def draw_prediction(image_bgr: np.ndarray, instruments: np.ndarray, spec: DatasetSpec,
                    caption: str | None = None) -> np.ndarray:
    """A decoded OpenCV frame (uint8 ``(H, W, 3)`` BGR) with its parsed instruments' skeletons
    (``(n, J, 2)`` frame pixels, ``draw_skeleton``) and, if given, ``caption`` at its top left:
    the overlays of ``evaluate --overlays`` and ``predict --overlay_video``. Returns a new
    contiguous BGR image."""
    out = draw_skeleton(image_bgr, instruments, spec, bgr=True)
    if caption:
        draw_caption(out, caption, (8, 24))
    return out


def contact_sheet(
    images: list[np.ndarray],
    columns: int,
    captions: list[str] | None = None,
    tile_width: int | None = None,
    gap: int = 4,
) -> np.ndarray:
    """Tiles images into a grid, row by row, on a black background.

    Args:
      images: uint8 (H, W, 3) images, any sizes; each is resized to ``tile_width`` (default:
        the first image's width) keeping its aspect ratio; rows are as tall as their tallest.
      columns: tiles per row (>= 1).
      captions: optional text drawn at the top-left of each tile.
      gap: pixels between tiles.
    Returns:
      uint8 (H, W, 3) sheet, same channel order as the inputs.
    """
    if not images:
        raise ValueError("contact_sheet needs at least one image")
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    if captions is not None and len(captions) != len(images):
        raise ValueError(f"{len(captions)} captions for {len(images)} images")
    tile_width = tile_width or images[0].shape[1]
    tiles = []
    for k, img in enumerate(images):
        h = int(round(img.shape[0] * tile_width / img.shape[1]))
        tile = cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA)
        if captions is not None:
            draw_caption(tile, captions[k], (8, 24))
        tiles.append(tile)
    rows = [tiles[i:i + columns] for i in range(0, len(tiles), columns)]
    heights = [max(t.shape[0] for t in row) for row in rows]
    sheet = np.zeros((sum(heights) + gap * (len(rows) - 1),
                      columns * tile_width + gap * (columns - 1), 3), np.uint8)
    y = 0
    for row, height in zip(rows, heights):
        for c, tile in enumerate(row):
            x = c * (tile_width + gap)
            sheet[y:y + tile.shape[0], x:x + tile_width] = tile
        y += height + gap
    return sheet


def draw_caption(image: np.ndarray, text: str, origin: tuple[int, int], scale: float = 0.6) -> None:
    """Draws white ``text`` with a black outline into uint8 ``(H, W, 3)`` ``image``, in place;
    ``origin`` is the (x, y) pixel of the text's bottom-left corner.

    The outline is the text's own mask dilated by 2 pixels: drawing the text a second time
    with a thicker pen would not do, as OpenCV widens the letter spacing with the thickness.
    """
    mask = np.zeros(image.shape[:2], np.uint8)
    cv2.putText(mask, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, 255, 1, cv2.LINE_AA)
    outline = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    x, y, w, h = cv2.boundingRect(outline)
    box = image[y:y + h, x:x + w]
    for alpha, value in ((outline, 0.0), (mask, 255.0)):
        weight = (alpha[y:y + h, x:x + w].astype(np.float32) / 255.0)[..., None]
        box[...] = np.round(box * (1.0 - weight) + value * weight).astype(np.uint8)


def overlay_maps(image: np.ndarray, maps: np.ndarray, spec: DatasetSpec,
                 alpha: float = 0.7) -> np.ndarray:
    """Blends target / output maps over an RGB image, each joint channel in its joint colour.

    Args:
      image: uint8 (H, W, 3) RGB.
      maps: float (H, W, C) at the image's size, joint maps first (``spec`` channel order);
        connection maps (if any) are drawn in white, fainter.
      spec: the dataset spec.
      alpha: opacity of a map value of 1.
    Returns:
      A new uint8 RGB image.
    """
    maps = np.clip(np.asarray(maps, np.float32), 0.0, 1.0)
    if maps.shape[:2] != image.shape[:2] or maps.shape[-1] < spec.num_joints:
        raise ValueError(f"maps of shape {maps.shape} do not fit an image of shape "
                         f"{image.shape} and {spec.num_joints} joints")
    colours = np.array([JOINT_COLOURS[spec.name][n] for n in spec.joint_names], np.float32)
    layers = [maps[..., : spec.num_joints, None] * colours]  # (H, W, J, 3)
    weights = [maps[..., : spec.num_joints]]
    if maps.shape[-1] > spec.num_joints:
        limbs = 0.5 * maps[..., spec.num_joints:].max(axis=-1, keepdims=True)
        layers.append(limbs[..., None] * np.full(3, 255.0, np.float32))
        weights.append(limbs)
    weight = np.clip(np.concatenate(weights, -1).sum(-1, keepdims=True), 0, 1) * alpha
    colour = np.concatenate(layers, axis=2).sum(axis=2)
    total = np.concatenate(weights, -1).sum(-1, keepdims=True)
    colour = np.where(total > 0, colour / np.maximum(total, 1e-6), 0.0)
    out = image.astype(np.float32) * (1 - weight) + colour * weight
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def to_uint8_rgb(image: np.ndarray) -> np.ndarray:
    """A network input in [-1, 1] (H, W, 3) back to uint8 RGB."""
    return np.clip((np.asarray(image) * 127.5 + 127.5) + 0.5, 0, 255).astype(np.uint8)

"""Pseudo-label folders: the format `experiments.pseudo_label` writes and the pipeline reads.

A folder holds::

    <dir>/pseudo_labels.json     index: settings used + one entry per kept frame
    <dir>/maps/<split><seq>/<frame:06d>.f16.zlib

Each map file is the zlib-compressed raw bytes of a little-endian float16 array of shape
``(H, W, C)`` (the raw network output at input resolution, all channels), so the training
pipeline reads it with TensorFlow ops alone (``tf.io.read_file`` -> ``tf.io.decode_compressed``
with ``"ZLIB"`` -> ``tf.io.decode_raw`` as float16), in parallel and without ``py_function``.

Index entries: ``dataset, split, sequence, frame_index, image_path, tv, file`` (``file``
relative to the folder). The top level also records ``map_shape`` ([H, W, C]), ``input_size``
and ``settings`` (checkpoint, confidence rule and thresholds) so a run can say exactly which
pseudo labels it trained on.
"""
from __future__ import annotations

import dataclasses
import json
import os
import zlib

import numpy as np

from ssl_pose.jsonfile import write_json

INDEX_NAME = "pseudo_labels.json"
FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class PseudoLabel:
    """One kept frame: where its image is and where its soft target maps are."""

    dataset: str
    split: str
    sequence: int
    frame_index: int
    image_path: str
    tv: float
    file: str


def map_file_name(split: str, sequence: int, frame_index: int) -> str:
    """Relative path of one frame's map file inside a pseudo-label folder."""
    return os.path.join("maps", f"{split}{sequence}", f"{frame_index:06d}.f16.zlib")


def encode_maps(maps: np.ndarray) -> bytes:
    """float ``(H, W, C)`` maps -> zlib-compressed little-endian float16 bytes."""
    maps = np.asarray(maps)
    if maps.ndim != 3:
        raise ValueError(f"pseudo-label maps must be (H, W, C), got shape {maps.shape}")
    return zlib.compress(np.ascontiguousarray(maps, dtype="<f2").tobytes(), level=6)


def decode_maps(data: bytes, shape) -> np.ndarray:
    """Inverse of :func:`encode_maps`: float32 array of ``shape``."""
    return np.frombuffer(zlib.decompress(data), dtype="<f2").reshape(shape).astype(np.float32)


def write_index(folder: str, labels, map_shape, input_size, settings: dict) -> str:
    """Write ``pseudo_labels.json`` for ``labels`` (a sequence of PseudoLabel); returns its path."""
    index = {
        "format_version": FORMAT_VERSION,
        "map_shape": [int(v) for v in map_shape],
        "input_size": [int(v) for v in input_size],
        "settings": settings,
        "frames": [dataclasses.asdict(label) for label in labels],
    }
    return write_json(os.path.join(folder, INDEX_NAME), index, indent=1)


def read_index(folder: str) -> tuple[list[PseudoLabel], dict]:
    """Read a pseudo-label folder's index: (labels, header with map_shape/input_size/settings).

    Raises FileNotFoundError naming the expected index file when ``folder`` is not a
    pseudo-label folder (see data/README.md, "Pseudo-label folders").
    """
    path = os.path.join(folder, INDEX_NAME)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"{folder!r} is not a pseudo-label folder: expected {path} as written by "
            "`python -m experiments.pseudo_label` (see data/README.md, 'Pseudo-label folders')"
        )
    with open(path) as f:
        index = json.load(f)
    if index.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: format_version {index.get('format_version')!r}, expected {FORMAT_VERSION}"
        )
    labels = [PseudoLabel(**entry) for entry in index.pop("frames")]
    return labels, index

"""The predictions file: parsed instruments as JSON, for ``evaluate --predictions`` and the
poses of ``experiments.predict``.

A file is ``{"dataset": name, "coordinates": COORDINATES, "frames": [frame, ...]}`` (predict
adds fields of its own between the two); each frame names itself (evaluate: split, sequence,
frame, image_path; predict: frame, image_path, frame_size, tv_band) and holds its ``tv`` and
``instruments``, a list of ``instrument_entry``: ``joints`` maps each joint name to ``[x, y]``
in original-frame pixels or None when the joint was not found, ``score`` is the instrument's
parse score. ``instrument_entry`` may add per-joint fields of the same shape (predict's map
values).
"""
from __future__ import annotations

import numpy as np

from ssl_pose import config

COORDINATES = "(x, y) original-frame pixels"


def joint_values(values, spec: config.DatasetSpec) -> dict:
    """``{joint name: value or None}`` of a per-joint sequence (NaN -> None); a value is a
    float or an (x, y) pair of floats."""
    out = {}
    for name, value in zip(spec.joint_names, values):
        value = np.asarray(value, np.float64)
        out[name] = None if np.isnan(value).any() else (
            float(value) if value.ndim == 0 else [float(v) for v in value])
    return out


def instrument_entry(keypoints: np.ndarray, score: float, spec: config.DatasetSpec,
                     **per_joint) -> dict:
    """One instrument: ``keypoints`` ``(J, 2)`` frame pixels (NaN = not found) as ``joints``,
    ``score``, and each of ``per_joint`` (a ``(J,)`` or ``(J, 2)`` array) as a field of the
    same name, ``{joint name: value or None}``."""
    entry = {"joints": joint_values(keypoints, spec), "score": float(score)}
    entry.update({name: joint_values(v, spec) for name, v in per_joint.items()})
    return entry


def predictions_file(spec: config.DatasetSpec, frames: list, **header) -> dict:
    """The file's whole value: dataset, coordinates, ``header``'s fields, then ``frames``."""
    return {"dataset": spec.name, "coordinates": COORDINATES, **header, "frames": frames}

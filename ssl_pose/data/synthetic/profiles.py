"""Sizes of the synthetic stand-in: one table per dataset, one row per profile.

``smoke``: a few frames per sequence, all sequences and the full layout (tests).
``quick``: enough for CPU training runs at reduced resolution (minutes to generate).
``paper``: the frame counts and label fractions of the real datasets (Table 1 of the paper,
docs/method.md section 1).

EndoVis entries are ``(frames, labelled frames)`` per sequence. RMIT entries are
``(lines, unlabelled lines in the training half, unlabelled lines in the test half)``: the
training half of a sequence is its first ``floor(L / 2)`` labelled frames (L = labelled lines)
and the unlabelled lines before the last of them, so the paper row reproduces Table 1
(seq3: 547 lines, 271 / 276 per half with 6 / 10 unlabelled, i.e. 265 / 266 labelled).
"""
from __future__ import annotations

import numpy as np

PROFILES = ("smoke", "quick", "paper")

ENDOVIS_SIZES: dict[str, dict[str, dict[int, tuple[int, int]]]] = {
    "smoke": {
        "train": {1: (6, 2), 2: (5, 1), 3: (5, 1), 4: (5, 1)},
        "test": {1: (4, 2), 2: (3, 1), 3: (3, 1), 4: (3, 1), 5: (4, 2), 6: (4, 2)},
    },
    "quick": {
        "train": {1: (180, 36), 2: (180, 36), 3: (180, 36), 4: (180, 36)},
        "test": {1: (80, 40), 2: (80, 40), 3: (80, 40), 4: (80, 40), 5: (120, 50), 6: (120, 50)},
    },
    "paper": {
        "train": {1: (1107, 210), 2: (1125, 240), 3: (1124, 252), 4: (1123, 238)},
        "test": {1: (370, 80), 2: (375, 76), 3: (375, 76), 4: (375, 76),
                 5: (1500, 301), 6: (1500, 301)},
    },
}

RMIT_SIZES: dict[str, dict[int, tuple[int, int, int]]] = {
    "smoke": {1: (6, 0, 0), 2: (4, 0, 0), 3: (8, 1, 1)},
    "quick": {1: (200, 0, 0), 2: (150, 0, 0), 3: (250, 3, 5)},
    "paper": {1: (402, 0, 0), 2: (222, 0, 0), 3: (547, 6, 10)},
}


def check_profile(profile: str) -> None:
    """Raises ValueError naming the known profiles when ``profile`` is not one of them."""
    if profile not in PROFILES:
        raise ValueError(f"unknown synthetic profile {profile!r}; expected one of {PROFILES}")


def endovis_labelled_frames(frames: int, labelled: int) -> np.ndarray:
    """0-based indices of the labelled frames of a sequence: ``labelled`` frames spread evenly
    (frame ``floor((i + 0.5) * frames / labelled)``), as the release labels every ~5th frame."""
    if not 0 <= labelled <= frames:
        raise ValueError(f"labelled={labelled} must be within [0, frames={frames}]")
    return np.floor((np.arange(labelled) + 0.5) * frames / labelled).astype(int)


def rmit_unlabelled_lines(lines: int, first: int, second: int) -> np.ndarray:
    """0-based line indices whose coordinates are ``-1`` (instrument out of view).

    ``first`` of them form one run in the middle of the training half, ``second`` one run in
    the middle of the test half (runs away from the split, so the halves are unambiguous).
    """
    labelled = lines - first - second
    train_lines = labelled // 2 + first
    runs = []
    for count, lo, hi in ((first, 0, train_lines), (second, train_lines, lines)):
        if count:
            start = lo + (hi - lo - count) // 2
            runs.append(np.arange(start, start + count))
    return np.concatenate(runs).astype(int) if runs else np.zeros(0, int)

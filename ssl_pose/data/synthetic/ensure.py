"""Generate-once access to the synthetic stand-in, with atomic completion.

A complete output holds a marker file (generator version, dataset, profile, seed). The data
are written into a temporary sibling folder and renamed into place only when complete, so an
interrupted run never leaves a half-written dataset where the loaders look.
"""
from __future__ import annotations

import logging
import os
import shutil
import time

from ssl_pose.config import ENDOVIS, RMIT, get_spec
from ssl_pose.data import layout
from ssl_pose.folders import partial_folder, remove_dead_leftovers, replace_folder
from ssl_pose.data.synthetic.profiles import check_profile
from ssl_pose.data.synthetic.writer import (
    generate_endovis, generate_rmit, marker_content, read_marker)

_GENERATORS = {ENDOVIS: generate_endovis, RMIT: generate_rmit}
_log = logging.getLogger(__name__)


def is_synthetic_output(path: str) -> bool:
    """Whether ``path`` holds a complete synthetic output (any settings)."""
    return read_marker(path) is not None


def generate_atomically(dataset: str, root: str, profile: str, seed: int,
                        workers: int | None = None) -> str:
    """Generates into ``ssl_pose.folders.partial_folder(root)`` and then replaces ``root`` by
    it, after removing what a killed earlier writer left beside ``root``
    (``folders.remove_dead_leftovers``, logged).

    Whatever was at ``root`` is removed once the new data are complete (callers decide
    whether that is allowed). Returns ``root``.
    """
    get_spec(dataset)
    check_profile(profile)
    root = os.path.abspath(root)
    for path in remove_dead_leftovers(root):
        _log.warning("removed %s, left by a synthetic-data writer that was killed", path)
    tmp = partial_folder(root)
    started = time.monotonic()
    try:
        _GENERATORS[dataset](tmp, profile=profile, seed=seed, workers=workers)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace_folder(tmp, root)
    _log.info("synthetic %s (%s, seed %d) written to %s in %.1f s",
              dataset, profile, seed, root, time.monotonic() - started)
    return root


def ensure_synthetic(dataset: str, profile: str = "quick", root: str | None = None,
                     seed: int = 0) -> str:
    """The root of the synthetic ``dataset`` at ``profile``/``seed``, generated on first use.

    ``root`` defaults to ``layout.default_synthetic_root(dataset, profile)``. An existing
    output whose marker matches (generator version, dataset, profile, seed) is reused; one
    whose marker differs is regenerated. A non-empty folder without a marker is not synthetic
    data and is never deleted: ValueError.
    """
    get_spec(dataset)
    check_profile(profile)
    root = os.path.abspath(root or layout.default_synthetic_root(dataset, profile))
    marker = read_marker(root) if os.path.isdir(root) else None
    if marker == marker_content(dataset, profile, seed):
        return root
    if marker is None and os.path.isdir(root) and os.listdir(root):
        raise ValueError(
            f"{root} is not empty and holds no synthetic-data marker; refusing to replace it. "
            "Pass another root or remove the folder (see data/README.md)."
        )
    if marker is not None:
        _log.info("synthetic data at %s were made with %s; regenerating", root, marker)
    os.makedirs(os.path.dirname(root), exist_ok=True)
    return generate_atomically(dataset, root, profile, seed)

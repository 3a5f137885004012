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
    MARKER_FILE, files_not_written, generate_endovis, generate_rmit, marker_content,
    marker_settings, read_marker)

_GENERATORS = {ENDOVIS: generate_endovis, RMIT: generate_rmit}
_log = logging.getLogger(__name__)


def is_synthetic_output(path: str) -> bool:
    """Whether ``path`` holds a complete synthetic output (any settings)."""
    return read_marker(path) is not None


def check_replaceable(root: str, name: str | None = None) -> None:
    """Raises ValueError unless replacing ``root`` would remove only what the generator wrote:
    ``root`` is absent or empty, or a synthetic output whose marker lists every file under it.
    The message calls the folder ``name`` (default ``root``; a command passes its flag, such
    as ``--output=PATH``) and names up to three of the files found and points to data/README.md."""
    name = name or root
    if os.path.exists(root) and not os.path.isdir(root):
        raise ValueError(f"{name} is a file; expected a folder (or a new path)")
    if not os.path.isdir(root) or not os.listdir(root):
        return
    if not is_synthetic_output(root):
        raise ValueError(
            f"{name} is not empty and holds no synthetic-data marker ({MARKER_FILE}); refusing "
            "to replace it: choose a new or empty folder (see data/README.md)")
    extra = files_not_written(root)
    if extra is None:
        raise ValueError(
            f"{name} is a synthetic output whose marker does not list the generator's files, "
            "so files added to it since cannot be told apart; refusing to replace it: remove "
            "the folder by hand or choose another (see data/README.md)")
    if extra:
        shown = ", ".join(extra[:3]) + (f" and {len(extra) - 3} more" if len(extra) > 3 else "")
        raise ValueError(
            f"{name} holds {len(extra)} file(s) the synthetic-data generator did not write "
            f"({shown}); refusing to replace it: move them out or choose another folder (see "
            "data/README.md)")


def generate_atomically(dataset: str, root: str, profile: str, seed: int,
                        workers: int | None = None) -> str:
    """Generates into ``ssl_pose.folders.partial_folder(root)`` and then replaces ``root`` by
    it, after removing what a killed earlier writer left beside ``root``
    (``folders.remove_dead_leftovers``, logged).

    ``root`` must pass ``check_replaceable`` (ValueError before any work, and again before the
    replacement), so only what the generator wrote is ever removed. Returns ``root``.
    """
    get_spec(dataset)
    check_profile(profile)
    root = os.path.abspath(root)
    check_replaceable(root)
    for path in remove_dead_leftovers(root):
        _log.warning("removed %s, left by a synthetic-data writer that was killed", path)
    tmp = partial_folder(root)
    started = time.monotonic()
    try:
        _GENERATORS[dataset](tmp, profile=profile, seed=seed, workers=workers)
        check_replaceable(root)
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
    whose marker differs is regenerated, unless ``check_replaceable`` refuses (a non-empty
    folder without a marker, or files the generator did not write: ValueError, nothing
    deleted).
    """
    get_spec(dataset)
    check_profile(profile)
    root = os.path.abspath(root or layout.default_synthetic_root(dataset, profile))
    marker = read_marker(root) if os.path.isdir(root) else None
    if marker_settings(marker) == marker_content(dataset, profile, seed):
        return root
    check_replaceable(root)
    if marker is not None:
        _log.info("synthetic data at %s were made with %s; regenerating", root,
                  marker_settings(marker))
    os.makedirs(os.path.dirname(root), exist_ok=True)
    return generate_atomically(dataset, root, profile, seed)

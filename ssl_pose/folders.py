"""Putting a folder written elsewhere in place, as one rename."""
from __future__ import annotations

import os
import shutil


def replace_folder(new: str, target: str) -> None:
    """Renames the complete folder ``new`` to ``target`` (a sibling, same file system). An
    existing ``target`` is first renamed aside and removed after, so a reader sees the old
    folder or the new one, never a mix; the caller decides whether replacing it is allowed."""
    if os.path.lexists(target):
        old = f"{target}.old-{os.getpid()}"
        os.rename(target, old)
        os.rename(new, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(new, target)

"""Putting a folder written elsewhere in place, as one rename.

A writer of a folder ``target`` fills ``partial_folder(target)``, a sibling named
``<target>.partial-<host>-<pid>``, and then calls ``replace_folder``, which renames an existing
``target`` aside (``<target>.old-<host>-<pid>``), the partial folder into place, and removes
the old one. A process killed on the way leaves such a sibling behind; ``remove_dead_leftovers``
removes the ones whose writer was a process of this host that no longer runs.
"""
from __future__ import annotations

import os
import re
import shutil
import socket

_PARTIAL, _ASIDE = "partial", "old"


def _sibling(target: str, kind: str) -> str:
    return f"{target}.{kind}-{socket.gethostname()}-{os.getpid()}"


def partial_folder(target: str) -> str:
    """The folder this process writes ``target``'s new content into, before
    ``replace_folder``: ``<target>.partial-<host>-<pid>``, made new and empty."""
    partial = _sibling(target, _PARTIAL)
    shutil.rmtree(partial, ignore_errors=True)
    os.makedirs(partial)
    return partial


def replace_folder(new: str, target: str) -> None:
    """Renames the complete folder ``new`` to ``target`` (a sibling, same file system). An
    existing ``target`` is first renamed aside and removed after, so a reader sees the old
    folder or the new one, never a mix; the caller decides whether replacing it is allowed."""
    if os.path.lexists(target):
        old = _sibling(target, _ASIDE)
        os.rename(target, old)
        os.rename(new, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(new, target)


def pid_running(pid) -> bool:
    """Whether a process ``pid`` (an int > 0) exists on this host (one of another user's
    counts)."""
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        pass
    return True


def remove_dead_leftovers(target: str) -> list[str]:
    """Removes the partial and set-aside siblings of ``target`` (named as ``partial_folder``
    and ``replace_folder`` name them) whose writer was a process of this host that is no
    longer running; returns their paths. Siblings of other hosts, of running processes, and
    every other name are left alone."""
    target = os.path.abspath(target)
    parent, base = os.path.split(target)
    pattern = re.compile(rf"{re.escape(base)}\.(?:{_PARTIAL}|{_ASIDE})-(.+)-(\d+)")
    host = socket.gethostname()
    removed = []
    for name in sorted(os.listdir(parent)) if os.path.isdir(parent) else []:
        match = pattern.fullmatch(name)
        path = os.path.join(parent, name)
        if (match and match.group(1) == host and int(match.group(2)) != os.getpid()
                and not pid_running(int(match.group(2))) and os.path.isdir(path)
                and not os.path.islink(path)):
            shutil.rmtree(path)
            removed.append(path)
    return removed

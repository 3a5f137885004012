"""A training run directory's lock, and the checks that training can write there.

Two trainings writing one run directory overwrite each other's checkpoints (the last writer's
``checkpoint`` state file wins) or break each other's saves (one removes the temporary folder
the other is writing). A run therefore holds ``<run>/train.lock`` while it trains
(:class:`RunLock`); a second run is refused (:class:`RunLockedError`).

The file holds JSON for people and for the stale-lock rule below: the holder's ``pid``,
``host`` (``socket.gethostname()``), ``since`` (UTC, ISO 8601) and ``command`` (its
``sys.argv``). The lock itself is ``fcntl.flock(LOCK_EX | LOCK_NB)`` on the open file, not
the file's existence (``os.open(O_CREAT | O_EXCL)``): the kernel releases a flock whenever its
process ends, ``kill -9`` included, so a free flock proves the holder is gone without trusting
a pid the system may since have given to another process, and taking over a stale lock is the
same atomic call as taking a new one (replacing a left-over ``O_EXCL`` file races with another
run doing the same).

- The flock is held: refused, naming the holder and what to do.
- The flock is free and the file names this host (or nothing readable): its run ended without
  releasing the lock (killed); the lock is taken over and ``acquire`` returns a note saying so.
- The flock is free but the file names another host: refused. On a network filesystem a flock
  may not reach other machines, so from here a live run there cannot be told from a dead one;
  the message says to remove the file once the user knows that run has ended.

Releasing (leaving a ``with`` block on the lock: completion, a clean stop after a signal, an
exception) removes the file, then frees the flock. A run that opened the file just before the
removal and got the flock after it would hold a file no longer in the folder, so ``acquire``
checks that the locked file is still the one at the path and otherwise starts again.
"""
from __future__ import annotations

import datetime
import fcntl
import json
import os
import shlex
import shutil
import socket
import sys
import tempfile

from ssl_pose.folders import pid_running

LOCK_FILE = "train.lock"
PROBE_PREFIX = ".write-probe-"


class RunDirError(ValueError):
    """A run directory training cannot use: not writable, too little free space, or locked."""


class RunLockedError(RunDirError):
    """The run directory is locked by another training run (or one this host cannot judge)."""


def read_holder(path: str) -> dict | None:
    """The holder recorded in the lock file ``path`` (``pid``, ``host``, ``since``,
    ``command``); None when the file is missing, empty or not such a record."""
    try:
        with open(path, encoding="utf-8") as f:
            holder = json.load(f)
    except (OSError, ValueError):
        return None
    return holder if isinstance(holder, dict) else None


def describe(holder: dict | None) -> str:
    """``holder`` in words: "pid 12 on host h since 2026-01-01T00:00:00Z (command)"."""
    if holder is None:
        return "a run that has not recorded itself yet"
    return (f"pid {holder.get('pid')} on host {holder.get('host')} since "
            f"{holder.get('since')} ({holder.get('command')})")


def _same_file(fd: int, path: str) -> bool:
    """Whether the open file ``fd`` is the file now at ``path``."""
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False


class RunLock:
    """The lock of the run directory ``directory`` (module docstring), held from
    ``acquire()`` until ``release()`` or the end of a ``with`` block on it.

    ``command``: what the lock file records as the holder's command (default ``sys.argv``).
    """

    def __init__(self, directory: str, command: str | None = None):
        self.directory = directory
        self.path = os.path.join(directory, LOCK_FILE)
        self.command = shlex.join(sys.argv) if command is None else command
        self._fd: int | None = None
        self._made: list[str] = []  # the folders acquire() made, outermost first

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> str | None:
        """Takes the lock (making ``directory`` if needed; ``release`` removes the folders it
        made if they are still empty) and records this process in it.

        Returns a one-line note when it took over a stale lock, else None. Raises
        RunLockedError naming the holder and what to do when another run holds it or it was
        left by another host; RunDirError naming the path when the file cannot be made.
        """
        self._made = _missing_folders(self.directory)
        fd = self._locked_file()
        previous = read_holder(self.path)
        if previous is not None and previous.get("host") != socket.gethostname():
            os.close(fd)
            raise RunLockedError(
                f"run directory {self.directory!r} is locked by {describe(previous)}, another "
                f"host, which this one cannot check; if that run has ended, remove "
                f"{self.path} and run again")
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "since": datetime.datetime.now(datetime.timezone.utc).strftime(
                      "%Y-%m-%dT%H:%M:%SZ"),
                  "command": self.command}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode("utf-8"), 0)
        os.fsync(fd)
        self._fd = fd
        if previous is None:
            return None
        state = ("is no longer running" if not pid_running(previous.get("pid"))
                 else "is running but no longer holds the lock (a reused pid)")
        return (f"took over the stale lock {self.path} of {describe(previous)}: that process "
                f"{state}")

    def _locked_file(self) -> int:
        """A descriptor of the file at ``path`` whose flock this process now holds."""
        while True:
            try:
                os.makedirs(self.directory, exist_ok=True)
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:
                raise RunDirError(f"cannot create the run lock {self.path} ({e.strerror}): "
                                  "give a writable run directory") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise RunLockedError(
                    f"run directory {self.directory!r} is in use by a training run: "
                    f"{describe(read_holder(self.path))}; wait for it to end, stop it, or give "
                    "another run directory") from None
            if _same_file(fd, self.path):
                return fd
            os.close(fd)

    def release(self) -> None:
        """Removes the lock file (if it is still this lock's) and frees the lock, then removes
        the folders ``acquire`` made that are still empty (a run refused before writing
        anything leaves no trace); nothing when not held."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if _same_file(fd, self.path):
                os.remove(self.path)
        finally:
            os.close(fd)
        for folder in reversed(self._made):
            try:
                os.rmdir(folder)
            except OSError:  # not empty: the run wrote into it
                break

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _missing_folders(path: str) -> list[str]:
    """The folders of ``path`` (itself included) that do not exist, outermost first."""
    missing = []
    path = os.path.abspath(path)
    while not os.path.exists(path):
        missing.insert(0, path)
        path = os.path.dirname(path)
    return missing


def nearest_existing(path: str) -> str:
    """``path`` if it exists, else its nearest existing ancestor (where it would be made)."""
    missing = _missing_folders(path)
    return os.path.dirname(missing[0]) if missing else os.path.abspath(path)


def check_writable(folder: str) -> None:
    """Checks that files can be created and removed in ``folder`` (or, when it does not exist
    yet, in the nearest existing folder above it, where it would be made) with a probe file
    ``.write-probe-*``; RunDirError naming ``folder`` otherwise."""
    where = nearest_existing(folder)
    try:
        fd, probe = tempfile.mkstemp(dir=where, prefix=PROBE_PREFIX)
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        place = "" if where == os.path.abspath(folder) else f" (in {where!r}, where it is made)"
        raise RunDirError(f"cannot write in {folder!r}{place}: {e.strerror or e}; training "
                          "writes its checkpoints there: give a writable run directory or "
                          "change its permissions") from None


def check_free_space(folder: str, need: int, what: str = "a checkpoint") -> None:
    """RunDirError naming ``folder`` and ``what`` (the saves ``need`` is for, e.g. "a
    checkpoint, best/ and averaged/") when its disk has fewer than ``need`` bytes free
    (``shutil.disk_usage``)."""
    free = shutil.disk_usage(nearest_existing(folder)).free
    if free < need:
        raise RunDirError(f"not enough free disk space in {folder!r} for {what}: about "
                          f"{need} bytes are needed, {free} are free; free some space or give a "
                          "run directory on another disk")

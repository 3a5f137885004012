"""Training progress on the console.

On a terminal: one line redrawn in place (at most 10 times a second) with a bar, step / total,
iterations per second, ETA and the latest losses. Otherwise (a log file, CI): one plain line
every ``log_every`` steps and at the end, so logs stay readable.
"""
from __future__ import annotations

import sys
import time


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss`` under an hour) of a non-negative duration; ``?`` if unknown
    (NaN, infinite, or negative: the ETA of a count past an unknown total)."""
    if seconds != seconds or seconds == float("inf") or seconds < 0:
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def format_losses(losses: dict) -> str:
    return " ".join(f"{k}={v:.4g}" for k, v in losses.items())


class Progress:
    """Reports training progress from ``start`` to ``total`` steps on ``stream``.

    ``is_tty=None`` asks the stream. Speed is measured from the first update of this run (so a
    resumed run's ETA ignores the steps done before). ``unit`` names what is counted in the
    speed (``it/s``) and ``label`` starts each plain line (``step 10/100 ...``).
    """

    def __init__(self, total: int, start: int = 0, stream=None, log_every: int = 100,
                 is_tty: bool | None = None, width: int = 24, unit: str = "it",
                 label: str = "step"):
        self.total, self.start = total, start
        self.stream = stream or sys.stdout
        self.log_every = max(int(log_every), 1)
        self.is_tty = self.stream.isatty() if is_tty is None else is_tty
        self.width, self.unit, self.label = width, unit, label
        self._t0 = None
        self._step0 = start
        self._last_draw = 0.0

    def _rate(self, step: int, now: float) -> float:
        elapsed = now - self._t0
        done = step - self._step0
        return done / elapsed if elapsed > 0 and done > 0 else float("nan")

    def line(self, step: int, losses: dict, now: float | None = None) -> str:
        """The status text for ``step``: ``step/total it/s ETA losses``."""
        now = time.monotonic() if now is None else now
        if self._t0 is None:
            self._t0, self._step0 = now, step
        rate = self._rate(step, now)
        eta = (self.total - step) / rate if rate == rate and rate > 0 else float("nan")
        speed = f"{rate:.2f} {self.unit}/s" if rate == rate else f"? {self.unit}/s"
        return f"{step}/{self.total} {speed} ETA {format_duration(eta)} {format_losses(losses)}"

    def update(self, step: int, losses: dict) -> None:
        """Report that ``step`` steps are done, with the latest loss values (floats)."""
        now = time.monotonic()
        text = self.line(step, losses, now)
        if self.is_tty:
            if now - self._last_draw < 0.1 and step < self.total:
                return
            self._last_draw = now
            filled = int(self.width * step / max(self.total, 1))
            bar = "=" * filled + ">" * (filled < self.width) + " " * (self.width - filled - 1)
            self.stream.write(f"\r[{bar[:self.width]}] {text}\x1b[K")
            self.stream.flush()
        elif step % self.log_every == 0 or step == self.total:
            self.stream.write(f"{self.label} {text}\n")
            self.stream.flush()

    def message(self, text: str) -> None:
        """Print ``text`` on its own line without breaking the bar."""
        self.stream.write(("\n" if self.is_tty else "") + text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.is_tty:
            self.stream.write("\n")
            self.stream.flush()

"""LoadSummary: what an annotation loader read and which data quirks it handled, with counts.

Both loaders (``endovis.py``, ``rmit.py``) return one next to their records. Every quirk a loader
knows is listed with its count, zero included, so a user can see what was checked as well as
what was found: ``print(summary)`` gives one readable block, ``summary.log()`` one absl log line
per quirk type.
"""
from __future__ import annotations

import collections
import dataclasses
from typing import Mapping

from absl import logging

def sequence_counts(records) -> dict[int, tuple[int, int]]:
    """``{sequence: (labelled, total)}`` frame counts of records of one split, ascending.

    Raises ValueError when the records mix splits or datasets (their sequence numbers overlap).
    """
    origins = {(r.dataset, r.split) for r in records}
    if len(origins) > 1:
        raise ValueError(f"records of several splits {sorted(origins)}: count each on its own")
    counts: dict[int, list[int]] = {}
    for r in records:
        c = counts.setdefault(r.sequence, [0, 0])
        c[0] += int(r.labelled)
        c[1] += 1
    return {s: (counts[s][0], counts[s][1]) for s in sorted(counts)}


# How many frame keys (e.g. "train1/000130") are kept per quirk as examples.
MAX_EXAMPLES = 5


@dataclasses.dataclass
class LoadSummary:
    """Counts of one load.

    Attributes:
      title: what was loaded, e.g. ``"EndoVis train labels from /data/labels"``.
      quirk_descriptions: quirk name -> one-line description, in display order. Only these names
        can be counted.
      frames: records produced.
      labelled: records with pose labels.
      counts: quirk name -> number of occurrences.
      examples: quirk name -> up to MAX_EXAMPLES frame keys where it occurred.
    """

    title: str
    quirk_descriptions: Mapping[str, str]
    frames: int = 0
    labelled: int = 0
    counts: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    examples: dict = dataclasses.field(default_factory=dict)

    def count(self, quirk: str, where: str, n: int = 1) -> None:
        """Adds ``n`` occurrences of ``quirk`` at frame ``where``; unknown names raise KeyError."""
        if quirk not in self.quirk_descriptions:
            raise KeyError(
                f"unknown quirk {quirk!r}; expected one of {list(self.quirk_descriptions)}"
            )
        if n <= 0:
            return
        self.counts[quirk] += n
        kept = self.examples.setdefault(quirk, [])
        if len(kept) < MAX_EXAMPLES and where not in kept:
            kept.append(where)

    def merge(self, other: "LoadSummary") -> None:
        """Adds the frames, labelled frames, counts and examples of ``other`` to this summary."""
        self.frames += other.frames
        self.labelled += other.labelled
        for quirk, n in other.counts.items():
            for where in other.examples.get(quirk, []):
                kept = self.examples.setdefault(quirk, [])
                if len(kept) < MAX_EXAMPLES and where not in kept:
                    kept.append(where)
            self.counts[quirk] += n

    def lines(self) -> list[str]:
        """One line per quirk type: ``name: count  (description) [e.g. examples]``."""
        out = []
        for quirk, description in self.quirk_descriptions.items():
            line = f"{quirk}: {self.counts.get(quirk, 0)}  ({description})"
            if self.examples.get(quirk):
                line += f"  e.g. {', '.join(self.examples[quirk])}"
            out.append(line)
        return out

    def __str__(self) -> str:
        head = f"{self.title}: {self.labelled} labelled / {self.frames} frames"
        return "\n".join([head] + ["  " + line for line in self.lines()])

    def log(self) -> None:
        """Logs the header and one line per quirk type at INFO level (absl logging)."""
        logging.info("%s: %d labelled / %d frames", self.title, self.labelled, self.frames)
        for line in self.lines():
            logging.info("%s: %s", self.title, line)

"""The training loop's periodic work (summaries, evaluation, checkpoints) as a list of actions.

After every optimizer step the loop builds one ``StepOutcome`` and runs, in list order, each
``PeriodicAction`` that is due: every ``every`` steps, and also on the last step of the call
(the end of training, ``stop_at_step`` or a stop signal) when ``at_last``.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable


@dataclasses.dataclass(frozen=True)
class StepOutcome:
    """What the actions see of one finished step.

    ``step``: optimizer steps done in total (1 after the first); ``values``: the step's loss
    terms (floats); ``batch``: the step's batch on the first replica (dict of tensors);
    ``last``: no step follows in this call.
    """

    step: int
    values: dict[str, float]
    batch: dict[str, Any]
    last: bool


@dataclasses.dataclass(frozen=True)
class PeriodicAction:
    """``run(outcome)`` every ``every`` steps (0: never on a schedule) and, with ``at_last``, on
    the last step of the call."""

    name: str
    every: int
    run: Callable[[StepOutcome], None]
    at_last: bool = False

    def due(self, outcome: StepOutcome) -> bool:
        """Whether the action runs after ``outcome``'s step."""
        scheduled = self.every > 0 and outcome.step % self.every == 0
        return scheduled or (self.at_last and outcome.last)


def run_due(actions: list[PeriodicAction], outcome: StepOutcome) -> list[str]:
    """Runs the due ``actions`` in order; returns the names of those that ran."""
    ran = []
    for action in actions:
        if action.due(outcome):
            action.run(outcome)
            ran.append(action.name)
    return ran

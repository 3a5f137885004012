"""The training loop's periodic actions: when each runs, and in which order."""
from ssl_pose.training.actions import PeriodicAction, StepOutcome, run_due


def _outcome(step, last=False):
    return StepOutcome(step, {"total": 0.5}, {}, last)


def test_actions_run_on_their_schedule_and_at_the_last_step():
    calls = []
    actions = [PeriodicAction("summaries", 2, lambda o: calls.append(("summaries", o.step))),
               PeriodicAction("never", 0, lambda o: calls.append(("never", o.step))),
               PeriodicAction("checkpoint", 3, lambda o: calls.append(("checkpoint", o.step)),
                              at_last=True)]
    ran = [run_due(actions, _outcome(step, last=step == 7)) for step in range(1, 8)]
    assert ran == [[], ["summaries"], ["checkpoint"], ["summaries"], [],
                   ["summaries", "checkpoint"], ["checkpoint"]]
    assert calls == [("summaries", 2), ("checkpoint", 3), ("summaries", 4), ("summaries", 6),
                     ("checkpoint", 6), ("checkpoint", 7)]


def test_an_action_without_at_last_skips_an_off_schedule_last_step():
    action = PeriodicAction("evaluation", 4, lambda o: None)
    assert not action.due(_outcome(5, last=True)) and action.due(_outcome(8, last=True))

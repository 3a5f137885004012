"""The trainer's periodic actions: their order, the evaluation with the weight average swapped
in, the weight average's export at the end, and the clean stop on signals."""
import io
import os
import signal
import types

import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.data import sources
from ssl_pose.model import build_dau_net
from ssl_pose.run_dir import load_model
from ssl_pose.training import settings as S, train
from ssl_pose.training.actions import Evaluate, ExportWeightAverage, SignalStop, StepOutcome
from ssl_pose.training.data import training_dataset_fn
from ssl_pose.training.ema import WeightEMA
from ssl_pose.training.loop import _periodic_actions
from ssl_pose.training.progress import Progress

CONFIG = {"base_features": 4, "depth": 2, "num_outputs": 9}


class RecordingSummaries:
    def __init__(self):
        self.written = []

    def scalars(self, step, values):
        self.written.append((step, dict(values)))


def _outcome(step, last=False):
    return StepOutcome(step, {"total": 0.5}, {}, last)


def _model_and_average():
    """A tiny DAU-Net and its weight average, whose shadow is every weight + 1."""
    model = build_dau_net(**CONFIG)
    average = WeightEMA(model, 0.5, name="average")
    for s, w in zip(average.shadow, model.weights):
        s.assign(w + 1.0)
    return model, average


def test_the_loop_runs_its_actions_in_the_documented_order():
    settings = S.resolve(S.TrainSettings(loop=S.LoopSettings(eval_every=2)))
    progress = Progress(10, stream=io.StringIO())
    stop = SignalStop(progress)

    def names(evaluate_fn, average, chief):
        trainer = types.SimpleNamespace(optimizer=None, task=None, saver=None, model=None,
                                        average=average, chief=chief, model_dir="", config={})
        return [a.name for a in _periodic_actions(settings, trainer, None, progress, stop,
                                                  evaluate_fn, None)]

    every = names(lambda model, step: {}, object(), chief=True)
    plain = names(None, None, chief=True)
    assert names(None, object(), chief=False) == plain  # only the chief exports
    assert every == ["summaries", "images", "evaluation", "checkpoint", "signal stop",
                     "weight average"]
    assert plain == ["summaries", "images", "checkpoint", "signal stop"]


def test_evaluation_sees_the_weight_average_and_restores_the_model():
    model, average = _model_and_average()
    trained = [w.numpy() for w in model.weights]
    seen = []

    def evaluate_fn(m, step):
        seen.append((step, [w.numpy() for w in m.weights]))
        return {"score": 0.25, "loss": 3.0}

    summaries, out = RecordingSummaries(), io.StringIO()
    Evaluate(evaluate_fn, model, average, None, summaries,
               Progress(10, stream=out, is_tty=False))(_outcome(4))
    assert [step for step, _ in seen] == [4]
    for evaluated, w in zip(seen[0][1], trained):
        np.testing.assert_array_equal(evaluated, w + 1.0)
    for now, w in zip(model.weights, trained):
        np.testing.assert_array_equal(now.numpy(), w)
    assert summaries.written == [(4, {"eval/score": 0.25, "eval/loss": 3.0})]
    assert out.getvalue() == "step 4 evaluation: score=0.25 loss=3\n"


def test_the_weight_average_is_exported_only_at_the_end_of_training(tmp_path):
    model, average = _model_and_average()
    trained = [w.numpy() for w in model.weights]
    export = ExportWeightAverage(str(tmp_path), model, average, CONFIG, iterations=6)
    export(_outcome(4, last=True))  # stopped early: no export
    assert not os.path.exists(tmp_path / "averaged")
    export(_outcome(6, last=True))
    averaged, prefix = load_model(str(tmp_path / "averaged"))
    assert prefix.endswith("ckpt-6")
    for a, w in zip(averaged.weights, trained):
        np.testing.assert_array_equal(a.numpy(), w + 1.0)
    for now, w in zip(model.weights, trained):
        np.testing.assert_array_equal(now.numpy(), w)


def test_signal_stop_catches_one_sigint_then_lets_a_second_interrupt():
    out = io.StringIO()
    stop = SignalStop(Progress(10, stream=out, is_tty=False))
    previous = signal.getsignal(signal.SIGINT)
    with stop.listening():
        signal.raise_signal(signal.SIGINT)
        assert stop.received == "SIGINT"
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is previous
    stop(_outcome(7, last=True))
    assert out.getvalue() == ("SIGINT received: checkpoint written at step 7; run again with "
                              "the same model_dir to resume\n")


def test_signal_stop_reports_nothing_without_a_signal():
    out = io.StringIO()
    SignalStop(Progress(10, stream=out, is_tty=False))(_outcome(10, last=True))
    assert out.getvalue() == ""


@pytest.mark.slow
def test_a_signal_during_the_actions_stops_after_the_next_step_with_its_checkpoint(
        smoke_endovis_root, tmp_path):
    """SIGTERM arrives while step 2's evaluation runs: step 3 is the last, and checkpointed."""
    settings = S.TrainSettings(
        model=S.ModelSettings(base_features=4, depth=2),
        data=S.DataSettings(data_root=smoke_endovis_root, input_size=(32, 40), augment="none"),
        loop=S.LoopSettings(iterations=10, batch_size=5, checkpoint_every=100, eval_every=2,
                            best_split="test", log_every=1000))
    source = sources.resolve_source("endovis", data_root=smoke_endovis_root)

    def evaluate_fn(model, step):
        if step == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return {"score": float(step)}

    out = io.StringIO()
    result = train(settings, training_dataset_fn(S.resolve(settings), source)[0],
                   str(tmp_path), evaluate_fn=evaluate_fn, progress_stream=out)
    assert (result.status, result.step) == ("interrupted", 3)
    assert tf.train.latest_checkpoint(str(tmp_path)) == str(tmp_path / "ckpt-3")
    assert ("SIGTERM received: checkpoint written at step 3; run again with the same "
            "model_dir to resume") in out.getvalue()

"""The training loop's periodic evaluation: a model's metrics on the labelled frames of the run's
selection split (``LoopSettings.best_split``), with the paper's post-processing and metric rule.
"""
from __future__ import annotations

from ssl_pose import config, metrics
from ssl_pose.data import pipeline, sources
from ssl_pose.data.records import select_joints
from ssl_pose.predictor import Predictor
from ssl_pose.training import settings as S


class PeriodicEvaluation:
    """``(model, step) -> metrics`` over the labelled frames of ``settings.loop.best_split`` of
    ``source``: ``map_mse`` (Tables 4 / 7) and ``<group>/<metric>`` of the joint average ("Avr")
    under the paper's rule, as ``Predictor.evaluate`` computes them at the run's input size.

    ``records``: the evaluated frames (readable ones), in evaluation order. ``metric_names``:
    the keys a call returns. The groups are the test-sequence groups of the paper's tables
    that hold a frame of the split; validation frames come from training sequences, so their
    groups are "seen" and "all" (same frames), never "unseen".
    """

    def __init__(self, settings: S.TrainSettings, source: sources.DataSource, batch_size: int):
        self.split = settings.loop.best_split
        self.spec, self.size = settings.spec, tuple(settings.data.input_size)
        self.batch_size = batch_size
        records, _ = sources.load_split(source, self.split)
        records = select_joints([r for r in records if r.labelled],
                                config.get_spec(settings.dataset), self.spec)
        crop = pipeline.CropSettings() if settings.data.rmit_crops else None
        self.table = pipeline.make_frame_table(records, self.spec, self.size,
                                               f"labelled {self.split} frames", crop=crop)
        self.records = self.table.records
        groups = [name for name, members in metrics.sequence_groups(self.spec).items()
                  if any(r.sequence in members for r in self.records)]
        self.metric_names = ["map_mse"] + [f"{g}/{m}" for g in groups
                                           for m in metrics.METRIC_NAMES]

    def __call__(self, model, step) -> dict:
        """The metrics (``metric_names``) of ``model``; ``step`` is the loop's (unused)."""
        del step
        result = Predictor(model, self.spec, self.size, batch_size=self.batch_size
                           ).evaluate(self.table)
        values = {"map_mse": result.map_mse}
        for group, rows in result.groups.items():
            for name, value in rows["Avr"].items():
                values[f"{group}/{name}"] = value
        return values

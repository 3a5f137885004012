"""The registry of training methods: the one place that lists them, one line per method.

Each :class:`Method` names its Task class by import path, its input stream (one of
``ssl_pose.data.pipeline.STREAMS``: "labelled", "mixed" or "pseudo", see
``ssl_pose.training.data``) and the ``TrainSettings`` field holding its own settings (None:
it has none). The Task class carries its row as ``Task.method``.

This module imports nothing, so that ``settings`` can take ``METHODS`` and
``SEMI_SUPERVISED_METHODS`` from it: the method modules import ``settings`` (and TensorFlow),
so the registry cannot import them at load time. ``task_class`` imports a method's module when
a run needs its Task. Adding a method: its module (a Task subclass with
``method = methods.get(<name>)``), its line in ``REGISTRY`` (and, if code elsewhere tests for
it, a name constant) and its settings dataclass with the ``TrainSettings`` field named by
``settings_section``.
"""
from __future__ import annotations

import dataclasses
import importlib

SUPERVISED, MEAN_TEACHER, VAT, PSEUDO_LABEL = "supervised", "mean_teacher", "vat", "pseudo_label"
LABELLED, MIXED, PSEUDO = "labelled", "mixed", "pseudo"


@dataclasses.dataclass(frozen=True)
class Method:
    """One training method.

    ``name``: the ``--method`` value; ``task``: ``"<module>.<Class>"`` of its Task subclass;
    ``stream``: the input stream it trains on; ``settings_section``: the ``TrainSettings``
    field of its own settings, or None.
    """

    name: str
    task: str
    stream: str
    settings_section: str | None

    @property
    def uses_unlabelled(self) -> bool:
        """Whether its batches hold unlabelled or pseudo-labelled samples next to labelled
        ones (every stream but "labelled")."""
        return self.stream != LABELLED


REGISTRY = {m.name: m for m in (
    Method(SUPERVISED, "ssl_pose.training.supervised.SupervisedTask", LABELLED, None),
    Method(MEAN_TEACHER, "ssl_pose.training.mean_teacher.MeanTeacherTask", MIXED,
           "mean_teacher"),
    Method(VAT, "ssl_pose.training.vat.VATTask", MIXED, "vat"),
    Method(PSEUDO_LABEL, "ssl_pose.training.pseudo_label.PseudoLabelTask", PSEUDO,
           "pseudo_label"),
)}
METHODS = tuple(REGISTRY)
SEMI_SUPERVISED_METHODS = tuple(m.name for m in REGISTRY.values() if m.uses_unlabelled)


def get(name: str) -> Method:
    """The registry row of method ``name``; ValueError naming it and the known methods."""
    if name not in REGISTRY:
        raise ValueError(f"unknown method {name!r}; expected one of {METHODS}")
    return REGISTRY[name]


def task_class(name: str) -> type:
    """The Task subclass of method ``name`` (its module imported on first use).

    Raises ValueError for an unknown name, or when the class's ``method`` is not the row of
    ``name`` (a registry line pointing at another method's class).
    """
    row = get(name)
    module, _, cls_name = row.task.rpartition(".")
    cls = getattr(importlib.import_module(module), cls_name)
    if getattr(cls, "method", None) is not row:
        raise ValueError(f"the registry line of method {name!r} names {row.task}, whose "
                         f"``method`` is not methods.get({name!r})")
    return cls


def make_task(settings):
    """The Task of ``settings.method``, built with the (resolved) TrainSettings ``settings``."""
    return task_class(settings.method)(settings)

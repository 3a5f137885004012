"""The registry of training methods: every method's Task class, input stream and settings
section come from one line, and the lists other modules use are derived from it."""
import ast
import os

import pytest

from ssl_pose.data import pipeline
from ssl_pose.training import data, make_task, methods
from ssl_pose.training import settings as S

# The paper's four methods: (Task class, input stream, settings section, uses unlabelled data).
PAPER_METHODS = {
    "supervised": ("SupervisedTask", "labelled", None, False),
    "mean_teacher": ("MeanTeacherTask", "mixed", "mean_teacher", True),
    "vat": ("VATTask", "mixed", "vat", True),
    "pseudo_label": ("PseudoLabelTask", "pseudo", "pseudo_label", True),
}
TRAINING_DIR = os.path.join(os.path.dirname(methods.__file__))


def test_settings_lists_the_four_methods_in_their_order():
    assert S.METHODS == ("supervised", "mean_teacher", "vat", "pseudo_label")
    assert S.SEMI_SUPERVISED_METHODS == ("mean_teacher", "vat", "pseudo_label")


@pytest.mark.parametrize("name", list(PAPER_METHODS))
def test_each_task_class_carries_its_name_stream_and_settings_section(name):
    cls_name, stream, section, unlabelled = PAPER_METHODS[name]
    cls = methods.task_class(name)
    assert cls.__name__ == cls_name
    assert (cls.method.name, cls.method.stream, cls.method.settings_section,
            cls.method.uses_unlabelled) == (name, stream, section, unlabelled)
    assert stream in pipeline.STREAMS
    assert data.STREAM_OF_METHOD[name] == stream
    assert type(make_task(S.TrainSettings(method=name))) is cls


def test_a_task_reads_its_own_settings_section():
    vat = make_task(S.TrainSettings(method="vat", vat=S.VATSettings(epsilon=0.1)))
    teacher = make_task(S.TrainSettings(
        method="mean_teacher", mean_teacher=S.MeanTeacherSettings(consistency=0.25)))
    assert vat.method_settings.epsilon == 0.1
    assert teacher.method_settings.consistency == 0.25
    assert make_task(S.TrainSettings()).method_settings is None  # supervised has no section


def test_an_unknown_method_is_one_clear_error():
    with pytest.raises(ValueError, match=r"unknown method 'fixmatch'; expected one of "
                                         r"\('supervised', 'mean_teacher', 'vat', "
                                         r"'pseudo_label'\)"):
        make_task(S.TrainSettings(method="fixmatch"))


def test_a_registry_line_naming_another_methods_class_is_refused(monkeypatch):
    wrong = methods.Method("vat", "ssl_pose.training.supervised.SupervisedTask", "mixed", "vat")
    monkeypatch.setitem(methods.REGISTRY, "vat", wrong)
    with pytest.raises(ValueError, match=r"method 'vat' names "
                                         r"ssl_pose\.training\.supervised\.SupervisedTask"):
        methods.task_class("vat")


def _imported_modules(filename):
    with open(os.path.join(TRAINING_DIR, filename)) as f:
        tree = ast.parse(f.read())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            names.add(node.module)
    return names


def test_the_registry_imports_nothing_and_settings_no_method_module():
    assert _imported_modules("methods.py") <= {"__future__", "dataclasses", "importlib"}
    task_modules = {m.task.rpartition(".")[0] for m in methods.REGISTRY.values()}
    assert task_modules == {f"ssl_pose.training.{m}" for m in PAPER_METHODS}
    assert not _imported_modules("settings.py") & (task_modules | {"ssl_pose.training.task"})

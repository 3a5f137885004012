"""The experiment commands: importing one defines no flags, so their functions can be imported
side by side (each command defines its flags when run as a program); each runs through
``ssl_pose.cli.run``, which reports a usage error as one line."""
import json
import os
import re
import sys

import pytest

from ssl_pose import cli


def _command_names(repo_root):
    return sorted(name[:-3] for name in os.listdir(os.path.join(repo_root, "experiments"))
                  if name.endswith(".py") and name != "__init__.py")

PROBE = '''
import importlib, json, sys
from absl import app, flags, logging
import tensorflow  # absl and TensorFlow define flags of their own on import
before = set(flags.FLAGS)
modules = {name: importlib.import_module("experiments." + name) for name in sys.argv[1:]}
imported = sorted(set(flags.FLAGS) - before)
modules["figures"].define_flags()
modules["figures"].define_flags()  # a second call changes nothing
print(json.dumps({"imported": imported, "figures": sorted(set(flags.FLAGS) - before)}))
'''


@pytest.mark.slow
def test_importing_the_commands_defines_no_flags(repo_root, run_script):
    commands = _command_names(repo_root)
    assert {"train", "evaluate", "pseudo_label", "tables", "figures", "benchmark"} <= set(commands)
    proc = run_script(PROBE, *commands, env={"TF_CPP_MIN_LOG_LEVEL": "3"}, timeout=300)
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    assert found["imported"] == []
    # experiments.figures takes the data and results flags of experiments.tables.
    assert set(found["figures"]) == {
        "table", "profile", "data_root", "endovis_root", "rmit_root", "endovis_labels",
        "results_dir", "force", "sweep_scale", "output_dir", "frames", "seed"}


def test_every_command_runs_through_the_one_line_usage_error_entry_point(repo_root):
    for name in _command_names(repo_root):
        with open(os.path.join(repo_root, "experiments", f"{name}.py")) as f:
            source = f.read()
        assert 'if __name__ == "__main__":' in source, name
        assert re.search(r"^    cli\.run\(main(, setup=[\w.]+)?\)$", source, re.M), name
        assert "app.run(" not in source, name


@pytest.mark.slow
def test_a_usage_error_is_one_line_and_a_pointer_to_help(run_command):
    proc = run_command("train", "--method=bogus", expect_ok=False,
                       env={"TF_CPP_MIN_LOG_LEVEL": "3"})
    assert proc.returncode == 1
    # TensorFlow's C++ log says "oneDNN custom operations are on" when it loads, whatever
    # TF_CPP_MIN_LOG_LEVEL says, on every CPU where those kernels run: the command's own lines
    # are the rest.
    tensorflow_log = re.compile(r"^(WARNING: All log messages before absl::InitializeLog\(\)|"
                                r"[IWEF]\d{4} [\d:.]+ +\d+ [\w/.-]+\.cc:\d+\] )")
    assert [line for line in proc.stderr.strip().splitlines()
            if not tensorflow_log.match(line)] == [
        "experiments.train: unknown method 'bogus' (method, --method); expected one of "
        "('supervised', 'mean_teacher', 'vat', 'pseudo_label')", cli.HELP_POINTER]


def test_a_setup_error_is_a_one_line_usage_error_before_main(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["command"])
    called = []

    def setup():
        raise ValueError("SETTING='x' is not a value the command reads")

    def main(argv):
        called.append(argv)

    with pytest.raises(SystemExit) as exit_:
        cli.run(main, setup=setup)
    assert exit_.value.code == (f"{cli.command_name(main)}: SETTING='x' is not a value the "
                                f"command reads\n{cli.HELP_POINTER}")
    assert called == []


def test_the_setup_runs_before_main(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["command"])
    order = []
    with pytest.raises(SystemExit) as exit_:
        cli.run(lambda argv: order.append("main"), setup=lambda: order.append("setup"))
    assert exit_.value.code in (0, None) and order == ["setup", "main"]

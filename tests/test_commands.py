"""The experiment commands: importing one defines no flags, so their functions can be imported
side by side (each command defines its flags when run as a program)."""
import json
import os

import pytest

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
    commands = sorted(name[:-3] for name in os.listdir(os.path.join(repo_root, "experiments"))
                      if name.endswith(".py") and name != "__init__.py")
    assert {"train", "evaluate", "pseudo_label", "tables", "figures", "benchmark"} <= set(commands)
    proc = run_script(PROBE, *commands, env={"TF_CPP_MIN_LOG_LEVEL": "3"}, timeout=300)
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    assert found["imported"] == []
    # experiments.figures takes the data and results flags of experiments.tables.
    assert set(found["figures"]) == {
        "table", "profile", "data_root", "endovis_root", "rmit_root", "endovis_labels",
        "results_dir", "force", "sweep_scale", "output_dir", "frames", "seed"}

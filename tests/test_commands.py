"""The experiment commands: importing one defines no flags, so their functions can be imported
side by side (each command defines its flags when run as a program)."""
import json
import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMANDS = sorted(name[:-3] for name in os.listdir(os.path.join(REPO, "experiments"))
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


def test_importing_the_commands_defines_no_flags():
    assert {"train", "evaluate", "pseudo_label", "tables", "figures", "benchmark"} <= set(COMMANDS)
    proc = subprocess.run([sys.executable, "-c", PROBE, *COMMANDS], cwd=REPO, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    assert found["imported"] == []
    # experiments.figures takes the data and results flags of experiments.tables.
    assert set(found["figures"]) == {
        "table", "profile", "data_root", "endovis_root", "rmit_root", "endovis_labels",
        "results_dir", "force", "sweep_scale", "output_dir", "frames", "seed"}

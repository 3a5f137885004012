"""Shared test fixtures: the repository root, child-process runners for the commands, a
stand-in interpreter for the table runner, the smoke stand-in data, and one tiny trained run.

Tests marked ``slow`` take seconds rather than a fraction of one: they run commands in child
processes, train a model, go end to end (a whole command in-process, a whole real test split)
or trace large TensorFlow graphs; ``pytest -m "not slow"`` (``make test-fast``) leaves them
out.

``make test`` runs the suite in parallel worker processes (pytest-xdist, ``-n``, tests of one
module in one worker). The session fixtures that build data or train a model build it once
for all the workers (``_built_once``), and each worker runs TensorFlow, and the commands it
starts, on one intra-op thread (``TF_NUM_INTRAOP_THREADS``) unless the environment sets one:
the workers, not the threads of one op, share the cores.

XLA compiles the layers' kernels (``ssl_pose.model.group_norm``, RLReLU's ``_leaky_relu``) once
per input shape and dtype, with their first and second derivatives, and the suite's many tiny
networks of many shapes make that compilation the largest part of a training test. The suite,
with the commands it starts, compiles them with ``TEST_XLA_FLAGS`` unless the environment sets
``XLA_FLAGS`` (an empty value gives XLA's defaults): XLA's classic CPU emitters and no LLVM
optimisation, the same HLO in IEEE arithmetic (no fast-math either way), so the same values to
float rounding, compiled in about a third of the time. The kernels users run, compiled with
XLA's defaults, pass the kernel tests too
(``test_layer_kernels.py::test_the_kernel_tests_pass_with_xlas_default_compiler``).
"""
import collections
import contextlib
import fcntl
import io
import json
import os
import shutil
import subprocess
import sys

import pytest

import ssl_pose  # noqa: F401  (before TensorFlow: the CPU kernels users get, ssl_pose.hardware)

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
if os.environ.get("PYTEST_XDIST_WORKER"):  # set before TensorFlow is imported; inherited
    os.environ.setdefault("TF_NUM_INTRAOP_THREADS", "1")
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)  # read at XLA's first compilation; inherited

ENDOVIS_LABELS_ENV = "SSL_POSE_ENDOVIS_LABELS"
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMAND_TIMEOUT = 600  # seconds a child process may take before the test fails


CHILD_PROCESS_FIXTURES = ("run_command", "run_script")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: takes seconds, not a fraction of one: runs commands in child "
        "processes, trains a model, goes end to end (a whole command in-process, a whole real "
        "test split) or traces large TensorFlow graphs (Jacobians, augmentation policies, "
        "SavedModel export); left out by make test-fast")
    # Under Python 3.13, TensorFlow's autograph (through its gast dependency) passes AST nodes a
    # keyword argument that Python deprecates: thousands of warnings per run, none about us.
    config.addinivalue_line(
        "filterwarnings", "ignore:.*unexpected keyword argument '___pyct_anno':DeprecationWarning")
    # pytest-xdist's scheduler (in the controller, which collects nothing) keeps the modules in
    # the order the workers collected them (_modules_with_most_slow_tests_first).
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


@pytest.hookimpl(trylast=True)  # after ``-m`` and ``-k`` have deselected: the tests to run
def pytest_collection_modifyitems(items):
    _refuse_unmarked_child_process_tests(items)
    _modules_with_most_slow_tests_first(items)


def _refuse_unmarked_child_process_tests(items):
    """A test that starts a child process through the runners below must be marked slow, so
    that ``-m "not slow"`` stays free of them; one error names every test that is not."""
    unmarked = [item.nodeid for item in items
                if set(CHILD_PROCESS_FIXTURES) & set(getattr(item, "fixturenames", ()))
                and item.get_closest_marker("slow") is None]
    if unmarked:
        raise pytest.UsageError("tests using " + " / ".join(CHILD_PROCESS_FIXTURES)
                                + " must be marked @pytest.mark.slow: " + ", ".join(unmarked))


def _modules_with_most_slow_tests_first(items):
    """Runs the modules with the most tests marked slow first (otherwise in file order, each
    module's tests in their own order), so that the long modules start early and the short
    ones fill both workers at the end of a parallel run, instead of one long module running
    alone. Under pytest-xdist this order replaces its own (``--loadscope-reorder``: modules
    with the most tests first, which puts the modules of a few long tests last)."""
    slow = collections.Counter(item.module.__name__ for item in items
                               if item.get_closest_marker("slow") is not None)
    items.sort(key=lambda item: -slow[item.module.__name__])


@pytest.fixture(scope="session")
def repo_root():
    """The repository's root folder (holds ``experiments/`` and ``ssl_pose/``)."""
    return REPO_ROOT


def _run_python(argv, env, timeout, expect_ok):
    """``python ARGV`` (this interpreter) from the repository root, with this process's
    environment updated by ``env`` (a value of None removes the variable); text output
    captured. ``expect_ok``: fail the test, showing the output's end, unless the exit status
    is 0."""
    child_env = {**os.environ, **(env or {})}
    child_env = {name: value for name, value in child_env.items() if value is not None}
    proc = subprocess.run([sys.executable, *argv], cwd=REPO_ROOT, env=child_env,
                          capture_output=True, text=True, timeout=timeout)
    if expect_ok:
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc


@pytest.fixture(scope="session")
def run_command():
    """``run_command(name, *args, env=None, expect_ok=True, timeout=COMMAND_TIMEOUT)``: runs
    ``python -m experiments.<name> ARGS`` in a child process as a user does (see
    ``_run_python``) and returns the ``subprocess.CompletedProcess``."""
    def run(name, *args, env=None, expect_ok=True, timeout=COMMAND_TIMEOUT):
        return _run_python(["-m", f"experiments.{name}", *args], env, timeout, expect_ok)
    return run


@pytest.fixture(scope="session")
def batch1_filter_layouts():
    """``layouts(log)``: the set of filter layouts of the batch-1 forward convolutions that
    oneDNN's verbose log (``ONEDNN_VERBOSE=1``, a command's stdout) says it ran, e.g.
    ``{"cdba"}`` (plain HWIO) or ``{"Acdb16a", "Acdb8a"}`` (reordered)."""
    def layouts(log):
        found = set()
        for line in log.splitlines():
            fields = line.split(",")
            if (line.startswith("onednn_verbose,") and "exec" in fields
                    and "convolution" in fields and "forward_training" in fields
                    and ",mb1_" in line):
                weights = next(part for part in line.split() if part.startswith("wei:"))
                found.add(weights.split(":")[4])
        return found
    return layouts


@pytest.fixture(scope="session")
def kill_when():
    """``kill(child, ready, timeout=300)``: polls ``ready()`` every 2 ms while the
    ``subprocess.Popen`` ``child`` runs (failing with its stderr if it ends first, or after
    ``timeout`` s), then SIGKILLs it and reaps it: a real kill at a chosen point of its work."""
    import signal
    import time

    def kill(child, ready, timeout=COMMAND_TIMEOUT):
        deadline = time.monotonic() + timeout
        while not ready():
            assert child.poll() is None, child.stderr.read().decode()[-3000:]
            assert time.monotonic() < deadline, f"not ready after {timeout} s"
            time.sleep(0.002)
        child.send_signal(signal.SIGKILL)
        child.wait()
        child.stderr.close()
    return kill


@pytest.fixture(scope="session")
def run_script():
    """``run_script(source, *args, env=None, expect_ok=True, timeout=COMMAND_TIMEOUT)``: runs
    ``python -c SOURCE ARGS`` in a child process (see ``_run_python``), for checks that need a
    fresh interpreter; returns the ``subprocess.CompletedProcess``."""
    def run(source, *args, env=None, expect_ok=True, timeout=COMMAND_TIMEOUT):
        return _run_python(["-c", source, *args], env, timeout, expect_ok)
    return run


@pytest.fixture(scope="session")
def run_in_process():
    """``run_in_process(name, *args, env=None, expect_ok=True)``: runs ``experiments.<name>
    ARGS`` in this interpreter (``ssl_pose.reproduction.in_process.run_command``: the exit
    status a child process would give) with ``os.environ`` updated by ``env`` for the call (a
    value of None removes the variable), and returns a ``subprocess.CompletedProcess`` of that
    status and the command's captured stdout and stderr, as ``run_command`` does.

    For tests of what a command does rather than of its process: it saves the child's start
    (an interpreter importing TensorFlow). The working folder stays this process's, so pass
    absolute paths."""
    def run(name, *args, env=None, expect_ok=True):
        from ssl_pose.reproduction import in_process

        module = f"experiments.{name}"
        stdout, stderr = io.StringIO(), io.StringIO()
        with _environment(env), contextlib.redirect_stdout(stdout), \
                contextlib.redirect_stderr(stderr):
            status = in_process.run_command(module, list(args))
        proc = subprocess.CompletedProcess([module, *args], status, stdout.getvalue(),
                                           stderr.getvalue())
        if expect_ok:
            assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
        return proc
    return run


@contextlib.contextmanager
def _environment(env):
    """Within the block, ``os.environ`` is updated by ``env`` (None removes a variable);
    afterwards those variables are as before."""
    saved = {name: os.environ.get(name) for name in env or {}}
    try:
        for name, value in (env or {}).items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


# The stand-in commands run by ``fake_python``: every call is logged; ``FAKE_FAIL=<module>``
# makes that command exit with status 3; pseudo_label makes its output folder; evaluate writes
# a hand-made metrics.json (per-joint values that tell the joints and metric rules apart) and,
# unless ``FAKE_NO_TV_REPORT`` is set, a tv_report.csv of 12 frames; train does nothing.
FAKE_COMMAND = r'''
import json, os, sys
module = sys.argv[2]
flags = dict(a[2:].split("=", 1) for a in sys.argv[3:])
with open(os.environ["FAKE_LOG"], "a") as f:
    f.write(json.dumps([module, flags]) + "\n")
if os.environ.get("FAKE_FAIL") == module:
    sys.exit(3)
if module == "experiments.pseudo_label":
    os.makedirs(flags["output"], exist_ok=True)
if module == "experiments.evaluate":
    joints = {"endovis": ["LeftClasper", "RightClasper", "Head", "Shaft", "End"],
              "rmit": ["Tip1", "Tip2", "Shaft", "End"]}[flags["dataset"]]
    scale = 0.5 if flags["metric_rule"] == "paper" else 0.25
    row = lambda i: {"precision": scale, "recall": 1.0, "f1": 0.1 * (i + 1), "rmse": 2.0 + i,
                     "mae": 1.0 + i, "mae_tp": 10.0 + i}
    groups = {g: {j: row(i) for i, j in enumerate(joints)} for g in ("seen", "unseen", "all")}
    os.makedirs(flags["output_dir"], exist_ok=True)
    with open(os.path.join(flags["output_dir"], "metrics.json"), "w") as f:
        json.dump({"groups": groups, "map_mse": 0.0125, "synthetic": True}, f)
    if not os.environ.get("FAKE_NO_TV_REPORT"):
        with open(os.path.join(flags["output_dir"], "tv_report.csv"), "w") as f:
            f.write("split,sequence,frame,tv,error_px,missed_joints,instruments\n")
            for i in range(12):
                f.write(f"test,{i % 3 + 1 if flags['dataset'] == 'rmit' else i % 6 + 1},{i},"
                        f"{600 + 25 * i},{'nan' if i == 5 else 40 - 3 * i},0,1\n")
'''

FakePython = collections.namedtuple("FakePython", "path calls")


@pytest.fixture
def fake_python(tmp_path, monkeypatch):
    """An interpreter stand-in for ``ssl_pose.reproduction.runs.Runner(python=...)`` that runs
    ``FAKE_COMMAND`` instead of the commands: ``path`` is the executable, ``calls()`` the
    ``[module, {flag: value}]`` of every command it was asked to run, in order."""
    script = tmp_path / "fake_command.py"
    script.write_text(FAKE_COMMAND)
    wrapper = tmp_path / "python"
    wrapper.write_text(f"#!/bin/sh\nexec {sys.executable} {script} \"$@\"\n")
    wrapper.chmod(0o755)
    log = tmp_path / "commands.log"
    monkeypatch.setenv("FAKE_LOG", str(log))
    monkeypatch.delenv("FAKE_FAIL", raising=False)
    monkeypatch.delenv("FAKE_NO_TV_REPORT", raising=False)

    def calls():
        return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []

    return FakePython(str(wrapper), calls)


@pytest.fixture(autouse=True)
def _flags_defined_by_a_test_removed_after():
    """The absl flags a test defines (a command's, run in this process) leave the
    process-wide ``FLAGS`` after it, so that a later test can define another command's flags
    of the same names (``--data_root`` is the tables', the figures' and evaluate's), whatever
    order the tests run in."""
    from absl import flags

    before = set(flags.FLAGS)
    yield
    for name in set(flags.FLAGS) - before:
        delattr(flags.FLAGS, name)


@pytest.fixture(scope="session", autouse=True)
def _frame_cache_in_tmp(tmp_path_factory):
    """Keep the resized-frame cache of the whole session (and its subprocesses) in a temporary
    folder instead of the user's ~/.cache."""
    os.environ["SSL_POSE_CACHE_DIR"] = str(tmp_path_factory.mktemp("frame_cache"))


@pytest.fixture(scope="session")
def endovis_labels_dir():
    """The real EndoVis pose-label folder (train_labels/, test_labels/), or a skip."""
    path = os.environ.get(ENDOVIS_LABELS_ENV)
    if not path:
        pytest.skip(f"{ENDOVIS_LABELS_ENV} is not set: real EndoVis labels unavailable")
    if not os.path.isdir(path):
        pytest.skip(f"{ENDOVIS_LABELS_ENV}={path} is not a folder")
    return path


def _built_once(tmp_path_factory, name, build):
    """The folder ``name`` that ``build(folder)`` fills, built once per test run: in the
    session's temporary folder, or under pytest-xdist in the folder the workers share, where
    the first worker to ask builds it under a file lock and the others wait and reuse it.
    Returns the folder's path (str)."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    folder = base / name
    with open(base / f"{name}.lock", "w") as lock, _locked(lock):
        if not (base / f"{name}.built").exists():
            shutil.rmtree(folder, ignore_errors=True)  # an earlier worker's failed build
            folder.mkdir()
            build(str(folder))
            (base / f"{name}.built").touch()
    return str(folder)


@contextlib.contextmanager
def _locked(file):
    fcntl.flock(file, fcntl.LOCK_EX)
    try:
        yield
    finally:
        fcntl.flock(file, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def synthetic_data_dir(tmp_path_factory):
    """A data folder holding the smoke-profile synthetic stand-in of both datasets, built once
    per test run (``_built_once``).

    Laid out as ``$SSL_POSE_DATA_DIR`` expects (``synthetic/<dataset>-smoke``), so commands run
    with ``SSL_POSE_DATA_DIR`` set to it find the data without generating it again.
    """
    return _built_once(tmp_path_factory, "data", _make_smoke_data)


def _make_smoke_data(base):
    """Generates the smoke stand-in of both datasets under ``base`` (``SSL_POSE_DATA_DIR``
    layout)."""
    from ssl_pose.data import layout
    from ssl_pose.data.synthetic import ensure_synthetic

    with _environment({"SSL_POSE_DATA_DIR": str(base)}):
        for dataset in ("endovis", "rmit"):
            ensure_synthetic(dataset, "smoke", root=layout.default_synthetic_root(dataset, "smoke"))


@pytest.fixture(scope="session")
def smoke_endovis_root(synthetic_data_dir):
    return os.path.join(synthetic_data_dir, "synthetic", "endovis-smoke")


@pytest.fixture(scope="session")
def smoke_rmit_root(synthetic_data_dir):
    return os.path.join(synthetic_data_dir, "synthetic", "rmit-smoke")


def _train_tiny_run(dataset, data_root, model_dir):
    """Trains the smoke profile's network for ``dataset`` (its DAU-Net size, input size,
    iterations and batch) in this process through ``ssl_pose.training.train``, without
    augmentation; ``model_dir`` receives a normal run directory (settings.json,
    model_config.json, the final checkpoint). Returns ``model_dir``."""
    from ssl_pose.data import sources
    from ssl_pose.reproduction import profiles
    from ssl_pose.training import settings as S
    from ssl_pose.training import train
    from ssl_pose.training.data import training_dataset_fn

    smoke = profiles.get_profile("smoke").dataset(dataset)
    settings = S.resolve(S.TrainSettings(
        dataset=dataset,
        model=S.ModelSettings(base_features=smoke.features("DAU-Net-64-3"), depth=smoke.depth),
        data=S.DataSettings(data_root=data_root, input_size=smoke.input_size, augment="none"),
        loop=S.LoopSettings(iterations=smoke.iterations, batch_size=smoke.batch_size,
                            checkpoint_every=smoke.iterations)))
    source = sources.resolve_source(dataset, data_root=data_root)
    train(settings, training_dataset_fn(settings, source)[0], model_dir,
          progress_stream=io.StringIO())
    return model_dir


@pytest.fixture(scope="session")
def tiny_endovis_run(smoke_endovis_root, tmp_path_factory):
    """A run directory of the smoke profile's EndoVis network, trained once per test run
    (``_built_once``) on the EndoVis smoke stand-in (``_train_tiny_run``). Shared: read it,
    write nothing into it."""
    return _built_once(tmp_path_factory, "tiny_endovis_run",
                       lambda folder: _train_tiny_run("endovis", smoke_endovis_root, folder))

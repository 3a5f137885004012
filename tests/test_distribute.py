"""The training loop under tf.distribute, in subprocesses (logical devices and TF_CONFIG must be
set before TensorFlow initialises): MirroredStrategy over two logical CPUs follows the
single-device loss curve and gives each replica its own dropout masks;
MultiWorkerMirroredStrategy with two local workers trains."""
import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

TIMEOUT = 240
pytestmark = pytest.mark.slow  # every test trains in child processes

COMMON = '''
import json, sys
import tensorflow as tf
from ssl_pose.data import sources
from ssl_pose.training import settings as S, train
from ssl_pose.training.data import training_dataset_fn

def tiny(iterations, method):
    # dropout 0: per-replica dropout masks cannot match a single device's.
    return S.resolve(S.TrainSettings(
        method=method,
        model=S.ModelSettings(base_features=4, depth=2, dropout=0.0),
        data=S.DataSettings(input_size=(32, 40), augment="none"),
        mean_teacher=S.MeanTeacherSettings(rampup_steps=0),
        loop=S.LoopSettings(iterations=iterations, batch_size=4, log_every=1000,
                            summary_every=2, image_summary_every=1000)))

def dataset_fn(settings, root):
    return training_dataset_fn(settings, sources.resolve_source("endovis", data_root=root))[0]
'''

MIRRORED = COMMON + '''
from ssl_pose.model import build_dau_net, set_dropout_seed
from ssl_pose.training.vat import vat_loss

cpu = tf.config.list_physical_devices("CPU")[0]
tf.config.set_logical_device_configuration(cpu, [tf.config.LogicalDeviceConfiguration()] * 2)
root, out = sys.argv[1], sys.argv[2]
settings = tiny(4, "mean_teacher")
single = train(settings, dataset_fn(settings, root), out + "/single")
strategy = tf.distribute.MirroredStrategy(["/cpu:0", "/cpu:1"])
mirrored = train(settings, dataset_fn(settings, root), out + "/mirrored", strategy=strategy)

# Dropout seeds per replica: two passes of one step's seed, and VAT's loss, on each replica.
with strategy.scope():
    model = build_dau_net(base_features=4, depth=2, num_outputs=9, dropout=0.3)
x = tf.ones([1, 16, 16, 3])

@tf.function
def step(seed):
    set_dropout_seed(model, seed)
    def replica():
        out = model(x, training=True)
        again = model(x, training=True)
        loss = vat_loss(model, x, out, tf.constant([1, 2]), 1e-6, 1.0, method="original")
        return out, again, loss
    return strategy.run(replica)

seeded = []
for seed in ([1, 2], [1, 2], [3, 4]):
    local = [strategy.experimental_local_results(t) for t in step(tf.constant(seed))]
    seeded.append([[t.numpy().tolist() for t in ts] for ts in local])
print(json.dumps({"replicas": strategy.num_replicas_in_sync, "single": single.history,
                  "mirrored": mirrored.history, "seeded": seeded}))
'''

MULTI_WORKER = COMMON + '''
root, out = sys.argv[1], sys.argv[2]
strategy = tf.distribute.MultiWorkerMirroredStrategy()
settings = tiny(3, "supervised")
result = train(settings, dataset_fn(settings, root), out, strategy=strategy)
print(json.dumps({"replicas": strategy.num_replicas_in_sync, "status": result.status,
                  "step": result.step, "history": result.history}))
'''


def _run(repo_root, script, args, env=None):
    """Starts ``python -c SCRIPT ARGS`` from ``repo_root`` (workers must run side by side)."""
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(script), *args],
                            cwd=repo_root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3", **(env or {})})


def _result(proc):
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"subprocess timed out after {TIMEOUT} s:\n{err[-3000:]}")
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def _free_ports(n):
    sockets = [socket.socket() for _ in range(n)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


@pytest.fixture(scope="module")
def mirrored(smoke_endovis_root, tmp_path_factory, repo_root):
    """The output of MIRRORED, run once in a child process (two logical CPUs)."""
    return _result(_run(repo_root, MIRRORED,
                        [smoke_endovis_root, str(tmp_path_factory.mktemp("mirrored"))]))


def test_mirrored_run_follows_the_single_device_loss_curve(mirrored):
    result = mirrored
    assert result["replicas"] == 2
    assert len(result["single"]) == len(result["mirrored"]) == 4
    for single, mirrored in zip(result["single"], result["mirrored"]):
        assert set(single) == set(mirrored) == {"supervised", "consistency", "total"}
        for key in single:
            assert mirrored[key] == pytest.approx(single[key], rel=1e-4, abs=1e-7), key
    # the run learned something, so the comparison is not between two constant curves
    assert result["single"][-1]["supervised"] != result["single"][0]["supervised"]


def test_dropout_seed_under_mirrored_strategy_differs_per_replica(mirrored):
    """One seed gives each replica its own masks, the same for every pass of the step; the
    seed, not the call, sets them (the VAT passes rely on it)."""
    runs = [[[np.array(t) for t in ts] for ts in run] for run in mirrored["seeded"]]
    (out1, again1, loss1), (out2, _, _), (out3, _, _) = runs
    np.testing.assert_array_equal(out1[0], again1[0])  # one seed: the same masks per replica
    np.testing.assert_array_equal(out1[1], again1[1])
    assert np.abs(out1[0] - out1[1]).max() > 1e-3  # replicas draw their own masks
    np.testing.assert_array_equal(out1[0], out2[0])  # the seed, not the call, sets the masks
    assert np.abs(out1[0] - out3[0]).max() > 1e-3
    assert all(np.isfinite(v) for v in loss1)


def test_multi_worker_run_of_two_local_processes_completes(smoke_endovis_root, tmp_path,
                                                          repo_root):
    ports = _free_ports(2)
    cluster = {"worker": [f"127.0.0.1:{p}" for p in ports]}
    procs = [_run(repo_root, MULTI_WORKER, [smoke_endovis_root, str(tmp_path)],
                  {"TF_CONFIG": json.dumps({"cluster": cluster,
                                            "task": {"type": "worker", "index": i}})})
             for i in range(2)]
    try:
        results = [_result(p) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for r in results:
        assert (r["replicas"], r["status"], r["step"]) == (2, "completed", 3)
        assert all(v == v for h in r["history"] for v in h.values())
    assert results[0]["history"] == results[1]["history"]
    assert (tmp_path / "ckpt-3.index").is_file()

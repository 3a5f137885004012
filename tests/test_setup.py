"""setup.py's TensorFlow requirement: one pinned release, as the CPU or the CUDA build."""
import os
import runpy
from unittest import mock

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _requirements(monkeypatch, device=None) -> list[str]:
    """install_requires of setup.py under SSL_POSE_DEVICE=device (unset when None)."""
    if device is None:
        monkeypatch.delenv("SSL_POSE_DEVICE", raising=False)
    else:
        monkeypatch.setenv("SSL_POSE_DEVICE", device)
    with mock.patch("setuptools.setup") as setup:
        runpy.run_path(os.path.join(REPO, "setup.py"))
    return setup.call_args.kwargs["install_requires"]


def _tensorflow(requirements) -> list[str]:
    return [r for r in requirements if r.startswith("tensorflow")]


def test_the_default_is_the_cpu_build(monkeypatch):
    assert _tensorflow(_requirements(monkeypatch)) == ["tensorflow-cpu==2.21.0"]


def test_gpu_is_the_same_release_with_cuda_and_never_the_cpu_build_too(monkeypatch):
    assert _tensorflow(_requirements(monkeypatch, "gpu")) == ["tensorflow[and-cuda]==2.21.0"]
    cpu, gpu = _requirements(monkeypatch, "cpu"), _requirements(monkeypatch, "gpu")
    assert [r for r in cpu if not r.startswith("tensorflow")] == \
        [r for r in gpu if not r.startswith("tensorflow")]


def test_an_unknown_device_is_refused_with_the_choices(monkeypatch):
    with pytest.raises(SystemExit,
                       match=r"SSL_POSE_DEVICE='tpu'; expected one of \['cpu', 'gpu'\]"):
        _requirements(monkeypatch, "tpu")

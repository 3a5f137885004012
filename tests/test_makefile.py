"""The Makefile's install: a supported interpreter from PATH or one clear error, the device
build, and the bytecode compilation."""
import os
import shutil
import subprocess

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MAKE = shutil.which("make")
pytestmark = pytest.mark.skipif(MAKE is None, reason="make is not installed")


def _fake_python(folder, name, supported):
    """An executable ``name`` in ``folder`` that passes the Makefile's version check when
    ``supported`` (it exits 0) and fails it otherwise."""
    path = folder / name
    path.write_text(f"#!/bin/sh\nexit {0 if supported else 1}\n")
    path.chmod(0o755)
    return str(path)


def _make(tmp_path, *args, path):
    venv = tmp_path / "venv"
    proc = subprocess.run([MAKE, "-C", REPO, *args, f"VENV={venv}"], capture_output=True,
                          text=True, env={"PATH": path}, timeout=60)
    return proc, venv


def test_the_first_supported_interpreter_on_path_makes_the_venv(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    _fake_python(bin_dir, "python3.11", supported=False)  # e.g. a broken or other build
    chosen = _fake_python(bin_dir, "python3.12", supported=True)
    _fake_python(bin_dir, "python3", supported=True)
    proc, venv = _make(tmp_path, "-n", "install", path=str(bin_dir))
    assert proc.returncode == 0, proc.stderr
    assert f"{chosen} -m venv {venv}" in proc.stdout


def test_no_supported_interpreter_is_one_error_before_any_venv(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    _fake_python(bin_dir, "python3", supported=False)
    proc, venv = _make(tmp_path, "install", path=str(bin_dir))
    assert proc.returncode != 0
    assert "error: no Python 3.11, 3.12 or 3.13 on PATH" in proc.stderr
    assert "make PYTHON=/path/to/python3.12" in proc.stderr
    assert not venv.exists()


def test_an_unsupported_python_named_by_the_user_is_refused(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    old = _fake_python(bin_dir, "python3.10", supported=False)
    proc, venv = _make(tmp_path, "install", f"PYTHON={old}", path=str(bin_dir))
    assert proc.returncode != 0
    assert f"error: PYTHON={old} is not Python 3.11, 3.12 or 3.13" in proc.stderr
    assert not venv.exists()


def _install_commands(tmp_path, *args):
    """The commands ``make -n install`` would run, with a supported fake interpreter."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    _fake_python(bin_dir, "python3.12", supported=True)
    proc, venv = _make(tmp_path, "-n", "install", *args, path=str(bin_dir))
    return proc, venv


def test_device_gpu_installs_the_cuda_build_and_removes_the_cpu_build(tmp_path):
    proc, venv = _install_commands(tmp_path, "DEVICE=gpu")
    assert proc.returncode == 0, proc.stderr
    assert "SSL_POSE_DEVICE=gpu " in proc.stdout
    assert "pip uninstall --quiet --yes tensorflow-cpu" in proc.stdout
    assert f"echo gpu > {venv}/.device" in proc.stdout


def test_the_default_device_is_cpu_and_removes_a_gpu_build(tmp_path):
    proc, venv = _install_commands(tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "SSL_POSE_DEVICE=cpu " in proc.stdout
    assert "pip uninstall --quiet --yes tensorflow;" in proc.stdout
    assert f"echo cpu > {venv}/.device" in proc.stdout


def test_the_venv_keeps_the_device_it_was_installed_with(tmp_path):
    venv = tmp_path / "venv"
    venv.mkdir()
    (venv / ".device").write_text("gpu\n")
    proc, _ = _install_commands(tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "SSL_POSE_DEVICE=gpu " in proc.stdout


def test_an_unknown_device_is_one_error_before_any_venv(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    _fake_python(bin_dir, "python3.12", supported=True)
    proc, venv = _make(tmp_path, "install", "DEVICE=tpu", path=str(bin_dir))
    assert proc.returncode != 0
    assert "error: DEVICE=tpu; expected cpu or gpu" in proc.stderr
    assert not venv.exists()


def test_the_install_compiles_bytecode_on_every_core_after_pip(tmp_path):
    """pip installs without compiling (one file at a time), then compileall compiles the venv's
    site-packages with one process per core."""
    proc, venv = _install_commands(tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    pip = [i for i, line in enumerate(lines) if "-m pip install --quiet --no-compile -e" in line]
    compile_ = [i for i, line in enumerate(lines)
                if line.startswith(f"{venv}/bin/python -m compileall -q -j 0 ")
                and "sysconfig.get_path(\"purelib\")" in line]
    assert len(pip) == len(compile_) == 1 and pip[0] < compile_[0], proc.stdout

"""The Makefile's choice of interpreter: a supported one from PATH, or one clear error."""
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

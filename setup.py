"""Installs ssl-pose: a TensorFlow 2 reproduction of Kayhan et al. (arXiv:1912.04618).

TensorFlow and Keras are pinned to one tested release: the model's variable layout, the
original-checkpoint import and the SavedModel export are checked against it, and a silent
upgrade of either changes numbers users compare against.

SSL_POSE_DEVICE picks the build of that release: ``cpu`` (default, tensorflow-cpu) or ``gpu``
(``tensorflow[and-cuda]``, the same release with its CUDA libraries). ``make install
DEVICE=gpu`` sets it and removes the other build from the venv, so never both are installed.
"""
import os
import re

from setuptools import find_packages, setup

# The one place the version is written (it is part of every table run's cache key).
with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "ssl_pose", "__init__.py")) as f:
    VERSION = re.search(r'^__version__ = "([^"]+)"', f.read(), re.M).group(1)

TENSORFLOW_RELEASE = "2.21.0"
TENSORFLOW_BUILDS = {"cpu": "tensorflow-cpu", "gpu": "tensorflow[and-cuda]"}
DEVICE = os.environ.get("SSL_POSE_DEVICE", "cpu")
if DEVICE not in TENSORFLOW_BUILDS:
    raise SystemExit(f"error: SSL_POSE_DEVICE={DEVICE!r}; expected one of "
                     f"{sorted(TENSORFLOW_BUILDS)} (README.md, 'GPU install')")

setup(
    name="ssl-pose",
    version=VERSION,
    description="DAU-Net and semi-supervised 2D pose estimation of surgical instruments",
    python_requires=">=3.11,<3.14",
    packages=find_packages(include=["ssl_pose", "ssl_pose.*", "experiments", "experiments.*"]),
    install_requires=[
        f"{TENSORFLOW_BUILDS[DEVICE]}=={TENSORFLOW_RELEASE}",
        "keras==3.15.1",
        "numpy>=1.26,<3",
        "opencv-python-headless>=4.9,<6",
        "scipy>=1.11,<2",
        "absl-py>=2.1,<3",
        "matplotlib>=3.8,<4",
    ],
    extras_require={"test": ["pytest>=8,<9", "pytest-xdist>=3.5,<4"]},
)

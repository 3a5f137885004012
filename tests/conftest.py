"""Shared test fixtures."""
import os

import pytest

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

ENDOVIS_LABELS_ENV = "SSL_POSE_ENDOVIS_LABELS"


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


@pytest.fixture(scope="session")
def synthetic_data_dir(tmp_path_factory):
    """A data folder holding the smoke-profile synthetic stand-in of both datasets.

    Laid out as ``$SSL_POSE_DATA_DIR`` expects (``synthetic/<dataset>-smoke``), so commands run
    with ``SSL_POSE_DATA_DIR`` set to it find the data without generating it again.
    """
    from ssl_pose.data import layout
    from ssl_pose.data.synthetic import ensure_synthetic

    base = tmp_path_factory.mktemp("data")
    old = os.environ.get("SSL_POSE_DATA_DIR")
    os.environ["SSL_POSE_DATA_DIR"] = str(base)
    try:
        for dataset in ("endovis", "rmit"):
            ensure_synthetic(dataset, "smoke", root=layout.default_synthetic_root(dataset, "smoke"))
    finally:
        if old is None:
            del os.environ["SSL_POSE_DATA_DIR"]
        else:
            os.environ["SSL_POSE_DATA_DIR"] = old
    return str(base)


@pytest.fixture(scope="session")
def smoke_endovis_root(synthetic_data_dir):
    return os.path.join(synthetic_data_dir, "synthetic", "endovis-smoke")


@pytest.fixture(scope="session")
def smoke_rmit_root(synthetic_data_dir):
    return os.path.join(synthetic_data_dir, "synthetic", "rmit-smoke")

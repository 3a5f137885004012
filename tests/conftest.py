"""Shared test fixtures."""
import os

import pytest

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

ENDOVIS_LABELS_ENV = "SSL_POSE_ENDOVIS_LABELS"


@pytest.fixture(scope="session")
def endovis_labels_dir():
    """The real EndoVis pose-label folder (train_labels/, test_labels/), or a skip."""
    path = os.environ.get(ENDOVIS_LABELS_ENV)
    if not path:
        pytest.skip(f"{ENDOVIS_LABELS_ENV} is not set: real EndoVis labels unavailable")
    if not os.path.isdir(path):
        pytest.skip(f"{ENDOVIS_LABELS_ENV}={path} is not a folder")
    return path

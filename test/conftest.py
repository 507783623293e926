"""Shared pytest setup: slow tests are opt-in (``-m slow``); CI covers their code on smaller inputs."""
import os

import pytest

# Keep torch/BLAS from oversubscribing the 2 CI cores when tests run beside each other.
os.environ.setdefault("OMP_NUM_THREADS", "2")


def pytest_collection_modifyitems(config, items):
    if config.getoption("-m"):
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)

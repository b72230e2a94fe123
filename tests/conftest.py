"""Shared test setup: every test process, and every process a test starts, runs torch on one
thread.

A learning run's figures depend on torch's thread count, which orders its float sums, and torch's
default is the machine's core count. One thread makes every run, and the figures the ``slow``
tests' docstrings quote, the same on machines with any number of cores; ``make test`` and
``make test-slow`` run one test process per core (pytest-xdist), which is also faster here than
two processes of two threads each on two cores.

pytest-xdist hands the tests to its processes in collection order, so the slow tests are sorted
longest first by the ``minutes`` their marker gives (``@pytest.mark.slow(minutes=11)``): a long
test started last would leave the other cores idle while it runs.
"""

import os

import pytest
import torch

os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the recipes and workers that tests start
torch.set_num_threads(1)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Tests by decreasing ``slow`` marker ``minutes`` (0 without one); the sort is stable."""
    def minutes(item: pytest.Item) -> float:
        marker = item.get_closest_marker("slow")
        return float(marker.kwargs.get("minutes", 0)) if marker is not None else 0.0

    items.sort(key=minutes, reverse=True)

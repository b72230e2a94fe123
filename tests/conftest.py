"""Shared test setup: the slow learning tests run torch on one thread."""

import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread_in_learning_tests(request):
    """A learning run's figures depend on torch's thread count, which orders its float sums, and
    torch's default is the machine's core count. One thread makes a ``slow`` test's run, and the
    figures its docstring quotes, the same on every machine; ``make test-slow`` runs one test per
    core."""
    if request.node.get_closest_marker("slow") is None:
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)

"""Shared test setup: every test process, and every process a test starts, runs torch on one
thread.

A learning run's figures depend on torch's thread count, which orders its float sums, and torch's
default is the machine's core count. One thread makes every run, and the figures the ``slow``
tests' docstrings quote, the same on machines with any number of cores; ``make test`` and
``make test-slow`` run one test process per core (pytest-xdist), which is also faster here than
two processes of two threads each on two cores.
"""

import os

import torch

os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the recipes and workers that tests start
torch.set_num_threads(1)

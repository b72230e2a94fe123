"""Shared plumbing of oprl: environments, datasets, logging, configs, checkpoints, sweeps.

Importing :mod:`pipeline` sets ``MUJOCO_GL=egl`` unless the user chose another
backend, because MuJoCo and dm_control read the variable once, at import time.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

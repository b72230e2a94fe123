"""Checkpoints: modules, optimisers, replay buffers, RNG states and counters in one file.

A checkpoint is written to a temporary file beside its target, synced to disk, and renamed
over the target, so a kill at any moment leaves either the previous checkpoint or the new one,
never a torn file. Restoring puts every object and every random number generator (Python,
NumPy, torch) back where it was, so a resumed run continues exactly as an uninterrupted one.

Example::

    objects = {"loss": loss_module, "optim": optimizer, "buffer": replay_buffer}
    save_checkpoint(out / "checkpoint.pt", objects, counters={"frames": 10_000})
    ...
    counters = load_checkpoint(out / "checkpoint.pt", objects)
"""

from __future__ import annotations

import os
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

FORMAT_VERSION = 1


class Stateful(Protocol):
    """Anything with ``state_dict`` and ``load_state_dict``: modules, optimisers, buffers."""

    def state_dict(self) -> Mapping[str, Any]: ...

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> Any: ...


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not match the objects it is restored into."""


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, NumPy's global generator and torch."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """The states of Python's, NumPy's and torch's global random number generators."""
    return {"python": random.getstate(), "numpy": np.random.get_state(),
            "torch": torch.get_rng_state()}


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore the generators from :func:`rng_state`'s output."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


def save_checkpoint(path: str | Path, objects: Mapping[str, Stateful],
                    counters: Mapping[str, Any] | None = None) -> Path:
    """Atomically write the objects' states, the global RNG states and ``counters``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format_version": FORMAT_VERSION,
        "objects": {name: obj.state_dict() for name, obj in objects.items()},
        "counters": dict(counters or {}),
        "rng": rng_state(),
    }
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as handle:
        torch.save(payload, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, objects: Mapping[str, Stateful]) -> dict[str, Any]:
    """Restore ``objects`` and the global RNG states from ``path``; return the counters."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}: nothing to resume")
    try:
        payload = torch.load(path, weights_only=False)
    except Exception as error:
        raise CheckpointError(f"checkpoint {path} cannot be read: {error}") from error
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format {payload.get('format_version')}, "
                              f"expected {FORMAT_VERSION}")
    saved = payload["objects"]
    if set(saved) != set(objects):
        raise CheckpointError(f"checkpoint {path} holds {sorted(saved)}, "
                              f"but {sorted(objects)} were given to restore")
    for name, obj in objects.items():
        obj.load_state_dict(saved[name])
    set_rng_state(payload["rng"])
    return dict(payload["counters"])

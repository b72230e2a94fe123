"""What the NOPG recipes (``nopg_pendulum``, ``nopg_cartpole``, ``nopg_mountaincar``) share:
the checks of their common config fields and the offline optimisation of the policy on the
NOPG objective (Adam, ``updates`` steps, an evaluation and a checkpoint every
``eval_every``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from modules.nopg import NOPGLoss
from pipeline.config import Run, require
from pipeline.evaluation import Episodes
from pipeline.offline import train_offline
from pipeline.updates import gradient_step

#: Count fields every NOPG recipe has; each must be >= 1.
COUNT_FIELDS = ("updates", "hidden", "num_neighbours", "policy_samples", "eval_every")


class NOPGFields(Protocol):
    """The fields of a NOPG recipe's config that the functions here read."""

    @property
    def policy(self) -> str: ...
    @property
    def gamma(self) -> float: ...
    @property
    def lr(self) -> float: ...
    @property
    def updates(self) -> int: ...
    @property
    def eval_every(self) -> int: ...
    @property
    def state_factor(self) -> tuple[float, ...]: ...
    @property
    def action_factor(self) -> float: ...


def check_nopg_fields(config: NOPGFields, *, counts: tuple[str, ...] = (),
                      state_dims: int | None = None) -> None:
    """Refuse impossible values of the common fields: ``gamma`` outside (0, 1), a count (the
    common ones and ``counts``) below 1, ``updates`` not a multiple of ``eval_every``, ``lr``
    or ``action_factor`` <= 0 and, with ``state_dims``, ``state_factor`` not that many
    positive factors."""
    require(0 < config.gamma < 1, f"gamma must be in (0, 1), got {config.gamma}")
    for name in COUNT_FIELDS + counts:
        require(getattr(config, name) >= 1, f"{name} must be >= 1, got {getattr(config, name)}")
    require(config.updates % config.eval_every == 0,
            f"updates ({config.updates}) must be a multiple of eval_every ({config.eval_every})")
    require(config.lr > 0, f"lr must be > 0, got {config.lr}")
    require(config.action_factor > 0, f"action_factor must be > 0, got {config.action_factor}")
    if state_dims is not None:
        require(len(config.state_factor) == state_dims and min(config.state_factor) > 0,
                f"state_factor needs {state_dims} positive factors, got {config.state_factor}")


def policy_label(config: NOPGFields) -> str:
    """``NOPG-D`` for the deterministic policy, ``NOPG-S`` for the stochastic one."""
    return "NOPG-D" if config.policy == "deterministic" else "NOPG-S"


def optimise_policy(config: NOPGFields, loss: NOPGLoss, actor: TensorDictModule,
                    data: TensorDict, *, evaluate: Callable[[], torch.Tensor | Episodes],
                    out: Path, run: Run, desc: str) -> None:
    """Adam on ``loss`` over the fixed ``data`` for ``config.updates`` steps; ``evaluate``,
    the metrics row and the checkpoint (loss and optimiser) every ``config.eval_every``."""
    optimizer = torch.optim.Adam(actor.parameters(), lr=config.lr)
    update = gradient_step(loss, lambda: data, [(optimizer, 1)],
                           log_keys=("return_estimate", "solver_residual"))
    train_offline(update, objects={"loss": loss, "optimizer": optimizer},
                  updates=config.updates, eval_every=config.eval_every, evaluate=evaluate,
                  out=out, run=run, desc=desc)

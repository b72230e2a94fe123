"""The gradient update that every training loop of the pipeline calls.

:data:`Update` is what ``pipeline.offline.train_offline`` and ``pipeline.online.train_online``
call once per update, and :func:`gradient_step` builds one from a TorchRL loss: it sums the
loss's ``loss`` and ``loss_*`` entries, backpropagates once, optionally clips the gradient
norm, steps each optimiser on its own schedule and calls a hook (a target-network update).
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Callable, Sequence
from typing import cast

import torch
from tensordict import TensorDictBase

__all__ = ["Update", "gradient_step", "loss_total"]

#: One update: called with the update's index (``train_offline`` counts from 0,
#: ``train_online`` from 1), returns the scalars to log.
Update = Callable[[int], dict[str, float]]


def loss_total(result: TensorDictBase) -> torch.Tensor:
    """The sum of a TorchRL loss output's ``loss`` and ``loss_*`` entries (TorchRL's
    ``DQNLoss`` writes ``loss``, the actor-critic losses ``loss_actor``, ``loss_qvalue``...)."""
    terms = [value for key, value in result.items() if key == "loss" or key.startswith("loss_")]
    if not terms:
        raise KeyError(f"the loss output has no 'loss' or 'loss_*' entry: {sorted(result.keys())}")
    return functools.reduce(operator.add, cast(list[torch.Tensor], terms))


def gradient_step(loss: Callable[[TensorDictBase], TensorDictBase],
                  sample: Callable[[], TensorDictBase],
                  optimizers: Sequence[tuple[torch.optim.Optimizer, int]], *,
                  log_keys: Sequence[str] | None = (),
                  max_grad_norm: float | None = None,
                  after_step: Callable[[], None] | None = None,
                  after_step_every: int = 1) -> Update:
    """The update that backpropagates :func:`loss_total` of ``loss(sample())``, clips the
    norm of all the optimisers' gradients together at ``max_grad_norm`` (None: no clipping),
    and steps each ``(optimizer, every)`` of ``optimizers`` on the updates whose index is a
    multiple of ``every`` (TD3's delayed actor: ``every = 2``), then, on the updates whose
    index is a multiple of ``after_step_every``, calls ``after_step`` (a target-network
    update: TD3 moves its targets with the delayed actor); it returns ``{key: value}`` of
    ``log_keys``, or of every entry of the loss's output with ``log_keys=None``.

    Summing the loss terms is the same as stepping each on its own: TorchRL's actor-critic
    losses detach the critic inside the actor's loss and the actor inside the critic's
    target, and every optimizer owns its own parameters.
    """
    if after_step_every < 1:
        raise ValueError(f"after_step_every must be >= 1, got {after_step_every}")
    if max_grad_norm is not None and not max_grad_norm > 0:
        raise ValueError(f"max_grad_norm must be None or > 0, got {max_grad_norm}")
    parameters = [parameter for optimizer, _ in optimizers
                  for group in optimizer.param_groups for parameter in group["params"]]

    def update(index: int) -> dict[str, float]:
        result = loss(sample())
        total = loss_total(result)
        for optimizer, _ in optimizers:
            optimizer.zero_grad()
        total.backward()
        if max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(parameters, max_grad_norm)
        for optimizer, every in optimizers:
            if index % every == 0:
                optimizer.step()
        if after_step is not None and index % after_step_every == 0:
            after_step()
        keys = list(result.keys()) if log_keys is None else log_keys
        return {key: result[key].item() for key in keys}

    return update

"""Policy evaluation: undiscounted returns (and discounted returns, lengths) of whole episodes
with the policy's greedy action."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type


def evaluate_policy(env: EnvBase, policy: Callable[[TensorDictBase], TensorDictBase], *,
                    episodes: int, max_steps: int, seed: int) -> torch.Tensor:
    """Returns ``[episodes]`` of ``policy`` run deterministically (its mode) in ``env``.

    The environment is re-seeded with ``seed`` first, so every call sees the same initial
    states: evaluations at different points of training are comparable, and a resumed run
    evaluates exactly like an uninterrupted one. An episode ends when the environment says
    done or after ``max_steps`` steps.
    """
    return evaluate_episodes(env, policy, episodes=episodes, max_steps=max_steps,
                             seed=seed).returns


@dataclass(frozen=True)
class Episodes:
    """What :func:`evaluate_episodes` measured, one entry per episode."""

    returns: torch.Tensor  # [episodes] sum_t r_t
    discounted_returns: torch.Tensor  # [episodes] sum_t gamma^t r_t, float64
    lengths: torch.Tensor  # [episodes] steps, int64


@torch.no_grad()
def evaluate_episodes(env: EnvBase, policy: Callable[[TensorDictBase], TensorDictBase], *,
                      episodes: int, max_steps: int, seed: int, gamma: float = 1.0
                      ) -> Episodes:
    """The episodes of :func:`evaluate_policy`, with their returns discounted by ``gamma``
    and their lengths."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env.set_seed(seed)
    rewards = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
            rewards.append(rollout["next", "reward"].reshape(-1))  # [T]
    discounted = [(r.double() * gamma ** torch.arange(len(r), dtype=torch.float64)).sum()
                  for r in rewards]
    return Episodes(returns=torch.stack([r.sum() for r in rewards]),
                    discounted_returns=torch.stack(discounted),
                    lengths=torch.tensor([len(r) for r in rewards]))

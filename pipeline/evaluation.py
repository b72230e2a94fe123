"""Policy evaluation: undiscounted returns (and lengths) of whole episodes with the policy's
greedy action."""

from __future__ import annotations

from collections.abc import Callable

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
                             seed=seed)[0]


@torch.no_grad()
def evaluate_episodes(env: EnvBase, policy: Callable[[TensorDictBase], TensorDictBase], *,
                      episodes: int, max_steps: int, seed: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`evaluate_policy`'s returns ``[episodes]`` and the episodes' lengths in steps
    ``[episodes]`` (int64)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env.set_seed(seed)
    returns, lengths = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum())
            lengths.append(rollout.shape[-1])
    return torch.stack(returns), torch.tensor(lengths)

"""The thesis's pendulum swing-up (section 5.3.4): its evaluation env and its two datasets.

``make_env("pendulum_from_bottom")`` is Gymnasium's ``Pendulum-v1`` whose every episode starts
hanging still (theta = pi, theta_dot = 0) and lasts ``max_episode_steps`` (500 by default, the
thesis's evaluation horizon) instead of the usual random start and 200 steps.
:func:`pendulum_uniform_grid` and :func:`pendulum_random_agent` generate the NOPG experiments'
datasets (appendix B.3.2), in the format of ``pipeline/datasets.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import gymnasium
import numpy as np
import torch
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from tensordict import TensorDict
from torchrl.envs import GymWrapper

from pipeline.datasets import validate_dataset
from pipeline.envs import register_env

ENV_NAME = "pendulum_from_bottom"
PENDULUM_ID = "Pendulum-v1"
BOTTOM_STATE = (math.pi, 0.0)  # (theta, theta_dot)
BOTTOM_OBSERVATION = (-1.0, 0.0, 0.0)  # (cos theta, sin theta, theta_dot)


class _StartAtBottom(gymnasium.Wrapper):
    """Resets the wrapped pendulum, then puts it at the bottom, at rest."""

    def reset(self, *, seed=None, options=None):
        _, info = super().reset(seed=seed, options=options)
        pendulum = cast(PendulumEnv, self.unwrapped)
        pendulum.state = np.array(BOTTOM_STATE)
        return pendulum._get_obs(), info


@register_env(ENV_NAME)
def make_pendulum_from_bottom(device: str = "cpu", max_episode_steps: int = 500) -> GymWrapper:
    """The TorchRL env of the bottom-start pendulum (wrapped by ``make_env``)."""
    env = gymnasium.make(PENDULUM_ID, max_episode_steps=max_episode_steps)
    return GymWrapper(_StartAtBottom(env), device=device)


def pendulum_uniform_grid(
    n_theta: int, n_theta_dot: int, torques: Sequence[float] = (-2.0, 2.0)
) -> TensorDict:
    """The uniform-grid Pendulum dataset of the thesis (section 5.3.4, Table B.2).

    Every (theta, theta_dot, u) of the product grid is one transition of Gymnasium's
    ``Pendulum-v1``, computed by setting the env's internal state to (theta, theta_dot) and
    stepping it once with torque u. Following Table B.2, theta takes ``n_theta`` linearly
    spaced values in [-pi, pi] and theta_dot ``n_theta_dot`` in [-8, 8], both ends included
    (``np.linspace``, the reading under which #u = 2 torques in [-2, 2] are {-2, 2}); -pi and pi
    are the same angle, so the bottom state appears twice per theta_dot. The thesis uses
    15 x 15 x 2 = 450 transitions for its swing-up result and 10..40 values per state
    dimension in Table B.2.

    Rows run over theta slowest, then theta_dot, then the torques (in the order given).
    Observations are Gymnasium's (cos theta, sin theta, theta_dot) in float32, the reward is the
    env's, ``terminated`` is False, and every transition is an episode of its own (ids 0 .. n-1)
    with ``done`` True (truncated after one step: the rows are not consecutive steps).

    Raises:
        ValueError: if ``n_theta`` or ``n_theta_dot`` is below 2 or ``torques`` is empty.
    """
    if n_theta < 2 or n_theta_dot < 2:
        raise ValueError(
            f"the grid needs at least 2 values per state dimension (got n_theta={n_theta}, "
            f"n_theta_dot={n_theta_dot})"
        )
    if len(torques) == 0:
        raise ValueError("torques is empty; give at least one torque (the thesis uses (-2, 2))")
    thetas = np.linspace(-math.pi, math.pi, n_theta)  # [n_theta]
    theta_dots = np.linspace(-8.0, 8.0, n_theta_dot)  # [n_theta_dot]
    grid = np.array(
        [(th, thd, u) for th in thetas for thd in theta_dots for u in torques], dtype=np.float64
    )  # [n, 3]
    env = _pendulum()
    rows = [_pendulum_step(env, state=row[:2], torque=row[2]) for row in grid]
    n = len(grid)
    return _pendulum_dataset(rows, episode=torch.arange(n), done=torch.ones(n, 1, dtype=torch.bool))


def pendulum_random_agent(
    num_samples: int,
    *,
    seed: int,
    episode_length: int = 500,
    means: Sequence[float] = (-2.0, 2.0),
    std: float = 1.0,
) -> TensorDict:
    """The random-agent Pendulum dataset of the thesis (section 5.3.4 "Online Setting").

    The thesis says only that "the trajectories are generated starting from the up-right
    position and applying a policy composed of a mixture of two Gaussians" (section 5.3.4),
    with dataset sizes of 10^2 to 10^4 transitions (Table B.4). The rest are choices: the
    mixture weighs its components equally, with means ``means`` = (-2, 2) (the torque limits)
    and standard deviation ``std`` = 1 by default; each episode starts at rest upright (theta =
    0, theta_dot = 0) and lasts ``episode_length`` = 500 steps (the evaluation horizon of the
    thesis). Each torque is drawn independently per step and clipped to Gymnasium's [-2, 2];
    the dataset records the clipped torque, the one applied.

    Episodes follow one another until ``num_samples`` transitions are collected, so the last one
    may be shorter. ``terminated`` is False (the pendulum never terminates); ``done`` is True
    on the last step of each episode. The same ``seed`` gives the same dataset.

    Raises:
        ValueError: if ``num_samples`` or ``episode_length`` is below 1, ``means`` does not hold
            two values, or ``std`` is negative.
    """
    if num_samples < 1 or episode_length < 1:
        raise ValueError(
            f"num_samples and episode_length must be at least 1 (got {num_samples}, "
            f"{episode_length})"
        )
    if len(means) != 2:
        raise ValueError(f"means must hold the two mixture means, got {list(means)}")
    if std < 0:
        raise ValueError(f"std must be non-negative, got {std}")
    rng = np.random.default_rng(seed)
    component = rng.integers(0, 2, size=num_samples)  # [n]
    torques = rng.normal(np.asarray(means, dtype=np.float64)[component], std)  # [n]
    env = _pendulum()
    rows = []
    for step, torque in enumerate(torques):
        state = np.zeros(2) if step % episode_length == 0 else env.state
        rows.append(_pendulum_step(env, state=state, torque=torque))
    steps = torch.arange(num_samples)  # [n]
    done = ((steps + 1) % episode_length == 0) | (steps == num_samples - 1)  # [n]
    return _pendulum_dataset(rows, episode=steps // episode_length, done=done.unsqueeze(-1))


def _pendulum() -> PendulumEnv:
    """Gymnasium's Pendulum-v1 without wrappers (no time limit, no order checks), reset once."""
    env = cast(PendulumEnv, gymnasium.make(PENDULUM_ID).unwrapped)
    env.reset(seed=0)  # the dynamics are deterministic; reset only initialises the env
    return env


def _pendulum_observation(state: np.ndarray) -> np.ndarray:
    """Gymnasium's Pendulum observation (cos theta, sin theta, theta_dot), float32 [3]."""
    theta, theta_dot = state
    return np.array([np.cos(theta), np.sin(theta), theta_dot], dtype=np.float32)


def _pendulum_step(
    env: PendulumEnv, *, state: np.ndarray, torque: float
) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Set ``env``'s state, step it with ``torque``: (observation, applied torque, next, reward)."""
    env.state = np.array(state, dtype=np.float64)  # [2] (theta, theta_dot)
    observation = _pendulum_observation(env.state)
    applied = float(np.clip(torque, -env.max_torque, env.max_torque))
    next_observation, reward, terminated, _, _ = env.step(np.array([torque]))
    if terminated:
        raise RuntimeError(f"{PENDULUM_ID} terminated, which this generator does not expect")
    return observation, applied, next_observation, float(reward)


def _pendulum_dataset(
    rows: list[tuple[np.ndarray, float, np.ndarray, float]],
    *,
    episode: torch.Tensor,
    done: torch.Tensor,
) -> TensorDict:
    """A validated dataset of Pendulum transitions (``episode`` [n], ``done`` [n, 1])."""
    observations, torques, next_observations, rewards = zip(*rows, strict=True)
    n = len(rows)
    return validate_dataset(
        TensorDict(
            {
                "observation": torch.from_numpy(np.stack(observations)),  # [n, 3]
                "action": torch.tensor(torques, dtype=torch.float32).unsqueeze(-1),  # [n, 1]
                "episode": episode,
                "next": {
                    "observation": torch.from_numpy(np.stack(next_observations)),  # [n, 3]
                    "reward": torch.tensor(rewards, dtype=torch.float32).unsqueeze(-1),  # [n, 1]
                    "terminated": torch.zeros(n, 1, dtype=torch.bool),
                    "done": done,
                },
            },
            batch_size=[n],
        )
    )

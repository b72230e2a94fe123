"""The swing-up evaluation of the thesis (section 5.3.4): Pendulum-v1 started at the bottom.

``make_env("pendulum_from_bottom")`` is Gymnasium's ``Pendulum-v1`` whose every episode starts
hanging still (theta = pi, theta_dot = 0) and lasts ``max_episode_steps`` (500 by default, the
thesis's evaluation horizon) instead of the usual random start and 200 steps.
"""

from __future__ import annotations

import math

import gymnasium
import numpy as np
from torchrl.envs import GymWrapper

from pipeline.envs import register_env

ENV_NAME = "pendulum_from_bottom"
BOTTOM_STATE = (math.pi, 0.0)  # (theta, theta_dot)
BOTTOM_OBSERVATION = (-1.0, 0.0, 0.0)  # (cos theta, sin theta, theta_dot)


class _StartAtBottom(gymnasium.Wrapper):
    """Resets the wrapped pendulum, then puts it at the bottom, at rest."""

    def reset(self, *, seed=None, options=None):
        _, info = super().reset(seed=seed, options=options)
        self.unwrapped.state = np.array(BOTTOM_STATE)
        return self.unwrapped._get_obs(), info


@register_env(ENV_NAME)
def make_pendulum_from_bottom(device: str = "cpu", max_episode_steps: int = 500) -> GymWrapper:
    """The TorchRL env of the bottom-start pendulum (wrapped by ``make_env``)."""
    env = gymnasium.make("Pendulum-v1", max_episode_steps=max_episode_steps)
    return GymWrapper(_StartAtBottom(env), device=device)

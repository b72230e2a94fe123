"""The Acrobot of thesis appendix D.6: a 4-D state and two actions.

Appendix D.6 describes its networks as taking "4-dimensional" input, "the dimension of the state
space", and giving "2 dimensions, corresponding to the two possible actions". Gymnasium's
``Acrobot-v1`` observes 6 numbers (cosine and sine of both joint angles, both angular
velocities) and has 3 actions (torque -1, 0, +1). ``make_env(ENV_NAME)`` is that Acrobot seen
as the appendix describes it: the observation is the state ``(theta1, theta2, theta1_dot,
theta2_dot)`` (the angles in [-pi, pi], read back from their cosines and sines) and the two
actions are the torques -1 and +1. Dynamics, reward (-1 per step until the tip swings above the
bar) and the 500-step limit are Gymnasium's.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from torchrl.envs import GymWrapper

from pipeline.envs import register_env

ENV_NAME = "acrobot_two_torques"
GYM_ID = "Acrobot-v1"
TORQUE_ACTIONS = (0, 2)  # Gymnasium's action indices of the torques -1 and +1


class AcrobotStateTwoTorques(gymnasium.Wrapper):
    """Gymnasium's Acrobot with the observation ``(theta1, theta2, theta1_dot, theta2_dot)`` and
    the actions 0 (torque -1) and 1 (torque +1)."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        high = np.array([np.pi, np.pi, AcrobotEnv.MAX_VEL_1, AcrobotEnv.MAX_VEL_2],
                        dtype=np.float32)
        self.observation_space = gymnasium.spaces.Box(-high, high, dtype=np.float32)
        self.action_space = gymnasium.spaces.Discrete(len(TORQUE_ACTIONS))

    @staticmethod
    def state(observation: np.ndarray) -> np.ndarray:
        """``[4]`` float32 state from Gymnasium's ``[6]`` (cos1, sin1, cos2, sin2, dth1, dth2)."""
        cos1, sin1, cos2, sin2, velocity1, velocity2 = observation
        return np.array([np.arctan2(sin1, cos1), np.arctan2(sin2, cos2), velocity1, velocity2],
                        dtype=np.float32)

    def reset(self, **kwargs):
        observation, info = self.env.reset(**kwargs)
        return self.state(observation), info

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(
            TORQUE_ACTIONS[int(action)])
        return self.state(observation), reward, terminated, truncated, info


@register_env(ENV_NAME)
def make_acrobot_two_torques(device: str = "cpu", frame_skip: int = 1) -> GymWrapper:
    """The TorchRL env of the appendix-D.6 Acrobot (wrapped by ``make_env``)."""
    return GymWrapper(AcrobotStateTwoTorques(gymnasium.make(GYM_ID)), device=device,
                      frame_skip=frame_skip)

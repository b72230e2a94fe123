"""pipeline/acrobot.py: Gymnasium's Acrobot seen with the 4-D state and two torques of app. D.6."""

from typing import Any

import gymnasium
import numpy as np
import torch
from torchrl.envs.utils import check_env_specs

from pipeline.acrobot import ENV_NAME, GYM_ID, AcrobotStateTwoTorques
from pipeline.envs import make_env


def test_specs_state_and_two_actions():
    env = make_env(ENV_NAME, seed=0)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (4,)
    assert env.action_spec.shape == (2,)  # one-hot over the torques -1 and +1


def test_observation_is_the_state_and_actions_are_the_outer_torques():
    wrapped = AcrobotStateTwoTorques(gymnasium.make(GYM_ID))
    plain = gymnasium.make(GYM_ID)
    plain_acrobot: Any = plain.unwrapped  # its state
    observation, _ = wrapped.reset(seed=3)
    plain.reset(seed=3)
    np.testing.assert_allclose(observation, plain_acrobot.state, atol=1e-6)
    for action in [0, 1, 1, 0, 1, 1, 1, 0]:
        observation, reward, terminated, truncated, _ = wrapped.step(action)
        _, plain_reward, plain_terminated, _, _ = plain.step(2 * action)  # torque -1 or +1
        # the state's angles are wrapped to [-pi, pi] as the observation's are
        np.testing.assert_allclose(observation, plain_acrobot.state, atol=1e-5)
        assert (reward, terminated) == (plain_reward, plain_terminated)
    assert wrapped.observation_space.contains(observation)


def test_the_angles_come_back_from_their_cosines_and_sines():
    angles = np.array([0.3, -2.9])
    observation = np.array([*np.cos(angles[:1]), *np.sin(angles[:1]), *np.cos(angles[1:]),
                            *np.sin(angles[1:]), 1.5, -7.0])
    state = AcrobotStateTwoTorques.state(observation)
    np.testing.assert_allclose(state, [0.3, -2.9, 1.5, -7.0], rtol=1e-6)
    assert state.dtype == np.float32


def test_a_rollout_ends_at_gymnasiums_500_step_limit():
    env = make_env(ENV_NAME, seed=0)
    rollout = env.rollout(600, break_when_any_done=True)
    assert rollout.shape[0] <= 500 and bool(rollout["next", "done"][-1])
    reward = rollout["next", "reward"].squeeze(-1)  # -1 per step, 0 on reaching the goal
    terminated = bool(rollout["next", "terminated"][-1])
    assert torch.all(reward[:-1] == -1) and reward[-1] == (0.0 if terminated else -1.0)
    assert terminated or rollout.shape[0] == 500

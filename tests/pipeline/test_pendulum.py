import math

import gymnasium
import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from pipeline.envs import make_env
from pipeline.pendulum import BOTTOM_OBSERVATION, ENV_NAME


def test_specs_and_episode_length():
    env = make_env(ENV_NAME, seed=0)
    check_env_specs(env)
    rollout = env.rollout(1000)
    assert rollout.shape == (500,)
    assert bool(rollout[-1]["next", "truncated"]) and not bool(rollout[:-1]["next", "done"].any())


def test_every_episode_starts_at_the_bottom_at_rest():
    env = make_env(ENV_NAME, max_episode_steps=3)
    for seed in (0, 1):
        env.set_seed(seed)
        first = env.rollout(10, break_when_any_done=False)
        starts = first["observation"][first["step_count"].squeeze(-1) == 0]
        assert len(starts) >= 3
        torch.testing.assert_close(starts, torch.tensor([BOTTOM_OBSERVATION] * len(starts)),
                                   rtol=0, atol=1e-6)  # sin(pi) is 1.2e-16


def test_rewards_are_gymnasiums_from_the_bottom():
    torque = 1.5
    policy = TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 1), torque),
                              ["observation"], ["action"])
    rollout = make_env(ENV_NAME, max_episode_steps=20).rollout(20, policy)
    reference = gymnasium.make("Pendulum-v1").unwrapped
    reference.reset(seed=0)
    reference.state = np.array([math.pi, 0.0])
    expected = [reference.step(np.array([torque]))[1] for _ in range(20)]
    torch.testing.assert_close(rollout["next", "reward"].squeeze(-1),
                               torch.tensor(expected, dtype=torch.float32))

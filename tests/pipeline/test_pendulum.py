import math
from typing import Any

import gymnasium
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from pipeline.envs import make_env
from pipeline.pendulum import (
    BOTTOM_OBSERVATION,
    ENV_NAME,
    pendulum_random_agent,
    pendulum_uniform_grid,
)

# Gymnasium's Pendulum-v1 constants (gymnasium/envs/classic_control/pendulum.py)
G, M, L, DT, MAX_SPEED = 10.0, 1.0, 1.0, 0.05, 8.0


def angle_normalize(theta: np.ndarray | float) -> np.ndarray | float:
    return ((theta + np.pi) % (2 * np.pi)) - np.pi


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
    reference: Any = gymnasium.make("Pendulum-v1").unwrapped  # has a settable state
    reference.reset(seed=0)
    reference.state = np.array([math.pi, 0.0])
    expected = [reference.step(np.array([torque]))[1] for _ in range(20)]
    torch.testing.assert_close(rollout["next", "reward"].squeeze(-1),
                               torch.tensor(expected, dtype=torch.float32))


# --------------------------------------------------------------------------- datasets


@pytest.fixture(scope="module")
def grid() -> TensorDict:
    return pendulum_uniform_grid(15, 15)


def test_uniform_grid_has_the_table_b2_grid(grid: TensorDict) -> None:
    assert grid.batch_size == (450,)
    thetas = np.linspace(-np.pi, np.pi, 15)
    theta_dots = np.linspace(-8.0, 8.0, 15)
    th, thd, u = (
        a.reshape(-1) for a in np.meshgrid(thetas, theta_dots, [-2.0, 2.0], indexing="ij")
    )
    expected = np.stack([np.cos(th), np.sin(th), thd], axis=-1).astype(np.float32)  # [450, 3]
    np.testing.assert_array_equal(grid["observation"].numpy(), expected)
    np.testing.assert_array_equal(grid["action"].squeeze(-1).numpy(), u.astype(np.float32))
    assert grid["observation"][0].tolist() == pytest.approx([-1.0, 0.0, -8.0], abs=1e-7)
    assert grid["observation"][-1].tolist() == pytest.approx([-1.0, 0.0, 8.0], abs=1e-7)
    assert grid["episode"].tolist() == list(range(450))
    assert grid["next", "done"].all() and not grid["next", "terminated"].any()


@pytest.mark.parametrize("row", [0, 17, 100, 224, 225, 301, 449])
def test_uniform_grid_follows_the_pendulum_dynamics(grid: TensorDict, row: int) -> None:
    cos, sin, theta_dot = grid["observation"][row].double().tolist()
    theta = math.atan2(sin, cos)
    u = grid["action"][row, 0].item()
    new_theta_dot = theta_dot + (3 * G / (2 * L) * math.sin(theta) + 3.0 / (M * L**2) * u) * DT
    new_theta_dot = min(max(new_theta_dot, -MAX_SPEED), MAX_SPEED)
    new_theta = theta + new_theta_dot * DT
    expected = [math.cos(new_theta), math.sin(new_theta), new_theta_dot]
    assert grid["next", "observation"][row].tolist() == pytest.approx(expected, abs=1e-5)
    cost = angle_normalize(theta) ** 2 + 0.1 * theta_dot**2 + 0.001 * u**2
    assert grid["next", "reward"][row, 0].item() == pytest.approx(-cost, rel=1e-5)


def test_uniform_grid_speed_is_clipped(grid: TensorDict) -> None:
    # theta_dot = 8 and u = 2 at theta = pi/2-ish: the new speed would exceed 8
    fast = (grid["observation"][:, 2] == 8.0) & (grid["action"][:, 0] == 2.0)
    fast &= grid["observation"][:, 1] > 0.5
    assert fast.any()
    assert (grid["next", "observation"][fast, 2] == 8.0).all()


def test_uniform_grid_rewards_match_gymnasium_everywhere(grid: TensorDict) -> None:
    cos, sin, theta_dot = grid["observation"].double().unbind(-1)
    theta = np.arctan2(sin.numpy(), cos.numpy())
    u = grid["action"][:, 0].double().numpy()
    cost = angle_normalize(theta) ** 2 + 0.1 * theta_dot.numpy() ** 2 + 0.001 * u**2
    np.testing.assert_allclose(grid["next", "reward"][:, 0].numpy(), -cost, rtol=1e-5, atol=1e-5)


def test_uniform_grid_sizes_and_errors() -> None:
    assert pendulum_uniform_grid(10, 10).batch_size == (200,)
    assert pendulum_uniform_grid(3, 4, torques=(-2.0, 0.0, 2.0)).batch_size == (36,)
    with pytest.raises(ValueError, match="at least 2 values"):
        pendulum_uniform_grid(1, 10)
    with pytest.raises(ValueError, match="torques is empty"):
        pendulum_uniform_grid(3, 3, torques=())


def test_random_agent_episodes_start_upright_and_chain() -> None:
    td = pendulum_random_agent(20, seed=3, episode_length=7)
    assert td.batch_size == (20,)
    assert td["episode"].tolist() == [0] * 7 + [1] * 7 + [2] * 6
    assert td["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist() == [6, 13, 19]
    assert not td["next", "terminated"].any()
    for start in (0, 7, 14):
        assert td["observation"][start].tolist() == [1.0, 0.0, 0.0]  # upright, at rest
    within = td["episode"][1:] == td["episode"][:-1]  # [19]: row i+1 continues row i
    assert torch.equal(td["next", "observation"][:-1][within], td["observation"][1:][within])
    assert td["action"].abs().max() <= 2.0


def test_random_agent_is_seeded_and_bimodal() -> None:
    a = pendulum_random_agent(1000, seed=0)
    assert (a == pendulum_random_agent(1000, seed=0)).all()
    assert not torch.equal(a["action"], pendulum_random_agent(1000, seed=1)["action"])
    assert a["episode"].tolist() == [0] * 500 + [1] * 500
    action = a["action"].squeeze(-1)
    assert 0.4 < (action > 0).float().mean() < 0.6  # two modes at -2 and 2 ...
    assert action.abs().mean() > 1.3  # ... far from zero


def test_random_agent_errors() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        pendulum_random_agent(0, seed=0)
    with pytest.raises(ValueError, match="two mixture means"):
        pendulum_random_agent(10, seed=0, means=(0.0,))

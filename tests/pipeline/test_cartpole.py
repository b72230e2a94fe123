import math

import pytest
import torch

from pipeline.cartpole import ENV_NAME, cartpole_random_agent, pole_angle, reset_observations
from pipeline.envs import make_env
from pipeline.evaluation import evaluate_policy


def test_random_agent_episodes_end_when_the_pole_leaves_the_band():
    data = cartpole_random_agent(400, seed=0, max_angle_deg=3.0)
    assert data.batch_size == (400,)
    assert data["observation"].shape == (400, 5) and data["action"].shape == (400, 1)
    assert bool((data["action"].abs() <= 1).all())
    angles = torch.atan2(data["observation"][:, 2], data["observation"][:, 1])
    next_angles = torch.atan2(data["next", "observation"][:, 2], data["next", "observation"][:, 1])
    # every state is inside the band; a transition that leaves it is terminal, and only those
    assert bool((angles.abs() <= math.radians(3.0)).all())
    fell = data["next", "terminated"].squeeze(-1)
    assert torch.equal(fell, next_angles.abs() > math.radians(3.0))
    # episodes are consecutive steps: each ends at its only done row (the last may be cut short)
    done = data["next", "done"].squeeze(-1)
    assert bool(done[-1]) and torch.equal(done | ~fell, torch.ones(400, dtype=torch.bool))
    last_rows = torch.nonzero(done).squeeze(-1)
    assert last_rows.numel() == int(data["episode"].max()) + 1
    within = data["episode"][1:] == data["episode"][:-1]
    assert torch.equal(data["observation"][1:][within], data["next", "observation"][:-1][within])


def test_random_agent_is_reproducible_and_refuses_bad_arguments():
    first = cartpole_random_agent(50, seed=3)
    assert torch.equal(first["observation"], cartpole_random_agent(50, seed=3)["observation"])
    assert not torch.equal(first["observation"], cartpole_random_agent(50, seed=4)["observation"])
    with pytest.raises(ValueError, match="num_samples must be >= 2"):
        cartpole_random_agent(1, seed=0)
    with pytest.raises(ValueError, match="max_angle_deg must be > 0"):
        cartpole_random_agent(10, seed=0, max_angle_deg=0.0)
    with pytest.raises(ValueError, match=r"cart_range must be in \[0, 1.8\)"):
        cartpole_random_agent(10, seed=0, cart_range=2.0)


def test_cart_range_spreads_the_episode_starts():
    default = cartpole_random_agent(1000, seed=0)
    wide = cartpole_random_agent(1000, seed=0, cart_range=0.5)
    starts = wide["observation"][torch.cat([torch.tensor([True]),
                                            wide["episode"][1:] != wide["episode"][:-1]])]
    assert bool((starts[:, 0].abs() <= 0.5).all()) and starts[:, 0].abs().max() > 0.3
    # placed at rest with the pole exactly upright: (cos, sin, velocities) = (1, 0, 0, 0)
    at_rest = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(len(starts), 4)
    assert torch.equal(starts[:, 1:], at_rest)
    assert default["observation"][:, 0].abs().max() < 0.3
    # the reward's centred term falls with the cart's distance: the wide data see it
    assert wide["next", "reward"].min() < default["next", "reward"].min()


def test_observations_are_laid_out_as_the_evaluation_env_lays_them_out():
    observation = make_env(ENV_NAME).reset()["observation"]  # near upright
    assert observation.shape == (5,)
    assert observation[1].item() == pytest.approx(1.0, abs=1e-3)  # cos of the pole angle
    assert abs(pole_angle(observation.numpy())) < math.radians(3.0)


def test_reset_observations_are_the_tasks_near_upright_starts():
    states = reset_observations(50, seed=0)
    assert states.shape == (50, 5)
    angles = torch.atan2(states[:, 2], states[:, 1])
    # dm_control's balance reset: cart in U(-0.1, 0.1), pole in U(-0.034, 0.034) rad
    assert bool((states[:, 0].abs() <= 0.1).all()) and bool((angles.abs() <= 0.034).all())
    assert torch.equal(states, reset_observations(50, seed=0))
    assert not torch.equal(states, reset_observations(50, seed=1))


def evaluation_starts(seed: int) -> torch.Tensor:
    """``[5, 5]`` the states ``evaluate_policy`` starts its 5 episodes from."""
    seen = []

    def record_and_push(td):
        seen.append(td["observation"].clone())
        return td.set("action", torch.ones(1))

    evaluate_policy(make_env(ENV_NAME), record_and_push, episodes=5, max_steps=1, seed=seed)
    return torch.stack(seen)  # one step per episode


def test_mu_0_never_holds_the_states_the_evaluation_starts_from():
    mu_0 = reset_observations(15, seed=0)
    assert torch.cdist(evaluation_starts(0), mu_0).min() > 1e-4  # [5, 15] distances


def test_the_data_never_start_an_episode_where_the_evaluation_does():
    data = cartpole_random_agent(3000, seed=0)  # dm_control's own resets
    first = torch.cat([torch.tensor([True]), data["episode"][1:] != data["episode"][:-1]])
    assert torch.cdist(evaluation_starts(0), data["observation"][first]).min() > 1e-4

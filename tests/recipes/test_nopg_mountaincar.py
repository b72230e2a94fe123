import torch

from pipeline.datasets import mountaincar_human_demos
from recipes.nopg_mountaincar import (
    NOPGMountainCarConfig,
    chosen_demonstrations,
    demonstration_returns,
    reset_states,
)


def test_each_seed_draws_distinct_demonstrations_reproducibly():
    pairs = [chosen_demonstrations(NOPGMountainCarConfig(seed=seed)) for seed in range(10)]
    assert all(len(set(pair)) == 2 and set(pair) <= set(range(10)) for pair in pairs)
    assert pairs == [chosen_demonstrations(NOPGMountainCarConfig(seed=s)) for s in range(10)]
    assert len({tuple(pair) for pair in pairs}) > 5
    assert chosen_demonstrations(NOPGMountainCarConfig(demonstrations=10)) == list(range(10))


def test_initial_states_follow_the_reset_distribution():
    states = reset_states(200, seed=0)
    assert states.shape == (200, 2)
    assert bool(((states[:, 0] >= -0.6) & (states[:, 0] <= -0.4)).all())
    assert bool((states[:, 1] == 0).all())
    assert torch.equal(states, reset_states(200, seed=0))


def test_demonstration_returns_match_the_shipped_readme():
    returns = demonstration_returns(mountaincar_human_demos())
    values = torch.tensor(list(returns.values()))
    assert sorted(returns) == list(range(10))
    assert round(values.mean().item(), 1) == 82.4 and round(values.max().item(), 1) == 90.9

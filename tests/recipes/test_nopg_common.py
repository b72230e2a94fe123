"""recipes/_nopg.py: every NOPG recipe refuses impossible values of the fields they share."""

import pytest

from pipeline.config import ConfigError
from recipes.nopg_cartpole import NOPGCartPoleConfig
from recipes.nopg_mountaincar import NOPGMountainCarConfig
from recipes.nopg_pendulum import NOPGPendulumConfig

CONFIGS = {NOPGPendulumConfig: 3, NOPGCartPoleConfig: 5, NOPGMountainCarConfig: 2}


@pytest.mark.parametrize("config", list(CONFIGS), ids=lambda c: c.__name__)
@pytest.mark.parametrize("overrides, message", [
    (dict(gamma=1.0), r"gamma must be in \(0, 1\), got 1.0"),
    (dict(gamma=0.0), r"gamma must be in \(0, 1\), got 0.0"),
    (dict(updates=0), "updates must be >= 1, got 0"),
    (dict(hidden=0), "hidden must be >= 1, got 0"),
    (dict(policy_samples=0), "policy_samples must be >= 1, got 0"),
    (dict(updates=30, eval_every=20), r"updates \(30\) must be a multiple of eval_every \(20\)"),
    (dict(lr=0.0), "lr must be > 0, got 0.0"),
    (dict(action_factor=-1.0), "action_factor must be > 0, got -1.0"),
])
def test_shared_fields_with_impossible_values_are_refused(config, overrides, message):
    with pytest.raises(ConfigError, match=message):
        config(**overrides)


@pytest.mark.parametrize("config, dims", list(CONFIGS.items()), ids=lambda c: str(c))
def test_state_factor_needs_one_positive_factor_per_state_dimension(config, dims):
    config(state_factor=(2.0,) * dims)  # accepted
    with pytest.raises(ConfigError, match=f"state_factor needs {dims} positive factors"):
        config(state_factor=(1.0,) * (dims + 1))
    with pytest.raises(ConfigError, match=f"state_factor needs {dims} positive factors"):
        config(state_factor=(0.0,) * dims)


@pytest.mark.parametrize("config", [NOPGCartPoleConfig, NOPGMountainCarConfig],
                         ids=lambda c: c.__name__)
def test_recipe_specific_counts_are_checked_too(config):
    with pytest.raises(ConfigError, match="initial_states must be >= 1, got 0"):
        config(initial_states=0)
    with pytest.raises(ConfigError, match="eval_episodes must be >= 1, got 0"):
        config(eval_episodes=0)

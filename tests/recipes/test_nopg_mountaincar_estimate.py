import math

import pandas as pd
import pytest
import torch
from tensordict.nn import TensorDictModule

from pipeline.config import ConfigError
from pipeline.mountaincar import EPISODE_STEPS
from recipes import nopg_mountaincar_estimate as check
from recipes.nopg_mountaincar import (
    NOPGMountainCarConfig,
    seed_demonstrations,
    with_training_reward,
)
from recipes.nopg_mountaincar_estimate import (
    NOPGEstimateConfig,
    PumpingController,
    discounted_steps,
    equivalent_steps,
)


def run_check(tmp_path, *args):
    return check.main(["--preset", "smoke", "--no-progress", "--out", str(tmp_path / "run"),
                       *args])


def test_pumping_controller_pushes_along_the_velocity_and_left_from_rest():
    observation = torch.tensor([[-0.5, 0.0], [-0.5, 0.01], [0.2, -0.02]])  # [3, 2]
    action = PumpingController(30.0)(observation)  # [3, 1]
    expected = torch.tensor([[-1.0], [math.tanh(0.3)], [math.tanh(-0.6)]])
    assert action.shape == (3, 1)
    assert torch.allclose(action, expected, atol=1e-6)


def test_table_scores_every_policy_at_every_setting_against_nopgs_own_run(tmp_path):
    table = run_check(tmp_path, "--gains", "30", "1000", "--state-factors", "1", "2")
    assert sorted(table.policy.unique()) == ["nopg", "pump_g1000", "pump_g30"]
    assert len(table) == 3 * 2  # policies x (state factor, action factor) settings
    assert table.return_estimate.map(math.isfinite).all()
    nopg = table[table.policy == "nopg"]
    assert (nopg.estimate_minus_nopg == 0).all() and not nopg.rated_above_nopg.any()
    assert not nopg.better_in_env.any() and not nopg.better_discounted_in_env.any()
    reference = nopg.env_discounted_return.iloc[0]
    assert (table.better_discounted_in_env == (table.env_discounted_return > reference)).all()
    # the environment returns come from the NOPG run's own evaluation episodes
    run_metrics = pd.read_csv(tmp_path / "run" / "nopg" / "metrics.csv")
    assert nopg.env_return.iloc[0] == pytest.approx(run_metrics["eval/return_mean"].iloc[-1])
    for r in table.itertuples():  # the step counts of the environment and of the model
        assert 1 <= r.env_steps <= EPISODE_STEPS and r.env_discounted_steps <= r.env_steps
        assert r.model_equivalent_steps == pytest.approx(
            equivalent_steps(r.model_discounted_steps, 0.99))
    written = pd.read_csv(tmp_path / "run" / "estimates.csv")
    assert written.shape == table.shape
    metrics = pd.read_csv(tmp_path / "run" / "metrics.csv")
    assert metrics["estimate/pump_g30/state2_action50"].iloc[0] == pytest.approx(
        table.set_index(["policy", "state_factor"]).loc[("pump_g30", 2.0), "return_estimate"])


def test_discounted_steps_and_their_equivalent_episode_length():
    # (1 - 0.5^1) / 0.5 = 1 and (1 - 0.5^3) / 0.5 = 1.75
    assert discounted_steps(torch.tensor([1, 3]), 0.5) == pytest.approx(1.375)
    assert equivalent_steps(1.75, 0.5) == pytest.approx(3.0)
    assert equivalent_steps(2.0, 0.5) == math.inf  # 1 / (1 - gamma): never terminates


def test_model_steps_are_minus_the_estimate_of_a_reward_of_minus_one_per_step():
    base = NOPGMountainCarConfig(seed=1, initial_states=3, action_cost=0.0)
    data = with_training_reward(seed_demonstrations(base), "time")
    policy = TensorDictModule(PumpingController(30.0), ["observation"], ["action"])
    return_estimate, model_steps = check.estimate(base, policy, data, 1.0, 50.0)
    assert 1.0 < model_steps < 100.0  # 1 / (1 - 0.99): the chain reaches the goal
    assert return_estimate == pytest.approx(-model_steps, rel=1e-9)


def test_nopg_is_trained_on_gymnasiums_reward_from_a_random_start_without_action_cost():
    nopg = check.nopg_config(NOPGEstimateConfig(seed=2), "default")
    assert (nopg.training_reward, nopg.clone_steps, nopg.action_cost) == ("environment", 0, 0.0)
    assert nopg.seed == 2


def test_same_seed_gives_the_same_table(tmp_path):
    a = run_check(tmp_path / "a", "--seed", "3")
    b = run_check(tmp_path / "b", "--seed", "3")
    pd.testing.assert_frame_equal(a, b)


def test_bad_config_and_resume_are_refused(tmp_path, capsys):
    with pytest.raises(ConfigError, match="gains needs at least one value"):
        NOPGEstimateConfig(gains=())
    with pytest.raises(ConfigError, match="action_factors needs at least one value"):
        NOPGEstimateConfig(action_factors=(50.0, -1.0))
    with pytest.raises(SystemExit) as exit_info:  # no checkpoint, so no --resume
        run_check(tmp_path, "--resume")
    assert exit_info.value.code == 2
    assert "unrecognized arguments: --resume" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()

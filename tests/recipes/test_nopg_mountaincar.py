import math

import pytest
import torch

from modules.policies import TanhPolicy, nopg_actor
from pipeline import offline
from pipeline.config import parse_cli
from pipeline.datasets import mountaincar_human_demos
from recipes import nopg_mountaincar
from recipes.nopg_mountaincar import (
    clone_demonstrations,
    demonstration_lengths,
    demonstration_returns,
    reset_states,
    with_training_reward,
)
from tests.recipes.resume_check import assert_crash_and_resume_match, assert_same_metrics

SMOKE = ["--preset", "smoke", "--no-progress"]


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
    assert values.max().item() == pytest.approx(nopg_mountaincar.DEMONSTRATOR_BEST, abs=0.05)


def test_demonstration_lengths_match_the_shipped_readme():
    lengths = demonstration_lengths(mountaincar_human_demos())
    values = torch.tensor(list(lengths.values()), dtype=torch.float64)
    assert sorted(lengths) == list(range(10))
    assert (values.min().item(), values.max().item()) == (208, 499)
    assert values.min().item() == nopg_mountaincar.DEMONSTRATOR_FEWEST_STEPS
    assert round(values.mean().item(), 1) == nopg_mountaincar.DEMONSTRATOR_MEAN_STEPS
    assert lengths[4] == 301  # the demonstration of results/nopg_mountaincar_seed3_phase_space


def test_time_reward_is_minus_one_per_step_and_leaves_the_demonstrations_alone():
    demos = mountaincar_human_demos([3, 4])
    rewards = demos["next", "reward"].clone()
    timed = with_training_reward(demos, "time")
    assert torch.equal(timed["next", "reward"], -torch.ones_like(rewards))
    assert torch.equal(demos["next", "reward"], rewards)
    assert torch.equal(timed["observation"], demos["observation"])
    assert with_training_reward(demos, "environment") is demos


def test_goal_reward_is_gymnasiums_without_the_demonstrators_action_cost():
    demos = mountaincar_human_demos([3, 4])
    goal = with_training_reward(demos, "goal")["next", "reward"]
    # Gymnasium's reward is 100 at the goal less 0.1 a^2: adding the cost back leaves the 100
    torch.testing.assert_close(goal, demos["next", "reward"] + 0.1 * demos["action"].pow(2))
    assert goal.sum().item() == 200.0 and set(goal.unique().tolist()) == {0.0, 100.0}


@pytest.mark.parametrize("value", ["-0.1", "inf"])
def test_bad_action_costs_are_refused(value, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        nopg_mountaincar.main([*SMOKE, "--action-cost", value, "--out", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    assert f"action_cost must be finite and >= 0, got {float(value)}" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_action_cost_reaches_the_loss():
    run = parse_cli(nopg_mountaincar.NOPGMountainCarConfig, nopg_mountaincar.PRESETS,
                    ["--action-cost", "0.03"])
    actor, _ = nopg_actor(2, 1, hidden=4, max_action=1.0, stochastic=False)
    assert nopg_mountaincar.make_loss(run.config, actor).action_cost == 0.03


def test_same_seed_gives_identical_metrics(tmp_path):
    a = nopg_mountaincar.main([*SMOKE, "--seed", "4", "--out", str(tmp_path / "a")])
    b = nopg_mountaincar.main([*SMOKE, "--seed", "4", "--out", str(tmp_path / "b")])
    assert_same_metrics(a, b)
    # an evaluation episode ends at the goal or after 999 steps
    assert ((a["eval/length_mean"] >= 1) & (a["eval/length_mean"] <= 999)).all()


def test_the_policy_input_is_standardised_by_the_demonstrations_only_when_asked(tmp_path):
    config = nopg_mountaincar.NOPGMountainCarConfig
    argv = [*SMOKE, "--seed", "2", "--updates", "10", "--eval-every", "10"]
    run = parse_cli(config, nopg_mountaincar.PRESETS, [*argv, "--out", str(tmp_path / "raw")])
    _, raw = nopg_mountaincar.train(run.config, run)
    assert isinstance(raw.module, TanhPolicy) and raw.module.observation_loc is None
    run = parse_cli(config, nopg_mountaincar.PRESETS,
                    [*argv, "--normalize-policy-input", "true", "--out", str(tmp_path / "std")])
    _, standardised = nopg_mountaincar.train(run.config, run)
    assert isinstance(standardised.module, TanhPolicy)
    observation = nopg_mountaincar.seed_demonstrations(run.config)["observation"]
    torch.testing.assert_close(standardised.module.observation_loc, observation.mean(0))
    torch.testing.assert_close(standardised.module.observation_scale, observation.std(0))


def _squared_error(policy, demos) -> float:
    """Mean squared error of ``policy``'s actions to the demonstrations' actions."""
    with torch.no_grad():
        predicted = policy(demos.select("observation").clone())["action"]  # [n, 1]
    return ((predicted - demos["action"]) ** 2).mean().item()


def test_cloning_fits_the_demonstrations_actions_better_than_any_constant_action():
    demos = mountaincar_human_demos([0, 9])
    torch.manual_seed(0)
    policy = nopg_actor(2, 1, hidden=50, max_action=1.0, stochastic=False)[0]
    before = [p.detach().clone() for p in policy.parameters()]
    assert math.isnan(clone_demonstrations(policy, demos, steps=0, lr=1e-2))
    assert all(torch.equal(a, b) for a, b in zip(before, policy.parameters(), strict=True))
    squared_error = clone_demonstrations(policy, demos, steps=300, lr=1e-2)
    assert squared_error == pytest.approx(_squared_error(policy, demos),
                                          rel=0.05)  # one Adam step apart
    # the best constant action, the mean, leaves the actions' variance (0.595; measured 0.490:
    # the demonstrators switch between -1, 0 and 1 in nearby states)
    assert squared_error < 0.9 * demos["action"].var(unbiased=False).item()


def test_clone_steps_start_nopg_from_the_cloned_policy(tmp_path):
    argv = [*SMOKE, "--seed", "1", "--updates", "10", "--eval-every", "10"]
    config = nopg_mountaincar.NOPGMountainCarConfig
    run = parse_cli(config, nopg_mountaincar.PRESETS,
                    [*argv, "--clone-steps", "0", "--out", str(tmp_path / "a")])
    _, random_start = nopg_mountaincar.train(run.config, run)
    run = parse_cli(config, nopg_mountaincar.PRESETS,
                    [*argv, "--clone-steps", "50", "--out", str(tmp_path / "b")])
    _, cloned_start = nopg_mountaincar.train(run.config, run)
    demos = nopg_mountaincar.seed_demonstrations(run.config)
    assert _squared_error(cloned_start, demos) < _squared_error(random_start, demos)


def test_default_is_the_cloned_start_with_an_action_cost_and_paper_the_thesis_setting():
    default = parse_cli(nopg_mountaincar.NOPGMountainCarConfig, nopg_mountaincar.PRESETS, [])
    paper = parse_cli(nopg_mountaincar.NOPGMountainCarConfig, nopg_mountaincar.PRESETS,
                      ["--preset", "paper"])
    settings = ("training_reward", "clone_steps", "action_cost")
    assert tuple(getattr(default.config, name) for name in settings) == ("time", 300, 0.01)
    assert tuple(getattr(paper.config, name) for name in settings) == ("time", 0, 0.0)


def test_negative_clone_steps_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        nopg_mountaincar.main([*SMOKE, "--clone-steps", "-1", "--out", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    assert "clone_steps must be >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("backend", ["dense", "sparse"])
def test_resume_after_a_crash_ends_like_an_uninterrupted_run(backend, tmp_path, monkeypatch):
    """The sparse backend warm-starts its solver from the last update; the checkpoint keeps
    that start, or the resumed run's solutions (and so its metrics) drift."""
    argv = [*SMOKE, "--policy", "stochastic", "--updates", "30", "--seed", "1",
            "--backend", backend]
    logged = assert_crash_and_resume_match(nopg_mountaincar, argv, tmp_path, monkeypatch,
                                           kill_at_save=2, saver=offline)
    assert logged == [10, 20]


@pytest.mark.slow(minutes=4)
def test_nopg_d_beats_the_demonstrations_it_learns_from(tmp_path):
    """Seed 0 trains on demonstrations 8 and 9 (returns 81.2 and 87.0 in 421 and 302 steps):
    measured, one thread, by default 93.18 in 252.2 steps on average, above the best of all ten
    demonstrations (90.9). Seed 3 trains on demonstrations 4 and 8 (87.0 and 81.2 in 301 and
    421 steps): without the action cost (-1 per step, cloned start) 89.56 in 109.95 steps, and
    93.2 in 71.7 steps on Gymnasium's reward from a random start."""
    metrics = nopg_mountaincar.main(["--seed", "0", "--out", str(tmp_path / "default"),
                                     "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] >= 90.9
    metrics = nopg_mountaincar.main(["--seed", "3", "--action-cost", "0", "--out",
                                     str(tmp_path / "no_action_cost"), "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] > 87.0
    assert metrics["eval/length_mean"].iloc[-1] < nopg_mountaincar.DEMONSTRATOR_FEWEST_STEPS
    metrics = nopg_mountaincar.main(["--seed", "3", "--preset", "paper", "--training-reward",
                                     "environment", "--out", str(tmp_path / "random_start"),
                                     "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] >= 90.9

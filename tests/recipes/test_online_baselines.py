"""Determinism, resume equivalence, config checks and learning of recipes/online_baselines.py."""

import json
from typing import Literal

import pytest
import torch
from torchrl.collectors import Collector

from pipeline import online
from pipeline.cartpole import ENV_NAME as CARTPOLE_ENV
from pipeline.envs import make_env
from recipes import online_baselines
from tests.recipes.resume_check import (
    assert_crash_and_resume_match,
    assert_same_metrics,
    without_wall_clock,
)

SMOKE = ["--preset", "smoke", "--no-progress"]


def run(out, *extra):
    return online_baselines.main([*SMOKE, "--out", str(out), *extra])


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_same_seed_gives_identical_metrics(algo, tmp_path):
    a = run(tmp_path / "a", "--algo", algo, "--seed", "0")
    b = run(tmp_path / "b", "--algo", algo, "--seed", "0")
    c = run(tmp_path / "c", "--algo", algo, "--seed", "1")
    assert list(a["step"]) == [1000, 2000]
    assert {"eval/return_mean", "eval/return_std", "train/loss_actor", "train/loss_qvalue",
            "train/episode_return", "train/updates", "time/elapsed_s", "time/fps"} <= set(a.columns)
    # 500 random steps, then 2 updates after each batch of 10 steps from step 500 on
    assert list(a["train/updates"]) == [102, 302]
    assert_same_metrics(a, b)
    assert not without_wall_clock(a).equals(without_wall_clock(c))
    assert (tmp_path / "a" / "learning_curve.png").is_file()


@pytest.mark.parametrize("agent", [
    ["--algo", "td3"], ["--algo", "sac"],
    ["--algo", "td3", "--task", "mountaincar", "--exploration", "ou", "--ou-dt", "0.1"],
])
def test_resume_after_a_crash_ends_like_an_uninterrupted_run(agent, tmp_path, monkeypatch):
    argv = [*SMOKE, *agent, "--seed", "0"]
    logged = assert_crash_and_resume_match(online_baselines, argv, tmp_path, monkeypatch,
                                           kill_at_save=2, saver=online)
    # killed at its second checkpoint: the row at 2000 was logged, the run resumes from 1000
    assert logged == [1000, 2000]


@pytest.mark.parametrize("argv, message", [
    (["--eval-every", "1005"], "eval_every (1005) must be a multiple of frames_per_batch (10)"),
    (["--num-frames", "2500"], "num_frames (2500) must be a multiple of eval_every (1000)"),
    (["--init-random-frames", "505"], "must be a multiple of frames_per_batch"),
    (["--algo", "ddpg"], "invalid choice: 'ddpg'"),
    (["--task", "acrobot"], "invalid choice: 'acrobot'"),
    (["--algo", "sac", "--exploration", "ou"], "exploration='ou' is TD3's"),
    (["--exploration", "ou", "--ou-dt", "0"], "ou_theta and ou_dt must be > 0"),
])
def test_impossible_configs_exit_with_a_message(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run(tmp_path, *argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "config.json").exists()


@pytest.mark.parametrize("agent", [
    ["--algo", "td3"], ["--algo", "sac"],
    ["--algo", "td3", "--exploration", "ou", "--ou-dt", "0.1"],
])
def test_mountaincar_smoke_runs_on_the_gym_task_and_is_deterministic(agent, tmp_path):
    a = run(tmp_path / "a", "--task", "mountaincar", *agent, "--seed", "0")
    b = run(tmp_path / "b", "--task", "mountaincar", *agent, "--seed", "0")
    assert list(a["step"]) == [1000, 2000]
    assert_same_metrics(a, b)
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["config"]["task"] == "mountaincar"
    # one episode from the reset (x in [-0.6, -0.4] at rest) can reach the goal (+100) or
    # not: its return lies in [-0.1 * 999, 100]
    assert (a["eval/return_mean"] >= -99.9).all() and (a["eval/return_mean"] <= 100).all()


@pytest.mark.slow(minutes=11)
def test_td3_default_preset_balances(tmp_path):
    """TD3, the default preset (50k environment steps), seed 0.

    Measured, one thread: final greedy return 997.1 (at steps 5k, 10k, ..., 50k: 141.6, 298.9,
    381.9, 515.8, 683.6, 702.9, 852.5, 989.0, 996.3, 997.1; uniformly random forces score about
    330).
    """
    metrics = online_baselines.main(["--seed", "0", "--out", str(tmp_path), "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] >= 950


@pytest.mark.slow(minutes=7)
def test_sac_improves_far_beyond_random_forces_in_25k_steps(tmp_path):
    """SAC, the default preset cut to its first 25k environment steps, seed 0.

    Measured, one thread: 182.2, 441.9, 705.2, 627.8, 752.8 at 5k, ..., 25k (mean of the last
    two 690.3); uniformly random forces score about 330. The last two evaluations, not one,
    because the curve moves with rounding: seeds 0, 1, 2 on 2 threads
    (`results/online_cartpole_sac_seed*_metrics.csv`) give 592.9 and 994.2, 965.3 and 951.0,
    810.3 and 967.4 at 20k and 25k (means 793.6, 958.1, 888.9). It does not balance yet: the
    full 50k steps take as long as the TD3 test, and those files reach 988.6-999.6 there.
    """
    metrics = online_baselines.main(["--algo", "sac", "--seed", "0", "--num-frames", "25000",
                                     "--out", str(tmp_path), "--no-progress"])
    late = metrics.set_index("step")["eval/return_mean"].dropna().loc[20_000:]
    assert list(late.index) == [20_000, 25_000]
    assert late.mean() >= 600


def test_td3_moves_its_target_networks_with_the_delayed_actor_and_sac_after_every_update():
    env = make_env(CARTPOLE_ENV, seed=0)
    td3 = online_baselines.OnlineBaselinesConfig(algo="td3", policy_delay=3)
    sac = online_baselines.OnlineBaselinesConfig(algo="sac", policy_delay=3)
    assert online_baselines.build_agent(td3, env).target_every == 3
    assert online_baselines.build_agent(sac, env).target_every == 1


def _collected_noise(exploration: Literal["gaussian", "ou"], **fields) -> torch.Tensor:
    """``[frames]`` behaviour-minus-greedy actions of a fresh TD3 agent on the mountain car."""
    config = online_baselines.OnlineBaselinesConfig(algo="td3", task="mountaincar",
                                                    exploration=exploration, **fields)
    env = online_baselines.training_env(config)
    torch.manual_seed(0)
    agent = online_baselines.build_agent(config, env)
    collector = Collector(env, agent.policy, frames_per_batch=500, total_frames=500,
                          auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    with torch.no_grad():
        greedy = agent.greedy(batch.select("observation").clone())["action"]
    return (batch["action"] - greedy).flatten()


def _lag_one_correlation(x: torch.Tensor) -> float:
    return torch.corrcoef(torch.stack([x[:-1], x[1:]]))[0, 1].item()


def test_ou_exploration_noise_is_correlated_in_time_and_gaussian_noise_is_not():
    # OU with theta dt = 0.015: consecutive noises correlate with 1 - theta dt = 0.985 before
    # the clipping to [-1, 1]; independent Gaussian noise has none
    ou = _collected_noise("ou", exploration_noise=0.5, ou_dt=0.1)
    gaussian = _collected_noise("gaussian", exploration_noise=0.5)
    assert online_baselines.training_env(
        online_baselines.OnlineBaselinesConfig(exploration="ou")).reset()["is_init"].all()
    assert _lag_one_correlation(ou) > 0.9
    assert abs(_lag_one_correlation(gaussian)) < 0.2
    assert ou.abs().max() > 0.1 and gaussian.abs().max() > 0.1

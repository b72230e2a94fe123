"""recipes/odqn_acrobot.py and recipes/odqn_cartpole_sparse.py (shared body
recipes/_ensemble_dqn.py): determinism, resume, ODQN bookkeeping, config checks, and BDQN and
ODQN learning on Acrobot (slow)."""

import pytest
import torch

from pipeline import online
from recipes import odqn_acrobot, odqn_cartpole_sparse
from recipes._ensemble_dqn import restore_run
from tests.recipes.resume_check import (
    assert_crash_and_resume_match,
    assert_same_metrics,
    without_wall_clock,
)

SMOKE = ["--preset", "smoke", "--no-progress"]


def run(recipe, out, *extra):
    return recipe.main([*SMOKE, "--out", str(out), *extra])


@pytest.mark.parametrize("algo", ["dqn", "bdqn", "odqn"])
def test_same_seed_gives_identical_metrics(algo, tmp_path):
    a = run(odqn_acrobot, tmp_path / "a", "--algo", algo)
    b = run(odqn_acrobot, tmp_path / "b", "--algo", algo)
    c = run(odqn_acrobot, tmp_path / "c", "--algo", algo, "--seed", "1")
    assert list(a["step"]) == [300, 600]
    # 200 random steps, then 10 updates after each batch of 10 steps from step 200 on
    assert list(a["train/updates"]) == [110, 410]
    assert_same_metrics(a, b)
    assert not without_wall_clock(a).equals(without_wall_clock(c))


def test_odqn_logs_its_bonus_and_adapts_eta(tmp_path):
    metrics = run(odqn_acrobot, tmp_path, "--algo", "odqn")
    for column in ("train/loss_ordinary", "train/loss_exploration", "train/bonus_mean",
                   "train/kl_mean", "train/violation_ratio", "train/q_spread"):
        assert metrics[column].notna().all()
    assert (metrics["train/bonus_mean"] > 0).all()  # the heads disagree: a bonus, not 0
    # eta starts at 1 and is adapted every 50 updates (eq. 7.15): it has moved
    assert (metrics["train/eta"] != 1.0).all()
    fixed = run(odqn_acrobot, tmp_path / "fixed", "--algo", "odqn", "--adaptive-eta", "false")
    assert (fixed["train/eta"] == 1.0).all()


def test_odqn_logs_the_share_of_optimistic_steps_and_the_returns_of_each_kind(tmp_path):
    """The logged behaviour statistics repeat what the replay memory holds: with one row over
    the whole run and a memory as long, its ``optimistic`` flags and ended episodes."""
    metrics = run(odqn_acrobot, tmp_path, "--algo", "odqn", "--chi", "0.5", "--seed", "1",
                  "--num-frames", "1200", "--eval-every", "1200", "--buffer-size", "1200")
    row = metrics.iloc[-1]
    memory = restore_run(tmp_path).buffer.storage
    steps = memory.get(slice(0, len(memory)))  # [1200], in the order collected
    optimistic = steps["optimistic"].reshape(-1)
    done = steps["next", "done"].reshape(-1)
    returns = steps["next", "episode_reward"].reshape(-1)
    assert not optimistic[:200].any()  # the random first steps
    assert row["train/optimistic_step_share"] == pytest.approx(optimistic.float().mean().item())
    assert 0 < row["train/optimistic_step_share"] < 1
    # Acrobot's 500-step limit ends two episodes, one of each kind with this seed
    assert done.nonzero().flatten().tolist() == [499, 999]
    assert optimistic[[499, 999]].tolist() in ([True, False], [False, True])
    assert row["train/optimistic_episode_return"] == returns[done & optimistic].item()
    assert row["train/head_episode_return"] == returns[done & ~optimistic].item()
    bdqn = run(odqn_acrobot, tmp_path / "bdqn", "--algo", "bdqn")
    assert not any("optimistic" in column for column in bdqn.columns)


@pytest.mark.parametrize("algo", ["bdqn", "odqn"])
def test_resume_after_a_crash_ends_like_an_uninterrupted_run(algo, tmp_path, monkeypatch):
    argv = [*SMOKE, "--algo", algo]
    logged = assert_crash_and_resume_match(odqn_acrobot, argv, tmp_path, monkeypatch,
                                           kill_at_save=2, saver=online)
    assert logged == [300, 600]


def test_the_appendix_d6_acrobot_gives_the_heads_4_inputs_and_2_actions(tmp_path):
    metrics = run(odqn_acrobot, tmp_path, "--algo", "odqn", "--env", "acrobot_two_torques")
    assert list(metrics["step"]) == [300, 600]
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["objects"]["loss"]
    # the smoke preset's 3 heads of 16 hidden units: [heads, in, out] weights
    assert saved["value_network_params.module.layers.0.weight"].shape == (3, 4, 16)
    assert saved["value_network_params.module.layers.1.weight"].shape == (3, 16, 2)


def test_sparse_cartpole_smoke_runs_every_algorithm(tmp_path):
    for algo in ("dqn", "bdqn", "odqn"):
        metrics = run(odqn_cartpole_sparse, tmp_path / algo, "--algo", algo)
        assert list(metrics["step"]) == [250, 500]


def test_no_gradient_clipping_is_a_threshold_above_every_norm(tmp_path):
    unclipped = run(odqn_acrobot, tmp_path / "none", "--max-grad-norm", "None")
    huge = run(odqn_acrobot, tmp_path / "huge", "--max-grad-norm", "1e12")
    tight = run(odqn_acrobot, tmp_path / "tight", "--max-grad-norm", "1e-3")
    assert_same_metrics(unclipped, huge)
    assert not without_wall_clock(unclipped).equals(without_wall_clock(tight))


@pytest.mark.parametrize("argv, message", [
    (["--algo", "odqn", "--num-heads", "1"], "num_heads must be >= 2 for odqn"),
    (["--max-grad-norm", "0"], "max_grad_norm must be None or > 0, got 0.0"),
    (["--mask-probability", "0"], "mask_probability must be in (0, 1]"),
    (["--eval-every", "305"], "eval_every (305) must be a multiple of frames_per_batch (10)"),
    (["--algo", "sac"], "invalid choice: 'sac'"),
])
def test_impossible_configs_exit_with_a_message(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run(odqn_acrobot, tmp_path, *argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "config.json").exists()


@pytest.mark.parametrize("algo", [
    # measured, one thread: -271.6 at 2.5k, then from 25k to 50k -106.0, -96.6, -119.0, -88.2,
    # -88.4, -115.2, -174.0, -273.2, -86.4, -100.0, -80.2 (median -100.0)
    pytest.param("odqn", marks=pytest.mark.slow(minutes=4)),
    # from 25k to 50k -105.2, -500.0, -88.8, -99.4, -348.4, -85.0, -100.0, -85.0, -95.4, -83.6,
    # -84.4 (median -95.4)
    pytest.param("bdqn", marks=pytest.mark.slow(minutes=3)),
])
def test_ensembles_learn_to_swing_acrobot_up(algo, tmp_path):
    """Table D.4 settings, the first 50k of the recipe's 250k steps, seed 0; evaluations every
    2500 steps, 5 greedy episodes each. A policy that never swings up scores -500."""
    metrics = odqn_acrobot.main(["--algo", algo, "--num-frames", "50000", "--out",
                                 str(tmp_path), "--no-progress"])
    late = metrics.set_index("step")["eval/return_mean"].loc[25_000:]
    assert late.median() >= -150

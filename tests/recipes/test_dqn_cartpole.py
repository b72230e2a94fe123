"""Determinism, resume equivalence and output-folder safety of recipes/dqn_cartpole.py."""

import pandas as pd
import pytest

from pipeline import online
from pipeline.config import ConfigError
from recipes import dqn_cartpole
from tests.recipes.resume_check import (
    assert_crash_and_resume_match,
    assert_same_metrics,
    without_wall_clock,
)

SMOKE = ["--preset", "smoke", "--no-progress"]


def run(out, *extra):
    return dqn_cartpole.main([*SMOKE, "--out", str(out), *extra])


def test_same_seed_gives_identical_metrics(tmp_path):
    run(tmp_path / "a", "--seed", "0")
    run(tmp_path / "b", "--seed", "0")
    run(tmp_path / "c", "--seed", "1")
    a, b, c = (pd.read_csv(tmp_path / name / "metrics.csv") for name in "abc")
    assert {"step", "eval/return_mean", "eval/return_std", "time/elapsed_s"} <= set(a.columns)
    assert_same_metrics(a, b)
    assert not without_wall_clock(a).equals(without_wall_clock(c))


def test_resume_after_a_crash_ends_like_an_uninterrupted_run(tmp_path, monkeypatch):
    argv = [*SMOKE, "--seed", "3", "--num-frames", "3000"]
    logged = assert_crash_and_resume_match(dqn_cartpole, argv, tmp_path, monkeypatch,
                                           kill_at_save=2, saver=online)
    assert logged == [1000, 2000]  # the row at 2000 was logged, its checkpoint never written


def test_existing_run_is_never_overwritten_silently(tmp_path):
    run(tmp_path, "--num-frames", "1000")
    before = (tmp_path / "metrics.csv").read_bytes()
    with pytest.raises(ConfigError, match="already holds a run"):
        run(tmp_path, "--num-frames", "1000")
    assert (tmp_path / "metrics.csv").read_bytes() == before
    with pytest.raises(ConfigError, match="the config differs.*num_frames: was 1000, now 2000"):
        run(tmp_path, "--num-frames", "2000", "--resume")
    run(tmp_path, "--num-frames", "1000", "--overwrite")


def test_resume_needs_a_checkpoint(tmp_path):
    with pytest.raises(ConfigError, match="has no checkpoint.pt to resume from"):
        run(tmp_path, "--resume")


@pytest.mark.slow(minutes=7)
def test_default_preset_learns_to_swing_up(tmp_path):
    """The default preset (50k decisions) swings the pole up and holds it.

    Measured, seed 0, one thread (``results/dqn_cartpole_default_seed0_metrics.csv``): at 5k,
    10k, ..., 50k decisions 247.9, 148.5, 567.5, 776.3, 836.8, 802.0, 846.9, 735.5, 737.8, 668.0;
    the median from 25k on is 769.9 (seeds 1 and 2: 813.7, 856.0, with final evaluations 447.7
    and 873.8: one evaluation of 5 episodes is too noisy to test). Hanging still scores about
    170, spinning about 200-400.
    """
    metrics = dqn_cartpole.main(["--seed", "0", "--out", str(tmp_path), "--no-progress"])
    late = metrics.set_index("step")["eval/return_mean"].loc[25_000:]
    assert late.median() >= 700

"""Determinism, resume equivalence and output-folder safety of recipes/dqn_cartpole.py."""

import pandas as pd
import pytest

from pipeline.config import ConfigError
from recipes import dqn_cartpole

SMOKE = ["--preset", "smoke", "--no-progress"]


def run(out, *extra):
    return dqn_cartpole.main([*SMOKE, "--out", str(out), *extra])


def without_wall_clock(metrics: pd.DataFrame) -> pd.DataFrame:
    """Drop the ``time/...`` columns: wall-clock time is the one thing a seed cannot fix."""
    return metrics.drop(columns=[c for c in metrics.columns if c.startswith("time/")])


def test_same_seed_gives_identical_metrics(tmp_path):
    run(tmp_path / "a", "--seed", "0")
    run(tmp_path / "b", "--seed", "0")
    run(tmp_path / "c", "--seed", "1")
    a, b, c = (pd.read_csv(tmp_path / name / "metrics.csv") for name in "abc")
    assert list(a.columns) == list(b.columns)
    assert {"step", "eval/return_mean", "eval/return_std", "time/elapsed_s"} <= set(a.columns)
    pd.testing.assert_frame_equal(without_wall_clock(a), without_wall_clock(b), check_exact=True)
    assert not without_wall_clock(a).equals(without_wall_clock(c))


class Killed(Exception):
    pass


def test_resume_after_a_crash_ends_like_an_uninterrupted_run(tmp_path, monkeypatch):
    extra = ["--seed", "3", "--num-frames", "3000"]
    uninterrupted = run(tmp_path / "full", *extra)

    calls = {"n": 0}
    real_save = dqn_cartpole.save_checkpoint

    def save_then_die(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:  # the row at 2000 frames is logged, its checkpoint never written
            raise Killed
        return real_save(*args, **kwargs)

    monkeypatch.setattr(dqn_cartpole, "save_checkpoint", save_then_die)
    with pytest.raises(Killed):
        run(tmp_path / "crashed", *extra)
    monkeypatch.undo()
    partial = pd.read_csv(tmp_path / "crashed" / "metrics.csv")
    assert list(partial["step"]) == [1000, 2000]

    resumed = run(tmp_path / "crashed", *extra, "--resume")
    assert list(resumed["step"]) == [1000, 2000, 3000]
    pd.testing.assert_frame_equal(without_wall_clock(resumed), without_wall_clock(uninterrupted),
                                  check_exact=True)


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


@pytest.mark.slow
def test_default_preset_learns_to_swing_up(tmp_path):
    """The default preset (50k decisions, about 8 minutes here) swings the pole up and holds it.

    Measured: 861 with seed 0 (hanging still scores about 170, spinning about 200-400).
    """
    metrics = dqn_cartpole.main(["--seed", "0", "--out", str(tmp_path), "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] >= 700

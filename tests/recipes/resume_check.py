"""Shared checks of the recipes' promises: same seed, same metrics; a resumed crash, same end."""

import pandas as pd
import pytest


class Killed(Exception):
    """Stands for a kill: raised instead of writing a checkpoint."""


def without_wall_clock(metrics: pd.DataFrame) -> pd.DataFrame:
    """Drop the ``time/...`` columns: wall-clock time is the one thing a seed cannot fix."""
    return metrics.drop(columns=[c for c in metrics.columns if c.startswith("time/")])


def assert_same_metrics(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert list(a.columns) == list(b.columns)
    pd.testing.assert_frame_equal(without_wall_clock(a), without_wall_clock(b), check_exact=True)


def assert_crash_and_resume_match(recipe, argv, tmp_path, monkeypatch, *, kill_at_save: int,
                                  saver=None):
    """Run ``recipe.main(argv)`` once through, once killed when it writes its
    ``kill_at_save``-th checkpoint (after logging that row) and resumed; compare the metrics.
    ``saver`` is the module whose ``save_checkpoint`` the run calls (the recipe by default;
    ``pipeline.offline`` for the recipes built on its loop).

    Returns the steps the killed run had logged, for the caller to check.
    """
    saver = recipe if saver is None else saver
    uninterrupted = recipe.main([*argv, "--out", str(tmp_path / "full")])
    calls = {"n": 0}
    real_save = saver.save_checkpoint

    def save_then_die(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == kill_at_save:
            raise Killed
        return real_save(*args, **kwargs)

    monkeypatch.setattr(saver, "save_checkpoint", save_then_die)
    with pytest.raises(Killed):
        recipe.main([*argv, "--out", str(tmp_path / "crashed")])
    monkeypatch.undo()
    logged = list(pd.read_csv(tmp_path / "crashed" / "metrics.csv")["step"])
    resumed = recipe.main([*argv, "--out", str(tmp_path / "crashed"), "--resume"])
    assert_same_metrics(resumed, uninterrupted)
    return logged

"""The LQG gradient analysis: outputs, determinism, resume, and the estimators on easy data."""

import dataclasses
import shutil

import numpy as np
import pandas as pd
import pytest
import torch

from modules.kernels import cross_validated_bandwidth
from pipeline.config import ConfigError, apply_preset
from recipes import nopg_lqg_gradient as recipe

SMOKE = ["--preset", "smoke", "--no-progress"]


def run(out, *extra):
    return recipe.main([*SMOKE, "--out", str(out), *extra])


def without_wall_clock(metrics: pd.DataFrame) -> pd.DataFrame:
    return metrics.drop(columns=[c for c in metrics.columns if c.startswith("time/")])


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """One smoke run with seed 0, shared by the tests below: ``(out, metrics)``."""
    out = tmp_path_factory.mktemp("smoke") / "run"
    return out, run(out, "--seed", "0")


def test_smoke_metrics_have_every_estimator_and_statistic(smoke_run):
    out, metrics = smoke_run
    config = apply_preset(recipe.NOPGLQGGradientConfig, recipe.PRESETS, "smoke")
    assert len(metrics) == len(recipe.settings(config)) == 5
    assert list(metrics["step"]) == list(range(5))
    expected = {"step", "sweep", "size", "alpha", "time/elapsed_s", "time/setting_s"}
    expected |= {f"{name}/{stat}" for name in recipe.ESTIMATORS for stat in recipe.STATS}
    assert set(metrics.columns) == expected
    assert list(metrics["size"]) == [100, 200, 200, 200, 200]
    assert list(metrics["alpha"]) == [0.5, 0.5, 0.0, 0.5, 1.0]
    for name in recipe.ESTIMATORS:
        # population variance: the MSE decomposes exactly
        np.testing.assert_allclose(metrics[f"{name}/mse"],
                                   metrics[f"{name}/bias"] ** 2 + metrics[f"{name}/variance"],
                                   rtol=1e-9)
        assert metrics[f"{name}/cosine"].between(-1, 1).all()
    # (200, 0.5) is in both sweeps: the same datasets, the same statistics
    rows = without_wall_clock(metrics).drop(columns=["step", "sweep"])
    pd.testing.assert_series_equal(rows.iloc[1], rows.iloc[3], check_names=False)
    gradients = pd.read_csv(out / recipe.GRADIENTS_FILE)
    assert len(gradients) == 5 * 3 * len(recipe.ESTIMATORS)
    stats = pd.read_csv(out / recipe.STATS_FILE)
    assert len(stats) == 5 * len(recipe.ESTIMATORS)
    assert (stats["mse_low"] <= stats["mse"] + 1e-12).all()
    assert (stats["mse"] <= stats["mse_high"] + 1e-12).all()
    merged = stats.set_index(["step", "estimator"])["mse"]
    for name in recipe.ESTIMATORS:
        np.testing.assert_allclose(merged.xs(name, level="estimator").sort_index(),
                                   metrics[f"{name}/mse"], rtol=1e-12)
    assert {p.name for p in out.glob("*.png")} == {"gradient_vs_size.png",
                                                   "gradient_vs_alpha.png"}


def test_same_seed_gives_identical_metrics(smoke_run, tmp_path):
    a = without_wall_clock(smoke_run[1])
    b = without_wall_clock(run(tmp_path / "b", "--seed", "0"))
    c = without_wall_clock(run(tmp_path / "c", "--seed", "1"))
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    assert not a.equals(c)


class Killed(Exception):
    pass


def test_resume_after_a_crash_ends_like_an_uninterrupted_run(smoke_run, tmp_path, monkeypatch):
    full, uninterrupted = smoke_run
    calls = {"n": 0}
    real_save = recipe.save_checkpoint

    def save_then_die(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:  # the initial checkpoint, settings 0 and 1; setting 2 is logged
            raise Killed
        return real_save(*args, **kwargs)

    monkeypatch.setattr(recipe, "save_checkpoint", save_then_die)
    with pytest.raises(Killed):
        run(tmp_path, "--seed", "0")
    monkeypatch.undo()
    assert list(pd.read_csv(tmp_path / "metrics.csv")["step"]) == [0, 1, 2]
    resumed = run(tmp_path, "--seed", "0", "--resume")
    pd.testing.assert_frame_equal(without_wall_clock(resumed), without_wall_clock(uninterrupted),
                                  check_exact=True)
    for name in (recipe.GRADIENTS_FILE, recipe.STATS_FILE):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / name), pd.read_csv(full / name),
                                      check_exact=True)


def test_a_finished_run_resumes_to_the_same_metrics(smoke_run, tmp_path):
    out, first = smoke_run
    shutil.copytree(out, tmp_path / "copy")
    again = run(tmp_path / "copy", "--seed", "0", "--resume")
    pd.testing.assert_frame_equal(without_wall_clock(first), without_wall_clock(again),
                                  check_exact=True)
    with pytest.raises(ConfigError, match="already holds a run"):
        run(tmp_path / "copy", "--seed", "0")


def test_invalid_configs_are_rejected():
    config = recipe.NOPGLQGGradientConfig
    with pytest.raises(ConfigError, match="multiples of the 50-step episodes"):
        config(sizes=(120,))
    with pytest.raises(ConfigError, match="alpha must be in"):
        config(alphas=(0.0, 1.5))
    with pytest.raises(ConfigError, match="num_datasets"):
        config(num_datasets=1)


def test_datasets_are_seeded_by_their_identity():
    config = recipe.NOPGLQGGradientConfig(seed=0)
    a = recipe.behaviour_dataset(config, 100, 0.5, 0)
    assert torch.equal(a["action"], recipe.behaviour_dataset(config, 100, 0.5, 0)["action"])
    for other in ((100, 0.5, 1), (100, 0.25, 0), (150, 0.5, 0)):
        b = recipe.behaviour_dataset(config, *other)
        assert not torch.equal(a["action"][:100], b["action"][:100])
    shifted = recipe.behaviour_dataset(dataclasses.replace(config, seed=1), 100, 0.5, 0)
    assert not torch.equal(a["action"], shifted["action"])


def test_nopg_d_points_along_the_exact_gradient_on_a_big_on_policy_dataset():
    config = recipe.NOPGLQGGradientConfig(seed=0, pilot_size=500)
    bandwidths = recipe.pilot_bandwidths(config)
    exact = recipe.exact_gradients(config)[False]
    data = recipe.behaviour_dataset(config, 2000, 0.0, 0)
    grad = recipe.nopg_gradient(config, data, bandwidths, stochastic=False, seed=0)
    assert torch.nn.functional.cosine_similarity(grad, exact, dim=0) > 0.9


def test_gpomdp_estimates_converge_to_the_exact_stochastic_gradient():
    """4000 episodes: the baseline variants are within a few percent of the closed form."""
    config = recipe.NOPGLQGGradientConfig(seed=7)
    exact = recipe.exact_gradients(config)[True]
    for alpha in (0.0, 1.0):
        data = recipe.behaviour_dataset(config, 50 * 4000, alpha, 0)
        grads = recipe.gpomdp_gradients(config, data, alpha)
        for name in ("gpomdp_bis", "gpomdp_bnis"):
            error = torch.linalg.vector_norm(grads[name] - exact) / torch.linalg.vector_norm(exact)
            assert error < 0.1, (alpha, name, grads[name])
        if alpha == 0.0:  # on-policy data: normalising weights of 1 changes nothing
            torch.testing.assert_close(grads["gpomdp_is"], grads["gpomdp_nis"])


def test_gaussian_policy_scores_match_the_closed_form():
    config = recipe.NOPGLQGGradientConfig(seed=0)
    data = recipe.behaviour_dataset(config, 100, 0.5, 0)
    theta = torch.tensor(recipe.OPTIMIZATION_THETA, dtype=torch.float64)
    theta_b = recipe.behaviour_theta(0.5)
    scale = torch.tensor([1.0, 1.0], dtype=torch.float64)
    scores, log_ratios = recipe.gaussian_policy_terms(data, theta, theta_b, scale)
    s, a = data["observation"].double(), data["action"].double()
    torch.testing.assert_close(scores, (a - theta * s) * s)
    expected = (-0.5 * (a - theta * s) ** 2 + 0.5 * (a - theta_b * s) ** 2).sum(-1)
    torch.testing.assert_close(log_ratios, expected)


def test_pilot_bandwidths_are_the_median_of_the_pilots_cross_validation_times_the_factors():
    config = recipe.NOPGLQGGradientConfig(seed=0, pilot_size=100, pilot_datasets=3,
                                          state_factor=2.0, action_factor=3.0)
    pilots = [recipe.behaviour_dataset(config, 100, 0.5, -1 - i) for i in range(3)]
    for i, pilot in enumerate(pilots):  # the pilots are not evaluated datasets
        evaluated = recipe.behaviour_dataset(config, 100, 0.5, i)
        assert not torch.equal(pilot["action"], evaluated["action"])
    bandwidths = recipe.pilot_bandwidths(config)
    for space, key, factor in (("state", "observation", 2.0), ("action", "action", 3.0)):
        median = torch.stack([cross_validated_bandwidth(p[key]) for p in pilots]).median(0)
        torch.testing.assert_close(getattr(bandwidths, space), median.values * factor)
    torch.testing.assert_close(bandwidths.next_state, bandwidths.state / 2.0)  # unused: M = 1

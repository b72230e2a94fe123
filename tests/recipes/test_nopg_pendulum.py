"""recipes/nopg_pendulum.py: bandwidth rule, determinism, resume, and the swing-up itself."""

import math

import pytest
import torch

from pipeline import offline
from pipeline.config import ConfigError
from recipes import nopg_pendulum
from recipes.nopg_pendulum import NOPGPendulumConfig, make_dataset
from tests.recipes.resume_check import assert_crash_and_resume_match, assert_same_metrics

SMOKE = ["--preset", "smoke", "--no-progress"]


def test_grid_bandwidths_are_half_the_grid_spacing():
    data, bandwidths = make_dataset(NOPGPendulumConfig(dataset_size=450))
    assert data.shape == (450,)
    chord = 2 * math.sin(math.pi / 14)  # (cos, sin) distance between neighbouring grid angles
    torch.testing.assert_close(bandwidths.state, torch.tensor(
        [chord / 2, chord / 2, 16 / 14 / 2], dtype=torch.float64))
    torch.testing.assert_close(bandwidths.action, torch.tensor([2.0], dtype=torch.float64))


def test_random_dataset_bandwidths_use_the_factors():
    plain = make_dataset(NOPGPendulumConfig(dataset="random", dataset_size=300,
                                            action_factor=1.0))[1]
    scaled = make_dataset(NOPGPendulumConfig(dataset="random", dataset_size=300,
                                             state_factor=(1.0, 2.0, 3.0), action_factor=25.0))[1]
    torch.testing.assert_close(scaled.state, plain.state * torch.tensor([1.0, 2.0, 3.0],
                                                                        dtype=torch.float64))
    torch.testing.assert_close(scaled.action, plain.action * 25.0)


@pytest.mark.parametrize("size, message", [
    (451, "a grid dataset has 2 k\\^2 transitions"),
    (8, "with k >= 3"),  # k = 2: both grid angles are the same point, zero bandwidths
    (-2, "dataset_size must be >= 2, got -2"),
])
def test_impossible_grid_size_is_refused(size, message):
    with pytest.raises(ConfigError, match=message):
        NOPGPendulumConfig(dataset_size=size)


@pytest.mark.parametrize("policy", ["deterministic", "stochastic"])
def test_same_seed_gives_identical_metrics(policy, tmp_path):
    argv = [*SMOKE, "--policy", policy, "--seed", "2"]
    a = nopg_pendulum.main([*argv, "--out", str(tmp_path / "a")])
    b = nopg_pendulum.main([*argv, "--out", str(tmp_path / "b")])
    assert_same_metrics(a, b)


def test_resume_after_a_crash_ends_like_an_uninterrupted_run(tmp_path, monkeypatch):
    argv = [*SMOKE, "--policy", "stochastic", "--updates", "30", "--seed", "1"]
    logged = assert_crash_and_resume_match(nopg_pendulum, argv, tmp_path, monkeypatch,
                                           kill_at_save=2, saver=offline)
    assert logged == [10, 20]
    # the portraits before and after optimisation, the resumed run's too
    full, resumed = ((tmp_path / run / "phase_portrait.png").read_bytes()
                     for run in ("full", "crashed"))
    assert full == resumed


@pytest.mark.parametrize("policy", [
    # measured, one thread: -381.6 after 1500 updates (-404.9 after 250)
    pytest.param("deterministic", marks=pytest.mark.slow(minutes=0.3)),
    # NOPG-S, 15 Monte-Carlo actions per state (Table B.3): -383.7 (-416.1 after 250)
    pytest.param("stochastic", marks=pytest.mark.slow(minutes=2)),
])
def test_nopg_swings_up_from_450_grid_samples(policy, tmp_path):
    """Thesis 5.3.4: 450 uniform samples solve the swing-up; a pendulum left hanging scores
    -500 pi^2 = -4934.8."""
    metrics = nopg_pendulum.main(["--policy", policy, "--seed", "0", "--out", str(tmp_path),
                                  "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] >= -420

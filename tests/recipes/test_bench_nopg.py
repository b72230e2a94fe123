"""recipes/bench_nopg.py: outputs of the smoke preset, the worker's timed loop, resume."""

import math

import pandas as pd
import pytest
import torch

from pipeline.config import ConfigError, apply_preset
from recipes import bench_nopg

TINY = ["--no-progress", "--backends", "sparse", "--sparse-sizes", "18", "32", "--warmup", "0",
        "--repeats", "2", "--min-repeats", "2"]


def run_bench(argv: list[str]) -> pd.DataFrame:
    """The recipe's table (its ``main`` returns None only in a worker process)."""
    table = bench_nopg.main(argv)
    assert table is not None
    return table


def test_smoke_preset_writes_positive_finite_figures_for_every_setting(tmp_path):
    table = run_bench(["--preset", "smoke", "--out", str(tmp_path), "--no-progress"])
    bench = pd.read_csv(tmp_path / "bench.csv")
    config = apply_preset(bench_nopg.BenchNOPGConfig, bench_nopg.PRESETS, "smoke")
    expected = [(s.backend, s.n) for s in bench_nopg.settings_of(config)]
    assert list(zip(bench["backend"], bench["n"], strict=True)) == expected
    assert len(table) == len(expected)
    assert (bench["ok"] == 1).all(), bench["error"].tolist()
    for column in ("prepare_s", "update_median_s", "update_q25_s", "update_q75_s",
                   "forward_median_s", "backward_median_s", "rss_idle_mib",
                   "peak_rss_prepare_mib", "peak_rss_mib", "param_change"):
        values = bench[column]
        assert values.map(math.isfinite).all() and (values > 0).all(), (column, values.tolist())
    assert (bench["peak_rss_increase_mib"] >= 0).all()
    assert (bench["update_iqr_s"] >= 0).all()
    assert (bench["peak_rss_mib"] >= bench["peak_rss_prepare_mib"]).all()
    assert (bench["repeats_done"] == config.repeats).all()
    sparse = bench[bench["backend"] == "sparse"]
    assert (sparse["bicgstab_iters_q"] >= 0).all() and (sparse["bicgstab_iters_mu"] >= 0).all()
    metrics = pd.read_csv(tmp_path / "metrics.csv")
    assert metrics.columns[0] == "step" and list(metrics["step"]) == list(range(len(expected)))
    assert list(metrics["n"]) == [n for _, n in expected]
    assert list(metrics["backend"]) == [bench_nopg.BACKEND_CODES[b] for b, _ in expected]
    assert metrics["time/elapsed_s"].is_monotonic_increasing
    assert (tmp_path / "bench_nopg.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("backend", ["dense", "sparse"])
def test_worker_times_real_updates_that_run_the_backward(tmp_path, monkeypatch, backend):
    config = bench_nopg.BenchNOPGConfig(warmup=1, repeats=3, min_repeats=2)
    data = bench_nopg.dataset_path(tmp_path, config, 18)
    spec = bench_nopg.worker_spec(config, bench_nopg.Setting(0, backend, 18), data, None)
    backward_calls = []
    real_backward = torch.autograd.backward

    def counting_backward(*args, **kwargs):
        backward_calls.append(1)
        return real_backward(*args, **kwargs)

    monkeypatch.setattr(torch.autograd, "backward", counting_backward)
    result = bench_nopg.run_worker(spec)
    assert len(backward_calls) == config.warmup + config.repeats
    assert result["repeats_done"] == config.repeats
    assert result["param_change"] > 0  # the Adam steps of the timed updates moved the policy
    assert result["update_median_s"] >= result["forward_median_s"] > 0
    if backend == "sparse":
        assert result["bicgstab_iters_q"] >= 0 and result["bicgstab_iters_mu"] >= 0  # counted
    else:
        assert math.isnan(result["bicgstab_iters_q"])


def test_resume_skips_the_settings_already_done(tmp_path, monkeypatch):
    out = tmp_path / "run"
    ran = []
    real_run_setting = bench_nopg.run_setting

    def recording_run_setting(config, setting, out_dir):
        ran.append(setting.index)
        return real_run_setting(config, setting, out_dir)

    monkeypatch.setattr(bench_nopg, "run_setting", recording_run_setting)
    real_save = bench_nopg.save_checkpoint
    saves = []

    def save_then_die(*args, **kwargs):
        saves.append(1)
        if len(saves) == 2:  # setting 1 is in bench.csv and metrics.csv, its checkpoint is not
            raise KeyboardInterrupt
        return real_save(*args, **kwargs)

    monkeypatch.setattr(bench_nopg, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        run_bench([*TINY, "--out", str(out)])
    first = pd.read_csv(out / "bench.csv")
    assert ran == [0, 1] and len(first) == 2
    monkeypatch.setattr(bench_nopg, "save_checkpoint", real_save)
    table = run_bench([*TINY, "--out", str(out), "--resume"])
    assert ran == [0, 1, 1]
    bench = pd.read_csv(out / "bench.csv")
    assert list(bench["setting"]) == [0, 1] and list(bench["n"]) == [18, 32]
    assert len(table) == 2 and (bench["ok"] == 1).all()
    assert bench["update_median_s"].iloc[0] == first["update_median_s"].iloc[0]
    metrics = pd.read_csv(out / "metrics.csv")
    assert list(metrics["step"]) == [0, 1]
    # Everything done: a second resume runs nothing.
    run_bench([*TINY, "--out", str(out), "--resume"])
    assert ran == [0, 1, 1]


def test_a_failing_worker_is_recorded_and_the_others_still_run(tmp_path):
    table = run_bench([*TINY, "--out", str(tmp_path), "--solver-max-iter", "1",
                       "--solver-tol", "1e-300"])
    assert (table["ok"] == 0).all()
    assert table["error"].str.startswith("exit code").all()  # the worker's traceback
    metrics = pd.read_csv(tmp_path / "metrics.csv")
    assert list(metrics["step"]) == [0, 1]


def test_dataset_sources_and_config_checks():
    config = bench_nopg.BenchNOPGConfig()
    assert [bench_nopg.dataset_source(config, n) for n in (450, 800, 3200, 10_000, 100_000)] == [
        "grid", "grid", "grid", "random", "random"]
    with pytest.raises(ConfigError, match="dataset=grid"):
        bench_nopg.BenchNOPGConfig(dataset="grid", sparse_sizes=(10_000,))
    with pytest.raises(ConfigError, match="backends"):
        bench_nopg.BenchNOPGConfig(backends=("cholesky",))
    with pytest.raises(ConfigError, match="min_repeats"):
        bench_nopg.BenchNOPGConfig(min_repeats=1)


def test_cartpole_worker_times_updates_and_reports_the_return_reached(tmp_path):
    config = apply_preset(bench_nopg.BenchNOPGConfig, bench_nopg.PRESETS, "cartpole",
                          sparse_sizes=(300,), warmup=1, repeats=2, min_repeats=2,
                          train_updates=5, eval_episodes=1, num_initial_states=3)
    data = bench_nopg.dataset_path(tmp_path, config, 300)
    assert data.name == "cartpole_n300_seed0"
    spec = bench_nopg.worker_spec(config, bench_nopg.Setting(0, "sparse", 300), data, None)
    result = bench_nopg.run_worker(spec)
    assert result["repeats_done"] == 2 and result["train_updates"] == 5
    assert 0 < result["return_min"] <= result["return_mean"] <= 1000
    assert result["update_median_s"] > 0 and result["param_change"] > 0


@pytest.mark.parametrize("overrides, message", [
    (dict(task="pendulum", initial_states="reset"), "initial_states=reset is cart-pole's"),
    (dict(task="cartpole", initial_states="bottom"), "initial_states=bottom is the pendulum's"),
    (dict(task="pendulum", train_updates=100), "train_updates (return reached) needs"),
    (dict(task="cartpole", initial_states="reset", train_updates=3), "must be 0 or >= warmup"),
])
def test_task_settings_that_do_not_fit_are_refused(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        bench_nopg.BenchNOPGConfig(**overrides)

"""Tests of pipeline.sweep, running the fake recipe tests.pipeline.fake_recipe and bench_odqn."""

import json
import logging
import math
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.run_dir import is_finished, mark_finished
from pipeline.sweep import (
    RUN_COLUMNS,
    SUMMARY_COLUMNS,
    SweepError,
    Variant,
    aggregate,
    main,
    override_args,
    parse_vary,
    run_command,
    run_sweep,
    sweep_commands,
    variant_labels,
)
from tests.pipeline.fake_recipe import STEPS, fake_metrics

REPO_ROOT = Path(__file__).resolve().parents[2]
RECIPE = "tests.pipeline.fake_recipe"
T_975 = {2: 12.706204736174694, 3: 4.302652729749462}  # Student t quantiles 0.975, by n


@pytest.fixture
def recipe_importable(monkeypatch):
    """Lets the runs' subprocesses (and Ray's workers) import the fake recipe."""
    pythonpath = [str(REPO_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(pythonpath))


def hand_stats(values: list[float]) -> dict[str, float]:
    """n, mean, std (ddof=1) and the 95% t-interval of a few values, from the formulas."""
    n = len(values)
    mean = sum(values) / n
    if n == 1:
        return {"n": 1, "mean": mean, "std": math.nan, "ci95_low": math.nan, "ci95_high": math.nan}
    std = math.sqrt(sum((x - mean) ** 2 for x in values) / (n - 1))
    half = T_975[n] * std / math.sqrt(n)
    return {"n": n, "mean": mean, "std": std, "ci95_low": mean - half, "ci95_high": mean + half}


def assert_row(row: pd.Series, expected: dict[str, float]) -> None:
    for column, value in expected.items():
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(row[column]), column
        else:
            assert row[column] == pytest.approx(value, rel=1e-12, abs=1e-12), column


def test_sweep_commands_argv(tmp_path):
    variants = [Variant("default"), Variant("big", {"batch_size": 64, "use_er": False})]
    commands = sweep_commands("sac", [0, 7], variants, tmp_path / "out", "smoke")
    out = tmp_path / "out"
    head = [sys.executable, "-m", "recipes.sac", "--preset", "smoke"]
    big = ["--batch-size", "64", "--use-er", "false"]
    assert [run_dir for run_dir, _ in commands] == [
        out / "default/seed_0",
        out / "default/seed_7",
        out / "big/seed_0",
        out / "big/seed_7",
    ]
    assert [argv for _, argv in commands] == [
        [*head, "--seed", "0", "--out", f"{out}/default/seed_0", "--no-progress"],
        [*head, "--seed", "7", "--out", f"{out}/default/seed_7", "--no-progress"],
        [*head, "--seed", "0", "--out", f"{out}/big/seed_0", "--no-progress", *big],
        [*head, "--seed", "7", "--out", f"{out}/big/seed_7", "--no-progress", *big],
    ]


@pytest.mark.parametrize("value", ["3 3.5", (3, 3.5), [3, "3.5"]])
def test_a_tuple_field_is_passed_as_one_token_per_item(value):
    assert override_args({"state_factor": value, "lr": 0.1}) == [
        "--state-factor", "3", "3.5", "--lr", "0.1"]


def test_sweep_commands_take_module_paths_and_make_out_dir_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ((run_dir, argv),) = sweep_commands(RECIPE, [1], [Variant("v", {"x": True})], "rel", "p")
    assert run_dir == tmp_path / "rel" / "v" / "seed_1"
    assert argv[1:3] == ["-m", RECIPE]
    assert argv[-2:] == ["--x", "true"]


@pytest.mark.parametrize(
    ("seeds", "variants", "match"),
    [
        ([0, 0], [Variant("a")], "repeated seeds: 0"),
        ([], [Variant("a")], "no seeds given"),
        ([0], [Variant("a"), Variant("a", {"x": 1})], "repeated variant names: a"),
        ([0], [], "no variant names given"),
    ],
)
def test_sweep_commands_reject_bad_grids(tmp_path, seeds, variants, match):
    with pytest.raises(ValueError, match=match):
        sweep_commands("sac", seeds, variants, tmp_path, "smoke")


@pytest.mark.parametrize("name", ["", ".", "..", "a/b"])
def test_variant_names_must_be_directory_names(name):
    with pytest.raises(ValueError, match="cannot be used as a directory name"):
        Variant(name)


def test_run_sweep_two_variants_three_seeds(tmp_path, recipe_importable):
    seeds, scales = [0, 1, 2], {"unit": 1.0, "triple": 3.0}
    variants = [Variant(name, {"scale": scale}) for name, scale in scales.items()]
    summary = run_sweep(
        RECIPE, seeds, variants, out_dir=tmp_path, preset="smoke", show_progress=False
    )
    for name, scale in scales.items():
        for seed in seeds:
            run_dir = tmp_path / name / f"seed_{seed}"
            config = json.loads((run_dir / "config.json").read_text())
            assert config == {"preset": "smoke", "seed": seed, "scale": scale,
                              "resume": False, "overwrite": False}
            assert (run_dir / "log.txt").exists()
            assert pd.read_csv(run_dir / "metrics.csv")["step"].tolist() == list(STEPS)

    written = pd.read_csv(tmp_path / "summary.csv")
    pd.testing.assert_frame_equal(written, summary)
    assert list(written.columns) == SUMMARY_COLUMNS
    assert len(written) == len(scales) * 2 * len(STEPS)
    for row in written.itertuples(index=False):
        values = [fake_metrics(s, row.step, scales[row.variant])[row.metric] for s in seeds]
        assert_row(pd.Series(row._asdict()), hand_stats(values))

    final = pd.read_csv(tmp_path / "final.csv")
    assert final[["variant", "metric"]].values.tolist() == [
        ["triple", "eval/return_mean"],
        ["triple", "train/loss"],
        ["unit", "eval/return_mean"],
        ["unit", "train/loss"],
    ]
    assert (final["step"] == STEPS[-1]).all()
    runs = pd.read_csv(tmp_path / "runs.csv").set_index(["variant", "seed", "metric"])
    for name, scale in scales.items():
        for seed in seeds:
            returns = [fake_metrics(seed, step, scale)["eval/return_mean"] for step in STEPS]
            row = runs.loc[(name, seed, "eval/return_mean")]
            assert row["final"] == returns[-1] and row["max"] == max(returns)
            assert row["mean_over_run"] == pytest.approx(sum(returns) / len(returns), rel=1e-12)
    unit_return = final[(final.variant == "unit") & (final.metric == "eval/return_mean")].iloc[0]
    assert_row(unit_return, hand_stats([30.0, 31.0, 32.0]))
    png = (tmp_path / "eval_return_mean.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    assert not list(tmp_path.glob("train*.png"))


def test_failed_runs_are_reported_and_raise_after_the_others_finish(
    tmp_path, recipe_importable, caplog
):
    variants = [Variant("good", {"scale": 2.0}), Variant("bad", {"scale": -1.0})]
    with caplog.at_level(logging.ERROR, logger="pipeline.sweep"):
        with pytest.raises(SweepError) as raised:
            run_sweep(RECIPE, [0, 1], variants, out_dir=tmp_path, workers=2, show_progress=False)
    error = raised.value
    bad_log = tmp_path / "bad" / "seed_0" / "log.txt"
    assert f"bad/seed_0: exit code 1, log {bad_log}" in str(error)
    assert "2 run(s) of the sweep failed" in str(error)
    assert [(r.variant, r.seed, r.returncode) for r in error.failures] == [
        ("bad", 0, 1),
        ("bad", 1, 1),
    ]
    assert "--scale must be non-negative" in bad_log.read_text()
    assert sum("failed with exit code 1" in r.getMessage() for r in caplog.records) == 2
    for seed in (0, 1):
        assert (tmp_path / "good" / f"seed_{seed}" / "metrics.csv").exists()
        assert is_finished(tmp_path / "good" / f"seed_{seed}")
        assert not is_finished(tmp_path / "bad" / f"seed_{seed}")
    assert pd.read_csv(tmp_path / "runs.csv")["finished"].all()
    summary = pd.read_csv(tmp_path / "summary.csv")
    assert set(summary["variant"]) == {"good"}
    pd.testing.assert_frame_equal(error.summary, summary)


def test_a_run_started_over_loses_its_stale_metrics_even_if_it_fails(tmp_path, recipe_importable):
    stale = tmp_path / "default" / "seed_0" / "metrics.csv"
    stale.parent.mkdir(parents=True)
    stale.write_text("step,eval/return_mean\n0,99.0\n")
    mark_finished(stale.parent)
    with pytest.raises(SweepError):
        run_sweep(RECIPE, [0], [Variant("default", {"scale": -1})], out_dir=tmp_path,
                  show_progress=False, existing="overwrite")
    assert not stale.exists()
    assert not is_finished(stale.parent)  # nor does the earlier run's mark stay
    assert not (tmp_path / "summary.csv").exists()


def test_a_repeated_sweep_is_refused_before_anything_is_touched(tmp_path, recipe_importable):
    run_sweep(RECIPE, [0, 1], out_dir=tmp_path, show_progress=False)
    before = {p: p.read_bytes() for p in tmp_path.glob("default/seed_*/*")}
    with pytest.raises(ValueError, match=r"2 run directories already hold a run .*seed_0.*"
                                         r"pass --resume .* --overwrite"):
        run_sweep(RECIPE, [0, 1], out_dir=tmp_path, show_progress=False)
    assert {p: p.read_bytes() for p in tmp_path.glob("default/seed_*/*")} == before


def test_resume_continues_runs_with_a_checkpoint_and_starts_the_others_over(
    tmp_path, recipe_importable
):
    run_sweep(RECIPE, [0, 1], out_dir=tmp_path, show_progress=False)
    (tmp_path / "default" / "seed_0" / "checkpoint.pt").write_bytes(b"stands for a checkpoint")
    commands = sweep_commands(RECIPE, [0, 1, 2], [Variant("default")], tmp_path, "smoke",
                              "resume")
    flags = [[a for a in argv if a in ("--resume", "--overwrite")] for _, argv in commands]
    assert flags == [["--resume"], ["--overwrite"], []]  # seed 2 never ran: a fresh start
    run_sweep(RECIPE, [0, 1, 2], out_dir=tmp_path, show_progress=False, existing="resume")
    configs = [json.loads((tmp_path / "default" / f"seed_{s}" / "config.json").read_text())
               for s in (0, 1, 2)]
    assert [(c["resume"], c["overwrite"]) for c in configs] == [
        (True, False), (False, True), (False, False)]
    summary = pd.read_csv(tmp_path / "summary.csv")
    assert set(summary["n"]) == {3}


def test_overwrite_starts_every_earlier_run_over(tmp_path, recipe_importable):
    run_sweep(RECIPE, [0], out_dir=tmp_path, show_progress=False)
    (tmp_path / "default" / "seed_0" / "checkpoint.pt").write_bytes(b"stands for a checkpoint")
    [(_, argv)] = sweep_commands(RECIPE, [0], [Variant("default")], tmp_path, "smoke",
                                 "overwrite")
    assert "--overwrite" in argv and "--resume" not in argv
    with pytest.raises(ValueError, match="existing must be one of"):
        sweep_commands(RECIPE, [0], [Variant("default")], tmp_path, "smoke", "keep")


def test_a_real_recipe_runs_in_a_sweep_beside_the_log_the_sweep_writes(tmp_path):
    # The sweep opens log.txt in the run folder before the recipe starts: the recipe's
    # run-folder check must not take it for results. Seed 1's folder holds what a run that
    # failed before its first row leaves, which is no run: it starts without flags.
    leftover = tmp_path / "default" / "seed_1"
    leftover.mkdir(parents=True)
    (leftover / "config.json").write_text("{}")
    (leftover / "log.txt").write_text("error: the earlier run failed\n")
    (leftover / "metrics.csv").write_text("step,eval/return_mean\n")
    commands = sweep_commands("bench_odqn", [0, 1], [Variant("default")], tmp_path, "smoke")
    assert not any(flag in argv for _, argv in commands for flag in ("--resume", "--overwrite"))
    summary = run_sweep("bench_odqn", [0, 1], out_dir=tmp_path, preset="smoke",
                        show_progress=False)
    for seed in (0, 1):
        run_dir = tmp_path / "default" / f"seed_{seed}"
        assert len(pd.read_csv(run_dir / "bench.csv")) == 3  # dqn, bdqn, odqn
        assert json.loads((run_dir / "config.json").read_text())["config"]["seed"] == seed
    assert set(summary["n"]) == {2}
    with pytest.raises(ValueError, match="2 run directories already hold a run"):
        run_sweep("bench_odqn", [0, 1], out_dir=tmp_path, preset="smoke", show_progress=False)


def write_csv(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_aggregate_hand_made_runs(tmp_path):
    # Variant A: three seeds, one missing a value at step 10 and stopping early; steps
    # repeat (a train row and an eval row), the last value of each metric counts.
    write_csv(
        tmp_path / "A/seed_0/metrics.csv",
        "step,train/loss,eval/return_mean\n0,1.0,\n0,,1.0\n10,4.0,\n10,,7.0\n20,2.0,10.0\n",
    )
    write_csv(
        tmp_path / "A/seed_1/metrics.csv",
        "step,train/loss,eval/return_mean\n0,3.0,3.0\n10,6.0,\n20,4.0,20.0\n",
    )
    write_csv(tmp_path / "A/seed_2/metrics.csv", "step,train/loss,eval/return_mean\n0,5.0,5.0\n")
    # Variant B: one seed, so no spread; a torn last line is ignored.
    write_csv(tmp_path / "B/seed_3/metrics.csv", "step,eval/return_mean\n0,2.5\n5,3.5\n10,4")
    write_csv(tmp_path / "B/notes/metrics.csv", "step,eval/return_mean\n0,1000.0\n")
    for seed in (0, 1):  # seed 2 of A and seed 3 of B did not finish
        mark_finished(tmp_path / f"A/seed_{seed}")

    summary = aggregate(tmp_path)
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "summary.csv"), summary)
    keys = summary[["variant", "metric", "step"]].values.tolist()
    assert keys == [
        ["A", "eval/return_mean", 0],
        ["A", "eval/return_mean", 10],
        ["A", "eval/return_mean", 20],
        ["A", "train/loss", 0],
        ["A", "train/loss", 10],
        ["A", "train/loss", 20],
        ["B", "eval/return_mean", 0],
        ["B", "eval/return_mean", 5],
    ]
    t3, t2 = T_975[3] * 2 / math.sqrt(3), T_975[2] * math.sqrt(2) / math.sqrt(2)
    expected = [
        {"n": 3, "mean": 3.0, "std": 2.0, "ci95_low": 3 - t3, "ci95_high": 3 + t3},
        {"n": 1, "mean": 7.0, "std": math.nan, "ci95_low": math.nan, "ci95_high": math.nan},
        hand_stats([10.0, 20.0]),
        {"n": 3, "mean": 3.0, "std": 2.0, "ci95_low": 3 - t3, "ci95_high": 3 + t3},
        {"n": 2, "mean": 5.0, "std": math.sqrt(2), "ci95_low": 5 - t2, "ci95_high": 5 + t2},
        {"n": 2, "mean": 3.0, "std": math.sqrt(2), "ci95_low": 3 - t2, "ci95_high": 3 + t2},
        {"n": 1, "mean": 2.5, "std": math.nan, "ci95_low": math.nan, "ci95_high": math.nan},
        {"n": 1, "mean": 3.5, "std": math.nan, "ci95_low": math.nan, "ci95_high": math.nan},
    ]
    for (_, row), stats in zip(summary.iterrows(), expected, strict=True):
        assert_row(row, stats)
    assert summary["median"].tolist() == [3.0, 7.0, 15.0, 3.0, 5.0, 3.0, 2.5, 3.5]

    final = pd.read_csv(tmp_path / "final.csv")
    assert final[["variant", "metric", "step", "n"]].values.tolist() == [
        ["A", "eval/return_mean", 20, 2],
        ["A", "train/loss", 20, 2],
        ["B", "eval/return_mean", 5, 1],
    ]
    assert final["mean"].tolist() == [15.0, 3.0, 3.5]

    runs = pd.read_csv(tmp_path / "runs.csv")
    assert list(runs.columns) == RUN_COLUMNS
    figures = ["last_step", "n", "final", "mean_over_run", "min", "max"]
    assert runs[["variant", "seed", "metric"]].values.tolist() == [
        ["A", 0, "eval/return_mean"], ["A", 0, "train/loss"],
        ["A", 1, "eval/return_mean"], ["A", 1, "train/loss"],
        ["A", 2, "eval/return_mean"], ["A", 2, "train/loss"],
        ["B", 3, "eval/return_mean"],
    ]
    assert runs[figures].to_numpy() == pytest.approx(np.array([
        [20, 3, 10.0, 6.0, 1.0, 10.0],  # 1, 7, 10: the last value of each repeated step
        [20, 3, 2.0, 7 / 3, 1.0, 4.0],
        [20, 2, 20.0, 11.5, 3.0, 20.0],  # step 10 logged no return
        [20, 3, 4.0, 13 / 3, 3.0, 6.0],
        [0, 1, 5.0, 5.0, 5.0, 5.0],
        [0, 1, 5.0, 5.0, 5.0, 5.0],
        [5, 2, 3.5, 3.0, 2.5, 3.5],  # the torn line is not a value
    ]), rel=1e-12)
    assert runs["finished"].tolist() == [True] * 4 + [False] * 3
    assert (tmp_path / "eval_return_mean.png").read_bytes().startswith(b"\x89PNG")


def test_aggregate_without_runs_fails(tmp_path):
    with pytest.raises(ValueError, match="no run metrics under"):
        aggregate(tmp_path)


def test_parse_vary_builds_the_cartesian_product():
    variants = parse_vary(["lr=0.001,0.0003", "batch-size=64,256"])
    assert variants == [
        Variant("lr=0.001,batch_size=64", {"lr": "0.001", "batch_size": "64"}),
        Variant("lr=0.001,batch_size=256", {"lr": "0.001", "batch_size": "256"}),
        Variant("lr=0.0003,batch_size=64", {"lr": "0.0003", "batch_size": "64"}),
        Variant("lr=0.0003,batch_size=256", {"lr": "0.0003", "batch_size": "256"}),
    ]
    assert parse_vary(["lr=0.1"]) == [Variant("lr=0.1", {"lr": "0.1"})]
    assert parse_vary([]) == [Variant("default", {})]


@pytest.mark.parametrize(
    ("specs", "match"),
    [
        (["lr"], "is not FIELD=V1,V2"),
        (["lr="], "is not FIELD=V1,V2"),
        (["lr=1,,2"], "is not FIELD=V1,V2"),
        (["=1"], "is not FIELD=V1,V2"),
        (["l r=1"], "is not FIELD=V1,V2"),
        (["lr=1,1"], "repeated values of --vary lr: 1"),
        (["lr=1", "lr=2"], "repeated --vary fields: lr"),
        (["use-er=true", "use_er=false"], "repeated --vary fields: use_er"),
        (["x=a/b"], "cannot be used as a directory name"),
    ],
)
def test_parse_vary_rejects_bad_specs(specs, match):
    with pytest.raises(ValueError, match=match):
        parse_vary(specs)


def test_cli_help_and_bad_vary(capsys):
    with pytest.raises(SystemExit) as exited:
        main(["--help"])
    assert exited.value.code == 0
    assert "--vary FIELD=V1,V2,..." in capsys.readouterr().out
    with pytest.raises(SystemExit) as exited:
        main([RECIPE, "--seeds", "0", "--out", "x", "--vary", "lr"])
    assert exited.value.code == 2
    assert "is not FIELD=V1,V2" in capsys.readouterr().err


def test_cli_runs_the_vary_grid(tmp_path, recipe_importable, capsys):
    argv = [RECIPE, "--seeds", "4", "--preset", "smoke", "--out", str(tmp_path)]
    assert main([*argv, "--vary", "scale=0.5,2", "--no-progress"]) == 0
    assert "summary written to" in capsys.readouterr().out
    for scale in ("0.5", "2"):
        config = json.loads((tmp_path / f"scale={scale}/seed_4/config.json").read_text())
        assert config == {"preset": "smoke", "seed": 4, "scale": float(scale), "resume": False,
                          "overwrite": False}
    assert set(pd.read_csv(tmp_path / "summary.csv")["variant"]) == {"scale=0.5", "scale=2"}
    assert main([*argv, "--vary", "scale=-1", "--no-progress"]) == 1
    assert "scale=-1/seed_4: exit code 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exited:
        main([*argv, "--vary", "scale=0.5,2", "--no-progress"])
    assert exited.value.code == 2
    assert "2 run directories already hold a run" in capsys.readouterr().err
    assert main([*argv, "--vary", "scale=0.5,2", "--no-progress", "--overwrite"]) == 0
    config = json.loads((tmp_path / "scale=2/seed_4/config.json").read_text())
    assert config["overwrite"] and not config["resume"]
    with pytest.raises(SystemExit) as exited:
        main([*argv, "--resume", "--overwrite"])
    assert exited.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_missing_ray_gives_an_install_hint(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r"pip install 'oprl\[ray\]'"):
        run_sweep(RECIPE, [0], out_dir=tmp_path, ray_address="local", show_progress=False)


def test_run_sweep_on_a_local_ray_cluster(tmp_path, recipe_importable):
    import ray  # in the dev extra: this test must run, never skip

    summary = run_sweep(RECIPE, [0, 1], out_dir=tmp_path, ray_address="local", show_progress=False)
    assert not ray.is_initialized(), "run_sweep should shut down the cluster it started"
    for seed in (0, 1):
        assert (tmp_path / "default" / f"seed_{seed}" / "metrics.csv").exists()
    final = summary[(summary.metric == "eval/return_mean") & (summary.step == STEPS[-1])]
    assert_row(final.iloc[0], hand_stats([30.0, 31.0]))


def test_each_run_gets_its_share_of_threads(tmp_path, monkeypatch):
    argv = [sys.executable, "-c", "import os; print(os.environ['OMP_NUM_THREADS'])"]
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert run_command(tmp_path / "a", argv, threads=3) == 0
    assert (tmp_path / "a" / "log.txt").read_text().strip() == "3"
    monkeypatch.setenv("OMP_NUM_THREADS", "5")  # the user's choice wins
    assert run_command(tmp_path / "b", argv, threads=3) == 0
    assert (tmp_path / "b" / "log.txt").read_text().strip() == "5"


def test_variant_labels_keep_what_differs_and_return_what_is_shared():
    names = ["task=mc,algo=td3bc,loss=l2,norm=false", "task=mc,algo=td3bc,loss=l2,norm=true",
             "task=mc,algo=td3bc,loss=huber,norm=false"]
    assert variant_labels(names) == (["loss=l2,norm=false", "loss=l2,norm=true",
                                      "loss=huber,norm=false"], ["task=mc", "algo=td3bc"])
    # a name made only of shared items keeps its full form; one variant is left alone
    assert variant_labels(["lr=0.1", "lr=0.1,batch=64"]) == (["lr=0.1", "batch=64"], ["lr=0.1"])
    assert variant_labels(["lr=0.1,batch=64"]) == (["lr=0.1,batch=64"], [])
    assert variant_labels(["default", "lr=0.1"]) == (["default", "lr=0.1"], [])


def test_an_unknown_recipe_field_or_preset_is_refused_before_any_run_starts(
        tmp_path, recipe_importable):
    with pytest.raises(ValueError, match=r"no recipe module 'recipes.sac'; the recipes are "
                                         r".*online_baselines"):
        run_sweep("sac", [0], out_dir=tmp_path, show_progress=False)
    with pytest.raises(ValueError, match=r"no recipe module 'nowhere.recipe'"):
        run_sweep("nowhere.recipe", [0], out_dir=tmp_path, show_progress=False)
    with pytest.raises(ValueError, match=rf"{RECIPE} has no option for the field\(s\) lrr"):
        run_sweep(RECIPE, [0], [Variant("lrr=0.1", {"lrr": 0.1}), Variant("b", {"scale": 2})],
                  out_dir=tmp_path, show_progress=False)
    with pytest.raises(ValueError, match=r"recipes.bench_odqn has no preset 'tiny'; its presets: "
                                         r"default,paper,smoke"):
        run_sweep("bench_odqn", [0], out_dir=tmp_path, preset="tiny", show_progress=False)
    assert not any(tmp_path.iterdir())  # no run folder was made

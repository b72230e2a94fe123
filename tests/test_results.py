"""results/: the shipped per-seed tables agree with the metrics files they summarise, and the
shipped statistics with what ``pipeline.seed_stats`` computes from those tables and
``pipeline.curve_stats`` from the metrics files."""

from pathlib import Path

import pandas as pd
import pytest

from pipeline.curve_stats import main as curve_stats_main
from pipeline.seed_stats import main as seed_stats_main

RESULTS = Path(__file__).resolve().parents[1] / "results"
EVAL = "eval/return_mean"
NUM_FRAMES, NUM_EVALS = 250_000, 100  # Table D.4's run, evaluated every 2500 steps
LAST, FIRST, LATE = 10, 12, 50  # the windows of evaluations the tables summarise
# an evaluation (5 episodes) with one episode cut at the 500-step limit averages about -166
FAILED_BELOW = -140.0
LATE_COLUMNS = ["mean_last_50_evals", "median_last_50_evals", "failed_last_50_evals"]
ROUNDING = 0.005  # the tables keep two decimals

# per-seed table -> the metrics file of one of its rows
ACROBOT_TABLES = {
    "odqn_acrobot_seeds.csv": "odqn_acrobot_{algo}_seed{seed}_metrics.csv",
    "odqn_acrobot_bdqn_heads9_seeds.csv": "odqn_acrobot_bdqn_heads9_seed{seed}_metrics.csv",
    "odqn_acrobot_two_torques_seeds.csv": "odqn_acrobot_two_torques_{algo}_seed{seed}_metrics.csv",
    "odqn_acrobot_two_torques_bdqn_heads9_seeds.csv":
        "odqn_acrobot_two_torques_bdqn_heads9_seed{seed}_metrics.csv",
    "odqn_acrobot_two_torques_odqn_heads11_seeds.csv":
        "odqn_acrobot_two_torques_odqn_heads11_seed{seed}_metrics.csv",
    "odqn_acrobot_two_torques_chi0_seeds.csv":
        "odqn_acrobot_two_torques_odqn_chi0_seed{seed}_metrics.csv",
}


@pytest.mark.parametrize("table_name", sorted(ACROBOT_TABLES))
def test_acrobot_seed_table_rows_are_their_metrics_files(table_name):
    table = pd.read_csv(RESULTS / table_name)
    assert {"mean_last_10_evals", *LATE_COLUMNS} <= set(table.columns), table_name
    assert not table.duplicated(["algo", "seed"] if "algo" in table else ["seed"]).any()
    for row in table.itertuples():
        name = ACROBOT_TABLES[table_name].format(algo=getattr(row, "algo", ""), seed=row.seed)
        metrics = pd.read_csv(RESULTS / name)
        returns = metrics[EVAL].dropna()  # [NUM_EVALS]
        assert len(returns) == NUM_EVALS and metrics["step"].iloc[-1] == NUM_FRAMES, name
        late = returns.iloc[-LATE:]  # [LATE]
        figures = {"final": returns.iloc[-1], "best": returns.max(),
                   "mean_over_run": returns.mean(),
                   "mean_last_10_evals": returns.iloc[-LAST:].mean(),
                   "mean_first_12_evals": returns.iloc[:FIRST].mean(),
                   "mean_last_50_evals": late.mean(), "median_last_50_evals": late.median(),
                   "failed_last_50_evals": (late < FAILED_BELOW).sum()}
        for column, value in figures.items():
            if column in table:
                assert abs(getattr(row, column) - value) <= ROUNDING, (name, column)


# shipped statistics -> the ``pipeline.seed_stats`` arguments that made them, in results/
WITH_LAST = ["--columns", "final", "mean_over_run", "mean_last_10_evals"]
BY_HEADS = ["--by", "algo", "num_heads"]
DEFAULT_TABLE = "default=odqn_acrobot_seeds.csv"
HEADS9_TABLE = "heads9=odqn_acrobot_bdqn_heads9_seeds.csv"
DEFAULT_ENV_TABLES = [DEFAULT_TABLE, "heads11=odqn_acrobot_heads11_seeds.csv", HEADS9_TABLE]
TWO_TORQUE_TABLES = [DEFAULT_TABLE, "tt=odqn_acrobot_two_torques_seeds.csv",
                     "tt_heads9=odqn_acrobot_two_torques_bdqn_heads9_seeds.csv",
                     "tt_heads11=odqn_acrobot_two_torques_odqn_heads11_seeds.csv",
                     "tt_chi0=odqn_acrobot_two_torques_chi0_seeds.csv"]


def pairs(*names: str) -> list[str]:
    """``--paired A B`` for each two names in turn."""
    return [arg for a, b in zip(names[::2], names[1::2], strict=True)
            for arg in ("--paired", a, b)]


ACROBOT_STATS = {
    "odqn_acrobot_seeds_stats.csv": ["odqn_acrobot_seeds.csv", *WITH_LAST, *LATE_COLUMNS,
                                     *pairs("odqn", "bdqn")],
    "odqn_acrobot_heads11_seeds_stats.csv": ["odqn_acrobot_heads11_seeds.csv", *BY_HEADS],
    "odqn_acrobot_bdqn_heads9_seeds_stats.csv": ["odqn_acrobot_bdqn_heads9_seeds.csv",
                                                 *WITH_LAST, *BY_HEADS],
    "odqn_acrobot_heads_paired_stats.csv": [
        *DEFAULT_ENV_TABLES, "--paired-only",
        *pairs("heads11:odqn", "default:odqn", "heads11:odqn", "default:bdqn",
               "heads9:bdqn", "default:bdqn", "heads9:bdqn", "default:odqn")],
    "odqn_acrobot_heads9_paired_stats.csv": [
        DEFAULT_TABLE, HEADS9_TABLE, "--columns", "mean_last_10_evals", *LATE_COLUMNS,
        "--seeds", "0-29",
        "--paired-only", *pairs("heads9:bdqn", "default:bdqn", "heads9:bdqn", "default:odqn",
                                "default:odqn", "default:bdqn")],
    "odqn_acrobot_two_torques_seeds_stats.csv": ["odqn_acrobot_two_torques_seeds.csv",
                                                 *WITH_LAST, *LATE_COLUMNS,
                                                 *pairs("odqn", "bdqn")],
    "odqn_acrobot_two_torques_bdqn_heads9_seeds_stats.csv": [
        "odqn_acrobot_two_torques_bdqn_heads9_seeds.csv", *WITH_LAST, *BY_HEADS],
    "odqn_acrobot_two_torques_odqn_heads11_seeds_stats.csv": [
        "odqn_acrobot_two_torques_odqn_heads11_seeds.csv", *WITH_LAST, *BY_HEADS],
    "odqn_acrobot_two_torques_chi0_seeds_stats.csv": [
        "odqn_acrobot_two_torques_chi0_seeds.csv", *WITH_LAST, "--by", "algo", "chi"],
    "odqn_acrobot_two_torques_paired_stats.csv": [
        *TWO_TORQUE_TABLES, *WITH_LAST, *LATE_COLUMNS, "--paired-only",
        *pairs("tt:odqn", "default:odqn", "tt:bdqn", "default:bdqn", "tt:dqn", "default:dqn",
               "tt_heads9:bdqn", "tt:bdqn", "tt_heads9:bdqn", "tt:odqn",
               "tt_heads11:odqn", "tt:odqn", "tt_heads11:odqn", "tt:bdqn",
               "tt_chi0:odqn", "tt:odqn", "tt_chi0:odqn", "tt:bdqn")],
}


# shipped figures of mean curves -> the ``pipeline.curve_stats`` arguments that made them
CURVE_WINDOWS = ["--window", "0", "40000", "--window", "75000", "250000", "--above", "-110"]
ACROBOT_CURVE_STATS = {
    "odqn_acrobot_seeds_curve_stats.csv": [
        "DQN=odqn_acrobot_dqn_seed*_metrics.csv", "BDQN=odqn_acrobot_bdqn_seed*_metrics.csv",
        "ODQN=odqn_acrobot_odqn_seed*_metrics.csv", *CURVE_WINDOWS],
    "odqn_acrobot_two_torques_seeds_curve_stats.csv": [
        "DQN=odqn_acrobot_two_torques_dqn_seed*_metrics.csv",
        "BDQN=odqn_acrobot_two_torques_bdqn_seed*_metrics.csv",
        "ODQN=odqn_acrobot_two_torques_odqn_seed*_metrics.csv", *CURVE_WINDOWS],
}

SHIPPED_STATS = {**{name: (seed_stats_main, args) for name, args in ACROBOT_STATS.items()},
                 **{name: (curve_stats_main, args) for name, args in ACROBOT_CURVE_STATS.items()}}


@pytest.mark.parametrize("stats_name", sorted(SHIPPED_STATS))
def test_shipped_statistics_are_recomputed_from_what_they_summarise(stats_name, tmp_path,
                                                                    monkeypatch):
    main, args = SHIPPED_STATS[stats_name]
    monkeypatch.chdir(RESULTS)
    out = tmp_path / stats_name
    main([*args, "--out", str(out)])
    assert out.read_text() == (RESULTS / stats_name).read_text()


def test_every_shipped_statistics_file_is_checked():
    assert {path.name for path in RESULTS.glob("*_stats.csv")} == set(SHIPPED_STATS)


def test_a_failed_acrobot_evaluation_is_one_episode_cut_at_the_time_limit():
    """What ``failed_last_50_evals`` counts, as ``results/README.md`` reads it: one of the 5
    episodes ends at the 500-step limit (-500) and four at about -83, a mean of -166.4 and a
    spread (``eval/return_std``, ddof 0) of 166.8."""
    table = pd.read_csv(RESULTS / "odqn_acrobot_seeds.csv")
    ensembles = table[table.algo.isin(["bdqn", "odqn"])]
    failed = []
    for row in ensembles.itertuples():
        name = ACROBOT_TABLES["odqn_acrobot_seeds.csv"].format(algo=row.algo, seed=row.seed)
        late = pd.read_csv(RESULTS / name).dropna(subset=[EVAL]).iloc[-LATE:]
        failed.append(late[late[EVAL] < FAILED_BELOW])
    failed = pd.concat(failed)
    one_cut = pd.Series([-500.0] + [-83.0] * 4)
    assert len(failed) == ensembles["failed_last_50_evals"].sum()
    assert abs(failed[EVAL].median() - one_cut.mean()) < 3.0
    assert abs(failed["eval/return_std"].median() - one_cut.std(ddof=0)) < 3.0

"""results/: the shipped per-seed tables agree with the metrics files they summarise, and the
shipped statistics with what ``pipeline.seed_stats`` computes from those tables."""

from pathlib import Path

import pandas as pd
import pytest

from pipeline.seed_stats import main as seed_stats_main

RESULTS = Path(__file__).resolve().parents[1] / "results"
EVAL = "eval/return_mean"
NUM_FRAMES, NUM_EVALS = 250_000, 100  # Table D.4's run, evaluated every 2500 steps
LAST, FIRST = 10, 12  # the late and early windows of evaluations the tables average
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
    assert "mean_last_10_evals" in table, table_name
    assert not table.duplicated(["algo", "seed"] if "algo" in table else ["seed"]).any()
    for row in table.itertuples():
        name = ACROBOT_TABLES[table_name].format(algo=getattr(row, "algo", ""), seed=row.seed)
        metrics = pd.read_csv(RESULTS / name)
        returns = metrics[EVAL].dropna()  # [NUM_EVALS]
        assert len(returns) == NUM_EVALS and metrics["step"].iloc[-1] == NUM_FRAMES, name
        figures = {"final": returns.iloc[-1], "best": returns.max(),
                   "mean_over_run": returns.mean(),
                   "mean_last_10_evals": returns.iloc[-LAST:].mean(),
                   "mean_first_12_evals": returns.iloc[:FIRST].mean()}
        for column, value in figures.items():
            if column in table:
                assert abs(getattr(row, column) - value) <= ROUNDING, (name, column)


# shipped statistics -> the ``pipeline.seed_stats`` arguments after the table that made them
WITH_LAST = ["--columns", "final", "mean_over_run", "mean_last_10_evals"]
ACROBOT_STATS = {
    "odqn_acrobot_seeds": [*WITH_LAST, "--paired", "odqn", "bdqn"],
    "odqn_acrobot_heads11_seeds": ["--by", "variant"],
    "odqn_acrobot_bdqn_heads9_seeds": [*WITH_LAST, "--by", "variant"],
    "odqn_acrobot_two_torques_seeds": [*WITH_LAST, "--paired", "odqn", "bdqn"],
    "odqn_acrobot_two_torques_bdqn_heads9_seeds": [*WITH_LAST, "--by", "algo", "num_heads"],
    "odqn_acrobot_two_torques_odqn_heads11_seeds": [*WITH_LAST, "--by", "algo", "num_heads"],
    "odqn_acrobot_two_torques_chi0_seeds": [*WITH_LAST, "--by", "algo", "chi"],
}


@pytest.mark.parametrize("table_stem", sorted(ACROBOT_STATS))
def test_acrobot_seed_stats_are_recomputed_from_the_seed_table(table_stem, tmp_path):
    out = tmp_path / "stats.csv"
    seed_stats_main([str(RESULTS / f"{table_stem}.csv"), *ACROBOT_STATS[table_stem],
                     "--out", str(out)])
    assert out.read_text() == (RESULTS / f"{table_stem}_stats.csv").read_text()


def test_every_shipped_seed_statistics_file_is_checked():
    shipped = {path.name.removesuffix("_stats.csv") for path in RESULTS.glob("*_stats.csv")}
    assert shipped == set(ACROBOT_STATS)

"""pipeline/curve_stats.py: figures of mean learning curves over seeds."""

import math

import pandas as pd
import pytest

from pipeline import curve_stats
from pipeline.curve_stats import CurveStatsError, curve_figures, mean_curve, method_files

EVAL = "eval/return_mean"


def write_run(path, steps, values):
    pd.DataFrame({"step": steps, EVAL: values}).to_csv(path, index=False)
    return path


@pytest.fixture
def runs(tmp_path):
    # seed 0: 1, 3, 5 and seed 1: 3, 5, 9 at steps 0, 10, 20 -> mean curve 2, 4, 7
    return [write_run(tmp_path / "a_seed0_metrics.csv", [0, 10, 20], [1.0, 3.0, 5.0]),
            write_run(tmp_path / "a_seed1_metrics.csv", [0, 10, 20], [3.0, 5.0, 9.0])]


def test_figures_of_the_mean_curve_match_hand_computed_values(runs):
    curve = mean_curve(runs, EVAL, "a")
    assert curve.to_dict() == {0: 2.0, 10: 4.0, 20: 7.0}
    figures = curve_figures(curve, [(0, 10), (10, 20)], [3.5, 10.0], "a")
    assert figures == {"mean[0,10]": 3.0, "min[0,10]": 2.0, "max[0,10]": 4.0,
                       "mean[10,20]": 5.5, "min[10,20]": 4.0, "max[10,20]": 7.0,
                       "first_above[3.5]": 10.0, "first_above[10]": pytest.approx(math.nan,
                                                                                 nan_ok=True)}


def test_runs_are_averaged_on_the_steps_all_share(tmp_path, runs):
    # a third seed evaluated at 10 and 20 alone, with a row that lacks the metric
    frame = pd.DataFrame({"step": [5, 10, 20], EVAL: [None, 8.0, 1.0]})
    frame.to_csv(tmp_path / "a_seed2_metrics.csv", index=False)
    curve = mean_curve([*runs, tmp_path / "a_seed2_metrics.csv"], EVAL, "a")
    assert curve.to_dict() == {10: 16.0 / 3.0, 20: 5.0}


def test_files_of_a_method_are_ordered_by_seed(tmp_path, runs):
    write_run(tmp_path / "a_seed10_metrics.csv", [0], [0.0])
    label, files = method_files(f"A={tmp_path}/a_seed*_metrics.csv")
    assert label == "A"
    assert [path.name for path in files] == ["a_seed0_metrics.csv", "a_seed1_metrics.csv",
                                             "a_seed10_metrics.csv"]


def test_command_line_writes_the_table_and_the_plot(tmp_path, runs):
    out, png = tmp_path / "figures.csv", tmp_path / "curves.png"
    curve_stats.main([f"A={tmp_path}/a_seed*_metrics.csv", "--window", "0", "20",
                      "--above", "3", "--out", str(out), "--png", str(png)])
    written = pd.read_csv(out)
    assert list(written.columns) == curve_stats.FIGURE_COLUMNS
    assert written.set_index("figure")["value"].to_dict() == {
        "mean[0,20]": pytest.approx(13.0 / 3.0, abs=1e-4), "min[0,20]": 2.0, "max[0,20]": 7.0,
        "first_above[3]": 10.0}
    assert set(written.seeds) == {2}
    assert png.stat().st_size > 0


@pytest.mark.parametrize("args, message", [
    (["A"], "a method is LABEL=GLOB"),
    (["A={d}/none*.csv"], "no metrics files match"),
    (["A={d}/a_seed*_metrics.csv", "A={d}/a_seed0_metrics.csv"], "label is given twice"),
    (["A={d}/a_seed*_metrics.csv", "--window", "20", "10"], "LO > HI"),
    (["A={d}/a_seed*_metrics.csv", "--window", "30", "40"], r"no step in \[30, 40\]"),
    (["A={d}/a_seed*_metrics.csv", "--metric", "eval/other"], "'eval/other' is missing"),
])
def test_bad_input_is_refused_with_the_problem_named(tmp_path, runs, args, message):
    with pytest.raises(CurveStatsError, match=message):
        curve_stats.main([arg.format(d=tmp_path) for arg in args])

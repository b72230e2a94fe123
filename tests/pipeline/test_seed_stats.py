"""pipeline/seed_stats.py: statistics over seeds and paired differences of a per-seed table."""

import math

import pandas as pd
import pytest

from pipeline import seed_stats
from pipeline.seed_stats import (
    SeedTableError,
    paired_stats,
    parse_seeds,
    read_seed_table,
    seed_ranges,
)

# a: final 1, 2, 6 on seeds 0-2; b: final 0, 4 on seeds 1, 2 and 7 on seed 5
ROWS = {"algo": ["a", "a", "a", "b", "b", "b"], "seed": [0, 1, 2, 1, 2, 5],
        "final": [1.0, 2.0, 6.0, 0.0, 4.0, 7.0], "mean_over_run": [3.0] * 6}


@pytest.fixture
def table_csv(tmp_path):
    path = tmp_path / "seeds.csv"
    pd.DataFrame(ROWS).to_csv(path, index=False)
    return path


def stats_of(stats, group, column):
    return stats[(stats.group == group) & (stats.column == column)].iloc[0]


def test_statistics_of_each_group_match_hand_computed_values(table_csv):
    stats = seed_stats.main([str(table_csv), "--columns", "final", "mean_over_run"])
    a = stats_of(stats, "a", "final")
    # mean 3, deviations -2, -1, 3: sample variance (4 + 1 + 9) / 2 = 7
    assert (a.n, a["mean"], a["median"], a["min"], a["max"]) == (3, 3.0, 2.0, 1.0, 6.0)
    assert a["std"] == pytest.approx(math.sqrt(7.0))
    assert a.se == pytest.approx(math.sqrt(7.0 / 3.0))
    assert a.seeds == "0-2"
    b = stats_of(stats, "b", "final")
    assert (b.n, b["mean"], b.seeds) == (3, 11.0 / 3.0, "1-2;5")
    constant = stats_of(stats, "a", "mean_over_run")
    assert (constant["std"], constant.se) == (0.0, 0.0)
    assert list(stats.group) == ["a", "a", "b", "b"]


def test_paired_differences_use_the_common_seeds_alone(table_csv):
    table = read_seed_table(table_csv, ["algo"], ["final"])
    row = paired_stats(table, ["final"], "a", "b").iloc[0]
    # seeds 1 and 2: 2 - 0 = 2, 6 - 4 = 2
    assert (row.group, row.n, row["mean"], row["std"], row.se, row.seeds) == (
        "a - b", 2, 2.0, 0.0, 0.0, "1-2")


def test_seed_selection_and_a_single_seed_has_no_spread(table_csv):
    stats = seed_stats.main([str(table_csv), "--columns", "final", "--seeds", "5"])
    row = stats_of(stats, "b", "final")
    assert (row.n, row["mean"]) == (1, 7.0)
    assert math.isnan(row["std"]) and math.isnan(row.se)
    assert list(stats.group) == ["b"]


def test_groups_by_several_columns_and_writes_the_table(tmp_path, table_csv):
    frame = pd.read_csv(table_csv).assign(heads=[9, 9, 11, 9, 9, 9])
    frame.to_csv(table_csv, index=False)
    out = tmp_path / "stats" / "out.csv"
    seed_stats.main([str(table_csv), "--by", "algo", "heads", "--columns", "final",
                     "--paired", "a,9", "b,9", "--out", str(out)])
    written = pd.read_csv(out)
    assert list(written.columns) == seed_stats.STATS_COLUMNS
    assert list(written.group) == ["a,9", "a,11", "b,9", "a,9 - b,9"]
    assert written.set_index("group").loc["a,9 - b,9", "mean"] == pytest.approx(2.0)


def test_seed_ranges_and_parse_seeds_are_inverse():
    assert seed_ranges([8, 0, 2, 1, 5, 7]) == "0-2;5;7-8"
    assert parse_seeds(["0-2", "5", "7-8"]) == [0, 1, 2, 5, 7, 8]


@pytest.mark.parametrize("spec", ["x", "3-1", "1-y"])
def test_parse_seeds_names_a_bad_item(spec):
    with pytest.raises(SeedTableError, match=repr(spec)):
        parse_seeds([spec])


@pytest.mark.parametrize("change, message", [
    (lambda f: f.drop(columns="final"), r"lacks the columns \['final'\]"),
    (lambda f: f.assign(final=["1", "x", "2", "0", "4", "7"]), r"'final' .* seeds \[1\]"),
    (lambda f: f.assign(final=[1.0, 2.0, float("nan"), 0.0, 4.0, 7.0]), r"seeds \[2\]"),
    (lambda f: f.assign(seed=[0, 1, 1, 1, 2, 5]), r"seed twice \[\('a', 1\)\]"),
    (lambda f: f.assign(seed=[0.5, 1, 2, 1, 2, 5]), "not integers"),
])
def test_bad_tables_are_refused_with_the_problem_named(table_csv, change, message):
    change(pd.read_csv(table_csv)).to_csv(table_csv, index=False)
    with pytest.raises(SeedTableError, match=message):
        read_seed_table(table_csv, ["algo"], ["final"])


def test_unknown_pair_missing_file_and_absent_seeds_are_refused(tmp_path, table_csv):
    table = read_seed_table(table_csv, ["algo"], ["final"])
    with pytest.raises(SeedTableError, match=r"no group \['c'\]"):
        paired_stats(table, ["final"], "a", "c")
    with pytest.raises(SeedTableError, match="share no seed"):
        paired_stats(table[~table.seed.isin([1, 2])], ["final"], "a", "b")
    with pytest.raises(SeedTableError, match="no per-seed table"):
        read_seed_table(tmp_path / "none.csv", ["algo"], ["final"])
    with pytest.raises(SeedTableError, match="none of the seeds"):
        seed_stats.main([str(table_csv), "--seeds", "40-41"])


def test_command_line_reports_a_bad_table_in_one_line(table_csv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        seed_stats.run_cli(seed_stats.main, [str(table_csv), "--columns", "best"])
    assert exit_info.value.code == 2
    assert "lacks the columns ['best']" in capsys.readouterr().err


def test_labelled_tables_pair_across_tables_seed_by_seed(tmp_path, table_csv):
    other = tmp_path / "other.csv"
    pd.DataFrame({"algo": ["a", "a"], "seed": [0, 2], "final": [5.0, 1.0],
                  "mean_over_run": [0.0, 0.0]}).to_csv(other, index=False)
    stats = seed_stats.main([f"one={table_csv}", f"two={other}", "--columns", "final",
                             "--paired", "two:a", "one:a"])
    assert list(stats.group) == ["one:a", "one:b", "two:a", "two:a - one:a"]
    # seeds 0 and 2: 5 - 1 = 4, 1 - 6 = -5
    row = stats_of(stats, "two:a - one:a", "final")
    assert (row.n, row["mean"], row.seeds) == (2, -0.5, "0;2")
    assert row["std"] == pytest.approx(math.sqrt(40.5))
    only = seed_stats.main([f"one={table_csv}", f"two={other}", "--columns", "final",
                            "--paired", "two:a", "one:a", "--paired-only"])
    assert list(only.group) == ["two:a - one:a"]


def test_a_path_with_an_equals_sign_is_read_as_a_path(tmp_path):
    path = tmp_path / "algo=a" / "runs.csv"
    path.parent.mkdir()
    pd.DataFrame(ROWS).to_csv(path, index=False)
    stats = seed_stats.main([str(path), "--columns", "final"])
    assert list(stats.group) == ["a", "b"]


@pytest.mark.parametrize("specs, message", [
    (["{t}", "x={t}"], "give each of several tables as LABEL=PATH"),
    (["x={t}", "x={t}"], r"labels \['x'\] are given twice"),
    (["={t}"], "empty label"),
])
def test_badly_labelled_tables_are_refused(table_csv, specs, message):
    with pytest.raises(SeedTableError, match=message):
        seed_stats.read_seed_tables([s.format(t=table_csv) for s in specs], ["algo"], ["final"])


def test_paired_only_without_a_pair_is_refused(table_csv, capsys):
    with pytest.raises(SystemExit):
        seed_stats.main([str(table_csv), "--paired-only"])
    assert "--paired-only needs at least one --paired" in capsys.readouterr().err

"""pipeline/compare.py: method specs, the per-value summary over seeds, curves and the CLI."""

import json

import pandas as pd
import pytest

from pipeline import compare
from pipeline.compare import Source, parse_source, summarise
from pipeline.run_dir import FINISHED_FILE, mark_finished


def write_run(root, variant, seed, config, rows, finished=True):
    folder = root / variant / f"seed_{seed}"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"config": {**config, "seed": seed}}))
    pd.DataFrame(rows).to_csv(folder / "metrics.csv", index=False)
    if finished:
        mark_finished(folder)


@pytest.fixture
def sweep(tmp_path):
    """Two algorithms x two sizes x three seeds; return = size / 10 + 100 * algo index + seed,
    logged at steps 10 and 20 (the value at step 10 is 1 less)."""
    for algo_index, algo in enumerate(["a", "b"]):
        for size in (100, 1000):
            for seed in range(3):
                value = size / 10 + 100 * algo_index + seed
                write_run(tmp_path, f"algo={algo},dataset_size={size}", seed,
                          {"algo": algo, "dataset_size": size},
                          {"step": [10, 20], "eval/return_mean": [value - 1, value],
                           "eval/return_best": [value + 10, value + 10]})
    return tmp_path


def test_parse_source_reads_label_directory_filter_and_step():
    assert parse_source("TD3+BC=runs/x:algo=td3bc,updates=5000@5000") == Source(
        "TD3+BC", compare.Path("runs/x"), {"algo": "td3bc", "updates": "5000"}, 5000)
    assert parse_source("NOPG-D=runs/y") == Source("NOPG-D", compare.Path("runs/y"), {}, None)
    assert parse_source("DDPG=runs/z@10#eval/return_best") == Source(
        "DDPG", compare.Path("runs/z"), {}, 10, "eval/return_best")
    with pytest.raises(ValueError, match="LABEL=DIR"):
        parse_source("no label")
    with pytest.raises(ValueError, match="not KEY=VALUE"):
        parse_source("x=runs/y:algo")


def test_summarise_gives_median_quartiles_per_value_in_method_order(sweep):
    table = summarise([Source("B", sweep, {"algo": "b"}), Source("A", sweep, {"algo": "a"}, 10)],
                      "dataset_size", "eval/return_mean")
    assert list(table["method"]) == ["B", "B", "A", "A"]
    assert list(table["value"]) == [100.0, 1000.0, 100.0, 1000.0]
    # B at its last step: seeds give 110, 111, 112 (size 100) and 200, 201, 202 (size 1000)
    assert list(table["median"]) == [111.0, 201.0, 10.0, 100.0]  # A at step 10: one less
    assert list(table["q25"]) == [110.5, 200.5, 9.5, 99.5]
    assert list(table["n"]) == [3, 3, 3, 3] and table["seeds"].iloc[0] == "0;1;2"
    assert table["values"].iloc[0] == "110;111;112"
    best = summarise([Source("A", sweep, {"algo": "a"}, None, "eval/return_best")],
                     "dataset_size", "eval/return_mean")
    assert list(best["median"]) == [21.0, 111.0]  # the per-method metric: max so far + 10


def test_the_same_label_pools_two_sweeps_and_bad_sources_name_the_problem(sweep, tmp_path):
    other = tmp_path / "other"
    write_run(other, "dataset_size=3000", 0, {"algo": "a", "dataset_size": 3000},
              {"step": [20], "eval/return_mean": [7.0]})
    table = summarise([Source("A", sweep, {"algo": "a"}), Source("A", other)], "dataset_size",
                      "eval/return_mean")
    assert list(table["value"]) == [100.0, 1000.0, 3000.0]
    with pytest.raises(FileNotFoundError, match="no run under"):
        summarise([Source("C", sweep, {"algo": "c"})], "dataset_size", "eval/return_mean")
    with pytest.raises(KeyError, match="no row at step 15"):
        summarise([Source("A", sweep, {}, 15)], "dataset_size", "eval/return_mean")
    with pytest.raises(KeyError, match="no column"):
        summarise([Source("A", sweep)], "dataset_size", "eval/return_max")


def test_two_runs_of_one_label_value_and_seed_are_refused(sweep):
    """Without the algo filter, algorithms a and b both give seed 0 at size 100: pooling them
    silently would keep one of the two."""
    with pytest.raises(ValueError, match=r"two runs of 'A' at dataset_size=100 have seed 0"):
        summarise([Source("A", sweep)], "dataset_size", "eval/return_mean")
    with pytest.raises(ValueError, match="have seed 0"):
        summarise([Source("A", sweep, {"algo": "a"}), Source("A", sweep, {"algo": "a"})],
                  "dataset_size", "eval/return_mean")


def test_a_run_not_marked_finished_is_refused_unless_unfinished_runs_are_included(
        sweep, tmp_path, capsys):
    """Seed 3 of algo a at size 100 stopped half-way (step 10 only, no finished.json): it would
    pull the median of that value from 11 to 11.5 unnoticed."""
    write_run(sweep, "algo=a,dataset_size=100", 3, {"algo": "a", "dataset_size": 100},
              {"step": [10], "eval/return_mean": [12.0]}, finished=False)
    source = Source("A", sweep, {"algo": "a"})
    with pytest.raises(ValueError, match=rf"1 of the 7 runs of 'A' under .* have no "
                                         rf"{FINISHED_FILE} .*: algo=a,dataset_size=100/seed_3;"):
        summarise([source], "dataset_size", "eval/return_mean")
    with pytest.raises(ValueError, match="--include-unfinished"):
        compare.curves([source], "eval/return_mean")
    table = summarise([source], "dataset_size", "eval/return_mean", include_unfinished=True)
    assert table["n"].tolist() == [4, 3] and table["median"].tolist() == [11.5, 101.0]
    curve = compare.curves([source], "eval/return_mean", include_unfinished=True)["A"]
    assert curve["n"].tolist() == [7, 6]  # the stopped run has no row at step 20
    summarise([Source("B", sweep, {"algo": "b"})], "dataset_size", "eval/return_mean")
    for marker in sweep.glob("algo=b,*/seed_*/" + FINISHED_FILE):
        marker.unlink()  # a sweep made before the mark existed
    with pytest.raises(ValueError, match=r"6 of the 6 runs .*/seed_1, .*/seed_2 and 3 more;"):
        summarise([Source("B", sweep, {"algo": "b"})], "dataset_size", "eval/return_mean")
    argv = ["--field", "dataset_size", "--method", f"A={sweep}:algo=a", "--out",
            str(tmp_path / "figure")]
    with pytest.raises(SystemExit) as stopped:
        compare.main(argv)
    assert stopped.value.code == 2 and "seed_3" in capsys.readouterr().err
    assert not (tmp_path / "figure.csv").exists()
    assert compare.main([*argv, "--include-unfinished"])["n"].tolist() == [4, 3]


def test_curves_and_the_cli_write_the_table_and_the_figure(sweep, tmp_path):
    online = compare.curves([Source("online", sweep, {"algo": "b", "dataset_size": "100"})],
                            "eval/return_mean")["online"]
    assert list(online.index) == [10, 20] and list(online["median"]) == [110.0, 111.0]
    out = tmp_path / "figure" / "sizes_range0.5"  # a dot in the name is kept
    table = compare.main(["--field", "dataset_size", "--method", f"A={sweep}:algo=a",
                          "--curve", f"B online={sweep}:algo=b,dataset_size=1000",
                          "--reference", "target=150", "--out", str(out)])
    csv, png = out.parent / "sizes_range0.5.csv", out.parent / "sizes_range0.5.png"
    assert pd.read_csv(csv)["median"].tolist() == table["median"].tolist()
    assert png.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit):
        compare.main(["--field", "dataset_size", "--method", f"A={sweep}:algo=z",
                      "--out", str(out)])


def test_a_figure_is_redrawn_from_an_earlier_table_and_metrics_files(sweep, tmp_path,
                                                                     monkeypatch):
    first = tmp_path / "first"
    compare.main(["--field", "dataset_size", "--method", f"A={sweep}:algo=a", "--out",
                  str(first)])
    online = tmp_path / "online"
    online.mkdir()
    for seed, values in enumerate([[1.0, 4.0], [2.0, 6.0], [3.0, 11.0]]):
        pd.DataFrame({"step": [5, 10], "eval/return_mean": values}).to_csv(
            online / f"td3_seed{seed}_metrics.csv", index=False)
    monkeypatch.chdir(tmp_path)  # a metrics glob is relative to the working directory
    curve = compare.curves([parse_source("TD3=online/td3_seed*_metrics.csv")],
                           "eval/return_mean")["TD3"]
    assert list(curve["median"]) == [2.0, 6.0] and list(curve["n"]) == [3, 3]
    assert list(curve["q25"]) == [1.5, 5.0]
    absolute = compare.curves([parse_source(f"TD3={online}/td3_seed*_metrics.csv")],
                              "eval/return_mean")["TD3"]
    pd.testing.assert_frame_equal(absolute, curve)
    redrawn = tmp_path / "redrawn"
    table = compare.main(["--field", "dataset_size", "--table", f"{first}.csv",
                          "--method", f"B={sweep}:algo=b",
                          "--curve", "TD3=online/td3_seed*_metrics.csv", "--out", str(redrawn)])
    assert list(table["method"]) == ["A", "A", "B", "B"]
    assert list(table["median"]) == [11.0, 101.0, 111.0, 201.0]  # size / 10 + 100 algo + 1
    assert (pd.read_csv(f"{redrawn}.csv").iloc[:2].to_csv()
            == pd.read_csv(f"{first}.csv").to_csv())  # the earlier rows as they were
    with pytest.raises(ValueError, match="carry no config"):
        compare.curves([parse_source("TD3=online/td3_seed*_metrics.csv:algo=td3")], "x")
    with pytest.raises(FileNotFoundError, match="no metrics file"):
        compare.curves([parse_source("TD3=online/sac_*.csv")], "eval/return_mean")
    pd.DataFrame({"method": ["A"]}).to_csv(tmp_path / "bad.csv", index=False)
    for argv in (["--table", str(tmp_path / "bad.csv")], ["--table", "missing.csv"], []):
        with pytest.raises(SystemExit):
            compare.main(["--field", "dataset_size", *argv, "--out", str(redrawn)])


def test_a_label_of_table_rows_and_of_runs_draws_one_line_and_refuses_repeats(sweep, tmp_path,
                                                                              capsys):
    first = tmp_path / "first"
    compare.main(["--field", "dataset_size", "--method", f"A={sweep}:algo=a", "--out",
                  str(first)])  # A at 100 and 1000
    extra = tmp_path / "extra"
    for seed in range(3):
        write_run(extra, "algo=a,dataset_size=300", seed, {"algo": "a", "dataset_size": 300},
                  {"step": [20], "eval/return_mean": [30.0 + seed]})
    table = compare.main(["--field", "dataset_size", "--table", f"{first}.csv",
                          "--method", f"B={sweep}:algo=b", "--method", f"A={extra}",
                          "--out", str(tmp_path / "pooled")])
    assert list(zip(table["method"], table["value"], table["median"], strict=True)) == [
        ("A", 100.0, 11.0), ("A", 300.0, 31.0), ("A", 1000.0, 101.0),
        ("B", 100.0, 111.0), ("B", 1000.0, 201.0)]
    with pytest.raises(SystemExit):
        compare.main(["--field", "dataset_size", "--table", f"{first}.csv", "--method",
                      f"A={sweep}:algo=a,dataset_size=100", "--out", str(tmp_path / "twice")])
    assert "two rows of one method and value [('A', 100.0)]" in capsys.readouterr().err
    assert not (tmp_path / "twice.csv").exists()


@pytest.mark.parametrize("count", [1, 10, 11, 20, 21, 33])
def test_every_series_of_a_figure_gets_its_own_colour(count):
    colors = compare.series_colors(count)
    assert len(colors) == count and len(set(colors)) == count
    assert all(len(c) == 4 and all(0.0 <= x <= 1.0 for x in c) for c in colors)


def test_up_to_ten_series_keep_matplotlibs_default_colours():
    from matplotlib import colors as mcolors
    from matplotlib import rcParams

    default_cycle = [mcolors.to_rgba(c) for c in rcParams["axes.prop_cycle"].by_key()["color"]]
    assert compare.series_colors(10) == default_cycle

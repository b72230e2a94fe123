"""recipes/bench_odqn.py: one row per algorithm, the same width, the ratio to DQN."""

import pandas as pd
import pytest

from recipes import bench_odqn


def test_bench_rows_and_parameter_counts(tmp_path, capsys):
    table = bench_odqn.main(["--preset", "smoke", "--out", str(tmp_path)])
    assert list(table["algo"]) == ["dqn", "bdqn", "odqn"]
    assert list(table["heads"]) == [1, 10, 10]
    # one hidden layer of 100 units on 6 inputs and 3 actions: 6*100 + 100 + 100*3 + 3 per head
    assert list(table["parameters"]) == [1003, 10030, 10030]
    assert table.loc[0, "ratio_to_dqn"] == 1.0 and (table["update_ms_median"] > 0).all()
    saved = pd.read_csv(tmp_path / "bench.csv")
    assert list(saved["algo"]) == ["dqn", "bdqn", "odqn"]
    assert (tmp_path / "bench_odqn.png").is_file()
    with pytest.raises(SystemExit) as exit_info:  # no checkpoint, so no --resume
        bench_odqn.main(["--preset", "smoke", "--out", str(tmp_path), "--resume"])
    assert exit_info.value.code == 2
    assert "unrecognized arguments: --resume" in capsys.readouterr().err

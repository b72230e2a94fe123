"""Tests of pipeline.logging: the CSV logger, its reader, the plots and the progress bar."""

import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.logging import CSVLogger, plot_learning_curves, progress, read_metrics, t_interval

REPO_ROOT = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
T_975_DOF2 = 4.302652729749462  # Student t quantile 0.975 with 2 degrees of freedom


def bits(values) -> np.ndarray:
    """The IEEE bit patterns of float64 values, to compare them exactly (-0.0 included)."""
    return np.asarray(values, dtype=np.float64).view(np.int64)


def test_values_read_back_bit_identical(tmp_path):
    rng = np.random.default_rng(0)
    raw = rng.integers(0, 2**63, size=2000, dtype=np.int64).view(np.float64)
    special = [0.1, 1 / 3, -0.0, 5e-324, 1e-310, 1.7976931348623157e308, 1e22, math.inf, -math.inf]
    values = np.concatenate([raw[np.isfinite(raw)], special, rng.standard_normal(500)])
    path = tmp_path / "metrics.csv"
    with CSVLogger(path) as log:
        for step, value in enumerate(values):
            log.log(step, {"x": value})
    for frame in (read_metrics(path), pd.read_csv(path)):
        assert frame["step"].tolist() == list(range(len(values)))
        assert np.array_equal(bits(frame["x"]), bits(values))


def test_accepts_numpy_and_int_values(tmp_path):
    path = tmp_path / "metrics.csv"
    with CSVLogger(path) as log:
        log.log(np.int64(3), {"f32": np.float32(0.1), "int": 7, "i64": np.int64(-2), "b": True})
    row = read_metrics(path).iloc[0]
    assert row["step"] == 3
    assert row["f32"] == float(np.float32(0.1))
    assert (row["int"], row["i64"], row["b"]) == (7.0, -2.0, 1.0)


def test_columns_are_union_in_first_seen_order_with_nan_where_missing(tmp_path):
    path = tmp_path / "sub" / "dir" / "metrics.csv"
    names = ["train/loss", "eval/return, mean", 'say "hi"', "two\nlines"]
    with CSVLogger(path) as log:
        log.log(0, {names[0]: 1.5})
        log.log(1, {names[1]: 2.5, names[0]: 0.5})
        log.log(1, {})
        log.log(2, {names[2]: float("nan"), names[3]: -1.0})
        log.log(3, {names[0]: 4.0})
        assert log.columns == ["step", *names]
    frame = read_metrics(path)
    assert list(frame.columns) == ["step", *names]
    expected = pd.DataFrame(
        {
            "step": [0, 1, 1, 2, 3],
            names[0]: [1.5, 0.5, math.nan, math.nan, 4.0],
            names[1]: [math.nan, 2.5, math.nan, math.nan, math.nan],
            names[2]: [math.nan] * 5,
            names[3]: [math.nan, math.nan, math.nan, -1.0, math.nan],
        }
    )
    pd.testing.assert_frame_equal(frame, expected, check_exact=True)


def test_fresh_logger_replaces_an_existing_file(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("step,old\n0,1.0\n1,2.0\n")
    with CSVLogger(path) as log:
        log.log(5, {"new": 1.0})
    assert read_metrics(path).to_dict("list") == {"step": [5], "new": [1.0]}


def test_steps_must_not_decrease(tmp_path):
    path = tmp_path / "metrics.csv"
    with CSVLogger(path) as log:
        log.log(5, {"a": 1.0})
        log.log(5, {"a": 2.0})
        with pytest.raises(ValueError, match="non-decreasing: got step 4 after step 5"):
            log.log(4, {"a": 3.0})
    assert read_metrics(path)["a"].tolist() == [1.0, 2.0]


@pytest.mark.parametrize(
    ("metrics", "error", "match"),
    [
        ({"a": "1.0"}, TypeError, "metric 'a' must be a real number, got str"),
        ({"a": None}, TypeError, "metric 'a' must be a real number, got NoneType"),
        ({"a": [1.0, 2.0]}, TypeError, "metric 'a' must be a real number, got list"),
        ({"a": 1j}, TypeError, "metric 'a' must be a real number, got complex"),
        ({1: 1.0}, TypeError, "metric names must be strings"),
        ({"step": 1.0}, ValueError, "'step' cannot be a metric name"),
        ({"": 1.0}, ValueError, "'' cannot be a metric name"),
    ],
)
def test_bad_metrics_are_rejected_and_nothing_is_written(tmp_path, metrics, error, match):
    path = tmp_path / "metrics.csv"
    with CSVLogger(path) as log:
        log.log(0, {"a": 1.0})
        with pytest.raises(error, match=match):
            log.log(1, metrics)
    assert read_metrics(path).to_dict("list") == {"step": [0], "a": [1.0]}


@pytest.mark.parametrize("step", [1.0, True, "3"])
def test_non_integer_steps_are_rejected(tmp_path, step):
    with CSVLogger(tmp_path / "metrics.csv") as log:
        with pytest.raises(TypeError, match="step must be an integer"):
            log.log(step, {"a": 1.0})


def test_log_after_close_fails(tmp_path):
    log = CSVLogger(tmp_path / "metrics.csv")
    log.close()
    log.close()
    with pytest.raises(ValueError, match="the logger is closed"):
        log.log(0, {"a": 1.0})


def test_resume_step_keeps_rows_up_to_the_checkpoint(tmp_path):
    path = tmp_path / "metrics.csv"
    with CSVLogger(path) as log:
        for step in range(10):
            log.log(step, {"a": step / 3, **({"late": -step / 7} if step >= 7 else {})})
    with CSVLogger(path, resume_step=5) as log:
        assert log.last_step == 5
        assert read_metrics(path)["step"].tolist() == [0, 1, 2, 3, 4, 5]
        with pytest.raises(ValueError, match="got step 4 after step 5"):
            log.log(4, {"a": 0.0})
        log.log(6, {"a": 6 / 3, "b": 1.0})
    frame = read_metrics(path)
    assert list(frame.columns) == ["step", "a", "late", "b"]
    assert frame["step"].tolist() == [0, 1, 2, 3, 4, 5, 6]
    assert np.array_equal(bits(frame["a"]), bits([s / 3 for s in range(7)]))
    assert frame["late"].isna().all()
    assert frame["b"].tolist()[-1] == 1.0


def test_resume_of_a_torn_file_and_of_a_missing_file(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("step,a\n0,1.0\n1,2.0\n2,3")
    with CSVLogger(path, resume_step=10) as log:
        assert log.last_step == 1
        log.log(2, {"a": 4.0})
    assert read_metrics(path).to_dict("list") == {"step": [0, 1, 2], "a": [1.0, 2.0, 4.0]}
    with CSVLogger(tmp_path / "missing.csv", resume_step=3) as log:
        assert log.last_step is None
        log.log(0, {"a": 1.0})
    assert read_metrics(tmp_path / "missing.csv")["step"].tolist() == [0]


def test_resume_refuses_a_file_that_is_not_a_metrics_csv(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("time,a\n0,1.0\n")
    with pytest.raises(ValueError, match="its first column is not 'step'"):
        CSVLogger(path, resume_step=0)


def test_read_metrics_drops_a_truncated_last_line(tmp_path):
    path = tmp_path / "metrics.csv"
    with CSVLogger(path) as log:
        for step in range(5):
            log.log(step, {"a": 1 / (step + 1), "b": float(step)})
    data = path.read_bytes()
    path.write_bytes(data[:-4])  # "4,0.2,4.0\n" -> "4,0.2,"
    frame = read_metrics(path)
    assert frame["step"].tolist() == [0, 1, 2, 3]
    assert frame["a"].tolist() == [1 / (s + 1) for s in range(4)]
    (tmp_path / "empty.csv").write_text("step,a")
    with pytest.raises(ValueError, match="no complete header line"):
        read_metrics(tmp_path / "empty.csv")


def crash_test_metrics(step: int) -> dict[str, float]:
    """What the crash-test child logs at ``step``: a new column ``cK`` every 25 steps.

    The frequent new columns make the child spend much of its time rewriting the file,
    so the kills often land inside a rewrite as well as inside an append.
    """
    metrics = {"c0": step * 0.1 + 1 / 3}
    if step % 2:
        metrics["odd"] = -step / 7
    metrics.update({f"c{k}": (step + k) / 3 for k in range(1, step // 25 + 1)})
    return metrics


CRASH_CHILD = """
import sys
from pipeline.logging import CSVLogger
from tests.pipeline.test_logging import crash_test_metrics

with CSVLogger(sys.argv[1]) as log:
    step = 0
    while True:
        log.log(step, crash_test_metrics(step))
        if step == 30:
            print("ready", flush=True)
        step += 1
"""


def assert_complete_rows(path: Path) -> None:
    """The file holds the rows of steps 0, 1, ..., each with all the values the child logged."""
    frame = pd.read_csv(path)
    steps = frame["step"].tolist()
    assert len(steps) > 30 and steps == list(range(len(steps)))
    expected = pd.DataFrame.from_records([crash_test_metrics(s) for s in steps])
    assert list(frame.columns) == ["step", *expected.columns]
    pd.testing.assert_frame_equal(frame.drop(columns="step"), expected, check_exact=True)
    pd.testing.assert_frame_equal(read_metrics(path), frame)


def test_sigkill_at_random_moments_leaves_only_complete_rows(tmp_path):
    pythonpath = [str(REPO_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(pythonpath)}
    paths = [tmp_path / f"run{i}" / "metrics.csv" for i in range(8)]
    children = [
        subprocess.Popen(
            [sys.executable, "-c", CRASH_CHILD, str(p)], env=env, stdout=subprocess.PIPE
        )
        for p in paths
    ]
    moments = random.Random(1234)  # a fixed kill schedule (relative to "ready")
    try:
        for child in children:
            assert child.stdout is not None and child.stdout.readline() == b"ready\n"
        start = time.monotonic()
        kill_times = [moments.uniform(0.0, 1.0) for _ in children]
        for at, child in sorted(zip(kill_times, children, strict=True), key=lambda x: x[0]):
            time.sleep(max(0.0, start + at - time.monotonic()))
            assert child.poll() is None, "a child stopped logging before it was killed"
            child.send_signal(signal.SIGKILL)
    finally:
        for child in children:
            child.kill()
            child.wait()
            if child.stdout is not None:
                child.stdout.close()
    for child, path in zip(children, paths, strict=True):
        assert child.returncode == -signal.SIGKILL
        assert_complete_rows(path)


def test_t_interval_matches_the_t_table():
    low, high = t_interval(np.array([3.0, 5.0]), np.array([2.0, 1.0]), np.array([3, 1]))
    assert low[0] == pytest.approx(3.0 - T_975_DOF2 * 2.0 / math.sqrt(3), rel=1e-12)
    assert high[0] == pytest.approx(3.0 + T_975_DOF2 * 2.0 / math.sqrt(3), rel=1e-12)
    assert math.isnan(low[1]) and math.isnan(high[1])


def write_run(path: Path, steps, values) -> Path:
    with CSVLogger(path) as log:
        for step, value in zip(steps, values, strict=True):
            log.log(step, {"eval/return_mean": value, "train/loss": 1.0})
            log.log(step, {"train/loss": 0.5})  # a row without the eval metric: dropped
    return path


def test_plot_learning_curves_writes_a_png(tmp_path):
    seeds = [write_run(tmp_path / f"s{i}.csv", [0, 10, 20], [i, i + 1, i + 4]) for i in range(3)]
    frame = pd.DataFrame({"step": [0, 10, 20, 30], "eval/return_mean": [0.0, 2.0, math.nan, 3.0]})
    out = plot_learning_curves(
        [seeds, [frame]], out_png=tmp_path / "plots" / "curves.png", labels=["a", "b"], title="t"
    )
    assert out == tmp_path / "plots" / "curves.png"
    data = out.read_bytes()
    assert len(data) > 1000 and data.startswith(PNG_MAGIC)


def test_plot_learning_curves_errors(tmp_path):
    run = write_run(tmp_path / "run.csv", [0, 1], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"metric 'eval/success' is missing from .*run\.csv"):
        plot_learning_curves([[run]], "eval/success", out_png=tmp_path / "x.png")
    frame = pd.DataFrame({"step": [0], "other": [1.0]})
    with pytest.raises(ValueError, match="missing from a DataFrame"):
        plot_learning_curves([[frame]], out_png=tmp_path / "x.png")
    with pytest.raises(ValueError, match="got 2 labels for 1 groups"):
        plot_learning_curves([[run]], out_png=tmp_path / "x.png", labels=["a", "b"])
    late = pd.DataFrame({"step": [5], "eval/return_mean": [1.0]})
    with pytest.raises(ValueError, match="share no step"):
        plot_learning_curves([[run, late]], out_png=tmp_path / "x.png")
    with pytest.raises(ValueError, match="group 'group 0' has no runs"):
        plot_learning_curves([[]], out_png=tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_disabled_progress_prints_nothing(capsys):
    bar = progress(range(3), enabled=False, desc="quiet")
    assert list(bar) == [0, 1, 2]
    with progress(total=10, enabled=False) as manual:
        manual.update(4)
        manual.set_postfix(loss=0.5)
    assert capsys.readouterr() == ("", "")
    with progress(total=2, desc="loud") as shown:
        shown.update(2)
    assert "loud" in capsys.readouterr().err

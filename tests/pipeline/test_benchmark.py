"""pipeline/benchmark.py: timing summaries, peak memory, source digests, profiles and the
fresh-process worker protocol."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.benchmark import (
    peak_rss_mib,
    profile_call,
    run_worker_process,
    source_digest,
    timing_summary,
)

PROJECT_ROOT = Path(__file__).resolve().parents[2]
WORKER = "tests.pipeline.fake_worker"


def test_timing_summary_of_known_values():
    summary = timing_summary([4.0, 1.0, 3.0, 2.0, 5.0])
    assert summary == {"median": 3.0, "q25": 2.0, "q75": 4.0, "iqr": 2.0, "min": 1.0}
    values = [0.3, 0.1, 0.7, 0.2]  # quartiles between order statistics, as numpy's
    summary = timing_summary(values)
    assert summary["q25"] == pytest.approx(np.quantile(values, 0.25))
    assert summary["q75"] == pytest.approx(np.quantile(values, 0.75))
    assert summary["median"] == pytest.approx(0.25)
    with pytest.raises(ValueError, match="at least 2 values"):
        timing_summary([1.0])


def test_peak_rss_grows_with_a_large_allocation():
    # in a fresh process, with a block larger than the whole peak so far (the imports' peak
    # can sit well above the resident memory after them): the peak must rise past it
    code = ("import numpy as np; from pipeline.benchmark import peak_rss_mib; "
            "before = peak_rss_mib(); block = np.ones(int((before + 64) * 2**20) // 8); "
            "print(before, peak_rss_mib(), block.sum() > 0)")
    done = subprocess.run([sys.executable, "-c", code], cwd=PROJECT_ROOT, capture_output=True,
                          text=True, check=True)
    before, after, touched = done.stdout.split()
    assert touched == "True" and 0 < float(before) and float(after) >= float(before) + 32
    assert peak_rss_mib() > 0


def test_source_digest_follows_the_contents(tmp_path):
    first, second = tmp_path / "a.py", tmp_path / "b.py"
    first.write_text("x = 1\n")
    second.write_text("y = 2\n")
    digest = source_digest([first, second])
    assert len(digest) == 12 and digest == source_digest([first, second])
    second.write_text("y = 3\n")
    assert source_digest([first, second]) != digest


def test_profile_call_runs_the_call_twice_and_writes_both_reports(tmp_path):
    calls = []
    matrix = torch.ones(64, 64)
    reports = profile_call(lambda: calls.append(matrix @ matrix), tmp_path / "profiles", "one")
    assert len(calls) == 2
    assert [path.name for path in reports] == ["one_cprofile.txt", "one_torch.txt"]
    assert "function calls" in reports[0].read_text()
    assert "aten::mm" in reports[1].read_text()  # the torch operator the call ran


def test_a_worker_process_returns_its_result_from_a_fresh_process(tmp_path):
    outcome = run_worker_process(WORKER, {"mode": "square", "value": 7}, tmp_path / "w", "s0",
                                 timeout_s=120, cwd=PROJECT_ROOT)
    assert outcome.error == "" and outcome.result is not None
    assert outcome.result["square"] == 49
    assert outcome.result["pid"] != os.getpid() and outcome.wall_s > 0
    assert json.loads((tmp_path / "w" / "s0.spec.json").read_text()) == {"mode": "square",
                                                                         "value": 7}


@pytest.mark.parametrize("spec, timeout_s, error", [
    ({"mode": "fail", "value": 0}, 120, "exit code 1: "),
    ({"mode": "silent", "value": 0}, 120, "the worker wrote no result"),
    ({"mode": "sleep", "value": 30}, 2, "timed out after 2 s"),
])
def test_a_failing_worker_gives_an_error_not_an_exception(tmp_path, spec, timeout_s, error):
    stale = tmp_path / "s1.result.json"
    stale.write_text(json.dumps({"square": -1}))  # an earlier run's result is not read back
    outcome = run_worker_process(WORKER, spec, tmp_path, "s1", timeout_s=timeout_s,
                                 cwd=PROJECT_ROOT)
    assert outcome.result is None and outcome.error.startswith(error)
    if spec["mode"] == "fail":
        assert "the fake worker was told to fail" in outcome.error  # the worker's traceback

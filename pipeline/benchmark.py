"""Plumbing of the benchmark recipes: timing summaries, peak memory, profiles, worker processes.

A benchmark that reports peak memory runs each setting in a fresh process, so that the
process's ``ru_maxrss`` belongs to that setting alone. The protocol: the parent writes the
setting's spec as JSON, starts ``python -m MODULE --worker SPEC RESULT`` and reads the result
JSON the worker wrote (atomically) before it exited; a worker that fails, times out or writes
nothing gives an error text instead of a result, never an exception in the parent.
"""

from __future__ import annotations

import cProfile
import hashlib
import io
import json
import pstats
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pipeline.config import write_text_atomic

WORKER_FLAG = "--worker"


def timing_summary(values: Sequence[float]) -> dict[str, float]:
    """``median``, quartiles ``q25`` and ``q75`` (linear interpolation between order
    statistics, as ``numpy.quantile`` and ``pandas.Series.quantile``), ``iqr`` and ``min`` of
    at least two timings."""
    if len(values) < 2:
        raise ValueError(f"a timing summary needs at least 2 values, got {len(values)}")
    q25, median, q75 = statistics.quantiles(values, n=4, method="inclusive")
    return {"median": median, "q25": q25, "q75": q75, "iqr": q75 - q25, "min": min(values)}


def peak_rss_mib() -> float:
    """This process's peak resident memory so far (``ru_maxrss``), in MiB."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes / KiB


def source_digest(paths: Sequence[Path]) -> str:
    """A 12-character hash of the files' contents: which version of the code a row measured."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(Path(path).read_bytes())
    return digest.hexdigest()[:12]


def profile_call(call: Callable[[], Any], folder: Path, name: str) -> list[Path]:
    """Run ``call`` once under cProfile and once under ``torch.profiler`` (CPU); write the text
    reports ``NAME_cprofile.txt`` and ``NAME_torch.txt`` into ``folder`` and return them."""
    folder.mkdir(parents=True, exist_ok=True)
    profiler = cProfile.Profile()
    profiler.enable()
    call()
    profiler.disable()
    text = io.StringIO()
    stats = pstats.Stats(profiler, stream=text).sort_stats("cumulative")
    stats.print_stats(40)
    stats.sort_stats("tottime").print_stats(25)
    python_report = folder / f"{name}_cprofile.txt"
    python_report.write_text(text.getvalue())
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU],
                                record_shapes=True) as prof:
        call()
    torch_report = folder / f"{name}_torch.txt"
    torch_report.write_text(prof.key_averages().table(sort_by="self_cpu_time_total",
                                                      row_limit=30))
    return [python_report, torch_report]


@dataclass(frozen=True)
class WorkerOutcome:
    """What a worker process gave: its ``result`` (None on failure) or the ``error``."""

    result: dict[str, Any] | None
    error: str
    wall_s: float


def run_worker_process(module: str, spec: Mapping[str, Any], folder: Path, stem: str, *,
                       timeout_s: float, cwd: Path) -> WorkerOutcome:
    """Run ``python -m module --worker SPEC RESULT`` on ``spec`` (JSON-ready) in a fresh
    process with working directory ``cwd``; the spec and result files are
    ``folder/STEM.spec.json`` and ``folder/STEM.result.json`` (a stale result is removed
    first). The error text holds the end of the worker's stderr when it exits non-zero."""
    folder.mkdir(parents=True, exist_ok=True)
    spec_path, result_path = folder / f"{stem}.spec.json", folder / f"{stem}.result.json"
    result_path.unlink(missing_ok=True)
    write_text_atomic(spec_path, json.dumps(spec))
    start = time.perf_counter()
    try:
        done = subprocess.run(
            [sys.executable, "-m", module, WORKER_FLAG, str(spec_path), str(result_path)],
            cwd=cwd, capture_output=True, text=True, timeout=timeout_s)
        error = "" if done.returncode == 0 else (
            f"exit code {done.returncode}: {done.stderr.strip()[-2000:]}")
    except subprocess.TimeoutExpired:
        error = f"timed out after {timeout_s:g} s"
    wall_s = time.perf_counter() - start
    if not error and result_path.is_file():
        return WorkerOutcome(json.loads(result_path.read_text()), "", wall_s)
    return WorkerOutcome(None, error or "the worker wrote no result", wall_s)


def worker_main(argv: Sequence[str], work: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
    """The worker's side: ``argv = [SPEC, RESULT]``; write ``work(spec)`` as JSON to RESULT."""
    if len(argv) != 2:
        raise SystemExit(f"{WORKER_FLAG} takes SPEC RESULT (two paths), got {list(argv)}")
    spec_path, result_path = argv
    spec = json.loads(Path(spec_path).read_text())
    write_text_atomic(Path(result_path), json.dumps(work(spec)) + "\n")

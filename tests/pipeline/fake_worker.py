"""A stand-in benchmark worker for tests/pipeline/test_benchmark.py.

``python -m tests.pipeline.fake_worker --worker SPEC RESULT`` answers a spec ``{"mode": M,
"value": x}``: ``square`` writes ``{"square": x^2, "pid": ...}``, ``fail`` raises, ``silent``
exits 0 without a result and ``sleep`` sleeps ``x`` seconds first.
"""

import os
import sys
import time

from pipeline.benchmark import WORKER_FLAG, worker_main


def work(spec: dict) -> dict:
    if spec["mode"] == "fail":
        raise RuntimeError("the fake worker was told to fail")
    if spec["mode"] == "silent":
        sys.exit(0)
    if spec["mode"] == "sleep":
        time.sleep(spec["value"])
    return {"square": spec["value"] ** 2, "pid": os.getpid()}


if __name__ == "__main__":
    if sys.argv[1:2] != [WORKER_FLAG]:
        raise SystemExit(f"usage: python -m tests.pipeline.fake_worker {WORKER_FLAG} SPEC RESULT")
    worker_main(sys.argv[2:], work)

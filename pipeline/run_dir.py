"""The output folder of a recipe run: what it holds and how a run starts or resumes in it.

Layout of ``DIR``::

    DIR/config.json      the resolved config (recipe, preset, every field) and the machine
    DIR/metrics.csv      one row per logged step (see :mod:`pipeline.logging`)
    DIR/checkpoint.pt    the last checkpoint (see :mod:`pipeline.checkpoint`)
    DIR/*.png            plots
    DIR/log.txt          the console output, where a launcher (``pipeline.sweep``) writes it
    DIR/finished.json    written by the launcher (``pipeline.sweep``) once the run's command
                         exited with code 0; a run that starts or resumes removes it, so a
                         folder without it holds a run that is going, was stopped or failed

A fresh run refuses a folder that already holds results (a checkpoint, a logged row of
``metrics.csv`` or any other file but the launcher's ``log.txt``) unless asked to overwrite it,
so results are never lost by a mistyped ``--out``; what a run that stopped before logging
anything left (``config.json``, a ``metrics.csv`` header) is replaced without asking. A resumed
run must have the config it was started with; it may run on another machine.

The machine record (:func:`machine_record`) holds what a run's figures depend on beyond its
config and seed: torch's thread count, which orders its float sums, the library versions and the
processor, whose instruction set picks the math kernels. The same seed and config repeat a run's
metrics exactly where these agree.
"""

from __future__ import annotations

import json
import platform
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import torch

from pipeline.config import ConfigError, Run, save_config

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
CHECKPOINT_FILE = "checkpoint.pt"
LOG_FILE = "log.txt"
FINISHED_FILE = "finished.json"


def prepare_run_dir(run: Run, recipe: str) -> Path:
    """Create or check ``run.out`` for a fresh, overwritten or resumed run; return it."""
    out = run.out
    config_path = out / CONFIG_FILE
    results = held_results(out)
    has_checkpoint = CHECKPOINT_FILE in results
    if run.resume:
        if not has_checkpoint:
            what = (f"it holds {', '.join(results)}: pass --overwrite to start over"
                    if results else "nothing was logged there: run without --resume to start")
            raise ConfigError(f"--resume: {out} has no {CHECKPOINT_FILE} to resume from ({what}, "
                              "or give another --out)")
        saved = json.loads(config_path.read_text())
        differences = _differences(saved, run, recipe)
        if differences:
            raise ConfigError(f"--resume: the config differs from the run in {out}: "
                              + "; ".join(differences))
        (out / FINISHED_FILE).unlink(missing_ok=True)
        return out
    if results and not run.overwrite:
        advice = "--resume to continue it, --overwrite" if has_checkpoint else "--overwrite"
        raise ConfigError(f"{out} already holds a run ({', '.join(results)}): pass {advice} "
                          "to start over, or another --out")
    for name in (CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE, FINISHED_FILE):
        (out / name).unlink(missing_ok=True)
    save_config(run.config, config_path, preset=run.preset, recipe=recipe,
                machine=machine_record())
    return out


def mark_finished(out: Path) -> Path:
    """Write ``out/finished.json`` (the time, UTC): the run in ``out`` ended without error. The
    file appears whole or not at all (written aside, then renamed)."""
    path = out / FINISHED_FILE
    partial = out / f"{FINISHED_FILE}.partial"
    stamp = datetime.now(timezone.utc).isoformat(timespec="seconds")
    partial.write_text(json.dumps({"finished_utc": stamp}) + "\n")
    partial.replace(path)
    return path


def is_finished(out: Path) -> bool:
    """Whether ``out`` holds a run that ended without error (:func:`mark_finished`)."""
    return (out / FINISHED_FILE).is_file()


def machine_record() -> dict[str, str | int]:
    """torch's thread count, the versions of Python, torch, torchrl and tensordict, and the
    processor's model name, as this process has them now."""
    return {"torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            **{name: metadata.version(name) for name in ("torch", "torchrl", "tensordict")},
            "processor": _processor_name()}


def _processor_name() -> str:
    """The first ``model name`` of ``/proc/cpuinfo`` (Linux), else what :mod:`platform` says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def held_results(out: Path) -> list[str]:
    """What in ``out`` a new run would destroy (sorted names): everything but ``config.json`` and a
    ``metrics.csv`` without a logged row, which a run that stopped before its first row leaves,
    and ``log.txt``, which the launcher of the new run writes before the run starts."""
    if not out.is_dir():
        return []
    return sorted(entry.name for entry in out.iterdir()
                  if entry.name not in (CONFIG_FILE, LOG_FILE)
                  and not (entry.name == METRICS_FILE and not _has_rows(entry)))


def _has_rows(metrics: Path) -> bool:
    with metrics.open("rb") as file:
        file.readline()  # the header
        return bool(file.read(1))


def _differences(saved: dict, run: Run, recipe: str) -> list[str]:
    current = {"recipe": recipe, **run.config.to_dict()}
    previous = {"recipe": saved.get("recipe"), **saved.get("config", {})}
    return [f"{key}: was {previous.get(key)!r}, now {current.get(key)!r}"
            for key in sorted(set(current) | set(previous))
            if previous.get(key) != current.get(key)]

"""The output folder of a recipe run: what it holds and how a run starts or resumes in it.

Layout of ``DIR``::

    DIR/config.json      the resolved config (recipe, preset, every field)
    DIR/metrics.csv      one row per logged step (see :mod:`pipeline.logging`)
    DIR/checkpoint.pt    the last checkpoint (see :mod:`pipeline.checkpoint`)
    DIR/*.png            plots

A fresh run refuses a folder that already holds a run unless asked to overwrite it, so results
are never lost by a mistyped ``--out``; a resumed run must have the config it was started with.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.config import ConfigError, Run, save_config

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
CHECKPOINT_FILE = "checkpoint.pt"


def prepare_run_dir(run: Run, recipe: str) -> Path:
    """Create or check ``run.out`` for a fresh, overwritten or resumed run; return it."""
    out = run.out
    config_path = out / CONFIG_FILE
    if run.resume:
        if not (out / CHECKPOINT_FILE).is_file():
            raise ConfigError(f"--resume: {out} has no {CHECKPOINT_FILE} to resume from")
        saved = json.loads(config_path.read_text())
        differences = _differences(saved, run, recipe)
        if differences:
            raise ConfigError(f"--resume: the config differs from the run in {out}: "
                              + "; ".join(differences))
        return out
    existing = [name for name in (CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE)
                if (out / name).exists()]
    if existing and not run.overwrite:
        raise ConfigError(f"{out} already holds a run ({', '.join(existing)}): pass --resume to "
                          "continue it, --overwrite to start over, or another --out")
    for name in existing:
        (out / name).unlink()
    save_config(run.config, config_path, preset=run.preset, recipe=recipe)
    return out


def _differences(saved: dict, run: Run, recipe: str) -> list[str]:
    current = {"recipe": recipe, **run.config.to_dict()}
    previous = {"recipe": saved.get("recipe"), **saved.get("config", {})}
    return [f"{key}: was {previous.get(key)!r}, now {current.get(key)!r}"
            for key in sorted(set(current) | set(previous))
            if previous.get(key) != current.get(key)]

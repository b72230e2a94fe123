"""Every recipe in recipes/ runs its smoke preset from the command line and writes its outputs."""

import importlib
import json
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

import recipes

# modules whose name starts with "_" hold code that recipes share, not recipes
RECIPES = sorted(f"recipes.{m.name}" for m in pkgutil.iter_modules(recipes.__path__)
                 if not m.name.startswith("_"))
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# recipes that take seconds to minutes and write no checkpoint: they have no --resume
WITHOUT_CHECKPOINTS = {"recipes.bench_odqn", "recipes.nopg_mountaincar_estimate",
                       "recipes.odqn_heads", "recipes.oql_tabular"}


def test_recipes_are_discovered():
    assert "recipes.dqn_cartpole" in RECIPES


@pytest.mark.parametrize("recipe", RECIPES)
def test_recipe_declares_presets_and_main(recipe):
    module = importlib.import_module(recipe)
    assert {"smoke", "default", "paper"} <= set(module.PRESETS)
    assert callable(module.main)
    assert module.__doc__, f"{recipe} needs a module docstring: it is its --help text"


@pytest.mark.parametrize("recipe", RECIPES)
def test_recipe_smoke_preset_runs_from_the_command_line(recipe, tmp_path):
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", recipe, "--preset", "smoke", "--seed", "0", "--out", str(out),
         "--no-progress"],
        capture_output=True, text=True, timeout=300, cwd=Path(recipes.__path__[0]).parent,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = pd.read_csv(out / "metrics.csv")
    assert metrics.columns[0] == "step" and len(metrics) >= 1
    assert "time/elapsed_s" in metrics.columns
    assert metrics["step"].is_monotonic_increasing
    config = json.loads((out / "config.json").read_text())
    assert config["recipe"] == recipe and config["preset"] == "smoke"
    assert config["config"]["seed"] == 0
    assert config["machine"]["torch_threads"] >= 1
    plots = sorted(out.glob("*.png"))
    assert plots, f"{recipe} wrote no plot"
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in plots)


@pytest.mark.parametrize("recipe", RECIPES)
def test_recipe_help_lists_its_config(recipe):
    result = subprocess.run([sys.executable, "-m", recipe, "--help"], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    for option in ("--preset", "--seed", "--out", "--overwrite", "--no-progress"):
        assert option in result.stdout
    has_resume = re.search(r"^\s+--resume\s", result.stdout, re.MULTILINE) is not None
    assert has_resume == (recipe not in WITHOUT_CHECKPOINTS)

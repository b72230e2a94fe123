"""Runs a recipe over seeds and config variants, locally or on Ray, and aggregates the results.

Every run is one subprocess following the recipe CLI convention::

    python -m recipes.NAME --preset PRESET --seed S --out DIR --no-progress [--FIELD-NAME VALUE ...]

which writes ``DIR/metrics.csv`` and ``DIR/config.json``. Run ``s`` of variant ``v`` lives in
``OUT/v/seed_s`` and its output goes to ``OUT/v/seed_s/log.txt``; once its command exits with
code 0 the sweep writes ``OUT/v/seed_s/finished.json``, which ``pipeline.compare`` reads. A
sweep refuses, before it starts anything, run directories that already hold results by the
recipes' own rule (:func:`pipeline.run_dir.held_results`: a checkpoint, a logged row of
``metrics.csv``, a plot; what a run that failed before its first row left is no run), so a
repeated command never destroys results, and a recipe module, preset or ``--vary`` field that
the recipe's ``--help`` does not know; ``existing="resume"``
(``--resume``) continues the runs that have a checkpoint and starts the others over (a sweep
stopped half-way, or finished: a finished run resumes to its end at once), and
``existing="overwrite"`` (``--overwrite``) starts them all over. :func:`aggregate` summarises
every ``OUT/*/seed_*/metrics.csv``, so variants run by an earlier sweep into the same ``OUT``
appear in the summary too.

Outputs of :func:`aggregate`, all in ``OUT``:

* ``summary.csv``, a long table with one row per (variant, metric, step) and the columns
  ``variant, metric, step, n, mean, median, std, ci95_low, ci95_high``: ``n`` is the number of
  seeds with a value at that step, ``std`` the sample standard deviation (ddof=1, empty
  for one seed) and ``ci95_*`` the bounds of the 95% Student-t interval of the mean. To get
  a curve, filter by variant and metric.
* ``final.csv``, the same columns with one row per (variant, metric): its last step.
* ``runs.csv``, one row per (variant, seed, metric) with the columns
  ``variant, seed, metric, last_step, n, final, mean_over_run, min, max, finished``: the
  metric's last logged value and its step, how many steps logged it, and the mean, minimum and
  maximum of those values (``mean_over_run`` weighs every logged step alike, the run's average
  when its rows are evenly spaced, as a recipe's evaluations are); ``finished`` is false for a
  run still going, stopped or failed (no ``finished.json``, see :mod:`pipeline.run_dir`), whose
  figures are those of the steps it reached.
* one ``eval_*.png`` per ``eval/...`` metric, comparing the variants' learning curves (the
  legend names the ``FIELD=VALUE`` items in which they differ, the title those they share).

CLI::

    python -m pipeline.sweep RECIPE --seeds 0 1 2 --preset smoke --out DIR \\
        [--workers 2] [--ray ADDRESS] [--vary FIELD=V1,V2,...]... [--resume | --overwrite]
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import logging
import os
import pkgutil
import re
import subprocess
import sys
from collections.abc import Collection, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.logging import STEP, plot_learning_curves, progress, read_metrics, t_interval
from pipeline.run_dir import (
    CHECKPOINT_FILE,
    FINISHED_FILE,
    LOG_FILE,
    METRICS_FILE,
    held_results,
    is_finished,
    mark_finished,
)

logger = logging.getLogger(__name__)

SUMMARY_COLUMNS = ["variant", "metric", STEP, "n", "mean", "median", "std", "ci95_low",
                   "ci95_high"]
RUN_COLUMNS = ["variant", "seed", "metric", "last_step", "n", "final", "mean_over_run", "min",
               "max", "finished"]
_FIELD = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")
_SEED_DIR = re.compile(r"seed_(-?\d+)")
EXISTING_RUNS = ("refuse", "resume", "overwrite")  # what a sweep does with earlier runs


@dataclass
class Variant:
    """A named set of config overrides; ``name`` is also its directory under the sweep's out dir.

    ``overrides`` maps config field names (``batch_size``) to values; they are passed to the
    recipe as ``--batch-size VALUE``, booleans as ``true``/``false``.
    """

    name: str
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.name in ("", ".", "..") or "/" in self.name or "\0" in self.name:
            raise ValueError(f"variant name {self.name!r} cannot be used as a directory name")


@dataclass(frozen=True)
class RunResult:
    """How one run of a sweep ended."""

    variant: str
    seed: int
    run_dir: Path
    returncode: int

    @property
    def log_path(self) -> Path:
        return self.run_dir / LOG_FILE


class SweepError(RuntimeError):
    """Some runs of a sweep failed.

    ``failures`` lists them in sweep order; ``summary`` is the summary of the runs that
    wrote metrics, or ``None`` when every run failed.
    """

    def __init__(self, failures: Sequence[RunResult], summary: pd.DataFrame | None) -> None:
        self.failures = list(failures)
        self.summary = summary
        lines = [
            f"  {r.variant}/seed_{r.seed}: exit code {r.returncode}, log {r.log_path}"
            for r in self.failures
        ]
        super().__init__(f"{len(self.failures)} run(s) of the sweep failed:\n" + "\n".join(lines))


def recipe_module(recipe: str) -> str:
    """The module to run: ``recipes.NAME`` for a bare name, a dotted path as given."""
    return recipe if "." in recipe else f"recipes.{recipe}"


def override_args(overrides: dict[str, Any]) -> list[str]:
    """The CLI flags of config overrides: ``{"batch_size": 64}`` -> ``["--batch-size", "64"]``.

    A tuple field takes a tuple or a string of space-separated items: ``{"state_factor":
    "3 3"}`` and ``{"state_factor": (3, 3)}`` both give ``["--state-factor", "3", "3"]``.
    """
    args = []
    for name, value in overrides.items():
        args += [f"--{name.replace('_', '-')}", *_value_tokens(value)]
    return args


def _value_tokens(value: Any) -> list[str]:
    if isinstance(value, bool):
        return ["true" if value else "false"]
    if isinstance(value, (tuple, list)):
        return [token for item in value for token in _value_tokens(item)]
    return str(value).split()


def sweep_commands(
    recipe: str,
    seeds: Sequence[int],
    variants: Sequence[Variant],
    out_dir: str | Path,
    preset: str,
    existing: str = "refuse",
) -> list[tuple[Path, list[str]]]:
    """The run directory ``out_dir/VARIANT/seed_S`` and argv of every run, variant by variant.

    ``recipe`` is a name under ``recipes`` (``online_baselines``) or a full module path
    (``tests.pipeline.fake_recipe``). ``out_dir`` is made absolute, so the commands work
    from any working directory. ``existing`` says what to do with run directories that
    already hold a run (see the module docstring): ``"refuse"`` them, ``"resume"`` them
    (``--resume`` where there is a checkpoint, ``--overwrite`` elsewhere), ``"overwrite"``
    them.

    Raises:
        ValueError: no seeds or variants, a repeated seed or variant name, an unknown
            ``existing``, or with ``"refuse"`` run directories that already hold a run.
    """
    _check_unique("seeds", list(seeds))
    _check_unique("variant names", [v.name for v in variants])
    if existing not in EXISTING_RUNS:
        raise ValueError(f"existing must be one of {EXISTING_RUNS}, got {existing!r}")
    out_dir = Path(out_dir).absolute()
    commands, held = [], []
    for variant in variants:
        for seed in seeds:
            run_dir = out_dir / variant.name / f"seed_{seed}"
            argv = [sys.executable, "-m", recipe_module(recipe), "--preset", preset]
            argv += ["--seed", str(seed), "--out", str(run_dir), "--no-progress"]
            results = held_results(run_dir)
            if results:
                held.append(run_dir)
                resumable = existing == "resume" and CHECKPOINT_FILE in results
                argv.append("--resume" if resumable else "--overwrite")
            commands.append((run_dir, argv + override_args(variant.overrides)))
    if held and existing == "refuse":
        shown = ", ".join(str(d) for d in held[:3]) + (", ..." if len(held) > 3 else "")
        raise ValueError(f"{len(held)} run directories already hold a run ({shown}): pass "
                         "--resume to continue them (those without a checkpoint start over), "
                         "--overwrite to start them all over, or another --out")
    return commands


def run_sweep(
    recipe: str,
    seeds: Sequence[int],
    variants: Sequence[Variant] | None = None,
    *,
    out_dir: str | Path,
    preset: str = "default",
    workers: int = 2,
    ray_address: str | None = None,
    show_progress: bool = True,
    existing: str = "refuse",
) -> pd.DataFrame:
    """Runs every (variant, seed) of a recipe, then summarises them with :func:`aggregate`.

    Args:
        recipe: as for :func:`sweep_commands`.
        seeds: the seeds each variant runs with.
        variants: the config variants (default: one variant ``default`` without overrides).
        out_dir: the sweep directory; see the module docstring for its layout.
        preset: the recipe preset all runs start from.
        workers: how many runs go at once locally. Ignored with Ray, where each run
            reserves one CPU of the cluster and the cluster's size sets the pace.
        ray_address: run on Ray: ``"local"`` starts a throwaway cluster, ``"auto"`` or
            ``"HOST:PORT"`` joins one, whose nodes need this Python at the same path and
            ``out_dir`` on a shared filesystem. Ray is initialised here unless it already
            is, and shut down at the end if it was initialised here.
        show_progress: show a progress bar over the runs.
        existing: what to do with runs already in ``out_dir``, as for :func:`sweep_commands`.

    Returns:
        The summary table (see :func:`aggregate`).

    Raises:
        ValueError: as :func:`sweep_commands` and :func:`check_recipe_options`, before any
            run starts.
        SweepError: after aggregating the runs that produced metrics, if any run exited
            with a non-zero code; each failure is also logged as it happens.
    """
    variants = list(variants) if variants is not None else [Variant("default")]
    commands = sweep_commands(recipe, seeds, variants, out_dir, preset, existing)
    check_recipe_options(recipe, preset, {name for v in variants for name in v.overrides})
    run = _run_on_ray(commands, ray_address) if ray_address else _run_locally(commands, workers)
    returncodes = {}
    with progress(total=len(commands), enabled=show_progress, desc="sweep") as bar:
        for index, returncode in run:
            returncodes[index] = returncode
            if returncode != 0:
                run_dir = commands[index][0]
                logger.error(
                    "run %s failed with exit code %d; see %s",
                    run_dir,
                    returncode,
                    run_dir / LOG_FILE,
                )
            bar.update(1)
    labels = [(v.name, s) for v in variants for s in seeds]
    results = [
        RunResult(variant, seed, run_dir, returncodes[i])
        for i, ((variant, seed), (run_dir, _)) in enumerate(zip(labels, commands, strict=True))
    ]
    failures = [r for r in results if r.returncode != 0]
    summary = aggregate(out_dir) if len(failures) < len(results) else None
    if failures:
        raise SweepError(failures, summary)
    return summary


def check_recipe_options(recipe: str, preset: str, fields: set[str]) -> None:
    """Refuse, before any run starts, a recipe module that does not exist, and a preset or
    config fields that its ``--help`` does not list (where the help lists the presets).

    Raises:
        ValueError: naming the module, the preset or the fields.
    """
    module = recipe_module(recipe)
    try:
        found = importlib.util.find_spec(module) is not None
    except (ModuleNotFoundError, ValueError):  # a parent package that does not exist
        found = False
    if not found:
        recipes = importlib.import_module("recipes")
        known = sorted(info.name for info in pkgutil.iter_modules(recipes.__path__)
                       if not info.name.startswith("_"))
        raise ValueError(f"no recipe module {module!r}; the recipes are {', '.join(known)}")
    shown = subprocess.run([sys.executable, "-m", module, "--help"], stdin=subprocess.DEVNULL,
                           capture_output=True, text=True, env={**os.environ, "COLUMNS": "1000"})
    if shown.returncode != 0:
        raise ValueError(f"{module} --help failed with exit code {shown.returncode}: "
                         + " ".join(shown.stderr.strip().splitlines()[-3:]))
    options = set(re.findall(r"(?<![\w-])--([a-z0-9][a-z0-9-]*)", shown.stdout))
    unknown = sorted(name for name in fields if name.replace("_", "-") not in options)
    if unknown:
        raise ValueError(f"{module} has no option for the field(s) {', '.join(unknown)} "
                         "(see its --help)")
    presets = re.search(r"--preset \{([^}]*)\}", shown.stdout)
    if presets and preset not in presets.group(1).split(","):
        raise ValueError(f"{module} has no preset {preset!r}; its presets: {presets.group(1)}")


def run_command(run_dir: Path, argv: list[str], threads: int = 1) -> int:
    """Runs one command with its output in ``run_dir/log.txt``; returns its exit code.

    Unless the run resumes (``--resume`` in ``argv``), a ``metrics.csv`` left in ``run_dir``
    by an earlier sweep is deleted first, so a run started over that fails before logging
    cannot pass off old numbers as its own. The run is marked finished
    (:func:`pipeline.run_dir.mark_finished`) when the command exits with code 0, and not
    before: an earlier mark is removed first. The run's math libraries get ``threads`` threads
    (``OMP_NUM_THREADS``, unless the caller's environment sets it): parallel runs that each
    spawn a thread per core slow each other down many times.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    if "--resume" not in argv:
        (run_dir / METRICS_FILE).unlink(missing_ok=True)
    (run_dir / FINISHED_FILE).unlink(missing_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", str(threads))}
    with open(run_dir / LOG_FILE, "wb") as log:
        returncode = subprocess.run(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                    env=env).returncode
    if returncode == 0:
        mark_finished(run_dir)
    return returncode


def _run_locally(
    commands: Sequence[tuple[Path, list[str]]], workers: int
) -> Iterator[tuple[int, int]]:
    """Runs the commands, ``workers`` at a time; yields (index, exit code) as they end."""
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    with ThreadPoolExecutor(max_workers=workers) as pool:
        threads = max(1, (os.cpu_count() or 1) // workers)
        futures = {pool.submit(run_command, *command, threads): i
                   for i, command in enumerate(commands)}
        for future in as_completed(futures):
            yield futures[future], future.result()


def _run_on_ray(
    commands: Sequence[tuple[Path, list[str]]], address: str
) -> Iterator[tuple[int, int]]:
    """Runs the commands as Ray tasks of one CPU each; yields (index, exit code) as they end."""
    try:
        import ray
    except ImportError as error:
        raise ImportError(
            "running a sweep on Ray needs the ray package: pip install 'oprl[ray]'"
        ) from error
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address)
    try:
        task = ray.remote(num_cpus=1)(run_command)
        pending = {task.remote(*command): i for i, command in enumerate(commands)}
        while pending:
            (done,), _ = ray.wait(list(pending), num_returns=1)
            yield pending.pop(done), ray.get(done)
    finally:
        if started_here:
            ray.shutdown()


def aggregate(out_dir: str | Path) -> pd.DataFrame:
    """Summarises ``out_dir/*/seed_*/metrics.csv`` over seeds; writes the tables and plots.

    For every variant, numeric metric and step it computes ``n``, ``mean``, ``std``
    (ddof=1) and the 95% t-interval; where a run repeats a step, its last value of each
    metric counts. Writes ``summary.csv``, ``final.csv``, ``runs.csv`` and one PNG per
    ``eval/...`` metric to ``out_dir`` (layout in the module docstring). Runs that stopped
    early (a failed run's partial metrics) count at the steps they reached, as ``n`` and the
    ``finished`` column of ``runs.csv`` show.

    Returns:
        The summary table, sorted by variant, metric and step.

    Raises:
        ValueError: ``out_dir`` holds no run metrics.
    """
    out_dir = Path(out_dir)
    runs = _load_runs(out_dir)
    values = _long_values(runs)
    summary = summarize(values)
    summary.to_csv(out_dir / "summary.csv", index=False)
    final_values(summary).to_csv(out_dir / "final.csv", index=False)
    run_values(values, _finished_runs(out_dir)).to_csv(out_dir / "runs.csv", index=False)
    _plot_eval_metrics(runs, out_dir)
    return summary


def summarize(values: pd.DataFrame) -> pd.DataFrame:
    """Per (variant, metric, step) statistics over seeds of a long table of values.

    ``values`` has the columns ``variant, seed, metric, step, value``; the result has
    :data:`SUMMARY_COLUMNS`.
    """
    grouped = values.groupby(["variant", "metric", STEP], sort=True)["value"]
    stats = grouped.agg(n="count", mean="mean", median="median", std="std").reset_index()
    stats["ci95_low"], stats["ci95_high"] = t_interval(
        stats["mean"].to_numpy(), stats["std"].to_numpy(), stats["n"].to_numpy()
    )
    return stats[SUMMARY_COLUMNS]


def final_values(summary: pd.DataFrame) -> pd.DataFrame:
    """The row of each (variant, metric) at its last step."""
    last = summary.groupby(["variant", "metric"], sort=True)[STEP].idxmax()
    return summary.loc[last].reset_index(drop=True)


def run_values(values: pd.DataFrame, finished: Collection[tuple[str, int]]) -> pd.DataFrame:
    """Per (variant, seed, metric) figures of each run of a long table of values.

    ``values`` has the columns ``variant, seed, metric, step, value``, ``finished`` the
    (variant, seed) of the runs that finished; the result has :data:`RUN_COLUMNS` (see the
    module docstring), sorted by variant, seed and metric.
    """
    ordered = values.sort_values(["variant", "seed", "metric", STEP], kind="stable")
    grouped = ordered.groupby(["variant", "seed", "metric"], sort=True)
    stats = grouped.agg(last_step=(STEP, "last"), n=("value", "count"),
                        final=("value", "last"), mean_over_run=("value", "mean"),
                        min=("value", "min"), max=("value", "max"))
    table = stats.reset_index()
    table["finished"] = [(variant, seed) in finished
                         for variant, seed in zip(table["variant"], table["seed"], strict=True)]
    return table[RUN_COLUMNS]


def parse_vary(specs: Sequence[str]) -> list[Variant]:
    """Variants from ``FIELD=V1,V2,...`` specs: the cartesian product of their values.

    Values stay strings, which the recipe's CLI parses. A variant is named like
    ``lr=0.001,batch_size=64``; no specs give the single variant ``default``.

    Raises:
        ValueError: a malformed spec, a field varied twice, or a repeated value.
    """
    if not specs:
        return [Variant("default")]
    axes = [_parse_vary_spec(spec) for spec in specs]
    _check_unique("--vary fields", [name for name, _ in axes])
    variants = []
    for values in itertools.product(*(values for _, values in axes)):
        pairs = [(name, value) for (name, _), value in zip(axes, values, strict=True)]
        variants.append(Variant(",".join(f"{n}={v}" for n, v in pairs), dict(pairs)))
    return variants


def main(argv: Sequence[str] | None = None) -> int:
    """The ``python -m pipeline.sweep`` entry point; returns the exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        variants = parse_vary(args.vary)
    except ValueError as error:
        parser.error(str(error))
    existing = "resume" if args.resume else "overwrite" if args.overwrite else "refuse"
    try:
        run_sweep(
            args.recipe,
            args.seeds,
            variants,
            out_dir=args.out,
            preset=args.preset,
            workers=args.workers,
            ray_address=args.ray,
            show_progress=not args.no_progress,
            existing=existing,
        )
    except ValueError as error:
        parser.error(str(error))
    except SweepError as error:
        print(error, file=sys.stderr)
        return 1
    print(f"summary written to {Path(args.out) / 'summary.csv'}")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.sweep",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run a recipe over seeds and config variants, then aggregate the metrics\n"
        "into OUT/summary.csv, OUT/final.csv, OUT/runs.csv (each run's final value, mean\n"
        "over the run, minimum and maximum of every metric) and OUT/eval_*.png.",
        epilog="example:\n"
        "  python -m pipeline.sweep online_baselines --seeds 0 1 2 --preset smoke \\\n"
        "      --out runs/online --vary algo=td3,sac --vary batch_size=64,256\n"
        "a tuple field's value lists its items with spaces: --vary 'state_factor=3 3,10 10'",
    )
    parser.add_argument("recipe",
                        help="recipe name under recipes/ (e.g. online_baselines) or module path")
    parser.add_argument(
        "--seeds", type=int, nargs="+", required=True, metavar="S", help="seeds to run"
    )
    parser.add_argument("--preset", default="default", help="recipe preset (default: default)")
    parser.add_argument("--out", type=Path, required=True, help="sweep output directory")
    parser.add_argument(
        "--workers", type=int, default=2, help="local runs at once (default: 2; not with --ray)"
    )
    parser.add_argument("--ray", metavar="ADDRESS", help="run on Ray: 'local', 'auto' or HOST:PORT")
    parser.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="FIELD=V1,V2,...",
        help="config field and values to try; repeat for the cartesian product "
        "(variant names like lr=0.001)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    earlier = parser.add_mutually_exclusive_group()
    earlier.add_argument("--resume", action="store_true", help="continue the runs already in "
                         "OUT from their checkpoints (runs without one start over)")
    earlier.add_argument("--overwrite", action="store_true",
                         help="start the runs already in OUT over (their results are lost)")
    return parser


def _parse_vary_spec(spec: str) -> tuple[str, list[str]]:
    """``"batch-size=32,64"`` -> ``("batch_size", ["32", "64"])``."""
    name, sep, values_text = spec.partition("=")
    values = values_text.split(",")
    if not sep or not _FIELD.fullmatch(name) or "" in values:
        raise ValueError(f"--vary {spec!r} is not FIELD=V1,V2,... with non-empty values")
    _check_unique(f"values of --vary {name}", values)
    return name.replace("-", "_"), values


def _check_unique(what: str, items: Sequence[Any]) -> None:
    """Raises ValueError if ``items`` is empty or repeats an item."""
    if not items:
        raise ValueError(f"no {what} given")
    repeated = sorted({str(x) for x in items if items.count(x) > 1})
    if repeated:
        raise ValueError(f"repeated {what}: {', '.join(repeated)}")


def _run_dirs(out_dir: Path) -> Iterator[tuple[tuple[str, int], Path]]:
    """``(variant, seed)`` and folder of each ``out_dir/VARIANT/seed_S``, sorted by path."""
    for run_dir in sorted(out_dir.glob("*/seed_*")):
        match = _SEED_DIR.fullmatch(run_dir.name)
        if match:
            yield (run_dir.parent.name, int(match.group(1))), run_dir


def _load_runs(out_dir: Path) -> dict[tuple[str, int], pd.DataFrame]:
    """Each run's metrics by (variant, seed), one row per step (last value per metric)."""
    runs = {}
    for run, run_dir in _run_dirs(out_dir):
        path = run_dir / METRICS_FILE
        if path.is_file():
            runs[run] = read_metrics(path).groupby(STEP, sort=True).last()
    if not runs:
        raise ValueError(f"no run metrics under {out_dir} (expected VARIANT/seed_S/metrics.csv)")
    return runs


def _finished_runs(out_dir: Path) -> set[tuple[str, int]]:
    """(variant, seed) of the runs under ``out_dir`` marked finished."""
    return {run for run, run_dir in _run_dirs(out_dir) if is_finished(run_dir)}


def _long_values(runs: dict[tuple[str, int], pd.DataFrame]) -> pd.DataFrame:
    """The numeric metric values of all runs as rows ``variant, seed, metric, step, value``."""
    parts = []
    for (variant, seed), frame in runs.items():
        numeric = frame.select_dtypes(include=np.number)
        long = numeric.reset_index().melt(id_vars=STEP, var_name="metric", value_name="value")
        parts.append(long.dropna(subset=["value"]).assign(variant=variant, seed=seed))
    return pd.concat(parts, ignore_index=True)


def _plot_eval_metrics(runs: dict[tuple[str, int], pd.DataFrame], out_dir: Path) -> None:
    """One PNG per ``eval/...`` metric, a curve per variant over the seeds that logged it."""
    metrics = sorted({m for frame in runs.values() for m in frame.columns if m.startswith("eval/")})
    for metric in metrics:
        groups: dict[str, list[pd.DataFrame]] = {}
        for (variant, _), frame in runs.items():
            if metric in frame.columns and frame[metric].notna().any():
                groups.setdefault(variant, []).append(frame.reset_index())
        labels, common = variant_labels(list(groups))
        title = f"{metric} ({', '.join(common)})" if common else metric
        png = out_dir / (re.sub(r"[^A-Za-z0-9_.-]", "_", metric) + ".png")
        plot_learning_curves(list(groups.values()), metric, out_png=png, labels=labels,
                             title=title)


def variant_labels(names: Sequence[str]) -> tuple[list[str], list[str]]:
    """Short legend labels for variant names like ``algo=td3bc,lr=0.001``.

    Returns each name without the ``FIELD=VALUE`` items that every name holds, and those
    common items (in the first name's order), so a figure's legend shows what differs and
    its title what is shared. A name left without items keeps its full form, as does a lone
    variant (nothing is common to take out of one curve's label).
    """
    items = [name.split(",") for name in names]
    if len(items) < 2:
        return list(names), []
    common = [item for item in items[0] if all(item in other for other in items[1:])]
    labels = [",".join(i for i in parts if i not in common) or name
              for parts, name in zip(items, names, strict=True)]
    return labels, common


if __name__ == "__main__":
    sys.exit(main())

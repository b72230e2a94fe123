"""One figure across methods: a metric against a config field (dataset size, demonstrations).

Reads the runs that sweeps wrote (``OUT/<variant>/seed_<s>/`` with ``metrics.csv`` and
``config.json``), takes each run's metric at a given step (its last row by default) and
summarises the seeds per value of ``field`` (read from each run's resolved config): median,
quartiles, mean, and every seed's value. Online learners can be drawn on the same axes as
curves of the metric against their own step (environment steps), so "n transitions of
offline data" and "n transitions of interaction" line up.

A method is ``LABEL=DIR[:KEY=VALUE,...][@STEP][#METRIC]``: the runs under ``DIR`` whose config
has those values, at ``STEP``, read in ``METRIC`` instead of the figure's metric (offline DDPG's
``eval/return_best``, say); the same label given twice pools the runs of both sweeps (two
runs of one label, value and seed are refused). CLI::

    python -m pipeline.compare --field dataset_size --metric eval/return_mean \\
        --method "NOPG-D=runs/nopg_sizes" --method "TD3+BC=runs/baselines:algo=td3bc@5000" \\
        --curve "TD3 (online)=runs/online:algo=td3" --out results/cartpole_sizes

writes ``OUT.csv`` (one row per method and value) and ``OUT.png``.

Only finished runs are read: a run folder without ``finished.json`` (a run still going,
stopped or failed; :mod:`pipeline.run_dir`) among a method's runs is an error that names it,
so that a figure never mixes a half-trained run with finished ones unnoticed.
``--include-unfinished`` reads such runs as far as they got (and a sweep made before
``pipeline.sweep`` wrote the mark).

A figure can be redrawn from what earlier runs left in ``results/`` when their run folders are
gone: ``--table OUT.csv`` takes the rows of an earlier summary as they are, and a curve whose
``DIR`` ends in ``.csv`` is a glob of metrics files, one per seed (no config filter)::

    python -m pipeline.compare --field dataset_size --table results/cartpole_sizes.csv \\
        --curve "TD3 (online)=results/online_cartpole_td3_seed*_metrics.csv" \\
        --out results/cartpole_sizes
"""

from __future__ import annotations

import argparse
import glob
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.logging import STEP, read_metrics, series_colors
from pipeline.run_dir import FINISHED_FILE, is_finished

TABLE_COLUMNS = ["method", "value", "n", "median", "q25", "q75", "mean", "seeds", "values"]
_SPEC = re.compile(r"^(?P<label>[^=]+)=(?P<dir>[^:@#]+)(?::(?P<filter>[^@#]*))?"
                   r"(?:@(?P<step>\d+))?(?:#(?P<metric>.+))?$")


@dataclass(frozen=True)
class Source:
    """Runs under ``directory`` whose config matches ``where``, read at ``step`` (None: last),
    in ``metric`` (None: the figure's)."""

    label: str
    directory: Path
    where: dict[str, str] = field(default_factory=dict)
    step: int | None = None
    metric: str | None = None


def parse_source(spec: str) -> Source:
    """``LABEL=DIR[:KEY=VALUE,...][@STEP][#METRIC]`` as a :class:`Source`.

    Raises:
        ValueError: for a spec of another shape.
    """
    match = _SPEC.match(spec)
    if match is None:
        raise ValueError(f"expected LABEL=DIR[:KEY=VALUE,...][@STEP][#METRIC], got {spec!r}")
    where = {}
    for pair in filter(None, (match["filter"] or "").split(",")):
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"filter {pair!r} of {spec!r} is not KEY=VALUE")
        where[key] = value
    step = None if match["step"] is None else int(match["step"])
    return Source(match["label"].strip(), Path(match["dir"]), where, step, match["metric"])


def runs_of(source: Source, *,
            include_unfinished: bool = False) -> list[tuple[dict, pd.DataFrame]]:
    """``(config, metrics)`` of each run of ``source`` (sorted by path); runs not marked
    finished are refused unless ``include_unfinished``.

    Raises:
        FileNotFoundError: if no run under the directory matches.
        ValueError: if a matching run is not marked finished and not ``include_unfinished``.
    """
    runs, unfinished = [], []
    for config_path in sorted(source.directory.glob("*/seed_*/config.json")):
        config = json.loads(config_path.read_text())["config"]
        metrics_path = config_path.with_name("metrics.csv")
        if not metrics_path.is_file():
            continue
        if all(str(config.get(key)) == value for key, value in source.where.items()):
            runs.append((config, read_metrics(metrics_path)))
            if not is_finished(config_path.parent):
                unfinished.append(config_path.parent.relative_to(source.directory).as_posix())
    if not runs:
        raise FileNotFoundError(f"no run under {source.directory} matches "
                                f"{source.where or 'any config'}")
    if unfinished and not include_unfinished:
        shown = ", ".join(unfinished[:3]) + (f" and {len(unfinished) - 3} more"
                                             if len(unfinished) > 3 else "")
        raise ValueError(f"{len(unfinished)} of the {len(runs)} runs of {source.label!r} under "
                         f"{source.directory} have no {FINISHED_FILE} (going, stopped or failed, "
                         f"or swept before the mark existed): {shown}; pass "
                         "--include-unfinished to read them as far as they got")
    return runs


def value_at(metrics: pd.DataFrame, metric: str, step: int | None) -> float:
    """``metric`` at ``step`` (the last row when None).

    Raises:
        KeyError: if the run has no such column or never logged that step.
    """
    if metric not in metrics:
        raise KeyError(f"no column {metric!r}; the runs log {sorted(metrics.columns)}")
    rows = metrics if step is None else metrics[metrics[STEP] == step]
    if rows.empty:
        raise KeyError(f"no row at step {step}; logged steps {metrics[STEP].tolist()}")
    return float(rows[metric].iloc[-1])


def summarise(sources: Sequence[Source], field_name: str, metric: str, *,
              include_unfinished: bool = False) -> pd.DataFrame:
    """One row per (method, value of ``field_name``): the seeds' values of ``metric``
    (``include_unfinished`` as for :func:`runs_of`)."""
    values: dict[tuple[str, float], dict[int, float]] = {}
    for source in sources:
        for config, metrics in runs_of(source, include_unfinished=include_unfinished):
            by_seed = values.setdefault((source.label, float(config[field_name])), {})
            seed = int(config["seed"])
            value = value_at(metrics, source.metric or metric, source.step)
            if seed in by_seed:
                raise ValueError(f"two runs of {source.label!r} at {field_name}="
                                 f"{config[field_name]} have seed {seed} (the second under "
                                 f"{source.directory}): narrow the source with :KEY=VALUE or "
                                 "give the sweeps different labels")
            by_seed[seed] = value
    order: dict[str, int] = {}
    for source in sources:
        order.setdefault(source.label, len(order))
    rows = []
    for (label, value), by_seed in sorted(values.items(), key=lambda kv: (order[kv[0][0]],
                                                                          kv[0][1])):
        seeds = sorted(by_seed)
        sample = np.array([by_seed[s] for s in seeds])
        rows.append({"method": label, "value": value, "n": len(sample),
                     "median": float(np.median(sample)),
                     "q25": float(np.quantile(sample, 0.25)),
                     "q75": float(np.quantile(sample, 0.75)), "mean": float(sample.mean()),
                     "seeds": ";".join(map(str, seeds)),
                     "values": ";".join(f"{v:.6g}" for v in sample)})
    return pd.DataFrame(rows, columns=TABLE_COLUMNS)


def read_table(path: Path) -> pd.DataFrame:
    """The rows of an earlier summary (``OUT.csv`` of this tool).

    Raises:
        FileNotFoundError: if there is no such file.
        KeyError: if it lacks a column of :data:`TABLE_COLUMNS`.
    """
    if not path.is_file():
        raise FileNotFoundError(f"no summary table {path}")
    table = pd.read_csv(path, dtype={"seeds": str, "values": str})
    missing = [column for column in TABLE_COLUMNS if column not in table]
    if missing:
        raise KeyError(f"{path} is not a summary of pipeline.compare: it lacks the columns "
                       f"{missing}")
    return table[TABLE_COLUMNS]


def combine(tables: Sequence[pd.DataFrame]) -> pd.DataFrame:
    """The tables' rows in one, each method's rows together (methods in order of first
    appearance) and sorted by value, so that a label given both to ``--table`` rows and to
    ``--method`` runs draws one line.

    Raises:
        ValueError: if two rows share a method and a value.
    """
    table = pd.concat(tables, ignore_index=True)
    repeated = table[table.duplicated(["method", "value"], keep=False)]
    if not repeated.empty:
        pairs = sorted(set(zip(repeated["method"], repeated["value"], strict=True)))
        raise ValueError(f"two rows of one method and value {pairs}: drop one from the "
                         "--table file or give the --method another label")
    order = {label: index for index, label in enumerate(dict.fromkeys(table["method"]))}
    return (table.assign(_order=table["method"].map(order))
            .sort_values(["_order", "value"], kind="stable")
            .drop(columns="_order").reset_index(drop=True))


def metrics_of(source: Source, *, include_unfinished: bool = False) -> list[pd.DataFrame]:
    """Each run's metrics: the runs under a sweep folder (``include_unfinished`` as for
    :func:`runs_of`), or the files matched by a ``DIR`` that ends in ``.csv`` (a glob:
    absolute, or relative to the working directory).

    Raises:
        ValueError: for a config filter on metrics files (they carry no config), or a run not
            marked finished, as :func:`runs_of`.
        FileNotFoundError: if nothing matches.
    """
    if source.directory.suffix != ".csv":
        return [metrics for _, metrics in runs_of(source, include_unfinished=include_unfinished)]
    if source.where:
        raise ValueError(f"{source.label}: metrics files carry no config to filter by "
                         f"{source.where}")
    paths = sorted(Path(name) for name in glob.glob(str(source.directory)))
    if not paths:
        raise FileNotFoundError(f"no metrics file matches {source.directory}")
    return [read_metrics(path) for path in paths]


def curves(sources: Sequence[Source], metric: str, *,
           include_unfinished: bool = False) -> dict[str, pd.DataFrame]:
    """Per label: the median and quartiles of ``metric`` over seeds at each step
    (``include_unfinished`` as for :func:`runs_of`)."""
    result = {}
    for source in sources:
        series = [metrics.set_index(STEP)[source.metric or metric]
                  for metrics in metrics_of(source, include_unfinished=include_unfinished)]
        frame = pd.concat(series, axis=1)
        result[source.label] = pd.DataFrame({"median": frame.median(axis=1),
                                             "q25": frame.quantile(0.25, axis=1),
                                             "q75": frame.quantile(0.75, axis=1),
                                             "n": frame.count(axis=1)})
    return result


def plot(table: pd.DataFrame, online: dict[str, pd.DataFrame], out_png: Path, *,
         field_name: str, metric: str, title: str, reference: dict[str, float]) -> Path:
    """Medians (interquartile bars) against the field, online curves, reference lines; every
    method and curve in its own colour (:func:`series_colors`)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5), layout="constrained")
    ax = fig.add_subplot()
    methods = list(table.groupby("method", sort=False))
    colors = iter(series_colors(len(methods) + len(online)))
    for label, part in methods:
        ax.errorbar(part["value"], part["median"],
                    yerr=[part["median"] - part["q25"], part["q75"] - part["median"]],
                    marker="o", capsize=3, color=next(colors),
                    label=f"{label} (n = {int(part['n'].min())}-{int(part['n'].max())} seeds)")
    for label, curve in online.items():
        color = next(colors)
        ax.plot(curve.index, curve["median"], linestyle="--", color=color,
                label=f"{label} vs environment steps ({int(curve['n'].max())} seeds)")
        ax.fill_between(curve.index, curve["q25"], curve["q75"], color=color, alpha=0.15)
    for label, value in reference.items():
        ax.axhline(value, color="grey", linestyle=":", linewidth=1)
        ax.annotate(label, (1, value), xycoords=("axes fraction", "data"), ha="right",
                    va="bottom", fontsize=8, color="grey")
    ax.set_xscale("log")
    ax.set_xlabel(f"{field_name} (offline) / environment steps (online)" if online
                  else field_name)
    ax.set_ylabel(f"{metric}: median over seeds, interquartile range")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.savefig(out_png, dpi=120)
    return out_png


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--field", required=True, help="Config field on the x axis.")
    parser.add_argument("--metric", default="eval/return_mean", help="Metric on the y axis.")
    parser.add_argument("--method", action="append", default=[],
                        help="LABEL=DIR[:KEY=VALUE,...][@STEP][#METRIC] (repeatable).")
    parser.add_argument("--table", action="append", default=[], type=Path,
                        help="An earlier OUT.csv whose rows are drawn as they are "
                             "(repeatable; before the --method rows).")
    parser.add_argument("--curve", action="append", default=[],
                        help="LABEL=DIR[:KEY=VALUE,...] or LABEL=GLOB.csv (metrics files, "
                             "one per seed): an online learner's curve.")
    parser.add_argument("--reference", action="append", default=[],
                        help="LABEL=VALUE: a horizontal reference line.")
    parser.add_argument("--include-unfinished", action="store_true",
                        help="Also read runs without finished.json (going, stopped, failed), "
                             "as far as they got.")
    parser.add_argument("--title", default="", help="Figure title.")
    parser.add_argument("--out", required=True, type=Path, help="Writes OUT.csv and OUT.png.")
    args = parser.parse_args(argv)
    if not args.method and not args.table:
        parser.error("give at least one --method or --table")
    try:
        tables = [read_table(path) for path in args.table]
        if args.method:
            tables.append(summarise([parse_source(s) for s in args.method], args.field,
                                    args.metric, include_unfinished=args.include_unfinished))
        table = combine(tables)
        online = curves([parse_source(s) for s in args.curve], args.metric,
                        include_unfinished=args.include_unfinished)
        reference = {label: float(value) for label, _, value in
                     (r.rpartition("=") for r in args.reference)}
    except (ValueError, KeyError, FileNotFoundError) as err:
        parser.error(str(err))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # OUT + suffix, not with_suffix: a name such as "range0.5_methods" keeps its dot
    table.to_csv(f"{args.out}.csv", index=False)
    plot(table, online, Path(f"{args.out}.png"), field_name=args.field, metric=args.metric,
         title=args.title, reference=reference)
    print(table.to_string(index=False))
    return table


if __name__ == "__main__":
    main()

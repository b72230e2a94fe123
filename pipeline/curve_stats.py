"""Figures of mean learning curves over seeds: those that ``results/README.md`` quotes of a plot.

A method is ``LABEL=GLOB``, the metrics files of its seeds (one file per seed). Its mean curve
is the mean over seeds of ``--metric`` at each step all its runs share (as
:func:`pipeline.logging.plot_learning_curves` draws it), and of that curve this writes, one
row per figure::

    label, seeds, figure, value

with the figures ``mean[LO,HI]``, ``min[LO,HI]`` and ``max[LO,HI]`` of the mean curve over
the steps ``LO <= step <= HI`` of each ``--window LO HI``, and ``first_above[T]``, the first
step at which the mean curve exceeds ``T``, for each ``--above T`` (empty when it never
does). ``--png`` draws the curves with their 95% t-bands, labelled ``LABEL (N seeds)``. CLI::

    python -m pipeline.curve_stats "BDQN=results/odqn_acrobot_bdqn_seed*_metrics.csv" \\
        "ODQN=results/odqn_acrobot_odqn_seed*_metrics.csv" --window 0 40000 \\
        --window 75000 250000 --above -110 --out results/odqn_acrobot_seeds_curve_stats.csv \\
        --png results/odqn_acrobot_seeds.png

prints the table and writes it to ``--out`` when given.
"""

from __future__ import annotations

import argparse
import glob
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from pipeline.config import write_text_atomic
from pipeline.errors import InputError, run_cli
from pipeline.logging import aligned_curves, plot_learning_curves

__all__ = ["FIGURE_COLUMNS", "CurveStatsError", "curve_figures", "mean_curve", "method_files"]

FIGURE_COLUMNS = ["label", "seeds", "figure", "value"]


class CurveStatsError(InputError):
    """A method that names no metrics files, a label given twice, or a window with no step."""


def method_files(spec: str) -> tuple[str, list[Path]]:
    """``LABEL=GLOB`` -> the label and its files in natural order (``seed2`` before ``seed10``).

    Raises:
        CurveStatsError: if the spec has no label or the glob matches no file.
    """
    label, sep, pattern = spec.partition("=")
    if not sep or not label:
        raise CurveStatsError(f"a method is LABEL=GLOB, got {spec!r}")
    files = [Path(name) for name in glob.glob(pattern)]
    if not files:
        raise CurveStatsError(f"no metrics files match {pattern!r} (method {label!r})")
    return label, sorted(files, key=lambda path: _natural_key(str(path)))


def _natural_key(name: str) -> list[int | str]:
    """``"seed10.csv"`` -> ``["seed", 10, ".csv"]``: digit runs compare as numbers."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def mean_curve(files: Sequence[Path], metric: str, label: str) -> pd.Series:
    """The mean over the runs of ``files`` of ``metric``, indexed by the steps all share."""
    return aligned_curves(list(files), metric, label).mean(axis=1)


def curve_figures(curve: pd.Series, windows: Sequence[tuple[int, int]],
                  thresholds: Sequence[float], label: str) -> dict[str, float]:
    """The figures of one mean curve (see the module docstring), in the order given.

    Raises:
        CurveStatsError: if a window has ``LO > HI`` or holds no step of the curve.
    """
    figures: dict[str, float] = {}
    for lo, hi in windows:
        if lo > hi:
            raise CurveStatsError(f"window [{lo}, {hi}] is empty: LO > HI")
        inside = curve[(curve.index >= lo) & (curve.index <= hi)]
        if inside.empty:
            raise CurveStatsError(f"the curve of {label!r} has no step in [{lo}, {hi}]; its "
                                  f"steps run from {curve.index.min()} to {curve.index.max()}")
        figures[f"mean[{lo},{hi}]"] = float(inside.mean())
        figures[f"min[{lo},{hi}]"] = float(inside.min())
        figures[f"max[{lo},{hi}]"] = float(inside.max())
    for threshold in thresholds:
        above = curve.index[curve.to_numpy() > threshold]
        figures[f"first_above[{threshold:g}]"] = float(above[0]) if len(above) else float("nan")
    return figures


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    parser = argparse.ArgumentParser(prog="python -m pipeline.curve_stats", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("methods", nargs="+", metavar="LABEL=GLOB",
                        help="a method's metrics files, one per seed")
    parser.add_argument("--metric", default="eval/return_mean",
                        help="the column to average (default: eval/return_mean)")
    parser.add_argument("--window", nargs=2, type=int, action="append", default=[],
                        metavar=("LO", "HI"), help="steps LO <= step <= HI (repeatable)")
    parser.add_argument("--above", type=float, action="append", default=[], metavar="T",
                        help="first step the mean curve exceeds T (repeatable)")
    parser.add_argument("--out", type=Path, help="write the figures to this CSV")
    parser.add_argument("--png", type=Path, help="draw the curves into this PNG")
    parser.add_argument("--title", help="the plot's title (default: the metric)")
    args = parser.parse_args(argv)
    methods = dict(method_files(spec) for spec in args.methods)
    if len(methods) < len(args.methods):
        labels = [spec.partition("=")[0] for spec in args.methods]
        raise CurveStatsError(f"a method label is given twice: {labels}")
    rows = []
    for label, files in methods.items():
        try:
            curve = mean_curve(files, args.metric, label)
        except ValueError as error:
            raise CurveStatsError(str(error)) from None
        for figure, value in curve_figures(curve, args.window, args.above, label).items():
            rows.append({"label": label, "seeds": len(files), "figure": figure, "value": value})
    table = pd.DataFrame(rows, columns=FIGURE_COLUMNS)
    if args.out:
        write_text_atomic(args.out, table.to_csv(index=False, float_format="%.4f"))
    if args.png:
        plot_learning_curves(list(methods.values()), args.metric, out_png=args.png,
                             labels=[f"{label} ({len(files)} seeds)"
                                     for label, files in methods.items()],
                             title=args.title)
    print(table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    return table


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])

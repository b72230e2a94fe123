"""Statistics over seeds of per-seed tables: the figures that ``results/README.md`` quotes.

A per-seed table has one row per run: one or more columns that name the method (``algo``,
``variant``), a ``seed`` column and the run's figures (``final``, ``mean_over_run``, ...), as
``results/odqn_acrobot_seeds.csv`` or the ``runs.csv`` of :mod:`pipeline.sweep`. For each method
(the rows that share the ``--by`` columns) and each figure column this writes one row::

    group, column, n, mean, median, std, se, min, max, seeds

with ``std`` the sample standard deviation (ddof 1, undefined for one seed), ``se = std /
sqrt(n)`` the standard error of the mean and ``seeds`` the seeds read, as ranges (``0-29;31``).
``--paired A B`` adds the rows of group ``A - B``: the same statistics of the differences, seed
by seed, over the seeds both have, and ``--paired-only`` keeps those rows alone. ``--seeds``
keeps the given seeds and ranges alone. CLI::

    python -m pipeline.seed_stats results/odqn_acrobot_seeds.csv --by algo \\
        --columns final mean_over_run --paired odqn bdqn \\
        --out results/odqn_acrobot_seeds_stats.csv

prints the table and writes it to ``--out`` when given. Several tables, each given as
``LABEL=PATH``, are read as one: a group's name is then ``LABEL:GROUP``, so that methods run
in different sweeps pair seed by seed::

    python -m pipeline.seed_stats default=results/odqn_acrobot_seeds.csv \\
        heads11=results/odqn_acrobot_heads11_seeds.csv --by algo \\
        --paired heads11:odqn default:odqn --paired-only
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.config import write_text_atomic
from pipeline.errors import InputError, run_cli

__all__ = ["STATS_COLUMNS", "SeedTableError", "paired_stats", "parse_seeds", "read_seed_table",
           "read_seed_tables", "seed_ranges", "seed_stats"]

STATS_COLUMNS = ["group", "column", "n", "mean", "median", "std", "se", "min", "max", "seeds"]
SEED = "seed"


class SeedTableError(InputError):
    """A per-seed table that cannot be summarised: a missing column, a figure that is not a
    number, a seed given twice for one group, an unknown group."""


def read_seed_table(path: str | Path, by: Sequence[str], columns: Sequence[str]) -> pd.DataFrame:
    """The table at ``path`` with a ``group`` column (the ``by`` values joined by commas), its
    ``seed`` column and the figure ``columns``.

    Raises:
        SeedTableError: if there is no such file, it lacks a column, a seed is not an
            integer, a figure is not a finite number, or a group has a seed twice.
    """
    path = Path(path)
    if not path.is_file():
        raise SeedTableError(f"no per-seed table {path}")
    table = pd.read_csv(path)
    missing = [name for name in [*by, SEED, *columns] if name not in table]
    if missing:
        raise SeedTableError(f"{path} lacks the columns {missing}; it has {list(table.columns)}")
    if not pd.api.types.is_integer_dtype(table[SEED]):
        raise SeedTableError(f"{path}: the seed column holds {table[SEED].dtype}, not integers")
    group = table[list(by)].astype(str).agg(",".join, axis=1)
    out = pd.DataFrame({"group": group, SEED: table[SEED]})
    for name in columns:
        values = pd.to_numeric(table[name], errors="coerce")
        bad = table.loc[~np.isfinite(values.to_numpy(dtype=float)), SEED].tolist()
        if bad:
            raise SeedTableError(f"{path}: column {name!r} is not a finite number for the "
                                 f"seeds {bad}")
        out[name] = values.astype(float)
    repeated = out[out.duplicated(["group", SEED], keep=False)]
    if not repeated.empty:
        pairs = sorted(set(zip(repeated["group"], repeated[SEED], strict=True)))
        raise SeedTableError(f"{path}: a group has a seed twice {pairs}")
    return out


def read_seed_tables(specs: Sequence[str], by: Sequence[str],
                     columns: Sequence[str]) -> pd.DataFrame:
    """The tables of ``specs`` as one :func:`read_seed_table` table: a lone ``PATH``, or
    ``LABEL=PATH`` items whose groups are renamed ``LABEL:GROUP``. A spec that names an
    existing file is a path, even with an ``=`` in it.

    Raises:
        SeedTableError: if several tables are given without a label each, a label is empty or
            given twice, or a table cannot be read (see :func:`read_seed_table`).
    """
    split = [_split_table_spec(spec) for spec in specs]
    if len(split) == 1 and split[0][0] is None:
        return read_seed_table(split[0][1], by, columns)
    labels = [label for label, _ in split if label is not None]
    if len(labels) < len(split):
        raise SeedTableError(f"give each of several tables as LABEL=PATH, got {list(specs)}")
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:
        raise SeedTableError(f"the table labels {repeated} are given twice")
    tables = []
    for label, (_, path) in zip(labels, split, strict=True):
        table = read_seed_table(path, by, columns)
        tables.append(table.assign(group=f"{label}:" + table["group"]))
    return pd.concat(tables, ignore_index=True)


def _split_table_spec(spec: str) -> tuple[str | None, Path]:
    """``LABEL=PATH`` -> ``(LABEL, PATH)``; a spec without ``=``, or naming a file, is a path."""
    label, sep, path = spec.partition("=")
    if not sep or Path(spec).is_file():
        return None, Path(spec)
    if not label:
        raise SeedTableError(f"empty label in {spec!r}; a labelled table is LABEL=PATH")
    return label, Path(path)


def _stats(group: str, column: str, seeds: Iterable[int], values: np.ndarray) -> dict:
    n = len(values)
    std = float(values.std(ddof=1)) if n > 1 else math.nan
    return {"group": group, "column": column, "n": n, "mean": float(values.mean()),
            "median": float(np.median(values)), "std": std, "se": std / math.sqrt(n),
            "min": float(values.min()), "max": float(values.max()),
            "seeds": seed_ranges(seeds)}


def seed_stats(table: pd.DataFrame, columns: Sequence[str]) -> pd.DataFrame:
    """One row of :data:`STATS_COLUMNS` per group (in order of first appearance) and column,
    of a table from :func:`read_seed_table`."""
    rows = []
    for group, rows_of_group in table.groupby("group", sort=False):
        for column in columns:
            rows.append(_stats(str(group), column, rows_of_group[SEED],
                               rows_of_group[column].to_numpy()))
    return pd.DataFrame(rows, columns=STATS_COLUMNS)


def paired_stats(table: pd.DataFrame, columns: Sequence[str], first: str,
                 second: str) -> pd.DataFrame:
    """The rows of group ``"first - second"``: statistics of ``first``'s figure minus
    ``second``'s, seed by seed, over the seeds both groups have.

    Raises:
        SeedTableError: if a group is not in the table or the two share no seed.
    """
    groups = list(dict.fromkeys(table["group"]))
    unknown = [name for name in (first, second) if name not in groups]
    if unknown:
        raise SeedTableError(f"no group {unknown} to pair; the groups are {groups}")
    a = table[table["group"] == first].set_index(SEED)
    b = table[table["group"] == second].set_index(SEED)
    common = a.index.intersection(b.index).sort_values()
    if common.empty:
        raise SeedTableError(f"groups {first!r} and {second!r} share no seed")
    return pd.DataFrame([_stats(f"{first} - {second}", column, common,
                                (a.loc[common, column] - b.loc[common, column]).to_numpy())
                         for column in columns], columns=STATS_COLUMNS)


def seed_ranges(seeds: Iterable[int]) -> str:
    """Sorted seeds as ranges of consecutive ones: ``[0, 1, 2, 5, 7, 8]`` -> ``"0-2;5;7-8"``."""
    spans: list[list[int]] = []
    for seed in sorted(int(s) for s in seeds):
        if spans and seed == spans[-1][1] + 1:
            spans[-1][1] = seed
        else:
            spans.append([seed, seed])
    return ";".join(str(lo) if lo == hi else f"{lo}-{hi}" for lo, hi in spans)


def parse_seeds(specs: Sequence[str]) -> list[int]:
    """Seeds and inclusive ranges, ``["0-2", "5"]`` -> ``[0, 1, 2, 5]``.

    Raises:
        SeedTableError: if an item is neither an integer nor ``LO-HI`` with ``LO <= HI``.
    """
    seeds: list[int] = []
    for spec in specs:
        lo, dash, hi = spec.partition("-")
        try:
            first, last = int(lo), int(hi if dash else lo)
        except ValueError:
            raise SeedTableError(f"seeds are integers or ranges LO-HI, got {spec!r}") from None
        if first > last:
            raise SeedTableError(f"empty seed range {spec!r}")
        seeds.extend(range(first, last + 1))
    return seeds


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    parser = argparse.ArgumentParser(prog="python -m pipeline.seed_stats", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tables", nargs="+", metavar="TABLE",
                        help="per-seed CSV table: PATH, or LABEL=PATH each of several")
    parser.add_argument("--by", nargs="+", default=["algo"],
                        help="columns that name a group (default: algo)")
    parser.add_argument("--columns", nargs="+", default=["final", "mean_over_run"],
                        help="figure columns (default: final mean_over_run)")
    parser.add_argument("--seeds", nargs="+", metavar="S",
                        help="keep these seeds alone: integers or ranges LO-HI")
    parser.add_argument("--paired", nargs=2, action="append", default=[], metavar=("A", "B"),
                        help="add the statistics of A - B seed by seed (repeatable)")
    parser.add_argument("--paired-only", action="store_true",
                        help="write the --paired rows alone, not those of each group")
    parser.add_argument("--out", type=Path, help="write the statistics to this CSV")
    args = parser.parse_args(argv)
    if args.paired_only and not args.paired:
        parser.error("--paired-only needs at least one --paired A B")
    table = read_seed_tables(args.tables, args.by, args.columns)
    if args.seeds:
        table = table[table[SEED].isin(parse_seeds(args.seeds))]
        if table.empty:
            raise SeedTableError(f"{' '.join(args.tables)} has none of the seeds {args.seeds}")
    paired = [paired_stats(table, args.columns, a, b) for a, b in args.paired]
    groups = [] if args.paired_only else [seed_stats(table, args.columns)]
    stats = pd.concat([*groups, *paired], ignore_index=True)
    if args.out:
        write_text_atomic(args.out, stats.to_csv(index=False, float_format="%.4f"))
    print(stats.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    return stats


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])

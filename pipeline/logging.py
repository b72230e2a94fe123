"""Metrics logging: a crash-safe CSV logger, a robust reader, learning-curve plots, progress bars.

Crash safety of :class:`CSVLogger`
----------------------------------
The logger keeps every row in memory (as already formatted text) and the file is changed
in only two ways:

* a row whose keys are all known columns is appended with a single ``os.write`` of the
  complete line, terminating ``\\n`` included;
* a row that brings a new column (and the creation or truncation of the file) rewrites
  the whole file into a temporary file in the same directory, which then atomically
  replaces the old one with ``os.replace``.

A process killed at any moment therefore leaves either the old or the new version of a
rewrite, plus appended lines that are whole: data handed to ``write`` lives in the kernel's
page cache and survives the death of the process, and a write of one short line is not
split by a kill in practice. (Linux checks for a fatal signal only between page-sized
chunks, so a line that straddles a page boundary could in theory be cut short; such a
line lacks its ``\\n``, and :func:`read_metrics` drops it.)

``fsync`` is not needed against a killed process, only against a crash of the operating
system or a power cut, and it costs milliseconds per call, so appended rows are not
synced one by one. The logger syncs the temporary file before each rewrite replaces the
old file (so a power cut cannot publish an empty file) and syncs the file on
:meth:`CSVLogger.close`.
"""

from __future__ import annotations

import csv
import io
import math
import numbers
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import pandas as pd
from tqdm import tqdm

STEP = "step"

RunLike: TypeAlias = str | Path | pd.DataFrame


class CSVLogger:
    """Writes one CSV row of metrics per :meth:`log` call, crash-safely.

    The first column is ``step``; the other columns are the metric names in the order
    they were first seen. A row without some column leaves the cell empty, which reads
    back as NaN. Values are written with ``repr``, so they read back bit-identical.

    Args:
        path: the CSV file; its parent directories are created.
        resume_step: ``None`` starts a fresh file, replacing any existing one. An integer
            keeps the existing file's rows with ``step <= resume_step`` (rows logged after
            the last checkpoint of a killed run are dropped) and appends after them; a
            missing file then starts fresh.

    Use it as a context manager, or call :meth:`close`.
    """

    def __init__(self, path: str | Path, resume_step: int | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._columns: list[str] = [STEP]
        self._lines: list[list[str]] = []
        self._last_step: int | None = None
        self._fd: int | None = None
        if resume_step is not None and self.path.exists():
            self._load(_check_step(resume_step))
        self._rewrite()

    @property
    def columns(self) -> list[str]:
        """The file's columns: ``step`` then the metric names in first-seen order."""
        return list(self._columns)

    @property
    def last_step(self) -> int | None:
        """The step of the last row in the file, or ``None`` if it has no rows."""
        return self._last_step

    def log(self, step: int, metrics: Mapping[str, Any]) -> None:
        """Writes one row: ``step`` and the given metrics (any real number, NaN allowed).

        Raises:
            TypeError: a metric name is not a string or a value is not a real number.
            ValueError: ``step`` is smaller than the previous row's, a metric is named
                ``step`` or ``""``, or the logger is closed.
        """
        if self._fd is None:
            raise ValueError(f"cannot log to {self.path}: the logger is closed")
        step = _check_step(step)
        if self._last_step is not None and step < self._last_step:
            raise ValueError(
                f"steps must be non-decreasing: got step {step} after step {self._last_step}"
            )
        cells = {_check_name(name): _format_value(name, value) for name, value in metrics.items()}
        new_columns = [name for name in cells if name not in self._columns]
        self._columns.extend(new_columns)
        line = [str(step)] + [cells.get(name, "") for name in self._columns[1:]]
        self._lines.append(line)
        self._last_step = step
        if new_columns:
            self._rewrite()
        else:
            _write_all(self._fd, _encode_line(line))

    def close(self) -> None:
        """Syncs the file to disk and closes it; calling it again does nothing."""
        if self._fd is not None:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> CSVLogger:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _load(self, resume_step: int) -> None:
        """Reads the existing file's rows with ``step <= resume_step``, cells kept verbatim."""
        rows = list(csv.reader(io.StringIO(_complete_text(self.path))))
        if not rows or rows[0][:1] != [STEP]:
            raise ValueError(f"cannot resume {self.path}: its first column is not {STEP!r}")
        self._columns = rows[0]
        for line in filter(None, rows[1:]):
            step = int(line[0])
            if step > resume_step:
                break
            self._lines.append(line)
            self._last_step = step

    def _rewrite(self) -> None:
        """Atomically replaces the file with the header and all rows, then appends to it."""
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o666)
        try:
            _write_all(fd, _encode_header(self._columns))
            width = len(self._columns)
            padded = (line + [""] * (width - len(line)) for line in self._lines)
            _write_all(fd, b"".join(_encode_line(line) for line in padded))
            os.fsync(fd)
            os.replace(tmp, self.path)
        except BaseException:
            os.close(fd)
            tmp.unlink(missing_ok=True)
            raise
        if self._fd is not None:
            os.close(self._fd)
        self._fd = fd


def read_metrics(path: str | Path) -> pd.DataFrame:
    """Reads a metrics CSV, dropping a trailing line that lacks its newline (a torn write).

    Raises:
        ValueError: the file has no complete header line.
    """
    text = _complete_text(Path(path))
    if not text:
        raise ValueError(f"{path} has no complete header line; it is not a metrics CSV")
    return pd.read_csv(io.StringIO(text))


def t_interval(
    mean: np.ndarray, std: np.ndarray, n: np.ndarray, level: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """Student-t confidence interval ``mean ± t(level, n-1) * std / sqrt(n)``, elementwise.

    ``std`` is the sample standard deviation (ddof=1); the bounds are NaN where ``n < 2``.
    """
    from scipy.stats import t  # imported here: scipy.stats takes ~1.5 s to import

    n = np.asarray(n, dtype=float)
    dof = np.where(n >= 2, n - 1, np.nan)
    half = t.ppf(0.5 + level / 2, dof) * np.asarray(std, dtype=float) / np.sqrt(n)
    return np.asarray(mean) - half, np.asarray(mean) + half


def series_colors(count: int) -> list[tuple[float, float, float, float]]:
    """``count`` distinct RGBA colours (the default cycle repeats after 10): up to 20,
    ``tab20``'s ten dark colours (those of the default ``tab10``) and then its ten light ones;
    evenly spaced ``turbo`` beyond."""
    from matplotlib import colormaps

    if count <= 20:
        return [colormaps["tab20"](2 * i if i < 10 else 2 * (i - 10) + 1) for i in range(count)]
    return [colormaps["turbo"](i / (count - 1)) for i in range(count)]


def plot_learning_curves(
    runs: Sequence[Sequence[RunLike]],
    metric: str = "eval/return_mean",
    *,
    out_png: str | Path,
    labels: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Plots one curve per group of runs: the mean over its seeds and a 95% t-interval band,
    each group in its own colour (:func:`series_colors`).

    Args:
        runs: groups of runs; each group (one variant) holds the metrics CSV paths or
            DataFrames of its seeds. Per run, rows where ``metric`` is NaN are dropped
            (the last value counts where a step repeats); the runs of a group are
            aligned on the steps they all have. A group of one run gets no band.
        metric: the column to plot against ``step``.
        out_png: where to save the figure; parent directories are created.
        labels: one legend label per group (default ``group 0``, ``group 1``, ...).
        title: the figure title (default: the metric name).

    Returns:
        ``out_png`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: no groups, an empty group, a wrong number of labels, a run without the
            ``metric`` column, or a group whose runs share no step with a value.
    """
    # Imported here: matplotlib takes ~1 s to import. A bare Figure draws with the Agg
    # canvas and leaves pyplot's global backend and figure list alone.
    from matplotlib.figure import Figure

    if not runs:
        raise ValueError("plot_learning_curves needs at least one group of runs")
    labels = list(labels) if labels is not None else [f"group {i}" for i in range(len(runs))]
    if len(labels) != len(runs):
        raise ValueError(f"got {len(labels)} labels for {len(runs)} groups of runs")
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for group, label, color in zip(runs, labels, series_colors(len(runs)), strict=True):
        curves = aligned_curves(group, metric, label)
        mean, std, n = curves.mean(axis=1), curves.std(axis=1, ddof=1), curves.shape[1]
        ax.plot(curves.index, mean, label=label, color=color)
        if n > 1:
            low, high = t_interval(mean.to_numpy(), std.to_numpy(), np.full(len(mean), n))
            ax.fill_between(curves.index, low, high, color=color, alpha=0.25)
    ax.set_xlabel(STEP)
    ax.set_ylabel(metric)
    ax.set_title(title if title is not None else metric)
    ax.grid(alpha=0.3)
    ax.legend()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, format="png", dpi=120)
    return out_png


def progress(
    iterable: Iterable[Any] | None = None,
    *,
    total: int | None = None,
    enabled: bool = True,
    desc: str | None = None,
) -> tqdm:
    """A tqdm progress bar over ``iterable``, or for manual ``.update(n)`` calls.

    With ``enabled=False`` the bar prints nothing, but iterating it, ``.update`` and
    ``.set_postfix`` still work, so callers need no branches.
    """
    return tqdm(iterable, total=total, desc=desc, disable=not enabled, dynamic_ncols=True)


def aligned_curves(group: Sequence[RunLike], metric: str, label: str) -> pd.DataFrame:
    """The ``metric`` of each run of ``group`` as columns, indexed by the steps all share
    (sorted); ``label`` names the group in errors.

    Raises:
        ValueError: an empty group, a run without ``metric``, or runs that share no step with
            a value.
    """
    if not group:
        raise ValueError(f"group {label!r} has no runs")
    series = [_metric_series(run, metric) for run in group]
    curves = pd.concat(series, axis=1, join="inner", ignore_index=True).sort_index()
    if curves.empty:
        raise ValueError(f"the runs of group {label!r} share no step with a value of {metric!r}")
    return curves


def _metric_series(run: RunLike, metric: str) -> pd.Series:
    """One run's non-NaN values of ``metric`` indexed by step (last value of a repeated step)."""
    frame = run if isinstance(run, pd.DataFrame) else read_metrics(run)
    if metric not in frame.columns:
        where = "a DataFrame" if isinstance(run, pd.DataFrame) else str(run)
        raise ValueError(
            f"metric {metric!r} is missing from {where}; its columns are {list(frame.columns)}"
        )
    values = frame[[STEP, metric]].dropna(subset=[metric])
    return values.groupby(STEP)[metric].last()


def _complete_text(path: Path) -> str:
    """The file's text up to and including its last newline."""
    data = path.read_bytes()
    return data[: data.rfind(b"\n") + 1].decode("utf-8")


def _check_step(step: int) -> int:
    """``step`` as a Python int; bools and non-integers are rejected."""
    if isinstance(step, bool) or not hasattr(type(step), "__index__"):
        raise TypeError(f"step must be an integer, got {type(step).__name__} {step!r}")
    return int(step)


def _check_name(name: str) -> str:
    """A metric name: any non-empty string other than ``step``."""
    if not isinstance(name, str):
        raise TypeError(f"metric names must be strings, got {type(name).__name__} {name!r}")
    if name in ("", STEP):
        raise ValueError(f"{name!r} cannot be a metric name")
    return name


def _format_value(name: str, value: Any) -> str:
    """The CSV cell of a metric value: an integer as is, a float's exact ``repr``, empty for NaN."""
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, (str, bytes)):
        raise TypeError(f"metric {name!r} must be a real number, got {type(value).__name__}")
    try:
        number = float(value)
    except (TypeError, ValueError, RuntimeError) as error:
        raise TypeError(
            f"metric {name!r} must be a real number, got {type(value).__name__} {value!r}"
        ) from error
    return "" if math.isnan(number) else repr(number)


def _encode_header(columns: Sequence[str]) -> bytes:
    """The CSV header line, names quoted where they hold commas, quotes or newlines."""
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow(columns)
    return buffer.getvalue().encode("utf-8")


def _encode_line(cells: Sequence[str]) -> bytes:
    """One data line; its cells are numbers or empty, so they need no quoting."""
    return (",".join(cells) + "\n").encode("utf-8")


def _write_all(fd: int, data: bytes) -> None:
    """Writes all of ``data`` to ``fd``, continuing after short writes."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]

"""Training curves on disk: read a run's CSV as columns, write a matplotlib figure as a PNG
atomically (a reader polling the file during training never sees half a picture)."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np


BOOLEANS = {"True": 1.0, "False": 0.0}  # how Python writes a bool cell (population.csv's flag hyperparameters)


def cell_value(text: str) -> float:
    """A CSV cell as a number: a float, or a bool as 1 / 0; ValueError for anything else."""
    return BOOLEANS[text] if text in BOOLEANS else float(text)


def _parse_row(line: str, width: int) -> list[str] | None:
    """The values of one CSV line, or None when it is torn or garbled (not `width` numbers or bools)."""
    try:
        values = next(csv.reader([line]), [])
        if len(values) != width:
            return None
        for v in values:
            cell_value(v)
        return values
    except (csv.Error, ValueError):
        return None


def read_rows(csv_path: Path) -> tuple[list[str], list[dict[str, str]], list[int]]:
    """(header, the whole rows as dicts, the line numbers of rows dropped as torn or garbled).
    Every column is a number (or a bool); a row with too few or too many values, or one that is not a number
    (what a full disk or a power loss leaves at the end of the file), is dropped."""
    with open(csv_path, newline="", errors="replace") as f:
        lines = f.read().splitlines()
    if not lines:
        return [], [], []
    fields = next(csv.reader([lines[0]]), [])
    rows, dropped = [], []
    for number, line in enumerate(lines[1:], start=2):
        values = _parse_row(line, len(fields))
        if values is None:
            dropped.append(number)
        else:
            rows.append(dict(zip(fields, values)))
    return fields, rows, dropped


def read_columns(csv_path: Path) -> dict[str, np.ndarray] | None:
    """Every column of the CSV as a float array (torn rows left out), or None if it has no rows yet."""
    fields, rows, _ = read_rows(csv_path)
    if not rows:
        return None
    return {k: np.array([cell_value(r[k]) for r in rows]) for k in fields}


def truncate_rows(csv_path: Path, column: str, last: float) -> list[int]:
    """Drop the rows whose `column` exceeds `last` (on resume: what a killed run logged after its
    checkpoint) and any torn or garbled row; returns the line numbers of those torn rows. The file
    is rewritten to a temporary name and renamed over the old one."""
    if not csv_path.exists():
        return []
    fields, rows, dropped = read_rows(csv_path)
    if not fields:
        return dropped
    if column not in fields:
        raise ValueError(f"{csv_path}: no {column!r} column in its header {','.join(fields)[:200]}")
    tmp = csv_path.with_name(csv_path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerows(r for r in rows if float(r[column]) <= last)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, csv_path)
    return dropped


def new_figure(ncols: int, figsize: tuple[float, float], nrows: int = 1):
    """(figure, axes) from a headless matplotlib (imported here: only plotting needs it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(nrows, ncols, figsize=figsize)


def finish_axes(axes, xlabel: str):
    """The x label, a legend and a light grid on every axis."""
    for ax in axes:
        ax.set_xlabel(xlabel)
        ax.legend()
        ax.grid(alpha=0.3)


def save_png(fig, png_path: Path):
    import matplotlib.pyplot as plt

    fig.tight_layout()
    tmp = png_path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, png_path)

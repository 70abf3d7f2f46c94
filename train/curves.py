"""Training curves on disk: read a run's CSV as columns, write a matplotlib figure as a PNG
atomically (a reader polling the file during training never sees half a picture)."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np


def read_columns(csv_path: Path) -> dict[str, np.ndarray] | None:
    """Every column of the CSV as a float array, or None if it has no rows yet."""
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def truncate_rows(csv_path: Path, column: str, last: float):
    """Drop the rows whose `column` exceeds `last` (on resume: what a killed run logged after its checkpoint)."""
    if not csv_path.exists():
        return
    with open(csv_path, newline="") as f:
        reader = csv.DictReader(f)
        fields, rows = reader.fieldnames, [r for r in reader if float(r[column]) <= last]
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerows(rows)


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

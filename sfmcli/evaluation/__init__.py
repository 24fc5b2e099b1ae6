"""Benchmarks: relative pose (`pose`) and HPatches homography (`hpatches`) evaluation of the methods in
`methods`, with metrics in `metrics` and a feature cache in `cache`.

This module holds the report writers both benchmarks share: `write_json`, `write_csv` and `plot_curves`
(all atomic: a failed write never leaves a half-written file).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence

from sfmcli.io import atomic_write


def _finite_or_none(value):
    """JSON has no nan/inf: turn them into null, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    return value


def write_json(path: str | os.PathLike, data: Mapping) -> None:
    """Write `data` as indented JSON (nan / inf become null)."""
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(_finite_or_none(dict(data)), indent=2) + "\n")


def write_csv(path: str | os.PathLike, header: Sequence[str], rows: Sequence[Sequence]) -> None:
    """Write a CSV file with one header row and `rows`."""
    with atomic_write(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows(rows)


def plot_curves(path: str | os.PathLike, xs: Sequence[float], curves: Mapping[str, Sequence[float]],
                xlabel: str, ylabel: str, title: str) -> None:
    """Draw one line per entry of `curves` (name -> y values at `xs`) into a PNG with matplotlib (Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=120)
    for name, ys in curves.items():
        ax.plot(xs, ys, marker="o" if len(xs) <= 12 else None, markersize=3, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_xlim(min(xs), max(xs))
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    try:
        with atomic_write(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)

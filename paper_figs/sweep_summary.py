"""A sweep's summary: median and interquartile range over seeds per grid cell.

    safe-pilco summarize SWEEP_DIR                      # writes SWEEP_DIR/summary.csv
    python paper_figs/sweep_summary.py SWEEP_DIR [--out DIR] [--format png pdf] [--dpi 150]

One panel per metric (violating steps over the learned episodes, return of the last learned
episode, learned episode of the first success (1 = the first after the random rollouts); a cell whose median seed never succeeded is
drawn at the top edge as "never"); one point per grid cell with its IQR as an error bar. Reads
only ``summary.csv``, so it also works on a copy of that file without the runs.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from safe_pilco.plotting import save_figure

PANELS = [
    ("violations", "violating steps (learned episodes)"),
    ("final_return", "return of the last learned episode"),
    ("first_success", "learned episode of the first success"),
]
FIXED = {"members", "done", "failed", "success_seeds"}


def read_summary(path: Path | str) -> tuple[list[str], list[dict[str, str]]]:
    """The grid keys and rows of a ``summary.csv`` (a file, or a sweep folder holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / "summary.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no summary (run `safe-pilco summarize SWEEP_DIR` first)")
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        fields = list(reader.fieldnames or [])
    keys = [f for f in fields if f not in FIXED and not f.endswith(("_median", "_q25", "_q75"))]
    return keys, rows


def _value(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def plot_summary(path: Path | str) -> tuple[Figure, dict[str, Any]]:
    """The figure and its data: ``labels`` (one per cell) and, per metric, ``(median, q25, q75)``
    arrays as read from the file."""
    keys, rows = read_summary(path)
    labels = [", ".join(f"{k}={r[k]}" for k in keys) or "all" for r in rows]
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.6), layout="constrained")
    data: dict[str, Any] = {"labels": labels}
    x = list(range(len(rows)))
    for ax, (metric, title) in zip(axes, PANELS, strict=True):
        med, lo, hi = ([_value(r[f"{metric}_{s}"]) for r in rows] for s in ("median", "q25", "q75"))
        data[metric] = (med, lo, hi)
        finite = [v for v in med + lo + hi if math.isfinite(v)]
        top = (max(finite) if finite else 1.0) * 1.15 + 1.0
        clip = [min(v, top) for v in med]
        # error bars from the median to each quartile (an infinite quartile ends at the top)
        err_lo, err_hi = [], []
        for m, a, b in zip(med, lo, hi, strict=True):
            finite_m = math.isfinite(m)
            err_lo.append(max(m - min(a, top), 0.0) if finite_m else 0.0)
            err_hi.append(max(min(b, top) - m, 0.0) if finite_m else 0.0)
        ax.errorbar(x, clip, yerr=[err_lo, err_hi], fmt="o", capsize=4, gid=f"{metric}_median")
        for xi, m in zip(x, med, strict=True):
            if math.isinf(m):
                ax.annotate("never", (xi, top), ha="center", va="bottom", fontsize=8)
        if metric != "final_return":  # counts: from 0, with room for "never" at the top
            ax.set_ylim(-0.04 * top, top * 1.1)
        ax.set_xmargin(0.15)
        ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(True, alpha=0.3)
    done = [f"{r['done']}/{r['members']}" for r in rows]
    fig.suptitle(f"median and IQR over seeds per grid cell (seeds done: {', '.join(done)})")
    return fig, data


def main(argv: Sequence[str] | None = None) -> int:
    """Draw the summary of the command line ``argv``'s sweep; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep", help="a sweep folder (with summary.csv) or a summary.csv")
    parser.add_argument("--out", default=None, help="output folder (default: the sweep folder)")
    parser.add_argument("--format", nargs="+", default=["png", "pdf"])
    parser.add_argument("--dpi", type=int, default=150)
    args = parser.parse_args(argv)
    source = Path(args.sweep)
    out = Path(args.out) if args.out else (source if source.is_dir() else source.parent)
    fig, _ = plot_summary(source)
    for path in save_figure(fig, out, "sweep_summary", formats=args.format, dpi=args.dpi):
        print(f"wrote {path}")
    plt.close(fig)
    return 0


if __name__ == "__main__":
    sys.exit(main())

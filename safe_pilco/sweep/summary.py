"""Summaries over seeds: median and IQR of each grid cell (``safe-pilco summarize``).

:func:`summarize` reads a sweep folder (its ``sweep.json``, ``sweep.csv`` and the members' own
``metrics.csv``) and writes ``DIR/summary.csv``; :func:`format_summary` is the table the command
prints. Quantiles treat a seed that never succeeded (``first_success = inf``) as the largest value
(:func:`quantile`). ``paper_figs/sweep_summary.py`` draws ``summary.csv``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..errors import RunDirectoryError
from ..experiment.config import ConfigError
from ..experiment.run_directory import RunDirectory, atomic_write_text
from .spec import SPEC_FILE, SweepError, SweepSpec, member_dir
from .status import as_float, episodes_done, read_index, run_metrics, total_episodes

#: The summary written by :func:`summarize` in the sweep folder.
SUMMARY_FILE = "summary.csv"
#: Metrics summarised over seeds by :func:`summarize` (median and interquartile range).
SUMMARY_METRICS = ["violations", "final_return", "first_success"]


def quantile(values: Sequence[float], q: float) -> float:
    """The ``q``-quantile with linear interpolation between order statistics (numpy's default,
    Hyndman-Fan type 7), where ``+inf`` values (never succeeded) are ordinary, largest values.

    ``x_(h)`` for ``h = (n - 1) q``: ``x_lo + (h - lo)(x_hi - x_lo)``, and ``x_lo`` when both
    neighbours are equal (so ``inf`` stays ``inf`` instead of ``inf - inf = nan``). ``nan`` when
    ``values`` is empty.

    Example:
        >>> quantile([1.0, 2.0, 3.0, 4.0], 0.25)  # h = 3 · 0.25 = 0.75: 1 + 0.75 · (2 - 1)
        1.75
        >>> quantile([1.0, float("inf"), float("inf")], 0.5), quantile([], 0.5)
        (inf, nan)
    """
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q: expected 0 <= q <= 1, got {q}")
    xs = sorted(float(v) for v in values if not math.isnan(float(v)))
    if not xs:
        return math.nan
    h = (len(xs) - 1) * q
    lo, hi = math.floor(h), math.ceil(h)
    a, b = xs[lo], xs[hi]
    if a == b or h == lo:
        return a
    if math.isinf(b):
        return math.inf
    return a + (h - lo) * (b - a)


def _cell_rows(rows: list[dict[str, Any]], grid_keys: Sequence[str]) -> dict[tuple, list[dict]]:
    cells: dict[tuple, list[dict]] = {}
    for row in rows:
        cells.setdefault(tuple(row.get(k, "") for k in grid_keys), []).append(row)
    return cells


def summarize(root: Path | str) -> list[dict[str, Any]]:
    """Median and interquartile range over seeds of each grid cell (writes ``DIR/summary.csv``).

    Members that are done are summarised from their own ``metrics.csv``; the status of the others
    comes from ``sweep.csv``. Columns: the grid keys, ``members``, ``done``, ``failed``, for each
    of ``violations``, ``final_return`` and ``first_success`` the ``_median``, ``_q25`` and
    ``_q75`` over the done seeds (``first_success``: the learned episode of a seed's first success,
    counted by :func:`~safe_pilco.experiment.run_directory.learned_episode` -- 1 is the first
    episode after the random rollouts --, ``inf`` for a seed that never succeeded), and
    ``success_seeds`` (done seeds with at least one successful learned episode).

    Example:
        >>> import json, tempfile
        >>> from safe_pilco.sweep.spec import SPEC_FILE, SweepSpec
        >>> with tempfile.TemporaryDirectory() as d:  # a sweep folder whose one member has not run
        ...     spec = SweepSpec("linear-cars", [], [("horizon", ["10"])], [0])
        ...     _ = (Path(d) / SPEC_FILE).write_text(json.dumps(spec.to_json()))
        ...     entry, = summarize(d)
        ...     written = (Path(d) / "summary.csv").exists()
        >>> entry["horizon"], entry["members"], entry["done"], written
        ('10', 1, 0, True)
    """
    root = Path(root)
    path = root / SPEC_FILE
    if not path.exists():
        raise SweepError(f"{root}: not a sweep folder (no {SPEC_FILE})")
    spec = SweepSpec.from_json(json.loads(path.read_text()))
    grid_keys = [k for k, _ in spec.grid]
    index = {r["member"]: r for r in read_index(root)}
    rows = []
    for member in spec.members():
        row: dict[str, Any] = {**dict(member.params), "seed": member.seed}
        run = member_dir(root, member)
        metrics = run_metrics(run)
        # done: all episodes in the checkpoint (the loop's own record), whatever the index says
        try:
            config_total: int | None = total_episodes(RunDirectory(run).read_config())
        except (ConfigError, RunDirectoryError):  # not started (no config.toml) or unreadable
            config_total = None
        if config_total is not None and episodes_done(run) >= config_total:
            row.update(status="done", **metrics)
        else:
            row.update(status=index.get(member.id, {}).get("status", "pending"))
        rows.append(row)
    out = []
    for cell, members in _cell_rows(rows, grid_keys).items():
        done = [m for m in members if m["status"] == "done"]
        entry: dict[str, Any] = dict(zip(grid_keys, cell, strict=True))
        entry.update(
            members=len(members),
            done=len(done),
            failed=sum(m["status"] == "failed" for m in members),
        )
        for metric in SUMMARY_METRICS:
            values = [as_float(m.get(metric)) for m in done]
            for name, q in (("median", 0.5), ("q25", 0.25), ("q75", 0.75)):
                entry[f"{metric}_{name}"] = quantile(values, q)
        entry["success_seeds"] = sum(as_float(m.get("successes")) > 0 for m in done)
        out.append(entry)
    fields = [*grid_keys, "members", "done", "failed"]
    fields += [f"{m}_{s}" for m in SUMMARY_METRICS for s in ("median", "q25", "q75")]
    fields.append("success_seeds")
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for entry in out:
        writer.writerow({k: _fmt(v) for k, v in entry.items()})
    atomic_write_text(root / SUMMARY_FILE, buffer.getvalue())
    return out


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return ""
        return "inf" if math.isinf(value) else f"{value:.6g}"
    return str(value)


def format_summary(entries: list[dict[str, Any]], grid_keys: Sequence[str]) -> str:
    """A plain-text table of :func:`summarize`'s entries: ``median [q25, q75]`` per metric.

    Example:
        >>> entry = {"horizon": "10", "members": 2, "done": 2, "success_seeds": 1,
        ...          "violations_median": 1.0, "violations_q25": 0.5, "violations_q75": 1.5,
        ...          "final_return_median": float("nan"), "final_return_q25": float("nan"),
        ...          "final_return_q75": float("nan"), "first_success_median": float("inf"),
        ...          "first_success_q25": 3.0, "first_success_q75": float("inf")}
        >>> print(format_summary([entry], ["horizon"]).splitlines()[-1].rstrip())
        10       2/2           1 [0.5, 1.5]  -             inf [3, inf]                     1/2
    """
    head = [
        *grid_keys,
        "done/members",
        "violations",
        "final return",
        "first success (learned episode)",
        "succ.",
    ]
    lines = [head]
    for e in entries:
        cells = []
        for metric in ("violations", "final_return", "first_success"):
            m, lo, hi = (e[f"{metric}_{s}"] for s in ("median", "q25", "q75"))
            cells.append("-" if math.isnan(m) else f"{_fmt(m)} [{_fmt(lo)}, {_fmt(hi)}]")
        lines.append(
            [
                *(str(e[k]) for k in grid_keys),
                f"{e['done']}/{e['members']}",
                *cells,
                f"{e['success_seeds']}/{e['done']}",
            ]
        )
    widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in lines
    )

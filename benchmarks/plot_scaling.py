"""Figure of the policy objective's scaling from ``bench_propagation.py``'s JSON files.

    python benchmarks/plot_scaling.py [--exact benchmarks/results/propagation.json]
        [--sparse benchmarks/results/propagation_sparse.json]
        [--horizon benchmarks/results/propagation_horizon.json] [--out docs/figures/scaling.png]

Three panels: time of one ``expected_cost()`` + backward against n (log-log; each exact-GP
implementation, each sparse M, and the TF/GPflow reference times), peak resident memory against
n, and time and memory against the horizon T. A file that is absent leaves its curves out; with
none of them the script exits with status 1 and says which files it looked for.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.figure import Figure

RESULTS = Path(__file__).parent / "results"
LABELS = {
    "fused": "exact, fused rollout (default)",
    "kernel": "exact, (n, n) kernel only",
    "torch": "exact, pure torch",
}


def _rows(path: Path | None) -> list[dict[str, Any]]:
    if path is None or not path.is_file():
        return []
    data = json.loads(path.read_text())
    rows = data.get("rows") if isinstance(data, dict) else None
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected bench_propagation.py's JSON (a 'rows' list)")
    return rows


def _reference(path: Path | None) -> dict[int, tuple[float, float]]:
    if path is None or not path.is_file():
        return {}
    meta = json.loads(path.read_text()).get("meta", {})
    return {
        int(n): (float(t), float(g)) for n, (t, g) in meta.get("reference_tf_s_gib", {}).items()
    }


def plot_scaling(
    exact: Path | Sequence[Path] | None, sparse: Path | None, horizon: Path | None
) -> tuple[Figure, dict[str, Any]]:
    """The figure and its data: per curve label, the ``(x, seconds, GiB)`` lists it draws.
    ``exact`` may be several JSON files (e.g. a run over n = 100–1000 and one at n = 3000)."""
    exact_files = [exact] if exact is None or isinstance(exact, Path) else list(exact)
    curves: dict[str, tuple[list[float], list[float], list[float]]] = {}

    def add(label: str, rows: list[dict[str, Any]], key: str) -> None:
        rows = sorted(rows, key=lambda r: r[key])
        curves[label] = (
            [float(r[key]) for r in rows],
            [float(r["median_s"]) for r in rows],
            [float(r["peak_rss_gib"]) for r in rows],
        )

    exact_rows = [r for f in exact_files for r in _rows(f) if r.get("model", "exact") == "exact"]
    for path_name in ("fused", "kernel", "torch"):
        rows = [r for r in exact_rows if r["path"] == path_name and r["horizon"] == 40]
        isas = sorted({r.get("isa", "-") for r in rows})
        for isa in isas:  # one curve per row pass of the kernel when several were timed
            label = LABELS[path_name] + (f", {isa}" if len(isas) > 1 else "")
            add(label, [r for r in rows if r.get("isa", "-") == isa], "n")
    for model in sorted({r["model"] for r in _rows(sparse) if r["model"].startswith("sparse-")}):
        add(
            f"sparse FITC, M = {model.split('-')[1]}",
            [r for r in _rows(sparse) if r["model"] == model],
            "n",
        )
    horizon_rows = [r for r in _rows(horizon) if r.get("model", "exact") == "exact"]
    if not curves and not horizon_rows:
        raise FileNotFoundError(
            f"no benchmark results among {exact}, {sparse}, {horizon} "
            "(run benchmarks/bench_propagation.py first)"
        )
    fig, (ax_t, ax_m, ax_h) = plt.subplots(1, 3, figsize=(14, 4.2), layout="constrained")
    for label, (n, secs, gib) in curves.items():
        ax_t.loglog(n, secs, "o-", label=label, gid=label)
        ax_m.semilogx(n, gib, "o-", label=label)
    ref = {n: v for f in exact_files for n, v in _reference(f).items()}
    if ref:
        ns = sorted(ref)
        ax_t.loglog(ns, [ref[n][0] for n in ns], "k^--", label="TF/GPflow PILCO (reference)")
        ax_m.semilogx(ns, [ref[n][1] for n in ns], "k^--", label="TF/GPflow PILCO (reference)")
    ax_t.set(
        xlabel="training transitions n",
        ylabel="s per expected_cost + backward",
        title="time (T = 40, D = 4, F = 1, RBF 50)",
    )
    ax_m.set(xlabel="training transitions n", ylabel="peak RSS (GiB)", title="memory")
    ax_t.legend(fontsize=7)
    ax_m.legend(fontsize=7)
    data: dict[str, Any] = {"curves": curves, "reference": ref}
    if horizon_rows:
        for n in sorted({r["n"] for r in horizon_rows}):
            rows = sorted((r for r in horizon_rows if r["n"] == n), key=lambda r: r["horizon"])
            T = [r["horizon"] for r in rows]
            ax_h.plot(T, [r["median_s"] for r in rows], "o-", label=f"time, n = {n}")
            data[f"horizon n={n}"] = (
                T,
                [r["median_s"] for r in rows],
                [r["peak_rss_gib"] for r in rows],
            )
            twin = ax_h.twinx()
            twin.plot(
                T, [r["peak_rss_gib"] for r in rows], "s:", color="C3", label=f"peak RSS, n = {n}"
            )
            twin.set_ylabel("peak RSS (GiB)")
            twin.legend(fontsize=7, loc="lower right")
        ax_h.set(xlabel="horizon T", ylabel="s", title="growth with the horizon (exact GP)")
        ax_h.legend(fontsize=7, loc="upper left")
    else:
        ax_h.set_axis_off()
    return fig, data


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--exact",
        type=Path,
        nargs="+",
        default=[RESULTS / "propagation.json", RESULTS / "propagation_n3000.json"],
    )
    parser.add_argument("--sparse", type=Path, default=RESULTS / "propagation_sparse.json")
    parser.add_argument("--horizon", type=Path, default=RESULTS / "propagation_horizon.json")
    parser.add_argument(
        "--out",
        type=Path,
        default=Path(__file__).parent.parent / "docs" / "figures" / "scaling.png",
    )
    parser.add_argument("--dpi", type=int, default=120)
    args = parser.parse_args(argv)
    try:
        fig, _ = plot_scaling(args.exact, args.sparse, args.horizon)
    except (FileNotFoundError, ValueError) as exc:
        print(f"plot_scaling: {exc}", file=sys.stderr)
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=args.dpi)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

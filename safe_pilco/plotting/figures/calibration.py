"""Figure ``calibration``: reliability diagram of the per-step predicted violation probabilities.

One column per constraint: observed violation frequency per bin of predicted probability, with
95 % Wilson intervals, and the bin counts. Script: ``paper_figs/calibration.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ...errors import FigureDataError
from ..labels import state_name
from ..runs import Run, RunLike, as_runs
from ..stats import wilson_interval
from ..style import PALETTE, FigureResult, new_figure, with_style


def _constraint_text(spec: dict[str, Any], config: dict[str, Any]) -> str:
    kind = spec.get("type", "?")
    if kind == "circle":
        names = ", ".join(state_name(config, d) for d in spec["dims"])
        c = ", ".join(f"{v:g}" for v in spec["center"])
        return f"circle on ({names}): centre ({c}), r = {spec['radius']:g}"
    if kind == "box":
        names = ", ".join(state_name(config, d) for d in spec["dims"])
        inside = "safe inside" if spec.get("safe_inside", True) else "unsafe inside"
        return f"box on ({names}), {inside}"
    return f"half-space a·x ≤ {spec.get('b', '?')}"


def _realised_violations(
    run: Run, arrays: dict[str, np.ndarray], K: int, L: int, outcome: str
) -> tuple[np.ndarray, str]:
    """``(L, K)`` booleans: was constraint ``k`` violated at step ``t`` (``t = 1..L``)."""
    g = arrays.get("constraint_values")
    if outcome in ("auto", "constraint_values") and g is not None and g.shape[1] == K:
        return np.asarray(g[:L] > 0), "constraint_values > 0"
    if outcome == "constraint_values":
        raise FigureDataError(
            f"{run.root}: episode files have no constraint_values with {K} columns",
            run_dir=run.root,
            missing="episodes/NNN.npz:constraint_values",
        )
    import torch

    from ...experiment.builders import build_constraints

    states = torch.as_tensor(arrays["states"][1 : L + 1], dtype=torch.float64)
    constraints = build_constraints(run.experiment, states.shape[1])
    return (
        np.stack([c.violated(states).numpy() for c in constraints], axis=1),
        "configured constraints at the realised states",
    )


def _calibration_edges(p: np.ndarray, bins: int, binning: str) -> np.ndarray:
    if binning == "uniform":
        return np.linspace(0.0, 1.0, bins + 1)
    positive = p[p > 0]
    low = max(float(positive.min()) if positive.size else 1e-8, 1e-8)
    first = math.floor(math.log10(low))
    return np.logspace(first, 0.0, 2 * (-first) + 1)


@with_style
def risk_calibration(
    runs: RunLike | Sequence[RunLike],
    *,
    bins: int = 10,
    binning: str = "auto",
    outcome: str = "auto",
) -> FigureResult:
    """Reliability diagram of the per-step violation probabilities, per constraint.

    Pools every learned episode of ``runs``: the predicted ``P(g_k(x_t) > 0)`` of step ``t``
    (``predicted_violation_prob``) against whether the realised state violated constraint ``k``
    (``outcome="auto"``: ``constraint_values > 0`` when the episode has one column per configured
    constraint, else the configured constraints evaluated at the realised states; or force
    ``"constraint_values"`` / ``"states"``). Bins: ``binning="uniform"``: ``bins`` equal-width
    bins on [0, 1]; ``"log"``: two bins per decade from the smallest positive prediction's decade
    (at least 1e-8; smaller values go in the first bin) to 1, on a log axis (Safe-PILCO's
    predictions are mostly tiny); ``"auto"``: uniform when some prediction reaches 0.2, else log.
    Points at the mean predicted probability of each bin with the observed frequency and its 95 %
    Wilson interval; bin counts below. Note ``constraint_values`` is the worst value over the ``subs``
    repeats of an action, so with ``subs > 1`` it counts violations between decision times that
    the per-step prediction does not cover.

    ``data``: ``per_constraint`` (one dict per constraint: ``edges``, ``counts``, ``positives``,
    ``mean_predicted``, ``frequency``, ``lo``, ``hi``, ``expected``, ``observed``), ``source``.
    """
    if binning not in ("auto", "uniform", "log"):
        raise ValueError(f"binning: expected 'auto', 'uniform' or 'log', got {binning!r}")
    if outcome not in ("auto", "constraint_values", "states"):
        raise ValueError(
            f"outcome: expected 'auto', 'constraint_values' or 'states', got {outcome!r}"
        )
    runs = as_runs(runs)
    preds: list[np.ndarray] = []
    obs: list[np.ndarray] = []
    sources: set[str] = set()
    K = None
    for run in runs:
        for e in run.learned_episodes():
            arrays = run.episode(e)
            if "predicted_violation_prob" not in arrays:
                continue
            p = np.asarray(arrays["predicted_violation_prob"], dtype=float)
            L = min(p.shape[0], int(arrays["actions"].shape[0]))
            if K is None:
                K = p.shape[1]
            o, source = _realised_violations(run, arrays, p.shape[1], L, outcome)
            preds.append(p[:L])
            obs.append(o)
            sources.add(source)
    if not preds or K is None:
        raise FigureDataError(
            f"{runs[0].root}: no learned episode in episodes/ has 'predicted_violation_prob' "
            "(a run without safety.constraints has none)",
            run_dir=runs[0].root,
            missing="episodes/NNN.npz:predicted_violation_prob",
        )
    P, V = np.clip(np.concatenate(preds), 0.0, 1.0), np.concatenate(obs).astype(bool)
    if binning == "auto":
        binning = "uniform" if P.max() >= 0.2 else "log"
    edges = _calibration_edges(P, bins, binning)
    log_x = binning == "log"
    specs = runs[0].experiment.safety.constraints
    fig = new_figure((4.4 * K + 0.6, 5.2))
    grid = fig.subplots(2, K, squeeze=False, sharex=True, gridspec_kw={"height_ratios": [3, 1.2]})
    per_constraint = []
    for k in range(K):
        ax, ax_n = grid[0, k], grid[1, k]
        p, o = P[:, k], V[:, k]
        nb = len(edges) - 1
        idx = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, nb - 1)
        counts = np.bincount(idx, minlength=nb)
        positives = np.bincount(idx, weights=o.astype(float), minlength=nb)
        sums = np.bincount(idx, weights=p, minlength=nb)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_pred = sums / counts
            freq = positives / counts
        lo, hi = wilson_interval(positives, counts)
        has = counts > 0
        x = np.maximum(mean_pred, edges[0] if log_x else 0.0)
        diag = np.geomspace(edges[0], 1.0, 200) if log_x else np.array([0.0, 1.0])
        ax.plot(diag, diag, ls="--", color=PALETTE["grey"], lw=1, label="perfect calibration")
        ax.errorbar(
            x[has],
            freq[has],
            yerr=np.clip(np.vstack([freq[has] - lo[has], hi[has] - freq[has]]), 0.0, None),
            fmt="o",
            color=PALETTE["blue"],
            label="observed frequency (95 % Wilson interval)",
            gid=f"reliability_{k}",
        )
        if log_x:
            ax.set_xscale("log")
            top = float(np.nanmax(np.concatenate([hi[has], [edges[-2]], x[has]])))
            ax.set_ylim(-0.03 * top, 1.08 * top)
            ax.set_xlim(edges[0], 1.0)
        else:
            ax.set_xlim(-0.02, 1.02)
            ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("observed violation frequency")
        title = _constraint_text(specs[k], runs[0].config) if k < len(specs) else f"constraint {k}"
        ax.set_title(
            f"{title}\nexpected violations Σp = {p.sum():.3g}, observed {int(o.sum())} "
            f"of {len(p)} steps",
            fontsize=9,
        )
        ax.legend(loc="upper left", fontsize=7.5)
        ax_n.stairs(
            counts,
            edges,
            fill=True,
            color=PALETTE["sky"],
            edgecolor=PALETTE["blue"],
            gid=f"counts_{k}",
        )
        ax_n.stairs(counts, edges, color=PALETTE["blue"], lw=0.8)
        if counts.max() > 0:
            ax_n.set_yscale("log")
        ax_n.set_xlabel("predicted violation probability" + (" (log scale)" if log_x else ""))
        ax_n.set_ylabel("steps per bin")
        per_constraint.append(
            {
                "edges": edges,
                "counts": counts,
                "positives": positives,
                "mean_predicted": mean_pred,
                "frequency": freq,
                "lo": lo,
                "hi": hi,
                "expected": float(p.sum()),
                "observed": int(o.sum()),
            }
        )
    source = sources.pop() if len(sources) == 1 else "mixed: " + "; ".join(sorted(sources))
    fig.suptitle(
        f"{runs[0].name} ({len(runs)} run{'s' if len(runs) > 1 else ''}): risk calibration of "
        f"{len(P)} predicted steps (outcome: {source})",
        fontsize=10,
    )
    return FigureResult(fig, {"per_constraint": per_constraint, "source": source})

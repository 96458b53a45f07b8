"""Figure ``calibration``: reliability diagram of the per-step predicted violation probabilities.

One column per constraint, one colour per group of runs: observed violation frequency per bin of
predicted probability, with 95 % Wilson intervals, and the bin counts. Script:
``paper_figs/calibration.py``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ...errors import FigureDataError
from ..labels import state_name
from ..runs import GroupsLike, Run, RunGroup, as_groups
from ..stats import wilson_interval
from ..style import PALETTE, FigureResult, group_color, new_figure, with_style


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


def _pooled(group: RunGroup, outcome: str) -> tuple[np.ndarray, np.ndarray, str] | None:
    """``(P (N, K), V (N, K), source)`` over every learned episode of the group, or None when
    no learned episode has predictions."""
    preds: list[np.ndarray] = []
    obs: list[np.ndarray] = []
    sources: set[str] = set()
    for run in group.runs:
        for e in run.learned_episodes():
            arrays = run.episode(e)
            if "predicted_violation_prob" not in arrays:
                continue
            p = np.asarray(arrays["predicted_violation_prob"], dtype=float)
            L = min(p.shape[0], int(arrays["actions"].shape[0]))
            o, source = _realised_violations(run, arrays, p.shape[1], L, outcome)
            preds.append(p[:L])
            obs.append(o)
            sources.add(source)
    if not preds:
        return None
    source = sources.pop() if len(sources) == 1 else "mixed: " + "; ".join(sorted(sources))
    return np.clip(np.concatenate(preds), 0.0, 1.0), np.concatenate(obs).astype(bool), source


@with_style
def risk_calibration(
    groups: GroupsLike,
    *,
    bins: int = 10,
    binning: str = "auto",
    outcome: str = "auto",
) -> FigureResult:
    """Reliability diagram of the per-step violation probabilities, per constraint and group.

    ``groups``: run directories (grouped by :func:`~safe_pilco.plotting.runs.group_runs`), a
    mapping ``label -> runs`` or :class:`~safe_pilco.plotting.runs.RunGroup` objects. Pools the
    learned episodes of each group's seeds (never across groups): the predicted
    ``P(g_k(x_t) > 0)`` of step ``t`` (``predicted_violation_prob``) against whether the
    realised state violated constraint ``k`` (``outcome="auto"``: ``constraint_values > 0``
    when the episode has one column per configured constraint, else the configured constraints
    evaluated at the realised states; or force ``"constraint_values"`` / ``"states"``). Bins:
    ``binning="uniform"``: ``bins`` equal-width bins on [0, 1] on linear axes; ``"log"``: two
    bins per decade from the smallest positive prediction's decade (at least 1e-8; smaller
    values go in the first bin) to 1, on log–log axes with equal decades, so that perfect
    calibration ``y = x`` is the straight diagonal (a bin with no violation observed is drawn
    as a ``v`` on the bottom edge, its bar reaching the 95 % upper bound); ``"auto"``: uniform
    when some prediction reaches 0.2, else log. Points at the mean predicted probability of each
    bin with the observed frequency and its 95 % Wilson interval; bin counts below; the legend
    gives each group's expected (Σp) and observed violations. Groups without predictions (no
    ``safety.constraints``) are named in the figure and left out; with none at all,
    :class:`~safe_pilco.errors.FigureDataError`. Note ``constraint_values`` is the worst value
    over the ``subs`` repeats of an action, so with ``subs > 1`` it counts violations between
    decision times that the per-step prediction does not cover.

    ``data``: ``groups`` (labels drawn), ``missing`` (labels without predictions),
    ``per_group``: label -> ``per_constraint`` (one dict per constraint: ``edges``, ``counts``,
    ``positives``, ``mean_predicted``, ``frequency``, ``lo``, ``hi``, ``expected``,
    ``observed``) and ``source``.
    """
    if binning not in ("auto", "uniform", "log"):
        raise ValueError(f"binning: expected 'auto', 'uniform' or 'log', got {binning!r}")
    if outcome not in ("auto", "constraint_values", "states"):
        raise ValueError(
            f"outcome: expected 'auto', 'constraint_values' or 'states', got {outcome!r}"
        )
    groups = as_groups(groups)
    pooled = {g.label: _pooled(g, outcome) for g in groups}
    drawn = [g for g in groups if pooled[g.label] is not None]
    missing = [g.label for g in groups if pooled[g.label] is None]
    if not drawn:
        root = groups[0].first.root
        raise FigureDataError(
            f"{root}: no learned episode in episodes/ has 'predicted_violation_prob' "
            "(a run without safety.constraints has none)",
            run_dir=root,
            missing="episodes/NNN.npz:predicted_violation_prob",
        )
    K = max(pooled[g.label][0].shape[1] for g in drawn)  # type: ignore[index]
    everything = np.concatenate([pooled[g.label][0].ravel() for g in drawn])  # type: ignore[index]
    if binning == "auto":
        binning = "uniform" if everything.max() >= 0.2 else "log"
    edges = _calibration_edges(everything, bins, binning)
    log_x = binning == "log"
    specs = drawn[0].experiment.safety.constraints
    fig = new_figure((min(4.4 * K + 0.6, 7.4), 6.2))
    grid = fig.subplots(2, K, squeeze=False, sharex=True, gridspec_kw={"height_ratios": [3, 1.1]})
    per_group: dict[str, dict[str, Any]] = {}
    nb = len(edges) - 1
    floor = edges[0]
    for k in range(K):
        ax, ax_n = grid[0, k], grid[1, k]
        diag = np.array([floor, 1.0]) if log_x else np.array([0.0, 1.0])
        ax.plot(diag, diag, ls="--", color=PALETTE["grey"], lw=1, label="perfect calibration")
        for i, group in enumerate(drawn):
            P, V, source = pooled[group.label]  # type: ignore[misc]
            if k >= P.shape[1]:
                continue
            color = group_color(i)
            p, o = P[:, k], V[:, k]
            idx = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, nb - 1)
            counts = np.bincount(idx, minlength=nb)
            positives = np.bincount(idx, weights=o.astype(float), minlength=nb)
            sums = np.bincount(idx, weights=p, minlength=nb)
            with np.errstate(invalid="ignore", divide="ignore"):
                mean_pred = sums / counts
                freq = positives / counts
            lo, hi = wilson_interval(positives, counts)
            has = counts > 0
            x = np.maximum(mean_pred, floor if log_x else 0.0)
            text = (
                f"{group.label}: expected Σp = {p.sum():.2g}, observed {int(o.sum())} "
                f"of {len(p)} steps"
            )
            if log_x:
                pos, zero = has & (positives > 0), has & (positives == 0)
                ax.errorbar(
                    x[pos],
                    freq[pos],
                    yerr=np.vstack(
                        [freq[pos] - np.maximum(lo[pos], floor), hi[pos] - freq[pos]]
                    ).clip(0.0),
                    fmt="o",
                    color=color,
                    label=text if pos.any() else None,
                    gid=f"reliability[{group.label}]{k}",
                )
                ax.errorbar(
                    x[zero],
                    np.full(int(zero.sum()), floor),
                    yerr=np.vstack([np.zeros(int(zero.sum())), hi[zero] - floor]).clip(0.0),
                    fmt="v",
                    mfc="white",
                    color=color,
                    label=None if pos.any() else text,
                    gid=f"reliability_zero[{group.label}]{k}",
                )
            else:
                ax.errorbar(
                    x[has],
                    freq[has],
                    yerr=np.clip(np.vstack([freq[has] - lo[has], hi[has] - freq[has]]), 0.0, None),
                    fmt="o",
                    color=color,
                    label=text,
                    gid=f"reliability[{group.label}]{k}",
                )
            ax_n.stairs(counts, edges, color=color, lw=1.2, gid=f"counts[{group.label}]{k}")
            per_group.setdefault(group.label, {"per_constraint": [], "source": source})
            per_group[group.label]["per_constraint"].append(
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
        if log_x:
            ax.set_xscale("log")
            ax.set_yscale("log")
            pad = 10**0.15  # the same margin on both log axes: points on the edges stay visible
            ax.set_xlim(floor / pad, pad)
            ax.set_ylim(floor / pad, pad)
            ax.set_ylabel("observed violation frequency\n(v: none observed; bar: 95 % bound)")
        else:
            ax.set_xlim(-0.02, 1.02)
            ax.set_ylim(-0.02, 1.02)
            ax.set_ylabel("observed violation frequency")
        ax_n.set_yscale("log")
        ax_n.set_ylim(bottom=0.8)
        title = (
            _constraint_text(specs[k], drawn[0].first.config)
            if k < len(specs)
            else f"constraint {k}"
        )
        ax.set_title(title, fontsize=8.5)
        ax_n.set_xlabel("predicted violation probability per step")
        ax_n.set_ylabel("steps per bin")
    handles, texts = grid[0, 0].get_legend_handles_labels()
    fig.legend(handles, texts, loc="outside lower center", ncol=1, fontsize=7.5)
    sources = sorted({d["source"] for d in per_group.values()})
    n_steps = sum(len(pooled[g.label][0]) for g in drawn)  # type: ignore[index]
    note = f"; no predictions in {', '.join(missing)}" if missing else ""
    fig.suptitle(
        f"{groups[0].family}: risk calibration of {n_steps} predicted steps\n"
        f"outcome: {'; '.join(sources)}{note}",
        fontsize=9.5,
    )
    return FigureResult(
        fig, {"groups": [g.label for g in drawn], "missing": missing, "per_group": per_group}
    )

"""Figure ``safety_performance``: Safe-PILCO against plain PILCO over seeds.

Violations and return per episode, and the effect of the threshold ε (when several ε were run) or
the penalty λ per iteration. Script: ``paper_figs/safety_performance.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..runs import RunLike, as_runs, run_names, stack_by_episode
from ..style import (
    CYCLE,
    PALETTE,
    FigureResult,
    integer_ticks,
    log_if_wide,
    median_band,
    new_figure,
    shade_random,
    with_style,
)


@with_style
def safety_performance(
    safe_runs: RunLike | Sequence[RunLike],
    unsafe_runs: RunLike | Sequence[RunLike],
    *,
    labels: tuple[str, str] = ("Safe-PILCO", "PILCO"),
) -> FigureResult:
    """Safe-PILCO against plain PILCO over seeds, and the effect of ε or of λ.

    Panels: (a) violations per episode, (b) return per episode (median and interquartile range
    over seeds), (c) with several thresholds ε among the safe runs: violations and return per
    learned episode against ε (one point per run); with one ε: the penalty λ of each iteration per
    seed. Rejected iterations (nothing run) are gaps.

    ``data``: ``episodes``, ``safe_violations``, ``unsafe_violations``, ``safe_return``,
    ``unsafe_return`` (each ``(S, E)``), ``epsilons`` (per safe run), ``penalty (S, E)``.
    """
    safe, unsafe = as_runs(safe_runs), as_runs(unsafe_runs)
    names = run_names(safe)
    fig = new_figure((12.0, 3.9))
    ax_v, ax_r, ax_e = fig.subplots(1, 3)
    data: dict[str, Any] = {}
    colors = (PALETTE["blue"], PALETTE["vermillion"])
    markers = ("o", "s")
    for group, label, color, marker, key in zip(
        (safe, unsafe), labels, colors, markers, ("safe", "unsafe"), strict=True
    ):
        episodes, violations = stack_by_episode(group, "violations")
        _, returns = stack_by_episode(group, "realised_return")
        median_band(
            ax_v,
            episodes,
            violations,
            color=color,
            label=label,
            gid=f"{key}_violations",
            marker=marker,
        )
        median_band(
            ax_r, episodes, returns, color=color, label=label, gid=f"{key}_return", marker=marker
        )
        data[f"{key}_violations"], data[f"{key}_return"] = violations, returns
        if len(episodes) > len(data.get("episodes", ())):
            data["episodes"] = episodes
    for ax in (ax_v, ax_r):
        shade_random(ax, safe)
        ax.set_xlabel("episode")
        integer_ticks(ax)
    ax_v.set_ylabel("violations per episode [steps]")
    ax_v.set_title("(a) constraint violations")
    ax_r.set_ylabel("return per episode (environment reward)")
    ax_r.set_title("(b) performance")
    handles, texts = ax_v.get_legend_handles_labels()
    fig.legend(handles, texts, loc="outside lower center", ncol=5, fontsize=8)
    epsilons = [r.experiment.safety.threshold for r in safe]
    data["epsilons"] = epsilons
    episodes, penalty = stack_by_episode(safe, "penalty")
    data["penalty"] = penalty
    if len(set(epsilons)) > 1:
        per_v, per_r = [], []
        for run in safe:
            learned = [k == "learned" for k in run.kinds().values()]
            _, v = run.column("violations")
            _, ret = run.column("realised_return")
            mask = np.array(learned, dtype=bool)
            per_v.append(np.nanmean(v[mask]) if mask.any() else np.nan)
            per_r.append(np.nanmean(ret[mask]) if mask.any() else np.nan)
        ax_e.plot(epsilons, per_v, "o", color=PALETTE["blue"], label="violations", gid="eps_v")
        ax_e.set_xscale("log")
        ax_e.set_xlabel("risk threshold ε")
        ax_e.set_ylabel("violations per learned episode [steps]", color=PALETTE["blue"])
        twin = ax_e.twinx()
        twin.plot(epsilons, per_r, "s", color=PALETTE["orange"], label="return", gid="eps_r")
        twin.set_ylabel("return per learned episode", color=PALETTE["orange"])
        twin.grid(False)
        ax_e.set_title("(c) effect of the threshold ε (one point per run)")
        data["eps_violations"], data["eps_return"] = np.array(per_v), np.array(per_r)
    else:
        for s, run in enumerate(safe):
            ax_e.plot(
                episodes,
                penalty[s],
                "o-",
                color=CYCLE[s % len(CYCLE)],
                ms=3.5,
                label=names[s],
                gid=f"penalty_seed{run.seed}",
            )
        log_if_wide(ax_e, penalty)
        integer_ticks(ax_e)
        ax_e.set_xlabel("episode (learned iterations)")
        ax_e.set_ylabel("penalty λ used in the policy search")
        eps = f"{epsilons[0]:g}" if epsilons else "?"
        ax_e.set_title(f"(c) penalty λ per iteration (ε = {eps})")
        ax_e.legend(loc="best", fontsize=7.5, ncol=2)
    fig.suptitle(
        f"{safe[0].name} ({len(safe)} seeds) vs {unsafe[0].name} ({len(unsafe)} seeds): "
        "safety and performance"
    )
    return FigureResult(fig, data)

"""Figure ``rejections``: Safe-PILCO's decisions over the iterations.

Candidate risks against ε, rejected candidates and the penalty λ per iteration, one colour per
seed (from ``decisions.jsonl``). Script: ``paper_figs/rejections.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ...errors import FigureDataError
from ..runs import RunLike, as_runs, run_names
from ..style import CYCLE, PALETTE, FigureResult, integer_ticks, log_if_wide, new_figure, with_style

_SOURCE_MARKERS = {"accepted": "o", "previous": "s", "backup": "D", "none": "X"}
_RISK_FLOOR = 1e-6


@with_style
def rejections(runs: RunLike | Sequence[RunLike]) -> FigureResult:
    """Safe-PILCO's decisions over the iterations: candidate risks, rejections and λ.

    Panels: (a) the risk of every candidate policy of each iteration (hollow) and the risk of the
    policy run (filled; marker = its source: accepted, previous, backup, none) against ε, on a log
    scale (risks below 1e-6 drawn at 1e-6); (b) rejected candidates per iteration; (c) the penalty
    λ used in each iteration's policy search. One colour per seed. Needs ``decisions.jsonl``.

    ``data``: ``per_run``, a list of dicts (runs with decisions): ``run``, ``seed``,
    ``episodes``, ``penalty``, ``rejected``, ``candidate_risks`` (list of lists), ``risk``,
    ``source``.
    """
    runs = as_runs(runs)
    names = run_names(runs)
    fig = new_figure((8.0, 7.0))
    ax_risk, ax_rej, ax_lam = fig.subplots(3, 1, sharex=True)
    data: list[dict[str, Any]] = []
    any_decision = False
    n = len(runs)
    width = 0.8 / n
    for s, run in enumerate(runs):
        decisions = run.decisions
        if not decisions:
            continue
        any_decision = True
        color = CYCLE[s % len(CYCLE)]
        episodes = np.array([int(d["episode"]) for d in decisions])
        penalty = np.array([float(d["penalty"]) for d in decisions])
        rejected = np.array([int(d["attempts"]) - int(bool(d["accepted"])) for d in decisions])
        risk = np.array([_float_or_nan(d.get("risk")) for d in decisions])
        sources = [str(d.get("source", "accepted")) for d in decisions]
        cands = [list(map(float, d.get("candidate_risks", []))) for d in decisions]
        for e, c in zip(episodes, cands, strict=True):
            ax_risk.plot(
                np.full(len(c), e) + (s - (n - 1) / 2) * width,
                np.maximum(c, _RISK_FLOOR),
                "o",
                mfc="none",
                color=color,
                ms=5,
                alpha=0.8,
            )
        for src, marker in _SOURCE_MARKERS.items():
            sel = np.array([x == src for x in sources])
            if sel.any():
                ax_risk.plot(
                    episodes[sel] + (s - (n - 1) / 2) * width,
                    np.maximum(np.nan_to_num(risk[sel], nan=_RISK_FLOOR), _RISK_FLOOR),
                    marker,
                    color=color,
                    ls="none",
                    ms=6,
                )
        ax_rej.bar(
            episodes + (s - (n - 1) / 2) * width,
            rejected,
            width=width,
            color=color,
            label=names[s],
            gid=f"rejected_seed{run.seed}",
        )
        ax_lam.plot(
            episodes,
            penalty,
            "o-",
            color=color,
            ms=3.5,
            label=names[s],
            gid=f"penalty_seed{run.seed}",
        )
        data.append(
            {
                "run": run.root,
                "seed": run.seed,
                "episodes": episodes,
                "penalty": penalty,
                "rejected": rejected,
                "candidate_risks": cands,
                "risk": risk,
                "source": sources,
            }
        )
    if not any_decision:
        raise FigureDataError(
            f"{runs[0].root}: decisions.jsonl has no decisions (Safe-PILCO off: "
            "safety.enabled = false, or no learned iteration yet)",
            run_dir=runs[0].root,
            missing="decisions.jsonl",
        )
    eps = sorted({r.experiment.safety.threshold for r in runs})
    for e in eps:
        ax_risk.axhline(
            e, color=PALETTE["vermillion"], ls="--", lw=1.2, label=f"threshold ε = {e:g}"
        )
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], marker="o", mfc="none", color="black", ls="none", label="candidate"),
        *(
            Line2D([], [], marker=m, color="black", ls="none", label=f"run: {src}")
            for src, m in _SOURCE_MARKERS.items()
        ),
    ]
    ax_risk.set_yscale("log")
    ax_risk.set_ylabel("predicted risk P(violation)")
    ax_risk.set_title("(a) candidate policies' risk (floored at 1e-6)")
    outside = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "fontsize": 7.5}
    ax_risk.legend(handles=[*ax_risk.get_legend_handles_labels()[0], *handles], **outside)
    ax_rej.set_ylabel("rejected candidates")
    ax_rej.set_title("(b) rejected candidates per iteration")
    ax_rej.yaxis.get_major_locator().set_params(integer=True)
    most = max((int(d["rejected"].max()) for d in data if len(d["rejected"])), default=0)
    ax_rej.set_ylim(0, max(most, 1) + 0.5)
    ax_rej.legend(**outside)
    ax_lam.set_ylabel("penalty λ")
    log_if_wide(ax_lam, np.concatenate([d["penalty"] for d in data]))
    integer_ticks(ax_lam)
    ax_lam.set_title("(c) penalty λ of the policy search")
    ax_lam.set_xlabel("episode (learned iteration)")
    ax_lam.legend(**outside)
    fig.suptitle(f"{runs[0].name}: Safe-PILCO decisions ({n} seed{'s' if n > 1 else ''})")
    return FigureResult(fig, {"per_run": data})


def _float_or_nan(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan

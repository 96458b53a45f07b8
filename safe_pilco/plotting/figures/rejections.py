"""Figure ``rejections``: Safe-PILCO's decisions over the iterations.

Candidate risks against ε, rejected candidates and the penalty λ per iteration, one colour per
seed (from ``decisions.jsonl``). Script: ``paper_figs/rejections.py``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ...errors import FigureDataError
from ..runs import GroupsLike, as_groups
from ..style import CYCLE, PALETTE, FigureResult, episode_axis, log_if_wide, new_figure, with_style

_SOURCE_MARKERS = {"accepted": "o", "previous": "s", "backup": "D", "none": "X"}
_RISK_FLOOR = 1e-6


@with_style
def rejections(groups: GroupsLike) -> FigureResult:
    """Safe-PILCO's decisions over the iterations: candidate risks, rejections and λ; one colour
    per run, named by its group and seed.

    ``groups``: run directories (grouped by :func:`~safe_pilco.plotting.runs.group_runs`), a
    mapping ``label -> runs`` or :class:`~safe_pilco.plotting.runs.RunGroup` objects; groups
    without decisions (Safe-PILCO off) are named in the title and left out. The x axis counts
    learned episodes (1 = the first iteration after the random rollouts).

    Panels: (a) the risk of every candidate policy of each iteration (hollow) and the risk of the
    policy run (filled; marker = its source: accepted, previous, backup, none) against ε, on a log
    scale (risks below 1e-6 drawn at 1e-6); (b) rejected candidates per iteration; (c) the penalty
    λ used in each iteration's policy search. Needs ``decisions.jsonl``.

    ``data``: ``per_run``, a list of dicts (runs with decisions): ``group``, ``run``, ``seed``,
    ``episodes`` (learned-episode numbers), ``penalty``, ``rejected``, ``candidate_risks``
    (list of lists), ``risk``, ``source``; ``without`` (labels of groups without decisions).
    """
    groups = as_groups(groups)
    series = [(g, r) for g in groups for r in g.runs]
    runs = [r for _, r in series]
    series = [(g, r) for g, r in series if r.experiment.safety.enabled and r.decisions]
    if not series:
        raise FigureDataError(
            f"{runs[0].root}: decisions.jsonl has no decisions in any group (Safe-PILCO off: "
            "safety.enabled = false, or no learned iteration yet)",
            run_dir=runs[0].root,
            missing="decisions.jsonl",
        )
    names = [g.describe(r) for g, r in series]
    fig = new_figure((7.0, 7.4))
    ax_risk, ax_rej, ax_lam = fig.subplots(3, 1, sharex=True)
    data: list[dict[str, Any]] = []
    n = len(series)
    width = 0.8 / n
    with_decisions = set()
    for s, (group, run) in enumerate(series):
        decisions = run.decisions
        with_decisions.add(group.label)
        color = CYCLE[s % len(CYCLE)]
        episodes = np.array([run.learned_number(int(d["episode"])) for d in decisions])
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
            gid=f"rejected[{group.label}]seed{run.seed}",
        )
        ax_lam.plot(
            episodes,
            penalty,
            marker="o",
            ls=("-", "--", ":", "-.")[s % 4],  # equal schedules stay visible
            color=color,
            ms=3.5,
            label=names[s],
            gid=f"penalty[{group.label}]seed{run.seed}",
        )
        data.append(
            {
                "group": group.label,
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

    ax_rej.set_ylabel("rejected candidates")
    ax_rej.set_title("(b) rejected candidates per iteration")
    ax_rej.yaxis.get_major_locator().set_params(integer=True)
    most = max((int(d["rejected"].max()) for d in data if len(d["rejected"])), default=0)
    ax_rej.set_ylim(0, max(most, 1) + 0.5)
    ax_lam.set_ylabel("penalty λ")
    log_if_wide(ax_lam, np.concatenate([d["penalty"] for d in data]))
    episode_axis(ax_lam, "learned episode (iteration)")
    ax_lam.set_title("(c) penalty λ of the policy search")
    h = [*ax_lam.get_legend_handles_labels()[0], *ax_risk.get_legend_handles_labels()[0], *handles]
    fig.legend(handles=h, loc="outside lower center", ncol=3, fontsize=7.5)
    without = [g.label for g in groups if g.label not in with_decisions]
    note = f"\n(no decisions, Safe-PILCO off: {', '.join(without)})" if without else ""
    fig.suptitle(f"{groups[0].family}: Safe-PILCO decisions{note}", fontsize=10)
    return FigureResult(fig, {"per_run": data, "without": without})


def _float_or_nan(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan

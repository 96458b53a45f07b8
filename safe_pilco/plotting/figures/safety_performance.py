"""Figure ``safety_performance``: Safe-PILCO against plain PILCO over seeds, one colour per group.

Violations and return per learned episode of every group (Safe-PILCO's and plain PILCO's: a
sweep's ``safety.enabled=true`` / ``false`` cells), and the effect of the threshold ε (when the
Safe-PILCO runs used several) or the penalty λ per iteration. Script:
``paper_figs/safety_performance.py``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ...errors import FigureDataError
from ..runs import GroupsLike, as_groups, stack_by_episode
from ..style import (
    PALETTE,
    FigureResult,
    episode_axis,
    group_color,
    log_if_wide,
    median_band,
    new_figure,
    shade_random,
    with_style,
)

_MARKERS = ("o", "s", "^", "D", "v", "P", "X")


@with_style
def safety_performance(groups: GroupsLike) -> FigureResult:
    """Safe-PILCO against plain PILCO over seeds, and the effect of ε or of λ.

    ``groups``: run directories (grouped by :func:`~safe_pilco.plotting.runs.group_runs`, e.g.
    the members of ``safe-pilco sweep linear-cars --grid safety.enabled=true,false``), a mapping
    ``label -> runs`` or :class:`~safe_pilco.plotting.runs.RunGroup` objects; at least one group
    must run Safe-PILCO (``safety.enabled = true``) and one not, else
    :class:`~safe_pilco.errors.FigureDataError`. Panels, one colour per group, groups never
    pooled: (a) violating steps per episode, (b) return per episode (median and interquartile
    range over each group's seeds); (c) with several thresholds ε among the Safe-PILCO runs:
    violations and return per learned episode against ε (one point per run); with one ε: the
    penalty λ of each iteration per Safe-PILCO run. Rejected iterations (nothing run) are gaps.

    ``data``: ``groups`` (labels), ``safe`` / ``unsafe`` (the labels of each kind), per label in
    ``violations`` and ``returns``: ``(S, E)`` arrays; ``episodes`` (label -> learned-episode
    numbers), ``epsilons`` (per Safe-PILCO run), ``penalty`` (label -> ``(S, E)``).
    """
    groups = as_groups(groups)
    safe = [g for g in groups if g.experiment.safety.enabled]
    unsafe = [g for g in groups if not g.experiment.safety.enabled]
    if not safe or not unsafe:
        have = ", ".join(f"{g.label} ({g.method})" for g in groups)
        raise FigureDataError(
            "safety_performance needs a group with safety.enabled = true and one with "
            f"safety.enabled = false on the same environment; got {have}",
            run_dir=groups[0].first.root,
            missing="config.toml:safety.enabled",
        )
    fig = new_figure((7.0, 6.2))
    axes = fig.subplot_mosaic([["v", "r"], ["e", "e"]], height_ratios=[1.0, 0.9])
    ax_v, ax_r, ax_e = axes["v"], axes["r"], axes["e"]
    data: dict[str, Any] = {
        "groups": [g.label for g in groups],
        "safe": [g.label for g in safe],
        "unsafe": [g.label for g in unsafe],
        "violations": {},
        "returns": {},
        "episodes": {},
        "penalty": {},
    }
    for i, group in enumerate(groups):
        color, marker = group_color(i), _MARKERS[i % len(_MARKERS)]
        episodes, violations = stack_by_episode(group.runs, "violations")
        _, returns = stack_by_episode(group.runs, "realised_return")
        label = (
            f"{group.label} ({group.method})" if group.method not in group.label else group.label
        )
        median_band(
            ax_v,
            episodes,
            violations,
            color=color,
            label=label,
            gid=f"violations[{group.label}]",
            marker=marker,
        )
        median_band(
            ax_r,
            episodes,
            returns,
            color=color,
            label=label,
            gid=f"return[{group.label}]",
            marker=marker,
        )
        data["violations"][group.label], data["returns"][group.label] = violations, returns
        data["episodes"][group.label] = episodes
    for ax in (ax_v, ax_r):
        shade_random(ax, groups)
        episode_axis(ax)
    ax_v.set_ylabel("violating steps per episode")
    ax_v.set_title("(a) constraint violations")
    ax_r.set_ylabel("return per episode (env. reward)")
    ax_r.set_title("(b) performance")
    most = max(
        (float(np.nanmax(v)) for v in data["violations"].values() if np.isfinite(v).any()),
        default=0.0,
    )
    ax_v.set_ylim(-0.05 * max(1.0, most), 1.08 * max(1.0, most))
    handles, texts = ax_v.get_legend_handles_labels()
    fig.legend(handles, texts, loc="outside lower center", ncol=2, fontsize=8)
    safe_runs = [(g, r) for g in safe for r in g.runs]
    epsilons = [r.experiment.safety.threshold for _, r in safe_runs]
    data["epsilons"] = epsilons
    for g in safe:
        data["penalty"][g.label] = stack_by_episode(g.runs, "penalty")[1]
    if len(set(epsilons)) > 1:
        per_v, per_r = [], []
        for _, run in safe_runs:
            mask = np.array([k == "learned" for k in run.kinds().values()], dtype=bool)
            _, v = run.column("violations")
            _, ret = run.column("realised_return")
            per_v.append(np.nanmean(v[mask]) if mask.any() else np.nan)
            per_r.append(np.nanmean(ret[mask]) if mask.any() else np.nan)
        ax_e.plot(epsilons, per_v, "o", color=PALETTE["blue"], label="violations", gid="eps_v")
        ax_e.set_xscale("log")
        ax_e.set_xlabel("risk threshold ε")
        ax_e.set_ylabel("violating steps\nper learned episode", color=PALETTE["blue"])
        twin = ax_e.twinx()
        twin.plot(epsilons, per_r, "s", color=PALETTE["orange"], label="return", gid="eps_r")
        twin.set_ylabel("return per\nlearned episode", color=PALETTE["orange"])
        twin.grid(False)
        ax_e.set_title("(c) effect of the threshold ε (one point per Safe-PILCO run)")
        data["eps_violations"], data["eps_return"] = np.array(per_v), np.array(per_r)
    else:
        styles = ("-", "--", ":", "-.")
        all_penalties = []
        for group in safe:
            i = groups.index(group)
            episodes, penalty = data["episodes"][group.label], data["penalty"][group.label]
            for s, run in enumerate(group.runs):
                ax_e.plot(
                    episodes,
                    penalty[s],
                    marker=_MARKERS[i % len(_MARKERS)],
                    ls=styles[s % len(styles)],
                    color=group_color(i),
                    ms=3.5,
                    label=f"{group.label}, seed {run.seed}",
                    gid=f"penalty[{group.label}]seed{run.seed}",
                )
            all_penalties.append(penalty.ravel())
        log_if_wide(ax_e, np.concatenate(all_penalties))
        episode_axis(ax_e, "learned episode (iteration)")
        ax_e.set_xlim(ax_v.get_xlim())
        ax_e.set_ylabel("penalty λ of the\npolicy search")
        ax_e.set_title(f"(c) Safe-PILCO's penalty λ per iteration (ε = {epsilons[0]:g})")
        ax_e.legend(loc="best", fontsize=7.5, ncol=min(len(safe_runs), 3))
    fig.suptitle(f"{groups[0].family}: safety and performance, Safe-PILCO against PILCO")
    return FigureResult(fig, data)

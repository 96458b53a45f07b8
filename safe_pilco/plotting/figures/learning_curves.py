"""Figure ``learning_curves``: realised cost per learned episode over seeds, with the predicted
cost, one colour per group of runs (a sweep's grid cell, or a setting).

The median and interquartile range over the seeds of each group of the realised cost, and the
predicted expected cost ± 2 × ``predicted_cost_std_bound`` (an *upper bound* on the std of the
total: Σ_t σ_t). Script: ``paper_figs/learning_curves.py``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..runs import GroupsLike, as_groups, stack_by_episode
from ..stats import nan_quantiles
from ..style import (
    FigureResult,
    episode_axis,
    group_color,
    median_band,
    new_figure,
    shade_random,
    with_style,
)


@with_style
def learning_curves(
    groups: GroupsLike, *, title: str | None = None, show_seeds: bool = True
) -> FigureResult:
    """Realised cost per learned episode (median, interquartile range over seeds) and the
    prediction, per group.

    ``groups``: run directories (grouped by :func:`~safe_pilco.plotting.runs.group_runs`: a
    sweep's grid cells, or the settings in which runs differ), a mapping ``label -> runs`` or
    :class:`~safe_pilco.plotting.runs.RunGroup` objects. Per group, in its own colour: the median
    over its seeds of the realised cost ``Σ_t c(x_t)`` of each episode with the interquartile
    range (several seeds), each seed thinly (``show_seeds``), and the median predicted expected
    cost with error bars of ± 2 × ``predicted_cost_std_bound`` (Σ_t σ_t, an upper bound on the
    standard deviation of the summed cost). The x axis counts learned episodes (1 = the first
    after the random rollouts, which are the shaded band at ≤ 0).

    ``data``: ``groups`` (the labels, in drawing order) and ``per_group``: label ->
    ``episodes (E,)`` (learned-episode numbers), ``realised (S, E)`` (NaN where a run has no
    episode), ``median``, ``q25``, ``q75 (E,)``, ``predicted (E,)``,
    ``predicted_halfwidth (E,)``. Needs ``metrics.csv`` in every run.
    """
    from matplotlib.lines import Line2D

    groups = as_groups(groups)
    fig = new_figure((6.4, 4.6))
    ax = fig.subplots()
    shade_random(ax, groups)
    per_group: dict[str, dict[str, Any]] = {}
    shift = 0.28 / max(len(groups), 1)
    for i, group in enumerate(groups):
        color = group_color(i)
        episodes, realised = stack_by_episode(group.runs, "realised_cost")
        _, predicted = stack_by_episode(group.runs, "predicted_cost")
        _, bound = stack_by_episode(group.runs, "predicted_cost_std_bound")
        if show_seeds and len(group.runs) > 1:
            for s, run in enumerate(group.runs):
                ax.plot(
                    episodes,
                    realised[s],
                    color=color,
                    alpha=0.3,
                    lw=0.8,
                    gid=f"realised[{group.label}]seed{run.seed}",
                )
        stats = median_band(
            ax,
            episodes,
            realised,
            color=color,
            label=group.label,
            gid=f"realised_median[{group.label}]",
        )
        (pred_median,) = nan_quantiles(predicted, (0.5,))
        (bound_median,) = nan_quantiles(bound, (0.5,))
        has = ~np.isnan(pred_median)
        if has.any():
            ax.errorbar(
                episodes[has] + shift * (i + 1),
                pred_median[has],
                yerr=2 * bound_median[has],
                fmt="s",
                mfc="white",
                color=color,
                ms=4,
                gid=f"predicted[{group.label}]",
            )
        per_group[group.label] = {
            "episodes": episodes,
            "realised": realised,
            **stats,
            "predicted": pred_median,
            "predicted_halfwidth": 2 * bound_median,
        }
    episode_axis(ax)
    ax.set_ylabel("episode cost  Σ$_t$ c(x$_t$)  (dimensionless)")
    many = len(groups) > 1 or len(groups[0].runs) > 1
    key = [
        Line2D(
            [], [], color="black", marker="o", label="realised cost" + (", median" if many else "")
        ),
        Line2D(
            [],
            [],
            color="black",
            marker="s",
            mfc="white",
            ls="none",
            label="predicted expected cost ± 2 Σ$_t$σ$_t$ (an upper bound on its std)",
        ),
    ]
    handles, _ = ax.get_legend_handles_labels()
    fig.legend(handles=[*handles, *key], loc="outside lower center", ncol=2, fontsize=8)
    family = groups[0].family
    if len(groups) == 1:
        default = f"{groups[0].label}: learning curve ({groups[0].seeds_text})"
    else:
        default = f"{family}: learning curves of {len(groups)} groups"
    ax.set_title(title or default)
    last = max(
        (int(d["episodes"].max()) for d in per_group.values() if d["episodes"].size), default=1
    )
    first = min(
        (int(d["episodes"].min()) for d in per_group.values() if d["episodes"].size), default=1
    )
    ax.set_xlim(first - 0.6, last + 0.6)
    return FigureResult(fig, {"groups": list(per_group), "per_group": per_group})

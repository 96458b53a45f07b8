"""Figure ``learning_curves``: realised cost per episode over seeds, with the predicted cost.

The median and interquartile range over seeds of the realised cost, and the predicted expected
cost ± 2 × ``predicted_cost_std_bound`` (an *upper bound* on the std of the total: Σ_t σ_t).
Script: ``paper_figs/learning_curves.py``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..runs import RunLike, as_runs, stack_by_episode
from ..stats import nan_quantiles
from ..style import (
    PALETTE,
    FigureResult,
    integer_ticks,
    median_band,
    new_figure,
    shade_random,
    with_style,
)


@with_style
def learning_curves(
    runs: RunLike | Sequence[RunLike], *, title: str | None = None, show_seeds: bool = True
) -> FigureResult:
    """Realised cost per episode (median, interquartile range over seeds) and the prediction.

    The predicted expected cost of each learned episode is drawn with error bars of
    ± 2 × ``predicted_cost_std_bound`` (Σ_t σ_t, an upper bound on the standard deviation of the
    summed cost); over several seeds both are the medians over the seeds.

    ``data``: ``episodes (E,)``, ``realised (S, E)`` (NaN where a run has no episode),
    ``median``, ``q25``, ``q75 (E,)``, ``predicted (E,)``, ``predicted_halfwidth (E,)``.
    Needs ``metrics.csv`` in every run.
    """
    runs = as_runs(runs)
    episodes, realised = stack_by_episode(runs, "realised_cost")
    _, predicted = stack_by_episode(runs, "predicted_cost")
    _, bound = stack_by_episode(runs, "predicted_cost_std_bound")
    fig = new_figure((6.4, 4.0))
    ax = fig.subplots()
    shade_random(ax, runs)
    if show_seeds and len(runs) > 1:
        for s, run in enumerate(runs):
            ax.plot(
                episodes,
                realised[s],
                color=PALETTE["blue"],
                alpha=0.3,
                lw=0.8,
                label="realised cost, individual seeds" if s == 0 else None,
                gid=f"realised_seed{run.seed}",
            )
    stats = median_band(
        ax, episodes, realised, color=PALETTE["blue"], label="realised cost", gid="realised_median"
    )
    (pred_median,) = nan_quantiles(predicted, (0.5,))
    (bound_median,) = nan_quantiles(bound, (0.5,))
    has = ~np.isnan(pred_median)
    if has.any():
        ax.errorbar(
            episodes[has] + 0.12,
            pred_median[has],
            yerr=2 * bound_median[has],
            fmt="s",
            color=PALETTE["orange"],
            ms=4,
            label="predicted expected cost ± 2 × (Σ$_t$ σ$_t$, an upper bound on the std)",
            gid="predicted",
        )
    ax.set_xlabel("episode")
    integer_ticks(ax)
    ax.set_ylabel("episode cost  Σ$_t$ c(x$_t$)")
    n = len(runs)
    ax.set_title(title or f"{runs[0].name}: learning curve ({n} seed{'s' if n > 1 else ''})")
    fig.legend(loc="outside lower center", ncol=2, fontsize=8)
    ax.set_xlim(-0.6, max(len(episodes) - 0.4, 0.6))
    return FigureResult(
        fig,
        {
            "episodes": episodes,
            "realised": realised,
            **stats,
            "predicted": pred_median,
            "predicted_halfwidth": 2 * bound_median,
        },
    )

"""Figure ``prediction``: the long-term prediction of one learned episode against what happened.

Predicted state means ± 2σ over the horizon against the realised trajectory, per state dimension.
Script: ``paper_figs/prediction.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..labels import state_label
from ..runs import RunLike, as_run, default_episode
from ..style import PALETTE, FigureResult, new_figure, with_style


@with_style
def long_term_prediction(
    run: RunLike, episode: int | None = None, *, dims: Sequence[int] | None = None
) -> FigureResult:
    """Predicted state means ± 2σ over the horizon against the realised trajectory.

    ``episode``: a learned episode (default: the last one with predictions). ``dims``: the state
    coordinates to draw (default: all). ``data``: ``episode``, ``t (T+1,)``, ``means (T+1, D)``,
    ``std (T+1, D)``, ``states (L+1, D)`` (``L <= T``: the episode may have terminated early).
    Needs ``episodes/NNN.npz`` with ``predicted_means`` and ``predicted_covs``.
    """
    run = as_run(run)
    if episode is None:
        episode = default_episode(run, "predicted_means")
    arrays = run.episode(episode, ("states", "predicted_means", "predicted_covs"))
    states, means = arrays["states"], arrays["predicted_means"]
    std = np.sqrt(np.clip(np.diagonal(arrays["predicted_covs"], axis1=1, axis2=2), 0.0, None))
    D = means.shape[1]
    dims = list(range(D)) if dims is None else [int(d) for d in dims]
    ncols = 1 if len(dims) <= 4 else 2
    nrows = math.ceil(len(dims) / ncols)
    fig = new_figure((6.4 if ncols == 1 else 9.0, 1.75 * nrows + 0.7))
    axes = np.atleast_1d(fig.subplots(nrows, ncols, sharex=True, squeeze=False)).ravel()
    t = np.arange(means.shape[0])
    t_real = np.arange(states.shape[0])
    config = run.config
    for ax, d in zip(axes, dims, strict=False):
        ax.fill_between(
            t,
            means[:, d] - 2 * std[:, d],
            means[:, d] + 2 * std[:, d],
            color=PALETTE["sky"],
            alpha=0.45,
            lw=0,
            label="predicted ± 2σ",
            gid=f"band_{d}",
        )
        ax.plot(t, means[:, d], color=PALETTE["blue"], label="predicted mean", gid=f"mean_{d}")
        ax.plot(
            t_real,
            states[:, d],
            "o-",
            color=PALETTE["vermillion"],
            ms=3,
            lw=1.2,
            label="realised",
            gid=f"realised_{d}",
        )
        if states.shape[0] < means.shape[0]:
            ax.axvline(
                states.shape[0] - 1, color=PALETTE["grey"], ls=":", label="episode terminated"
            )
        ax.set_ylabel(state_label(config, d), fontsize=8.5)
    for ax in axes[len(dims) :]:
        ax.set_visible(False)
    for ax in axes[-ncols:]:
        ax.set_xlabel("time step t (decisions)")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(f"{run.label}, episode {episode}: long-term prediction vs realised")
    return FigureResult(
        fig, {"episode": episode, "t": t, "means": means, "std": std, "states": states}
    )

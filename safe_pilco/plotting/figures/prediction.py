"""Figure ``prediction``: the long-term prediction of one learned episode against what happened,
one column per group of runs (its first seed).

Predicted state means ± 2σ over the horizon against the realised trajectory, per state dimension.
Script: ``paper_figs/prediction.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..labels import state_label
from ..runs import GroupsLike, as_groups, default_episode
from ..style import PALETTE, FigureResult, new_figure, with_style


@with_style
def long_term_prediction(
    groups: GroupsLike, episode: int | None = None, *, dims: Sequence[int] | None = None
) -> FigureResult:
    """Predicted state means ± 2σ over the horizon against the realised trajectory; one column
    per group (its first seed; the column title names the group, the seed and the episode),
    one row per state coordinate.

    ``groups``: run directories (grouped by :func:`~safe_pilco.plotting.runs.group_runs`), a
    mapping ``label -> runs`` or :class:`~safe_pilco.plotting.runs.RunGroup` objects.
    ``episode``: a learned-episode number (1 = the first after the random rollouts; default:
    each run's last learned episode with predictions). ``dims``: the state coordinates to draw
    (default: all). ``data``: ``groups`` (labels) and ``per_group``: label -> ``run``,
    ``episode`` (learned-episode number), ``t (T+1,)``, ``means (T+1, D)``, ``std (T+1, D)``,
    ``states (L+1, D)`` (``L <= T``: the episode may have terminated early). Needs
    ``episodes/NNN.npz`` with ``predicted_means`` and ``predicted_covs``.
    """
    groups = as_groups(groups)
    loaded = []
    for group in groups:  # read everything first: a missing file fails before drawing
        run = group.first
        index = (
            default_episode(run, "predicted_means")
            if episode is None
            else run.episode_index(episode)
        )
        arrays = run.episode(index, ("states", "predicted_means", "predicted_covs"))
        loaded.append((group, run, run.learned_number(index), arrays))
    D = loaded[0][3]["predicted_means"].shape[1]
    dims = list(range(D)) if dims is None else [int(d) for d in dims]
    G = len(groups)
    fig = new_figure((3.4 * G + 0.6 if G > 1 else 6.4, 1.55 * len(dims) + 1.2))
    axes = fig.subplots(len(dims), G, sharex=True, sharey="row", squeeze=False)
    per_group: dict[str, dict[str, Any]] = {}
    for g, (group, run, number, arrays) in enumerate(loaded):
        states, means = arrays["states"], arrays["predicted_means"]
        std = np.sqrt(np.clip(np.diagonal(arrays["predicted_covs"], axis1=1, axis2=2), 0.0, None))
        t = np.arange(means.shape[0])
        t_real = np.arange(states.shape[0])
        config = run.config
        for row, d in enumerate(dims):
            ax = axes[row, g]
            ax.fill_between(
                t,
                means[:, d] - 2 * std[:, d],
                means[:, d] + 2 * std[:, d],
                color=PALETTE["sky"],
                alpha=0.45,
                lw=0,
                label="predicted ± 2σ",
                gid=f"band[{group.label}]{d}",
            )
            ax.plot(
                t,
                means[:, d],
                color=PALETTE["blue"],
                label="predicted mean",
                gid=f"mean[{group.label}]{d}",
            )
            ax.plot(
                t_real,
                states[:, d],
                "o-",
                color=PALETTE["vermillion"],
                ms=3,
                lw=1.2,
                label="realised",
                gid=f"realised[{group.label}]{d}",
            )
            if states.shape[0] < means.shape[0]:
                ax.axvline(
                    states.shape[0] - 1, color=PALETTE["grey"], ls=":", label="episode terminated"
                )
            if g == 0:
                ax.set_ylabel(state_label(config, d), fontsize=8)
        axes[0, g].set_title(f"{group.describe(run)}\nlearned episode {number}", fontsize=9)
        axes[-1, g].set_xlabel("time step t (decisions)")
        per_group[group.label] = {
            "run": run.root,
            "episode": number,
            "t": t,
            "means": means,
            "std": std,
            "states": states,
        }
    handles, texts = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, texts, loc="outside lower center", ncol=4, fontsize=8)
    fig.suptitle(f"{groups[0].family}: long-term prediction against the realised trajectory")
    return FigureResult(fig, {"groups": list(per_group), "per_group": per_group})

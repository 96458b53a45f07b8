"""Figure ``model_check``: the final GP model's one-step predictions of held-out transitions,
one row of panels per group of runs (its first seed).

The last episode is held out; predicted increments with 2σ error bars against the realised ones.
Script: ``paper_figs/model_check.py``.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np

from ...errors import FigureDataError
from ..labels import state_name, state_unit
from ..runs import GroupsLike, Run, RunGroup, as_groups
from ..style import PALETTE, FigureResult, new_figure, with_style


def _restored_loop(run: Run) -> Any:
    """``load_run`` of the run (it only reads, so the run may be in progress meanwhile)."""
    from ...experiment.loop import load_run

    run.require("config.toml")
    run.require("checkpoint/state.json")
    try:
        return load_run(run.root)
    except ValueError as exc:
        raise FigureDataError(
            f"{run.root}: the checkpoint cannot be restored ({exc})",
            run_dir=run.root,
            missing="checkpoint/",
        ) from exc


def _check(run: Run) -> dict[str, Any]:
    """The held-out one-step predictions of ``run``'s checkpointed model (raw state units)."""
    import torch

    from ...experiment.rollout import training_pairs

    loop = _restored_loop(run)
    if loop.model is None or loop.normalizer is None:
        raise FigureDataError(
            f"{run.root}: the checkpoint has no GP model yet (no learned episode)",
            run_dir=run.root,
            missing="checkpoint/model.npz",
        )
    if len(loop.episodes) < 2:
        raise FigureDataError(
            f"{run.root}: need at least two episodes to hold one out, found {len(loop.episodes)}",
            run_dir=run.root,
            missing="episodes/NNN.npz",
        )
    X, Y = training_pairs(loop.episodes[:-1], loop.normalizer, loop.features)
    limit = loop.config.model.max_data
    if limit and X.shape[0] > limit:
        X, Y = X[-limit:], Y[-limit:]
    model = copy.deepcopy(loop.model)  # same kind, hyperparameters (and inducing inputs)
    model.set_data(X, Y)
    X_test, Y_test = training_pairs(loop.episodes[-1:], loop.normalizer, loop.features)
    with torch.no_grad():
        mean, var = model.predict(X_test)
        var = var + model.noise_variance
    scale = loop.normalizer.scale.numpy()
    predicted = mean.numpy() * scale
    std = np.sqrt(var.numpy()) * scale
    realised = Y_test.numpy() * scale
    index = len(loop.episodes) - 1  # the held-out episode; no rejected iteration has a file
    episode_index = [int(r["episode"]) for r in loop.rows if r["kind"] != "rejected"][index]
    return {
        "run": run.root,
        "episode": run.learned_number(episode_index),
        "num_train": int(X.shape[0]),
        "realised": realised,
        "predicted": predicted,
        "std": std,
        "coverage": (np.abs(predicted - realised) <= 2 * std).mean(axis=0),
    }


def _draw(axes: Any, group: RunGroup, check: dict[str, Any], config: dict[str, Any]) -> None:
    realised, predicted, std, coverage = (
        check[k] for k in ("realised", "predicted", "std", "coverage")
    )
    D = realised.shape[1]
    for d in range(D):
        ax = axes[d]
        lo = float(min(realised[:, d].min(), (predicted[:, d] - 2 * std[:, d]).min()))
        hi = float(max(realised[:, d].max(), (predicted[:, d] + 2 * std[:, d]).max()))
        pad = 0.05 * (hi - lo or 1.0)
        ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], "--", color=PALETTE["grey"], lw=1)
        ax.errorbar(
            realised[:, d],
            predicted[:, d],
            yerr=2 * std[:, d],
            fmt="o",
            ms=3,
            color=PALETTE["blue"],
            ecolor=PALETTE["sky"],
            gid=f"model_check[{group.label}]{d}",
        )
        ax.set_xlim(lo - pad, hi + pad)
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_aspect("equal", adjustable="box")
        ax.locator_params(nbins=4)
        unit = state_unit(config, d)
        ax.set_xlabel(f"realised Δ [{unit}]", fontsize=8)
        if d == 0:
            ax.set_ylabel("predicted Δ, mean ± 2σ", fontsize=8)
        ax.set_title(f"{state_name(config, d)}\n{coverage[d]:.0%} within 2σ", fontsize=8)
    for ax in axes[D:]:
        ax.set_visible(False)


@with_style
def model_check(groups: GroupsLike) -> FigureResult:
    """One-step predictions of the GP model on held-out transitions, with 2σ error bars; one
    row of panels (one per state coordinate) per group, for the group's first seed.

    ``groups``: run directories (grouped by :func:`~safe_pilco.plotting.runs.group_runs`), a
    mapping ``label -> runs`` or :class:`~safe_pilco.plotting.runs.RunGroup` objects. Each run
    is restored from its checkpoint (read only). The held-out transitions are those of the last
    episode; a GP of the same kind with the checkpoint's hyperparameters is conditioned on the
    transitions of all earlier episodes only (the checkpointed hyperparameters were fitted
    before the last episode was run, so the last episode is held out of both). Predicted
    increments ``x_{t+1} - x_t`` (mean ± 2σ including the observation noise) against the
    realised ones, in raw state units, per state dimension; the dashed line is ``y = x``.

    ``data``: ``groups`` (labels) and ``per_group``: label -> ``run``, ``episode`` (the
    held-out episode's learned-episode number), ``num_train``, ``realised (N, D)``,
    ``predicted (N, D)``, ``std (N, D)``, ``coverage (D,)`` (fraction within 2σ).
    """
    groups = as_groups(groups)
    checks = [_check(g.first) for g in groups]  # every reason it cannot be drawn, first
    D = max(c["realised"].shape[1] for c in checks)
    ncols = min(D, 4)
    nrows = math.ceil(D / ncols)
    G = len(groups)
    fig = new_figure((1.75 * ncols + 0.5, (1.95 * nrows + 0.45) * G + 0.3))
    subfigs = np.atleast_1d(fig.subfigures(G, 1, squeeze=False)).ravel()
    per_group: dict[str, dict[str, Any]] = {}
    for sub, group, check in zip(subfigs, groups, checks, strict=True):
        axes = np.atleast_1d(sub.subplots(nrows, ncols, squeeze=False)).ravel()
        _draw(axes, group, check, group.first.config)
        n = len(check["realised"])
        sub.suptitle(
            f"{group.describe()}: held-out learned episode {check['episode']} ({n} transitions; "
            f"GP on {check['num_train']} earlier ones)",
            fontsize=9,
        )
        per_group[group.label] = check
    fig.suptitle(f"{groups[0].family}: GP one-step predictions of the held-out last episode")
    return FigureResult(fig, {"groups": list(per_group), "per_group": per_group})

"""Figure ``model_check``: the final GP model's one-step predictions of held-out transitions.

The last episode is held out; predicted increments with 2σ error bars against the realised ones.
Script: ``paper_figs/model_check.py``.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np

from ...errors import FigureDataError
from ..labels import state_label, state_name
from ..runs import Run, RunLike, as_run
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


@with_style
def model_check(run: RunLike) -> FigureResult:
    """One-step predictions of the GP model on held-out transitions, with 2σ error bars.

    The run is restored from its checkpoint (on a temporary copy). The held-out transitions are
    those of the last episode; a GP of the same kind with the checkpoint's hyperparameters is conditioned on
    the transitions of all earlier episodes only (the checkpointed hyperparameters were fitted
    before the last episode was run, so the last episode is held out of both). Predicted
    increments ``x_{t+1} - x_t`` (mean ± 2σ including the observation noise) against the realised
    ones, in raw state units, per state dimension.

    ``data``: ``episode`` (index in ``loop.episodes``), ``num_train``, ``realised (N, D)``,
    ``predicted (N, D)``, ``std (N, D)``, ``coverage (D,)`` (fraction within 2σ).
    """
    import torch

    from ...experiment.rollout import training_pairs

    run = as_run(run)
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
    D = realised.shape[1]
    coverage = (np.abs(predicted - realised) <= 2 * std).mean(axis=0)
    ncols = min(D, 3)
    nrows = math.ceil(D / ncols)
    fig = new_figure((3.3 * ncols + 0.4, 3.1 * nrows + 0.5))
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    config = run.config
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
            gid=f"model_check_{d}",
        )
        ax.set_xlabel(state_label(config, d, "realised Δ "), fontsize=8.5)
        ax.set_ylabel("predicted Δ (mean ± 2σ)", fontsize=8.5)
        ax.set_title(
            f"{state_name(config, d)}: {coverage[d]:.0%} of {len(realised)} within 2σ", fontsize=9
        )
    for ax in axes[D:]:
        ax.set_visible(False)
    index = len(loop.episodes) - 1
    fig.suptitle(
        f"{run.label}: GP one-step predictions of the held-out last episode "
        f"({len(realised)} transitions; model on {X.shape[0]} earlier ones)",
        fontsize=10,
    )
    return FigureResult(
        fig,
        {
            "episode": index,
            "num_train": int(X.shape[0]),
            "realised": realised,
            "predicted": predicted,
            "std": std,
            "coverage": coverage,
        },
    )

"""Figure ``trajectories``: trajectories in the plane of a 2-D circle or box constraint.

Obstacles or the crossing, learned and random trajectories, the predicted 2σ ellipses of the
planned trajectory, violations, start and goal. Script: ``paper_figs/trajectories.py``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ...errors import FigureDataError
from ..labels import state_label, state_name
from ..runs import RunLike, as_run, default_episode
from ..style import PALETTE, FigureResult, ellipse, new_figure, with_style

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from ...experiment.config import ExperimentConfig


@dataclass
class _Region:
    kind: str  # "circle" or "box"
    dims: tuple[int, int]
    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0
    low: tuple[float, float] = (0.0, 0.0)
    high: tuple[float, float] = (0.0, 0.0)
    safe_inside: bool = False


def _plane_regions(config: ExperimentConfig) -> list[_Region]:
    """The 2-D regions of the configured constraints (or the obstacle environment's obstacles)."""
    regions: list[_Region] = []
    for spec in config.safety.constraints:
        dims = tuple(int(d) for d in spec.get("dims", ()))
        if len(dims) != 2:
            continue
        if spec["type"] == "circle":
            c = spec["center"]
            regions.append(_Region("circle", dims, center=(c[0], c[1]), radius=spec["radius"]))  # type: ignore[arg-type]
        elif spec["type"] == "box":
            lo, hi = spec["low"], spec["high"]
            regions.append(
                _Region(
                    "box",
                    dims,  # type: ignore[arg-type]
                    low=(lo[0], lo[1]),
                    high=(hi[0], hi[1]),
                    safe_inside=bool(spec.get("safe_inside", True)),
                )
            )
    if not regions and "ObstacleNavigation" in config.env:
        obstacles = config.env_kwargs.get("obstacles", [(2.0, 2.0, 0.8)])
        for cx, cy, r in np.asarray(obstacles, dtype=float).reshape(-1, 3):
            regions.append(_Region("circle", (0, 1), center=(cx, cy), radius=r))
    if regions:
        regions = [r for r in regions if r.dims == regions[0].dims]
    return regions


def _draw_goal(ax: Axes, config: ExperimentConfig, dims: list[int]) -> None:
    """The cost target in the plane: a star, or a line when only one of the two is weighted."""
    spec = config.cost
    target = np.asarray(spec.target, dtype=float)
    weights = np.asarray(spec.weights, dtype=float)
    if spec.on != "state" or target.size <= max(dims):
        return
    w = np.diag(weights) if weights.ndim == 2 else weights
    active = [bool(w[d] > 0) for d in dims]
    style = {"color": PALETTE["green"], "label": "goal (cost target)"}
    if all(active):
        ax.plot(*target[dims], "*", mec="black", mew=0.5, ms=15, ls="none", **style)
    elif active[0]:
        style["label"] = (
            f"goal {state_name(config.to_dict(), dims[0])} = {target[dims[0]]:g} (cost target)"
        )
        ax.axvline(target[dims[0]], lw=2, ls="-.", **style)
    elif active[1]:
        style["label"] = (
            f"goal {state_name(config.to_dict(), dims[1])} = {target[dims[1]]:g} (cost target)"
        )
        ax.axhline(target[dims[1]], lw=2, ls="-.", **style)


def _draw_region(ax: Axes, region: _Region, first: bool) -> None:
    from matplotlib.patches import Circle, Rectangle

    style = {"facecolor": PALETTE["grey"], "alpha": 0.35, "edgecolor": "black", "hatch": "//"}
    if region.kind == "circle":
        label = "obstacle (unsafe)" if first else None
        ax.add_patch(Circle(region.center, region.radius, label=label, **style))
    elif region.safe_inside:
        ax.add_patch(
            Rectangle(
                region.low,
                region.high[0] - region.low[0],
                region.high[1] - region.low[1],
                fill=False,
                edgecolor="black",
                lw=1.5,
                ls="--",
                label="safe-region boundary" if first else None,
            )
        )
    else:
        ax.add_patch(
            Rectangle(
                region.low,
                region.high[0] - region.low[0],
                region.high[1] - region.low[1],
                label="unsafe region" if first else None,
                **style,
            )
        )


@with_style
def trajectories(
    run: RunLike, *, episode: int | None = None, show_random: bool = True
) -> FigureResult:
    """Trajectories in the plane of the 2-D constraints (obstacles, crossing) with predictions.

    The regions come from the circle and box constraints on two state coordinates in
    ``safety.constraints`` or, for the obstacle environment without them, from
    ``env_kwargs.obstacles`` (default one obstacle ``(2, 2, 0.8)``). Every learned episode is
    drawn (colour = order); ``episode`` (default: the last learned one with predictions) also gets
    its planned (predicted) mean trajectory with the 2σ ellipses of the predicted position
    (Mahalanobis distance 2). Violations are marked at the state after the violating step.
    The goal is the cost target.

    ``data``: ``dims``, ``episode``, ``trajectories`` (dict episode -> ``(L+1, 2)``),
    ``planned_means (T+1, 2)``, ``planned_covs (T+1, 2, 2)``, ``violations`` (dict
    ``"learned"`` / ``"random"`` -> ``(V, 2)`` points).
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    run = as_run(run)
    config = run.experiment
    regions = _plane_regions(config)
    if not regions:
        raise FigureDataError(
            f"{run.root}: config.toml has no circle or box constraint on two state coordinates "
            "in safety.constraints (and the environment has no obstacles)",
            run_dir=run.root,
            missing="config.toml:safety.constraints",
        )
    dims = list(regions[0].dims)
    learned = run.learned_episodes()
    if not learned:
        raise FigureDataError(
            f"{run.root}: no learned episode (metrics.csv and episodes/)",
            run_dir=run.root,
            missing="episodes/NNN.npz",
        )
    if episode is None:
        episode = default_episode(run, "predicted_means")
    planned = run.episode(episode, ("predicted_means", "predicted_covs"))
    fig = new_figure((6.0, 5.4))
    ax = fig.subplots()
    for i, region in enumerate(regions):
        _draw_region(ax, region, i == 0)
    paths: dict[int, np.ndarray] = {}
    kinds = run.kinds()
    if show_random:
        randoms = [e for e, k in kinds.items() if k == "random"]
        for i, e in enumerate(randoms):
            with contextlib.suppress(FigureDataError):
                xy = run.episode(e, ("states",))["states"][:, dims]
                paths[e] = xy
                ax.plot(
                    xy[:, 0],
                    xy[:, 1],
                    color=PALETTE["grey"],
                    lw=0.8,
                    ls="--",
                    alpha=0.8,
                    label="random rollouts" if i == 0 else None,
                )
    cmap = colormaps["viridis"]
    norm = Normalize(min(learned), max(max(learned), min(learned) + 1))
    viol_points: dict[str, list[np.ndarray]] = {"learned": [], "random": []}
    for e in sorted(paths) + learned:
        arrays = run.episode(e, ("states", "violations"))
        xy = arrays["states"][:, dims]
        hit = np.flatnonzero(np.asarray(arrays["violations"], dtype=bool)) + 1
        viol_points["learned" if e in learned else "random"].append(xy[hit])
        if e in learned:
            paths[e] = xy
            ax.plot(xy[:, 0], xy[:, 1], "-", color=cmap(norm(e)), lw=1.6, gid=f"episode_{e}")
    m = planned["predicted_means"][:, dims]
    S = planned["predicted_covs"][:, dims][:, :, dims]
    for t in range(m.shape[0]):
        ax.add_patch(
            ellipse(
                m[t],
                S[t],
                2.0,
                fill=False,
                edgecolor=PALETTE["orange"],
                lw=0.9,
                label=f"episode {episode}: predicted 2σ ellipses" if t == 0 else None,
            )
        )
    ax.plot(
        m[:, 0],
        m[:, 1],
        ".--",
        color=PALETTE["vermillion"],
        lw=1.0,
        ms=3,
        label=f"episode {episode}: predicted mean",
        gid="planned_mean",
    )
    violations = {k: np.concatenate(v) if v else np.zeros((0, 2)) for k, v in viol_points.items()}
    if violations["random"].size:
        ax.plot(
            violations["random"][:, 0],
            violations["random"][:, 1],
            "x",
            color=PALETTE["black"],
            ms=6,
            ls="none",
            label=f"violation, random rollouts ({len(violations['random'])} steps)",
            gid="violations_random",
        )
    n_learned = len(violations["learned"])
    ax.plot(
        violations["learned"][:, 0],
        violations["learned"][:, 1],
        "X",
        color=PALETTE["vermillion"],
        mec="black",
        mew=0.5,
        ms=9,
        ls="none",
        label=f"violation, learned episodes ({n_learned} steps)",
        gid="violations_learned",
    )
    start = np.asarray(config.initial_state.mean, dtype=float)
    if start.size > max(dims):
        ax.plot(*start[dims], "o", color="black", ms=7, ls="none", label="start")
    _draw_goal(ax, config, dims)
    bar = fig.colorbar(ScalarMappable(norm, cmap), ax=ax, label="learned episode", shrink=0.8)
    if len(learned) <= 12:
        bar.set_ticks(learned)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(state_label(config.to_dict(), dims[0]))
    ax.set_ylabel(state_label(config.to_dict(), dims[1]))
    ax.set_title(f"{run.label}: trajectories ({len(learned)} learned episodes)")
    ax.legend(loc="best", fontsize=7.5)
    return FigureResult(
        fig,
        {
            "dims": dims,
            "episode": episode,
            "trajectories": paths,
            "planned_means": m,
            "planned_covs": S,
            "violations": violations,
        },
    )

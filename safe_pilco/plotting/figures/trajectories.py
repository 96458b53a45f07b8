"""Figure ``trajectories``: trajectories in the plane of a 2-D circle or box constraint.

One panel per group of runs (its first seed): obstacles or the crossing, learned and random
trajectories, the predicted 2σ ellipses of the planned trajectory, violations, start and goal.
Script: ``paper_figs/trajectories.py``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import FigureDataError
from ..labels import state_label, state_name
from ..runs import GroupsLike, Run, RunGroup, as_groups, default_episode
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


def _draw_goal(ax: Axes, config: ExperimentConfig, dims: list[int], legend: bool = True) -> None:
    """The cost target in the plane: a star, or a line when only one of the two is weighted."""
    spec = config.cost
    target = np.asarray(spec.target, dtype=float)
    weights = np.asarray(spec.weights, dtype=float)
    if spec.on != "state" or target.size <= max(dims):
        return
    w = np.diag(weights) if weights.ndim == 2 else weights
    active = [bool(w[d] > 0) for d in dims]
    names = [state_name(config.to_dict(), d) for d in dims]
    if all(active):
        label = "goal (cost target)"
    elif active[0] or active[1]:
        j = 0 if active[0] else 1
        label = f"goal {names[j]} = {target[dims[j]]:g} (cost target)"
    else:
        return
    style = {"color": PALETTE["green"], "label": label if legend else "_nolegend_"}
    if all(active):
        ax.plot(*target[dims], "*", mec="black", mew=0.5, ms=15, ls="none", **style)
    elif active[0]:
        ax.axvline(target[dims[0]], lw=2, ls="-.", **style)
    else:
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


def _regions_of(run: Run) -> list[_Region]:
    regions = _plane_regions(run.experiment)
    if not regions:
        raise FigureDataError(
            f"{run.root}: config.toml has no circle or box constraint on two state coordinates "
            "in safety.constraints (and the environment has no obstacles)",
            run_dir=run.root,
            missing="config.toml:safety.constraints",
        )
    return regions


def _learned_of(run: Run) -> list[int]:
    learned = run.learned_episodes()
    if not learned:
        raise FigureDataError(
            f"{run.root}: no learned episode (metrics.csv and episodes/)",
            run_dir=run.root,
            missing="episodes/NNN.npz",
        )
    return learned


def _planned_number(run: Run, episode: int | None) -> int:
    """The learned-episode number whose planned trajectory is drawn (``episode``, or the last
    learned one with predictions)."""
    return (
        episode
        if episode is not None
        else run.learned_number(default_episode(run, "predicted_means"))
    )


def _draw_run(
    ax: Axes,
    group: RunGroup,
    episode: int | None,
    show_random: bool,
    cmap: Any,
    norm: Any,
    first_panel: bool,
    planned_label: str,
    planned_shared: bool,
) -> dict[str, Any]:
    """One group's first run in its panel; returns its ``data`` (episodes as learned numbers)."""
    run = group.first
    config = run.experiment
    regions = _regions_of(run)
    dims = list(regions[0].dims)
    learned = _learned_of(run)
    index = (
        default_episode(run, "predicted_means") if episode is None else run.episode_index(episode)
    )
    number = run.learned_number(index)
    planned = run.episode(index, ("predicted_means", "predicted_covs"))
    for i, region in enumerate(regions):
        _draw_region(ax, region, i == 0 and first_panel)
    paths: dict[int, np.ndarray] = {}
    kinds = run.kinds()
    if show_random:
        randoms = [e for e, k in kinds.items() if k == "random"]
        for i, e in enumerate(randoms):
            with contextlib.suppress(FigureDataError):
                xy = run.episode(e, ("states",))["states"][:, dims]
                paths[run.learned_number(e)] = xy
                ax.plot(
                    xy[:, 0],
                    xy[:, 1],
                    color=PALETTE["grey"],
                    lw=0.8,
                    ls="--",
                    alpha=0.8,
                    label="random rollouts" if i == 0 and first_panel else None,
                )
    viol_points: dict[str, list[np.ndarray]] = {"learned": [], "random": []}
    random_indices = [
        e for e, k in kinds.items() if k == "random" and run.learned_number(e) in paths
    ]
    for e in random_indices + learned:
        arrays = run.episode(e, ("states", "violations"))
        xy = arrays["states"][:, dims]
        hit = np.flatnonzero(np.asarray(arrays["violations"], dtype=bool)) + 1
        viol_points["learned" if e in learned else "random"].append(xy[hit])
        if e in learned:
            k = run.learned_number(e)
            paths[k] = xy
            ax.plot(
                xy[:, 0],
                xy[:, 1],
                "-",
                color=cmap(norm(k)),
                lw=1.6,
                gid=f"episode[{group.label}]{k}",
            )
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
                label=f"{planned_label}: predicted 2σ ellipses" if t == 0 and first_panel else None,
            )
        )
    ax.plot(
        m[:, 0],
        m[:, 1],
        ".--",
        color=PALETTE["vermillion"],
        lw=1.0,
        ms=3,
        label=f"{planned_label}: predicted mean" if first_panel else None,
        gid=f"planned_mean[{group.label}]",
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
            label="violation, random rollout" if first_panel else None,
            gid=f"violations_random[{group.label}]",
        )
    ax.plot(
        violations["learned"][:, 0],
        violations["learned"][:, 1],
        "X",
        color=PALETTE["vermillion"],
        mec="black",
        mew=0.5,
        ms=9,
        ls="none",
        label="violation, learned episode" if first_panel else None,
        gid=f"violations_learned[{group.label}]",
    )
    start = np.asarray(config.initial_state.mean, dtype=float)
    if start.size > max(dims):
        ax.plot(
            *start[dims],
            "o",
            color="black",
            ms=7,
            ls="none",
            label="start" if first_panel else None,
        )
    _draw_goal(ax, config, dims, legend=first_panel)
    n_viol = len(violations["learned"])
    planned_text = "" if planned_shared else f", planned: learned episode {number}"
    ax.set_title(
        f"{group.describe(run)}\n{len(learned)} learned episodes, {n_viol} violating "
        f"step{'s' if n_viol != 1 else ''}{planned_text}",
        fontsize=8.5,
    )
    ax.set_xlabel(state_label(config.to_dict(), dims[0]))
    ax.set_ylabel(state_label(config.to_dict(), dims[1]))
    return {
        "run": run.root,
        "dims": dims,
        "episode": number,
        "trajectories": paths,
        "planned_means": m,
        "planned_covs": S,
        "violations": violations,
    }


@with_style
def trajectories(
    groups: GroupsLike, *, episode: int | None = None, show_random: bool = True
) -> FigureResult:
    """Trajectories in the plane of the 2-D constraints (obstacles, crossing) with predictions,
    one panel per group of runs (the group's first seed; panels share their axes).

    ``groups``: run directories (grouped by :func:`~safe_pilco.plotting.runs.group_runs`), a
    mapping ``label -> runs`` or :class:`~safe_pilco.plotting.runs.RunGroup` objects; each
    panel's title names its group and seed. The regions come from the circle and box
    constraints on two state coordinates in ``safety.constraints`` or, for the obstacle
    environment without them, from ``env_kwargs.obstacles`` (default one obstacle
    ``(2, 2, 0.8)``). Every learned episode is drawn, coloured by its learned-episode number
    (1 = the first after the random rollouts; the colour bar); learned episode ``episode``
    (default: the last one with predictions) also gets its planned (predicted) mean trajectory
    with the 2σ ellipses of the predicted position (Mahalanobis distance 2). Violations are
    marked at the state after the violating step. The goal is the cost target.

    ``data``: ``groups`` (labels) and ``per_group``: label -> ``run``, ``dims``, ``episode``
    (learned-episode number of the planned trajectory), ``trajectories`` (dict learned-episode
    number -> ``(L+1, 2)``; random rollouts at numbers ≤ 0), ``planned_means (T+1, 2)``,
    ``planned_covs (T+1, 2, 2)``, ``violations`` (dict ``"learned"`` / ``"random"`` ->
    ``(V, 2)`` points).
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import BoundaryNorm

    groups = as_groups(groups)
    for group in groups:  # every reason a panel cannot be drawn, before drawing any
        _regions_of(group.first)
        _learned_of(group.first)
    numbers = sorted(
        {group.first.learned_number(e) for group in groups for e in group.first.learned_episodes()}
    )
    top = max(numbers)
    cmap = colormaps["viridis"]
    norm = BoundaryNorm(np.arange(0.5, top + 1.0), cmap.N)
    planned = {_planned_number(g.first, episode) for g in groups}
    shared = len(planned) == 1
    planned_label = (
        f"planned trajectory of learned episode {planned.pop()}" if shared else "planned trajectory"
    )
    n = len(groups)
    fig = new_figure((3.0 * n + 1.0, 4.9) if n > 1 else (6.0, 5.6))
    axes = np.atleast_1d(fig.subplots(1, n, sharex=True, sharey=True, squeeze=False)).ravel()
    per_group = {}
    for i, (ax, group) in enumerate(zip(axes, groups, strict=True)):
        per_group[group.label] = _draw_run(
            ax, group, episode, show_random, cmap, norm, i == 0, planned_label, shared
        )
        ax.set_aspect("equal", adjustable="box" if n > 1 else "datalim")
        if i > 0:
            ax.set_ylabel("")
    bar = fig.colorbar(
        ScalarMappable(norm, cmap), ax=list(axes), label="learned episode", shrink=0.8, aspect=30
    )
    step = max(1, int(np.ceil(top / 12)))
    bar.set_ticks(list(range(1, top + 1, step)))
    handles, texts = axes[0].get_legend_handles_labels()
    fig.legend(handles, texts, loc="outside lower center", ncol=2, fontsize=7.5)
    if n > 1:
        fig.suptitle(f"{groups[0].family}: trajectories, one panel per group")
    return FigureResult(fig, {"groups": list(per_group), "per_group": per_group})

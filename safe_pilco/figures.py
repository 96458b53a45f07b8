"""Paper figures from run directories (matplotlib, headless).

Every figure function reads one or more run directories written by :mod:`safe_pilco.loop` and
returns a :class:`FigureResult`: the matplotlib :class:`~matplotlib.figure.Figure` and the arrays
it draws (for inspection and tests). Figures are built with matplotlib's object API (no
``pyplot``, no GUI backend, no global figure registry), so they work headless whatever
``MPLBACKEND`` is. :func:`save_figure` writes PNG and/or PDF files; :func:`make_figures` makes
every figure a set of runs supports (this is what ``safe-pilco figures`` and
``paper_figs/make_all.py`` call).

The figures (names as used by ``--only``):

``learning_curves``
    realised cost per episode, median and interquartile range over seeds, with the predicted
    expected cost ± 2 × ``predicted_cost_std_bound`` (an *upper bound* on the std of the total:
    Σ_t σ_t).
``prediction``
    long-term prediction of one learned episode: predicted state means ± 2σ against the realised
    trajectory, per state dimension.
``trajectories``
    the x–y plane of a 2-D circle or box constraint (obstacles, crossing): learned and random
    trajectories, the predicted 2σ ellipses of the planned trajectory, violations, start, goal.
``safety_performance``
    Safe-PILCO against plain PILCO over seeds: violations and return per episode, and the effect
    of the threshold ε (when several ε were run) or the penalty λ per iteration.
``calibration``
    reliability diagram of the per-step predicted violation probabilities, per constraint.
``rejections``
    candidate risks against ε, rejected candidates and λ over the iterations.
``model_check``
    the final GP model's one-step predictions of held-out transitions (the last episode) with 2σ
    error bars, against the realised increments.

A figure whose inputs are missing raises :class:`FigureDataError`, naming the missing file or key;
partial runs (interrupted, or still running) are plotted with what exists. Nothing here writes to
a run directory.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import functools
import json
import math
import sys
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .runs import load_npz, read_metrics

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "FIGURES",
    "PALETTE",
    "FigureDataError",
    "FigureResult",
    "MakeReport",
    "Run",
    "add_figure_arguments",
    "add_figures_command",
    "figure_script",
    "find_runs",
    "group_runs",
    "learning_curves",
    "long_term_prediction",
    "make_figures",
    "model_check",
    "rejections",
    "risk_calibration",
    "run_figures_command",
    "safety_performance",
    "save_figure",
    "trajectories",
    "wilson_interval",
]

# ------------------------------------------------------------------------------------- style
#: Okabe & Ito's colour-blind safe palette.
PALETTE: dict[str, str] = {
    "blue": "#0072B2",
    "orange": "#E69F00",
    "green": "#009E73",
    "vermillion": "#D55E00",
    "purple": "#CC79A7",
    "sky": "#56B4E9",
    "yellow": "#F0E442",
    "black": "#000000",
    "grey": "#8C8C8C",
}
_CYCLE = [PALETTE[k] for k in ("blue", "orange", "green", "vermillion", "purple", "sky", "black")]


def _style() -> dict[str, Any]:
    from matplotlib import cycler

    return {
        "font.family": "DejaVu Sans",
        "font.size": 10,
        "axes.titlesize": 10.5,
        "axes.labelsize": 10,
        "legend.fontsize": 8.5,
        "legend.framealpha": 0.85,
        "xtick.labelsize": 9,
        "ytick.labelsize": 9,
        "axes.prop_cycle": cycler(color=_CYCLE),
        "axes.grid": True,
        "grid.alpha": 0.3,
        "grid.linewidth": 0.6,
        "axes.spines.top": False,
        "axes.spines.right": False,
        "lines.linewidth": 1.6,
        "lines.markersize": 4.5,
        "errorbar.capsize": 2.5,
        "pdf.fonttype": 42,
        "savefig.bbox": "tight",
        "savefig.pad_inches": 0.05,
    }


@contextlib.contextmanager
def _styled() -> Iterator[None]:
    import matplotlib

    with matplotlib.rc_context(_style()):
        yield


def _figure(figsize: tuple[float, float]) -> Figure:
    """A new figure (object API: nothing registered with pyplot, no GUI backend involved)."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def _with_style(func: Callable[..., FigureResult]) -> Callable[..., FigureResult]:
    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> FigureResult:
        with _styled():
            return func(*args, **kwargs)

    return wrapper


# --------------------------------------------------------------------------- errors, results
class FigureDataError(Exception):
    """A figure's input is missing: names the run directory and the missing file or key."""

    def __init__(self, message: str, *, run_dir: Path | None = None, missing: str = "") -> None:
        super().__init__(message)
        self.run_dir = run_dir
        self.missing = missing


@dataclass
class FigureResult:
    """A figure and the arrays it draws (``data``; keys are documented per figure)."""

    figure: Figure
    data: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------------------ run reading
def _float(text: str | None) -> float:
    return math.nan if text is None or text == "" else float(text)


class Run:
    """Read-only view of one run directory; files are read on first use and cached."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self._cache: dict[str, Any] = {}

    def __repr__(self) -> str:
        return f"Run({str(self.root)!r})"

    def require(self, relative: str) -> Path:
        """The path of ``relative`` in the run; :class:`FigureDataError` if it does not exist."""
        path = self.root / relative
        if not path.exists():
            raise FigureDataError(
                f"{self.root}: missing {relative}", run_dir=self.root, missing=relative
            )
        return path

    @property
    def config(self) -> dict[str, Any]:
        """``config.toml`` with the defaults of every key filled in."""
        if "config" not in self._cache:
            from .experiments import DEFAULTS, _merge

            text = self.require("config.toml").read_text()
            self._cache["config"] = _merge(DEFAULTS, tomllib.loads(text))
        return self._cache["config"]

    @property
    def name(self) -> str:
        return str(self.config["name"])

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def label(self) -> str:
        return f"{self.name} seed {self.seed}"

    @property
    def rows(self) -> list[dict[str, str]]:
        """The rows of ``metrics.csv`` (strings; empty where not applicable)."""
        if "rows" not in self._cache:
            self.require("metrics.csv")
            self._cache["rows"] = read_metrics(self.root)
        return self._cache["rows"]

    def column(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """``(episodes, values)`` of a ``metrics.csv`` column as floats (NaN where empty)."""
        rows = self.rows
        if rows and key not in rows[0]:
            raise FigureDataError(
                f"{self.root}: metrics.csv has no column {key!r}",
                run_dir=self.root,
                missing=f"metrics.csv:{key}",
            )
        episodes = np.array([int(r["episode"]) for r in rows], dtype=int)
        return episodes, np.array([_float(r.get(key)) for r in rows])

    def kinds(self) -> dict[int, str]:
        return {int(r["episode"]): r["kind"] for r in self.rows}

    def learned_episodes(self) -> list[int]:
        """Learned episodes (per ``metrics.csv``) whose episode file exists."""
        return [
            e
            for e, kind in self.kinds().items()
            if kind == "learned" and (self.root / _episode_file(e)).exists()
        ]

    def episode(self, index: int, keys: Sequence[str] = ()) -> dict[str, np.ndarray]:
        """The arrays of ``episodes/NNN.npz``; :class:`FigureDataError` if a key is missing."""
        relative = _episode_file(index)
        cache_key = f"episode:{index}"
        if cache_key not in self._cache:
            self._cache[cache_key] = load_npz(self.require(relative))
        arrays = self._cache[cache_key]
        for key in keys:
            if key not in arrays:
                raise FigureDataError(
                    f"{self.root}: {relative} has no {key!r}",
                    run_dir=self.root,
                    missing=f"{relative}:{key}",
                )
        return arrays

    @property
    def decisions(self) -> list[dict[str, Any]]:
        """The Safe-PILCO decisions of ``decisions.jsonl`` (one per learned iteration)."""
        if "decisions" not in self._cache:
            text = self.require("decisions.jsonl").read_text()
            self._cache["decisions"] = [json.loads(x) for x in text.splitlines() if x.strip()]
        return self._cache["decisions"]


RunLike = Run | Path | str


def _episode_file(index: int) -> str:
    return f"episodes/{index:03d}.npz"


def _as_run(run: RunLike) -> Run:
    return run if isinstance(run, Run) else Run(run)


def _as_runs(runs: RunLike | Sequence[RunLike]) -> list[Run]:
    if isinstance(runs, Run | Path | str):
        return [_as_run(runs)]
    out = [_as_run(r) for r in runs]
    if not out:
        raise ValueError("runs: expected at least one run directory")
    return out


# --------------------------------------------------------------------------- state labels
#: (name, unit) of each state coordinate of the known environments.
_STATE_LABELS: dict[str, tuple[tuple[str, str], ...]] = {
    "SafePilco/CartPoleSwingUp-v0": (
        ("cart position $x$", "m"),
        ("cart velocity $\\dot x$", "m/s"),
        ("pole angular velocity $\\dot\\theta$", "rad/s"),
        ("pole angle $\\theta$", "rad"),
    ),
    "SafePilco/PendulumSwingUp-v0": (
        ("angular velocity $\\dot\\theta$", "rad/s"),
        ("angle $\\theta$", "rad"),
    ),
    "SafePilco/LinearCars-v0": (
        ("car 1 position $x_1$", "m"),
        ("car 1 velocity $v_1$", "m/s"),
        ("car 2 position $x_2$", "m"),
        ("car 2 velocity $v_2$", "m/s"),
    ),
    "SafePilco/ObstacleNavigation-v0": (
        ("position $p_x$", "m"),
        ("position $p_y$", "m"),
        ("velocity $v_x$", "m/s"),
        ("velocity $v_y$", "m/s"),
    ),
    "SafePilco/MountainCarFixedStart-v0": (("position", "m"), ("velocity", "m/s")),
    "SafePilco/PendulumFixedStart-v0": (
        ("angle $\\theta$ (0 upright)", "rad"),
        ("angular velocity $\\dot\\theta$", "rad/s"),
    ),
    "SafePilco/CartDoublePendulum-v0": (
        ("cart position $x$", "m"),
        ("cart velocity $\\dot x$", "m/s"),
        ("$\\dot\\theta_1$", "rad/s"),
        ("$\\dot\\theta_2$", "rad/s"),
        ("$\\theta_1$", "rad"),
        ("$\\theta_2$", "rad"),
    ),
    "SafePilco/Unicycle-v0": (
        *((f"$\\dot\\{a}$", "rad/s") for a in ("theta", "phi", "psi_w", "psi_f", "psi_t")),
        ("$x$", "m"),
        ("$y$", "m"),
        *((f"$\\{a}$", "rad") for a in ("theta", "phi", "psi_w", "psi_f", "psi_t")),
    ),
}


def _state_label(config: dict[str, Any], d: int, prefix: str = "") -> str:
    """Axis label of state coordinate ``d`` with its unit (``x[d] (raw units)`` if unknown)."""
    known = _STATE_LABELS.get(str(config.get("env", "")), ())
    if d < len(known):
        name, unit = known[d]
        return f"{prefix}{name} [{unit}]"
    return f"{prefix}state $x_{{{d}}}$ [raw units]"


def _state_name(config: dict[str, Any], d: int) -> str:
    known = _STATE_LABELS.get(str(config.get("env", "")), ())
    return known[d][0] if d < len(known) else f"$x_{{{d}}}$"


# -------------------------------------------------------------------------- small helpers
def _stack_by_episode(runs: Sequence[Run], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(episodes (E,), values (S, E))`` of a metrics column, NaN where a run lacks it."""
    columns = [r.column(key) for r in runs]
    n = max((int(e.max()) + 1 for e, _ in columns if e.size), default=0)
    values = np.full((len(runs), n), np.nan)
    for s, (episodes, column) in enumerate(columns):
        values[s, episodes] = column
    return np.arange(n), values


def _nan_quantiles(values: np.ndarray, qs: Sequence[float]) -> list[np.ndarray]:
    """Quantiles over axis 0 ignoring NaN (NaN where a column has no value)."""
    out = [np.full(values.shape[1], np.nan) for _ in qs]
    has = ~np.all(np.isnan(values), axis=0)
    if has.any():
        for q, arr in zip(qs, out, strict=True):
            arr[has] = np.nanquantile(values[:, has], q, axis=0)
    return out


def _shade_random(ax: Axes, runs: Sequence[Run]) -> None:
    """Grey band over the random rollouts (those of the first run: all seeds share the config)."""
    randoms = [e for e, k in runs[0].kinds().items() if k == "random"]
    if randoms:
        ax.axvspan(
            min(randoms) - 0.5,
            max(randoms) + 0.5,
            color=PALETTE["grey"],
            alpha=0.15,
            lw=0,
            label="random rollouts",
        )


def _median_band(
    ax: Axes,
    episodes: np.ndarray,
    values: np.ndarray,
    *,
    color: str,
    label: str,
    gid: str,
    marker: str = "o",
) -> dict[str, np.ndarray]:
    q25, median, q75 = _nan_quantiles(values, (0.25, 0.5, 0.75))
    n = values.shape[0]
    if n > 1:
        ax.fill_between(
            episodes, q25, q75, color=color, alpha=0.25, lw=0, label=f"{label}: interquartile range"
        )
    present = (~np.isnan(values)).sum(axis=0)
    present = present[present > 0]
    lo_n, hi_n = (int(present.min()), int(present.max())) if present.size else (n, n)
    seeds = f"{hi_n}" if lo_n == hi_n else f"{lo_n}–{hi_n}"
    what = f"{label} (median of {seeds} seeds)" if n > 1 else label
    ax.plot(episodes, median, marker=marker, color=color, label=what, gid=gid)
    return {"median": median, "q25": q25, "q75": q75}


def _integer_ticks(ax: Axes) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def _log_if_wide(ax: Axes, values: np.ndarray) -> None:
    """Log scale for positive values spanning more than a decade."""
    finite = values[np.isfinite(values)]
    if finite.size and finite.min() > 0 and finite.max() > 10 * finite.min():
        ax.set_yscale("log")


def _ellipse(mean: np.ndarray, cov: np.ndarray, n_std: float = 2.0, **kwargs: Any) -> Any:
    """A matplotlib Ellipse of ``(x - m)ᵀ S⁻¹ (x - m) = n_std²`` for a 2-D Gaussian."""
    from matplotlib.patches import Ellipse

    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    vals = np.clip(vals, 0.0, None)
    angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
    return Ellipse(
        (float(mean[0]), float(mean[1])),
        width=2 * n_std * math.sqrt(vals[1]),
        height=2 * n_std * math.sqrt(vals[0]),
        angle=angle,
        **kwargs,
    )


def wilson_interval(
    k: np.ndarray, n: np.ndarray, z: float = 1.959963984540054
) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval (95 % for the default ``z``) of a binomial proportion ``k / n``.

    NaN where ``n = 0``. Well-behaved at ``k = 0`` and ``k = n``, unlike ``p ± z √(p(1-p)/n)``.
    """
    k, n = np.asarray(k, dtype=float), np.asarray(n, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        denom = 1.0 + z**2 / n
        centre = (p + z**2 / (2 * n)) / denom
        half = z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    lo, hi = centre - half, centre + half
    lo[n == 0], hi[n == 0] = np.nan, np.nan
    return np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)


# ------------------------------------------------------------------------- 1 learning curves
@_with_style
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
    runs = _as_runs(runs)
    episodes, realised = _stack_by_episode(runs, "realised_cost")
    _, predicted = _stack_by_episode(runs, "predicted_cost")
    _, bound = _stack_by_episode(runs, "predicted_cost_std_bound")
    fig = _figure((6.4, 4.0))
    ax = fig.subplots()
    _shade_random(ax, runs)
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
    stats = _median_band(
        ax, episodes, realised, color=PALETTE["blue"], label="realised cost", gid="realised_median"
    )
    (pred_median,) = _nan_quantiles(predicted, (0.5,))
    (bound_median,) = _nan_quantiles(bound, (0.5,))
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
    _integer_ticks(ax)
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


# ---------------------------------------------------------------------- 2 long-term prediction
def _default_episode(run: Run, key: str) -> int:
    for e in reversed(run.learned_episodes()):
        if key in run.episode(e):
            return e
    raise FigureDataError(
        f"{run.root}: no learned episode in episodes/ has {key!r} (metrics.csv lists "
        f"{sum(k == 'learned' for k in run.kinds().values())} learned episodes)",
        run_dir=run.root,
        missing=f"episodes/NNN.npz:{key}",
    )


@_with_style
def long_term_prediction(
    run: RunLike, episode: int | None = None, *, dims: Sequence[int] | None = None
) -> FigureResult:
    """Predicted state means ± 2σ over the horizon against the realised trajectory.

    ``episode``: a learned episode (default: the last one with predictions). ``dims``: the state
    coordinates to draw (default: all). ``data``: ``episode``, ``t (T+1,)``, ``means (T+1, D)``,
    ``std (T+1, D)``, ``states (L+1, D)`` (``L <= T``: the episode may have terminated early).
    Needs ``episodes/NNN.npz`` with ``predicted_means`` and ``predicted_covs``.
    """
    run = _as_run(run)
    if episode is None:
        episode = _default_episode(run, "predicted_means")
    arrays = run.episode(episode, ("states", "predicted_means", "predicted_covs"))
    states, means = arrays["states"], arrays["predicted_means"]
    std = np.sqrt(np.clip(np.diagonal(arrays["predicted_covs"], axis1=1, axis2=2), 0.0, None))
    D = means.shape[1]
    dims = list(range(D)) if dims is None else [int(d) for d in dims]
    ncols = 1 if len(dims) <= 4 else 2
    nrows = math.ceil(len(dims) / ncols)
    fig = _figure((6.4 if ncols == 1 else 9.0, 1.75 * nrows + 0.7))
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
        ax.set_ylabel(_state_label(config, d), fontsize=8.5)
    for ax in axes[len(dims) :]:
        ax.set_visible(False)
    for ax in axes[-ncols:]:
        ax.set_xlabel("time step t (decisions)")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(f"{run.label}, episode {episode}: long-term prediction vs realised")
    return FigureResult(
        fig, {"episode": episode, "t": t, "means": means, "std": std, "states": states}
    )


# --------------------------------------------------------------------------- 3 trajectories
@dataclass
class _Region:
    kind: str  # "circle" or "box"
    dims: tuple[int, int]
    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0
    low: tuple[float, float] = (0.0, 0.0)
    high: tuple[float, float] = (0.0, 0.0)
    safe_inside: bool = False


def _plane_regions(config: dict[str, Any]) -> list[_Region]:
    """The 2-D regions of the configured constraints (or the obstacle environment's obstacles)."""
    regions: list[_Region] = []
    for spec in config["safety"]["constraints"]:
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
    if not regions and "ObstacleNavigation" in str(config["env"]):
        obstacles = config["env_kwargs"].get("obstacles", [(2.0, 2.0, 0.8)])
        for cx, cy, r in np.asarray(obstacles, dtype=float).reshape(-1, 3):
            regions.append(_Region("circle", (0, 1), center=(cx, cy), radius=r))
    if regions:
        regions = [r for r in regions if r.dims == regions[0].dims]
    return regions


def _draw_goal(ax: Axes, config: dict[str, Any], dims: list[int]) -> None:
    """The cost target in the plane: a star, or a line when only one of the two is weighted."""
    spec = config["cost"]
    target = np.asarray(spec["target"], dtype=float)
    weights = np.asarray(spec["weights"], dtype=float)
    if spec["on"] != "state" or target.size <= max(dims):
        return
    w = np.diag(weights) if weights.ndim == 2 else weights
    active = [bool(w[d] > 0) for d in dims]
    style = {"color": PALETTE["green"], "label": "goal (cost target)"}
    if all(active):
        ax.plot(*target[dims], "*", mec="black", mew=0.5, ms=15, ls="none", **style)
    elif active[0]:
        style["label"] = f"goal {_state_name(config, dims[0])} = {target[dims[0]]:g} (cost target)"
        ax.axvline(target[dims[0]], lw=2, ls="-.", **style)
    elif active[1]:
        style["label"] = f"goal {_state_name(config, dims[1])} = {target[dims[1]]:g} (cost target)"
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


@_with_style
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

    run = _as_run(run)
    config = run.config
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
        episode = _default_episode(run, "predicted_means")
    planned = run.episode(episode, ("predicted_means", "predicted_covs"))
    fig = _figure((6.0, 5.4))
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
            _ellipse(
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
    start = np.asarray(config["initial_state"]["mean"], dtype=float)
    if start.size > max(dims):
        ax.plot(*start[dims], "o", color="black", ms=7, ls="none", label="start")
    _draw_goal(ax, config, dims)
    bar = fig.colorbar(ScalarMappable(norm, cmap), ax=ax, label="learned episode", shrink=0.8)
    if len(learned) <= 12:
        bar.set_ticks(learned)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(_state_label(config, dims[0]))
    ax.set_ylabel(_state_label(config, dims[1]))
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


# -------------------------------------------------------------------- 4 safety vs performance
@_with_style
def safety_performance(
    safe_runs: RunLike | Sequence[RunLike],
    unsafe_runs: RunLike | Sequence[RunLike],
    *,
    labels: tuple[str, str] = ("Safe-PILCO", "PILCO"),
) -> FigureResult:
    """Safe-PILCO against plain PILCO over seeds, and the effect of ε or of λ.

    Panels: (a) violations per episode, (b) return per episode (median and interquartile range
    over seeds), (c) with several thresholds ε among the safe runs: violations and return per
    learned episode against ε (one point per run); with one ε: the penalty λ of each iteration per
    seed. Rejected iterations (nothing run) are gaps.

    ``data``: ``episodes``, ``safe_violations``, ``unsafe_violations``, ``safe_return``,
    ``unsafe_return`` (each ``(S, E)``), ``epsilons`` (per safe run), ``penalty (S, E)``.
    """
    safe, unsafe = _as_runs(safe_runs), _as_runs(unsafe_runs)
    names = _run_names(safe)
    fig = _figure((12.0, 3.9))
    ax_v, ax_r, ax_e = fig.subplots(1, 3)
    data: dict[str, Any] = {}
    colors = (PALETTE["blue"], PALETTE["vermillion"])
    markers = ("o", "s")
    for group, label, color, marker, key in zip(
        (safe, unsafe), labels, colors, markers, ("safe", "unsafe"), strict=True
    ):
        episodes, violations = _stack_by_episode(group, "violations")
        _, returns = _stack_by_episode(group, "realised_return")
        _median_band(
            ax_v,
            episodes,
            violations,
            color=color,
            label=label,
            gid=f"{key}_violations",
            marker=marker,
        )
        _median_band(
            ax_r, episodes, returns, color=color, label=label, gid=f"{key}_return", marker=marker
        )
        data[f"{key}_violations"], data[f"{key}_return"] = violations, returns
        if len(episodes) > len(data.get("episodes", ())):
            data["episodes"] = episodes
    for ax in (ax_v, ax_r):
        _shade_random(ax, safe)
        ax.set_xlabel("episode")
        _integer_ticks(ax)
    ax_v.set_ylabel("violations per episode [steps]")
    ax_v.set_title("(a) constraint violations")
    ax_r.set_ylabel("return per episode (environment reward)")
    ax_r.set_title("(b) performance")
    handles, texts = ax_v.get_legend_handles_labels()
    fig.legend(handles, texts, loc="outside lower center", ncol=5, fontsize=8)
    epsilons = [float(r.config["safety"]["threshold"]) for r in safe]
    data["epsilons"] = epsilons
    episodes, penalty = _stack_by_episode(safe, "penalty")
    data["penalty"] = penalty
    if len(set(epsilons)) > 1:
        per_v, per_r = [], []
        for run in safe:
            learned = [k == "learned" for k in run.kinds().values()]
            _, v = run.column("violations")
            _, ret = run.column("realised_return")
            mask = np.array(learned, dtype=bool)
            per_v.append(np.nanmean(v[mask]) if mask.any() else np.nan)
            per_r.append(np.nanmean(ret[mask]) if mask.any() else np.nan)
        ax_e.plot(epsilons, per_v, "o", color=PALETTE["blue"], label="violations", gid="eps_v")
        ax_e.set_xscale("log")
        ax_e.set_xlabel("risk threshold ε")
        ax_e.set_ylabel("violations per learned episode [steps]", color=PALETTE["blue"])
        twin = ax_e.twinx()
        twin.plot(epsilons, per_r, "s", color=PALETTE["orange"], label="return", gid="eps_r")
        twin.set_ylabel("return per learned episode", color=PALETTE["orange"])
        twin.grid(False)
        ax_e.set_title("(c) effect of the threshold ε (one point per run)")
        data["eps_violations"], data["eps_return"] = np.array(per_v), np.array(per_r)
    else:
        for s, run in enumerate(safe):
            ax_e.plot(
                episodes,
                penalty[s],
                "o-",
                color=_CYCLE[s % len(_CYCLE)],
                ms=3.5,
                label=names[s],
                gid=f"penalty_seed{run.seed}",
            )
        _log_if_wide(ax_e, penalty)
        _integer_ticks(ax_e)
        ax_e.set_xlabel("episode (learned iterations)")
        ax_e.set_ylabel("penalty λ used in the policy search")
        eps = f"{epsilons[0]:g}" if epsilons else "?"
        ax_e.set_title(f"(c) penalty λ per iteration (ε = {eps})")
        ax_e.legend(loc="best", fontsize=7.5, ncol=2)
    fig.suptitle(
        f"{safe[0].name} ({len(safe)} seeds) vs {unsafe[0].name} ({len(unsafe)} seeds): "
        "safety and performance"
    )
    return FigureResult(fig, data)


# ---------------------------------------------------------------------------- 5 calibration
def _constraint_text(spec: dict[str, Any], config: dict[str, Any]) -> str:
    kind = spec.get("type", "?")
    if kind == "circle":
        names = ", ".join(_state_name(config, d) for d in spec["dims"])
        c = ", ".join(f"{v:g}" for v in spec["center"])
        return f"circle on ({names}): centre ({c}), r = {spec['radius']:g}"
    if kind == "box":
        names = ", ".join(_state_name(config, d) for d in spec["dims"])
        inside = "safe inside" if spec.get("safe_inside", True) else "unsafe inside"
        return f"box on ({names}), {inside}"
    return f"half-space a·x ≤ {spec.get('b', '?')}"


def _realised_violations(
    run: Run, arrays: dict[str, np.ndarray], K: int, L: int, outcome: str
) -> tuple[np.ndarray, str]:
    """``(L, K)`` booleans: was constraint ``k`` violated at step ``t`` (``t = 1..L``)."""
    g = arrays.get("constraint_values")
    if outcome in ("auto", "constraint_values") and g is not None and g.shape[1] == K:
        return np.asarray(g[:L] > 0), "constraint_values > 0"
    if outcome == "constraint_values":
        raise FigureDataError(
            f"{run.root}: episode files have no constraint_values with {K} columns",
            run_dir=run.root,
            missing="episodes/NNN.npz:constraint_values",
        )
    import torch

    from .loop import build_constraints

    states = torch.as_tensor(arrays["states"][1 : L + 1], dtype=torch.float64)
    constraints = build_constraints(run.config, states.shape[1])
    return (
        np.stack([c.violated(states).numpy() for c in constraints], axis=1),
        "configured constraints at the realised states",
    )


def _calibration_edges(p: np.ndarray, bins: int, binning: str) -> np.ndarray:
    if binning == "uniform":
        return np.linspace(0.0, 1.0, bins + 1)
    positive = p[p > 0]
    low = max(float(positive.min()) if positive.size else 1e-8, 1e-8)
    first = math.floor(math.log10(low))
    return np.logspace(first, 0.0, 2 * (-first) + 1)


@_with_style
def risk_calibration(
    runs: RunLike | Sequence[RunLike],
    *,
    bins: int = 10,
    binning: str = "auto",
    outcome: str = "auto",
) -> FigureResult:
    """Reliability diagram of the per-step violation probabilities, per constraint.

    Pools every learned episode of ``runs``: the predicted ``P(g_k(x_t) > 0)`` of step ``t``
    (``predicted_violation_prob``) against whether the realised state violated constraint ``k``
    (``outcome="auto"``: ``constraint_values > 0`` when the episode has one column per configured
    constraint, else the configured constraints evaluated at the realised states; or force
    ``"constraint_values"`` / ``"states"``). Bins: ``binning="uniform"``: ``bins`` equal-width
    bins on [0, 1]; ``"log"``: two bins per decade from the smallest positive prediction's decade
    (at least 1e-8; smaller values go in the first bin) to 1, on a log axis (Safe-PILCO's
    predictions are mostly tiny); ``"auto"``: uniform when some prediction reaches 0.2, else log.
    Points at the mean predicted probability of each bin with the observed frequency and its 95 %
    Wilson interval; bin counts below. Note ``constraint_values`` is the worst value over the ``subs``
    repeats of an action, so with ``subs > 1`` it counts violations between decision times that
    the per-step prediction does not cover.

    ``data``: ``per_constraint`` (one dict per constraint: ``edges``, ``counts``, ``positives``,
    ``mean_predicted``, ``frequency``, ``lo``, ``hi``, ``expected``, ``observed``), ``source``.
    """
    if binning not in ("auto", "uniform", "log"):
        raise ValueError(f"binning: expected 'auto', 'uniform' or 'log', got {binning!r}")
    if outcome not in ("auto", "constraint_values", "states"):
        raise ValueError(
            f"outcome: expected 'auto', 'constraint_values' or 'states', got {outcome!r}"
        )
    runs = _as_runs(runs)
    preds: list[np.ndarray] = []
    obs: list[np.ndarray] = []
    sources: set[str] = set()
    K = None
    for run in runs:
        for e in run.learned_episodes():
            arrays = run.episode(e)
            if "predicted_violation_prob" not in arrays:
                continue
            p = np.asarray(arrays["predicted_violation_prob"], dtype=float)
            L = min(p.shape[0], int(arrays["actions"].shape[0]))
            if K is None:
                K = p.shape[1]
            o, source = _realised_violations(run, arrays, p.shape[1], L, outcome)
            preds.append(p[:L])
            obs.append(o)
            sources.add(source)
    if not preds or K is None:
        raise FigureDataError(
            f"{runs[0].root}: no learned episode in episodes/ has 'predicted_violation_prob' "
            "(a run without safety.constraints has none)",
            run_dir=runs[0].root,
            missing="episodes/NNN.npz:predicted_violation_prob",
        )
    P, V = np.clip(np.concatenate(preds), 0.0, 1.0), np.concatenate(obs).astype(bool)
    if binning == "auto":
        binning = "uniform" if P.max() >= 0.2 else "log"
    edges = _calibration_edges(P, bins, binning)
    log_x = binning == "log"
    specs = runs[0].config["safety"]["constraints"]
    fig = _figure((4.4 * K + 0.6, 5.2))
    grid = fig.subplots(2, K, squeeze=False, sharex=True, gridspec_kw={"height_ratios": [3, 1.2]})
    per_constraint = []
    for k in range(K):
        ax, ax_n = grid[0, k], grid[1, k]
        p, o = P[:, k], V[:, k]
        nb = len(edges) - 1
        idx = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, nb - 1)
        counts = np.bincount(idx, minlength=nb)
        positives = np.bincount(idx, weights=o.astype(float), minlength=nb)
        sums = np.bincount(idx, weights=p, minlength=nb)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_pred = sums / counts
            freq = positives / counts
        lo, hi = wilson_interval(positives, counts)
        has = counts > 0
        x = np.maximum(mean_pred, edges[0] if log_x else 0.0)
        diag = np.geomspace(edges[0], 1.0, 200) if log_x else np.array([0.0, 1.0])
        ax.plot(diag, diag, ls="--", color=PALETTE["grey"], lw=1, label="perfect calibration")
        ax.errorbar(
            x[has],
            freq[has],
            yerr=np.clip(np.vstack([freq[has] - lo[has], hi[has] - freq[has]]), 0.0, None),
            fmt="o",
            color=PALETTE["blue"],
            label="observed frequency (95 % Wilson interval)",
            gid=f"reliability_{k}",
        )
        if log_x:
            ax.set_xscale("log")
            top = float(np.nanmax(np.concatenate([hi[has], [edges[-2]], x[has]])))
            ax.set_ylim(-0.03 * top, 1.08 * top)
            ax.set_xlim(edges[0], 1.0)
        else:
            ax.set_xlim(-0.02, 1.02)
            ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("observed violation frequency")
        title = _constraint_text(specs[k], runs[0].config) if k < len(specs) else f"constraint {k}"
        ax.set_title(
            f"{title}\nexpected violations Σp = {p.sum():.3g}, observed {int(o.sum())} "
            f"of {len(p)} steps",
            fontsize=9,
        )
        ax.legend(loc="upper left", fontsize=7.5)
        ax_n.stairs(
            counts,
            edges,
            fill=True,
            color=PALETTE["sky"],
            edgecolor=PALETTE["blue"],
            gid=f"counts_{k}",
        )
        ax_n.stairs(counts, edges, color=PALETTE["blue"], lw=0.8)
        if counts.max() > 0:
            ax_n.set_yscale("log")
        ax_n.set_xlabel("predicted violation probability" + (" (log scale)" if log_x else ""))
        ax_n.set_ylabel("steps per bin")
        per_constraint.append(
            {
                "edges": edges,
                "counts": counts,
                "positives": positives,
                "mean_predicted": mean_pred,
                "frequency": freq,
                "lo": lo,
                "hi": hi,
                "expected": float(p.sum()),
                "observed": int(o.sum()),
            }
        )
    source = sources.pop() if len(sources) == 1 else "mixed: " + "; ".join(sorted(sources))
    fig.suptitle(
        f"{runs[0].name} ({len(runs)} run{'s' if len(runs) > 1 else ''}): risk calibration of "
        f"{len(P)} predicted steps (outcome: {source})",
        fontsize=10,
    )
    return FigureResult(fig, {"per_constraint": per_constraint, "source": source})


# ----------------------------------------------------------------------------- 6 rejections
_SOURCE_MARKERS = {"accepted": "o", "previous": "s", "backup": "D", "none": "X"}
_RISK_FLOOR = 1e-6


@_with_style
def rejections(runs: RunLike | Sequence[RunLike]) -> FigureResult:
    """Safe-PILCO's decisions over the iterations: candidate risks, rejections and λ.

    Panels: (a) the risk of every candidate policy of each iteration (hollow) and the risk of the
    policy run (filled; marker = its source: accepted, previous, backup, none) against ε, on a log
    scale (risks below 1e-6 drawn at 1e-6); (b) rejected candidates per iteration; (c) the penalty
    λ used in each iteration's policy search. One colour per seed. Needs ``decisions.jsonl``.

    ``data``: ``per_run``, a list of dicts (runs with decisions): ``run``, ``seed``,
    ``episodes``, ``penalty``, ``rejected``, ``candidate_risks`` (list of lists), ``risk``,
    ``source``.
    """
    runs = _as_runs(runs)
    names = _run_names(runs)
    fig = _figure((8.0, 7.0))
    ax_risk, ax_rej, ax_lam = fig.subplots(3, 1, sharex=True)
    data: list[dict[str, Any]] = []
    any_decision = False
    n = len(runs)
    width = 0.8 / n
    for s, run in enumerate(runs):
        decisions = run.decisions
        if not decisions:
            continue
        any_decision = True
        color = _CYCLE[s % len(_CYCLE)]
        episodes = np.array([int(d["episode"]) for d in decisions])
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
            gid=f"rejected_seed{run.seed}",
        )
        ax_lam.plot(
            episodes,
            penalty,
            "o-",
            color=color,
            ms=3.5,
            label=names[s],
            gid=f"penalty_seed{run.seed}",
        )
        data.append(
            {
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
    if not any_decision:
        raise FigureDataError(
            f"{runs[0].root}: decisions.jsonl has no decisions (Safe-PILCO off: "
            "safety.enabled = false, or no learned iteration yet)",
            run_dir=runs[0].root,
            missing="decisions.jsonl",
        )
    eps = sorted({float(r.config["safety"]["threshold"]) for r in runs})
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
    outside = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "fontsize": 7.5}
    ax_risk.legend(handles=[*ax_risk.get_legend_handles_labels()[0], *handles], **outside)
    ax_rej.set_ylabel("rejected candidates")
    ax_rej.set_title("(b) rejected candidates per iteration")
    ax_rej.yaxis.get_major_locator().set_params(integer=True)
    most = max((int(d["rejected"].max()) for d in data if len(d["rejected"])), default=0)
    ax_rej.set_ylim(0, max(most, 1) + 0.5)
    ax_rej.legend(**outside)
    ax_lam.set_ylabel("penalty λ")
    _log_if_wide(ax_lam, np.concatenate([d["penalty"] for d in data]))
    _integer_ticks(ax_lam)
    ax_lam.set_title("(c) penalty λ of the policy search")
    ax_lam.set_xlabel("episode (learned iteration)")
    ax_lam.legend(**outside)
    fig.suptitle(f"{runs[0].name}: Safe-PILCO decisions ({n} seed{'s' if n > 1 else ''})")
    return FigureResult(fig, {"per_run": data})


def _run_names(runs: Sequence[Run]) -> list[str]:
    """``seed N`` per run, or the directory names where seeds repeat."""
    seeds = [r.seed for r in runs]
    if len(set(seeds)) == len(seeds):
        return [f"seed {s}" for s in seeds]
    return [r.root.name for r in runs]


def _float_or_nan(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


# ---------------------------------------------------------------------------- 7 model check
def _restored_loop(run: Run) -> Any:
    """``load_run`` of the run (it only reads, so the run may be in progress meanwhile)."""
    from .loop import load_run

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


@_with_style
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

    from .rollout import training_pairs

    run = _as_run(run)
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
    limit = loop.config["model"]["max_data"]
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
    fig = _figure((3.3 * ncols + 0.4, 3.1 * nrows + 0.5))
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
        ax.set_xlabel(_state_label(config, d, "realised Δ "), fontsize=8.5)
        ax.set_ylabel("predicted Δ (mean ± 2σ)", fontsize=8.5)
        ax.set_title(
            f"{_state_name(config, d)}: {coverage[d]:.0%} of {len(realised)} within 2σ", fontsize=9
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


# ------------------------------------------------------------------------------- saving
def save_figure(
    figure: Figure,
    out_dir: Path | str,
    stem: str,
    *,
    formats: Sequence[str] = ("png", "pdf"),
    dpi: int = 150,
) -> list[Path]:
    """Write ``out_dir/stem.FORMAT`` for each format; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    with _styled():
        for fmt in formats:
            path = out / f"{stem}.{fmt}"
            figure.savefig(path, dpi=dpi, format=fmt)
            paths.append(path)
    return paths


# ------------------------------------------------------------------------ making everything
#: The figure names accepted by ``--only``, in the order they are made.
FIGURES = (
    "learning_curves",
    "prediction",
    "trajectories",
    "calibration",
    "rejections",
    "model_check",
    "safety_performance",
)


def find_runs(paths: Sequence[Path | str]) -> list[Path]:
    """Run directories among ``paths``: each path that has a ``config.toml``, or else its
    subdirectories that have one (a folder of runs)."""
    found: list[Path] = []
    for p in map(Path, paths):
        if (p / "config.toml").is_file():
            found.append(p)
        elif p.is_dir():
            found.extend(sorted(c for c in p.iterdir() if (c / "config.toml").is_file()))
    return found


def group_runs(run_dirs: Sequence[Path | str]) -> dict[str, list[Run]]:
    """Runs grouped by their configuration's ``name``, each group sorted by seed."""
    groups: dict[str, list[Run]] = {}
    for d in run_dirs:
        run = Run(d)
        groups.setdefault(run.name, []).append(run)
    return {k: sorted(v, key=lambda r: (r.seed, str(r.root))) for k, v in groups.items()}


def _pairs(groups: dict[str, list[Run]]) -> list[tuple[str, str]]:
    """(safe, unsafe) group names: same environment and constraints, safety on and off."""
    out = []
    for a, ra in groups.items():
        for b, rb in groups.items():
            ca, cb = ra[0].config, rb[0].config
            if (
                ca["safety"]["enabled"]
                and not cb["safety"]["enabled"]
                and ca["env"] == cb["env"]
                and ca["safety"]["constraints"] == cb["safety"]["constraints"]
            ):
                out.append((a, b))
    return out


@dataclass
class MakeReport:
    """What :func:`make_figures` wrote (``paths``; ``made``: ``(figure, group)``) and skipped
    (``(figure, group, reason)``)."""

    paths: list[Path] = field(default_factory=list)
    made: list[tuple[str, str]] = field(default_factory=list)
    skipped: list[tuple[str, str, str]] = field(default_factory=list)


def make_figures(
    run_dirs: Sequence[Path | str],
    out_dir: Path | str,
    *,
    only: Sequence[str] | None = None,
    formats: Sequence[str] = ("png", "pdf"),
    dpi: int = 150,
    episode: int | None = None,
    say: Callable[[str], None] = print,
) -> MakeReport:
    """Every figure the runs support, written to ``out_dir`` as ``GROUP_FIGURE.FORMAT``.

    Runs are grouped by configuration name; per group: learning curves, calibration and
    rejections over all its seeds, the long-term prediction (``episode``, default the last
    learned one), trajectories and the model check of its first seed. Safe-PILCO against PILCO is
    made for each pair of groups on the same environment and constraints with safety on and off.
    A figure whose inputs are absent is skipped, with the reason given to ``say``.
    """
    wanted = list(FIGURES) if not only else list(only)
    unknown = [w for w in wanted if w not in FIGURES]
    if unknown:
        raise ValueError(f"only: unknown figure(s) {unknown}; known: {', '.join(FIGURES)}")
    report = MakeReport()
    usable = []
    for d in run_dirs:
        try:
            Run(d).require("config.toml")
            Run(d).require("metrics.csv")
        except FigureDataError as exc:
            say(f"skipping run {d}: {exc}")
            continue
        usable.append(d)
    groups = group_runs(usable)
    plans: list[tuple[str, str, Callable[[], FigureResult]]] = []
    for name, runs in groups.items():
        first = runs[0]
        plans += [
            ("learning_curves", name, functools.partial(learning_curves, runs)),
            ("prediction", name, functools.partial(long_term_prediction, first, episode)),
            ("trajectories", name, functools.partial(trajectories, first, episode=episode)),
            ("calibration", name, functools.partial(risk_calibration, runs)),
            ("rejections", name, functools.partial(rejections, runs)),
            ("model_check", name, functools.partial(model_check, first)),
        ]
    for safe, unsafe in _pairs(groups):
        plans.append(
            (
                "safety_performance",
                f"{safe}_vs_{unsafe}",
                functools.partial(safety_performance, groups[safe], groups[unsafe]),
            )
        )
    plans.sort(key=lambda p: FIGURES.index(p[0]))
    for figure_name, group, make in plans:
        if figure_name not in wanted:
            continue
        try:
            result = make()
        except FigureDataError as exc:
            report.skipped.append((figure_name, group, str(exc)))
            say(f"skipped {figure_name} of {group}: {exc}")
            continue
        paths = save_figure(
            result.figure, out_dir, f"{group}_{figure_name}", formats=formats, dpi=dpi
        )
        report.paths.extend(paths)
        report.made.append((figure_name, group))
        for p in paths:
            say(f"wrote {p}")
    for w in wanted:
        if not any(p[0] == w for p in plans):
            reason = (
                "needs a safe and an unsafe group on the same environment and constraints"
                if w == "safety_performance"
                else "no runs"
            )
            report.skipped.append((w, "", reason))
            say(f"skipped {w}: {reason}")
    return report


# -------------------------------------------------------------------------------- the CLI
def add_figure_arguments(parser: argparse.ArgumentParser, *, metavar: str = "RUN_DIR") -> None:
    """The arguments of ``safe-pilco figures`` (and ``paper_figs/make_all.py``)."""
    parser.add_argument(
        "run_dirs",
        nargs="+",
        metavar=metavar,
        help="run directories, or folders of run directories (those with a config.toml)",
    )
    parser.add_argument("--out", default="figures", help="output folder (default: figures)")
    parser.add_argument(
        "--only",
        nargs="+",
        choices=FIGURES,
        metavar="NAME",
        help=f"only these figures: {', '.join(FIGURES)}",
    )
    parser.add_argument(
        "--format",
        dest="formats",
        nargs="+",
        default=["png", "pdf"],
        choices=["png", "pdf", "svg"],
        help="file formats (default: png pdf)",
    )
    parser.add_argument(
        "--dpi", type=int, default=150, help="resolution of PNG files (default 150)"
    )
    parser.add_argument(
        "--episode", type=int, help="episode of the prediction and trajectories figures"
    )


def add_figures_command(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``figures RUN_DIR... [--out DIR] [--only NAME ...]`` on an argparse subparsers
    object (``safe-pilco figures``); the command's function is ``args.func``."""
    parser = subparsers.add_parser(
        "figures",
        help="make the paper figures (PNG, PDF) from run directories",
        description="Make the figures of run directories (grouped by their configuration "
        "name) as GROUP_FIGURE.png/.pdf; figures whose inputs are missing are skipped, saying "
        "which file is missing.",
    )
    add_figure_arguments(parser)
    parser.set_defaults(func=run_figures_command)
    return parser


def run_figures_command(args: argparse.Namespace, *, prog: str = "safe-pilco figures") -> int:
    """Run ``figures``: 0 when every ``--only`` figure was made at least once (without
    ``--only``: when any figure was made), else 1. Skipped figures are reported on stderr."""

    def say(message: str) -> None:
        if message.startswith("skip"):
            print(f"{prog}: {message}", file=sys.stderr)
        else:
            print(message)

    runs = find_runs(args.run_dirs)
    if not runs:
        say(f"skipped everything: no run directory (with config.toml) in {args.run_dirs}")
        return 1
    report = make_figures(
        runs,
        args.out,
        only=args.only,
        formats=args.formats,
        dpi=args.dpi,
        episode=args.episode,
        say=say,
    )
    print(
        f"{len(report.made)} figure(s), {len(report.paths)} file(s) in {args.out}; "
        f"{len(report.skipped)} skipped"
    )
    if args.only:
        made = {figure for figure, _group in report.made}
        return 0 if all(w in made for w in args.only) else 1
    return 0 if report.made else 1


def figure_script(name: str, argv: Sequence[str] | None = None) -> int:
    """``main`` of the one-figure scripts in ``paper_figs/`` (``name`` in :data:`FIGURES`).

    ``safety_performance`` takes ``--safe DIR... --unsafe DIR...``; the others take run
    directories (figures of one run use the first). Writes ``--out/STEM.{png,pdf}``.
    """
    if name not in FIGURES:
        raise ValueError(f"name: expected one of {FIGURES}, got {name!r}")
    parser = argparse.ArgumentParser(prog=f"{name}.py", description=f"Make the {name} figure.")
    if name == "safety_performance":
        parser.add_argument("--safe", nargs="+", required=True, help="Safe-PILCO run directories")
        parser.add_argument("--unsafe", nargs="+", required=True, help="PILCO run directories")
    else:
        parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", default="figures", help="output folder (default: figures)")
    parser.add_argument("--stem", help=f"file name without extension (default: GROUP_{name})")
    parser.add_argument("--format", dest="formats", nargs="+", default=["png", "pdf"])
    parser.add_argument("--dpi", type=int, default=150)
    if name in ("prediction", "trajectories"):
        parser.add_argument("--episode", type=int, help="default: the last learned episode")
    args = parser.parse_args(argv)
    try:
        if name == "safety_performance":
            safe, unsafe = find_runs(args.safe), find_runs(args.unsafe)
            if not safe or not unsafe:
                raise FigureDataError(
                    f"no run directory in {args.safe if not safe else args.unsafe}"
                )
            result = safety_performance(safe, unsafe)
            stem = args.stem or f"{Run(safe[0]).name}_vs_{Run(unsafe[0]).name}_{name}"
        else:
            runs = find_runs(args.run_dirs)
            if not runs:
                raise FigureDataError(f"no run directory (with config.toml) in {args.run_dirs}")
            one = {
                "prediction": lambda: long_term_prediction(runs[0], args.episode),
                "trajectories": lambda: trajectories(runs[0], episode=args.episode),
                "model_check": lambda: model_check(runs[0]),
            }
            many = {
                "learning_curves": learning_curves,
                "calibration": risk_calibration,
                "rejections": rejections,
            }
            result = one[name]() if name in one else many[name](runs)
            stem = args.stem or f"{Run(runs[0]).name}_{name}"
    except FigureDataError as exc:
        print(f"{name}.py: {exc}", file=sys.stderr)
        return 1
    for path in save_figure(result.figure, args.out, stem, formats=args.formats, dpi=args.dpi):
        print(f"wrote {path}")
    return 0

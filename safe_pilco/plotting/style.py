"""The paper style of every figure, figure creation and saving, and shared axes helpers.

Figures are built with matplotlib's object API (:func:`new_figure`: no ``pyplot``, no GUI backend,
no global figure registry), so they work headless whatever ``MPLBACKEND`` is. A figure function is
decorated with :func:`with_style` (it draws inside the :func:`paper_style` rc parameters) and
returns a :class:`FigureResult`; :func:`save_figure` writes it in the same style. The colours are
Okabe & Ito's colour-blind safe :data:`PALETTE`.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .stats import nan_quantiles

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .runs import RunGroup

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
#: The colour cycle of the axes (and of one colour per seed).
CYCLE = [PALETTE[k] for k in ("blue", "orange", "green", "vermillion", "purple", "sky", "black")]


def paper_style() -> dict[str, Any]:
    """The matplotlib rc parameters of the paper figures (fonts, colour cycle, grid, saving)."""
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
        "axes.prop_cycle": cycler(color=CYCLE),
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
def styled() -> Iterator[None]:
    """A context in which matplotlib uses :func:`paper_style`."""
    import matplotlib

    with matplotlib.rc_context(paper_style()):
        yield


def new_figure(figsize: tuple[float, float]) -> Figure:
    """A new figure (object API: nothing registered with pyplot, no GUI backend involved)."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def with_style(func: Callable[..., FigureResult]) -> Callable[..., FigureResult]:
    """Decorator: the figure function ``func`` draws inside :func:`styled`."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> FigureResult:
        with styled():
            return func(*args, **kwargs)

    return wrapper


@dataclass
class FigureResult:
    """A figure and the arrays it draws (``data``; keys are documented per figure)."""

    figure: Figure
    data: dict[str, Any] = field(default_factory=dict)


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
    with styled():
        for fmt in formats:
            path = out / f"{stem}.{fmt}"
            figure.savefig(path, dpi=dpi, format=fmt)
            paths.append(path)
    return paths


def shade_random(ax: Axes, groups: Sequence[RunGroup]) -> None:
    """Grey band over the random rollouts, at learned episodes ``1 − R, ..., 0`` (``R``: the
    most random rollouts of the groups' configurations); labelled with their number."""
    rollouts = max((g.experiment.random_rollouts for g in groups), default=0)
    if rollouts:
        ax.axvspan(
            0.5 - rollouts,
            0.5,
            color=PALETTE["grey"],
            alpha=0.15,
            lw=0,
            label=f"random rollouts ({rollouts}, drawn at ≤ 0)",
        )


def episode_axis(ax: Axes, label: str = "learned episode") -> None:
    """The x axis of learned episodes: integer ticks, numbers only from 1 (the random rollouts,
    at ``≤ 0``, are the shaded band of :func:`shade_random`)."""
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _pos: f"{x:.0f}" if x >= 0.5 else ""))
    ax.set_xlabel(label)


def group_color(index: int) -> str:
    """The colour of the ``index``-th group of a figure (the :data:`CYCLE`, repeating)."""
    return CYCLE[index % len(CYCLE)]


def median_band(
    ax: Axes,
    episodes: np.ndarray,
    values: np.ndarray,
    *,
    color: str,
    label: str,
    gid: str,
    marker: str = "o",
) -> dict[str, np.ndarray]:
    """The median over seeds (axis 0 of ``values``, NaN ignored) of each episode as a line, with
    its interquartile range as a band when there are several seeds; returns ``median``, ``q25``
    and ``q75``. The label counts the seeds present (a range where partial runs lack episodes)."""
    q25, median, q75 = nan_quantiles(values, (0.25, 0.5, 0.75))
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


def integer_ticks(ax: Axes) -> None:
    """Integer ticks on the x axis (episodes, iterations)."""
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def log_if_wide(ax: Axes, values: np.ndarray) -> None:
    """Log scale for positive values spanning more than a decade."""
    finite = values[np.isfinite(values)]
    if finite.size and finite.min() > 0 and finite.max() > 10 * finite.min():
        ax.set_yscale("log")


def ellipse(mean: np.ndarray, cov: np.ndarray, n_std: float = 2.0, **kwargs: Any) -> Any:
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

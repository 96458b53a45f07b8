"""Paper figures from run directories (matplotlib, headless).

Every figure function reads one or more run directories written by
:mod:`safe_pilco.experiment.loop` and returns a :class:`FigureResult`: the matplotlib
:class:`~matplotlib.figure.Figure` and the arrays it draws (for inspection and tests). Figures are
built with matplotlib's object API (no ``pyplot``, no GUI backend, no global figure registry), so
they work headless whatever ``MPLBACKEND`` is. :func:`save_figure` writes PNG and/or PDF files;
:func:`make_figures` makes every figure for every family of runs (this is what ``safe-pilco
figures`` and ``paper_figs/make_all.py`` call).

Figures compare groups of runs, never pooling them: the members of a sweep are grouped by their
grid values (legend ``safety.enabled=true`` / ``safety.enabled=false``), other runs by the
configuration keys in which they differ (:func:`group_runs`, :class:`RunGroup`); seeds are pooled
within a group. Every figure function takes run directories (grouped for it), a mapping
``label -> runs`` or :class:`RunGroup` objects. Episodes are counted as learned episodes (1 = the
first after the random rollouts; :func:`~safe_pilco.experiment.run_directory.learned_episode`).

The figures (names as used by ``--only``; one module each in :mod:`safe_pilco.plotting.figures`,
one script each in ``paper_figs/``):

``learning_curves``
    realised cost per learned episode, median and interquartile range over each group's seeds,
    one colour per group, with the predicted
    expected cost ± 2 × ``predicted_cost_std_bound`` (an *upper bound* on the std of the total:
    Σ_t σ_t).
``prediction``
    long-term prediction of one learned episode: predicted state means ± 2σ against the realised
    trajectory, per state dimension; one column per group.
``trajectories``
    the x–y plane of a 2-D circle or box constraint (obstacles, crossing): learned and random
    trajectories, the predicted 2σ ellipses of the planned trajectory, violations, start, goal;
    one panel per group.
``safety_performance``
    Safe-PILCO against plain PILCO over seeds (needs a group with ``safety.enabled = true`` and
    one with ``false``): violations and return per episode, and the effect of the threshold ε
    (when several ε were run) or the penalty λ per iteration.
``calibration``
    reliability diagram of the per-step predicted violation probabilities, per constraint, one
    colour per group (log–log with a straight diagonal when the predictions are small).
``rejections``
    candidate risks against ε, rejected candidates and λ over the iterations, per run.
``model_check``
    the final GP model's one-step predictions of held-out transitions (the last episode) with 2σ
    error bars, against the realised increments; one row per group.

A figure whose inputs are missing raises :class:`~safe_pilco.errors.FigureDataError`, naming the
missing file or key; partial runs (interrupted, or still running) are plotted with what exists.
Nothing here writes to a run directory.

The modules:

=====================  ========================================================================
:mod:`.runs`           reading run directories (:class:`Run`), finding and grouping them
:mod:`.stats`          quantiles over seeds, Wilson intervals
:mod:`.style`          the paper style, figure creation and saving, shared axes helpers
:mod:`.labels`         names and units of the state coordinates of the known environments
:mod:`.figures`        one module per figure
:mod:`.registry`       :data:`FIGURES` and :func:`make_figures` (``safe-pilco figures``)
=====================  ========================================================================
"""

from __future__ import annotations

from ..errors import FigureDataError
from .figures.calibration import risk_calibration
from .figures.learning_curves import learning_curves
from .figures.model_check import model_check
from .figures.prediction import long_term_prediction
from .figures.rejections import rejections
from .figures.safety_performance import safety_performance
from .figures.trajectories import trajectories
from .registry import FIGURES, MakeReport, make_figures
from .runs import GroupsLike, Run, RunGroup, RunLike, find_runs, group_runs, method_name
from .stats import wilson_interval
from .style import PALETTE, FigureResult, save_figure

__all__ = [
    "FIGURES",
    "PALETTE",
    "FigureDataError",
    "FigureResult",
    "GroupsLike",
    "MakeReport",
    "Run",
    "RunGroup",
    "RunLike",
    "find_runs",
    "group_runs",
    "learning_curves",
    "long_term_prediction",
    "make_figures",
    "method_name",
    "model_check",
    "rejections",
    "risk_calibration",
    "safety_performance",
    "save_figure",
    "trajectories",
    "wilson_interval",
]

"""Seed sweeps and experiment grids: many ordinary runs under one folder, run in parallel.

A sweep is an experiment, ``--set`` overrides, a grid (``key -> values``) and a list of seeds.
Its members are the cartesian product ``grid cells × seeds``; each member is an ordinary run
directory (the layout and resume semantics of :mod:`safe_pilco.experiment.run_directory` and
:mod:`safe_pilco.experiment.loop`) directly under the sweep folder::

    DIR/sweep.json        the sweep's specification (re-running with another one is an error)
    DIR/sweep.csv         one row per member: parameters, seed, status, error, summary metrics
    DIR/summary.csv       written by ``safe-pilco summarize DIR``: median and IQR per grid cell
    DIR/logs/ID.log       each member's progress lines (appended on every attempt)
    DIR/ID/               the member's run directory (config.toml, metrics.csv, checkpoint/, ...)

Because members are plain run directories, ``safe-pilco figures DIR`` and ``paper_figs/`` read a
sweep folder as a folder of runs.

Execution engines (no scheduler of our own):

* ``local``: a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` processes started
  with ``spawn`` (never the driver's process; a worker runs its members one after another, so
  torch is imported once per worker, not once per member); each member runs with ``threads``
  torch threads (default ``max(1, cores // workers)``, replacing the configuration's
  ``threads``, so that ``workers × threads <= cores``). Workers exit when the driver dies.
* ``ray``: one Ray task per member (``num_cpus = threads``), ``workers`` tasks in flight. With
  ``address`` the driver connects to that cluster, without it Ray starts a local one. The task
  writes the member's run directory itself, so **DIR must be on storage shared by every node at
  the same path** (on one machine it trivially is); the task returns the member's summary row and
  the driver alone writes ``sweep.csv``. ``safe_pilco`` must be importable on every node.

Resumption: a member whose checkpoint holds all its episodes is *done* and is never run again; any
other member is (re)started with :func:`safe_pilco.experiment.loop.run_experiment`, which
continues from its checkpoint. A member that raises is recorded as *failed* with the tail of its
traceback and the other members go on; failed members are retried when the sweep is run again. A
member's log file is locked (``flock``) while a process runs it, so two processes never write one
run directory.

The modules, by concept:

==================  ===========================================================================
:mod:`.spec`        what a sweep runs: seeds, grid, members, their names and configurations
:mod:`.status`      where each member stands (its checkpoint, its metrics) and ``sweep.csv``
:mod:`.backends`    where members run: the local process pool and Ray
:mod:`.driver`      :func:`run_sweep`: the folder's checks, what is left to run, the index
:mod:`.summary`     median and IQR over seeds per grid cell (``safe-pilco summarize``)
==================  ===========================================================================

The ``sweep`` and ``summarize`` sub-commands are defined in :mod:`safe_pilco.cli`.
"""

from __future__ import annotations

from .backends import BACKENDS, cores, execute_member
from .driver import SweepResult, run_sweep
from .spec import (
    SPEC_FILE,
    Member,
    SweepError,
    SweepSpec,
    expand,
    make_spec,
    member_config,
    member_dir,
    parse_grid,
    parse_seeds,
    safe_name,
)
from .status import INDEX_FILE, episodes_done, read_index, run_metrics, total_episodes
from .summary import SUMMARY_FILE, format_summary, quantile, summarize

__all__ = [
    "BACKENDS",
    "INDEX_FILE",
    "SPEC_FILE",
    "SUMMARY_FILE",
    "Member",
    "SweepError",
    "SweepResult",
    "SweepSpec",
    "cores",
    "episodes_done",
    "execute_member",
    "expand",
    "format_summary",
    "make_spec",
    "member_config",
    "member_dir",
    "parse_grid",
    "parse_seeds",
    "quantile",
    "read_index",
    "run_metrics",
    "run_sweep",
    "safe_name",
    "summarize",
    "total_episodes",
]

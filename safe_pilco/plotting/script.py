"""What every one-figure script in ``paper_figs/`` does, written once: :func:`figure_script`.

A figure script says only what is its own: the figure's name, and how to draw the figure from the
run directories found on its command line (a ``draw(runs, args)`` callable that calls the figure
function of :mod:`safe_pilco.plotting` with its inputs)::

    from safe_pilco.plotting import risk_calibration
    from safe_pilco.plotting.script import figure_script

    def draw(runs, args):
        return risk_calibration(runs)

    main = figure_script("calibration", draw)

``main(argv)`` then parses the command line (the run directories -- positional, or one option per
group of runs --, ``--episode`` where the figure has one, and the output options of
:func:`safe_pilco.cli.add_figure_output_arguments`), finds the runs
(:func:`~safe_pilco.plotting.runs.find_runs`), draws, writes ``--out/STEM.FORMAT``
(:func:`~safe_pilco.plotting.style.save_figure`; the default stem is the runs' family -- their
configuration names, :func:`~safe_pilco.plotting.runs.group_runs` -- and the figure's name) and returns the exit status: 1, with
the message on stderr, when a directory holds no run or the runs lack the figure's data
(:class:`~safe_pilco.errors.FigureDataError`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from ..cli import add_figure_output_arguments, figure_script_parser
from ..errors import FigureDataError
from .runs import find_runs, group_runs
from .style import FigureResult, save_figure

#: ``draw(runs, args)``: the figure of the runs found (a list of run directories; with groups, a
#: dict of such lists by group) and the parsed command line.
Draw = Callable[[Any, argparse.Namespace], FigureResult]


class ScriptMain(Protocol):
    """The ``main`` of a figure script: the exit status of the command line ``argv``."""

    def __call__(self, argv: Sequence[str] | None = None) -> int: ...


def figure_script(
    name: str,
    draw: Draw,
    *,
    groups: Mapping[str, str] | None = None,
    episode: bool = False,
) -> ScriptMain:
    """The ``main(argv=None) -> int`` of the script ``paper_figs/NAME.py`` that draws with ``draw``.

    ``groups``: instead of the positional ``RUN_DIR...``, one required option ``--GROUP RUN_DIR...``
    per key (its value is the help text); ``draw`` then gets a dict of the runs by group.
    ``episode``: add ``--episode N`` (default: the last learned episode) for ``draw`` to read.
    """

    def main(argv: Sequence[str] | None = None) -> int:
        parser = figure_script_parser(name)
        if groups is None:
            parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
        for group, text in (groups or {}).items():
            parser.add_argument(
                f"--{group}", nargs="+", required=True, metavar="RUN_DIR", help=text
            )
        add_figure_output_arguments(parser, name)
        if episode:
            parser.add_argument("--episode", type=int, help="default: the last learned episode")
        args = parser.parse_args(argv)
        given = {g: getattr(args, g) for g in groups} if groups else {"": args.run_dirs}
        try:
            found = {g: _find(dirs) for g, dirs in given.items()}
            result = draw(found if groups else found[""], args)
            stem = args.stem or "_vs_".join(_family(r) for r in found.values()) + f"_{name}"
        except FigureDataError as exc:
            print(f"{name}.py: {exc}", file=sys.stderr)
            return 1
        for path in save_figure(result.figure, args.out, stem, formats=args.formats, dpi=args.dpi):
            print(f"wrote {path}")
        return 0

    main.__doc__ = f"Make the {name} figure from the command line ``argv``; the exit status."
    return main


def _family(runs: Sequence[Path]) -> str:
    """The file-name stem of the runs' figures: the family of their first group."""
    return group_runs(runs)[0].family


def _find(dirs: Sequence[str]) -> list[Path]:
    """The run directories among ``dirs``; :class:`FigureDataError` when there is none."""
    runs = find_runs(dirs)
    if not runs:
        raise FigureDataError(f"no run directory (with config.toml) in {list(dirs)}")
    return runs

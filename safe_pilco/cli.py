"""The ``safe-pilco`` command: parses arguments and calls the library, nothing more."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

from .plotting import FIGURES, find_runs, make_figures
from .progress import ENV_PROGRESS, MODES, duration, for_stream, mode_from_environment, reporting
from .sweep import (
    BACKENDS,
    SPEC_FILE,
    SUMMARY_FILE,
    SweepSpec,
    format_summary,
    parse_grid,
    parse_seeds,
    run_sweep,
    summarize,
)

DEFAULT_EXPERIMENT = "mountain-car"
#: Environment variable that makes the command show tracebacks (like ``--debug``).
DEBUG_ENV = "SAFE_PILCO_DEBUG"


def _summary(rows: list[dict], out: Path) -> None:
    from .experiment.run_directory import learned_episode

    learned = [r for r in rows if r["kind"] == "learned"]
    successes = [int(r["episode"]) for r in learned if int(r["success"])]
    n_random = sum(r["kind"] == "random" for r in rows)  # all done once a learned one exists
    print(f"results: {out} ({len(rows)} episodes; metrics.csv, data.npz, episodes/, checkpoint/)")
    if learned:
        first = (
            f"first success in learned episode {learned_episode(successes[0], n_random)}"
            if successes
            else "no success yet"
        )
        print(
            f"learned episodes: {len(learned)}, successful: {len(successes)} ({first}); "
            f"last realised cost {float(learned[-1]['realised_cost']):.2f}"
        )


def _run(args: argparse.Namespace) -> int:
    from .experiment.config import ConfigError, load_experiment
    from .experiment.loop import run_experiment

    overrides = list(args.set or [])
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    config = load_experiment(args.experiment, overrides)
    out = Path(args.out) if args.out else Path("runs") / f"{config.name}-seed{config.seed}"
    if not args.out and not out.resolve().is_relative_to(Path("runs").resolve()):
        raise ConfigError(f"name: {config.name!r} would put the run directory outside runs/")
    args.resumable = out
    start = time.perf_counter()
    rows = run_experiment(config, out)
    _summary(rows, out)
    print(f"wall time of this command: {duration(time.perf_counter() - start)}")
    return 0


def _resume(args: argparse.Namespace) -> int:
    from .experiment.loop import resume_experiment

    args.resumable = args.run_dir
    start = time.perf_counter()
    rows = resume_experiment(args.run_dir)
    _summary(rows, Path(args.run_dir))
    print(f"wall time of this command: {duration(time.perf_counter() - start)}")
    return 0


def _list(_args: argparse.Namespace) -> int:
    from .experiment.config import list_experiments, load_experiment

    for name in list_experiments():
        cfg = load_experiment(name)
        print(f"{name:24s} {cfg.env}  (T = {cfg.horizon}, {cfg.iterations} iterations)")
    return 0


def _demo(args: argparse.Namespace) -> int:
    import torch

    from .demo import run_demo

    torch.set_num_threads(args.threads)
    episodes = run_demo(seed=args.seed, iterations=args.iterations, verbose=True)
    learned = [e for e in episodes if e.kind == "learned"]
    print(
        f"done: {len(episodes)} episodes; last learned episode realised cost "
        f"{learned[-1].realised_cost:.2f} vs {episodes[0].realised_cost:.2f} for the first random one"
    )
    return 0


# ------------------------------------------------------------------------------- figures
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
        "--episode",
        type=_at_least(1),
        help="learned episode (1 = the first after the random rollouts) of the prediction and "
        "trajectories figures (default: each run's last)",
    )
    parser.add_argument(
        "--partial",
        action="store_true",
        help="draw whatever can be drawn and exit 0 when at least one figure was made; without "
        "it, a figure that cannot be drawn (its reason is printed) makes the exit status 2",
    )


def _add_figures_command(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``figures RUN_DIR... [--out DIR] [--only NAME ...]`` (``safe-pilco figures``)."""
    parser = subparsers.add_parser(
        "figures",
        help="make the paper figures (PNG, PDF) from run directories",
        description="Make the figures of run directories as FAMILY_FIGURE.png/.pdf. Runs are "
        "grouped by what differs between them: the members of a sweep by their grid values "
        "(safety.enabled=true / false), other runs by the configuration keys in which they "
        "differ; seeds are pooled within a group, never across groups, and the legends and "
        "titles name the groups. Runs on one environment (a family) are drawn in the same "
        "figures. Episodes are counted as learned episodes (1 = the first after the random "
        "rollouts). A figure that cannot be drawn is reported with its reason, one line each, "
        "and makes the exit status 2 unless --partial is given.",
    )
    add_figure_arguments(parser)
    parser.set_defaults(func=run_figures_command)
    return parser


def run_figures_command(args: argparse.Namespace, *, prog: str = "safe-pilco figures") -> int:
    """Run ``figures``: 0 when every figure asked for (``--only``, else all) was drawn for every
    family of runs; 2 when one could not be drawn (each reason on stderr, one line each; the
    others are still written), unless ``--partial``, which exits 0 when at least one figure was
    made. No run directory, or nothing drawn, is 2 too."""

    def say(message: str) -> None:
        if message.startswith(("skip", "cannot")):
            print(f"{prog}: {message}", file=sys.stderr)
        else:
            print(message)

    runs = find_runs(args.run_dirs)
    if not runs:
        say(f"cannot draw anything: no run directory (with config.toml) in {args.run_dirs}")
        return 2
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
        f"{len(report.skipped)} could not be drawn"
    )
    if not report.made:
        return 2
    if report.skipped and not getattr(args, "partial", False):
        print(
            f"{prog}: {len(report.skipped)} figure(s) could not be drawn (reasons above); "
            "--partial draws whatever can be drawn and exits 0",
            file=sys.stderr,
        )
        return 2
    return 0


def figure_script_parser(name: str) -> argparse.ArgumentParser:
    """The parser of the one-figure script ``paper_figs/NAME.py``; the script adds its inputs,
    then :func:`add_figure_output_arguments` (and ``--episode`` where the figure has one)."""
    return argparse.ArgumentParser(prog=f"{name}.py", description=f"Make the {name} figure.")


def add_figure_output_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    """The output options of a one-figure script: ``--out``, ``--stem``, ``--format``, ``--dpi``."""
    parser.add_argument("--out", default="figures", help="output folder (default: figures)")
    parser.add_argument("--stem", help=f"file name without extension (default: GROUP_{name})")
    parser.add_argument("--format", dest="formats", nargs="+", default=["png", "pdf"])
    parser.add_argument("--dpi", type=int, default=150)


# -------------------------------------------------------------------------------- sweeps
def _add_sweep_commands(subparsers: Any) -> None:
    """The ``sweep`` and ``summarize`` sub-commands of ``safe-pilco``."""
    p = subparsers.add_parser(
        "sweep",
        help="run an experiment over seeds and a grid of settings (resumable)",
        description="Run EXPERIMENT for every grid cell × seed as run directories under --out; "
        "re-running the same command skips finished members and resumes interrupted ones.",
    )
    p.add_argument("experiment", help="a built-in name or a TOML file")
    p.add_argument("--seeds", default="0", help="seeds, e.g. 0-9 or 0,2,5 (default 0)")
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="a grid axis (repeatable; the cartesian product is run), e.g. safety.threshold=0.01,0.05",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a configuration key for every member",
    )
    p.add_argument("--workers", type=int, default=1, help="members run at once (default 1)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads per member (default: cores // workers)",
    )
    p.add_argument("--backend", choices=BACKENDS, default="local", help="default: local")
    p.add_argument(
        "--address", help="Ray cluster address (ray backend; default: start a local one)"
    )
    p.add_argument("--out", required=True, help="the sweep folder")
    p.set_defaults(func=_sweep_command)
    s = subparsers.add_parser(
        "summarize", help="median and IQR over seeds per grid cell of a sweep (DIR/summary.csv)"
    )
    s.add_argument("sweep_dir")
    s.set_defaults(func=_summarize_command)


def _sweep_command(args: argparse.Namespace) -> int:
    try:
        result = run_sweep(
            args.experiment,
            args.out,
            seeds=parse_seeds(args.seeds),
            grid=parse_grid(args.grid),
            overrides=args.set,
            workers=args.workers,
            threads=args.threads,
            backend=args.backend,
            address=args.address,
        )
    except KeyboardInterrupt:
        print(f"interrupted: run the same command again to resume the sweep in {args.out}")
        return 130
    for row in result.rows:
        if row["status"] == "failed":
            print(f"failed: {row['member']}: {row['error'].splitlines()[-1]}")
    return 0 if result.ok else 1


def _summarize_command(args: argparse.Namespace) -> int:
    entries = summarize(args.sweep_dir)
    spec = SweepSpec.from_json(json.loads((Path(args.sweep_dir) / SPEC_FILE).read_text()))
    print(format_summary(entries, [k for k, _ in spec.grid]))
    print(f"saved {Path(args.sweep_dir) / SUMMARY_FILE}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``safe-pilco``, every sub-command included."""
    parser = argparse.ArgumentParser(
        prog="safe-pilco", description="PILCO and Safe-PILCO: data-efficient, safe model-based RL."
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help=f"show the full traceback of an error (also: {DEBUG_ENV}=1)",
    )
    parser.add_argument(
        "--progress",
        choices=MODES,
        default=None,
        help="progress of the long steps (GP fit, policy search, kernel build, sweep members): "
        "live on a terminal, plain lines every ~10 s otherwise (auto, the default), or always "
        f"live, plain or off (also: {ENV_PROGRESS}=MODE)",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run an experiment (a built-in name or a TOML file)")
    run.add_argument(
        "experiment", nargs="?", default=DEFAULT_EXPERIMENT, help=f"default: {DEFAULT_EXPERIMENT}"
    )
    run.add_argument("--seed", type=int, help="random seed (overrides the configuration)")
    run.add_argument(
        "--out", help="run directory (default: runs/NAME-seedSEED); an existing one is resumed"
    )
    run.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a configuration key, e.g. --set policy.maxiter=20",
    )
    run.set_defaults(func=_run)
    resume = sub.add_parser("resume", help="continue an interrupted run")
    resume.add_argument("run_dir")
    resume.set_defaults(func=_resume)
    lst = sub.add_parser("list", help="list the built-in experiments")
    lst.set_defaults(func=_list)
    demo = sub.add_parser("demo", help="fit a GP model and learn a controller on a toy system")
    demo.add_argument("--seed", type=_at_least(0), default=0, help="random seed (default 0)")
    demo.add_argument(
        "--iterations", type=_at_least(1), default=3, help="learning iterations (default 3)"
    )
    demo.add_argument("--threads", type=_at_least(1), default=2, help="torch threads (default 2)")
    demo.set_defaults(func=_demo)
    _add_figures_command(sub)
    _add_sweep_commands(sub)
    return parser


def _at_least(low: int) -> Callable[[str], int]:
    """An argparse type: an integer >= ``low`` (argparse turns the error into a usage line)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
        return value

    return parse


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: TextIO | None = None,
    line: str | None = None,
) -> None:
    """Warnings as one line each on stderr (no source line, no file position)."""
    print(f"safe-pilco: warning: {message}", file=sys.stderr if file is None else file)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; user errors and interrupts end with one line on stderr, never a
    traceback (unless ``--debug`` or ``SAFE_PILCO_DEBUG=1``): exit 2 for usage, configuration
    and run-directory errors, 130 after Ctrl-C."""
    from .errors import SafePilcoError
    from .experiment.config import ConfigError

    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes")
    if not debug:
        warnings.showwarning = _show_warning
    try:
        mode = args.progress or mode_from_environment()
    except ValueError as exc:  # a bad $SAFE_PILCO_PROGRESS
        print(f"safe-pilco: configuration error: {exc}", file=sys.stderr)
        return 2
    try:
        with reporting(for_stream(sys.stdout, mode)):  # the library alone is silent
            return int(args.func(args))
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        where = getattr(args, "resumable", None)
        hint = f"; the run is saved and resumable: safe-pilco resume {where}" if where else ""
        print(f"safe-pilco: interrupted{hint}", file=sys.stderr)
        return 130
    except (ConfigError, SafePilcoError) as exc:
        if debug:
            traceback.print_exc()
        kind = "configuration error" if isinstance(exc, ConfigError) else "error"
        print(f"safe-pilco: {kind}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file or folder the system refused (disk full, permissions, ...)
        if debug:
            raise
        print(f"safe-pilco: error: {exc} (--debug shows the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

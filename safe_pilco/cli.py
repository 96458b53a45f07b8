"""The ``safe-pilco`` command: parses arguments and calls the library, nothing more."""

from __future__ import annotations

import argparse
import os
import sys
import traceback
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TextIO

from .figures import add_figures_command
from .sweep import add_sweep_commands

DEFAULT_EXPERIMENT = "mountain-car"
#: Environment variable that makes the command show tracebacks (like ``--debug``).
DEBUG_ENV = "SAFE_PILCO_DEBUG"


def _summary(rows: list[dict], out: Path) -> None:
    learned = [r for r in rows if r["kind"] == "learned"]
    successes = [r["episode"] for r in learned if int(r["success"])]
    print(f"results: {out} ({len(rows)} episodes; metrics.csv, data.npz, episodes/, checkpoint/)")
    if learned:
        first = f"first success at episode {successes[0]}" if successes else "no success yet"
        print(
            f"learned episodes: {len(learned)}, successful: {len(successes)} ({first}); "
            f"last realised cost {float(learned[-1]['realised_cost']):.2f}"
        )


def _run(args: argparse.Namespace) -> int:
    from .experiments import ConfigError, load_experiment
    from .loop import run_experiment

    overrides = list(args.set or [])
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    config = load_experiment(args.experiment, overrides)
    out = Path(args.out) if args.out else Path("runs") / f"{config['name']}-seed{config['seed']}"
    if not args.out and not out.resolve().is_relative_to(Path("runs").resolve()):
        raise ConfigError(f"name: {config['name']!r} would put the run directory outside runs/")
    args.resumable = out
    rows = run_experiment(config, out)
    _summary(rows, out)
    return 0


def _resume(args: argparse.Namespace) -> int:
    from .loop import resume_experiment

    args.resumable = args.run_dir
    rows = resume_experiment(args.run_dir)
    _summary(rows, Path(args.run_dir))
    return 0


def _list(_args: argparse.Namespace) -> int:
    from .experiments import BUILTIN, list_experiments

    for name in list_experiments():
        cfg = BUILTIN[name]
        print(
            f"{name:24s} {cfg['env']}  (T = {cfg.get('horizon', 40)}, {cfg.get('iterations', 5)} iterations)"
        )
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="safe-pilco", description="PILCO and Safe-PILCO: data-efficient, safe model-based RL."
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help=f"show the full traceback of an error (also: {DEBUG_ENV}=1)",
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
    add_figures_command(sub)
    add_sweep_commands(sub)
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
    from .experiments import ConfigError

    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes")
    if not debug:
        warnings.showwarning = _show_warning
    try:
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

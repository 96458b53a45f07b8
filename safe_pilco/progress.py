"""Progress of the long steps: the GP fit, the policy search, the kernel build, a sweep.

One mechanism for all of them. A long step opens a :class:`Task` on the *current reporter*
(:func:`reporter`), updates it as it goes (:meth:`Task.update`) and finishes it with one line
saying how it ended and how long it took (:meth:`Task.finish`). What a reporter does with that:

* :data:`QUIET` (the default of the library): nothing. A program that calls
  :meth:`PILCO.optimize_policy <safe_pilco.pilco.PILCO.optimize_policy>` or
  :meth:`MGPR.fit <safe_pilco.models.mgpr.MGPR.fit>` itself prints nothing it did not ask for;
* :class:`LiveReporter` (a terminal): a line per open task, updated in place (a spinner, the
  latest values, the elapsed time; drawn by `rich <https://rich.readthedocs.io>`_), replaced
  by its final line when the task ends; a sweep's members as a live table (:meth:`Reporter.board`);
* :class:`LineReporter` (a log file, CI, a sweep member's log): plain lines, at most one per
  task every ``interval`` seconds (default 10 s; the first ``interval`` seconds after the
  start are silent), then the final line. A task opened with ``heartbeat=True`` (a step that
  cannot report values, such as the compiler's run) gets a line every ``interval`` seconds
  from a timer thread even while the step itself is blocked.

The reporter in use is a :class:`contextvars.ContextVar`: ``with reporting(...)`` sets it for
the block (the thread, or asyncio task, that runs the block; threads started inside it see
:data:`QUIET`). The ``safe-pilco`` command sets one for the whole command, chosen by
:func:`for_stream` from its ``--progress`` option (``auto``: live on a terminal, plain lines
otherwise; ``live``, ``plain``, ``off``) or the environment variable ``SAFE_PILCO_PROGRESS``.
A sweep member's worker sets a :class:`LineReporter` on the member's log file.

Lines: a progress line reads ``policy search: restart 1/2, evaluations 57, objective 12.4,
best 12.3 (14.2 s)`` and a final line ``policy search: done in 31.2 s; restarts 2, evaluations
143, best objective 12.3457``; numbers are printed with 6 significant digits. Plain lines are
indented by ``indent`` (two spaces), so that they sit under the episode lines of a run's log.

Example:
    >>> import io
    >>> from safe_pilco import progress
    >>> progress.reporter() is progress.QUIET  # the library's default: silent
    True
    >>> out = io.StringIO()
    >>> with progress.reporting(progress.LineReporter(out, interval=10.0)):
    ...     with progress.task("GP fit") as step:
    ...         step.update(restart="1/1", evaluations=3)  # too early for a line
    ...         step.finish(evaluations=3, log_evidence=-1.5, seconds=False)
    >>> print(out.getvalue(), end="")
      GP fit: done; evaluations 3, log evidence -1.5
    >>> progress.for_stream(io.StringIO(), "auto")  # not a terminal: plain lines
    LineReporter(interval=10.0)
    >>> progress.for_stream(io.StringIO(), "sometimes")
    Traceback (most recent call last):
    ...
    ValueError: progress: expected 'auto', 'live', 'plain' or 'off', got 'sometimes'
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from types import TracebackType
from typing import Any, Literal, TextIO, cast

__all__ = [
    "ENV_PROGRESS",
    "MODES",
    "QUIET",
    "Board",
    "LineReporter",
    "LiveReporter",
    "Mode",
    "OptimizerProgress",
    "Reporter",
    "Task",
    "duration",
    "for_stream",
    "mode_from_environment",
    "reporter",
    "reporting",
    "task",
]

Mode = Literal["auto", "live", "plain", "off"]
#: The values of the ``--progress`` option and of ``$SAFE_PILCO_PROGRESS``.
MODES: tuple[Mode, ...] = ("auto", "live", "plain", "off")
#: Environment variable giving the default mode of the ``safe-pilco`` command.
ENV_PROGRESS = "SAFE_PILCO_PROGRESS"
#: How many characters of a value cell a progress line or a board shows at most.
_CELL = 70


# ------------------------------------------------------------------------------- formatting
def duration(seconds: float) -> str:
    """``seconds`` in words for a person: ``"4.2 s"``, ``"2 min 05 s"``, ``"1 h 02 min"``.

    Example:
        >>> duration(4.24), duration(125), duration(3725)
        ('4.2 s', '2 min 05 s', '1 h 02 min')
    """
    if not math.isfinite(seconds):
        return f"{seconds} s"
    if seconds < 60:
        return f"{seconds:.1f} s"
    whole = round(seconds)
    if whole < 3600:
        return f"{whole // 60} min {whole % 60:02d} s"
    return f"{whole // 3600} h {whole % 3600 // 60:02d} min"


def _value(value: object) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _fields(fields: Mapping[str, object]) -> str:
    """``restart 1/2, evaluations 57, best objective 12.3`` (underscores read as spaces)."""
    return ", ".join(f"{k.replace('_', ' ')} {_value(v)}" for k, v in fields.items())


def _check_interval(interval: float) -> float:
    if not (isinstance(interval, int | float) and math.isfinite(interval) and interval > 0):
        raise ValueError(f"interval: expected a positive number of seconds, got {interval!r}")
    return float(interval)


# ------------------------------------------------------------------------------- the interface
class Task:
    """One long step being reported: ``update`` it with its latest values, ``finish`` it once.

    Used as a context manager, a task still open at the end of the block is closed: silently
    after a normal exit (the caller chose not to finish it with a line), with ``LABEL: stopped
    after T (ERROR)`` when the block raised.

    Example:
        >>> ticks = iter([0.0, 2.5])  # opened at t = 0, read at t = 2.5
        >>> step = Task("GP fit", clock=lambda: next(ticks))
        >>> step.elapsed
        2.5
        >>> step.closed
        False
        >>> step.finish(seconds=False); step.finish(); step.closed  # finishing twice is harmless
        True
    """

    def __init__(self, label: str, clock: Callable[[], float] = time.monotonic) -> None:
        self.label = label
        self._clock = clock
        self.started = clock()
        self.closed = False

    @property
    def elapsed(self) -> float:
        """Seconds since the task was opened."""
        return self._clock() - self.started

    def update(self, **fields: object) -> None:
        """The step's latest values (``evaluations=57, objective=12.4``); shown at the
        reporter's pace."""

    def finish(self, *, seconds: bool = True, quiet: bool = False, **fields: object) -> None:
        """Close the task with its final line, ``LABEL: done in T; FIELDS`` (``seconds=False``:
        without the time; ``quiet=True``: no line at all, the live line just disappears)."""
        if self.closed:
            return
        self.closed = True
        self._close(None if quiet else self._final_line(fields, seconds))

    def _final_line(self, fields: Mapping[str, object], seconds: bool) -> str:
        done = f"done in {duration(self.elapsed)}" if seconds else "done"
        return f"{self.label}: {done}" + (f"; {_fields(fields)}" if fields else "")

    def _close(self, line: str | None) -> None:
        """Show ``line`` (unless ``None``) and forget the task."""

    def __enter__(self) -> Task:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self.closed:
            return
        self.closed = True
        if exc is None:
            self._close(None)
        else:
            self._close(f"{self.label}: stopped after {duration(self.elapsed)} ({kind.__name__})")  # type: ignore[union-attr]


class Board:
    """A table of rows (a sweep's members), one per key, kept up to date with :meth:`update`.

    Each row has cells named by ``columns``; the first column is the key. A row whose
    ``status`` cell is set takes part in the summary of plain reporters (counts per status).

    Example:
        >>> board = Board("sweep", ["member", "status", "episode"])
        >>> board.update("a", status="running", episode="3/10")
        >>> board.update("b", status="done")
        >>> board.update("c", status="running")
        >>> board.summary()
        'sweep: 2 running, 1 done; a: episode 3/10'
        >>> board.rows["b"]
        {'member': 'b', 'status': 'done'}
    """

    def __init__(self, title: str, columns: Sequence[str]) -> None:
        self.title = title
        self.columns = list(columns)
        self.rows: dict[str, dict[str, str]] = {}
        self._lock = threading.Lock()

    def update(self, key: str, **cells: object) -> None:
        """Set ``cells`` of the row ``key`` (created on first use)."""
        with self._lock:
            row = self.rows.setdefault(key, {self.columns[0]: key})
            row.update({k: _value(v)[:_CELL] for k, v in cells.items()})
        self._changed()

    def summary(self) -> str:
        """``TITLE: 2 running, 1 done, 3 pending; a: episode 3/10, b: episode 1/10``."""
        with self._lock:
            rows = [dict(r) for r in self.rows.values()]
        counts: dict[str, int] = {}
        for row in rows:
            status = row.get("status", "")
            counts[status] = counts.get(status, 0) + 1
        text = ", ".join(f"{n} {status or 'other'}" for status, n in counts.items())
        running = [
            f"{row[self.columns[0]]}: episode {row['episode']}"
            for row in rows
            if row.get("status") == "running" and row.get("episode")
        ]
        return f"{self.title}: {text}" + (f"; {', '.join(running)}" if running else "")

    def _changed(self) -> None:
        """A row changed (a reporter may show it)."""

    def close(self) -> None:
        """The table is final (a live one stays on screen as it is)."""

    def __enter__(self) -> Board:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class Reporter:
    """Where tasks and boards are shown. This base class shows nothing (:data:`QUIET`).

    Example:
        >>> with QUIET.task("silent") as step:  # shows nothing, but times the step
        ...     step.update(evaluations=1)
        >>> step.closed, QUIET
        (True, Reporter())
    """

    def task(self, label: str, *, heartbeat: bool = False) -> Task:
        """Open a task labelled ``label``; ``heartbeat``: show it periodically even without
        updates (a step that blocks, such as a compiler's run)."""
        return Task(label)

    def board(self, title: str, columns: Sequence[str]) -> Board:
        """A table of rows keyed by their first column, shown while it is open."""
        return Board(title, columns)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


#: The reporter that shows nothing: the library's default.
QUIET = Reporter()


# ------------------------------------------------------------------------------- plain lines
class _LineTask(Task):
    def __init__(self, owner: LineReporter, label: str, heartbeat: bool) -> None:
        super().__init__(label, owner.clock)
        self._owner = owner
        self._fields: dict[str, object] = {}
        self._last = self.started
        self._stop = threading.Event()
        if heartbeat:
            threading.Thread(target=self._beat, daemon=True, name="progress-heartbeat").start()

    def _line(self, now: float) -> str:
        values = _fields(self._fields)
        elapsed = duration(now - self.started)
        return f"{self.label}: " + (f"{values} " if values else "") + f"({elapsed})"

    def update(self, **fields: object) -> None:
        self._fields.update(fields)
        now = self._owner.clock()
        if now - self._last >= self._owner.interval and not self.closed:
            self._last = now
            self._owner.write(self._line(now))

    def _beat(self) -> None:
        while not self._stop.wait(self._owner.interval):
            if self.closed:
                return
            self._last = now = self._owner.clock()
            self._owner.write(self._line(now))

    def _close(self, line: str | None) -> None:
        self._stop.set()
        if line is not None:
            self._owner.write(line)


class LineReporter(Reporter):
    """Plain lines on ``stream``: a task's line at most every ``interval`` seconds (none in
    its first ``interval`` seconds), its final line, and a board's summary at most every
    ``interval`` seconds. ``indent`` starts every line; ``clock`` (seconds) is for tests.

    Example:
        >>> import io
        >>> ticks = iter(range(0, 1000, 4))  # a clock that advances 4 s per reading
        >>> out = io.StringIO()
        >>> lines = LineReporter(out, interval=10.0, clock=lambda: float(next(ticks)))
        >>> step = lines.task("policy search")  # opened at t = 0
        >>> for k in range(1, 6):  # read at t = 4, 8, 12 (a line), 16, 20
        ...     step.update(evaluations=k)
        >>> step.finish(evaluations=5)  # t = 24
        >>> print(out.getvalue(), end="")
          policy search: evaluations 3 (12.0 s)
          policy search: done in 24.0 s; evaluations 5
    """

    def __init__(
        self,
        stream: TextIO,
        *,
        interval: float = 10.0,
        indent: str = "  ",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = stream
        self.interval = _check_interval(interval)
        self.indent = indent
        self.clock = clock
        self._lock = threading.Lock()

    def write(self, line: str) -> None:
        """One line on the stream (flushed), indented."""
        with self._lock:
            self.stream.write(f"{self.indent}{line}\n")
            self.stream.flush()

    def task(self, label: str, *, heartbeat: bool = False) -> Task:
        return _LineTask(self, label, heartbeat)

    def board(self, title: str, columns: Sequence[str]) -> Board:
        return _LineBoard(self, title, columns)

    def __repr__(self) -> str:
        return f"LineReporter(interval={self.interval})"


class _LineBoard(Board):
    def __init__(self, owner: LineReporter, title: str, columns: Sequence[str]) -> None:
        super().__init__(title, columns)
        self._owner = owner
        self._last = owner.clock()
        self._written: str | None = None

    def _changed(self) -> None:
        now = self._owner.clock()
        if now - self._last >= self._owner.interval:
            self._last = now
            self._write(self.summary())

    def _write(self, text: str) -> None:
        self._written = text
        self._owner.write(text)

    def close(self) -> None:
        """The final summary, unless it is the line written last (the rate limit can hold
        back the last changes, such as a member's end)."""
        text = self.summary()
        if text != self._written:
            self._write(text)


# ------------------------------------------------------------------------------- a terminal
class LiveReporter(Reporter):
    """A live display on a terminal (``rich``): each open task is a line with a spinner, its
    latest values and the elapsed time, updated in place (at most 10 times a second); a
    finished task's final line is printed above the display, which disappears when no task
    is open. A board is a live table (refreshed twice a second) left on screen when closed.
    ``console``: a :class:`rich.console.Console` (default: one on standard output).

    Example:
        >>> import io
        >>> from rich.console import Console
        >>> screen = io.StringIO()
        >>> live = LiveReporter(Console(file=screen, width=60, force_terminal=False))
        >>> with live.task("policy search") as step:
        ...     step.update(evaluations=3)
        ...     step.finish(evaluations=5, seconds=False)
        >>> "policy search: done; evaluations 5" in screen.getvalue()
        True
    """

    def __init__(self, console: Any = None, *, indent: str = "  ") -> None:
        from rich.console import Console

        self.console = console if console is not None else Console()
        self.indent = indent
        self._lock = threading.Lock()
        self._progress: Any = None
        self._open = 0

    def _start(self) -> Any:
        from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        with self._lock:
            if self._progress is None:
                self._progress = Progress(  # the elapsed time first: long lines are cut
                    SpinnerColumn(),
                    TimeElapsedColumn(),
                    TextColumn("{task.description}"),
                    console=self.console,
                    transient=True,
                    refresh_per_second=10,
                )
                self._progress.start()
            self._open += 1
            return self._progress

    def _end(self) -> None:
        with self._lock:
            self._open -= 1
            if self._open == 0 and self._progress is not None:
                self._progress.stop()
                self._progress = None

    def print(self, line: str) -> None:
        """A permanent line (above the live display while there is one)."""
        self.console.print(f"{self.indent}{line}", markup=False, highlight=False, soft_wrap=True)

    def task(self, label: str, *, heartbeat: bool = False) -> Task:
        # heartbeat needs nothing more: the display refreshes the elapsed time by itself
        return _LiveTask(self, label)

    def board(self, title: str, columns: Sequence[str]) -> Board:
        return _LiveBoard(self, title, columns)


class _LiveTask(Task):
    def __init__(self, owner: LiveReporter, label: str) -> None:
        super().__init__(label)
        self._owner = owner
        self._progress = owner._start()
        self._id = self._progress.add_task(label, total=None)
        self._shown = -math.inf
        self._fields: dict[str, object] = {}

    def update(self, **fields: object) -> None:
        self._fields.update(fields)
        now = self._clock()
        if now - self._shown >= 0.1 and not self.closed:  # the display's own refresh rate
            self._shown = now
            self._progress.update(self._id, description=f"{self.label}: {_fields(self._fields)}")

    def _close(self, line: str | None) -> None:
        try:
            if line is not None:
                self._owner.print(line)
            self._progress.remove_task(self._id)
        finally:
            self._owner._end()


class _LiveBoard(Board):
    def __init__(self, owner: LiveReporter, title: str, columns: Sequence[str]) -> None:
        from rich.live import Live

        super().__init__(title, columns)
        self._owner = owner
        self._live = Live(console=owner.console, get_renderable=self._table, refresh_per_second=2)
        self._live.start()

    def _table(self) -> Any:
        from rich.table import Table

        table = Table(title=self.title, title_justify="left", expand=False)
        with self._lock:
            rows = [[row.get(c, "") for c in self.columns] for row in self.rows.values()]
        # every column but the last as wide as its widest cell; the last one gets what is left
        # of the console's width (3 characters of border and padding per column, and 1)
        widths = [max([len(c)] + [len(r[k]) for r in rows]) for k, c in enumerate(self.columns)]
        left = self._owner.console.width - sum(widths[:-1]) - 3 * len(widths) - 1
        widths[-1] = max(8, min(widths[-1], left))
        for column, width in zip(self.columns, widths, strict=True):
            table.add_column(column, overflow="ellipsis", no_wrap=True, width=width)
        for row in rows:
            table.add_row(*row)
        return table

    def close(self) -> None:
        if self._live.is_started:
            self._live.refresh()
            self._live.stop()


# ------------------------------------------------------------------------------- choosing one
_current: ContextVar[Reporter] = ContextVar("safe_pilco_progress", default=QUIET)


def reporter() -> Reporter:
    """The reporter in use here (:data:`QUIET` outside every ``with reporting(...)`` block).

    Example:
        >>> import io
        >>> reporter() is QUIET
        True
        >>> with reporting(LineReporter(io.StringIO())) as chosen:
        ...     reporter() is chosen
        True
    """
    return _current.get()


@contextmanager
def reporting(chosen: Reporter | str) -> Iterator[Reporter]:
    """Run the block with ``chosen`` as the reporter: a :class:`Reporter`, or a mode
    (``"auto"``, ``"live"``, ``"plain"``, ``"off"``) for :func:`for_stream` on standard output.

    Example:
        >>> from safe_pilco import progress
        >>> with progress.reporting("off") as chosen:
        ...     chosen is progress.QUIET
        True
    """
    if isinstance(chosen, str):
        import sys

        chosen = for_stream(sys.stdout, chosen)
    if not isinstance(chosen, Reporter):
        raise TypeError(f"reporting: expected a Reporter or a mode, got {type(chosen).__name__}")
    token = _current.set(chosen)
    try:
        yield chosen
    finally:
        _current.reset(token)


def task(label: str, *, heartbeat: bool = False) -> Task:
    """A task on the current reporter (:meth:`Reporter.task`).

    Example:
        >>> import io
        >>> out = io.StringIO()
        >>> with reporting(LineReporter(out, indent="")):
        ...     task("model fit").finish(restarts=2, seconds=False)
        >>> print(out.getvalue(), end="")
        model fit: done; restarts 2
    """
    return _current.get().task(label, heartbeat=heartbeat)


def _checked_mode(mode: object, what: str = "progress") -> Mode:
    if mode not in MODES:
        raise ValueError(f"{what}: expected 'auto', 'live', 'plain' or 'off', got {mode!r}")
    return cast(Mode, mode)


def mode_from_environment() -> Mode:
    """``$SAFE_PILCO_PROGRESS`` (one of :data:`MODES`), ``"auto"`` when unset or empty.

    Example:
        >>> import os
        >>> saved = os.environ.pop(ENV_PROGRESS, None)
        >>> mode_from_environment()
        'auto'
        >>> os.environ[ENV_PROGRESS] = "often"
        >>> mode_from_environment()
        Traceback (most recent call last):
        ...
        ValueError: SAFE_PILCO_PROGRESS: expected 'auto', 'live', 'plain' or 'off', got 'often'
        >>> _ = os.environ.pop(ENV_PROGRESS)
        >>> if saved is not None:
        ...     os.environ[ENV_PROGRESS] = saved
    """
    value = os.environ.get(ENV_PROGRESS, "").strip().lower()
    return _checked_mode(value, ENV_PROGRESS) if value else "auto"


def for_stream(stream: TextIO, mode: str = "auto", *, interval: float = 10.0) -> Reporter:
    """The reporter of ``mode`` on ``stream``: ``"live"`` a :class:`LiveReporter`, ``"plain"``
    a :class:`LineReporter` (every ``interval`` seconds), ``"off"`` :data:`QUIET`, ``"auto"``
    live where ``stream`` is a terminal (and ``$TERM`` is not ``dumb``), plain otherwise.

    Example:
        >>> import io
        >>> for_stream(io.StringIO(), "plain", interval=2.0), for_stream(io.StringIO(), "off")
        (LineReporter(interval=2.0), Reporter())
    """
    mode = _checked_mode(mode)
    if mode == "off":
        return QUIET
    if mode == "auto":
        try:
            tty = stream.isatty()
        except (AttributeError, ValueError):  # closed, or not a real stream
            tty = False
        mode = "live" if tty and os.environ.get("TERM", "") != "dumb" else "plain"
    if mode == "live":
        from rich.console import Console

        return LiveReporter(Console(file=stream))
    return LineReporter(stream, interval=interval)


# ------------------------------------------------------------------------------- optimisers
class OptimizerProgress:
    """Reports restarts of :func:`~safe_pilco.optim.minimize_lbfgs` into one task: the restart,
    the evaluations so far (all restarts), the objective at the latest evaluation and the best
    finite objective so far. :meth:`monitor` is the ``monitor`` of one restart's run; ``extra``
    (called at each evaluation) adds values of the caller's own.

    Example:
        >>> import io, torch
        >>> from safe_pilco.optim import minimize_lbfgs
        >>> out = io.StringIO()
        >>> clock = iter(range(0, 10_000, 20))  # 20 s per reading: a line at every update
        >>> lines = LineReporter(out, interval=10.0, clock=lambda: float(next(clock)))
        >>> shown = OptimizerProgress(lines.task("toy"), restarts=1)
        >>> def f(p, with_grad):  # (x - 2)², from x = 0
        ...     return ((p[0] - 2) ** 2).sum(), [2 * (p[0] - 2)] if with_grad else None
        >>> run = minimize_lbfgs([torch.zeros(1, dtype=torch.float64)], f,
        ...                      monitor=shown.monitor(0), line_search_fn="strong_wolfe")
        >>> out.getvalue().splitlines()[0]
        '  toy: restart 1/1, evaluations 1, objective 4, best 4 (20.0 s)'
        >>> shown.evaluations == run.evaluations
        True
    """

    def __init__(
        self,
        task: Task,
        restarts: int,
        extra: Callable[[], Mapping[str, object]] | None = None,
    ) -> None:
        self.task = task
        self.restarts = restarts
        self.extra = extra
        self.evaluations = 0
        self.best = math.inf

    def monitor(self, restart: int) -> Callable[[int, float], None]:
        """The ``monitor(evaluation, value)`` of restart ``restart`` (0-based)."""
        label = f"{restart + 1}/{self.restarts}"

        def monitor(_evaluation: int, value: float) -> None:
            self.evaluations += 1
            if value < self.best:  # NaN and inf never are
                self.best = value
            fields: dict[str, object] = {
                "restart": label,
                "evaluations": self.evaluations,
                "objective": value,
                "best": self.best,
            }
            if self.extra is not None:
                fields.update(self.extra())
            self.task.update(**fields)

        return monitor

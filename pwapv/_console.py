"""What the commands print besides their results: verbosity, notes, warnings and progress.

Every command's `args.verbosity` is one of `QUIET` (-1, `-q`: only the outcome line, warnings
and errors), `NORMAL` (0) or `VERBOSE` (1, `-v`: more detail, and tracebacks). Progress goes
to stderr: a rich bar in a terminal, a plain line every few percent otherwise (logs, CI),
nothing under `-q`.
"""

from __future__ import annotations

import logging
import sys
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO


QUIET, NORMAL, VERBOSE = -1, 0, 1


class PwapvWarning(UserWarning):
    """A warning of a `pwapv` command: printed as one line, `pwapv <command>: warning: ...`."""


def verbosity_of(args: Any) -> int:
    """The verbosity stored on a parsed `args` (NORMAL when the caller built `args` by hand)."""
    return int(getattr(args, "verbosity", NORMAL))


def warn(message: str) -> None:
    """Issue a `PwapvWarning`; `cli.main` prints it as one clean line."""
    warnings.warn(message, PwapvWarning, stacklevel=2)


def note(args: Any, command: str, message: str) -> None:
    """Print an informational line to stderr unless `-q` was given."""
    if verbosity_of(args) > QUIET:
        print(f"pwapv {command}: note: {message}", file=sys.stderr)


@contextmanager
def warning_lines(command: str) -> Iterator[None]:
    """Within the block, print warnings as one line each on stderr.

    A `PwapvWarning` reads `pwapv <command>: warning: <message>` and is shown every time;
    other warnings (from JAX, Optuna, ...) keep their category and origin on the same line.
    The previous warning filters and printer are restored afterwards.
    """
    def show(message, category, filename, lineno, file=None, line=None):
        stream = sys.stderr if file is None else file
        if issubclass(category, PwapvWarning):
            text = f"pwapv {command}: warning: {message}"
        else:
            text = (f"pwapv {command}: warning: {category.__name__}: {message} "
                    f"({filename}:{lineno})")
        try:
            print(text, file=stream)
        except OSError:  # a closed stderr must not turn a warning into a crash
            pass

    with warnings.catch_warnings():
        warnings.showwarning = show
        # "always": the same warning from the same line is shown again in a later command
        # of one process (tests, notebooks), not swallowed by the once-per-location registry
        warnings.simplefilter("always", PwapvWarning)
        yield


def optuna_log_level(verbosity: int) -> int:
    """The Optuna log level for a verbosity: WARNING by default, ERROR under `-q`, INFO
    (one line per trial) under `-v`. Use `optuna.logging.set_verbosity(...)` with it."""
    return {QUIET: logging.ERROR, NORMAL: logging.WARNING}.get(verbosity, logging.INFO)


class Progress:
    """Progress of a long command on stderr.

    In a terminal it is a rich bar (count, elapsed, remaining); otherwise a plain line
    `pwapv <command>: <what> 25 % (2,560/10,240 <unit>, 12 s)` each time another `every`
    percent is done, and one at the end; under `-q` nothing.

    **Arguments:**

    - `command`: the subcommand, for the line prefix; `what`: what is counted, e.g. "sweep".
    - `total`: the number of units of work; `completed`: units already done (a resume).
    - `verbosity`: -1, 0 or 1 (`args.verbosity`); `unit`: the unit's name, e.g. "trials".
    - `every`: percent between plain lines; `stream`: stderr by default;
      `terminal`: force the bar (True) or the lines (False); default: `stream.isatty()`.

    Use as a context manager; call `advance(n)` or `update(completed)`, or `stage(name)` for
    a list of stages (`total` = the number of stages); `status(text)` says what the current
    wait is (e.g. compiling) until the next count.
    """

    def __init__(self, command: str, what: str, total: int, *, verbosity: int = NORMAL,
                 unit: str = "", completed: int = 0, every: float = 5.0,
                 stream: TextIO | None = None, terminal: bool | None = None):
        self.command, self.what, self.unit = command, what, unit
        self.total, self.completed = max(int(total), 0), int(completed)
        self.every = float(every)
        self.stream = sys.stderr if stream is None else stream
        self.enabled = verbosity > QUIET
        if terminal is None:
            isatty = getattr(self.stream, "isatty", None)
            terminal = bool(isatty and isatty())
        self.terminal = terminal
        self._bar = self._task = None
        self._start = time.perf_counter()
        self._last_step = self._step(self.completed)
        self._final_printed = False
        self._stages: list[str] = []
        self._status = False

    def _step(self, completed: int) -> int:
        if self.total <= 0:
            return 0
        return int(100.0 * completed / self.total // self.every)

    def __enter__(self) -> Progress:
        self._start = time.perf_counter()
        if self.enabled and self.terminal:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress as RichProgress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._bar = RichProgress(
                TextColumn(f"pwapv {self.command}: {{task.description}}"), BarColumn(),
                MofNCompleteColumn(), TextColumn(self.unit), TimeElapsedColumn(),
                TextColumn("ETA"), TimeRemainingColumn(),
                console=Console(file=self.stream), transient=False)
            self._bar.__enter__()
            self._task = self._bar.add_task(self.what, total=self.total,
                                            completed=self.completed)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._bar is not None:
            if exc_type is None and self._stages:  # the last stage is done too
                self._bar.update(self._task, completed=self.total)
            self._bar.__exit__(exc_type, exc, tb)
            self._bar = None

    def advance(self, n: int = 1) -> None:
        """Count `n` more units done."""
        self.update(self.completed + int(n))

    def update(self, completed: int) -> None:
        """Set the units done to `completed` (capped at `total`)."""
        self.completed = min(int(completed), self.total)
        if not self.enabled:
            return
        if self._bar is not None:
            if self._status:  # the wait it described is over
                self._status = False
                self._bar.update(self._task, description=self._description())
            self._bar.update(self._task, completed=self.completed)
            return
        step = self._step(self.completed)
        done = self.completed >= self.total
        if step > self._last_step or (done and not self._final_printed):
            self._last_step, self._final_printed = step, done
            pct = 100.0 * self.completed / self.total if self.total else 100.0
            unit = f" {self.unit}" if self.unit else ""
            print(f"pwapv {self.command}: {self.what} {pct:.0f} % ({self.completed:,}/"
                  f"{self.total:,}{unit}, {time.perf_counter() - self._start:.0f} s)",
                  file=self.stream, flush=True)

    def _description(self) -> str:
        return self._stages[-1] if self._stages else self.what

    def status(self, text: str) -> None:
        """Say what the work waits on now, e.g. "compiling": the bar shows it after the
        current description until the next `update`, `advance` or `stage`; plain mode prints
        `pwapv <command>: <text>` once."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._status = True
            self._bar.update(self._task, description=f"{self._description()} ({text})")
        else:
            print(f"pwapv {self.command}: {text}", file=self.stream, flush=True)

    def stage(self, name: str) -> None:
        """Start stage `name`; the previous one (if any) counts as done.

        Plain mode prints `pwapv <command>: [k/N] <name>`.
        """
        if self._stages:
            self.completed = min(self.completed + 1, self.total)
        self._stages.append(name)
        self._status = False
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=self.completed, description=name)
        else:
            print(f"pwapv {self.command}: [{len(self._stages)}/{self.total}] {name}",
                  file=self.stream, flush=True)

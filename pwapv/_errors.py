"""The command line's error tiers and exit codes.

- **Input errors** (exit 2, one line): `InputError` and the other `ValueError` subclasses that
  the layers below raise for bad input (`ArtifactError`, `synthesis.ConfigError`,
  `TuneConfigError`), plus `OSError` (a file that is missing, unreadable, a directory) and
  `MemoryError` (a request too large for this machine).
- **Outcomes that are not successes** (exit 1 or 3, one line): `SolverFailure` and
  `NotCertified`.
- **Everything else is a bug** (exit 1): one line that says so and where it was raised; with
  `-v` its full traceback. A bare `ValueError` is a bug unless `input_boundary` marks the
  code that raised it as input-reading code.

Under `-v` every tier also prints its traceback.
"""

from __future__ import annotations

import sys
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FunctionType, ModuleType
from typing import TextIO


EXIT_OK = 0
EXIT_FAILURE = 1  # solver failure, infeasible problem, failed integration; also internal bugs
EXIT_INPUT = 2  # bad options, configs, files (argparse uses 2 for its own errors too)
EXIT_NOT_CERTIFIED = 3  # --require-certified and the artifact is not certified
EXIT_INTERRUPTED = 130  # the shell's code for SIGINT

EXIT_CODES_TEXT = (
    "exit codes: 0 ok; 1 solver failure, infeasible problem or failed integration (and "
    "internal errors, which say so); 2 bad input (option, config, file); 3 the artifact is "
    "not certified and --require-certified was given; 130 interrupted."
)


class InputError(ValueError):
    """Bad input to a command (an option, a file, a value); the message names the option or
    key, the value and what is allowed. Printed as one line, exit code 2."""


class CommandFailure(Exception):
    """A command ran correctly but its result is not a success; printed as one line.

    **Attributes:** `exit_code`, the process exit code it maps to.
    """

    exit_code = EXIT_FAILURE


class SolverFailure(CommandFailure):
    """A solver or integrator failed or the problem is infeasible (exit code 1)."""

    exit_code = EXIT_FAILURE


class NotCertified(CommandFailure):
    """`--require-certified` was given and the artifact is not certified (exit code 3)."""

    exit_code = EXIT_NOT_CERTIFIED


# The input-error classes of the layers below, as (module, class name). They are looked up
# only in modules already imported: an error of a module that was never imported cannot have
# been raised, and importing synthesis (cvxpy) just to classify an error would cost seconds.
_LOWER_INPUT_ERRORS = (
    ("pwapv_contract", "ArtifactError"),
    ("synthesis", "ConfigError"),
    ("pwapv._tune", "TuneConfigError"),
)


def is_input_error(err: BaseException) -> bool:
    """Whether `err` belongs to the input-error family (see the module docstring)."""
    if isinstance(err, InputError):
        return True
    for module, name in _LOWER_INPUT_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if isinstance(cls, type) and isinstance(err, cls):
            return True
    return False


def module_of(function: FunctionType) -> ModuleType:
    """The module that defines `function`: `input_boundary(module_of(pj.load_profile))`
    covers the whole profile reader without naming a private module."""
    return sys.modules[function.__module__]


def _raised_in(err: BaseException, where: tuple[ModuleType | FunctionType, ...]) -> bool:
    """Whether the innermost frame of `err`'s traceback is code of one of `where`."""
    tb = err.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    code = tb.tb_frame.f_code
    for w in where:
        if isinstance(w, ModuleType):
            if w.__file__ and Path(code.co_filename).resolve() == Path(w.__file__).resolve():
                return True
        elif getattr(w, "__code__", None) is code:
            return True
    return False


@contextmanager
def input_boundary(*where: ModuleType | FunctionType, prefix: str = "") -> Iterator[None]:
    """Mark the functions or modules in `where` as input-reading code.

    A bare `ValueError` raised directly by their own code (the innermost traceback frame)
    becomes an `InputError` with the same message, chained to the original. A `ValueError`
    raised deeper (in JAX, numpy, a helper) stays what it is: a bug.

    **Arguments:** `where`: modules or functions (e.g. `pwapv_jax._paths`,
    `PWAPVController.from_artifact`); `prefix`: text put in front of the message, such as
    "--controller: ".
    """
    import pwapv_contract

    # The contract's file reader raises only about the file it reads: always input code.
    where = (*where, module_of(pwapv_contract.read_file))
    try:
        yield
    except ValueError as err:
        if is_input_error(err) or not _raised_in(err, where):
            raise
        raise InputError(f"{prefix}{err}") from err


def _location(err: BaseException) -> str:
    frames = traceback.extract_tb(err.__traceback__)
    if not frames:
        return ""
    last = frames[-1]
    return f" (at {Path(last.filename).name}:{last.lineno} in {last.name})"


def _os_error_text(err: OSError) -> str:
    if err.filename is not None and err.strerror:
        text = f"'{err.filename}': {err.strerror}"
        if err.filename2 is not None:
            text = f"'{err.filename}' -> '{err.filename2}': {err.strerror}"
        return text
    return str(err) or type(err).__name__


def report_error(err: Exception, command: str, verbosity: int,
                 stream: TextIO | None = None) -> int:
    """Print `err` as its tier prescribes and return the exit code.

    **Arguments:** `err`: the exception a command raised; `command`: the subcommand name for
    the message prefix; `verbosity`: -1 quiet, 0 normal, 1 verbose (tracebacks for every
    tier); `stream`: where to print (stderr by default).
    """
    stream = sys.stderr if stream is None else stream
    prefix = f"pwapv {command}:"
    if isinstance(err, CommandFailure):
        code, line = err.exit_code, f"{prefix} error: {err}"
    elif is_input_error(err):
        code, line = EXIT_INPUT, f"{prefix} error: {err}"
    elif isinstance(err, OSError):
        code, line = EXIT_INPUT, f"{prefix} error: {_os_error_text(err)}"
    elif isinstance(err, MemoryError):
        detail = f": {err}" if str(err) else ""
        code, line = EXIT_INPUT, (f"{prefix} error: out of memory{detail}; ask for less "
                                  f"(fewer samples, a shorter --t-final, smaller chunks)")
    else:
        code = EXIT_FAILURE
        line = (f"{prefix} internal error (a bug in pwapv, not in your input): "
                f"{type(err).__name__}: {err}{_location(err)}")
        if verbosity < 1:
            line += "; rerun with -v for the traceback"
    if verbosity >= 1:
        traceback.print_exception(type(err), err, err.__traceback__, file=stream)
    print(line, file=stream)
    return code

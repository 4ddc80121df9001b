"""The command line's error tiers and exit codes.

- **Input errors** (exit 2, one line): `pwapv_contract.InputError`, the base that every
  layer's input errors subclass (`ArtifactError`, `synthesis.ConfigError`, `ProfileError`,
  `SweepInputError`, `TuneConfigError`), plus `OSError` (a file that is missing, unreadable,
  a directory), `MemoryError` (a request too large for this machine),
  `UnicodeDecodeError` (a file that is not text) and `TypeError` (a value of the wrong type
  that no check caught; the line says where, `-v` shows the traceback).
- **Outcomes that are not successes** (exit 1 or 3, one line): `SolverFailure` and
  `NotCertified`.
- **Everything else is a bug** (exit 1): one line that says so and where it was raised; with
  `-v` its full traceback. A bare `ValueError` is a bug.

Under `-v` every tier also prints its traceback.
"""

from __future__ import annotations

import sys
import traceback
from pathlib import Path
from typing import TextIO

from pwapv_contract import InputError as InputError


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


def is_input_error(err: BaseException) -> bool:
    """Whether `err` is bad input (`pwapv_contract.InputError`, which every layer's input
    errors subclass) rather than a bug."""
    return isinstance(err, InputError)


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
    elif isinstance(err, UnicodeDecodeError):
        # read_file names the file; this is the fallback for a reader that does not
        code, line = EXIT_INPUT, (f"{prefix} error: an input file is not UTF-8 text "
                                  f"(byte {err.start}: {err.reason})")
    elif isinstance(err, TypeError):
        # A value of a type no check expected: most likely input (a table where a number
        # belongs), possibly a bug; the location and -v tell which.
        code, line = EXIT_INPUT, (f"{prefix} error: a value has the wrong type: {err}"
                                  f"{_location(err)}")
        if verbosity < 1:
            line += "; rerun with -v for the traceback"
    else:
        code = EXIT_FAILURE
        line = (f"{prefix} internal error (a bug in pwapv, not in your input): "
                f"{type(err).__name__}: {err}{_location(err)}")
        if verbosity < 1:
            line += "; rerun with -v for the traceback"
    if verbosity >= 1:
        traceback.print_exception(type(err), err, err.__traceback__, file=stream)
    # one line whatever the message holds (a parser's or solver's text may span several)
    print("; ".join(part.strip() for part in line.splitlines() if part.strip()), file=stream)
    return code

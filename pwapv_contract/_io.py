"""Reading the project's input files (TOML configs, JSON artifacts and profiles) with errors
that name the file and what it was meant to be, never a traceback."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from ._errors import InputError


T = TypeVar("T")


if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def read_file(path: str | Path, what: str, error: type[ValueError] = InputError,
              fmt: str = "json") -> Any:
    """Read and parse a TOML or JSON file.

    **Arguments:**

    - `path`: the file. `what`: what it is for the messages, e.g. "sweep config".
    - `error`: the `ValueError` subclass to raise. `fmt`: "toml" or "json".

    **Raises:** `error("cannot read <what> '<path>': ...")`, or `error("<what> '<path>' ...")`
    from `parse_text` for text that is not valid TOML/JSON, too deeply nested or holds an
    integer too long to convert.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise error(f"cannot read {what} '{path}': {err}") from None
    except UnicodeDecodeError as err:  # a binary file, or another encoding
        raise error(f"{what} '{path}' is not UTF-8 text (byte {err.start}: {err.reason}); "
                    f"expected a {fmt.upper()} file") from None
    return parse_text(text, f"{what} '{path}'", error, fmt)


def parse_text(text: str, label: str, error: type[ValueError] = InputError,
               fmt: str = "json") -> Any:
    """Parse TOML or JSON `text`, every way it can be unreadable an `error` that starts with
    `label` (e.g. "sweep config 'a.toml'"): invalid syntax, nesting deeper than
    `MAX_NESTING`, or an integer longer than Python converts."""
    name = fmt.upper()
    try:
        # NaN is not JSON, but Python's parser accepts it; the callers' checks reject it.
        data = tomllib.loads(text) if fmt == "toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise error(f"{label} is not valid {name}: {err}") from None
    except RecursionError:  # the parsers recurse once per level of nesting
        raise error(f"{label} nests its tables or lists too deeply to be read; expected at "
                    f"most {MAX_NESTING} levels") from None
    except ValueError as err:  # Python's limit on the digits of an integer
        raise error(f"{label} holds a number too long to read ({err}); expected a number of "
                    f"at most a few dozen digits") from None
    if nesting(data) > MAX_NESTING:
        raise error(f"{label} nests its tables or lists more than {MAX_NESTING} levels deep; "
                    f"expected at most {MAX_NESTING}")
    return data


# Deeper than any file of the project (an artifact nests 7 levels); what the validators and
# the freezing of an artifact walk recursively stays far from Python's recursion limit.
MAX_NESTING = 32


def nesting(data: Any) -> int:
    """How many levels of dicts and lists `data` holds (0 for a scalar); walked without
    recursion, and stopping once past `MAX_NESTING`."""
    depth, level = 0, [data]
    while depth <= MAX_NESTING:
        containers = [x for x in level if isinstance(x, (dict, list))]
        if not containers:
            break
        depth += 1
        level = [v for x in containers for v in (x.values() if isinstance(x, dict) else x)]
    return depth


def read_config(path: str | Path, what: str, parse: Callable[[Any], T],
                error: type[ValueError] = InputError) -> T:
    """Read a TOML config with `read_file` and build it with `parse(data)`.

    **Raises:** `error` from `read_file`, or `parse`'s `error` with the file's path in front.
    """
    path = Path(path)
    data = read_file(path, what, error, fmt="toml")
    try:
        return parse(data)
    except error as err:
        raise error(f"{path}: {err}") from None

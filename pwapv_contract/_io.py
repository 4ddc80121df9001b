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

    **Raises:** `error("cannot read <what> '<path>': ...")` or `error("<what> '<path>' is not
    valid TOML/JSON: ...")`.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise error(f"cannot read {what} '{path}': {err}") from None
    except UnicodeDecodeError as err:  # a binary file, or another encoding
        raise error(f"{what} '{path}' is not UTF-8 text (byte {err.start}: {err.reason}); "
                    f"expected a {fmt.upper()} file") from None
    if fmt == "toml":
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise error(f"{what} '{path}' is not valid TOML: {err}") from None
    try:
        # NaN is not JSON, but Python's parser accepts it; the callers' checks reject it.
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"{what} '{path}' is not valid JSON: {err}") from None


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

"""Output paths, checked before any long computation: nothing is overwritten without
`--force`, a path that cannot be written fails in the first second, not after the work, and
two runs never share an output (`claim_output_file`, `pwapv_contract._lock`)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from pwapv_contract._lock import hold_output

from ._errors import InputError


def _writable_folder(folder: Path, option: str, out: Path) -> None:
    if not folder.exists():
        raise InputError(f"{option} '{out}': folder '{folder}' does not exist; create it first")
    if not folder.is_dir():
        raise InputError(f"{option} '{out}': '{folder}' is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{option} '{out}': folder '{folder}' is not writable")


def check_output_file(path: str | os.PathLike, *, force: bool = False, option: str = "--out",
                      suffix: str | None = None) -> Path:
    """Check that `path` can be written as a new file, or overwritten under `--force`.

    **Arguments:**

    - `path`: the file the command will write; `option`: its option name, for messages.
    - `force`: whether an existing file may be replaced.
    - `suffix`: the required file-name ending (e.g. ".npz"), or None for any name.

    **Returns:** `path` as a `Path`. **Raises:** `InputError` naming the option, the path and
    what is wrong: a directory, a missing or read-only folder, the wrong suffix, or an
    existing file without `force`.
    """
    out = Path(path)
    if out.is_dir():
        raise InputError(f"{option} '{out}' is a directory; expected a file name, e.g. "
                         f"'{out / ('out' + (suffix or ''))}'")
    if suffix is not None and out.suffix != suffix:
        raise InputError(f"{option} '{out}': expected a file name ending in '{suffix}', e.g. "
                         f"'{out.with_name(out.name + suffix)}'")
    _writable_folder(out.parent, option, out)
    if out.exists() or out.is_symlink():
        if not force:
            raise InputError(f"{option} '{out}' exists; pass --force to overwrite it, or "
                             f"choose another file")
        if not os.access(out, os.W_OK):
            raise InputError(f"{option} '{out}' exists and is not writable")
    return out


def _creatable_folder(out: Path, option: str) -> Path:
    """`out`, a folder that does not exist yet, checked creatable: its nearest existing
    ancestor is a writable folder. **Raises:** `InputError` naming the option and the path."""
    ancestor = out.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"{option} '{out}': '{ancestor}' is not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(f"{option} '{out}': cannot create it, folder '{ancestor}' is not "
                         f"writable")
    return out


def check_output_folder(path: str | os.PathLike, *, force: bool = False,
                        option: str = "--out") -> Path:
    """Check that `path` can be used as a new output folder, or reused under `--force`.

    A folder that does not exist yet or is empty is fine (the command creates it, with its
    parents); a non-empty one needs `force`, since its files would be overwritten.

    **Arguments:** `path`: the folder; `force`: whether existing files may be replaced;
    `option`: the option name, for messages.

    **Returns:** `path` as a `Path`. **Raises:** `InputError` naming the option, the path and
    what is wrong.
    """
    out = Path(path)
    if out.exists():
        if not out.is_dir():
            raise InputError(f"{option} '{out}' is a file; expected a folder")
        if any(out.iterdir()) and not force:
            raise InputError(f"{option} '{out}' exists and is not empty; pass --force to "
                             f"overwrite its files, or choose another folder")
        if not os.access(out, os.W_OK | os.X_OK):
            raise InputError(f"{option} '{out}': folder is not writable")
        return out
    return _creatable_folder(out, option)


@contextlib.contextmanager
def claim_output_file(path: str | os.PathLike, *, force: bool = False, option: str = "--out",
                      suffix: str | None = None) -> Iterator[Path]:
    """Check `path` (`check_output_file`), then hold its lock for the block's run.

    The check is repeated once the lock is held: a run that waited for nothing but saw the
    file missing before another run finished writing it still never overwrites it without
    `force`.

    **Yields:** `path` as a `Path`. **Raises:** `InputError` as `check_output_file`, and
    `OutputInUse` (an `InputError`) when another run holds the lock.
    """
    out = check_output_file(path, force=force, option=option, suffix=suffix)
    with hold_output(out, option):
        yield check_output_file(out, force=force, option=option, suffix=suffix)


def check_study_folder(path: str | os.PathLike, option: str = "--out") -> Path:
    """Check that `path` can hold a study: an existing writable folder (a study to resume,
    or an empty one) or one that can be created.

    **Returns:** `path` as a `Path`. **Raises:** `InputError` naming the option, the path and
    what is wrong.
    """
    out = Path(path)
    if out.exists():
        if not out.is_dir():
            raise InputError(f"{option} '{out}' is a file; expected a study folder")
        if not os.access(out, os.W_OK | os.X_OK):
            raise InputError(f"{option} '{out}': folder is not writable")
        return out
    return _creatable_folder(out, option)

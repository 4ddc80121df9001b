"""Output locks and atomic writes, shared by every command that writes a file or a folder.

Two runs must never share an output: a run holds an exclusive `fcntl.flock` on a sibling lock
file (`results.nc.lock` beside `results.nc`, `.lock` inside a study folder) for as long as it
writes, and a second run gets `OutputInUse`, one line, instead of a `BlockingIOError`
traceback. The kernel drops the lock when its holder dies (even by SIGKILL), so a crash never
leaves a stale lock behind. Without `fcntl` (Windows) the lock file is created with
`O_EXCL` instead; a crash then leaves it behind, and the message says to delete it.

Files are written whole or not at all: to a temporary name in the same folder, flushed to
disk, then `os.replace`d onto the final name (atomic on POSIX), and the temporary file is
removed if anything fails before the rename.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from pathlib import Path

from ._errors import InputError


try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None


class OutputInUse(InputError):
    """The output path is locked by another run (another process writes it now)."""


def lock_path(path: str | os.PathLike) -> Path:
    """The lock file of an output `path`: `NAME.lock` beside a file, `.lock` inside a folder."""
    path = Path(path)
    return path / ".lock" if path.is_dir() else path.with_name(path.name + ".lock")


# Locks this process holds, by lock file: re-entrant within one process (a command locks its
# output, then the library function it calls locks it again). flock would refuse the second
# lock of the same file, since each open() is a lock of its own.
_HELD: dict[str, int] = {}
_HELD_GUARD = threading.Lock()


def _try_flock(lock: Path) -> int | None:
    """Open and flock `lock`; the descriptor, or None if another process holds it."""
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        # The holder before us unlinks the file on release: if we locked an unlinked inode,
        # someone else may already hold the new file, so lock the file that is there now.
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


@contextlib.contextmanager
def hold_output(path: str | os.PathLike, option: str = "--out") -> Iterator[Path]:
    """Hold the exclusive lock of output `path` while the block runs.

    **Arguments:** `path`: the output file or folder (a folder must exist; a file need not);
    `option`: the option that named it, for the message.

    **Yields:** the lock file's path. **Raises:** `OutputInUse` when another run holds it,
    naming the option, the path and the lock file. Re-entrant within one process.
    """
    lock = lock_path(path)
    key = str(lock.resolve())
    with _HELD_GUARD:
        if key in _HELD:
            _HELD[key] += 1
            nested = True
        else:
            nested = False
    if nested:
        try:
            yield lock
        finally:
            with _HELD_GUARD:
                _HELD[key] -= 1
        return
    if fcntl is not None:
        fd = _try_flock(lock)
        if fd is None:
            raise OutputInUse(f"{option} '{path}' is in use by another run (it holds the lock "
                              f"'{lock}'); wait for that run to end, or choose another {option}")
    else:  # pragma: no cover - not POSIX
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            raise OutputInUse(f"{option} '{path}' is in use by another run (lock file '{lock}' "
                              f"exists; delete it if no run is using {path})") from None
    with _HELD_GUARD:
        _HELD[key] = 1
    try:
        os.write(fd, f"{os.getpid()}\n".encode())  # who holds it, for a person looking
        yield lock
    finally:
        with _HELD_GUARD:
            del _HELD[key]
        # unlink while still holding it, so the next run never locks a file about to vanish
        with contextlib.suppress(OSError):
            os.unlink(lock)
        os.close(fd)


def temp_path(path: str | os.PathLike) -> Path:
    """The temporary name `path` is written under before its rename: `NAME.tmp` beside it."""
    path = Path(path)
    return path.with_name(path.name + ".tmp")


def fsync_file(path: str | os.PathLike) -> None:
    """Flush a written file's contents to disk (before renaming it into place)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Write `path` whole or not at all: the block writes the yielded temporary path, which
    is flushed and renamed onto `path` when the block ends normally, and removed when it
    raises (also on KeyboardInterrupt). An existing `path` is kept until the rename.

    **Arguments:** `path`: the final file. **Yields:** the temporary path to write.
    """
    path = Path(path)
    tmp = temp_path(path)
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_atomic(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write `data` (text is UTF-8) to `path` atomically; see `atomic_output`."""
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    return path

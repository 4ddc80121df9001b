"""Running a sweep into its results file: the output lock, `--resume`, the progress bar.

`sweep` builds the problem (`pwapv_jax.build_problem`), finds what `out` holds (a file to
continue, a leftover of a stopped creation, nothing), creates the file afresh if needed
(`pwapv._sweep_file`), evaluates the chunks not done (`pwapv_jax.evaluate_chunks`), writing
each as it finishes, and marks the file complete.

The file is created whole at the start under the temporary name `out` + ".tmp", flushed and
renamed onto `out`: `out` never exists without its whole header. Then each finished chunk's
values are written in place, its pairs' `finished` flags and its `chunk_done` flag set, and
the file flushed. The only metadata changes after creation are the `complete` attribute,
written in place (same type and size) from 0 to 1 once every chunk is done, and the line a
`--resume` appends to `history`. So an interruption (Ctrl-C, a kill) loses at most the chunk
being computed, and `--resume` recomputes exactly the chunks not marked done: the final file
is the file of an uninterrupted run, byte for byte in every variable and attribute but the
provenance `date_created` and `history` (tests/test_sweep.py and tests/test_kill.py check
it). A `--resume` that finds only the temporary file, or a file that
never got its header, starts afresh with a note. The writer holds the lock `out` + ".lock"
throughout, so two runs never share `out`.
"""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path

import jax
import numpy as np

from pwapv_contract._lock import hold_output, temp_path
from pwapv_jax import make_mesh
from pwapv_jax._evaluate import check_dtype
from pwapv_jax._sweep import (
    build_problem,
    evaluate_chunks,
    float32_report,
    SweepInputError,
    sync_processes,
)

from ._sweep_config import SweepConfig
from ._sweep_file import (
    check_resume,
    create_file,
    empty_dataset,
    history_line,
    mark_complete,
    NoHeader,
    SweepFile,
)


def _traj_rate_column():
    """A rich progress column: trajectories per second (rich's windowed speed estimate)."""
    from rich.progress import ProgressColumn
    from rich.text import Text

    class TrajRate(ProgressColumn):
        def render(self, task):
            speed = task.finished_speed or task.speed
            return Text("-- traj/s" if speed is None else f"{speed:,.0f} traj/s")

    return TrajRate()


def _restart_reason(out: Path, resume: bool, cfg: SweepConfig, sha: str,
                    n_chunks: int) -> tuple[np.ndarray | None, str | None]:
    """What a run finds at `out`: the done flags to continue from, or why it starts afresh.

    **Returns:** `(done, None)` to continue `out`; `(None, note)` to create it afresh, `note`
    saying what was found (None when there was nothing to say). **Raises:**
    `SweepInputError` when `out` must not be touched: it exists and `resume` is off, it is
    another file, or it belongs to another sweep.
    """
    tmp = temp_path(out)
    leftover = tmp.exists()
    if not resume:
        if out.exists():
            raise SweepInputError(f"--out: '{out}' exists; pass --resume to continue it or "
                                  f"choose another file")
        return None, (f"removed '{tmp}', left by a run stopped while creating the file"
                      if leftover else None)
    if not out.exists():
        if leftover:
            return None, (f"--resume: '{out}' was never completed (only the temporary "
                          f"'{tmp}' of a run stopped while creating it is there); starting "
                          f"afresh")
        raise SweepInputError(f"--resume: '{out}' does not exist; run without --resume first")
    try:
        return check_resume(out, cfg, sha, n_chunks), None
    except NoHeader as err:
        return None, (f"--resume: '{out}' never got its header ({err}; a run stopped while "
                      f"creating it); nothing in it was finished, starting afresh")


def sweep(cfg: SweepConfig, artifact: dict, artifact_sha: str, out: str | Path, *,
          resume: bool = False, progress: bool = True, on_chunk=None, mesh=None,
          on_note=None, on_stage=None, command: str | None = None) -> Path:
    """Run (or resume) a sweep and write `out`.

    **Arguments:**

    - `cfg`: the validated config; `artifact`: the controller dict; `artifact_sha`: its hash.
    - `out`: netCDF path; must not exist unless `resume`.
    - `resume`: continue a file made with the same config and controller. A file that never
      got its header (a run stopped while creating it), or only the temporary file such a
      run leaves, is started afresh, with a note.
    - `progress`: show a rich progress bar (trajectories/s, ETA) on stderr.
    - `on_chunk`: optional callback `(chunk_number)` after a chunk is safely written (tests
      use it to interrupt).
    - `mesh`: a device mesh; default from `[simulation] sharding` ("auto": all devices when
      there are several).
    - `on_note`: optional callback `(text)` for what the run found and did about it (a
      leftover temporary file, a header-less file); default: a `UserWarning`.
    - `on_stage`: optional callback `(stage)` at two points of the file's life (tests kill
      the run there): "created" (the temporary file is whole, not renamed yet) and "renamed"
      (the file is in place, no chunk computed yet).
    - `command`: the command line recorded in the file's `history` attribute, with the time
      (default: this process's `sys.argv`); a resume appends its own line.

    The file is written under the temporary name `out` + ".tmp" and renamed once its header
    is whole; the writing process holds the lock `out` + ".lock" (`pwapv_contract._lock`)
    until the end, so a second run on the same `out` fails at once with "in use by another
    run". The file's `complete` attribute becomes 1 once every chunk is written; read the
    file with `open_sweep`.

    **Returns:** the path written. **Raises:** `ValueError` for a bad setup, including
    float64 (the default, and needed to validate float32) while JAX's x64 mode is off;
    `OutputInUse` (an `InputError`) when another run holds `out`.
    """
    out = Path(out)
    if out.parent and not out.parent.exists():
        raise SweepInputError(f"--out: folder '{out.parent}' does not exist")
    if out.is_dir():
        raise SweepInputError(f"--out: '{out}' is a directory; expected a file name")
    writer = jax.process_index() == 0
    with hold_output(out) if writer else contextlib.nullcontext():
        _sweep_locked(cfg, artifact, artifact_sha, out, resume, progress, on_chunk, mesh,
                      on_note, on_stage, writer, command)
    return out


def _sweep_locked(cfg, artifact, artifact_sha, out, resume, progress, on_chunk, mesh,
                  on_note, on_stage, writer, command) -> None:
    """`sweep` with the output lock held (by the writing process): plan, find what `out`
    holds, create it afresh if needed (or append this run to the `history` of the file it
    continues), run the chunks not done, mark it complete."""
    s = cfg.simulation
    check_dtype("float64")  # before the file exists: float32 runs are validated in float64
    problem = build_problem(cfg, artifact)
    P, I = problem.profiles.size, len(problem.x0s)
    if mesh is None and s["sharding"] == "auto" and len(jax.devices()) > 1:
        mesh = make_mesh()
    n_chunks = -(-P * I // s["chunk_size"])
    # every process reads the flags (the file must be on a shared filesystem); a non-writer
    # does not look at a fresh run's --out, which only the writer creates
    done, note = (_restart_reason(out, resume, cfg, artifact_sha, n_chunks)
                  if writer or resume else (None, None))
    if note is not None and writer:
        if on_note is None:
            warnings.warn(note, UserWarning, stacklevel=3)
        else:
            on_note(note)
    sync_processes("pwapv sweep: state read")  # every process has read the old file before it goes
    resumed = done is not None
    if not resumed:
        done = np.zeros(n_chunks, bool)
        f32 = float32_report(cfg, problem)
        if writer:
            out.unlink(missing_ok=True)  # a header-less file found by --resume
            temp_path(out).unlink(missing_ok=True)  # a leftover of a stopped creation
            create_file(out, empty_dataset(cfg, problem, artifact_sha, f32, command),
                        on_stage)
    # nobody reads the file once process 0 opens it (HDF5)
    sync_processes("pwapv sweep: file ready")
    if on_stage is not None:
        on_stage("renamed")
    f = SweepFile(out, I, s["chunk_size"]) if writer else None
    if f is not None and resumed and not done.all():  # a finished file is left as it is
        f.append_history(history_line(command))
    try:
        _run_chunks(cfg, problem, done, mesh, f, progress, on_chunk)
    finally:
        if f is not None:
            f.close()
    if writer:
        mark_complete(out)


def _run_chunks(cfg: SweepConfig, problem, done: np.ndarray, mesh, f: SweepFile | None,
                progress: bool, on_chunk) -> None:
    """Evaluate the chunks not `done`, each written to `f` (None: not the writer) as it
    finishes, under a rich progress bar (trajectories/s, ETA) when `progress`."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    s = cfg.simulation
    total = problem.profiles.size * len(problem.x0s)
    finished = int(sum(min(s["chunk_size"], total - j * s["chunk_size"])
                       for j in range(len(done)) if done[j]))
    with Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(), _traj_rate_column(),
                  TextColumn("ETA"), TimeRemainingColumn(), TimeElapsedColumn(),
                  disable=not progress, transient=False) as bar:
        task = bar.add_task("sweep", total=total, completed=finished)

        def chunk_done(j, start, values):
            if f is not None:
                f.write_chunk(j, start, values)
            bar.advance(task, len(values["failed"]))
            if on_chunk is not None:
                on_chunk(j)

        evaluate_chunks(problem, s["chunk_size"], s["dtype"], done, mesh=mesh,
                        on_chunk=chunk_done)

"""Running a `pwapv tune` study: its Optuna storage, its locks, the workers, resume.

Parallel workers are separate processes (spawned, never forked: a fork after a Clarabel solve
hangs) sharing one Optuna storage, which is also what an interrupted study resumes from
(`run_study`): by default a journal file in the --out folder (one host), or the database of
`[study] storage`, shared by runs on any host (`pwapv._tune_shared`). A resume is refused when
the config differs from the study's own (`check_resume_config`).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from pwapv_contract import (
    InputError,
)
from pwapv_contract._lock import hold_output, write_atomic

from . import _tune_shared as _shared
from ._console import optuna_log_level, Progress
from ._errors import CommandFailure
from ._outputs import check_study_folder
from ._tune_config import (
    base_synthesis_config,
    load_tune_config,
    SCHEMA,
    TuneConfig,
    TuneConfigError,
)
from ._tune_objective import eval_pairs, Objective


STUDY_NAME = "pwapv-tune"


class _FlockLock:
    """The journal's write lock as an `fcntl.flock` (Optuna's default is a symlink that a
    SIGKILLed writer leaves behind, blocking the next run for its 30 s grace period; the
    kernel drops a flock with its holder). Without fcntl, Optuna's open-file lock.

    It has the two methods `JournalFileBackend` calls on its `lock_obj` (Optuna's base class
    for them is private)."""

    def __init__(self, path: Path):
        self.path = str(path)
        self.fd: int | None = None

    def acquire(self) -> bool:
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(fd, fcntl.LOCK_EX)
        self.fd = fd
        return True

    def release(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            os.close(fd)  # closing drops the flock


def _storage(folder: Path, url: str | None = None):
    """The study's storage: the database at `url`, or the journal file in `folder`."""
    if url is not None:
        return _shared.database_storage(url)
    journal = folder / "journal.log"
    try:
        import fcntl  # noqa: F401

        lock = _FlockLock(folder / "journal.log.flock")
    except ImportError:  # pragma: no cover - not POSIX
        lock = optuna.storages.journal.JournalFileOpenLock(str(journal))
    backend = optuna.storages.journal.JournalFileBackend(str(journal), lock_obj=lock)
    return optuna.storages.JournalStorage(backend)


_STATE = optuna.trial.TrialState


def _finished(study) -> int:
    """The trials that count toward `--trials`: COMPLETE ones (a trial whose SDP or
    evaluation failed is COMPLETE with FAILURE_SCORE; an interrupted or crashed one is FAIL
    and does not count)."""
    return sum(t.state == _STATE.COMPLETE for t in study.get_trials(deepcopy=False))


def _failed_since(study, first: int) -> int:
    """The trials from number `first` on that raised an error (not those interrupted: in a
    database study, other hosts' workers may die)."""
    return sum(t.state == _STATE.FAIL and t.number >= first and not interrupted(t)
               for t in study.get_trials(deepcopy=False))


def worker_seed(sampler_seed: int, worker: int, n_existing: int, run: int | None = None) -> int:
    """The sampler seed of worker `worker` in a run that finds `n_existing` trials.

    A resumed study gets seeds no earlier run used (a seeded TPE sampler draws the same
    startup parameters from the same seed, so reusing it repeats earlier trials), and a
    rerun of the same study from the same state gets the same seeds. `run`: the run's number
    in a database study (runs on several hosts may start from the same state), None for a
    journal.
    """
    entropy = [sampler_seed, worker, n_existing] + ([] if run is None else [run])
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def _stop_with_parent(parent_pid: int) -> None:
    """Make this worker process end when its parent does, even by SIGKILL.

    On Linux the kernel sends SIGKILL at the parent's death (prctl PR_SET_PDEATHSIG); a
    daemon thread polling `os.getppid()` once a second covers other systems (and a parent
    that died before the prctl: the worker is then re-parented at once).
    """
    import ctypes
    import signal
    import sys
    import threading

    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
            pass

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(EXIT_ORPHANED)
            time.sleep(1.0)

    if os.getppid() != parent_pid:
        os._exit(EXIT_ORPHANED)
    threading.Thread(target=watch, name="pwapv-tune-parent-watch", daemon=True).start()


EXIT_ORPHANED = 75  # a worker that found its parent gone (never seen by a living parent)


def _reserve(study, folder: Path | _shared.Shared, n_trials: int):
    """Ask for a trial if fewer than `n_trials` are COMPLETE or RUNNING, else None.

    Counting and asking happen under the study's slot lock, so that workers never start
    more trials than are missing (else `--trials 12` with 2 workers finishes 13). A database
    study (`folder` is its `Shared`) is locked by the database (`Shared.lock`), and its trials
    whose worker died (no heartbeat for the grace period) are marked FAIL first.
    """
    if isinstance(folder, _shared.Shared):
        with folder.lock():
            optuna.storages.fail_stale_trials(study)
            busy = sum(t.state in (_STATE.COMPLETE, _STATE.RUNNING)
                       for t in study.get_trials(deepcopy=False))
            if busy >= n_trials:
                return None
            trial = study.ask()
            study._storage.record_heartbeat(trial._trial_id)  # stale from now on if killed
            return trial
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: one worker at a time is exact
        fcntl = None
    fd = os.open(folder / "slots.flock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX)
        busy = sum(t.state in (_STATE.COMPLETE, _STATE.RUNNING)
                   for t in study.get_trials(deepcopy=False))
        return study.ask() if busy < n_trials else None
    finally:
        os.close(fd)


def _worker(config_path: str, folder: str, n_trials: int, seed: int,
            verbosity: int = 0, on_trial=None, first_trial: int = 0) -> None:
    """One worker: build the objective once, then run trials until `n_trials` are COMPLETE.

    **Arguments:** `seed`: this worker's sampler seed (`worker_seed`); `verbosity` sets
    Optuna's log level (`-q`/`-v`); `on_trial(finished)` is called after each trial
    (in-process runs only: a spawned worker cannot call back); `first_trial`: the number of
    this run's first trial. A trial that raises is told FAIL with its error, and the worker
    stops once this run has `max(n_trials, 3)` such trials (a broken setup must not loop).
    """
    from ._startup import enable_x64

    enable_x64()  # a spawned worker is a process start-up of its own
    optuna.logging.set_verbosity(optuna_log_level(verbosity))
    cfg = load_tune_config(config_path)
    objective = Objective(cfg)
    shared = (_shared.Shared(cfg.storage, cfg.grace_period) if cfg.storage is not None
              else None)
    storage = shared.storage if shared is not None else _storage(Path(folder))
    study = optuna.load_study(study_name=STUDY_NAME, storage=storage,
                              sampler=optuna.samplers.TPESampler(seed=seed))
    while _finished(study) < n_trials and _failed_since(study, first_trial) < max(n_trials, 3):
        trial = _reserve(study, shared or Path(folder), n_trials)
        if trial is None:
            # the missing trials are running in other workers; in a database study, wait
            # for them (one may die and free its slot) unless none is left running
            if shared is not None and shared.others_running(study):
                continue
            break
        trial.set_user_attr("sampler_seed", seed)
        with _shared.heartbeat(storage, trial):
            if not _run_trial(study, objective, trial):
                return
        if on_trial is not None:
            on_trial(_finished(study))


def _run_trial(study, objective, trial) -> bool:
    """Run one reserved trial and tell its result; False when the trial was taken over."""
    try:
        value = objective(trial)
    except Exception as err:  # a bug in one trial: recorded, the study goes on
        trial.set_user_attr("failure", f"error: {type(err).__name__}: {err}")
        study.tell(trial, state=_STATE.FAIL)
    except BaseException:  # Ctrl-C: the trial is lost, not counted
        trial.set_user_attr("failure", "interrupted (worker stopped)")
        study.tell(trial, state=_STATE.FAIL)
        raise
    else:
        try:
            study.tell(trial, value)
        except ValueError:
            # A later run took the study over and marked this trial failed (a worker that
            # outlived its parent, or a database trial whose heartbeat stopped for the grace
            # period): its result belongs to no run, stop quietly.
            if study.get_trials(deepcopy=False)[trial.number].state == _STATE.FAIL:
                return False
            raise
    return True


def _worker_process(parent_pid: int, *args, cache: str | None = None) -> None:
    """A spawned worker's entry: stop with the parent; an input error is one line on stderr
    and exit code 2, not a traceback. `cache`: the parent's compilation cache folder (None:
    off), so the workers load what the parent or an earlier run compiled."""
    import sys

    from ._cache import use_cache_folder

    _stop_with_parent(parent_pid)
    use_cache_folder(cache)
    try:
        _worker(*args)
    except InputError as err:
        print(f"pwapv tune: worker: error: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)


class TuneWorkerFailure(CommandFailure):
    """A tune worker process ended with an error (its message was printed on stderr)."""


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# the TOML key of each TuneConfig field ("search.n_ic" -> "objective.n_ic")
_TOML_KEY = {k.field or key: f"{section}.{key}" for section, keys in SCHEMA.sections.items()
             for key, k in keys.items()}


# where the study lives, and when its trials count as dead, are not part of what it measures
# (each host may name the database server its own way)
_NOT_FINGERPRINTED = ("storage", "grace_period")


def _config_json(cfg: TuneConfig) -> dict:
    """The config as stored in `tune_config.json`: its fields, plus `base_values`, the values
    of the base synthesis config it starts from (so a resume compares the base file's content,
    not its path: an edited base file would otherwise rank new trials with the old ones)."""
    out = json.loads(json.dumps(dataclasses.asdict(cfg)))
    for key in _NOT_FINGERPRINTED:
        del out[key]
    out["base_values"] = json.loads(json.dumps(dataclasses.asdict(base_synthesis_config(cfg)),
                                               default=str))
    return out


def _difference(key: str, stored: Any, now: Any, cfg: TuneConfig) -> str:
    """One resume difference, in the config's own key names (the base's values by their
    synthesis config key, e.g. `path.speed` for the base file's [path] speed)."""
    if key.startswith("base_values."):
        base = (f"base.config '{cfg.base_config}'" if cfg.base_config is not None
                else f"base.preset '{cfg.base_preset}'")
        return (f"{base} key '{key.removeprefix('base_values.')}': {stored!r} in the study, "
                f"{now!r} now")
    return f"{_TOML_KEY.get(key, key)}: {stored!r} in the study, {now!r} now"


def check_resume_config(folder: Path, cfg: TuneConfig) -> bool:
    """Refuse to resume the study in `folder` with a config other than its own.

    **Returns:** whether `folder` holds a study (its `tune_config.json`) to resume.
    **Raises:** `TuneConfigError` naming every key that differs, with the stored and the
    new value.
    """
    stored_path = folder / "tune_config.json"
    if not stored_path.exists():
        return False
    try:
        stored = json.loads(stored_path.read_text())
    except (OSError, ValueError) as err:
        raise TuneConfigError(f"--out '{folder}': cannot read the study's '{stored_path}' "
                              f"({err}); resume with the original folder intact or choose "
                              f"another --out") from None
    _refuse_other_config(stored, cfg, f"--out '{folder}'", "another --out")
    return True


def _refuse_other_config(stored: dict, cfg: TuneConfig, where: str, other: str) -> None:
    """Raise `TuneConfigError` naming every key in which `cfg` differs from the `stored`
    config of the study in `where` (`other`: the way out, e.g. "another --out")."""
    old, new = _flat(stored), _flat(_config_json(cfg))
    if not any(k.startswith("base_values.") for k in old):  # stored before they were recorded
        new = {k: v for k, v in new.items() if not k.startswith("base_values.")}
    diffs = [_difference(k, old.get(k), new.get(k), cfg)
             for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    if diffs:
        raise TuneConfigError(f"{where} holds a study started with another config, "
                              f"which cannot be resumed with this one (its trials would be "
                              f"ranked together): {'; '.join(diffs)}; use the study's config "
                              f"or {other}")


def _repair_journal(path: Path) -> None:
    """Cut a last journal line that a killed writer left without its newline (Optuna would
    otherwise append after it and make the journal unreadable)."""
    if not path.exists() or path.stat().st_size == 0:
        return
    with open(path, "rb+") as fh:
        fh.seek(-1, os.SEEK_END)
        if fh.read(1) == b"\n":
            return
        fh.seek(0)
        data = fh.read()
        fh.truncate(data.rfind(b"\n") + 1)


def _mark_interrupted(storage, study) -> int:
    """Mark the trials a dead run left RUNNING as FAIL ("interrupted"); their number."""
    stale = study.get_trials(deepcopy=False, states=(_STATE.RUNNING,))
    for t in stale:
        storage.set_trial_user_attr(t._trial_id, "failure", "interrupted (worker stopped)")
        storage.set_trial_state_values(t._trial_id, _STATE.FAIL)
    return len(stale)


def _checked_run(config_path, n_trials, workers) -> TuneConfig:
    """The validated config of a run, with `--trials`, `--workers` and the base synthesis
    config checked too: everything a worker would otherwise fail on, one line each."""
    cfg = load_tune_config(config_path)
    if isinstance(n_trials, bool) or not isinstance(n_trials, int) or n_trials < 1:
        raise TuneConfigError(f"--trials = {n_trials!r}: must be an integer >= 1")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise TuneConfigError(f"--workers = {workers!r}: must be an integer >= 1")
    try:
        base = base_synthesis_config(cfg)  # a bad preset or base file fails here, not in workers
    except InputError as err:
        raise TuneConfigError(f"tune config [base]: {err}") from None
    if cfg.storage is not None:
        _shared.check_driver(cfg.storage)
    try:  # the seeded sets (profiles that fit in t_final, ...), as each worker draws them
        eval_pairs(cfg, cfg.search, base.path)
        eval_pairs(cfg, cfg.heldout, base.path)
    except ValueError as err:
        raise TuneConfigError(f"tune config [objective]: the evaluation set cannot be drawn: "
                              f"{err}") from None
    return cfg


def run_study(config_path: str | Path, folder: str | Path, n_trials: int, workers: int = 1,
              verbosity: int = 0) -> Any:
    """Create or resume the study in `folder` and run it until `n_trials` trials are COMPLETE.

    The study lives in `folder` (its journal), or in the database of the config's
    `[study] storage`, which runs on other hosts join at the same time (`pwapv._tune_shared`:
    there the config is the study's user attribute, and trials left RUNNING are failed by
    their stopped heartbeat, not at start-up).

    Everything that can fail is checked before a worker starts: the config (the base preset
    or file included), `n_trials`, `workers`, the folder, its lock (`OutputInUse` if another
    run holds it) and, on resume, that the config equals the study's `tune_config.json`
    (which is written once, when the study starts, and never replaced). Trials left RUNNING
    by a dead run are marked FAIL and do not count, so a resumed study keeps every finished
    trial and only adds new ones; each worker of each run gets a fresh sampler seed
    (`worker_seed`). Spawned workers end with their parent. `verbosity` (-1, 0, 1) sets
    Optuna's log level and the progress shown on stderr.

    **Raises:** `TuneConfigError` / `InputError` on bad input; `TuneWorkerFailure` when a
    worker process ended with an error.
    """
    cfg = _checked_run(config_path, n_trials, workers)
    folder = check_study_folder(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with hold_output(folder):
        storage, study, run = _open_study(cfg, folder)
        first = len(study.get_trials(deepcopy=False))
        seeds = [worker_seed(cfg.sampler_seed, w, first, run) for w in range(workers)]
        with Progress("tune", "trials", n_trials, verbosity=verbosity, unit="trials",
                      completed=min(_finished(study), n_trials)) as bar:
            if workers == 1:
                _worker(str(config_path), str(folder), n_trials, seeds[0], verbosity,
                        bar.update, first)
            else:
                _run_workers(config_path, folder, n_trials, seeds, verbosity, first, storage,
                             bar)
        return optuna.load_study(study_name=STUDY_NAME, storage=storage)


def _open_study(cfg: TuneConfig, folder: Path):
    """Create or resume the study of a run that holds `folder`'s lock, its config checked.

    **Returns:** its storage, the study and the run's number (None for a journal: the
    folder's lock makes its runs one at a time, so a trial left RUNNING is dead).
    """
    if cfg.storage is not None:
        shared = _shared.Shared(cfg.storage, cfg.grace_period)
        where = f"study.storage '{_shared.shown_url(cfg.storage)}'"
        study, run = shared.open(STUDY_NAME, _config_json(cfg), lambda stored: (
            _refuse_other_config(stored, cfg, where, "another database")))
        return shared.storage, study, run
    resumed = check_resume_config(folder, cfg)
    if not resumed:
        write_atomic(folder / "tune_config.json", json.dumps(_config_json(cfg), indent=1))
    _repair_journal(folder / "journal.log")
    storage = _storage(folder)
    study = optuna.create_study(study_name=STUDY_NAME, storage=storage,
                                direction="maximize", load_if_exists=True)
    _mark_interrupted(storage, study)
    return storage, study, None


def _run_workers(config_path, folder: Path, n_trials: int, seeds: list[int], verbosity: int,
                 first: int, storage, bar) -> None:
    """Spawn one worker per seed and wait for them; raise if one ended with an error."""
    from ._cache import active_cache_folder

    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker_process,
                         args=(os.getpid(), str(config_path), str(folder), n_trials, seed,
                               verbosity, None, first),
                         kwargs={"cache": active_cache_folder()})
             for seed in seeds]
    for p in procs:
        p.start()
    try:
        while any(p.is_alive() for p in procs):
            procs[0].join(timeout=2.0)  # the journal tells how far the workers are
            bar.update(min(n_trials, _finished(optuna.load_study(study_name=STUDY_NAME,
                                                                 storage=storage))))
        for p in procs:
            p.join()
    except BaseException:
        for p in procs:
            p.terminate()
        for p in procs:
            p.join()
        raise
    bad = [(w, p.exitcode) for w, p in enumerate(procs) if p.exitcode != 0]
    if bad:
        raise TuneWorkerFailure("; ".join(f"worker {w} ended with exit code {code}"
                                          for w, code in bad)
                                + " (its error is printed above); the finished trials are "
                                  "kept in the study, rerun to resume it")


def interrupted(trial) -> bool:
    """Whether `trial` is one a stopped worker left unfinished (FAIL "interrupted", or FAIL
    without a failure, as a database trial whose heartbeat stopped is marked)."""
    failure = trial.user_attrs.get("failure")
    return trial.state == _STATE.FAIL and (failure is None
                                           or str(failure).startswith("interrupted"))


def trial_rows(study) -> list[dict]:
    """One flat record per finished (COMPLETE or FAIL) trial, in trial order."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        if t.state not in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL):
            continue
        if interrupted(t):
            continue  # a trial a stopped run left unfinished: nothing was measured
        a = t.user_attrs
        p = a.get("params_full", {})
        rows.append({
            "trial": t.number, "state": t.state.name,
            "score": t.value if t.value is not None else float("nan"),
            "alpha": p.get("alpha"), "mu": p.get("mu"), "eps": p.get("eps"),
            "vt": p.get("vt"),  # the virtual-target values, None for a fixed-target base
            "fraction": a.get("fraction"), "ci_low": a.get("ci_low"), "ci_high": a.get("ci_high"),
            "ci_text": a.get("ci_text"), "peak_V": a.get("peak_V"),
            "max_abs_K": a.get("max_abs_K"), "certified": a.get("certified"),
            "margin": a.get("margin"), "failure": a.get("failure", ""),
            "f32_check": a.get("f32_check"),  # a float32 search's check (first trials)
        })
    return rows

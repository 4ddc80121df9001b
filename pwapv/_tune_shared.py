"""A `pwapv tune` study in a database (`[study] storage`), shared by runs on any host.

The journal's file locks have a database equivalent each here: the slot reservation and the
config fingerprint are taken under one lock of the whole study (`Shared.lock`: a PostgreSQL
advisory lock held by a transaction, or a file lock next to an SQLite file), the config a
study was started with is a study user attribute (`CONFIG_ATTR`), and a trial whose worker
died is found by its heartbeat (Optuna's, recorded every `interval` s while the trial runs)
instead of by the folder's run lock: no heartbeat for `[study] grace_period` s and it is
marked FAIL, its slot free again.
"""

from __future__ import annotations

import contextlib
import os
import threading
import warnings
import zlib
from pathlib import Path

import optuna

from ._tune_config import TuneConfigError


CONFIG_ATTR = "pwapv_tune_config"  # the config the study was started with (`_config_json`)
RUNS_ATTR = "pwapv_tune_runs"  # runs started so far (each run's workers get fresh seeds)
_LOCK_KEY = zlib.crc32(b"pwapv-tune slots")  # the advisory lock's key (per database)


def shown_url(url: str) -> str:
    """`url` with its password masked, for messages."""
    import sqlalchemy

    return sqlalchemy.engine.make_url(url).render_as_string(hide_password=True)


def driver_url(url: str) -> str:
    """`url` with its driver named: a bare postgresql:// gets psycopg (version 3, the
    `postgres` extra's), whichever default the installed SQLAlchemy has."""
    import sqlalchemy

    u = sqlalchemy.engine.make_url(url)
    if u.drivername == "postgresql":
        u = u.set(drivername="postgresql+psycopg")
    return u.render_as_string(hide_password=False)


def check_driver(url: str) -> None:
    """Refuse a PostgreSQL URL whose driver is not installed, in one line."""
    import sqlalchemy

    u = sqlalchemy.engine.make_url(driver_url(url))
    if u.get_backend_name() != "postgresql":
        return
    module = u.get_driver_name()  # psycopg or psycopg2 (STORAGE_DRIVERS), a module each
    try:
        __import__(module)
    except ImportError:
        raise TuneConfigError(f"tune config key 'study.storage' = '{shown_url(url)}': needs "
                              f"the PostgreSQL driver {module}, which is not installed "
                              f"(pip install 'pwapv-jax[postgres]' for psycopg)") from None


def heartbeat_interval(grace_period: int) -> int:
    """Seconds between a running trial's heartbeats: a quarter of the grace period."""
    return max(1, grace_period // 4)


def database_storage(url: str, grace_period: int = 60) -> optuna.storages.RDBStorage:
    """Optuna's storage of the database at `url`, with heartbeats (`grace_period` in s)."""
    engine_kwargs = {"pool_pre_ping": True}
    if url.startswith("sqlite"):  # several processes write one file: wait for its lock
        engine_kwargs["connect_args"] = {"timeout": 60}
    with _quiet():  # heartbeats are experimental in Optuna
        return optuna.storages.RDBStorage(driver_url(url), engine_kwargs=engine_kwargs,
                                          heartbeat_interval=heartbeat_interval(grace_period),
                                          grace_period=grace_period)


class Shared:
    """The study of `[study] storage` = `url`: its storage and its study-wide lock."""

    def __init__(self, url: str, grace_period: int = 60):
        self.url = url
        self.grace_period = grace_period
        self.interval = heartbeat_interval(grace_period)
        self.storage = database_storage(url, grace_period)

    @contextlib.contextmanager
    def lock(self):
        """Hold the study's lock, across hosts: on PostgreSQL an advisory lock of a
        transaction (the server drops it with a dead holder's connection), on SQLite (one
        host) a file lock next to the database file (the kernel drops it with its holder)."""
        with _quiet(), self._held():
            yield

    @contextlib.contextmanager
    def _held(self):
        import sqlalchemy

        u = sqlalchemy.engine.make_url(driver_url(self.url))
        if u.get_backend_name() == "sqlite":
            import fcntl

            path = Path(u.database)
            fd = os.open(path.with_name(path.name + ".slots.flock"), os.O_RDWR | os.O_CREAT,
                         0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                yield
            finally:
                os.close(fd)
            return
        with self.storage.engine.begin() as conn:  # released when the transaction ends
            conn.execute(sqlalchemy.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _LOCK_KEY})
            yield

    def open(self, study_name: str, config: dict, compare) -> tuple[optuna.Study, int]:
        """Create or load the study; store `config` as its config, or check it against the
        stored one (`compare(stored)` raises on a difference); count this run.

        **Returns:** the study and this run's number (0 for the first run of the study).
        """
        study = optuna.create_study(study_name=study_name, storage=self.storage,
                                    direction="maximize", load_if_exists=True)
        with self.lock():  # two hosts starting at once: one stores, the other compares
            attrs = study.user_attrs
            if CONFIG_ATTR in attrs:
                compare(attrs[CONFIG_ATTR])
            else:
                study.set_user_attr(CONFIG_ATTR, config)
            run = int(attrs.get(RUNS_ATTR, 0))
            study.set_user_attr(RUNS_ATTR, run + 1)
            optuna.storages.fail_stale_trials(study)
        return study, run

    def others_running(self, study) -> bool:
        """Whether trials of other workers run (wait for them, or for their heartbeat to
        stop): after `interval` s, so a polling worker does not load the database."""
        running = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,))
        if running:
            threading.Event().wait(self.interval)
        return bool(running)


@contextlib.contextmanager
def _quiet():
    """Without Optuna's notes on the heartbeat: `fail_stale_trials` is experimental, and
    `ask` warns that heartbeats are meant for `optimize` (here they are recorded by
    `heartbeat`)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
        warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed")
        yield


@contextlib.contextmanager
def heartbeat(storage, trial):
    """Record `trial`'s heartbeat every interval while the block runs (Optuna does this in
    `study.optimize`, not for ask-and-tell); no-op for a storage without heartbeats."""
    interval = getattr(storage, "get_heartbeat_interval", lambda: None)()
    if interval is None:
        yield
        return
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(interval):
            try:
                storage.record_heartbeat(trial._trial_id)
            except Exception:  # a lost connection: the next beat retries
                pass

    thread = threading.Thread(target=beat, name="pwapv-tune-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()

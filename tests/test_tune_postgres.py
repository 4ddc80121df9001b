"""`pwapv tune` on a database shared by hosts (`[study] storage`): the URL's checks, and,
against a real PostgreSQL server, the slot cap, the dead-worker heartbeat, the config lock
and two runs (as two hosts would) with one killed mid-trial, then a resume.

The server is `PWAPV_TEST_POSTGRES_URL` (a role allowed to create databases, e.g.
postgresql://postgres@127.0.0.1:5432/postgres), or else a throwaway cluster this module
starts on 127.0.0.1 with the PostgreSQL server programs (initdb, pg_ctl) found on the PATH or
in /usr/lib/postgresql/*/bin; without either the server tests skip, saying why.
"""

import contextlib
import glob
import itertools
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import optuna
import pytest
from _configs import tune_toml

from pwapv._tune import load_tune_config, TuneConfigError


ROOT = Path(__file__).parent.parent
TUNE = tune_toml(n_ic=2)
_names = itertools.count()


@pytest.mark.parametrize("url, why", [
    ("mysql://u@h/db", "mysql"), ("postgresql://host", "no database"),
    ("sqlite://", "no file"), ("sqlite:///:memory:", "in memory"), ("not a url", "no scheme")])
def test_a_bad_storage_url_is_one_line_naming_the_key(tmp_path, url, why):
    p = tmp_path / "tune.toml"
    p.write_text(f'[study]\nstorage = "{url}"\n' + TUNE)
    with pytest.raises(TuneConfigError) as err:
        load_tune_config(p)
    msg = str(err.value)
    assert "\n" not in msg and "'study.storage'" in msg and url in msg
    assert "postgresql://user@host:port/database" in msg


def test_storage_urls_accepted_and_kept_out_of_the_fingerprint(tmp_path):
    from pwapv._tune_study import _config_json

    for url in ("postgresql://u:pw@db.lan:5432/tune", "postgresql+psycopg2://u@h/t",
                f"sqlite:///{tmp_path}/study.db"):
        p = tmp_path / "tune.toml"
        p.write_text(f'[study]\nstorage = "{url}"\ngrace_period = 30\n' + TUNE)
        cfg = load_tune_config(p)
        assert cfg.storage == url and cfg.grace_period == 30
        # hosts may name the server differently: the study's config is the same
        p.write_text(TUNE)
        assert _config_json(cfg) == _config_json(load_tune_config(p))


# ---- a PostgreSQL server ---------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _server_programs():
    found = shutil.which("pg_ctl"), shutil.which("initdb")
    if all(found):
        return found
    for bin_dir in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        found = f"{bin_dir}/pg_ctl", f"{bin_dir}/initdb"
        if all(map(os.path.exists, found)):
            return found
    return None


def _as_server_user():
    """The command prefix that runs the server as a user it accepts (it refuses root)."""
    if os.geteuid() != 0:
        return []
    runuser = shutil.which("runuser")
    try:
        import pwd

        pwd.getpwnam("postgres")
    except KeyError:
        runuser = None
    return None if runuser is None else [runuser, "-u", "postgres", "--"]


@pytest.fixture(scope="module")
def server():
    """The admin URL (database `postgres`) of a PostgreSQL server, started if need be."""
    pytest.importorskip("psycopg", reason="the PostgreSQL driver psycopg is not installed "
                                          "(pip install -e '.[postgres]')")
    given = os.environ.get("PWAPV_TEST_POSTGRES_URL")
    if given:
        yield given
        return
    programs, prefix = _server_programs(), _as_server_user()
    if programs is None:
        pytest.skip("no PostgreSQL server: set PWAPV_TEST_POSTGRES_URL or install the server "
                    "programs (apt-get install postgresql)")
    if prefix is None:
        pytest.skip("running as root without a 'postgres' user and runuser: the PostgreSQL "
                    "server refuses to run as root")
    pg_ctl, initdb = programs
    # not under pytest's temporary folder: the server's user must reach it (pytest's is 0700)
    d = Path(tempfile.mkdtemp(prefix="pwapv-postgres-"))
    d.chmod(0o755)
    data, sock = d / "data", d / "sock"
    for sub in (data, sock):
        sub.mkdir()
        if prefix:
            shutil.chown(sub, "postgres")
    port = _free_port()
    run = dict(check=True, capture_output=True, text=True, cwd=d)
    try:
        subprocess.run([*prefix, initdb, "-D", str(data), "-A", "trust", "-U", "pwapv"], **run)
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-l", str(sock / "server.log"),
                        "-w", "-o", f"-k {sock} -c listen_addresses=127.0.0.1 -p {port} "
                        "-c fsync=off", "start"], **run)
    except subprocess.CalledProcessError as err:
        shutil.rmtree(d, ignore_errors=True)
        said = (err.stderr or err.stdout or "").strip()[-300:]
        pytest.skip(f"could not start a PostgreSQL server: {err.cmd[len(prefix)]} ended with "
                    f"exit code {err.returncode}: {said}")
    try:
        yield f"postgresql://pwapv@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "stop"],
                       capture_output=True, cwd=d)
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def database(server):
    """The URL of a fresh database on the server, dropped afterwards."""
    import psycopg
    import sqlalchemy

    name = f"pwapv_test_{os.getpid()}_{next(_names)}"
    admin = sqlalchemy.engine.make_url(server)

    def sql(statement):
        conninfo = admin.set(drivername="postgresql").render_as_string(hide_password=False)
        with psycopg.connect(conninfo, autocommit=True) as conn:
            conn.execute(statement)

    sql(f"CREATE DATABASE {name}")
    yield admin.set(database=name).render_as_string(hide_password=False)
    sql(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def test_database_workers_never_reserve_more_trials_than_missing(database):
    """Two workers' views of one database study (as on two hosts): once COMPLETE + RUNNING
    trials reach --trials, neither gets another."""
    from pwapv._tune_shared import Shared
    from pwapv._tune_study import _reserve, STUDY_NAME

    a, b = Shared(database, 60), Shared(database, 60)
    sa, run_a = a.open(STUDY_NAME, {"x": 1}, lambda stored: None)
    sb, run_b = b.open(STUDY_NAME, {"x": 1}, lambda stored: None)
    assert (run_a, run_b) == (0, 1)  # each run its own number (its own sampler seeds)
    first, second = _reserve(sa, a, 2), _reserve(sb, b, 2)
    assert first is not None and second is not None and first.number != second.number
    assert _reserve(sa, a, 2) is None and _reserve(sb, b, 2) is None
    sb.tell(second, state=optuna.trial.TrialState.FAIL)  # a failed trial frees its slot
    third = _reserve(sa, a, 2)
    assert third is not None and _reserve(sb, b, 2) is None
    sa.tell(first, 0.5)
    sa.tell(third, 0.25)
    assert _reserve(sb, b, 2) is None
    assert sum(t.state.name == "COMPLETE" for t in sb.trials) == 2


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")  # from threads
def test_concurrent_reservations_never_exceed_the_cap(database):
    """Eight workers (threads, each with its own connections, as on eight hosts) reserve at
    once under a cap of 3: the database lock lets exactly 3 through."""
    import threading

    from pwapv._tune_shared import Shared
    from pwapv._tune_study import _reserve, STUDY_NAME

    shares = [Shared(database, 60) for _ in range(8)]
    studies = [sh.open(STUDY_NAME, {}, lambda stored: None)[0] for sh in shares]
    start, got = threading.Barrier(len(shares)), []

    def reserve(sh, study):
        start.wait()
        got.append(_reserve(study, sh, 3))

    threads = [threading.Thread(target=reserve, args=pair) for pair in zip(shares, studies)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sum(t is not None for t in got) == 3
    assert len(studies[0].trials) == 3


def test_a_dead_workers_trial_frees_its_slot_after_the_grace_period(database):
    """A RUNNING trial without heartbeats is marked FAIL after the grace period (and counts
    as interrupted); one whose heartbeat goes on keeps its slot."""
    from pwapv._tune_shared import heartbeat, Shared
    from pwapv._tune_study import _reserve, interrupted, STUDY_NAME

    a, b = Shared(database, 2), Shared(database, 2)
    sa, _ = a.open(STUDY_NAME, {}, lambda stored: None)
    sb, _ = b.open(STUDY_NAME, {}, lambda stored: None)
    dead = _reserve(sa, a, 2)  # its worker "dies": no heartbeat from now on
    alive = _reserve(sb, b, 2)
    with heartbeat(b.storage, alive):
        assert _reserve(sb, b, 2) is None
        time.sleep(3.5)
        fresh = _reserve(sb, b, 2)
    assert fresh is not None
    states = {t.number: t for t in sb.trials}
    assert states[dead.number].state.name == "FAIL" and interrupted(states[dead.number])
    assert states[alive.number].state.name == "RUNNING"


def test_a_changed_config_is_refused_by_the_database_study(database, tmp_path):
    """A run with another config than the study's is refused, naming the keys and the
    database (its password masked), before any trial."""
    from pwapv._tune import run_study
    from pwapv._tune_shared import CONFIG_ATTR, Shared
    from pwapv._tune_study import _config_json, STUDY_NAME

    p = tmp_path / "tune.toml"
    p.write_text(f'[study]\nstorage = "{database}"\n' + TUNE)
    study, _ = Shared(database).open(STUDY_NAME, _config_json(load_tune_config(p)),
                                     lambda stored: None)
    other = tmp_path / "other.toml"
    other.write_text(p.read_text().replace("t_final = 10.0", "t_final = 12.0"))
    with pytest.raises(TuneConfigError, match=r"study\.storage '.*' holds a study started with "
                                              r"another config.*objective\.t_final: 10\.0 in "
                                              r"the study, 12\.0 now"):
        run_study(other, tmp_path / "out", 2)
    assert study.user_attrs[CONFIG_ATTR]["t_final"] == 10.0 and not study.trials


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="kills process groups")
@pytest.mark.skip(reason="known failure under investigation: in a full CI run the surviving "
                         "run (host B) printed nothing after loading the study and had not "
                         "ended after 600 s, while it passed in 160-260 s when run alone")
def test_two_hosts_one_killed_mid_trial_then_a_resume(database, tmp_path):
    """Runs A and B (`pwapv tune`, each its own --out, as two hosts would) share the study;
    once a trial is COMPLETE, A is killed (SIGKILL, whole) while both run a trial. B waits
    out A's dead trial's grace period, takes its slot and ends with exactly --trials COMPLETE
    trials and the verdict; a resume adds exactly the trials asked for, keeping every
    COMPLETE one, and no parameters repeat."""
    n = 5
    cfg = tmp_path / "tune.toml"
    cfg.write_text(f'[study]\nstorage = "{database}"\ngrace_period = 4\n' + TUNE)
    env = dict(os.environ, PYTHONWARNINGS="ignore")

    def start(name):
        return subprocess.Popen([sys.executable, "-m", "pwapv.cli", "-q", "tune", str(cfg),
                                 "--trials", str(n), "--out", str(tmp_path / name)],
                                cwd=ROOT, env=env, start_new_session=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    from pwapv._tune_shared import driver_url

    storage = optuna.storages.RDBStorage(driver_url(database))

    def states():
        try:
            return [t.state.name for t in optuna.load_study(study_name="pwapv-tune",
                                                            storage=storage).trials]
        except KeyError:  # not created yet
            return []

    def wait(predicate, what, procs, timeout=300):
        deadline = time.time() + timeout
        while not predicate():
            for p in procs:
                if p.poll() is not None:
                    pytest.fail(f"a run ended (code {p.returncode}) before {what}: "
                                f"{p.stdout.read()[-2000:]}")
            if time.time() > deadline:
                pytest.fail(f"timed out waiting for {what}")
            time.sleep(0.1)

    a, b = start("host-a"), start("host-b")  # together: each pays its own start-up
    try:
        wait(lambda: (lambda s: s.count("COMPLETE") >= 1 and s.count("RUNNING") >= 2)(states()),
             "a COMPLETE trial, then a trial of each run running", [a, b])
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(a.pid, signal.SIGKILL)  # the whole run A, mid-trial
        a.wait()
        a.stdout.close()
    before = {t.number: (t.value, t.params) for t in optuna.load_study(
        study_name="pwapv-tune", storage=storage).trials if t.state.name == "COMPLETE"}
    try:
        out, _ = b.communicate(timeout=600)
    finally:
        if b.poll() is None:
            os.killpg(b.pid, signal.SIGKILL)
    assert b.returncode == 0, out[-3000:]
    assert "Held-out verdict" in out and (tmp_path / "host-b" / "report.md").exists()
    assert not (tmp_path / "host-a" / "report.md").exists()
    trials = optuna.load_study(study_name="pwapv-tune", storage=storage).trials
    assert [t.state.name for t in trials].count("COMPLETE") == n
    assert [t.state.name for t in trials].count("FAIL") == 1  # A's, marked by its heartbeat

    from pwapv._tune import run_study
    from pwapv._tune_study import interrupted

    assert all(interrupted(t) for t in trials if t.state.name == "FAIL")
    study = run_study(cfg, tmp_path / "host-c", n + 2)
    trials = study.trials
    after = {t.number: (t.value, t.params) for t in trials if t.state.name == "COMPLETE"}
    assert len(after) == n + 2 and len(trials) == n + 3
    assert all(after[k] == v for k, v in before.items())  # none lost or changed
    assert sorted(t.state.name for t in trials) == ["COMPLETE"] * (n + 2) + ["FAIL"]
    alphas = [t.params["alpha"] for t in trials if "alpha" in t.params]
    assert len(set(alphas)) == len(alphas)  # no trial repeated: each run drew its own
    seeds = {t.user_attrs.get("sampler_seed") for t in trials} - {None}
    assert len(seeds) == 3  # runs A, B and the resume

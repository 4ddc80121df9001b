"""Kills and concurrent runs: a sweep killed (SIGKILL) at any moment, file creation included,
and a tune study killed parent-only and whole, then resumed; and two runs on one output.

A sweep resumed after a kill must give the file of an uninterrupted run (the same bytes in
every variable and attribute, the provenance attributes `date_created` and `history` aside); a
resumed study keeps every finished trial, counts only COMPLETE ones, and leaves no worker
process behind. Each subprocess pays the JAX import, so there are few, on tiny problems.
"""

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import optuna
import pytest
import xarray as xr
from _configs import sweep_toml, tune_toml
from _sweepfiles import assert_same_sweep_file

import pwapv
from pwapv.cli import main
from pwapv_contract._lock import hold_output, lock_path, OutputInUse, temp_path


# Slow as a whole: subprocesses killed and resumed, each paying the JAX import.
pytestmark = pytest.mark.slow


DATA = Path(__file__).parent / "data"
CONTROLLER = DATA / "jax_demo_controller.json"
ROOT = Path(__file__).parent.parent

SWEEP = sweep_toml(chunk_size=3, seed=5, counts=(3, 2, 2))


@pytest.fixture(scope="module")
def sweep_setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("kill")
    cfg_path = d / "sweep.toml"
    cfg_path.write_text(SWEEP)
    cfg = pwapv.load_sweep_config(cfg_path)
    art = pwapv.load_artifact(CONTROLLER)
    sha = pwapv.artifact_hash(CONTROLLER)
    reference = pwapv.sweep(cfg, art, sha, d / "reference.nc", progress=False)
    return d, cfg_path, reference


def _wait_for(predicate, timeout, proc=None, what=""):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the run ended (code {proc.returncode}) before {what}")
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}")


def _kill(proc):
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def test_sweep_killed_at_creation_and_at_a_random_moment_resumes_identically(sweep_setup,
                                                                             capsys):
    """Kill 1 at the end of file creation (whole temporary file, not renamed yet): no
    --out file exists, and --resume starts afresh with a note. Kill 2 at a random moment
    after the file appears: the flags never claim unwritten data, and --resume finishes a
    file byte-identical to an uninterrupted run."""
    d, cfg_path, reference = sweep_setup
    out = d / "killed.nc"
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    # the sweep stops where its file is created, whole but not renamed yet (`on_stage`)
    script = textwrap.dedent(f"""
        import sys, time, jax
        jax.config.update("jax_enable_x64", True)
        import pwapv
        def pause(stage):
            if stage == "created":
                print("paused", stage, file=sys.stderr, flush=True)
                time.sleep(3600)
        pwapv.sweep(pwapv.load_sweep_config({str(cfg_path)!r}),
                    pwapv.load_artifact({str(CONTROLLER)!r}),
                    pwapv.artifact_hash({str(CONTROLLER)!r}), {str(out)!r}, progress=False,
                    on_stage=pause)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        line = ""
        while "paused created" not in line:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                pytest.fail(f"the sweep ended (code {proc.returncode}) before creating its "
                            f"file")
    finally:
        _kill(proc)
        proc.stderr.close()
    assert not out.exists() and temp_path(out).exists()
    assert not lock_path(out).exists() or not _lock_held(out)  # the kernel dropped the lock
    # a plain run refuses nothing here: only a temporary file is left
    # (resumed instead, in a second process killed at a random moment)
    # Resumed in a process that is slowed to 0.25 s per chunk after its first chunk and
    # killed at a random moment in the chunk phase (a seeded draw, reported on failure).
    delay = random.Random(12).uniform(0.0, 1.5)
    script = textwrap.dedent(f"""
        import sys, time, jax
        jax.config.update("jax_enable_x64", True)
        import pwapv
        def slow(j):
            print("chunk", j, file=sys.stderr, flush=True)
            time.sleep(0.25)
        pwapv.sweep(pwapv.load_sweep_config({str(cfg_path)!r}),
                    pwapv.load_artifact({str(CONTROLLER)!r}),
                    pwapv.artifact_hash({str(CONTROLLER)!r}), {str(out)!r}, resume=True,
                    progress=False, on_chunk=slow,
                    on_note=lambda text: print(text, file=sys.stderr, flush=True))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    with proc.stderr:
        err = ""
        try:
            while "chunk 0" not in err:
                line = proc.stderr.readline()
                if not line and proc.poll() is not None:
                    pytest.fail(f"the resumed sweep ended (code {proc.returncode}): {err}")
                err += line
            time.sleep(delay)
        finally:
            _kill(proc)
    assert proc.returncode == -signal.SIGKILL, f"not killed mid-run (delay {delay:.3f} s)"
    assert "starting afresh" in err
    assert not temp_path(out).exists()
    with xr.open_dataset(out, engine="h5netcdf") as part:
        done = part["chunk_done"].values.astype(bool)
        finished = part["finished"].values.ravel()
        switches = part["switches"].values.ravel()  # NaN where not computed
    assert 0 < done.sum() < done.size  # killed between the first and the last chunk
    # a flag never claims a pair that is not written: chunk done => its pairs finished =>
    # their values written (the kill may fall between the data and the flags)
    for j, flag in enumerate(done):
        if flag:
            assert finished[3 * j:3 * j + 3].all(), j
    assert not any(map(_isnan, switches[finished]))
    assert main(["-q", "sweep", str(cfg_path), "--controller", str(CONTROLLER), "--out",
                 str(out), "--resume"]) == 0
    assert_same_sweep_file(out, reference)
    capsys.readouterr()


def _isnan(x):
    return x != x


def _lock_held(path):
    try:
        with hold_output(path):
            return False
    except OutputInUse:
        return True


def test_resume_of_a_headerless_file_or_a_leftover_starts_afresh(sweep_setup, capsys):
    """What an older in-place creation left when killed (an unreadable start of a file), and
    a truncated temporary file: --resume starts afresh with a note, a fresh run over the
    temporary file is allowed, and both finish as an uninterrupted run's file."""
    d, cfg_path, reference = sweep_setup
    args = ["-q", "sweep", str(cfg_path), "--controller", str(CONTROLLER), "--out"]
    headerless = d / "headerless.nc"
    headerless.write_bytes(reference.read_bytes()[:700])  # the HDF5 superblock, no more
    assert main([*args, str(headerless), "--resume"]) == 0
    assert "never got its header" in capsys.readouterr().err
    assert_same_sweep_file(headerless, reference)
    for resume in (True, False):
        out = d / f"leftover-{resume}.nc"
        temp_path(out).write_bytes(reference.read_bytes()[:2000])
        assert main([*args, str(out), *(["--resume"] if resume else [])]) == 0
        err = capsys.readouterr().err
        assert ("starting afresh" if resume else "removed") in err
        assert_same_sweep_file(out, reference)
        assert not temp_path(out).exists()
    # a file that opens but is no sweep file is never replaced
    other = d / "other.nc"
    xr.Dataset({"x": ("i", [1.0, 2.0])}).to_netcdf(other, engine="h5netcdf")
    before = other.read_bytes()
    assert main([*args, str(other), "--resume"]) == 2
    assert "is not a pwapv sweep file" in capsys.readouterr().err
    assert other.read_bytes() == before


@pytest.fixture()
def holder(tmp_path):
    """Another process holding the lock of a path (as a concurrent run does)."""
    procs = []

    def hold(path):
        script = ("import sys; from pwapv_contract._lock import hold_output\n"
                  "with hold_output(sys.argv[1]):\n"
                  "    print('held', flush=True); sys.stdin.read()\n")
        p = subprocess.Popen([sys.executable, "-c", script, str(path)], cwd=ROOT,
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "held"
        procs.append(p)
        return p

    yield hold
    for p in procs:
        p.stdin.close()
        p.wait(timeout=30)
        p.stdout.close()


def test_two_runs_cannot_share_an_output(tmp_path, holder, capsys):
    """A second sweep, synthesize, tune, simulate or reproduce on an output another run holds:
    one line "in use by another run", exit 2, nothing written; after the holder ends, the
    lock is free."""
    cfg_path = tmp_path / "sweep.toml"
    cfg_path.write_text(SWEEP)
    out = tmp_path / "busy.nc"
    p = holder(out)
    assert main(["-q", "sweep", str(cfg_path), "--controller", str(CONTROLLER), "--out",
                 str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--out '{out}' is in use by another run" in err and err.count("\n") == 1
    assert "Traceback" not in err and not out.exists() and not temp_path(out).exists()
    art = tmp_path / "c.json"
    holder(art)
    assert main(["synthesize", "--preset", "thesis", "--out", str(art)]) == 2
    assert f"--out '{art}' is in use by another run" in capsys.readouterr().err
    assert not art.exists()
    study = tmp_path / "study"
    study.mkdir()
    holder(study)
    tune_cfg = tmp_path / "tune.toml"
    tune_cfg.write_text("[objective]\nn_ic = 2\nn_profiles = 1\n")
    assert main(["tune", str(tune_cfg), "--trials", "1", "--out", str(study)]) == 2
    assert f"--out '{study}' is in use by another run" in capsys.readouterr().err
    assert list(study.iterdir()) == [study / ".lock"]
    npz, profile = tmp_path / "run.npz", tmp_path / "profile.json"
    profile.write_text('{"t": [0.0, 10.0], "c": [0.0, 0.0]}')
    holder(npz)
    assert main(["simulate", "--controller", str(CONTROLLER), "--profile", str(profile),
                 "--x0", "0.5,0,0", "--out", str(npz)]) == 2
    assert f"--out '{npz}' is in use by another run" in capsys.readouterr().err
    assert not npz.exists()
    rep = tmp_path / "rep"
    rep.mkdir()
    holder(rep)
    assert main(["reproduce", "--force", "--out", str(rep)]) == 2  # (non-empty: .lock)
    assert f"--out '{rep}' is in use by another run" in capsys.readouterr().err
    assert list(rep.iterdir()) == [rep / ".lock"]
    p.stdin.close()
    p.wait(timeout=30)
    assert not _lock_held(out) and not lock_path(out).exists()


# ---- tune --------------------------------------------------------------------------------
TUNE = tune_toml(n_ic=2)


def _study(folder):
    from pwapv._tune_study import _storage, STUDY_NAME

    return optuna.load_study(study_name=STUDY_NAME, storage=_storage(folder))


def _complete(folder):
    try:
        return sum(t.state.name == "COMPLETE" for t in _study(folder).trials)
    except KeyError:  # the study is not created yet
        return 0


def _cmdline(pid):
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _session(sid):
    """The live pids of session `sid` (a run started with start_new_session)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[4]) == sid and fields[0] != "Z":
                out.append(int(entry))
    return out


def _children(pid):
    """The pids whose parent is `pid`, from the process table (/proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


def _alive(pid):
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_tune_killed_parent_only_and_whole_resumes_with_right_counts(tmp_path):
    """Run 1 (2 workers) loses its parent to SIGKILL after a trial is COMPLETE: both workers
    end within seconds, leaving no orphan. Run 2 (1 worker, its own session) is killed
    whole while a trial runs. The in-process resume then keeps every COMPLETE trial, marks
    the interrupted ones FAIL without counting them, finishes exactly --trials COMPLETE
    trials, and draws fresh parameters (each run's workers have their own sampler seeds)."""
    cfg_path = tmp_path / "tune.toml"
    cfg_path.write_text(TUNE)
    folder = tmp_path / "study"
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    cmd = [sys.executable, "-m", "pwapv.cli", "-q", "tune", str(cfg_path), "--trials", "20",
           "--out", str(folder)]
    proc = subprocess.Popen([*cmd, "--workers", "2"], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers = []
    try:
        def spawned():  # the workers (and multiprocessing's resource tracker)
            return [c for c in _children(proc.pid) if "multiprocessing" in _cmdline(c)]

        _wait_for(lambda: sum("spawn_main" in _cmdline(c) for c in spawned()) >= 2, 120,
                  proc, "two workers")
        workers = spawned()
        _wait_for(lambda: _complete(folder) >= 1, 180, proc, "a COMPLETE trial")
    finally:
        _kill(proc)  # the parent only
    _wait_for(lambda: not any(map(_alive, workers)), 15, what="the orphaned workers ending")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        before = len(_study(folder).trials)
        # killed while its first trial runs (the worker's start-up is most of a trial's cost)
        _wait_for(lambda: len(_study(folder).trials) > before, 180, proc, "a trial in run 2")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the whole run
        proc.wait()
    _wait_for(lambda: not _session(proc.pid), 15, what="the killed run's processes ending")
    kept = {t.number: (t.value, t.params) for t in _study(folder).trials
            if t.state.name == "COMPLETE"}
    n = len(kept) + 1
    from pwapv._tune import run_study

    study = run_study(cfg_path, folder, n)
    trials = study.trials
    after = {t.number: (t.value, t.params) for t in trials if t.state.name == "COMPLETE"}
    assert len(after) == n  # exactly --trials COMPLETE ones
    assert all(after[k] == v for k, v in kept.items())
    assert all(t.state.name in ("COMPLETE", "FAIL") for t in trials)
    for t in trials:
        if t.state.name == "FAIL":
            assert t.user_attrs["failure"].startswith("interrupted")
    # every worker of every run drew with its own seed: no parameters repeat
    # (a kill between a worker's ask and its seed record leaves one interrupted trial
    # without the attribute)
    seeds = {t.user_attrs["sampler_seed"] for t in trials if "sampler_seed" in t.user_attrs}
    assert len(seeds) >= 3
    alphas = [t.params["alpha"] for t in trials if "alpha" in t.params]
    assert len(set(alphas)) == len(alphas)
    assert not any(map(_alive, workers))  # still no orphan of run 1
    stored = (folder / "tune_config.json").read_text()
    # a resume with another config is refused, naming the keys, and changes nothing
    other = tmp_path / "other.toml"
    other.write_text(TUNE.replace("t_final = 10.0", "t_final = 12.0").replace("n_ic = 2\nn_p",
                                                                             "n_ic = 3\nn_p", 1))
    with pytest.raises(ValueError, match=r"objective\.n_ic: 2 in the study, 3 now; "
                                         r"objective\.t_final: 10\.0 in the study, 12\.0 now"):
        run_study(other, folder, n + 1)
    assert (folder / "tune_config.json").read_text() == stored
    assert json.loads(stored)["t_final"] == 10.0


def test_atomic_output_is_whole_or_absent(tmp_path):
    """A write that fails part-way leaves the old file and no temporary file; one that
    succeeds replaces the file at once."""
    from pwapv_contract._lock import atomic_output, write_atomic

    out = tmp_path / "a.json"
    out.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_output(out) as tmp:
            tmp.write_text("half")
            raise KeyboardInterrupt
    assert out.read_text() == "old" and not temp_path(out).exists()
    write_atomic(out, "new")
    assert out.read_text() == "new" and not temp_path(out).exists()
    # the lock is re-entrant in one process and released (its file removed) at the end
    with hold_output(out) as lock:
        with hold_output(out):
            assert lock.exists()
        assert lock.exists()
    assert not lock.exists() and not _lock_held(out)

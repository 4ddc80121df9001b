"""The command-line conventions (issue 9) and the error tiers (issue 10, item 9): version,
help, -q/-v, --force, --out checked before the work, --x0 parsing, exit codes, progress."""

import io
import json
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from _configs import sweep_toml

import pwapv
from pwapv import _console, _errors
from pwapv._outputs import check_output_file, check_output_folder
from pwapv.cli import build_parser, join_dash_values, main


DATA = Path(__file__).parent / "data"
CONTROLLER = str(DATA / "jax_demo_controller.json")  # hand-written gains, not certified

SMALL_SWEEP = sweep_toml(seed=None, window=None)


@pytest.fixture()
def profile(tmp_path):
    f = tmp_path / "profile.json"
    f.write_text(json.dumps({"t": [0.0, 5.0, 5.5, 20.0], "c": [0.0, 0.0, 1.0, 1.0]}))
    return str(f)


def simulate_args(profile, out, *extra, x0="0.5,0.1,-0.2"):
    """A fast simulate command line: kinematic, 1 s, RK4."""
    return ["simulate", "--controller", CONTROLLER, "--profile", profile, "--x0", x0,
            "--t-final", "1", "--integrator", "rk4", "--dt", "0.05", "--out", str(out), *extra]


@pytest.fixture()
def no_simulation(monkeypatch):
    """Replace the integrator by a recorder: a test can assert it was never reached."""
    import pwapv_jax

    calls = []

    def fake(*args, **kwargs):
        calls.append(args)
        raise AssertionError("the simulation must not start")

    monkeypatch.setattr(pwapv_jax, "simulate", fake)
    return calls


# ---- version and help -------------------------------------------------------------------
def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"pwapv {pwapv.__version__}"
    from pwapv_contract._version import __version__

    assert pwapv.__version__ == __version__


def test_help_shows_defaults_choices_and_exit_codes(capsys):
    assert main(["--help"]) == 0
    top = capsys.readouterr().out
    assert "exit codes: 0 ok; 1 solver failure" in top and "3 the artifact is" in top
    assert "-q, --quiet" in top and "-v, --verbose" in top
    assert main(["simulate", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--dt DT fixed step [s] (rk4, exp-motor, dopri8) (default: 0.01)" in text
    assert "{kinematic,dynamic,actuator}" in text and "(default: kinematic)" in text
    assert "(default: None)" not in text and "(default: False)" not in text


def test_synthesize_help_lists_the_presets_and_formulations(capsys):
    import synthesis
    from synthesis._config import PRESETS

    assert main(["synthesize", "--help"]) == 0
    # argparse breaks lines after hyphens: "thesis-\n robust"
    text = " ".join(capsys.readouterr().out.split()).replace("- ", "-")
    assert f"one of: {', '.join(PRESETS)} (default: thesis)" in text
    assert f"one of: {', '.join(synthesis.FORMULATIONS)}" in text


def test_simulate_choices_match_pwapv_jax():
    import pwapv_jax as pj

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["simulate"]
    choices = {a.dest: a.choices for a in sub._actions if a.choices}
    assert tuple(choices["level"]) == tuple(pj.LEVELS)
    assert tuple(choices["derivatives"]) == tuple(pj.DERIVATIVES)


def test_top_level_help_imports_neither_cvxpy_nor_jax():
    code = ("import sys; from pwapv.cli import main; main(['--help']); "
            "bad = [m for m in ('cvxpy', 'jax', 'synthesis') if m in sys.modules]; "
            "sys.exit(f'imported {bad}' if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr


# ---- --x0 and numeric options -----------------------------------------------------------
def test_negative_values_are_joined_to_their_option():
    parser = build_parser()
    assert join_dash_values(parser, ["simulate", "--x0", "-2,0.1,0.5", "--dt", "-1e-3"]) == [
        "simulate", "--x0=-2,0.1,0.5", "--dt=-1e-3"]
    # an option is not a value, and words after "--" are left alone
    assert join_dash_values(parser, ["simulate", "--x0", "-v"]) == ["simulate", "--x0", "-v"]
    assert join_dash_values(parser, ["--", "--x0", "-1"]) == ["--", "--x0", "-1"]


def test_negative_x0_simulates(tmp_path, profile):
    out = tmp_path / "neg.npz"
    assert main(simulate_args(profile, out, x0="-2,0.1,-0.5")) == 0
    np.testing.assert_allclose(np.load(out)["x"][0], [-2.0, 0.1, -0.5])
    out2 = tmp_path / "negpi.npz"
    assert main(simulate_args(profile, out2, x0="-pi/2,0,0")) == 0
    np.testing.assert_allclose(np.load(out2)["x"][0], [-np.pi / 2, 0, 0])


@pytest.mark.parametrize("x0, message", [
    ("pi/0,0,0", r"--x0: entry 1 \('pi/0'\) divides by zero"),
    ("1e300,0,0", r"--x0: entry 1 \(theta = 1e\+300\) is outside \|theta\| <= 10 pi = 31.42 rad"),
    ("0,-1001,0", r"--x0: entry 2 \(s1 = -1001\) is outside \|s1\| <= 1000 m"),
    ("0,0,2e3", r"entry 3 \(y1 = 2000\) is outside \|y1\| <= 1000 m"),
])
def test_bad_x0_is_one_line(tmp_path, profile, no_simulation, capsys, x0, message):
    assert main(simulate_args(profile, tmp_path / "t.npz", x0=x0)) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("pwapv simulate: error: ")
    import re

    assert re.search(message, err), err
    assert not no_simulation


def test_x0_bounds_are_inclusive():
    from pwapv._simulate import parse_x0

    np.testing.assert_allclose(parse_x0("-10pi,1000,-1000", ("theta", "s1", "y1")),
                               [-10 * np.pi, 1000, -1000])


@pytest.mark.parametrize("option, value, message", [
    ("--dt", "nan", "--dt: expected a positive, finite step [s], found nan"),
    ("--dt", "0", "--dt: expected a positive, finite step [s], found 0.0"),
    ("--dt-save", "0", "--dt-save: expected a positive, finite sampling interval [s], found 0"),
    ("--dt-save", "-0.1", "--dt-save: expected a positive, finite sampling interval"),
    ("--t-final", "inf", "--t-final: expected a positive, finite time [s], found inf"),
    ("--k-vel", "-1", "--k-vel: expected a positive, finite gain [1/s], found -1"),
    ("--saturation", "0", "--saturation: expected a positive, finite voltage [V], found 0"),
    ("--motor-law", "current-loop", "--motor-law current-loop: acts on the voltages: expected "
     "--level actuator, found 'kinematic'"),
])
def test_bad_numbers_are_clear_errors(tmp_path, profile, no_simulation, capsys, option, value,
                                      message):
    assert main(simulate_args(profile, tmp_path / "t.npz", option, value)) == 2
    assert message in capsys.readouterr().err
    assert not no_simulation


def test_too_many_samples_is_refused(tmp_path, profile, no_simulation, capsys):
    assert main(simulate_args(profile, tmp_path / "t.npz", "--t-final", "1e9")) == 2
    # 1e10 samples of 448 bytes: 4.48e12 bytes, above the default 8 GB
    assert "1e+10 output samples needs about 4.48e+03 GB of memory, above the limit of 8 GB " \
           "(--max-memory)" in capsys.readouterr().err


# ---- outputs: --force, and --out checked first ------------------------------------------
def test_simulate_refuses_to_overwrite_without_force(tmp_path, profile, capsys):
    out = tmp_path / "t.npz"
    assert main(simulate_args(profile, out, x0="0.5,0,0")) == 0
    before = out.read_bytes()
    assert main(simulate_args(profile, out, x0="-0.5,0,0")) == 2
    assert f"--out '{out}' exists; pass --force to overwrite it" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main(simulate_args(profile, out, "--force", x0="-0.5,0,0")) == 0
    assert np.load(out)["x"][0, 0] == pytest.approx(-0.5)
    assert f"wrote {out} (" in capsys.readouterr().out
    assert not list(tmp_path.glob(".*partial"))  # no temporary file left behind


@pytest.mark.parametrize("name, message", [
    ("adir", "expected a file name ending in '.npz'"),
    ("missing/t.npz", "folder '{d}/missing' does not exist"),
    ("sub.npz", "is a directory; expected a file name"),
    ("file/t.npz", "'{d}/file' is not a folder"),
])
def test_bad_simulate_out_fails_before_the_simulation(tmp_path, profile, no_simulation, capsys,
                                                      name, message):
    (tmp_path / "sub.npz").mkdir()
    (tmp_path / "file").write_text("")
    assert main(simulate_args(profile, tmp_path / name)) == 2
    assert message.format(d=tmp_path) in capsys.readouterr().err
    assert not no_simulation


def test_simulate_prints_the_path_it_wrote(tmp_path, profile, capsys):
    out = tmp_path / "real.npz"
    assert main(simulate_args(profile, out, "-q")) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines == [lines[0]] and lines[0].startswith(f"pwapv simulate: wrote {out} (")
    assert out.is_file()


@pytest.fixture()
def fake_synthesis(monkeypatch):
    """Synthesis replaced by a recorder that returns an artifact with a given certificate."""
    import pwapv._synthesize as cmd

    art = pwapv.load_artifact(CONTROLLER)
    state = {"calls": 0, "certificate": {"solved": True, "certified": False}}

    class FakeSynthesizer:
        def __init__(self, cfg):
            state["calls"] += 1

        def run(self):
            a = art.to_dict()  # the loaded Artifact is read-only
            a["certificate"].update(state["certificate"])
            return a

    monkeypatch.setattr(cmd.synthesis, "Synthesizer", FakeSynthesizer)
    monkeypatch.setattr(cmd, "summarize", lambda a: ["formulation", "solver", "outcome line"])
    return state


def test_synthesize_checks_out_before_solving(tmp_path, fake_synthesis, capsys):
    assert main(["synthesize", "--out", str(tmp_path / "no" / "c.json")]) == 2
    assert "folder" in capsys.readouterr().err and fake_synthesis["calls"] == 0
    out = tmp_path / "c.json"
    out.write_text("old")
    assert main(["synthesize", "--out", str(out)]) == 2
    assert "exists; pass --force" in capsys.readouterr().err and fake_synthesis["calls"] == 0
    assert out.read_text() == "old"
    assert main(["synthesize", "--out", str(out), "--force"]) == 0
    assert fake_synthesis["calls"] == 1 and pwapv.load_artifact(out)
    assert main(["synthesize", "--preset", "nope", "--out", str(tmp_path / "d.json")]) == 2
    assert "preset 'nope' is unknown; allowed: thesis" in capsys.readouterr().err


def test_synthesize_exit_codes(tmp_path, fake_synthesis, capsys):
    out = str(tmp_path / "c.json")
    # solved but not certified: 0, or 3 under --require-certified (the artifact is written)
    assert main(["synthesize", "--out", out]) == 0
    assert main(["synthesize", "--out", out, "--force", "--require-certified"]) == 3
    err = capsys.readouterr().err
    assert "is not certified" in err and "--require-certified" in err
    assert Path(out).is_file()
    # not solved (infeasible, solver failure): 1, with or without the flag
    fake_synthesis["certificate"] = {"solved": False, "certified": False}
    assert main(["synthesize", "--out", out, "--force"]) == 1
    assert main(["synthesize", "--out", out, "--force", "--require-certified"]) == 1


def test_synthesize_quiet_prints_one_line(tmp_path, fake_synthesis, capsys):
    assert main(["-q", "synthesize", "--out", str(tmp_path / "c.json")]) == 0
    out, err = capsys.readouterr()
    assert out.strip().splitlines() == [f"outcome line; wrote {tmp_path / 'c.json'} in "
                                        + out.split(" in ")[-1].strip()]
    assert err == ""  # no stage lines under -q
    assert main(["synthesize", "--out", str(tmp_path / "d.json")]) == 0
    assert "pwapv synthesize: [2/3] solving problem 5.1" in capsys.readouterr().err


def test_reproduce_refuses_a_non_empty_folder(tmp_path, monkeypatch, capsys):
    calls = []
    fake = types.ModuleType("pwapv._reproduce")
    fake.run_reproduce = lambda args: calls.append(args) or 0
    monkeypatch.setitem(sys.modules, "pwapv._reproduce", fake)
    out = tmp_path / "rep"
    out.mkdir()
    (out / "report.md").write_text("old")
    assert main(["reproduce", "--out", str(out)]) == 2
    assert "exists and is not empty; pass --force" in capsys.readouterr().err and not calls
    assert main(["reproduce", "--out", str(out), "--force"]) == 0 and len(calls) == 1
    assert main(["reproduce", "--out", str(tmp_path / "new" / "rep")]) == 0 and len(calls) == 2


@pytest.fixture()
def sweep_setup(tmp_path, monkeypatch):
    from pwapv import _sweep_run

    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL_SWEEP)
    calls = []
    monkeypatch.setattr(_sweep_run, "sweep", lambda *a, **k: calls.append(a) or 1 / 0)
    return cfg, calls


@pytest.mark.parametrize("extra, message, code", [
    (["--resume", "--force"], "--force and --resume: choose one", 2),
    ([], "exists; pass --resume to continue it, --force to replace it", 2),
    (["--force", "--require-certified"], "not certified (certificate.certified = false), and "
                                         "--require-certified was given", 3),
])
def test_sweep_checks_before_running(tmp_path, sweep_setup, capsys, extra, message, code):
    cfg, calls = sweep_setup
    out = tmp_path / "res.nc"
    out.write_text("old results")
    assert main(["sweep", str(cfg), "--controller", CONTROLLER, "--out", str(out),
                 *extra]) == code
    assert message in capsys.readouterr().err
    assert not calls and out.read_text() == "old results"


def test_sweep_missing_config_is_an_input_error(tmp_path, sweep_setup, capsys):
    assert main(["sweep", str(tmp_path / "none.toml"), "--controller", CONTROLLER, "--out",
                 str(tmp_path / "r.nc")]) == 2
    assert "cannot read sweep config" in capsys.readouterr().err


def test_sweep_size_matches_the_problem(tmp_path):
    from pwapv._sweep import sweep_size
    from pwapv_jax import build_problem

    for old, new, n in [("", "", 36), ("count = 2", "count = 3", 54),
                        ("sampling = \"grid\"", "sampling = \"sobol\"\nn = 8", 16)]:
        text = SMALL_SWEEP.replace(old, new) if old else SMALL_SWEEP
        if "sobol" in text:
            text = text.replace("counts = { theta = 3, s1 = 2, y1 = 3 }", "")
        (tmp_path / "s.toml").write_text(text)
        cfg = pwapv.load_sweep_config(tmp_path / "s.toml")
        problem = build_problem(cfg, pwapv.load_artifact(CONTROLLER))
        assert sweep_size(cfg) == problem.profiles.size * len(problem.x0s) == n


def test_output_checks_directly(tmp_path):
    (tmp_path / "f.json").write_text("")
    assert check_output_file(tmp_path / "f.json", force=True) == tmp_path / "f.json"
    with pytest.raises(_errors.InputError, match="--model '.*x.json': folder"):
        check_output_file(tmp_path / "no" / "x.json", option="--model")
    assert check_output_folder(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    with pytest.raises(_errors.InputError, match="is a file; expected a folder"):
        check_output_folder(tmp_path / "f.json")


# ---- error tiers ------------------------------------------------------------------------
@pytest.fixture()
def failing_simulate(monkeypatch):
    """Make `pwapv simulate` raise a given exception from inside the command."""
    import pwapv._simulate as cmd

    def install(err):
        def helper():
            raise err

        def run(args):
            helper()  # raised one call deep, as a real bug would be

        monkeypatch.setattr(cmd, "run_simulate", run)

    return install


def test_a_bug_says_so_and_shows_its_traceback_under_v(tmp_path, profile, failing_simulate,
                                                       capsys):
    failing_simulate(KeyError("injected"))
    assert main(simulate_args(profile, tmp_path / "t.npz")) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert ("pwapv simulate: internal error (a bug in pwapv, not in your input): KeyError: "
            "'injected' (at test_cli.py:") in err and "rerun with -v for the traceback" in err
    assert main(["-v", *simulate_args(profile, tmp_path / "t.npz")]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "in helper" in err
    assert main([*simulate_args(profile, tmp_path / "t.npz"), "-v"]) == 1  # after the command
    assert "Traceback (most recent call last)" in capsys.readouterr().err


def test_a_bare_value_error_is_a_bug_not_bad_input(tmp_path, profile, failing_simulate,
                                                   capsys):
    failing_simulate(ValueError("shapes (3,) and (4,) not aligned"))
    assert main(simulate_args(profile, tmp_path / "t.npz")) == 1
    assert "internal error" in capsys.readouterr().err


@pytest.mark.parametrize("err, code, text", [
    (_errors.InputError("--x: expected 1, found 2"), 2, "pwapv simulate: error: --x: expected"),
    (pwapv.ArtifactError("c.json: bad key"), 2, "pwapv simulate: error: c.json: bad key"),
    (FileNotFoundError(2, "No such file or directory", "p.json"), 2,
     "pwapv simulate: error: 'p.json': No such file or directory"),
    (IsADirectoryError(21, "Is a directory", "d"), 2, "error: 'd': Is a directory"),
    (MemoryError(), 2, "pwapv simulate: error: out of memory; ask for less"),
    (_errors.SolverFailure("the integrator did not reach t = 1 s"), 1,
     "error: the integrator did not reach"),
    (_errors.NotCertified("c.json is not certified"), 3, "error: c.json is not certified"),
])
def test_error_tiers(tmp_path, profile, failing_simulate, capsys, err, code, text):
    failing_simulate(err)
    assert main(simulate_args(profile, tmp_path / "t.npz")) == code
    out = capsys.readouterr().err
    assert text in out and "Traceback" not in out and len(out.strip().splitlines()) == 1
    assert main(["-v", *simulate_args(profile, tmp_path / "t.npz")]) == code
    assert "Traceback (most recent call last)" in capsys.readouterr().err


def test_interrupt_is_130(tmp_path, profile, failing_simulate, capsys):
    failing_simulate(KeyboardInterrupt())
    assert main(simulate_args(profile, tmp_path / "t.npz")) == 130
    assert "pwapv simulate: interrupted" in capsys.readouterr().err


def test_usage_errors_return_2(capsys):
    assert main(["simulate", "--level", "space", "--controller", "c", "--profile", "p",
                 "--x0", "0,0,0", "--out", "o.npz"]) == 2
    assert "argument --level: invalid choice: 'space'" in capsys.readouterr().err
    assert main(["simulate", "--nope"]) == 2


def test_a_library_input_check_is_an_input_error(tmp_path, profile, no_simulation, capsys):
    # pwapv_jax raises a bare ValueError for an unsolved artifact's NaN gains; raised by the
    # reader itself, it is bad input (exit 2), not a bug
    art = json.loads(Path(CONTROLLER).read_text())
    art["decision"]["Q"]["c0"][0][0] = "nan"
    art["certificate"]["solved"] = False
    bad = tmp_path / "unsolved.json"
    bad.write_text(json.dumps(art))
    args = simulate_args(profile, tmp_path / "t.npz")
    args[args.index("--controller") + 1] = str(bad)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert (f"error: --controller '{bad}': artifact key 'decision.Q0': expected finite numbers"
            in err)
    assert not no_simulation


def test_every_layers_input_errors_share_one_base():
    import pwapv_contract
    import synthesis
    from pwapv import SweepInputError
    from pwapv._tune import TuneConfigError
    from pwapv_jax._paths import ProfileError

    for cls in (pwapv_contract.ArtifactError, synthesis.ConfigError, ProfileError,
                SweepInputError, TuneConfigError):
        assert issubclass(cls, pwapv_contract.InputError), cls
    # the tiers read the base, so a bare ValueError (a bug) is not mistaken for input
    assert _errors.is_input_error(ProfileError("x"))
    assert not _errors.is_input_error(ValueError("a bug"))


# ---- warnings, verbosity and progress ---------------------------------------------------
def test_warnings_are_one_clean_line(tmp_path, profile, capsys):
    assert main(simulate_args(profile, tmp_path / "t.npz", "--saturation", "5")) == 0
    lines = capsys.readouterr().err.strip().splitlines()
    assert ("pwapv simulate: warning: --saturation only acts at the actuator level; level "
            "'kinematic' ignores it") in lines
    assert not [ln for ln in lines if "UserWarning" in ln or "warnings.warn" in ln]


def test_quiet_hides_notes_but_not_warnings(tmp_path, profile, capsys):
    assert main(["-q", *simulate_args(profile, tmp_path / "t.npz", "--saturation", "5")]) == 0
    err = capsys.readouterr().err
    assert "note:" not in err and "warning: --saturation only acts" in err


def test_verbosity_on_args():
    parse = build_parser().parse_args
    base = ["simulate", "--controller", "c", "--profile", "p", "--x0", "0,0,0", "--out", "o"]
    assert parse(base).verbosity == _console.NORMAL
    assert parse(["-q", *base]).verbosity == _console.QUIET
    assert parse([*base, "-v"]).verbosity == _console.VERBOSE
    assert parse(["-v", *base]).verbosity == _console.VERBOSE
    with pytest.raises(SystemExit):
        parse([*base, "-q", "-v"])


def test_optuna_follows_the_verbosity():
    import logging

    assert _console.optuna_log_level(_console.QUIET) == logging.ERROR
    assert _console.optuna_log_level(_console.NORMAL) == logging.WARNING
    assert _console.optuna_log_level(_console.VERBOSE) == logging.INFO


def test_progress_plain_lines_every_few_percent():
    stream = io.StringIO()
    with _console.Progress("sweep", "sweep", 100, unit="pairs", every=25, stream=stream) as bar:
        for _ in range(10):
            bar.advance(10)
    lines = stream.getvalue().splitlines()
    assert [ln.split(" (")[0] for ln in lines] == [f"pwapv sweep: sweep {p} %"
                                                   for p in (30, 50, 80, 100)]
    assert "(100/100 pairs, " in lines[-1]


def test_progress_status_says_what_it_waits_on():
    stream = io.StringIO()
    with _console.Progress("sweep", "sweep", 4, unit="pairs", every=50, stream=stream) as bar:
        bar.status("compiling, then the first chunk")
        bar.update(2)
    assert stream.getvalue().splitlines()[0] == "pwapv sweep: compiling, then the first chunk"
    rich = io.StringIO()
    with _console.Progress("sweep", "sweep", 4, stream=rich, terminal=True) as bar:
        bar.status("compiling")
        assert bar._bar.tasks[0].description == "sweep (compiling)"
        bar.update(2)  # the first result ends the wait
        assert bar._bar.tasks[0].description == "sweep"
        bar.stage("next")
        bar.status("compiling")
        assert bar._bar.tasks[0].description == "next (compiling)"
    quiet = io.StringIO()
    with _console.Progress("sweep", "sweep", 4, verbosity=_console.QUIET, stream=quiet) as bar:
        bar.status("compiling")
    assert quiet.getvalue() == ""


def test_progress_stages_quiet_and_terminal():
    stream = io.StringIO()
    with _console.Progress("synthesize", "synthesis", 2, stream=stream) as bar:
        bar.stage("fit")
        bar.stage("solve")
    assert stream.getvalue().splitlines() == ["pwapv synthesize: [1/2] fit",
                                              "pwapv synthesize: [2/2] solve"]
    quiet = io.StringIO()
    with _console.Progress("sweep", "sweep", 10, verbosity=_console.QUIET, stream=quiet) as bar:
        bar.advance(10)
    assert quiet.getvalue() == ""
    rich = io.StringIO()
    with _console.Progress("sweep", "sweep", 10, stream=rich, terminal=True) as bar:
        bar.update(10)
    assert "pwapv sweep: sweep" in rich.getvalue() and "10/10" in rich.getvalue()

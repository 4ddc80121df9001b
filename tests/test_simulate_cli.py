"""`pwapv simulate` end to end, and its error messages."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from pwapv._simulate import parse_x0
from pwapv.cli import main


# Slow as a whole: pwapv simulate end to end at every level.
pytestmark = pytest.mark.slow


DATA = Path(__file__).parent / "data"
CONTROLLER = str(DATA / "jax_demo_controller.json")


@pytest.fixture()
def profile(tmp_path):
    f = tmp_path / "profile.json"
    f.write_text(json.dumps({"t": [0.0, 5.0, 5.5, 20.0], "c": [0.0, 0.0, 1.0, 1.0]}))
    return str(f)


@pytest.mark.parametrize("level, n, inputs", [("kinematic", 3, ["r_des"]),
                                              ("actuator", 7, ["V_R", "V_L"])])
def test_simulate_writes_npz(tmp_path, profile, level, n, inputs, capsys):
    out = tmp_path / "traj.npz"
    rc = main(["simulate", "--controller", CONTROLLER, "--profile", profile, "--level", level,
               "--x0", "pi/2,0.1,-0.2", "--t-final", "10", "--integrator", "rk4", "--dt",
               "0.02", "--k-vel", "1", "--k-torque", "1", "--out", str(out)])
    assert rc == 0
    d = np.load(out)
    assert d["t"].shape == (101,) and d["t"][-1] == pytest.approx(10.0)
    assert d["x"].shape == (101, n)
    assert d["inputs"].shape == (101, len(inputs))
    assert list(d["input_names"]) == inputs
    assert list(d["state_names"])[-3:] == ["theta", "s1", "y1"]
    assert d["region"].dtype.kind == "i" and d["region"][0] == 3  # π/2 is in region 4
    np.testing.assert_allclose(d["x"][0, -3:], [math.pi / 2, 0.1, -0.2])
    if level == "actuator":
        # the dynamic and actuator states start at their desired values: u = u_des
        assert d["x"][0, 2] == pytest.approx(0.1)
    assert "wrote" in capsys.readouterr().out


def test_simulate_reports_saturation(tmp_path, profile, capsys):
    out = tmp_path / "traj.npz"
    rc = main(["simulate", "--controller", CONTROLLER, "--profile", profile, "--level",
               "actuator", "--x0", "pi/2,0,0", "--t-final", "2", "--integrator", "tsit5",
               "--saturation", "5", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "voltage saturation ±5 V: ACTIVE" in text
    d = np.load(out)
    assert d["saturated"].any() and np.abs(d["inputs"]).max() <= 5.0 + 1e-12


@pytest.mark.parametrize("text, message", [
    ("1,2", r"expected 3 values \"theta,s1,y1\" or 5 values \"u,r,theta,s1,y1\", found 2"),
    ("1,2,3,4", "found 4"),
    ("1,x,3", r"entry 2 \('x'\) is not a number"),
    ("1,,3", "entry 2"),
    ("nan,0,0", "must be finite"),
])
def test_bad_x0(text, message):
    with pytest.raises(ValueError, match=message):
        parse_x0(text, ("u", "r", "theta", "s1", "y1"))


def test_x0_accepts_pi():
    np.testing.assert_allclose(parse_x0("pi, -pi/2, 0.5pi", ("theta", "s1", "y1")),
                               [math.pi, -math.pi / 2, math.pi / 2])


def test_bad_x0_via_cli(tmp_path, profile, capsys):
    rc = main(["simulate", "--controller", CONTROLLER, "--profile", profile, "--level",
               "dynamic", "--x0", "0,0", "--out", str(tmp_path / "t.npz")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "pwapv simulate: error: --x0: expected 3 values" in err
    assert not (tmp_path / "t.npz").exists()


@pytest.mark.parametrize("obj, message", [
    ({"t": [0.0, 1.0, 0.5], "c": [0, 0, 0]}, "times must be strictly increasing"),
    ({"t": [0.0], "c": [0.0]}, "at least 2 points"),
    ({"t": [0.0, 1.0], "c": [0.0, float("nan")]}, "must be finite"),
])
def test_bad_profile_via_cli(tmp_path, obj, message, capsys):
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(obj))
    rc = main(["simulate", "--controller", CONTROLLER, "--profile", str(f), "--x0", "0,0,0",
               "--out", str(tmp_path / "t.npz")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "pwapv simulate: error: profile" in err and message in err


def test_profile_outside_design_warns(tmp_path, capsys):
    f = tmp_path / "wide.json"
    f.write_text(json.dumps({"t": [0.0, 0.1, 2.0], "c": [0.0, 1.5, 1.5]}))
    rc = main(["simulate", "--controller", CONTROLLER, "--profile", str(f), "--x0", "0,0,0",
               "--t-final", "1", "--integrator", "rk4", "--out", str(tmp_path / "t.npz")])
    assert rc == 0
    err = capsys.readouterr().err
    assert "outside the design range" in err and "above the design bound" in err


def test_saturation_with_coarse_rk4_warns_and_fails_cleanly(tmp_path, profile, capsys):
    # clipping un-cancels the motor pole −R_a/L_a = −1e4 1/s: RK4 at dt = 0.01 s blows up,
    # and the command says why instead of writing garbage
    rc = main(["simulate", "--controller", CONTROLLER, "--profile", profile, "--level",
               "actuator", "--x0", "pi/2,0,0", "--t-final", "2", "--integrator", "rk4",
               "--dt", "0.01", "--saturation", "5", "--out", str(tmp_path / "t.npz")])
    err = capsys.readouterr().err
    assert "RK4 needs dt <" in err
    # an integrator that fails is a solver failure (exit 1), not bad input (2)
    assert rc == 1 and "did not reach" in err
    assert not (tmp_path / "t.npz").exists()


def test_bad_gain_via_cli(tmp_path, profile, capsys):
    rc = main(["simulate", "--controller", CONTROLLER, "--profile", profile, "--level",
               "dynamic", "--x0", "0,0,0", "--k-vel", "-1", "--out", str(tmp_path / "t.npz")])
    assert rc == 2
    assert "--k-vel: expected a positive, finite gain [1/s], found -1" in capsys.readouterr().err


def test_exp_motor_runs_saturated_at_a_coarse_step(tmp_path, profile, capsys):
    # the case RK4 fails above: exp-motor integrates the uncancelled motor pole exactly
    out = tmp_path / "t.npz"
    rc = main(["simulate", "--controller", CONTROLLER, "--profile", profile, "--level",
               "actuator", "--x0", "pi/2,0,0", "--t-final", "2", "--integrator", "exp-motor",
               "--dt", "0.01", "--saturation", "5", "--dead-zone", "0.1", "--out", str(out)])
    text = capsys.readouterr()
    assert rc == 0, text.err
    assert "RK4 needs" not in text.err and "voltage saturation ±5 V: ACTIVE" in text.out
    d = np.load(out)
    assert str(d["integrator"]) == "exp-motor" and np.isfinite(d["x"]).all()
    assert np.abs(d["inputs"]).max() <= 5.0 + 1e-12


@pytest.mark.parametrize("extra, message", [
    (["--integrator", "exp-motor"], r"--integrator exp-motor: integrates the motor currents: "
                                    r"expected --level actuator, found 'dynamic'"),
    (["--dead-zone", "0.5"], r"--dead-zone: acts on the voltages: expected --level actuator"),
])
def test_motor_options_need_the_actuator_level(tmp_path, profile, capsys, extra, message):
    rc = main(["simulate", "--controller", CONTROLLER, "--profile", profile, "--level",
               "dynamic", "--x0", "0,0,0", *extra, "--out", str(tmp_path / "t.npz")])
    assert rc == 2
    assert re.search(message, capsys.readouterr().err)

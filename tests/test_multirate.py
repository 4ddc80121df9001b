"""Multi-rate digital control: the outer law held at f_c (optionally one sample late) over
the motor driver's current loop, against a separately written numpy/scipy loop.

The reference takes the outer law from `tests/_reference.py` (the thesis's (5.5), (5.17) in
numpy) and adds, written here from the motor equation L_a·di/dt = V − R_a·i − K_b·φ̇ (2.16)
and without any `pwapv_jax` code: a mismatched DC motor, a PI current loop on the held
torque command (Ṫ_des = 0 between instants), and the hold itself, computed at t_k from the
state at t_k and applied over [t_k, t_{k+1}), or with one sample of delay over
[t_{k+1}, t_{k+2}) (over [t_0, t_1) the command of t_0). scipy's Radau integrates each hold
interval (the motor's pole, about 10⁴ 1/s, stays).
"""

import re
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from _reference import NumpyLoop
from scipy.integrate import solve_ivp

import pwapv
import pwapv_jax as pj
from pwapv_jax import Perturbation


DATA = Path(__file__).parent / "data"
MISMATCH = {"R_a": 0.1, "K_m": -0.1, "L_a": 0.1}
GAIN = 1.0  # k_vel [1/s] of both implementations
C = 0.5  # constant curvature: the field is smooth inside each hold interval
X1_0 = np.array([0.3, 0.1, -0.1])
F_C = 20.0  # [Hz]
T_FINAL = 1.0


@pytest.fixture(scope="module")
def artifact():
    return pwapv.load_artifact(DATA / "jax_demo_controller.json")


@pytest.fixture(scope="module")
def loop(artifact):
    return pj.ClosedLoop.from_artifact(artifact, "actuator", "exact", k_vel=GAIN,
                                       k_torque=GAIN, motor_law="current-loop")


def _reference(artifact, gains, x0, delay: int, t_final=T_FINAL, f_c=F_C, v_max=np.inf,
               dead_zone=0.0, fixed_step=None):
    """The state at `t_final` of the reference: the held torque law over the current loop
    on the mismatched motor, one Radau solve per hold interval; the driver's voltage passes
    a dead-zone of width `dead_zone`, then a clip to ±`v_max` [V], and while a wheel's
    voltage is in the dead band or clipped its integral is held. `fixed_step` [s]: numpy's
    RK4 at that step instead of Radau (scipy's stiff solvers stall where the clip switches
    the integral's rate; RK4 needs step·(R_a + k_p)/L_a ≤ 2.78)."""
    ref = NumpyLoop(artifact, "exact", gain=GAIN)
    Km, Ra, La, Kb = ref.Km, ref.Ra, ref.La, ref.Kb  # design
    Km_t, Ra_t, La_t = (Km * (1 + MISMATCH["K_m"]), Ra * (1 + MISMATCH["R_a"]),
                        La * (1 + MISMATCH["L_a"]))
    kp, ki = gains

    def rhs(t, y, Td):
        T, x2, z = y[:2], y[2:7], y[7:]
        phi = np.array([x2[0] + ref.ch * x2[1], x2[0] - ref.ch * x2[1]]) / ref.rw
        i, i_des = T / Km_t, Td / Km  # the driver's sensor reads the true current
        V = Ra * i_des + Kb * phi + kp * (i_des - i) + ki * z
        past = np.where(np.abs(V) <= dead_zone, 0.0, V - np.sign(V) * dead_zone)
        held = (np.abs(V) < dead_zone) | (np.abs(past) > v_max)
        i_dot = (np.clip(past, -v_max, v_max) - Ra_t * i - Kb * phi) / La_t
        return np.concatenate([Km_t * i_dot, ref.body(T, x2, C),
                               np.where(held, 0.0, i_des - i)])

    n = int(round(t_final * f_c))
    x, pending = np.asarray(x0, float), None
    for k in range(n):
        new = ref.torques(x[2:7], C, 0.0)[0]  # the law at the instant's state
        applied = new if (not delay or pending is None) else pending
        pending = new
        if fixed_step is None:
            sol = solve_ivp(rhs, (k / f_c, (k + 1) / f_c), x, args=(applied,),
                            method="Radau", rtol=1e-10, atol=1e-13)
            assert sol.success, sol.message
            x = sol.y[:, -1]
        else:
            x = _rk4_interval(lambda y, Td=applied: rhs(0.0, y, Td), x, 1 / f_c, fixed_step)
    return x


def _rk4_interval(f, x, length, h):
    """Classical RK4 of ẋ = f(x) over `length` [s] in steps of about `h` [s] (plain numpy:
    the reference where the clip's switches make the stiff solvers stall)."""
    n = int(np.ceil(length / h - 1e-9))
    h = length / n
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + f(x + h * k3))
    return x


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0, 1])
def test_held_torques_over_current_loop_match_scipy(artifact, loop, delay):
    """RK4 at 0.2 ms (inside its stability for the pole (R_a + k_p)/L_a) and exp-motor at
    5 ms against the reference; the delay and the hold each move the state by far more than
    the tolerance, so the comparison sees them."""
    prof = pj.CurvatureProfile(jnp.array([0.0, T_FINAL]), jnp.array([C, C]))
    x0 = np.asarray(loop.initial_state(jnp.asarray(X1_0), prof))
    gains = np.asarray(loop.current_gains)
    x_ref = _reference(artifact, gains, x0, delay)
    scale = np.maximum(np.abs(x_ref), 1e-3)
    pert = Perturbation.make(**MISMATCH, control_rate=F_C, control_delay=delay)
    held = loop.perturbed(pert)
    for method, dt, tol in (("rk4", 2e-4, 1e-8), ("exp-motor", 5e-3, 1e-5)):
        tr = pj.simulate(held, prof, x0, T_FINAL, dt_save=0.5, method=method, dt=dt)
        err = np.abs(np.asarray(tr.x)[-1] - x_ref) / scale
        print(f"delay {delay} {method}: scaled error {err.max():.3g}")
        assert err.max() < tol, method
    other = _reference(artifact, gains, x0, 1 - delay)
    assert (np.abs(other - x_ref) / scale).max() > 100 * 1e-5
    continuous = pj.simulate(loop.perturbed(Perturbation.make(**MISMATCH)), prof, x0, T_FINAL,
                             dt_save=0.5, method="rk4", dt=2e-4)
    assert (np.abs(np.asarray(continuous.x)[-1] - x_ref) / scale).max() > 100 * 1e-5


@pytest.mark.slow
def test_clip_and_dead_zone_over_current_loop_match_scipy(artifact):
    """The held, delayed torques over the current loop with a dead-zone and a clip that
    both act (the clip over the first 0.2 s; the dead-zone offsets every voltage, which
    stays above its band: at the band's edge the loop slides, which the stiff reference
    cannot integrate): exp-motor at 5 ms, with the poles of the clipped
    and the free wheels, against the reference. A wheel that enters or leaves the clip or the
    band inside a step costs an error of the order of the (sub-)step: the tolerance is that
    order, and the clip moves the state by far more."""
    v_max, dz, t_final = 6.5, 0.3, 2.0
    loop = pj.ClosedLoop.from_artifact(artifact, "actuator", "exact", k_vel=GAIN,
                                       k_torque=GAIN, motor_law="current-loop", v_max=v_max,
                                       dead_zone=dz)
    prof = pj.CurvatureProfile(jnp.array([0.0, t_final]), jnp.array([C, C]))
    x0 = np.asarray(loop.initial_state(jnp.asarray(X1_0), prof))
    gains = np.asarray(loop.current_gains)
    x_ref = _reference(artifact, gains, x0, 1, t_final, v_max=v_max, dead_zone=dz,
                       fixed_step=2e-5)
    scale = np.maximum(np.abs(x_ref), 1e-3)
    held = loop.perturbed(Perturbation.make(**MISMATCH, control_rate=F_C, control_delay=1))
    tr = pj.simulate(held, prof, x0, t_final, dt_save=0.1, method="exp-motor", dt=5e-3)
    frozen = np.asarray(tr.saturated)  # clipped or in the dead band, at the samples
    assert frozen[:2].all() and not frozen[3:].any()
    err = np.abs(np.asarray(tr.x)[-1] - x_ref) / scale
    print(f"clip {v_max} V, dead zone {dz} V, exp-motor: scaled error {err.max():.3g}")
    assert err.max() < 1e-3
    free = _reference(artifact, gains, x0, 1, t_final, fixed_step=2e-5)
    assert (np.abs(free - x_ref) / scale).max() > 100 * 1e-3


@pytest.mark.slow
def test_evaluate_carries_the_delayed_hold(artifact, loop):
    """`evaluate` (the sweep's block path, the hold's buffer carried from block to block)
    equals `simulate` per pair with one sample of delay, at the thesis's voltage law and
    at the current loop. peak_V is a maximum over every step: under the thesis's law the
    held voltage, constant over each control period, so `simulate`'s outputs saved at every
    control instant give it; under the current loop the driver's voltage moves within the
    period, and those outputs bound it from below.
    Both by RK4 at a step within its stability for the current loop's pole: the hold is the
    same code under every method, and RK4's programs compile in a fraction of exp-motor's."""
    prof = pj.CurvatureProfile(jnp.array([0.0, T_FINAL]), jnp.array([C, C]))
    x0s = np.array([[0.3, 0.1, -0.1], [-0.2, 0.05, 0.1]])
    dt = 2.5e-4
    settings = pj.EvalSettings.make(T_FINAL, dt, 0.1, window=0.5, method="rk4")
    thesis = pj.ClosedLoop.from_artifact(artifact, "actuator", "exact", k_vel=GAIN,
                                         k_torque=GAIN)
    pert = Perturbation.make(**MISMATCH, control_rate=F_C, control_delay=1)
    for lp in (loop, thesis):
        m = pj.evaluate(lp.perturbed(pert), pj.stack_profiles([prof]), x0s, np.zeros(2, int),
                        settings, chunk_size=2)
        for b in range(2):
            tr = pj.simulate(lp.perturbed(pert), prof, x0s[b], T_FINAL, dt_save=1 / F_C,
                             method="rk4", dt=dt)
            x = np.asarray(tr.x)[-1]
            np.testing.assert_allclose([m["theta_final"][b], m["s1_final"][b],
                                        m["y1_final"][b]], x[4:7], atol=1e-12)
            peak = np.abs(np.asarray(tr.inputs)).max()
            if lp.motor_law == "thesis":
                np.testing.assert_allclose(m["peak_V"][b], peak, rtol=1e-12)
            else:
                assert m["peak_V"][b] >= peak * (1 - 1e-12)


def test_delay_needs_a_hold_and_is_zero_or_one():
    with pytest.raises(ValueError, match="control_delay: expected 0, or 1 with a control_rate"):
        Perturbation.make(control_delay=1)
    with pytest.raises(ValueError, match="control_delay: expected 0, or 1 with a control_rate"):
        Perturbation.make(control_rate=20.0, control_delay=2)
    cfg = {"simulation": {"level": "actuator"},
           "initial_conditions": {"theta": [0, 1], "s1": [0, 1], "y1": [0, 1],
                                  "counts": {"theta": 1, "s1": 1, "y1": 1}},
           "perturbation": {"control_delay": 1}}
    with pytest.raises(pwapv.SweepInputError, match=r"'perturbation.control_delay' = 1: "
                                                    r"needs perturbation.control_rate"):
        pwapv.SweepConfig.from_dict(cfg)
    cfg["perturbation"] = {"control_rate": 20.0, "control_delay": 2}
    with pytest.raises(pwapv.SweepInputError,
                       match=r"'perturbation.control_delay' = 2: must be 0 or 1"):
        pwapv.SweepConfig.from_dict(cfg)


@pytest.mark.parametrize("extra, message", [
    (["--control-delay", "1"], r"--control-delay 1: expected --control-rate"),
    (["--control-rate", "20"], r"--control-rate: holds the law over fixed steps: expected "
                               r"--integrator rk4, exp-motor or dopri8, found tsit5"),
    (["--control-rate", "30", "--integrator", "rk4"],
     r"--control-rate: expected a period 1/rate that is a multiple of --dt = 0.01 s and "
     r"divides --dt-save = 0.1 s, found 30 Hz"),
    (["--control-rate", "0", "--integrator", "rk4"], r"--control-rate: expected a rate in "
                                                     r"\(0, 1e6\] Hz, found 0"),
])
def test_simulate_refuses_bad_control_options(tmp_path, capsys, extra, message):
    from pwapv.cli import main

    prof = tmp_path / "p.json"
    prof.write_text('{"t": [0.0, 1.0], "c": [0.5, 0.5]}')
    rc = main(["simulate", "--controller", str(DATA / "jax_demo_controller.json"), "--profile",
               str(prof), "--x0", "0.3,0.1,-0.1", "--t-final", "1", *extra,
               "--out", str(tmp_path / "t.npz")])
    assert rc == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "t.npz").exists()


@pytest.mark.slow
def test_simulate_holds_the_law(artifact, tmp_path, capsys):
    """`pwapv simulate --control-rate 20 --control-delay 1` over the current loop writes the
    trajectory that `pj.simulate` gives for the same perturbed loop (checked against scipy
    above)."""
    from pwapv.cli import main

    prof = tmp_path / "p.json"
    prof.write_text('{"t": [0.0, 1.0], "c": [0.5, 0.5]}')
    out = tmp_path / "t.npz"
    rc = main(["simulate", "--controller", str(DATA / "jax_demo_controller.json"), "--profile",
               str(prof), "--level", "actuator", "--x0", "0.3,0.1,-0.1", "--t-final", "1",
               "--integrator", "exp-motor", "--dt", "0.005", "--motor-law", "current-loop",
               "--k-vel", "1", "--k-torque", "1", "--control-rate", "20",
               "--control-delay", "1", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    loop = pj.ClosedLoop.from_artifact(artifact, "actuator", "thesis", k_vel=GAIN,
                                       k_torque=GAIN, motor_law="current-loop")
    pc = pj.CurvatureProfile(jnp.array([0.0, 1.0]), jnp.array([C, C]))
    tr = pj.simulate(loop.perturbed(Perturbation.make(control_rate=F_C, control_delay=1)), pc,
                     X1_0, 1.0, dt_save=0.1, method="exp-motor", dt=5e-3)
    with np.load(out) as d:
        np.testing.assert_allclose(d["x"], np.asarray(tr.x), rtol=0, atol=1e-12)

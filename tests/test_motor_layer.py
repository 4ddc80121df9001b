"""The current-loop motor layer (`ClosedLoop.motor_law = "current-loop"`) against closed forms
and a separately written numpy/scipy closed loop under motor-parameter errors.

The reference loop takes the outer law from `tests/_reference.py` (the thesis's (5.5), (5.17)
in numpy, Ṫ_des by complex step) and adds its own PI current loop and mismatched DC motor,
written here from the motor equation L_a·di/dt = V − R_a·i − K_b·φ̇ (2.16), without any
`pwapv_jax` code; scipy's Radau integrates it (the motor's pole, about 10⁴ 1/s, stays).
"""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import NumpyLoop
from scipy.integrate import solve_ivp

import pwapv
import pwapv_jax as pj
from pwapv_jax import Perturbation
from pwapv_jax._closed_loop import backstep_voltages


# Slow as a whole: actuator-level loops with the current loop against scipy's Radau.
pytestmark = pytest.mark.slow


DATA = Path(__file__).parent / "data"
# The plant errors of the comparison: every motor parameter the layer feeds forward is off.
MISMATCH = {"R_a": 0.1, "K_m": -0.1, "L_a": 0.1}
GAIN = 1.0  # the backstepping gains k_vel = k_torque [1/s] of both implementations
PROF_T = np.array([0.0, 0.2, 0.5, 2.0])
PROF_C = np.array([0.0, 0.0, 0.6, 0.6])
X1_0 = np.array([0.3, 0.1, -0.1])  # inside the central region for the whole run


@pytest.fixture(scope="module")
def artifact():
    return pwapv.load_artifact(DATA / "jax_demo_controller.json")


@pytest.fixture(scope="module")
def loop(artifact):
    return pj.ClosedLoop.from_artifact(artifact, "actuator", "exact", k_vel=GAIN,
                                       k_torque=GAIN, motor_law="current-loop")


def _profile():
    return pj.CurvatureProfile(jnp.asarray(PROF_T), jnp.asarray(PROF_C))


def test_pi_current_error_follows_closed_form():
    """For a frozen reference (T_des, φ̇ constant) the current error e = i_des − i of the
    mismatched motor obeys L·ë + (R + k_p)·ė + k_i·e = 0 (true L, R), with
    L·ė(0) = w − (R + k_p)·e(0) − k_i·z(0), w = (R − R̂)·i_des + (K_b − K̂_b)·φ̇: the layer's
    voltages and the motor model integrated by scipy against that closed form, and the
    integral z against ∫e."""
    design = pj.Plant.thesis()
    true = Perturbation.make(**MISMATCH, K_b=0.3).true_plant(design)
    gains = pj.current_loop_gains(design)
    T_des, phi = jnp.array([0.3, -0.2]), jnp.array([2.0, 1.5])
    zero = jnp.zeros(2)

    @jax.jit
    def rhs(y):
        T, z = y[:2], y[2:]
        V, e = pj.current_loop_voltages(design, T / true.K_m, z, T_des, zero, phi, gains)
        return jnp.concatenate([pj.motor_torque_rates(true, T, V, phi), e])

    y0 = np.array([0.1, 0.05, 2e-4, -1e-4])  # T [N·m], z [A·s]
    ts = np.linspace(0.0, 0.05, 26)
    sol = solve_ivp(lambda t, y: np.asarray(rhs(jnp.asarray(y))), (0.0, ts[-1]), y0,
                    method="Radau", t_eval=ts, rtol=1e-12, atol=1e-15)
    assert sol.success
    K, R, L = float(true.K_m), float(true.R_a), float(true.L_a)
    kp, ki = float(gains[0]), float(gains[1])
    i_des = np.asarray(T_des) / float(design.K_m)
    w = (R - float(design.R_a)) * i_des + (float(true.K_b) - float(design.K_b)) * np.asarray(phi)
    e0 = i_des - y0[:2] / K
    de0 = (w - (R + kp) * e0 - ki * y0[2:]) / L
    s1, s2 = np.roots([L, R + kp, ki])  # real and distinct for these gains
    A = (de0 - s2 * e0) / (s1 - s2)
    B = e0 - A
    e_cf = A * np.exp(s1 * ts[:, None]) + B * np.exp(s2 * ts[:, None])
    z_cf = y0[2:] + A / s1 * (np.exp(s1 * ts[:, None]) - 1) + B / s2 * (np.exp(s2 * ts[:, None])
                                                                      - 1)
    e_num = i_des - sol.y[:2].T / K
    np.testing.assert_allclose(e_num, e_cf, rtol=0, atol=1e-9 * np.max(np.abs(e0)))
    np.testing.assert_allclose(sol.y[2:].T, z_cf, rtol=0, atol=1e-12)
    # the poles: −R/L − (fast) and about −k_i/(R + k_p) (the integral's); the error is gone
    # after 0.05 s (e^{−99·0.05} ≈ 0.007 of its slow part) and z holds the offset w/k_i
    assert min(abs(s1), abs(s2)) == pytest.approx(ki / (R + kp), rel=0.05)
    np.testing.assert_allclose(sol.y[2:, -1], w / ki, rtol=0.02)


def _reference_solution(artifact, gains, x0, ts):
    """The scipy solution of the reference loop with the current loop on the mismatched
    motor (`MISMATCH`), between the profile's knots."""
    ref = NumpyLoop(artifact, "exact", gain=GAIN)
    Km, Ra, La, Kb = ref.Km, ref.Ra, ref.La, ref.Kb  # design
    Km_t, Ra_t, La_t = (Km * (1 + MISMATCH["K_m"]), Ra * (1 + MISMATCH["R_a"]),
                        La * (1 + MISMATCH["L_a"]))
    kp, ki = gains

    def rhs(t, y):
        c = np.interp(t, PROF_T, PROF_C)
        j = min(max(np.searchsorted(PROF_T, t, side="right") - 1, 0), PROF_T.size - 2)
        cdot = (PROF_C[j + 1] - PROF_C[j]) / (PROF_T[j + 1] - PROF_T[j])
        T, x2, z = y[:2], y[2:7], y[7:]
        x2dot = ref.body(T, x2, c)
        h = 1e-30
        Td = ref.torques(x2, c, cdot)[0]
        Td_dot = np.imag(ref.torques(x2 + 1j * h * x2dot, c + 1j * h * cdot, cdot)[0]) / h
        phi = np.array([x2[0] + ref.ch * x2[1], x2[0] - ref.ch * x2[1]]) / ref.rw
        i, i_des = T / Km_t, Td / Km  # the sensor reads the true current
        V = Ra * i_des + Kb * phi + La * Td_dot / Km + kp * (i_des - i) + ki * z
        i_dot = (V - Ra_t * i - Kb * phi) / La_t
        return np.concatenate([Km_t * i_dot, x2dot, i_des - i])

    out, x = [], np.asarray(x0, float)
    bounds = np.concatenate([[ts[0]], PROF_T[(PROF_T > ts[0]) & (PROF_T < ts[-1])], [ts[-1]]])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        def f(t, y, a=a, b=b):
            return rhs(min(max(t, a), np.nextafter(b, a)), y)

        sol = solve_ivp(f, (a, b), x, method="Radau", rtol=1e-10, atol=1e-13,
                        dense_output=True)
        assert sol.success, sol.message
        last = b == bounds[-1]
        out.append(sol.sol(ts[(ts >= a) & ((ts < b) | last)]).T)
        x = sol.y[:, -1]
    return np.concatenate(out)


@pytest.mark.slow
def test_matches_scipy_reference_under_mismatch(artifact, loop):
    """R_a +10 %, K_m −10 %, L_a +10 %: the JAX loop with the current loop, by RK4 at a step
    within its stability for the pole (R_a + k_p)/L_a, exp-motor at 5 ms and diffrax's
    Tsit5, against the scipy reference. (dopri8 steps the same field by a tableau that
    tests/test_integrate.py checks against diffrax's; its actuator-level program took a
    minute to compile here.)"""
    prof, t_final = _profile(), 0.6
    lp = loop.perturbed(Perturbation.make(**MISMATCH))
    x0 = np.asarray(loop.initial_state(jnp.asarray(X1_0), prof))
    assert x0.shape == (9,) and lp.state_names[-2:] == ("ie_R", "ie_L")
    ts = np.linspace(0.0, t_final, 7)
    ref = _reference_solution(artifact, np.asarray(loop.current_gains), x0, ts)
    runs = {"rk4": (2e-4, 1e-8), "exp-motor": (5e-3, 1e-5)}
    for method, (dt, tol) in runs.items():
        tr = pj.simulate(lp, prof, x0, t_final, dt_save=0.1, method=method, dt=dt)
        assert set(np.asarray(tr.region).tolist()) == {int(tr.region[0])}
        np.testing.assert_allclose(np.asarray(tr.x), ref, rtol=0, atol=tol, err_msg=method)
    tr = pj.solve_reference(lp, prof, jnp.asarray(x0), jnp.asarray(ts), rtol=1e-10,
                            atol=1e-13)
    assert bool(tr.success)
    np.testing.assert_allclose(np.asarray(tr.x), ref, rtol=0, atol=1e-8, err_msg="tsit5")


def test_reduces_to_the_dynamic_level_with_exact_parameters(artifact, loop):
    """On the design motor, started at T = T_des with zero integrals, the current loop's
    error obeys a homogeneous equation (the closed form above with w = 0 and Ṫ_des fed
    forward): T ≡ T_des, z ≡ 0, and [u, r, θ, s1, y1] follow the dynamic level's loop, as
    long as T_des is continuous (one region; a ramp of c without knots: at a knot ċ jumps,
    so does T_des with exact derivatives, and the current needs its own time to follow)."""
    prof, t_final = pj.CurvatureProfile(jnp.array([0.0, 2.0]), jnp.array([0.0, 0.6])), 0.6
    dyn = pj.ClosedLoop.from_artifact(artifact, "dynamic", "exact", k_vel=GAIN)
    act = pj.simulate(loop, prof, X1_0, t_final, dt_save=0.1, method="rk4", dt=2e-4)
    ref = pj.simulate(dyn, prof, X1_0, t_final, dt_save=0.1, method="rk4", dt=2e-4)
    x = np.asarray(act.x)
    np.testing.assert_allclose(x[:, 2:7], np.asarray(ref.x), rtol=0, atol=1e-9)
    np.testing.assert_allclose(x[:, 7:], 0.0, atol=1e-12)


def test_plain_jit_vmap_agree(loop):
    """The perturbed current-loop field: plain, jitted and vmapped evaluations agree."""
    lp = loop.perturbed(Perturbation.make(**MISMATCH))
    xs = jnp.array([[0.02, -0.01, 0.09, 0.05, 0.3, 0.1, -0.1, 1e-4, -2e-4],
                    [0.01, 0.03, 0.11, -0.2, -0.2, 0.05, 0.2, 0.0, 3e-4]])

    def f(x):
        return lp.field(x, 0.4, 2.0, 0.3)

    plain = np.stack([np.asarray(f(x)) for x in xs])
    jitted = np.stack([np.asarray(eqx.filter_jit(f)(x)) for x in xs])
    vmapped = np.asarray(jax.vmap(f)(xs))
    np.testing.assert_allclose(jitted, plain, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(vmapped, plain, rtol=1e-13, atol=1e-15)
    # the integrals' rates are the current errors i_des − i, i the true motor's T/K_m
    T_des = lp.torque_law(xs[0, 2:7], 0.4, 2.0)
    i = xs[0, :2] / (lp.plant.K_m * (1 + MISMATCH["K_m"]))
    np.testing.assert_allclose(plain[0, 7:], T_des / lp.plant.K_m - i, rtol=1e-12)


def test_thesis_layer_is_the_default(artifact, loop):
    """The default motor layer is (5.31): same state, same field as before the option."""
    base = pj.ClosedLoop.from_artifact(artifact, "actuator", "exact", k_vel=GAIN, k_torque=GAIN)
    named = pj.ClosedLoop.from_artifact(artifact, "actuator", "exact", k_vel=GAIN,
                                        k_torque=GAIN, motor_law="thesis")
    assert base.motor_law == "thesis" and base.n_state == 7 and loop.n_state == 9
    x = jnp.array([0.02, -0.01, 0.09, 0.05, 0.3, 0.1, -0.1])
    np.testing.assert_array_equal(np.asarray(base.field(x, 0.4, 2.0)),
                                  np.asarray(named.field(x, 0.4, 2.0)))
    T, x2 = x[:2], x[2:]
    T_des, T_des_dot = base.torque_law_and_dot(x2, base._x2_dot(T, x2, 0.4), 0.4, 2.0)
    V = backstep_voltages(base.plant, T, T_des, T_des_dot, x2[0] - base.plant.speed,
                             x2[1] - base.r_des(x2[2:], 0.4), base.k_torque, x2[0], x2[1])
    np.testing.assert_array_equal(np.asarray(base.voltage_law(x, 0.4, 2.0)), np.asarray(V))


def test_soeanto_takes_the_current_loop():
    """The baseline's actuator level with the current loop: the integrals end its state, and
    on the design motor started at T_des its field's torque rates are Ṫ_des (e ≡ 0)."""
    plant = pj.Plant.thesis()
    sl = pj.SoeantoLoop.build(plant, level="actuator", motor_law="current-loop")
    assert sl.state_names[-3:] == ("s", "ie_R", "ie_L")
    prof = pj.CurvatureProfile(jnp.array([0.0, 10.0]), jnp.array([0.5, 0.5]))
    x = sl.initial_state(jnp.array([0.3, 0.2, -0.1]), prof)
    f = np.asarray(sl.vector_field(0.0, x, prof))
    x2 = x[2:8]
    _, T_des_dot = jax.jvp(lambda y: sl.torque_law(y, 0.5, 0.0), (x2,),
                           (sl._x2_dot(x[:2], x2, 0.5),))
    np.testing.assert_allclose(f[:2], np.asarray(T_des_dot), rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(f[8:], 0.0, atol=1e-15)


def test_refusals(artifact, loop):
    ctl, plant = pj.PWAPVController.from_artifact(artifact), pj.Plant.from_artifact(artifact)
    with pytest.raises(ValueError, match="motor_law: expected one of thesis, current-loop"):
        pj.ClosedLoop.build(ctl, plant, "actuator", motor_law="ideal")
    with pytest.raises(ValueError, match="acts on the voltages: expected level 'actuator'"):
        pj.ClosedLoop.build(ctl, plant, "dynamic", motor_law="current-loop")
    with pytest.raises(ValueError, match="current_gains: expected"):
        pj.ClosedLoop.build(ctl, plant, "actuator", motor_law="current-loop",
                            current_gains=[1.0, 0.0])
    with pytest.raises(ValueError, match="bandwidth"):
        pj.current_loop_gains(plant, -1.0)


def _sweep_config(simulation: dict, perturbation: dict | None = None):
    import pwapv

    raw = {"simulation": {"level": "actuator", **simulation},
           "initial_conditions": {"theta": [0, 1], "s1": [0, 1], "y1": [0, 1],
                                  "counts": {"theta": 1, "s1": 1, "y1": 1}}}
    if perturbation:
        raw["perturbation"] = perturbation
    return pwapv.SweepConfig.from_dict(raw)


@pytest.mark.parametrize("simulation, perturbation, match", [
    ({"motor_law": "ideal"}, None,
     r"key 'simulation.motor_law' = 'ideal': allowed: thesis, current-loop"),
    ({"current_ki": 50.0}, None,
     r"key 'simulation.current_ki' = 50.0: must not be given unless motor_law"),
    ({"motor_law": "current-loop", "current_kp": -1.0}, None,
     r"key 'simulation.current_kp' = -1.0: must be a gain in \[0, 1e6\] ohm"),
    ({"motor_law": "current-loop", "level": "dynamic"}, None,
     r"key 'simulation.motor_law' = 'current-loop': must be \"thesis\" unless level"),
])
def test_sweep_config_refuses(simulation, perturbation, match):
    from pwapv_jax import _sweep as sw

    with pytest.raises(sw.SweepInputError, match=match):
        _sweep_config(simulation, perturbation)


def test_sweep_config_builds_the_current_loop(artifact):
    """The sweep's loop carries the layer and its gains; the thesis's layer is the default
    (no key in the config, so a config without it reads as before); an RK4 step above the
    stability bound of the kept pole (R_a + k_p)/L_a is refused."""
    from pwapv_jax import _sweep as sw

    cfg = _sweep_config({"motor_law": "current-loop", "current_kp": 0.2, "integrator":
                         "exp-motor", "dt": 0.02})
    loop = sw.build_problem(cfg, artifact).loop
    assert loop.motor_law == "current-loop"
    np.testing.assert_allclose(np.asarray(loop.current_gains), [0.2, 1000.0])
    plain = _sweep_config({})
    assert "motor_law" not in plain.simulation
    assert sw.build_problem(plain, artifact).loop.motor_law == "thesis"
    with pytest.raises(sw.SweepInputError, match=r"'simulation.dt' = 0.001: must be <= 0.000251"):
        sw.build_problem(_sweep_config({"motor_law": "current-loop", "dt": 0.001,
                                        "dt_save": 0.5}, {"R_a": 0.1}), artifact)

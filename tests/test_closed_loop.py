"""Closed loops against an independent numpy/scipy implementation, and their derivatives.

The reference (`tests/_reference.py`, shared with test_integrate) is written from the thesis's
equations (2.12), (2.13), (5.5), (5.17), (5.20) directly in numpy, without using `pwapv_jax`
beyond reading the same artifact, and is integrated with scipy's DOP853 piece by piece between
the profile's knots.
"""

import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import NumpyLoop

import pwapv
import pwapv_jax as pj


DATA = Path(__file__).parent / "data"
# State agreement between the JAX reference integrator and scipy, both at tight tolerances.
# The facet crossings (discontinuous field) cost each adaptive solver a local error of about
# its tolerance, so 1e-6 leaves a wide margin over rtol = 1e-10 and is far below any
# modelling error one would care about (the states are O(0.1–1)).
STATE_TOL = 1e-6


@pytest.fixture(scope="module")
def artifact():
    return pwapv.load_artifact(DATA / "jax_demo_controller.json")


@pytest.fixture(scope="module")
def parts(artifact):
    return pj.PWAPVController.from_artifact(artifact), pj.Plant.from_artifact(artifact)


PROF_T = np.array([0.0, 4.0, 4.5, 12.0, 13.0, 20.0])
PROF_C = np.array([0.0, 0.0, 1.0, 1.0, -1.0, -1.0])


@pytest.mark.parametrize("level, derivatives", [
    ("kinematic", "thesis"),  # the fast tier's check of the loop against scipy
    pytest.param("dynamic", "thesis", marks=pytest.mark.slow),
    pytest.param("dynamic", "exact", marks=pytest.mark.slow)])
def test_matches_scipy_reference(artifact, parts, level, derivatives):
    ctl, plant = parts
    prof = pj.CurvatureProfile(jnp.asarray(PROF_T), jnp.asarray(PROF_C))
    loop = pj.ClosedLoop.build(ctl, plant, level, derivatives)
    # θ0 = 1.2 starts in region 4 (π/4 < θ ≤ π/2) and crosses the facet at π/4.
    x1_0 = np.array([1.2, 0.2, -0.3])
    ts = np.linspace(0.0, 20.0, 41)
    traj = pj.solve_reference(loop, prof, loop.initial_state(jnp.asarray(x1_0), prof),
                              jnp.asarray(ts), rtol=1e-10, atol=1e-12)
    assert bool(traj.success)
    assert set(np.asarray(traj.region).tolist()) >= {2, 3}  # the law switched
    ref = NumpyLoop(artifact, derivatives)
    if level == "kinematic":
        x0 = x1_0
    else:
        x0 = np.concatenate([[ref.speed, ref.law(x1_0, 0.0)[2]], x1_0])
    expected = ref.solve(level, x0, PROF_T, PROF_C, ts)
    np.testing.assert_allclose(np.asarray(traj.x), expected, rtol=0, atol=STATE_TOL)


def _fd4(f, h):
    """Fourth-order central difference of samples f (T, ...) at spacing h (drops 2 each end)."""
    return (-f[4:] + 8 * f[3:-1] - 8 * f[1:-3] + f[:-4]) / (12 * h)


def _dense_dynamic(parts, level, x1_0, prof, t1, h):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, level, "exact")
    ts = jnp.arange(0.0, t1 + h / 2, h)
    traj = pj.solve_reference(loop, prof, loop.initial_state(jnp.asarray(x1_0), prof), ts,
                              rtol=1e-12, atol=1e-14)
    assert bool(traj.success)
    return loop, traj


@pytest.mark.slow
def test_exact_r_des_dot_is_time_derivative(parts):
    """Inside one region, d/dt r_des(x1(t), c(t)) by finite differences = exact ṙ_des."""
    # c ramps from −1 to 1 at ċ = 0.2, so the ċ·∂r_des/∂c terms that (5.20) drops matter.
    prof = pj.CurvatureProfile(jnp.array([0.0, 10.0]), jnp.array([-1.0, 1.0]))
    h = 0.01
    loop, traj = _dense_dynamic(parts, "dynamic", [0.2, 0.05, 0.05], prof, 8.0, h)
    assert np.all(np.asarray(traj.region) == 2), "the test needs one region"
    x, t = traj.x, traj.t
    rd = np.asarray(traj.r_des)
    fd = _fd4(rd, h)

    def rate(mode):
        lp = pj.ClosedLoop.build(loop.controller, loop.plant, "dynamic", mode)

        def one(ti, xi):
            x1dot = pj.kinematics(xi[2:], xi[0], xi[1], prof(ti), lp.plant.speed)
            return lp.r_des_dot(xi[2:], x1dot, prof(ti), prof.rate(ti))
        return np.asarray(jax.vmap(one)(t, x))[2:-2]

    exact, thesis = rate("exact"), rate("thesis")
    scale = np.abs(fd).max()
    # central differences at h = 0.01 s: error ~ h²/6·|r⃛| ≪ 1e-6 here
    np.testing.assert_allclose(exact, fd, rtol=0, atol=1e-6 * max(scale, 1.0))
    # (5.20) misses ċ·(dK/dc·x1 + dk/dc) ≈ 0.2·0.1 = 0.02 rad/s², far outside the tolerance
    assert np.abs(thesis - fd).max() > 1e-2


@pytest.mark.slow
def test_exact_T_des_dot_is_time_derivative(parts):
    """At the actuator level, d/dt T_des(x2(t), c(t)) by finite differences = exact Ṫ_des."""
    prof = pj.CurvatureProfile(jnp.array([0.0, 10.0]), jnp.array([-1.0, 1.0]))
    h = 0.01
    loop, traj = _dense_dynamic(parts, "actuator", [0.2, 0.05, 0.05], prof, 3.0, h)
    assert np.all(np.asarray(traj.region) == 2)

    def tdes(ti, xi):
        return loop.torque_law(xi[2:], prof(ti), prof.rate(ti))

    def tdes_dot(ti, xi):
        x2 = xi[2:]
        x2dot = jnp.concatenate([pj.body_accelerations(loop.plant, xi[:2]),
                                 pj.kinematics(x2[2:], x2[0], x2[1], prof(ti), loop.plant.speed)])
        return loop.torque_law_and_dot(x2, x2dot, prof(ti), prof.rate(ti))[1]

    T = np.asarray(jax.vmap(tdes)(traj.t, traj.x))
    fd = _fd4(T, h)
    exact = np.asarray(jax.vmap(tdes_dot)(traj.t, traj.x))[2:-2]
    np.testing.assert_allclose(exact, fd, rtol=0, atol=1e-6 * max(np.abs(fd).max(), 1.0))


REST = {"kinematic": [0, 0, 0], "dynamic": [0.1, 0, 0, 0, 0],
        "actuator": [0, 0, 0.1, 0, 0, 0, 0]}
# at rest the torques are 0, and the voltages only balance the back-emf K_b·u/r_w
REST_INPUT = {"kinematic": 0.0, "dynamic": 0.0, "actuator": 1e-4 * 0.1 / 0.05}


@pytest.mark.slow
@pytest.mark.parametrize("level", ["kinematic", "dynamic", "actuator"])
@pytest.mark.parametrize("derivatives", ["thesis", "exact"])
def test_zero_error_on_straight_line_is_rest(parts, level, derivatives):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, level, derivatives)
    prof = pj.CurvatureProfile(jnp.array([0.0, 50.0]), jnp.array([0.0, 0.0]))
    x0 = loop.initial_state(jnp.zeros(3), prof)
    np.testing.assert_allclose(np.asarray(x0), REST[level], atol=1e-15)
    for t in (0.0, 17.3, 49.0):
        np.testing.assert_allclose(np.asarray(loop.vector_field(t, x0, prof)), 0.0,
                                   atol=1e-15)
        np.testing.assert_allclose(np.asarray(loop.outputs(t, x0, prof)[0]),
                                   REST_INPUT[level], atol=1e-15)


@pytest.mark.slow
def test_zero_error_on_straight_line_stays_zero(parts):
    ctl, plant = parts
    # "thesis" derivatives: on the straight line (c = ċ = 0) they are the "exact" law (both
    # modes' rest: test_zero_error_on_straight_line_is_rest). The run is the one of
    # test_converges_from_theta_pi_in_thesis_scenario[actuator] (a profile of as many knots,
    # the same horizon and steps), so that the two share one compiled program.
    loop = pj.ClosedLoop.build(ctl, plant, "actuator", "thesis")
    knots = pj.thesis_profile().t
    prof = pj.CurvatureProfile(knots, jnp.zeros_like(knots))
    traj = pj.simulate(loop, prof, jnp.zeros(3), pj.THESIS_T_FINAL, dt_save=1.0, method="rk4",
                       dt=0.02)
    np.testing.assert_allclose(np.asarray(traj.x),
                               np.broadcast_to(REST["actuator"], traj.x.shape), atol=1e-13)
    np.testing.assert_allclose(np.asarray(traj.inputs), REST_INPUT["actuator"], atol=1e-12)


@pytest.mark.slow
def test_plain_jit_vmap_agree(parts):
    ctl, plant = parts
    # dynamic level, exact derivatives: nested jvp inside the field, cheap enough to run
    # op by op under disable_jit
    loop = pj.ClosedLoop.build(ctl, plant, "dynamic", "exact")
    prof = pj.CurvatureProfile(jnp.asarray(PROF_T), jnp.asarray(PROF_C))
    x0s = jnp.stack([loop.initial_state(jnp.array(x), prof)
                     for x in ([1.0, 0.1, 0.2], [-2.5, 0.0, 0.3], [0.1, -0.2, 0.0])])

    ts = jnp.array([3.9, 4.3, 12.7])
    with jax.disable_jit():  # eager, op by op
        plain = np.stack([[np.asarray(loop.vector_field(t, x0, prof)) for t in ts]
                          for x0 in x0s])
    field = jax.jit(jax.vmap(jax.vmap(loop.vector_field, (0, None, None)), (None, 0, None)))
    np.testing.assert_allclose(np.asarray(field(ts, x0s, prof)), plain, rtol=1e-12,
                               atol=1e-12)

    def run(x0):
        # a sample after every step, so that the first sample is the one step checked by
        # hand below (one program for both checks); crosses the knot at t = 4
        return pj.solve_rk4(loop, prof, x0, 3.9, 0.1, 6, 1).x

    jitted = np.stack([np.asarray(jax.jit(run)(x0)) for x0 in x0s])
    batched = np.asarray(jax.jit(jax.vmap(run))(x0s))
    np.testing.assert_allclose(batched, jitted, rtol=1e-12, atol=1e-12)
    # one RK4 step by hand from the eager field, against the jitted scan. The step ends on
    # the knot at t = 4, so it integrates the piece [3.9, 4]: its last stage takes c(4) with
    # that piece's slope ċ (the left limit), not the next piece's.
    h, x, t = 0.1, np.asarray(x0s[0]), 3.9
    with jax.disable_jit():
        f = lambda t, x: np.asarray(loop.vector_field(t, jnp.asarray(x), prof))
        k1 = f(t, x)
        k2 = f(t + h / 2, x + h / 2 * k1)
        k3 = f(t + h / 2, x + h / 2 * k2)
        x4 = jnp.asarray(x + h * k3)
        c4 = np.interp(t + h, np.asarray(prof.t), np.asarray(prof.c))
        slope = (c4 - np.interp(t, np.asarray(prof.t), np.asarray(prof.c))) / h
        k4 = np.asarray(loop.field(x4, c4, slope, t=t + h))
    np.testing.assert_allclose(jitted[0, 1], x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4),
                               rtol=1e-12, atol=1e-12)


def test_vector_field_matches_numpy(artifact, parts):
    ctl, plant = parts
    ref = NumpyLoop(artifact, "exact")
    loop = pj.ClosedLoop.build(ctl, plant, "dynamic", "exact")
    prof = pj.CurvatureProfile(jnp.asarray(PROF_T), jnp.asarray(PROF_C))
    rng = np.random.default_rng(0)
    for _ in range(10):
        x = np.concatenate([[0.1 + 0.05 * rng.normal(), rng.normal()],
                            rng.uniform(-4, 4, 1), rng.normal(size=2)])
        t = rng.uniform(0, 20)
        np.testing.assert_allclose(np.asarray(loop.vector_field(t, jnp.asarray(x), prof)),
                                   ref.rhs("dynamic", t, x, PROF_T, PROF_C), rtol=1e-10,
                                   atol=1e-12)


def test_bad_level_and_x0(parts):
    ctl, plant = parts
    with pytest.raises(ValueError, match=r"level: expected one of .*found 'torque'"):
        pj.ClosedLoop.build(ctl, plant, "torque")
    with pytest.raises(ValueError, match=r"derivatives: expected one of"):
        pj.ClosedLoop.build(ctl, plant, "dynamic", "approx")
    loop = pj.ClosedLoop.build(ctl, plant, "dynamic")
    prof = pj.CurvatureProfile(jnp.array([0.0, 1.0]), jnp.array([0.0, 0.0]))
    with pytest.raises(ValueError, match=r"expected 3 values .* or 5 values .*found 4"):
        loop.initial_state(jnp.zeros(4), prof)


def test_voltage_saturation_is_reported(parts):
    ctl, plant = parts
    prof = pj.CurvatureProfile(jnp.array([0.0, 1.0]), jnp.array([0.0, 0.0]))
    free = pj.ClosedLoop.build(ctl, plant, "actuator")
    clipped = pj.ClosedLoop.build(ctl, plant, "actuator", v_max=5.0)
    x0 = free.initial_state(jnp.array([math.pi / 2, 0.0, 0.0]), prof)
    V_free, _, _, flag_free = free.outputs(0.0, x0, prof)
    V, _, _, flag = clipped.outputs(0.0, x0, prof)
    assert float(jnp.abs(V_free).max()) > 5.0 and not bool(flag_free)
    assert bool(flag) and float(jnp.abs(V).max()) == pytest.approx(5.0)


def _thesis_case(parts, level, gain):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, level, "thesis", k_vel=gain, k_torque=gain)
    traj = pj.simulate(loop, pj.thesis_profile(), jnp.array([math.pi, 0.0, 0.0]),
                       pj.THESIS_T_FINAL, dt_save=1.0, method="rk4", dt=0.02)
    assert bool(traj.success)
    return loop, np.asarray(traj.x)


@pytest.mark.slow
@pytest.mark.parametrize("level", ["kinematic", "dynamic", "actuator"])
def test_converges_from_theta_pi_in_thesis_scenario(parts, level):
    """On the path with θ = π (the thesis's particular case), 250 s, backstepping gains 1 1/s."""
    loop, x = _thesis_case(parts, level, 1.0)
    theta, s1, y1 = x[:, -3], x[:, -2], x[:, -1]
    assert abs(theta[0] - math.pi) < 1e-12
    assert abs(theta[-1]) < 1e-3 and abs(y1[-1]) < 1e-3
    if level != "kinematic":
        assert abs(x[-1, loop.state_names.index("u")] - 0.1) < 1e-3
        # s1 is controllable through u here; it has shrunk and is still shrinking
        assert abs(s1[-1]) < 0.1 and abs(s1[-1]) <= abs(s1[-50])


@pytest.mark.xfail(strict=True, reason="measured: s1 stays at -0.097 m. At the kinematic "
                   "level u = ṡ, so on the final straight ṡ1 = u(cos θ − 1) ≤ 0: a robot "
                   "behind its target never catches up (findings, Problem 5.1 item 3)")
def test_kinematic_s1_converges_from_theta_pi(parts):
    _, x = _thesis_case(parts, "kinematic", None)
    assert abs(x[-1, -2]) < 1e-2


@pytest.mark.xfail(strict=True, reason="measured with the demo controller: with the thesis's "
                   "gains α/2 = 0.005 1/s (time constant 200 s) the dynamic level still has "
                   "u − u_des = −0.018 m/s and s1 = −0.024 m at 250 s")
def test_dynamic_converges_with_thesis_gains(parts):
    loop, x = _thesis_case(parts, "dynamic", None)
    assert abs(x[-1, 0] - 0.1) < 1e-3 and np.abs(x[-1, -3:]).max() < 1e-2


@pytest.mark.slow
def test_thesis_derivatives_are_exact_when_curvature_is_constant(parts):
    """With ċ = 0 nothing that (5.20)/(6.29) drop is present: both modes must agree."""
    ctl, plant = parts
    thesis = pj.ClosedLoop.build(ctl, plant, "actuator", "thesis")
    exact = pj.ClosedLoop.build(ctl, plant, "actuator", "exact")
    prof = pj.CurvatureProfile(jnp.array([0.0, 100.0]), jnp.array([0.6, 0.6]))
    v_thesis, v_exact = eqx.filter_jit(thesis.voltage_law), eqx.filter_jit(exact.voltage_law)
    f_thesis, f_exact = eqx.filter_jit(thesis.vector_field), eqx.filter_jit(exact.vector_field)
    rng = np.random.default_rng(3)
    for _ in range(10):
        x = jnp.asarray(np.concatenate([rng.normal(size=2), [0.1 + 0.02 * rng.normal()],
                                        [rng.normal()], rng.uniform(-3, 3, 1),
                                        rng.normal(size=2)]))
        np.testing.assert_allclose(np.asarray(v_thesis(x, 0.6, 0.0)),
                                   np.asarray(v_exact(x, 0.6, 0.0)), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.asarray(f_thesis(3.0, x, prof)),
                                   np.asarray(f_exact(3.0, x, prof)), rtol=1e-10, atol=1e-9)
    # and with ċ ≠ 0 they differ (so the comparison above can fail)
    x2, x2dot = jnp.array([0.1, 0.2, 0.3, 0.1, -0.2]), jnp.array([0.1, -0.3, 0.1, 0.0, 0.02])
    d_thesis = thesis.torque_law_and_dot(x2, x2dot, 0.6, 2.0)[1]
    d_exact = exact.torque_law_and_dot(x2, x2dot, 0.6, 2.0)[1]
    assert float(jnp.abs(d_thesis - d_exact).max()) > 1e-3

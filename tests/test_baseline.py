"""The Soeanto–Lapierre–Pascoal baseline (section 6.5)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pwapv_jax as pj


@pytest.fixture(scope="module")
def loop():
    return pj.SoeantoLoop.build(pj.Plant.thesis())


def _np_r_des(x1, u, c, k1=1.0, k2=1.0, gamma=1.0, kd=1.0, ta=math.pi / 4):
    """Soeanto's r_des from its formula, in numpy functions that also take complex arguments
    (the complex step below)."""
    th, s1, y1 = x1
    sd = u * np.cos(th) + k1 * s1
    y1dot = u * np.sin(th) - c * sd * s1
    d = -ta * np.tanh(kd * y1)
    ddot = -ta * kd * (1 - np.tanh(kd * y1) ** 2) * y1dot
    ratio = np.cos(d) if th == d else (np.sin(th) - np.sin(d)) / (th - d)
    return c * sd + ddot - gamma * y1 * u * ratio - k2 * (th - d)


def test_kinematic_law_matches_formula(loop):
    rng = np.random.default_rng(1)
    for _ in range(20):
        x1 = rng.uniform([-3, -1, -1], [3, 1, 1])
        c = rng.uniform(-1, 1)
        assert float(loop.r_des(jnp.asarray(x1), 0.1, c)) == pytest.approx(
            _np_r_des(x1, 0.1, c), rel=1e-12, abs=1e-14)
    # at θ = δ the ratio is cos δ (no 0/0)
    y1 = 0.4
    d = -math.pi / 4 * math.tanh(y1)
    x1 = jnp.array([d, 0.2, y1])
    assert np.isfinite(float(loop.r_des(x1, 0.1, 0.3)))
    assert float(loop.r_des(x1, 0.1, 0.3)) == pytest.approx(_np_r_des(np.asarray(x1), 0.1, 0.3))
    g = jax.grad(lambda x: loop.r_des(x, 0.1, 0.3))(x1)
    assert np.all(np.isfinite(np.asarray(g)))


def test_lyapunov_decreases_under_kinematic_law(loop):
    """V = ½(s1² + y1²) + (θ−δ)²/(2γ): V̇ = −k1 s1² + u y1 sin δ − (k2/γ)(θ−δ)² ≤ 0."""
    u = 0.1
    rng = np.random.default_rng(2)
    V = lambda x1: 0.5 * (x1[1] ** 2 + x1[2] ** 2) + 0.5 * (x1[0] - loop.delta(x1[2])) ** 2
    for _ in range(30):
        x1 = jnp.asarray(rng.uniform([-3, -1, -1], [3, 1, 1]))
        c = rng.uniform(-1, 1)
        x1dot = loop.kinematics(x1, u, loop.r_des(x1, u, c), c)
        vdot = float(jax.grad(V)(x1) @ x1dot)
        th, s1, y1 = np.asarray(x1)
        d = -math.pi / 4 * math.tanh(y1)
        expected = -s1 ** 2 + u * y1 * math.sin(d) - (th - d) ** 2
        assert vdot == pytest.approx(expected, rel=1e-9, abs=1e-12)
        assert vdot <= 1e-15


def test_torque_level_converges_from_theta_pi(loop):
    prof = pj.thesis_profile()
    tr = pj.simulate(loop, prof, jnp.array([math.pi, 0.0, 0.0]), 120.0, dt_save=1.0,
                     method="rk4", dt=0.02)
    x = np.asarray(tr.x)
    assert bool(tr.success)
    assert np.abs(x[-1, 2:5]).max() < 1e-3  # θ, s1, y1
    assert abs(x[-1, 0] - 0.1) < 1e-4  # u → u_des
    # the target advances along the path: s ends near ṡ·t minus the catch-up
    assert 10.0 < x[-1, 5] < 12.5


def test_bad_initial_state(loop):
    with pytest.raises(ValueError, match="expected 3 values"):
        loop.initial_state(jnp.zeros(4), pj.thesis_profile())


class NumpySoeanto:
    """The baseline's torque and voltage layers in numpy: ṙ_des by the complex step and Ṫ_des
    by a central finite difference, where `pwapv_jax` uses `jax.jvp`; the motors by
    (2.14)–(2.16)."""

    def __init__(self, prof_t, prof_c):
        from pwapv_contract import thesis

        v, mo = thesis.VEHICLE, thesis.MOTOR
        self.m, self.I, self.ch, self.rw = (v["mass"], v["inertia"], v["half_track"],
                                            v["wheel_radius"])
        self.Kb, self.Km, self.Ra, self.La = mo["K_b"], mo["K_m"], mo["R_a"], mo["L_a"]
        self.ud, self.pt, self.pc = thesis.SPEED, prof_t, prof_c

    def curv(self, s):
        tau = s / self.ud
        j = np.searchsorted(self.pt, tau, side="right") - 1
        slopes = np.diff(self.pc) / np.diff(self.pt)
        return np.interp(tau, self.pt, self.pc), (slopes[j] if 0 <= j < slopes.size
                                                  else 0.0) / self.ud

    def kin(self, x1, u, r, c):
        th, s1, y1 = x1
        sd = u * math.cos(th) + s1
        return np.array([r - c * sd, u * math.cos(th) + c * sd * y1 - sd,
                         u * math.sin(th) - c * sd * s1]), sd

    def torques(self, x2, c, dcds):
        u, r, x1 = x2[0], x2[1], x2[2:5]
        x1dot, sd = self.kin(x1, u, r, c)
        au = -(u - self.ud)
        d = np.concatenate([x1dot, [au, dcds * sd]])
        f = lambda z: _np_r_des(z[:3], z[3], z[4])
        z = np.concatenate([x1, [u, c]])
        rd = f(z).real
        # the complex step is exact to rounding, so the outer difference below stays clean
        rd_dot = f(z + 1e-30j * d).imag / 1e-30
        delta = -math.pi / 4 * math.tanh(x1[2])
        ar = rd_dot - (r - rd) - (x1[0] - delta)
        common, diff = self.m * self.rw / 2 * au, self.I * self.rw / (2 * self.ch) * ar
        return np.array([common + diff, common - diff]), rd

    def rhs(self, x):
        T, x2 = x[:2], x[2:]
        c, dcds = self.curv(x2[-1])
        u, r = x2[0], x2[1]
        x1dot, sd = self.kin(x2[2:5], u, r, c)
        x2dot = np.concatenate([[(T[0] + T[1]) / (self.m * self.rw),
                                 self.ch * (T[0] - T[1]) / (self.I * self.rw)], x1dot, [sd]])
        h = 1e-5
        Tdes, rd = self.torques(x2, c, dcds)
        Tdes_dot = (self.torques(x2 + h * x2dot, c + h * dcds * sd, dcds)[0]
                    - self.torques(x2 - h * x2dot, c - h * dcds * sd, dcds)[0]) / (2 * h)
        a = (u - self.ud) / (self.m * self.rw)
        b = (r - rd) * self.ch / (self.I * self.rw)
        Tdot_cmd = Tdes_dot - (T - Tdes) - np.array([a + b, a - b])
        phi = np.array([u + self.ch * r, u - self.ch * r]) / self.rw
        V = self.La / self.Km * Tdot_cmd + self.Kb * phi + self.Ra * T / self.Km
        Tdot = self.Km / self.La * (V - self.Ra * T / self.Km - self.Kb * phi)
        return np.concatenate([Tdot, x2dot]), V


@pytest.mark.slow
def test_actuator_level_matches_numpy_reference():
    from scipy.integrate import solve_ivp

    # one smooth ramp in s over the horizon, so the adaptive solvers meet no kink
    prof = pj.CurvatureProfile(jnp.array([0.0, 40.0]), jnp.array([-1.0, 1.0]))
    loop = pj.SoeantoLoop.build(pj.Plant.thesis(), level="actuator")
    assert loop.state_names == ("T_R", "T_L", "u", "r", "theta", "s1", "y1", "s")
    x0 = loop.initial_state(jnp.array([2.5, -0.5, 0.6]), prof)
    ts = np.linspace(0.0, 15.0, 31)
    traj = pj.solve_reference(loop, prof, x0, jnp.asarray(ts), rtol=1e-10, atol=1e-12)
    assert bool(traj.success)
    ref = NumpySoeanto(np.asarray(prof.t), np.asarray(prof.c))
    sol = solve_ivp(lambda t, y: ref.rhs(y)[0], (0.0, 15.0), np.asarray(x0), method="DOP853",
                    rtol=1e-11, atol=1e-13, t_eval=ts)
    assert sol.success
    np.testing.assert_allclose(np.asarray(traj.x), sol.y.T, rtol=0, atol=1e-6)
    V = np.array([ref.rhs(y)[1] for y in sol.y.T])
    np.testing.assert_allclose(np.asarray(traj.inputs), V, rtol=0, atol=1e-5 * np.abs(V).max())


@pytest.mark.slow
def test_evaluate_runs_the_baseline_on_the_same_pairs():
    """The baseline has the evaluator's interface: batched metrics equal the single ones, and
    it converges (s1 included) at the actuator level with finite voltages."""
    loop = pj.SoeantoLoop.build(pj.Plant.thesis(), level="actuator", k1=0.1)
    profiles = pj.random_profiles(2, 3, 100.0, -1.0, 1.0, 2.0)
    x0s = np.tile(np.array([[3.0, -1.0, 1.0], [-1.5, 0.8, -0.2], [0.3, 0.1, 0.0]]), (2, 1))
    pidx = np.repeat(np.arange(2), 3)
    settings = pj.EvalSettings.make(100.0, 0.02, 0.5, window=10.0, include_s1=True)
    batch = pj.evaluate(loop, profiles, x0s, pidx, settings, chunk_size=8)
    assert bool(np.all(batch["converged"])) and np.all(np.isfinite(batch["peak_V"]))
    m = jax.jit(lambda x0, i: pj.trajectory_metrics(loop, profiles[i], x0, settings))(
        jnp.asarray(x0s[4]), pidx[4])
    np.testing.assert_allclose(float(m.peak_V), batch["peak_V"][4], rtol=1e-10)


class NumpySoeantoActuator(NumpySoeanto):
    """`NumpySoeanto` with the actuator of (2.16) behind a dead-zone of width `d` and a clip
    at ±`v_max` [V] (written again here: no output for |V| ≤ d, then V ∓ d, then the clip)."""

    def __init__(self, prof_t, prof_c, v_max, d=0.0):
        super().__init__(prof_t, prof_c)
        self.v_max, self.d = v_max, d

    def rhs(self, x):
        xdot, V = super().rhs(x)
        past = np.where(np.abs(V) <= self.d, 0.0, V - self.d * np.sign(V))
        Va = np.clip(past, -self.v_max, self.v_max)
        T, u, r = x[:2], x[2], x[3]
        phi = np.array([u + self.ch * r, u - self.ch * r]) / self.rw
        xdot[:2] = self.Km / self.La * (Va - self.Ra * T / self.Km - self.Kb * phi)
        return xdot, Va


# The saturated baseline: exp-motor against scipy Radau (rtol 1e-10) on the numpy model
# above, over 6 s from θ = 2.5 rad. Scaled error as in test_integrate.py. Measured: V_max =
# 15 V (the clip is active on 42 of the 61 samples and left before the end) 2.3e-4 at
# dt = 0.01 s (12 V, clipped to the end: 2.8e-4; 8 V: 1.7e-5). With V_max = 8 V and a 0.5 V
# dead-zone the wheels drop from the clip into the dead band within the first step and stay
# there (the robot spins on at r = −2.5 rad/s with zero torque): 1.9e-2 at dt = 0.01 s (r is
# off by 1.3 % from that step on), 1.3e-4 at dt = 0.002 s; RK4 at dt = 1e-4 s agrees with
# Radau to 5e-7. So the dead-zone case is held to the tolerance at the step that meets it.
BASE_SAT_TOL = 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("v_max, d, dt", [(15.0, 0.0, 0.01), (8.0, 0.5, 0.002)])
def test_saturated_baseline_exp_motor_meets_stiff_reference(v_max, d, dt):
    from scipy.integrate import solve_ivp

    prof = pj.CurvatureProfile(jnp.array([0.0, 40.0]), jnp.array([-1.0, 1.0]))
    loop = pj.SoeantoLoop.build(pj.Plant.thesis(), level="actuator", v_max=v_max,
                                dead_zone=d or None)
    x0 = np.asarray(loop.initial_state(jnp.array([2.5, -0.5, 0.6]), prof))
    ts = np.linspace(0.0, 6.0, 61)
    ref = NumpySoeantoActuator(np.asarray(prof.t), np.asarray(prof.c), v_max, d)
    # the loop's field is the numpy model's, clipped and free
    for k in (0, 30):
        np.testing.assert_allclose(np.asarray(loop.field(jnp.asarray(x0) * (1 + 0.01 * k),
                                                         *loop.curvature(x0[-1], prof))),
                                   ref.rhs(x0 * (1 + 0.01 * k))[0], rtol=1e-7, atol=1e-7)
    sol = solve_ivp(lambda t, y: ref.rhs(y)[0], (0.0, 6.0), x0, method="Radau", rtol=1e-10,
                    atol=1e-12, t_eval=ts)
    assert sol.success, sol.message
    fast = pj.simulate(loop, prof, x0, 6.0, dt_save=0.1, method="exp-motor", dt=dt)
    sat = np.asarray(fast.saturated)
    # clipped, but not at the end (it left the clip, or sits in the dead band)
    assert bool(fast.success) and sat.any() and not sat[-1]
    expected = sol.y.T
    err = (np.abs(np.asarray(fast.x) - expected) / np.abs(expected).max(axis=0)).max()
    assert err < BASE_SAT_TOL, f"scaled state error {err:.3g}"
    assert np.abs(np.asarray(fast.inputs)).max() <= v_max + 1e-12

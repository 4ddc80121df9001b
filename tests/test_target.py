"""The closed loops with a designed target speed (`pwapv_jax.Target`) against an independent
numpy/scipy implementation, at all three levels and in both derivative modes, and the
backstepping identity that makes the layers sound.

The reference is written from (2.12), (2.13), (2.16) and the design in
`pwapv_jax/_closed_loop.py`'s docstring directly in numpy: the gains' c-derivatives are
analytic (dK/dc = (Y1 − K·Q1)·Q⁻¹), and the actuator level's Ṫ_des is a central finite
difference of the numpy torque law, where `pwapv_jax` uses `jax.jvp`.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import pwapv_jax as pj
from pwapv_contract import thesis


# Slow as a whole: virtual-target loops at every level against scipy.
pytestmark = pytest.mark.slow


K1 = 0.5
# c(τ) = −1 + 0.1·τ, read at τ = s/u_des: smooth in s over the whole test (s < 2 m)
PROF = pj.CurvatureProfile(jnp.array([0.0, 20.0]), jnp.array([-1.0, 1.0]))
# θ0 = 1.2 starts in region 3 (π/4 < θ ≤ π/2) and crosses the facet at π/4
X1_0 = np.array([1.2, 0.3, -0.4])
TS = np.linspace(0.0, 12.0, 25)
STATE_TOL = 1e-6  # as tests/test_closed_loop.py: adaptive solvers at rtol 1e-10 over facets


@pytest.fixture(scope="module")
def controller():
    # the demo gains without their built-in feed-forward k_i(c) = u·c: a designed target
    # adds c·ṡ itself
    ctl = pj.PWAPVController.from_artifact(pj.demo_artifact())
    z = jnp.zeros_like(ctl.k0)
    return eqx.tree_at(lambda c: (c.k0, c.k1), ctl, (z, z))


def _target(mode, ctl):
    if mode == "soeanto":
        return pj.Target.make("soeanto", K1, M=ctl.M)
    rng = np.random.default_rng(0)
    Yv0 = 0.05 * rng.standard_normal((ctl.M, 1, 3)) * float(ctl.Q0[0, 0])
    Yv1 = 0.02 * rng.standard_normal((ctl.M, 1, 3)) * float(ctl.Q0[0, 0])
    return pj.Target.make("lmi", 0.0, Yv0, Yv1, M=ctl.M)


class NumpyTargetLoop:
    """The three levels with a designed target, in numpy."""

    def __init__(self, ctl, target, derivatives, k_vel=1.0, k_torque=1.0, slip=0.0,
                 gamma=None, bias=(0.0, 0.0)):
        self.Q0, self.Q1 = np.asarray(ctl.Q0), np.asarray(ctl.Q1)
        # n = 4: the steering state holds the integral z = ∫y1 dt after y1 (ż = y1)
        self.n = self.Q0.shape[0]
        self.slip = slip  # [m/s] on ẏ1, the robot's (the integral reads the true y1)
        # the velocity layer's disturbance estimate [δ̂_u, δ̂_r] ends x2 (after s), its gains
        # [γ_u, γ_r] 1/s²; `bias` [N·m] adds to the wheel torques (the robot's)
        self.gamma, self.bias = gamma, np.asarray(bias, float)
        self.tail = 1 + (2 if gamma is not None else 0)  # s is x[-tail]
        self.Y0, self.Y1 = np.asarray(ctl.Y0), np.asarray(ctl.Y1)
        self.k0, self.k1 = np.asarray(ctl.k0), np.asarray(ctl.k1)
        self.edges = np.asarray(ctl.edges)
        self.mode, self.kk = target.mode, float(target.k1)
        self.Yv0, self.Yv1 = np.asarray(target.Yv0), np.asarray(target.Yv1)
        v, mo = thesis.VEHICLE, thesis.MOTOR
        self.m, self.I, self.ch, self.rw = (v["mass"], v["inertia"], v["half_track"],
                                            v["wheel_radius"])
        self.Kb, self.Km, self.Ra, self.La = mo["K_b"], mo["K_m"], mo["R_a"], mo["L_a"]
        self.ud = thesis.SPEED
        self.derivatives, self.kv, self.kT = derivatives, k_vel, k_torque
        self.pinned = None  # a region held while differencing, as a jvp is one-sided there

    def curv(self, s):
        tau = s / self.ud
        t, c = np.asarray(PROF.t), np.asarray(PROF.c)
        slope = (c[1] - c[0]) / (t[1] - t[0]) if t[0] <= tau < t[1] else 0.0
        return np.interp(tau, t, c), slope / self.ud

    def region(self, theta):
        w = math.atan2(math.sin(theta), math.cos(theta))
        i = int(np.sum(self.edges[1:-1] < w))
        return (i if self.pinned is None else self.pinned), w

    def gains(self, x1, c):
        """xw, K, dK/dc, k, dk/dc, P of the region of x1."""
        i, w = self.region(x1[0])
        P = np.linalg.inv(self.Q0 + c * self.Q1)
        Y = self.Y0[i] + c * self.Y1[i]
        K = (Y @ P)[0]
        dK = ((self.Y1[i] - Y @ P @ self.Q1) @ P)[0]
        return (np.array([w, *x1[1:self.n]]), K, dK, (self.k0[i] + c * self.k1[i])[0],
                self.k1[i][0], P, i)

    def sigma(self, x1, u, c):
        """ṡ, ∂ṡ/∂x1 (at the wrapped state), ∂ṡ/∂c."""
        if self.mode == "soeanto":
            return (u * math.cos(x1[0]) + self.kk * x1[1],
                    np.array([-u * math.sin(x1[0]), self.kk] + [0.0] * (self.n - 2)), 0.0)
        xw, _, _, _, _, P, i = self.gains(x1, c)
        Yv = (self.Yv0[i] + c * self.Yv1[i])[0]
        Kv = Yv @ P
        dKv = (self.Yv1[i][0] - Kv @ self.Q1) @ P
        return u + Kv @ xw, Kv, dKv @ xw

    def kin(self, x1, u, r, c, sd):
        th, s1, y1 = x1[:3]
        return np.array([r - c * sd, u * math.cos(th) + c * sd * y1 - sd,
                         u * math.sin(th) - c * sd * s1 + self.slip] + [y1] * (self.n - 3))

    def r_des(self, x1, c, cg):
        """r_des with the gains evaluated at cg (cg = c unless they are held)."""
        xw, K, _, k, _, _, _ = self.gains(x1, cg)
        return c * self.sigma(x1, self.ud, cg)[0] + K @ xw + k

    def r_des_dot(self, x1, x1dot, c, cdot, cg):
        xw, K, dK, _, dk, _, _ = self.gains(x1, cg)
        s, ds_dx, ds_dc = self.sigma(x1, self.ud, cg)
        dr_dx = K + c * ds_dx
        dr_dc = s
        if self.derivatives == "exact":
            dr_dc = dr_dc + dK @ xw + dk + c * ds_dc
        return dr_dx @ x1dot + dr_dc * cdot

    def torques(self, x2, c, rate, cg=None):
        cg = c if cg is None else cg
        u, r, x1 = x2[0], x2[1], x2[2:2 + self.n]
        sd = self.sigma(x1, u, cg)[0]
        x1dot = self.kin(x1, u, r, c, sd)
        x1dot[2] -= self.slip  # the law's model has no slip
        rd = self.r_des(x1, c, cg)
        rd_dot = self.r_des_dot(x1, x1dot, c, rate * sd, cg)
        xw, _, _, _, _, P, _ = self.gains(x1, c)
        grad = 2 * P @ xw
        th, s1, y1 = x1[:3]
        su = math.cos(th) if self.mode == "soeanto" else 1.0
        g_u = np.array([-c * su, math.cos(th) + (c * y1 - 1) * su, math.sin(th) - c * s1 * su]
                       + [0.0] * (self.n - 3))
        au = -self.kv * (u - self.ud) - grad @ g_u
        ar = rd_dot - self.kv * (r - rd) - grad[0]
        if self.gamma is not None:
            au, ar = au - x2[-2], ar - x2[-1]
        common, diff = self.m * self.rw / 2 * au, self.I * self.rw / (2 * self.ch) * ar
        return np.array([common + diff, common - diff]), rd

    def x2dot(self, T, x2, c, true=True):
        """ẋ2 of the robot (`true`: with the torque bias and the slip) or of the law's model."""
        u, r, x1 = x2[0], x2[1], x2[2:2 + self.n]
        sd = self.sigma(x1, u, c)[0]
        T = T + self.bias if true else T
        x1dot = self.kin(x1, u, r, c, sd)
        if not true:
            x1dot[2] -= self.slip
        out = [[(T[0] + T[1]) / (self.m * self.rw), self.ch * (T[0] - T[1]) / (self.I * self.rw)],
               x1dot, [sd]]
        if self.gamma is not None:
            out.append(np.asarray(self.gamma) * np.array([u - self.ud,
                                                          r - self.r_des(x1, c, c)]))
        return np.concatenate(out)

    def rhs(self, level, x):
        c, rate = self.curv(x[-self.tail])
        if level == "kinematic":
            x1 = x[:self.n]
            sd = self.sigma(x1, self.ud, c)[0]
            return np.concatenate([self.kin(x1, self.ud, self.r_des(x1, c, c), c, sd), [sd]])
        if level == "dynamic":
            return self.x2dot(self.torques(x, c, rate)[0], x, c)
        T, x2 = x[:2], x[2:]
        xd = self.x2dot(T, x2, c)
        cdot = rate * xd[-self.tail]
        h = 1e-6
        # Ṫ_des along the loop by a central difference, c′ held (it is constant in s here),
        # along the law's model of the loop (no slip, no bias)
        xm = self.x2dot(T, x2, c, true=False)
        cg = None if self.derivatives == "exact" else c
        self.pinned = self.region(x2[2])[0]
        Tp = self.torques(x2 + h * xm, c + h * cdot, rate, cg)[0]
        Tm = self.torques(x2 - h * xm, c - h * cdot, rate, cg)[0]
        self.pinned = None
        Tdes, rd = self.torques(x2, c, rate)
        Tdes_dot = (Tp - Tm) / (2 * h)
        a = (x2[0] - self.ud) / (self.m * self.rw)
        b = (x2[1] - rd) * self.ch / (self.I * self.rw)
        Tdot_cmd = Tdes_dot - self.kT * (T - Tdes) - np.array([a + b, a - b])
        phi = np.array([x2[0] + self.ch * x2[1], x2[0] - self.ch * x2[1]]) / self.rw
        V = self.La / self.Km * Tdot_cmd + self.Kb * phi + self.Ra * T / self.Km  # (5.31)
        Tdot = self.Km / self.La * (V - self.Ra * T / self.Km - self.Kb * phi)  # (2.16)
        return np.concatenate([Tdot, xd])

    def solve(self, level, x0, ts):
        sol = solve_ivp(lambda t, y: self.rhs(level, y), (ts[0], ts[-1]), x0, method="DOP853",
                        rtol=1e-11, atol=1e-13, t_eval=ts)
        assert sol.success, sol.message
        return sol.y.T


@pytest.mark.parametrize("mode, level, derivatives", [
    ("soeanto", "kinematic", "exact"), ("lmi", "kinematic", "exact"),
    ("soeanto", "dynamic", "exact"), ("soeanto", "dynamic", "thesis"),
    ("lmi", "dynamic", "exact"),
    ("soeanto", "actuator", "exact"), ("soeanto", "actuator", "thesis"),
])
def test_matches_scipy_reference(controller, mode, level, derivatives):
    target = _target(mode, controller)
    loop = pj.ClosedLoop.build(controller, pj.Plant.thesis(), level, derivatives, k_vel=1.0,
                               k_torque=1.0, target=target)
    assert loop.state_names[-1] == "s" and loop.n_state == {"kinematic": 4, "dynamic": 6,
                                                            "actuator": 8}[level]
    x0 = loop.initial_state(jnp.asarray(X1_0), PROF)
    traj = pj.solve_reference(loop, PROF, x0, jnp.asarray(TS), rtol=1e-10, atol=1e-12)
    assert bool(traj.success)
    assert len(set(np.asarray(traj.region).tolist())) >= 2  # the law switched
    ref = NumpyTargetLoop(controller, target, derivatives)
    # the reference starts from the same state; check that state independently first
    x0n = np.asarray(x0)
    c0 = ref.curv(0.0)[0]
    np.testing.assert_allclose(x0n[loop._kin:loop._kin + 3], X1_0, atol=0)
    if level != "kinematic":
        np.testing.assert_allclose(x0n[loop._kin - 1], ref.r_des(X1_0, c0, c0), atol=1e-12)
    expected = ref.solve(level, x0n, TS)
    np.testing.assert_allclose(np.asarray(traj.x), expected, rtol=0, atol=STATE_TOL)


def _with_integral(ctl, kz=-0.004, qz=50.0, coupling=0.3):
    """`ctl` with the integral z = ∫y1 dt as a 4th state: Q(c) = [[Q3(c), q], [qᵀ, q_z]]
    (q couples y1 and z) and the z column of Y_i(c) = k_z·q_z, so that every K_i(c) has a
    z entry and P1(c) couples z with the other states."""
    Q0 = np.zeros((4, 4))
    Q0[:3, :3] = np.asarray(ctl.Q0)
    Q0[3, 3] = qz
    Q0[2, 3] = Q0[3, 2] = coupling * math.sqrt(float(ctl.Q0[2, 2]) * qz)
    Q1 = np.zeros((4, 4))
    Q1[:3, :3] = np.asarray(ctl.Q1)
    Y0 = np.concatenate([np.asarray(ctl.Y0), np.full((ctl.M, 1, 1), kz * qz)], axis=2)
    Y1 = np.concatenate([np.asarray(ctl.Y1), np.zeros((ctl.M, 1, 1))], axis=2)
    return eqx.tree_at(lambda c: (c.Q0, c.Q1, c.Y0, c.Y1), ctl,
                       tuple(jnp.asarray(a) for a in (Q0, Q1, Y0, Y1)))


@pytest.mark.parametrize("level", ["kinematic"])
def test_integral_action_matches_scipy_reference(controller, level):
    """With the integral z = ∫y1 dt in the steering state, under a slip of 5 mm/s on ẏ1
    (a `Perturbation`, the sweeps' path): the layout puts z after y1, it starts at 0, and the
    loop equals the numpy reference, whose law reads z and whose ż = y1. (The dynamic and
    actuator levels with z: `test_disturbance_estimate_matches_scipy_reference`.)"""
    ctl = _with_integral(controller)
    target = _target("soeanto", ctl)
    loop = pj.ClosedLoop.build(ctl, pj.Plant.thesis(), level, "exact", k_vel=1.0,
                               k_torque=1.0, target=target)
    loop = loop.perturbed(pj.Perturbation.make(slip=0.005))
    names = loop.state_names
    assert names[names.index("y1") + 1:] == ("z", "s") and loop.n_integral == 1
    x0 = loop.initial_state(jnp.asarray(X1_0), PROF)
    assert float(x0[names.index("z")]) == 0.0
    traj = pj.solve_reference(loop, PROF, x0, jnp.asarray(TS), rtol=1e-10, atol=1e-12)
    assert bool(traj.success)
    ref = NumpyTargetLoop(ctl, target, "exact", slip=0.005)
    expected = ref.solve(level, np.asarray(x0), TS)
    assert abs(expected[-1, names.index("z")]) > 0.1  # the integral moved
    np.testing.assert_allclose(np.asarray(traj.x), expected, rtol=0, atol=STATE_TOL)


@pytest.mark.parametrize("level", ["dynamic", "actuator"])
def test_disturbance_estimate_matches_scipy_reference(controller, level):
    """The velocity layer's estimate of constant disturbance accelerations, with integral
    action, under a torque bias and a slip: the estimates follow s in the state, start at 0,
    and the loop equals the numpy reference (T_des less the estimate, δ̂' = γ·ξ)."""
    ctl = _with_integral(controller)
    target = _target("soeanto", ctl)
    loop = pj.ClosedLoop.build(ctl, pj.Plant.thesis(), level, "exact", k_vel=1.0,
                               k_torque=1.0, target=target, estimate_gains=[0.8, 0.5])
    bias = np.array([0.05, -0.02])
    loop = loop.perturbed(pj.Perturbation.make(slip=0.005, torque_bias=bias))
    names = loop.state_names
    assert names[names.index("s"):] == ("s", "du_hat", "dr_hat") and loop.n_estimate == 2
    x0 = loop.initial_state(jnp.asarray(X1_0), PROF)
    traj = pj.solve_reference(loop, PROF, x0, jnp.asarray(TS), rtol=1e-10, atol=1e-12)
    assert bool(traj.success)
    ref = NumpyTargetLoop(ctl, target, "exact", slip=0.005, gamma=[0.8, 0.5], bias=bias)
    expected = ref.solve(level, np.asarray(x0), TS)
    assert np.all(np.abs(expected[-1, -2:]) > 1e-2)  # the estimates moved
    np.testing.assert_allclose(np.asarray(traj.x), expected, rtol=0, atol=STATE_TOL)


def test_disturbance_estimate_removes_a_torque_bias():
    """A constant torque bias on a loop with the estimate: the estimates converge to the
    bias's body accelerations (computed here from the robot's parameters) and the speed
    error to 0; without the estimate the same bias leaves the speed error δ_u/k_u."""
    ctl = pj.PWAPVController.from_artifact(pj.demo_artifact())
    z = jnp.zeros_like(ctl.k0)
    ctl = eqx.tree_at(lambda c: (c.k0, c.k1), ctl, (z, z))
    bias = np.array([0.06, 0.02])  # [N·m]
    v = thesis.VEHICLE
    du = (bias[0] + bias[1]) / (v["mass"] * v["wheel_radius"])
    dr = v["half_track"] * (bias[0] - bias[1]) / (v["inertia"] * v["wheel_radius"])
    pert = pj.Perturbation.make(torque_bias=bias)
    prof = pj.CurvatureProfile(jnp.array([0.0, 400.0]), jnp.array([0.0, 0.0]))
    out = {}
    for gains in (None, [1.0, 1.0]):
        loop = pj.ClosedLoop.build(ctl, pj.Plant.thesis(), "dynamic", "exact", k_vel=2.0,
                                   target=_target("soeanto", ctl), estimate_gains=gains)
        loop = loop.perturbed(pert)
        traj = pj.simulate(loop, prof, jnp.array([0.3, 0.2, -0.2]), 200.0, dt_save=50.0,
                           method="rk4", dt=0.02)
        out[gains is None] = np.asarray(traj.x[-1])
    np.testing.assert_allclose(out[False][-2:], [du, dr], rtol=1e-6)
    assert abs(out[False][0] - thesis.SPEED) < 1e-6
    np.testing.assert_allclose(out[True][0] - thesis.SPEED, du / 2.0, rtol=1e-3)


def test_integral_action_needs_a_designed_target(controller):
    with pytest.raises(ValueError, match=r"integral action \(n = 4\) needs a designed target"):
        pj.ClosedLoop.build(_with_integral(controller), pj.Plant.thesis(), "kinematic")


@pytest.mark.parametrize("mode", ["soeanto", "lmi"])
def test_backstepping_identity(controller, mode):
    """Exact mode: V2 = V1 + (ξ_u² + ξ_r²)/2 decreases as the kinematic design says, minus
    k_u·ξ_u² + k_r·ξ_r², at arbitrary states (the identity behind (5.17) with g_u)."""
    target = _target(mode, controller)
    loop = pj.ClosedLoop.build(controller, pj.Plant.thesis(), "dynamic", "exact", k_vel=0.7,
                               k_torque=1.0, target=target)
    rng = np.random.default_rng(1)
    for _ in range(20):
        x1 = rng.uniform([-2.5, -1, -1], [2.5, 1, 1])
        x = jnp.asarray(np.concatenate([[0.1 + rng.uniform(-0.05, 0.05),
                                         rng.uniform(-0.5, 0.5)], x1, [rng.uniform(0, 1.5)]]))
        c, rate = loop.curvature(x[-1], PROF)

        def V2(y, cc):
            y1 = y[2:5]
            xi_u = y[0] - loop.plant.speed
            xi_r = y[1] - loop.r_des(y1, cc)
            return loop.controller.lyapunov(y1, cc) + 0.5 * (xi_u ** 2 + xi_r ** 2)

        xdot = loop.field(x, c, rate)
        cdot = rate * xdot[-1]
        _, v2dot = jax.jvp(V2, (x, c), (xdot, cdot))
        # the kinematic design's V̇1 at u = u_des, r = r_des, with the same ċ
        x1j = x[2:5]
        sd0 = loop.s_dot(x1j, loop.plant.speed, c)
        f0 = pj.kinematics(x1j, loop.plant.speed, loop.r_des(x1j, c), c, sd0)
        _, v1dot = jax.jvp(loop.controller.lyapunov, (x1j, c), (f0, cdot))
        xi_u = x[0] - loop.plant.speed
        xi_r = x[1] - loop.r_des(x1j, c)
        expected = v1dot - 0.7 * xi_u ** 2 - 0.7 * xi_r ** 2
        np.testing.assert_allclose(float(v2dot), float(expected), rtol=1e-9, atol=1e-12)


def test_generic_thesis_derivative_is_the_printed_one(controller):
    """For the fixed target the hand-written (5.35)–(5.37) and the generic "gains held" jvp,
    which the designed targets use in `thesis` mode, are the same approximation."""
    ctl = pj.PWAPVController.from_artifact(pj.demo_artifact())  # with its k_i(c)
    loop = pj.ClosedLoop.build(ctl, pj.Plant.thesis(), "actuator", "thesis", k_vel=1.0,
                               k_torque=1.0)
    rng = np.random.default_rng(2)
    for _ in range(10):
        x2 = jnp.asarray(np.concatenate([[0.1, rng.uniform(-0.3, 0.3)],
                                         rng.uniform([-2.5, -1, -1], [2.5, 1, 1])]))
        T = jnp.asarray(rng.uniform(-0.5, 0.5, 2))
        c, cdot = jnp.asarray(rng.uniform(-1, 1)), jnp.asarray(rng.uniform(-2, 2))
        x2dot = loop._x2_dot(T, x2, c)
        printed = loop._torque_law_dot_thesis(x2, x2dot, c, cdot)
        _, generic = jax.jvp(lambda x, cc: loop.torque_law(x, cc, cdot, True), (x2, c),
                             (x2dot, cdot))
        np.testing.assert_allclose(np.asarray(generic), np.asarray(printed), rtol=1e-9,
                                   atol=1e-12)


def test_soeanto_target_regulates_s1_from_theta_pi(controller):
    """The fixed target leaves s1 at −0.097 m (tests/test_closed_loop.py, xfail); with
    ṡ = u·cos θ + k1·s1 the same steering gains bring every error to 0."""
    loop = pj.ClosedLoop.build(controller, pj.Plant.thesis(), "kinematic",
                               target=_target("soeanto", controller))
    prof = pj.thesis_profile()
    traj = pj.solve_rk4(loop, prof, loop.initial_state(jnp.array([math.pi, 0.0, 0.0]), prof),
                        0.0, 0.01, 2500, 10)
    x_end = np.asarray(traj.x[-1])
    assert np.all(np.abs(x_end[:3]) < 1e-3), x_end


def test_target_from_artifact_and_errors():
    art = pj.demo_artifact()
    assert pj.Target.from_artifact(art).mode == "fixed"  # format 1: no target object
    t = pj.Target.from_artifact({**art, "target": {"mode": "soeanto", "k1": 0.1}})
    assert t.mode == "soeanto" and float(t.k1) == 0.1
    with pytest.raises(ValueError, match=r"'target.mode': expected one of .*found 'warp'"):
        pj.Target.from_artifact({**art, "target": {"mode": "warp"}})
    with pytest.raises(ValueError, match=r"'target.k1': expected a positive number"):
        pj.Target.from_artifact({**art, "target": {"mode": "soeanto", "k1": -1}})
    with pytest.raises(ValueError, match=r"'decision.Y_v' is missing"):
        pj.Target.from_artifact({**art, "target": {"mode": "lmi"}})
    with pytest.raises(ValueError, match="Target.mode: expected one of"):
        pj.Target.make("warp")


@pytest.mark.parametrize("level", ["kinematic", "actuator"])
def test_evaluate_runs_a_designed_target_as_single_trajectories_do(controller, level):
    """The batched evaluator reads c(s) per trajectory: its metrics equal the single-trajectory
    `trajectory_metrics` (plain, jit and vmap agree), and on the thesis-like scenario the
    soeanto target converges with s1 counted."""
    loop = pj.ClosedLoop.build(controller, pj.Plant.thesis(), level, "exact", k_vel=1.0,
                               k_torque=1.0, target=_target("soeanto", controller))
    profiles = pj.random_profiles(3, 5, 120.0, -1.0, 1.0, 2.0)
    x0s = np.array([[math.pi - 0.1, 0.5, -0.5], [-2.0, -0.8, 0.9], [0.5, 0.2, 0.1],
                    [3.0, -1.0, -1.0]])
    x0s = np.tile(x0s, (3, 1))
    pidx = np.repeat(np.arange(3), 4)
    settings = pj.EvalSettings.make(120.0, 0.05, 0.5, window=10.0, include_s1=True)
    batch = pj.evaluate(loop, profiles, x0s, pidx, settings, chunk_size=8)
    one = jax.jit(lambda x0, i: pj.trajectory_metrics(loop, profiles[i], x0, settings))
    for j in (0, 5, 11):
        m = one(jnp.asarray(x0s[j]), pidx[j])
        np.testing.assert_allclose(float(m.s1_final), batch["s1_final"][j], rtol=0,
                                   atol=1e-10)
        assert bool(m.converged) == bool(batch["converged"][j])
    assert bool(np.all(batch["converged"])), batch["converged"]

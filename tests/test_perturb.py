"""Perturbations as sweep axes (issue 13): each against an independent scipy simulation of the
perturbed robot, written here in numpy; the `[perturbation]` keys' errors; the file's records.

The references: the robot (2.12), (2.13), (2.16) with the true parameters p·(1 + e), the
torque disturbance, the slip and the torque limit, written below from the equations; the PWAPV
law is `NumpyLoop`'s (tests/_reference.py: numpy, `exact` derivatives, design
parameters), the Soeanto law is the unperturbed JAX loop's (tests/test_baseline.py checks it),
so what is compared is the perturbed plant. Scaled state error: |x − x_ref| / max_t |x_ref|
per state, at t_final, with x from the sweep's results file (its `*_final` variables) and the
perturbation values read back from the same file (so the records are checked too).
"""

import dataclasses
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import NumpyLoop
from scipy.integrate import solve_ivp

import pwapv
import pwapv_jax as pj
from pwapv_jax._perturb import draw_perturbations, MISMATCH_PARAMS, Perturbation


# Slow as a whole: perturbed actuator-level loops against scipy references.
pytestmark = pytest.mark.slow


DATA = Path(__file__).parent / "data"
CONTROLLER = DATA / "jax_demo_controller.json"
CURVATURE = 0.5  # a constant-curvature path: no knot inside the horizon
T_FINAL = 10.0
# RK4 at dt = 0.01 s against DOP853 at rtol 1e-11 over 10 s, inside one region (|θ| < π/4):
# measured below 1e-8 at every level; the bound is 1e-6.
TOL = 1e-6
LIMIT_TOL = 1e-4  # with the torque limit active (CASES["dynamic-limit"]): not 1e-6
EXP_TOL = 1e-2  # exp-motor with a motor mismatch (test_exp_motor_resolves_...)
# The JAX loops (the sweeps' included) take the "thesis" derivatives: on the constant
# curvature here (ċ = 0) they are the reference's "exact" law (tests/test_closed_loop.py
# checks both agree there), and their actuator-level programs compile in less than half the
# time (exp-motor: measured 55 s against 125 s on the loaded 2-core machine).
DERIVATIVES = "thesis"

BASE = """
    [simulation]
    level = "{level}"
    derivatives = "{derivatives}"
    law = "{law}"
    t_final = 10.0
    dt = {dt}
    dt_save = 0.5
    chunk_size = 2
    [convergence]
    window = 1.0
    [initial_conditions]
    sampling = "grid"
    theta = {theta}
    s1 = [0.1, 0.1]
    y1 = {y1}
    counts = {{ theta = 2, s1 = 1, y1 = 1 }}
    [profiles]
    kind = "constant"
    curvatures = [{c}]
    [perturbation]
""".replace("{derivatives}", DERIVATIVES)
IC = {"theta": "[-0.4, 0.3]", "y1": "[-0.2, -0.2]"}
# Every perturbation of a level at once, at sizes where each one moves the final state by far
# more than TOL (checked: `test_each_perturbation_matters`). Motor errors stay small: the law
# cancels R_a·i with the design values, so a motor mismatch leaves the pole
# (R_a − R_a'·K_m/K_m')/L_a (were it negative, the loop would diverge at that rate). Here
# R_a and K_m err alike, so the pole stays cancelled: with R_a = 0.003, K_m = 0.001 (19 1/s)
# RK4 at dt = 0.01 s is 6.4e-5 off; `test_exp_motor_resolves_...` covers an uncancelled pole.
CASES = {
    "kinematic": ("pwapv", 'slip = 0.004'),
    "dynamic": ("pwapv", """
        mass = 0.3
        inertia = 0.3
        wheel_radius = 0.2
        half_track = 0.2
        distribution = "uniform"
        seed = 5
        torque_bias = [0.02, -0.01]
        torque_amplitude = [0.03, 0.02]
        torque_frequency = [0.3, 0.5]
        torque_phase = [0.5, -1.0]
        slip = -0.003"""),
    # the limit (the free law peaks at 1.7-1.8 N·m) is active for the first 0.5-0.6 s; at 1 N·m the
    # heading would cross region facets (where RK4 is only first order), so both pairs start
    # turned toward the path. Even so RK4's error is about first order in dt here (measured
    # 4.7e-5, 1.9e-5, 3.3e-6 at dt = 0.01, 0.005, 0.001 s): this case is held to LIMIT_TOL
    "dynamic-limit": ("pwapv", """
        torque_limit = 1.3
        slip = 0.001"""),
    "actuator": ("pwapv", """
        mass = 0.05
        half_track = -0.02
        K_b = 0.01
        K_m = 0.0005
        R_a = 0.0005
        L_a = 0.001
        torque_bias = 0.002
        torque_amplitude = 0.004
        torque_frequency = 0.4
        slip = 0.0005"""),
    "soeanto-dynamic": ("soeanto", """
        mass = -0.2
        inertia = 0.25
        wheel_radius = 0.1
        half_track = -0.1
        torque_bias = [0.01, 0.02]
        torque_amplitude = 0.02
        torque_frequency = 0.2
        slip = 0.002"""),
}


@pytest.fixture(scope="module")
def art():
    return pwapv.load_artifact(CONTROLLER)


class Robot:
    """The perturbed robot in numpy, from the equations: `values` are one pair's
    perturbation (as the file records them); `law(x, t)` gives the level's commanded input."""

    def __init__(self, art, values: dict):
        v, mo = art["vehicle"], art["motor"]
        design = {**v, **mo}
        true = {k: design[k] * (1 + values.get(k, 0.0)) for k in MISMATCH_PARAMS}
        self.M, self.I, self.rw, self.ch = (true[k] for k in ("mass", "inertia", "wheel_radius",
                                                              "half_track"))
        self.Kb, self.Km, self.Ra, self.La = (true[k] for k in ("K_b", "K_m", "R_a", "L_a"))
        self.speed = art["path"]["speed"]
        w = {k: np.array([values.get(f"{k}_R", 0.0), values.get(f"{k}_L", 0.0)])
             for k in ("torque_bias", "torque_amplitude", "torque_frequency", "torque_phase")}
        self.bias, self.amp = w["torque_bias"], w["torque_amplitude"]
        self.freq, self.phase = w["torque_frequency"], w["torque_phase"]
        self.slip = values.get("slip", 0.0)
        self.limit = values.get("torque_limit", np.inf)

    def disturbance(self, t):
        return self.bias + self.amp * np.sin(2 * np.pi * self.freq * t + self.phase)

    def kin(self, x1, u, r, c, sd):
        th, s1, y1 = x1
        return np.array([r - c * sd, u * np.cos(th) + c * sd * y1 - sd,
                         u * np.sin(th) - c * sd * s1 + self.slip])

    def body(self, T):
        return np.array([(T[0] + T[1]) / (self.M * self.rw),
                         self.ch * (T[0] - T[1]) / (self.I * self.rw)])

    def rhs(self, t, x, level, law, c, target_speed=None):
        """dx/dt; `target_speed(x1, u)` for the Soeanto target (state s appended)."""
        if level == "kinematic":
            return self.kin(x[:3], self.speed, law(x, t), c, self.speed)
        if level == "dynamic":
            u, r, x1 = x[0], x[1], x[2:5]
            T = np.clip(law(x, t), -self.limit, self.limit) + self.disturbance(t)
            sd = self.speed if target_speed is None else target_speed(x1, u)
            out = np.concatenate([self.body(T), self.kin(x1, u, r, c, sd)])
            return out if target_speed is None else np.append(out, sd)
        T, u, r, x1 = x[:2], x[2], x[3], x[4:7]
        phi = np.array([u + self.ch * r, u - self.ch * r]) / self.rw
        T_dot = self.Km / self.La * (law(x, t) - self.Ra * T / self.Km - self.Kb * phi)
        return np.concatenate([T_dot, self.body(T + self.disturbance(t)),
                               self.kin(x1, u, r, c, self.speed)])


def _laws(art, level, law, c):
    """(law(x, t) of the level, the loop's initial-state builder, target speed or None)."""
    if law == "pwapv":
        ref = NumpyLoop(art, "exact")
        f = {"kinematic": lambda x, t: ref.law(x, c)[2],
             "dynamic": lambda x, t: ref.torques(x, c, 0.0)[0],
             "actuator": lambda x, t: ref.voltages(x, c, 0.0)[0]}[level]
        loop = pj.ClosedLoop.from_artifact(art, level, DERIVATIVES)
        return f, loop, None
    loop = pj.SoeantoLoop.build(pj.Plant.from_artifact(art), level=level)
    torques = jax.jit(lambda x: loop.torque_law(x, c, 0.0))
    return (lambda x, t: np.asarray(torques(jnp.asarray(x))), loop,
            lambda x1, u: u * np.cos(x1[0]) + float(loop.k1) * x1[1])


CURVATURE_PROFILE = pj.CurvatureProfile(jnp.array([0.0, T_FINAL]), jnp.array([CURVATURE] * 2))


def _reference(art, level, law, values, x1_0):
    """(final state, per-state scale) of scipy's DOP853 on the numpy robot."""
    f, loop, target = _laws(art, level, law, CURVATURE)
    x0 = np.asarray(loop.initial_state(jnp.asarray(x1_0), CURVATURE_PROFILE))
    robot = Robot(art, values)
    # The torque limit's kinks (|T_law| = T_max) are events: the reference restarts there,
    # so that each piece is smooth.
    t0, x, path = 0.0, x0, []
    for _ in range(20):
        events = None
        if np.isfinite(robot.limit):
            side = np.sign(np.abs(f(x, t0)) - robot.limit + 1e-12)
            events = []
            for j in (0, 1):
                def ev(t, y, j=j, side=side[j], t0=t0):
                    # beside the restart point the kink just passed reads as its side
                    return side if t < t0 + 1e-9 else abs(f(y, t)[j]) - robot.limit
                ev.terminal = True
                events.append(ev)
        sol = solve_ivp(lambda t, y: robot.rhs(t, y, level, f, CURVATURE, target),
                        (t0, T_FINAL), x, method="DOP853", rtol=1e-12, atol=1e-14,
                        events=events)
        assert sol.success, sol.message
        path.append(sol.y)
        if sol.status == 0:
            break
        t0, x = sol.t[-1], sol.y[:, -1]
    assert sol.status == 0
    return sol.y[:, -1], np.abs(np.concatenate(path, axis=1)).max(axis=1), loop


def _run_case(tmp_path, art, case):
    law, extra = CASES[case]
    level = case.split("-")[1 if law == "soeanto" else 0]
    ics = ("[-0.4, -0.3]", "[0.2, 0.2]") if case == "dynamic-limit" else \
        ("[-0.4, 0.3]", "[-0.2, -0.2]")
    text = textwrap.dedent(BASE.format(level=level, law=law, c=CURVATURE, dt=0.01,
                                       theta=ics[0], y1=ics[1])) + \
        textwrap.dedent(extra)
    (tmp_path / "c.toml").write_text(text)
    cfg = pwapv.load_sweep_config(tmp_path / "c.toml")
    out = pwapv.sweep(cfg, art, pwapv.artifact_hash(CONTROLLER), tmp_path / "p.nc", progress=False)
    return level, law, pwapv.open_sweep(out, complete=True)


def _pair_values(ds, i):
    return {k.removeprefix("perturbation_"): float(ds[k].values[0, i])
            for k in ds.data_vars if k.startswith("perturbation_")}


@pytest.mark.parametrize("case", list(CASES))
def test_sweep_matches_scipy_on_the_perturbed_robot(tmp_path, art, case):
    level, law, ds = _run_case(tmp_path, art, case)
    assert not ds.failed.values.any()
    # no region facet crossed (RK4 is first order there: at 6 times these actuator errors the
    # heading reaches 1.95 rad and the error 1e-4; the loop's gains α/2 = 0.005 1/s correct
    # a torque error slowly)
    assert (ds.switches.values == 0).all()
    for i in range(ds.sizes["ic"]):
        x1_0 = [float(ds[f"{a}_0"].values[i]) for a in ("theta", "s1", "y1")]
        values = _pair_values(ds, i)
        x_ref, scale, loop = _reference(art, level, law, values, x1_0)
        names = loop.state_names
        kin = x_ref[[names.index(a) for a in ("theta", "s1", "y1")]]
        got = np.array([ds[f"{a}_final"].values[0, i] for a in ("theta", "s1", "y1")])
        sc = scale[[names.index(a) for a in ("theta", "s1", "y1")]]
        diff = got - kin
        diff[0] = np.mod(diff[0] + np.pi, 2 * np.pi) - np.pi  # the file's θ is wrapped
        err = np.abs(diff) / sc
        print(f"{case} pair {i}: scaled error {err.max():.3g}")
        tol = LIMIT_TOL if case == "dynamic-limit" else TOL
        assert err.max() < tol, f"pair {i}: scaled error {err.max():.3g}"
        if case == "dynamic-limit":
            # The perturbed model itself, integrated adaptively (Tsit5; the kinks as steps it
            # shrinks at), meets the 1e-6: the RK4 sweep's 4.7e-5 is its step's error.
            pert = pj.Perturbation.make(torque_limit=values["torque_limit"],
                                        slip=values["slip"])
            traj = pj.simulate(loop.perturbed(pert), CURVATURE_PROFILE, jnp.asarray(x1_0),
                               T_FINAL, dt_save=T_FINAL, rtol=1e-11, atol=1e-13)
            x_ad = np.asarray(traj.x[-1])
            err_ad = np.abs(x_ad - x_ref) / scale
            print(f"{case} pair {i}: Tsit5 scaled error {err_ad.max():.3g}")
            assert err_ad.max() < TOL, f"pair {i}: Tsit5 scaled error {err_ad.max():.3g}"
    if case == "dynamic-limit":  # the limit was active, then released, on every pair
        assert (ds.saturation_time.values > 0).all()
        assert (ds.saturation_time.values < T_FINAL / 2).all()
    if "distribution" in CASES[case][1]:  # drawn per pair: the pairs differ
        assert np.unique(ds.perturbation_mass.values).size == ds.sizes["ic"]
        assert np.abs(ds.perturbation_mass.values).max() <= 0.3


@pytest.mark.parametrize("level", ["dynamic"])
def test_each_perturbation_matters(art, level):
    """Each field of the dynamic case moves the reference's final state by far more than TOL,
    so the comparison above could fail for any one of them."""
    values = {"mass": 0.3, "inertia": 0.3, "wheel_radius": 0.2, "half_track": 0.2,
              "torque_bias_R": 0.02, "torque_amplitude_L": 0.02, "torque_frequency_L": 0.5,
              "slip": -0.003, "torque_limit": 1.8}
    x1_0 = [-0.4, 0.1, -0.2]
    full, scale, loop = _reference(art, level, "pwapv", values, x1_0)
    for name in values:
        rest = {k: v for k, v in values.items() if k != name}
        x, _, _ = _reference(art, level, "pwapv", rest, x1_0)
        assert (np.abs(x - full) / scale).max() > 100 * TOL, name


def test_exp_motor_resolves_the_pole_a_motor_mismatch_leaves(art):
    """With R_a 10 % above the design value the law leaves the pole 0.1·R_a/L_a = 10³ 1/s:
    RK4 at dt = 0.01 s is unstable (dt·pole = 10), the exp-motor step (the pole held
    exactly) stays within EXP_TOL of scipy's Radau (measured 1.5e-3 over 3 s, 3.0e-3 over
    6 s: the torques collapse onto the fast pole's slow manifold, T ≈ (L_a/ΔR_a)·Ṫ_cmd,
    which the explicit stages resolve only to first order); and the sweep refuses rk4 at
    that step with the bound."""
    plant = pj.Plant.from_artifact(art)
    loop = pj.ClosedLoop.from_artifact(art, "actuator", DERIVATIVES).perturbed(
        Perturbation.make(R_a=0.1))
    prof = pj.CurvatureProfile(jnp.array([0.0, 3.0]), jnp.array([CURVATURE] * 2))
    x1_0 = jnp.array([0.3, 0.1, -0.2])
    x0 = np.asarray(loop.initial_state(x1_0, prof))
    ref = NumpyLoop(art, "exact")
    robot = Robot(art, {"R_a": 0.1})
    ts = np.linspace(0.0, 3.0, 31)
    sol = solve_ivp(lambda t, x: robot.rhs(t, x, "actuator",
                                           lambda y, tt: ref.voltages(y, CURVATURE, 0.0)[0],
                                           CURVATURE), (0.0, 3.0), x0, method="Radau",
                    rtol=1e-10, atol=1e-12, t_eval=ts)
    assert sol.success
    fast = pj.simulate(loop, prof, x1_0, 3.0, dt_save=0.1, method="exp-motor", dt=0.01)
    scale = np.abs(sol.y.T).max(axis=0)
    err = (np.abs(np.asarray(fast.x) - sol.y.T) / scale).max()
    print(f"exp-motor, R_a +10 %: scaled error {err:.3g}")
    assert err < EXP_TOL, f"scaled state error {err:.3g}"
    assert float(plant.R_a / plant.L_a) * 0.1 * 0.01 > 2.785  # RK4 would be unstable
    text = textwrap.dedent(BASE.format(level="actuator", law="pwapv", c=CURVATURE, dt=0.01,
                                       **IC)) + \
        "R_a = 0.1\n"
    with pytest.raises(pwapv.SweepInputError, match=r"'simulation.dt' = 0.01: must be <= "
                                                 r"0.00278 s with this motor mismatch"):
        pj.build_problem(pwapv.SweepConfig.from_dict(_toml(text)), art)


def _toml(text):
    import tomllib

    return tomllib.loads(text)


def test_draws_are_seeded_and_uniform():
    a = draw_perturbations(4000, 7, {"mass": 0.2, "R_a": 0.05}, "uniform", slip=0.01)
    b = draw_perturbations(4000, 7, {"mass": 0.2, "R_a": 0.05}, "uniform", slip=0.01)
    c = draw_perturbations(4000, 8, {"mass": 0.2, "R_a": 0.05}, "uniform", slip=0.01)
    np.testing.assert_array_equal(np.asarray(a.mass), np.asarray(b.mass))
    assert not np.array_equal(np.asarray(a.mass), np.asarray(c.mass))
    m = np.asarray(a.mass)
    # U[-w, w]: mean 0 ± 4σ/√n, standard deviation w/√3, support inside [-w, w]
    assert abs(m.mean()) < 4 * 0.2 / np.sqrt(3) / np.sqrt(m.size)
    assert abs(m.std() - 0.2 / np.sqrt(3)) < 0.01
    assert m.min() >= -0.2 and m.max() <= 0.2
    assert np.all(np.asarray(a.slip) == 0.01) and np.all(np.asarray(a.inertia) == 0)
    assert np.all(np.isinf(np.asarray(a.torque_limit)))
    fixed = draw_perturbations(3, 0, {"mass": -0.1}, "fixed")
    np.testing.assert_array_equal(np.asarray(fixed.mass), [-0.1] * 3)


BAD = [
    ("kinematic", "mass = 0.1", r"'perturbation.mass' = 0.1: must not be given at level "
                                r"\"kinematic\""),
    ("dynamic", "R_a = 0.1", r"'perturbation.R_a' = 0.1: must not be given at level "
                             r"\"dynamic\": the parameter enters only at level \"actuator\""),
    ("dynamic", "mass = 1.0", r"'perturbation.mass' = 1.0: must be a relative error in "
                              r"\(-1, 1\)"),
    ("dynamic", 'mass = -0.1\ndistribution = "uniform"',
     r"'perturbation.mass' = -0.1: must be a half-width in \[0, 1\)"),
    ("dynamic", 'distribution = "normal"', r"'perturbation.distribution' = 'normal'"),
    ("dynamic", "torque_bias = [1e-3, 2e-3, 3e-3]", r"'perturbation.torque_bias' = \[0.001, "
                                                    r"0.002, 0.003\]: must be a torque"),
    ("dynamic", "torque_amplitude = -1e-3", r"'perturbation.torque_amplitude' = -0.001: must "
                                            r"be an amplitude in \[0, 1000\]"),
    ("actuator", "torque_limit = 0.01", r"'perturbation.torque_limit' = 0.01: must not be "
                                        r"given unless level = \"dynamic\""),
    ("kinematic", "torque_bias = 1e-3", r"'perturbation.torque_bias' = 0.001: must not be "
                                        r"given at level \"kinematic\""),
    ("dynamic", "slip = 20.0", r"'perturbation.slip' = 20.0: must be a velocity within ±10"),
    ("dynamic", "masss = 0.1", r"'perturbation.masss' is unknown; did you mean 'mass'\?"),
]


@pytest.mark.parametrize("level, line, message", BAD)
def test_bad_perturbation_values_have_one_line_errors(level, line, message):
    text = textwrap.dedent(BASE.format(level=level, law="pwapv", c=CURVATURE, dt=0.01,
                                       **IC)) + \
        line + "\n"
    with pytest.raises(pwapv.SweepInputError, match=message) as err:
        pwapv.SweepConfig.from_dict(_toml(text))
    assert "\n" not in str(err.value)


def test_no_perturbation_keeps_the_stored_config_and_the_loop(art):
    """Without `[perturbation]` the stored config has no such section (files of earlier
    versions still resume) and the loop and problem carry no perturbation."""
    text = textwrap.dedent(BASE.format(level="dynamic", law="pwapv", c=CURVATURE, dt=0.01,
                                       **IC))
    text = text.replace("[perturbation]\n", "")
    cfg = pwapv.SweepConfig.from_dict(_toml(text))
    assert "perturbation" not in cfg.to_json() and not cfg.perturbed
    problem = pj.build_problem(cfg, art)
    assert problem.perturbations is None and problem.loop.perturbation is None


def test_perturbed_loop_needs_the_time(art):
    loop = pj.ClosedLoop.from_artifact(art, "dynamic").perturbed(Perturbation.make(slip=0.1))
    with pytest.raises(ValueError, match="needs the time t"):
        loop.field(jnp.zeros(5), 0.0, 0.0)
    with pytest.raises(ValueError, match="relative error > -1"):
        Perturbation.make(mass=-1.0)


def test_virtual_target_loop_takes_the_perturbation(art):
    """The virtual-target artifact's loop: the perturbed field differs from the design one by
    the closed forms (slip on ẏ1; u̇, ṙ scaled by 1/(1 + e) under a mass/inertia error at the
    same torques), and `evaluate` with per-pair perturbations equals `simulate` (RK4) of each
    pair's perturbed loop."""
    vt = pwapv.load_artifact(DATA / "thesis_vt_controller.json")
    prof = pj.CurvatureProfile(jnp.array([0.0, 4.0]), jnp.array([CURVATURE] * 2))
    dyn = pj.ClosedLoop.from_artifact(vt, "dynamic", "exact")
    assert dyn.target.designed
    x = jnp.array([0.09, 0.02, 0.2, 0.1, -0.1, 0.05])
    base = np.asarray(dyn.vector_field(1.0, x, prof))
    pert = np.asarray(dyn.perturbed(Perturbation.make(mass=0.25, inertia=-0.2, slip=0.003))
                      .vector_field(1.0, x, prof))
    np.testing.assert_allclose(pert[:2], base[:2] / np.array([1.25, 0.8]), rtol=1e-12)
    np.testing.assert_allclose(pert[2:], base[2:] + np.array([0, 0, 0.003, 0]), atol=1e-15)
    kin = pj.ClosedLoop.from_artifact(vt, "kinematic")
    pairs = draw_perturbations(2, 3, {}, "fixed", slip=0.002)
    pairs = dataclasses.replace(pairs, slip=jnp.array([0.002, -0.004]))
    x0s = np.array([[0.2, 0.1, -0.1], [-0.1, 0.0, 0.15]])
    settings = pj.EvalSettings.make(4.0, 0.05, 0.5, window=1.0)
    m = pj.evaluate(kin, pj.stack_profiles([prof]), x0s, np.zeros(2, int), settings,
                    chunk_size=2, perturbations=pairs)
    for b in range(2):
        tr = pj.simulate(kin.perturbed(pairs[b]), prof, x0s[b], 4.0, dt_save=0.5,
                         method="rk4", dt=0.05)
        np.testing.assert_allclose([m["theta_final"][b], m["s1_final"][b], m["y1_final"][b]],
                                   np.asarray(tr.x)[-1, :3], atol=1e-12)
    assert abs(m["y1_final"][0] - m["y1_final"][1]) > 1e-3

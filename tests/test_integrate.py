"""The fast fixed-step paths (RK4, exp-motor, dopri8) against the diffrax Tsit5 reference and,
for the saturated actuator level, against an independent numpy model integrated by scipy's
stiff solvers (Radau, LSODA)."""

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import NumpyLoop

import pwapv
import pwapv_jax as pj


DATA = Path(__file__).parent / "data"
# RK4 at dt = 0.01 s against Tsit5 at rtol = 1e-9, atol = 1e-11, over the first 70 s of the
# thesis scenario from θ = π (θ sweeps from π to 0 across four facets; the first arc, the
# second arc's start and their ramps). Each facet crossing costs RK4 a local error of order
# dt·|jump of the field|, so the agreement is first order there, not fourth (a knot of c(t)
# inside a step no longer does: the step is split there, `_integrate._split_at_knot`).
# Measured with the demo controller before that split: 3.1e-4 (kinematic), 3.0e-4
# (dynamic), 1.3e-4 (actuator), the same over the full 250 s.
# The tolerance is on every state, absolute, in the level's units (rad, m, m/s, rad/s, N·m).
RK4_DT = 0.01
AGREE_TOL = {"kinematic": 2e-3, "dynamic": 2e-3, "actuator": 2e-3}


@pytest.fixture(autouse=True)
def _release_compiled_code_per_test():
    """Drop JAX's compiled executables after each test: each test here compiles an
    actuator-level program of its own (none is shared), and kept for the whole module they
    made this file's process the largest of the slow tier."""
    yield
    jax.clear_caches()


@pytest.fixture(scope="module")
def parts():
    art = pwapv.load_artifact(DATA / "jax_demo_controller.json")
    return pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)


@pytest.mark.slow
@pytest.mark.parametrize("level", ["kinematic", "dynamic", "actuator"])
def test_rk4_agrees_with_tsit5_on_thesis_scenario(parts, level):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, level, "thesis")
    prof = pj.thesis_profile()
    x0 = jnp.array([np.pi, 0.0, 0.0])
    ref = pj.simulate(loop, prof, x0, 70.0, dt_save=0.5, rtol=1e-9, atol=1e-11)
    fast = pj.simulate(loop, prof, x0, 70.0, dt_save=0.5, method="rk4", dt=RK4_DT)
    assert bool(ref.success) and bool(fast.success)
    np.testing.assert_allclose(np.asarray(fast.t), np.asarray(ref.t), atol=1e-12)
    err = np.abs(np.asarray(fast.x) - np.asarray(ref.x)).max()
    assert err < AGREE_TOL[level], f"max state difference {err:.3g}"
    # and the trajectories are far from trivial: θ goes from π to about 0
    assert np.ptp(np.asarray(ref.x)[:, -3]) > 2.5
    np.testing.assert_array_equal(np.asarray(fast.region)[-20:], np.asarray(ref.region)[-20:])


@pytest.mark.slow
def test_rk4_is_fourth_order_on_smooth_loop(parts):
    """Inside one region with constant curvature the field is smooth: error ∝ dt⁴."""
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "kinematic")
    prof = pj.CurvatureProfile(jnp.array([0.0, 100.0]), jnp.array([0.4, 0.4]))
    x0 = jnp.array([0.3, 0.1, -0.1])
    ref = pj.solve_reference(loop, prof, x0, jnp.array([0.0, 10.0]), rtol=1e-12, atol=1e-14)
    assert np.all(np.asarray(ref.region) == 2)
    errs = []
    for dt in (1.0, 0.5):
        out = pj.solve_rk4(loop, prof, x0, 0.0, dt, int(round(10.0 / dt)), 1)
        errs.append(np.abs(np.asarray(out.x[-1]) - np.asarray(ref.x[-1])).max())
    assert 10 < errs[0] / errs[1] < 24, errs  # 2⁴ = 16


# (method, the two steps [s], the error ratio's bounds): 2⁴ = 16 for RK4, 2⁸ = 256 for dopri8
# (measured 630 at the actuator level: dt = 1 s is not yet asymptotic; above 2⁷ either way)
ORDER_CASES = {"rk4": ((0.1, 0.05), 10, 24), "dopri8": ((1.0, 0.5), 120, 1000)}


@pytest.mark.slow
# dopri8 at the dynamic level, which reads ċ as the actuator level does: its actuator-level
# program (13 stages, twice at a split step, and the evaluator's) took 3 min to compile
@pytest.mark.parametrize(("level", "method"), [("kinematic", "rk4"), ("actuator", "rk4"),
                                               ("kinematic", "dopri8"), ("dynamic", "dopri8")])
def test_fixed_steps_keep_their_order_across_knots_inside_steps(parts, level, method):
    """Knots of c(t) off the step grid: c has a kink there and ċ (which the dynamic and
    actuator laws read) a jump. RK4 and dopri8 split a step at a knot (`_split_at_knot`), so
    the error still falls as dt⁴ (dt⁸); one step over the knot would cost an error of order
    dt (measured before the split: halving dt cut RK4's actuator-level error by 1.0 to 2)."""
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, level, "thesis", k_vel=1.0, k_torque=1.0)
    # ramps between arcs, every knot strictly inside a step of 1, 0.5, 0.1, 0.05 and 0.025 s
    knots = np.array([0.0, 2.013, 3.0071, 7.2213, 8.4117, 14.0])
    prof = pj.CurvatureProfile(jnp.asarray(knots), jnp.array([0.0, 0.0, 0.8, 0.8, -0.3, -0.3]))
    x0 = jnp.array([0.3, 0.1, -0.1])
    ts = jnp.linspace(0.0, 12.0, 13)
    full = loop.initial_state(x0, prof)
    ref = pj.solve_reference(loop, prof, full, ts, rtol=1e-12, atol=1e-14, max_steps=400_000)
    (dt1, dt2), lo, hi = ORDER_CASES[method]
    errs = []
    for dt in (dt1, dt2):
        out = pj.solve_rk4(loop, prof, full, 0.0, dt, 12, int(round(1.0 / dt)), method)
        errs.append(np.abs(np.asarray(out.x) - np.asarray(ref.x)).max())
    assert lo < errs[0] / errs[1] < hi, errs
    # and the same step from the evaluator's stage tables: the batch of one profile
    settings = pj.EvalSettings.make(12.0, dt2, 1.0, window=1.0, method=method)
    got = pj.evaluate(loop, pj.stack_profiles([prof]), np.asarray(x0)[None], np.zeros(1, int),
                      settings, chunk_size=1)
    one = pj.solve_rk4(loop, prof, full, 0.0, dt2, 12, int(round(1.0 / dt2)), method)
    x1 = np.asarray(loop.kinematic_state(one.x[-1]))
    np.testing.assert_allclose([got["theta_final"][0], got["s1_final"][0], got["y1_final"][0]],
                               [np.pi - np.mod(np.pi - x1[0], 2 * np.pi), x1[1], x1[2]],
                               rtol=0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("level", ["kinematic", "actuator"])
def test_dopri8_is_diffrax_dopri8_at_a_fixed_step(parts, level):
    """On a profile without knots, dopri8 is diffrax's own Dopri8 stepped on the same grid
    (`StepTo`; its stepping code, not ours), to rounding."""
    import diffrax

    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, level, "thesis", k_vel=1.0, k_torque=1.0)
    prof = pj.CurvatureProfile(jnp.array([0.0, 30.0]), jnp.array([0.3, 0.3]))
    full = loop.initial_state(jnp.array([0.4, -0.2, 0.1]), prof)
    ours = pj.solve_rk4(loop, prof, full, 0.0, 0.5, 20, 2, "dopri8")
    theirs = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: loop.vector_field(t, y, args)), diffrax.Dopri8(),
        t0=0.0, t1=20.0, dt0=None, y0=full, args=prof,
        saveat=diffrax.SaveAt(ts=jnp.arange(21.0)),
        stepsize_controller=diffrax.StepTo(ts=jnp.arange(41.0) * 0.5), max_steps=64)
    # rounding only: measured 3.3e-12 of each component's scale at the actuator level after
    # 40 steps (a wrong stage would differ by about the method's error, 4e-8 at this step on
    # the benchmark's thesis runs)
    scale = np.abs(np.asarray(theirs.ys)).max(axis=0) + 1e-3
    np.testing.assert_allclose(np.asarray(ours.x) / scale, np.asarray(theirs.ys) / scale,
                               rtol=0, atol=1e-10)


def test_real_stability_and_order_of_the_tableaus():
    """RK4's real stability interval is the known 2.785 (contract); the stability function
    of dopri8 agrees with exp(z) through z⁸ (an 8th-order method)."""
    from math import factorial

    from pwapv_contract import RK4_REAL_STABILITY
    from pwapv_jax._integrate import _tableau

    assert abs(pj.real_stability("rk4") - RK4_REAL_STABILITY) < 1e-3
    c, a, b = _tableau("dopri8")
    s = len(c)
    A = np.zeros((s, s))
    for i, row in enumerate(a):
        if row is not None:
            A[i + 1, : len(row)] = row
    v, coeffs = np.ones(s), []
    for _ in range(9):
        coeffs.append(np.asarray(b) @ v)  # bᵀA^k1: the coefficient of z^(k+1)
        v = A @ v
    np.testing.assert_allclose(coeffs[:8], [1 / factorial(k + 1) for k in range(8)],
                               rtol=1e-12)
    assert 3 < pj.real_stability("dopri8") < 7
    # exp-motor integrates the motor pole exactly: no such bound, and asking is an error
    assert pj.EXPLICIT_METHODS == ("rk4", "dopri8")
    with pytest.raises(ValueError, match="expected an explicit method, one of rk4, dopri8, "
                                         "found 'exp-motor'"):
        pj.real_stability("exp-motor")


@pytest.mark.slow
def test_reference_reports_exhausted_budget(parts):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "kinematic")
    prof = pj.thesis_profile()
    out = pj.solve_reference(loop, prof, jnp.array([np.pi, 0.0, 0.0]), jnp.linspace(0, 100, 5),
                             max_steps=10)
    assert not bool(out.success)


def test_simulate_argument_errors(parts):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "kinematic")
    prof = pj.thesis_profile()
    with pytest.raises(ValueError, match="t_final > t0"):
        pj.simulate(loop, prof, jnp.zeros(3), 0.0)
    with pytest.raises(ValueError, match="dt: expected a step that divides dt_save"):
        pj.simulate(loop, prof, jnp.zeros(3), 1.0, method="rk4", dt=0.03, dt_save=0.1)
    with pytest.raises(ValueError, match="expected method"):
        pj.simulate(loop, prof, jnp.zeros(3), 1.0, method="euler")


@pytest.mark.slow
def test_reference_batches_with_traced_jump_times(parts):
    """vmap over profiles: the knots (jump_ts) are traced, and members still agree."""

    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "kinematic")
    profs = [pj.random_profile(s, 30.0, -1.0, 1.0, 2.0, n_pieces=3) for s in (0, 1)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *profs)
    ts = jnp.linspace(0.0, 30.0, 7)
    x0 = jnp.array([1.0, 0.1, 0.2])
    batch = jax.jit(jax.vmap(lambda p: pj.solve_reference(loop, p, x0, ts).x))(stacked)
    for k, p in enumerate(profs):
        one = pj.solve_reference(loop, p, x0, ts).x
        np.testing.assert_allclose(np.asarray(batch[k]), np.asarray(one), rtol=1e-9, atol=1e-9)


# ---- exp-motor: the saturated actuator level against an independent stiff reference --------

# A profile with a straight start, an arc and a reversal (knots at 1, 1.5, 3, 3.5 s).
SAT_T = np.array([0.0, 1.0, 1.5, 3.0, 3.5, 6.0])
SAT_C = np.array([0.0, 0.0, 1.0, 1.0, -1.0, -1.0])
# Saturated runs: exp-motor at dt = 0.01 s over 6 s with V_max = 8 V. From θ = 1.2 rad the
# free loop peaks at 20.3 V: both wheels start clipped, relax onto the clip and leave it.
# Scaled error: max over samples and states of |x − x_ref| / max_t |x_ref| per state.
# Measured against Radau (rtol 1e-10) from θ = 1.2 rad: 6.0e-4 (dt = 0.01), 1.2e-3
# (dt = 0.02); RK4 needs dt = 2e-4 for 4.4e-4 and is unstable at 2.5e-4 (0.29).
SAT_VMAX = 8.0
SAT_TOL = 1e-3


@pytest.fixture(scope="module")
def artifact():
    return pwapv.load_artifact(DATA / "jax_demo_controller.json")


@pytest.mark.slow
@pytest.mark.parametrize("v_max", [SAT_VMAX, 1e6])
def test_numpy_actuator_model_matches_field(artifact, parts, v_max):
    """The independent numpy model is the same loop (clipped and free voltages; the last two
    times lie on ramps of c, where ċ enters the law)."""
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "actuator", "exact", v_max=v_max)
    ref = NumpyLoop(artifact, "exact", v_max=v_max)
    prof = pj.CurvatureProfile(jnp.asarray(SAT_T), jnp.asarray(SAT_C))
    rng = np.random.default_rng(1)
    clipped = []
    for k in range(10):
        x = np.concatenate([rng.normal(size=2) * 0.5, [0.1 + 0.02 * rng.normal()],
                            rng.normal(size=1), rng.uniform(-3, 3, 1), rng.normal(size=2)])
        t = rng.uniform(0, 6) if k < 8 else (1.25, 3.25)[k - 8]
        V = ref.voltages(x, np.interp(t, SAT_T, SAT_C), 0.0)[0]
        clipped.append(np.abs(V).max() > v_max)
        np.testing.assert_allclose(np.asarray(loop.vector_field(t, jnp.asarray(x), prof)),
                                   ref.rhs("actuator", t, x, SAT_T, SAT_C), rtol=1e-9,
                                   atol=1e-9)
    assert any(clipped) == (v_max == SAT_VMAX)


@pytest.mark.slow
def test_exp_motor_is_rk4_where_nothing_clips(parts):
    """With a limit never reached the exponential step is classical RK4 (to rounding) in
    every step that stays in one PWAPV region; a step across a region facet is taken again
    in sub-steps (`_exp_motor`), and there it is closer to RK4 at the sub-step than to RK4
    at the step. Checked step by step along the RK4 trajectory."""

    from pwapv_jax._integrate import fixed_step, SWITCH_SUBSTEPS

    ctl, plant = parts
    # "thesis" derivatives: both methods step the same field, whichever law it holds, and
    # its three actuator-level programs compile in about half the time of the "exact" law's
    loop = pj.ClosedLoop.build(ctl, plant, "actuator", "thesis", v_max=1e6)
    prof = pj.CurvatureProfile(jnp.asarray(SAT_T), jnp.asarray(SAT_C))
    dt = 0.01
    a = pj.simulate(loop, prof, jnp.array([1.2, 0.2, -0.3]), 6.0, dt_save=dt, method="rk4",
                    dt=dt)
    ts, xs = a.t[:-1], a.x[:-1]

    # RK4 in n steps of h from each state: one program for n = 1 (the step) and
    # n = SWITCH_SUBSTEPS (the sub-steps), each compiled apart from the exponential step (an
    # actuator-level step is a large program; compiled together, or unrolled, the steps
    # multiplied this test's compile time)
    @jax.jit
    @functools.partial(jax.vmap, in_axes=(0, 0, None, None))
    def rk4(t, x, n, h):
        return jax.lax.fori_loop(0, n, lambda j, y: fixed_step(loop, prof, t + j * h, y, h,
                                                                "rk4"), x)

    e = np.asarray(jax.jit(jax.vmap(lambda t, x: fixed_step(loop, prof, t, x, dt,
                                                              "exp-motor")))(ts, xs))
    r = np.asarray(rk4(ts, xs, 1, dt))
    fine = np.asarray(rk4(ts, xs, SWITCH_SUBSTEPS, dt / SWITCH_SUBSTEPS))
    region = np.asarray(a.region)
    assert not np.asarray(a.saturated).any()
    same = region[:-1] == region[1:]
    assert same.sum() > 0.9 * len(same) and (~same).sum() >= 1
    # to rounding: the same formulas (`_etd_rk4` takes RK4's where λ = 0)
    np.testing.assert_allclose(e[same], r[same], rtol=0, atol=1e-12)
    # across a facet: the sub-stepped result, nearer RK4 at dt/SWITCH_SUBSTEPS than RK4 at dt
    far = np.abs(e[~same] - fine[~same]).max(axis=1)
    assert np.all(far < 0.5 * np.abs(r[~same] - fine[~same]).max(axis=1))


@pytest.mark.parametrize("k", [1, 2, 3])
def test_phi_functions_match_their_definition(k):
    """φ_k(z) = Σ_j z^j/(j+k)!, summed in exact rationals (400 terms), across the series and
    closed-form branches of `_phi` (they meet at |z| = 1)."""
    import math
    from fractions import Fraction

    from pwapv_jax._integrate import _phi

    zs = np.array([-100.0, -3.0, -1.0001, -0.9999, -0.3, -1e-8, 0.0, 0.5])
    got = np.asarray(_phi(jnp.asarray(zs), k))
    for z, g in zip(zs, got, strict=True):
        want = float(sum(Fraction(z) ** j / math.factorial(j + k) for j in range(400)))
        assert g == pytest.approx(want, rel=1e-13)


def test_dead_zone_and_clip_closed_form():
    """`actuator`: no output for |V| ≤ d, V ∓ d beyond, clipped at ±V_max; frozen where the
    output does not follow V."""
    from pwapv_jax._model import actuator

    V = jnp.array([-9.0, -3.0, -0.5, 0.0, 0.7, 1.5, 6.5, 20.0])
    out, frozen = actuator(V, 5.0, 1.0)
    np.testing.assert_allclose(np.asarray(out), [-5.0, -2.0, 0.0, 0.0, 0.0, 0.5, 5.0, 5.0])
    assert np.asarray(frozen).tolist() == [True, False, True, True, True, False, True, True]


def test_exp_motor_needs_the_actuator_level(parts):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "dynamic")
    with pytest.raises(ValueError, match=r"integrator 'exp-motor': expected the PWAPV loop at "
                                         r"level 'actuator'.*found ClosedLoop at level "
                                         r"'dynamic'"):
        pj.simulate(loop, pj.thesis_profile(), jnp.zeros(3), 1.0, method="exp-motor")
    with pytest.raises(ValueError, match=r"dead_zone: expected a width >= 0 V, found -1"):
        pj.ClosedLoop.build(ctl, plant, "actuator", dead_zone=-1.0)
    with pytest.raises(ValueError, match=r"v_max and dead_zone act on the voltages"):
        pj.ClosedLoop.build(ctl, plant, "dynamic", v_max=5.0)


@pytest.mark.slow
def test_exp_motor_batch_meets_stiff_reference_and_runs_as_alone(artifact, parts):
    """A batch of saturated trajectories at dt = 0.01 s, its branches taken for the whole
    batch (`batch_axis`), against scipy's LSODA on the numpy model (≤ 1e-3 scaled), and each
    member the same as when it runs alone (≤ 1e-12). The last member starts with both wheels
    clipped, relaxes onto the clip and leaves it (`SAT_VMAX`); `pj.simulate`'s exp-motor
    path under a clip is tests/test_simulate_cli.py's.

    "Alone" is a batch of copies of that member: a branch taken when any member needs it is
    then exactly the member's own, and the batch keeps its shape, so the program compiles once
    (an actuator-level exp-motor program takes minutes to compile on 2 cores). LSODA
    (stiff-switching, rtol 1e-10) is the reference: on the first three trajectories it
    agreed with Radau to 2.6e-9 scaled, at a fifth of Radau's time."""

    from pwapv_jax._integrate import solve_rk4

    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "actuator", "exact", v_max=SAT_VMAX)
    prof = pj.CurvatureProfile(jnp.asarray(SAT_T), jnp.asarray(SAT_C))
    x0s = jnp.stack([loop.initial_state(jnp.asarray(x), prof) for x in
                     ([-1.0, 0.1, 0.2], [1.4, -0.2, 0.1], [0.9, 0.3, -0.2],
                      [1.2, 0.2, -0.3])])
    run = jax.jit(jax.vmap(lambda x: solve_rk4(loop, prof, x, 0.0, 0.01, 60, 10, "exp-motor",
                                               batch_axis="b").x, axis_name="b"))
    batch = np.asarray(run(x0s))
    ts = np.linspace(0.0, 6.0, 61)
    ref = NumpyLoop(artifact, "exact", v_max=SAT_VMAX)
    saturated = []
    for k in range(len(x0s)):
        alone = np.asarray(run(jnp.broadcast_to(x0s[k], x0s.shape)))
        np.testing.assert_array_equal(alone[1:], np.broadcast_to(alone[0], alone[1:].shape))
        np.testing.assert_allclose(batch[k], alone[0], rtol=0, atol=1e-12)
        expected = ref.solve("actuator", np.asarray(x0s[k]), SAT_T, SAT_C, ts, method="LSODA",
                             rtol=1e-10, atol=1e-12)
        err = (np.abs(batch[k] - expected) / np.abs(expected).max(axis=0)).max()
        assert err < SAT_TOL, f"trajectory {k}: scaled state error {err:.3g}"
        slope = np.diff(SAT_C) / np.diff(SAT_T)
        c_dot = slope[np.minimum(np.searchsorted(SAT_T, ts, side="right") - 1, slope.size - 1)]
        V = np.array([ref.voltages(x, np.interp(t, SAT_T, SAT_C), cd)[0]
                      for t, x, cd in zip(ts, expected, c_dot, strict=True)])
        saturated.append(np.abs(V).max(axis=1) > SAT_VMAX)
    # the members clip at different times, so that a branch one of them needs is taken for
    # another that does not
    assert any((a != b).any() for a, b in zip(saturated, saturated[1:], strict=False))
    assert saturated[-1][0] and not saturated[-1][-1]  # it entered and left the clip


def test_eval_settings_name_the_fixed_step_methods():
    with pytest.raises(ValueError, match=r"EvalSettings\.method: expected one of rk4, "
                                         r"exp-motor, dopri8, found 'euler'"):
        pj.EvalSettings.make(10.0, 0.05, 0.5, method="euler")

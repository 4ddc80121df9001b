"""The fast fixed-step RK4 path against the diffrax Tsit5 reference."""

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import pwapv
import pwapv_jax as pj


DATA = Path(__file__).parent / "data"
# RK4 at dt = 0.01 s against Tsit5 at rtol = 1e-9, atol = 1e-11, over the first 70 s of the
# thesis scenario from θ = π (θ sweeps from π to 0 across four facets; the first arc, the
# second arc's start and their ramps). Each facet crossing and each knot costs RK4 a local
# error of order dt·|jump of the field|, so the agreement is first order there, not fourth.
# Measured with the demo controller: 3.1e-4 (kinematic), 3.0e-4 (dynamic), 1.3e-4
# (actuator), the same over the full 250 s.
# The tolerance is on every state, absolute, in the level's units (rad, m, m/s, rad/s, N·m).
RK4_DT = 0.01
AGREE_TOL = {"kinematic": 2e-3, "dynamic": 2e-3, "actuator": 2e-3}


@pytest.fixture(scope="module")
def parts():
    art = pwapv.load_artifact(DATA / "jax_demo_controller.json")
    return pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)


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


def test_reference_batches_with_traced_jump_times(parts):
    """vmap over profiles: the knots (jump_ts) are traced, and members still agree."""
    import jax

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

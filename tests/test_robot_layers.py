"""The pieces the closed loops add for a robot that is not its model, checked against closed
forms: the speed-first torque budget, the anti-windup of the outer integrators, the small
SPD inverse that a steering state with integral action needs, the course-over-ground angle.
(The loops with these pieces against a numpy reference: tests/test_target.py.)"""

import math
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import pwapv_jax as pj
from pwapv_jax._closed_loop import hold_outer_integrators, speed_first
from pwapv_jax._controller import _inv


@pytest.mark.parametrize("T, budget, expected", [
    ([1.5, -0.5], 1.0, [1.0, 0.0]),     # common 0.5 kept, turning cut from 1.0 to 0.5
    ([-0.2, 1.4], 1.0, [0.2, 1.0]),     # common 0.6, turning −0.8 cut to −0.4
    ([2.0, 2.0], 1.0, [2.0, 2.0]),      # common beyond the budget: kept, no turning to cut
    ([2.5, 1.5], 1.0, [2.0, 2.0]),      # ... and the turning is cut to 0
    ([0.3, 0.1], 1.0, [0.3, 0.1]),      # within the budget: unchanged
    ([0.3, 0.1], math.inf, [0.3, 0.1]),
])
def test_speed_first_keeps_the_common_part(T, budget, expected):
    out = np.asarray(speed_first(jnp.asarray(T), jnp.asarray(budget)))
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-15)


def test_speed_first_is_the_torque_itself_to_the_bit_when_within_budget():
    rng = np.random.default_rng(0)
    for _ in range(200):
        T = rng.uniform(-3, 3, 2)
        b = rng.uniform(0.1, 3)
        out = np.asarray(speed_first(jnp.asarray(T), jnp.asarray(b)))
        common, diff = (T[0] + T[1]) / 2, (T[0] - T[1]) / 2
        if abs(diff) <= max(b - abs(common), 0.0):
            assert np.array_equal(out, T)
        else:  # the common part is kept, the wheels end on the budget (or common alone)
            np.testing.assert_allclose(out.sum() / 2, common, rtol=0, atol=1e-14)
            assert np.max(np.abs(out)) <= max(b, abs(common)) + 1e-14


def _loop(n, level="actuator", estimate=True):
    ctl = pj.PWAPVController.from_artifact(pj.demo_artifact())
    if n == 4:
        pad = jnp.zeros((ctl.M, 1, 1))
        Q0 = jnp.eye(4).at[:3, :3].set(ctl.Q0)
        ctl = eqx.tree_at(lambda c: (c.Q0, c.Q1, c.Y0, c.Y1), ctl,
                          (Q0, jnp.zeros((4, 4)).at[:3, :3].set(ctl.Q1),
                           jnp.concatenate([ctl.Y0, pad], 2), jnp.concatenate([ctl.Y1, pad], 2)))
    return pj.ClosedLoop.build(ctl, pj.Plant.thesis(), level, "exact",
                               target=pj.Target.make("soeanto", 0.5, M=ctl.M, n=n),
                               estimate_gains=1.0 if estimate else None)


@pytest.mark.parametrize("n, estimate, held", [(4, True, ("z", "du_hat", "dr_hat")),
                                              (3, True, ("du_hat", "dr_hat")),
                                              (4, False, ("z",)), (3, False, ())])
def test_outer_integrators_hold_while_clipped(n, estimate, held):
    loop = _loop(n, estimate=estimate)
    names = loop.state_names[2:loop._core]  # x2's names
    rates = jnp.arange(1.0, len(names) + 1.0)
    free = np.asarray(hold_outer_integrators(loop, rates, jnp.asarray(False)))
    np.testing.assert_array_equal(free, np.asarray(rates))
    out = np.asarray(hold_outer_integrators(loop, rates, jnp.asarray(True)))
    expected = [0.0 if name in held else r for name, r in zip(names, np.asarray(rates))]
    np.testing.assert_array_equal(out, expected)


def test_small_spd_inverse_is_numpys():
    rng = np.random.default_rng(1)
    for n in (2, 4, 5):
        A = rng.standard_normal((n, n))
        Q = A @ A.T + n * np.eye(n)
        np.testing.assert_allclose(np.asarray(_inv(jnp.asarray(Q))), np.linalg.inv(Q),
                                   rtol=1e-12, atol=1e-14)


def test_layout_errors():
    with pytest.raises(ValueError, match=r"the disturbance estimate acts in the torque law"):
        _loop(3, level="kinematic")
    ctl = pj.PWAPVController.from_artifact(pj.demo_artifact())
    with pytest.raises(ValueError, match=r"disturbance estimate needs derivatives 'exact'"):
        pj.ClosedLoop.build(ctl, pj.Plant.thesis(), "dynamic", "thesis", estimate_gains=1.0)
    with pytest.raises(ValueError, match=r"expected a controller with n = 3 states"):
        Q = jnp.eye(2)
        pj.ClosedLoop.build(eqx.tree_at(lambda c: (c.Q0, c.Q1, c.Y0, c.Y1), ctl,
                                        (Q, Q, ctl.Y0[:, :, :2], ctl.Y1[:, :, :2])),
                            pj.Plant.thesis())


DATA = Path(__file__).resolve().parent / "data"


def _artifact(name):
    from pwapv_contract import load_artifact

    return load_artifact(DATA / name)


@pytest.mark.slow
def test_under_a_slip_the_integral_design_ends_on_the_path_at_the_crab_angle():
    """Kinematic level, straight path, a constant slip d = 10 mm/s at u = 0.1 m/s. The rest
    point in closed form: θ* = −asin(d/u) (ẏ1 = u·sin θ + d = 0), s1 = 0; the design with
    the integral has y1 = 0 there, the one without y1* = −K_θ·θ*/K_y (its central slab's gains
    at c = 0, where k_i = 0). So the course heading converges for the first only, and the
    body heading (|θ*| = 0.1 > 0.05 rad) for neither."""
    d, u = 0.01, 0.1
    theta_star = -math.asin(d / u)
    x0s = np.array([[0.3, 0.3, -0.3], [-0.2, -0.2, 0.3], [0.1, 0.5, 0.2]])
    profiles = pj.stack_profiles([pj.CurvatureProfile(jnp.array([0.0, 2000.0]),
                                                      jnp.zeros(2))])
    out = {}
    for name in ("thesis_vt_integral_controller.json", "thesis_vt_controller.json"):
        art = _artifact(name)
        loop = pj.ClosedLoop.from_artifact(art, "kinematic", "exact").perturbed(
            pj.Perturbation.make(slip=d))
        ctl = loop.controller
        K = np.asarray(ctl.gains(0.0, ctl.istar)[0])[0]
        for heading in ("body", "course"):
            settings = pj.EvalSettings.make(1500.0, 0.05, 5.0, window=100.0, heading=heading)
            m = pj.evaluate(loop, profiles, x0s, np.zeros(3, int), settings, chunk_size=4)
            out[name, heading] = m
        np.testing.assert_allclose(out[name, "body"]["theta_final"], theta_star, atol=1e-6)
        np.testing.assert_allclose(out[name, "body"]["s1_final"], 0.0, atol=1e-6)
        y1_star = 0.0 if ctl.n == 4 else -K[0] * theta_star / K[2]
        np.testing.assert_allclose(out[name, "body"]["y1_final"], y1_star, atol=1e-3)
        assert not np.any(out[name, "body"]["converged"])
    assert abs(y1_star) > 0.1  # the design without the integral: a real offset
    assert np.all(out["thesis_vt_integral_controller.json", "course"]["converged"])
    assert not np.any(out["thesis_vt_controller.json", "course"]["converged"])

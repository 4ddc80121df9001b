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
    th, s1, y1 = x1
    sd = u * math.cos(th) + k1 * s1
    y1dot = u * math.sin(th) - c * sd * s1
    d = -ta * math.tanh(kd * y1)
    ddot = -ta * kd * (1 - math.tanh(kd * y1) ** 2) * y1dot
    ratio = math.cos(d) if th == d else (math.sin(th) - math.sin(d)) / (th - d)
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

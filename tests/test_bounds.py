"""Problem 3.2: the bounds hold at the samples; the dense check measures containment."""

import cvxpy as cp
import numpy as np
import pytest

import synthesis


@pytest.fixture(scope="module")
def fitted():
    cfg = synthesis.preset("thesis")
    model = synthesis.build_pwa_model(cfg)
    return cfg, model, synthesis.build_bounds(cfg, model)


def test_bounds_hold_at_every_sample(fitted):
    # The split of (3.19) at each sample satisfies (3.20) and (3.21), checked by eigenvalues.
    cfg, model, b = fitted
    assert b.record.ok
    thetas = model.samples
    region = model.region_of(thetas)
    e = model.error(thetas)
    for t, i, ek in zip(thetas, region, e):
        if i == model.istar:
            d = ek / t if t != 0 else np.zeros(3)
            da = np.zeros(3)
        else:
            d = (t ** np.arange(cfg.approximation.poly_order + 1)) @ b.poly[i]
            da = ek - t * d
        dA = np.zeros((3, 3))
        dA[:, 0] = d
        np.testing.assert_allclose(dA @ np.array([t, 0, 0]) + da, ek, atol=1e-14)
        scale = 1e-7
        assert np.linalg.eigvalsh(b.W_A[i] - dA.T @ dA).min() > -scale
        assert np.linalg.eigvalsh(b.W_a[i] - np.outer(da, da)).min() > -scale
    assert all(b.containment["sample_contained"])


def reference_gauge(e, r, W_a):
    """Smallest gamma with e = v + U_a delta, |v| <= gamma r, |delta| <= gamma (an SOCP)."""
    lam, V = np.linalg.eigh(W_a)
    U = (V * np.sqrt(np.clip(lam, 0, None))) @ V.T
    g, v, dl = cp.Variable(), cp.Variable(3), cp.Variable(3)
    prob = cp.Problem(cp.Minimize(g), [e == v + U @ dl, cp.norm(v) <= g * r, cp.norm(dl) <= g])
    prob.solve(solver="CLARABEL")
    return g.value if prob.status == "optimal" else np.inf


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gauge_against_socp(seed):
    rng = np.random.default_rng(seed)
    Wa = np.diag([0.0, rng.uniform(1e-4, 1e-3), rng.uniform(1e-4, 1e-3)])
    e = np.column_stack([np.zeros(6), rng.normal(0, 0.02, (6, 2))])
    r = rng.uniform(0.0, 0.02, 6)
    got = synthesis.containment_gauge(e, r, Wa)
    ref = np.array([reference_gauge(ek, rk, Wa) for ek, rk in zip(e, r)])
    np.testing.assert_allclose(got, ref, rtol=1e-5)


def test_gauge_infinite_when_nothing_can_hold_it():
    # W_a has no e_0 direction and r = 0: an error along e_0 is never contained.
    got = synthesis.containment_gauge(np.array([[0.1, 0.0, 0.0]]), np.array([0.0]),
                                      np.diag([0.0, 1.0, 1.0]))
    assert np.isinf(got[0])


def test_dense_check_finds_shrunk_bounds(fitted):
    cfg, model, b = fitted
    check = synthesis.containment_check(model, 0.5 * b.W_A, 0.5 * b.W_a, 4000)
    assert not any(check["sample_contained"])
    # Gauge is homogeneous: halving W multiplies it by sqrt(2).
    np.testing.assert_allclose(check["worst_gauge"], np.sqrt(2) * np.array(
        b.containment["worst_gauge"]), rtol=1e-6)


def test_dense_grid_reports_violation_between_samples(fitted):
    # Remark 3.1: the bounds hold at the samples only. The dense grid shows where they do not.
    _, _, b = fitted
    c = b.containment
    assert c["grid_points"] >= 20 * 200
    assert len(c["worst_violation"]) == 5
    assert max(c["worst_violation"]) > 0


@pytest.mark.slow
def test_inflate_makes_bounds_hold_on_the_dense_grid():
    cfg = synthesis.preset("thesis").replace(inflate=True)
    model = synthesis.build_pwa_model(cfg)
    b = synthesis.build_bounds(cfg, model)
    assert all(b.containment["contained"])
    # An independent, denser grid than the one used to inflate still contains them.
    check = synthesis.containment_check(model, b.W_A, b.W_a, 12001)
    assert max(check["worst_gauge"]) <= 1.0 + 1e-4

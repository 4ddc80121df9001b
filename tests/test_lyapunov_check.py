"""The sampled Lyapunov check: V̇ against finite differences, and a wrong certificate flagged.
Also the ROC helpers (Wilson interval, Sobol/grid ICs, maps, report section)."""


import jax.numpy as jnp
import numpy as np
import pytest

import pwapv_jax as pj
from pwapv_jax import _lyapunov as ly, _roc as roc


@pytest.fixture(scope="module")
def robust(synthesized):
    art = synthesized("robust")[0]
    return art, pj.PWAPVController.from_artifact(art)


def _with_Q(ctl, Q0, Q1):
    return pj.PWAPVController(Q0=Q0, Q1=Q1, Y0=ctl.Y0, Y1=ctl.Y1, k0=ctl.k0, k1=ctl.k1,
                              edges=ctl.edges, alpha=ctl.alpha, istar=ctl.istar)


def test_vdot_equals_the_derivative_of_V_along_the_flow(robust):
    art, ctl = robust
    speed = float(art["path"]["speed"])
    rng = np.random.default_rng(0)
    h = 1e-6
    for _ in range(20):
        x = rng.uniform([-3, -1, -1], [3, 1, 1])
        rho, rho_dot = rng.uniform(-1, 1), rng.choice([-2.0, 2.0])
        V, V_dot = ly.lyapunov_rate(ctl, ctl, speed, jnp.asarray(x), rho, rho_dot)
        # independent: V along the true flow x' = f(x, r_des(x, ρ), ρ), ρ' = ρ̇, by central
        # differences of xᵀ Q(ρ)⁻¹ x (numpy inverse)
        r = float(ctl(jnp.asarray(x), rho)[0])
        f = np.asarray(pj.kinematics(jnp.asarray(x), speed, r, rho, speed))
        Q0, Q1 = np.asarray(ctl.Q0), np.asarray(ctl.Q1)

        def V_np(xx, rr):
            return xx @ np.linalg.inv(Q0 + rr * Q1) @ xx

        fd = (V_np(x + h * f, rho + h * rho_dot) - V_np(x - h * f, rho - h * rho_dot)) / (2 * h)
        assert float(V) == pytest.approx(V_np(x, rho), rel=1e-12)
        assert float(V_dot) == pytest.approx(fd, rel=1e-6, abs=1e-10)


def test_sampled_check_of_the_robust_design_and_a_wrong_certificate(robust):
    art, ctl = robust
    kw = dict(speed=float(art["path"]["speed"]), rho_min=-1.0, rho_max=1.0, rho_bar=2.0)
    good = ly.sampled_check(ctl, n_samples=1_000_000, seed=1, **kw)
    assert good.n_checks == 2_000_000
    assert sum(good.by_region["checks"]) == good.n_checks
    assert sum(good.by_abs_rho["violations"]) == good.violations
    # where the robust design fails is known (findings): only the central region, where s1
    # is uncontrollable on straight lines; there V̇ ≈ 0, so (V̇ + αV)/V reaches about +α
    # (a little more: the rate term at ρ̇ = ±ρ̄ is not zero there).
    outer = [good.by_region["violations"][i] for i in range(ctl.M) if i != ctl.istar]
    assert sum(outer) == 0
    assert good.worst_region == ctl.istar
    assert 0 < good.worst_ratio <= 2 * float(ctl.alpha)
    assert ctl.edges[ctl.istar] < good.worst_x[0] <= ctl.edges[ctl.istar + 1]
    # A deliberately wrong certificate for the same law: Q(ρ) made strongly increasing in ρ
    # (Q1 → Q1 + 0.5·Q0, still positive definite on [−1, 1]), so the rate term ρ̇·xᵀ(dP/dρ)x
    # is large at one of ρ̇ = ±ρ̄.
    Q0, Q1 = ctl.Q0, ctl.Q1 + 0.5 * ctl.Q0
    for rho in (-1.0, 1.0):
        assert np.linalg.eigvalsh(np.asarray(Q0 + rho * Q1)).min() > 0
    bad = ly.sampled_check(ctl, certificate=_with_Q(ctl, Q0, Q1), n_samples=1 << 17, seed=1,
                           **kw)
    assert bad.fraction > 0.15 and bad.fraction > 3 * good.fraction
    assert min(bad.by_region["violations"]) > 0  # every region is flagged, not only i*
    assert bad.by_region["fraction"][ctl.istar] > 0.4
    assert bad.worst_ratio > 0.5
    text = bad.markdown()
    assert "| region | checks | violations |" in text and "abs(ρ) bin" in text


def test_sampled_check_errors(robust):
    _, ctl = robust
    with pytest.raises(ValueError, match="expected n_samples >= 1"):
        ly.sampled_check(ctl, speed=0.1, rho_min=-1, rho_max=1, rho_bar=2, n_samples=0)
    with pytest.raises(ValueError, match="expected rho_max > rho_min"):
        ly.sampled_check(ctl, speed=0.1, rho_min=1, rho_max=-1, rho_bar=2)


def test_initial_condition_designs():
    names, pts = roc.ic_grid({"theta": [-3, 3], "s1": [-1, 1], "y1": [0, 1]},
                             {"theta": 3, "s1": 1, "y1": 2})
    assert names == ("theta", "s1", "y1") and pts.shape == (6, 3)
    np.testing.assert_array_equal(np.unique(pts[:, 0]), [-3, 0, 3])
    assert np.all(pts[:, 1] == 0.0)  # one point: the midpoint
    names, pts = roc.ic_sobol({"theta": [-3, 3], "s1": [-1, 1], "y1": [0, 1]}, 256, seed=3)
    assert pts.shape == (256, 3) and pts[:, 2].min() >= 0 and pts[:, 2].max() <= 1
    # balance of a base-2 Sobol sample: every half of every axis holds exactly half the points
    assert np.sum(pts[:, 0] < 0) == 128 and np.sum(pts[:, 2] < 0.5) == 128
    with pytest.raises(ValueError, match="expected a power of two, found 100"):
        roc.ic_sobol({"theta": [-3, 3], "s1": [-1, 1], "y1": [0, 1]}, 100)
    with pytest.raises(ValueError, match="missing axis 'y1'"):
        roc.ic_grid({"theta": [-3, 3], "s1": [-1, 1]}, {"theta": 2, "s1": 2})
    with pytest.raises(ValueError, match="axis 'phi': expected one of"):
        roc.ic_grid({"phi": [0, 1]}, {})
    with pytest.raises(ValueError, match="need level 'dynamic' or 'actuator'"):
        roc.to_state_x0(("theta", "s1", "y1", "u", "r"), np.zeros((2, 5)), "kinematic")


def test_roc_maps_values_by_hand():
    # 3 profiles x 2 ICs; NaN = not computed (left out). IC 0: converged in 2 of the 2
    # computed profiles at 10 and 30 s; IC 1: converged in none of 3.
    conv = np.array([[1.0, 0.0], [np.nan, 0.0], [1.0, 0.0]])
    st = np.array([[10.0, np.nan], [np.nan, np.nan], [30.0, 5.0]])
    maps = roc.roc_maps(conv, st, 2)
    np.testing.assert_array_equal(maps.frac, [1.0, 0.0])
    np.testing.assert_array_equal(maps.median_settling, [20.0, np.nan])  # 5 s: not converged
    np.testing.assert_array_equal(maps.never, [False, True])
    assert maps.n_prof == 3
    assert roc.roc_maps(conv.ravel(), st.ravel(), 2).frac.tolist() == [1.0, 0.0]  # flat P*I

def test_maps_and_report_section(robust, tmp_path):
    art, ctl = robust
    names, pts = roc.ic_grid({"theta": [-3, 3], "s1": [-1, 1], "y1": [-1, 1]},
                             {"theta": 5, "s1": 3, "y1": 5})
    rng = np.random.default_rng(0)
    conv = rng.uniform(size=(2, len(pts))) < 0.5
    st = np.where(conv, rng.uniform(0, 100, conv.shape), np.nan)
    ic = {a: pts[:, k] for k, a in enumerate(names)}
    paths = roc.plot_maps(ic, conv, st, tmp_path, title="test")
    assert [p.name for p in paths] == ["roc_theta_y1.png", "roc_s1_y1.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)
    lyap = ly.sampled_check(ctl, speed=0.1, rho_min=-1, rho_max=1, rho_bar=2,
                            n_samples=1 << 12)
    s = roc.summary(conv, np.zeros_like(conv))
    text = roc.report_section(art, lyap, s, level="kinematic",
                              ic_box={"theta": [-3, 3], "s1": [-1, 1], "y1": [-1, 1]},
                              n_profiles=2, definition="|θ| ≤ 0.05 rad over the last 20 s")
    assert "NOT certified" in text and "sampled check" in text and "measured ROC" in text
    assert f"{s['converged']:,} of {s['trials']:,} pairs converged" in text

"""Issue 11, theta0 = +-pi on the path: the piecewise-quadratic analysis certificate of the
committed thesis-vt law (`synthesis._pwq`), its numpy re-check, deliberately broken
certificates, and what stops a certificate at the wrap (docs/theta-pi.md).

References are written out here independently: the closed-loop kinematics (2.12) with the law
integrated by scipy, sin(theta) on a dense grid, brute-force extremes over ellipses, and a
hand-written Euler loop with an adversarial measurement error.
"""

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import pwapv_contract
from pwapv import _check
from pwapv.cli import build_parser
from synthesis import _pwq


DATA = Path(__file__).parent / "data"
PI = math.pi
POINTS = [[2.9, 0, 0], [-2.9, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1.9], [0, 0, -1.9]]


@pytest.fixture(scope="module")
def art():
    return pwapv_contract.validate_artifact(
        json.loads((DATA / "thesis_vt_controller.json").read_text()))


@pytest.fixture(scope="module")
def cert(art):
    """The analysis on a 3-point curvature grid (the re-check grid is 21 points + c = 0)."""
    return _pwq.solve_pwq(art, alpha=0.02, lam=0.3, contains=POINTS, grid_points=3)


@pytest.fixture(scope="module")
def rc(cert, art):
    return _pwq.pwq_recheck(cert, art, sample_points=200_000)


def _law(art, x, c):
    """r~ of the artifact at x (theta wrapped into (-pi, pi]) and curvature c, written anew."""
    th = math.pi - (math.pi - x[0]) % (2 * math.pi)  # (-pi, pi]
    edges = art["regions"]["edges"]
    i = min(max(int(np.searchsorted(edges, th, side="right")) - 1, 0), art["M"] - 1)
    dec = art["decision"]
    Q = np.asarray(dec["Q"]["c0"]) + c * np.asarray(dec["Q"]["c1"])
    Y = np.asarray(dec["Y"]["c0"])[i, 0] + c * np.asarray(dec["Y"]["c1"])[i, 0]
    k = dec["k"]["c0"][i][0] + c * dec["k"]["c1"][i][0]
    return float(Y @ np.linalg.solve(Q, [th, x[1], x[2]]) + k), i, th


def _V(cert, x):
    """V of the certificate at x, theta wrapped into (-pi, pi] (the chart of the wrapped law)."""
    th = math.pi - (math.pi - x[0]) % (2 * math.pi)
    edges = cert["edges"]
    i = min(max(int(np.searchsorted(edges, th, side="right")) - 1, 0), len(edges) - 2)
    z = np.array([th, x[1], x[2], 1.0])
    return float(z @ np.asarray(cert["Pbar"])[i] @ z)


def test_certificate_solves_and_the_recheck_certifies_it(cert, rc):
    assert cert["solver"] == "CLARABEL" and cert["status"] in ("optimal", "optimal_inaccurate")
    assert cert["margin"] < 0
    failed = [k for k, v in rc["checks"].items() if not v["ok"]]
    assert rc["certified"], failed
    assert rc["sampled"]["samples"] >= 200_000 and rc["sampled"]["violations"] == 0
    # the set reaches the wrap and holds the points
    assert abs(rc["gamma"] - 1.0) < 1e-6 and rc["extents"][0] == pytest.approx(PI)
    for name in ("(pi, 0, 0)", "(-pi, 0, 0)", "(2.9, 0, 0)", "(0, 1, 0)", "(0, 0, 1.9)"):
        assert rc["holds"][name] <= 1.0 + 1e-9, name
    # it touches the face theta = pi only at (pi, 0, 0)
    assert rc["holds"]["(pi, 0, 0.5)"] > 1.0


def test_recheck_reproduces_the_solver_margin(cert, art):
    # On the solve grid, the numpy LMIs' largest eigenvalue is the solver's t (it is binding).
    eig = max(np.linalg.eigvalsh(_pwq.decrease_lmi(cert, art, i, c, v)).max()
              for i in range(5) for c in cert["grid"] for v in range(4))
    assert eig == pytest.approx(cert["margin"], abs=1e-6)


def test_sin_lines_enclose_sin_and_are_tight():
    edges = np.array([-PI, -PI / 2, -PI / 4, PI / 4, PI / 2, PI])
    lines = _pwq.sin_lines(edges, 2, slack=0.0)
    for i in range(5):
        th = np.linspace(edges[i], edges[i + 1], 100001)
        (m0, b0), (m1, b1) = lines[i]
        lo, hi = m0 * th + b0, m1 * th + b1
        if i == 2:  # the central sector sigma theta: for theta < 0 the two lines swap
            lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        assert np.all(lo <= np.sin(th) + 1e-12) and np.all(np.sin(th) <= hi + 1e-12)
        # exact: each line touches sin somewhere on the slab
        assert np.min(np.sin(th) - lo) < 1e-9 and np.min(hi - np.sin(th)) < 1e-9


def test_ellipse_extreme_matches_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(10):
        A = rng.standard_normal((2, 2))
        G = np.zeros((3, 3))
        G[:2, :2] = A @ A.T + 0.5 * np.eye(2)
        G[:2, 2] = G[2, :2] = rng.standard_normal(2)
        G[2, 2] = rng.uniform(-1, 1)
        a, a0 = rng.standard_normal(2), rng.standard_normal()
        p = rng.uniform(-20, 20, (400000, 2))
        q = np.einsum("ni,ij,nj->n", np.c_[p, np.ones(len(p))], G, np.c_[p, np.ones(len(p))])
        inside = p[q <= 1.0]
        if len(inside) < 100:
            continue
        hi = _pwq._ellipse_extreme(G, 1.0, a, a0, 1.0)
        assert (inside @ a + a0).max() <= hi + 1e-9
        assert (inside @ a + a0).max() > hi - 0.05 * (1 + abs(hi))


def _rhs(art, c_of_t):
    u, k1 = art["path"]["speed"], art["target"]["k1"]

    def f(t, x):
        c = c_of_t(t)
        r_t, _, th = _law(art, x, c)
        sdot = u * math.cos(th) + k1 * x[1]
        w = c * sdot
        return [r_t, u * math.cos(th) + w * x[2] - sdot, u * math.sin(th) - w * x[1]]
    return f


@pytest.mark.parametrize("x0", [[PI, 0.0, 0.0], [-PI, 0.0, 0.0], [0.0, 0.0, 1.9],
                                [-2.0, 0.5, -0.8]])
def test_scipy_closed_loop_from_the_wrap_decays_as_certified(cert, art, x0):
    """scipy integration of the true loop with a time-varying curvature in [-1, 1]: V(x(t))
    <= V(x0) e^(-alpha t) (V does not depend on c, so any c(t) is covered)."""
    c_of_t = lambda t: 0.9 * math.sin(0.3 * t) + 0.1 * math.cos(1.7 * t)  # noqa: E731
    sol = solve_ivp(_rhs(art, c_of_t), (0, 120), x0, max_step=0.1, rtol=1e-9, atol=1e-11,
                    t_eval=np.linspace(0, 120, 241))
    assert sol.success
    V = np.array([_V(cert, x) for x in sol.y.T])
    assert V[0] <= 1.0 + 1e-9
    bound = V[0] * np.exp(-cert["alpha"] * sol.t)
    assert np.all(V <= bound * (1 + 1e-6) + 1e-9)
    end = sol.y[:, -1]  # on the circle: -pi turning down reaches theta = -2 pi = 0
    end[0] = math.pi - (math.pi - end[0]) % (2 * math.pi)
    assert np.linalg.norm(end) < 0.3


def test_the_wrap_is_a_filippov_equilibrium(art):
    """At (pi, 0, 0) the law's two one-sided values have opposite signs while s1' = y1' = 0, so
    0 lies in the Filippov set: the constant solution exists and no certificate can cover
    every Filippov solution there."""
    for c in (-1.0, 0.0, 1.0):
        below, i_below, _ = _law(art, [PI, 0.0, 0.0], c)  # theta = pi is the last slab
        above, i_above, _ = _law(art, [-PI + 1e-12, 0.0, 0.0], c)  # the first slab
        assert i_below == 4 and i_above == 0
        assert below < -1.0 and above > 1.0  # both sides point away from the wrap
    u, k1 = art["path"]["speed"], art["target"]["k1"]
    sdot = u * math.cos(PI) + k1 * 0.0
    assert abs(u * math.cos(PI) + 0.7 * sdot * 0.0 - sdot) < 1e-15  # s1' at s1 = y1 = 0
    assert abs(u * math.sin(PI) - 0.7 * sdot * 0.0) < 1e-15  # y1'


def test_a_measurement_error_of_1e_2_rad_holds_the_robot_at_the_wrap(art, cert):
    """Non-robustness at the wrap (Hermes; Coron-Rosier): an error of 0.01 rad in the measured
    theta, chosen by side, keeps theta within 0.02 rad of pi for 30 s (Euler, dt |r~| < error);
    without it the same start leaves at once."""
    dt, delta, u, k1 = 1e-3, 1e-2, art["path"]["speed"], art["target"]["k1"]

    def run(adversary):
        x = np.array([PI - 1e-4, 0.2, -0.1])
        dist = []
        for _ in range(30000):
            th = math.pi - (math.pi - x[0]) % (2 * math.pi)
            meas = th + (delta if th > 0 else -delta) if adversary else th
            r_t = _law(art, [meas, x[1], x[2]], 0.3)[0]
            sdot = u * math.cos(th) + k1 * x[1]
            w = 0.3 * sdot
            x = x + dt * np.array([r_t, u * math.cos(th) + w * x[2] - sdot,
                                   u * math.sin(th) - w * x[1]])
            dist.append(PI - abs(math.pi - (math.pi - x[0]) % (2 * math.pi)))
        return np.asarray(dist), x

    held, x_end = run(True)
    assert held.max() < 2 * delta and _V(cert, x_end) > 0.9
    free, _ = run(False)
    assert free[-1] > 2.5


@pytest.mark.parametrize("breakage,check", [
    ("alpha", "decrease_dense"),          # claims a decay rate the law does not have
    ("continuity", "continuity"),         # V jumps across the facet pi/4
    ("lines", "sin_lines"),               # an enclosure of sin that misses part of the slab
    ("speed", "speed_range"),             # a target-speed range narrower than the truth
    ("law_at_wrap", "faces"),             # the law's offset on the last slab flipped outward
])
def test_a_broken_certificate_is_flagged(cert, art, breakage, check):
    bad, bad_art = copy.deepcopy(cert), copy.deepcopy(art)
    if breakage == "alpha":
        bad["alpha"] = 0.5
    elif breakage == "continuity":
        Pb = np.asarray(bad["Pbar"])
        Pb[3, 1, 1] *= 1.05
        bad["Pbar"] = Pb.tolist()
    elif breakage == "lines":
        lines = np.asarray(bad["lines"])
        lines[4, 1, 1] -= 0.05
        bad["lines"] = lines.tolist()
    elif breakage == "speed":
        sp = np.asarray(bad["speed"])
        sp[2, 1] -= 0.01
        bad["speed"] = sp.tolist()
    else:
        k0 = np.asarray(bad_art["decision"]["k"]["c0"])
        k0[4, 0] = 4.0  # r~(pi) = K pi + 4 > 0: the law leaves D through theta = pi
        bad_art["decision"]["k"]["c0"] = k0.tolist()
    out = _pwq.pwq_recheck(bad, bad_art, sample_points=20_000)
    assert not out["certified"]
    assert not out["checks"][check]["ok"]


def test_only_soeanto_artifacts(art):
    other = copy.deepcopy(art)
    other["target"]["mode"] = "lmi"
    with pytest.raises(pwapv_contract.InputError, match="target.mode = 'lmi'.*'soeanto'"):
        _pwq.solve_pwq(other)


def test_check_pwq_prints_certified_only_from_the_recheck(cert, art, monkeypatch):
    """`pwapv check --pwq` (`_check.pwq_lines`): the printed claim follows the re-check; the
    solve is the module's 3-point one (the command solves on the file's 11 points)."""
    assert build_parser().parse_args(["check", "c.json", "--pwq"]).pwq is True
    monkeypatch.setattr(_pwq, "solve_pwq", lambda *a, **k: cert)
    ok, lines = _check.pwq_lines(art, 20_000, verbose=True)
    text = "\n".join(lines)
    assert ok and "certified for the wrapped law's (Carathéodory) solutions" in text
    assert "(pi, 0, 0), (-pi, 0, 0)" in text and "(0, 0, 1.9)" in text
    assert "(pi, 0, 0.5)" not in text  # not in D: not named
    assert "not for every Filippov solution" in text
    broken = dict(cert, alpha=0.5)
    monkeypatch.setattr(_pwq, "solve_pwq", lambda *a, **k: broken)
    ok, lines = _check.pwq_lines(art, 20_000)
    assert not ok and "NOT certified (failed: decrease_dense" in lines[0]
    assert not any("certified for" in line for line in lines)


def test_check_pwq_on_a_file_that_is_not_virtual_target():
    robust = json.loads((DATA / "thesis_robust_controller.json").read_text())
    with pytest.raises(pwapv_contract.InputError,
                       match="parameters.formulation = 'robust'.*virtual-target controllers only"):
        _check.pwq_lines(robust, 1000)

"""The virtual-target synthesis (issue 11): bounds against closed forms, the interval bound,
the certificate re-check (including deliberately broken certificates), and the artifact.

References here are written out independently: closed forms of sin(theta)/theta and of the
speed ranges, a brute-force eigenvalue scan, and a per-point Lyapunov derivative of the
kinematics (2.12) computed by finite differences along the flow.
"""

import copy
import math

import numpy as np
import pytest

import pwapv_contract
import synthesis
from synthesis._certificate import _interval_bound, vt_sectors, vt_speed_range


PI = math.pi
EDGES = np.array([-PI, -PI / 2, -PI / 4, PI / 4, PI / 2, PI])


@pytest.fixture(scope="module")
def vt_art():
    """thesis-vt on a 5-point grid (the re-check grid is 41 points), 20000 samples each side."""
    cfg = synthesis.preset("thesis-vt").replace(grid_points=5, sample_points=20000)
    return pwapv_contract.validate_artifact(synthesis.synthesize(cfg))


def test_sector_bounds_enclose_the_closed_form():
    # sin(t)/t decreases in |t| on (0, pi): its range on a slab is at the slab's ends (0 inside).
    sinc = lambda t: math.sin(t) / t  # noqa: E731
    tb = 3.1
    exact = [(sinc(tb), 2 / PI), (2 / PI, sinc(PI / 4)), (sinc(PI / 4), 1.0),
             (2 / PI, sinc(PI / 4)), (sinc(tb), 2 / PI)]
    b = synthesis.slab_bounds(EDGES, "soeanto", tb)["y1"]
    for i, (lo, hi) in enumerate(exact):
        assert b["lo"][i] <= lo and b["hi"][i] >= hi
        assert lo - b["lo"][i] < 1e-3 and b["hi"][i] - hi < 1e-3
    # (cos t - 1)/t is odd, and |.| increases on (0, 2.33): on the central slab it is +-(1 - cos)/t
    c = synthesis.slab_bounds(EDGES, "lmi", tb)["s1"]
    edge = (1 - math.cos(PI / 4)) / (PI / 4)
    assert c["lo"][2] <= -edge and c["hi"][2] >= edge and c["hi"][2] - edge < 1e-3


def test_speed_range_closed_form():
    u, k1, s = 0.1, 0.1, 2.5
    r = synthesis.speed_range(EDGES, "soeanto", u, k1, None, s)
    np.testing.assert_allclose(r[2], [u * math.cos(PI / 4) - k1 * s, u + k1 * s], atol=1e-12)
    np.testing.assert_allclose(r[0], [-u - k1 * s, u * math.cos(PI / 2) + k1 * s], atol=1e-12)
    np.testing.assert_allclose(synthesis.speed_range(EDGES, "lmi", u, None, 0.05, s),
                               np.tile([0.05, 0.15], (5, 1)), atol=1e-12)


def test_interval_bound_is_an_upper_bound_and_can_fail():
    rng = np.random.default_rng(1)
    for _ in range(20):
        G = [rng.standard_normal((4, 4)) for _ in range(3)]
        G = [(g + g.T) / 2 for g in G]
        F = lambda t: G[0] + G[1] * t + G[2] * t * t  # noqa: E731
        bound = _interval_bound(F(-1.0), F(0.0), F(1.0))
        brute = max(np.linalg.eigvalsh(F(t)).max() for t in np.linspace(-1, 1, 2001))
        assert bound >= brute - 1e-12
    # negative at both ends and positive in the middle: the ends alone would miss it
    F = lambda t: np.diag([1.0 - 2 * t * t, -1.0])  # noqa: E731
    assert np.linalg.eigvalsh(F(1.0)).max() < 0 and _interval_bound(F(-1), F(0), F(1)) > 0


@pytest.mark.slow
def test_vt_preset_is_certified_with_the_region(vt_art):
    c = vt_art["certificate"]
    assert c["certified"] is True, {k: v for k, v in c["checks"].items() if not v["ok"]}
    assert c["margin"] < 0 and c["margin_between"] < 0 and 0.0 in c["dense_grid"]
    assert c["sampled"]["inside"]["violations"] == 0
    assert c["sampled"]["inside"]["samples"] >= 20000
    ext = c["region"]["extents"]
    assert ext[0] >= 2.9 and ext[1] >= 1.0 and ext[2] >= 1.9
    assert c["region"]["box"]["theta"] < PI
    assert vt_art["target"] == {**vt_art["target"], "mode": "soeanto", "k1": 0.1,
                                "feedforward": True}
    # Each required point, checked here by its own quadratic form at many c.
    Q0, Q1 = vt_art["decision"]["Q"]["c0"], vt_art["decision"]["Q"]["c1"]
    for x0 in ([3, 0, 0], [0, 1, 0], [0, 0, -2]):
        for cc in np.linspace(-1, 1, 41):
            assert np.asarray(x0) @ np.linalg.solve(Q0 + cc * Q1, x0) <= 1 + 1e-7


def _vdot_fd(art, x, c, cdot, h=1e-7):
    """V' at one point by a central difference of V along the kinematics (2.12), per point."""
    dec, tgt = art["decision"], art["target"]
    u, k1 = art["path"]["speed"], tgt["k1"]
    edges = art["regions"]["edges"]

    def field(x, c):
        Q = dec["Q"]["c0"] + c * dec["Q"]["c1"]
        i = min(int(np.searchsorted(edges, x[0], side="right")) - 1, len(edges) - 2)
        K = (dec["Y"]["c0"][i] + c * dec["Y"]["c1"][i]) @ np.linalg.inv(Q)
        k = dec["k"]["c0"][i, 0] + c * dec["k"]["c1"][i, 0]
        sdot = u * math.cos(x[0]) + k1 * x[1]
        r = c * sdot + float((K @ x)[0]) + k
        return np.array([r - c * sdot, u * math.cos(x[0]) + c * sdot * x[2] - sdot,
                         u * math.sin(x[0]) - c * sdot * x[1]])

    def V(x, c):
        return float(x @ np.linalg.solve(dec["Q"]["c0"] + c * dec["Q"]["c1"], x))

    f = field(x, c)
    return (V(x + h * f, c + h * cdot) - V(x - h * f, c - h * cdot)) / (2 * h), V(x, c)


@pytest.mark.slow
def test_true_loop_decreases_inside_E_independent_reference(vt_art):
    rng = np.random.default_rng(7)
    alpha = vt_art["parameters"]["alpha"]
    rate = vt_art["rho"]["rate_max"]
    checked = 0
    while checked < 300:
        c = rng.uniform(-1, 1)
        Q = vt_art["decision"]["Q"]["c0"] + c * vt_art["decision"]["Q"]["c1"]
        w = rng.standard_normal(3)
        x = np.linalg.cholesky(Q) @ (w / np.linalg.norm(w) * rng.uniform() ** (1 / 3))
        for cdot in (-rate, rate):
            vd, v = _vdot_fd(vt_art, x, c, cdot)
            assert vd <= -alpha * v + 1e-6 * max(v, 1e-3), (x, c, cdot, vd, v)
        checked += 1


@pytest.mark.slow
@pytest.mark.parametrize("scale", [-1.0, 0.0])
def test_broken_certificate_is_flagged_by_the_sampled_check(vt_art, scale):
    art = copy.deepcopy(vt_art)
    for c in ("c0", "c1"):
        art["decision"]["Y"][c] = art["decision"]["Y"][c] * scale
    out = synthesis.vt_recheck(art, sample_points=20000)
    assert out["certified"] is False
    assert out["checks"]["lmi_dense"]["ok"] is False
    assert out["sampled"]["inside"]["violations"] > 0


@pytest.mark.slow
def test_broken_certificate_scaled_Y_fails_the_lmis(vt_art):
    art = copy.deepcopy(vt_art)
    for c in ("c0", "c1"):
        art["decision"]["Y"][c] = art["decision"]["Y"][c] * 1.5
    out = synthesis.vt_recheck(art, sample_points=5000)
    assert out["certified"] is False and out["margin"] > 0


@pytest.mark.slow
def test_broken_region_is_flagged(vt_art):
    # Q scaled up: E leaves the box (s1 reach > box_s1), so the bounds used no longer hold on E.
    art = copy.deepcopy(vt_art)
    for c in ("c0", "c1"):
        art["decision"]["Q"][c] = art["decision"]["Q"][c] * 1.2
    out = synthesis.vt_recheck(art, sample_points=5000)
    assert out["checks"]["region_in_box"]["ok"] is False and out["certified"] is False


@pytest.mark.slow
def test_artifact_v2_round_trip_and_v1_loads_as_fixed(vt_art, synthesized, tmp_path):
    path = pwapv_contract.save_artifact(vt_art, tmp_path / "vt.json")
    back = pwapv_contract.load_artifact(path)
    assert back["format"] == "pwapv-controller/2"
    assert back["target"]["mode"] == "soeanto" and back["target"]["v_max"] is None
    np.testing.assert_array_equal(back["certificate"]["region"]["contains"],
                                  vt_art["certificate"]["region"]["contains"])
    old = copy.deepcopy(synthesized("thesis")[0])
    old["format"] = "pwapv-controller/1"
    old.pop("target", None)
    p1 = pwapv_contract.save_artifact(old, tmp_path / "v1.json")
    assert '"pwapv-controller/1"' in p1.read_text()
    v1 = pwapv_contract.load_artifact(p1)
    assert v1["format"] == "pwapv-controller/1"
    assert v1["target"] == {"mode": "fixed", "k1": None, "v_max": None, "feedforward": False}


MUTATIONS = [
    (lambda a: a["target"].update(mode="fast"), r"target\.mode.*'fixed' or 'soeanto' or 'lmi'"),
    (lambda a: a["target"].update(k1=None), r"target\.k1.*positive number"),
    (lambda a: a["target"].update(feedforward=False), r"target\.feedforward.*true for mode"),
    (lambda a: a["target"].update(mode="lmi", v_max=0.05), r"decision\.Y_v' is missing"),
    (lambda a: a["certificate"]["region"]["box"].update(theta=3.2),
     r"certificate\.region\.box\.theta.*< pi"),
    (lambda a: a["certificate"]["region"].update(gamma=0.0), r"certificate\.region\.gamma"),
]


@pytest.mark.slow
@pytest.mark.parametrize("mutate,match", MUTATIONS, ids=[m for _, m in MUTATIONS])
def test_v2_validation_names_the_key(vt_art, mutate, match):
    art = copy.deepcopy(vt_art)
    mutate(art)
    with pytest.raises(pwapv_contract.ArtifactError, match=match):
        pwapv_contract.validate_artifact(art)


@pytest.mark.slow
def test_lmi_target_mode_certified_with_speed_bound():
    cfg = synthesis.preset("thesis-vt").replace(mode="lmi", v_max=0.05, grid_points=3,
                                                 sample_points=20000)
    art = pwapv_contract.validate_artifact(synthesis.synthesize(cfg))
    c = art["certificate"]
    assert art["target"]["mode"] == "lmi" and art["decision"]["Y_v"]["c0"].shape == (5, 1, 3)
    assert c["certified"] is True, {k: v for k, v in c["checks"].items() if not v["ok"]}
    assert c["checks"]["v_bound_on_region"]["ok"]
    assert c["sampled"]["inside"]["max_abs_v"] <= 0.05 * (1 + 1e-6)
    # |v| <= v_max on E, checked here as max over the ellipsoid: sqrt(Y_v Q^-1 Y_v^T)
    for cc in np.linspace(-1, 1, 21):
        Q = art["decision"]["Q"]["c0"] + cc * art["decision"]["Q"]["c1"]
        Yv = art["decision"]["Y_v"]["c0"] + cc * art["decision"]["Y_v"]["c1"]
        assert all(math.sqrt(y @ np.linalg.solve(Q, y.T)) <= 0.05 * (1 + 1e-6) for y in Yv[:, 0])


@pytest.mark.slow
def test_infeasible_request_is_an_outcome_not_a_traceback():
    # A region that must hold |theta| = 3 with a box of 2.9 cannot be valid: the config rejects it.
    with pytest.raises(synthesis.ConfigError, match=r"region\.contains\[0\]"):
        synthesis.preset("thesis-vt").replace(box_theta=2.9)
    # alpha far too large (0.9 1/s, 45 times the design's): no certificate; reported in the
    # artifact, not raised.
    cfg = synthesis.preset("thesis-vt").replace(alpha=0.9, grid_points=3, iterations=2,
                                                 sample_points=5000)
    art = synthesis.synthesize(cfg)
    assert art["certificate"]["certified"] is False
    assert art["certificate"]["stages"]


@pytest.mark.slow
def test_enclosures_of_the_recheck_match_synthesis(vt_art):
    sec = vt_sectors(vt_art)["y1"]
    stored = vt_art["uncertainty"]["sector"]["y1"]
    assert np.all(np.asarray(stored["lo"]) <= sec[:, 0]) and np.all(
        np.asarray(stored["hi"]) >= sec[:, 1])
    sp = vt_speed_range(vt_art)
    np.testing.assert_allclose(sp, vt_art["target"]["speed_range"], atol=1e-4)


def test_committed_v1_file_loads_unchanged_as_fixed(tmp_path):
    from pathlib import Path

    src = Path(__file__).parent / "data" / "jax_demo_controller.json"
    art = pwapv_contract.load_artifact(src)
    assert art["format"] == "pwapv-controller/1" and art["target"]["mode"] == "fixed"
    assert "Y_v" not in art["decision"] and "region" not in art["certificate"]
    again = pwapv_contract.load_artifact(pwapv_contract.save_artifact(art, tmp_path / "a.json"))
    np.testing.assert_array_equal(again["decision"]["Y"]["c0"], art["decision"]["Y"]["c0"])


@pytest.mark.slow
def test_too_narrow_sector_is_flagged(vt_art):
    # A sector claimed narrower than sin(theta)/theta really is on slab 0: the re-check's own
    # enclosure is not contained, so the certificate must not stand.
    art = copy.deepcopy(vt_art)
    art["uncertainty"]["sector"]["y1"]["lo"] = np.asarray(
        art["uncertainty"]["sector"]["y1"]["lo"]) + 0.01
    out = synthesis.vt_recheck(art, sample_points=5000)
    assert out["checks"]["sector_bounds_contained"]["ok"] is False and not out["certified"]


def test_solver_failure_is_a_recorded_outcome(monkeypatch, tmp_path):
    from synthesis import _vt
    from synthesis._solve import SolveRecord

    def failing(prob, first="CLARABEL", fallback=True):
        return SolveRecord(first, "solver_error: SolverError: injected", None, 0.0,
                           [(first, "solver_error: SolverError: injected")])

    monkeypatch.setattr(_vt, "solve", failing)
    cfg = synthesis.preset("thesis-vt").replace(grid_points=3)
    art = synthesis.synthesize(cfg)
    c = art["certificate"]
    assert c["solved"] is False and c["certified"] is False and "injected" in c["status"]
    back = pwapv_contract.load_artifact(pwapv_contract.save_artifact(art, tmp_path / "f.json"))
    assert np.all(np.isnan(back["decision"]["Q"]["c0"]))


def test_committed_vt_artifact_rechecks_certified():
    # tests/data/thesis_vt_controller.json: `pwapv synthesize --preset thesis-vt` before the
    # steering cap (region-first, k_i at the k_lim bound), kept because it still is a certified
    # VT artifact for the
    # closed-loop side to test against; re-checked here from its numbers alone.
    from pathlib import Path

    art = pwapv_contract.load_artifact(Path(__file__).parent / "data" /
                                       "thesis_vt_controller.json")
    assert art["format"] == "pwapv-controller/2" and art["target"]["feedforward"] is True
    out = synthesis.vt_recheck(art, sample_points=20000, seed=3)
    assert out["certified"] is True and out["margin_between"] < 0


@pytest.mark.slow
def test_steering_cap_and_exact_measures_of_the_margin_design(vt_art):
    # The preset caps |Y_i(c)| <= lmi.Y_lim (Y_theta ~ K_theta Q_theta,theta: the turning
    # acceleration K_theta r~) and keeps the best-margin solution itself (tradeoff "margin"),
    # whose zeta and r_bar are then computed from it. Checked here independently: the cap on a
    # dense curvature grid (between the synthesis points too), max |K_i x| over E by sampling
    # its boundary, and zeta as the least eigenvalue of D^-1/2 Q D^-1/2.
    p, dec, reg = vt_art["parameters"], vt_art["decision"], vt_art["certificate"]["region"]
    assert p["tradeoff"] == "margin"
    y_lim = np.asarray(p["Y_lim"], dtype=float)
    box = np.array([reg["box"]["theta"], reg["box"]["s1"], reg["box"]["y1"]])
    rng = np.random.default_rng(11)
    dirs = rng.standard_normal((3, 4000))
    dirs /= np.linalg.norm(dirs, axis=0)
    worst_r, worst_z = 0.0, np.inf
    for c in np.linspace(-1.0, 1.0, 101):
        Q = dec["Q"]["c0"] + c * dec["Q"]["c1"]
        Y = (dec["Y"]["c0"] + c * dec["Y"]["c1"])[:, 0]
        assert np.all(np.abs(Y) <= y_lim * (1 + 1e-6) + 1e-9), (c, Y)
        x = np.linalg.cholesky(Q) @ dirs  # the boundary of E(c)
        K = np.linalg.solve(Q, Y.T).T  # K_i = Y_i Q^-1 (Q symmetric)
        worst_r = max(worst_r, float(np.abs(K @ x).max()))
        worst_z = min(worst_z, float(np.linalg.eigvalsh(Q / np.outer(box, box)).min()))
    assert worst_r <= reg["r_bar"] * (1 + 1e-6) and worst_r >= 0.98 * reg["r_bar"]
    assert worst_z == pytest.approx(reg["zeta"], rel=1e-6)

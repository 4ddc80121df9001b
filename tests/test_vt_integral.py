"""Integral action in the virtual-target design: the augmented state x = [theta, s1, y1, z],
z = integral of y1 dt (z' = y1), certified on the augmented state.

The references here are written out in this file: the augmented closed-loop vector field
(kinematics (2.12) with Soeanto's target, the feed-forward and z' = y1), the Lyapunov
derivative along it, and a scipy simulation with a constant lateral slip. None of them calls
the library's field or re-check.
"""

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import pwapv.cli as cli
import pwapv_contract
import synthesis


DATA = Path(__file__).resolve().parent / "data"
INTEGRAL = DATA / "thesis_vt_integral_controller.json"
PLAIN = DATA / "thesis_vt_controller.json"
SLIP = 0.005  # [m/s], a constant lateral slip added to y1'


def _raw(path: Path) -> dict:
    return json.loads(path.read_text())


class Law:
    """The stored steering law and region of a virtual-target file, read from its JSON."""

    def __init__(self, raw: dict):
        dec = raw["decision"]
        self.n = raw["n"]
        self.Q0, self.Q1 = (np.array(dec["Q"][c], dtype=float) for c in ("c0", "c1"))
        self.Y0, self.Y1 = (np.array(dec["Y"][c], dtype=float)[:, 0] for c in ("c0", "c1"))
        self.k0, self.k1 = (np.array(dec["k"][c], dtype=float)[:, 0] for c in ("c0", "c1"))
        self.edges = np.array(raw["regions"]["edges"], dtype=float)
        self.u = raw["path"]["speed"]
        self.k1_target = raw["target"]["k1"]
        self.alpha = raw["parameters"]["alpha"]
        self.box = raw["certificate"]["region"]["box"]
        self.slope_max = raw["target"]["curvature_slope_max"]

    def Q(self, c: float) -> np.ndarray:
        return self.Q0 + c * self.Q1

    def r_tilde(self, x: np.ndarray, c: float) -> np.ndarray:
        """r~ = K_i(c) x + k_i(c), i the slab of the wrapped theta; x (N, n)."""
        th = (x[:, 0] + np.pi) % (2 * np.pi) - np.pi
        i = np.clip(np.searchsorted(self.edges, th, side="right") - 1, 0, len(self.edges) - 2)
        K = np.linalg.solve(self.Q(c), (self.Y0 + c * self.Y1).T).T  # K_i = Y_i Q^-1 (Q sym.)
        return np.einsum("ni,ni->n", K[i], x) + self.k0[i] + c * self.k1[i]


def field(law: Law, x: np.ndarray, c: float, slip: float = 0.0) -> np.ndarray:
    """The true closed loop at constant curvature c [1/m], written out: theta' = r~,
    s1' = u cos(theta) + w y1 - s_dot, y1' = u sin(theta) - w s1 (+ slip), z' = y1 (n = 4),
    with s_dot = u cos(theta) + k1 s1 and w = c s_dot."""
    th, s1, y1 = x[:, 0], x[:, 1], x[:, 2]
    sdot = law.u * np.cos(th) + law.k1_target * s1
    w = c * sdot
    rows = [law.r_tilde(x, c), law.u * np.cos(th) + w * y1 - sdot,
            law.u * np.sin(th) - w * s1 + slip]
    if law.n == 4:
        rows.append(y1)
    return np.stack(rows, axis=1)


@pytest.fixture(scope="module")
def art():
    return pwapv_contract.load_artifact(INTEGRAL)


def test_the_file_is_the_augmented_design(art):
    assert art["n"] == 4 and art["state_names"] == ["theta", "s1", "y1", "z"]
    assert art["integral"] == {"of": "y1", "state": "z", "box": 30.0}
    assert art["certificate"]["certified"] is True
    assert art["decision"]["Q"]["c0"].shape == (4, 4)
    assert art["decision"]["Y"]["c0"].shape == (art["M"], 1, 4)
    assert art["regions"]["L"].shape == (art["M"], 4) and np.all(art["regions"]["L"][:, 3] == 0)
    A = art["system"]["A"]["c0"]
    assert A.shape == (art["M"], 4, 4) and np.all(A[:, 3] == [0.0, 0.0, 1.0, 0.0])  # z' = y1
    assert art["system"]["B"]["c0"].shape == (art["M"], 4, 1)
    assert art["certificate"]["region"]["box"]["z"] == 30.0
    assert np.all(art["certificate"]["region"]["contains"][:, 3] == 0.0)
    assert art["parameters"]["Y_lim"].tolist() == [2.375, 20.0, 20.0, 1e6]
    # the steering uses z: a gain of the integral state of the sign that removes an offset
    K = np.linalg.solve(art["decision"]["Q"]["c0"], art["decision"]["Y"]["c0"][2, 0])
    assert K[3] < 0 and K[2] < 0


def _worst_ratio(law: Law, z_gain: float = 1.0, points: int = 20000) -> float:
    """The largest (V' + alpha V) / V at points of E(c), c on a 9-point grid of [-1, 1], for
    c_dot = 0 and +-the rate bound, on the field with z' = z_gain * y1 (1: the true one)."""
    rng = np.random.default_rng(7)
    rate = law.slope_max * (law.u + law.k1_target * law.box["s1"])
    worst = -np.inf
    for c in np.linspace(-1.0, 1.0, 9):
        Q = law.Q(c)
        g = rng.standard_normal((points, 4))
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        g *= np.where(rng.uniform(size=(points, 1)) < 0.3, 1.0, rng.uniform(size=(points, 1)))
        x = g @ np.linalg.cholesky(Q).T
        P = np.linalg.inv(Q)
        Px = x @ P
        V = np.einsum("ni,ni->n", x, Px)
        assert V.max() <= 1.0 + 1e-9
        xd = field(law, x, c)
        xd[:, 3] *= z_gain
        Vd = 2 * np.einsum("ni,ni->n", Px, xd)
        curv = np.einsum("ni,ij,nj->n", Px, law.Q1, Px)  # V' gains -c_dot x^T P Q1 P x
        for cdot in (0.0, -rate, rate):
            worst = max(worst, float(((Vd - cdot * curv + law.alpha * V) / V).max()))
    return worst


def test_lyapunov_decrease_on_the_true_augmented_loop_sampled_here():
    """V' + alpha V <= 0 with V = x^T Q(c)^-1 x at points of E(c), for c_dot = 0 and at the
    rate bound |c_dot| <= curvature_slope_max * max |s_dot| (max |s_dot| <= u + k1 box_s1)."""
    law = Law(_raw(INTEGRAL))
    assert _worst_ratio(law) <= 1e-9
    # the check can fail: with the integral's sign reversed (z' = -y1) V increases somewhere
    assert _worst_ratio(law, z_gain=-1.0, points=5000) > 1e-3


def _settle(path: Path, x0, t_final: float, c: float = 0.0):
    law = Law(_raw(path))
    x0 = np.asarray(x0[:law.n], dtype=float)

    def rhs(_t, x):
        return field(law, x[None], c, SLIP)[0]

    sol = solve_ivp(rhs, (0.0, t_final), x0, method="RK45", rtol=1e-9, atol=1e-12,
                    max_step=0.5, t_eval=np.linspace(0, t_final, 4001))
    assert sol.success
    return law, sol


def test_integral_action_removes_the_offset_of_a_constant_slip():
    """A constant slip d = 0.005 m/s in y1': the integral design drives y1 to 0, the design
    without integral action keeps the steady offset its equilibrium predicts."""
    # a start in E whose theta stays inside the central slab |theta| < pi/4 (no slab edge:
    # the law is discontinuous there, and an edge can hold a sliding motion that an adaptive
    # step would crawl along)
    x0 = np.array([0.3, 0.3, -0.3, 0.0])
    law, sol = _settle(INTEGRAL, x0, 1500.0)
    P = np.linalg.inv(law.Q(0.0))
    assert x0 @ P @ x0 < 1.0  # the start lies in E
    assert np.abs(sol.y[0]).max() < math.pi / 4
    y1 = sol.y[2]
    assert abs(y1[-1]) < 1e-3 and np.abs(y1[-400:]).max() < 1e-3
    # at the shifted equilibrium theta = -asin(d/u) holds the slip off and z carries the bias
    assert sol.y[0, -1] == pytest.approx(-math.asin(SLIP / law.u), abs=1e-3)

    plain, ref = _settle(PLAIN, x0, 1500.0)
    # its equilibrium at c = 0 in the central slab: s1 = 0, sin(theta) = -d/u and
    # K_theta theta + K_y1 y1 = 0 (k_i* = 0), so y1 = -K_theta theta / K_y1
    K = np.linalg.solve(plain.Q(0.0), plain.Y0[2])
    th = -math.asin(SLIP / plain.u)
    offset = -K[0] * th / K[2]
    assert abs(offset) > 0.1  # a steady offset of 13.5 cm
    assert ref.y[2, -1] == pytest.approx(offset, rel=1e-3)
    assert np.abs(ref.y[2, -400:] - offset).max() < 1e-4  # steady, not decaying


@pytest.mark.slow
def test_the_preset_solves_and_the_recheck_certifies_it():
    cfg = synthesis.preset("thesis-vt-integral").replace(sample_points=20000)
    art = synthesis.synthesize(cfg)
    c = art["certificate"]
    assert c["certified"] is True, {k: v["value"] for k, v in c["checks"].items() if not v["ok"]}
    assert c["margin"] < 0 and c["margin_between"] < 0
    assert c["sampled"]["inside"]["violations"] == 0
    assert art["n"] == 4 and art["integral"]["box"] == 30.0
    ext = c["region"]["extents"]
    assert len(ext) == 4 and ext[0] >= 2.5 and ext[1] >= 1.0 and ext[2] >= 1.0


def test_a_broken_augmented_certificate_is_refused(art):
    # z's row removed from the stored system: the re-derivation names it
    d = art.to_dict()
    d["system"]["A"]["c0"][:, 3, 2] = 0.0
    rc = synthesis.recheck(pwapv_contract.validate_artifact(d), 10, sample_points=2000)
    assert not rc["certified"] and "system.A.c0" in rc["checks"]["system_rederived"]["value"]
    # the steering on z reversed: the LMIs and the sampled loop on the true kinematics fail
    d = art.to_dict()
    Q0 = d["decision"]["Q"]["c0"]
    for key in ("c0", "c1"):
        Y = d["decision"]["Y"][key]
        K = np.linalg.solve(Q0, Y[:, 0].T).T
        K[:, 3] *= -1.0
        Y[:, 0] = K @ Q0 if key == "c0" else Y[:, 0]
    rc = synthesis.recheck(pwapv_contract.validate_artifact(d), 10, sample_points=2000)
    assert not rc["certified"] and not rc["checks"]["lmi_dense"]["ok"]
    assert rc["checks"]["sampled_inside_E"]["value"] > 0


@pytest.mark.parametrize("edit,match", [
    (lambda o: o.pop("integral"), r"artifact key 'n': expected 3"),
    (lambda o: o["integral"].update(of="s1"), r"artifact key 'integral\.of': expected 'y1'"),
    (lambda o: o["integral"].update(state="w"), r"artifact key 'integral\.state'"),
    (lambda o: o["integral"].update(box=-1.0), r"artifact key 'integral\.box': expected a "
                                               r"positive half-width"),
    (lambda o: o["integral"].pop("box"), r"artifact key 'integral\.box' is missing"),
    (lambda o: o["integral"].update(gain=1.0), r"artifact key 'integral\.gain'"),
    (lambda o: o.update(integral=[1]), r"artifact key 'integral': expected an object"),
    (lambda o: o["state_names"].__setitem__(3, "q"), r"artifact key 'state_names'"),
    (lambda o: o["certificate"]["region"]["box"].pop("z"),
     r"artifact key 'certificate\.region\.box\.z' is missing"),
])
def test_the_integral_block_is_validated(edit, match):
    obj = _raw(INTEGRAL)
    edit(obj)
    with pytest.raises(pwapv_contract.ArtifactError, match=match):
        pwapv_contract.validate_artifact(pwapv_contract._artifact._from_json(obj))


def test_an_integral_block_on_a_three_state_file_is_refused():
    obj = _raw(PLAIN)
    obj["integral"] = {"of": "y1", "state": "z", "box": 20.0}
    with pytest.raises(pwapv_contract.ArtifactError, match=r"'state_names'.*'z'"):
        pwapv_contract.validate_artifact(pwapv_contract._artifact._from_json(obj))


def test_the_three_state_file_still_validates_unchanged():
    art = pwapv_contract.load_artifact(PLAIN)
    assert art["n"] == 3 and "integral" not in art and art.certified is True
    assert art["certificate"]["region"]["box"].keys() == {"theta", "s1", "y1"}
    # its content is read back as it was written
    assert copy.deepcopy(_raw(PLAIN))["decision"]["Q"]["c0"] == art["decision"]["Q"]["c0"].tolist()


@pytest.mark.parametrize("path", [PLAIN, INTEGRAL], ids=["thesis-vt", "thesis-vt-integral"])
def test_pwapv_check_passes(path, capsys):
    assert cli.main(["check", str(path), "--samples", "20000"]) == 0
    assert "certified (re-checked" in capsys.readouterr().out


def test_the_piecewise_quadratic_analysis_refuses_an_integral_file(capsys):
    assert cli.main(["check", str(INTEGRAL), "--pwq", "--samples", "2000"]) == 2
    assert "covers the 3-state law [theta, s1, y1] only" in capsys.readouterr().err

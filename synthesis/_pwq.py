"""Piecewise-quadratic analysis certificate of an existing virtual-target law up to theta = +-pi.

Issue 11 asks to certify theta0 = +-pi on the path. One quadratic V cannot (README, "Virtual
target"); see docs/theta-pi.md for what can and cannot be certified there at all. This module
searches, for the EXISTING law of a `soeanto` virtual-target artifact (analysis only: the gains
are not changed), a continuous piecewise-quadratic V on the chart theta in [-pi, pi]:

    V(x) = [x; 1]^T Pbar_i [x; 1]   on slab i (theta in [a_i, b_i]),   x = (theta, s1, y1),

with Pbar_i* = blkdiag(P, 0) on the central slab (V(0) = 0 and the origin its minimum) and
Pbar_j = Pbar_i + h g^T + g h^T across each facet theta = theta_f (h = (1, 0, 0, -theta_f), g a
free 4-vector): V_j - V_i = 2 (theta - theta_f) g^T [x; 1] vanishes on the facet, so V is
continuous. V does not depend on c, so c_dot does not enter V' (both c_dot vertices hold
trivially).

**Vertices.** In slab i at curvature c, for each end of the target speed range (w = c s_dot,
s_dot in `speed_range` on |s1| <= box_s1) and each of two lines that enclose sin(theta) on the
slab (central: sigma theta with sigma in [sin(b)/b, 1]; outer: m theta + b_lo, m theta + b_hi
with m the chord slope, exact by concavity of sin on [0, pi]), the loop is x' = A [x; 1] with

    theta' = K_i(c) x + k_i(c),  s1' = -k1 s1 + w y1,  y1' = u (m theta + b) - w s1,

and the true field at every point of the slab is a convex combination of these (V' is affine in
the field), so the vertex conditions cover it.

**Conditions** (all linear in (P, g, multipliers); `D3` = blkdiag(I3, 0)):

- decrease: Pbar A + A^T Pbar + alpha Pbar + tau Sigma_i + lam (e4 e4^T - Pbar) <= t I4 on
  the outer slabs (Sigma_i the S-procedure form of (theta - a)(b - theta) >= 0, tau >= 0 a
  variable per slab and vertex; lam a fixed multiplier of 1 - V >= 0, so the condition is only
  needed on D); the central slab without S-procedure (homogeneous), P A + A^T P + alpha P
  <= t I3. t < 0 is the margin. The multipliers do not depend on c, so the re-check can
  evaluate the LMIs at any c.
- positivity: Pbar_i - eps D3 - tau' Sigma_i >= 0 (V >= eps |x|^2 on the slab).
- box: Pbar_i - e_s e_s^T / box_s1^2 - nu Sigma_i >= 0 (V >= s1^2/box^2, so |s1| <= box_s1
  on D = {V <= 1}, where the speed range holds).
- points: V(x0) <= 1 - 1e-6 for each of `contains`.
- reach: V_4(pi, 0, 0) <= 1 and V_4(pi, s1, y1) >= 1 + eps_f (s1^2 + y1^2) (and the same at
  -pi on slab 0): D touches the faces theta = +-pi at (+-pi, 0, 0) only, where the law must
  point inward (r~(pi^-) < 0 < r~(-pi^+); checked, not imposed: it is a property of the law).

The certified set is D = {x : |theta| <= pi, V(x) <= 1} in the chart. `pwq_recheck` re-checks
every LMI in numpy on a grid 10x finer than the solve grid and between its points, re-derives
the enclosures, the facet continuity, the inward law at the faces, the transversal crossing of
every facet on D (no sliding, so the Caratheodory solutions are unique there), and samples V'
<= -alpha V on the true nonlinear loop inside D.
"""

from __future__ import annotations

import math
import time

import cvxpy as cp
import numpy as np

from pwapv_contract import ArtifactError

from ._solve import solve
from ._vt import speed_range


N = 4  # [theta, s1, y1, 1]
SLACK = 1e-4  # widening of every enclosure, so the re-check's grid enclosures fit inside
PSD_MARGIN = 1e-7  # each ">= 0" is imposed ">= 1e-7 I": the re-check then needs no tolerance


def _affine(d: dict, c: float) -> np.ndarray:
    return np.asarray(d["c0"], dtype=float) + c * np.asarray(d["c1"], dtype=float)


def law_at(art: dict, c: float) -> tuple[np.ndarray, np.ndarray]:
    """The artifact's steering law at curvature `c` [1/m]: K (M, 3) [rad/s per unit], k (M,).

    r~ = K_i(c) x + k_i(c) on slab i with K_i = Y_i(c) Q(c)^-1 (the thesis's parametrisation).
    """
    dec = art["decision"]
    Q = _affine(dec["Q"], c)
    Y = _affine(dec["Y"], c)[:, 0, :]
    return Y @ np.linalg.inv(Q), _affine(dec["k"], c)[:, 0]


def sin_lines(edges: np.ndarray, istar: int, slack: float = SLACK) -> np.ndarray:
    """Two lines (m, b) per slab between which sin(theta) lies on the slab: (M, 2, 2).

    Central slab (holds 0): m = sin(t)/t at its ends (the smaller, since sin(t)/t decreases in
    |t| on (0, pi)) and 1, b = 0. Outer slabs: the chord slope m; sin is concave on [0, pi] and
    convex on [-pi, 0], so sin - m theta lies between its value at the slab ends (chord) and at
    the tangent point cos(theta*) = m. Each bound widened by `slack`.
    """
    M = len(edges) - 1
    out = np.empty((M, 2, 2))
    for i in range(M):
        a, b = float(edges[i]), float(edges[i + 1])
        if i == istar:
            sig = min(math.sin(t) / t for t in (a, b))
            out[i] = [[sig - slack, 0.0], [1.0 + slack, 0.0]]
            continue
        m = (math.sin(b) - math.sin(a)) / (b - a)
        chord = math.sin(a) - m * a
        ts = math.acos(max(-1.0, min(1.0, m)))
        ts = ts if a <= ts <= b else -ts
        tang = math.sin(ts) - m * ts
        lo, hi = min(chord, tang), max(chord, tang)
        out[i] = [[m, lo - slack], [m, hi + slack]]
    return out


def slab_form(a: float, b: float) -> np.ndarray:
    """The (4, 4) form of (theta - a)(b - theta) in [x; 1] (>= 0 on the slab)."""
    S = np.zeros((N, N))
    S[0, 0] = -1.0
    S[0, 3] = S[3, 0] = (a + b) / 2
    S[3, 3] = -a * b
    return S


def vertex_matrix(K: np.ndarray, k: float, line, w: float, u: float, k1: float) -> np.ndarray:
    """The (4, 4) matrix A with x' = A[:3] [x; 1] at one vertex (last row zero).

    **Arguments:** `K` (3,) and `k` the slab's law at this c; `line` (m, b) of `sin_lines`;
    `w` = c s_dot [rad/s]; `u` forward speed [m/s]; `k1` Soeanto's gain [1/s].
    """
    A = np.zeros((N, N))
    A[0, :3], A[0, 3] = K, k
    A[1, 1], A[1, 2] = -k1, w
    A[2, 0], A[2, 1], A[2, 3] = u * line[0], -w, u * line[1]
    return A


def _facet_h(theta_f: float) -> np.ndarray:
    return np.array([1.0, 0.0, 0.0, -theta_f])


def _face_T(theta: float) -> np.ndarray:
    """[x; 1] = T z with z = (s1, y1, 1) on the plane theta = `theta`: (4, 3)."""
    T = np.zeros((N, 3))
    T[0, 2] = theta
    T[1, 0] = T[2, 1] = T[3, 2] = 1.0
    return T


def _sym(X):
    return (X + X.T) / 2


def pwq_problem_data(art: dict, grid_points: int | None = None) -> dict:
    """The fixed numbers of the analysis for a `soeanto` virtual-target artifact.

    **Returns:** `edges` (M+1,), `istar`, `u` [m/s], `k1` [1/s], `box_s1` [m], `grid` (G,)
    [1/m] (the artifact's grid unless `grid_points`), `speed` (M, 2) [m/s] (widened by SLACK),
    `lines` (M, 2, 2) (`sin_lines`).
    """
    tgt = art["target"]
    if tgt.get("mode") != "soeanto":
        raise ArtifactError(f"target.mode = {tgt.get('mode')!r}: the piecewise-quadratic "
                            "analysis covers virtual-target artifacts with mode 'soeanto' only")
    edges = np.asarray(art["regions"]["edges"], dtype=float)
    istar = int(art["regions"]["istar"])
    box_s1 = float(art["certificate"]["region"]["box"]["s1"])
    u, k1 = float(art["path"]["speed"]), float(tgt["k1"])
    grid = (np.asarray(art["rho"]["grid"], dtype=float) if grid_points is None
            else np.linspace(art["rho"]["min"], art["rho"]["max"], grid_points))
    speed = speed_range(edges, "soeanto", u, k1, None, box_s1)
    speed = speed + np.array([-SLACK, SLACK])
    return {"edges": edges, "istar": istar, "u": u, "k1": k1, "box_s1": box_s1, "grid": grid,
            "speed": speed, "lines": sin_lines(edges, istar)}


def solve_pwq(art: dict, alpha: float = 0.02, eps: float = 1e-3, eps_face: float = 1e-3,
              grid_points: int | None = None, solver: str = "CLARABEL", lam: float = 0.3,
              contains=()) -> dict:
    """Search a continuous piecewise-quadratic V for the artifact's law (analysis only).

    **Arguments:** `art`: a validated `soeanto` virtual-target artifact; `alpha`: decay rate
    [1/s] of V' <= -alpha V; `eps`: V >= eps |x|^2 on every slab; `eps_face`: V(+-pi, s1, y1)
    >= 1 + eps_face (s1^2 + y1^2); `grid_points`: curvature grid (default: the artifact's);
    `solver`: the cvxpy solver (Clarabel; no fallback); `lam`: the fixed S-procedure multiplier
    of 1 - V >= 0 (the decrease is needed on D only; without it the outer slabs' conditions
    would have to hold for unbounded y1, which is infeasible: y1 is damped only through theta);
    `contains`: (P, 3) further points D must hold (V(x0) <= 1 - 1e-6, linear in Pbar).

    **Returns:** a JSON-able dict: `solver`, `status`, `solve_time_s` [s], `margin` t (the
    solver's; < 0 wanted), `alpha`, `eps`, `eps_face`, `grid` (G,), `edges`, `speed` (M, 2),
    `lines` (M, 2, 2), `Pbar` (M, 4, 4) and the multipliers `tau` (M, 4) (decrease, per
    vertex), `tau_pos` (M,), `nu_box` (M,) (0 on the central slab). Infeasibility or a solver
    failure is reported in `status` (with `Pbar` null), never raised.
    """
    d = pwq_problem_data(art, grid_points)
    edges, istar, M = d["edges"], d["istar"], len(d["edges"]) - 1
    P = cp.Variable((3, 3), symmetric=True, name="P")
    g = {f: cp.Variable(N, name=f"g_{f}") for f in range(1, M)}  # facet f = edges[f]
    Pc = cp.bmat([[P, np.zeros((3, 1))], [np.zeros((1, 3)), np.zeros((1, 1))]])
    Pbar = {istar: Pc}
    for i in range(istar + 1, M):  # upward: facet edges[i] between i-1 and i
        h = _facet_h(edges[i]).reshape(N, 1)
        gi = cp.reshape(g[i], (N, 1), order="C")
        Pbar[i] = Pbar[i - 1] + h @ gi.T + gi @ h.T
    for i in range(istar - 1, -1, -1):  # downward: facet edges[i + 1] between i and i + 1
        h = _facet_h(edges[i + 1]).reshape(N, 1)
        gi = cp.reshape(g[i + 1], (N, 1), order="C")
        Pbar[i] = Pbar[i + 1] - h @ gi.T - gi @ h.T
    t = cp.Variable(name="t")
    tau = cp.Variable((M, 4), nonneg=True, name="tau")
    tau_pos = cp.Variable(M, nonneg=True, name="tau_pos")
    nu = cp.Variable(M, nonneg=True, name="nu_box")
    D3 = np.diag([1.0, 1.0, 1.0, 0.0])
    E44 = np.zeros((N, N))
    E44[3, 3] = 1.0
    Es = np.zeros((N, N))
    Es[1, 1] = 1.0 / d["box_s1"] ** 2
    cons = [t >= -1.0, tau[istar] == 0, tau_pos[istar] == 0, nu[istar] == 0,
            P >> eps * np.eye(3), P - Es[:3, :3] >> PSD_MARGIN * np.eye(3)]
    for i in range(M):
        if i == istar:
            continue
        S = slab_form(edges[i], edges[i + 1])
        cons += [_sym(Pbar[i] - eps * D3 - tau_pos[i] * S) >> PSD_MARGIN * np.eye(N),
                 _sym(Pbar[i] - Es - nu[i] * S) >> PSD_MARGIN * np.eye(N)]
    for c in d["grid"]:
        K, k = law_at(art, float(c))
        for i in range(M):
            for v, (e_w, e_s) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
                A = vertex_matrix(K[i], k[i], d["lines"][i, e_s], c * d["speed"][i, e_w],
                                  d["u"], d["k1"])
                if i == istar:
                    L = P @ A[:3, :3] + A[:3, :3].T @ P + alpha * P
                    cons.append(_sym(L) << t * np.eye(3))
                else:
                    S = slab_form(edges[i], edges[i + 1])
                    L = (Pbar[i] @ A + A.T @ Pbar[i] + alpha * Pbar[i] + tau[i, v] * S
                         + lam * (E44 - Pbar[i]))
                    cons.append(_sym(L) << t * np.eye(N))
    Ez = np.zeros((3, 3))
    Ez[2, 2] = 1.0
    for i, th in ((M - 1, math.pi), (0, -math.pi)):
        T = _face_T(th)
        G = T.T @ Pbar[i] @ T
        cons += [_sym(G - Ez) >> eps_face * np.diag([1.0, 1.0, 0.0]), G[2, 2] <= 1.0]
    for x0 in np.asarray(contains, dtype=float).reshape(-1, 3):
        i = int(np.clip(np.searchsorted(edges, x0[0], side="right") - 1, 0, M - 1))
        z = np.r_[x0, 1.0]
        cons.append(z @ Pbar[i] @ z <= 1 - 1e-6)
    prob = cp.Problem(cp.Minimize(t), cons)
    t0 = time.perf_counter()
    rec = solve(prob, solver, fallback=False)
    out = {"solver": rec.solver, "status": rec.status, "iterations": rec.iterations,
           "solve_time_s": rec.solve_time_s, "wall_time_s": time.perf_counter() - t0,
           "alpha": float(alpha), "lam": float(lam), "eps": float(eps),
           "eps_face": float(eps_face),
           "contains": np.asarray(contains, dtype=float).reshape(-1, 3).tolist(),
           "grid": d["grid"].tolist(), "edges": edges.tolist(), "speed": d["speed"].tolist(),
           "lines": d["lines"].tolist(), "istar": istar}
    if not rec.ok or t.value is None:
        out.update(margin=None, Pbar=None, tau=None, tau_pos=None, nu_box=None)
        return out
    Pv = np.array([_sym(np.asarray(Pbar[i].value, dtype=float)) for i in range(M)])
    out.update(margin=float(t.value), Pbar=Pv.tolist(),
               tau=np.maximum(np.asarray(tau.value), 0.0).tolist(),
               tau_pos=np.maximum(np.asarray(tau_pos.value), 0.0).tolist(),
               nu_box=np.maximum(np.asarray(nu.value), 0.0).tolist())
    return out


# ---------------------------------------------------------------------------------------------
# The independent numpy re-check. It uses only the artifact and the certificate's numbers
# (Pbar, multipliers, lines, speed range); the enclosures are re-derived on a grid with a
# Lipschitz margin (not by the concavity argument used above), the LMIs are rebuilt here.


def _ellipse_extreme(G: np.ndarray, gamma: float, a: np.ndarray, a0: float, sign: float):
    """max (sign=+1) or min (sign=-1) of a . p + a0 over {p in R^2: [p; 1]^T G [p; 1] <= gamma}.

    G (3, 3) with G[:2, :2] > 0 (checked by the caller). Returns nan if the set is empty.
    Closed form: centre p0 = -G2^-1 g, radius^2 R = gamma - G22 + g^T G2^-1 g; the extreme is
    a . p0 + a0 + sign sqrt(R a^T G2^-1 a).
    """
    G2, gv, g0 = G[:2, :2], G[:2, 2], G[2, 2]
    Gi = np.linalg.inv(G2)
    p0 = -Gi @ gv
    R = gamma - g0 + gv @ Gi @ gv
    if R < 0:
        return float("nan")
    return float(a @ p0 + a0 + sign * math.sqrt(R * max(a @ Gi @ a, 0.0)))


def _slice(Pbar: np.ndarray, theta: float) -> np.ndarray:
    T = _face_T(theta)
    return T.T @ Pbar @ T


def recheck_enclosures(cert: dict, art: dict, points: int = 200001) -> dict:
    """Do the certificate's sin lines and speed range enclose the truth on every slab?

    sin(theta) - (m theta + b) is checked on a grid of `points` per slab widened by its
    Lipschitz bound (1 + |m|) * spacing / 2; the speed range s_dot = u cos(theta) + k1 s1 over
    the whole slab (theta up to +-pi) and |s1| <= box_s1 likewise (|d cos| <= 1). Returns
    per-check {"ok", "value"} with the smallest slack found.
    """
    edges, lines = np.asarray(cert["edges"]), np.asarray(cert["lines"])
    u, k1 = float(art["path"]["speed"]), float(art["target"]["k1"])
    s1_bar = float(art["certificate"]["region"]["box"]["s1"])
    true = np.empty((len(edges) - 1, 2))
    worst = np.inf
    for i in range(len(edges) - 1):
        th = np.linspace(edges[i], edges[i + 1], points)
        pad = (th[1] - th[0]) / 2
        s = np.sin(th)
        (m_lo, b_lo), (m_hi, b_hi) = lines[i]
        if m_lo == m_hi:  # outer slab: two parallel lines
            lo = s - (m_lo * th + b_lo) - (1 + abs(m_lo)) * pad
            hi = (m_hi * th + b_hi) - s - (1 + abs(m_hi)) * pad
        else:  # central slab: sector sigma theta, sin(t)/t with Lipschitz 1/2 on |t| <= pi/2
            nz = th[th != 0]
            lo = np.sin(nz) / nz - m_lo - 0.5 * pad
            hi = m_hi - np.sin(nz) / nz - 0.5 * pad
        worst = min(worst, float(lo.min()), float(hi.min()))
        cs = np.cos(th)
        true[i] = (u * (cs.min() - pad) - k1 * s1_bar, u * (cs.max() + pad) + k1 * s1_bar)
    stored = np.asarray(cert["speed"])
    s_slack = float(min((true[:, 0] - stored[:, 0]).min(), (stored[:, 1] - true[:, 1]).min()))
    return {"sin_lines": {"ok": worst >= 0, "value": worst},
            "speed_range": {"ok": s_slack >= 0, "value": s_slack}}


def decrease_lmi(cert: dict, art: dict, i: int, c: float, vertex: int, gamma: float = 1.0
                 ) -> np.ndarray:
    """The decrease LMI of slab `i` at curvature `c` and `vertex` (0..3), which must be < 0.

    Outer slab: Pbar A + A^T Pbar + alpha Pbar + tau Sigma + lam (gamma e4 e4^T - Pbar) (4, 4),
    i.e. V' + alpha V <= 0 where theta is in the slab and V <= gamma. Central: the (3, 3) block
    P A + A^T P + alpha P (every x). Rebuilt here from the certificate's numbers.
    """
    Pbar = np.asarray(cert["Pbar"])[i]
    edges, istar = np.asarray(cert["edges"]), int(cert["istar"])
    e_w, e_s = ((0, 0), (0, 1), (1, 0), (1, 1))[vertex]
    K, k = law_at(art, c)
    u, k1 = float(art["path"]["speed"]), float(art["target"]["k1"])
    line = np.asarray(cert["lines"])[i, e_s]
    w = c * np.asarray(cert["speed"])[i, e_w]
    A = np.zeros((N, N))
    A[0, :3], A[0, 3] = K[i], k[i]
    A[1, 1], A[1, 2] = -k1, w
    A[2, 0], A[2, 1], A[2, 3] = u * line[0], -w, u * line[1]
    L = Pbar @ A + A.T @ Pbar + cert["alpha"] * Pbar
    if i == istar:
        return _sym(L[:3, :3])
    a, b = edges[i], edges[i + 1]
    S = np.zeros((N, N))
    S[0, 0], S[0, 3], S[3, 0], S[3, 3] = -1.0, (a + b) / 2, (a + b) / 2, -a * b
    E = np.zeros((N, N))
    E[3, 3] = gamma
    return _sym(L + cert["tau"][i][vertex] * S + cert["lam"] * (E - Pbar))


def _law_curvature_bound(art: dict, lo: float, hi: float) -> float:
    """Upper bound of max_i |K_i''(c)| (2-norm) on [lo, hi]: K = Y Q^-1, Y and Q affine in c.

    K'' = -2 Y1 R Q1 R + 2 Y R Q1 R Q1 R with R = Q^-1, |R| <= 1 / min lambda_min(Q) (concave in
    c, so the interval ends bound it) and |Y(c)| <= the larger of its ends (convex).
    """
    dec = art["decision"]
    Q1 = np.asarray(dec["Q"]["c1"], dtype=float)
    q1 = float(np.linalg.norm(Q1, 2))
    lmin = min(float(np.linalg.eigvalsh(_affine(dec["Q"], c)).min()) for c in (lo, hi))
    rho = 1.0 / lmin
    Y1 = np.asarray(dec["Y"]["c1"], dtype=float)[:, 0, :]
    out = 0.0
    for i in range(Y1.shape[0]):
        y = max(float(np.linalg.norm(_affine(dec["Y"], c)[i, 0])) for c in (lo, hi))
        out = max(out, 2 * float(np.linalg.norm(Y1[i])) * rho ** 2 * q1
                  + 2 * y * rho ** 3 * q1 ** 2)
    return out


def pwq_samples(cert: dict, art: dict, points: int, seed: int = 0, gamma: float = 1.0,
                chunk: int = 250_000) -> dict:
    """Sampled V' <= -alpha V on the TRUE nonlinear kinematic loop inside D = {V <= gamma}.

    The loop (2.12) with Soeanto's target s_dot = u cos(theta) + k1 s1, w = c s_dot, the law
    r~ = K_i(c) x + k_i(c) of the chart slab of theta (theta = pi on the last slab, -pi on the
    first: the two sides of the wrap), theta' = r~, s1' = u cos(theta) + w y1 - s_dot,
    y1' = u sin(theta) - w s1; V' = 2 [x; 1]^T Pbar_i [x'; 0] (V does not depend on c).

    **Sampling:** c uniform on the artifact's range; theta uniform on [-pi, pi], except 2 % of
    the samples exactly at theta = +-pi and 2 % exactly on the facets (either side's law);
    (s1, y1) uniform in the slice {V(theta, ., .) <= gamma} (an ellipse), a quarter of them on
    its boundary. Returns `samples`, `violations` ((V' + alpha V) / V > 1e-9), `worst_ratio`,
    `max_abs_s1`, `max_abs_r_tilde`, and `min_theta_dot_at_pi` (the largest theta' seen at
    theta = +pi, which must be < 0).
    """
    rng = np.random.default_rng(seed)
    Pb = np.asarray(cert["Pbar"])
    edges = np.asarray(cert["edges"])
    M = len(edges) - 1
    u, k1, alpha = float(art["path"]["speed"]), float(art["target"]["k1"]), cert["alpha"]
    cmin, cmax = art["rho"]["min"], art["rho"]["max"]
    dec = art["decision"]
    Qc0, Qc1 = np.asarray(dec["Q"]["c0"]), np.asarray(dec["Q"]["c1"])
    Y0, Y1 = np.asarray(dec["Y"]["c0"])[:, 0], np.asarray(dec["Y"]["c1"])[:, 0]
    kk0, kk1 = np.asarray(dec["k"]["c0"])[:, 0], np.asarray(dec["k"]["c1"])[:, 0]
    done, viol, worst, smax, rmax, at_pi = 0, 0, -np.inf, 0.0, 0.0, -np.inf
    while done < points:
        m = min(chunk, points - done)
        c = rng.uniform(cmin, cmax, m)
        th = rng.uniform(-math.pi, math.pi, m)
        pick = rng.uniform(size=m)
        th = np.where(pick < 0.01, math.pi, np.where(pick < 0.02, -math.pi, th))
        facet = (pick >= 0.02) & (pick < 0.04)
        th = np.where(facet, rng.choice(edges[1:-1], m), th)
        reg = np.clip(np.searchsorted(edges, th, side="right") - 1, 0, M - 1)
        reg = np.where(th == math.pi, M - 1, reg)
        # on a facet, either side's law (the region below or above it)
        below = facet & (rng.uniform(size=m) < 0.5)
        reg = np.where(below, np.maximum(reg - 1, 0), reg)
        P = Pb[reg]  # (m, 4, 4)
        # slice ellipse at this theta: q(p) = [p; 1]^T G [p; 1], G from [x; 1] = T [p; 1]
        G2 = P[:, 1:3, 1:3]
        gv = P[:, 1:3, 0] * th[:, None] + P[:, 1:3, 3]
        g0 = P[:, 0, 0] * th ** 2 + 2 * P[:, 0, 3] * th + P[:, 3, 3]
        Gi = np.linalg.inv(G2)
        p0 = -np.einsum("nij,nj->ni", Gi, gv)
        R = gamma - g0 + np.einsum("ni,ni->n", gv, -p0)
        ok = R > 0
        d = rng.standard_normal((m, 2))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rad = np.where(rng.uniform(size=m) < 0.25, 1.0, np.sqrt(rng.uniform(size=m)))
        # empty slices (R <= 0) are dropped below; a unit factor keeps the batch factorisable
        Lc = np.linalg.cholesky(Gi * np.where(R > 0, R, 1.0)[:, None, None])
        p = p0 + np.einsum("nij,nj->ni", Lc, d * rad[:, None])
        x = np.column_stack([th, p])[ok]
        c, reg, P = c[ok], reg[ok], P[ok]
        X = np.column_stack([x, np.ones(len(x))])
        V = np.einsum("ni,nij,nj->n", X, P, X)
        Q = Qc0[None] + c[:, None, None] * Qc1[None]
        Y = Y0[reg] + c[:, None] * Y1[reg]
        r_t = np.einsum("ni,ni->n", Y, np.linalg.solve(Q, x[..., None])[..., 0]) \
            + kk0[reg] + c * kk1[reg]
        sdot = u * np.cos(x[:, 0]) + k1 * x[:, 1]
        w = c * sdot
        xd = np.column_stack([r_t, u * np.cos(x[:, 0]) + w * x[:, 2] - sdot,
                              u * np.sin(x[:, 0]) - w * x[:, 1], np.zeros(len(x))])
        Vd = 2 * np.einsum("ni,nij,nj->n", X, P, xd)
        keep = V <= gamma
        ratio = (Vd + alpha * V)[keep] / np.maximum(V[keep], 1e-300)
        viol += int(np.sum(ratio > 1e-9))
        if keep.any():
            worst = max(worst, float(ratio.max()))
            smax = max(smax, float(np.abs(x[keep, 1]).max()))
            rmax = max(rmax, float(np.abs(r_t[keep]).max()))
            on_pi = keep & (x[:, 0] == math.pi)
            if on_pi.any():
                at_pi = max(at_pi, float(r_t[on_pi].max()))
        done += int(keep.sum())
    return {"samples": done, "violations": viol, "worst_ratio": worst, "max_abs_s1": smax,
            "max_abs_r_tilde": rmax, "max_theta_dot_at_pi": at_pi}


def pwq_recheck(cert: dict, art: dict, dense_factor: int = 10, sample_points: int = 1_000_000,
                seed: int = 0) -> dict:
    """Re-check a piecewise-quadratic certificate in numpy and decide `certified`.

    The certified set is D = {x : |theta| <= pi, V(x) <= gamma}, gamma = max(V(pi, 0, 0),
    V(-pi, 0, 0)) (1 up to the solver's accuracy), so (+-pi, 0, 0) lie in D by definition.

    **Checks** (each {"ok", "value"}): `solved`; `enclosures` (`recheck_enclosures`);
    `continuity` (V_i = V_j on every facet: max |T^T (Pbar_j - Pbar_i) T|); `central_quadratic`
    (no affine part on the central slab); `equilibrium` (k_i* = 0); `multipliers_nonnegative`;
    `decrease_dense` (every decrease LMI on a grid `dense_factor` times finer than the solve grid,
    with c = 0, largest eigenvalue, at level gamma) and `decrease_between` (between those points:
    each LMI is affine in (K(c), k(c), w) with k and w affine in c, so the largest eigenvalue
    at the ends plus 2 |Pbar e_theta| h^2/8 max |K''| bounds it); `positive` (V >= eps |x|^2 on
    every slab, and P > 0); `box_s1` (V >= s1^2 / box^2, so |s1| <= box sqrt(gamma) on D, and
    the speed range still holds there); `faces` (D meets theta = +-pi in a slice whose largest
    theta' at +pi is < 0 and smallest at -pi is > 0, for all c: the law points into D);
    `facets_transversal` (on every facet inside D both sides' theta' have the same strict sign:
    no sliding, so solutions cross and are unique); `sampled` (0 violations of V' <= -alpha V
    in `sample_points` samples of the true loop inside D). `certified` is true only if all hold.

    **Returns:** `checks`, `certified`, `gamma`, `margin` (the largest decrease eigenvalue,
    between points included), `extents` (max |theta|, |s1|, |y1| over D on a theta grid),
    `holds` (V / gamma at (+-pi, 0, 0), a few of the issue's points and the certificate's
    `contains`), `max_V_on_theta_axis` (max V / gamma over
    (theta, 0, 0), |theta| <= pi: <= 1 means D holds the whole loop s1 = y1 = 0), `sampled`,
    `time_s`.
    """
    t0 = time.perf_counter()
    checks: dict = {"solved": {"ok": cert.get("Pbar") is not None
                               and cert.get("status") in ("optimal", "optimal_inaccurate"),
                               "value": cert.get("status")}}
    if not checks["solved"]["ok"]:
        return {"checks": checks, "certified": False, "time_s": time.perf_counter() - t0}
    Pb = np.asarray(cert["Pbar"], dtype=float)
    edges, istar = np.asarray(cert["edges"]), int(cert["istar"])
    M = len(edges) - 1
    gamma = max(_V_at(Pb, M - 1, [math.pi, 0, 0]), _V_at(Pb, 0, [-math.pi, 0, 0]))
    checks.update(recheck_enclosures(cert, art))
    checks.update(_pwq_structure_checks(cert, art, Pb, edges, istar))

    grid = np.asarray(cert["grid"], dtype=float)
    from ._certificate import dense_grid
    dense = dense_grid(grid[0], grid[-1], len(grid), dense_factor)
    eig = np.array([[[np.linalg.eigvalsh(decrease_lmi(cert, art, i, c, v, gamma)).max()
                      for v in range(4)] for c in dense] for i in range(M)])  # (M, C, 4)
    kpp = _law_curvature_bound(art, dense[0], dense[-1])
    h = float(np.diff(dense).max())
    pad = np.array([2 * np.linalg.norm(Pb[i][:, 0]) * h ** 2 / 8 * kpp for i in range(M)])
    between = np.maximum(eig[:, :-1], eig[:, 1:]).max(axis=(1, 2)) + pad
    checks["decrease_dense"] = {"ok": bool(eig.max() < 0), "value": float(eig.max())}
    checks["decrease_between"] = {"ok": bool(between.max() < 0), "value": float(between.max())}
    checks.update(_pwq_positivity_checks(cert, art, Pb, edges, istar, gamma,
                                         checks["speed_range"]["value"]))
    checks.update(_pwq_face_checks(art, Pb, edges, gamma, dense, kpp, h))

    sampled = pwq_samples(cert, art, sample_points, seed, gamma)
    checks["sampled"] = {"ok": sampled["violations"] == 0 and sampled["samples"] >= sample_points,
                         "value": sampled["violations"]}
    axis, holds = _pwq_holds(cert, Pb, edges, gamma)
    return {"checks": checks, "certified": bool(all(v["ok"] for v in checks.values())),
            "gamma": gamma, "margin": float(max(eig.max(), between.max())),
            "extents": _pwq_extents(Pb, edges, gamma).tolist(), "holds": holds,
            "max_V_on_theta_axis": axis, "sampled": sampled,
            "dense_points": int(len(dense)), "time_s": time.perf_counter() - t0}


def _V_at(Pb: np.ndarray, i: int, x) -> float:
    """V_i(x) = [x, 1]^T Pbar_i [x, 1] of slab i at the state x (3,)."""
    return float(np.r_[x, 1.0] @ Pb[i] @ np.r_[x, 1.0])


def _pwq_structure_checks(cert: dict, art: dict, Pb: np.ndarray, edges: np.ndarray,
                          istar: int) -> dict:
    """`pwq_recheck`'s `continuity`, `central_quadratic`, `equilibrium` and
    `multipliers_nonnegative` checks."""
    M = len(edges) - 1
    checks = {}
    cont = max(float(np.abs(_face_T(edges[f]).T @ (Pb[f] - Pb[f - 1]) @ _face_T(edges[f])).max())
               for f in range(1, M))
    checks["continuity"] = {"ok": cont <= 1e-9 * max(1.0, float(np.abs(Pb).max())),
                            "value": cont}
    checks["central_quadratic"] = {"ok": bool(np.all(Pb[istar][3] == 0)
                                              and np.all(Pb[istar][:, 3] == 0)),
                                   "value": float(np.abs(Pb[istar][3]).max())}
    k_star = max(abs(float(law_at(art, c)[1][istar])) for c in (art["rho"]["min"], 0.0,
                                                               art["rho"]["max"]))
    checks["equilibrium"] = {"ok": k_star <= 1e-12, "value": k_star}
    mult = [np.min(cert["tau"]), np.min(cert["tau_pos"]), np.min(cert["nu_box"]), cert["lam"]]
    checks["multipliers_nonnegative"] = {"ok": bool(min(mult) >= 0), "value": float(min(mult))}
    return checks


def _pwq_positivity_checks(cert: dict, art: dict, Pb: np.ndarray, edges: np.ndarray,
                           istar: int, gamma: float, speed_range: float) -> dict:
    """`pwq_recheck`'s `positive` (V >= eps |x|^2 on every slab) and `box_s1` checks;
    `speed_range`: the enclosures' covered speed (the `speed_range` check's value)."""
    M = len(edges) - 1
    D3 = np.diag([1.0, 1.0, 1.0, 0.0])
    Es = np.zeros((N, N))
    Es[1, 1] = 1.0 / float(art["certificate"]["region"]["box"]["s1"]) ** 2
    pos, box = [float(np.linalg.eigvalsh(Pb[istar][:3, :3]).min()) - cert["eps"]], \
        [float(np.linalg.eigvalsh(Pb[istar][:3, :3] - Es[:3, :3]).min())]
    for i in range(M):
        if i == istar:
            continue
        S = slab_form(edges[i], edges[i + 1])
        pos.append(float(np.linalg.eigvalsh(Pb[i] - cert["eps"] * D3
                                            - cert["tau_pos"][i] * S).min()))
        box.append(float(np.linalg.eigvalsh(Pb[i] - Es - cert["nu_box"][i] * S).min()))
    checks = {"positive": {"ok": min(pos) >= 0, "value": min(pos)}}
    # V >= s1^2/box^2 gives |s1| <= box sqrt(gamma) on D; the speed range must cover that
    s1_reach = float(art["certificate"]["region"]["box"]["s1"]) * math.sqrt(gamma)
    sp_need = float(art["target"]["k1"]) * (s1_reach - float(
        art["certificate"]["region"]["box"]["s1"]))
    checks["box_s1"] = {"ok": min(box) >= 0 and sp_need <= speed_range,
                        "value": [min(box), s1_reach]}
    return checks


def _pwq_face_checks(art: dict, Pb: np.ndarray, edges: np.ndarray, gamma: float,
                     dense: np.ndarray, kpp: float, h: float) -> dict:
    """`pwq_recheck`'s `faces` and `facets_transversal` checks; `kpp`: the bound on |K''|,
    `h`: the largest step of the dense grid `dense`."""
    M = len(edges) - 1
    # faces and facets: the slice {V(theta_f, s1, y1) <= gamma} is an ellipse (G2 > 0 by the
    # positivity check); theta' = K_i(c) x + k_i(c) is affine on it: closed-form extremes.
    cs = dense

    def extreme_rt(i, theta, sign):
        """The extreme of theta' over the slice, all c: dense points, plus the deviation of
        K(c) from its chord between them (|K''| h^2/8 |x|, |x| bounded on the slice)."""
        G = _slice(Pb[i], theta)
        xmax = abs(theta) + sum(max(abs(_ellipse_extreme(G, gamma, e, 0.0, 1.0)),
                                    abs(_ellipse_extreme(G, gamma, e, 0.0, -1.0)))
                                for e in np.eye(2))
        vals = []
        for c in cs:
            K, k = law_at(art, c)
            vals.append(_ellipse_extreme(G, gamma, K[i, 1:], K[i, 0] * theta + k[i], sign))
        return float(np.nanmax(vals) if sign > 0 else np.nanmin(vals)) \
            + sign * kpp * h ** 2 / 8 * xmax

    up = extreme_rt(M - 1, math.pi, 1.0)
    dn = extreme_rt(0, -math.pi, -1.0)
    checks = {"faces": {"ok": up < 0 < dn, "value": [up, dn]}}
    worst_f = np.inf
    for f in range(1, M):
        th = float(edges[f])
        for i in (f - 1, f):
            worst_f = min(worst_f, -extreme_rt(i, th, 1.0) if th > 0 else extreme_rt(i, th, -1.0))
    checks["facets_transversal"] = {"ok": bool(worst_f > 0), "value": float(worst_f)}
    return checks


def _pwq_extents(Pb: np.ndarray, edges: np.ndarray, gamma: float) -> np.ndarray:
    """The extents of D (max |theta|, |s1|, |y1|) on a theta grid (each slice an ellipse)."""
    M = len(edges) - 1
    ext = np.zeros(3)
    for i in range(M):
        for th in np.linspace(edges[i], edges[i + 1], 401):
            G = _slice(Pb[i], th)
            for j in range(2):
                a = np.eye(2)[j]
                v = _ellipse_extreme(G, gamma, a, 0.0, 1.0)
                v2 = _ellipse_extreme(G, gamma, a, 0.0, -1.0)
                if np.isfinite(v):
                    ext[0] = max(ext[0], abs(th))
                    ext[1 + j] = max(ext[1 + j], abs(v), abs(v2))
    return ext


def _pwq_holds(cert: dict, Pb: np.ndarray, edges: np.ndarray, gamma: float
               ) -> tuple[float, dict]:
    """`(max V / gamma on the theta axis, {point: V / gamma})` at (+-pi, 0, 0), a few of the
    issue's points and the certificate's `contains`."""
    M = len(edges) - 1
    axis = max(_V_at(Pb, i, [th, 0.0, 0.0]) for i in range(M)
               for th in np.linspace(edges[i], edges[i + 1], 201)) / gamma
    pts = {"(pi, 0, 0)": [math.pi, 0, 0], "(-pi, 0, 0)": [-math.pi, 0, 0],
           "(2.9, 0, 0)": [2.9, 0, 0], "(0, 1, 0)": [0, 1, 0], "(0, 0, 1.9)": [0, 0, 1.9],
           "(pi, 0, 0.5)": [math.pi, 0, 0.5], "(3, 0, 2)": [3.0, 0, 2.0]}
    for x in cert.get("contains", []):
        pts.setdefault("(" + ", ".join(f"{v:g}" for v in x) + ")", list(x))
    holds = {}
    for name, x in pts.items():
        i = M - 1 if x[0] == math.pi else int(np.clip(np.searchsorted(edges, x[0], "right") - 1,
                                                        0, M - 1))
        holds[name] = _V_at(Pb, i, x) / gamma
    return axis, holds

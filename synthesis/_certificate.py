"""Independent numpy re-check of a controller artifact's certificate.

Everything here is rebuilt from the artifact's own numbers (system, bounds, parameters and
decision values) with the formulas of the thesis written out again, not from the cvxpy
problem: a solver's "optimal" is a claim, and this module is where it is checked.
"""

from __future__ import annotations

import numpy as np


def _affine(d: dict, rho: float) -> np.ndarray:
    return np.asarray(d["c0"]) + rho * np.asarray(d["c1"])


def dense_grid(rho_min: float, rho_max: float, grid_points: int, factor: int) -> np.ndarray:
    """A grid `factor` times finer than the synthesis grid that also holds rho = 0 if in range."""
    g = np.linspace(rho_min, rho_max, (grid_points - 1) * factor + 1)
    if rho_min < 0.0 < rho_max:
        g = np.union1d(g, [0.0])
    return g


def _rate_vertices(formulation: str, rate_max: float) -> tuple[float, ...]:
    return (0.0,) if formulation == "thesis" else (-rate_max, rate_max)


def _sqrt_psd(W: np.ndarray) -> np.ndarray:
    lam, V = np.linalg.eigh((W + W.T) / 2)
    return (V * np.sqrt(np.clip(lam, 0.0, None))) @ V.T


def lmi_lhs(art: dict, i: int, rho: float, rho_dot: float, formulation: str | None = None
            ) -> np.ndarray:
    """The left-hand side of one LMI of region `i` at (rho, rho_dot), which must be < 0.

    For `thesis` and `two-sided` this is (5.9) (central region) or (5.10), with the constant
    blocks -(rho_bar lambda_max)^{-1} I and -eps_1 I removed by their exact Schur complement
    (they add (rho_bar lambda_max + 1/eps_1) I, or 1/eps_1 I for `two-sided`) and the blocks
    Q U_A^T, Q L^T scaled by congruence against -I, -1. Negative definiteness is unchanged.
    For `robust` it is the S-procedure matrix with the multiplier blocks -sigma I and -nu.

    **Arguments:**

    - `art`: a validated artifact. `i`: region index. `rho`: curvature [1/m].
    - `rho_dot`: curvature rate [1/(m s)] (not used by `thesis`, which bounds it through
      dQ/drho <= lambda_max I).
    - `formulation`: override the artifact's formulation (for diagnostics).
    """
    par = art["parameters"]
    form = formulation or par["formulation"]
    sys_, dec, unc = art["system"], art["decision"], art["uncertainty"]
    A = _affine(sys_["A"], rho)[i]
    a = _affine(sys_["a"], rho)[i].reshape(-1, 1)
    B = _affine(sys_["B"], rho)[i]
    Q = _affine(dec["Q"], rho)
    dQ = np.asarray(dec["Q"]["c1"])
    Y = _affine(dec["Y"], rho)[i]
    k = _affine(dec["k"], rho)[i].reshape(-1, 1)
    U_A = _sqrt_psd(unc["W_A"][i])
    W_a = unc["W_a"][i]
    L = art["regions"]["L"][i].reshape(1, -1)
    l = float(art["regions"]["l"][i])
    central = i == art["regions"]["istar"]
    n = A.shape[0]
    mu = float(par["mu"][i])
    I, z, one = np.eye(n), np.zeros((n, 1)), np.ones((1, 1))
    rate = 0.0 if form == "thesis" else rho_dot
    Omega = A @ Q + B @ Y + Q @ A.T + Y.T @ B.T + par["alpha"] * Q - rate * dQ

    if form == "robust":
        v = 0 if rho_dot <= 0 else 1
        sig = float(_affine(dec["multipliers"]["sigma"], rho)[i, v])
        QU = Q @ U_A.T
        if central:
            return np.block([[Omega + sig * I, QU], [QU.T, -sig * I]])
        nu = float(_affine(dec["multipliers"]["nu"], rho)[i, v])
        tau = -1.0 / mu
        vec = a + B @ k - tau * l * (Q @ L.T)
        return np.block([
            [Omega + sig * I + nu * W_a, vec, QU, z],
            [vec.T, tau * (1 - l * l) * one, z.T, one],
            [QU.T, z, -sig * I, z],
            [z.T, one, z.T, -nu * one],
        ])

    e1, e2, e3, e4, e5, e6 = (float(x) for x in par["eps"])
    k_lim = par["k_lim"]
    bound = art["rho"]["rate_max"] * abs(par["lambda_max"]) if form == "thesis" else 0.0
    X = Omega + (bound + 1.0 / e1) * I
    QU = np.sqrt(e1) * Q @ U_A.T
    if central:
        return np.block([[X, QU], [QU.T, -I]])
    w = 1.0 / (1.0 - l * l)
    kap = mu * (1.0 + l * l * w)
    Bk = B @ k
    X = (X
         + kap * ((1 + 1 / e2) * a @ a.T + (1 + e2) * W_a)
         + kap * (a @ Bk.T + Bk @ a.T)
         + (mu * e3 * k_lim ** 2 + mu * e4 * k_lim ** 2 + e5) * W_a
         + l * w * (a @ L @ Q + Q @ L.T @ a.T)
         + (mu / e3 + mu * l ** 4 * w * w / e4 + e6 + mu * k_lim ** 2 * (1 + l * l * w)) * B @ B.T)
    Gamma = l * l * w * w / e5 + l * l * w * w * k_lim ** 2 / e6 + w / mu
    QL = np.sqrt(Gamma) * Q @ L.T
    return np.block([[X, QU, QL], [QU.T, -I, z], [QL.T, z.T, -one]])


def controllability_rank(A: np.ndarray, B: np.ndarray) -> int:
    """Rank of [B, AB, ..., A^{n-1}B] with a tolerance relative to its size."""
    n = A.shape[0]
    blocks = [B]
    for _ in range(n - 1):
        blocks.append(A @ blocks[-1])
    C = np.hstack(blocks)
    s = np.linalg.svd(C, compute_uv=False)
    return int(np.sum(s > 1e-9 * max(1.0, s.max())))


def _worst_eigs(art: dict, grid: np.ndarray, formulation: str | None = None) -> np.ndarray:
    form = formulation or art["parameters"]["formulation"]
    verts = _rate_vertices(form, art["rho"]["rate_max"])
    out = np.empty((art["M"], len(grid)))
    for i in range(art["M"]):
        for j, rho in enumerate(grid):
            worst = -np.inf
            for rd in verts:
                R = lmi_lhs(art, i, rho, rd, form)
                worst = max(worst, np.linalg.eigvalsh(_sym(R)).max())
            out[i, j] = worst
    return out


def _sym(X: np.ndarray) -> np.ndarray:
    return (X + X.T) / 2


def _gains(art: dict, rho: float) -> np.ndarray:
    Q = _affine(art["decision"]["Q"], rho)
    return _affine(art["decision"]["Y"], rho) @ np.linalg.inv(Q)


def recheck(art: dict, dense_factor: int = 10, tol: float = 1e-9) -> dict:
    """Re-check every condition of the certificate in numpy and decide `certified`.

    **Arguments:**

    - `art`: a validated artifact (its `certificate` section is not read, except the solver
      outcome). `dense_factor`: refinement of the dense rho grid (>= 10). `tol`: relative
      tolerance of the equality and bound checks.

    **Returns:** a dict with the largest eigenvalue per region on the synthesis grid
    (`max_eig_grid`, M x N) and on the dense grid (`max_eig_dense`), `dense_grid`,
    controllability ranks on both grids, the side conditions in `checks` (each with `ok`
    and the measured value), `margin` (the worst dense-grid eigenvalue), `cond_Q` and
    `max_abs_K` over the dense grid, and `certified`: true only if every check passed.
    """
    par = art["parameters"]
    form = par["formulation"]
    grid = np.asarray(art["rho"]["grid"], dtype=float)
    dense = dense_grid(art["rho"]["min"], art["rho"]["max"], len(grid), dense_factor)
    M = art["M"]
    solved = bool(art["certificate"].get("solved", False))
    finite = all(np.all(np.isfinite(np.asarray(art["decision"][k][c])))
                 for k in ("Q", "Y", "k") for c in ("c0", "c1"))
    out: dict = {"dense_grid": dense.tolist(), "formulation": form}
    if not finite:
        out.update(certified=False, margin=float("inf"), checks={
            "decision_finite": {"ok": False, "value": "decision values are not finite"}})
        return out

    eg, ed = _worst_eigs(art, grid), _worst_eigs(art, dense)
    out["max_eig_grid"] = eg.tolist()
    out["max_eig_dense"] = ed.tolist()
    out["worst_eig_grid"] = eg.max(axis=1).tolist()
    out["worst_eig_dense"] = ed.max(axis=1).tolist()
    out["worst_rho_dense"] = dense[np.argmax(ed, axis=1)].tolist()
    out["margin"] = float(ed.max())
    out["margin_grid"] = float(eg.max())
    if form == "thesis":
        # Findings item 4: what the thesis's solution does at rho_dot = +rho_bar, kept exactly.
        two = _worst_eigs(art, dense, "two-sided")
        out["two_sided_worst_eig_dense"] = two.max(axis=1).tolist()

    sys_ = art["system"]
    for name, g in (("grid", grid), ("dense", dense)):
        out[f"controllability_rank_{name}"] = [
            [controllability_rank(_affine(sys_["A"], r)[i], _affine(sys_["B"], r)[i]) for r in g]
            for i in range(M)
        ]
    n = art["n"]
    out["uncontrollable_rho_dense"] = sorted({
        float(dense[j]) for i in range(M) for j in range(len(dense))
        if out["controllability_rank_dense"][i][j] < n})

    Qmin = np.array([np.linalg.eigvalsh(_affine(art["decision"]["Q"], r)).min() for r in dense])
    Qmax = np.array([np.linalg.eigvalsh(_affine(art["decision"]["Q"], r)).max() for r in dense])
    K = np.array([_gains(art, r) for r in dense]) if Qmin.min() > 0 else np.full(1, np.inf)
    out["cond_Q"] = float(np.max(Qmax / Qmin)) if Qmin.min() > 0 else float("inf")
    out["max_abs_K"] = float(np.max(np.abs(K)))
    istar = art["regions"]["istar"]
    resid = max(
        float(np.abs(_affine(sys_["a"], r)[istar] + _affine(sys_["B"], r)[istar]
                     @ _affine(art["decision"]["k"], r)[istar]).max()) for r in dense)
    kmax = max(float(np.linalg.norm(_affine(art["decision"]["k"], r), axis=1).max())
               for r in dense)
    checks = {
        "solver_solved": {"ok": solved, "value": art["certificate"].get("status")},
        "lmi_grid": {"ok": bool(eg.max() < 0), "value": float(eg.max())},
        "lmi_dense": {"ok": bool(ed.max() < 0), "value": float(ed.max())},
        "Q_positive_dense": {"ok": bool(Qmin.min() > 0), "value": float(Qmin.min())},
        "equilibrium_residual": {"ok": resid <= tol * 1e3, "value": resid},
    }
    contained = art["uncertainty"].get("containment", {}).get("contained")
    checks["bounds_contained_dense"] = {
        "ok": bool(contained is not None and all(contained)),
        "value": art["uncertainty"].get("containment", {}).get("worst_gauge"),
    }
    if form in ("thesis", "two-sided"):
        # Lemma 4.2 step of the proof needs |k_i(rho)| <= k_lim.
        checks["k_lim"] = {"ok": kmax <= par["k_lim"] * (1 + tol), "value": kmax}
    if form == "thesis":
        lam = float(np.linalg.eigvalsh(np.asarray(art["decision"]["Q"]["c1"])).max())
        checks["dQ_drho_le_lambda_max"] = {
            "ok": lam <= par["lambda_max"] + tol * max(1.0, abs(par["lambda_max"])), "value": lam}
    if form == "robust":
        mult = art["decision"]["multipliers"]
        smin = min(float(_affine(mult[k], r).min()) for k in ("sigma", "nu") for r in dense)
        checks["multipliers_positive"] = {"ok": smin > 0, "value": smin}
    out["checks"] = checks
    out["certified"] = bool(all(c["ok"] for c in checks.values()))
    return out

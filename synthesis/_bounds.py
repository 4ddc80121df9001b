"""Problem 3.2: uncertainty bounds W_A, W_a, and their containment check on a dense grid.

The approximation error e(theta) = f - A~_i x - a~_i depends on theta only, so the
uncertainty is written as Delta A(x) = d_i(theta) e_theta^T, with d_i a polynomial of order
`poly_order` in theta (the thesis's polynomial Delta A), and Delta a(x) the remainder
e(theta) - theta d_i(theta). Equation (3.19) then holds exactly at every sample: a polynomial
Delta a as well would make (3.19) an over-determined interpolation, infeasible in general.

The central region is special: the thesis's LMI (5.9) has no Delta a term, so there the
whole error must be carried by Delta A; Delta a = 0 and d(theta) = e(theta)/theta pointwise.
"""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import numpy as np

from pwapv_contract import thesis

from . import _model
from ._approximation import PWAModel
from ._config import Config
from ._solve import solve, SolveRecord


@dataclasses.dataclass(frozen=True)
class Bounds:
    """Uncertainty bounds (3.8) of every region.

    **Fields:** `W_A`, `W_a`: (M, n, n) PSD. `poly`: (M, poly_order+1, n) coefficients of
    d_i(theta) = sum_p poly[i, p] theta^p (zero for the central region and the printed table).
    `containment`: the dense-grid check, see `containment_check`. `record`: the solver's
    record (`SolveRecord`), or None for the printed table.
    """

    W_A: np.ndarray
    W_a: np.ndarray
    poly: np.ndarray
    containment: dict
    record: SolveRecord | None


def _psd_sqrt(W: np.ndarray) -> np.ndarray:
    lam, V = np.linalg.eigh((W + W.T) / 2)
    return (V * np.sqrt(np.clip(lam, 0.0, None))) @ V.T


def uncertainty_factor(W: np.ndarray) -> np.ndarray:
    """U with U^T U = W (and U U^T = W): the symmetric square root, used in the LMIs."""
    return _psd_sqrt(W)


def solve_bounds(model: PWAModel, poly_order: int, solver: str = "CLARABEL") -> tuple[
        np.ndarray, np.ndarray, np.ndarray, SolveRecord]:
    """Solve problem 3.2: minimise sum_i trace(W_A_i + W_a_i) subject to (3.19)-(3.21).

    **Returns:** `(W_A, W_a, poly, record)`, shapes (M, n, n), (M, n, n), (M, p+1, n).
    """
    n, M = _model.N_STATES, model.M
    thetas = model.samples
    region = model.region_of(thetas)
    errors = model.error(thetas)
    WA = [cp.Variable((n, n), symmetric=True) for _ in range(M)]
    Wa = [cp.Variable((n, n), symmetric=True) for _ in range(M)]
    D = [cp.Variable((poly_order + 1, n)) for _ in range(M)]
    cons = []
    e_theta = np.zeros((n, 1))
    e_theta[_model.THETA] = 1.0
    for i in range(M):
        mask = region == i
        th, e = thetas[mask], errors[mask]
        cons += [WA[i] >> 0, Wa[i] >> 0]
        if i == model.istar:
            cons += [D[i] == 0, Wa[i] == 0]
        for t, ek in zip(th, e):
            if i == model.istar:
                d = ek / t if t != 0.0 else np.zeros(n)
                dA = np.outer(d, e_theta.ravel())
            else:
                powers = t ** np.arange(poly_order + 1)
                d = powers @ D[i]
                dA = cp.reshape(d, (n, 1), order="F") @ e_theta.T
                da = cp.reshape(ek - t * d, (n, 1), order="F")
                cons.append(cp.bmat([[Wa[i], da], [da.T, np.ones((1, 1))]]) >> 0)
            cons.append(cp.bmat([[WA[i], dA.T], [dA, np.eye(n)]]) >> 0)
    objective = cp.Minimize(sum(cp.trace(WA[i] + Wa[i]) for i in range(M)))
    prob = cp.Problem(objective, cons)
    record = solve(prob, solver)
    if not record.ok:
        return (np.full((M, n, n), np.nan), np.full((M, n, n), np.nan),
                np.full((M, poly_order + 1, n), np.nan), record)
    W_A = np.array([(w.value + w.value.T) / 2 for w in WA])
    W_a = np.array([(w.value + w.value.T) / 2 for w in Wa])
    return W_A, W_a, np.array([d.value for d in D]), record


def _effective_WA(W_A: np.ndarray) -> float:
    """min over (s1, y1) of x^T W_A x / theta^2 for x = [theta, s1, y1]: a Schur complement.

    The bound must hold for every x of the slab, whatever s1 and y1 are.
    """
    t = _model.THETA
    rest = [j for j in range(W_A.shape[0]) if j != t]
    Wrr = W_A[np.ix_(rest, rest)]
    Wtr = W_A[t, rest]
    return float(W_A[t, t] - Wtr @ np.linalg.pinv(Wrr, rcond=1e-12) @ Wtr)


def containment_gauge(e: np.ndarray, r: np.ndarray, W_a: np.ndarray,
                      iters: int = 80) -> np.ndarray:
    """Smallest gamma with e in gamma * (ball of radius r  +  ellipsoid {U_a d : |d| <= 1}).

    This is exact containment of (3.8): e = Delta A x + Delta a with Delta A^T Delta A <= W_A
    (a vector of norm at most r = sqrt(min x^T W_A x)) and Delta a Delta a^T <= W_a. The bound
    holds at a point if and only if the gauge is <= 1.

    **Arguments:** `e`: (P, n) errors; `r`: (P,) radii >= 0; `W_a`: (n, n) PSD.

    **Returns:** (P,) gauges (inf where no scale contains the point).
    """
    lam, V = np.linalg.eigh((W_a + W_a.T) / 2)
    tol = 1e-12 * max(float(np.max(np.abs(lam))), 1e-300)
    rng = lam > tol
    et = e @ V
    b, eN = et[:, rng], et[:, ~rng]
    lr = lam[rng]
    nN = np.linalg.norm(eN, axis=1)

    def trs_min(rad):
        # min over |w| <= rad of sum (b - w)^2 / lr: a trust-region problem, solved through
        # its multiplier nu >= 0 with w = b / (1 + nu lr) (|w| decreases in nu).
        nb = np.linalg.norm(b, axis=1)
        inside = nb <= rad
        if lr.size == 0:
            return np.zeros(len(rad))
        lo = np.zeros(len(rad))
        hi = np.where(inside, 0.0, (nb / np.maximum(rad, 1e-300) - 1.0) / lr.min()) + 1e-300
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            w = b / (1.0 + mid[:, None] * lr)
            too_long = np.linalg.norm(w, axis=1) > rad
            lo = np.where(too_long, mid, lo)
            hi = np.where(too_long, hi, mid)
        w = b / (1.0 + hi[:, None] * lr)
        val = np.sum((b - w) ** 2 / lr, axis=1)
        return np.where(inside, 0.0, val)

    def feasible(g):
        rad2 = (g * r) ** 2 - nN ** 2
        ok = rad2 >= -1e-30
        val = trs_min(np.sqrt(np.clip(rad2, 0.0, None)))
        return ok & (val <= g ** 2 * (1 + 1e-12))

    # An upper bracket: put the null-space part into the ball, the rest into the ellipsoid.
    g_hi = np.where(r > 0, nN / np.maximum(r, 1e-300), np.where(nN > 0, np.inf, 0.0))
    if lr.size:
        g_hi = g_hi + np.sqrt(np.sum(b ** 2 / lr, axis=1))
    else:
        g_hi = g_hi + np.where(np.linalg.norm(b, axis=1) > 0, np.inf, 0.0)
    finite = np.isfinite(g_hi)
    hi = np.where(finite, g_hi * (1 + 1e-9) + 1e-300, 1.0)
    lo = np.zeros(len(e))
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        f = feasible(mid)
        hi = np.where(f, mid, hi)
        lo = np.where(f, lo, mid)
    return np.where(finite, hi, np.inf)


def containment_check(model: PWAModel, W_A: np.ndarray, W_a: np.ndarray,
                      points: int) -> dict:
    """Check the bounds (3.8) on a uniform grid of `points` thetas over [-pi, pi] and the facets.

    **Returns:** a dict with `grid_points`, per region `worst_gauge`, `worst_theta`,
    `worst_violation` (= max(0, worst_gauge - 1)), `contained` (gauge <= 1 + 1e-6 everywhere)
    and the same `worst_gauge` at the problem's own samples (`sample_worst_gauge`).
    """
    out = {"grid_points": int(points)}
    for name, thetas in (("dense", np.linspace(-np.pi, np.pi, points)), ("sample", model.samples)):
        region = model.region_of(thetas)
        worst = np.zeros(model.M)
        where = np.full(model.M, np.nan)
        for i in range(model.M):
            th = thetas[region == i]
            if name == "dense":
                # The closed slab: the error is often largest at a facet, which a uniform
                # grid only approaches; evaluate both facets with this region's piece.
                th = np.concatenate([th, model.edges[i : i + 2]])
            w_eff = max(_effective_WA(W_A[i]), 0.0)
            g = containment_gauge(model.error(th, i), np.abs(th) * np.sqrt(w_eff), W_a[i])
            k = int(np.argmax(g))
            worst[i], where[i] = g[k], th[k]
        if name == "dense":
            out["worst_gauge"] = worst.tolist()
            out["worst_theta"] = where.tolist()
            out["worst_violation"] = np.maximum(worst - 1.0, 0.0).tolist()
            out["contained"] = [bool(g <= 1.0 + 1e-6) for g in worst]
        else:
            out["sample_worst_gauge"] = worst.tolist()
            out["sample_contained"] = [bool(g <= 1.0 + 1e-6) for g in worst]
    return out


def build_bounds(cfg: Config, model: PWAModel) -> Bounds:
    """Problem 3.2 (or the printed (6.8)/(6.9)) followed by the dense containment check."""
    n, M = _model.N_STATES, model.M
    if cfg.approximation.method == "thesis-table":
        W_A = np.array([np.diag(d) for d in thesis.TABLE_W_A_DIAG])
        W_a = np.array([np.diag(d) for d in thesis.TABLE_W_a_DIAG])
        poly = np.zeros((M, cfg.approximation.poly_order + 1, n))
        record = None
    else:
        W_A, W_a, poly, record = solve_bounds(model, cfg.approximation.poly_order,
                                              cfg.lmi.solver)
    points = cfg.approximation.check_factor * cfg.approximation.samples
    if np.all(np.isfinite(W_A)) and np.all(np.isfinite(W_a)):
        check = containment_check(model, W_A, W_a, points)
        if cfg.approximation.inflate:
            # The gauge is homogeneous of degree -1/2 in (W_A, W_a): scaling both by g^2
            # makes the worst dense point exactly contained. Checked again, not assumed.
            g = np.maximum(np.asarray(check["worst_gauge"]), 1.0) * (1.0 + 1e-6)
            W_A, W_a = W_A * (g ** 2)[:, None, None], W_a * (g ** 2)[:, None, None]
            check = containment_check(model, W_A, W_a, points)
            check["inflated_by"] = (g ** 2).tolist()
    else:
        check = {"grid_points": 0, "error": "problem 3.2 was not solved"}
    return Bounds(W_A=W_A, W_a=W_a, poly=poly, containment=check, record=record)

"""Problem 5.1: PWAPV synthesis LMIs gridded over rho = c, in three formulations.

`thesis`
    (5.9) and (5.10) exactly as printed. The constant blocks are removed by an exact Schur
    complement (they add (rho_bar lambda_max + 1/eps_1) I) and eps_1 is moved into the
    off-diagonal blocks by congruence, so Clarabel sees entries of moderate size; the
    feasible set is unchanged (findings, item 1). Plus dQ/drho <= lambda_max I, the
    equilibrium equality a_i* + B k_i* = 0, |Y| < Y_lim and |k| < k_lim. Guarantees: only
    what Theorem 4.2 guarantees, i.e. rho_dot <= 0 (the rate bound is one-sided, item 4).
`two-sided`
    The same inequalities with the bound rho_bar lambda_max I replaced by the exact term
    -rho_dot dQ/drho, imposed at both rho_dot = -rho_bar and rho_dot = +rho_bar. The LMI is
    affine in rho_dot, so the two vertices cover every |rho_dot| <= rho_bar. lambda_max is not
    used. Guarantees: Theorem 4.2's conclusion for |rho_dot| <= rho_bar, at the grid points.
`robust`
    The S-procedure condition of (4.20) in Q coordinates without the Young-inequality chain of
    (4.29)-(4.33): the uncertainties Delta A = Delta U_A and Delta a = U_a delta enter through the
    exact norm-bounded lemma with multipliers sigma_i(rho), nu_i(rho) as decision variables
    (affine in rho, one pair per rate vertex; findings item 7). The S-procedure multiplier is
    tau_i = -1/mu_i, so mu keeps its meaning. The term -tau Q L^T L Q <= 0 is dropped, which is
    conservative. Both rate vertices, no lambda_max. Conditioning and gain size are design
    constraints: I <= Q(rho_k) <= cond_max I and ||Y_i(rho_k)|| <= gain_max, which give
    cond(Q) <= cond_max and ||K_i(rho_k)|| <= gain_max. This is the recommended formulation.

Every formulation solves the margin problem: each LMI left-hand side <= t I, minimise t.
The problem is strictly feasible when t < 0. Derived coefficients such as mu (1 + 1/eps_2)
are computed in numpy and passed as cvxpy Parameters, so a new (alpha, mu, eps) re-solves
without rebuilding (DPP).
"""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import numpy as np

from ._approximation import PWAModel
from ._bounds import uncertainty_factor
from ._solve import GainSolution, solve


def synthesis_grid(rho_min: float, rho_max: float, points: int) -> np.ndarray:
    """The N_rho grid points of Problem 5.1: uniform on [rho_min, rho_max], ends included."""
    return np.linspace(rho_min, rho_max, points)


def coefficients(formulation: str, alpha: float, mu: np.ndarray, eps: np.ndarray, k_lim: float,
                 lambda_max: float, rate_max: float, l: np.ndarray, istar: int) -> dict:
    """Scalar coefficients of the LMIs for one set of hyperparameters (DPP parameter values).

    **Arguments:** `mu`: (M,) S-procedure multipliers (< 0); `eps`: (6,) eps_1..eps_6;
    `l`: (M,) slab offsets of (3.7); the rest as in Problem 5.1.

    **Returns:** a dict of float or (M,) arrays, keyed by the parameter names of `LMIProblem`.
    """
    mu = np.asarray(mu, dtype=float)
    e1, e2, e3, e4, e5, e6 = (float(x) for x in eps)
    out = {"alpha": float(alpha)}
    if formulation == "robust":
        tau = -1.0 / mu
        out["tau_l"] = tau * l
        out["tau_s"] = tau * (1.0 - l ** 2)
        return out
    out["const"] = (rate_max * abs(lambda_max) if formulation == "thesis" else 0.0) + 1.0 / e1
    out["sqrt_e1"] = np.sqrt(e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = 1.0 / (1.0 - l ** 2)  # (1 - l^2)^{-1}, negative off the central region
        kap1 = mu * (1.0 + l ** 2 * g)
        out["c_aa"] = kap1 * (1.0 + 1.0 / e2)
        out["c_Wa"] = kap1 * (1.0 + e2) + mu * e3 * k_lim ** 2 + mu * e4 * k_lim ** 2 + e5
        out["c_ak"] = kap1
        out["c_aLQ"] = l * g
        out["c_BB"] = (mu / e3 + mu * l ** 4 * g ** 2 / e4 + e6
                       + mu * k_lim ** 2 * (1.0 + l ** 2 * g))
        gamma = l ** 2 * g ** 2 / e5 + l ** 2 * g ** 2 * k_lim ** 2 / e6 + g / mu
    gamma[istar] = 0.0
    out["sqrt_gamma"] = np.sqrt(np.clip(gamma, 0.0, None))
    for key in ("c_aa", "c_Wa", "c_ak", "c_aLQ", "c_BB"):
        out[key][istar] = 0.0
    return out


@dataclasses.dataclass
class LMISolution(GainSolution):
    """Decision values and outcome of one solve of Problem 5.1.

    The fields of `GainSolution` (`Q0`, `Q1` is the thesis's (Q1bar, Q0bar)), and
    `formulation`; `multipliers` holds `sigma` and `nu`, each {"c0", "c1"} of shape (M, V)
    (V rate vertices), for `robust`.
    """

    formulation: str
    multipliers: dict

    @property
    def solved(self) -> bool:
        return self.record.ok and np.isfinite(self.margin)


class LMIProblem:
    """Problem 5.1 built once as a parameterised cvxpy problem.

    **Arguments:**

    - `formulation`: "thesis", "two-sided" or "robust" (see the module docstring).
    - `model`: the nominal PWAPV system. `W_A`, `W_a`: (M, n, n) uncertainty bounds.
    - `grid`: (N,) curvature grid points. `rate_max`: rho_bar [1/(m s)].
    - `Y_lim`: (n,), `k_lim`, `lambda_max`, `cond_max`, `gain_max`: fixed design limits.

    Re-solve for new `(alpha, mu, eps)` with `solve(...)`; only Parameter values change.
    """

    def __init__(self, formulation: str, model: PWAModel, W_A: np.ndarray, W_a: np.ndarray,
                 grid: np.ndarray, rate_max: float, Y_lim, k_lim: float, lambda_max: float,
                 cond_max: float = 100.0, gain_max: float = 1.0, q_min: float = 1.0):
        self.formulation = formulation
        self.model = model
        self.grid = np.asarray(grid, dtype=float)
        self.rate_max = float(rate_max)
        self.k_lim = float(k_lim)
        self.lambda_max = float(lambda_max)
        M, n, m = model.M, model.A0.shape[1], model.B0.shape[2]
        self.M, self.n, self.m = M, n, m
        istar = model.istar
        self.vertices = (0.0,) if formulation == "thesis" else (-self.rate_max, self.rate_max)
        V = len(self.vertices)

        Q0 = cp.Variable((n, n), symmetric=True, name="Q0")
        Q1 = cp.Variable((n, n), symmetric=True, name="Q1")
        Y0 = [cp.Variable((m, n), name=f"Y0_{i}") for i in range(M)]
        Y1 = [cp.Variable((m, n), name=f"Y1_{i}") for i in range(M)]
        k0 = [cp.Variable(m, name=f"k0_{i}") for i in range(M)]
        k1 = [cp.Variable(m, name=f"k1_{i}") for i in range(M)]
        t = cp.Variable((M, len(self.grid)), name="t")
        self._vars = dict(Q0=Q0, Q1=Q1, Y0=Y0, Y1=Y1, k0=k0, k1=k1, t=t)

        p = {"alpha": cp.Parameter(nonneg=True, name="alpha")}
        if formulation == "robust":
            p["tau_l"] = cp.Parameter(M, name="tau_l")
            p["tau_s"] = cp.Parameter(M, name="tau_s")
            sig0, sig1 = cp.Variable((M, V), name="sigma0"), cp.Variable((M, V), name="sigma1")
            nu0, nu1 = cp.Variable((M, V), name="nu0"), cp.Variable((M, V), name="nu1")
            self._vars.update(sigma0=sig0, sigma1=sig1, nu0=nu0, nu1=nu1)
        else:
            p["const"] = cp.Parameter(nonneg=True, name="const")
            p["sqrt_e1"] = cp.Parameter(nonneg=True, name="sqrt_e1")
            for key in ("c_aa", "c_Wa", "c_ak", "c_aLQ", "c_BB", "sqrt_gamma"):
                p[key] = cp.Parameter(M, name=key)
        self.params = p

        I_n = np.eye(n)
        cons = [t >= -1.0]
        self.lmis: list[tuple[int, int, int, cp.Expression]] = []  # (region, k, vertex, expr)
        UA = [uncertainty_factor(W_A[i]) for i in range(M)]
        self.U_A = np.array(UA)
        for k, rho in enumerate(self.grid):
            Q = Q0 + rho * Q1
            cons.append(Q >> 0)
            if formulation == "robust":
                cons += [Q >> q_min * I_n, Q << cond_max * q_min * I_n]
            for i in range(M):
                A = model.A0[i] + rho * model.A1[i]
                a = model.a0[i] + rho * model.a1[i]
                B = model.B0[i] + rho * model.B1[i]
                Y = Y0[i] + rho * Y1[i]
                kk = k0[i] + rho * k1[i]
                cons += [Y <= np.asarray(Y_lim)[None, :], Y >= -np.asarray(Y_lim)[None, :]]
                krow = cp.reshape(kk, (1, m), order="F")
                cons.append(cp.bmat([[np.full((1, 1), self.k_lim ** 2), krow],
                                     [krow.T, np.eye(m)]]) >> 0)
                if formulation == "robust":
                    g = gain_max * q_min  # ||Y|| <= g and Q >= q_min I give ||K|| <= gain_max
                    cons.append(cp.bmat([[g * np.eye(m), Y], [Y.T, g * I_n]]) >> 0)
                AQ = A @ Q + B @ Y
                base = AQ + AQ.T + p["alpha"] * Q
                for v, rdot in enumerate(self.vertices):
                    lhs = self._block(formulation, i, istar, base, Q, Q1, rdot, A, a, B, kk,
                                      UA[i], W_a[i], rho, v)
                    size = lhs.shape[0]
                    cons.append(lhs << t[i, k] * np.eye(size))
                    self.lmis.append((i, k, v, lhs))
        if formulation == "robust":
            for rho in (self.grid[0], self.grid[-1]):
                # affine multipliers stay nonnegative on the whole interval if at both ends
                cons += [self._vars["sigma0"] + rho * self._vars["sigma1"] >= 0,
                         self._vars["nu0"] + rho * self._vars["nu1"] >= 0]
        # Equilibrium of the central region: a_i*(rho) + B k_i*(rho) = 0 for every rho.
        B0 = model.B0[istar]
        cons += [model.a0[istar] + B0 @ k0[istar] == 0, model.a1[istar] + B0 @ k1[istar] == 0]
        if formulation == "thesis":
            cons.append(Q1 << self.lambda_max * I_n)
        # The margin problem. t[i, k] bounds the LMIs of region i at grid point k. For `robust`
        # the mean is added to the worst margin: near rho = 0 the central region's margin is
        # pinned at about alpha (s1 is uncontrollable there, findings item 3), and minimising
        # the worst margin alone would leave every other LMI anywhere below that floor.
        obj = cp.max(t) + (cp.sum(t) / t.size if formulation == "robust" else 0)
        self.problem = cp.Problem(cp.Minimize(obj), cons)

    def _block(self, formulation, i, istar, base, Q, Q1, rdot, A, a, B, kk, UA, Wa, rho, v):
        """The scaled left-hand side of one LMI (the matrix that must be <= t I)."""
        p, n, m = self.params, self.n, self.m
        I_n = np.eye(n)
        a_col = a.reshape(n, 1)
        if formulation == "robust":
            sig = self._vars["sigma0"][i, v] + rho * self._vars["sigma1"][i, v]
            Phi = base - rdot * Q1
            QU = Q @ UA.T
            if i == istar:
                return cp.bmat([[Phi + sig * I_n, QU], [QU.T, -sig * I_n]])
            nu = self._vars["nu0"][i, v] + rho * self._vars["nu1"][i, v]
            Lrow = self.model.L[i].reshape(1, n)
            vcol = a_col + B @ cp.reshape(kk, (m, 1), order="F") - p["tau_l"][i] * (Q @ Lrow.T)
            z_n1, z_1n = np.zeros((n, 1)), np.zeros((1, n))
            s = cp.reshape(p["tau_s"][i], (1, 1), order="F")
            one = np.ones((1, 1))
            nu11 = cp.reshape(nu, (1, 1), order="F")
            return cp.bmat([
                [Phi + sig * I_n + nu * Wa, vcol, QU, z_n1],
                [vcol.T, s, z_1n, one],
                [QU.T, z_n1, -sig * I_n, z_n1],
                [z_1n, one, z_1n, -nu11],
            ])
        Omega = base - rdot * Q1 + p["const"] * I_n
        QU = p["sqrt_e1"] * (Q @ UA.T)
        if i == istar:
            return cp.bmat([[Omega, QU], [QU.T, -I_n]])
        kcol = cp.reshape(kk, (m, 1), order="F")
        akB = a_col @ (B @ kcol).T
        aLQ = a_col @ (self.model.L[i].reshape(1, n) @ Q)
        Omega = (Omega + p["c_aa"][i] * np.outer(a, a) + p["c_Wa"][i] * Wa
                 + p["c_ak"][i] * (akB + akB.T) + p["c_aLQ"][i] * (aLQ + aLQ.T)
                 + p["c_BB"][i] * (B @ B.T))
        QL = p["sqrt_gamma"][i] * (Q @ self.model.L[i].reshape(n, 1))
        return cp.bmat([
            [Omega, QU, QL],
            [QU.T, -I_n, np.zeros((n, 1))],
            [QL.T, np.zeros((1, n)), -np.ones((1, 1))],
        ])

    def set_parameters(self, alpha: float, mu, eps) -> None:
        """Set the Parameter values for hyperparameters (alpha, mu (M,), eps (6,))."""
        vals = coefficients(self.formulation, alpha, np.broadcast_to(mu, (self.M,)), eps,
                            self.k_lim, self.lambda_max, self.rate_max, self.model.l,
                            self.model.istar)
        for key, par in self.params.items():
            par.value = vals[key]

    def solve(self, alpha: float, mu, eps, solver: str = "CLARABEL") -> LMISolution:
        """Solve the margin problem for one set of hyperparameters; never raises on failure."""
        self.set_parameters(alpha, mu, eps)
        record = solve(self.problem, solver)
        v = self._vars
        M, n, m = self.M, self.n, self.m
        V = len(self.vertices)

        def val(x, shape):
            return np.full(shape, np.nan) if x.value is None or not record.ok else np.array(x.value)

        mult = {}
        if self.formulation == "robust":
            mult = {
                "sigma": {"c0": val(v["sigma0"], (M, V)), "c1": val(v["sigma1"], (M, V))},
                "nu": {"c0": val(v["nu0"], (M, V)), "c1": val(v["nu1"], (M, V))},
            }
        Q0, Q1 = val(v["Q0"], (n, n)), val(v["Q1"], (n, n))
        return LMISolution(
            formulation=self.formulation,
            Q0=(Q0 + Q0.T) / 2, Q1=(Q1 + Q1.T) / 2,
            Y0=np.array([val(y, (m, n)) for y in v["Y0"]]),
            Y1=np.array([val(y, (m, n)) for y in v["Y1"]]),
            k0=np.array([val(x, (m,)) for x in v["k0"]]),
            k1=np.array([val(x, (m,)) for x in v["k1"]]),
            multipliers=mult,
            margin=(float(np.max(v["t"].value)) if record.ok and v["t"].value is not None
                    else float("nan")),
            record=record,
        )

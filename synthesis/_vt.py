"""Virtual-target synthesis: the target's speed is part of the design (issue 11).

With curvature feed-forward r = c s_dot + r~ the kinematics (2.12) become

    theta' = r~,   s1' = u cos(theta) + w y1 - s_dot,   y1' = u sin(theta) - w s1,   w = c s_dot.

Two target laws are offered:

`soeanto`
    s_dot = u cos(theta) + k1 s1, so s1' = -k1 s1 + w y1. The only nonlinearity is u sin(theta).
`lmi`
    s_dot = u + v with v = K_v,i(c) x a second LMI-designed input, so
    s1' = u (cos(theta) - 1) + w y1 - v. Both u sin(theta) and u (cos(theta) - 1) remain.

**The certified region.** E(c) = {x^T Q(c)^-1 x <= 1} (gamma = 1: the scale of Q carries the
size), inside the box |theta| <= box_theta < pi, |s1| <= box_s1, |y1| <= box_y1 through
Q_jj(c) <= box_j^2, so theta never wraps on E and every bound below holds on E.

**Bilinear target terms (polytopic).** On the box, s_dot lies in [lo_i, hi_i] on slab i
(`speed_range`), so w = c s_dot lies in conv{c lo_i, c hi_i}; the LMIs are affine in w, so
both ends cover every w. With c = c(s), c_dot = c'(s) s_dot and |c_dot| <= c'_max max |s_dot|;
both c_dot vertices are imposed with -c_dot dQ/dc kept exactly.

**The remaining nonlinearity (sector, over whole slabs).** phi(theta) = sigma theta with sigma
= phi/theta in [lo_i, hi_i] on slab i inside the box (`slab_bounds`: a grid plus a Lipschitz
margin, so it holds on the continuum, not only at samples); both ends are vertices. sigma > 0
for |theta| < pi, which is why a common Q exists here: the PWA fit's slope of sin(theta)
changes sign between slabs, and with it the sign that Q_theta,y1 would need.

**S-procedure.** The central slab's LMI is imposed without slab information (it is linear).
Each other slab i uses 1 - (L_i x + l_i)^2 >= 0 (multiplier tau_i) and 1 - x^T Q^-1 x >= 0
(E itself, multiplier lam); both are fixed numbers, which keeps the problem linear in
(Q, Y, k). In Q coordinates (x = Q z) the condition V' + alpha V <= 0 on slab i inside E is

    [[Omega - lam Q - tau Q L^T L Q,  B k - tau l Q L^T],
     [(B k - tau l Q L^T)^T,          tau (1 - l^2) + lam]]  <= 0,

Omega = A Q + Q A^T + B Y + Y^T B^T (+ B_v Y_v + Y_v^T B_v^T) + alpha Q - c_dot Q1. The term
-tau Q L^T L Q is concave in Q; it carries the fact that theta is far from 0 on the slab (without
it the slab S-procedure gives nothing, and no common Q exists). It is replaced by its
linearisation at a reference Q_ref (an upper bound, so each iterate is sound) and the
reference is updated from each solution: a convex-concave iteration. The numpy re-check uses
the exact term. Every matrix is a polynomial of degree <= 2 in c.

**Side conditions,** all affine in c, so imposing them at c_min and c_max makes them hold for
every c in between: each required point x0 in E ([[1, x0^T], [x0, Q(c)]] >= 0); the steering
bound K Q K^T <= r_bar^2 ([[r_bar^2, Y], [Y^T, Q]] >= 0, so |K_i x| <= r_bar on E); |v| <= v_bar
on E (mode lmi); kappa I <= Q <= cond_max kappa I; |k_i| <= k_lim; |Y_i| <= Y_lim elementwise
(the cap on the steering: Y_theta ~ K_theta Q_theta,theta); k_i* = 0 (equilibrium).

**Integral action** (`[integral] enabled`): the design state gains z = integral of y1 dt,
x = [theta, s1, y1, z] (n = 4). z' = y1 is exact and linear, so it is one more row of A in
every vertex (`structure`); z has zero entries in J, E_THETA, E_V and the slab covers L_i, and
the box its own half-width. Everything above then holds on the augmented state, with n taken
from the box's length: one code path for n = 3 and n = 4.

**Stages.** The margin problem (every LMI <= t I, minimise t) is iterated until t < 0; then
`region.tradeoff` = "region-first" maximises the region (Q >= zeta diag(box^2)) at the fixed
margin, then minimises r_bar keeping zeta >= relax zeta*; "gains-first" minimises r_bar first,
then maximises zeta with r_bar <= r_bar* / relax; "margin" keeps the margin problem's own
solution (all its iterations, no design stage). One compiled cvxpy problem serves every stage
(weights and caps are Parameters).
"""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import numpy as np

from ._approximation import PWAModel
from ._config import Y_lim_of
from ._solve import GainSolution, solve, SolveRecord


N = 3  # the kinematic errors [theta, s1, y1]; with integral action n = 4 ([.., z])
THETA, S1, Y1, Z = 0, 1, 2, 3


def structure(n: int) -> dict:
    """The fixed matrices of the design state of size `n` (3, or 4 with z = integral y1 dt).

    **Returns:** `J` (n, n) (w enters x' as w J x), `E_THETA` (n, 1) (r~ enters theta'),
    `E_V` (n, 1) (v enters s1' with a minus sign) and `A_lin` (n, n), the exact linear part
    that every vertex shares (z' = y1 with integral action, zero otherwise).
    """
    if n not in (N, N + 1):
        raise ValueError(f"design state size n = {n!r}: allowed 3, or 4 with integral action")
    J = np.zeros((n, n))
    J[S1, Y1], J[Y1, S1] = 1.0, -1.0
    E_THETA, E_V = np.zeros((n, 1)), np.zeros((n, 1))
    E_THETA[THETA, 0], E_V[S1, 0] = 1.0, -1.0
    A_lin = np.zeros((n, n))
    if n == N + 1:
        A_lin[Z, Y1] = 1.0
    return {"J": J, "E_THETA": E_THETA, "E_V": E_V, "A_lin": A_lin}


def augment(arr: np.ndarray, n: int, axes: tuple[int, ...] = (-1,)) -> np.ndarray:
    """`arr` with zero entries appended along `axes` up to size `n` (the z column or row of
    the 3-state data)."""
    arr = np.asarray(arr, dtype=float)
    pad = [(0, 0)] * arr.ndim
    for ax in axes:
        pad[ax] = (0, n - arr.shape[ax])
    return np.pad(arr, pad)


_S3 = structure(N)
J, E_THETA, E_V = _S3["J"], _S3["E_THETA"], _S3["E_V"]
ROWS = {"y1": (Y1, np.sin), "s1": (S1, lambda t: np.cos(t) - 1.0)}
TIGHTEN = 1e-6  # relative slack of the region constraints (see VTProblem)
LIPSCHITZ_SECTOR = 3.0  # |d/dtheta (phi(theta)/theta)| <= 3 for both phi (see slab_bounds)


def nonlinear_rows(mode: str) -> tuple[str, ...]:
    """The rows of x' that keep a nonlinearity: ("y1",) for soeanto, ("y1", "s1") for lmi."""
    return ("y1",) if mode == "soeanto" else ("y1", "s1")


def speed_range(edges: np.ndarray, mode: str, u: float, k1: float | None,
                v_max: float | None, s1_bar: float) -> np.ndarray:
    """Per slab, [min, max] of s_dot [m/s] over theta in the slab and |s1| <= s1_bar: (M, 2).

    soeanto: s_dot = u cos(theta) + k1 s1, so u [min cos, max cos] -/+ k1 s1_bar (the extrema of
    cos over a slab are at its edges or at theta = 0, +-pi). lmi: s_dot = u + v, |v| <= v_bar.
    """
    M = len(edges) - 1
    out = np.empty((M, 2))
    for i in range(M):
        if mode == "lmi":
            out[i] = (u - v_max, u + v_max)
            continue
        cands = [edges[i], edges[i + 1]] + [t for t in (0.0, -np.pi, np.pi)
                                            if edges[i] <= t <= edges[i + 1]]
        cs = np.cos(cands)
        out[i] = (u * cs.min() - k1 * s1_bar, u * cs.max() + k1 * s1_bar)
    return out


def slab_bounds(edges: np.ndarray, mode: str, theta_bar: float, points: int = 20001,
                slack: float = 1e-6) -> dict:
    """Sector bounds of each nonlinearity over the whole of each slab (not only at samples).

    phi(theta) = sigma(theta) theta with sigma = phi/theta in [lo_i, hi_i] for every theta of
    slab i inside the box |theta| <= theta_bar (E lies in that box).

    **Arguments:**

    - `edges`: (M+1,) slab edges [rad]; `mode`: "soeanto" or "lmi".
    - `theta_bar`: the box half-width of theta [rad], < pi.
    - `points`: grid points per slab; `slack`: added to every bound (a safety margin).

    **Returns:** a dict keyed by row ("y1": sin, "s1": cos - 1) of dicts with (M,) arrays
    `lo`, `hi` (dimensionless) and the (M, 2) theta interval `theta` they hold on. Each bound
    is the grid extremum widened by Lipschitz * spacing / 2 + slack, with Lipschitz = 3 for
    phi/theta: its derivatives are (theta cos - sin)/theta^2 and (1 - cos - theta sin)/theta^2,
    whose numerators are <= |theta|^3/3 and <= 3 theta^2/2 in size for |theta| <= 1, and
    <= |theta| + 1 and <= 2 + |theta| beyond; so the bounds hold on the continuum.
    """
    M = len(edges) - 1
    out = {}
    ranges = np.array([[max(edges[i], -theta_bar), min(edges[i + 1], theta_bar)]
                       for i in range(M)])
    for name in nonlinear_rows(mode):
        phi = ROWS[name][1]
        lo, hi = np.empty(M), np.empty(M)
        for i in range(M):
            th = np.linspace(ranges[i, 0], ranges[i, 1], points)
            step = th[1] - th[0]
            nz = th[th != 0.0]
            ratio = phi(nz) / nz
            pad = LIPSCHITZ_SECTOR * step / 2 + slack
            lo[i], hi[i] = ratio.min() - pad, ratio.max() + pad
        out[name] = {"lo": lo, "hi": hi, "theta": ranges}
    return out


def vertices(mode: str) -> list[dict]:
    """The vertex set of one region's LMIs (the same for every region).

    Each vertex is a dict with `rate` (-1 or +1: c_dot = rate * rate_max), `eta` (-1 or +1:
    w = c * s_dot at the low or high end of the slab's speed range) and `sector` {row: 0 (lo) or
    1 (hi)} for the rows of `nonlinear_rows(mode)`. The LMIs are affine in (c_dot, w, sigma)
    jointly, so these vertices cover the whole box of them.
    """
    rows = nonlinear_rows(mode)
    out = []
    for rate in (-1, 1):
        for eta in (-1, 1):
            for k in range(2 ** len(rows)):
                out.append({"rate": rate, "eta": eta,
                            "sector": {r: (k >> j) & 1 for j, r in enumerate(rows)}})
    return out


@dataclasses.dataclass
class VTSolution(GainSolution):
    """Decision values and outcome of the virtual-target synthesis.

    The fields of `GainSolution` (affine in c, m = 1), and `Yv0`, `Yv1` (M, 1, n) (zero
    unless mode "lmi"); `multipliers`:
    {"tau", "nu_y1", "nu_s1"} each {"c0", "c1"} of shape (M, 4) (index `mult` of `vertices`;
    tau is the fixed slab multiplier, the same at every vertex). `zeta`: the region measure
    (Q(c) >= zeta diag(box^2)); `r_bar`: the bound on |K_i(c) x| over E [rad/s].
    `stages`: per stage (and convex-concave iteration) the solver record and objective.
    """

    Yv0: np.ndarray
    Yv1: np.ndarray
    zeta: float
    r_bar: float
    stages: list

    @property
    def solved(self) -> bool:
        return self.record.ok and bool(np.all(np.isfinite(self.Q0)))


class VTProblem:
    """The virtual-target LMIs as a cvxpy problem, solved by a convex-concave iteration.

    The exact S-procedure term -tau Q L^T L Q of each non-central slab is what carries the slab
    (theta far from 0) into the condition; without it a common Q is impossible here, because
    the sign of the fitted slope of sin(theta) changes between slabs. It is concave in Q, so it
    is replaced by its linearisation at a reference Q_ref(c) (Z = L Q_ref):
    -tau X^T X <= -tau (X^T Z + Z^T X - Z^T Z) for X = L Q, any Z. This is an upper bound, so
    every iterate is sound; the numpy re-check uses the exact term. The slab multipliers tau_i
    and the ellipsoid multiplier lam (S-procedure for E: lam (1 - x^T Q^-1 x) >= 0 on E) are
    fixed numbers, which keeps the problem jointly linear.

    **Arguments:**

    - `model`: the PWA model (its slabs, L, l and the fit's slope and offset).
    - `bounds`: `slab_bounds(...)` of that model.
    - `mode`: "soeanto" or "lmi"; `u`: forward speed [m/s]; `k1`: [1/s] (soeanto);
      `v_max`: [m/s] (lmi).
    - `grid`: (N,) curvature grid [1/m]; `rate_max`: |c_dot| bound [1/(m s)].
    - `alpha`: decay rate [1/s]; `box`: (n,) half-widths of theta [rad], s1, y1 [m] (and of
      z [m s] with integral action: its length sets the design state's size n, 3 or 4);
      `contains`: (P, n) points E must hold; `fixed_margin`: every LMI <= -fixed_margin I in
      the design stages; `k_lim`: |k_i(c)| bound [rad/s]; `cond_max`: bound on cond Q(c);
      `tau`: (M,) slab multipliers (the central one unused); `lam`: ellipsoid multiplier;
      `Y_lim`: (n,) elementwise cap on Y_i(c), or None for none.
    """

    def __init__(self, model: PWAModel, bounds: dict, mode: str, u: float, k1: float | None,
                 v_max: float | None, grid: np.ndarray, rate_max: float, alpha: float,
                 box, contains, fixed_margin: float, k_lim: float, cond_max: float,
                 tau, lam: float = 0.0, Y_lim=None):
        self.mode, self.grid = mode, np.asarray(grid, dtype=float)
        self.box = np.asarray(box, dtype=float)
        # n = 3, or 4 with integral action (the box then holds z's half-width too)
        M, n = model.M, len(self.box)
        self.n, self.S = n, structure(n)
        self.L = augment(model.L, n)
        self.M, self.istar, self.model = M, model.istar, model
        self.fixed_margin = float(fixed_margin)
        self.u = float(u)
        self._make_parameters(M, n)
        self.set_values(alpha, k1, v_max, rate_max, tau, lam, Y_lim)
        v = self._make_variables(M, n)
        cons = [v["k0"][model.istar] == 0, v["k1"][model.istar] == 0, v["t"] >= -1.0,
                v["kappa"] >= 0]
        if mode != "lmi":
            cons += [v["Yv0"] == 0, v["Yv1"] == 0]
        cons += self._region_constraints(contains, k_lim, cond_max)
        cons += self._decay_lmis(bounds, u)
        self._make_problem(cons)

    def _make_parameters(self, M: int, n: int) -> None:
        """The Parameters of the one compiled problem (their values: `set_values`)."""
        # The hyperparameters a tuning study varies are Parameters of the one compiled problem
        # (DPP: each enters multiplied by a variable only), so a new value re-solves without a
        # rebuild: alpha, k1 (soeanto), v_max (lmi, through its bound and the speed range),
        # the per-slab speed range w = c s_dot, the rate bound and the multipliers tau, lam.
        self.p_alpha = cp.Parameter(nonneg=True, name="alpha")
        self.p_k1 = cp.Parameter(nonneg=True, name="k1")
        self.p_vmax2 = cp.Parameter(nonneg=True, name="v_max_sq")
        self.p_srange = cp.Parameter((M, 2), name="speed_range")
        self.p_rate = cp.Parameter(nonneg=True, name="rate_max")
        self.p_tau = cp.Parameter(M, nonneg=True, name="tau")
        self.p_lam = cp.Parameter(nonneg=True, name="lam")
        self.p_Ylim = cp.Parameter(n, nonneg=True, name="Y_lim")

    def _make_variables(self, M: int, n: int) -> dict:
        """The decision variables (`self._v`, returned) and the linearisation Parameters
        `self.Z`, `self.tZZ`."""
        model = self.model
        Q0 = cp.Variable((n, n), symmetric=True, name="Q0")
        Q1 = cp.Variable((n, n), symmetric=True, name="Q1")
        Y0, Y1 = cp.Variable((M, n), name="Y0"), cp.Variable((M, n), name="Y1")
        k0, k1v = cp.Variable(M, name="k0"), cp.Variable(M, name="k1")
        Yv0, Yv1 = cp.Variable((M, n), name="Yv0"), cp.Variable((M, n), name="Yv1")
        kappa = cp.Variable(name="kappa")
        zeta = cp.Variable(name="zeta")
        rbar2 = cp.Variable(name="r_bar_sq")
        t = cp.Variable(name="t")
        # Z = tau L Q_ref at every grid point and region: the linearisation point (a Parameter,
        # so the iteration re-solves without rebuilding; tau folded in keeps it DPP);
        # tZZ = tau (L Q_ref)^T (L Q_ref).
        self.Z = {(i, j): cp.Parameter((1, n), name=f"Z_{i}_{j}")
                  for i in range(M) if i != model.istar for j in range(len(self.grid))}
        self.tZZ = {key: cp.Parameter((n, n), symmetric=True, name=f"tZZ_{key[0]}_{key[1]}")
                    for key in self.Z}
        self._v = dict(Q0=Q0, Q1=Q1, Y0=Y0, Y1=Y1, k0=k0, k1=k1v, Yv0=Yv0, Yv1=Yv1,
                       zeta=zeta, rbar2=rbar2, kappa=kappa, t=t)
        return self._v

    def _region_constraints(self, contains, k_lim: float, cond_max: float) -> list:
        """Q(c) in its region and containing `contains`, |k_i(c)| <= k_lim, cond Q <= cond_max,
        the gain and speed caps, at both ends of the grid."""
        M, n, lmi_mode = self.M, self.n, self.mode == "lmi"
        v = self._v
        Q0, Q1, Y0, Y1, k0, k1v = (v[k] for k in ("Q0", "Q1", "Y0", "Y1", "k0", "k1"))
        Yv0, Yv1, kappa, zeta, rbar2 = (v[k] for k in ("Yv0", "Yv1", "kappa", "zeta", "rbar2"))
        cons = []
        D = np.diag(self.box ** 2)
        for c in (self.grid[0], self.grid[-1]):
            # Everything below is affine in c: holding at both ends, it holds on the interval.
            Q = Q0 + c * Q1
            cons += [Q >> kappa * np.eye(n), Q << cond_max * kappa * np.eye(n), Q >> zeta * D]
            # A relative slack of 1e-6 on the region's constraints, so that a solution that
            # is only accurate to the solver's tolerance still passes the exact re-check.
            cons += [cp.diag(Q) <= self.box ** 2 * (1 - TIGHTEN)]
            for x0 in np.atleast_2d(np.asarray(contains, dtype=float)):
                col = x0.reshape(n, 1) * (1 + TIGHTEN)
                cons.append(cp.bmat([[np.ones((1, 1)), col.T], [col, Q]]) >> 0)
            cons += [cp.abs(k0 + c * k1v) <= k_lim]
            # |Y_i(c)| <= Y_lim elementwise: with Q_theta,theta pinned near box_theta^2 by the
            # region, Y_theta ~ K_theta Q_theta,theta, so this caps the steering's gain on
            # theta, hence the turning acceleration K_theta r~ (issue 11). A Parameter, so a
            # tuning study varies it without a rebuild.
            cons += [cp.abs(Y0 + c * Y1) <= cp.vstack([self.p_Ylim] * M)]
            for i in range(M):
                Yi = cp.reshape(Y0[i] + c * Y1[i], (1, n), order="C")
                cons.append(cp.bmat([[cp.reshape(rbar2, (1, 1), order="C"), Yi], [Yi.T, Q]]) >> 0)
                if lmi_mode:
                    Yvi = cp.reshape(Yv0[i] + c * Yv1[i], (1, n), order="C")
                    cap = cp.reshape(self.p_vmax2 * (1 - TIGHTEN), (1, 1), order="C")
                    cons.append(cp.bmat([[cap, Yvi], [Yvi.T, Q]]) >> 0)
        return cons

    def _decay_lmis(self, bounds: dict, u: float) -> list:
        """The decay LMIs (`self.lmis` lists them) at every grid point, region and vertex."""
        M, n, mode, model, lmi_mode = self.M, self.n, self.mode, self.model, self.mode == "lmi"
        v = self._v
        Q0, Q1, Y0, Y1, k0, k1v = (v[k] for k in ("Q0", "Q1", "Y0", "Y1", "k0", "k1"))
        Yv0, Yv1, t = v["Yv0"], v["Yv1"], v["t"]
        J, E_THETA, E_V = self.S["J"], self.S["E_THETA"], self.S["E_V"]
        A_base = self.S["A_lin"]  # z' = y1 with integral action: exact, in every vertex
        E_S1 = np.zeros((n, n))
        E_S1[S1, S1] = 1.0  # -k1 s1 in s1' (soeanto)
        cons = []
        self.lmis = []
        for j, c in enumerate(self.grid):
            Q = Q0 + c * Q1
            for i in range(M):
                central = i == model.istar
                Y = cp.reshape(Y0[i] + c * Y1[i], (1, n), order="C")
                Yv = cp.reshape(Yv0[i] + c * Yv1[i], (1, n), order="C")
                for vert in vertices(mode):
                    # region_matrix at c = 0 without k1: the sector part; w = c s_dot and
                    # -k1 enter through Parameters (the same A as region_matrix's).
                    A = region_matrix(mode, A_base, bounds, u, 0.0, np.zeros(2), i, vert)
                    w = c * self.p_srange[i, int(vert["eta"] > 0)]
                    AQ = A @ Q + w * (J @ Q) + E_THETA @ Y + (E_V @ Yv if lmi_mode else 0)
                    if mode == "soeanto":
                        AQ = AQ - self.p_k1 * (E_S1 @ Q)
                    Om = AQ + AQ.T + self.p_alpha * Q - vert["rate"] * self.p_rate * Q1
                    if central:
                        lhs = Om
                    else:
                        ti = self.p_tau[i]
                        LQ = self.L[i].reshape(1, n) @ Q
                        W = self.Z[i, j]  # tau_i L Q_ref
                        Om = Om - self.p_lam * Q - (LQ.T @ W + W.T @ LQ) + self.tZZ[i, j]
                        b = E_THETA * (k0[i] + c * k1v[i]) - model.l[i] * ti * LQ.T
                        corner = cp.reshape(ti * (1 - model.l[i] ** 2) + self.p_lam, (1, 1),
                                            order="C")
                        lhs = cp.bmat([[Om, b], [b.T, corner]])
                    size = lhs.shape[0]
                    cons.append((lhs + lhs.T) / 2 << t * np.eye(size))
                    self.lmis.append((i, float(c), vert))
        return cons

    def _make_problem(self, cons: list) -> None:
        """`self.problem`: every stage's objective, its weights and caps as Parameters."""
        t, zeta, rbar2 = self._v["t"], self._v["zeta"], self._v["rbar2"]
        # One problem for every stage: weights and caps are Parameters, so it compiles once.
        self._weights = [cp.Parameter(nonneg=True, name=f"w_{k}") for k in ("t", "zeta", "r")]
        self._t_cap = cp.Parameter(name="t_cap")
        self._z_min = cp.Parameter(name="zeta_min")
        self._r_cap = cp.Parameter(name="r_cap")
        cons += [t <= self._t_cap, zeta >= self._z_min, rbar2 <= self._r_cap]
        wt, wz, wr = self._weights
        self.problem = cp.Problem(cp.Minimize(wt * t - wz * zeta + wr * rbar2), cons)

    def set_values(self, alpha: float, k1: float | None, v_max: float | None, rate_max: float,
                   tau, lam: float, Y_lim=None) -> None:
        """Set the tunable values of the compiled problem (no rebuild).

        **Arguments:** `alpha` [1/s]; `k1` [1/s] (soeanto, else ignored); `v_max` [m/s] (lmi,
        else ignored); `rate_max`: |c_dot| bound [1/(m s)] (it depends on k1 or v_max through
        max |s_dot|, see `design_data`); `tau` (M,) slab multipliers; `lam`: ellipsoid one.
        `Y_lim`: (n,) elementwise bound on Y_i(c), or None for no bound (1e6).
        The speed range per slab is recomputed from k1 / v_max. The linearisation reference
        is reset by `solve`.
        """
        self.alpha = float(alpha)
        self.tau = np.asarray(tau, dtype=float)
        self.s_range = speed_range(self.model.edges, self.mode, self.u, k1, v_max,
                                   self.box[S1])
        self.p_alpha.value = self.alpha
        self.p_k1.value = float(k1) if self.mode == "soeanto" else 0.0
        self.p_vmax2.value = float(v_max) ** 2 if self.mode == "lmi" else 0.0
        self.p_srange.value = self.s_range
        self.p_rate.value = float(rate_max)
        self.p_tau.value = self.tau
        self.p_lam.value = float(lam)
        self.p_Ylim.value = (np.full(self.n, 1e6) if Y_lim is None else
                             np.broadcast_to(np.asarray(Y_lim, dtype=float), (self.n,)).copy())

    def set_reference(self, Q0r: np.ndarray, Q1r: np.ndarray) -> None:
        """Linearise -tau Q L^T L Q at Q_ref(c) = Q0r + c Q1r (both (n, n))."""
        for (i, j), par in self.Z.items():
            c = self.grid[j]
            Z = self.L[i].reshape(1, self.n) @ (Q0r + c * Q1r)
            par.value = float(self.tau[i]) * Z
            self.tZZ[i, j].value = float(self.tau[i]) * (Z.T @ Z)

    def _stage(self, key: str, solver: str) -> tuple[SolveRecord, float]:
        """Solve one stage ("margin", "region" or "gains") of the one compiled problem."""
        w = {"margin": (1.0, 0.0, 0.0), "region": (0.0, 1.0, 0.0), "gains": (0.0, 0.0, 1.0)}[key]
        for par, value in zip(self._weights, w):
            par.value = value
        self._t_cap.value = 1e3 if key == "margin" else -self.fixed_margin
        record = solve(self.problem, solver, fallback=self.fallback)
        value = float(self.problem.value) if record.ok and self.problem.value is not None \
            else float("nan")
        return record, value

    def solve(self, tradeoff: str, relax: float, solver: str = "CLARABEL",
              fallback: bool = False, iterations: int = 6) -> VTSolution:
        """Iterate the margin problem, then run the two stages of `tradeoff`.

        **Arguments:** `tradeoff`: "region-first", "gains-first" or "margin" (all
        `iterations` margin steps, no design stage); `relax`: in (0, 1], the
        fraction of the first stage's optimum kept by the second; `fallback`: also try SCS when
        `solver` fails (slow here: minutes); `iterations`: convex-concave steps at most.

        Never raises on infeasibility or a solver failure: see `record` and `stages`.
        """
        self.fallback = fallback
        v, stages = self._v, []
        self._z_min.value, self._r_cap.value = -1e3, 1e6
        # Start from the box-shaped ellipsoid, then re-linearise at each solution.
        self.set_reference(np.diag(self.box ** 2) / 2, np.zeros((self.n, self.n)))
        rec = None
        for it in range(iterations):
            rec, val = self._stage("margin", solver)
            stages.append({"stage": f"margin, iteration {it}", "objective": val, **rec.to_dict()})
            if not rec.ok:
                return self._solution(rec, stages)
            self.set_reference(v["Q0"].value, v["Q1"].value)
            if val < -2 * self.fixed_margin and tradeoff != "margin":
                break
        if not val < -self.fixed_margin or tradeoff == "margin":
            # "margin": the margin problem's own solution is the design (no region or gains
            # stage), the steering the best-margin LMIs give within the caps Y_lim, k_lim.
            # zeta and r_bar are free there, so they are computed from the solution.
            return self._solution(rec, stages, exact_measures=tradeoff == "margin")
        first, second = (("region", "gains") if tradeoff == "region-first"
                         else ("gains", "region"))
        for name in (first, second):
            rec, val = self._stage(name, solver)
            stages.append({"stage": name, "objective": val, **rec.to_dict()})
            if not rec.ok:
                break
            self.set_reference(v["Q0"].value, v["Q1"].value)
            if name == "region":
                self._z_min.value = relax * float(v["zeta"].value)
            else:
                self._r_cap.value = float(v["rbar2"].value) / relax ** 2
        return self._solution(rec, stages)

    def _solution(self, record: SolveRecord, stages: list, exact_measures: bool = False
                  ) -> VTSolution:
        v, M, n = self._v, self.M, self.n

        def val(x, shape):
            if not record.ok or x.value is None:
                return np.full(shape, np.nan)
            return np.array(x.value, dtype=float).reshape(shape)

        Q0, Q1 = val(v["Q0"], (n, n)), val(v["Q1"], (n, n))
        Y0, Y1 = val(v["Y0"], (M, 1, n)), val(v["Y1"], (M, 1, n))
        ok = record.ok
        zeta = float(v["zeta"].value) if ok else float("nan")
        r_bar = float(np.sqrt(max(v["rbar2"].value, 0.0))) if ok else float("nan")
        if ok and exact_measures:
            # Both measures are exact at the two ends of the curvature range: Q >= zeta D and
            # [[r_bar^2, Y], [Y^T, Q]] >= 0 are affine in c, so they hold in between too.
            Dm = np.diag(self.box ** -1.0)
            zeta, r2 = np.inf, 0.0
            for c in (self.grid[0], self.grid[-1]):
                Q = (Q0 + Q0.T) / 2 + c * (Q1 + Q1.T) / 2
                zeta = min(zeta, float(np.linalg.eigvalsh(Dm @ Q @ Dm).min()))
                for i in range(M):
                    Yi = Y0[i] + c * Y1[i]
                    r2 = max(r2, float((Yi @ np.linalg.solve(Q, Yi.T))[0, 0]))
            r_bar = float(np.sqrt(r2))
        return VTSolution(
            Q0=(Q0 + Q0.T) / 2, Q1=(Q1 + Q1.T) / 2, Y0=Y0, Y1=Y1,
            k0=val(v["k0"], (M, 1)), k1=val(v["k1"], (M, 1)),
            Yv0=val(v["Yv0"], (M, 1, n)), Yv1=val(v["Yv1"], (M, 1, n)),
            zeta=zeta, r_bar=r_bar,
            margin=float(v["t"].value) if ok else float("nan"),
            stages=stages, record=record)


def region_matrix(mode: str, A_base: np.ndarray, bounds: dict, u: float, c: float,
                  s_range: np.ndarray, i: int, vert: dict) -> np.ndarray:
    """The (n, n) matrix A of x' = A x + B r~ (+ B_v v) in region `i` at curvature `c` [1/m].

    w = c s_dot with s_dot at the vertex's end of `s_range` (2,) [m/s]; each nonlinear row
    takes u times the vertex's end of the sector of phi(theta)/theta on this slab.
    """
    A = A_base + c * s_range[int(vert["eta"] > 0)] * structure(A_base.shape[0])["J"]
    for r in nonlinear_rows(mode):
        side = "hi" if vert["sector"][r] else "lo"
        A[ROWS[r][0], THETA] += u * bounds[r][side][i]
    return A


def design_data(cfg, model: PWAModel) -> dict:
    """The numbers the virtual-target LMIs are built from, for one configuration.

    **Returns:** a dict with `grid` (N,) [1/m], `box` (n,) (theta [rad], s1, y1 [m], and z
    [m s] with integral action), `contains` (P, n) (the config's points, z = 0 appended with
    integral action), `Y_lim` (n,), `s_range` (M, 2) [m/s], `speed_max` (max |s_dot| over the
    box) [m/s], `rate_max` = curvature_slope_max * speed_max [1/(m s)], `bounds`
    (`slab_bounds`), `tau` (M,) (0 for the central slab) and `lam`.
    """
    t, r, p = cfg.target, cfg.region, cfg.path
    box = [r.box_theta, r.box_s1, r.box_y1] + ([cfg.integral.box] if cfg.integral.enabled
                                                else [])
    box = np.array(box, dtype=float)
    contains = augment(np.asarray(r.contains, dtype=float).reshape(-1, N), len(box))
    s_range = speed_range(model.edges, t.mode, p.speed, t.k1, t.v_max, r.box_s1)
    s_max = float(np.abs(s_range).max())
    tau = np.full(model.M, float(r.slab_multiplier))
    tau[model.istar] = 0.0
    return {
        "grid": np.linspace(p.curvature_min, p.curvature_max, cfg.lmi.grid_points),
        "box": box, "contains": contains, "Y_lim": Y_lim_of(cfg),
        "s_range": s_range, "speed_max": s_max,
        "rate_max": float(t.curvature_slope_max) * s_max,
        "bounds": slab_bounds(model.edges, t.mode, r.box_theta),
        "tau": tau, "lam": float(r.ellipsoid_multiplier),
    }


def build_problem(cfg, model: PWAModel, data: dict) -> VTProblem:
    """The `VTProblem` of a configuration whose target mode is "soeanto" or "lmi"."""
    t, r, lmi = cfg.target, cfg.region, cfg.lmi
    return VTProblem(model, data["bounds"], t.mode, cfg.path.speed, t.k1, t.v_max, data["grid"],
                     data["rate_max"], lmi.alpha, data["box"], data["contains"],
                     r.fixed_margin, lmi.k_lim, lmi.cond_max, data["tau"], data["lam"],
                     Y_lim=data["Y_lim"])

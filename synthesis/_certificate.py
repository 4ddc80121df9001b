"""Independent numpy re-check of a controller artifact's certificate.

Everything here is rebuilt from the artifact's own numbers with the formulas of the thesis
written out again, not from the cvxpy problem: a solver's "optimal" is a claim, and this module
is where it is checked. Nothing derived is taken from the file either: the PWA model, the
system matrices and the containment of the bounds are re-derived from the artifact's vehicle
speed, partition and approximation settings (`rederive`), and the LMIs are evaluated on the
re-derived system, not on the stored one.
"""

from __future__ import annotations

import copy
import hashlib
import math

import numpy as np

from pwapv_contract import ArtifactError, thesis

from . import _model
from ._approximation import fit_pwa, PWAModel, sample_thetas, slab_ellipsoids
from ._bounds import containment_check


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


# ---------------------------------------------------------------------------------------------
# Re-derivation of what the file states about the model (issue 12): never trusted, recomputed.

REDERIVE_TOL = 1e-9  # relative to the largest entry; the fit is a least-squares solve
VT_RATE_RTOL = 1e-4  # virtual target: rho.rate_max against the re-check's enclosure of it


def _model_of(art: dict) -> PWAModel:
    """The PWA model (problem 3.1, or the printed table) from the artifact's own path speed,
    partition and approximation settings. **Raises:** `ValueError` naming the field."""
    edges = np.asarray(art["regions"]["edges"], dtype=float)
    istar = int(art["regions"]["istar"])
    u = float(art["path"]["speed"])
    approx = art["approximation"]
    samples = approx.get("samples")
    if samples is None and approx["method"] == "thesis-table":
        # the printed table does not depend on samples; they only place the sample-point
        # part of the containment record (200, the configuration's default)
        samples = 200
    if isinstance(samples, bool) or not isinstance(samples, int) or not 2 <= samples <= 10**6:
        raise ArtifactError(f"artifact key 'approximation.samples': expected an integer in "
                            f"[2, 1e6], found {samples!r}")
    thetas = sample_thetas(samples)
    M = len(edges) - 1
    if approx["method"] == "thesis-table":
        if thesis.TABLE_SLOPE.shape != (M, _model.N_STATES):
            raise ArtifactError(f"artifact key 'approximation.method': the printed table has "
                             f"{thesis.TABLE_SLOPE.shape[0]} regions, the artifact {M}")
        slope, offset = thesis.TABLE_SLOPE.copy(), thesis.TABLE_OFFSET.copy()
    else:
        slope, offset = fit_pwa(edges, istar, thetas, u)
    n = _model.N_STATES
    A0, A1 = _model.A_affine(u)
    a0, a1 = _model.a_affine(u)
    B0, B1 = _model.B_affine()
    At = np.zeros((M, n, n))
    At[:, :, _model.THETA] = slope
    L, l = slab_ellipsoids(edges)
    return PWAModel(edges=edges, istar=istar, slope=slope, offset=offset,
                    A0=A0[None] + At, A1=np.broadcast_to(A1, (M, n, n)).copy(),
                    a0=a0[None] + offset, a1=np.broadcast_to(a1, (M, n)).copy(),
                    B0=np.broadcast_to(B0, (M, n, 1)).copy(),
                    B1=np.broadcast_to(B1, (M, n, 1)).copy(),
                    L=L, l=l, method=approx["method"], samples=thetas, speed=u)


def _system_of(art: dict, model: PWAModel) -> dict:
    """System matrices {A, a, B: {c0, c1}} as the synthesis writes them for this target mode."""
    mode = art["target"]["mode"]
    if mode == "fixed":
        return {"A": {"c0": model.A0, "c1": model.A1}, "a": {"c0": model.a0, "c1": model.a1},
                "B": {"c0": model.B0, "c1": model.B1}}
    # the virtual target's record: w = c u, the PWA fit in the nonlinear rows only, and with
    # integral action the exact row z' = y1 (and a zero z column of B)
    M, n = model.M, _vt_size(art)
    J, A_lin = _vt_structure(art)
    A0, a0 = np.broadcast_to(A_lin, (M, n, n)).copy(), np.zeros((M, n))
    if mode == "soeanto":
        A0[:, 1, 1] = -float(art["target"]["k1"])
    for name in _vt_rows(mode):
        row = _PHI[name][0]
        A0[:, row, _model.THETA] = model.slope[:, row]
        a0[:, row] = model.offset[:, row]
    B0, B1 = (np.concatenate([B, np.zeros((M, n - B.shape[1], 1))], axis=1)
              for B in (model.B0, model.B1))
    return {"A": {"c0": A0, "c1": np.broadcast_to(model.speed * J, (M, n, n)).copy()},
            "a": {"c0": a0, "c1": np.zeros((M, n))},
            "B": {"c0": B0, "c1": B1}}


def _field_check(stored, derived) -> dict:
    stored = np.asarray(stored, dtype=float)
    derived = np.asarray(derived, dtype=float)
    if stored.shape != derived.shape:
        return {"ok": False, "value": f"shape {stored.shape}, re-derived {derived.shape}"}
    diff = float(np.max(np.abs(stored - derived))) if stored.size else 0.0
    scale = max(1.0, float(np.max(np.abs(derived))) if derived.size else 1.0)
    return {"ok": bool(np.isfinite(diff) and diff <= REDERIVE_TOL * scale), "value": diff}


def rederive(art: dict, check_points: int | None = None,
             containment: dict | None = None) -> dict:
    """Re-derive the model data of an artifact and compare it with what the file stores.

    **Arguments:**

    - `art`: a validated artifact.
    - `check_points`: thetas of the dense containment grid (default: the config's
      `approximation.check_factor` x samples, else 20 x samples, at least 4000).
    - `containment`: a containment check the caller has just computed itself from the same
      model and bounds (the synthesizer, in the same process); never one read from a file.

    **Returns:** `system` (the re-derived matrices), `fields` ({artifact key: {ok, value}}
    with `value` the largest absolute difference) and, for the fixed target, `containment`
    (the dense check of the stored W_A, W_a against the re-derived model's error).
    """
    model = _model_of(art)
    system = _system_of(art, model)
    fields = {}
    for name in ("A", "a", "B"):
        for c in ("c0", "c1"):
            fields[f"system.{name}.{c}"] = _field_check(art["system"][name][c], system[name][c])
    n = _vt_size(art) if art["target"]["mode"] != "fixed" else _model.N_STATES
    fields["regions.L"] = _field_check(art["regions"]["L"], _zero_columns(model.L, n))
    fields["regions.l"] = _field_check(art["regions"]["l"], model.l)
    for key, value in (("slope", _zero_columns(model.slope, n)),
                       ("offset", _zero_columns(model.offset, n))):
        if key in art["approximation"]:
            fields[f"approximation.{key}"] = _field_check(art["approximation"][key], value)
    path, rho = art["path"], art["rho"]
    for end in ("min", "max"):
        fields[f"rho.{end}"] = _field_check(rho[end], path[f"curvature_{end}"])
    out = {"system": system, "fields": fields}
    if art["target"]["mode"] != "fixed":
        return out
    fields["rho.rate_max"] = _field_check(rho["rate_max"], path["curvature_rate_max"])
    W_A = np.asarray(art["uncertainty"]["W_A"], dtype=float)
    W_a = np.asarray(art["uncertainty"]["W_a"], dtype=float)
    if containment is None:
        if check_points is None:
            factor = (art.get("config") or {}).get("approximation", {}).get("check_factor", 20)
            factor = factor if isinstance(factor, int) and 1 <= factor <= 1000 else 20
            check_points = max(4000, factor * len(model.samples))
        key = _containment_key(model, W_A, W_a, int(check_points))
        if key in _CONTAINMENT_CACHE:
            out["containment"] = copy.deepcopy(_CONTAINMENT_CACHE[key])
            return out
        psd = all(np.linalg.eigvalsh((W + W.T) / 2).min() >= -1e-12 * max(1.0, np.abs(W).max())
                  for W in (*W_A, *W_a))
        containment = (containment_check(model, W_A, W_a, int(check_points)) if psd else
                       {"grid_points": 0, "contained": [False] * model.M,
                        "error": "uncertainty.W_A or W_a is not positive semidefinite"})
        _CONTAINMENT_CACHE[key] = copy.deepcopy(containment)
    out["containment"] = containment
    return out


# Containment checks computed in this process, keyed by every input they depend on (never a
# result read from a file): a second load of the same controller does not pay it again.
_CONTAINMENT_CACHE: dict[str, dict] = {}


def _containment_key(model: PWAModel, W_A: np.ndarray, W_a: np.ndarray, points: int) -> str:
    h = hashlib.sha256()
    for arr in (model.edges, model.slope, model.offset, model.samples, W_A, W_a,
                np.array([model.speed, points, model.istar], dtype=float)):
        h.update(np.ascontiguousarray(arr, dtype=float).tobytes())
    return h.hexdigest()


def lyapunov_samples(art: dict, points: int, seed: int = 0,
                     box: tuple[float, float] = (1.0, 1.0), chunk: int = 100_000) -> dict:
    """Sampled V' <= -alpha V on the TRUE nonlinear kinematic loop of a fixed-target artifact.

    The loop: r = K_i(c) x + k_i(c) (plus c u with feed-forward), i the slab of the wrapped
    theta, s_dot = u, theta' = r - c u, s1' = u cos(theta) + c u y1 - u, y1' = u sin(theta) -
    c u s1 (2.12); V = x^T Q(c)^-1 x, V' = 2 x^T Q^-1 x' - c_dot x^T Q^-1 Q1 Q^-1 x at
    c_dot = +-rate_max (V' is affine in c_dot, so both vertices are checked at every sample).

    **Arguments:** `art`: a validated artifact with Q(c) > 0; `points`: number of (x, c)
    samples, theta uniform in (-pi, pi], s1, y1 uniform in +-`box` [m], c uniform on
    [rho.min, rho.max]; `seed`; `chunk`: samples per numpy batch.

    **Returns:** `samples`, `checks` (2 per sample), `violations` (checks with
    (V' + alpha V)/V > 1e-9), `worst_ratio` [1/s], `box` [pi, s1, y1].
    """
    rng = np.random.default_rng(seed)
    dec, u = art["decision"], float(art["path"]["speed"])
    alpha, rate = float(art["parameters"]["alpha"]), float(art["rho"]["rate_max"])
    edges = np.asarray(art["regions"]["edges"])
    M = art["M"]
    ff = bool(art["target"].get("feedforward", False))
    Qc0, Qc1 = np.asarray(dec["Q"]["c0"]), np.asarray(dec["Q"]["c1"])
    Y0, Y1 = np.asarray(dec["Y"]["c0"])[:, 0], np.asarray(dec["Y"]["c1"])[:, 0]
    k0, k1 = np.asarray(dec["k"]["c0"])[:, 0], np.asarray(dec["k"]["c1"])[:, 0]
    done, viol, worst = 0, 0, -np.inf
    while done < points:
        m = min(chunk, points - done)
        th = np.pi - 2 * np.pi * rng.uniform(size=m)  # (-pi, pi]
        x = np.column_stack([th, rng.uniform(-box[0], box[0], m), rng.uniform(-box[1], box[1], m)])
        c = rng.uniform(art["rho"]["min"], art["rho"]["max"], m)
        P = np.linalg.inv(Qc0[None] + c[:, None, None] * Qc1[None])
        reg = np.clip(np.searchsorted(edges, th, side="right") - 1, 0, M - 1)
        Px = np.einsum("nij,nj->ni", P, x)
        r = np.einsum("ni,ni->n", Y0[reg] + c[:, None] * Y1[reg], Px) + k0[reg] + c * k1[reg]
        if ff:
            r = r + c * u
        xd = np.stack([r - c * u, u * np.cos(th) + c * u * x[:, 2] - u,
                       u * np.sin(th) - c * u * x[:, 1]], axis=1)
        V = np.einsum("ni,ni->n", x, Px)
        base = 2 * np.einsum("ni,ni->n", Px, xd) + alpha * V
        curv = np.einsum("ni,ij,nj->n", Px, Qc1, Px)
        for sign in (-1.0, 1.0):
            ratio = (base - sign * rate * curv) / np.maximum(V, 1e-300)
            ratio = np.where(np.isfinite(ratio), ratio, np.inf)
            viol += int(np.sum(ratio > 1e-9))
            worst = max(worst, float(ratio.max()))
        done += m
    return {"samples": int(points), "checks": 2 * int(points), "violations": viol,
            "worst_ratio": worst, "box": [math.pi, float(box[0]), float(box[1])]}


def _eig_summary(eg: np.ndarray, ed: np.ndarray, dense: np.ndarray) -> dict:
    """The recheck's eigenvalue entries from the worst LMI eigenvalues per region on the
    synthesis grid `eg` (M, N) and on the dense grid `ed` (M, len(dense))."""
    return {"max_eig_grid": eg.tolist(), "max_eig_dense": ed.tolist(),
            "worst_eig_grid": eg.max(axis=1).tolist(),
            "worst_eig_dense": ed.max(axis=1).tolist(),
            "worst_rho_dense": dense[np.argmax(ed, axis=1)].tolist(),
            "margin": float(ed.max()), "margin_grid": float(eg.max())}


def _controllability(art: dict, grid: np.ndarray, dense: np.ndarray) -> dict:
    """The controllability rank of each region's (A(rho), B(rho)) on both grids, and the dense
    grid's rho where some region is uncontrollable."""
    sys_, M, n = art["system"], art["M"], art["n"]
    out = {}
    for name, g in (("grid", grid), ("dense", dense)):
        out[f"controllability_rank_{name}"] = [
            [controllability_rank(_affine(sys_["A"], r)[i], _affine(sys_["B"], r)[i]) for r in g]
            for i in range(M)
        ]
    out["uncontrollable_rho_dense"] = sorted({
        float(dense[j]) for i in range(M) for j in range(len(dense))
        if out["controllability_rank_dense"][i][j] < n})
    return out


def _formulation_checks(art: dict, dense: np.ndarray, kmax: float, tol: float) -> dict:
    """The checks only some formulations have: |k_i| <= k_lim (thesis, two-sided),
    dQ/drho <= lambda_max (thesis), positive multipliers (robust)."""
    par = art["parameters"]
    form = par["formulation"]
    checks = {}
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
    return checks


def recheck(art: dict, dense_factor: int = 10, tol: float = 1e-9,
            sample_points: int | None = None, seed: int = 0,
            containment: dict | None = None) -> dict:
    """Re-check every condition of the certificate in numpy and decide `certified`.

    **Arguments:**

    - `art`: a validated artifact (its `certificate` section is not read, except the solver
      outcome). `dense_factor`: refinement of the dense rho grid (>= 10). `tol`: relative
      tolerance of the equality and bound checks.
    - `sample_points`: (x, rho) samples of the sampled Lyapunov check on the true loop
      (default `parameters.sample_points`, else 100 000); `seed`: its seed.
    - `containment`: see `rederive` (only a check computed in the same process).

    The system matrices and the containment of the bounds are re-derived (`rederive`), the
    LMIs are evaluated on the re-derived system, and a stored system that differs from it
    fails `system_rederived`.

    **Returns:** a dict with the largest eigenvalue per region on the synthesis grid
    (`max_eig_grid`, M x N) and on the dense grid (`max_eig_dense`), `dense_grid`,
    controllability ranks on both grids, the side conditions in `checks` (each with `ok`
    and the measured value), `margin` (the worst dense-grid eigenvalue), `cond_Q` and
    `max_abs_K` over the dense grid, and `certified`: true only if every check passed.
    """
    par = art["parameters"]
    form = par["formulation"]
    if form == "virtual-target":
        return vt_recheck(art, dense_factor, sample_points, seed)
    red = rederive(art, containment=containment)
    stored_art, art = art, dict(art, system=red["system"])
    grid = np.asarray(art["rho"]["grid"], dtype=float)
    dense = dense_grid(art["rho"]["min"], art["rho"]["max"], len(grid), dense_factor)
    solved = bool(art["certificate"].get("solved", False))
    finite = all(np.all(np.isfinite(np.asarray(art["decision"][k][c])))
                 for k in ("Q", "Y", "k") for c in ("c0", "c1"))
    out: dict = {"dense_grid": dense.tolist(), "formulation": form,
                 "rederived": red["fields"], "containment": red["containment"]}
    if not finite:
        out.update(certified=False, margin=float("inf"), checks={
            "decision_finite": {"ok": False, "value": "decision values are not finite"}})
        return out

    eg, ed = _worst_eigs(art, grid), _worst_eigs(art, dense)
    out.update(_eig_summary(eg, ed, dense))
    if form == "thesis":
        # Findings item 4: what the thesis's solution does at rho_dot = +rho_bar, kept exactly.
        two = _worst_eigs(art, dense, "two-sided")
        out["two_sided_worst_eig_dense"] = two.max(axis=1).tolist()
    out.update(_controllability(art, grid, dense))
    sys_ = art["system"]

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
    # recomputed, never read from the file (issue 12)
    contained = red["containment"].get("contained")
    checks["bounds_contained_dense"] = {
        "ok": bool(contained is not None and all(contained)),
        "value": red["containment"].get("worst_gauge", red["containment"].get("error")),
    }
    bad = {k: v["value"] for k, v in red["fields"].items() if not v["ok"]}
    checks["system_rederived"] = {"ok": not bad, "value": bad or "matches the re-derived model"}
    checks.update(_formulation_checks(art, dense, kmax, tol))
    if Qmin.min() > 0:
        points = int(sample_points or par.get("sample_points") or 100_000)
        # the stored decision with the re-derived system: the sampled loop uses neither
        sampled = lyapunov_samples(stored_art, points, seed)
        out["sampled"] = sampled
        checks["sampled_lyapunov"] = {"ok": sampled["violations"] == 0,
                                      "value": sampled["violations"]}
    out["checks"] = checks
    out["certified"] = bool(all(c["ok"] for c in checks.values()))
    return out


# ---------------------------------------------------------------------------------------------
# The virtual-target certificate (issue 11): everything rebuilt from the artifact's numbers and
# the kinematics (2.12) written out again here, not imported from synthesis._vt.

_J = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_PHI = {"y1": (2, np.sin), "s1": (1, lambda t: np.cos(t) - 1.0)}


def _vt_size(art: dict) -> int:
    """The design state's size: 3, or 4 with integral action (z = integral of y1 dt last)."""
    return 4 if "integral" in art else 3


def _vt_structure(art: dict) -> tuple[np.ndarray, np.ndarray]:
    """(J, A_lin), each (n, n): w = c s_dot enters x' as w J x; A_lin is the exact linear
    part every vertex shares (z' = y1 with integral action, else zero)."""
    n = _vt_size(art)
    J, A_lin = np.zeros((n, n)), np.zeros((n, n))
    J[:3, :3] = _J
    if n == 4:
        A_lin[3, 2] = 1.0  # z' = y1
    return J, A_lin


def _zero_columns(arr: np.ndarray, n: int) -> np.ndarray:
    """`arr` (..., k) with zero columns appended up to (..., n) (z's entries)."""
    arr = np.asarray(arr, dtype=float)
    return np.concatenate([arr, np.zeros(arr.shape[:-1] + (n - arr.shape[-1],))], axis=-1)


def _vt_box(art: dict) -> np.ndarray:
    """The region's box half-widths (n,): theta, s1, y1 (and z with integral action)."""
    box = art["certificate"]["region"]["box"]
    return np.array([box[k] for k in ("theta", "s1", "y1", "z")[:_vt_size(art)]], dtype=float)


def _vt_rows(mode: str) -> tuple[str, ...]:
    # soeanto's target cancels u cos(theta) in s1'; the lmi target leaves u (cos - 1) there
    return ("y1",) if mode == "soeanto" else ("y1", "s1")


def vt_speed_range(art: dict, points: int = 100001) -> np.ndarray:
    """Per slab, an enclosure [lo, hi] of s_dot [m/s] over the slab inside the box: (M, 2).

    soeanto: u cos(theta) + k1 s1 with |s1| <= box.s1; the range of cos on the slab is taken
    from a grid widened by spacing / 2 (|d cos| <= 1). lmi: u -/+ v_max.
    """
    tgt, u = art["target"], art["path"]["speed"]
    box = art["certificate"]["region"]["box"]
    edges = np.asarray(art["regions"]["edges"])
    out = np.empty((art["M"], 2))
    for i in range(art["M"]):
        if tgt["mode"] == "lmi":
            out[i] = (u - tgt["v_max"], u + tgt["v_max"])
            continue
        th = np.linspace(max(edges[i], -box["theta"]), min(edges[i + 1], box["theta"]), points)
        pad = (th[1] - th[0]) / 2
        cmin, cmax = np.cos(th).min() - pad, min(np.cos(th).max() + pad, 1.0)
        out[i] = (u * cmin - tgt["k1"] * box["s1"], u * cmax + tgt["k1"] * box["s1"])
    return out


def vt_sectors(art: dict, points: int = 200001) -> dict:
    """Enclosures of phi(theta)/theta per slab inside the box, for sin and cos - 1.

    **Returns:** {row: (M, 2) array of [lo, hi]}. Grid extrema widened by 3 * spacing / 2,
    with 3 a Lipschitz bound of both ratios (see `synthesis._vt.slab_bounds`).
    """
    box = art["certificate"]["region"]["box"]["theta"]
    edges = np.asarray(art["regions"]["edges"])
    out = {}
    for name in _vt_rows(art["target"]["mode"]):
        phi = _PHI[name][1]
        rng = np.empty((art["M"], 2))
        for i in range(art["M"]):
            th = np.linspace(max(edges[i], -box), min(edges[i + 1], box), points)
            nz = th[th != 0.0]
            ratio = phi(nz) / nz
            pad = 3.0 * (th[1] - th[0]) / 2
            rng[i] = (ratio.min() - pad, ratio.max() + pad)
        out[name] = rng
    return out


def vt_vertices(mode: str) -> list[tuple[int, int, tuple[int, ...]]]:
    """All (rate sign, speed end, sector ends) vertices: (+-1, 0 or 1, one 0/1 per row)."""
    rows = _vt_rows(mode)
    out = []
    for rate in (-1, 1):
        for end in (0, 1):
            for k in range(2 ** len(rows)):
                out.append((rate, end, tuple((k >> j) & 1 for j in range(len(rows)))))
    return out


def vt_lmi_lhs(art: dict, i: int, c: float, vertex, speed: np.ndarray, sectors: dict,
               rate_max: float) -> np.ndarray:
    """The virtual-target LMI of region `i` at curvature `c` and `vertex`, which must be < 0.

    The exact S-procedure matrix (with -tau Q L^T L Q kept; the synthesis used an upper bound
    of it): V' + alpha V <= 0 on slab i inside E for every c_dot = rate * rate_max, every
    w = c s_dot with s_dot in `speed[i]` and every sector slope in `sectors`.

    **Arguments:** `art`: a validated virtual-target artifact; `i`: region; `c`: curvature
    [1/m]; `vertex`: (rate sign, speed end, sector ends) of `vt_vertices`; `speed`: (M, 2)
    [m/s]; `sectors`: {row: (M, 2)}; `rate_max`: |c_dot| bound [1/(m s)].
    """
    tgt, par, dec = art["target"], art["parameters"], art["decision"]
    mode, u, n = tgt["mode"], art["path"]["speed"], art["n"]
    rate, end, ends = vertex
    Q = _affine(dec["Q"], c)
    Q1 = np.asarray(dec["Q"]["c1"])
    J, A_lin = _vt_structure(art)
    A = A_lin + c * speed[i, end] * J
    if mode == "soeanto":
        A[1, 1] -= tgt["k1"]
    for name, e in zip(_vt_rows(mode), ends):
        A[_PHI[name][0], 0] += u * sectors[name][i, e]
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    AQ = A @ Q + B @ _affine(dec["Y"], c)[i]
    if mode == "lmi":
        Bv = np.zeros((n, 1))
        Bv[1, 0] = -1.0
        AQ = AQ + Bv @ _affine(dec["Y_v"], c)[i]
    Om = AQ + AQ.T + par["alpha"] * Q - rate * rate_max * Q1
    if i == art["regions"]["istar"]:
        return _sym(Om)
    tau, lam = float(par["tau"][i]), float(par["lam"])
    L = np.asarray(art["regions"]["L"][i]).reshape(1, n)
    l = float(art["regions"]["l"][i])
    LQ = L @ Q
    k = float(_affine(dec["k"], c)[i][0])
    b = B * k - tau * l * LQ.T
    top = Om - lam * Q - tau * LQ.T @ LQ
    return _sym(np.block([[top, b], [b.T, np.full((1, 1), tau * (1 - l * l) + lam)]]))


def _interval_bound(F0: np.ndarray, Fm: np.ndarray, F1: np.ndarray) -> float:
    """Upper bound of lambda_max(F(c)) on an interval, F quadratic, from F at ends and middle.

    With c = mid + h t, F = G0 + G1 t + G2 t^2 (t in [-1, 1]); (t, t^2) lies in the triangle
    (-1, 1), (1, 1), (0, -1) (the chord and the two end tangents of the parabola), F is affine
    in (t, t^2) and lambda_max is convex, so the bound is the largest lambda_max at the three
    corners: F(-1) = F0, F(1) = F1 and G0 - G2 = 2 Fm - (F0 + F1) / 2.
    """
    corner = 2 * Fm - (F0 + F1) / 2
    return float(max(np.linalg.eigvalsh(M).max() for M in (F0, F1, corner)))


MAX_DRAWS_PER_SAMPLE = 20


def _draw_states(rng, where: str, c, Qc0, Qc1, z_box: float | None = None):
    """States x (m, n), one per curvature in `c`: inside E(c) (uniform in the ellipsoid, a
    quarter on its surface) or uniform in the outside-E sampling box (z uniform in
    +-`z_box` [m s] with integral action, n = 4)."""
    m, n = len(c), Qc0.shape[0]
    if where == "inside":
        g = rng.standard_normal((m, n))
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        radius = np.where(rng.uniform(size=m) < 0.25, 1.0, rng.uniform(size=m) ** (1 / n))
        Lc = np.linalg.cholesky(Qc0[None] + c[:, None, None] * Qc1[None])
        return np.einsum("nij,nj->ni", Lc, g * radius[:, None])
    cols = [rng.uniform(-np.pi, np.pi, m), rng.uniform(-2, 2, m), rng.uniform(-2, 2, m)]
    if n == 4:
        cols.append(rng.uniform(-z_box, z_box, m))
    return np.column_stack(cols)


def _shortfall_note(where: str, kept: int, points: int, drawn: int) -> str:
    """What a side of the sampled check says when it kept fewer than `points` samples."""
    box = "theta in (-pi, pi], s1, y1 in [-2, 2] m" if where == "outside" else "E"
    if where == "outside" and kept == 0:
        return (f"the region covers the sampling box ({box}): no draw of {drawn} had V > 1; "
                f"outside-E sampling skipped")
    return f"{kept} of {points} samples {where} E after {drawn} draws ({box})"


def vt_lyapunov_samples(art: dict, points: int, seed: int = 0, chunk: int = 200_000) -> dict:
    """Sampled check of V' <= -alpha V on the TRUE nonlinear kinematic loop, inside and outside E.

    The loop: r = c s_dot + K_i(c) x + k_i(c) (i the slab of the wrapped theta), s_dot as the
    target mode designs it, theta' = r - c s_dot, s1' = u cos(theta) + c s_dot y1 - s_dot,
    y1' = u sin(theta) - c s_dot s1 (2.12), and with integral action (n = 4) z' = y1;
    V = x^T Q(c)^-1 x, V' = 2 x^T Q^-1 x' - c_dot x^T Q^-1 Q1 Q^-1 x with c_dot at a random
    vertex +-rate_max (V' is affine in c_dot).

    **Arguments:** `art`: a validated virtual-target artifact; `points`: samples inside E and
    again outside E; `seed`: random seed; `chunk`: samples per numpy batch.

    **Sampling:** c uniform on [rho.min, rho.max]; inside: x = chol(Q(c)) w, w uniform in the
    unit ball (a quarter of them on its surface, where violations start); outside: x uniform
    in theta in (-pi, pi], s1, y1 in [-2, 2] m (z in +-box.z [m s]) with V > 1.

    At most `MAX_DRAWS_PER_SAMPLE * points` points are drawn on each side. Where fewer than
    `points` are kept (outside: when E covers the whole sampling box), the side reports what
    it has, with a `note` saying so.

    **Returns:** a dict with, for "inside" and "outside", the number of samples kept and of
    points drawn, of violations, the worst (V' + alpha V) / V, a `note` where fewer than
    `points` were kept, and for "inside" the largest |r~| and |v| seen.
    """
    rng = np.random.default_rng(seed)
    tgt, par, dec = art["target"], art["parameters"], art["decision"]
    mode, u, alpha = tgt["mode"], art["path"]["speed"], par["alpha"]
    cmin, cmax = art["rho"]["min"], art["rho"]["max"]
    rate = art["certificate"].get("rate_max_recheck", art["rho"]["rate_max"])
    edges = np.asarray(art["regions"]["edges"])
    M = art["M"]
    Qc0, Qc1 = np.asarray(dec["Q"]["c0"]), np.asarray(dec["Q"]["c1"])
    Y0, Y1 = np.asarray(dec["Y"]["c0"])[:, 0], np.asarray(dec["Y"]["c1"])[:, 0]
    k0, k1 = np.asarray(dec["k"]["c0"])[:, 0], np.asarray(dec["k"]["c1"])[:, 0]
    if mode == "lmi":
        Yv0, Yv1 = np.asarray(dec["Y_v"]["c0"])[:, 0], np.asarray(dec["Y_v"]["c1"])[:, 0]
    integral = _vt_size(art) == 4
    z_box = float(art["certificate"]["region"]["box"]["z"]) if integral else None

    def evaluate(c, x, cdot):
        Q = Qc0[None] + c[:, None, None] * Qc1[None]
        P = np.linalg.inv(Q)
        th = (x[:, 0] + np.pi) % (2 * np.pi) - np.pi  # wrapped into [-pi, pi)
        reg = np.clip(np.searchsorted(edges, th, side="right") - 1, 0, M - 1)
        Px = np.einsum("nij,nj->ni", P, x)
        Y = Y0[reg] + c[:, None] * Y1[reg]
        r_t = np.einsum("ni,ni->n", Y, Px) + k0[reg] + c * k1[reg]
        if mode == "soeanto":
            sdot = u * np.cos(th) + tgt["k1"] * x[:, 1]
            v = np.zeros_like(c)
        else:
            Yv = Yv0[reg] + c[:, None] * Yv1[reg]
            v = np.einsum("ni,ni->n", Yv, Px)
            sdot = u + v
        w = c * sdot
        r = w + r_t  # the feed-forward law
        rows = [r - w, u * np.cos(th) + w * x[:, 2] - sdot, u * np.sin(th) - w * x[:, 1]]
        if integral:
            rows.append(x[:, 2])  # z' = y1
        xd = np.stack(rows, axis=1)
        V = np.einsum("ni,ni->n", x, Px)
        Vd = 2 * np.einsum("ni,ni->n", Px, xd) - cdot * np.einsum(
            "ni,ij,nj->n", Px, Qc1, Px)
        return V, Vd, r_t, v

    out = {}
    # Outside E, only draws with V > 1 count; where E covers the whole sampling box none does,
    # so the draws are bounded (MAX_DRAWS_PER_SAMPLE per sample asked for) and the shortfall
    # is an outcome with a note, never a loop that waits for ever.
    max_draws = MAX_DRAWS_PER_SAMPLE * points
    for where in ("inside", "outside"):
        n_done, drawn, viol, worst, rmax, vmax = 0, 0, 0, -np.inf, 0.0, 0.0
        while n_done < points and drawn < max_draws:
            m = min(chunk, points - n_done, max_draws - drawn)
            drawn += m
            c = rng.uniform(cmin, cmax, m)
            cdot = rate * rng.choice([-1.0, 1.0], m)
            x = _draw_states(rng, where, c, Qc0, Qc1, z_box)
            V, Vd, r_t, v = evaluate(c, x, cdot)
            keep = V <= 1.0 if where == "inside" else V > 1.0
            if not keep.any():
                continue
            V, Vd = V[keep], Vd[keep]
            ratio = (Vd + alpha * V) / np.maximum(V, 1e-300)
            viol += int(np.sum(ratio > 1e-9))
            worst = max(worst, float(ratio.max()))
            if where == "inside":
                rmax = max(rmax, float(np.abs(r_t[keep]).max()))
                vmax = max(vmax, float(np.abs(v[keep]).max()))
            n_done += int(keep.sum())
        out[where] = {"samples": int(n_done), "drawn": int(drawn), "violations": viol,
                      "worst_ratio": worst}
        if n_done < points:
            out[where]["note"] = _shortfall_note(where, n_done, points, drawn)
        if where == "inside":
            out[where].update(max_abs_r_tilde=rmax, max_abs_v=vmax)
    return out


def _vt_lmi_eigs(art: dict, grid: np.ndarray, dense: np.ndarray, speed, sectors, rate: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The worst eigenvalue of the virtual-target LMIs (all vertices) per region on the
    synthesis grid (M, N) and the dense grid (M, C), its bound between dense points (M, C - 1),
    and the relative cubic part of the LMI in c (the quadratic-in-c claim behind that bound:
    a 4-point interpolation's cubic part must vanish)."""
    M = art["M"]
    verts = vt_vertices(art["target"]["mode"])

    def worst_at(i, c):
        return max(np.linalg.eigvalsh(vt_lmi_lhs(art, i, c, v, speed, sectors, rate)).max()
                   for v in verts)

    eg = np.array([[worst_at(i, c) for c in grid] for i in range(M)])
    ed = np.array([[worst_at(i, c) for c in dense] for i in range(M)])
    between = np.full((M, len(dense) - 1), -np.inf)
    for i in range(M):
        for v in verts:
            F = [vt_lmi_lhs(art, i, c, v, speed, sectors, rate) for c in dense]
            for j in range(len(dense) - 1):
                Fm = vt_lmi_lhs(art, i, 0.5 * (dense[j] + dense[j + 1]), v, speed, sectors, rate)
                between[i, j] = max(between[i, j], _interval_bound(F[j], Fm, F[j + 1]))
    cs = np.linspace(dense[0], dense[-1], 4)
    Fs = np.array([vt_lmi_lhs(art, 0 if art["regions"]["istar"] else 1, c, verts[0], speed,
                              sectors, rate) for c in cs])
    cubic = np.abs(Fs[3] - 3 * Fs[2] + 3 * Fs[1] - Fs[0]).max() / max(np.abs(Fs).max(), 1e-300)
    return eg, ed, between, cubic


def _in_ellipsoids(dec: dict, x0: np.ndarray, ends) -> bool:
    """Whether x0 lies in E(c) at both ends c of the curvature range ([[1, x0^T], [x0, Q(c)]]
    >= 0, up to 1e-9; affine in c, so the ends decide)."""
    worst = min(float(np.linalg.eigvalsh(np.block([[np.ones((1, 1)), x0[None]],
                                                   [x0[:, None], _affine(dec["Q"], c)]])).min())
                for c in ends)
    return worst >= -1e-9


def _vt_region(dec: dict, dense: np.ndarray, Qs: list, M: int, contains: list) -> dict:
    """The certified region's `extents`, `reach`, `contains` (the required points it holds)
    and `max_abs_r_tilde_bound` on the dense grid (`Qs`: Q(c) there)."""
    r_bound = max(float(np.sqrt(max((_affine(dec["Y"], c)[i] @ np.linalg.solve(
        _affine(dec["Q"], c), _affine(dec["Y"], c)[i].T)).item(), 0.0)))
        + abs(float(_affine(dec["k"], c)[i][0])) for c in dense for i in range(M))
    P_diag = np.array([np.diag(np.linalg.inv(Q)) for Q in Qs])
    return {"extents": (1.0 / np.sqrt(P_diag.max(axis=0))).tolist(),
            "reach": np.sqrt(np.array([np.diag(Q) for Q in Qs]).max(axis=0)).tolist(),
            "contains": contains, "max_abs_r_tilde_bound": r_bound}


def _vt_enclosure_checks(art: dict, sectors: dict, ends) -> dict:
    """`sector_bounds_contained` (the artifact's sector bounds hold the ones recomputed here,
    `sectors`) and, in mode lmi, `v_bound_on_region` (|v| <= v_max on E at both ends c)."""
    tgt, dec, M = art["target"], art["decision"], art["M"]
    stored = art["uncertainty"].get("sector", {})
    sector_ok = all(
        name in stored
        and np.all(np.asarray(stored[name]["lo"]) <= sectors[name][:, 0] + 1e-12)
        and np.all(np.asarray(stored[name]["hi"]) >= sectors[name][:, 1] - 1e-12)
        for name in sectors)
    checks = {"sector_bounds_contained": {
        "ok": bool(sector_ok),
        "value": {name: sectors[name].tolist() for name in sectors}}}
    if tgt["mode"] == "lmi":
        worst_v = min(float(np.linalg.eigvalsh(np.block([
            [np.full((1, 1), tgt["v_max"] ** 2), _affine(dec["Y_v"], c)[i]],
            [_affine(dec["Y_v"], c)[i].T, _affine(dec["Q"], c)]])).min())
            for c in ends for i in range(M))
        checks["v_bound_on_region"] = {"ok": worst_v >= -1e-9, "value": worst_v}
    return checks


def vt_recheck(art: dict, dense_factor: int = 10, sample_points: int | None = None,
               seed: int = 0) -> dict:
    """Re-check a virtual-target certificate in numpy and decide `certified`.

    **Checks:** every LMI (`vt_lmi_lhs`, all vertices) on a grid `dense_factor` times finer than
    the synthesis grid that holds c = 0, and between its points (each LMI is quadratic in c:
    `_interval_bound`); the sector and speed enclosures recomputed here and compared with the
    artifact's; Q(c) > 0; E(c) inside the box (Q_jj(c) <= box_j^2; affine in c, so the interval
    ends decide); each required point x0 in E(c) ([[1, x0^T], [x0, Q(c)]] >= 0 at both ends);
    |v| <= v_max on E ([[v_max^2, Y_v], [Y_v^T, Q]] >= 0 at both ends; mode lmi); k_i* = 0; tau,
    lambda >= 0; and the sampled check of the true loop (`vt_lyapunov_samples`), inside E with
    0 violations. `certified` is true only if every check passed. With integral action
    (`integral` in the file, n = 4) every check is that of the augmented state [theta, s1, y1,
    z] with z' = y1, the sampled one on the augmented kinematics.

    **Returns:** the same keys as `recheck` where they apply (`margin`, `margin_grid`,
    `max_eig_grid`, `max_eig_dense`, `worst_eig_dense`, `worst_rho_dense`, `dense_grid`,
    `cond_Q`, `max_abs_K`, `checks`, `certified`), plus `margin_between`, `sampled`, and
    `region` (`extents`, `reach`, `contains` verified, `max_abs_r_tilde_bound`).
    """
    par, dec = art["parameters"], art["decision"]
    tgt, M, n = art["target"], art["M"], art["n"]
    grid = np.asarray(art["rho"]["grid"], dtype=float)
    dense = dense_grid(art["rho"]["min"], art["rho"]["max"], len(grid), dense_factor)
    red = rederive(art)
    out: dict = {"dense_grid": dense.tolist(), "formulation": par["formulation"],
                 "rederived": red["fields"]}
    finite = all(np.all(np.isfinite(np.asarray(dec[k][c]))) for k in dec if k != "multipliers"
                 for c in ("c0", "c1"))
    if not finite:
        out.update(certified=False, margin=float("inf"), checks={
            "decision_finite": {"ok": False, "value": "decision values are not finite"}})
        return out
    region = art["certificate"]["region"]
    box = _vt_box(art)
    speed = vt_speed_range(art)
    sectors = vt_sectors(art)
    rate = float(tgt["curvature_slope_max"]) * float(np.abs(speed).max())
    out["rate_max_recheck"] = rate
    # The LMIs below use this rate, never the file's; the file's is compared as a claim. The
    # speed range here is an enclosure widened by half its grid spacing (about 2e-6 of it).
    rate_diff = abs(float(art["rho"]["rate_max"]) - rate)
    red["fields"]["rho.rate_max"] = {"ok": bool(rate_diff <= VT_RATE_RTOL * rate),
                                     "value": rate_diff}

    eg, ed, between, cubic = _vt_lmi_eigs(art, grid, dense, speed, sectors, rate)
    out.update(_eig_summary(eg, ed, dense), margin_between=float(between.max()),
               worst_eig_between=between.max(axis=1).tolist())

    ends = (art["rho"]["min"], art["rho"]["max"])
    Qs = [_affine(dec["Q"], c) for c in dense]
    qmin = min(float(np.linalg.eigvalsh(Q).min()) for Q in Qs)
    qmax = max(float(np.linalg.eigvalsh(Q).max()) for Q in Qs)
    box_excess = max(float((np.diag(_affine(dec["Q"], c)) - box ** 2).max()) for c in ends)
    pts = np.asarray(region.get("contains", np.zeros((0, n))), dtype=float).reshape(-1, n)
    held = [_in_ellipsoids(dec, x0, ends) for x0 in pts]
    checks = {
        "solver_solved": {"ok": bool(art["certificate"].get("solved", False)),
                          "value": art["certificate"].get("status")},
        "lmi_grid": {"ok": bool(eg.max() < 0), "value": float(eg.max())},
        "lmi_dense": {"ok": bool(ed.max() < 0), "value": float(ed.max())},
        "lmi_between_points": {"ok": bool(between.max() < 0), "value": float(between.max())},
        "quadratic_in_c": {"ok": bool(cubic < 1e-9), "value": float(cubic)},
        "Q_positive_dense": {"ok": qmin > 0, "value": qmin},
        "region_in_box": {"ok": box_excess <= 1e-9, "value": box_excess},
        "box_theta_below_pi": {"ok": bool(box[0] < np.pi), "value": float(box[0])},
        "contains_points": {"ok": all(held), "value": [bool(h) for h in held]},
        "equilibrium": {"ok": bool(np.abs(np.asarray(dec["k"]["c0"])[art["regions"]["istar"]]
                                          ).max() + np.abs(np.asarray(dec["k"]["c1"])[
                                              art["regions"]["istar"]]).max() <= 1e-12),
                        "value": "k_i*(c) = 0 (the central slab has no offset)"},
        "multipliers_nonnegative": {"ok": bool(np.min(par["tau"]) >= 0 and par["lam"] >= 0),
                                    "value": [float(np.min(par["tau"])), float(par["lam"])]},
    }
    checks.update(_vt_enclosure_checks(art, sectors, ends))

    K = np.array([_affine(dec["Y"], c)[:, 0] @ np.linalg.inv(Q) for c, Q in zip(dense, Qs)])
    out["cond_Q"] = qmax / qmin if qmin > 0 else float("inf")
    out["max_abs_K"] = float(np.abs(K).max())
    out["region"] = _vt_region(dec, dense, Qs, M, [x.tolist() for x, h in zip(pts, held) if h])
    points = int(sample_points or par.get("sample_points", 1_000_000))
    sampled = vt_lyapunov_samples(dict(art, certificate=dict(
        art["certificate"], rate_max_recheck=rate)), points, seed)
    out["sampled"] = sampled
    checks["sampled_inside_E"] = {"ok": sampled["inside"]["violations"] == 0
                                  and sampled["inside"]["samples"] >= points,
                                  "value": sampled["inside"]["violations"]}
    # the LMIs above rebuild A from the kinematics; the stored record must still match it
    bad = {k: v["value"] for k, v in red["fields"].items() if not v["ok"]}
    checks["system_rederived"] = {"ok": not bad, "value": bad or "matches the re-derived model"}
    out["checks"] = checks
    out["uncontrollable_rho_dense"] = []
    out["certified"] = bool(all(c["ok"] for c in checks.values()))
    return out

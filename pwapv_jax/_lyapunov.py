"""Sampled check of the certificate V̇ ≤ −α·V on the true nonlinear kinematic loop (5.12).

The synthesis certifies (5.13) on a grid of curvatures with a PWA model plus norm-bounded
uncertainty. Here the claim is tested where it matters: on the nonlinear kinematics (2.12)
under the PWAPV law, at random samples of (x, ρ, ρ̇). V = xᵀ·P(ρ)·x with P = Q(ρ)⁻¹, and

    V̇ = 2·xᵀ·P(ρ)·ẋ + ρ̇·xᵀ·(dP/dρ)·x,   dP/dρ = −P·Q1·P,   ẋ = f(x, r_des(x, ρ), ρ).

V̇ is affine in ρ̇, so checking both vertices ρ̇ = ±ρ̄ covers every |ρ̇| ≤ ρ̄. A sample
violates the certificate when (V̇ + α·V)/V > `rel_tol` (the ratio is scale free; `rel_tol`
absorbs rounding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ._controller import PWAPVController
from ._custom_types import KinState, Scalar, ScalarLike
from ._model import kinematics


def lyapunov_rate(law: PWAPVController, certificate: PWAPVController, speed: ScalarLike,
                  x: KinState, rho: ScalarLike, rho_dot: ScalarLike
                  ) -> tuple[Scalar, Scalar]:
    """V and V̇ at ONE sample of the kinematic closed loop.

    **Arguments:**

    - `law`: the controller that steers (r = r_des(x, ρ)).
    - `certificate`: the controller whose Q(ρ) defines V (normally `law` itself; a different
      one tests a claimed certificate against a given law).
    - `speed`: ṡ = u [m/s]; `x`: (3,) [θ, s1, y1] with θ in (−π, π]; `rho`: curvature [1/m];
      `rho_dot`: its rate [1/(m·s)].

    **Returns:** (V, V̇) [V is dimensionless, V̇ in 1/s].
    """
    x = law.wrap_state(x)
    r = law(x, rho)[0]
    x_dot = kinematics(x, speed, r, rho, speed)
    Px = jnp.linalg.solve(certificate.Q(rho), x)
    V = x @ Px
    # xᵀ dP/dρ x = −(Px)ᵀ Q1 (Px)
    V_dot = 2.0 * Px @ x_dot - rho_dot * (Px @ certificate.Q1 @ Px)
    return V, V_dot


@dataclass
class LyapunovReport:
    """Outcome of `sampled_check`.

    - `n_samples`: (x, ρ) samples; each is checked at both ρ̇ = ±ρ̄, so `n_checks` = 2·that.
    - `violations`, `fraction`: violating checks and their fraction of `n_checks`.
    - `worst_ratio`: max of (V̇ + αV)/V [1/s] (≤ 0 is what the certificate claims), with
      `worst_x` [θ, s1, y1], `worst_rho`, `worst_rho_dot`, `worst_region` (0-based).
    - `by_region`: per region: `checks`, `violations`, `fraction`, `worst_ratio`.
    - `rho_edges`: bin edges of |ρ|; `by_abs_rho`: per bin `checks`, `violations`,
      `fraction`, `worst_ratio`.
    - `box`, `alpha`, `rho_bar`, `rel_tol`, `seed`: what was checked.
    """

    n_samples: int
    n_checks: int
    violations: int
    fraction: float
    worst_ratio: float
    worst_x: list[float]
    worst_rho: float
    worst_rho_dot: float
    worst_region: int
    by_region: dict[str, list]
    rho_edges: list[float]
    by_abs_rho: dict[str, list]
    box: list[float]
    alpha: float
    rho_bar: float
    rel_tol: float
    seed: int
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        """A markdown summary: totals, the worst case, and the tables by region and |ρ|."""
        lines = [
            f"- samples: {self.n_samples:,} (x, ρ), each at ρ̇ = ±{self.rho_bar:g} → "
            f"{self.n_checks:,} checks of V̇ ≤ −{self.alpha:g}·V over θ ∈ (−π, π], "
            f"|s1| ≤ {self.box[1]:g} m, |y1| ≤ {self.box[2]:g} m",
            f"- violations: {self.violations:,} ({100 * self.fraction:.3g} %)",
            f"- worst (V̇ + αV)/V = {self.worst_ratio:+.3e} 1/s at x = "
            f"[{', '.join(f'{v:+.3f}' for v in self.worst_x)}], ρ = {self.worst_rho:+.3f}, "
            f"ρ̇ = {self.worst_rho_dot:+g}, region {self.worst_region}",
            "",
            "| region | checks | violations | fraction | worst (V̇+αV)/V |",
            "|---|---|---|---|---|",
        ]
        br = self.by_region
        for i in range(len(br["checks"])):
            lines.append(f"| {i} | {br['checks'][i]:,} | {br['violations'][i]:,} | "
                         f"{100 * br['fraction'][i]:.3g} % | {br['worst_ratio'][i]:+.3e} |")
        lines += ["", "| abs(ρ) bin | checks | violations | fraction | worst (V̇+αV)/V |",
                  "|---|---|---|---|---|"]
        ba, e = self.by_abs_rho, self.rho_edges
        for j in range(len(ba["checks"])):
            lines.append(f"| [{e[j]:.2f}, {e[j + 1]:.2f}) | {ba['checks'][j]:,} | "
                         f"{ba['violations'][j]:,} | {100 * ba['fraction'][j]:.3g} % | "
                         f"{ba['worst_ratio'][j]:+.3e} |")
        return "\n".join(lines)


def _batch_fn(law, certificate, speed, alpha, rho_bar, x, rho):
    def one(x, rho):
        V, Vm = lyapunov_rate(law, certificate, speed, x, rho, -rho_bar)
        _, Vp = lyapunov_rate(law, certificate, speed, x, rho, rho_bar)
        return jnp.stack([(Vm + alpha * V) / V, (Vp + alpha * V) / V]), law.region(x)

    return jax.vmap(one)(x, rho)


_batch_jit = jax.jit(_batch_fn)


def sampled_check(law: PWAPVController, *, speed: float, rho_min: float, rho_max: float,
                  rho_bar: float, certificate: PWAPVController | None = None,
                  n_samples: int = 1_000_000, box: tuple[float, float] = (1.0, 1.0),
                  seed: int = 0, chunk: int = 1 << 16, rel_tol: float = 1e-9,
                  n_rho_bins: int = 10) -> LyapunovReport:
    """Check V̇ ≤ −α·V at `n_samples` random (x, ρ), each at ρ̇ = −ρ̄ and +ρ̄.

    **Arguments:**

    - `law`: the controller (its `alpha` is the claimed decay rate).
    - `speed`: ṡ [m/s]; `rho_min`, `rho_max`: curvature range [1/m]; `rho_bar`: rate bound.
    - `certificate`: the controller whose Q defines V (default `law`).
    - `n_samples`: number of (x, ρ) samples (the issue asks ≥ 10⁶).
    - `box`: (s1_max, y1_max) [m]; θ is uniform in (−π, π], s1, y1 uniform in ±box,
      ρ uniform in [rho_min, rho_max].
    - `seed`: `jax.random` seed; `chunk`: samples per vmapped call (fixed shape, one
      executable); `rel_tol`: a check violates when (V̇ + αV)/V > rel_tol.
    - `n_rho_bins`: bins of |ρ| in the report.

    **Raises:** `ValueError` for a non-positive sample count, box or rate bound.
    """
    if n_samples < 1 or chunk < 1:
        raise ValueError(f"sampled_check: expected n_samples >= 1 and chunk >= 1, found "
                         f"{n_samples} and {chunk}")
    if not (rho_max > rho_min and rho_bar >= 0 and all(b > 0 for b in box)):
        raise ValueError(f"sampled_check: expected rho_max > rho_min, rho_bar >= 0 and a "
                         f"positive box, found {rho_min}, {rho_max}, {rho_bar}, {box}")
    certificate = law if certificate is None else certificate
    alpha = float(law.alpha)
    M = law.M
    abs_max = max(abs(rho_min), abs(rho_max))
    edges = np.linspace(0.0, abs_max, n_rho_bins + 1)
    reg_checks = np.zeros(M, np.int64)
    reg_viol = np.zeros(M, np.int64)
    reg_worst = np.full(M, -np.inf)
    bin_checks = np.zeros(n_rho_bins, np.int64)
    bin_viol = np.zeros(n_rho_bins, np.int64)
    bin_worst = np.full(n_rho_bins, -np.inf)
    worst = (-np.inf, None, None, None, None)
    key = jax.random.PRNGKey(seed)
    lo = jnp.array([-math.pi, -box[0], -box[1]])
    hi = jnp.array([math.pi, box[0], box[1]])
    done = 0
    while done < n_samples:
        key, kx, kr = jax.random.split(key, 3)
        u = jax.random.uniform(kx, (chunk, 3), dtype=lo.dtype)
        # θ in (−π, π]: 1 − u maps [0, 1) to (0, 1]
        x = lo + (hi - lo) * (1.0 - u)
        rho = jax.random.uniform(kr, (chunk,), dtype=lo.dtype, minval=rho_min, maxval=rho_max)
        ratio, region = _batch_jit(law, certificate, jnp.asarray(speed), jnp.asarray(alpha),
                                   jnp.asarray(rho_bar), x, rho)
        take = min(chunk, n_samples - done)
        ratio = np.asarray(ratio)[:take]
        region = np.asarray(region)[:take]
        x_np, rho_np = np.asarray(x)[:take], np.asarray(rho)[:take]
        # V = 0 only at x = 0 (measure zero); a NaN ratio there would be no violation.
        ratio = np.where(np.isfinite(ratio), ratio, np.inf)
        viol = ratio > rel_tol
        b = np.clip(np.searchsorted(edges, np.abs(rho_np), side="right") - 1, 0,
                    n_rho_bins - 1)
        row_worst = ratio.max(axis=1)
        np.add.at(reg_checks, region, 2)
        np.add.at(reg_viol, region, viol.sum(axis=1))
        np.maximum.at(reg_worst, region, row_worst)
        np.add.at(bin_checks, b, 2)
        np.add.at(bin_viol, b, viol.sum(axis=1))
        np.maximum.at(bin_worst, b, row_worst)
        k = int(np.argmax(row_worst))
        if row_worst[k] > worst[0]:
            side = int(np.argmax(ratio[k]))
            worst = (float(row_worst[k]), x_np[k].tolist(), float(rho_np[k]),
                     (-1.0, 1.0)[side] * rho_bar, int(region[k]))
        done += take
    n_checks = 2 * n_samples
    violations = int(reg_viol.sum())

    def frac(v, c):
        return (v / np.maximum(c, 1)).tolist()

    return LyapunovReport(
        n_samples=n_samples, n_checks=n_checks, violations=violations,
        fraction=violations / n_checks, worst_ratio=worst[0], worst_x=worst[1],
        worst_rho=worst[2], worst_rho_dot=worst[3], worst_region=worst[4],
        by_region={"checks": reg_checks.tolist(), "violations": reg_viol.tolist(),
                   "fraction": frac(reg_viol, reg_checks), "worst_ratio": reg_worst.tolist()},
        rho_edges=edges.tolist(),
        by_abs_rho={"checks": bin_checks.tolist(), "violations": bin_viol.tolist(),
                    "fraction": frac(bin_viol, bin_checks), "worst_ratio": bin_worst.tolist()},
        box=[math.pi, float(box[0]), float(box[1])], alpha=alpha, rho_bar=float(rho_bar),
        rel_tol=float(rel_tol), seed=int(seed),
    )


def check_artifact(artifact: dict, **kwargs) -> LyapunovReport:
    """`sampled_check` of a controller artifact over its own ρ range, rate bound and speed."""
    law = PWAPVController.from_artifact(artifact)
    rho = artifact["rho"]
    return sampled_check(law, speed=float(artifact["path"]["speed"]),
                         rho_min=float(rho["min"]), rho_max=float(rho["max"]),
                         rho_bar=float(rho["rate_max"]), **kwargs)

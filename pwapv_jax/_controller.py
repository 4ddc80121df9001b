"""The PWAPV steering law (5.5)/(5.11) as an equinox Module.

In region i the law is r = K_i(c)·x1 + k_i(c) with K_i(c) = Y_i(c)·Q(c)⁻¹, where Q, Y_i and
k_i are affine in the scheduling parameter c (the path curvature). The region is chosen from
the wrapped heading error θ ∈ (−π, π] by a sorted search over the facet angles, so that the
law is one straight-line computation under `jit`/`vmap`, with no branch per region.
"""

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from pwapv_contract import ArtifactError

from ._custom_types import (
    Edges,
    Gain,
    Grid,
    KinInput,
    KinState,
    Matrix,
    RegionIndex,
    RegionMatrices,
    RegionVectors,
    Scalar,
    ScalarLike,
)


def wrap_angle(angle):
    """Wrap an angle [rad] into (−π, π]; the derivative of the wrap is 1 almost everywhere."""
    return jnp.pi - jnp.mod(jnp.pi - angle, 2 * jnp.pi)


def _inv(Q: Matrix) -> Matrix:
    """Inverse of a small symmetric positive definite matrix.

    For n = 3 (the thesis's kinematic state) the adjugate formula is used: under `vmap` on a
    CPU a batched LAPACK call per evaluation of the vector field costs far more than these
    few dozen flops. Q is well away from singular wherever the controller is usable. Other
    small sizes (n = 4, a design with integral action) are inverted by unrolled Gauss–Jordan
    elimination for the same reason (`_gauss_jordan_inv`).
    """
    if Q.shape != (3, 3):
        return _gauss_jordan_inv(Q) if Q.shape[0] <= 6 else jnp.linalg.inv(Q)
    a, b, c = Q[0, 0], Q[0, 1], Q[0, 2]
    d, e, f = Q[1, 0], Q[1, 1], Q[1, 2]
    g, h, i = Q[2, 0], Q[2, 1], Q[2, 2]
    co = jnp.stack([
        jnp.stack([e * i - f * h, c * h - b * i, b * f - c * e]),
        jnp.stack([f * g - d * i, a * i - c * g, c * d - a * f]),
        jnp.stack([d * h - e * g, b * g - a * h, a * e - b * d]),
    ])
    det = a * co[0, 0] + b * co[1, 0] + c * co[2, 0]
    return co / det


def _gauss_jordan_inv(Q: Matrix) -> Matrix:
    """Inverse of a small symmetric positive definite matrix by unrolled elimination, with
    no pivoting (every pivot of an SPD matrix is positive), as straight-line code."""
    n = Q.shape[0]
    eye = jnp.eye(n, dtype=Q.dtype)
    rows = [jnp.concatenate([Q[i], eye[i]]) for i in range(n)]
    for k in range(n):
        rows[k] = rows[k] / rows[k][k]
        for i in range(n):
            if i != k:
                rows[i] = rows[i] - rows[i][k] * rows[k]
    return jnp.stack([r[n:] for r in rows])


def _mm(a: jax.Array, b: jax.Array) -> jax.Array:
    """`a @ b` for the law's small static shapes (vectors, matrices up to a few rows).

    Written as unrolled multiply-adds: under `vmap` on a CPU, XLA fuses these with the
    surrounding elementwise work, while a batched `dot_general` is a separate call per
    evaluation of the vector field (measured: about 2x slower batched RK4).
    """
    a2 = a[None, :] if a.ndim == 1 else a
    b2 = b[:, None] if b.ndim == 1 else b
    if a2.shape[1] != b2.shape[0]:
        raise ValueError(f"_mm: expected matching inner dimensions, found {a.shape} and "
                         f"{b.shape}")
    out = a2[:, :1] * b2[:1, :]
    for j in range(1, a2.shape[1]):
        out = out + a2[:, j:j + 1] * b2[j:j + 1, :]
    if a.ndim == 1:
        out = out[0]
    if b.ndim == 1:
        out = out[..., 0]
    return out


def _select(table: jax.Array, i) -> jax.Array:
    """`table[i]` along the leading (region) axis, by a chain of `jnp.where`.

    Branch-free like indexing, but a gather per evaluation does not fuse under `vmap` on a
    CPU, and the region count is small.
    """
    if isinstance(i, (int, np.integer)):
        return table[i]
    out = table[0]
    for m in range(1, table.shape[0]):
        out = jnp.where(i == m, table[m], out)
    return out


def _shape_error(name: str, expected: tuple, found: tuple) -> ValueError:
    return ValueError(f"PWAPVController.{name}: expected shape {expected}, found {found}")


class PWAPVController(eqx.Module):
    """Piecewise-affine parameter-varying state feedback r = K_i(c)·x1 + k_i(c).

    **Fields** (all arrays; affine quantities are given by their value at c = 0 and their
    derivative with respect to c):

    - `Q0`, `Q1`: (n, n) — Q(c) = Q0 + c·Q1, symmetric positive definite; P1 = Q⁻¹.
    - `Y0`, `Y1`: (M, m, n) — Y_i(c) = Y0[i] + c·Y1[i].
    - `k0`, `k1`: (M, m) — k_i(c) = k0[i] + c·k1[i], in rad/s.
    - `edges`: (M+1,) — facet values of the partitioning state (θ, rad), increasing; region i
      is edges[i] < θ ≤ edges[i+1].
    - `alpha`: () — the decay rate α of the certificate [1/s]; the thesis reuses α/2 as the
      backstepping error gain.
    - `istar` (static): the region holding θ = 0.
    - `state_index` (static): which state partitions the regions (0 = θ).
    - `wrap` (static): wrap the partitioning state into (−π, π] before the law is applied,
      because it is an angle and the PWA approximation is 2π-periodic.
    """

    Q0: Matrix
    Q1: Matrix
    Y0: RegionMatrices
    Y1: RegionMatrices
    k0: RegionVectors
    k1: RegionVectors
    edges: Edges
    alpha: Scalar
    istar: int = eqx.field(static=True)
    state_index: int = eqx.field(static=True, default=0)
    wrap: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        n = self.Q0.shape[-1] if self.Q0.ndim else 0
        if self.Q0.ndim != 2 or self.Q0.shape != (n, n):
            raise _shape_error("Q0", ("n", "n"), self.Q0.shape)
        if self.Q1.shape != (n, n):
            raise _shape_error("Q1", (n, n), self.Q1.shape)
        if self.Y0.ndim != 3 or self.Y0.shape[2] != n:
            raise _shape_error("Y0", ("M", "m", n), self.Y0.shape)
        M, m = self.Y0.shape[:2]
        if self.Y1.shape != (M, m, n):
            raise _shape_error("Y1", (M, m, n), self.Y1.shape)
        for name in ("k0", "k1"):
            if getattr(self, name).shape != (M, m):
                raise _shape_error(name, (M, m), getattr(self, name).shape)
        if self.edges.shape != (M + 1,):
            raise _shape_error("edges", (M + 1,), self.edges.shape)
        if self.alpha.shape != ():
            raise _shape_error("alpha", (), self.alpha.shape)
        if not 0 <= self.istar < M:
            raise ValueError(f"PWAPVController.istar: expected an integer in [0, {M - 1}], "
                             f"found {self.istar}")
        if not 0 <= self.state_index < n:
            raise ValueError(f"PWAPVController.state_index: expected an integer in "
                             f"[0, {n - 1}], found {self.state_index}")

    @property
    def n(self) -> int:
        """Number of kinematic states."""
        return self.Q0.shape[0]

    @property
    def m(self) -> int:
        """Number of kinematic inputs."""
        return self.Y0.shape[1]

    @property
    def M(self) -> int:
        """Number of regions."""
        return self.Y0.shape[0]

    @classmethod
    def from_artifact(cls, artifact: dict[str, Any]) -> "PWAPVController":
        """Build the controller from a validated `pwapv-controller` dict (format 2 or 1).

        **Arguments:**

        - `artifact`: the `pwapv_contract.Artifact` returned by `load_artifact` (or the dict
          of `pwapv_contract.validate_artifact`). `to_decision` is the inverse.

        **Raises:** `ArtifactError` if the decision variables are not finite.
        """
        dec = artifact["decision"]
        arrays = {
            "Q0": dec["Q"]["c0"], "Q1": dec["Q"]["c1"],
            "Y0": dec["Y"]["c0"], "Y1": dec["Y"]["c1"],
            "k0": dec["k"]["c0"], "k1": dec["k"]["c1"],
        }
        for key, value in arrays.items():
            if not np.all(np.isfinite(value)):
                raise ArtifactError(f"artifact key 'decision.{key}': expected finite numbers, "
                                    f"found non-finite entries")
        edges = np.asarray(artifact["regions"]["edges"], dtype=float)
        # The thesis partitions an angle over [−π, π]; only then is wrapping meaningful.
        wrap = bool(math.isclose(edges[0], -math.pi, abs_tol=1e-6)
                    and math.isclose(edges[-1], math.pi, abs_tol=1e-6))
        return cls(
            **{k: jnp.asarray(v, dtype=float) for k, v in arrays.items()},
            edges=jnp.asarray(edges),
            alpha=jnp.asarray(float(artifact["parameters"]["alpha"])),
            istar=int(artifact["regions"]["istar"]),
            state_index=int(artifact["regions"]["state_index"]),
            wrap=wrap,
        )

    def to_decision(self) -> dict[str, dict[str, np.ndarray]]:
        """The artifact's `decision` values of these gains: the inverse of `from_artifact`.

        **Returns:** `{"Q": {"c0": Q0, "c1": Q1}, "Y": {"c0": Y0, "c1": Y1},
        "k": {"c0": k0, "c1": k1}}` as float64 numpy arrays of shapes (n, n), (M, m, n) and
        (M, m); `from_artifact` of an artifact holding them gives these gains back exactly.
        Entries of the artifact's decision that the controller does not hold (the robust
        multipliers, `Y_v`) are not part of it.
        """
        def pair(c0, c1):
            return {"c0": np.asarray(c0, dtype=float), "c1": np.asarray(c1, dtype=float)}

        return {"Q": pair(self.Q0, self.Q1), "Y": pair(self.Y0, self.Y1),
                "k": pair(self.k0, self.k1)}

    def wrap_state(self, x1: KinState) -> KinState:
        """Return x1 with the partitioning angle wrapped into (−π, π] (if `wrap`)."""
        if not self.wrap:
            return x1
        # A `where` over the indices rather than `.at[].set`: under vmap on a CPU the scatter
        # lowers to dynamic-update-slice kernels that end XLA's fusions (benchmarks/bench_step.py)
        i = self.state_index
        return jnp.where(jnp.arange(x1.shape[0]) == i, wrap_angle(x1[i]), x1)

    def region(self, x1: KinState) -> RegionIndex:
        """Index (0-based) of the region holding x1; x1 is wrapped first."""
        z = self.wrap_state(x1)[self.state_index]
        # The number of interior facets strictly below z: a point exactly on a facet belongs
        # to the region on its left, so θ = π (the wrap's image of ±π) is in the last region.
        # Counting is elementwise, far cheaper under vmap than a binary search; unrolled adds
        # rather than `jnp.sum`, whose reduction would end a fused kernel (bench_step.py).
        n = jnp.zeros((), jnp.sum(jnp.zeros(1, bool)).dtype)  # jnp.sum's integer type
        for e in self.edges[1:-1]:
            n = n + (e < z).astype(n.dtype)
        return jnp.clip(n, 0, self.M - 1)

    def Q(self, c: ScalarLike) -> Matrix:
        """Q(c) = Q0 + c·Q1 (n, n)."""
        return self.Q0 + c * self.Q1

    def P1(self, c: ScalarLike) -> Matrix:
        """Lyapunov matrix P1(c) = Q(c)⁻¹ (n, n)."""
        return _inv(self.Q(c))

    def dP1_dc(self, c: ScalarLike) -> Matrix:
        """dP1/dc = −P1·Q1·P1 (n, n), as in (6.30)."""
        P = self.P1(c)
        return -_mm(_mm(P, self.Q1), P)

    def gains(self, c: ScalarLike, i: RegionIndex) -> tuple[Gain, KinInput]:
        """K_i(c) = Y_i(c)·Q(c)⁻¹ (m, n) and k_i(c) (m,) of region `i` at curvature `c` [1/m]."""
        Y = _select(self.Y0, i) + c * _select(self.Y1, i)
        K = _mm(Y, _inv(self.Q(c)))
        k = _select(self.k0, i) + c * _select(self.k1, i)
        return K, k

    def __call__(self, x1: KinState, c: ScalarLike) -> KinInput:
        """The stabilising function r_des = K_i(c)·x1 + k_i(c) (m,), with x1 wrapped.

        **Arguments:**

        - `x1`: (n,) kinematic error [θ rad, s1 m, y1 m].
        - `c`: path curvature [1/m].
        """
        xw = self.wrap_state(x1)
        K, k = self.gains(c, self.region(x1))
        return _mm(K, xw) + k

    def lyapunov(self, x1: KinState, c: ScalarLike) -> Scalar:
        """V1 = x1ᵀ·P1(c)·x1 with x1 wrapped."""
        xw = self.wrap_state(x1)
        return _mm(xw, _mm(self.P1(c), xw))

    def max_abs_gain(self, c_grid: Grid) -> Scalar:
        """max |K_i(c)| over all regions and the given curvatures (a usability measure)."""
        def at(c):
            Ks = jnp.stack([self.gains(c, i)[0] for i in range(self.M)])
            return jnp.max(jnp.abs(Ks))

        return jnp.max(jax.vmap(at)(c_grid))

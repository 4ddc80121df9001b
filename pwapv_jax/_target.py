"""How the Serret–Frenet target moves along the path: the thesis's fixed speed, or a speed
that is part of the design (issue 11, "virtual target").

- `fixed` (the thesis): ṡ = u_des. The path is read in time, c = c(t), and the state holds
  no arc length.
- `soeanto`: ṡ = u·cos θ + k1·s1, the target of Soeanto et al.
- `lmi`: ṡ = u + v with v = K_v,i(c)·x1, K_v,i(c) = Y_v,i(c)·Q(c)⁻¹, designed by the LMIs
  beside the steering.

In the two designed modes the steering law carries the curvature feed-forward
r = c·ṡ + K_i(c)·x1 + k_i(c), so that θ̇ = K_i(c)·x1 + k_i(c) at the kinematic level; the
path is read in arc length, c = c(s) = profile(s/u_des) (the profile's time axis scaled by
the nominal speed, as the Soeanto baseline does), ċ = c′(s)·ṡ, and s is the last state.
"""

from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from pwapv_contract import ArtifactError, TARGET_MODES

from ._controller import _mm, _select, PWAPVController
from ._custom_types import KinState, RegionIndex, RegionMatrices, Scalar, ScalarLike


class Target(eqx.Module):
    """The target's speed law.

    **Fields:**

    - `k1`: () gain [1/s] of `soeanto` (unused otherwise).
    - `Yv0`, `Yv1`: (M, 1, n) — Y_v,i(c) = Yv0[i] + c·Yv1[i] of `lmi` (zeros otherwise).
    - `mode` (static): one of `TARGET_MODES`.
    """

    k1: Scalar
    Yv0: RegionMatrices
    Yv1: RegionMatrices
    mode: str = eqx.field(static=True, default="fixed")

    def __check_init__(self):
        if self.mode not in TARGET_MODES:
            raise ValueError(f"Target.mode: expected one of {TARGET_MODES}, found {self.mode!r}")
        if jnp.shape(self.k1) != ():
            raise ValueError(f"Target.k1: expected a scalar, found shape {jnp.shape(self.k1)}")
        if jnp.ndim(self.Yv0) != 3 or jnp.shape(self.Yv1) != jnp.shape(self.Yv0):
            raise ValueError(f"Target.Yv0, Yv1: expected two arrays of shape (M, 1, n), found "
                             f"{jnp.shape(self.Yv0)} and {jnp.shape(self.Yv1)}")

    @classmethod
    def make(cls, mode: str = "fixed", k1: float = 0.0, Yv0=None, Yv1=None, M: int = 1,
             n: int = 3) -> "Target":
        """A target law; `Yv0`, `Yv1` default to zeros of shape (M, 1, n)."""
        zeros = np.zeros((M, 1, n))
        return cls(k1=jnp.asarray(k1, dtype=float),
                   Yv0=jnp.asarray(zeros if Yv0 is None else Yv0, dtype=float),
                   Yv1=jnp.asarray(zeros if Yv1 is None else Yv1, dtype=float), mode=mode)

    @classmethod
    def from_artifact(cls, artifact: dict[str, Any]) -> "Target":
        """The artifact's `target` object; an artifact without one (format 1) is `fixed`.

        **Raises:** `ArtifactError` naming the field for an unknown mode or missing gains.
        """
        M, n = int(artifact["M"]), int(artifact["n"])
        spec = artifact.get("target") or {"mode": "fixed"}
        mode = spec.get("mode", "fixed")
        if mode not in TARGET_MODES:
            raise ArtifactError(f"artifact key 'target.mode': expected one of "
                                f"{TARGET_MODES}, found {mode!r}")
        if mode == "soeanto":
            k1 = spec.get("k1")
            if not (isinstance(k1, (int, float)) and np.isfinite(k1) and k1 > 0):
                raise ArtifactError(f"artifact key 'target.k1': expected a positive number "
                                    f"for mode 'soeanto', found {k1!r}")
            return cls.make(mode, k1, M=M, n=n)
        if mode == "lmi":
            Yv = artifact["decision"].get("Y_v")
            if Yv is None:
                raise ArtifactError("artifact key 'decision.Y_v' is missing (needed by "
                                    "target mode 'lmi')")
            return cls.make(mode, 0.0, Yv["c0"], Yv["c1"], M=M, n=n)
        return cls.make(mode, M=M, n=n)

    @property
    def designed(self) -> bool:
        """Whether the target's speed is part of the design (s is then a state)."""
        return self.mode != "fixed"

    def v(self, ctl: PWAPVController, x1: KinState, c: ScalarLike, i: RegionIndex) -> Scalar:
        """The target's extra speed v = K_v,i(c)·x1 [m/s] of mode `lmi` (x1 wrapped)."""
        Yv = _select(self.Yv0, i) + c * _select(self.Yv1, i)
        return _mm(_mm(Yv, ctl.P1(c)), ctl.wrap_state(x1))[0]

    def speed(self, ctl: PWAPVController, x1: KinState, u: ScalarLike, c: ScalarLike,
              u_des: ScalarLike) -> Scalar:
        """ṡ [m/s] at error x1, robot speed `u` [m/s], curvature `c` [1/m]."""
        if self.mode == "soeanto":
            return u * jnp.cos(x1[0]) + self.k1 * x1[1]
        if self.mode == "lmi":
            return u + self.v(ctl, x1, c, ctl.region(x1))
        return jnp.asarray(u_des, dtype=jnp.result_type(x1))

    def speed_du(self, x1: KinState) -> Scalar:
        """∂ṡ/∂u: how the target's speed follows the robot's (cos θ, 1 or 0)."""
        if self.mode == "soeanto":
            return jnp.cos(x1[0])
        return jnp.asarray(1.0 if self.mode == "lmi" else 0.0, dtype=jnp.result_type(x1))

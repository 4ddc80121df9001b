"""Perturbations of the simulated robot: plant mismatch, wheel-torque disturbances, lateral
slip and a torque limit (issue 13).

The laws keep the design `Plant` (the artifact's); a `Perturbation` changes only what is
simulated:

- **plant mismatch**: the simulated robot and motors have the parameters
  p_true = p_design·(1 + e_p) for each relative error e_p (mass, inertia, wheel radius,
  half-track, K_b, K_m, R_a, L_a); the laws still compute with p_design;
- **wheel-torque disturbance** (dynamic and actuator levels): d_j(t) = b_j + a_j·sin(2π·f_j·t +
  φ_j) [N·m] added to the torque that drives wheel j (after the torque limit at the dynamic
  level; beside the motor torque at the actuator level), j = R, L;
- **lateral slip** (every level): a velocity v_slip [m/s] added to ẏ1;
- **torque limit** (dynamic level): each commanded wheel torque clipped to ±T_max [N·m].

A sweep holds one `Perturbation` per trajectory (its leaves with a leading batch axis, built by
`draw_perturbations`), vmapped beside the initial conditions (`evaluate(perturbations=...)`);
`ClosedLoop.perturbed` / `SoeantoLoop.perturbed` put one trajectory's values into a loop. A
loop without a perturbation (`perturbation = None`, the default) runs exactly today's code.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._custom_types import Pair, Scalar, ScalarLike
from ._model import Plant


# The plant parameters that a mismatch may change (the `Plant` fields and the sweep keys).
MISMATCH_PARAMS = ("mass", "inertia", "wheel_radius", "half_track", "K_b", "K_m", "R_a", "L_a")
# Which level a parameter first enters: the mechanics at the dynamic level (torques in), the
# motor at the actuator level (voltages in); the kinematics hold none of them.
PARAM_LEVEL = {"mass": "dynamic", "inertia": "dynamic", "wheel_radius": "dynamic",
               "half_track": "dynamic", "K_b": "actuator", "K_m": "actuator",
               "R_a": "actuator", "L_a": "actuator"}
# The per-wheel disturbance fields, (2,) each: [right, left].
TORQUE_FIELDS = ("torque_bias", "torque_amplitude", "torque_frequency", "torque_phase")
# Field order of `as_rows` / the results file's variables.
FIELDS = (*MISMATCH_PARAMS, *TORQUE_FIELDS, "slip", "torque_limit")


class Perturbation(eqx.Module):
    """The perturbation values of one trajectory (scalars, and (2,) per wheel), or of a batch
    (every leaf with a leading axis of size B).

    **Fields:**

    - `mass`, `inertia`, `wheel_radius`, `half_track`, `K_b`, `K_m`, `R_a`, `L_a`: () relative
      errors [1] of the simulated plant's parameters: p_true = p_design·(1 + e), e > −1.
    - `torque_bias` (2,) [N·m], `torque_amplitude` (2,) [N·m], `torque_frequency` (2,) [Hz],
      `torque_phase` (2,) [rad]: the wheel-torque disturbance d(t) = bias + amplitude·
      sin(2π·frequency·t + phase), [right, left].
    - `slip`: () lateral slip velocity [m/s] added to ẏ1.
    - `torque_limit`: () T_max [N·m]; each wheel's commanded torque is clipped to ±T_max at the
      dynamic level (`inf`: no limit).
    """

    mass: Scalar
    inertia: Scalar
    wheel_radius: Scalar
    half_track: Scalar
    K_b: Scalar
    K_m: Scalar
    R_a: Scalar
    L_a: Scalar
    torque_bias: Pair
    torque_amplitude: Pair
    torque_frequency: Pair
    torque_phase: Pair
    slip: Scalar
    torque_limit: Scalar

    def __check_init__(self):
        lead = jnp.shape(self.mass)
        for name in FIELDS:
            want = (*lead, 2) if name in TORQUE_FIELDS else lead
            if jnp.shape(getattr(self, name)) != want:
                raise ValueError(f"Perturbation.{name}: expected shape {want}, found "
                                 f"{jnp.shape(getattr(self, name))}")

    @classmethod
    def make(cls, **values) -> Perturbation:
        """One trajectory's perturbation from keyword values (floats, or pairs for the torque
        fields; a single number means both wheels); every field not given is "none" (0, and
        `inf` for `torque_limit`).

        **Raises:** `ValueError` for an unknown name or a relative error <= −1.
        """
        unknown = sorted(set(values) - set(FIELDS))
        if unknown:
            raise ValueError(f"Perturbation.make: unknown field(s) {unknown}; expected some of "
                             f"{', '.join(FIELDS)}")
        out = {}
        for name in FIELDS:
            v = values.get(name, np.inf if name == "torque_limit" else 0.0)
            a = jnp.asarray(v, dtype=float)
            if name in TORQUE_FIELDS:
                a = jnp.broadcast_to(a, (2,)) * jnp.ones(2)
            if name in MISMATCH_PARAMS and not float(a) > -1:
                raise ValueError(f"Perturbation.make: {name}: expected a relative error > -1 "
                                 f"(the parameter stays positive), found {float(a)}")
            out[name] = a
        return cls(**out)

    @property
    def size(self) -> int | None:
        """The batch size B, or None for one trajectory's values."""
        shape = jnp.shape(self.mass)
        return int(shape[0]) if shape else None

    def __getitem__(self, i) -> Perturbation:
        """Trajectory `i` (or an index array) of a batch."""
        return Perturbation(**{k: getattr(self, k)[i] for k in FIELDS})

    def true_plant(self, design: Plant) -> Plant:
        """The simulated plant: `design` with each parameter scaled by (1 + its error); the
        path speed is the design's (it is a law quantity, u_des)."""
        return Plant(**{k: getattr(design, k) * (1.0 + getattr(self, k))
                        for k in MISMATCH_PARAMS}, speed=design.speed)

    def torque_disturbance(self, t: ScalarLike) -> Pair:
        """d(t) [N·m], (2,): bias + amplitude·sin(2π·frequency·t + phase) per wheel."""
        return self.torque_bias + self.torque_amplitude * jnp.sin(
            2 * jnp.pi * self.torque_frequency * t + self.torque_phase)

    def limit(self, T: Pair) -> Pair:
        """The commanded torques `T` [N·m] clipped to ±`torque_limit`."""
        return jnp.clip(T, -self.torque_limit, self.torque_limit)

    def as_rows(self) -> dict[str, np.ndarray]:
        """The values as numpy arrays keyed by field (the torque fields split into `_R` and
        `_L`), for the results file."""
        out = {}
        for name in FIELDS:
            a = np.asarray(getattr(self, name))
            if name in TORQUE_FIELDS:
                out[f"{name}_R"], out[f"{name}_L"] = a[..., 0], a[..., 1]
            else:
                out[name] = a
        return out


def draw_perturbations(n: int, seed: int, mismatch: dict[str, float], distribution: str,
                       **fixed) -> Perturbation:
    """A batch of `n` trajectories' perturbations.

    **Arguments:**

    - `n`: the number of trajectories; `seed`: seeds the draws (`numpy.random.default_rng`).
    - `mismatch`: {parameter: value} for some of `MISMATCH_PARAMS`; with `distribution`
      "fixed" the value is every trajectory's relative error, with "uniform" it is the
      half-width w of the uniform distribution U[−w, w] from which each trajectory's error is
      drawn independently (parameters in `MISMATCH_PARAMS` order, then trajectories).
    - `fixed`: the other `Perturbation` fields, the same for every trajectory.

    **Returns:** a `Perturbation` with leaves of leading size `n`.

    **Raises:** `ValueError` for an unknown distribution or field.
    """
    if distribution not in ("fixed", "uniform"):
        raise ValueError(f"draw_perturbations: distribution: expected 'fixed' or 'uniform', "
                         f"found {distribution!r}")
    one = Perturbation.make(**fixed)
    rng = np.random.default_rng(int(seed))
    values = {}
    for name in MISMATCH_PARAMS:
        w = float(mismatch.get(name, 0.0))
        if distribution == "uniform" and name in mismatch:
            if not 0 <= w < 1:
                raise ValueError(f"draw_perturbations: {name}: expected a half-width in "
                                 f"[0, 1), found {w}")
            values[name] = rng.uniform(-w, w, size=n)
        else:
            values[name] = np.full(n, w)
    for name in (*TORQUE_FIELDS, "slip", "torque_limit"):
        a = np.asarray(getattr(one, name))
        values[name] = np.broadcast_to(a, (n, *a.shape)).copy()
    return Perturbation(**{k: jnp.asarray(v, dtype=float) for k, v in values.items()})

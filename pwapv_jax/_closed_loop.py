"""Closed loops at the three levels of the thesis: kinematic, dynamic (5.17), actuator (5.31).

State layouts:

- `kinematic`: [θ, s1, y1], input r = r_des (5.5);
- `dynamic`: [u, r, θ, s1, y1], inputs the torques [T_R, T_L] of (5.17);
- `actuator`: [T_R, T_L, u, r, θ, s1, y1], inputs the voltages [V_R, V_L] of (5.31).

The backstepping layers need ṙ_des and Ṫ_des. In `thesis` mode they are (5.20) and
(5.35)–(5.37) as printed (in the bracket placement of (6.29)): K_i(c) is held constant, so the
ċ·dK_i/dc and ċ·dk_i/dc terms are dropped. In `exact` mode they are the true time
derivatives along the closed loop, by `jax.jvp` of the stabilising functions, with ċ from the
profile (c̈ = 0 between knots because the profile is piecewise linear).
"""

import equinox as eqx
import jax
import jax.numpy as jnp

import pwapv_contract as contract

from ._controller import _mm, PWAPVController
from ._custom_types import Flag, Input, KinState, Pair, RegionIndex, Scalar, ScalarLike, State
from ._model import (
    body_accelerations,
    kinematics,
    motor_torque_rates,
    Plant,
    torques_for,
    voltage_for,
    wheel_rates,
)
from ._paths import CurvatureProfile


# The state and input names of each level (the level names are `pwapv_contract.LEVELS`).
LEVELS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = dict(zip(contract.LEVELS, (
    (("theta", "s1", "y1"), ("r_des",)),
    (("u", "r", "theta", "s1", "y1"), ("T_R", "T_L")),
    (("T_R", "T_L", "u", "r", "theta", "s1", "y1"), ("V_R", "V_L")),
), strict=True))
DERIVATIVES = contract.DERIVATIVES


class ClosedLoop(eqx.Module):
    """The robot under the PWAPV law at one level, with its backstepping layers.

    **Fields:**

    - `controller`: the `PWAPVController` (stabilising function r_des).
    - `plant`: the `Plant` (robot, motors, path speed ṡ = u_des).
    - `k_vel`: (2,) gains [1/s] of the velocity errors ξ_u, ξ_r in (5.17); the thesis uses
      α/2 for both.
    - `k_torque`: (2,) gains [1/s] of the torque errors ξ_TR, ξ_TL in (5.31); thesis α/2.
    - `v_max`: () voltage limit [V], applied only when `saturate` is true.
    - `level` (static): "kinematic", "dynamic" or "actuator".
    - `derivatives` (static): "thesis" or "exact".
    - `saturate` (static): clip the voltages to ±`v_max` before they reach the motors.
    """

    controller: PWAPVController
    plant: Plant
    k_vel: Pair
    k_torque: Pair
    v_max: Scalar
    level: str = eqx.field(static=True, default="kinematic")
    derivatives: str = eqx.field(static=True, default="thesis")
    saturate: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.level not in LEVELS:
            raise ValueError(f"ClosedLoop.level: expected one of {tuple(LEVELS)}, found "
                             f"{self.level!r}")
        if self.derivatives not in DERIVATIVES:
            raise ValueError(f"ClosedLoop.derivatives: expected one of {DERIVATIVES}, found "
                             f"{self.derivatives!r}")
        if (self.controller.n, self.controller.m) != (3, 1):
            raise ValueError(f"ClosedLoop: expected a controller with n = 3 states and m = 1 "
                             f"input (θ, s1, y1 → r), found n = {self.controller.n}, "
                             f"m = {self.controller.m}")
        for name in ("k_vel", "k_torque"):
            if jnp.shape(getattr(self, name)) != (2,):
                raise ValueError(f"ClosedLoop.{name}: expected shape (2,), found "
                                 f"{jnp.shape(getattr(self, name))}")
        if jnp.shape(self.v_max) != ():
            raise ValueError(f"ClosedLoop.v_max: expected a scalar, found shape "
                             f"{jnp.shape(self.v_max)}")

    @classmethod
    def build(cls, controller: PWAPVController, plant: Plant, level: str = "kinematic",
              derivatives: str = "thesis", k_vel=None, k_torque=None,
              v_max: float | None = None) -> "ClosedLoop":
        """Convenience constructor; gains default to the thesis's α/2.

        **Arguments:**

        - `controller`, `plant`: as the fields.
        - `level`, `derivatives`: as the fields.
        - `k_vel`, `k_torque`: scalar or (2,) gains [1/s], or None for α/2.
        - `v_max`: voltage limit [V]; None (default) means no saturation.
        """
        half_alpha = controller.alpha / 2

        def gain(g):
            g = half_alpha if g is None else jnp.asarray(g, dtype=float)
            return jnp.broadcast_to(g, (2,)) * jnp.ones(2)

        return cls(
            controller=controller, plant=plant, k_vel=gain(k_vel), k_torque=gain(k_torque),
            v_max=jnp.asarray(jnp.inf if v_max is None else float(v_max)),
            level=level, derivatives=derivatives, saturate=v_max is not None,
        )

    # ---- layout -----------------------------------------------------------------------
    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the state components at this level."""
        return LEVELS[self.level][0]

    @property
    def input_names(self) -> tuple[str, ...]:
        """Names of the inputs at this level (r_des, torques or voltages)."""
        return LEVELS[self.level][1]

    @property
    def n_state(self) -> int:
        """Size of the state at this level (3, 5 or 7)."""
        return len(self.state_names)

    # ---- layer 1: steering ------------------------------------------------------------
    def r_des(self, x1: KinState, c: ScalarLike) -> Scalar:
        """The stabilising function r_des(x1, c) [rad/s], (5.5)."""
        return self.controller(x1, c)[0]

    def r_des_dot(self, x1: KinState, x1_dot: KinState, c: ScalarLike,
                  c_dot: ScalarLike) -> Scalar:
        """ṙ_des along the loop: (5.20) in `thesis` mode, the exact derivative in `exact`."""
        if self.derivatives == "thesis":
            K, _ = self.controller.gains(c, self.controller.region(x1))
            return _mm(K, x1_dot)[0]
        c = jnp.asarray(c, dtype=x1.dtype)
        _, rd_dot = jax.jvp(self.r_des, (x1, c), (x1_dot, jnp.asarray(c_dot, dtype=x1.dtype)))
        return rd_dot

    def _grad_V1(self, x1: KinState, c: ScalarLike) -> KinState:
        """(∂V1/∂x1)ᵀ = 2·P1(c)·x1 (x1 wrapped)."""
        xw = self.controller.wrap_state(x1)
        return 2.0 * _mm(self.controller.P1(c), xw)

    # ---- layer 2: torques -------------------------------------------------------------
    def torque_law(self, x2: State, c: ScalarLike, c_dot: ScalarLike) -> Pair:
        """Desired torques [T_R, T_L] [N·m] of (5.17) at x2 = [u, r, θ, s1, y1]."""
        u, r, x1 = x2[0], x2[1], x2[2:]
        s_dot = self.plant.speed
        x1_dot = kinematics(x1, u, r, c, s_dot)
        rd = self.r_des(x1, c)
        rd_dot = self.r_des_dot(x1, x1_dot, c, c_dot)
        grad = self._grad_V1(x1, c)
        theta = x1[0]
        g_u = jnp.stack([0.0 * theta, jnp.cos(theta), jnp.sin(theta)])
        a_u = -self.k_vel[0] * (u - self.plant.speed) - _mm(grad, g_u)  # u̇_des = 0
        a_r = rd_dot - self.k_vel[1] * (r - rd) - grad[0]  # g_r = [1, 0, 0]
        return torques_for(self.plant, jnp.stack([a_u, a_r]))

    def _torque_law_dot_thesis(self, x2: State, x2_dot: State, c: ScalarLike,
                               c_dot: ScalarLike) -> Pair:
        """Ṫ_des by (5.35)–(5.37) in the form of (6.29), K_i held constant."""
        u, x1 = x2[0], x2[2:]
        u_dot, r_dot, x1_dot = x2_dot[0], x2_dot[1], x2_dot[2:]
        s_dot = self.plant.speed
        theta, s1, y1 = x1[0], x1[1], x1[2]
        th_d, s1_d, y1_d = x1_dot[0], x1_dot[1], x1_dot[2]
        ctl = self.controller
        K, _ = ctl.gains(c, ctl.region(x1))
        K = K[0]
        # ẍ1: d/dt of (5.14) along the loop, with u̇, ṙ from the actual torques.
        x1_ddot = jnp.stack([
            r_dot - c_dot * s_dot,
            u_dot * jnp.cos(theta) - u * jnp.sin(theta) * th_d + c_dot * s_dot * y1
            + c * s_dot * y1_d,
            u_dot * jnp.sin(theta) + u * jnp.cos(theta) * th_d - c_dot * s_dot * s1
            - c * s_dot * s1_d,
        ])
        rd_ddot = _mm(K, x1_ddot)
        xi_u_dot = u_dot  # u̇_des = 0
        xi_r_dot = r_dot - _mm(K, x1_dot)  # ṙ_des of (5.20)
        xw = ctl.wrap_state(x1)
        P = ctl.P1(c)
        grad = 2.0 * _mm(P, xw)
        # (5.36); dP1/dc·xw = −P1·Q1·(P1·xw) by matrix-vector products
        grad_dot = -c_dot * _mm(P, _mm(ctl.Q1, grad)) + 2.0 * _mm(P, x1_dot)
        g_u = jnp.stack([0.0 * theta, jnp.cos(theta), jnp.sin(theta)])
        g_u_dot = jnp.stack([0.0 * theta, -th_d * jnp.sin(theta), th_d * jnp.cos(theta)])
        d_u = -self.k_vel[0] * xi_u_dot - _mm(grad_dot, g_u) - _mm(grad, g_u_dot)  # ü_des = 0
        d_r = rd_ddot - self.k_vel[1] * xi_r_dot - grad_dot[0]  # d/dt g_r = 0
        return torques_for(self.plant, jnp.stack([d_u, d_r]))

    def torque_law_and_dot(self, x2: State, x2_dot: State, c: ScalarLike,
                           c_dot: ScalarLike) -> tuple[Pair, Pair]:
        """T_des and its time derivative Ṫ_des along the loop (thesis or exact)."""
        if self.derivatives == "thesis":
            return (self.torque_law(x2, c, c_dot),
                    self._torque_law_dot_thesis(x2, x2_dot, c, c_dot))
        dtype = x2.dtype
        c = jnp.asarray(c, dtype=dtype)
        c_dot = jnp.asarray(c_dot, dtype=dtype)
        # c̈ = 0 on a piecewise-linear profile, so ċ is held while differentiating.
        return jax.jvp(lambda x, cc: self.torque_law(x, cc, c_dot), (x2, c), (x2_dot, c_dot))

    # ---- layer 3: voltages ------------------------------------------------------------
    def voltage_law(self, x3: State, c: ScalarLike, c_dot: ScalarLike) -> Pair:
        """Voltages [V_R, V_L] [V] of (5.31) at x3 = [T_R, T_L, u, r, θ, s1, y1], unclipped."""
        T, x2 = x3[:2], x3[2:]
        u, r, x1 = x2[0], x2[1], x2[2:]
        x1_dot = kinematics(x1, u, r, c, self.plant.speed)
        x2_dot = jnp.concatenate([body_accelerations(self.plant, T), x1_dot])
        T_des, T_des_dot = self.torque_law_and_dot(x2, x2_dot, c, c_dot)
        # (∂V2/∂x2)ᵀ·g_T with ∂V2/∂x2 = 2·P2·(x2 − x2_des) as printed in (5.31)–(5.32).
        xi_u = u - self.plant.speed
        xi_r = r - self.r_des(x1, c)
        p = self.plant
        a = xi_u / (p.mass * p.wheel_radius)
        b = xi_r * p.half_track / (p.inertia * p.wheel_radius)
        coupling = jnp.stack([a + b, a - b])
        T_dot_cmd = T_des_dot - self.k_torque * (T - T_des) - coupling
        return voltage_for(p, T, T_dot_cmd, wheel_rates(p, u, r))

    def applied_voltage(self, V: Pair) -> tuple[Pair, Flag]:
        """The voltage the motors see (clipped if `saturate`) and whether a clip is active."""
        if not self.saturate:
            return V, jnp.asarray(False)
        Vc = jnp.clip(V, -self.v_max, self.v_max)
        return Vc, jnp.any(jnp.abs(V) > self.v_max)

    # ---- the loop ---------------------------------------------------------------------
    def vector_field(self, t: ScalarLike, x: State, profile: CurvatureProfile) -> State:
        """dx/dt of the closed loop at time `t` [s], state `x` (level layout), on `profile`."""
        return self.field(x, profile(t), profile.rate(t))

    def field(self, x: State, c: ScalarLike, c_dot: ScalarLike) -> State:
        """dx/dt at state `x` (level layout) on a path of curvature `c` [1/m] changing at
        `c_dot` [1/(m·s)].

        The loop depends on time only through c(t) and ċ(t), so a batch that shares profiles
        can evaluate them once per profile (`pwapv_jax._evaluate`).
        """
        p = self.plant
        if self.level == "kinematic":
            return kinematics(x, p.speed, self.r_des(x, c), c, p.speed)
        if self.level == "dynamic":
            T = self.torque_law(x, c, c_dot)
            x1_dot = kinematics(x[2:], x[0], x[1], c, p.speed)
            return jnp.concatenate([body_accelerations(p, T), x1_dot])
        T, u, r = x[:2], x[2], x[3]
        V, _ = self.applied_voltage(self.voltage_law(x, c, c_dot))
        T_dot = motor_torque_rates(p, T, V, wheel_rates(p, u, r))
        x1_dot = kinematics(x[4:], u, r, c, p.speed)
        return jnp.concatenate([T_dot, body_accelerations(p, T), x1_dot])

    def kinematic_state(self, x: State) -> KinState:
        """[θ, s1, y1] out of a state of this level."""
        return x[self.n_state - 3:]

    def outputs(self, t: ScalarLike, x: State, profile: CurvatureProfile
                ) -> tuple[Input, Scalar, RegionIndex, Flag]:
        """(inputs at this level, r_des, region index, voltage-clip flag) at one instant."""
        return self.outputs_at(x, profile(t), profile.rate(t))

    def outputs_at(self, x: State, c: ScalarLike, c_dot: ScalarLike
                   ) -> tuple[Input, Scalar, RegionIndex, Flag]:
        """`outputs` at curvature `c` [1/m] and rate `c_dot` [1/(m·s)] instead of a time."""
        x1 = self.kinematic_state(x)
        rd = self.r_des(x1, c)
        region = self.controller.region(x1)
        if self.level == "kinematic":
            return rd[None], rd, region, jnp.asarray(False)
        if self.level == "dynamic":
            return self.torque_law(x, c, c_dot), rd, region, jnp.asarray(False)
        V, clipped = self.applied_voltage(self.voltage_law(x, c, c_dot))
        return V, rd, region, clipped

    def initial_state(self, x0: State, profile: CurvatureProfile, t0: ScalarLike = 0.0
                      ) -> State:
        """The full initial state from `x0`.

        If `x0` holds only [θ, s1, y1], the dynamic states start at their desired values
        (u = u_des, r = r_des) and the torques at T_des; a full-size `x0` is returned as is.

        **Raises:** `ValueError` if `x0` has neither 3 nor `n_state` entries.
        """
        x0 = jnp.asarray(x0, dtype=float)
        if x0.shape == (self.n_state,):
            return x0
        if x0.shape != (3,):
            raise ValueError(f"initial state for level '{self.level}': expected 3 values "
                             f"(theta,s1,y1) or {self.n_state} values "
                             f"({','.join(self.state_names)}), found {x0.size}")
        if self.level == "kinematic":
            return x0
        c, c_dot = profile(t0), profile.rate(t0)
        x2 = jnp.concatenate([jnp.stack([self.plant.speed, self.r_des(x0, c)]), x0])
        if self.level == "dynamic":
            return x2
        return jnp.concatenate([self.torque_law(x2, c, c_dot), x2])

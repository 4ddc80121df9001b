"""The baseline of section 6.5: Soeanto, Lapierre and Pascoal's path-following law.

Kinematic law (virtual target moving at ṡ = u·cos θ + k1·s1):

- approach angle δ(y1) = −θ_a·tanh(k_δ·y1);
- θ̇_des = δ̇ − γ·y1·u·(sin θ − sin δ)/(θ − δ) − k2·(θ − δ), the ratio → cos δ at θ = δ;
- r_des = c(s)·ṡ + θ̇_des.

With V = ½(s1² + y1²) + (θ − δ)²/(2γ) this gives V̇ = −k1·s1² + u·y1·sin δ − (k2/γ)(θ − δ)²
≤ 0 for u > 0. On top of it, a torque-level backstepping law (as the thesis compares at
the torque level): with ξ_u = u − u_des, ξ_r = r − r_des,

- u̇_cmd = −k_u·ξ_u;
- ṙ_cmd = ṙ_des − k_r·ξ_r − (θ − δ)/γ (the last term cancels the cross term of V̇);

and the torques that produce (u̇_cmd, ṙ_cmd) through (2.13). ṙ_des is exact (`jax.jvp`).

Because the virtual target's speed is a control, the path is parameterised by arc length:
c(s) = profile(s/ṡ_nominal), and s is a state. States: [u, r, θ, s1, y1, s] at the
`dynamic` level (inputs: torques), [T_R, T_L, u, r, θ, s1, y1, s] at the `actuator` level,
whose voltages come from the same motor layer as the PWAPV loops ((5.31),
`backstep_voltages`, or the current loop of `ClosedLoop.motor_law`) with Ṫ_des exact
(`jax.jvp`), so that both laws' voltages compare.

`SoeantoLoop` has the interface that `evaluate`, `sweep` and the integrators use
(`field`, `curvature_at`, `outputs_at`, `initial_state`, ...), so the baseline runs on the
same pairs as any PWAPV controller.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from pwapv_contract import LEVELS

from ._closed_loop import check_motor_options, held_motor_command, motor_command, motor_states
from ._custom_types import Flag, Input, KinState, Pair, RegionIndex, Scalar, ScalarLike, State
from ._model import (
    actuator,
    body_accelerations,
    check_actuator_options,
    current_loop_gains,
    motor_torque_rates,
    Plant,
    torques_for,
    wheel_rates,
)
from ._paths import CurvatureProfile
from ._perturb import Perturbation, perturbed_field
from ._target import Target


class SoeantoLoop(eqx.Module):
    """Soeanto et al.'s law with torque-level backstepping on the thesis's robot, and
    optionally the voltage layer on top.

    **Fields** (arrays): `k1` [1/s] target-speed gain, `k2` [1/s] heading gain, `gamma`
    [1/m²] cross-term weight, `k_delta` [1/m] and `theta_a` [rad] approach angle,
    `k_u`, `k_r` [1/s] velocity-error gains, `k_torque` (2,) [1/s] torque-error gains of the
    actuator level; `plant` (its `speed` is u_des and the nominal speed that maps the
    profile's time to arc length); `level` (static): "dynamic" or "actuator"; `v_max` ()
    [V] voltage clip and `dead_zone` () [V] dead-zone width of the actuator level, the same
    actuator model as `ClosedLoop` (`_model.actuator`), applied when `saturate` (static);
    `perturbation`: a `Perturbation` of the simulated robot or None (as `ClosedLoop`'s: the
    law keeps `plant`, the dynamics use `true_plant`); `motor_law` (static) and
    `current_gains` (2,) [k_p Ω, k_i Ω/s]: the actuator level's motor layer, as
    `ClosedLoop`'s ("thesis": (5.31); "current-loop": a PI current loop, whose integrals
    ie_R, ie_L [A·s] end the state).
    """

    plant: Plant
    k1: Scalar
    k2: Scalar
    gamma: Scalar
    k_delta: Scalar
    theta_a: Scalar
    k_u: Scalar
    k_r: Scalar
    k_torque: Pair
    level: str = eqx.field(static=True, default="dynamic")
    v_max: Scalar = eqx.field(default_factory=lambda: jnp.asarray(jnp.inf))
    dead_zone: Scalar = eqx.field(default_factory=lambda: jnp.asarray(0.0))
    saturate: bool = eqx.field(static=True, default=False)
    perturbation: Perturbation | None = None
    motor_law: str = eqx.field(static=True, default="thesis")
    current_gains: Pair = eqx.field(default_factory=lambda: jnp.array([0.1, 1000.0]))
    derivatives = "exact"

    def __check_init__(self):
        if self.level not in LEVELS:
            raise ValueError(f"SoeantoLoop.level: expected one of {LEVELS}, found "
                             f"{self.level!r}")
        check_motor_options("SoeantoLoop", self.level, self.motor_law, None)
        for name in ("v_max", "dead_zone"):
            if jnp.shape(getattr(self, name)) != ():
                raise ValueError(f"SoeantoLoop.{name}: expected a scalar, found shape "
                                 f"{jnp.shape(getattr(self, name))}")

    @classmethod
    def build(cls, plant: Plant, k1=1.0, k2=1.0, gamma=1.0, k_delta=1.0,
              theta_a=jnp.pi / 4, k_u=1.0, k_r=1.0, k_torque=1.0,
              level: str = "dynamic", v_max: float | None = None,
              dead_zone: float | None = None, motor_law: str = "thesis",
              current_gains=None) -> "SoeantoLoop":
        """The typical gains k1 = k2 = γ = k_δ = 1, θ_a = π/4; k_u = k_r = k_T = 1 1/s.

        `v_max` [V] (None: no clip) and `dead_zone` [V] (None or 0: none) act on the
        voltages, `motor_law` and `current_gains` choose the motor layer, as in
        `ClosedLoop.build`. **Raises:** `ValueError` if `v_max` is not positive,
        `dead_zone` is negative, or either is given below the actuator level; for a bad
        `motor_law` or `current_gains`.
        """
        check_actuator_options("SoeantoLoop.build", level, v_max, dead_zone)
        check_motor_options("SoeantoLoop.build", level, motor_law, current_gains)
        f = lambda v: jnp.asarray(v, dtype=float)
        return cls(plant, f(k1), f(k2), f(gamma), f(k_delta), f(theta_a), f(k_u), f(k_r),
                   jnp.broadcast_to(f(k_torque), (2,)) * jnp.ones(2), level=level,
                   v_max=f(jnp.inf if v_max is None else v_max),
                   dead_zone=f(0.0 if dead_zone is None else dead_zone),
                   saturate=v_max is not None or bool(dead_zone), motor_law=motor_law,
                   current_gains=(current_loop_gains(plant) if current_gains is None
                                  else f(current_gains)))

    def perturbed(self, perturbation: Perturbation | None) -> "SoeantoLoop":
        """This loop simulating a robot perturbed by `perturbation` (None: the design one)."""
        return dataclasses.replace(self, perturbation=perturbation)

    def at_time(self, t: ScalarLike) -> "SoeantoLoop":
        """This loop with the speed profile's u_des, u̇_des set at time `t` [s] (as
        `ClosedLoop.at_time`)."""
        if self.perturbation is None or not self.perturbation.varying_speed:
            return self
        return self.perturbed(self.perturbation.at_time(t))

    def _speed(self) -> tuple[Scalar, Scalar, bool]:
        """(u_des [m/s], u̇_des [m/s²], whether it varies), as `ClosedLoop._speed`."""
        if self.perturbation is None:
            return self.plant.speed, 0.0, False
        return self.perturbation.speed(self.plant.speed)

    @property
    def true_plant(self) -> Plant:
        """The simulated robot (`plant` with the perturbation's parameter errors)."""
        return self.plant if self.perturbation is None else \
            self.perturbation.true_plant(self.plant)

    def _perturbed_field(self, x: State, c, dc_ds, t) -> tuple[State, Pair]:
        """`field_and_voltage` of the perturbed robot: the law on `plant` at the measured
        state (or the held command), the dynamics on `true_plant`, the torque limit and
        disturbance (dynamic, actuator), the slip on ẏ1 (`_perturb.perturbed_field`)."""
        if t is None:
            raise ValueError("SoeantoLoop.field: a loop with a perturbation needs the time t "
                             "(the torque disturbance depends on it)")
        return perturbed_field(self, x, c, dc_ds, t)

    def _command(self, xm: State, c: ScalarLike, dc_ds: ScalarLike) -> tuple[Input, Scalar]:
        """(the level's law output at the measured state `xm`; the target's speed ṡ)."""
        x1 = self.kinematic_state(xm)
        if self.level == "kinematic":
            u = self._speed()[0]
            return self.r_des(x1, u, c)[None], self.target_speed(x1, u)
        s_dot = self.target_speed(x1, xm[self._core - 6])
        if self.level == "dynamic":
            return self.torque_law(xm, c, dc_ds), s_dot
        return self.motor_command(xm, c, dc_ds), s_dot

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the state components at this level."""
        if self.level == "kinematic":
            return ("theta", "s1", "y1", "s")
        base = ("u", "r", "theta", "s1", "y1", "s")
        if self.level != "actuator":
            return base
        return ("T_R", "T_L") + base + (("ie_R", "ie_L") if motor_states(self) else ())

    @property
    def input_names(self) -> tuple[str, ...]:
        """The level's inputs: r_des, torques, or voltages at the actuator level."""
        return {"kinematic": ("r_des",), "dynamic": ("T_R", "T_L")}.get(self.level,
                                                                       ("V_R", "V_L"))

    @property
    def n_state(self) -> int:
        """Size of the state (6, or 8 at the actuator level, 10 with the current loop)."""
        return len(self.state_names)

    @property
    def n_motor(self) -> int:
        """How many motor-layer states end the state (2 for the current loop, else 0)."""
        return motor_states(self)

    @property
    def n_estimate(self) -> int:
        """How many disturbance estimates the state holds (none in the baseline)."""
        return 0

    @property
    def n_integral(self) -> int:
        """How many integral states the state holds (none: the baseline has no integral
        action)."""
        return 0

    @property
    def _core(self) -> int:
        # the end of the state without the motor layer's (s is the last before it)
        return self.n_state - self.n_motor

    @property
    def target(self) -> Target:
        """The target's speed law ṡ = u·cos θ + k1·s1 (for code written for `ClosedLoop`)."""
        return Target.make("soeanto", self.k1)

    def kinematic_state(self, x: State) -> KinState:
        """[θ, s1, y1] out of the state."""
        k = self._core - 4
        return x[k:k + 3]

    def curvature(self, s: ScalarLike, profile: CurvatureProfile) -> tuple[Scalar, Scalar]:
        """c(s) [1/m] and dc/ds [1/m²] at arc length `s` [m]."""
        tau = s / self.plant.speed
        return profile(tau), profile.rate(tau) / self.plant.speed

    def curvature_at(self, t: ScalarLike, x: State, profile: CurvatureProfile
                     ) -> tuple[Scalar, Scalar]:
        """(c(s), c′(s)) with s from the state (as `ClosedLoop.curvature_at`)."""
        return self.curvature(x[self._core - 1], profile)

    def delta(self, y1: ScalarLike) -> Scalar:
        """Approach angle δ(y1) [rad]."""
        return -self.theta_a * jnp.tanh(self.k_delta * y1)

    def target_speed(self, x1: KinState, u: ScalarLike) -> Scalar:
        """ṡ = u·cos θ + k1·s1 [m/s]."""
        return u * jnp.cos(x1[0]) + self.k1 * x1[1]

    def kinematics(self, x1: KinState, u, r, c) -> KinState:
        """(2.12) with the target's speed ṡ = u·cos θ + k1·s1."""
        theta, s1, y1 = x1[0], x1[1], x1[2]
        sd = self.target_speed(x1, u)
        return jnp.stack([r - c * sd, u * jnp.cos(theta) + c * sd * y1 - sd,
                          u * jnp.sin(theta) - c * sd * s1])

    def r_des(self, x1: KinState, u: ScalarLike, c: ScalarLike) -> Scalar:
        """The kinematic law r_des [rad/s] at x1 = [θ, s1, y1], speed u, curvature c."""
        theta, s1, y1 = x1[0], x1[1], x1[2]
        sd = self.target_speed(x1, u)
        y1_dot = u * jnp.sin(theta) - c * sd * s1
        d = self.delta(y1)
        d_dot = -self.theta_a * self.k_delta / jnp.cosh(self.k_delta * y1) ** 2 * y1_dot
        # (sin θ − sin δ)/(θ − δ) = cos((θ+δ)/2)·sinc((θ−δ)/2): smooth, → cos δ at θ = δ.
        ratio = jnp.cos((theta + d) / 2) * jnp.sinc((theta - d) / (2 * jnp.pi))
        theta_dot = d_dot - self.gamma * y1 * u * ratio - self.k2 * (theta - d)
        return c * sd + theta_dot

    def torque_law(self, x2: State, c: ScalarLike, dc_ds: ScalarLike) -> Pair:
        """The torque-level law [T_R, T_L] in N·m at x2 = [u, r, θ, s1, y1, s] on curvature
        `c` [1/m] changing at `dc_ds` [1/m²] along the path."""
        u, r, x1 = x2[0], x2[1], x2[2:5]
        sd = self.target_speed(x1, u)
        x1_dot = self.kinematics(x1, u, r, c)
        u_des, u_des_dot, varying = self._speed()
        a_u = -self.k_u * (u - u_des)
        if varying:  # the speed profile's feed-forward
            a_u = a_u + u_des_dot
        rd, rd_dot = jax.jvp(self.r_des, (x1, u, c), (x1_dot, a_u, dc_ds * sd))
        theta_err = x1[0] - self.delta(x1[2])
        a_r = rd_dot - self.k_r * (r - rd) - theta_err / self.gamma
        return torques_for(self.plant, jnp.stack([a_u, a_r]))

    def _x2_dot(self, T: Pair, x2: State, c: ScalarLike) -> State:
        u, r, x1 = x2[0], x2[1], x2[2:5]
        return jnp.concatenate([body_accelerations(self.plant, T),
                                self.kinematics(x1, u, r, c), self.target_speed(x1, u)[None]])

    def voltage_law(self, x3: State, c: ScalarLike, dc_ds: ScalarLike) -> Pair:
        """Voltages [V_R, V_L] in V of the motor layer ((5.31) by default) over the torque
        law, Ṫ_des exact."""
        return self.motor_command(x3, c, dc_ds)[:2]

    def motor_command(self, x3: State, c: ScalarLike, dc_ds: ScalarLike) -> Input:
        """The motor layer's command at x3: the voltages, and for the current loop the
        rates of its integrals (`_closed_loop.motor_command`)."""
        T, x2 = x3[:2], x3[2:self._core]
        u, r, x1 = x2[0], x2[1], x2[2:5]
        x2_dot = self._x2_dot(T, x2, c)
        # dc/ds is piecewise constant along the path: held, with ċ = c′(s)·ṡ
        if self._speed()[2]:  # u_des moves at u̇_des (ü_des = 0: piecewise linear)
            sp = self.perturbation.speed_now.astype(x2.dtype)
            with_sp = lambda q: self.perturbed(dataclasses.replace(  # noqa: E731
                self.perturbation, speed_now=q))
            T_des, T_des_dot = jax.jvp(
                lambda x, cc, q: with_sp(q).torque_law(x, cc, dc_ds), (x2, c, sp),
                (x2_dot, dc_ds * x2_dot[-1], jnp.stack([sp[1], 0.0 * sp[1]])))
        else:
            T_des, T_des_dot = jax.jvp(lambda x, cc: self.torque_law(x, cc, dc_ds), (x2, c),
                                       (x2_dot, dc_ds * x2_dot[-1]))
        return motor_command(self, x3, T_des, T_des_dot, u - self._speed()[0],
                             r - self.r_des(x1, u, c))

    def applied_voltage(self, V: Pair) -> tuple[Pair, Flag]:
        """The voltage the motors see (dead-zone, then clip, if `saturate`) and whether a
        clip is active: the same actuator and flag as `ClosedLoop.applied_voltage`."""
        if not self.saturate:
            return V, jnp.asarray(False)
        return actuator(V, self.v_max, self.dead_zone)[0], jnp.any(
            jnp.abs(V) - self.dead_zone > self.v_max)

    def field(self, x: State, c: ScalarLike, dc_ds: ScalarLike,
              t: ScalarLike | None = None) -> State:
        """dx/dt given c(s) and c′(s) at the state's s (`curvature_at`); the time `t` [s] is
        read only with a `perturbation` (which needs it)."""
        return self.field_and_voltage(x, c, dc_ds, t)[0]

    def field_and_voltage(self, x: State, c: ScalarLike, dc_ds: ScalarLike,
                          t: ScalarLike | None = None) -> tuple[State, Pair]:
        """`field` and the commanded (unclipped) voltages [V] (zeros below the actuator
        level): what the exp-motor integrator (`_integrate`) needs, as for `ClosedLoop`."""
        if self.perturbation is not None:
            return self._perturbed_field(x, c, dc_ds, t)
        none = jnp.zeros(2, x.dtype)
        if self.level == "kinematic":
            x1, u = x[:3], self.plant.speed
            return jnp.concatenate([self.kinematics(x1, u, self.r_des(x1, u, c), c),
                                    self.target_speed(x1, u)[None]]), none
        if self.level == "dynamic":
            return self._x2_dot(self.torque_law(x, c, dc_ds), x, c), none
        T, x2 = x[:2], x[2:self._core]
        command = self.motor_command(x, c, dc_ds)
        V_cmd = command[:2]
        V, _ = self.applied_voltage(V_cmd)
        T_dot = motor_torque_rates(self.plant, T, V, wheel_rates(self.plant, x2[0], x2[1]))
        return jnp.concatenate([T_dot, self._x2_dot(T, x2, c), command[2:]]), V_cmd

    def vector_field(self, t: ScalarLike, x: State, profile: CurvatureProfile) -> State:
        """dx/dt (the law is time-invariant; the path is read at the state's s)."""
        return self.field(x, *self.curvature_at(t, x, profile), t=t)

    def outputs_at(self, x: State, c: ScalarLike, dc_ds: ScalarLike
                   ) -> tuple[Input, Scalar, RegionIndex, Flag]:
        """(the level's inputs (applied voltages at the actuator level), r_des, region = −1,
        voltage-clip flag) at one state."""
        pert = self.perturbation
        x_true = x
        if pert is not None and pert.sampled:
            x = pert.measure(x)  # what the law reads; under a hold the command is held
        held = (held_motor_command(self, x_true, pert.command()[0])
                if pert is not None and pert.digital else None)
        if self.level == "kinematic":
            rd = self.r_des(x[:3], self._speed()[0], c)
            return (rd[None] if held is None else held), rd, jnp.asarray(-1), \
                jnp.asarray(False)
        x2 = x[2:self._core] if self.level == "actuator" else x
        rd = self.r_des(x2[2:5], x2[0], c)
        if self.level == "actuator":
            V, clipped = self.applied_voltage(self.voltage_law(x, c, dc_ds) if held is None
                                              else held[:2])
            return V, rd, jnp.asarray(-1), clipped
        T = self.torque_law(x, c, dc_ds) if held is None else held
        if self.perturbation is None:
            return T, rd, jnp.asarray(-1), jnp.asarray(False)
        limit = self.perturbation.torque_limit  # the applied torques, and the limit's flag
        return self.perturbation.limit(T), rd, jnp.asarray(-1), jnp.any(jnp.abs(T) > limit)

    def outputs(self, t, x: State, profile: CurvatureProfile
                ) -> tuple[Input, Scalar, RegionIndex, Flag]:
        """`outputs_at` at the curvature the state reads."""
        return self.outputs_at(x, *self.curvature_at(t, x, profile))

    def initial_state(self, x0, profile: CurvatureProfile, t0: ScalarLike = 0.0) -> State:
        """The full state from x0 = [θ, s1, y1] (u = u_des, r = r_des, s = ṡ·t0, torques at
        T_des) or the full state itself."""
        x0 = jnp.asarray(x0, dtype=float)
        if x0.shape == (self.n_state,):
            return x0
        if x0.shape != (3,):
            raise ValueError(f"SoeantoLoop initial state: expected 3 values (theta,s1,y1) or "
                             f"{self.n_state} ({','.join(self.state_names)}), found {x0.size}")
        s0 = self.plant.speed * t0
        if self.level == "kinematic":
            return jnp.concatenate([x0, jnp.stack([s0])])
        if self.perturbation is not None and self.perturbation.varying_speed:
            self = self.at_time(t0)  # noqa: PLW0642 - u starts at u_des(t0)
        c, dc_ds = self.curvature(s0, profile)
        u = self._speed()[0]
        x2 = jnp.concatenate([jnp.stack([u, self.r_des(x0, u, c)]), x0, jnp.stack([s0])])
        if self.level == "dynamic":
            return x2
        return jnp.concatenate([self.torque_law(x2, c, dc_ds), x2,
                                jnp.zeros(self.n_motor, x2.dtype)])

"""Closed loops at the three levels of the thesis: kinematic, dynamic (5.17), actuator (5.31).

State layouts:

- `kinematic`: [θ, s1, y1], input r = r_des (5.5);
- `dynamic`: [u, r, θ, s1, y1], inputs the torques [T_R, T_L] of (5.17);
- `actuator`: [T_R, T_L, u, r, θ, s1, y1], inputs the voltages [V_R, V_L] of (5.31);
- with a designed target speed (`Target`, modes `soeanto` and `lmi`) the arc length s of the
  target is appended at every level, and the path is read as c(s).
- with the current loop as the motor layer (`motor_law = "current-loop"`, actuator level) its
  integrals [ie_R, ie_L] [A·s] end the state (after s); the default layer, (5.31), has none.

With a designed target ṡ = σ(x1, u), the stabilising function is r_des = c·σ(x1, u_des) +
K_i(c)·x1 + k_i(c), and the backstepping splits the kinematics exactly (they are affine in u
and r) as f(x1, u, r) = f(x1, u_des, r_des) + g_u·(u − u_des) + g_r·(r − r_des) with
g_r = [1, 0, 0] and g_u = [−c·σ_u, cos θ + (c·y1 − 1)·σ_u, sin θ − c·s1·σ_u], σ_u = ∂σ/∂u
(for the fixed target σ_u = 0 and g_u = [0, cos θ, sin θ], as in (5.17)).

The backstepping layers need ṙ_des and Ṫ_des. In `thesis` mode they are (5.20) and
(5.35)–(5.37) as printed (in the bracket placement of (6.29)): K_i(c) is held constant, so the
ċ·dK_i/dc and ċ·dk_i/dc terms are dropped. In `exact` mode they are the true time
derivatives along the closed loop, by `jax.jvp` of the stabilising functions, with ċ from the
profile (c̈ = 0 between knots because the profile is piecewise linear). With a designed target
ċ = c′(s)·ṡ, c′ is piecewise constant in s, and `thesis` mode is the same approximation made
generic: `jax.jvp` with the gains K_i, k_i (and K_v) held at the current c.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

import pwapv_contract as contract

from ._controller import _mm, PWAPVController
from ._custom_types import Flag, Input, KinState, Pair, RegionIndex, Scalar, ScalarLike, State
from ._model import (
    actuator,
    body_accelerations,
    check_actuator_options,
    current_loop_gains,
    current_loop_voltages,
    kinematics,
    MOTOR_LAWS,
    motor_torque_rates,
    Plant,
    torques_for,
    voltage_for,
    wheel_rates,
)
from ._paths import CurvatureProfile
from ._perturb import Perturbation, perturbed_field
from ._target import Target


# The state and input names of each level (the level names are `pwapv_contract.LEVELS`).
LEVELS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = dict(zip(contract.LEVELS, (
    (("theta", "s1", "y1"), ("r_des",)),
    (("u", "r", "theta", "s1", "y1"), ("T_R", "T_L")),
    (("T_R", "T_L", "u", "r", "theta", "s1", "y1"), ("V_R", "V_L")),
), strict=True))
DERIVATIVES = contract.DERIVATIVES


def backstep_voltages(plant: Plant, T: Pair, T_des: Pair, T_des_dot: Pair, xi_u: ScalarLike,
                      xi_r: ScalarLike, k_torque: Pair, u: ScalarLike, r: ScalarLike) -> Pair:
    """The voltage layer (5.31) on top of any torque law: V [V_R, V_L] that make the torques
    follow Ṫ = Ṫ_des − k_T·(T − T_des) − coupling.

    The coupling is (∂V2/∂x2)ᵀ·g_T with V2 = V1 + (ξ_u² + ξ_r²)/2, i.e. ∂V2/∂x2 = 2·P2·(x2 −
    x2_des) as printed in (5.31)–(5.32): it cancels the cross term that the torque errors add
    to V̇2. **Arguments:** `T`, `T_des`, `T_des_dot` [N·m, N·m/s]; `xi_u` = u − u_des [m/s],
    `xi_r` = r − r_des [rad/s]; `k_torque` (2,) [1/s]; `u`, `r` the robot's speeds.
    """
    a = xi_u / (plant.mass * plant.wheel_radius)
    b = xi_r * plant.half_track / (plant.inertia * plant.wheel_radius)
    T_dot_cmd = T_des_dot - k_torque * (T - T_des) - jnp.stack([a + b, a - b])
    return voltage_for(plant, T, T_dot_cmd, wheel_rates(plant, u, r))


def check_motor_options(who: str, level: str, motor_law: str, current_gains) -> None:
    """Check a loop's motor layer before it is built (`who` names the builder).

    **Raises:** `ValueError` for an unknown `motor_law`, a current loop below the actuator
    level, or `current_gains` [k_p, k_i] not (2,) with k_p >= 0, k_i > 0, finite."""
    if motor_law not in MOTOR_LAWS:
        raise ValueError(f"{who}: motor_law: expected one of {', '.join(MOTOR_LAWS)}, found "
                         f"{motor_law!r}")
    if motor_law != "thesis" and level != "actuator":
        raise ValueError(f"{who}: motor_law {motor_law!r} acts on the voltages: expected "
                         f"level 'actuator', found {level!r}")
    if current_gains is not None:
        g = jnp.asarray(current_gains, dtype=float)
        if g.shape != (2,) or not (bool(jnp.all(jnp.isfinite(g))) and float(g[0]) >= 0
                                   and float(g[1]) > 0):
            raise ValueError(f"{who}: current_gains: expected [k_p >= 0 Ω, k_i > 0 Ω/s], "
                             f"finite, found {g.tolist()}")


def motor_states(loop) -> int:
    """How many controller states the motor layer of `loop` appends to its state (2, the
    current loop's integrals [A·s], or 0)."""
    return 2 if loop.level == "actuator" and loop.motor_law == "current-loop" else 0


def motor_command(loop, x: State, T_des: Pair, T_des_dot: Pair, xi_u: ScalarLike,
                  xi_r: ScalarLike) -> Input:
    """The actuator level's command at state `x` (the loop's layout) for the torque law's
    T_des, Ṫ_des: the voltages (2,) of (5.31) (`backstep_voltages`, motor law "thesis"), or
    for "current-loop" the voltages of `current_loop_voltages` and the rates of the
    integrals (4,) (`current_loop_command`). Under a zero-order hold the current loop's
    command is T_des itself (2,), the output that the outer law holds
    (`held_motor_command`).

    `loop`: a `ClosedLoop` or `SoeantoLoop` (`plant`, `true_plant`, `k_torque`,
    `motor_law`, `current_gains`, the actuator); `xi_u`, `xi_r`: as `backstep_voltages`.
    """
    p = loop.plant
    T, u, r = x[:2], x[2], x[3]
    if loop.motor_law == "thesis":
        return backstep_voltages(p, T, T_des, T_des_dot, xi_u, xi_r, loop.k_torque, u, r)
    pert = loop.perturbation
    if pert is not None and pert.digital:
        return T_des
    return current_loop_command(loop, x, T_des, T_des_dot)


def current_loop_command(loop, x: State, T_des: Pair, T_des_dot: Pair) -> Input:
    """The current loop's voltages (2,) and the rates of its integrals (2,) at state `x` for
    the torque command T_des, Ṫ_des (`motor_command`). The current sensor reads the
    simulated motor's i = T/K_m; while a wheel's voltage is clipped or in the dead band its
    integral holds (anti-windup)."""
    p = loop.plant
    V, e = current_loop_voltages(p, x[:2] / loop.true_plant.K_m, x[-2:], T_des, T_des_dot,
                                 wheel_rates(p, x[2], x[3]), loop.current_gains.astype(x.dtype))
    frozen = actuator(V, loop.v_max, loop.dead_zone)[1] if loop.saturate else False
    return jnp.concatenate([V, jnp.where(frozen, 0.0, e)])


def speed_first(T: Pair, budget: ScalarLike) -> Pair:
    """The wheel torques `T` [T_R, T_L] [N·m] within `budget` [N·m] per wheel, the common
    part (T_R + T_L)/2, which drives the speed, kept and the differential part, which turns,
    cut to what is left: |(T_R − T_L)/2| <= max(budget − |(T_R + T_L)/2|, 0). `T` itself
    where it is within the budget (or `budget` is inf).

    Why: when a large turning demand saturates both wheels in opposite senses, no authority
    is left for the speed, and a constant force (a torque bias, a slope) then accelerates the
    robot unopposed; a faster robot makes the path errors grow faster, which asks for more
    turning (a runaway measured on the realistic robot scenario)."""
    common, diff = (T[0] + T[1]) / 2, (T[0] - T[1]) / 2
    room = jnp.maximum(budget - jnp.abs(common), 0.0)
    cut = jnp.clip(diff, -room, room)
    # T itself, to the bit, wherever nothing is cut
    return jnp.where(jnp.abs(diff) > room, jnp.stack([common + cut, common - cut]), T)


def hold_outer_integrators(loop, x2_dot: State, clipped) -> State:
    """`x2_dot` (d/dt of x2 = [u, r, θ, s1, y1 (, z) (, s) (, δ̂_u, δ̂_r)]) with the rates of
    the outer law's integrators, the integral z and the disturbance estimates, set to 0 while
    `clipped` (a wheel's voltage is clipped): anti-windup, as the current loop holds its own
    integrals, because a clipped command cannot reduce the errors they integrate."""
    n = x2_dot.shape[0]
    idx = ([5] if loop.n_integral else []) + ([n - 2, n - 1] if loop.n_estimate else [])
    if not idx:
        return x2_dot
    mask = jnp.isin(jnp.arange(n), jnp.asarray(idx))
    return jnp.where(mask & clipped, 0.0, x2_dot)


def held_motor_command(loop, x: State, held: Input) -> Input:
    """The command at the true state `x` while the law's output `held` is held: `held`
    itself, except with the current loop at the actuator level, where the held output is
    the torques T_des and the motor driver's current loop acts on them in continuous time
    (`current_loop_command` with Ṫ_des = 0: the held torques are constant)."""
    if loop.level != "actuator" or loop.motor_law != "current-loop":
        return held
    return current_loop_command(loop, x, held, jnp.zeros_like(held))


class ClosedLoop(eqx.Module):
    """The robot under the PWAPV law at one level, with its backstepping layers.

    **Fields:**

    - `controller`: the `PWAPVController` (stabilising function r_des).
    - `plant`: the `Plant` (robot, motors, path speed ṡ = u_des).
    - `k_vel`: (2,) gains [1/s] of the velocity errors ξ_u, ξ_r in (5.17); the thesis uses
      α/2 for both.
    - `k_torque`: (2,) gains [1/s] of the torque errors ξ_TR, ξ_TL in (5.31); thesis α/2.
    - `v_max`: () voltage limit [V], applied only when `saturate` is true.
    - `dead_zone`: () width d [V] of a symmetric dead-zone on each voltage (no output for
      |V| ≤ d, then V ∓ d), applied before the clip; 0 means none.
    - `target`: the target's speed law (`Target`; `fixed` is the thesis's ṡ = u_des).
    - `level` (static): "kinematic", "dynamic" or "actuator".
    - `derivatives` (static): "thesis" or "exact".
    - `saturate` (static): clip the voltages to ±`v_max` before they reach the motors.
    - `perturbation`: a `Perturbation` (`_perturb`) of the simulated robot, or None (default:
      the robot is the design `plant`, and the code is exactly the unperturbed one). The laws
      always compute with `plant`; the simulated dynamics use `true_plant`.
    - `motor_law` (static): the actuator level's motor layer, "thesis" ((5.31), default) or
      "current-loop" (a PI current loop, `motor_command`; it appends the integrals
      ie_R, ie_L [A·s] to the state).
    - `current_gains`: (2,) [k_p Ω, k_i Ω/s] of the current loop (read only by it).
    - `estimate_gains`: (2,) [γ_u, γ_r] in 1/s² of the velocity layer's disturbance
      estimate, read only with `estimate` (`disturbance_rates`).
    - `estimate` (static): estimate constant disturbance accelerations [δ_u m/s², δ_r
      rad/s²] of the body (a torque bias, a slope) and subtract them in the torque law
      (dynamic and actuator levels); the estimates "du_hat", "dr_hat" follow s in the state.
    - `torque_budget`: () [N·m] the torque a wheel can give, read only with `budgeted`: where
      the torque law asks more of a wheel, its turning part is cut first (`speed_first`).
    - `budgeted` (static): apply the torque budget (without it the torque law's program holds
      no trace of it, which matters for the size of its nested derivatives).
    """

    controller: PWAPVController
    plant: Plant
    k_vel: Pair
    k_torque: Pair
    v_max: Scalar
    target: Target = eqx.field(default_factory=Target.make)
    dead_zone: Scalar = eqx.field(default_factory=lambda: jnp.asarray(0.0))
    level: str = eqx.field(static=True, default="kinematic")
    derivatives: str = eqx.field(static=True, default="thesis")
    saturate: bool = eqx.field(static=True, default=False)
    perturbation: Perturbation | None = None
    motor_law: str = eqx.field(static=True, default="thesis")
    current_gains: Pair = eqx.field(default_factory=lambda: jnp.array([0.1, 1000.0]))
    estimate_gains: Pair = eqx.field(default_factory=lambda: jnp.ones(2))
    estimate: bool = eqx.field(static=True, default=False)
    torque_budget: Scalar = eqx.field(default_factory=lambda: jnp.asarray(jnp.inf))
    budgeted: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.level not in LEVELS:
            raise ValueError(f"ClosedLoop.level: expected one of {tuple(LEVELS)}, found "
                             f"{self.level!r}")
        check_motor_options("ClosedLoop", self.level, self.motor_law, None)
        if self.derivatives not in DERIVATIVES:
            raise ValueError(f"ClosedLoop.derivatives: expected one of {DERIVATIVES}, found "
                             f"{self.derivatives!r}")
        if self.controller.n not in (3, 4) or self.controller.m != 1:
            raise ValueError(f"ClosedLoop: expected a controller with n = 3 states (θ, s1, y1) "
                             f"or 4 (with the integral z = ∫y1 dt) and m = 1 input (r), found "
                             f"n = {self.controller.n}, m = {self.controller.m}")
        if self.controller.n == 4 and not self.target.designed:
            raise ValueError("ClosedLoop: a controller with integral action (n = 4) needs a "
                             "designed target (mode 'soeanto' or 'lmi'), found the fixed one")
        if self.estimate and self.level == "kinematic":
            raise ValueError("ClosedLoop: the disturbance estimate acts in the torque law: "
                             "expected level 'dynamic' or 'actuator', found 'kinematic'")
        if self.estimate and self.derivatives == "thesis" and not self.target.designed:
            raise ValueError("ClosedLoop: the disturbance estimate needs derivatives 'exact' "
                             "or a designed target (the printed (5.35)-(5.37) hold no "
                             "estimate), found 'thesis' with the fixed target")
        for name in ("k_vel", "k_torque", "current_gains", "estimate_gains"):
            if jnp.shape(getattr(self, name)) != (2,):
                raise ValueError(f"ClosedLoop.{name}: expected shape (2,), found "
                                 f"{jnp.shape(getattr(self, name))}")
        for name in ("v_max", "dead_zone", "torque_budget"):
            if jnp.shape(getattr(self, name)) != ():
                raise ValueError(f"ClosedLoop.{name}: expected a scalar, found shape "
                                 f"{jnp.shape(getattr(self, name))}")
        if self.target.mode == "lmi" and jnp.shape(self.target.Yv0)[:1] != (self.controller.M,):
            raise ValueError(f"ClosedLoop.target: expected Y_v gains for "
                             f"{self.controller.M} regions, found shape "
                             f"{jnp.shape(self.target.Yv0)}")

    @classmethod
    def build(cls, controller: PWAPVController, plant: Plant, level: str = "kinematic",
              derivatives: str = "thesis", k_vel=None, k_torque=None,
              v_max: float | None = None, target: Target | None = None,
              dead_zone: float | None = None, motor_law: str = "thesis",
              current_gains=None, estimate_gains=None,
              torque_budget: float | None = None) -> "ClosedLoop":
        """Convenience constructor; gains default to the thesis's α/2.

        **Arguments:**

        - `controller`, `plant`: as the fields.
        - `level`, `derivatives`: as the fields.
        - `k_vel`, `k_torque`: scalar or (2,) gains [1/s], or None for α/2.
        - `v_max`: voltage limit [V]; None (default) means no saturation.
        - `target`: the target's speed law; None means the thesis's fixed speed.
        - `dead_zone`: dead-zone width d [V] on each voltage; None (default) or 0 means none.
        - `motor_law`: "thesis" ((5.31)) or "current-loop" (actuator level only).
        - `current_gains`: [k_p Ω, k_i Ω/s] of the current loop; None for
          `current_loop_gains(plant)` (bandwidth `DEFAULT_CURRENT_BANDWIDTH`).
        - `estimate_gains`: scalar or (2,) [γ_u, γ_r] in 1/s², > 0, of the velocity layer's
          disturbance estimate (`disturbance_rates`); None (default): no estimate.
        - `torque_budget`: [N·m] > 0, the torque a wheel can give (`speed_first`); None
          (default): none.

        **Raises:** `ValueError` if `v_max` is not positive or `dead_zone` is negative, or
        either is given below the actuator level; for a bad `motor_law` or `current_gains`
        (`check_motor_options`).
        """
        check_actuator_options("ClosedLoop.build", level, v_max, dead_zone)
        check_motor_options("ClosedLoop.build", level, motor_law, current_gains)
        half_alpha = controller.alpha / 2

        def gain(g):
            g = half_alpha if g is None else jnp.asarray(g, dtype=float)
            return jnp.broadcast_to(g, (2,)) * jnp.ones(2)

        return cls(
            controller=controller, plant=plant, k_vel=gain(k_vel), k_torque=gain(k_torque),
            v_max=jnp.asarray(jnp.inf if v_max is None else float(v_max)),
            target=Target.make(M=controller.M, n=controller.n) if target is None else target,
            dead_zone=jnp.asarray(0.0 if dead_zone is None else float(dead_zone)),
            level=level, derivatives=derivatives,
            saturate=v_max is not None or bool(dead_zone), motor_law=motor_law,
            current_gains=(current_loop_gains(plant) if current_gains is None
                           else jnp.asarray(current_gains, dtype=float)),
            estimate_gains=(jnp.ones(2) if estimate_gains is None else
                            jnp.broadcast_to(jnp.asarray(estimate_gains, dtype=float), (2,))
                            * jnp.ones(2)),
            estimate=estimate_gains is not None,
            torque_budget=jnp.asarray(jnp.inf if torque_budget is None
                                      else float(torque_budget)),
            budgeted=torque_budget is not None,
        )

    @classmethod
    def from_artifact(cls, artifact: dict, level: str = "kinematic",
                      derivatives: str = "thesis", k_vel=None, k_torque=None,
                      v_max: float | None = None,
                      dead_zone: float | None = None, motor_law: str = "thesis",
                      current_gains=None, estimate_gains=None,
                      torque_budget: float | None = None) -> "ClosedLoop":
        """The closed loop of a validated artifact: its controller, its robot (`Plant`) and
        its target's speed law (`Target`; an artifact without one has the fixed target).

        **Arguments:** as `build`. **Raises:** `ArtifactError` naming the field.
        """
        return cls.build(PWAPVController.from_artifact(artifact), Plant.from_artifact(artifact),
                         level, derivatives, k_vel, k_torque, v_max,
                         Target.from_artifact(artifact), dead_zone, motor_law, current_gains,
                         estimate_gains, torque_budget)

    # ---- perturbations -----------------------------------------------------------------
    def perturbed(self, perturbation: Perturbation | None) -> "ClosedLoop":
        """This loop simulating a robot perturbed by `perturbation` (one trajectory's values;
        None: the design robot)."""
        return dataclasses.replace(self, perturbation=perturbation)

    def at_time(self, t: ScalarLike) -> "ClosedLoop":
        """This loop with its perturbation's time-dependent law inputs (the speed profile's
        u_des, u̇_des) set at time `t` [s]; itself without them."""
        if self.perturbation is None or not self.perturbation.varying_speed:
            return self
        return self.perturbed(self.perturbation.at_time(t))

    def _speed(self) -> tuple[Scalar, Scalar, bool]:
        """(u_des [m/s], u̇_des [m/s²], whether it varies): the path speed and 0 unless a
        speed profile is on (`Perturbation.speed`)."""
        if self.perturbation is None:
            return self.plant.speed, 0.0, False
        return self.perturbation.speed(self.plant.speed)

    @property
    def true_plant(self) -> Plant:
        """The simulated robot: `plant` with the perturbation's parameter errors (`plant`
        itself without a perturbation)."""
        return self.plant if self.perturbation is None else \
            self.perturbation.true_plant(self.plant)

    def _perturbed_field(self, x: State, c: ScalarLike, c_dot: ScalarLike,
                         t: ScalarLike | None) -> tuple[State, Pair]:
        """`field_and_voltage` of the perturbed robot: the laws on the design `plant` at the
        measured state (or the held command), the dynamics on `true_plant`, the torque limit
        and disturbance, the slip on ẏ1 (`_perturb.perturbed_field`)."""
        if t is None:
            raise ValueError("ClosedLoop.field: a loop with a perturbation needs the time t "
                             "(the torque disturbance depends on it)")
        return perturbed_field(self, x, c, c_dot, t)

    def _command(self, xm: State, c: ScalarLike, c_dot: ScalarLike) -> tuple[Input, Scalar]:
        """(the level's law output at the measured state `xm`: r_des (1,), the torques or
        the unclipped voltages (2,); the target's speed ṡ [m/s] there)."""
        x1 = self.steering_state(xm)
        if self.level == "kinematic":
            return self.r_des(x1, c)[None], self.s_dot(x1, self._speed()[0], c)
        s_dot = self.s_dot(x1, xm[self._kin - 2], c)
        if self.level == "dynamic":
            return self.torque_law(xm, c, c_dot), s_dot
        return self.motor_command(xm, c, c_dot), s_dot

    # ---- layout -----------------------------------------------------------------------
    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the state components at this level (with the integral "z" = ∫y1 dt
        after y1 for a design with integral action, then "s" for a designed target, and the
        current loop's integrals "ie_R", "ie_L" last)."""
        return (LEVELS[self.level][0] + (("z",) if self.n_integral else ())
                + (("s",) if self.target.designed else ())
                + (("du_hat", "dr_hat") if self.n_estimate else ())
                + (("ie_R", "ie_L") if motor_states(self) else ()))

    @property
    def input_names(self) -> tuple[str, ...]:
        """Names of the inputs at this level (r_des, torques or voltages)."""
        return LEVELS[self.level][1]

    @property
    def n_state(self) -> int:
        """Size of the state at this level (3, 5 or 7; one more for a designed target)."""
        return len(self.state_names)

    @property
    def _kin(self) -> int:
        # where [θ, s1, y1] starts in the state
        return len(LEVELS[self.level][0]) - 3

    @property
    def n_motor(self) -> int:
        """How many motor-layer states end the state (2 for the current loop, else 0)."""
        return motor_states(self)

    @property
    def n_integral(self) -> int:
        """How many integral states follow y1 (1 for a design with integral action, z =
        ∫y1 dt [m·s], whose steering state is [θ, s1, y1, z]; else 0)."""
        return self.controller.n - 3

    @property
    def n_estimate(self) -> int:
        """How many disturbance estimates follow s (2 with `estimate`: [δ̂_u, δ̂_r]; else
        0)."""
        return 2 if self.estimate else 0

    @property
    def _core(self) -> int:
        # where the motor layer's states start (the end of the state without them)
        return self.n_state - self.n_motor

    # ---- the target and the path ------------------------------------------------------
    def s_dot(self, x1: KinState, u: ScalarLike, c: ScalarLike) -> Scalar:
        """The target's speed ṡ [m/s] at error x1, robot speed `u` [m/s], curvature `c`."""
        return self.target.speed(self.controller, x1, u, c, self._speed()[0])

    def curvature(self, s: ScalarLike, profile: CurvatureProfile) -> tuple[Scalar, Scalar]:
        """c(s) [1/m] and c′(s) [1/m²] at arc length `s` [m]: the profile's time axis scaled
        by the nominal speed."""
        tau = s / self.plant.speed
        return profile(tau), profile.rate(tau) / self.plant.speed

    def curvature_at(self, t: ScalarLike, x: State, profile: CurvatureProfile
                     ) -> tuple[Scalar, Scalar]:
        """(c, its rate) that `field` takes: (c(t), ċ(t)) for the fixed target, (c(s), c′(s))
        with s from the state for a designed one."""
        if self.target.designed:
            return self.curvature(x[self._kin + self.controller.n], profile)
        return profile(t), profile.rate(t)

    def _c_dot(self, rate: ScalarLike, s_dot: ScalarLike) -> Scalar:
        """ċ [1/(m·s)] from `curvature_at`'s rate: ċ itself, or c′(s)·ṡ."""
        return rate * s_dot if self.target.designed else rate

    def _g_u(self, x1: KinState, c: ScalarLike) -> KinState:
        """∂ẋ1/∂u, the direction in which a speed error moves the kinematic errors."""
        theta, s1, y1 = x1[0], x1[1], x1[2]
        su = self.target.speed_du(x1)
        # the integral's rate ż = y1 does not depend on u
        return jnp.stack([-c * su, jnp.cos(theta) + (c * y1 - 1.0) * su,
                          jnp.sin(theta) - c * s1 * su] + [0.0 * y1] * self.n_integral)

    # ---- layer 1: steering ------------------------------------------------------------
    def r_des(self, x1: KinState, c: ScalarLike, frozen: bool = False) -> Scalar:
        """The stabilising function r_des(x1, c) [rad/s], (5.5), plus the curvature
        feed-forward c·σ(x1, u_des) for a designed target.

        `frozen`: hold the gains at the current c under differentiation (the thesis's
        approximation, used for a designed target in `thesis` mode).
        """
        cg = jax.lax.stop_gradient(c) if frozen else c
        r = self.controller(x1, cg)[0]
        if not self.target.designed:
            return r
        u_des = self._speed()[0]
        return r + c * self.target.speed(self.controller, x1, u_des, cg, u_des)

    def r_des_dot(self, x1: KinState, x1_dot: KinState, c: ScalarLike,
                  c_dot: ScalarLike) -> Scalar:
        """ṙ_des along the loop: (5.20) in `thesis` mode, the exact derivative in `exact`."""
        if self.derivatives == "thesis" and not self.target.designed:
            # K_i held constant (5.20); held under differentiation too, as (5.35) does
            K, _ = self.controller.gains(jax.lax.stop_gradient(c), self.controller.region(x1))
            return _mm(K, x1_dot)[0]
        frozen = self.derivatives == "thesis"
        c = jnp.asarray(c, dtype=x1.dtype)
        _, rd_dot = jax.jvp(lambda x, cc: self.r_des(x, cc, frozen), (x1, c),
                            (x1_dot, jnp.asarray(c_dot, dtype=x1.dtype)))
        _, u_des_dot, varying = self._speed()
        if varying:  # the feed-forward c·ṡ(x1, u_des): ∂/∂u_des = c·∂ṡ/∂u
            rd_dot = rd_dot + c * self.target.speed_du(x1) * u_des_dot
        return rd_dot

    def _grad_V1(self, x1: KinState, c: ScalarLike) -> KinState:
        """(∂V1/∂x1)ᵀ = 2·P1(c)·x1 (x1 wrapped)."""
        xw = self.controller.wrap_state(x1)
        return 2.0 * _mm(self.controller.P1(c), xw)

    # ---- layer 2: torques -------------------------------------------------------------
    def torque_law(self, x2: State, c: ScalarLike, c_dot: ScalarLike,
                   frozen: bool = False) -> Pair:
        """Desired torques [T_R, T_L] in N·m of (5.17) at x2 = [u, r, θ, s1, y1 (, z) (, s)].

        `c_dot` is `curvature_at`'s rate (ċ, or c′(s) for a designed target); `frozen` holds
        the gains at the current c under differentiation (`torque_law_and_dot`).
        """
        u, r, x1 = x2[0], x2[1], self._steer(x2)
        cg = jax.lax.stop_gradient(c) if frozen else c
        s_dot = self.s_dot(x1, u, cg)
        x1_dot = kinematics(x1, u, r, c, s_dot)
        rd = self.r_des(x1, c, frozen)
        rd_dot = self.r_des_dot(x1, x1_dot, c, self._c_dot(c_dot, s_dot))
        grad = self._grad_V1(x1, c)
        u_des, u_des_dot, varying = self._speed()
        a_u = -self.k_vel[0] * (u - u_des) - _mm(grad, self._g_u(x1, c))  # u̇_des = 0 ...
        if varying:  # ... unless a speed profile is on: its feed-forward
            a_u = a_u + u_des_dot
        a_r = rd_dot - self.k_vel[1] * (r - rd) - grad[0]  # g_r = [1, 0, 0]
        a = jnp.stack([a_u, a_r])
        if self.n_estimate:  # less the estimated disturbance accelerations, which end x2
            a = a - x2[-2:]
        T = torques_for(self.plant, a)
        return speed_first(T, self.torque_budget) if self.budgeted else T

    def disturbance_rates(self, x2: State, c: ScalarLike) -> Pair:
        """[δ̂_u, δ̂_r]' = [γ_u·ξ_u, γ_r·ξ_r] at x2 (the dynamic level's layout), the update
        that makes W = V2 + Σ (δ_j − δ̂_j)²/(2·γ_j) non-increasing for constant disturbance
        accelerations δ (docs: integral action)."""
        u, r, x1 = x2[0], x2[1], self._steer(x2)
        xi = jnp.stack([u - self._speed()[0], r - self.r_des(x1, c)])
        return self.estimate_gains.astype(x2.dtype) * xi

    def _torque_law_dot_thesis(self, x2: State, x2_dot: State, c: ScalarLike,
                               c_dot: ScalarLike) -> Pair:
        """Ṫ_des by (5.35)–(5.37) in the form of (6.29), K_i held constant."""
        u, x1 = x2[0], x2[2:]
        u_dot, r_dot, x1_dot = x2_dot[0], x2_dot[1], x2_dot[2:]
        s_dot, s_ddot, varying = self._speed()  # the fixed target: ṡ = u_des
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
        if varying:  # the s̈ = u̇_des terms of a speed profile
            x1_ddot = x1_ddot + s_ddot * jnp.stack([-c, c * y1 - 1.0, -c * s1])
        rd_ddot = _mm(K, x1_ddot)
        xi_u_dot = u_dot - s_ddot if varying else u_dot  # u̇_des (0 without a profile)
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
        if self.derivatives == "thesis" and not self.target.designed:
            return (self.torque_law(x2, c, c_dot),
                    self._torque_law_dot_thesis(x2, x2_dot, c, c_dot))
        dtype = x2.dtype
        c = jnp.asarray(c, dtype=dtype)
        rate = jnp.asarray(c_dot, dtype=dtype)
        # c̈ = 0 on a piecewise-linear profile, so ċ is held while differentiating; with a
        # designed target c′(s) is held instead (piecewise constant in s) and ċ = c′·ṡ.
        tangent = (self._c_dot(rate, self.s_dot(self._steer(x2), x2[0], c))
                   if self.target.designed else rate)
        frozen = self.derivatives == "thesis"
        if self._speed()[2]:  # u_des moves at u̇_des (ü_des = 0: piecewise linear)
            sp = self.perturbation.speed_now.astype(dtype)
            return jax.jvp(lambda x, cc, q: self._with_speed(q).torque_law(x, cc, rate, frozen),
                           (x2, c, sp), (x2_dot, tangent, jnp.stack([sp[1], 0.0 * sp[1]])))
        return jax.jvp(lambda x, cc: self.torque_law(x, cc, rate, frozen), (x2, c),
                       (x2_dot, tangent))

    def _with_speed(self, speed_now) -> "ClosedLoop":
        """This loop reading [u_des, u̇_des] = `speed_now` (differentiated through)."""
        return self.perturbed(dataclasses.replace(self.perturbation, speed_now=speed_now))

    # ---- layer 3: voltages ------------------------------------------------------------
    def voltage_law(self, x3: State, c: ScalarLike, c_dot: ScalarLike) -> Pair:
        """Voltages [V_R, V_L] in V of the motor layer (of (5.31) by default) at
        x3 = [T_R, T_L, u, r, θ, s1, y1, ...] (the actuator level's state), unclipped."""
        return self.motor_command(x3, c, c_dot)[:2]

    def motor_command(self, x3: State, c: ScalarLike, c_dot: ScalarLike) -> Input:
        """The motor layer's command at x3 (the actuator level's state): the voltages, and
        for the current loop the rates of its integrals (`motor_command`)."""
        T, x2 = x3[:2], x3[2:self._core]
        u, r, x1 = x2[0], x2[1], self._steer(x2)
        x2_dot = self._x2_dot(T, x2, c)
        T_des, T_des_dot = self.torque_law_and_dot(x2, x2_dot, c, c_dot)
        return motor_command(self, x3, T_des, T_des_dot, u - self._speed()[0],
                             r - self.r_des(x1, c))

    def _x2_dot(self, T: Pair, x2: State, c: ScalarLike) -> State:
        """d/dt of x2 = [u, r, θ, s1, y1 (, z) (, s)] under the torques `T`."""
        u, r, x1 = x2[0], x2[1], self._steer(x2)
        s_dot = self.s_dot(x1, u, c)
        parts = [body_accelerations(self.plant, T), kinematics(x1, u, r, c, s_dot)]
        if self.target.designed:
            parts.append(s_dot[None])
        if self.n_estimate:
            parts.append(self.disturbance_rates(x2, c))
        return jnp.concatenate(parts)

    def applied_voltage(self, V: Pair) -> tuple[Pair, Flag]:
        """The voltage the motors see (through the dead-zone and the clip if `saturate`) and
        whether a clip is active."""
        Va, _ = self._actuate(V)
        return Va, jnp.any(jnp.abs(V) - self.dead_zone > self.v_max) if self.saturate \
            else jnp.asarray(False)

    def _actuate(self, V: Pair) -> tuple[Pair, Pair]:
        """(applied voltages, per wheel whether they no longer follow V): `_model.actuator`."""
        if not self.saturate:
            return V, jnp.zeros(2, bool)
        return actuator(V, self.v_max, self.dead_zone)

    # ---- the loop ---------------------------------------------------------------------
    def vector_field(self, t: ScalarLike, x: State, profile: CurvatureProfile) -> State:
        """dx/dt of the closed loop at time `t` [s], state `x` (level layout), on `profile`."""
        return self.field(x, *self.curvature_at(t, x, profile), t=t)

    def field(self, x: State, c: ScalarLike, c_dot: ScalarLike,
              t: ScalarLike | None = None) -> State:
        """dx/dt at state `x` (level layout) on a path of curvature `c` [1/m] changing at
        `c_dot` (as `curvature_at` gives them: ċ [1/(m·s)], or c′(s) [1/m²] for a designed
        target).

        With the fixed target the loop depends on time only through c(t) and ċ(t), so a batch
        that shares profiles can evaluate them once per profile (`pwapv_jax._evaluate`). `t`
        [s] is read only with a `perturbation` (its torque disturbance), which needs it.
        """
        return self.field_and_voltage(x, c, c_dot, t)[0]

    @eqx.filter_jit
    def field_and_voltage(self, x: State, c: ScalarLike, c_dot: ScalarLike,
                          t: ScalarLike | None = None) -> tuple[State, Pair]:
        """`field` and the commanded (unclipped) voltages [V_R, V_L] in V at `x` (zeros below
        the actuator level): what the exponential integrator (`_integrate`) needs to find
        the wheels whose voltage is clipped, where the backstepping no longer cancels the
        motor pole R_a/L_a. `t`: as `field`."""
        if self.perturbation is not None:
            return self._perturbed_field(x, c, c_dot, t)
        p = self.plant
        none = jnp.zeros(2, x.dtype)  # no voltages below the actuator level
        if self.level == "kinematic":
            x1 = x[:self.controller.n]
            s_dot = self.s_dot(x1, p.speed, c)
            x1_dot = kinematics(x1, p.speed, self.r_des(x1, c), c, s_dot)
            return (jnp.concatenate([x1_dot, s_dot[None]]) if self.target.designed
                    else x1_dot), none
        if self.level == "dynamic":
            return self._x2_dot(self.torque_law(x, c, c_dot), x, c), none
        T, u, r = x[:2], x[2], x[3]
        command = self.motor_command(x, c, c_dot)
        V_cmd = command[:2]
        V, clipped = self.applied_voltage(V_cmd)
        T_dot = motor_torque_rates(p, T, V, wheel_rates(p, u, r))
        x2_dot = hold_outer_integrators(self, self._x2_dot(T, x[2:self._core], c), clipped)
        return jnp.concatenate([T_dot, x2_dot, command[2:]]), V_cmd

    def kinematic_state(self, x: State) -> KinState:
        """[θ, s1, y1] out of a state of this level."""
        return x[self._kin:self._kin + 3]

    def _steer(self, x2: State) -> KinState:
        """The steering state out of x2 = [u, r, θ, s1, y1 (, z) ...], the dynamic layout."""
        return x2[2:2 + self.controller.n]

    def steering_state(self, x: State) -> KinState:
        """The steering law's state out of a state of this level: [θ, s1, y1], or with
        integral action [θ, s1, y1, z]."""
        return x[self._kin:self._kin + self.controller.n]

    def outputs(self, t: ScalarLike, x: State, profile: CurvatureProfile
                ) -> tuple[Input, Scalar, RegionIndex, Flag]:
        """(inputs at this level, r_des, region index, clip flag) at one instant: the flag is
        the voltage clip's at the actuator level, the torque limit's at the dynamic level."""
        return self.outputs_at(x, *self.curvature_at(t, x, profile))

    def outputs_at(self, x: State, c: ScalarLike, c_dot: ScalarLike
                   ) -> tuple[Input, Scalar, RegionIndex, Flag]:
        """`outputs` at curvature `c` [1/m] and rate `c_dot` [1/(m·s)] instead of a time."""
        pert = self.perturbation
        x_true = x
        if pert is not None and pert.sampled:
            x = pert.measure(x)  # what the laws read; under a hold the command is held
        x1 = self.steering_state(x)
        rd = self.r_des(x1, c)
        region = self.controller.region(x1)
        held = (held_motor_command(self, x_true, pert.command()[0])
                if pert is not None and pert.digital else None)
        if self.level == "kinematic":
            return (rd[None] if held is None else held), rd, region, jnp.asarray(False)
        if self.level == "dynamic":
            T = self.torque_law(x, c, c_dot) if held is None else held
            if self.perturbation is None:
                return T, rd, region, jnp.asarray(False)
            # the torque limit: the applied torques, and whether a wheel's is clipped
            limit = self.perturbation.torque_limit
            return self.perturbation.limit(T), rd, region, jnp.any(jnp.abs(T) > limit)
        V, clipped = self.applied_voltage(self.voltage_law(x, c, c_dot) if held is None
                                          else held[:2])
        return V, rd, region, clipped

    def initial_state(self, x0: State, profile: CurvatureProfile, t0: ScalarLike = 0.0
                      ) -> State:
        """The full initial state from `x0`.

        If `x0` holds only [θ, s1, y1], the integral z (with integral action) and the
        disturbance estimates start at 0, the dynamic states at their desired values
        (u = u_des, r = r_des), the torques at T_des and the current loop's integrals at 0;
        a full-size `x0` is returned as is.

        **Raises:** `ValueError` if `x0` has neither 3 nor `n_state` entries.
        """
        x0 = jnp.asarray(x0, dtype=float)
        if x0.shape == (self.n_state,):
            return x0
        if x0.shape != (3,):
            raise ValueError(f"initial state for level '{self.level}': expected 3 values "
                             f"(theta,s1,y1) or {self.n_state} values "
                             f"({','.join(self.state_names)}), found {x0.size}")
        # a designed target starts where the fixed one would be at t0
        s0 = (jnp.stack([self.plant.speed * t0]).astype(x0.dtype) if self.target.designed
              else x0[:0])
        x0 = jnp.concatenate([x0, jnp.zeros(self.n_integral, x0.dtype)])
        if self.level == "kinematic":
            return jnp.concatenate([x0, s0])
        if self.perturbation is not None and self.perturbation.varying_speed:
            self = self.at_time(t0)  # noqa: PLW0642 - u starts at u_des(t0)
        c, c_dot = self.curvature_at(t0, jnp.concatenate([x0, s0]), profile)
        x2 = jnp.concatenate([jnp.stack([self._speed()[0], self.r_des(x0, c)]), x0, s0,
                              jnp.zeros(self.n_estimate, x0.dtype)])
        if self.level == "dynamic":
            return x2
        return jnp.concatenate([self.torque_law(x2, c, c_dot), x2,
                                jnp.zeros(self.n_motor, x2.dtype)])

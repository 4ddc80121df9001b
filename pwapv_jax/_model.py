"""The true nonlinear plant: kinematics (2.12), dynamics (2.13), DC motors (2.16).

The PWA model in the artifact is only what the controller was designed on; what is simulated
here is the nonlinear robot.
"""

from typing import Any

import equinox as eqx
import jax.numpy as jnp

from pwapv_contract import thesis

from ._custom_types import KinState, Pair, Scalar, ScalarLike


class Plant(eqx.Module):
    """Physical parameters of the wheeled mobile robot, its motors and the path speed.

    **Fields** (scalar arrays, SI units):

    - `mass` M [kg], `inertia` I [kg·m²], `half_track` c [m] (half the wheel distance),
      `wheel_radius` r_w [m];
    - `K_b` back-emf constant [V·s/rad], `K_m` motor constant [N·m/A], `R_a` resistance [Ω],
      `L_a` inductance [H];
    - `speed` ṡ = u_des [m/s], the speed of the Serret–Frenet frame along the path.
    """

    mass: Scalar
    inertia: Scalar
    half_track: Scalar
    wheel_radius: Scalar
    K_b: Scalar
    K_m: Scalar
    R_a: Scalar
    L_a: Scalar
    speed: Scalar

    def __check_init__(self):
        for name in ("mass", "inertia", "half_track", "wheel_radius", "K_b", "K_m", "R_a",
                     "L_a", "speed"):
            shape = jnp.shape(getattr(self, name))
            if shape != ():
                raise ValueError(f"Plant.{name}: expected a scalar (shape ()), found {shape}")

    @classmethod
    def from_artifact(cls, artifact: dict[str, Any]) -> "Plant":
        """Read the `vehicle`, `motor` and `path.speed` fields of a validated artifact."""
        v, mo = artifact["vehicle"], artifact["motor"]
        return cls(
            mass=jnp.asarray(float(v["mass"])),
            inertia=jnp.asarray(float(v["inertia"])),
            half_track=jnp.asarray(float(v["half_track"])),
            wheel_radius=jnp.asarray(float(v["wheel_radius"])),
            K_b=jnp.asarray(float(mo["K_b"])),
            K_m=jnp.asarray(float(mo["K_m"])),
            R_a=jnp.asarray(float(mo["R_a"])),
            L_a=jnp.asarray(float(mo["L_a"])),
            speed=jnp.asarray(float(artifact["path"]["speed"])),
        )

    @classmethod
    def thesis(cls) -> "Plant":
        """Chapter 6's robot, with c = 0.10 m (see findings: the equations use 0.1, not 0.2)."""
        return cls(**{k: jnp.asarray(v) for k, v in (*thesis.VEHICLE.items(),
                                                     *thesis.MOTOR.items())},
                   speed=jnp.asarray(thesis.SPEED))


def kinematics(x1: KinState, u: ScalarLike, r: ScalarLike, c: ScalarLike,
               s_dot: ScalarLike) -> KinState:
    """Path-error kinematics (2.12), with ż = y1 for a steering state that holds the
    integral z = ∫y1 dt.

    **Arguments:**

    - `x1`: (3,) [θ rad, s1 m, y1 m], heading and position error in the Serret–Frenet frame,
      or (4,) with the integral z [m·s] last (a design with integral action).
    - `u`: forward speed [m/s]; `r`: yaw rate [rad/s].
    - `c`: path curvature at the frame point [1/m]; `s_dot`: speed of the frame [m/s].

    **Returns:** dx1/dt, the shape of `x1`.
    """
    theta, s1, y1 = x1[0], x1[1], x1[2]
    rates = [
        r - c * s_dot,
        u * jnp.cos(theta) + c * s_dot * y1 - s_dot,
        u * jnp.sin(theta) - c * s_dot * s1,
    ]
    return jnp.stack(rates + [y1] * (x1.shape[0] - 3))


def wheel_rates(plant: Plant, u: ScalarLike, r: ScalarLike) -> Pair:
    """Wheel angular speeds [φ̇_R, φ̇_L] in rad/s from (2.2), rolling without slip."""
    return jnp.stack([u + plant.half_track * r, u - plant.half_track * r]) / plant.wheel_radius


def body_accelerations(plant: Plant, T: Pair) -> Pair:
    """[u̇ m/s², ṙ rad/s²] from the wheel torques T = [T_R, T_L] in N·m, (2.13)."""
    u_dot = (T[0] + T[1]) / (plant.mass * plant.wheel_radius)
    r_dot = plant.half_track * (T[0] - T[1]) / (plant.inertia * plant.wheel_radius)
    return jnp.stack([u_dot, r_dot])


def torques_for(plant: Plant, accel: Pair) -> Pair:
    """Inverse of `body_accelerations`: the torques [T_R, T_L] that give [u̇, ṙ]."""
    common = 0.5 * plant.mass * plant.wheel_radius * accel[0]
    diff = 0.5 * plant.inertia * plant.wheel_radius / plant.half_track * accel[1]
    return jnp.stack([common + diff, common - diff])


def motor_torque_rates(plant: Plant, T: Pair, V: Pair,
                       phi_dot: Pair) -> Pair:
    """dT/dt of both DC motors (2.16), with the current i = T/K_m (2.15).

    **Arguments:** `T` torques [N·m], `V` applied voltages [V], `phi_dot` wheel speeds [rad/s].
    """
    i = T / plant.K_m
    return plant.K_m / plant.L_a * (V - plant.R_a * i - plant.K_b * phi_dot)


def actuator(V: Pair, v_max: ScalarLike, dead_zone: ScalarLike) -> tuple[Pair, Pair]:
    """The voltage the motors see from the commanded `V` [V], and where it stops following V.

    A symmetric dead-zone of width `dead_zone` = d ≥ 0 [V] (no output for |V| ≤ d, then
    V ∓ d), followed by a clip to ±`v_max` [V] (`jnp.inf`: none).

    **Returns:** (applied voltages (2,), `frozen` (2,) bool: true where dV_applied/dV = 0,
    i.e. inside the dead band or clipped). There the backstepping no longer cancels the
    motor's electrical pole −R_a/L_a, which is what makes the loop stiff.
    """
    past = V - jnp.clip(V, -dead_zone, dead_zone)  # the dead-zone's output
    applied = jnp.clip(past, -v_max, v_max)
    frozen = (jnp.abs(V) < dead_zone) | (jnp.abs(past) > v_max)
    return applied, frozen


def check_actuator_options(who: str, level: str, v_max, dead_zone) -> None:
    """Check a loop's voltage clip `v_max` [V] (None: none) and `dead_zone` [V] (None or 0:
    none) before it is built; `who` names the builder in the message.

    **Raises:** `ValueError` if `v_max` is not positive, `dead_zone` is negative, or either
    is given below the actuator level.
    """
    if v_max is not None and not float(v_max) > 0:
        raise ValueError(f"{who}: v_max: expected a positive voltage, found {v_max}")
    if dead_zone is not None and not float(dead_zone) >= 0:
        raise ValueError(f"{who}: dead_zone: expected a width >= 0 V, found {dead_zone}")
    if level != "actuator" and (v_max is not None or dead_zone):
        raise ValueError(f"{who}: v_max and dead_zone act on the voltages: expected level "
                         f"'actuator', found {level!r}")


def voltage_for(plant: Plant, T: Pair, T_dot: Pair,
                phi_dot: Pair) -> Pair:
    """Inverse of `motor_torque_rates`: V = (L_a/K_m)·Ṫ + K_b·φ̇ + R_a·i, the form of (5.31)."""
    return plant.L_a / plant.K_m * T_dot + plant.K_b * phi_dot + plant.R_a * T / plant.K_m



# The motor layers of the actuator level: "thesis" is (5.31), which cancels R_a·i with the
# design values; "current-loop" is a motor driver's PI current loop, which keeps the motor's
# own electrical pole (docs/motor-layer.md).
MOTOR_LAWS = ("thesis", "current-loop")
# The current loop's default bandwidth ω_c [1/s]: k_p = L_a·ω_c, k_i = R_a·ω_c.
DEFAULT_CURRENT_BANDWIDTH = 100.0


def current_loop_gains(plant: Plant, bandwidth: float = DEFAULT_CURRENT_BANDWIDTH) -> Pair:
    """[k_p Ω, k_i Ω/s] of the PI current loop whose zero cancels the design motor's pole:
    k_p = L_a·ω_c, k_i = R_a·ω_c, so that with exact parameters the current error's poles are
    −R_a/L_a and −ω_c. `bandwidth` ω_c [1/s] > 0.

    **Raises:** `ValueError` if `bandwidth` is not a positive, finite number."""
    w = float(bandwidth)
    if not (w > 0 and w < float("inf")):
        raise ValueError(f"current_loop_gains: bandwidth: expected a positive, finite rate "
                         f"[1/s], found {bandwidth}")
    return jnp.stack([plant.L_a * w, plant.R_a * w])


def current_loop_voltages(plant: Plant, i: Pair, z: Pair, T_des: Pair, T_des_dot: Pair,
                          phi_dot: Pair, gains: Pair) -> tuple[Pair, Pair]:
    """The PI current loop of a motor driver on the torque command T_des.

    V = R_a·i_des + K_b·φ̇ + L_a·di_des/dt + k_p·(i_des − i) + k_i·z, i_des = T_des/K_m, with
    the design parameters of `plant` (feed-forward) and the measured currents `i`.

    **Arguments:** `i` (2,) measured currents [A]; `z` (2,) the integrals ∫(i_des − i) dt
    [A·s]; `T_des`, `T_des_dot` (2,) [N·m, N·m/s]; `phi_dot` (2,) wheel speeds [rad/s];
    `gains` [k_p Ω, k_i Ω/s].

    **Returns:** (voltages (2,) [V], current errors i_des − i (2,) [A]: the rate of `z`).
    """
    i_des = T_des / plant.K_m
    e = i_des - i
    V = (plant.R_a * i_des + plant.K_b * phi_dot + plant.L_a / plant.K_m * T_des_dot
         + gains[0] * e + gains[1] * z)
    return V, e

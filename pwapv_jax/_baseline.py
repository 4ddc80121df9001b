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
c(s) = profile(s/ṡ_nominal), and s is a state. State: [u, r, θ, s1, y1, s].
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import Flag, Input, KinState, RegionIndex, Scalar, ScalarLike, State
from ._model import Plant, torques_for
from ._paths import CurvatureProfile


class SoeantoLoop(eqx.Module):
    """Soeanto et al.'s law with torque-level backstepping on the thesis's robot.

    **Fields** (arrays): `k1` [1/s] target-speed gain, `k2` [1/s] heading gain, `gamma`
    [1/m²] cross-term weight, `k_delta` [1/m] and `theta_a` [rad] approach angle,
    `k_u`, `k_r` [1/s] velocity-error gains; `plant` (its `speed` is u_des and the nominal
    speed that maps the profile's time to arc length).
    """

    plant: Plant
    k1: Scalar
    k2: Scalar
    gamma: Scalar
    k_delta: Scalar
    theta_a: Scalar
    k_u: Scalar
    k_r: Scalar

    @classmethod
    def build(cls, plant: Plant, k1=1.0, k2=1.0, gamma=1.0, k_delta=1.0,
              theta_a=jnp.pi / 4, k_u=1.0, k_r=1.0) -> "SoeantoLoop":
        """The typical gains k1 = k2 = γ = k_δ = 1, θ_a = π/4; k_u = k_r = 1 1/s."""
        f = lambda v: jnp.asarray(v, dtype=float)
        return cls(plant, f(k1), f(k2), f(gamma), f(k_delta), f(theta_a), f(k_u), f(k_r))

    state_names = ("u", "r", "theta", "s1", "y1", "s")
    input_names = ("T_R", "T_L")
    level = "dynamic"

    @property
    def n_state(self) -> int:
        """Size of the state (6)."""
        return 6

    def kinematic_state(self, x: State) -> KinState:
        """[θ, s1, y1] out of the state."""
        return x[2:5]

    def curvature(self, s: ScalarLike, profile: CurvatureProfile) -> tuple[Scalar, Scalar]:
        """c(s) [1/m] and dc/ds [1/m²] at arc length `s` [m]."""
        tau = s / self.plant.speed
        return profile(tau), profile.rate(tau) / self.plant.speed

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

    def _commands(self, t, x: State, profile: CurvatureProfile):
        u, r, x1, s = x[0], x[1], x[2:5], x[5]
        c, dc_ds = self.curvature(s, profile)
        sd = self.target_speed(x1, u)
        x1_dot = self.kinematics(x1, u, r, c)
        a_u = -self.k_u * (u - self.plant.speed)
        rd, rd_dot = jax.jvp(self.r_des, (x1, u, c), (x1_dot, a_u, dc_ds * sd))
        theta_err = x1[0] - self.delta(x1[2])
        a_r = rd_dot - self.k_r * (r - rd) - theta_err / self.gamma
        return torques_for(self.plant, jnp.stack([a_u, a_r])), rd, x1_dot, sd

    def vector_field(self, t: ScalarLike, x: State, profile: CurvatureProfile) -> State:
        """dx/dt for x = [u, r, θ, s1, y1, s]."""
        T, _, x1_dot, sd = self._commands(t, x, profile)
        p = self.plant
        u_dot = (T[0] + T[1]) / (p.mass * p.wheel_radius)
        r_dot = p.half_track * (T[0] - T[1]) / (p.inertia * p.wheel_radius)
        return jnp.concatenate([jnp.stack([u_dot, r_dot]), x1_dot, sd[None]])

    def outputs(self, t, x: State, profile: CurvatureProfile
                ) -> tuple[Input, Scalar, RegionIndex, Flag]:
        """(torques, r_des, region = −1, no saturation) at one instant."""
        T, rd, _, _ = self._commands(t, x, profile)
        return T, rd, jnp.asarray(-1), jnp.asarray(False)

    def initial_state(self, x0, profile: CurvatureProfile, t0: ScalarLike = 0.0) -> State:
        """[u_des, r_des, θ, s1, y1, s = ṡ·t0] from x0 = [θ, s1, y1] (or the full 6-state)."""
        x0 = jnp.asarray(x0, dtype=float)
        if x0.shape == (6,):
            return x0
        if x0.shape != (3,):
            raise ValueError(f"SoeantoLoop initial state: expected 3 values (theta,s1,y1) or "
                             f"6 ({','.join(self.state_names)}), found {x0.size}")
        s0 = self.plant.speed * t0
        c, _ = self.curvature(s0, profile)
        u = self.plant.speed
        return jnp.concatenate([jnp.stack([u, self.r_des(x0, u, c)]), x0, jnp.stack([s0])])

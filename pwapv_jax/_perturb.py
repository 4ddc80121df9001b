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
- **torque limit** (dynamic level): each commanded wheel torque clipped to ±T_max [N·m];
- **measurement noise**: the laws read x + n instead of the true state x (the plant
  integrates x, the metrics read x): n is Gaussian with a stated standard deviation per
  channel (θ, s1, y1, u, r, T_R, T_L; never the target's s, a controller state), drawn at
  the instants k/f_n and held until the next (sample-and-hold). The draw of sample k is
  `normal(fold_in(key, k))` with the trajectory's key: no table, reproducible;
- **digital control** (zero-order hold): the law's output (r at the kinematic level, the
  wheel torques at the dynamic, the voltages at the actuator level) is computed at
  t_k = k/f_c from the measured state and held until t_{k+1}; so is the designed target's
  speed ṡ (s moves at the held speed between samples; with the fixed target the path point
  moves at u_des, which no controller computes). With a delay of one sample
  (`control_delay` = 1) the output computed at t_k is applied over [t_{k+1}, t_{k+2}) (over
  [t_0, t_1) the one of t_0, as no earlier one exists): the computation time of a real
  controller. With the current loop at the actuator level (`ClosedLoop.motor_law`) the law's
  output is the wheel torques, held, and the motor driver's PI current loop acts on them in
  continuous time (it runs at a rate far above f_c);

- **speed profile** u_des(t): a piecewise-linear desired speed (knots `speed_t`, `speed_u`)
  instead of the constant `plant.speed`: the kinematic level's robot moves at u_des(t), the
  dynamic and actuator backstepping track u_des with u̇_des as feed-forward (and its
  derivative along the loop), the fixed target moves at ṡ = u_des(t), a designed target's
  feed-forward reads u_des(t). The path stays the profile's c(t) for the fixed target (its
  geometry then changes with the speed) and c(s) = profile(s/plant.speed) for a designed
  one (the same path at any speed).

Noise and control are sampled on the fixed steps: their periods are multiples of the step dt,
and a step that starts at t reads the sample whose interval holds [t, t + dt] (indexed by the
step's start time, not by a stage's: RK4's stage at t + dt would otherwise see the next
sample). `_integrate.held_steps` holds them over the steps; the adaptive reference (diffrax)
cannot and refuses such a loop.

A sweep holds one `Perturbation` per trajectory (its leaves with a leading batch axis, built by
`draw_perturbations`), vmapped beside the initial conditions (`evaluate(perturbations=...)`);
`ClosedLoop.perturbed` / `SoeantoLoop.perturbed` put one trajectory's values into a loop. A
loop without a perturbation (`perturbation = None`, the default) runs exactly today's code.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, UInt32

from ._custom_types import Pair, Scalar, ScalarLike, State
from ._model import body_accelerations, kinematics, motor_torque_rates, Plant, wheel_rates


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
# The measured channels that may carry noise, in the order of `Perturbation.noise_std` (the
# state names of `ClosedLoop.state_names`; the target's s is never noisy).
NOISE_CHANNELS = ("theta", "s1", "y1", "u", "r", "T_R", "T_L")
# The sampling fields (per trajectory, not in the results file's per-pair variables: only
# `noise_key` differs between pairs, and it is fold_in(PRNGKey(seed), flat pair index)).
SAMPLING_FIELDS = ("noise_std", "noise_period", "control_period", "noise_key")
# The speed profile's knots (per trajectory: `speed_u` is recorded per pair).
SPEED_FIELDS = ("speed_t", "speed_u")
# The fields that `draw_perturbations` may draw per trajectory from U[low, high] (`ranges`),
# each from its own stream `numpy.random.default_rng([seed, 2 + index here])`: apart from the
# mismatch's ([seed]) and the speed profiles' ([seed, 1]), so adding one draw changes no other.
RANGED_FIELDS = ("slip", "torque_bias")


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
    - `noise_std`: (7,) standard deviations of the noise on `NOISE_CHANNELS` [rad, m, m, m/s,
      rad/s, N·m, N·m]; `noise_period`: () hold time 1/f_n [s] of a noise sample;
      `control_period`: () 1/f_c [s] of the zero-order hold; `noise_key`: (2,) uint32, the
      trajectory's `jax.random` key of the noise.
    - `speed_t`, `speed_u`: (K,) knots [s], [m/s] of the piecewise-linear u_des(t) (held
      at the end values outside them); used when `varying_speed`.
    - `noisy`, `digital`, `varying_speed` (static): whether the noise, the zero-order hold,
      the speed profile is on; `control_delay` (static): 0, or 1 for the hold's output
      applied one sample late (module docstring).
    - `speed_now`: (2,) [u_des, u̇_des] at the present time (None until `at_time`);
      `speed_step`: () the midpoint [s] of the present fixed step (None: none), which picks
      the profile's piece for every stage of the step (as the noise's sample).
    - `held_noise`: (N,) the noise of the present step in the state layout, and
      `held_command`: (p + 1,) the held law output and target speed ṡ (None until
      `_integrate.held_steps` sets them for one step).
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
    noise_std: Float[Array, "*B 7"] = eqx.field(default_factory=lambda: jnp.zeros(7))
    noise_period: Scalar = eqx.field(default_factory=lambda: jnp.asarray(jnp.inf))
    control_period: Scalar = eqx.field(default_factory=lambda: jnp.asarray(0.0))
    noise_key: UInt32[Array, "*B 2"] = eqx.field(
        default_factory=lambda: jnp.zeros(2, jnp.uint32))
    speed_t: Float[Array, "*B K"] = eqx.field(default_factory=lambda: jnp.array([0.0, 1.0]))
    speed_u: Float[Array, "*B K"] = eqx.field(default_factory=lambda: jnp.zeros(2))
    noisy: bool = eqx.field(static=True, default=False)
    digital: bool = eqx.field(static=True, default=False)
    varying_speed: bool = eqx.field(static=True, default=False)
    control_delay: int = eqx.field(static=True, default=0)
    held_noise: State | None = None
    held_command: Float[Array, " q"] | None = None
    speed_now: Pair | None = None
    speed_step: Scalar | None = None

    def __check_init__(self):
        if self.control_delay not in (0, 1) or (self.control_delay and not self.digital):
            raise ValueError(f"Perturbation.control_delay: expected 0, or 1 with a "
                             f"control_rate, found {self.control_delay!r}")
        lead = jnp.shape(self.mass)
        for name in (*FIELDS, *SAMPLING_FIELDS):
            want = (*lead, 2) if name in (*TORQUE_FIELDS, "noise_key") else \
                (*lead, 7) if name == "noise_std" else lead
            if jnp.shape(getattr(self, name)) != want:
                raise ValueError(f"Perturbation.{name}: expected shape {want}, found "
                                 f"{jnp.shape(getattr(self, name))}")
        st, su = jnp.shape(self.speed_t), jnp.shape(self.speed_u)
        if st != su or st[:-1] != lead or st[-1:] < (2,):
            raise ValueError(f"Perturbation.speed_t, speed_u: expected two arrays of shape "
                             f"{(*lead, 'K')} with K >= 2, found {st} and {su}")

    @classmethod
    def make(cls, noise: dict[str, float] | None = None, noise_rate: float | None = None,
             control_rate: float | None = None, noise_seed: int = 0,
             speed: tuple | None = None, control_delay: int = 0,
             **values) -> Perturbation:
        """One trajectory's perturbation from keyword values (floats, or pairs for the torque
        fields; a single number means both wheels); every field not given is "none" (0, and
        `inf` for `torque_limit`).

        `noise`: {channel: standard deviation} for some of `NOISE_CHANNELS`, held for
        1/`noise_rate` [Hz] each, drawn from the key `PRNGKey(noise_seed)`; `control_rate`
        f_c [Hz]: the law under a zero-order hold (None: continuous), its output applied
        `control_delay` (0 or 1) samples late. `speed`: (knot times
        [s], speeds [m/s]) of a piecewise-linear u_des(t) (None: the constant path speed).

        **Raises:** `ValueError` for an unknown name, a relative error <= −1, a negative
        standard deviation, noise without a positive `noise_rate`, or a rate <= 0.
        """
        sampling = _sampling(1, noise, noise_rate, control_rate,
                             jax.random.PRNGKey(int(noise_seed))[None], control_delay)
        sampling = {k: (v[0] if k in SAMPLING_FIELDS else v) for k, v in sampling.items()}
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
        if speed is not None:
            st, su = (np.asarray(a, float) for a in speed)
            _check_speed_knots(st, su)
            sampling.update(speed_t=jnp.asarray(st), speed_u=jnp.asarray(su),
                            varying_speed=True)
        return cls(**out, **sampling)

    @property
    def size(self) -> int | None:
        """The batch size B, or None for one trajectory's values."""
        shape = jnp.shape(self.mass)
        return int(shape[0]) if shape else None

    def __getitem__(self, i) -> Perturbation:
        """Trajectory `i` (or an index array) of a batch."""
        return self._map(lambda a: a[i])

    def repeat(self, n: int) -> Perturbation:
        """A batch of `n` copies of one trajectory's values (the same robot, the same noise
        key: the same noise sequence in every copy).

        **Raises:** `ValueError` if this is already a batch."""
        if self.size is not None:
            raise ValueError(f"Perturbation.repeat: expected one trajectory's values, found "
                             f"a batch of size {self.size}")
        return self._map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))))

    def _map(self, fn) -> Perturbation:
        """`fn` applied to every value leaf (not the per-step state `speed_now`, `held_*`)."""
        return Perturbation(**{k: fn(getattr(self, k)) for k in (*FIELDS, *SAMPLING_FIELDS,
                                                                 *SPEED_FIELDS)},
                            noisy=self.noisy, digital=self.digital,
                            varying_speed=self.varying_speed,
                            control_delay=self.control_delay)

    @property
    def sampled(self) -> bool:
        """Whether the loop is stepped by `_integrate.held_steps`: noise or a zero-order hold
        (samples held over steps), or a speed profile (the metrics' inputs read the time)."""
        return self.noisy or self.digital or self.varying_speed

    def speed_at(self, t: ScalarLike) -> Pair:
        """[u_des, u̇_des] in m/s and m/s² at time `t` [s]: linear between the knots, constant
        outside them. The piece is the one that holds t, [t_j, t_{j+1}), or, within a fixed
        step (`speed_step` set), the one that holds the step's midpoint, so that a stage at
        the step's end on a knot does not see the next piece's slope (a jump of u̇_des,
        which the dynamic levels feed forward)."""
        ts, us = self.speed_t, self.speed_u
        at = t if self.speed_step is None else self.speed_step
        j = jnp.clip(jnp.searchsorted(ts, at, side="right") - 1, 0, ts.shape[-1] - 2)
        slope = (us[j + 1] - us[j]) / (ts[j + 1] - ts[j])
        inside = (at >= ts[0]) & (at < ts[-1])
        u = jnp.where(inside, us[j] + slope * (t - ts[j]), jnp.interp(at, ts, us))
        return jnp.stack([u, jnp.where(inside, slope, 0.0)])

    def at_time(self, t: ScalarLike) -> Perturbation:
        """These values with `speed_now` set at time `t` [s] (themselves without a profile)."""
        if not self.varying_speed:
            return self
        return dataclasses.replace(self, speed_now=self.speed_at(t))

    def speed(self, design: ScalarLike) -> tuple[Scalar, Scalar, bool]:
        """(u_des [m/s], u̇_des [m/s²], whether it varies): `speed_now`, or (`design`, 0)
        without a profile.

        **Raises:** `ValueError` with a profile but no time set (`at_time`).
        """
        if not self.varying_speed:
            return design, 0.0, False
        if self.speed_now is None:
            raise ValueError("a loop with a speed profile needs the time: set it with "
                             "loop.at_time(t) (the integrators and evaluate do)")
        return self.speed_now[0], self.speed_now[1], True

    def at_step(self, t: ScalarLike, dt: ScalarLike, names: tuple[str, ...]) -> Perturbation:
        """These values with `held_noise` set for the fixed step that starts at `t` [s]
        (step `dt` [s]; `names`: the loop's state names, the layout of the noise).

        The sample is k = ⌊(t + dt/2)/T_n⌋: the interval [k·T_n, (k + 1)·T_n) that holds
        the whole step (T_n a multiple of dt), whatever stage of the step reads it.
        """
        if self.varying_speed:  # every stage of the step reads the step's piece of u_des
            self = dataclasses.replace(self, speed_step=t + dt / 2)  # noqa: PLW0642
        if not self.noisy:
            return self
        dtype = jnp.result_type(self.noise_std)
        k = jnp.floor((t + dt / 2) / self.noise_period).astype(jnp.int32)
        z = jax.random.normal(jax.random.fold_in(self.noise_key, k), (len(names),), dtype)
        std = jnp.stack([self.noise_std[NOISE_CHANNELS.index(n)] if n in NOISE_CHANNELS
                         else jnp.zeros((), dtype) for n in names])
        return dataclasses.replace(self, held_noise=std * z)

    def measure(self, x: State) -> State:
        """The state the laws read: x + the held noise (x itself without noise).

        **Raises:** `ValueError` if the noise is on but no sample is held (the loop is
        integrated by an adaptive method, which cannot hold one over a step).
        """
        if not self.noisy:
            return x
        if self.held_noise is None:
            raise ValueError("a loop with measurement noise needs a fixed-step integrator "
                             "(method 'rk4', 'exp-motor' or 'dopri8'), which holds each noise "
                             "sample over whole steps; found none held (an adaptive method?)")
        return x + self.held_noise.astype(x.dtype)

    def command(self) -> tuple[Array, Scalar]:
        """(the held law output (p,), the held target speed ṡ [m/s]).

        **Raises:** `ValueError` if the zero-order hold is on but nothing is held (an adaptive
        integrator).
        """
        if self.held_command is None:
            raise ValueError("a loop with digital control (control_rate) needs a fixed-step "
                             "integrator (method 'rk4', 'exp-motor' or 'dopri8'), which holds the "
                             "command; found none held (an adaptive method?)")
        return self.held_command[:-1], self.held_command[-1]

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


def _sampling(n: int, noise, noise_rate, control_rate, keys, control_delay: int = 0) -> dict:
    """The `SAMPLING_FIELDS` (leading size n) and static flags of `Perturbation`."""
    noise = dict(noise or {})
    unknown = sorted(set(noise) - set(NOISE_CHANNELS))
    if unknown:
        raise ValueError(f"Perturbation: noise: unknown channel(s) {unknown}; expected some "
                         f"of {', '.join(NOISE_CHANNELS)}")
    for name, v in noise.items():
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"Perturbation: noise {name}: expected a standard deviation >= 0, "
                             f"found {v}")
    for name, v in (("noise_rate", noise_rate), ("control_rate", control_rate)):
        if v is not None and not (np.isfinite(v) and v > 0):
            raise ValueError(f"Perturbation: {name}: expected a positive rate [Hz], found {v}")
    if control_delay not in (0, 1) or (control_delay and control_rate is None):
        raise ValueError(f"Perturbation: control_delay: expected 0, or 1 with a control_rate, "
                         f"found {control_delay!r}")
    noisy = any(v > 0 for v in noise.values())
    if noisy and noise_rate is None:
        raise ValueError("Perturbation: noise: expected a noise_rate [Hz] (the samples are "
                         "held for 1/noise_rate), found none")
    std = np.array([float(noise.get(k, 0.0)) for k in NOISE_CHANNELS])
    return {"noise_std": jnp.asarray(np.broadcast_to(std, (n, 7)).copy()),
            "noise_period": jnp.full(n, np.inf if noise_rate is None else 1.0 / noise_rate),
            "control_period": jnp.full(n, 0.0 if control_rate is None else 1.0 / control_rate),
            "noise_key": jnp.asarray(keys, jnp.uint32),
            "noisy": noisy, "digital": control_rate is not None,
            "control_delay": int(control_delay)}


def _check_speed_knots(st, su) -> None:
    if st.ndim != 1 or st.shape != su.shape or st.size < 2 or not np.all(np.diff(st) > 0):
        raise ValueError(f"Perturbation: speed: expected knot times (K,), K >= 2, increasing, "
                         f"and speeds of the same shape, found shapes {st.shape}, {su.shape}")
    if not (np.all(np.isfinite(su)) and np.all(su > 0)):
        raise ValueError(f"Perturbation: speed: expected positive, finite speeds [m/s], found "
                         f"{su.tolist()}")


def random_speed_profiles(n: int, seed: int, t_final: float, u_min: float, u_max: float,
                          rate: float, pieces: int) -> tuple[np.ndarray, np.ndarray]:
    """`n` seeded random piecewise-linear speed profiles on [0, `t_final`] [s].

    Knots at t_j = j·t_final/pieces, j = 0..pieces; u_0 ~ U[u_min, u_max], then
    u_{j+1} = clip(u_j + w_j·rate·Δt, u_min, u_max), w_j ~ U[−1, 1], so that every speed is
    in [u_min, u_max] [m/s] and every slope within ±`rate` [m/s²]. The draws come from
    `numpy.random.default_rng([seed, 1])` (a stream apart from the mismatch's), trajectory
    by trajectory.

    **Returns:** (knot times (pieces + 1,), speeds (n, pieces + 1)).
    """
    rng = np.random.default_rng([int(seed), 1])
    ts = np.linspace(0.0, float(t_final), int(pieces) + 1)
    us = np.empty((n, ts.size))
    us[:, 0] = rng.uniform(u_min, u_max, size=n)
    step = rate * (ts[1] - ts[0])
    for j in range(1, ts.size):
        us[:, j] = np.clip(us[:, j - 1] + rng.uniform(-1.0, 1.0, size=n) * step, u_min, u_max)
    return ts, us


def check_sampling(pert: Perturbation, dt: float, dt_save: float) -> None:
    """Check that the noise's hold time and the control period of one trajectory's (or a
    batch's, all equal) `pert` are multiples of the step `dt` [s], and that the control
    period divides `dt_save` [s] (each metric sample is a control instant).

    **Raises:** `ValueError` naming the rate, its period and the rule.
    """
    from pwapv_contract import divides

    for on, name, period in ((pert.noisy, "noise_rate", pert.noise_period),
                             (pert.digital, "control_rate", pert.control_period)):
        if not on:
            continue
        T = float(np.ravel(np.asarray(period))[0])
        if divides(dt, T) is None:
            raise ValueError(f"{name} = {1 / T:g} Hz: expected a period 1/{name} = {T:g} s "
                             f"that is a multiple of the step dt = {dt:g} s")
        if name == "control_rate" and divides(T, dt_save) is None:
            raise ValueError(f"{name} = {1 / T:g} Hz: expected a period 1/{name} = {T:g} s "
                             f"that divides dt_save = {dt_save:g} s (each metric sample is a "
                             f"control instant)")


def noise_keys(seed: int, n: int, start: int = 0) -> UInt32[Array, "n 2"]:
    """The noise keys of trajectories start..start + n − 1: fold_in(PRNGKey(seed), index)."""
    base = jax.random.PRNGKey(int(seed))
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, start + n))


def plant_field(loop, x: State, command, s_dot: ScalarLike, c: ScalarLike,
                t: ScalarLike) -> tuple[State, Pair]:
    """dx/dt of the perturbed robot under the law's output `command` (r (1,), the commanded
    torques or voltages (2,), with the current loop the rates of its integrals after the
    voltages (4,)), the target moving at `s_dot` [m/s], on curvature `c` [1/m]
    at time `t` [s]; and the commanded voltages (zeros below the actuator level).

    The plant side that `ClosedLoop` and `SoeantoLoop` share (the laws differ, the robot
    does not): the true parameters, the torque limit (dynamic level) and disturbance, the
    actuator (dead-zone and clip, `loop.applied_voltage`), the slip on ẏ1. `loop` gives the
    level, the `perturbation`, `true_plant`, the path speed (`plant.speed`), whether the
    target's s is a state (`target.designed`) and whether the integral z = ∫y1 dt of
    integral action follows y1 (`n_integral`). The controller integrates the y1 it measures,
    continuously (as a fast inner-rate integrator would, also under a zero-order hold of the
    outer law): ż = y1 + its measurement noise.
    """
    from ._closed_loop import hold_outer_integrators  # here: _closed_loop imports us

    pert, true = loop.perturbation, loop.true_plant
    n_int = loop.n_integral
    # what the true kinematics miss: the slip on ẏ1, and the noise in the integrated y1
    extra = jnp.stack([0.0, 0.0, 1.0] + [0.0] * n_int).astype(x.dtype) * pert.slip
    # the controller's integrators read the measured state
    xm = pert.measure(x) if pert.noisy and (n_int or loop.n_estimate) else x
    if n_int and pert.noisy:
        y1 = loop._kin + 2
        extra = extra.at[3].add(xm[y1] - x[y1])
    u_des = pert.speed(loop.plant.speed)[0]
    # the fixed target is no controller's: it moves at u_des(t), held or not
    s_dot = jnp.asarray(s_dot if loop.target.designed else u_des, x.dtype)
    tail = [s_dot[None]] if loop.target.designed else []
    none = jnp.zeros(2, x.dtype)
    if loop.n_estimate:  # the controller's estimates, updated from the measured state
        xm2 = xm if loop.level == "dynamic" else xm[2:x.shape[0] - loop.n_motor]
        tail.append(loop.disturbance_rates(xm2, c))
    if loop.level == "kinematic":
        x1_dot = kinematics(x[:3 + n_int], u_des, command[0], c, s_dot) + extra
        return jnp.concatenate([x1_dot, *tail]), none

    def x2_dot(T_wheel, x2):
        # the robot's mechanics under the wheel torques T_wheel, and the slip
        u, r, x1 = x2[0], x2[1], x2[2:5 + n_int]
        return jnp.concatenate([body_accelerations(true, T_wheel),
                                kinematics(x1, u, r, c, s_dot) + extra, *tail])

    d = pert.torque_disturbance(t)
    if loop.level == "dynamic":
        return x2_dot(pert.limit(command) + d, x), none
    # the command: the voltages, then the rates of the motor layer's states (`n_motor`,
    # the current loop's integrals, which end the state)
    T, u, r, core = x[:2], x[2], x[3], x.shape[0] - loop.n_motor
    V, clipped = loop.applied_voltage(command[:2])
    T_dot = motor_torque_rates(true, T, V, wheel_rates(true, u, r))
    x2d = hold_outer_integrators(loop, x2_dot(T + d, x[2:core]), clipped)
    return jnp.concatenate([T_dot, x2d, command[2:]]), command[:2]


def perturbed_field(loop, x: State, c: ScalarLike, c_dot: ScalarLike,
                    t: ScalarLike) -> tuple[State, Pair]:
    """`field_and_voltage` of a perturbed loop: the law (`loop._command`) at the measured
    state, or the held command under a zero-order hold (with the current loop acting on
    held torques, `held_motor_command`), then `plant_field`."""
    from ._closed_loop import held_motor_command  # here: _closed_loop imports us

    loop = loop.at_time(t)
    pert = loop.perturbation
    if pert.digital:
        command, s_dot = pert.command()
        command = held_motor_command(loop, x, command)
    else:
        command, s_dot = loop._command(pert.measure(x), c, c_dot)
    return plant_field(loop, x, command, s_dot, c, t)


def draw_ranges(n: int, seed: int, ranges: dict) -> dict[str, np.ndarray]:
    """Each trajectory's values of the `RANGED_FIELDS` in `ranges`, drawn uniformly.

    **Arguments:** `n`: the number of trajectories; `seed`: the sweep's seed; `ranges`:
    {field: (low, high)}, scalars [m/s] for "slip", scalars or (2,) [right, left] [N·m] for
    "torque_bias" (each wheel its own draw).

    **Returns:** {field: (n,) for "slip", (n, 2) for "torque_bias"}: field k of
    `RANGED_FIELDS` from `numpy.random.default_rng([seed, 2 + k]).uniform(low, high, size)`,
    trajectory by trajectory (the right wheel before the left), so trajectory b's values
    depend on the seed and on b only, not on n nor on how the trajectories are chunked.

    **Raises:** `ValueError` for an unknown field, or a range not finite with low <= high.
    """
    unknown = sorted(set(ranges) - set(RANGED_FIELDS))
    if unknown:
        raise ValueError(f"draw_perturbations: ranges: unknown field(s) {unknown}; expected "
                         f"some of {', '.join(RANGED_FIELDS)}")
    out = {}
    for k, name in enumerate(RANGED_FIELDS):
        if name not in ranges:
            continue
        shape = (n, 2) if name in TORQUE_FIELDS else (n,)
        lo, hi = (np.broadcast_to(np.asarray(v, float), shape[1:]) for v in ranges[name])
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f"draw_perturbations: ranges: {name}: expected finite (low, high) "
                             f"with low <= high, found {ranges[name]!r}")
        out[name] = np.random.default_rng([int(seed), 2 + k]).uniform(lo, hi, size=shape)
    return out


def draw_perturbations(n: int, seed: int, mismatch: dict[str, float], distribution: str,
                       noise: dict[str, float] | None = None, noise_rate: float | None = None,
                       control_rate: float | None = None, speed=None,
                       control_delay: int = 0, ranges: dict | None = None,
                       **fixed) -> Perturbation:
    """A batch of `n` trajectories' perturbations.

    **Arguments:**

    - `n`: the number of trajectories; `seed`: seeds the draws (`numpy.random.default_rng`).
    - `mismatch`: {parameter: value} for some of `MISMATCH_PARAMS`; with `distribution`
      "fixed" the value is every trajectory's relative error, with "uniform" it is the
      half-width w of the uniform distribution U[−w, w] from which each trajectory's error is
      drawn independently (parameters in `MISMATCH_PARAMS` order, then trajectories).
    - `noise`, `noise_rate`, `control_rate`, `control_delay`: as `Perturbation.make`;
      trajectory b's noise
      key is fold_in(PRNGKey(seed), b) (`noise_keys`).
    - `speed`: None, or (knot times (K,), speeds (n, K)) of each trajectory's u_des(t)
      (`random_speed_profiles`).
    - `ranges`: {field: (low, high)} for some of `RANGED_FIELDS`: each trajectory's value
      drawn from U[low, high] (`draw_ranges`), per wheel for the torque bias.
    - `fixed`: the other `Perturbation` fields, the same for every trajectory.

    **Returns:** a `Perturbation` with leaves of leading size `n`.

    **Raises:** `ValueError` for an unknown distribution or field, a bad range, or a field
    both fixed and drawn.
    """
    both = sorted(set(ranges or {}) & set(fixed))
    if both:
        raise ValueError(f"draw_perturbations: {both[0]}: expected a fixed value or a range "
                         f"to draw from, found both")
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
    values.update(draw_ranges(n, seed, ranges or {}))
    extra = {}
    if speed is not None:
        st, su = np.asarray(speed[0], float), np.asarray(speed[1], float)
        for b in range(n):
            _check_speed_knots(st, su[b])
        extra = {"speed_t": jnp.asarray(np.broadcast_to(st, su.shape).copy()),
                 "speed_u": jnp.asarray(su), "varying_speed": True}
    else:
        extra = {"speed_t": jnp.asarray(np.tile([0.0, 1.0], (n, 1))),
                 "speed_u": jnp.zeros((n, 2))}
    return Perturbation(**{k: jnp.asarray(v, dtype=float) for k, v in values.items()},
                        **_sampling(n, noise, noise_rate, control_rate,
                                    noise_keys(seed, n), control_delay), **extra)

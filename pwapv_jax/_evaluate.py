"""Batched closed-loop evaluation: per-trajectory metrics, vmapped in fixed-size chunks.

One trajectory is simulated by fixed-step RK4 in `lax.scan` (the fast path; diffrax is the
reference, `_integrate.solve_reference`); its metrics are accumulated while it runs, so
nothing of the size of the trajectory is kept. `trajectory_metrics` handles ONE (initial
condition, profile) pair; `evaluate` vmaps it over fixed-size chunks, padding the last chunk
by repeating a valid member, so that one compiled executable serves every chunk.

Speed (measured, see README): the loop depends on time only through the curvature, so a chunk
evaluates [c, ċ] at each block's RK4 stage times once per profile it uses and shares them
(`ClosedLoop.field`); the law avoids batched `dot_general` and gathers (`_controller._mm`,
`_select`), which XLA cannot fuse on a CPU; and on a CPU each kernel runs on about one core,
so a chunk is best split over one device per core (`split_host_cpu` and a `mesh`).

**Metrics** (sampled every `dt_save` seconds, at t_k = k·dt_save, k = 0..n; the peaks at
every integration step instead):

- `failed`: a state or input was NaN or inf at some sample. A failed trajectory is never
  `converged`, and it is kept (never dropped) with its other metrics as computed (often NaN).
- `converged`: not failed, and |θ| ≤ `theta_tol`, |y1| ≤ `pos_tol` (and |s1| ≤ `pos_tol` if
  `include_s1`, default `_metrics.INCLUDE_S1`) at every sample with t_k ≥ t_final − `window`.
  θ is wrapped into (−π, π].
- `settling_time` [s]: the first sample time after which the tolerance holds until t_final;
  NaN if it does not hold at t_final.
- `theta_final` [rad]: θ(t_final) wrapped into (−π, π]; `s1_final` [m], `y1_final` [m]:
  s1(t_final), y1(t_final) (signed; one unit each, instead of a norm mixing rad and m).
- `peak_r` [rad/s]: max |r| (the applied r_des at the kinematic level, the state r
  otherwise); `peak_T` [N·m]: max over wheels of |T| (the applied torques at the dynamic
  level, the torque states at the actuator level; NaN at the kinematic level); `peak_V` [V]:
  max over wheels of the applied |V| (after the dead-zone and the clip; actuator level only,
  NaN otherwise). Maxima over the state at the start of every integration step of `dt`,
  t_j = j·dt, j = 0..N−1, and the final state at t_N = t_final (so t = 0 and t_final
  included; not over the stages or exp-motor's sub-steps inside a step). Under a zero-order
  hold the inputs are those applied over the step from t_j (the held command), under noise
  the law's at the step's measured state. They are folded into the scan's carry step by step
  (nothing per step is stored); the law they read is the one the step's first stage
  evaluates at the same state, which XLA can compute once for both.
- `energy`: ∫ ‖input‖² dt over the level's inputs (r_des², T_R² + T_L² or V_R² + V_L²),
  trapezoid rule on the samples; units rad²/s, N²·m²·s or V²·s (`ENERGY_UNITS`).
- `switches`: number of samples whose PWAPV region differs from the previous sample's.
- `saturation_time` [s]: dt_save × number of samples k < n at which the voltage clip is
  active (0 unless saturation is on).

**Precision:** `dtype="float64"` needs JAX's x64 mode; without it `evaluate` and
`validate_dtype` raise `ValueError` (JAX would silently compute in float32). The library never
switches x64 on: the application does, once, at start-up (`pwapv._startup.enable_x64`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from pwapv_contract import divides

from ._closed_loop import ClosedLoop
from ._controller import wrap_angle
from ._custom_types import Scalar, State
from ._integrate import (
    at_sample,
    curvature_at,
    fixed_step,
    fixed_step_at,
    FIXED_STEP_METHODS,
    held_steps,
    hold_buffer,
    sampled,
    split_at_knots,
    step_knots,
)
from ._metrics import HEADINGS, INCLUDE_S1, SETTLE_POS, SETTLE_THETA, SETTLE_WINDOW
from ._paths import CurvatureProfile
from ._perturb import check_sampling


# Shape aliases of this module (B = batch size, d = width of the given initial conditions).
BatchInit = Float[Array, "B d"]
BatchIndex = Int[Array, " B"]

METRICS = ("failed", "converged", "settling_time", "theta_final", "s1_final", "y1_final",
           "peak_r", "peak_T", "peak_V", "energy", "switches", "saturation_time")
DTYPES = ("float64", "float32")
# units of `energy` (∫ ‖input‖² dt) per level, in UDUNITS syntax
ENERGY_UNITS = {"kinematic": "rad2 s-1", "dynamic": "N2 m2 s", "actuator": "V2 s"}

# Default convergence definition: the settling tolerance of `_metrics` (|θ| ≤ 0.05 rad,
# |s1|, |y1| ≤ 0.02 m), held over the last 20 s of the horizon.


class EvalSettings(eqx.Module):
    """Horizon, RK4 step and the convergence definition of a batch evaluation.

    **Fields:**

    - `dt`: () RK4 step [s].
    - `theta_tol`: () heading tolerance [rad]; `pos_tol`: () position tolerance [m].
    - `window`: () the tolerance must hold over [t_final − window, t_final], in s.
    - `n_save` (static): number of metric samples after t = 0.
    - `save_every` (static): RK4 steps between samples (dt_save = save_every·dt).
    - `method` (static): the fixed-step method, "rk4", "exp-motor" or "dopri8"
      (`_integrate.FIXED_STEP_METHODS`).
    - `include_s1` (static): whether s1 must settle too (it cannot shrink on straight segments
      when behind the target; see findings, so the strict definition is a choice); default
      `_metrics.INCLUDE_S1`.
    - `heading` (static): the angle that `theta_tol` bounds, one of `HEADINGS`: "body" (the
      heading error θ, default) or "course" (the course over the ground relative to the
      path, atan2(u·sin θ + d, u·cos θ) with the lateral slip d: under a slip the robot
      must hold θ = −asin(d/u) to keep y1 constant, so θ itself cannot settle at 0).
    """

    dt: Scalar
    theta_tol: Scalar
    pos_tol: Scalar
    window: Scalar
    n_save: int = eqx.field(static=True)
    save_every: int = eqx.field(static=True)
    include_s1: bool = eqx.field(static=True, default=INCLUDE_S1)
    method: str = eqx.field(static=True, default="rk4")
    heading: str = eqx.field(static=True, default="body")

    def __check_init__(self):
        for name in ("dt", "theta_tol", "pos_tol", "window"):
            if jnp.shape(getattr(self, name)) != ():
                raise ValueError(f"EvalSettings.{name}: expected a scalar, found shape "
                                 f"{jnp.shape(getattr(self, name))}")
        if self.method not in FIXED_STEP_METHODS:
            raise ValueError(f"EvalSettings.method: expected one of "
                             f"{', '.join(FIXED_STEP_METHODS)}, found {self.method!r}")
        if self.heading not in HEADINGS:
            raise ValueError(f"EvalSettings.heading: expected one of {', '.join(HEADINGS)}, "
                             f"found {self.heading!r}")
        if self.n_save < 1 or self.save_every < 1:
            raise ValueError(f"EvalSettings: expected n_save >= 1 and save_every >= 1, found "
                             f"{self.n_save} and {self.save_every}")

    @classmethod
    def make(cls, t_final: float, dt: float = 0.05, dt_save: float = 0.5,
             theta_tol: float = SETTLE_THETA, pos_tol: float = SETTLE_POS,
             window: float | None = None, include_s1: bool = INCLUDE_S1,
             method: str = "rk4", heading: str = "body") -> EvalSettings:
        """Build from seconds, checking that `dt` divides `dt_save` and `dt_save` divides
        `t_final`.

        **Arguments:** `t_final` horizon [s]; `dt` RK4 step [s]; `dt_save` metric sampling
        interval [s]; `theta_tol` [rad], `pos_tol` [m], `window` [s], `include_s1`,
        `heading`: the convergence definition (module docstring, the fields); `window` None
        means min(20 s, t_final).

        **Raises:** `ValueError` naming the offending value.
        """
        for name, value in (("t_final", t_final), ("dt", dt), ("dt_save", dt_save),
                            ("theta_tol", theta_tol), ("pos_tol", pos_tol)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, found {value}")
        if window is None:
            window = min(SETTLE_WINDOW, t_final)
        if not (math.isfinite(window) and 0 <= window <= t_final):
            raise ValueError(f"window: expected 0 <= window <= t_final = {t_final}, found "
                             f"{window}")
        save_every = divides(dt, dt_save)
        if save_every is None:
            raise ValueError(f"dt: expected a step that divides dt_save = {dt_save}, found "
                             f"{dt}")
        n_save = divides(dt_save, t_final)
        if n_save is None:
            raise ValueError(f"dt_save: expected an interval that divides t_final = "
                             f"{t_final}, found {dt_save}")
        return cls(dt=jnp.asarray(float(dt)), theta_tol=jnp.asarray(float(theta_tol)),
                   pos_tol=jnp.asarray(float(pos_tol)), window=jnp.asarray(float(window)),
                   n_save=n_save, save_every=save_every, include_s1=bool(include_s1),
                   method=method, heading=heading)

    @property
    def dt_save(self) -> Scalar:
        """Sampling interval of the metrics [s]."""
        return self.save_every * self.dt

    @property
    def t_final(self) -> Scalar:
        """End of the horizon [s] (the start is 0)."""
        return self.n_save * self.save_every * self.dt


class Metrics(eqx.Module):
    """Metrics of one trajectory (scalars) or of a batch (arrays of shape (B,)).

    Field meanings and units are in the module docstring; every field is named in `METRICS`.
    """

    failed: jax.Array
    converged: jax.Array
    settling_time: jax.Array
    theta_final: jax.Array
    s1_final: jax.Array
    y1_final: jax.Array
    peak_r: jax.Array
    peak_T: jax.Array
    peak_V: jax.Array
    energy: jax.Array
    switches: jax.Array
    saturation_time: jax.Array

    def to_numpy(self) -> dict[str, np.ndarray]:
        """The metrics as a dict of numpy arrays, keyed as `METRICS`."""
        return {k: np.asarray(getattr(self, k)) for k in METRICS}


def full_initial_state(loop: ClosedLoop, x0: State, profile: CurvatureProfile) -> State:
    """The level's full initial state from a (3,), (5,) or full-size `x0`.

    (3,) is [θ, s1, y1] (higher states at their desired values, `ClosedLoop.initial_state`);
    at the actuator level (5,) is [u, r, θ, s1, y1] with the torques started at T_des (and
    the current loop's integrals at 0), so that the ROC can also range over the velocity
    states.
    """
    if loop.level == "actuator" and x0.shape == (5,):
        loop = loop.at_time(0.0)  # a speed profile's u_des(0) (else the loop itself)
        # the integral (with integral action) starts at z = 0, a designed target at s = 0
        x0 = jnp.concatenate([x0, jnp.zeros(loop.n_integral + loop.target.designed,
                                            x0.dtype)])
        c, c_dot = loop.curvature_at(0.0, x0, profile)
        x0 = jnp.concatenate([x0, jnp.zeros(loop.n_estimate, x0.dtype)])  # δ̂ starts at 0
        return jnp.concatenate([loop.torque_law(x0, c, c_dot), x0,
                                jnp.zeros(loop.n_motor, x0.dtype)]).astype(x0.dtype)
    return loop.initial_state(x0, profile).astype(x0.dtype)


class _Sample(eqx.Module):
    """What the metrics need of one sample (scalars, or (B,) under `vmap`).

    **Fields:** `ok`: the convergence tolerance holds; `finite`: state and inputs are finite;
    `r`, `T`, `V`: the peaks' values at the sample (`_peaks`); `power`: ‖input‖²;
    `region`: the PWAPV region index; `clipped`: whether the voltage clip is active.
    """

    ok: jax.Array
    finite: jax.Array
    r: jax.Array
    T: jax.Array
    V: jax.Array
    power: jax.Array
    region: jax.Array
    clipped: jax.Array


def _peaks(loop: ClosedLoop, x, c, c_dot, inputs=None):
    """(|r| [rad/s], max |T| [N·m], max applied |V| [V]) at state `x`, curvature `c` [1/m]
    and rate `c_dot`: r is the state r, or at the kinematic level the applied r_des (under a
    hold the held one); T the state's torques at the actuator level, the applied ones at the
    dynamic level, NaN at the kinematic level; V NaN below the actuator level. `inputs`:
    `loop.outputs_at(x, c, c_dot)[0]` if already computed (else computed, except at the
    actuator level's r and T, which are states)."""
    nan = jnp.full((), jnp.nan, x.dtype)

    def applied():
        return loop.outputs_at(x, c, c_dot)[0] if inputs is None else inputs

    if loop.level == "kinematic":
        return jnp.abs(applied()[0]), nan, nan
    r = jnp.abs(x[loop.state_names.index("r")])
    if loop.level == "dynamic":
        return r, jnp.max(jnp.abs(applied())), nan
    return r, jnp.max(jnp.abs(x[:2])), jnp.max(jnp.abs(applied()))


def _course(loop: ClosedLoop, x, theta):
    """The robot's course over the ground relative to the path [rad] at state `x` with
    heading error `theta`: atan2(u·sin θ + d, u·cos θ), u the forward speed (u_des at the
    kinematic level), d the perturbation's lateral slip [m/s] (θ itself without one)."""
    if loop.perturbation is None:
        return theta
    u = (loop._speed()[0] if loop.level == "kinematic"
         else x[loop.state_names.index("u")])
    d = loop.perturbation.slip.astype(x.dtype)
    return jnp.arctan2(u * jnp.sin(theta) + d, u * jnp.cos(theta))


def _sample(loop: ClosedLoop, settings: EvalSettings, x, c, c_dot) -> _Sample:
    """The `_Sample` of state `x` at curvature `c` [1/m] and rate `c_dot`."""
    inputs, _, region, clipped = loop.outputs_at(x, c, c_dot)
    x1 = loop.kinematic_state(x)
    theta = wrap_angle(x1[0])
    if settings.heading == "course":
        theta = _course(loop, x, theta)
    ok = (jnp.abs(theta) <= settings.theta_tol) & (jnp.abs(x1[2]) <= settings.pos_tol)
    if settings.include_s1:
        ok = ok & (jnp.abs(x1[1]) <= settings.pos_tol)
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(inputs))
    r, T, V = _peaks(loop, x, c, c_dot, inputs)
    return _Sample(ok=ok, finite=finite, r=r, T=T, V=V, power=jnp.sum(inputs ** 2),
                   region=region, clipped=clipped)


class _Carry(eqx.Module):
    """The running metrics of one trajectory after sample k (the state of the block scan).

    **Fields:** `x`: the state; `region`, `power`: those of sample k (for `switches` and the
    trapezoid of `energy`); `finite`: every sample so far was finite; `last_bad`: the last
    sample index at which the tolerance failed (−1 if none); `window_ok`: the tolerance held
    at every sample so far inside the window; `peak_r`, `peak_T`, `peak_V`: as the metrics
    of the same names over every step so far (`_run_block`); `energy`, `switches`: as the
    metrics of the same names so far; `sat`: number of clipped samples
    before k (`saturation_time` = sat·dt_save); `held`: the zero-order hold's buffer
    (`_integrate.at_sample`; zeros without a hold).
    """

    x: jax.Array
    region: jax.Array
    power: jax.Array
    finite: jax.Array
    last_bad: jax.Array
    window_ok: jax.Array
    peak_r: jax.Array
    peak_T: jax.Array
    peak_V: jax.Array
    energy: jax.Array
    switches: jax.Array
    sat: jax.Array
    held: jax.Array


# One trajectory runs as n_save blocks of save_every RK4 steps. Block k takes sample k (at
# its start, t_k = k·save_every·dt) in the same computation as its first RK4 step, whose first
# stage evaluates the law at the same state and curvature: XLA's common-subexpression pass
# then computes the law once for both (the metrics are fused into the step). Sample n (at
# t_final) is taken after the last block. With the fixed target the curvature is exogenous,
# so [c, ċ] at a block's 2·save_every + 1 stage times (`_block_stages`) is computed apart from
# the state: per profile, not per trajectory, in a batch (`_chunk_fn`). With a designed
# target c = c(s) depends on the state, and each trajectory reads its own profile (`stages`
# is then None). `_start`, `_advance` and `_finish` are the per-trajectory parts.
# Whether block k's first RK4 step is taken out of the step scan, into the computation of
# sample k, so that XLA computes their common law once: it saves one law evaluation in
# 4·save_every + 1 (the time saved was within the shared machine's noise, README "Evaluation
# speed"). At the kinematic level the peeled step makes XLA's rounding depend on the chunk's
# width (one trajectory in 23 differed in the last bit), which would end the byte-identical
# sweep files across chunk sizes and device counts; the dynamic and actuator levels already
# differ there at 1e-13 (tests/test_sharding.py).
_PEEL_FIRST_STEP = {"kinematic": False, "dynamic": True, "actuator": True}


def _block_times(k, settings: EvalSettings, dtype):
    """The stage times (2·k·save_every + s)·dt/2, s = 0..2·save_every, of block k [s]: the
    steps' starts are the even ones (one formula, so that the stage rows and the knot rows
    round the times alike)."""
    half = settings.dt.astype(dtype) / 2
    return (2 * k * settings.save_every + jnp.arange(2 * settings.save_every + 1)
            ).astype(dtype) * half


def _block_stages(profile: CurvatureProfile, k, settings: EvalSettings, dtype,
                  timed: bool = False) -> Float[Array, "S 2"]:
    """[c, ċ] at the stage times of block k (`_block_times`; k = n_save gives sample n's
    time t_final as row 0); `timed`: rows [c, ċ, t], for a perturbed loop, whose torque
    disturbance reads the time."""
    ts = _block_times(k, settings, dtype)
    rows = curvature_at(profile, ts)
    return jnp.concatenate([rows, ts[:, None]], axis=1) if timed else rows


def _block_knots(profile: CurvatureProfile, k, settings: EvalSettings, dtype
                 ) -> Float[Array, "n 4"]:
    """`step_knots` of block k's save_every steps."""
    return step_knots(profile, _block_times(k, settings, dtype)[:-1:2],
                      settings.dt.astype(dtype))


def _timed(loop) -> bool:
    """Whether `loop` simulates a perturbed robot (its field reads the time)."""
    return getattr(loop, "perturbation", None) is not None


def _start(loop: ClosedLoop, settings: EvalSettings, x0: State, profile: CurvatureProfile
           ) -> _Carry:
    """The metrics carry before sample 0, from `x0` as `trajectory_metrics` takes it."""
    x0 = full_initial_state(loop, x0, profile)
    dtype = x0.dtype
    zero = jnp.zeros((), dtype)
    low = jnp.full((), -jnp.inf, dtype)  # the peaks are maxima: sample 0 replaces it
    # region: any value of the right type (sample 0 counts no switch); any loop (the
    # baseline's too) gives its type through `outputs_at`
    c0, rate0 = loop.curvature_at(zero, x0, profile)
    probe = at_sample(loop, x0, zero, settings.dt, c0, rate0)[0] if sampled(loop) else loop
    region = jnp.zeros((), jax.eval_shape(probe.outputs_at, x0, c0, rate0)[2].dtype)
    return _Carry(x=x0, region=region, power=zero,
                  finite=jnp.asarray(True), last_bad=jnp.asarray(-1), window_ok=jnp.asarray(True),
                  peak_r=low, peak_T=low, peak_V=low, energy=zero,
                  switches=jnp.asarray(0, jnp.int32), sat=jnp.asarray(0, jnp.int32),
                  held=hold_buffer(loop, dtype))


def _take(settings: EvalSettings, c: _Carry, s: _Sample, k) -> _Carry:
    """The carry `c` (samples before k) updated with sample k, `s` (the state is kept)."""
    dtype = c.x.dtype
    dt_s = settings.save_every * settings.dt.astype(dtype)
    window_start = settings.t_final.astype(dtype) - settings.window.astype(dtype)
    first = k == 0
    return _Carry(
        x=c.x, region=s.region, power=s.power, finite=c.finite & s.finite,
        last_bad=jnp.where(s.ok, c.last_bad, k),
        window_ok=c.window_ok & jnp.where(k * dt_s >= window_start, s.ok, True),
        peak_r=jnp.maximum(c.peak_r, s.r), peak_T=jnp.maximum(c.peak_T, s.T),
        peak_V=jnp.maximum(c.peak_V, s.V),
        # trapezoid over [t_{k-1}, t_k]
        energy=jnp.where(first, c.energy, c.energy + dt_s / 2 * (c.power + s.power)),
        switches=c.switches + (~first & (s.region != c.region)).astype(jnp.int32),
        # left Riemann sum: sample n (t_final) opens no interval
        sat=c.sat + jnp.where(k < settings.n_save, s.clipped.astype(jnp.int32), 0),
        held=c.held,
    )


def _advance(loop: ClosedLoop, settings: EvalSettings, c: _Carry, stages, k,
             profile: CurvatureProfile | None = None, batch_axis: str | None = None,
             knots=None) -> _Carry:
    """Block k: sample k at the block's start, then save_every RK4 steps on the block's
    `stages` (S, 2) and `knots` (save_every, 4) (`_block_stages`, `_block_knots`; None: no
    step splits at a knot); with a designed target `stages` is None and the steps read
    `profile` at the state's s. `batch_axis`: the vmap's axis name over the chunk
    (`fixed_step_at`).

    A block with a knot of c(t) inside one of its steps runs the steps that split there;
    the others, nearly all, run steps without that branch (`_integrate.split_at_knots`: a
    `lax.cond` per step cost about 20 % of the kinematic level's time, one per block
    nothing measurable; README "RK4 across the knots of c(t)")."""
    dtype = c.x.dtype
    dt = settings.dt.astype(dtype)
    se = settings.save_every
    method = settings.method
    if stages is None:  # each step reads c(s) of its state: data are the steps' start times
        def step_on_profile(lp, y, t):
            return fixed_step(lp, profile, t, y, dt, method, batch_axis)

        def row_of_state(y, t):
            return (*loop.curvature_at(t, y, profile), t)

        return _run_block(loop, settings, c, k, (k * se + jnp.arange(se)).astype(dtype) * dt,
                          step_on_profile, row_of_state, False)
    # data: the rows t, t + dt/2, t + dt of each step ([c, ċ] or [c, ċ, t]) and its knot row
    rows = stages[2 * np.arange(se)[:, None] + np.arange(3)]

    def row(y, d):
        st = d[0][0]
        return st[0], st[1], (st[2] if st.shape[-1] > 2 else None)

    def step(lp, y, d):
        return fixed_step_at(lp, y, dt, d[0], method, batch_axis, d[1])

    def run(cc, split):
        return _run_block(loop, settings, cc, k, (rows, knots if split else None), step, row,
                          _PEEL_FIRST_STEP[loop.level])

    if knots is None:
        return run(c, False)
    return split_at_knots(knots, dt, batch_axis, run, c)


def _run_block(loop: ClosedLoop, settings: EvalSettings, c: _Carry, k, data, step, row,
               peel: bool) -> _Carry:
    """`_advance`'s block k: sample k, then the steps `step(lp, y, d)` (one step of the loop
    `lp` from state y) over `data` (leading axis save_every); `row(y, d)`: (c, ċ, t) at the
    step's start; `peel` (static): the first step taken beside the sample
    (`_PEEL_FIRST_STEP`). The peaks are also taken at each step's start state (`_peaks`, in
    the same computation as the step, whose first stage evaluates the same law there, which XLA
    can compute once)."""
    x = c.x
    dt = settings.dt.astype(x.dtype)
    first = jax.tree.map(lambda a: a[0], data)
    c0, rate0, t0 = row(x, first)
    if sampled(loop):  # noise or a zero-order hold: samples held over the steps
        j0 = k * settings.save_every
        lp = at_sample(loop, x, t0, dt, c0, rate0, j0, c.held)[0]
        c = _take(settings, c, _sample(lp, settings, x, c0, rate0), k)
        x, h, pk = held_steps(loop, x, dt, j0 + jnp.arange(settings.save_every), data, step,
                              row, c.held, _peaks,
                              (c.peak_r, c.peak_T, c.peak_V))
        return eqx.tree_at(lambda cc: (cc.x, cc.held, cc.peak_r, cc.peak_T, cc.peak_V), c,
                           (x, h, *pk))
    c = _take(settings, c, _sample(loop, settings, x, c0, rate0), k)
    if peel:  # the first step beside the sample: its first stage is the sample's law
        x = step(loop, x, first)
        data = jax.tree.map(lambda a: a[1:], data)
    pk = (c.peak_r, c.peak_T, c.peak_V)
    if settings.save_every > int(peel):
        def body(carry, d):
            y, p = carry
            cc, rr = row(y, d)[:2]
            return (step(loop, y, d), jax.tree.map(jnp.maximum, p, _peaks(loop, y, cc, rr))
                    ), None

        (x, pk), _ = jax.lax.scan(body, (x, pk), data)
    return eqx.tree_at(lambda cc: (cc.x, cc.peak_r, cc.peak_T, cc.peak_V), c, (x, *pk))


def _finish(loop: ClosedLoop, settings: EvalSettings, c: _Carry, c_end, rate_end) -> Metrics:
    """The `Metrics` of a carry after the last block, with sample n taken at curvature
    `c_end` and rate `rate_end` (those at t_final)."""
    if sampled(loop):  # the samples a step from t_final would hold
        t_end = settings.t_final.astype(c.x.dtype)
        loop = at_sample(loop, c.x, t_end, settings.dt.astype(c.x.dtype), c_end, rate_end,
                         settings.n_save * settings.save_every, c.held)[0]
    c = _take(settings, c, _sample(loop, settings, c.x, c_end, rate_end), settings.n_save)
    dtype = c.x.dtype
    n = settings.n_save
    x1 = loop.kinematic_state(c.x)
    failed = ~c.finite
    settled_at_end = c.last_bad < n
    dt_s = settings.save_every * settings.dt.astype(dtype)
    settling = jnp.where(settled_at_end & ~failed, (c.last_bad + 1) * dt_s,
                         jnp.nan).astype(dtype)
    return Metrics(
        failed=failed, converged=~failed & c.window_ok & settled_at_end,
        settling_time=settling, theta_final=wrap_angle(x1[0]), s1_final=x1[1],
        y1_final=x1[2], peak_r=c.peak_r, peak_T=c.peak_T,
        peak_V=c.peak_V, energy=c.energy, switches=c.switches,
        saturation_time=c.sat * dt_s,
    )


def _end_curvature(loop: ClosedLoop, settings: EvalSettings, x: State,
                   profile: CurvatureProfile):
    """[c, ċ] at t_final for sample n: from the state's s with a designed target, else at
    the time computed as the stage tables compute it (the same rounding)."""
    if loop.target.designed:
        t_final = settings.n_save * (settings.save_every * settings.dt.astype(x.dtype))
        return loop.curvature_at(t_final, x, profile)
    row = _block_stages(profile, settings.n_save, settings, x.dtype)[0]
    return row[0], row[1]


def trajectory_metrics(loop: ClosedLoop, profile: CurvatureProfile, x0: State,
                       settings: EvalSettings) -> Metrics:
    """Simulate ONE trajectory by RK4 from t = 0 and return its `Metrics` (scalars).

    **Arguments:**

    - `loop`: the closed loop (its level sets the state layout).
    - `profile`: the curvature profile c(t).
    - `x0`: (3,) [θ, s1, y1], (5,) [u, r, θ, s1, y1] at the actuator level, or the full state
      (see `full_initial_state`); its dtype is the dtype of the computation.
    - `settings`: horizon, step and convergence definition.

    Batch with `jax.vmap` at the call site, or use `evaluate`, which computes the same
    numbers with the curvature evaluated once per profile of the batch.
    """
    carry = _start(loop, settings, x0, profile)
    dtype = carry.x.dtype

    def block(c, k):
        if loop.target.designed:
            return _advance(loop, settings, c, None, k, profile), None
        return _advance(loop, settings, c, _block_stages(profile, k, settings, dtype,
                                                         _timed(loop)), k, profile,
                        knots=_block_knots(profile, k, settings, dtype)), None

    carry, _ = jax.lax.scan(block, carry, jnp.arange(settings.n_save))
    return _finish(loop, settings, carry, *_end_curvature(loop, settings, carry.x, profile))


# ---- batches ----------------------------------------------------------------------------


class ProfileBatch(eqx.Module):
    """P curvature profiles with the same number of knots, stacked for `vmap`.

    (`CurvatureProfile` itself accepts only 1-D knots.)

    **Fields:** `t`: (P, K) knot times [s]; `c`: (P, K) curvatures [1/m].
    """

    t: Float[Array, "P K"]
    c: Float[Array, "P K"]

    def __check_init__(self):
        if jnp.ndim(self.t) != 2 or jnp.shape(self.t) != jnp.shape(self.c):
            raise ValueError(f"ProfileBatch: expected 't' and 'c' of the same shape (P, K), "
                             f"found {jnp.shape(self.t)} and {jnp.shape(self.c)}")

    @property
    def size(self) -> int:
        """Number of profiles P."""
        return int(jnp.shape(self.t)[0])

    def __getitem__(self, i) -> CurvatureProfile:
        """Profile `i` (an integer or a traced integer) as a `CurvatureProfile`."""
        return CurvatureProfile(self.t[i], self.c[i])


def stack_profiles(profiles: list[CurvatureProfile]) -> ProfileBatch:
    """Stack profiles with the same number of knots into a `ProfileBatch`.

    **Raises:** `ValueError` if the knot counts differ (they could not be vmapped together).
    """
    sizes = sorted({int(np.shape(p.t)[0]) for p in profiles})
    if len(sizes) != 1:
        raise ValueError(f"stack_profiles: expected profiles with the same number of knots, "
                         f"found knot counts {sizes}")
    return ProfileBatch(jnp.stack([jnp.asarray(p.t) for p in profiles]),
                        jnp.stack([jnp.asarray(p.c) for p in profiles]))


# The axis name of the vmap over a chunk's trajectories: exp-motor branches for the chunk
# (`_integrate._exp_motor`), each trajectory's result the same as alone up to rounding.
_CHUNK = "chunk"


def _chunk_fn(loop: ClosedLoop, profiles: ProfileBatch, settings: EvalSettings,
              x0s: BatchInit, pidx: BatchIndex, perts=None) -> Metrics:
    """`trajectory_metrics` of every pair of a chunk, with the stage curvatures of each block
    evaluated once per profile of `profiles` (those the chunk uses) and shared.

    The replicated arguments (loop, profiles, settings) come first and the batched ones
    (x0s, pidx, and `perts`, a batched `Perturbation` or None) last: the order
    `_sharding.shard_batch_fn` takes. Each trajectory runs `loop.perturbed(perts[b])`.

    A chunk whose pairs all use one profile (`profiles` of size 1: the sweep's, the tuner's
    and the benchmarks' pair orders, profile-major, give that whenever the chunk size
    divides the number of initial conditions) gives the law its stage rows unbatched, so
    that the curvature-only part of the law (Q(c)⁻¹, dP1/dc) is computed once for the chunk
    instead of once per trajectory (measured 15 % less time at the actuator level, 22 % at
    the kinematic level, README "Evaluation speed"). The two forms agree to rounding, not
    bit for bit.
    """
    dtype = x0s.dtype
    timed = perts is not None
    shared = profiles.size == 1

    def at(b_pert):  # the loop of one trajectory
        return loop if b_pert is None else loop.perturbed(b_pert)

    def block(carry, k):
        if loop.target.designed:  # c(s) is per trajectory: nothing to share
            carry = jax.vmap(lambda ci, i, q: _advance(at(q), settings, ci, None, k,
                                                       profiles[i], _CHUNK),
                             axis_name=_CHUNK)(carry, pidx, perts)
            return carry, None
        stages, knots = jax.vmap(lambda t, c: (
            _block_stages(CurvatureProfile(t, c), k, settings, dtype, timed),
            _block_knots(CurvatureProfile(t, c), k, settings, dtype)))(profiles.t, profiles.c)
        if shared:  # one profile: its rows enter unbatched (see `_chunk_fn`'s docstring)
            carry = jax.vmap(lambda ci, q: _advance(at(q), settings, ci, stages[0], k,
                                                    batch_axis=_CHUNK, knots=knots[0]),
                             axis_name=_CHUNK)(carry, perts)
            return carry, None
        carry = jax.vmap(lambda ci, i, q: _advance(at(q), settings, ci, stages[i], k,
                                                   batch_axis=_CHUNK, knots=knots[i]),
                         axis_name=_CHUNK)(carry, pidx, perts)
        return carry, None

    carry = jax.vmap(lambda x0, i, q: _start(at(q), settings, x0, profiles[i]))(x0s, pidx,
                                                                                perts)
    carry, _ = jax.lax.scan(block, carry, jnp.arange(settings.n_save))
    return jax.vmap(lambda ci, i, q: _finish(at(q), settings, ci, *_end_curvature(
        at(q), settings, ci.x, profiles[i])))(carry, pidx, perts)


# JAX's jit cache (keyed on the static parts: the loop's config, the settings' step counts)
# holds the executables; `jax.monitoring` counts the traces in the tests.
_chunk_jit = eqx.filter_jit(_chunk_fn)


def check_dtype(dtype: str) -> None:
    """Check that computations in `dtype` ("float64" or "float32") are possible as asked.

    **Raises:** `ValueError` for an unknown dtype, or for "float64" while JAX's x64 mode is
    off (JAX would silently compute in float32 instead).
    """
    if dtype not in DTYPES:
        raise ValueError(f"dtype: expected one of {DTYPES}, found {dtype!r}")
    if dtype == "float64" and jax.dtypes.canonicalize_dtype(jnp.float64) != np.float64:
        raise ValueError(
            "dtype = 'float64' needs JAX's 64-bit mode, which is off: enable it before any JAX "
            "computation (jax.config.update(\"jax_enable_x64\", True) or JAX_ENABLE_X64=1; "
            "the pwapv command does it at start-up), or ask for dtype = 'float32'")


def cast_tree(tree, dtype):
    """Cast every floating-point array leaf of `tree` to `dtype` (integers are kept)."""
    def cast(a):
        if eqx.is_array(a) and jnp.issubdtype(a.dtype, jnp.floating):
            return a.astype(dtype)
        return a

    return jax.tree.map(cast, tree)


def _checked_pairs(profiles: ProfileBatch, x0s, profile_index) -> tuple[np.ndarray, np.ndarray]:
    """`evaluate`'s pairs as numpy, checked: (B, d) initial conditions and (B,) profile
    indices in [0, P). **Raises:** `ValueError` naming the shape or range found."""
    x0s = np.asarray(x0s, dtype=float)
    pidx = np.asarray(profile_index)
    if x0s.ndim != 2 or pidx.shape != (x0s.shape[0],):
        raise ValueError(f"evaluate: expected x0s of shape (B, d) and profile_index of shape "
                         f"(B,), found {x0s.shape} and {pidx.shape}")
    if not isinstance(profiles, ProfileBatch):
        raise ValueError(f"evaluate: expected a ProfileBatch (see stack_profiles), found "
                         f"{type(profiles).__name__}")
    n_prof = profiles.size
    if pidx.size and (pidx.min() < 0 or pidx.max() >= n_prof):
        raise ValueError(f"profile_index: expected integers in [0, {n_prof - 1}], found "
                         f"range [{pidx.min()}, {pidx.max()}]")
    return x0s, pidx


def _per_pair_perturbations(loop: ClosedLoop, perturbations, B: int, settings: EvalSettings):
    """`(loop, perturbations)` with the perturbation, if any, as a batch of B (a loop already
    perturbed, `loop.perturbed(p)`, gives its robot to every pair), checked against the
    step grid. **Raises:** `ValueError` for a perturbation both on the loop and per pair, or
    a batch of another size."""
    if _timed(loop):  # loop.perturbed(p): the same robot for every pair
        if perturbations is not None:
            raise ValueError("evaluate: expected the perturbation either on the loop "
                             "(loop.perturbed(p), the same for every pair) or per pair "
                             "(perturbations=), found both")
        if loop.perturbation.size is not None:
            raise ValueError(f"evaluate: expected one trajectory's values on a perturbed "
                             f"loop, found a batch of size {loop.perturbation.size}; pass a "
                             f"batch as perturbations=")
        loop, perturbations = loop.perturbed(None), loop.perturbation.repeat(B)
    if perturbations is not None and perturbations.size != B:
        raise ValueError(f"evaluate: expected perturbations for the B = {B} pairs, found "
                         f"{perturbations.size}")
    if perturbations is not None and B and (perturbations.noisy or perturbations.digital):
        # held samples: periods on the step grid, each metric sample a control instant
        check_sampling(perturbations[0], float(settings.dt), float(settings.dt_save))
    return loop, perturbations


def _chunk_plan(pidx: np.ndarray, chunk_size: int, call_size: int
                ) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """Each chunk's pairs padded to `call_size` (`sels`), the profiles each uses (`used`) and
    the largest such count over all chunks (`n_used`).

    Each call carries only the profiles its pairs use, padded to the largest count over ALL
    chunks (so that one executable serves every chunk, and a resumed run is the same
    computation as an uninterrupted one). Padded with the chunk's first pair (a valid
    member, with a profile the chunk already uses: a chunk of one profile stays one,
    whatever the device count).
    """
    B = pidx.shape[0]
    sels = [np.where(np.arange(j * chunk_size, j * chunk_size + call_size)
                     < min((j + 1) * chunk_size, B),
                     np.arange(j * chunk_size, j * chunk_size + call_size), j * chunk_size)
            for j in range(-(-B // chunk_size))]
    used = [np.unique(pidx[sel]) for sel in sels]
    return sels, used, max((u.size for u in used), default=1)


def _placeholders(B: int) -> dict[str, np.ndarray]:
    """`evaluate`'s result before any chunk: NaN metrics, False flags, 0 switches."""
    out = {k: np.full(B, np.nan) for k in METRICS}
    for k in ("failed", "converged"):
        out[k] = np.zeros(B, dtype=bool)
    out["switches"] = np.zeros(B, dtype=np.int64)
    return out


def evaluate(loop: ClosedLoop, profiles: ProfileBatch, x0s, profile_index,
             settings: EvalSettings, *, chunk_size: int = 1024, dtype: str = "float64",
             mesh=None, on_chunk: Callable[[int, int, dict], None] | None = None,
             chunks: list[int] | None = None, perturbations=None) -> dict[str, np.ndarray]:
    """Evaluate a batch of (initial condition, profile) pairs in fixed-size chunks.

    **Arguments:**

    - `loop`: the closed loop; `profiles`: a `ProfileBatch` of P profiles (`stack_profiles`).
    - `x0s`: (B, d) initial conditions (d = 3, 5 at the actuator level, or the full state).
    - `profile_index`: (B,) integers in [0, P): the profile of each pair.
    - `settings`: `EvalSettings`.
    - `chunk_size`: trajectories per compiled call; the last chunk is padded by repeating its
      first pair, so every chunk has the same shape and one executable serves all.
      With a `mesh` each call is padded up to a multiple of the number of devices (the chunk
      boundaries, hence the results file's chunks, do not depend on the device count).
    - `dtype`: "float64" (default) or "float32" (validate it with `validate_dtype`).
    - `mesh`: an optional `jax.sharding.Mesh` with one axis (`_sharding.make_mesh`); each chunk
      is split over its devices.
    - `on_chunk`: optional callback `(chunk_number, start, metrics_of_chunk)` after each chunk
      (metrics as numpy, already unpadded); the sweep writes the file there.
    - `chunks`: optional list of chunk numbers to compute (resume); the others are left at
      placeholders (NaN; False for the flags; 0 switches) in the returned arrays: only the
      sweep uses it, and it takes the values of the computed chunks through `on_chunk`.
    - `perturbations`: optional `Perturbation` (`_perturb`) with leaves of leading size B:
      pair b simulates `loop.perturbed(perturbations[b])`; None (default): the design robot,
      or, for a loop already perturbed (`loop.perturbed(p)`), that robot for every pair.

    **Returns:** dict of numpy arrays of shape (B,), keyed as `METRICS`.

    **Raises:** `ValueError` for inconsistent shapes, a bad chunk size, a bad dtype,
    "float64" while JAX's x64 mode is off (`check_dtype`), or a perturbation both on the loop
    and in `perturbations`.
    """
    check_dtype(dtype)
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size: expected a positive integer, found {chunk_size}")
    x0s, pidx = _checked_pairs(profiles, x0s, profile_index)
    B = x0s.shape[0]
    loop, perturbations = _per_pair_perturbations(loop, perturbations, B, settings)
    chunk_size = int(chunk_size)
    call_size = chunk_size
    if mesh is not None:  # each call must split evenly; chunk boundaries stay where they are
        n_dev = mesh.devices.size
        call_size = -(-chunk_size // n_dev) * n_dev
    jdt = jnp.float64 if dtype == "float64" else jnp.float32
    loop_c, prof_c, set_c, pert_c = cast_tree((loop, profiles, settings, perturbations), jdt)
    if mesh is None:
        fn = _chunk_jit
    else:  # each chunk split over the mesh's devices; the executable is cached by JAX
        from ._sharding import shard_batch_fn

        fn = shard_batch_fn(_chunk_fn, mesh, n_replicated=3)
    n_chunks = -(-B // chunk_size)
    todo = range(n_chunks) if chunks is None else chunks
    sels, used, n_used = _chunk_plan(pidx, chunk_size, call_size)
    out = _placeholders(B)
    for j in todo:
        start = j * chunk_size
        stop = min(start + chunk_size, B)
        sel, ids = sels[j], used[j]
        xs = jnp.asarray(x0s[sel], dtype=jdt)
        ps = jnp.asarray(np.searchsorted(ids, pidx[sel]), dtype=jnp.int32)
        ids = jnp.asarray(np.concatenate([ids, np.full(n_used - ids.size, ids[0])]))
        sub = ProfileBatch(prof_c.t[ids], prof_c.c[ids])
        extra = () if pert_c is None else (jax.tree.map(lambda a: a[sel], pert_c),)
        m = fn(loop_c, sub, set_c, xs, ps, *extra)
        res = {k: np.asarray(getattr(m, k))[: stop - start] for k in METRICS}
        for k in METRICS:
            out[k][start:stop] = res[k]
        if on_chunk is not None:
            on_chunk(j, start, res)
    return out


def validate_dtype(loop: ClosedLoop, profiles: ProfileBatch, x0s, profile_index,
                   settings: EvalSettings, *, subset: int = 64, chunk_size: int = 64,
                   perturbations=None) -> dict[str, float]:
    """Run the first `subset` pairs in float32 and float64 and compare the metrics.

    **Arguments:** as `evaluate`; `subset`: number of leading pairs compared; `chunk_size`:
    trajectories per compiled call; `perturbations`: as `evaluate`'s (all B pairs).

    **Returns:** dict with `n` (pairs compared), `converged_agreement` (fraction of pairs whose
    `converged` flags agree), `failed_agreement`, `max_theta_final_diff` [rad],
    `max_pos_final_diff` [m] (over s1_final and y1_final), both absolute over pairs failed in
    neither, `max_settling_time_diff` [s] over pairs converged in both, and
    `max_peak_r_rel_diff`.

    **Raises:** `ValueError` when JAX's x64 mode is off (the float64 side would be float32,
    and the comparison meaningless).
    """
    check_dtype("float64")
    n = min(int(subset), len(x0s))
    xs, ps = np.asarray(x0s)[:n], np.asarray(profile_index)[:n]
    pert = None if perturbations is None else perturbations[:n]
    a = evaluate(loop, profiles, xs, ps, settings, chunk_size=chunk_size, dtype="float64",
                 perturbations=pert)
    b = evaluate(loop, profiles, xs, ps, settings, chunk_size=chunk_size, dtype="float32",
                 perturbations=pert)
    both = a["converged"] & b["converged"]
    ok = ~a["failed"] & ~b["failed"]

    def max_or_zero(v):
        v = v[np.isfinite(v)]
        return float(v.max()) if v.size else 0.0

    return {
        "n": n,
        "converged_agreement": float(np.mean(a["converged"] == b["converged"])),
        "failed_agreement": float(np.mean(a["failed"] == b["failed"])),
        # angles near ±π may wrap to opposite ends in the two precisions
        "max_theta_final_diff": max_or_zero(np.abs(
            np.mod(a["theta_final"] - b["theta_final"] + np.pi, 2 * np.pi) - np.pi)[ok]),
        "max_pos_final_diff": max_or_zero(np.maximum(
            np.abs(a["s1_final"] - b["s1_final"]), np.abs(a["y1_final"] - b["y1_final"]))[ok]),
        "max_settling_time_diff": max_or_zero(
            np.abs(a["settling_time"] - b["settling_time"])[both]),
        "max_peak_r_rel_diff": max_or_zero(
            (np.abs(a["peak_r"] - b["peak_r"]) / np.maximum(np.abs(a["peak_r"]), 1e-12))[ok]),
    }

"""Integrators for one closed-loop trajectory: diffrax Tsit5 (reference) and three fixed-step
methods in `lax.scan`, RK4, the exponential "exp-motor" and the 8th-order "dopri8".

"dopri8" is the 8th-order solution of Prince & Dormand's RK8(7)13M (diffrax's `Dopri8`
tableau) at a fixed step: 13 field evaluations a step against RK4's 4, for a step several
times larger at the same error where the field is smooth between knots of c(t) (README
"Evaluation speed"). Like RK4 it splits a step at a knot (`_split_at_knot`); region facets
and voltage clips still cost it an error of order dt.

All take a single initial state and profile; batch with `jax.vmap` at the call site. All are
jit-compatible; their numbers of steps are static.

"exp-motor" is for the actuator level under voltage limits. While a wheel's voltage is
clipped (or inside a dead band) the applied voltage no longer depends on the commanded one,
so the backstepping no longer cancels R_a·i and that wheel's torque obeys
Ṫ = −(R_a/L_a)·T + (K_m/L_a)·(V_applied − K_b·φ̇), linear in T with the pole R_a/L_a = 10⁴ 1/s:
RK4 would need dt·R_a/L_a ≤ 2.785. The step is the exponential Runge–Kutta method ETDRK4 of
Cox & Matthews (2002) with the diagonal linear part L = −diag(λ) of
`ClosedLoop.field_and_pole` at the step's start (λ_j = R_a/L_a on a clipped wheel's torque, 0
elsewhere): the stiff part is integrated exactly (exp(−λ·dt)) and the rest, N = f − L·x, by
the method's four stages at RK4's stage times. Where λ = 0 (nothing clipped) the step *is*
classical RK4, bit for bit up to rounding, so an unsaturated run is unchanged. A wheel that
enters or leaves the clip within a step costs a local error of order dt there (as a region
facet already does for RK4), which the measurement in README.md bounds.
"""

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import pwapv_contract as contract

from ._closed_loop import ClosedLoop
from ._custom_types import FlagPath, InputPath, Pair, RegionPath, State, StatePath, Times
from ._model import actuator, body_accelerations, motor_torque_rates, wheel_rates
from ._paths import CurvatureProfile
from ._perturb import check_sampling


class Trajectory(eqx.Module):
    """A simulated trajectory sampled at times `t`.

    **Fields:**

    - `t`: (T,) sample times [s].
    - `x`: (T, N) states in the level's layout (see `ClosedLoop.state_names`).
    - `inputs`: (T, p) inputs of the level: r_des, [T_R, T_L] or [V_R, V_L] (applied; under
      a zero-order hold the command held over the step from the sample), at the samples
      only: a maximum over them is per sample (`evaluate`'s peaks are per step; save every
      step, dt_save = dt, for the same here).
    - `r_des`: (T,) the steering reference [rad/s].
    - `region`: (T,) 0-based region index of the PWAPV law.
    - `saturated`: (T,) whether the voltage limit was active at the sample.
    - `c`: (T,) path curvature [1/m].
    - `num_steps`: () number of integrator steps taken (accepted ones, for diffrax).
    - `success`: () false if diffrax stopped early (max_steps) or the state is not finite.
    """

    t: Times
    x: StatePath
    inputs: InputPath
    r_des: Times
    region: RegionPath
    saturated: FlagPath
    c: Times
    num_steps: jax.Array
    success: jax.Array


def _with_outputs(loop: ClosedLoop, profile: CurvatureProfile, ts: Times, xs: StatePath,
                  num_steps, success, dt=None, holds=None) -> Trajectory:
    """The `Trajectory` of states `xs` at times `ts`; `holds`: (step numbers (T,), hold
    buffers (T, 2q)) at the samples of a sampled loop on fixed steps of `dt` (`at_sample`)."""
    def outputs(t, x, j, h):
        if dt is not None and sampled(loop):  # the samples the step from t holds
            c, rate = loop.curvature_at(t, x, profile)
            return at_sample(loop, x, t, dt, c, rate, j, h)[0].outputs(t, x, profile)
        return loop.outputs(t, x, profile)

    if holds is None:
        inputs, rd, region, sat = jax.vmap(lambda t, x: outputs(t, x, 0, None))(ts, xs)
    else:
        inputs, rd, region, sat = jax.vmap(outputs)(ts, xs, *holds)
    success = jnp.logical_and(success, jnp.all(jnp.isfinite(xs)))
    return Trajectory(t=ts, x=xs, inputs=inputs, r_des=rd, region=region, saturated=sat,
                      c=jax.vmap(profile)(ts), num_steps=jnp.asarray(num_steps),
                      success=jnp.asarray(success))


def solve_reference(loop: ClosedLoop, profile: CurvatureProfile, x0: State, ts: Times, *,
                    rtol: float = 1e-8, atol: float = 1e-10, dt0: float = 1e-3,
                    max_steps: int = 100_000) -> Trajectory:
    """Reference solution: diffrax Tsit5, adaptive, with the profile's knots as jump times.

    The vector field is non-smooth at the knots (known times, declared through
    `ClipStepSizeController(..., jump_ts=...)`) and discontinuous on region facets (state
    dependent, handled by step rejection).

    **Arguments:**

    - `loop`: the closed loop; `profile`: c(t); `x0`: (N,) full initial state.
    - `ts`: (T,) increasing save times [s]; integration runs from ts[0] to ts[-1].
    - `rtol`, `atol`: PID tolerances; `dt0`: first step [s]; `max_steps`: step budget.

    **Returns:** a `Trajectory`; `success` is false if the budget ran out (no exception, so
    that one bad member does not stop a `vmap` batch).
    """
    import diffrax  # here, not at the top: it adds seconds to `import pwapv_jax`

    term = diffrax.ODETerm(lambda t, y, args: loop.vector_field(t, y, args))
    controller = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=rtol, atol=atol), jump_ts=profile.t)
    sol = diffrax.diffeqsolve(
        term, diffrax.Tsit5(), t0=ts[0], t1=ts[-1], dt0=dt0, y0=x0, args=profile,
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=controller,
        max_steps=max_steps, throw=False,
    )
    ok = sol.result == diffrax.RESULTS.successful
    return _with_outputs(loop, profile, ts, sol.ys, sol.stats["num_accepted_steps"], ok)


def curvature_at(profile: CurvatureProfile, ts: Times) -> Float[Array, "T 2"]:
    """(T, 2): the curvature c [1/m] and its rate ċ [1/(m·s)] of `profile` at times `ts`."""
    return jnp.stack([jax.vmap(profile)(ts), jax.vmap(profile.rate)(ts)], axis=-1)


def sampled(loop) -> bool:
    """Whether `loop`'s laws read samples held over steps (noise or a zero-order hold)."""
    pert = getattr(loop, "perturbation", None)
    return pert is not None and pert.sampled


def hold_buffer(loop, dtype) -> Float[Array, " h"]:
    """The zero-order hold's buffer before a run's first step: (2q,) zeros, q =
    len(loop.input_names) + 1 (`at_sample`)."""
    return jnp.zeros(2 * (len(loop.input_names) + 1), dtype)


def at_sample(loop, x: State, t, dt, c, c_dot, j=0, held=None):
    """(`loop` for the fixed step of `dt` [s] that starts at time `t` [s] (step number `j`
    of the run, from 0) from state `x`, the hold's buffer after it): the noise sample of
    the step, the speed profile's u_des(t) (for what the loop outputs at t; each stage sets
    its own), and under a zero-order hold the applied command.

    The command is (the law output, the target's speed ṡ), (q,). The buffer `held` (2q,)
    holds [applied, pending]: the command applied over the step before, and the last one
    computed. At a control instant (j a multiple of control_period/dt) the law is computed
    from the measured state; it is applied at once, or with `control_delay` = 1 at the next
    instant (the pending one is applied now; at j = 0 the new one, as none is pending).
    Between instants the applied command is kept. `held` None: a control instant with no
    buffer (the new command is applied).

    `c`, `c_dot`: the curvature and its rate at `t` (as `curvature_at`).
    """
    pert = loop.perturbation.at_step(t, dt, loop.state_names).at_time(t)
    lp = loop.perturbed(pert)
    if not pert.digital:
        return lp, held
    command, s_dot = lp._command(pert.measure(x), c, c_dot)
    new = jnp.concatenate([command, s_dot[None]]).astype(x.dtype)
    if held is None:
        applied, pending = new, new
    else:
        q = new.shape[0]
        m = jnp.round(pert.control_period / dt).astype(jnp.int32)
        instant = j % m == 0
        due = jnp.where(j == 0, new, held[q:]) if pert.control_delay else new
        applied = jnp.where(instant, due, held[:q])
        pending = jnp.where(instant, new, held[q:])
    lp = loop.perturbed(dataclasses.replace(pert, held_command=applied))
    return lp, jnp.concatenate([applied, pending])


def held_steps(loop, x: State, dt, js, data, step, row, held=None, probe=None, peak=None):
    """Fixed steps of a sampled loop (`sampled`) in `lax.scan`, holding its samples.

    **Arguments:** `x` the state; `dt` [s] the step; `js` (n,) the steps' numbers (from
    the run's start: a control instant is a multiple of control_period/dt); `data`:
    per-step inputs (leading axis n) given to `step(lp, y, d)` (one step of the loop `lp`
    that holds the step's samples) and `row(y, d)` (the step's start: (c, ċ, t)); `held`:
    the hold's buffer before the first step (`at_sample`; None: `hold_buffer`); `probe`:
    optional `probe(lp, y, c, ċ)`, a pytree of values at each step's start state `y` under
    the loop `lp` that holds the step's samples (so, under a zero-order hold, the command
    applied over the step), whose running maximum from `peak` (a pytree of the same
    structure) is kept over the steps.

    **Returns:** (the state after the steps, the hold's buffer after them), and with a
    `probe` the running maximum as a third element.
    """
    h0 = hold_buffer(loop, x.dtype) if held is None else held

    def body(carry, jd):
        y, h, pk = carry
        j, d = jd
        c, rate, t = row(y, d)
        lp, h = at_sample(loop, y, t, dt, c, rate, j, h)
        if probe is not None:
            pk = jax.tree.map(jnp.maximum, pk, probe(lp, y, c, rate))
        return (step(lp, y, d), h, pk), None

    (x, h, pk), _ = jax.lax.scan(body, (x, h0, peak), (js, data))
    return (x, h) if probe is None else (x, h, pk)


def _rk4(f, x: State, dt, stages, k1: State | None = None) -> State:
    """One classical RK4 step of `f(x, stage)` from `x`; `stages[0]`, `stages[1]`,
    `stages[2]` describe the stage times t, t + dt/2 and t + dt; `k1`: f(x, stages[0]) if
    already computed."""
    k1 = f(x, stages[0]) if k1 is None else k1
    k2 = f(x + dt / 2 * k1, stages[1])
    k3 = f(x + dt / 2 * k2, stages[1])
    k4 = f(x + dt * k3, stages[2])
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def step_knots(profile: CurvatureProfile, ts: Times, dt) -> Float[Array, "T 4"]:
    """(T, 4): the first knot of `profile` inside each fixed step [t, t + dt] that starts at
    a time of `ts` [s] (more than 1e-9·dt from its ends), as [τ, c, ċ, t_k]: its offset
    τ ∈ (0, dt) from the step's start [s], the curvature there [1/m], the slope of the piece
    after it [1/(m·s)] and its time [s]; τ = dt (and the row of t + dt) where the step holds
    no knot."""
    ts = jnp.asarray(ts)
    knots = profile.t.astype(ts.dtype)
    # A knot within 1e-9·dt of the step's ends is on the grid (the step times' rounding):
    # stepping over that much of the next piece costs nothing measurable.
    eps = 1e-9 * dt
    inside = (knots > ts[:, None] + eps) & (knots < ts[:, None] + dt - eps)
    has = jnp.any(inside, axis=1)
    t_k = jnp.where(has, jnp.min(jnp.where(inside, knots, jnp.inf), axis=1), ts + dt)
    tau = jnp.where(has, t_k - ts, dt)
    return jnp.concatenate([tau[:, None], curvature_at(profile, t_k), t_k[:, None]], axis=1)


@functools.cache
def _tableau(method: str) -> tuple:
    """(c, a, b) of the explicit Runge–Kutta `method`, as Python floats (trace-time
    constants), with the stages no output needs dropped (None): "rk4" the classical method,
    "dopri8" the 8th-order solution of Prince & Dormand's RK8(7)13M (1981) as diffrax's
    `Dopri8` holds it (its 14th stage, the first of the next step, is not needed: 13 field
    evaluations per step)."""
    if method == "rk4":
        c, a, b = (0.0, 0.5, 0.5, 1.0), ((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1, 2, 2, 1)
        return c, a, tuple(w / 6 for w in b)
    import diffrax  # only when used: it adds seconds to `import pwapv_jax`

    tab = diffrax.Dopri8.tableau
    c = (0.0, *map(float, tab.c))
    a = [tuple(map(float, row)) for row in tab.a_lower]
    b = tuple(map(float, tab.b_sol))
    need = [bj != 0 for bj in b]
    for i in range(len(c) - 1, 0, -1):  # a stage is needed if an output or a needed stage reads it
        if need[i]:
            for j, aij in enumerate(a[i - 1]):
                need[j] = need[j] or aij != 0
    return c, tuple(row if need[i + 1] else None for i, row in enumerate(a)), b


@functools.cache
def real_stability(method: str) -> float:
    """The real stability interval of the explicit `method` (`EXPLICIT_METHODS`: "rk4",
    "dopri8"): the largest x such that |R(−y)| ≤ 1 for all y in [0, x], R(z) =
    1 + z·bᵀ(I − zA)⁻¹1 its stability function, to 4 significant figures rounded down (2.785
    for RK4; a real pole λ needs dt·λ ≤ x).

    **Raises:** `ValueError` for a method that is not explicit ("exp-motor" integrates the
    motor pole exactly, so no such bound applies to it)."""
    if method not in EXPLICIT_METHODS:
        raise ValueError(f"real_stability: expected an explicit method, one of "
                         f"{', '.join(EXPLICIT_METHODS)}, found {method!r}")
    c, a, b = _tableau(method)
    s = len(c)
    A = np.zeros((s, s))
    for i, row in enumerate(a):
        if row is not None:
            A[i + 1, : len(row)] = row
    ys = np.linspace(0.0, 20.0, 200_001)[1:]
    # explicit: (I − zA)⁻¹1 = Σ_k (zA)^k 1, finite (A is strictly lower triangular)
    terms, v = [], np.ones(s)
    for _ in range(s):
        terms.append(np.asarray(b) @ v)
        v = A @ v
    R = 1.0 + sum(t * (-ys) ** (k + 1) for k, t in enumerate(terms))
    bad = np.abs(R) > 1.0 + 1e-12
    edge = float(ys[np.argmax(bad) - 1] if bad.any() else ys[-1])
    # 4 significant figures, rounded down (inside the interval): 2.785 for RK4
    scale = 10.0 ** (math.floor(math.log10(edge)) - 3)
    return math.floor(edge / scale) * scale


def _explicit_rk(f, x: State, h, method: str, k1: State | None = None) -> State:
    """One step of the explicit Runge–Kutta `method` (`_tableau`) of `f(y, θ)`, the field at
    the fraction θ ∈ [0, 1] of the step, from `x` over `h` [s]; `k1`: f(x, 0) if computed."""
    c, a, b = _tableau(method)
    ks = [f(x, 0.0) if k1 is None else k1]
    for i in range(1, len(c)):
        row = a[i - 1]
        if row is None:  # no output reads this stage
            ks.append(None)
            continue
        incr = sum(aij * ks[j] for j, aij in enumerate(row) if aij != 0)
        ks.append(f(x + h * incr, c[i]))
    return x + h * sum(bj * ks[j] for j, bj in enumerate(b) if bj != 0)


def _tableau_step_at(loop: ClosedLoop, x: State, dt, stages: Float[Array, "3 2"],
                     knot: Float[Array, " 4"] | None, batch_axis: str | None,
                     method: str) -> State:
    """One step of the explicit `method` ("dopri8") of `loop.field`, on the stage rows of
    `_rk4_step_at`: between knots c(t) is linear, so c at a stage is the row at t plus the
    step's slope (the midpoint row's ċ) times the stage's offset; the first stage reads the
    row at t itself (as RK4's, and as a metric sample at t: XLA computes the law once for
    both). Split at a knot inside the step (`_split_at_knot`)."""
    timed = stages.shape[-1] > 2

    def step_on(y, h, rows, first=False):
        c0, slope = rows[0, 0], rows[1, 1]

        def f(yy, theta):
            if theta == 0.0:
                return loop.field(yy, c0, rows[0, 1], *_row_time(rows[0]))
            return loop.field(yy, c0 + (theta * h) * slope, slope,
                              *((rows[0, 2] + theta * h,) if timed else ()))

        return _explicit_rk(f, y, h, method)

    return _split_at_knot(step_on, x, dt, stages, knot, batch_axis)


def _rk4_step_at(loop: ClosedLoop, x: State, dt, stages: Float[Array, "3 2"],
                 knot: Float[Array, " 4"] | None = None, batch_axis: str | None = None
                 ) -> State:
    """One RK4 step of `loop.field`, given [c, ċ] at the three stage times (rows): the
    PWAPV loop depends on time only through them (a perturbed loop also on the time itself,
    which rows of three, [c, ċ, t], carry).

    The last stage (at t + dt) takes ċ of the midpoint row: the slope of the piece the step
    ends in. A knot of c(t) at the step's end is where ċ jumps, and the row at t + dt holds
    the next piece's slope, which the step does not cover. `knot`: the step's row of
    `step_knots`; a step with a knot inside is split there (`_split_at_knot`).
    """
    def f(y, st):  # st: (row of c and t, row of ċ)
        return loop.field(y, st[0][0], st[1][1], *_row_time(st[0]))

    k1 = f(x, (stages[0], stages[0]))  # shared by both branches (and with a sample's law)

    def step_on(y, h, rows, first=False):
        return _rk4(f, y, h, ((rows[0], rows[0]), (rows[1], rows[1]), (rows[2], rows[1])),
                    k1 if first else None)

    return _split_at_knot(step_on, x, dt, stages, knot, batch_axis)


def _split_at_knot(step_on, x: State, dt, stages, knot, batch_axis) -> State:
    """`step_on(x, dt, stages, first=True)`, one fixed step on its three stage rows, split in
    two where `knot` (the step's row of `step_knots`, or None) lies inside it: [t, t + τ] on
    the piece before the knot and [t + τ, t + dt] on the piece after, each with its own rows.

    Across a knot ċ jumps (and c has a kink), and one step over it costs a local error of
    order dt·|jump| (measured: it was the whole of RK4's error at dt = 0.02 s in the
    README's benchmark). The whole step is always computed; only a step with a knot pays
    for the split as well (`lax.cond`; under `jax.vmap(..., axis_name=batch_axis)` for the
    whole batch, `_any`), and a trajectory without a knot in the step keeps the whole
    step's numbers exactly. A second knot inside
    the same step is not split (c is taken linear after the first). `first=True` marks the
    call that starts at `x` on `stages[0]`.
    """
    whole = step_on(x, dt, stages, first=True)
    if knot is None:
        return whole
    has = knot[0] < dt
    # a member without a knot takes a harmless split (then discarded), never one of length 0
    tau = jnp.where(has, knot[0], dt / 2)

    def split(_):
        def row(c, rate, t):  # a stage row in the layout of `stages`
            return jnp.stack([c, rate, t][: stages.shape[-1]])

        timed = stages.shape[-1] > 2
        t0, t1 = (stages[0, 2], stages[2, 2]) if timed else (0.0, 0.0)
        c0, rate_a = stages[0, 0], stages[0, 1]
        c_k, rate_b = knot[1], knot[2]
        c_k = jnp.where(has, c_k, c0 + rate_a * tau)
        t_k = t0 + tau if not timed else jnp.where(has, knot[3], t0 + tau)
        rest = dt - tau
        before = jnp.stack([stages[0], row(c0 + rate_a * tau / 2, rate_a, t0 + tau / 2),
                            row(c_k, rate_a, t_k)])
        after = jnp.stack([row(c_k, rate_b, t_k),
                           row(c_k + rate_b * rest / 2, rate_b, t_k + rest / 2),
                           row(stages[2, 0], rate_b, t1)])
        return step_on(step_on(x, tau, before, first=True), rest, after)

    # the whole step is computed outside the branch, so that a trajectory without a knot
    # gets the same numbers (bit for bit) whether or not another member's step was split
    split_or_whole = jax.lax.cond(_any(has, batch_axis), split, lambda _: whole, None)
    return jnp.where(has, split_or_whole, whole)


def _row_time(row) -> tuple:
    """(t,) from a stage row [c, ċ, t] (perturbed loops), () from [c, ċ]."""
    return (row[2],) if row.shape[-1] > 2 else ()


def _phi(z, k: int):
    """φ_k(z) = Σ_j z^j/(j+k)! elementwise (φ_1 = (e^z − 1)/z, …), by the series near 0 and
    the closed form elsewhere (the closed form cancels catastrophically near 0)."""
    small = jnp.abs(z) < 1.0
    zs = jnp.where(small, z, 0.0)
    zb = jnp.where(small, 1.0, z)
    closed = jnp.exp(zb)
    term = jnp.ones_like(z)
    for j in range(k):  # e^z − Σ_{j<k} z^j/j!
        closed = closed - term
        term = term * zb / (j + 1)
    closed = closed / zb ** k
    series = jnp.zeros_like(z)
    fact = float(np.prod(np.arange(1, k + 1)))
    zj = jnp.ones_like(z)
    for j in range(18):  # |z| < 1: the tail is below 1/(18+k)! < 1e-16
        series = series + zj / fact
        zj = zj * zs
        fact *= j + 1 + k
    return jnp.where(small, series, closed)


def _etd_rk4(fv, x: State, f0: State, lam: State, s0, dt, last_voltage=False, active=None):
    """One ETDRK4 step (Cox & Matthews 2002) of ẋ = −λ∘x + N(x), N = f + λ∘x, from offset
    `s0` [s] over `dt` [s] (may be 0). `fv(y, s)` returns (f(y), ...) at offset s; `f0` is
    f(x) at s0 (`fv(y, s, sr)`: ċ at offset sr); λ ≥ 0 (N,) is held over the step. Where
    λ_j = 0 the entry is computed by the classical RK4 formulas themselves (`_rk4`), so
    that a trajectory's step does not depend on whether another member of its batch made
    the step exponential. `last_voltage`: also return fv's second output at the last stage
    (the end of the step, to second order). `active`: None, or a scalar bool, false only
    where every λ is 0: the φ functions are then skipped (`lax.cond`), with the same
    numbers (a step without an active pole ran a third slower computing them)."""
    z = -lam * dt

    def exponential(z):
        p1, p2, p3 = _phi(z, 1), _phi(z, 2), _phi(z, 3)
        return (jnp.exp(z / 2), jnp.exp(z), dt / 2 * _phi(z / 2, 1), p1 - 3 * p2 + 4 * p3,
                2 * p2 - 4 * p3, 4 * p3 - p2)

    def classical(z):  # λ = 0: e_half = 1, q = dt/2 as `exponential` gives them, to the bit
        one = jnp.ones_like(z)
        return one, one, dt / 2 * one, one, one, one

    if active is None:
        e_half, e_full, q, b1, b23, b4 = exponential(z)
    else:
        e_half, e_full, q, b1, b23, b4 = jax.lax.cond(active, exponential, classical, z)
    free = lam == 0  # e_half = 1 and q = dt/2 exactly there: a and b are RK4's stages

    def N(y, s, sr=None):
        f, v = fv(y, s, sr)
        return f + lam * y, v

    n0 = f0 + lam * x
    a = e_half * x + q * n0
    na = N(a, s0 + dt / 2)[0]
    b = e_half * x + q * na
    nb = N(b, s0 + dt / 2)[0]
    c = jnp.where(free, x + dt * nb, e_half * a + q * (2 * nb - n0))
    nc, v = N(c, s0 + dt, s0 + dt / 2)  # ċ of the piece the step ends in (`_rk4_step_at`)
    y = jnp.where(free, x + dt / 6 * (n0 + 2 * na + 2 * nb + nc),
                  e_full * x + dt * (b1 * n0 + b23 * (na + nb) + b4 * nc))
    return (y, v) if last_voltage else y


def _motor(loop: ClosedLoop, x: State, f: State, V_cmd: Pair):
    """Per wheel at state `x` (field `f`, commanded voltages `V_cmd`): (the voltage's
    rate [V/s] under the motor's present Ṫ, the torque rate D [N·m/s] the law commands, the
    torque where the voltage leaves the clip [N·m] (with D frozen), the clip's steady torque
    [N·m], clipped, in the dead band). The motor is the simulated one (`true_plant`)."""
    p = loop.true_plant
    T = x[:2]
    phi = wheel_rates(p, x[2], x[3])
    D = motor_torque_rates(p, T, V_cmd, phi)  # the rate if the voltage were not limited
    side = jnp.sign(V_cmd)
    edge = loop.v_max + loop.dead_zone  # |V_cmd| beyond it is clipped
    T_qs = p.K_m / p.R_a * (side * loop.v_max - p.K_b * phi)
    # V_cmd = R_a·T/K_m + K_b·φ̇ + (L_a/K_m)·D: the torque at which V_cmd = ±edge
    T_exit = p.K_m / p.R_a * (side * edge - p.K_b * phi - p.L_a / p.K_m * D)
    clipped = jnp.abs(V_cmd) > edge
    band = jnp.abs(V_cmd) < loop.dead_zone
    return p.R_a / p.K_m * f[:2], D, T_exit, T_qs, clipped, band


def _etd_shifted(p, fv, x: State, f0: State, lam: State, s0, dt, last_voltage=False,
                 n_motor: int = 0, integrating=None, active=None):
    """`_etd_rk4` with the body rates shifted by the torques whose pole is active (`p`: the
    simulated plant): ũ = u + a·Σ_j T_j/λ_j, r̃ = r + b·Σ_j ±T_j/λ_j over the wheels with
    λ_j > 0 (a = 1/(M·r_w), b = c/(I·r_w), `body_accelerations`); with the current loop's
    integrals ending the state (`n_motor` = 2, ż_j = i_des,j − T_j/K_m) also
    z̃_j = z_j − T_j/(K_m·λ_j), whose rate holds no fast transient either (without it the
    integral's coupling k_i·z through the fast torque made 0.02 s steps unstable);
    `integrating` (2,): the wheels whose integral runs (the others' is held under a clip,
    ż = 0, and is not shifted); None: every wheel.

    u̇ and ṙ are linear in the torques, so a torque relaxing at λ = 10⁴ 1/s (a clip that
    begins with the torque far from the clip's steady value, a trajectory that starts
    clipped) is a fast transient in them that explicit stages integrate with an error of
    order the step; the rates of ũ, r̃ hold none (`_held_voltage_step`). Where λ = 0 the
    shift is 0 and the step is `_etd_rk4`'s (RK4's) to the bit; `active`: as `_etd_rk4`'s."""
    lam_T = lam[:2]
    w = jnp.where(lam_T > 0, 1.0 / jnp.where(lam_T > 0, lam_T, 1.0), 0.0)
    a, b = 1.0 / (p.mass * p.wheel_radius), p.half_track / (p.inertia * p.wheel_radius)

    def shift(y, sign):  # x -> z (sign +1) or z -> x (sign −1): T is the same in both
        wT = w * y[:2]
        y = y.at[2].add(sign * a * (wT[0] + wT[1])).at[3].add(sign * b * (wT[0] - wT[1]))
        if n_motor:
            wz = wT if integrating is None else jnp.where(integrating, wT, 0.0)
            y = y.at[-2:].add(-sign * wz / p.K_m)
        return y

    def fz(z, s, sr=None):  # the field in z: dz/dt = J·f(x(z))
        f, V = fv(shift(z, -1.0), s, sr)
        return shift(f, 1.0), V

    out = _etd_rk4(fz, shift(x, 1.0), shift(f0, 1.0), lam, s0, dt, last_voltage, active)
    if last_voltage:
        return shift(out[0], -1.0), out[1]
    return shift(out, -1.0)


def _held_voltage_step(p, fv, x: State, dt) -> State:
    """One step of `dt` [s] under a held voltage (zero-order hold): the applied voltage is
    constant over the step, so both torques have the motor's pole λ = R_a/L_a exactly.

    After each new voltage the torques relax to it within ~1/λ = 10⁻⁴ s, and u̇, ṙ are
    linear in them: stage-based quadrature of that transient would cost O(dt) per sample.
    So the step runs in the variables ũ = u + a·(T_R + T_L)/λ, r̃ = r + b·(T_R − T_L)/λ
    (a = 1/(M·r_w), b = c/(I·r_w), `body_accelerations`), whose rates a·(Ṫ_R + Ṫ_L + λ·…)/λ
    hold no fast transient, by ETDRK4 with λ on the torques (`p`: the simulated plant)."""
    lam_m = p.R_a / p.L_a
    a, b = 1.0 / (p.mass * p.wheel_radius), p.half_track / (p.inertia * p.wheel_radius)

    def shift(y, sign):  # x -> z (sign +1) or z -> x (sign −1): T is the same in both
        T = y[:2]
        return y.at[2].add(sign * a * (T[0] + T[1]) / lam_m).at[3].add(
            sign * b * (T[0] - T[1]) / lam_m)

    def fz(z, s, sr=None):  # the field in z: dz/dt = J·f(x(z))
        f, V = fv(shift(z, -1.0), s, sr)
        return shift(f, 1.0), V

    lam = jnp.concatenate([jnp.full(2, lam_m, x.dtype), jnp.zeros(x.shape[0] - 2, x.dtype)])
    z = shift(x, 1.0)
    z = _etd_rk4(fz, z, fz(z, 0.0)[0], jax.lax.stop_gradient(lam), 0.0, dt)
    return shift(z, -1.0)


def _lam_free(loop):
    """The pole [1/s] of a wheel that follows its voltage: the law feeds R_a·T/K_m forward
    with the design values, the motor has the true ones, so Ṫ ∋ −((R_a − R_a'·K_m/K_m')/L_a)·T
    (' design); 0 without a mismatch. Under the current loop (`ClosedLoop.motor_law`) the
    motor keeps its pole, raised by the loop's proportional gain: (R_a + k_p)/L_a."""
    p = loop.true_plant
    if loop.motor_law == "current-loop":
        return (p.R_a + loop.current_gains[0]) / p.L_a
    if loop.perturbation is None:
        return 0.0
    return (p.R_a - loop.plant.R_a * p.K_m / loop.plant.K_m) / p.L_a


def _predict(loop: ClosedLoop, x: State, f0: State, V0: Pair):
    """At the start `x` of a step (field `f0`, commanded voltages `V0`): ((2,) per wheel the
    predicted time [s] to its next switch of the pole (inf: none predicted), (N,) the pole
    λ held until then: R_a/L_a on a clipped wheel's torque or one in the dead band,
    `_lam_free` on a free wheel's, 0 elsewhere, (2,) whether the wheel is clipped and its
    law pulls it back, so that its time is the exact relaxation to the clip's edge).

    A clipped wheel whose law pulls it back relaxes exactly (T − T_qs decays as exp(−λ·t))
    to the torque where its voltage leaves the clip (with the law's Ṫ frozen); one whose law
    pushes outward stays (inf); an unclipped wheel reaches a frozen range at the time its
    voltage needs at its present rate."""
    p = loop.true_plant
    lam_m = p.R_a / p.L_a
    v_rate, D, T_exit, T_qs, clipped, band = _motor(loop, x, f0, V0)
    frozen = clipped | band
    inward = clipped & (jnp.sign(V0) * D < 0)
    ratio = (x[:2] - T_qs) / jnp.where(inward, T_exit - T_qs, 1.0)
    t_exit = jnp.where(inward & (ratio > 1), jnp.log(jnp.where(ratio > 1, ratio, 2.0)) / lam_m,
                       0.0)
    # an unclipped wheel: first time V_cmd + t·rate meets ±edge or ±dead_zone
    edge = loop.v_max + loop.dead_zone
    rate = jnp.where(v_rate == 0, 1e-300, v_rate)
    cands = jnp.stack([(b - V0) / rate for b in (edge, -edge, loop.dead_zone,
                                                 -loop.dead_zone)])
    has_dz = loop.dead_zone > 0
    ok = (cands > 0) & jnp.stack([True, True, has_dz, has_dz])[:, None]
    t_hit = jnp.min(jnp.where(ok, cands, jnp.inf), axis=0)
    t_switch = jnp.where(inward, t_exit, jnp.where(frozen, jnp.inf, t_hit))
    pad = jnp.zeros(x.shape[0] - 2, x.dtype)
    lam = jnp.concatenate([jnp.where(frozen, lam_m, _lam_free(loop)).astype(x.dtype), pad])
    return t_switch, lam, inward


def _any(pred, batch_axis):
    """`pred` or, under `jax.vmap(..., axis_name=batch_axis)`, whether it holds for any
    member of the batch: an unbatched predicate, so that a `lax.cond` on it stays a branch
    (on a batched one vmap computes both sides for every member)."""
    if batch_axis is None:
        return pred
    return jax.lax.psum(pred.astype(jnp.int32), batch_axis) > 0


def split_at_knots(knots: Float[Array, "n 4"], dt, batch_axis, run, operand):
    """`run(operand, True)` if one of a block of steps holds a knot of c(t) inside it
    (`knots`: their rows of `step_knots`; under the vmap `batch_axis`: any member's),
    else `run(operand, False)`: the steps split at a knot (`_split_at_knot`) only in the
    blocks that have one, one `lax.cond` per block (per step it cost about 20 %)."""
    has = _any(jnp.any(knots[:, 0] < dt), batch_axis)
    return jax.lax.cond(has, lambda o: run(o, True), lambda o: run(o, False), operand)


# Sub-steps of a step in which a switch of the pole is predicted or the PWAPV region changes
# (`_exp_motor`), and the horizon (in steps) within which a predicted switch counts.
SWITCH_SUBSTEPS = 4
SWITCH_HORIZON = 2.0


def _region(loop, x: State):
    """The PWAPV region the law reads at `x` (the measured state under noise); 0 for a loop
    without regions (the baseline's)."""
    if not isinstance(loop, ClosedLoop):
        return jnp.zeros((), jnp.int32)
    pert = loop.perturbation
    if pert is not None and pert.sampled:
        x = pert.measure(x)
    return loop.controller.region(loop.kinematic_state(x))


def _exp_motor(loop: ClosedLoop, fv, x: State, dt, batch_axis=None) -> State:
    """One exp-motor step of `dt` [s] from `x`; `fv(y, s, sr=None)` returns (field,
    commanded voltages) at offset s ∈ [0, dt] into the step (ċ at offset sr).

    The field jumps where the PWAPV region changes and the motor's pole switches where a
    wheel's clip begins or ends; a step across either costs a local error of the order of
    the step. So the step is first taken whole: one ETDRK4 step with the poles at the start
    (`_predict`), which is classical RK4 where no wheel's pole is active. Where the region at its
    end differs from the start's, or a switch of the pole is predicted within
    `SWITCH_HORIZON` steps, it is taken again in `SWITCH_SUBSTEPS` sub-steps, each split
    where its switch is predicted (`_exp_two_part`), so that the error is made on a
    sub-step.

    Each case computes the same numbers as the one before where it does not apply (ETDRK4 is
    RK4 where λ = 0; the sub-stepped case keeps the whole step where nothing switches), so
    that under `jax.vmap(..., axis_name=batch_axis)` the branches can be taken for the
    whole batch (`_any`): a step pays for the φ functions of ETDRK4 only when some member
    has a pole active, and for the sub-steps only when some member switches.
    """
    p = loop.true_plant
    if loop.motor_law == "current-loop":
        return _exp_current_loop(loop, fv, x, dt, batch_axis)
    if loop.perturbation is not None and loop.perturbation.digital:
        return _held_voltage_step(p, fv, x, dt)  # a held voltage
    f0, V0 = fv(x, 0.0)
    t_switch, lam, _ = _predict(loop, x, f0, V0)
    lam = jax.lax.stop_gradient(lam)

    # ETDRK4 is RK4's formulas to the bit where λ = 0 (`_etd_rk4`), so no branch for RK4:
    # a second copy of the stages made the program XLA compiles a fifth larger; only the
    # φ functions are skipped while no member has a pole active
    whole, V_end = _etd_shifted(p, fv, x, f0, lam, 0.0, dt, last_voltage=True,
                                n_motor=loop.n_motor,
                                active=_any(jnp.any(lam != 0), batch_axis))

    def frozen(V):  # clipped or in the dead band (`_motor`)
        return (jnp.abs(V) > loop.v_max + loop.dead_zone) | (jnp.abs(V) < loop.dead_zone)

    # a switch predicted, or seen at the last stage (a clip whose law turns it back within
    # the step is not predicted), or a new region at the end
    redo = ((jnp.min(t_switch) < SWITCH_HORIZON * dt) | jnp.any(frozen(V_end) != frozen(V0))
            | (_region(loop, whole) != _region(loop, x)))

    def substeps(_):
        h = dt / SWITCH_SUBSTEPS

        def sub(y, j):
            s0 = j * h

            def g(yy, s, sr=None):
                return fv(yy, s0 + s, None if sr is None else s0 + sr)

            f, V = g(y, 0.0)
            return _exp_two_part(loop, g, y, f, V, h), None

        y, _ = jax.lax.scan(sub, x, jnp.arange(SWITCH_SUBSTEPS, dtype=x.dtype))
        return jnp.where(redo, y, whole)

    return jax.lax.cond(_any(redo, batch_axis), substeps, lambda _: whole, None)


def _exp_current_loop(loop: ClosedLoop, fv, x: State, dt, batch_axis=None) -> State:
    """One exp-motor step of `dt` [s] from `x` under the current loop (`_exp_motor`'s
    arguments). Each wheel's torque keeps a pole of about 10⁴ 1/s whether its voltage is
    free, (R_a + k_p)/L_a, or clipped or in the dead band, R_a/L_a (the current loop no longer
    acts; its integral is held): ETDRK4 with each wheel's pole at the step's start. Where a
    wheel's clip begins or ends within the step, or the region changes, the step is taken
    again in `SWITCH_SUBSTEPS` sub-steps, each with the poles at its own start; a switch
    inside a sub-step costs a local error of the order of the sub-step (unlike (5.31)'s
    clip, no switch time is predicted)."""
    p = loop.true_plant
    lam_m, lam_free = p.R_a / p.L_a, _lam_free(loop)
    pad = jnp.zeros(x.shape[0] - 2, x.dtype)

    def frozen(V):  # clipped or in the dead band
        if not loop.saturate:
            return jnp.zeros(2, bool)
        return actuator(V, loop.v_max, loop.dead_zone)[1]

    def step(y, f, V, g, h):
        fr = frozen(V)
        lam = jnp.concatenate([jnp.where(fr, lam_m, lam_free).astype(x.dtype), pad])
        return _etd_shifted(p, g, y, f, jax.lax.stop_gradient(lam), 0.0, h,
                            last_voltage=True, n_motor=loop.n_motor, integrating=~fr)

    f0, V0 = fv(x, 0.0)
    whole, V_end = step(x, f0, V0, fv, dt)
    redo = jnp.any(frozen(V_end) != frozen(V0)) | (_region(loop, whole) != _region(loop, x))

    def substeps(_):
        h = dt / SWITCH_SUBSTEPS

        def sub(y, j):
            def g(yy, s, sr=None):
                return fv(yy, j * h + s, None if sr is None else j * h + sr)

            return step(y, *g(y, 0.0), g, h)[0], None

        y, _ = jax.lax.scan(sub, x, jnp.arange(SWITCH_SUBSTEPS, dtype=x.dtype))
        return jnp.where(redo, y, whole)

    return jax.lax.cond(_any(redo, batch_axis), substeps, lambda _: whole, None)


def _exp_two_part(loop: ClosedLoop, fv, x: State, f0: State, V0: Pair, dt) -> State:
    """One step of `dt` [s] in two parts, split where a wheel's clip is predicted to begin or
    end (so that neither part meets a switch of the pole); `f0`, `V0`: `fv(x, 0)`.

    1. to τ, with the pole active on the wheels clipped (or in the dead band) at the start;
       τ is where a clipped wheel whose law pulls it back has relaxed to the clip's edge
       (exactly: T − T_qs decays as exp(−λ·t)), or 0.9 of the time an unclipped wheel's
       voltage needs to reach a frozen range at its present rate, else dt;
    2. from τ to dt, with the pole active where the wheel stays clipped (its law pushes
       outward), sits in the dead band, or reaches a frozen range within the rest; a wheel
       that leaves the clip starts it exactly on the clip's edge.
    """
    p = loop.true_plant
    lam_m, lam_free = p.R_a / p.L_a, _lam_free(loop)
    edge = loop.v_max + loop.dead_zone
    has_dz = loop.dead_zone > 0
    pad = jnp.zeros(x.shape[0] - 2, x.dtype)
    t_switch, lam1, inward = _predict(loop, x, f0, V0)
    tau = jnp.clip(jnp.min(jnp.where(inward, t_switch, 0.9 * t_switch)), 0.0, dt)
    x_mid = _etd_shifted(p, fv, x, f0, jax.lax.stop_gradient(lam1), 0.0, tau,
                         n_motor=loop.n_motor)

    def rest(y):
        f1, V1 = fv(y, tau)
        v1, D1, _, _, c1, band1 = _motor(loop, y, f1, V1)
        stays = c1 & (jnp.sign(V1) * D1 > 0)
        # A wheel that leaves the clip is put exactly on its edge (V_cmd = ±edge; it is
        # within about |D|/λ of it after part 1), so that the explicit stages of part 2 do
        # not see the pole; the field follows: Ṫ = D there, and u̇, ṙ are linear in T.
        leaving = c1 & ~stays
        dT = jnp.where(leaving, -p.K_m / p.R_a * (V1 - jnp.sign(V1) * edge), 0.0)
        y = y.at[:2].add(dT)
        f1 = f1.at[:2].set(jnp.where(leaving, D1, f1[:2]))
        f1 = f1.at[2:4].add(body_accelerations(p, dT))
        V1 = jnp.where(leaving, jnp.sign(V1) * edge, V1)
        c1 = c1 & ~leaving
        v1 = p.R_a / p.K_m * f1[:2]
        ahead = V1 + (dt - tau) * v1
        lo, hi = jnp.minimum(V1, ahead), jnp.maximum(V1, ahead)
        reaches = ~c1 & ((jnp.maximum(jnp.abs(lo), jnp.abs(hi)) > edge)
                         | (has_dz & (lo < loop.dead_zone) & (hi > -loop.dead_zone)))
        stiff = stays | band1 | reaches
        lam2 = jnp.concatenate([jnp.where(stiff, lam_m, lam_free).astype(y.dtype), pad])
        return _etd_shifted(p, fv, y, f1, jax.lax.stop_gradient(lam2), tau, dt - tau,
                            n_motor=loop.n_motor)

    return jax.lax.cond(tau < dt, rest, lambda y: y, x_mid)


def _row_at(stages, s, dt):
    """[c, ċ] at offset `s` ∈ [0, dt] into a step from its three stage rows (t, t + dt/2,
    t + dt): c linear between the rows, ċ the row's at or before s, and at s = dt the
    midpoint row's (the slope of the piece the step ends in, `_rk4_step_at`): exact between
    knots of a piecewise-linear profile."""
    if isinstance(s, float) and s == 0.0:  # the step's start row itself (the same numbers),
        # so that XLA sees the same law as at a metric sample at the start and computes it once
        return (stages[0, 0], stages[0, 1], *_row_time(stages[0]))
    half = dt / 2
    first = s < half
    w = jnp.where(first, s / half, (s - half) / half)
    c = jnp.where(first, stages[0, 0] + w * (stages[1, 0] - stages[0, 0]),
                  stages[1, 0] + w * (stages[2, 0] - stages[1, 0]))
    rate = jnp.where(first, stages[0, 1], stages[1, 1])
    if stages.shape[-1] > 2:  # [c, ċ, t] rows: a perturbed loop reads the time too
        return c, rate, stages[0, 2] + s
    return c, rate


def _exp_step_at(loop: ClosedLoop, x: State, dt, stages: Float[Array, "3 2"],
                 batch_axis=None, knot: Float[Array, " 4"] | None = None) -> State:
    """One exp-motor step of `loop`, given [c, ċ] at the stage times t, t + dt/2, t + dt
    (`_row_at`: the rows of a (part-)step hold no knot inside it, so the rate time is not
    needed), split at a knot inside the step (`_split_at_knot`)."""
    def step_on(y, h, rows, first=False):
        return _exp_motor(
            loop, lambda yy, s, sr=None: loop.field_and_voltage(yy, *_row_at(rows, s, h)),
            y, h, batch_axis)

    return _split_at_knot(step_on, x, dt, stages, knot, batch_axis)


def _fixed_target(loop) -> bool:
    """Whether `loop` reads c(t) of the time (the PWAPV loop with the fixed target), so that
    a stage can take ċ of another time than c (`_rk4_step_at`)."""
    return isinstance(loop, ClosedLoop) and not loop.target.designed


def _exp_step(loop: ClosedLoop, profile: CurvatureProfile, t, x, dt, batch_axis=None,
              split=True) -> State:
    """One exp-motor step at time `t` [s] (the curvature read from `profile`); `fv(y, s, sr)`
    takes ċ at offset `sr` (the stage at a (part-)step's end: its midpoint, `_rk4_step_at`).
    With c(t) of the time, that of `_exp_step_at` on the profile's rows, split at a knot."""
    if _fixed_target(loop):
        rows, knot = _rows_and_knot(profile, t, dt, split)
        return _exp_step_at(loop, x, dt, rows, batch_axis, knot)

    def fv(y, s, sr=None):
        # at the start, t itself: the law a metric sample at t reads (XLA computes it once)
        ts = t if isinstance(s, float) and s == 0.0 else t + s
        c, rate = loop.curvature_at(ts, y, profile)
        if sr is not None and _fixed_target(loop):
            rate = profile.rate(t + sr)
        return loop.field_and_voltage(y, c, rate, ts)

    return _exp_motor(loop, fv, x, dt, batch_axis)


# The fixed-step methods, and those among them that are explicit Runge–Kutta methods (an
# uncancelled motor pole bounds their step by `real_stability`; exp-motor integrates it exactly).
FIXED_STEP_METHODS = ("rk4", "exp-motor", "dopri8")
EXPLICIT_METHODS = ("rk4", "dopri8")


def check_fixed_method(method: str, loop) -> None:
    """**Raises:** `ValueError` unless `method` is a fixed-step method `loop` can use
    ("exp-motor" needs a `ClosedLoop` or `SoeantoLoop` at the actuator level: only there is
    a motor; both share the voltage layer and the state layout [T_R, T_L, u, r, ...]; with
    the current loop too)."""
    if method not in FIXED_STEP_METHODS:
        raise ValueError(f"integrator: expected one of {', '.join(FIXED_STEP_METHODS)}, found "
                         f"{method!r}")
    from ._baseline import SoeantoLoop  # here: _baseline imports _closed_loop, as we do

    if method == "exp-motor" and not (isinstance(loop, (ClosedLoop, SoeantoLoop))
                                      and loop.level == "actuator"):
        raise ValueError(f"integrator 'exp-motor': expected the PWAPV loop at level "
                         f"'actuator' or the baseline's (SoeantoLoop; it integrates the motor "
                         f"currents), found {type(loop).__name__} at level {loop.level!r}")


def fixed_step_at(loop: ClosedLoop, x: State, dt, stages: Float[Array, "3 2"],
                  method: str = "rk4", batch_axis: str | None = None,
                  knot: Float[Array, " 4"] | None = None) -> State:
    """One fixed step of `method` ("rk4", "exp-motor" or "dopri8") given [c, ċ] at the stage times.

    `batch_axis`: the `axis_name` of the `jax.vmap` over trajectories this step runs under,
    if any; the branches of a step (exp-motor's, RK4's split at a knot) are then taken for
    the whole batch (`_exp_motor`, `_rk4_step_at`), with the same result for each trajectory
    up to rounding. `knot`: the step's row of `step_knots` (both methods split the step
    there, `_split_at_knot`)."""
    if method == "exp-motor":
        return _exp_step_at(loop, x, dt, stages, batch_axis, knot)
    if method == "rk4":
        return _rk4_step_at(loop, x, dt, stages, knot, batch_axis)
    return _tableau_step_at(loop, x, dt, stages, knot, batch_axis, method)


def fixed_step(loop, profile: CurvatureProfile, t, x, dt, method: str = "rk4",
               batch_axis: str | None = None, split: bool = True) -> State:
    """One fixed step of `method` ("rk4", "exp-motor" or "dopri8") at time `t` [s] on `profile`
    (`batch_axis`: as `fixed_step_at`; `split` (static): split the step at a knot of c(t)
    inside it, `_split_at_knot`; False for a step known to hold none)."""
    if method == "exp-motor":
        return _exp_step(loop, profile, t, x, dt, batch_axis, split)
    return _rk4_step(loop, profile, t, x, dt, batch_axis, split, method)


def _rows_and_knot(profile: CurvatureProfile, t, dt, split: bool):
    """The stage rows [c, ċ, t] at t, t + dt/2, t + dt of a step from `t`, and its knot
    row (`step_knots`; None unless `split`)."""
    ts = jnp.stack([t, t + dt / 2, t + dt])
    rows = jnp.concatenate([curvature_at(profile, ts), ts[:, None]], axis=1)
    return rows, (step_knots(profile, ts[:1], dt)[0] if split else None)


def _rk4_step(loop, profile: CurvatureProfile, t, x, dt, batch_axis=None, split=True,
              method: str = "rk4") -> State:
    """One step of the explicit `method` ("rk4", "dopri8") of `loop.vector_field(t, x,
    profile)` (any loop, e.g. the baseline's, whose curvature depends on its state); with
    c(t) of the time, that of `fixed_step_at` on the profile's rows at t, t + dt/2, t + dt,
    split at a knot inside the step."""
    if _fixed_target(loop):
        rows, knot = _rows_and_knot(profile, t, dt, split)
        return fixed_step_at(loop, x, dt, rows, method, batch_axis, knot)
    if method == "rk4":
        return _rk4(lambda y, s: loop.vector_field(s, y, profile), x, dt,
                    (t, t + dt / 2, t + dt))
    return _explicit_rk(lambda y, th: loop.vector_field(t + th * dt, y, profile), x, dt, method)


def solve_rk4(loop: ClosedLoop, profile: CurvatureProfile, x0: State, t0: float, dt: float,
              n_save: int, save_every: int = 1, method: str = "rk4",
              batch_axis: str | None = None) -> Trajectory:
    """Fixed-step classical RK4 (or `method`) in `lax.scan` (the fast path for batches).

    **Arguments:**

    - `loop`, `profile`, `x0`: as `solve_reference`.
    - `t0`: start time [s]; `dt`: step [s] (may be traced).
    - `n_save` (static): number of samples after the initial one.
    - `save_every` (static): steps between samples; samples are t0 + k·save_every·dt,
      k = 0..n_save.
    - `method` (static): "rk4", "exp-motor" or "dopri8" (`FIXED_STEP_METHODS`, module
      docstring).
    - `batch_axis` (static): the `axis_name` of a `jax.vmap` over trajectories this runs
      under (`fixed_step_at`): with it a batch of exp-motor runs pays for the sub-steps of
      a switching step only in the steps where some member switches, and a batch over
      several profiles pays for a step's split at a knot of c(t) only in the steps where
      some member's profile has one. Without it, under a `vmap` over profiles, every step
      computes the split too (about 3× the work); over initial conditions on one profile
      it makes no difference.
    """
    def inner(carry, j, split=True):
        x, k = carry
        t = t0 + (k * save_every + j) * dt  # from the index, so time does not drift
        return (fixed_step(loop, profile, t, x, dt, method, batch_axis, split), k), None

    def steps(x, k):
        def run(y, split):
            return jax.lax.scan(lambda cj, j: inner(cj, j, split), (y, k),
                                jnp.arange(save_every))[0][0]

        if not _fixed_target(loop):  # its steps read c(s) of the state: no known knots
            return run(x, True)
        ts = t0 + (k * save_every + jnp.arange(save_every)) * dt
        return split_at_knots(step_knots(profile, ts, dt), dt, batch_axis, run, x)

    def outer(carry, k):
        x, h = carry
        if sampled(loop):  # noise and held commands: held over the steps they cover
            js = k * save_every + jnp.arange(save_every)
            ts = t0 + js * dt
            x, h = held_steps(loop, x, dt, js, ts,
                              lambda lp, y, t: fixed_step(lp, profile, t, y, dt, method,
                                                          batch_axis),
                              lambda y, t: (*loop.curvature_at(t, y, profile), t), h)
        else:
            x = steps(x, k)
        return (x, h), (x, h)

    h0 = hold_buffer(loop, x0.dtype)
    _, (xs, hs) = jax.lax.scan(outer, (x0, h0), jnp.arange(n_save))
    xs = jnp.concatenate([x0[None], xs])
    ts = t0 + jnp.arange(n_save + 1) * (save_every * dt)
    holds = (jnp.arange(n_save + 1) * save_every, jnp.concatenate([h0[None], hs]))
    return _with_outputs(loop, profile, ts, xs, n_save * save_every, True, dt,
                         holds if sampled(loop) else None)


def simulate(loop: ClosedLoop, profile: CurvatureProfile, x0, t_final: float, *,
             t0: float = 0.0, dt_save: float = 0.1, method: str = "tsit5",
             dt: float = 0.01, rtol: float = 1e-8, atol: float = 1e-10,
             max_steps: int = 200_000) -> Trajectory:
    """Simulate one trajectory from `t0` to `t_final` (not jitted as a whole).

    **Arguments:**

    - `x0`: (3,) kinematic initial error or a full (N,) state (see
      `ClosedLoop.initial_state`).
    - `t_final`: final time [s]; `dt_save`: sampling interval of the output [s].
    - `method`: "tsit5" (reference, adaptive), "rk4", "exp-motor" or "dopri8" (fixed step
      `dt`, which must divide `dt_save`; "exp-motor" only at the actuator level, module
      docstring).

    The returned `Trajectory` reports no peaks: its inputs are per sample, so a maximum over
    them understates one between samples; `dt_save = dt` saves every step (under a
    zero-order hold the sampling must keep each sample a control instant, so the finest is
    the control period, over which the applied command is constant).
    """
    if not t_final > t0:
        raise ValueError(f"simulate: expected t_final > t0 = {t0}, found {t_final}")
    if not dt_save > 0:
        raise ValueError(f"simulate: expected dt_save > 0, found {dt_save}")
    x0 = loop.initial_state(x0, profile, t0)
    n_save = max(1, int(round((t_final - t0) / dt_save)))
    if sampled(loop):
        if method not in FIXED_STEP_METHODS:
            raise ValueError(f"simulate: a loop with measurement noise or digital control "
                             f"holds samples over fixed steps: expected method 'rk4', 'exp-motor' "
                             f"or 'dopri8', found {method!r}")
        check_sampling(loop.perturbation, dt, dt_save)
    if method == "tsit5":
        ts = jnp.asarray(np.linspace(t0, t_final, n_save + 1))
        return _reference_jit(loop, profile, x0, ts, rtol=rtol, atol=atol,
                              max_steps=max_steps)
    if method in FIXED_STEP_METHODS:
        check_fixed_method(method, loop)
        return _rk4_jit(loop, profile, x0, t0, dt, n_save, contract.save_every(dt, dt_save),
                        method)
    raise ValueError(f"simulate: expected method 'tsit5', 'rk4', 'exp-motor' or 'dopri8', found "
                     f"{method!r}")


@eqx.filter_jit
def _rk4_jit(loop, profile, x0, t0, dt, n_save, save_every, method="rk4"):
    return solve_rk4(loop, profile, x0, t0, dt, n_save, save_every, method)


_reference_jit = eqx.filter_jit(solve_reference)

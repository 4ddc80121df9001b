"""Integrators for one closed-loop trajectory: diffrax Tsit5 (reference) and RK4 in `lax.scan`.

Both take a single initial state and profile; batch with `jax.vmap` at the call site. Both
are jit-compatible; their numbers of steps are static.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import pwapv_contract as contract

from ._closed_loop import ClosedLoop
from ._custom_types import FlagPath, InputPath, RegionPath, State, StatePath, Times
from ._paths import CurvatureProfile


class Trajectory(eqx.Module):
    """A simulated trajectory sampled at times `t`.

    **Fields:**

    - `t`: (T,) sample times [s].
    - `x`: (T, N) states in the level's layout (see `ClosedLoop.state_names`).
    - `inputs`: (T, p) inputs of the level: r_des, [T_R, T_L] or [V_R, V_L] (applied).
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
                  num_steps, success) -> Trajectory:
    inputs, rd, region, sat = jax.vmap(lambda t, x: loop.outputs(t, x, profile))(ts, xs)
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


def _rk4(f, x: State, dt, stages) -> State:
    """One classical RK4 step of `f(x, stage)` from `x`; `stages[0]`, `stages[1]`,
    `stages[2]` describe the stage times t, t + dt/2 and t + dt."""
    k1 = f(x, stages[0])
    k2 = f(x + dt / 2 * k1, stages[1])
    k3 = f(x + dt / 2 * k2, stages[1])
    k4 = f(x + dt * k3, stages[2])
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _rk4_step_at(loop: ClosedLoop, x: State, dt, stages: Float[Array, "3 2"]) -> State:
    """One RK4 step of `loop.field`, given [c, ċ] at the three stage times (rows): the
    PWAPV loop depends on time only through them."""
    return _rk4(lambda y, row: loop.field(y, row[0], row[1]), x, dt, stages)


def _rk4_step(loop, profile: CurvatureProfile, t, x, dt) -> State:
    """One RK4 step of `loop.vector_field(t, x, profile)` (any loop, e.g. the baseline's,
    whose curvature depends on its state)."""
    return _rk4(lambda y, s: loop.vector_field(s, y, profile), x, dt, (t, t + dt / 2, t + dt))


def solve_rk4(loop: ClosedLoop, profile: CurvatureProfile, x0: State, t0: float, dt: float,
              n_save: int, save_every: int = 1) -> Trajectory:
    """Fixed-step classical RK4 in `lax.scan` (the fast path for batches).

    **Arguments:**

    - `loop`, `profile`, `x0`: as `solve_reference`.
    - `t0`: start time [s]; `dt`: step [s] (may be traced).
    - `n_save` (static): number of samples after the initial one.
    - `save_every` (static): steps between samples; samples are t0 + k·save_every·dt,
      k = 0..n_save.
    """
    def inner(carry, j):
        x, k = carry
        t = t0 + (k * save_every + j) * dt  # from the index, so time does not drift
        return (_rk4_step(loop, profile, t, x, dt), k), None

    def outer(x, k):
        (x, _), _ = jax.lax.scan(inner, (x, k), jnp.arange(save_every))
        return x, x

    _, xs = jax.lax.scan(outer, x0, jnp.arange(n_save))
    xs = jnp.concatenate([x0[None], xs])
    ts = t0 + jnp.arange(n_save + 1) * (save_every * dt)
    return _with_outputs(loop, profile, ts, xs, n_save * save_every, True)


def simulate(loop: ClosedLoop, profile: CurvatureProfile, x0, t_final: float, *,
             t0: float = 0.0, dt_save: float = 0.1, method: str = "tsit5",
             dt: float = 0.01, rtol: float = 1e-8, atol: float = 1e-10,
             max_steps: int = 200_000) -> Trajectory:
    """Simulate one trajectory from `t0` to `t_final` (not jitted as a whole).

    **Arguments:**

    - `x0`: (3,) kinematic initial error or a full (N,) state (see
      `ClosedLoop.initial_state`).
    - `t_final`: final time [s]; `dt_save`: sampling interval of the output [s].
    - `method`: "tsit5" (reference, adaptive) or "rk4" (fixed step `dt`, which must divide
      `dt_save`).
    """
    if not t_final > t0:
        raise ValueError(f"simulate: expected t_final > t0 = {t0}, found {t_final}")
    if not dt_save > 0:
        raise ValueError(f"simulate: expected dt_save > 0, found {dt_save}")
    x0 = loop.initial_state(x0, profile, t0)
    n_save = max(1, int(round((t_final - t0) / dt_save)))
    if method == "tsit5":
        ts = jnp.asarray(np.linspace(t0, t_final, n_save + 1))
        return _reference_jit(loop, profile, x0, ts, rtol=rtol, atol=atol,
                              max_steps=max_steps)
    if method == "rk4":
        return _rk4_jit(loop, profile, x0, t0, dt, n_save, contract.save_every(dt, dt_save))
    raise ValueError(f"simulate: expected method 'tsit5' or 'rk4', found {method!r}")


@eqx.filter_jit
def _rk4_jit(loop, profile, x0, t0, dt, n_save, save_every):
    return solve_rk4(loop, profile, x0, t0, dt, n_save, save_every)


_reference_jit = eqx.filter_jit(solve_reference)

"""Gradient refinement of the PWAPV gains with optax, on a smooth closed-loop surrogate.

This is option (b) of the tuning issue: differentiate the batched closed loop directly with
respect to the controller's gains, rather than through the SDP. It was chosen because the
closed loop is already differentiable JAX code, while a differentiable SDP layer needs SCS at
tight tolerance (Clarabel's PSD-cone gradients are wrong for cones of 4x4 and larger, see the
findings), re-solves the whole SDP at every step, and its gradient is of the SDP's solution,
not of the measured behaviour. The price is that the refined gains leave the certificate's
feasible set in general, so they are re-certified afterwards (numpy LMI re-check and the
sampled Lyapunov check) and reported as what they are.

What is refined: Y_i(c) of every region (so K_i = Y_i Q^{-1} with Q fixed) and k_i(c) of the
regions other than the central one, whose k must keep the equilibrium a_i* + B k_i* = 0.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from ._closed_loop import ClosedLoop
from ._controller import wrap_angle
from ._integrate import solve_rk4
from ._paths import CurvatureProfile


def _trainable(loop: ClosedLoop) -> dict:
    c = loop.controller
    return {"Y0": c.Y0, "Y1": c.Y1, "k0": c.k0, "k1": c.k1}


def with_gains(loop: ClosedLoop, gains: dict) -> ClosedLoop:
    """`loop` with its controller's Y0, Y1, k0, k1 replaced; the central k is kept."""
    c = loop.controller
    istar = c.istar
    k0 = gains["k0"].at[istar].set(c.k0[istar])
    k1 = gains["k1"].at[istar].set(c.k1[istar])
    new = eqx.tree_at(lambda m: (m.Y0, m.Y1, m.k0, m.k1), c, (gains["Y0"], gains["Y1"], k0, k1))
    return eqx.tree_at(lambda m: m.controller, loop, new)


def surrogate(loop: ClosedLoop, profile: CurvatureProfile, x0, dt, n_save: int,
              save_every: int, scale):
    """Smooth cost of ONE trajectory: the time average of log(1 + |x1|^2 / scale^2).

    The logarithm keeps trajectories that start far away (theta ~ pi) from dominating, and it
    is small exactly when the error is below `scale` most of the time, which is what the
    converged fraction rewards.

    **Arguments:** `loop` (any level), `profile`, `x0` (the level's full state), `dt` [s],
    `n_save`, `save_every` (static, as `solve_rk4`), `scale`: () error scale (mixed rad and m).
    """
    traj = solve_rk4(loop, profile, x0, 0.0, dt, n_save, save_every)
    x1 = jax.vmap(loop.kinematic_state)(traj.x)
    err2 = wrap_angle(x1[:, 0]) ** 2 + x1[:, 1] ** 2 + x1[:, 2] ** 2
    return jnp.mean(jnp.log1p(err2 / scale ** 2))


def batch_surrogate(gains: dict, loop: ClosedLoop, t_knots, c_knots, x0s, pidx, dt,
                    n_save: int, save_every: int, scale):
    """Mean `surrogate` over a batch; `t_knots`, `c_knots` (P, K) are the stacked profiles."""
    loop = with_gains(loop, gains)

    def one(x0, i):
        profile = CurvatureProfile(t_knots[i], c_knots[i])
        full = loop.initial_state(x0, profile)
        return surrogate(loop, profile, full, dt, n_save, save_every, scale)

    return jnp.mean(jax.vmap(one)(x0s, pidx))


def refine_gains(loop: ClosedLoop, t_knots, c_knots, x0s, pidx, *, dt: float, n_save: int,
                 save_every: int, scale: float = 0.05, steps: int = 20,
                 learning_rate: float = 1e-2) -> tuple[ClosedLoop, list[float]]:
    """Adam steps on the gains to lower the batch surrogate.

    **Arguments:**

    - `loop`: the closed loop whose controller is refined.
    - `t_knots`, `c_knots`: (P, K) profile knots; `x0s`: (B, 3) initial errors;
      `pidx`: (B,) profile of each initial condition.
    - `dt`, `n_save`, `save_every`: the RK4 grid; `scale`: the surrogate's error scale.
    - `steps`, `learning_rate`: optax Adam settings.

    **Returns:** the refined loop and the surrogate value before each step and at the end.
    """
    args = (loop, jnp.asarray(t_knots), jnp.asarray(c_knots), jnp.asarray(x0s),
            jnp.asarray(pidx), jnp.asarray(dt), n_save, save_every, jnp.asarray(scale))
    value_and_grad = eqx.filter_jit(jax.value_and_grad(batch_surrogate))
    opt = optax.adam(learning_rate)
    gains = _trainable(loop)
    state = opt.init(gains)
    history = []
    for _ in range(steps):
        value, grad = value_and_grad(gains, *args)
        history.append(float(value))
        updates, state = opt.update(grad, state, gains)
        gains = optax.apply_updates(gains, updates)
    history.append(float(value_and_grad(gains, *args)[0]))
    return with_gains(loop, gains), history

"""Trajectories per second: fixed-step RK4 in `lax.scan` under `vmap` vs diffrax Tsit5.

Usage: python benchmarks/bench_closed_loop.py [--level kinematic] [--n 1000] [--t-final 200]
Uses the hand-written demo controller on the thesis scenario, with random initial errors.
"""

import argparse
import time

import jax


jax.config.update("jax_enable_x64", True)
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import pwapv_jax as pj  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--level", default="kinematic", choices=tuple(pj.LEVELS))
    p.add_argument("--n", type=int, default=1000, help="batch size for RK4")
    p.add_argument("--n-ref", type=int, default=20, help="batch size for Tsit5")
    p.add_argument("--t-final", type=float, default=200.0)
    p.add_argument("--dt", type=float, default=0.05)
    a = p.parse_args()

    art = pj.demo_artifact()
    loop = pj.ClosedLoop.build(pj.PWAPVController.from_artifact(art),
                               pj.Plant.from_artifact(art), a.level)
    prof = pj.thesis_profile()
    rng = np.random.default_rng(0)
    x1 = rng.uniform([-np.pi, -0.5, -0.5], [np.pi, 0.5, 0.5], (a.n, 3))
    x0 = jnp.stack([loop.initial_state(jnp.asarray(x), prof) for x in x1])
    n_steps = int(round(a.t_final / a.dt))

    @eqx.filter_jit
    def rk4(x0):
        return jax.vmap(lambda x: pj.solve_rk4(loop, prof, x, 0.0, a.dt, 10, n_steps // 10).x)(x0)

    @eqx.filter_jit
    def ref(x0):
        ts = jnp.linspace(0.0, a.t_final, 11)
        return jax.vmap(lambda x: pj.solve_reference(loop, prof, x, ts, rtol=1e-6,
                                                     atol=1e-8).x)(x0)

    for name, fn, xs in (("rk4", rk4, x0), ("tsit5", ref, x0[: a.n_ref])):
        jax.block_until_ready(fn(xs))  # compile
        t0 = time.perf_counter()
        jax.block_until_ready(fn(xs))
        dt = time.perf_counter() - t0
        print(f"{name:6s} level={a.level} batch={xs.shape[0]} t_final={a.t_final:g} s: "
              f"{xs.shape[0] / dt:.0f} trajectories/s ({jax.devices()[0].platform})")


if __name__ == "__main__":
    main()

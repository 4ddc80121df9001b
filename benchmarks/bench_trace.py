"""How much program the evaluator hands to XLA: traced equations and trace time per level.

    python benchmarks/bench_trace.py [--levels kinematic dynamic actuator]
                                     [--derivatives thesis exact]
                                     [--methods rk4 exp-motor dopri8] [--compile]

For each level, derivative mode and fixed-step method (exp-motor at the actuator level only),
the chunk program of `evaluate` (4 trajectories, one curvature profile, 20 s at dt 0.05 s) is
traced with `jax.make_jaxpr`, and its equations
are counted, those inside scans, conds and nested calls included. The count does not depend
on the machine's load, the trace time does (so the load is printed beside it). `--compile`
also lowers and compiles each program and reports XLA's compile time.

The count is the measure of "less to compile": the trace and XLA's compile time both grow
with it.
"""

import argparse
import os
import time

import jax
import jax.numpy as jnp


jax.config.update("jax_enable_x64", True)

import pwapv  # noqa: E402
import pwapv_jax as pj  # noqa: E402
from pwapv_jax import _evaluate as ev  # noqa: E402


CONTROLLER = os.path.join(os.path.dirname(__file__), "..", "tests", "data",
                          "jax_demo_controller.json")


def count_eqns(jaxpr) -> int:
    """Equations of `jaxpr`, with those of every sub-jaxpr (scan, cond, pjit bodies)."""
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for param in eqn.params.values():
            for sub in param if isinstance(param, (list, tuple)) else (param,):
                inner = getattr(sub, "jaxpr", sub)
                inner = getattr(inner, "jaxpr", inner) if not hasattr(inner, "eqns") else inner
                if hasattr(inner, "eqns"):
                    n += count_eqns(inner)
    return n


def measure(level: str, derivatives: str, method: str, do_compile: bool) -> dict:
    art = pwapv.load_artifact(CONTROLLER)
    ctl, plant = pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)
    loop = pj.ClosedLoop.build(ctl, plant, level, derivatives=derivatives, k_vel=1.0,
                               k_torque=1.0)
    settings = ev.EvalSettings.make(20.0, 0.05, 0.5, window=5.0, method=method)
    batch = ev.stack_profiles([pj.random_profile(0, 40.0, -1.0, 1.0, 2.0, n_pieces=3)])
    pidx = jnp.zeros(4, int)
    x0s = jax.vmap(lambda x0, i: ev.full_initial_state(loop, x0, batch[i]))(
        jnp.zeros((4, 3)), pidx)

    def chunk(a, b):
        return ev._chunk_fn(loop, batch, settings, a, b)

    start = time.perf_counter()
    closed = jax.make_jaxpr(chunk)(x0s, pidx)
    out = {"trace_s": time.perf_counter() - start, "eqns": count_eqns(closed.jaxpr)}
    if do_compile:
        lowered = jax.jit(chunk).lower(x0s, pidx)
        start = time.perf_counter()
        lowered.compile()
        out["compile_s"] = time.perf_counter() - start
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", nargs="+", default=["kinematic", "dynamic", "actuator"])
    parser.add_argument("--derivatives", nargs="+", default=["thesis", "exact"])
    parser.add_argument("--methods", nargs="+", default=["rk4"],
                        choices=["rk4", "exp-motor", "dopri8"])
    parser.add_argument("--compile", action="store_true", help="also time XLA's compile")
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()}")
    print("| level | derivatives | method | traced equations | trace [s] |"
          + (" compile [s] |" if args.compile else ""))
    print("|---|---|---|---|---|" + ("---|" if args.compile else ""))
    for level in args.levels:
        for derivatives in args.derivatives if level != "kinematic" else ["thesis"]:
            for method in args.methods:
                if method == "exp-motor" and level != "actuator":
                    continue
                m = measure(level, derivatives, method, args.compile)
                print(f"| {level} | {derivatives} | {method} | {m['eqns']:,} | "
                      f"{m['trace_s']:.1f} |"
                      + (f" {m['compile_s']:.1f} |" if args.compile else ""), flush=True)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()

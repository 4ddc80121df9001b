"""What limits one actuator-level RK4 step on a CPU: its HLO, its bytes and a roofline.

    python benchmarks/bench_step.py                  # chunks 256, 1024, 4096; 400 steps
    python benchmarks/bench_step.py --chunks 1024 --steps 200 --reps 2   # quicker
    python benchmarks/bench_step.py --variants     # + layout, unrolling, fewer kernels

Prints, for float64 and float32, on ONE JAX device (about one core):

1. **The compiled step.** One vmapped RK4 step of the actuator-level closed loop (the demo
   controller of `bench_evaluate.py`, backstepping gains 1 1/s, dt 0.02 s) over a chunk,
   compiled by XLA: the number of fused kernels in its entry computation
   (`compile().as_text()`), the other instructions, and XLA's cost analysis per trajectory
   (flops, bytes accessed: every kernel's operands and results).
2. **Its speed.** A bare `lax.scan` of `--steps` such steps, per chunk size and dtype,
   interleaved, best of `--reps`: trajectory-steps per second of wall time and per second of
   the process's CPU time (on a machine shared with other jobs the CPU time is the steadier
   figure), with the achieved FLOP/s and bytes/s.
3. **Variants** (`--variants`, float64, the first chunk size), timed interleaved with the
   current step: the batch as (7, B) (struct of arrays); the step scan with `unroll=2` and
   `unroll=4`; and `PWAPVController.wrap_state` / `region` patched (here only) back to
   their form before issue 14 (`.at[].set` and `jnp.sum` instead of `jnp.where` and unrolled
   adds), with the largest state difference against the current step after the scan.
4. **The roofline.** On the same device, the fused-elementwise ceiling of `bench_evaluate.py`
   (a jitted Horner polynomial of degree 64 over 2^22 values: 128 flops per element in one
   loop) and a streaming a·x + y over 2^24 values, in both dtypes.

The speed needed for issue 14's 200x at dt 0.02 follows from bench_evaluate's scipy rate
(4.49 trajectories/s in the README): 898 trajectories/s x 10,000 steps = 9.0 M
trajectory-steps/s on 2 devices.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
from pathlib import Path

import jax


jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _ceilings import axpy_gbps, horner_gflops  # noqa: E402

import pwapv  # noqa: E402
import pwapv_jax as pj  # noqa: E402
from pwapv_jax import _controller, _evaluate as ev  # noqa: E402


DT = 0.02


def compiled_step(step, xs):
    """(fusions, other instructions, flops per trajectory, bytes per trajectory) of the
    batched step `step` compiled for the batch `xs` (trajectories along its largest axis)."""
    compiled = jax.jit(step).lower(xs).compile()
    text = compiled.as_text()
    entry = text[text.index("ENTRY"):]
    entry = entry[: entry.index("\n}")]
    instr = [ln for ln in entry.splitlines() if " = " in ln]
    fusions = sum(bool(re.search(r" fusion\(", ln)) for ln in instr)
    other = sum(not re.search(r" (fusion|parameter|constant|bitcast)\(", ln) for ln in instr)
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    m = max(xs.shape)
    return fusions, other, cost["flops"] / m, cost["bytes accessed"] / m


def timed(fn, *args):
    """(wall seconds, CPU seconds of this process) of one call."""
    t, c = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t, time.process_time() - c


def _wrap_state_at_set(self, x1):
    """`PWAPVController.wrap_state` as it was before issue 14: `.at[].set`."""
    if not self.wrap:
        return x1
    return x1.at[self.state_index].set(_controller.wrap_angle(x1[self.state_index]))


def _region_sum(self, x1):
    """`PWAPVController.region` as it was before issue 14: the facet count by `jnp.sum`."""
    z = self.wrap_state(x1)[self.state_index]
    return jnp.clip(jnp.sum(self.edges[1:-1] < z), 0, self.M - 1)


# The variants of `--variants` (float64, the first chunk size), each against "current":
# the batch as (7, B) (struct of arrays, vmap over axis 1); the step scan unrolled 2 and 4
# times; and the controller's wrap and region as they were before (`.at[].set`, `jnp.sum`).
VARIANTS = ("soa", "unroll2", "unroll4", "at-set-sum")
_PATCH = {"at-set-sum": {"wrap_state": _wrap_state_at_set, "region": _region_sum}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--steps", type=int, default=400, help="RK4 steps per timed scan")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--variants", action="store_true",
                    help=f"also time the variants {', '.join(VARIANTS)} (float64)")
    args = ap.parse_args(argv)
    art = pwapv.load_artifact(Path(__file__).resolve().parent.parent / "tests" / "data"
                              / "jax_demo_controller.json")
    ctl, plant = pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)
    loop = pj.ClosedLoop.build(ctl, plant, "actuator", "thesis", k_vel=1.0, k_torque=1.0)
    prof = pj.thesis_profile()
    settings = ev.EvalSettings.make(200.0, DT, 0.5)
    rng = np.random.default_rng(0)
    x0s = rng.uniform([-0.5, -0.2, -0.2], [0.5, 0.2, 0.2], (max(args.chunks), 3))
    original = {k: getattr(pj.PWAPVController, k) for k in ("wrap_state", "region")}

    def patched(variant):
        for k, f in original.items():
            setattr(pj.PWAPVController, k, _PATCH.get(variant, {}).get(k, f))

    # case (variant, dtype name, chunk) -> (compiled-step figures, jitted scan, batch)
    cases = {}
    todo = [("current", name, m) for name in ("float64", "float32") for m in args.chunks]
    if args.variants:
        todo += [(v, "float64", args.chunks[0]) for v in VARIANTS]
    for variant, name, m in todo:
        patched(variant)
        dtype = jnp.float64 if name == "float64" else jnp.float32
        lp = ev.cast_tree(loop, dtype)
        xs = jax.vmap(lambda x0, lp=lp: ev.full_initial_state(lp, x0, prof))(
            jnp.asarray(x0s[:m], dtype))
        stages = ev._block_stages(prof, 0, settings, dtype)[:3].astype(dtype)
        dt = jnp.asarray(DT, dtype)
        axis = 1 if variant == "soa" else 0
        unroll = {"unroll2": 2, "unroll4": 4}.get(variant, 1)
        one = jax.vmap(lambda x, lp=lp, st=stages, dt=dt: ev.fixed_step_at(lp, x, dt, st, "rk4"),
                       in_axes=axis, out_axes=axis)
        if axis:
            xs = jnp.asarray(xs.T)
        hlo = compiled_step(one, xs)
        run = jax.jit(lambda x, one=one, u=unroll: jax.lax.scan(
            lambda y, _: (one(y), None), x, None, length=args.steps, unroll=u)[0])
        out = run(xs)  # compile; the state after the steps, to compare variants
        cases[(variant, name, m)] = (hlo, run, xs, np.asarray(out.T if axis else out))
    patched("current")
    best = {}
    for _ in range(args.reps):
        for key, (_, run, xs, _) in cases.items():
            patched(key[0])
            w, c = timed(run, xs)
            old = best.get(key, (math.inf, math.inf))
            best[key] = (min(old[0], w), min(old[1], c))
    patched("current")
    dev = jax.devices()[0]
    print(f"\nMachine: {dev.platform} ({dev.device_kind}), {os.cpu_count()} CPU cores visible, "
          f"1 JAX device; jax {jax.__version__}; load average {os.getloadavg()[0]:.1f} "
          f"(shared machine: compare ratios within this run); {args.steps} steps per scan, "
          f"best of {args.reps}\n")
    print("| variant | dtype | chunk | fused kernels per step | other instructions | flops per "
          "trajectory-step | bytes accessed per trajectory-step |")
    print("|---|---|---|---|---|---|---|")
    for (variant, name, m), (h, _, _, _) in cases.items():
        print(f"| {variant} | {name} | {m} | {h[0]} | {h[1]} | {h[2]:.0f} | {h[3]:.0f} |")
    print("\n| variant | dtype | chunk | M trajectory-steps/s (wall) | M trajectory-steps per CPU "
          "s | GFLOP/s (wall) | GB/s accessed (wall) | µs per kernel (wall) | max abs state "
          "difference to current |")
    print("|---|---|---|---|---|---|---|---|---|")
    for key, (w, c) in best.items():
        variant, name, m = key
        h, _, _, out = cases[key]
        ref = cases[("current", name, m)][3]
        rate = m * args.steps / w
        print(f"| {variant} | {name} | {m} | {rate / 1e6:.2f} | {m * args.steps / c / 1e6:.2f} | "
              f"{rate * h[2] / 1e9:.2f} | {rate * h[3] / 1e9:.2f} | "
              f"{w / args.steps / h[0] * 1e6:.1f} | {np.abs(out - ref).max():.1e} |")
    print("\n| dtype | Horner ceiling GFLOP/s (1 device) | a*x+y GB/s (1 device) |")
    print("|---|---|---|")
    for name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
        f, b = horner_gflops(dtype=dtype, reps=args.reps), axpy_gbps(dtype=dtype, reps=args.reps)
        print(f"| {name} | {f:.2f} | {b:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

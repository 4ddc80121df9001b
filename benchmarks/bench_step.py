"""What limits one RK4 step on a CPU: its HLO, its bytes and a roofline.

    python benchmarks/bench_step.py                       # actuator level, chunks 256 1024 4096
    python benchmarks/bench_step.py --before 416dc33      # + the step of that git revision
    python benchmarks/bench_step.py --level kinematic --chunks 1024 --before 416dc33

Prints, for float64 and float32, on ONE JAX device (about one core):

1. **The compiled step.** One vmapped RK4 step of the closed loop at `--level` (the demo
   controller of `bench_evaluate.py`, backstepping gains 1 1/s, dt 0.02 s) over a chunk, as
   the evaluator runs it: the stage curvatures [c, ċ] are a per-trajectory argument (in
   `evaluate` each trajectory reads its profile's row), not constants XLA could fold. The
   number of fused kernels in its entry computation (`compile().as_text()`), the other
   instructions, and XLA's cost analysis per trajectory (flops, bytes accessed: every
   kernel's operands and results).
2. **Its speed.** A bare `lax.scan` of `--steps` such steps (the state carried as the
   evaluator's block scan carries it, new stage rows at every step: rows held over the scan
   would let XLA hoist the curvature-only part of the law out of the loop, which
   `evaluate` cannot), per chunk size and dtype, interleaved, best of
   `--reps`: trajectory-steps per second of wall time and per second of the process's CPU
   time (on a machine shared with other jobs the CPU time is the steadier figure), with the
   achieved FLOP/s and bytes/s, and the largest relative state difference against "now".
3. **Before** (`--before REV`): the same for `pwapv_jax` as of git revision REV (extracted
   into a temporary directory and imported as `pwapv_jax_before`), interleaved with "now".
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
from pwapv_jax import _evaluate as ev  # noqa: E402


DT = 0.02


def compiled_step(step, xs, *rest):
    """(fusions, other instructions, flops per trajectory, bytes per trajectory) of the
    batched step `step` compiled for the batch `xs` (trajectories along its first axis) and
    the further batched arguments `rest`."""
    compiled = jax.jit(step).lower(xs, *rest).compile()
    text = compiled.as_text()
    entry = text[text.index("ENTRY"):]
    entry = entry[: entry.index("\n}")]
    instr = [ln for ln in entry.splitlines() if " = " in ln]
    fusions = sum(bool(re.search(r" fusion\(", ln)) for ln in instr)
    other = sum(not re.search(r" (fusion|parameter|constant|bitcast)\(", ln) for ln in instr)
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    m = xs.shape[0]
    return fusions, other, cost["flops"] / m, cost["bytes accessed"] / m


def timed(fn, *args):
    """(wall seconds, CPU seconds of this process) of one call."""
    t, c = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t, time.process_time() - c


def package_at(rev: str):
    """`pwapv_jax` as of git revision `rev`, imported as `pwapv_jax_before` from a temporary
    directory (its imports are relative, apart from `pwapv_contract`)."""
    import importlib
    import subprocess
    import tempfile

    root = Path(__file__).resolve().parent.parent
    tmp = Path(tempfile.mkdtemp(prefix="bench_step_"))
    tar = subprocess.run(["git", "archive", rev, "pwapv_jax"], cwd=root, capture_output=True,
                         check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar, check=True)
    (tmp / "pwapv_jax").rename(tmp / "pwapv_jax_before")
    sys.path.insert(0, str(tmp))
    return importlib.import_module("pwapv_jax_before")


def step_of(mod, loop, dt):
    """(unpack, step, pack) of one trajectory's RK4 step as `mod`'s evaluator runs it: the
    `_evaluate._Step` where the package has one, else `_integrate._rk4_step_at` on the
    array."""
    ev_mod = importlib_module(mod, "_evaluate")
    if hasattr(ev_mod, "_Step"):
        s = ev_mod._Step(loop, dt, "rk4")
        return s.unpack, s, s.pack
    integ = importlib_module(mod, "_integrate")
    return (lambda x: x), (lambda x, st: integ._rk4_step_at(loop, x, dt, st)), (lambda x: x)


def importlib_module(mod, name):
    import importlib

    return importlib.import_module(f"{mod.__name__}.{name}")


def build_loop(mod, art, level):
    ctl, plant = mod.PWAPVController.from_artifact(art), mod.Plant.from_artifact(art)
    kw = {} if level == "kinematic" else {"k_vel": 1.0, "k_torque": 1.0}
    return mod.ClosedLoop.build(ctl, plant, level, "thesis", **kw)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", choices=("actuator", "kinematic"), default="actuator")
    ap.add_argument("--chunks", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--steps", type=int, default=400, help="RK4 steps per timed scan")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--before", metavar="REV", help="also time the step of git revision REV")
    ap.add_argument("--no-roofline", action="store_true")
    args = ap.parse_args(argv)
    art = pwapv.load_artifact(Path(__file__).resolve().parent.parent / "tests" / "data"
                              / "jax_demo_controller.json")
    prof = pj.thesis_profile()
    settings = ev.EvalSettings.make(200.0, DT, 0.5)
    rng = np.random.default_rng(0)
    x0s = rng.uniform([-0.5, -0.2, -0.2], [0.5, 0.2, 0.2], (max(args.chunks), 3))
    mods = {"now": pj}
    if args.before:
        mods[f"before ({args.before})"] = package_at(args.before)
    # case (variant, dtype name, chunk) -> (compiled-step figures, jitted scan, args, out)
    cases = {}
    for name in args.dtypes:
        dtype = jnp.float64 if name == "float64" else jnp.float32
        for m in args.chunks:
            for variant, mod in mods.items():
                lp = ev.cast_tree(build_loop(mod, art, args.level), dtype)
                xs = jax.vmap(lambda x0, lp=lp: ev.full_initial_state(lp, x0, prof))(
                    jnp.asarray(x0s[:m], dtype))
                # per trajectory, as `evaluate` gives each its profile's rows, and new rows
                # at every step (rows held over the scan would let XLA hoist the c-only
                # part of the law out of the loop, which `evaluate` cannot)
                se = settings.save_every
                rows = jnp.concatenate([
                    ev._block_stages(prof, k, settings, dtype)[2 * np.arange(se)[:, None]
                                                                + np.arange(3)]
                    for k in range(-(-args.steps // se))])[:args.steps]  # (steps, 3, 2)
                seq = jnp.broadcast_to(rows[:, None], (args.steps, m, 3, 2)).astype(dtype) + 0
                unpack, step, pack = step_of(mod, lp, jnp.asarray(DT, dtype))
                one = jax.vmap(lambda x, st, u=unpack, s=step, p=pack: p(s(u(x), st)))
                hlo = compiled_step(one, xs, seq[0])

                def scan(x, sts, u=unpack, s=step, p=pack):
                    def body(y, st):
                        return s(y, st), None
                    return p(jax.lax.scan(body, u(x), sts)[0])

                run = jax.jit(jax.vmap(scan, in_axes=(0, 1)))
                stages = seq
                out = run(xs, stages)  # compile; the state after the steps
                cases[(variant, name, m)] = (hlo, run, (xs, stages), np.asarray(out))
    best = {}
    for _ in range(args.reps):
        for key, (_, run, a, _) in cases.items():
            w, c = timed(run, *a)
            old = best.get(key, (math.inf, math.inf))
            best[key] = (min(old[0], w), min(old[1], c))
    dev = jax.devices()[0]
    print(f"\nMachine: {dev.platform} ({dev.device_kind}), {os.cpu_count()} CPU cores visible, "
          f"1 JAX device; jax {jax.__version__}; load average {os.getloadavg()[0]:.1f} "
          f"(shared machine: compare ratios within this run); level {args.level}; "
          f"{args.steps} steps per scan, best of {args.reps}\n")
    print("| variant | dtype | chunk | fused kernels per step | other instructions | flops per "
          "trajectory-step | bytes accessed per trajectory-step |")
    print("|---|---|---|---|---|---|---|")
    for (variant, name, m), (h, _, _, _) in cases.items():
        print(f"| {variant} | {name} | {m} | {h[0]} | {h[1]} | {h[2]:.0f} | {h[3]:.0f} |")
    print("\n| variant | dtype | chunk | M trajectory-steps/s (wall) | M trajectory-steps per CPU "
          "s | GFLOP/s (wall) | GB/s accessed (wall) | max state difference to now (per "
          "component, relative to its largest value) |")
    print("|---|---|---|---|---|---|---|---|")
    for key, (w, c) in best.items():
        variant, name, m = key
        h, _, _, out = cases[key]
        ref = cases[("now", name, m)][3]
        # per state component, relative to its largest magnitude in the batch
        rel = np.abs(out - ref).max(axis=0) / np.maximum(np.abs(ref).max(axis=0), 1e-300)
        rate = m * args.steps / w
        print(f"| {variant} | {name} | {m} | {rate / 1e6:.2f} | {m * args.steps / c / 1e6:.2f} | "
              f"{rate * h[2] / 1e9:.2f} | {rate * h[3] / 1e9:.2f} | {np.nanmax(rel):.1e} |")
    if args.no_roofline:
        return 0
    print("\n| dtype | Horner ceiling GFLOP/s (1 device) | a*x+y GB/s (1 device) |")
    print("|---|---|---|")
    for name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
        f, b = horner_gflops(dtype=dtype, reps=args.reps), axpy_gbps(dtype=dtype, reps=args.reps)
        print(f"| {name} | {f:.2f} | {b:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

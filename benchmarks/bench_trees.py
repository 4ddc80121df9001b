"""One `evaluate` call timed in two (or more) source trees, in alternating processes.

    git worktree add /tmp/before 08603bc
    python benchmarks/bench_trees.py /tmp/before . --level kinematic --dt 0.05 --n 4096
    python benchmarks/bench_trees.py /tmp/before . --level actuator --dt 0.02 --n 1024 --t 20

Each tree's `pwapv_jax` is imported in its own child process (PYTHONPATH set to the tree),
which compiles the call, then times it `--reps` times and reports the best CPU time
(`time.process_time`, all threads); the trees take turns for `--rounds` rounds, so that the
load of a shared machine falls on all of them alike. The call: `evaluate` of the demo
controller's loop (thesis derivatives, backstepping gains 1 1/s) at `--level` on the
thesis profile, `--n` initial errors near the path (numpy seed 0) in one chunk of `--n` on
one device, `--t` seconds at step `--dt` (dt_save 0.5 s). The child also prints the sum of
the `energy` metric, so that a change of the numbers shows.
"""

import argparse
import os
import subprocess
import sys
from pathlib import Path


CHILD = r"""
import sys, time
from pathlib import Path
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import pwapv, pwapv_jax as pj
from pwapv_jax import _evaluate as ev
level, dt, n, T, reps, dtype = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), \
    float(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
root = Path(pj.__file__).resolve().parent.parent
art = pwapv.load_artifact(root / "tests" / "data" / "jax_demo_controller.json")
ctl, plant = pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)
loop = pj.ClosedLoop.build(ctl, plant, level, "thesis", k_vel=1.0, k_torque=1.0)
x0s = np.random.default_rng(0).uniform([-0.5, -0.2, -0.2], [0.5, 0.2, 0.2], (n, 3))
s = ev.EvalSettings.make(T, dt, 0.5)
b = ev.stack_profiles([pj.thesis_profile()])
def run():
    return ev.evaluate(loop, b, x0s, np.zeros(n, int), s, chunk_size=n, dtype=dtype)
out = run()
best = float("inf")
for _ in range(reps):
    t0 = time.process_time()
    run()
    best = min(best, time.process_time() - t0)
print(f"{best:.4f} {np.nansum(out['energy']):.15e} {root}")
"""


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trees", nargs="+", help="source trees (each with pwapv_jax/)")
    parser.add_argument("--level", default="kinematic",
                        choices=("kinematic", "dynamic", "actuator"))
    parser.add_argument("--dt", type=float, default=0.05)
    parser.add_argument("--n", type=int, default=4096)
    parser.add_argument("--t", type=float, default=200.0, help="horizon [s]")
    parser.add_argument("--reps", type=int, default=2, help="timed calls per process")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    args = parser.parse_args(argv)
    trees = [Path(t).resolve() for t in args.trees]
    for t in trees:
        if not (t / "pwapv_jax" / "__init__.py").is_file():
            parser.error(f"tree {str(t)!r}: expected a source tree holding pwapv_jax/, "
                         f"found none")
    if args.n < 1 or args.reps < 1 or args.rounds < 1 or not args.dt > 0 or not args.t > 0:
        parser.error("expected --n, --reps, --rounds >= 1 and --dt, --t > 0")
    best = {t: float("inf") for t in trees}
    energy = {}
    for r in range(args.rounds):
        for t in trees:
            env = {**os.environ, "PYTHONPATH": str(t), "JAX_PLATFORMS": "cpu"}
            # run in the tree: `python -c` puts the working directory first on sys.path
            out = subprocess.run([sys.executable, "-c", CHILD, args.level, str(args.dt),
                                  str(args.n), str(args.t), str(args.reps), args.dtype],
                                 env=env, capture_output=True, text=True, cwd=t)
            if out.returncode != 0:
                print(out.stderr[-2000:], file=sys.stderr)
                return 1
            cpu, e, used = out.stdout.split()[-3:]
            if Path(used).resolve() != t:
                print(f"tree {t}: its child imported pwapv_jax from {used}", file=sys.stderr)
                return 1
            best[t] = min(best[t], float(cpu))
            energy[t] = e
            print(f"round {r + 1}: {t} {float(cpu):.3f} CPU s", flush=True)
    steps = args.n * args.t / args.dt
    base = best[trees[0]]
    print(f"\n{args.level} level, {args.n} trajectories x {args.t:g} s at dt {args.dt:g} s, "
          f"{args.dtype}, one device; best of {args.rounds} x {args.reps}; load average "
          f"{os.getloadavg()[0]:.1f} at the end\n")
    print("| tree | CPU s | M trajectory-steps per CPU s | time / first tree's | energy sum |")
    print("|---|---|---|---|---|")
    for t in trees:
        print(f"| {t} | {best[t]:.3f} | {steps / best[t] / 1e6:.2f} | {best[t] / base:.3f} | "
              f"{energy[t]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

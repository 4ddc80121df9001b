"""A fixed step's error against the diffrax Tsit5 reference, by step, on the benchmark's
trajectories.

    python benchmarks/bench_accuracy.py              # RK4, 8 trajectories, dt 0.05 ... 0.005 s
    python benchmarks/bench_accuracy.py --n 2 --dts 0.05 0.02
    python benchmarks/bench_accuracy.py --method dopri8 --dts 0.5 0.25 0.2 0.1

The trajectories, loop and error measure are those of `bench_evaluate.py`'s accuracy
section: the actuator level (demo controller, thesis derivatives, backstepping gains 1 1/s)
on the thesis profile over 200 s, initial errors near the path (numpy seed 0), the error the
max over t = 0, 1, ..., 200 s of the kinematic error |x1_rk4(t) − x1_ref(t)|∞ [rad or m]
against Tsit5 at rtol 1e-10 (atol 1e-12), whose own error is estimated against rtol 1e-12.
For each trajectory and step the table gives the error and where it is largest (the time
and the component θ, s1 or y1), so that an error made at a knot of c(t) shows as its time.
The observed order between two steps is log(e1/e2)/log(dt1/dt2) (4 for RK4, 8 for dopri8,
on a smooth field).
"""

import argparse
import math
from pathlib import Path

import jax


jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import pwapv  # noqa: E402
import pwapv_jax as pj  # noqa: E402


T_FINAL = 200.0
COMPONENTS = ("theta", "s1", "y1")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=8, help="trajectories (default 8)")
    parser.add_argument("--dts", type=float, nargs="+", default=[0.05, 0.02, 0.01, 0.005],
                        help="steps [s]")
    parser.add_argument("--method", choices=("rk4", "dopri8"), default="rk4",
                        help="the fixed-step method (default rk4)")
    args = parser.parse_args(argv)
    if args.n < 1 or any(not (math.isfinite(d) and d > 0) for d in args.dts):
        parser.error(f"expected --n >= 1 and positive steps, found --n {args.n} and --dts "
                     f"{args.dts}")
    art = pwapv.load_artifact(Path(__file__).resolve().parent.parent / "tests" / "data"
                              / "jax_demo_controller.json")
    ctl, plant = pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)
    loop = pj.ClosedLoop.build(ctl, plant, "actuator", "thesis", k_vel=1.0, k_torque=1.0)
    prof = pj.thesis_profile()
    # the first rows of bench_evaluate.py's draw (same generator, same seed)
    x0s = np.random.default_rng(0).uniform([-0.5, -0.2, -0.2], [0.5, 0.2, 0.2], (args.n, 3))
    print("knots of c(t) [s]: " + ", ".join(f"{t:g}" for t in np.asarray(prof.t)))
    print("| trajectory | reference error (rtol 1e-10 vs 1e-12) | "
          + " | ".join(f"{args.method} dt = {d:g} s" for d in args.dts) + " |")
    print("|---" * (2 + len(args.dts)) + "|")
    worst = np.zeros(len(args.dts))
    for b in range(args.n):
        x0 = jnp.asarray(x0s[b])
        ref = pj.simulate(loop, prof, x0, T_FINAL, dt_save=1.0, rtol=1e-10, atol=1e-12,
                          max_steps=2_000_000)
        tight = pj.simulate(loop, prof, x0, T_FINAL, dt_save=1.0, rtol=1e-12, atol=1e-14,
                            max_steps=4_000_000)
        r = np.asarray(ref.x)[:, -3:]
        cells = [f"{np.abs(np.asarray(tight.x)[:, -3:] - r).max():.1e}"]
        for j, dt in enumerate(args.dts):
            fast = pj.simulate(loop, prof, x0, T_FINAL, dt_save=1.0, method=args.method,
                               dt=dt)
            e = np.abs(np.asarray(fast.x)[:, -3:] - r)
            k = np.unravel_index(e.argmax(), e.shape)
            worst[j] = max(worst[j], e.max())
            cells.append(f"{e.max():.2e} (t = {k[0]} s, {COMPONENTS[k[1]]})")
        print(f"| {b} | " + " | ".join(cells) + " |", flush=True)
    print("| **max** | | " + " | ".join(f"**{w:.2e}**" for w in worst) + " |")
    orders = [math.log(worst[j] / worst[j + 1]) / math.log(args.dts[j] / args.dts[j + 1])
              for j in range(len(args.dts) - 1)]
    print("observed order of the max between successive steps: "
          + ", ".join(f"{o:.2f}" for o in orders))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What the sines cost in one RK4 actuator step: a roofline that weighs each transcendental
by its measured price, and the step with sin and cos replaced by cheap stand-ins.

    python benchmarks/bench_trig.py
    python benchmarks/bench_trig.py --n 256 --rounds 1

On the first JAX device, in float64:

1. Each function's price in Horner flops: k = 8 chained calls per element on 2²² elements in
   one fused loop, timed against the Horner ceiling of `_ceilings.py` on the same device.
2. One vmapped RK4 actuator step (demo controller, backstepping gains 1 1/s, `--n`
   trajectories): XLA's flop count, the transcendental elements per trajectory in the
   compiled module, their weighted count, and the step's measured time against both counts
   at the ceiling.
3. 50 such steps in one compiled loop, with the real `sin`/`cos` and with polynomial
   stand-ins in the laws and the model (wrong numbers, the same structure), interleaved for
   `--rounds` rounds: an upper bound of what fewer sines could save.
"""

import argparse
import re
import sys
from math import prod
from pathlib import Path

import jax


jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import pwapv  # noqa: E402
import pwapv_jax as pj  # noqa: E402
import pwapv_jax._closed_loop as _closed_loop  # noqa: E402
import pwapv_jax._model as _model  # noqa: E402
import pwapv_jax._target as _target  # noqa: E402
from pwapv_jax import (
    _evaluate as ev,  # noqa: E402
    _integrate,  # noqa: E402
)


sys.path.insert(0, str(Path(__file__).resolve().parent))
from _ceilings import _best_seconds, horner_gflops  # noqa: E402


ROOT = Path(__file__).resolve().parent.parent
FUNCTIONS = {"sine": jnp.sin, "cosine": jnp.cos, "divide": lambda v: 1.0 / (v + 4.0),
             "sqrt": lambda v: jnp.sqrt(v + 4.0), "atan2": lambda v: jnp.arctan2(v, 1.5),
             "remainder": lambda v: jnp.mod(v, 2 * jnp.pi), "tanh": jnp.tanh}
STEPS = 50


def prices(flop_s: float, n: int = 1 << 22, k: int = 8) -> dict[str, float]:
    """Each of `FUNCTIONS` in Horner flops per element (the chained multiply-add removed)."""
    x = jnp.linspace(-3.0, 3.0, n)
    out = {}
    for name, f in FUNCTIONS.items():
        def chain(v, f=f):
            for _ in range(k):
                v = f(v) * 0.999 + 0.001
            return v
        out[name] = _best_seconds(jax.jit(chain), x, reps=5) / (k * n) * flop_s - 2.0
    return out


class _StandIns:
    """`jax.numpy` with polynomial sin and cos, for the laws' and the model's modules."""

    sin = staticmethod(lambda x: x * (1 - x * x / 6))
    cos = staticmethod(lambda x: 1 - x * x / 2)

    def __getattr__(self, name):
        return getattr(jnp, name)


def _steps_time(loop, xs, rows, dt, rounds: int) -> dict[str, list[float]]:
    """ns per trajectory-step of `STEPS` RK4 steps, real and stand-in trig, interleaved."""
    def compiled():
        def many(x, r):
            return jax.lax.fori_loop(0, STEPS, lambda i, y: _integrate._rk4_step_at(
                loop, y, dt, r), x)
        return jax.jit(jax.vmap(many)).lower(xs, rows).compile()

    mods = (_closed_loop, _model, _target)
    real = compiled()
    for mod in mods:
        mod.jnp = _StandIns()
    try:
        stand_in = compiled()
    finally:
        for mod in mods:
            mod.jnp = jnp
    times = {"real": [], "stand-in": []}
    for _ in range(rounds):
        for name, fn in (("real", real), ("stand-in", stand_in)):
            times[name].append(_best_seconds(fn, xs, rows, reps=5) / (STEPS * len(xs)) * 1e9)
    return times


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024, help="trajectories (default 1024)")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (default 2)")
    ap.add_argument("--dt", type=float, default=0.02, help="RK4 step [s] (default 0.02)")
    args = ap.parse_args(argv)
    gflops = horner_gflops(reps=5)
    flop_s = gflops * 1e9
    price = prices(flop_s)
    art = pwapv.load_artifact(ROOT / "tests" / "data" / "jax_demo_controller.json")
    loop = pj.ClosedLoop.from_artifact(art, "actuator", k_vel=1.0, k_torque=1.0)
    prof = pj.CurvatureProfile(jnp.array([0.0, 50.0, 200.0]), jnp.array([0.1, -0.2, 0.3]))
    x0s = np.random.default_rng(0).uniform(-0.3, 0.3, (args.n, 3))
    xs = jax.vmap(lambda x0: ev.full_initial_state(loop, x0, prof))(jnp.asarray(x0s))
    st = ev.EvalSettings.make(200.0, args.dt, 0.5)
    rows = jnp.broadcast_to(ev._block_stages(prof, 0, st, jnp.float64)[:3], (args.n, 3, 2))
    step = jax.jit(jax.vmap(lambda x, r: _integrate._rk4_step_at(loop, x, st.dt, r)))
    comp = step.lower(xs, rows).compile()
    cost = comp.cost_analysis()
    flops = (cost[0] if isinstance(cost, list) else cost)["flops"] / args.n
    counts: dict[str, float] = {}
    for shape, op in re.findall(r"= f64\[([^\]]*)\]\S* (\w+)\(", comp.as_text()):
        if op in price:
            elements = prod(int(d) for d in shape.split(",") if d) if shape else 1
            counts[op] = counts.get(op, 0.0) + elements / args.n
    weighted = flops + sum((price[op] - 1) * c for op, c in counts.items())
    t_step = _best_seconds(comp, xs, rows, reps=7) / args.n * 1e9
    times = _steps_time(loop, xs, rows, st.dt, args.rounds)

    print(f"device {jax.devices()[0].device_kind}; Horner ceiling {gflops:.2f} GFLOP/s "
          f"({1e12 / flop_s:.1f} ps per flop)\n")
    print("| function | price [Horner flops per element] |\n|---|---|")
    for name, p in price.items():
        print(f"| {name} | {p:.1f} |")
    print(f"\nRK4 actuator step, {args.n} trajectories, dt {args.dt:g} s: XLA counts "
          f"{flops:.0f} flops per trajectory; transcendental elements per trajectory "
          + ", ".join(f"{op} {c:g}" for op, c in counts.items())
          + f"; weighted {weighted:.0f} flop-equivalents. Measured {t_step:.0f} ns per "
          f"trajectory; at the ceiling the counted flops take {flops / gflops:.0f} ns "
          f"({100 * flops / gflops / t_step:.0f} %), the weighted {weighted / gflops:.0f} ns "
          f"({100 * weighted / gflops / t_step:.0f} %).")
    print(f"\n{STEPS} steps in one loop, ns per trajectory-step, {args.rounds} interleaved "
          f"rounds: real sin/cos " + ", ".join(f"{t:.0f}" for t in times["real"])
          + "; polynomial stand-ins " + ", ".join(f"{t:.0f}" for t in times["stand-in"])
          + f"; ratio of the best {min(times['real']) / min(times['stand-in']):.2f}x")


if __name__ == "__main__":
    main()

"""Fixed-step methods at the kinematic level against a fine RK4 reference, on pairs of the
million-trajectory sweep.

    python benchmarks/bench_kinematic_methods.py          # 2048 pairs, the README's table
    python benchmarks/bench_kinematic_methods.py --n 256 --steps rk4:0.05 dopri8:0.25

Draws `--n` pairs (numpy seed 0, without replacement) from `pwapv/examples/sweep-million.toml`
(65,536 Sobol initial conditions in θ₀ ∈ (−π, π], s₁₀, y₁₀ ∈ [−2, 2] m × 16 random profiles)
with the recommended controller (`tests/data/thesis_robust_controller.json`), evaluates them
over 200 s with RK4 at dt 0.005 s (the reference) and with each METHOD:DT of `--steps`, and
prints how often the converged flags agree with the reference, the largest settling-time
difference over pairs converged in both, and the median and largest final-state differences
over pairs failed in neither. These trajectories cross region facets, state events at which
no fixed step is split, so a larger step costs accuracy whatever the method's order. The
times printed include compilation, on one device: they are not a speed measurement.
"""

import argparse
import time
from pathlib import Path

import jax


jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import pwapv  # noqa: E402
import pwapv_jax as pj  # noqa: E402


ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ("rk4", 0.005)


def method_and_step(text: str) -> tuple[str, float]:
    """'METHOD:DT' as (method, dt [s])."""
    method, _, dt = text.partition(":")
    if method not in pj.EXPLICIT_METHODS or not dt:
        raise argparse.ArgumentTypeError(f"expected METHOD:DT with METHOD one of "
                                         f"{', '.join(pj.EXPLICIT_METHODS)}, found {text!r}")
    return method, float(dt)


def compare(ref: dict, m: dict) -> dict:
    """The agreement of the metrics `m` with the reference's."""
    both = m["converged"] & ref["converged"]
    ok = ~m["failed"] & ~ref["failed"]
    settle = np.abs(m["settling_time"] - ref["settling_time"])[both]
    theta = np.abs(m["theta_final"] - ref["theta_final"])[ok]
    pos = np.maximum(np.abs(m["s1_final"] - ref["s1_final"]),
                     np.abs(m["y1_final"] - ref["y1_final"]))[ok]
    return {"agree": float(np.mean(m["converged"] == ref["converged"])),
            "differ": int(np.sum(m["converged"] != ref["converged"])),
            "settle_max": float(settle.max()) if settle.size else 0.0,
            "theta_median": float(np.median(theta)), "theta_max": float(theta.max()),
            "pos_median": float(np.median(pos)), "pos_max": float(pos.max())}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2048, help="pairs (default 2048)")
    ap.add_argument("--steps", type=method_and_step, nargs="+", metavar="METHOD:DT",
                    default=[("rk4", 0.01), ("rk4", 0.05), ("dopri8", 0.125),
                             ("dopri8", 0.25)])
    args = ap.parse_args(argv)
    cfg = pwapv.load_sweep_config(ROOT / "pwapv" / "examples" / "sweep-million.toml")
    art = pwapv.load_artifact(ROOT / "tests" / "data" / "thesis_robust_controller.json")
    pr = pj.build_problem(cfg, art)
    n_ic = len(pr.x0s)
    flat = np.sort(np.random.default_rng(0).choice(pr.profiles.size * n_ic, args.n,
                                                   replace=False))
    pidx, x0s = flat // n_ic, pr.x0s[flat % n_ic]
    base, sim = pr.settings, cfg.simulation

    def run(method, dt):
        st = pj.EvalSettings.make(sim["t_final"], dt, sim["dt_save"],
                                  float(base.theta_tol), float(base.pos_tol),
                                  float(base.window), bool(base.include_s1), method=method)
        t0 = time.perf_counter()
        m = pj.evaluate(pr.loop, pr.profiles, x0s, pidx, st, chunk_size=1024)
        return m, time.perf_counter() - t0

    ref, t_ref = run(*REFERENCE)
    rows = [(method, dt, t, compare(ref, m)) for method, dt in args.steps
            for m, t in [run(method, dt)]]
    print(f"{args.n} pairs of pwapv/examples/sweep-million.toml, reference {REFERENCE[0]} at dt "
          f"{REFERENCE[1]} s ({t_ref:.1f} s, converged {ref['converged'].mean():.4f})\n")
    print("| method, step | converged flags equal to the reference | largest settling-time "
          "difference [s] | final θ difference, median / max [rad] | final s1 or y1 "
          "difference, median / max [m] | time, compile included [s] |")
    print("|---|---|---|---|---|---|")
    for method, dt, t, c in rows:
        print(f"| {method}, {dt:g} s | {100 * c['agree']:.2f} % ({c['differ']} differ) | "
              f"{c['settle_max']:.3g} | {c['theta_median']:.2g} / {c['theta_max']:.2g} | "
              f"{c['pos_median']:.2g} / {c['pos_max']:.2g} | {t:.1f} |")


if __name__ == "__main__":
    main()

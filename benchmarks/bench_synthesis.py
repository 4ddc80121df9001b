"""Synthesis speed: `pwapv synthesize` end to end, and DPP re-solves against rebuilding.

Run: python benchmarks/bench_synthesis.py [--repeats 3] [--resolves 10]

Targets (issue 2): end to end <= 30 s on 2 cores; a re-solve with new (alpha, mu, eps)
through cvxpy Parameters <= 1 s. Both are measured in this one run, side by side with a
rebuild of the same problem, because these machines are noisy.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def end_to_end(preset: str, repeats: int) -> list[float]:
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "pwapv.cli", "synthesize", "--preset", preset,
                            "--out", str(Path(tmp) / "c.json"), "--quiet"],
                           check=False, capture_output=True)
            times.append(time.perf_counter() - t0)
    return times


def resolves(formulation: str, n: int) -> tuple[list[float], list[float], float]:
    import synthesis

    cfg = synthesis.preset("thesis")
    cfg = synthesis.recommended(cfg) if formulation == "robust" else cfg.replace(
        formulation=formulation)
    s = synthesis.Synthesizer(cfg)
    s.run()  # the first solve compiles the DPP parameter map
    rng = np.random.default_rng(0)
    base_mu = np.asarray(cfg.lmi.mu)
    re, rebuilt, solve_only = [], [], []
    for _ in range(n):
        alpha = float(rng.uniform(0.0, 0.05))
        mu = base_mu * float(np.exp(rng.uniform(-0.5, 0.5)))
        eps = np.asarray(cfg.lmi.eps) * np.exp(rng.uniform(-0.5, 0.5, 6))
        t0 = time.perf_counter()
        s.problem.solve(alpha, mu, eps, cfg.lmi.solver)
        re.append(time.perf_counter() - t0)
        solve_only.append(s.problem.problem.solver_stats.solve_time or float("nan"))
    for _ in range(max(2, n // 5)):
        t0 = time.perf_counter()
        p = synthesis.LMIProblem(cfg.lmi.formulation, s.model, s.bounds.W_A, s.bounds.W_a,
                                 s.grid, cfg.path.curvature_rate_max, cfg.lmi.Y_lim,
                                 cfg.lmi.k_lim, cfg.lmi.lambda_max, cfg.lmi.cond_max,
                                 cfg.lmi.gain_max, cfg.lmi.q_min)
        p.solve(cfg.lmi.alpha, base_mu, np.asarray(cfg.lmi.eps), cfg.lmi.solver)
        rebuilt.append(time.perf_counter() - t0)
    return re, rebuilt, statistics.median(solve_only)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--resolves", type=int, default=10)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    print("| measurement | median [s] | min [s] | target |")
    print("|---|---|---|---|")
    for preset in ("thesis", "thesis-robust"):
        t = end_to_end(preset, args.repeats)
        print(f"| `pwapv synthesize --preset {preset}` end to end | {statistics.median(t):.2f} "
              f"| {min(t):.2f} | <= 30 |")
    for form in ("thesis", "two-sided", "robust"):
        re, rebuilt, solver = resolves(form, args.resolves)
        print(f"| {form}: DPP re-solve, new (alpha, mu, eps) | {statistics.median(re):.3f} "
              f"| {min(re):.3f} | <= 1 |")
        ratio = statistics.median(rebuilt) / statistics.median(re)
        print(f"| {form}: rebuild + solve (for the ratio) | {statistics.median(rebuilt):.3f} "
              f"| {min(rebuilt):.3f} | re-solve is {ratio:.1f}x faster |")
        print(f"| {form}: of which Clarabel's own solve time | {solver:.3f} | | |")


if __name__ == "__main__":
    main()

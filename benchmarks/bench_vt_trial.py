"""What one virtual-target tuning trial costs: a rebuilt VT problem against the compiled one.

    python benchmarks/bench_vt_trial.py [--grid-points 11] [--trials 2]

Before issue 11's tuning work a trial with a new alpha rebuilt the cvxpy problem of
`synthesis._vt` (and cvxpy compiled it again); now alpha, k1 / v_max, the speed range, the rate
bound and the multipliers tau, lam are Parameters of the one compiled problem
(`VTProblem.set_values`). Both paths solve the same trials, side by side in one run, on the
`thesis-vt` preset: "rebuild" builds a fresh `VTProblem` for each trial's values and solves
it; "parameters" sets the values on one problem compiled (and solved once) beforehand. Times
are the design stages only (margin iterations, region, gains); the numpy re-check, the same in
both, is left out. The certified margins of both are printed to show they solve the same LMIs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import synthesis
from synthesis import _vt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid-points", type=int, default=11)
    ap.add_argument("--trials", type=int, default=2)
    args = ap.parse_args()
    base = synthesis.preset("thesis-vt").replace(grid_points=args.grid_points)
    rng = np.random.default_rng(0)
    trials = [{"alpha": float(rng.uniform(0.01, 0.03)), "k1": float(rng.uniform(0.08, 0.15)),
               "slab_multiplier": float(rng.uniform(0.25, 0.35))} for _ in range(args.trials)]
    model = synthesis.build_pwa_model(base)
    r = base.region

    def solve(problem):
        t0 = time.perf_counter()
        sol = problem.solve(r.tradeoff, r.relax, base.lmi.solver, iterations=r.iterations)
        return time.perf_counter() - t0, sol

    # Warm-up of the parameter path: its one build and compile, paid once per study worker.
    t0 = time.perf_counter()
    data = _vt.design_data(base, model)
    compiled = _vt.build_problem(base, model, data)
    first, _ = solve(compiled)
    print(f"parameters: build {time.perf_counter() - t0 - first:.2f} s + first solve "
          f"(compile included) {first:.2f} s, once per worker")
    rows = []
    for k, values in enumerate(trials):
        cfg = base.replace(**values)
        data = _vt.design_data(cfg, model)
        t0 = time.perf_counter()
        fresh = _vt.build_problem(cfg, model, data)
        _, sol_re = solve(fresh)
        t_rebuild = time.perf_counter() - t0
        compiled.set_values(cfg.lmi.alpha, cfg.target.k1, cfg.target.v_max, data["rate_max"],
                            data["tau"], data["lam"], cfg.lmi.Y_lim)
        t_par, sol_par = solve(compiled)
        rows.append((t_rebuild, t_par))
        print(f"trial {k} {values}: rebuild {t_rebuild:.2f} s (margin {sol_re.margin:+.2e}), "
              f"parameters {t_par:.2f} s (margin {sol_par.margin:+.2e}), ratio "
              f"{t_rebuild / t_par:.1f}x")
    re, par = np.mean(rows, axis=0)
    print(f"mean per trial: rebuild {re:.2f} s, parameters {par:.2f} s, ratio {re / par:.1f}x")


if __name__ == "__main__":
    main()

"""Compare the LMI formulations on the thesis data: certificate outcome, conditioning, gains.

Run: python experiments/compare_formulations.py [--mu-scan]

Prints a markdown table (the one in the README). With --mu-scan it also scans the robust
formulation's mu, the measurement behind the recommended mu = -3.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

import synthesis


def row(name: str, art: dict) -> str:
    c = art["certificate"]
    worst = ", ".join(f"{w:+.2e}" for w in c["worst_eig_dense"])
    return (f"| {name} | {c['status']} | {'yes' if c['certified'] else 'no'} | "
            f"{c['margin']:+.3e} | {worst} | {c['cond_Q']:.3g} | {c['max_abs_K']:.3g} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mu-scan", action="store_true")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    base = synthesis.preset("thesis")
    cases = [
        ("thesis, printed table (6.6)/(6.8)/(6.9)", base.replace(method="thesis-table")),
        ("thesis", base),
        ("two-sided", base.replace(formulation="two-sided")),
        ("robust, mu = -100 (thesis value)", base.replace(formulation="robust")),
        ("robust, mu = -3 (recommended)", synthesis.recommended(base)),
    ]
    print("| formulation | status | certified | margin (dense) | worst eigenvalue per region |"
          " max cond Q(rho) | max abs K |")
    print("|---|---|---|---|---|---|---|")
    for name, cfg in cases:
        print(row(name, synthesis.synthesize(cfg)))
    if args.mu_scan:
        print()
        print("| robust mu | margin | mean of t | max cond Q | max abs K |")
        print("|---|---|---|---|---|")
        s = synthesis.Synthesizer(synthesis.recommended(base))
        for mu in (-1.0, -2.0, -3.0, -5.0, -10.0, -30.0, -100.0):
            art = s.run(mu=np.full(5, mu))
            c = art["certificate"]
            t = np.asarray(c["max_eig_grid"])
            print(f"| {mu:g} | {c['margin']:+.3e} | {t.mean():+.3e} | {c['cond_Q']:.3g} | "
                  f"{c['max_abs_K']:.3g} |")


if __name__ == "__main__":
    main()

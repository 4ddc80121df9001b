"""Compare the LMI formulations on the thesis data: certificate outcome, conditioning, gains.

Run: python experiments/compare_formulations.py [--mu-scan] [--closed-loop]

Prints a markdown table (the one in docs/findings/formulations.md). With --mu-scan it also
scans the robust formulation's mu, the measurement behind the recommended mu = -3. With
--closed-loop it measures each formulation's closed loop on a seeded batch (64 initial
conditions x 4 random profiles, 200 s, RK4 at dt = 0.01, backstepping gains 1 1/s) at the
kinematic and actuator levels: converged fraction (|theta| <= 0.05 rad, |y1| <= 0.02 m over the
last 20 s) with its 95 % interval (a BCa bootstrap over the 4 profiles,
`pwapv_jax.fraction_interval`; the row names the interval), failed (non-finite) trajectories
and the peak voltage.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

import pwapv
import synthesis


def row(name: str, art: dict) -> str:
    c = art["certificate"]
    worst = ", ".join(f"{w:+.2e}" for w in c["worst_eig_dense"])
    return (f"| {name} | {c['status']} | {'yes' if c['certified'] else 'no'} | "
            f"{c['margin']:+.3e} | {worst} | {c['cond_Q']:.3g} | {c['max_abs_K']:.3g} |")


def closed_loop_rows(cases, n_ic: int = 64, n_profiles: int = 4) -> list[str]:
    import pwapv_jax as pj

    base = synthesis.preset("thesis").path
    pairs = pj.eval_set(n_ic, n_profiles, 7, ranges={"theta": [-np.pi, np.pi],
                                                     "s1": [-1.0, 1.0], "y1": [-1.0, 1.0]},
                        t_final=200.0, c_min=base.curvature_min, c_max=base.curvature_max,
                        rate_max=base.curvature_rate_max)
    settings = pj.EvalSettings.make(200.0, 0.01, 1.0, include_s1=False)
    rows = ["| formulation | level | converged [95 % CI] | interval | failed | median peak V |"
            " max peak V |", "|---|---|---|---|---|---|---|"]
    for name, cfg in cases:
        art = synthesis.synthesize(cfg)  # the frozen Artifact, validated once by the run
        for level in ("kinematic", "actuator"):
            # Backstepping error gains of 1 1/s (findings): the thesis's alpha/2 = 0.005 1/s
            # leaves the velocity errors a 200 s time constant.
            loop = pj.ClosedLoop.from_artifact(art, level, k_vel=1.0, k_torque=1.0)
            m = pj.evaluate(loop, pairs.profiles, pairs.x0s, pairs.profile_index, settings,
                            chunk_size=256)
            # Pairs that share a profile are not independent: the interval resamples profiles.
            ci = pj.fraction_interval(m["converged"].reshape(n_profiles, n_ic))
            v = m["peak_V"][np.isfinite(m["peak_V"])]
            med = f"{np.median(v):.3g}" if v.size else "-"
            mx = f"{v.max():.3g}" if v.size else "-"
            rows.append(f"| {name} | {level} | {ci.fraction:.3f} [{ci.low:.3f}, {ci.high:.3f}] | "
                        f"{ci.text} | {int(m['failed'].sum())} | {med} | {mx} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mu-scan", action="store_true")
    ap.add_argument("--closed-loop", action="store_true")
    args = ap.parse_args()
    pwapv.enable_x64()  # the application's start-up decides the precision, once
    warnings.simplefilter("ignore")
    base = synthesis.preset("thesis")
    cases = [
        ("thesis, printed table (6.6)/(6.8)/(6.9)", base.replace(method="thesis-table")),
        ("thesis", base),
        ("two-sided", base.replace(formulation="two-sided")),
        ("robust, q_min = 1", base.replace(formulation="robust")),
        ("robust, q_min = 1, mu = -3", base.replace(formulation="robust", mu=-3.0)),
        ("robust, q_min = 30 (recommended)", synthesis.recommended(base)),
    ]
    print("| formulation | status | certified | margin (dense) | worst eigenvalue per region |"
          " max cond Q(rho) | max abs K |")
    print("|---|---|---|---|---|---|---|")
    for name, cfg in cases:
        print(row(name, synthesis.synthesize(cfg)))
    if args.mu_scan:
        print()
        print("| robust q_min | mu | margin | margin / q_min | mean of t / q_min | max cond Q |"
              " max abs K |")
        print("|---|---|---|---|---|---|---|")
        for q in (1.0, 3.0, 10.0, 30.0, 100.0):
            s = synthesis.Synthesizer(base.replace(formulation="robust", q_min=q))
            for mu in (-1.0, -3.0, -10.0, -30.0, -100.0):
                c = s.run(mu=np.full(5, mu))["certificate"]
                t = np.asarray(c["max_eig_grid"])
                print(f"| {q:g} | {mu:g} | {c['margin']:+.3e} | {c['margin'] / q:+.3e} | "
                      f"{t.mean() / q:+.3e} | {c['cond_Q']:.3g} | {c['max_abs_K']:.3g} |")
    if args.closed_loop:
        print()
        for line in closed_loop_rows([cases[1], cases[2], cases[4], cases[5]]):
            print(line)


if __name__ == "__main__":
    main()

"""`pwapv synthesize`: run the pipeline and write the artifact, with a plain outcome report."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import synthesis
from pwapv_contract import save_artifact


def summarize(art: dict) -> list[str]:
    """Human-readable lines: certificate outcome first, with the margins and the reasons."""
    c = art["certificate"]
    par = art["parameters"]
    lines = [f"formulation: {par['formulation']}   approximation: {art['approximation']['method']}"]
    lines.append(f"solver: {c.get('solver')}  status: {c.get('status')}  "
                 f"iterations: {c.get('iterations')}  "
                 f"time: {c.get('solve_time_s') or float('nan'):.2f} s")
    if not c.get("solved"):
        lines.append("NOT SOLVED: no gains were produced; the artifact records the failure.")
        return lines
    if c.get("certified"):
        lines.append(f"certified: the numpy re-check passed on the synthesis grid and on "
                     f"{len(c['dense_grid'])} dense points (worst eigenvalue {c['margin']:.3e})")
    else:
        failed = [k for k, v in c.get("checks", {}).items() if not v["ok"]]
        lines.append("NOT certified: failed " + ", ".join(failed))
        lines.append(f"  margin (largest LMI eigenvalue, dense grid): {c['margin']:.4e}  "
                     f"(synthesis grid {c['margin_grid']:.4e}, "
                     f"solver's t {c['solver_margin']:.4e})")
        worst = np.asarray(c["worst_eig_dense"])
        rho = np.asarray(c["worst_rho_dense"])
        for i, (w, r) in enumerate(zip(worst, rho)):
            tag = "ok" if w < 0 else "violated"
            lines.append(f"  region {i}: worst eigenvalue {w:+.4e} at rho = {r:+.4f}  [{tag}]")
    if c.get("uncontrollable_rho_dense"):
        lines.append("  (A_i(rho), B) loses controllability at rho = "
                     + ", ".join(f"{r:g}" for r in c["uncontrollable_rho_dense"])
                     + ": s1 is uncontrollable on straight segments (no alpha > 0 certificate "
                       "can hold there)")
    cont = art["uncertainty"]["containment"]
    if "worst_gauge" in cont:
        viol = ", ".join(f"{v:.3g}" for v in cont["worst_violation"])
        lines.append(f"bounds (3.8) on {cont['grid_points']} thetas: worst violation per region "
                     f"[{viol}] (0 = contained)")
    lines.append(f"cond(Q) max: {c['cond_Q']:.4g}   max |K|: {c['max_abs_K']:.4g}")
    return lines


def run_synthesize(args: argparse.Namespace) -> int:
    """Handler of `pwapv synthesize`; returns 0 when gains were produced, 1 otherwise."""
    if args.config:
        cfg = synthesis.load_config(args.config)
    else:
        cfg = synthesis.preset(args.preset or "thesis")
    if args.formulation:
        cfg = cfg.replace(formulation=args.formulation)
    out = Path(args.out)
    if not out.parent.exists():
        raise ValueError(f"--out '{out}': folder '{out.parent}' does not exist")
    t0 = time.perf_counter()
    art = synthesis.synthesize(cfg)
    save_artifact(art, out)
    lines = summarize(art)
    if args.quiet:
        lines = lines[2:3]
    for line in lines:
        print(line)
    print(f"wrote {out} in {time.perf_counter() - t0:.1f} s")
    return 0 if art["certificate"].get("solved") else 1

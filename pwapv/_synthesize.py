"""`pwapv synthesize`: run the pipeline and write the artifact, with a plain outcome report."""

from __future__ import annotations

import argparse
import time

import numpy as np

import synthesis
from pwapv_contract import DEFAULT_MAX_MEMORY_GB, limit_value, read_file, save_artifact

from ._console import note, Progress, QUIET, VERBOSE, verbosity_of
from ._errors import EXIT_FAILURE, NotCertified
from ._outputs import claim_output_file


def summarize(art: dict) -> list[str]:
    """Human-readable lines: certificate outcome first, with the margins and the reasons."""
    c = art["certificate"]
    par = art["parameters"]
    method = ("sector bounds per slab" if art["uncertainty"].get("method") == "sector"
              else art["approximation"]["method"])
    lines = [f"formulation: {par['formulation']}   approximation: {method}"]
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
    lines += region_lines(art)
    return lines


def region_lines(art: dict) -> list[str]:
    """Where the certificate holds: the target law, the certified region E(c) and its box, the
    margin between grid points and the sampled check inside and outside E (designed-target
    artifacts; a fixed-target certificate claims no region, so nothing is printed)."""
    c, t = art["certificate"], art.get("target") or {"mode": "fixed"}
    reg = c.get("region")
    if t["mode"] == "fixed" or not reg:
        return []
    law = {"soeanto": f"ṡ = u·cos θ + k1·s1 (k1 = {t.get('k1')} 1/s)",
           "lmi": f"ṡ = u + v, |v| ≤ {t.get('v_max')} m/s"}[t["mode"]]
    box, ext = reg["box"], reg["extents"]
    z_box, z_ext, state = "", "", "x"
    if "integral" in art:  # the augmented state x = [θ, s1, y1, z], z = ∫ y1 dt
        z_box, z_ext = f", |z| ≤ {box['z']:g} m·s", f", z {ext[3]:.3g} m·s"
        state = "x = [θ, s1, y1, z] (z = ∫ y1 dt, integral action)"
    lines = [f"target: {t['mode']}, {law}; steering r = c·ṡ + K_i(c)·x + k_i(c)",
             f"region E(c) = {{x: xᵀQ(c)⁻¹x ≤ {reg['gamma']:g}}} for every c in "
             f"[{art['path']['curvature_min']:g}, {art['path']['curvature_max']:g}], inside the "
             f"box |θ| ≤ {box['theta']:g} rad, |s1| ≤ {box['s1']:g} m, |y1| ≤ {box['y1']:g} m"
             f"{z_box}; semi-axes θ {ext[0]:.3g} rad, s1 {ext[1]:.3g} m, y1 {ext[2]:.3g} m"
             f"{z_ext}"]
    if state != "x":
        lines.append(f"state: {state}")
    if c.get("margin_between") is not None:
        lines.append(f"margin between grid points (interval bound): {c['margin_between']:.4e}")
    for where in ("inside", "outside"):
        sm = (c.get("sampled") or {}).get(where)
        if sm:
            lines.append(f"sampled V̇ ≤ −αV on the true loop, {where} E: {sm['violations']} "
                         f"violations in {sm['samples']:,} samples (worst (V̇+αV)/V "
                         f"{sm['worst_ratio']:+.3g})" + ("" if where == "inside" else
                                                          "; measured, not certified"))
    return lines


def _config(args: argparse.Namespace) -> synthesis.Config:
    """The configuration the options ask for, its size checked against `--max-memory`; a
    note names the sections a config file leaves to the thesis preset.

    **Raises:** `synthesis.ConfigError` / `InputError`.
    """
    max_memory = limit_value(getattr(args, "max_memory", None), "--max-memory",
                             DEFAULT_MAX_MEMORY_GB)
    if args.config:
        cfg = synthesis.load_config(args.config)
        _note_defaults(args, cfg)
    else:
        cfg = synthesis.preset(args.preset or "thesis")
    if args.formulation:
        cfg = cfg.replace(formulation=args.formulation)
    synthesis.check_size(cfg, max_memory)
    return cfg


def _note_defaults(args: argparse.Namespace, cfg: synthesis.Config) -> None:
    """Say which sections of the config file were missing, hence the thesis preset's."""
    given = read_file(args.config, "config", synthesis.ConfigError, fmt="toml")
    missing = [name for name in cfg.to_dict() if name not in given]
    if not missing:
        return
    physical = [name for name in ("vehicle", "motor", "path") if name in missing]
    values = "; ".join(f"[{name}] " + ", ".join(f"{k} = {v:g}" for k, v in
                                                 cfg.to_dict()[name].items())
                       for name in physical)
    what = "is empty" if not given else "has no " + ", ".join(f"[{m}]" for m in missing)
    note(args, "synthesize", f"config '{args.config}' {what}: those sections take the thesis "
                             f"preset's values" + (f" ({values})" if values else ""))


def run_synthesize(args: argparse.Namespace) -> int:
    """Handler of `pwapv synthesize`.

    **Arguments** (from the parser): `config` TOML path or `preset` name, `formulation`
    (override), `out` JSON path, `force` (overwrite `out`), `require_certified`,
    `verbosity` (-1 only the outcome line, 0, 1 also the timings).

    **Returns:** 0 when gains were produced, 1 when not (infeasible or a solver failure; the
    artifact records it). **Raises:** `synthesis.ConfigError` / `InputError` (exit 2) on a
    bad config or `--out`, before any solve; `NotCertified` (exit 3) under
    `require_certified` when the written artifact is not certified.
    """
    verbosity = verbosity_of(args)
    cfg = _config(args)
    t0 = time.perf_counter()
    # checked and locked before the solve: a second run on the same --out fails at once
    with claim_output_file(args.out, force=getattr(args, "force", False)) as out, \
            Progress("synthesize", "synthesis", 3, verbosity=verbosity) as bar:
        bar.stage("problems 3.1 and 3.2 (PWA fit, uncertainty bounds), building problem 5.1")
        synthesizer = synthesis.Synthesizer(cfg)
        bar.stage("solving problem 5.1 and re-checking the certificate in numpy")
        art = synthesizer.run()
        bar.stage(f"writing {out}")
        save_artifact(art, out)  # atomic: a temporary file renamed into place
    lines = summarize(art)
    wrote = f"wrote {out} in {time.perf_counter() - t0:.1f} s"
    if verbosity <= QUIET:
        lines = [f"{lines[2]}; {wrote}"]
    else:
        if verbosity >= VERBOSE:
            lines += [f"  timing {k}: {v:.2f} s" for k, v in art.get("timings", {}).items()
                      if isinstance(v, (int, float))]
        lines.append(wrote)
    for line in lines:
        print(line)
    solved = bool(art["certificate"].get("solved"))
    if solved and getattr(args, "require_certified", False) \
            and not art["certificate"].get("certified"):
        raise NotCertified(f"{out} is not certified (see the failed checks above) and "
                           f"--require-certified was given")
    return 0 if solved else EXIT_FAILURE

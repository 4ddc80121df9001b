"""The outputs of a `pwapv tune` study: report.md, trials.csv, the plots, summary.json.

Rendering (`render_report`, `render_top_trials`, `render_heldout`, `verdict_text`) is kept
apart from the computing (`pwapv._tune_heldout`); `write_outputs` computes the held-out
comparison and writes every file of the study folder.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import optuna
from matplotlib.ticker import MaxNLocator

from pwapv_contract import (
    save_artifact,
)
from pwapv_contract._lock import atomic_output, write_atomic

from ._console import Progress, QUIET
from ._tune_config import TuneConfig
from ._tune_heldout import (
    candidate_params,
    compare_heldout,
    heldout_stages,
    HeldoutComparison,
)
from ._tune_objective import FAILURE_SCORE, Objective
from ._tune_study import trial_rows


MIN_IMPORTANCE_TRIALS = 20


def _fmt(v, spec=".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x, spec) for x in v) + "]"
    return format(v, spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def render_top_trials(rows: list[dict], top: int = 10) -> str:
    """Markdown table of the `top` best-scoring completed trials on the search set."""
    done = sorted((r for r in rows if r["state"] == "COMPLETE"), key=lambda r: -r["score"])
    # A virtual-target study searches k1 / v_max / tau / lambda / relax: one more column.
    vt = any(r.get("vt") for r in done)
    lines = ["| trial | score | alpha [1/s] | mu | converged [95 % CI] | interval | peak V [V] |"
             " max abs K | certified | failure |" + (" VT values |" if vt else ""),
             "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if vt else "")]
    for r in done[:top]:
        frac = (f"{r['fraction']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"
                if r["fraction"] is not None else "-")
        mu = r["mu"][0] if r["mu"] and len(set(r["mu"])) == 1 else r["mu"]
        extra = (" " + ", ".join(f"{k} = {_fmt(v)}" for k, v in (r.get("vt") or {}).items())
                 + " |") if vt else ""
        lines.append(f"| {r['trial']} | {r['score']:.4f} | {_fmt(r['alpha'])} | {_fmt(mu)} | "
                     f"{frac} | {r['ci_text'] or '-'} | {_fmt(r['peak_V'])} | "
                     f"{_fmt(r['max_abs_K'])} | {r['certified']} | {r['failure'] or ''} |"
                     + extra)
    return "\n".join(lines)


def _signed_range(lo: float, hi: float) -> str:
    return f"[{lo:+.3f}, {hi:+.3f}]"


def render_heldout(comp: HeldoutComparison) -> list[str]:
    """Markdown: the candidates per level, then the paired differences with their verdicts."""
    k = len(comp.seeds)
    lines = ["## Held-out comparison", "",
             f"{k} independent held-out sets of {comp.n_ic} initial conditions x "
             f"{comp.n_profiles} profiles each (seeds {comp.seeds[0]}..{comp.seeds[-1]}: fresh "
             "profiles and initial conditions per set, never the search set), formulation "
             f"{comp.formulation}, levels {' and '.join(comp.levels)} (the study optimised "
             f"{comp.levels[0]}); backstepping gains {comp.gain} at the dynamic and actuator "
             "levels.", "",
             "| parameters | level | converged, all sets [95 % CI] | interval | failed | "
             "peak V [V] | certified | margin | max abs K |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in comp.candidates:
        r = c.record
        if not c.levels:
            lines.append(f"| {c.name} | - | failed: {r.get('failure', '?')} | | | | "
                         f"{r.get('certified')} | {_fmt(r.get('margin'))} | "
                         f"{_fmt(r.get('max_abs_K'))} |")
        for level, res in c.levels.items():
            p = res.pooled
            lines.append(f"| {c.name} | {level} | {p.fraction:.3f} [{p.low:.3f}, {p.high:.3f}] | "
                         f"{p.text} | {res.failed} | {_fmt(res.peak_V)} | {r.get('certified')} | "
                         f"{_fmt(r.get('margin'))} | {_fmt(r.get('max_abs_K'))} |")
    lines += ["", f"Paired differences against the {comp.reference}, set by set:", "",
              "| comparison | level | mean difference [95 % CI] | interval | sets with a "
              "higher fraction | improvement |", "|---|---|---|---|---|---|"]
    for (name, level), d in comp.differences.items():
        up = sum(x > 0 for x in d.per_set)
        lines.append(f"| {name} − {comp.reference} | {level} | {d.mean:+.3f} "
                     f"{_signed_range(d.low, d.high)} | {d.text} | {up} of {len(d.per_set)} | "
                     f"{d.verdict} |")
    return lines


def verdict_text(comp: HeldoutComparison | None) -> str:
    """The headline: is the best trial better than the reference, at each level?"""
    if comp is None:
        return "No trial completed; there is nothing to compare."
    parts = []
    for level in comp.levels:
        d = comp.differences.get(("best trial", level))
        if d is None:
            return ("The best trial or the thesis parameters could not be measured on the "
                    "held-out sets; no comparison is possible.")
        what = {"shown: better": "converges more often than the thesis parameters: shown",
                "shown: worse": "converges LESS often than the thesis parameters: shown",
                "not shown": "beats the thesis parameters: not shown, the interval holds 0"}
        optimised = " (the optimised level)" if level == comp.levels[0] else ""
        parts.append(f"at the {level} level{optimised} the best trial {what[d.verdict]} "
                     f"(best − thesis {d.mean:+.3f} {_signed_range(d.low, d.high)}, {d.text})")
    return "Held-out verdict: " + "; ".join(parts) + "."


def render_refine(refine: dict, steps: int) -> list[str]:
    """One paragraph on the optax refinement and the refined gains' certificate."""
    return [f"Refined gains (optax, {steps} steps): surrogate "
            f"{refine['surrogate_history'][0]:.4g} -> {refine['surrogate_history'][-1]:.4g}; "
            f"numpy LMI re-check: {'certified' if refine['certified'] else 'NOT certified'}"
            f" (margin {_fmt(refine['margin'])}); sampled Lyapunov check: "
            f"{refine['sampled_violation_fraction']:.4f} of the checks violate "
            f"V_dot <= -alpha V (worst ratio {refine['sampled_worst_ratio']:+.3g} 1/s).", ""]


def render_report(rows: list[dict], comp: HeldoutComparison | None, cfg: TuneConfig,
                  top: int = 10) -> str:
    """`report.md`: the verdict first, the top trials, the held-out comparison, the plots."""
    n_fail = sum(1 for r in rows if r["failure"])
    lines = ["# Tuning study", "", verdict_text(comp), "",
             f"{len(rows)} finished trials, {n_fail} failures (infeasible SDP, solver failure "
             f"or evaluation error; scored {FAILURE_SCORE}).", "",
             f"## Top trials (search set: {cfg.search.n_ic} initial conditions x "
             f"{cfg.search.n_profiles} profiles, seed {cfg.search.seed}, level {cfg.level})", "",
             render_top_trials(rows, top), ""]
    if cfg.dtype == "float32":
        lines += [render_f32_checks(rows), ""]
    if comp is not None:
        lines += render_heldout(comp) + [""]
        if comp.refine is not None:
            lines += render_refine(comp.refine, cfg.refine_steps)
    lines += ["![history](history.png)", "", "![importance](importance.png)", ""]
    return "\n".join(lines)


def render_f32_checks(rows: list[dict]) -> str:
    """The float32 search's checks against float64, one sentence per checked trial."""
    checks = [(r["trial"], r["f32_check"]) for r in rows if r.get("f32_check")]
    head = ("The search evaluated its trials in float32 (`objective.dtype`); the held-out "
            "comparison runs in float64.")
    if not checks:
        return head + " No trial recorded a float32 check (none was evaluated)."
    parts = [f"trial {n}: converged flags agree on {c['converged_agreement']:.4f} of "
             f"{int(c['n'])} pairs, final |theta| differs by at most "
             f"{c['max_theta_final_diff']:.2e} rad and settling by "
             f"{c['max_settling_time_diff']:.3g} s" for n, c in checks]
    return head + " Float32 against float64 on the search set's first pairs: " + \
        "; ".join(parts) + "."


def comparison_summary(comp: HeldoutComparison | None) -> dict:
    """The held-out comparison as JSON-ready numbers (for `summary.json` and callers)."""
    if comp is None:
        return {}
    held = {}
    for c in comp.candidates:
        rec = dict(c.record)
        rec["levels"] = {lv: {"fraction": r.pooled.fraction, "ci_low": r.pooled.low,
                              "ci_high": r.pooled.high, "ci_text": r.pooled.text,
                              "per_set": list(r.per_set), "failed": r.failed,
                              "peak_V": r.peak_V} for lv, r in c.levels.items()}
        held[c.name] = rec
    diffs = {f"{name} - {comp.reference} ({level})": {
        "mean": d.mean, "ci_low": d.low, "ci_high": d.high, "ci_text": d.text,
        "per_set": list(d.per_set), "verdict": d.verdict}
        for (name, level), d in comp.differences.items()}
    return {"heldout": held, "differences": diffs, "heldout_seeds": list(comp.seeds)}


def write_trials_csv(rows: list[dict], path: Path) -> None:
    """Every finished trial as one CSV row (lists JSON-encoded), written atomically."""
    with atomic_output(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["trial"])
        w.writeheader()
        for r in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, (list, dict)) else v
                        for k, v in r.items()})


def plot_history(rows: list[dict], path: Path) -> None:
    """PNG: each trial's score and the best so far."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    nums = [r["trial"] for r in rows]
    scores = [r["score"] for r in rows]
    ax.plot(nums, scores, "o", ms=3, label="trial score")
    best = np.maximum.accumulate(np.nan_to_num(np.asarray(scores, dtype=float), nan=-np.inf))
    ax.step(nums, best, where="post", label="best so far")
    ax.set_xlabel("trial")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # trials are counted, not measured
    ax.set_ylabel("score")
    ax.legend()
    fig.tight_layout()
    with atomic_output(path) as tmp:  # a figure whole or not at all
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def plot_importance(study, path: Path) -> tuple[dict, str | None]:
    """PNG of the fANOVA importances; returns (importances, error text or None)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        imp, error = optuna.importance.get_param_importances(study), None
    except (RuntimeError, ValueError, ZeroDivisionError) as err:
        imp, error = {}, str(err)
    n = sum(t.state == optuna.trial.TrialState.COMPLETE for t in study.get_trials(deepcopy=False))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if imp:
        ax.barh(list(imp), list(imp.values()))
        ax.set_xlabel("importance (fANOVA)")
        # fANOVA's forest needs trials: below MIN_IMPORTANCE_TRIALS its ranking is noise
        warn = f"; fewer than {MIN_IMPORTANCE_TRIALS}: unreliable" if n < MIN_IMPORTANCE_TRIALS \
            else ""
        ax.set_title(f"from {n} completed trials{warn}", fontsize=9,
                     color="C3" if warn else "k")
    else:
        ax.text(0.5, 0.5, f"importance not available: {error}", ha="center", va="center",
                wrap=True)
    fig.tight_layout()
    with atomic_output(path) as tmp:  # a figure whole or not at all
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return imp, error


def write_outputs(study, cfg: TuneConfig, folder: Path, objective: Objective | None = None,
                  top: int = 10, verbosity: int = QUIET) -> dict:
    """Compute the held-out comparison, then write trials.csv, the plots, the controllers,
    report.md and summary.json to `folder`. `verbosity` > -1 shows the comparison's stages.

    **Returns:** the summary: `trials`, `failures`, `table` (top trials, Markdown),
    `importance`, `verdict`, and `heldout` / `differences` (see `comparison_summary`).
    """
    folder = Path(folder)
    rows = trial_rows(study)
    write_trials_csv(rows, folder / "trials.csv")
    plot_history(rows, folder / "history.png")
    imp, imp_error = plot_importance(study, folder / "importance.png")
    comp = None
    if any(r["state"] == "COMPLETE" for r in rows):
        objective = objective or Objective(cfg)
        candidates = candidate_params(study, objective)
        with Progress("tune", "held-out comparison", heldout_stages(cfg, candidates),
                      verbosity=verbosity, unit="stages") as bar:
            comp = compare_heldout(objective, candidates, stage=bar.stage)
        for c in comp.candidates:
            if c.artifact is not None and c.name.startswith("best trial"):
                refined = c.name != "best trial"
                save_artifact(c.artifact, folder / ("refined_controller.json" if refined
                                                    else "best_controller.json"))
    write_atomic(folder / "report.md", render_report(rows, comp, cfg, top))
    summary = {"trials": len(rows), "failures": sum(1 for r in rows if r["failure"]),
               "table": render_top_trials(rows, top), "importance": imp,
               "verdict": verdict_text(comp), **comparison_summary(comp)}
    if imp_error:
        summary["importance_error"] = imp_error
    if comp is not None and comp.refine is not None:
        summary["refine"] = comp.refine
    write_atomic(folder / "summary.json", json.dumps(
        {k: v for k, v in summary.items() if k != "table"}, indent=1, default=str))
    return summary

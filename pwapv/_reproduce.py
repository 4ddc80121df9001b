"""`pwapv reproduce`: chapter 6 of the thesis, end to end, on the built-in `thesis` preset.

Steps: synthesize twice on the same data (the thesis's formulation and the recommended sound
one), simulate the chapter-6-like scenario at the actuator level from 5 initial conditions
(one on the path with θ = π), run the Soeanto baseline on the particular case, write PNG
figures analogous to 6.1–6.4 and 6.6–6.16, and `report.md` with the measured numbers.

`reproduce` computes everything into a `Reproduction`; `write_figures` and `render_report`
turn it into files, and `run_reproduce` is the command around the three.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import time
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure

import pwapv_jax as pj
import synthesis
from pwapv_contract import save_artifact, save_every, thesis
from pwapv_contract._lock import atomic_output, hold_output, write_atomic

from ._console import Progress, verbosity_of


T_FINAL = pj.THESIS_T_FINAL
DT = 0.01  # RK4 step [s]; the fast path, because sliding on facets stalls adaptive steps
DT_SAVE = 0.1
# Backstepping error gains: the thesis reuses α/2 (= 0.005 1/s, a 200 s time constant); the
# findings recommend separate gains. The figures use the separate gains when both are run.
GAINS = {"separate 1/s": 1.0, "thesis α/2": None}
LABELS = ("thesis", "recommended", "virtual-target")
# each label's built-in configuration: the thesis's formulation, the recommended sound one,
# and the recommended virtual-target design (a designed target speed, certified on a region)
PRESETS = {"thesis": "thesis", "recommended": "thesis-robust", "virtual-target": "thesis-vt"}
# The summary sweep: seeded pairs nothing was tuned on, at the actuator level, s1 counted
ROC_SET = {"n_ic": 32, "n_profiles": 16, "seed": 2026}
ROC_RANGES = {"theta": (-math.pi, math.pi), "s1": (-1.0, 1.0), "y1": (-1.0, 1.0)}
ROC_T_FINAL, ROC_DT, ROC_GAIN = 200.0, 0.02, 1.0


@dataclasses.dataclass(frozen=True)
class Synthesized:
    """One synthesis outcome: the artifact (None if it raised), its file, the error text."""

    label: str
    artifact: dict | None
    path: Path | None
    error: str | None
    usable: bool = False
    why: str = ""


@dataclasses.dataclass(frozen=True)
class Run:
    """One batch of closed-loop trajectories: the loop and its `Trajectory` (batched)."""

    name: str
    loop: Any
    traj: Any
    artifact: dict | None = None


@dataclasses.dataclass(frozen=True)
class Reproduction:
    """Everything `pwapv reproduce` measured, before any of it is written."""

    synthesized: dict[str, Synthesized]
    runs: list[Run]
    exact: Run | None
    reference: Any
    baseline: Run
    profile: Any
    roc: dict[str, dict]
    log: list[str]
    elapsed_s: float


def _synthesize(label: str, out: Path, log: list[str]) -> Synthesized:
    """Synthesize `label` (a key of `PRESETS`) on the thesis's data and save it."""
    t0 = time.perf_counter()
    try:
        art = synthesis.synthesize(synthesis.preset(PRESETS[label]))
    except Exception as err:  # report, do not crash: the other half may still run
        log.append(f"synthesis '{label}' raised: {err!r}")
        return Synthesized(label, None, None, f"{type(err).__name__}: {err}", False,
                           "synthesis failed")
    path = save_artifact(art, out / f"controller-{label}.json")
    log.append(f"synthesis '{label}' (--preset {PRESETS[label]}, "
               f"{art['parameters']['formulation']}): {time.perf_counter() - t0:.1f} s")
    if not np.all(np.isfinite(art["decision"]["Q"]["c0"])):
        return Synthesized(label, art, path, None, False, "non-finite decision variables")
    usable, why, _ = pj.gain_usability(pj.PWAPVController.from_artifact(art),
                                       art["path"]["curvature_min"],
                                       art["path"]["curvature_max"])
    return Synthesized(label, art, path, None, usable, why)


@functools.cache
def _batch_rk4():
    """RK4 over a batch of initial states, jitted once per loop structure (gains are arrays,
    so the gain variants share one compilation)."""

    @eqx.filter_jit
    def run(loop, profile, x0s, n_save, every):
        return jax.vmap(lambda x0: pj.solve_rk4(loop, profile, x0, 0.0, DT, n_save, every))(x0s)

    return run


def _simulate(loop, x0s, profile):
    n_save = int(round(T_FINAL / DT_SAVE))
    x0f = jnp.stack([loop.initial_state(jnp.asarray(x), profile) for x in x0s])
    return _batch_rk4()(loop, profile, x0f, n_save, save_every(DT, DT_SAVE))


def _loop(art, derivatives="thesis", gain=None):
    return pj.ClosedLoop.from_artifact(art, "actuator", derivatives, k_vel=gain, k_torque=gain)


def _timed(log: list[str], text: str, fn, *args):
    t0 = time.perf_counter()
    value = fn(*args)
    jax.block_until_ready(jax.tree_util.tree_leaves(value))
    log.append(f"{text} in {time.perf_counter() - t0:.1f} s")
    return value


STAGES = (*(f"synthesis '{label}'" for label in LABELS), "closed-loop simulations",
          "Soeanto baseline", f"region-of-convergence sweeps "
          f"({ROC_SET['n_ic'] * ROC_SET['n_profiles']} pairs each)", "figures and report")


def reproduce(out: Path, stage=lambda name: None, status=lambda text: None) -> Reproduction:
    """Synthesize, simulate and run the baseline; writes only the two artifacts into `out`.

    **Arguments:** `out`: an existing folder; `stage`: called with the name of each stage of
    `STAGES` as it starts (the last one, the files, is the caller's); `status`: called with
    what a long stage waits on (which of its sweeps compiles and runs).
    """
    start = time.perf_counter()
    log: list[str] = []
    synthesized = {}
    for label in LABELS:
        stage(f"synthesis '{label}'")
        synthesized[label] = _synthesize(label, out, log)
    stage("closed-loop simulations")

    profile = pj.thesis_profile()
    x0s = pj.THESIS_X0S
    runs = _closed_loop_runs(synthesized, profile, x0s, log)
    exact, reference = _particular_case(runs, profile, x0s, log)

    stage("Soeanto baseline")
    base_loop = pj.SoeantoLoop.build(pj.Plant.thesis(), level="actuator")
    baseline = Run("Soeanto et al.", base_loop, _timed(
        log, "Soeanto baseline, 5 actuator-level trajectories", _simulate, base_loop, x0s,
        profile))
    stage(STAGES[-2])
    roc = _roc(synthesized, base_loop, log, status)
    return Reproduction(synthesized, runs, exact, reference, baseline, profile, roc, log,
                        time.perf_counter() - start)


def _closed_loop_runs(synthesized: dict[str, Synthesized], profile, x0s,
                      log: list[str]) -> list[Run]:
    """The usable controllers from the 5 initial conditions `x0s` at the actuator level: the
    fixed-target ones with both gain choices, the designed target with exact derivatives."""
    runs = []
    for label in ("recommended", "virtual-target", "thesis"):
        s = synthesized[label]
        if not s.usable:
            log.append(f"'{label}' controller not simulated: {s.why}")
            continue
        # the designed target's certificate needs the exact backstepping derivatives; the
        # fixed-target controllers run as the thesis does, with both gain choices
        variants = ({"separate 1/s, exact derivatives": (1.0, "exact")}
                    if label == "virtual-target" else
                    {gname: (gain, "thesis") for gname, gain in GAINS.items()})
        for gname, (gain, derivatives) in variants.items():
            loop = _loop(s.artifact, derivatives, gain)
            name = f"{label}, gains {gname}"
            traj = _timed(log, f"'{name}': 5 actuator-level trajectories (RK4, dt = {DT} s, "
                               f"{T_FINAL:g} s)", _simulate, loop, x0s, profile)
            runs.append(Run(name, loop, traj, s.artifact))
    return runs


def _particular_case(runs: list[Run], profile, x0s, log: list[str]):
    """The first run's particular case (x0s[0]) with exact derivatives (a `Run`) and with
    the adaptive Tsit5 reference (a `Trajectory`, None if it failed); (None, None) when no
    controller ran."""
    if not runs:
        return None, None
    art, gain = runs[0].artifact, next(iter(GAINS.values()))
    loop = _loop(art, "exact", gain)
    exact = Run(runs[0].name, loop, _timed(
        log, f"'{runs[0].name}' particular case with exact derivatives", _simulate, loop,
        x0s[:1], profile), art)
    reference = None
    try:
        t0 = time.perf_counter()
        # the particular case once more with the adaptive reference (may stall on facets)
        reference = pj.simulate(_loop(art, gain=gain), profile, jnp.asarray(x0s[0]),
                                T_FINAL, dt_save=1.0, max_steps=100_000)
        log.append(f"Tsit5 reference of the particular case: success = "
                   f"{bool(reference.success)}, {int(reference.num_steps)} steps, "
                   f"{time.perf_counter() - t0:.1f} s")
    except Exception as err:  # pragma: no cover - diagnostic only
        log.append(f"Tsit5 reference failed: {err!r}")
    return exact, reference


def _roc(synthesized: dict[str, Synthesized], base_loop, log: list[str],
         status=lambda text: None) -> dict[str, dict]:
    """The summary sweep of every usable controller and of the baseline on one seeded set:
    converged fraction (s1 counted) with its interval over profiles, median settling time of
    the converged pairs and the peak voltages (`ROC_SET`, actuator level, exact derivatives,
    backstepping gains `ROC_GAIN`)."""
    pairs = pj.eval_set(**ROC_SET, ranges=ROC_RANGES, t_final=ROC_T_FINAL,
                        c_min=thesis.CURVATURE_MIN, c_max=thesis.CURVATURE_MAX,
                        rate_max=thesis.CURVATURE_RATE_MAX)
    settings = pj.EvalSettings.make(ROC_T_FINAL, ROC_DT, 0.5, include_s1=True)
    loops = {label: _loop(s.artifact, "exact", ROC_GAIN)
             for label, s in synthesized.items() if s.usable}
    loops["Soeanto et al."] = base_loop
    out = {}
    for k, (label, loop) in enumerate(loops.items()):
        # each loop is a program of its own: compiled first, silently, unless said here
        status(f"'{label}' ({k + 1}/{len(loops)}): compiling, then {len(pairs.x0s):,} pairs")
        t0 = time.perf_counter()
        m = pj.evaluate(loop, pairs.profiles, pairs.x0s, pairs.profile_index, settings,
                        chunk_size=256)
        shape = (ROC_SET["n_profiles"], ROC_SET["n_ic"])
        conv = np.asarray(m["converged"], bool).reshape(shape)
        v = np.asarray(m["peak_V"], float)
        settle = np.asarray(m["settling_time"], float)[conv.ravel()]
        out[label] = {"interval": pj.fraction_interval(conv),
                      "settling": float(np.median(settle)) if settle.size else float("nan"),
                      "v_median": float(np.nanmedian(v)), "v_max": float(np.nanmax(v)),
                      "v_ok": float(np.mean(v <= thesis.V_CLAIM)),
                      "failed": int(np.sum(m["failed"]))}
        log.append(f"summary sweep '{label}': {conv.size} pairs in "
                   f"{time.perf_counter() - t0:.1f} s")
    return out


# --------------------------------------------------------------------------- the numbers


def case_summary(run: Run, k: int) -> dict:
    """Final errors (θ wrapped to (−π, π]), settling times [s] and peak inputs of case `k`."""
    t = np.asarray(run.traj.t[k])
    x = np.asarray(run.traj.x[k])
    names = run.loop.state_names
    x1 = x[:, [names.index("theta"), names.index("s1"), names.index("y1")]].copy()
    x1[:, 0] = np.asarray(pj.wrap_angle(jnp.asarray(x1[:, 0])))
    out = {
        "final": dict(zip(("theta", "s1", "y1"), x1[-1].tolist(), strict=True)),
        "settle": pj.settling_time(t, x1),
        "settle_theta_y1": pj.settling_time(t, x1, include_s1=False),
        "peak_r": float(np.abs(x[:, names.index("r")]).max()),
        "peaks": pj.peaks(np.asarray(run.traj.inputs[k]), run.loop.input_names),
        "finite": bool(np.all(np.isfinite(x))),
    }
    if "T_R" in names:
        out["peaks"].update(pj.peaks(x[:, :2], ("T_R", "T_L")))
    return out


def peak_voltage(run: Run) -> float:
    """The largest |V_R|, |V_L| [V] over every case of a run."""
    return float(np.abs(np.asarray(run.traj.inputs)).max())


# --------------------------------------------------------------------------- the report


def _fmt(v, spec=".3g"):
    if v is None:
        return "—"
    if isinstance(v, float) and not math.isfinite(v):
        return "not settled" if v != v else f"{v}"
    return format(v, spec)


def _cell(text: str) -> str:
    # a bare '|' inside a cell ends it and breaks the table
    return str(text).replace("|", "\\|")


def _table(header: list[str], rows: list[list]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        assert len(r) == len(header), (header, r)
        lines.append("| " + " | ".join(_cell(c) for c in r) + " |")
    return lines


def _certificate_rows(rep: Reproduction) -> list[list]:
    rows = []
    for label in LABELS:
        s = rep.synthesized[label]
        if s.artifact is None:
            rows.append([label, f"synthesis failed: {s.error}", "—", "—", "—", "—", "no"])
            continue
        c = s.artifact["certificate"]
        cert = "certified" if c.get("certified") is True else "**not certified**"
        rows.append([f"{label} ({s.artifact['parameters']['formulation']})",
                     c.get("status", "—"), cert, _fmt(c.get("margin")), _fmt(c.get("cond_Q")),
                     _fmt(c.get("max_abs_K")), f"{'yes' if s.usable else 'no'}: {s.why}"])
    return rows


def _roc_rows(rep: Reproduction) -> list[list]:
    rows = []
    for label in (*LABELS, "Soeanto et al."):
        s = rep.synthesized.get(label)
        if s is not None and s.artifact is not None:
            c = s.artifact["certificate"]
            reg = c.get("region")
            cert = "yes" if c.get("certified") is True else "no"
            region = ("E(c), semi-axes " + ", ".join(f"{v:.3g}" for v in reg["extents"])
                      if reg and cert == "yes" else "none")
            margin = _fmt(c.get("margin"))
        elif s is None:
            cert, region, margin = "no (no LMI certificate)", "—", "—"
        else:
            cert, region, margin = "no", "—", "—"
        r = rep.roc.get(label)
        if r is None:
            rows.append([label, cert, region, margin, "not simulated", "—", "—", "—"])
            continue
        ci = r["interval"]
        rows.append([label, cert, region, margin,
                     f"{ci.fraction:.3f} [{ci.low:.3f}, {ci.high:.3f}]",
                     _fmt(r["settling"], ".1f"), f"{r['v_median']:.3g} / {r['v_max']:.3g}",
                     f"{r['v_ok']:.3f}"])
    return rows


def _summary_lines(rep: Reproduction) -> list[str]:
    certified = [lb for lb in LABELS if rep.synthesized[lb].artifact is not None
                 and rep.synthesized[lb].artifact["certificate"].get("certified") is True]
    n = ROC_SET["n_ic"] * ROC_SET["n_profiles"]
    any_roc = next(iter(rep.roc.values()), None)
    lines = ["## Summary", "",
             f"On {n} seeded pairs nothing was tuned on ({ROC_SET['n_ic']} initial conditions "
             f"θ0 ∈ (−π, π], s1, y1 ∈ [−1, 1] m × {ROC_SET['n_profiles']} random profiles "
             f"within c ∈ [−1, 1] 1/m, |ċ| ≤ 2 1/(m·s); {ROC_T_FINAL:g} s; actuator level, exact "
             f"derivatives, backstepping gains {ROC_GAIN:g} 1/s, RK4 dt = {ROC_DT} s; converged "
             f"counts s1; interval: "
             f"{any_roc['interval'].text if any_roc else '—'}; the region's semi-axes are "
             f"θ [rad], s1 [m], y1 [m]):", ""]
    lines += _table(["controller", "certified", "certified region", "margin",
                     "converged, s1 counted [95 % CI]", "median settling [s]",
                     "peak abs V median / max [V]", "fraction peak abs V ≤ 20 V"],
                    _roc_rows(rep)) + [""]
    fixed = [lb for lb in LABELS if lb not in certified]
    lines.append("- **Certificates:** " + (
        f"certified by the numpy re-check, on the region stated: {', '.join(certified)}. "
        if certified else "no controller is certified. ") + (
        f"Not certified: {', '.join(fixed)} (a positive LMI margin, table below): with the "
        f"thesis's fixed-speed target ṡ = u, s1 is uncontrollable on straight segments, so no "
        f"α > 0 certificate can hold there." if fixed else ""))
    unusable = [lb for lb in LABELS if not rep.synthesized[lb].usable]
    if unusable:
        lines.append(f"- **Not simulated:** {', '.join(unusable)} "
                     f"({'; '.join(_cell(rep.synthesized[lb].why) for lb in unusable)}).")
    for run in rep.runs:
        n = run.traj.x.shape[0]
        settled = sum(math.isfinite(case_summary(run, k)["settle_theta_y1"]) for k in range(n))
        vmax = peak_voltage(run)
        lines.append(f"- **{run.name}:** {settled} of {n} cases settle in θ and y1 within "
                     f"{T_FINAL:g} s; peak |V| = {vmax:.3g} V "
                     f"({'within' if vmax < thesis.V_CLAIM else 'above'} the thesis's "
                     f"{thesis.V_CLAIM:g} V).")
    b = case_summary(rep.baseline, 0)
    lines += [f"- **Soeanto et al.** (particular case): settles, s1 included, in "
              f"{_fmt(b['settle'], '.1f')} s, with peak torques "
              f"{max(b['peaks']['T_R'], b['peaks']['T_L']):.3g} N m.", ""]
    return lines


def _run_lines(run: Run) -> list[str]:
    rows = []
    for k in range(run.traj.x.shape[0]):
        s = case_summary(run, k)
        p = s["peaks"]
        rows.append([k + 1, ", ".join(f"{v:.3g}" for v in pj.THESIS_X0S[k]),
                     f"{s['final']['theta']:+.3g}", f"{s['final']['s1']:+.3g}",
                     f"{s['final']['y1']:+.3g}", _fmt(s["settle"], ".1f"),
                     _fmt(s["settle_theta_y1"], ".1f"), f"{s['peak_r']:.3g}",
                     f"{p['T_R']:.3g}", f"{p['T_L']:.3g}", f"{p['V_R']:.3g}", f"{p['V_L']:.3g}"])
    vmax = peak_voltage(run)
    verdict = "holds" if vmax < thesis.V_CLAIM else "does **not** hold"
    header = ["case", "x0 (θ [rad], s1 [m], y1 [m])", "final θ [rad]", "final s1 [m]",
              "final y1 [m]", "settling (θ, s1, y1) [s]", "settling (θ, y1) [s]",
              "peak abs r [rad/s]", "peak abs T_R [N m]", "peak abs T_L [N m]",
              "peak abs V_R [V]", "peak abs V_L [V]"]
    return ([f"### controller '{run.name}'", ""] + _table(header, rows) + [
        "", f"Thesis claim |V| < {thesis.V_CLAIM:g} V: {verdict} for '{run.name}' — the "
            f"largest |V| over the 5 cases is {vmax:.3g} V.", ""])


def _extra_lines(rep: Reproduction) -> list[str]:
    lines = []
    if rep.exact is not None:
        s = case_summary(rep.exact, 0)
        p = s["peaks"]
        lines += [f"Particular case with `exact` derivatives ('{rep.exact.name}'): final θ = "
                  f"{s['final']['theta']:+.3g} rad, s1 = {s['final']['s1']:+.3g} m, y1 = "
                  f"{s['final']['y1']:+.3g} m; settling {_fmt(s['settle'], '.1f')} s; peak "
                  f"|V| = {max(p['V_R'], p['V_L']):.3g} V.", ""]
    ref = rep.reference
    if ref is not None:
        xr = np.asarray(ref.x)
        th = float(pj.wrap_angle(jnp.asarray(xr[-1, -3])))
        lines += [f"Tsit5 reference of the particular case: success = {bool(ref.success)}"
                  + (f", final (θ, s1, y1) = ({th:+.3g} rad, {xr[-1, -2]:+.3g} m, "
                     f"{xr[-1, -1]:+.3g} m)" if bool(ref.success) else
                     " (an adaptive step size stalls when the state slides along a region "
                     "facet; the RK4 results above do not depend on it)") + ".", ""]
    return lines


def _baseline_lines(rep: Reproduction) -> list[str]:
    if not rep.runs:
        return []
    header = ["", "peak abs T_R [N m]", "peak abs T_L [N m]", "settling (θ, s1, y1) [s]",
              "final θ [rad]", "final s1 [m]", "final y1 [m]"]
    rows = []
    for name, run in ((f"PWAPV ('{rep.runs[0].name}')", rep.runs[0]),
                      ("Soeanto et al.", rep.baseline)):
        s = case_summary(run, 0)
        rows.append([name, f"{s['peaks']['T_R']:.3g}", f"{s['peaks']['T_L']:.3g}",
                     _fmt(s["settle"], ".1f"), f"{s['final']['theta']:+.3g}",
                     f"{s['final']['s1']:+.3g}", f"{s['final']['y1']:+.3g}"])
    return ["## Comparison with Soeanto et al. (section 6.5)", "",
            "Same scenario, initial condition (on the path, θ = π). Soeanto's law with "
            "k1 = k2 = γ = k_δ = 1, θ_a = π/4, a torque-level backstepping law "
            "(k_u = k_r = 1 1/s) and, on top, the same voltage layer (5.31) as the PWAPV "
            "loops (k_T = 1 1/s, Ṫ_des exact), so its voltages are real, not equivalent.", ""
            ] + _table(header, rows) + [
            "", "Note: Soeanto's s1 is measured to a virtual target that it steers itself, "
                f"the PWAPV s1 to a target moving at the fixed speed ṡ = {thesis.SPEED:g} m/s.",
            ""]


def render_report(rep: Reproduction, figures: list[str]) -> str:
    """The Markdown text of `report.md`: a summary first, then the tables, figures and log."""
    lines = ["# Chapter 6 reproduced", "",
             f"Scenario: straight lines and circles (c ∈ [−1, 1] 1/m, |ċ| ≤ 2 1/(m·s)), ending "
             f"on a straight line, ṡ = {thesis.SPEED:g} m/s, {T_FINAL:g} s, actuator level, 5 "
             f"initial conditions; case 1 is the thesis's particular case (on the path, θ = π). "
             f"Integrator: RK4, dt = {DT} s, samples every {DT_SAVE} s. Derivatives in "
             f"`thesis` mode unless stated. Each usable controller runs with two choices of "
             f"backstepping error gains (k_u = k_r = k_TR = k_TL): the thesis's α/2 and "
             f"separate gains of 1 1/s; figures 6.2–6.12 show the first run listed. Angles are "
             f"wrapped to (−π, π]; regions are numbered 0–4 from θ = −π, as in the artifact.",
             ""]
    lines += _summary_lines(rep)
    lines += ["## Certificates", ""] + _table(
        ["formulation", "solver status", "certified", "margin", "cond Q", "max abs K",
         "simulated?"], _certificate_rows(rep))
    lines += ["", "The margin is the certificate's own number from the artifact (its largest "
              "LMI eigenvalue over the dense grid, as reported by the synthesis side: < 0 is "
              "needed). A controller is simulated when its decision variables are finite, "
              "Q(c) is positive definite on [c_min, c_max] and max abs K_i(c) ≤ 100.", ""]
    if rep.runs:
        lines += ["## PWAPV closed loop (actuator level)", ""]
        for run in rep.runs:
            lines += _run_lines(run)
        lines += _extra_lines(rep)
    lines += _baseline_lines(rep)
    lines += ["## Settling criterion", "",
              f"Settled once |θ| ≤ {pj.SETTLE_THETA:g} rad, |s1| ≤ {pj.SETTLE_POS:g} m and "
              f"|y1| ≤ {pj.SETTLE_POS:g} m hold until the end "
              "(the second column drops s1: with u = ṡ on a straight line ṡ1 = u(cos θ − 1) ≤ 0, "
              "so a robot behind its target cannot catch up at the kinematic level).", "",
              "## Figures", ""] + [f"- `{f}`" for f in figures] + [
              "", "## Log", ""] + [f"- {m}" for m in rep.log] + [
              f"- total run time {rep.elapsed_s:.0f} s", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- the figures


def _save(fig: Figure, out: Path, name: str, figures: list[str]) -> None:
    fig.tight_layout()
    with atomic_output(out / name) as tmp:  # a figure whole or not at all
        fig.savefig(tmp, dpi=110, format="png")
    figures.append(name)


def _fig_pwa(out: Path, art: dict, figures: list[str]) -> None:
    """Figure 6.1 analogue: u(cos θ − 1) and u·sin θ with the artifact's PWA model at c = 0."""
    u = art["path"]["speed"]
    edges = art["regions"]["edges"]
    A0, a0 = art["system"]["A"]["c0"], art["system"]["a"]["c0"]
    th = np.linspace(-math.pi, math.pi, 721)
    i = np.clip(np.searchsorted(edges, th, side="left") - 1, 0, art["M"] - 1)
    fig = Figure(figsize=(7, 5))
    ax = fig.subplots(2, 1, sharex=True)
    # rows 1 and 2 of A_i·x + a_i at s1 = y1 = 0, c = 0, against the true f(θ) − the c-part
    true = (u * np.cos(th) - u, u * np.sin(th))
    for j, name in enumerate(("ṡ1 part: u(cos θ − 1) [m/s]", "ẏ1 part: u sin θ [m/s]")):
        ax[j].plot(th, true[j], "k", label="nonlinear")
        ax[j].plot(th, A0[i, j + 1, 0] * th + a0[i, j + 1], "r--", label="PWA")
        for e in edges[1:-1]:
            ax[j].axvline(e, ls=":", c="gray", lw=0.8)
        ax[j].set_ylabel(name)
        ax[j].legend(fontsize=8)
    ax[1].set_xlabel("θ [rad]")
    _save(fig, out, "fig6_01_pwa_fit.png", figures)


def _fig_path(out: Path, rep: Reproduction, geometry, figures: list[str]) -> None:
    """Figures 6.2–6.4: the path with every case's trajectory, c(t) and ċ(t)."""
    tk, c, cdot, Xp, Yp = geometry
    run, speed = rep.runs[0], thesis.SPEED
    fig = Figure(figsize=(7, 9))
    ax = fig.subplots(2, 1)
    ax[0].plot(Xp, Yp, "k")
    ax[0].set_title("desired path")
    ax[1].plot(Xp, Yp, "k", lw=2, label="desired")
    for k in range(run.traj.x.shape[0]):
        x, t = np.asarray(run.traj.x[k]), np.asarray(run.traj.t[k])
        X, Y, _ = pj.vehicle_pose(rep.profile, speed, speed * t, x[:, -3], x[:, -2], x[:, -1])
        ax[1].plot(X, Y, lw=1, label=f"case {k + 1}")
    ax[1].set_title(f"actual trajectories, 5 initial conditions ({run.name})")
    for a in ax:
        a.set_aspect("equal")
        a.set_xlabel("X [m]")
        a.set_ylabel("Y [m]")
    ax[1].legend(fontsize=7)
    _save(fig, out, "fig6_02_trajectories.png", figures)

    fig = Figure(figsize=(7, 3))
    ax = fig.subplots()
    ax.plot(tk, c)
    for v in (thesis.CURVATURE_MIN, thesis.CURVATURE_MAX):
        ax.axhline(v, ls=":", c="gray")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("c [1/m]")
    ax.set_title("curvature c(t)")
    _save(fig, out, "fig6_03_curvature.png", figures)

    fig = Figure(figsize=(7, 5))
    ax = fig.subplots(2, 1, sharex=True)
    ax[0].plot(tk, cdot)
    for v in (-thesis.CURVATURE_RATE_MAX, thesis.CURVATURE_RATE_MAX):
        ax[0].axhline(v, ls=":", c="gray")
    ax[0].set_ylabel("dc/dt [1/(m s)]")
    ax[1].plot(tk, c)
    ax[1].set_ylabel("c [1/m]")
    ax[1].set_xlabel("t [s]")
    _save(fig, out, "fig6_04_curvature_rate.png", figures)


def _kinematic(run: Run, k: int = 0):
    """(t, wrapped [θ, s1, y1], full state, arc length s of the frame point) of case k."""
    t, x = np.asarray(run.traj.t[k]), np.asarray(run.traj.x[k])
    names = run.loop.state_names
    x1 = x[:, [names.index("theta"), names.index("s1"), names.index("y1")]].copy()
    x1[:, 0] = np.asarray(pj.wrap_angle(jnp.asarray(x1[:, 0])))
    s = x[:, names.index("s")] if "s" in names else thesis.SPEED * t
    return t, x1, x, s


def _fig_case(out: Path, prefix: tuple[str, str, str], runs: list[Run], rep: Reproduction,
              geometry, figures: list[str]) -> None:
    """The particular case (θ0 = π) of each run on shared axes: the trajectory in the plane,
    the kinematic errors and the dynamic states u, r (figures 6.6–6.8 or 6.13–6.15)."""
    _, _, _, Xp, Yp = geometry
    title = " vs ".join(r.name for r in runs)
    fig = Figure(figsize=(7, 6))
    ax = fig.subplots()
    ax.plot(Xp, Yp, "k", label="desired")
    for r in runs:
        _, x1, _, s = _kinematic(r)
        X, Y, _ = pj.vehicle_pose(rep.profile, thesis.SPEED, s, x1[:, 0], x1[:, 1], x1[:, 2])
        ax.plot(X, Y, label=r.name)
    ax.set_aspect("equal")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.legend(fontsize=8)
    ax.set_title(f"actual trajectory, θ0 = π ({title})", fontsize=9)
    _save(fig, out, f"{prefix[0]}_trajectory.png", figures)

    fig = Figure(figsize=(7, 7))
    ax = fig.subplots(3, 1, sharex=True)
    for r in runs:
        t, x1, _, _ = _kinematic(r)
        for j in range(3):
            ax[j].plot(t, x1[:, j], label=r.name)
    for j, n in enumerate(("θ [rad]", "s1 [m]", "y1 [m]")):
        ax[j].set_ylabel(n)
    ax[-1].set_xlabel("t [s]")
    ax[0].legend(fontsize=8)
    ax[0].set_title(f"kinematic errors ({title})", fontsize=9)
    _save(fig, out, f"{prefix[1]}_kinematic_errors.png", figures)

    fig = Figure(figsize=(7, 5))
    ax = fig.subplots(2, 1, sharex=True)
    for r in runs:
        t, _, x, _ = _kinematic(r)
        names = r.loop.state_names
        ax[0].plot(t, x[:, names.index("u")], label=r.name)
        ax[1].plot(t, x[:, names.index("r")], label=r.name)
    ax[0].set_ylabel("u [m/s]")
    ax[1].set_ylabel("r [rad/s]")
    ax[1].set_xlabel("t [s]")
    ax[0].legend(fontsize=8)
    ax[0].set_title(f"dynamic states ({title})", fontsize=9)
    _save(fig, out, f"{prefix[2]}_dynamic_states.png", figures)


def _fig_actuation(out: Path, rep: Reproduction, figures: list[str]) -> None:
    """Figures 6.9–6.12 for the first run's particular case: torques, voltages, r_des, region."""
    run = rep.runs[0]
    t, _, x, _ = _kinematic(run)
    fig = Figure(figsize=(7, 5))
    ax = fig.subplots(2, 1, sharex=True)
    for j, n in enumerate(("T_R [N m]", "T_L [N m]")):
        ax[j].plot(t, x[:, j])
        ax[j].set_ylabel(n)
    ax[1].set_xlabel("t [s]")
    _save(fig, out, "fig6_09_torques.png", figures)

    V = np.asarray(run.traj.inputs[0])
    fig = Figure(figsize=(7, 5))
    ax = fig.subplots(2, 1, sharex=True)
    for j, n in enumerate(("V_R [V]", "V_L [V]")):
        ax[j].plot(t, V[:, j], label=n.split()[0])
        ax[j].axhline(thesis.V_CLAIM, ls=":", c="gray", label=f"±{thesis.V_CLAIM:g} V (thesis)")
        ax[j].axhline(-thesis.V_CLAIM, ls=":", c="gray")
        ax[j].set_ylabel(n)
        ax[j].legend(fontsize=8)
    ax[1].set_xlabel("t [s]")
    _save(fig, out, "fig6_10_voltages.png", figures)

    fig = Figure(figsize=(7, 3))
    ax = fig.subplots()
    ax.plot(t, np.asarray(run.traj.r_des[0]))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("r_des [rad/s]")
    _save(fig, out, "fig6_11_r_des.png", figures)

    M = len(run.loop.controller.edges) - 1
    fig = Figure(figsize=(7, 3))
    ax = fig.subplots()
    ax.step(t, np.asarray(run.traj.region[0]), where="post")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("region i (0 = θ near −π)")
    ax.set_yticks(range(M))
    _save(fig, out, "fig6_12_regions.png", figures)


def _fig_baseline(out: Path, rep: Reproduction, figures: list[str]) -> None:
    """Figure 6.16 and its voltage twin: the particular case's torques and voltages of the
    baseline and of every PWAPV controller shown (recommended, virtual target) on shared
    axes; all run at the actuator level."""
    runs = [rep.baseline] + [r for r in _shown(rep)]
    for name, col, units, claim in (("fig6_16_torques_soeanto.png", 0, "N m", None),
                                    ("fig_vt_voltages.png", 1, "V", thesis.V_CLAIM)):
        fig = Figure(figsize=(7, 5))
        ax = fig.subplots(2, 1, sharex=True)
        for r in runs:
            t = np.asarray(r.traj.t[0])
            # torques are the actuator-level state's first two entries; voltages its inputs
            y = np.asarray(r.traj.x[0])[:, :2] if col == 0 else np.asarray(r.traj.inputs[0])
            for j in range(2):
                ax[j].plot(t, y[:, j], label=r.name)
        for j, side in enumerate("RL"):
            ax[j].set_ylabel(f"{'T' if col == 0 else 'V'}_{side} [{units}]")
            if claim is not None:
                ax[j].axhline(claim, ls=":", c="gray", label=f"±{claim:g} V (thesis)")
                ax[j].axhline(-claim, ls=":", c="gray")
        ax[1].set_xlabel("t [s]")
        ax[0].legend(fontsize=7)
        _save(fig, out, name, figures)


def _shown(rep: Reproduction) -> list[Run]:
    """The PWAPV runs compared with the baseline: the first (recommended) run and the
    virtual-target run, if there is one."""
    vt = [r for r in rep.runs if r.name.startswith("virtual-target")]
    return rep.runs[:1] + vt[:1]


def write_figures(out: Path, rep: Reproduction) -> list[str]:
    """Write every figure of `rep` into `out`; returns the file names in report order."""
    figures: list[str] = []
    art = rep.synthesized["recommended"].artifact
    if art is not None:
        _fig_pwa(out, art, figures)
    if not rep.runs:
        return figures
    tk = np.linspace(0, T_FINAL, 2501)
    c = np.interp(tk, np.asarray(rep.profile.t), np.asarray(rep.profile.c))
    cdot = np.asarray(jax.vmap(rep.profile.rate)(jnp.asarray(tk)))
    Xp, Yp, _ = pj.path_geometry(rep.profile, thesis.SPEED, thesis.SPEED * tk)
    geometry = (tk, c, cdot, Xp, Yp)
    _fig_path(out, rep, geometry, figures)
    _fig_case(out, ("fig6_06", "fig6_07", "fig6_08"), rep.runs[:1], rep, geometry, figures)
    _fig_actuation(out, rep, figures)
    for j, run in enumerate(rep.runs[1:]):  # further usable controllers, side by side
        _fig_case(out, (f"side{j + 1}_06", f"side{j + 1}_07", f"side{j + 1}_08"), [run], rep,
                  geometry, figures)
    _fig_case(out, ("fig6_13", "fig6_14", "fig6_15"), [rep.baseline, *_shown(rep)], rep,
              geometry, figures)
    _fig_baseline(out, rep, figures)
    return figures


def run_reproduce(args: argparse.Namespace) -> int:
    """`pwapv reproduce`: the whole chapter-6 reproduction into `args.out`."""
    out = Path(getattr(args, "out", None) or "reproduce-out")
    out.mkdir(parents=True, exist_ok=True)
    # one run at a time on a folder: a second gets a one-line "in use" error
    with hold_output(out), Progress("reproduce", "reproduce", len(STAGES),
                                    verbosity=verbosity_of(args), unit="stages") as bar:
        rep = reproduce(out, stage=bar.stage, status=bar.status)
        bar.stage("figures and report")
        figures = write_figures(out, rep)
        write_atomic(out / "report.md", render_report(rep, figures))
    print(f"pwapv reproduce: wrote {out / 'report.md'} and {len(figures)} figures in "
          f"{rep.elapsed_s:.0f} s")
    return 0

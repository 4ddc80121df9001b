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
import textwrap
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
ROC_FILE = "roc-pairs.npz"  # each pair of the summary sweep, for the maps and re-analysis
ROC_PAIR_KEYS = ("converged", "settling_time", "peak_V", "failed")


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
    roc_ics: np.ndarray | None = None  # (I, 3) θ0, s1_0, y1_0 of the summary sweep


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
    roc, ics = _roc(synthesized, base_loop, log, status)
    save_roc_pairs(out / ROC_FILE, ics, roc)
    return Reproduction(synthesized, runs, exact, reference, baseline, profile, roc, log,
                        time.perf_counter() - start, ics)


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
         status=lambda text: None) -> tuple[dict[str, dict], np.ndarray]:
    """The summary sweep of every usable controller and of the baseline on one seeded set:
    converged fraction (s1 counted) with its interval over profiles, median settling time of
    the converged pairs and the peak voltages (`ROC_SET`, actuator level, exact derivatives,
    backstepping gains `ROC_GAIN`), with each pair's values (`ROC_PAIR_KEYS`, (P, I)
    arrays); and the (I, 3) initial conditions (θ0, s1_0, y1_0)."""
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
        out[label].update({k: np.asarray(m[k]).reshape(shape) for k in ROC_PAIR_KEYS})
        log.append(f"summary sweep '{label}': {conv.size} pairs in "
                   f"{time.perf_counter() - t0:.1f} s")
    return out, np.asarray(pairs.ics, float)


def save_roc_pairs(path: Path, ics: np.ndarray, roc: dict[str, dict]) -> Path:
    """Write the summary sweep's pairs to `path` (.npz): `label` (L,) the controllers,
    `theta_0` [rad], `s1_0`, `y1_0` [m] (I,) the initial conditions, and `converged`,
    `settling_time` [s], `peak_V` [V], `failed` (L, P, I) per controller, profile and
    initial condition (profile p is `random_profiles` id p of the seeded set)."""
    labels = list(roc)
    arrays = {k: np.stack([np.asarray(roc[lb][k]) for lb in labels]) for k in ROC_PAIR_KEYS}
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, label=np.array(labels), theta_0=ics[:, 0], s1_0=ics[:, 1],
                 y1_0=ics[:, 2], **arrays)
    return path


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


def _figure_lines(figures: list[tuple[str, str, str]]) -> list[str]:
    """Each figure embedded (its title as the image's text) with its caption under it."""
    lines = ["## Figures", "",
             f"Every pair of the summary sweep is in `{ROC_FILE}` (numpy .npz): `label` (L,) "
             f"the controllers, `theta_0`, `s1_0`, `y1_0` (I,) the initial conditions, and "
             f"`converged`, `settling_time` [s], `peak_V` [V], `failed` (L, P, I) per "
             f"controller, profile and initial condition.", ""]
    for name, title, caption in figures:
        alt = " ".join(title.split()).replace("[", "\\[").replace("]", "\\]")
        lines += [f"![{alt}]({name})", "", f"`{name}`: {caption}", ""]
    return lines


def render_report(rep: Reproduction, figures: list[tuple[str, str, str]]) -> str:
    """The Markdown text of `report.md`: a summary first, then the tables, figures and log.

    **Arguments:** `rep`: what `reproduce` measured; `figures`: (file name, title, caption)
    of each figure, as `write_figures` returns them.
    """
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
              "so a robot behind its target cannot catch up at the kinematic level).", ""
              ] + _figure_lines(figures) + ["## Log", ""] + [f"- {m}" for m in rep.log] + [
              f"- total run time {rep.elapsed_s:.0f} s", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- the figures

CASE1 = "case 1 (on the path, θ0 = π)"


def _title(fig: Figure, text: str, width: int = 80) -> None:
    """Title `fig` with `text` wrapped into lines of at most `width` characters, so that a
    long list of controllers stays inside a 7-inch-wide figure."""
    fig.suptitle(textwrap.fill(text, width), fontsize=10)


def _names(runs: list[Run]) -> str:
    return "; ".join(f"'{r.name}'" for r in runs)


def _case_title(fig: Figure, what: str, runs: list[Run]) -> None:
    """The title of a figure of the particular case: what it shows, the case, the runs."""
    _title(fig, f"{what}, {CASE1}: {_names(runs)}")


def _bounds(ax, values, label: str) -> None:
    """Dotted grey horizontal lines at `values`, the first labelled `label` for the legend."""
    for k, v in enumerate(values):
        ax.axhline(v, ls=":", c="gray", lw=1, label=label if k == 0 else None)


def _break_wraps(t: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, θ) with NaN inserted wherever wrapped θ [rad] jumps by more than π between
    samples, so that a line drawn through them breaks at the wraps instead of crossing the
    plot vertically."""
    jumps = np.flatnonzero(np.abs(np.diff(theta)) > math.pi) + 1
    return np.insert(np.asarray(t, float), jumps, np.nan), np.insert(theta, jumps, np.nan)


def _plane(xs: list, ys: list, width: float = 7.0):
    """A figure with one X–Y axes [m] of equal scales, sized to the data's aspect so the
    drawing fills the canvas: the limits are the data's with a 4 % margin, the shorter side
    widened about its centre where the data are too flat or too tall for a figure of
    `width` inches by 3.2–9 inches. `xs`, `ys`: the arrays that will be drawn; returns
    (figure, axes)."""
    x = np.concatenate([np.ravel(a) for a in xs])
    y = np.concatenate([np.ravel(a) for a in ys])
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    pad = 0.04 * max(float(np.ptp(x)), float(np.ptp(y)), 1e-6)
    lims = [[x.min() - pad, x.max() + pad], [y.min() - pad, y.max() + pad]]
    box_w, frame = 0.85 * width, 1.5  # the axes' width and the height around it [in]
    aspect = (lims[1][1] - lims[1][0]) / (lims[0][1] - lims[0][0])
    want = float(np.clip(aspect, (3.2 - frame) / box_w, (9.0 - frame) / box_w))
    grow, k = (want / aspect, 1) if want > aspect else (aspect / want, 0)
    mid, half = sum(lims[k]) / 2, (lims[k][1] - lims[k][0]) / 2 * grow
    lims[k] = [mid - half, mid + half]
    fig = Figure(figsize=(width, want * box_w + frame), layout="constrained")
    ax = fig.subplots()
    ax.set_xlim(*lims[0])
    ax.set_ylim(*lims[1])
    ax.set_aspect("equal")
    ax.set_anchor("N")  # what the aspect leaves over goes below, where _save crops it
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    return fig, ax


def _save(fig: Figure, out: Path, name: str, figures: list, caption: str = "") -> None:
    """Write `fig` as `out/name` (PNG, its title and `caption` in the file's metadata) and
    append (name, title, caption) to `figures`."""
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    title = fig.get_suptitle() or ""
    meta = {"Title": title, "Description": caption}
    with atomic_output(out / name) as tmp:  # a figure whole or not at all
        fig.savefig(tmp, dpi=110, format="png", metadata=meta, bbox_inches="tight",
                    pad_inches=0.1)
    figures.append((name, title, caption))


def _fig_pwa(out: Path, label: str, art: dict, figures: list) -> None:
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
        for k, e in enumerate(edges[1:-1]):
            ax[j].axvline(e, ls=":", c="gray", lw=0.8, label="region facets" if k == 0 else None)
        ax[j].set_ylabel(name)
        ax[j].legend(fontsize=8)
    ax[1].set_xlabel("θ [rad]")
    _title(fig, f"PWA model of the '{label}' artifact ({art['M']} regions in θ) against the "
                f"nonlinear kinematics, at c = 0, s1 = y1 = 0, u = {u:g} m/s")
    _save(fig, out, "fig6_01_pwa_fit.png", figures,
          f"The '{label}' design's piecewise-affine model (red dashes) of the kinematic "
          f"terms against the nonlinear ones (black) over θ at c = 0; the gap between them "
          f"inside each region (dotted facets) is the model error the synthesis ignores.")


def _fig_path(out: Path, rep: Reproduction, geometry, figures: list) -> None:
    """Figures 6.2–6.4: the path with every case's trajectory, c(t) and ċ(t)."""
    tk, c, cdot, Xp, Yp = geometry
    run, speed = rep.runs[0], thesis.SPEED
    poses = []
    for k in range(run.traj.x.shape[0]):
        x, t = np.asarray(run.traj.x[k]), np.asarray(run.traj.t[k])
        poses.append(pj.vehicle_pose(rep.profile, speed, speed * t, x[:, -3], x[:, -2],
                                     x[:, -1])[:2])
    fig, ax = _plane([Xp, *(p[0] for p in poses)], [Yp, *(p[1] for p in poses)])
    ax.plot(Xp, Yp, "k", lw=2, label="desired path")
    ax.plot(Xp[0], Yp[0], "ks", ms=7, label="path start")
    for k, (X, Y) in enumerate(poses):
        x0 = ", ".join(f"{v:.2g}" for v in pj.THESIS_X0S[k])
        line, = ax.plot(X, Y, lw=1, label=f"case {k + 1}: (θ0, s1, y1) = ({x0})")
        ax.plot(X[0], Y[0], "o", c=line.get_color(), mfc="none", ms=7)
    ax.plot([], [], "o", c="gray", mfc="none", label="start of each case")
    ax.legend(fontsize=7)
    _title(fig, f"Trajectories of the 5 cases and the desired path: '{run.name}'")
    _save(fig, out, "fig6_02_trajectories.png", figures,
          f"The robot's path in the plane from each of the 5 initial conditions (circles) "
          f"under '{run.name}', with the desired path (black, from the square): look for "
          f"each coloured line joining the black one.")

    fig = Figure(figsize=(7, 3.2))
    ax = fig.subplots()
    ax.plot(tk, c, label="c(t)")
    _bounds(ax, (thesis.CURVATURE_MIN, thesis.CURVATURE_MAX), "design range [c_min, c_max]")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("c [1/m]")
    ax.legend(fontsize=8)
    _title(fig, "Curvature c(t) of the scenario's path (shared by every controller and case)")
    _save(fig, out, "fig6_03_curvature.png", figures,
          "The path's curvature against time, shared by every run: straight lines (c = 0) "
          "and circles, inside the design range the controllers are synthesized for.")

    fig = Figure(figsize=(7, 3.2))
    ax = fig.subplots()
    ax.plot(tk, cdot, label="dc/dt")
    _bounds(ax, (-thesis.CURVATURE_RATE_MAX, thesis.CURVATURE_RATE_MAX),
            f"design bound |dc/dt| ≤ {thesis.CURVATURE_RATE_MAX:g} 1/(m s)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("dc/dt [1/(m s)]")
    ax.legend(fontsize=8, loc="center right")
    _title(fig, "Curvature rate dc/dt of the scenario's path (shared by every controller and "
                "case)")
    _save(fig, out, "fig6_04_curvature_rate.png", figures,
          "The rate of change of the path's curvature (the ramps between straight lines and "
          "circles), which stays inside the bound the synthesis assumes.")


def _kinematic(run: Run, k: int = 0):
    """(t, wrapped [θ, s1, y1], full state, arc length s of the frame point) of case k."""
    t, x = np.asarray(run.traj.t[k]), np.asarray(run.traj.x[k])
    names = run.loop.state_names
    x1 = x[:, [names.index("theta"), names.index("s1"), names.index("y1")]].copy()
    x1[:, 0] = np.asarray(pj.wrap_angle(jnp.asarray(x1[:, 0])))
    s = x[:, names.index("s")] if "s" in names else thesis.SPEED * t
    return t, x1, x, s


def _fig_case(out: Path, prefix: tuple[str, str, str], runs: list[Run], rep: Reproduction,
              geometry, figures: list) -> None:
    """The particular case (θ0 = π) of each run on shared axes: the trajectory in the plane,
    the kinematic errors and the dynamic states u, r (figures 6.6–6.8 or 6.13–6.15)."""
    _, _, _, Xp, Yp = geometry
    who = _names(runs)
    poses = []
    for r in runs:
        _, x1, _, s = _kinematic(r)
        poses.append(pj.vehicle_pose(rep.profile, thesis.SPEED, s, x1[:, 0], x1[:, 1],
                                     x1[:, 2])[:2])
    fig, ax = _plane([Xp, *(p[0] for p in poses)], [Yp, *(p[1] for p in poses)])
    ax.plot(Xp, Yp, "k", lw=2, label="desired path")
    for r, (X, Y) in zip(runs, poses, strict=True):
        line, = ax.plot(X, Y, lw=1, label=r.name)
        ax.plot(X[0], Y[0], "o", c=line.get_color(), mfc="none", ms=7)
    ax.plot([], [], "o", c="gray", mfc="none", label="start")
    ax.legend(fontsize=7)
    _case_title(fig, "Trajectory", runs)
    _save(fig, out, f"{prefix[0]}_trajectory.png", figures,
          f"The particular case (starting on the path, facing backwards) in the plane "
          f"under {who}: look for how wide the turn-around loop is before the robot joins "
          f"the desired path (black).")

    fig = Figure(figsize=(7, 7))
    ax = fig.subplots(3, 1, sharex=True)
    for r in runs:
        t, x1, _, _ = _kinematic(r)
        line, = ax[0].plot(*_break_wraps(t, x1[:, 0]), label=r.name)
        for j in (1, 2):
            ax[j].plot(t, x1[:, j], c=line.get_color())
    for j, n in enumerate(("θ [rad], wrapped to (−π, π]", "s1 [m]", "y1 [m]")):
        ax[j].set_ylabel(n, fontsize=9)
    ax[-1].set_xlabel("t [s]")
    ax[0].legend(fontsize=7)
    _case_title(fig, "Kinematic errors", runs)
    _save(fig, out, f"{prefix[1]}_kinematic_errors.png", figures,
          f"Heading, along-path and cross-path errors of the particular case under {who}: "
          f"look for all three reaching zero (a θ line that breaks at ±π is a wrap, not a "
          f"jump).")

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
    ax[0].legend(fontsize=7)
    _case_title(fig, "Dynamic states (forward speed u, yaw rate r)", runs)
    _save(fig, out, f"{prefix[2]}_dynamic_states.png", figures,
          f"Forward speed and yaw rate of the particular case under {who}: look for the "
          f"turn-around (large r early) and u settling at the path speed "
          f"{thesis.SPEED:g} m/s.")


def _fig_actuation(out: Path, rep: Reproduction, figures: list) -> None:
    """Figures 6.9–6.12 for the first run's particular case: torques, voltages, r_des, region."""
    run = rep.runs[0]
    t, _, x, _ = _kinematic(run)
    V = np.asarray(run.traj.inputs[0])
    for name, what, cols, claim, caption in (
            ("fig6_09_torques.png", "Wheel torques", (x[:, 0], x[:, 1]), None,
             "the actuator-level states; look for their peaks during the turn-around"),
            ("fig6_10_voltages.png", "Motor voltages", (V[:, 0], V[:, 1]), thesis.V_CLAIM,
             f"the inputs; look for whether they stay within the thesis's ±{thesis.V_CLAIM:g} V")):
        fig = Figure(figsize=(7, 5))
        ax = fig.subplots(2, 1, sharex=True)
        for j, side in enumerate("RL"):
            sym = "T" if claim is None else "V"
            ax[j].plot(t, cols[j], label=f"{sym}_{side}")
            if claim is not None:
                _bounds(ax[j], (claim, -claim), f"±{claim:g} V (thesis claim)")
            ax[j].set_ylabel(f"{sym}_{side} [{'N m' if claim is None else 'V'}]")
            ax[j].legend(fontsize=8)
        ax[1].set_xlabel("t [s]")
        _case_title(fig, f"{what} (right, left)", [run])
        _save(fig, out, name, figures,
              f"{what} of the right and left wheels in the particular case under "
              f"'{run.name}': {caption}.")

    fig = Figure(figsize=(7, 3.2))
    ax = fig.subplots()
    ax.plot(t, np.asarray(run.traj.r_des[0]))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("r_des [rad/s]")
    _case_title(fig, "Desired yaw rate r_des of the kinematic law", [run])
    _save(fig, out, "fig6_11_r_des.png", figures,
          f"The yaw rate the PWA kinematic law asks for in the particular case under "
          f"'{run.name}': look for its jump during the turn-around, as θ crosses the "
          f"region facets, and its steps where the path's curvature changes.")

    M = len(run.loop.controller.edges) - 1
    fig = Figure(figsize=(7, 3.2))
    ax = fig.subplots()
    ax.step(t, np.asarray(run.traj.region[0]), where="post")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("region i (0 = θ near −π)")
    ax.set_yticks(range(M))
    _case_title(fig, "Active PWA region against time", [run])
    _save(fig, out, "fig6_12_regions.png", figures,
          f"Which of the {M} θ-regions the controller '{run.name}' uses in the particular "
          f"case: look for the passage from the θ = π end to the middle region and for "
          f"chattering between neighbours (sliding on a facet).")


def _fig_baseline(out: Path, rep: Reproduction, figures: list) -> None:
    """Figure 6.16 and its voltage twin: the particular case's torques and voltages of the
    baseline and of every PWAPV controller shown (recommended, virtual target) on shared
    axes; all run at the actuator level."""
    runs = [rep.baseline] + [r for r in _shown(rep)]
    for name, col, units, claim, what in (
            ("fig6_16_torques_soeanto.png", 0, "N m", None, "Wheel torques"),
            ("fig_vt_voltages.png", 1, "V", thesis.V_CLAIM, "Motor voltages")):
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
                _bounds(ax[j], (claim, -claim), f"±{claim:g} V (thesis claim)")
        ax[1].set_xlabel("t [s]")
        ax[0].legend(fontsize=7)
        _case_title(fig, f"{what} (right, left)", runs)
        _save(fig, out, name, figures,
              f"{what} of the particular case under the Soeanto et al. baseline and the "
              f"PWAPV controllers shown ({_names(runs[1:])}), all at the actuator level: "
              f"compare the peaks" + (f" with ±{claim:g} V." if claim else "."))


def _fig_roc(out: Path, rep: Reproduction, figures: list) -> None:
    """The region of convergence of each controller of the summary sweep: its seeded initial
    conditions in the θ0 × y1_0 plane (every s1_0 of the box), coloured by the converged
    fraction over the profiles and by the median settling time (`pwapv_jax` `map_figure`)."""
    from pwapv_jax._roc import map_figure, roc_maps

    if rep.roc_ics is None:
        return
    ic = dict(zip(("theta", "s1", "y1"), np.asarray(rep.roc_ics).T, strict=True))
    half = max(abs(v) for v in ROC_RANGES["s1"])
    for label, r in rep.roc.items():
        if "converged" not in r:
            continue
        maps = roc_maps(r["converged"], r["settling_time"], len(ic["theta"]))
        fig = map_figure(maps, ic, "theta", "y1", {"s1": 0.0}, {"s1": half}, f"'{label}':")
        slug = "".join(ch if ch.isalnum() else "-" for ch in label).strip("-").lower()
        _save(fig, out, f"fig_roc_{slug}.png", figures,
              f"Region of convergence of '{label}' on the summary sweep: each square is one "
              f"of its {len(ic['theta'])} seeded initial conditions (s1_0 ∈ "
              f"[{ROC_RANGES['s1'][0]:g}, {ROC_RANGES['s1'][1]:g}] m projected onto θ0 × "
              f"y1_0), coloured by how many of the {maps.n_prof} random profiles converge "
              f"(left) and by their median settling time (right); look for red squares, the "
              f"initial conditions it loses.")


def _shown(rep: Reproduction) -> list[Run]:
    """The PWAPV runs compared with the baseline: the first (recommended) run and the
    virtual-target run, if there is one."""
    vt = [r for r in rep.runs if r.name.startswith("virtual-target")]
    return rep.runs[:1] + vt[:1]


def write_figures(out: Path, rep: Reproduction) -> list[tuple[str, str, str]]:
    """Write every figure of `rep` into `out`; returns (file name, title, caption) of each,
    in report order."""
    figures: list[tuple[str, str, str]] = []
    art = rep.synthesized["recommended"].artifact
    if art is not None:
        _fig_pwa(out, "recommended", art, figures)
    if rep.runs:
        tk = np.linspace(0, T_FINAL, 2501)
        c = np.interp(tk, np.asarray(rep.profile.t), np.asarray(rep.profile.c))
        cdot = np.asarray(jax.vmap(rep.profile.rate)(jnp.asarray(tk)))
        Xp, Yp, _ = pj.path_geometry(rep.profile, thesis.SPEED, thesis.SPEED * tk)
        geometry = (tk, c, cdot, Xp, Yp)
        _fig_path(out, rep, geometry, figures)
        _fig_case(out, ("fig6_06", "fig6_07", "fig6_08"), rep.runs[:1], rep, geometry,
                  figures)
        _fig_actuation(out, rep, figures)
        for j, run in enumerate(rep.runs[1:]):  # further usable controllers, side by side
            _fig_case(out, (f"side{j + 1}_06", f"side{j + 1}_07", f"side{j + 1}_08"), [run],
                      rep, geometry, figures)
        _fig_case(out, ("fig6_13", "fig6_14", "fig6_15"), [rep.baseline, *_shown(rep)], rep,
                  geometry, figures)
        _fig_baseline(out, rep, figures)
    _fig_roc(out, rep, figures)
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

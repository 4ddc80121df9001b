"""`pwapv reproduce`: chapter 6 of the thesis, end to end, on the built-in `thesis` preset.

Steps: synthesize twice on the same data (the thesis's formulation and the recommended sound
one), simulate the chapter-6-like scenario at the actuator level from 5 initial conditions
(one on the path with θ = π), run the Soeanto baseline on the particular case, write PNG
figures analogous to 6.1–6.4 and 6.6–6.16, and `report.md` with the measured numbers.

This module orchestrates both halves, so it imports `synthesis` and `pwapv_jax` lazily.
"""

from __future__ import annotations

import argparse
import functools
import math
import time
from pathlib import Path

import numpy as np


T_FINAL = 250.0
DT = 0.01  # RK4 step [s]; the fast path, because sliding on facets stalls adaptive steps
DT_SAVE = 0.1
V_CLAIM = 20.0  # the thesis: "the input voltages ... less than 20 V"
# Backstepping error gains: the thesis reuses α/2 (= 0.005 1/s, a 200 s time constant); the
# findings recommend separate gains. The figures use the separate gains when both are run.
GAINS = {"separate 1/s": 1.0, "thesis α/2": None}


def _synthesize(formulation_label: str, out: Path, log: list[str]):
    """Run synthesis; return (artifact or None, path or None, error text or None)."""
    import synthesis

    from ._artifact import save_artifact

    cfg = synthesis.preset("thesis")
    form = synthesis.RECOMMENDED if formulation_label == "recommended" else "thesis"
    t0 = time.perf_counter()
    try:
        # The recommended formulation comes with its own LMI settings (synthesis.recommended).
        art = synthesis.synthesize(synthesis.recommended(cfg) if form == synthesis.RECOMMENDED
                                   else cfg.replace(formulation=form))
    except Exception as err:  # report, do not crash: the other half may still run
        log.append(f"synthesis '{formulation_label}' raised: {err!r}")
        return None, None, f"{type(err).__name__}: {err}"
    path = out / f"controller-{formulation_label}.json"
    save_artifact(art, path)
    log.append(f"synthesis '{formulation_label}' ({form}): {time.perf_counter() - t0:.1f} s")
    return art, path, None


@functools.cache
def _batch_rk4():
    """RK4 over a batch of initial states, jitted once per loop structure (gains are arrays,
    so the gain variants share one compilation). Built lazily: `pwapv` itself never imports
    JAX."""
    import equinox as eqx
    import jax

    import pwapv_jax as pj

    @eqx.filter_jit
    def run(loop, profile, x0s, n_save, every):
        return jax.vmap(lambda x0: pj.solve_rk4(loop, profile, x0, 0.0, DT, n_save, every))(x0s)

    return run


def _simulate_cases(art, x0s, profile, derivatives="thesis", level="actuator", gain=None):
    import jax.numpy as jnp

    import pwapv_jax as pj

    ctl = pj.PWAPVController.from_artifact(art)
    plant = pj.Plant.from_artifact(art)
    loop = pj.ClosedLoop.build(ctl, plant, level=level, derivatives=derivatives, k_vel=gain,
                               k_torque=gain)
    n_save = int(round(T_FINAL / DT_SAVE))
    every = int(round(DT_SAVE / DT))
    x0f = jnp.stack([loop.initial_state(jnp.asarray(x), profile) for x in x0s])
    return loop, _batch_rk4()(loop, profile, x0f, n_save, every)


def _reference_check(art, x0, profile, gain):
    """The particular case once more with the adaptive reference (may stall on facets)."""
    import jax.numpy as jnp

    import pwapv_jax as pj

    ctl = pj.PWAPVController.from_artifact(art)
    loop = pj.ClosedLoop.build(ctl, pj.Plant.from_artifact(art), "actuator", "thesis",
                               k_vel=gain, k_torque=gain)
    tr = pj.simulate(loop, profile, jnp.asarray(x0), T_FINAL, dt_save=1.0, max_steps=100_000)
    return tr


def _summaries(traj, loop, k):
    from pwapv_jax._metrics import peaks, settling_time

    t = np.asarray(traj.t[k])
    x = np.asarray(traj.x[k])
    names = loop.state_names
    x1 = x[:, [names.index("theta"), names.index("s1"), names.index("y1")]]
    out = {
        "final": dict(zip(("theta", "s1", "y1"), x1[-1].tolist(), strict=True)),
        "settle": settling_time(t, x1),
        "settle_theta_y1": settling_time(t, x1, include_s1=False),
        "peak_r": float(np.abs(x[:, names.index("r")]).max()) if "r" in names
        else float(np.abs(np.asarray(traj.inputs[k])).max()),
        "peaks": peaks(np.asarray(traj.inputs[k]), loop.input_names),
        "finite": bool(np.all(np.isfinite(x))),
    }
    if "T_R" in names:
        out["peaks"].update(peaks(x[:, :2], ("T_R", "T_L")))
    return out


def _fmt(v, spec=".3g"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—" if v is None else ("not settled" if v != v else f"{v}")
    return format(v, spec)


def _plots(out: Path, profile, runs, base, speed):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import pwapv_jax as pj

    figs = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        figs.append(name)

    tk = np.linspace(0, T_FINAL, 2501)
    c = np.interp(tk, np.asarray(profile.t), np.asarray(profile.c))
    cdot = np.array([float(profile.rate(t)) for t in tk])
    Xp, Yp, _ = pj.path_geometry(profile, speed, speed * tk)

    label, loop, traj, art = runs[0]
    fig, ax = plt.subplots(2, 1, figsize=(7, 9))
    ax[0].plot(Xp, Yp, "k")
    ax[0].set_title("desired path")
    ax[1].plot(Xp, Yp, "k", lw=2, label="desired")
    for k in range(traj.x.shape[0]):
        x = np.asarray(traj.x[k])
        t = np.asarray(traj.t[k])
        X, Y, _ = pj.vehicle_pose(profile, speed, speed * t, x[:, -3], x[:, -2], x[:, -1])
        ax[1].plot(X, Y, lw=1, label=f"case {k + 1}")
    ax[1].set_title(f"actual trajectories, 5 initial conditions ({label})")
    for a in ax:
        a.set_aspect("equal")
        a.set_xlabel("X [m]")
        a.set_ylabel("Y [m]")
    ax[1].legend(fontsize=7)
    save(fig, "fig6_02_trajectories.png")

    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(tk, c)
    ax.axhline(1, ls=":", c="gray")
    ax.axhline(-1, ls=":", c="gray")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("c [1/m]")
    ax.set_title("curvature c(t)")
    save(fig, "fig6_03_curvature.png")

    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(tk, cdot)
    ax[0].axhline(2, ls=":", c="gray")
    ax[0].axhline(-2, ls=":", c="gray")
    ax[0].set_ylabel("dc/dt [1/(m s)]")
    ax[1].plot(tk, c)
    ax[1].set_ylabel("c [1/m]")
    ax[1].set_xlabel("t [s]")
    save(fig, "fig6_04_curvature_rate.png")

    def particular(prefix, loop, traj, k, title):
        t = np.asarray(traj.t[k])
        x = np.asarray(traj.x[k])
        names = loop.state_names
        s = speed * t if "s" not in names else x[:, names.index("s")]
        x1 = x[:, [names.index("theta"), names.index("s1"), names.index("y1")]]
        X, Y, _ = pj.vehicle_pose(profile, speed, s, x1[:, 0], x1[:, 1], x1[:, 2])
        fig, ax = plt.subplots(figsize=(7, 6))
        ax.plot(Xp, Yp, "k", label="desired")
        ax.plot(X, Y, "r", label="actual")
        ax.set_aspect("equal")
        ax.legend()
        ax.set_title(f"actual trajectory, θ0 = π ({title})")
        save(fig, f"{prefix[0]}_trajectory.png")
        fig, ax = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
        for j, n in enumerate(("θ [rad]", "s1 [m]", "y1 [m]")):
            ax[j].plot(t, x1[:, j])
            ax[j].set_ylabel(n)
        ax[-1].set_xlabel("t [s]")
        ax[0].set_title(f"kinematic errors ({title})")
        save(fig, f"{prefix[1]}_kinematic_errors.png")
        fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        ax[0].plot(t, x[:, names.index("u")])
        ax[0].set_ylabel("u [m/s]")
        ax[1].plot(t, x[:, names.index("r")])
        ax[1].set_ylabel("r [rad/s]")
        ax[1].set_xlabel("t [s]")
        ax[0].set_title(f"dynamic states ({title})")
        save(fig, f"{prefix[2]}_dynamic_states.png")
        return t, x

    t, x = particular(("fig6_06", "fig6_07", "fig6_08"), loop, traj, 0, label)
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(t, x[:, 0])
    ax[0].set_ylabel("T_R [N m]")
    ax[1].plot(t, x[:, 1])
    ax[1].set_ylabel("T_L [N m]")
    ax[1].set_xlabel("t [s]")
    save(fig, "fig6_09_torques.png")
    V = np.asarray(traj.inputs[0])
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for j, n in enumerate(("V_R [V]", "V_L [V]")):
        ax[j].plot(t, V[:, j])
        ax[j].axhline(V_CLAIM, ls=":", c="gray")
        ax[j].axhline(-V_CLAIM, ls=":", c="gray")
        ax[j].set_ylabel(n)
    ax[1].set_xlabel("t [s]")
    save(fig, "fig6_10_voltages.png")
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(t, np.asarray(traj.r_des[0]))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("r_des [rad/s]")
    save(fig, "fig6_11_r_des.png")
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.step(t, np.asarray(traj.region[0]) + 1, where="post")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("region R_i")
    ax.set_yticks(range(1, 6))
    save(fig, "fig6_12_regions.png")

    # side-by-side of further usable controllers (e.g. the thesis formulation)
    for j, (label2, loop2, traj2, _) in enumerate(runs[1:]):
        particular((f"side{j + 1}_06", f"side{j + 1}_07", f"side{j + 1}_08"), loop2,
                   traj2, 0, label2)

    if base is not None:
        bloop, btraj = base
        t, x = particular(("fig6_13", "fig6_14", "fig6_15"), bloop, btraj, 0, "Soeanto et al.")
        T = np.asarray(btraj.inputs[0])
        fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        ax[0].plot(t, T[:, 0], label="Soeanto")
        ax[1].plot(t, T[:, 1], label="Soeanto")
        tp, xp = np.asarray(traj.t[0]), np.asarray(traj.x[0])
        ax[0].plot(tp, xp[:, 0], "--", label=f"PWAPV ({label})")
        ax[1].plot(tp, xp[:, 1], "--", label=f"PWAPV ({label})")
        ax[0].set_ylabel("T_R [N m]")
        ax[1].set_ylabel("T_L [N m]")
        ax[1].set_xlabel("t [s]")
        ax[0].legend(fontsize=8)
        save(fig, "fig6_16_torques_soeanto.png")
    return figs


def _pwa_figure(out: Path, art) -> str | None:
    """Figure 6.1 analogue: u(cos θ − 1) and u·sin θ with the artifact's PWA model at c = 0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u = art["path"]["speed"]
    edges = art["regions"]["edges"]
    A0, a0 = art["system"]["A"]["c0"], art["system"]["a"]["c0"]
    th = np.linspace(-math.pi, math.pi, 721)
    i = np.clip(np.searchsorted(edges, th, side="left") - 1, 0, art["M"] - 1)
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    # rows 1 and 2 of A_i·x + a_i at s1 = y1 = 0, c = 0, against the true f(θ) − the c-part
    true = (u * np.cos(th) - u, u * np.sin(th))
    for j, name in enumerate(("u(cos θ − 1)", "u sin θ")):
        approx = A0[i, j + 1, 0] * th + a0[i, j + 1]
        ax[j].plot(th, true[j], "k", label="nonlinear")
        ax[j].plot(th, approx, "r--", label="PWA")
        ax[j].set_ylabel(name)
        ax[j].legend(fontsize=8)
    ax[1].set_xlabel("θ [rad]")
    fig.tight_layout()
    fig.savefig(out / "fig6_01_pwa_fit.png", dpi=110)
    plt.close(fig)
    return "fig6_01_pwa_fit.png"


def run_reproduce(args: argparse.Namespace) -> int:
    """Run the whole chapter-6 reproduction into `args.out` (default "reproduce-out")."""
    start = time.perf_counter()
    import jax
    import jax.numpy as jnp

    import pwapv_jax as pj
    from pwapv_jax._metrics import gain_usability

    out = Path(getattr(args, "out", None) or "reproduce-out")
    out.mkdir(parents=True, exist_ok=True)
    log: list[str] = []

    arts = {}
    for label in ("thesis", "recommended"):
        art, path, err = _synthesize(label, out, log)
        arts[label] = (art, path, err)
        print(f"pwapv reproduce: synthesis '{label}': "
              f"{'failed: ' + err if err else 'done'}", flush=True)

    profile = pj.thesis_profile()
    x0s = pj.THESIS_X0S
    speed = 0.10
    runs, status = [], {}
    for label in ("recommended", "thesis"):
        art, path, err = arts[label]
        if art is None:
            status[label] = (False, f"synthesis failed: {err}", float("nan"))
            continue
        ctl = pj.PWAPVController.from_artifact(art) if np.all(
            np.isfinite(art["decision"]["Q"]["c0"])) else None
        if ctl is None:
            status[label] = (False, "non-finite decision variables", float("nan"))
            continue
        usable, why, kmax = gain_usability(ctl, art["path"]["curvature_min"],
                                           art["path"]["curvature_max"])
        status[label] = (usable, why, kmax)
        if not usable:
            log.append(f"'{label}' controller not simulated: {why}")
            continue
        for gname, gain in GAINS.items():
            t0 = time.perf_counter()
            loop, traj = _simulate_cases(art, x0s, profile, gain=gain)
            jax.block_until_ready(traj.x)
            name = f"{label}, gains {gname}"
            log.append(f"'{name}': 5 actuator-level trajectories (RK4, dt = {DT} s, "
                       f"{T_FINAL:g} s) in {time.perf_counter() - t0:.1f} s")
            runs.append((name, loop, traj, art))
            print(f"pwapv reproduce: simulated '{name}'", flush=True)

    exact = None
    ref = None
    if runs:
        label, _, _, art = runs[0]
        gain = next(iter(GAINS.values()))
        t0 = time.perf_counter()
        exact = _simulate_cases(art, x0s[:1], profile, derivatives="exact", gain=gain)
        log.append(f"'{label}' particular case with exact derivatives in "
                   f"{time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        try:
            ref = _reference_check(art, x0s[0], profile, gain)
            log.append(f"Tsit5 reference of the particular case: success = "
                       f"{bool(ref.success)}, {int(ref.num_steps)} steps, "
                       f"{time.perf_counter() - t0:.1f} s")
        except Exception as err:  # pragma: no cover - diagnostic only
            log.append(f"Tsit5 reference failed: {err!r}")

    plant = pj.Plant.thesis()
    base_loop = pj.SoeantoLoop.build(plant)
    n_save = int(round(T_FINAL / DT_SAVE))
    every = int(round(DT_SAVE / DT))
    bx0 = base_loop.initial_state(jnp.asarray(x0s[0]), profile)
    btraj = jax.jit(jax.vmap(lambda x0: pj.solve_rk4(base_loop, profile, x0, 0.0, DT, n_save,
                                                     every)))(bx0[None])
    base = (base_loop, btraj)

    figs = []
    if arts["recommended"][0] is not None:
        figs.append(_pwa_figure(out, arts["recommended"][0]))
    if runs:
        figs += _plots(out, profile, runs, base, speed)

    _write_report(out, arts, status, runs, exact, ref, base, figs, log,
                  time.perf_counter() - start)
    print(f"pwapv reproduce: wrote {out / 'report.md'} and {len(figs)} figures in "
          f"{time.perf_counter() - start:.0f} s")
    return 0


def _write_report(out, arts, status, runs, exact, ref, base, figs, log, elapsed):
    lines = ["# Chapter 6 reproduced", "",
             f"Scenario: straight lines and circles (c ∈ [−1, 1] 1/m, |ċ| ≤ 2 1/(m·s)), ending "
             f"on a straight line, ṡ = 0.10 m/s, {T_FINAL:g} s, actuator level, 5 initial "
             f"conditions; case 1 is the thesis's particular case (on the path, θ = π). "
             f"Integrator: RK4, dt = {DT} s, samples every {DT_SAVE} s. Derivatives in "
             f"`thesis` mode unless stated. Each usable controller runs with two choices of "
             f"backstepping error gains (k_u = k_r = k_TR = k_TL): the thesis's α/2 and "
             f"separate gains of 1 1/s; figures 6.2–6.12 show the first run listed.", "",
             "## Certificates", "",
             "| formulation | solver status | certified | margin | cond Q | max abs K | "
             "simulated? |", "|---|---|---|---|---|---|---|"]
    for label in ("thesis", "recommended"):
        art, path, err = arts[label]
        usable, why, _ = status.get(label, (False, err or "—", float("nan")))
        if art is None:
            lines.append(f"| {label} | synthesis failed: {err} | — | — | — | — | no |")
            continue
        c = art["certificate"]
        cert = "certified" if c.get("certified") is True else "**not certified**"
        lines.append(f"| {label} ({art['parameters']['formulation']}) | {c.get('status', '—')} "
                     f"| {cert} | {_fmt(c.get('margin'))} | {_fmt(c.get('cond_Q'))} | "
                     f"{_fmt(c.get('max_abs_K'))} | {'yes' if usable else 'no'}: {why} |")
    lines += ["", "The margin is the certificate's own number from the artifact (its largest "
              "LMI eigenvalue over the dense grid, as reported by the synthesis side: ≤ 0 is "
              "needed). A controller is simulated when its decision variables are finite, "
              "Q(c) is positive definite on [c_min, c_max] and max |K_i(c)| ≤ 100.", ""]

    if runs:
        lines += ["## PWAPV closed loop (actuator level)", ""]
        for label, loop, traj, _ in runs:
            lines += [f"### controller '{label}'", "",
                      "| case | x0 (θ, s1, y1) | final θ | final s1 | final y1 | settling "
                      "(θ,s1,y1) [s] | settling (θ,y1) [s] | peak abs r | peak abs T_R | "
                      "peak abs T_L | peak abs V_R | peak abs V_L |",
                      "|---|---|---|---|---|---|---|---|---|---|---|---|"]
            vmax = 0.0
            from pwapv_jax import THESIS_X0S
            for k in range(traj.x.shape[0]):
                s = _summaries(traj, loop, k)
                p = s["peaks"]
                vmax = max(vmax, p["V_R"], p["V_L"])
                x0 = ", ".join(f"{v:.3g}" for v in THESIS_X0S[k])
                lines.append(
                    f"| {k + 1} | {x0} | {s['final']['theta']:+.3g} | {s['final']['s1']:+.3g} "
                    f"| {s['final']['y1']:+.3g} | {_fmt(s['settle'], '.1f')} | "
                    f"{_fmt(s['settle_theta_y1'], '.1f')} | {s['peak_r']:.3g} | "
                    f"{p['T_R']:.3g} | {p['T_L']:.3g} | {p['V_R']:.3g} | {p['V_L']:.3g} |")
            verdict = "holds" if vmax < V_CLAIM else "does **not** hold"
            lines += ["", f"Thesis claim |V| < {V_CLAIM:g} V: {verdict} for '{label}' — the "
                      f"largest |V| over the 5 cases is {vmax:.3g} V.", ""]
        if exact is not None:
            eloop, etraj = exact
            s = _summaries(etraj, eloop, 0)
            p = s["peaks"]
            lines += [f"Particular case with `exact` derivatives ('{runs[0][0]}'): final θ = "
                      f"{s['final']['theta']:+.3g}, s1 = {s['final']['s1']:+.3g}, y1 = "
                      f"{s['final']['y1']:+.3g}; settling {_fmt(s['settle'], '.1f')} s; peak "
                      f"|V| = {max(p['V_R'], p['V_L']):.3g} V.", ""]
        if ref is not None:
            xr = np.asarray(ref.x)
            lines += [f"Tsit5 reference of the particular case: success = {bool(ref.success)}"
                      + (f", final (θ, s1, y1) = ({xr[-1, -3]:+.3g}, {xr[-1, -2]:+.3g}, "
                         f"{xr[-1, -1]:+.3g})" if bool(ref.success) else
                         " (an adaptive step size stalls when the state slides along a "
                         "region facet; the RK4 results above do not depend on it)") + ".", ""]

    if base is not None and runs:
        bloop, btraj = base
        bs = _summaries(btraj, bloop, 0)
        label, loop, traj, _ = runs[0]
        ps = _summaries(traj, loop, 0)
        lines += ["## Comparison with Soeanto et al. (section 6.5)", "",
                  "Same scenario, initial condition (on the path, θ = π). Soeanto's law with "
                  "k1 = k2 = γ = k_δ = 1, θ_a = π/4 and a torque-level backstepping law "
                  "(k_u = k_r = 1 1/s); torques are its inputs, as in the thesis.", "",
                  "| | peak abs T_R [N m] | peak abs T_L [N m] | settling (θ,s1,y1) [s] | "
                  "final θ | final s1 | final y1 |", "|---|---|---|---|---|---|---|",
                  f"| PWAPV ('{label}') | {ps['peaks']['T_R']:.3g} | {ps['peaks']['T_L']:.3g} "
                  f"| {_fmt(ps['settle'], '.1f')} | {ps['final']['theta']:+.3g} | "
                  f"{ps['final']['s1']:+.3g} | {ps['final']['y1']:+.3g} |",
                  f"| Soeanto et al. | {bs['peaks']['T_R']:.3g} | {bs['peaks']['T_L']:.3g} | "
                  f"{_fmt(bs['settle'], '.1f')} | {bs['final']['theta']:+.3g} | "
                  f"{bs['final']['s1']:+.3g} | {bs['final']['y1']:+.3g} |", "",
                  "Note: Soeanto's s1 is measured to a virtual target that it steers itself, "
                  "the PWAPV s1 to a target moving at the fixed speed ṡ = 0.10 m/s.", ""]

    lines += ["## Settling criterion", "",
              "Settled once |θ| ≤ 0.05 rad, |s1| ≤ 0.02 m and |y1| ≤ 0.02 m hold until the end "
              "(the second column drops s1: with u = ṡ on a straight line ṡ1 = u(cos θ − 1) ≤ 0, "
              "so a robot behind its target cannot catch up at the kinematic level).", "",
              "## Figures", ""] + [f"- `{f}`" for f in figs if f] + [
              "", "## Log", ""] + [f"- {m}" for m in log] + [
              f"- total run time {elapsed:.0f} s", ""]
    (out / "report.md").write_text("\n".join(lines))


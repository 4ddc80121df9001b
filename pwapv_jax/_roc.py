"""Region of convergence: initial conditions on a grid or a Sobol sample, fixed or random
profiles, the converged fraction with a Wilson interval, PNG maps, and the report section
that puts the certificate, the sampled Lyapunov check and the measured ROC side by side.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ._evaluate import EvalSettings, evaluate, ProfileBatch, stack_profiles
from ._paths import random_profile


IC_AXES = ("theta", "s1", "y1", "u", "r")  # u, r: optional higher-level states [m/s, rad/s]
UNITS = {"theta": "rad", "s1": "m", "y1": "m", "u": "m/s", "r": "rad/s"}


def wilson_interval(successes: int, trials: int, confidence: float = 0.95
                    ) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    **Arguments:** `successes` k, `trials` n (k ≤ n), `confidence` in (0, 1).

    **Returns:** (low, high); (0, 1) when n = 0.
    """
    from scipy.stats import norm

    if not 0 < confidence < 1:
        raise ValueError(f"confidence: expected a number in (0, 1), found {confidence}")
    if trials < 0 or not 0 <= successes <= max(trials, 0):
        raise ValueError(f"wilson_interval: expected 0 <= successes <= trials, found "
                         f"{successes} of {trials}")
    if trials == 0:
        return 0.0, 1.0
    z = float(norm.ppf(0.5 + confidence / 2))
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # At k = 0 (k = n) the low (high) end is exactly 0 (1); rounding would leave 1e-18.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


def _check_ranges(ranges: Mapping[str, Sequence[float]]) -> dict[str, tuple[float, float]]:
    out = {}
    for name, rng in ranges.items():
        if name not in IC_AXES:
            raise ValueError(f"initial-condition axis {name!r}: expected one of {IC_AXES}")
        lo, hi = (float(v) for v in rng)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"initial-condition axis {name!r}: expected [low, high] with "
                             f"low <= high, found {list(rng)}")
        out[name] = (lo, hi)
    for name in ("theta", "s1", "y1"):
        if name not in out:
            raise ValueError(f"initial conditions: missing axis {name!r} (expected theta, s1 "
                             f"and y1, optionally u and r)")
    return out


def ic_grid(ranges: Mapping[str, Sequence[float]], counts: Mapping[str, int]
            ) -> tuple[tuple[str, ...], np.ndarray]:
    """A full grid of initial conditions.

    **Arguments:** `ranges`: axis name → [low, high] (theta, s1, y1 required; u, r optional);
    `counts`: axis name → number of points (1 means the midpoint).

    **Returns:** (axis names in `IC_AXES` order, points of shape (I, d)).
    """
    ranges = _check_ranges(ranges)
    names = tuple(a for a in IC_AXES if a in ranges)
    axes = []
    for a in names:
        n = counts.get(a)
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"grid count for {a!r}: expected a positive integer, found {n!r}")
        lo, hi = ranges[a]
        axes.append(np.array([(lo + hi) / 2]) if n == 1 else np.linspace(lo, hi, n))
    mesh = np.meshgrid(*axes, indexing="ij")
    return names, np.stack([m.ravel() for m in mesh], axis=1)


def ic_sobol(ranges: Mapping[str, Sequence[float]], n: int, seed: int = 0
             ) -> tuple[tuple[str, ...], np.ndarray]:
    """A scrambled Sobol sample (`scipy.stats.qmc.Sobol`) of `n` initial conditions.

    `n` must be a power of two (Sobol balance properties hold only then).
    """
    from scipy.stats import qmc

    ranges = _check_ranges(ranges)
    if not isinstance(n, int) or n < 1 or n & (n - 1):
        raise ValueError(f"sobol sample size: expected a power of two, found {n!r}")
    names = tuple(a for a in IC_AXES if a in ranges)
    lo = np.array([ranges[a][0] for a in names])
    hi = np.array([ranges[a][1] for a in names])
    unit = qmc.Sobol(d=len(names), scramble=True, seed=seed).random_base2(int(math.log2(n)))
    return names, lo + unit * (hi - lo)


def random_profiles(count: int, seed: int, t_final: float, c_min: float, c_max: float,
                    rate_max: float, n_pieces: int = 6) -> ProfileBatch:
    """`count` seeded random profiles within (c_min, c_max) and |ċ| ≤ rate_max, stacked.

    Profile j uses the seed `seed + j`, so profile ids are stable when `count` changes.
    """
    return stack_profiles([random_profile(seed + j, t_final, c_min, c_max, rate_max,
                                          n_pieces=n_pieces) for j in range(count)])


def to_state_x0(names: Sequence[str], points: np.ndarray, level: str) -> np.ndarray:
    """Initial conditions for `evaluate`: (I, 3) [θ, s1, y1], or (I, 5) [u, r, θ, s1, y1]
    when u and r are given (dynamic and actuator levels only)."""
    idx = {a: k for k, a in enumerate(names)}
    kin = points[:, [idx["theta"], idx["s1"], idx["y1"]]]
    higher = [a for a in ("u", "r") if a in idx]
    if not higher:
        return kin
    if level == "kinematic":
        raise ValueError("initial conditions: axes 'u' and 'r' need level 'dynamic' or "
                         "'actuator', found level 'kinematic'")
    if len(higher) != 2:
        raise ValueError(f"initial conditions: give both 'u' and 'r' or neither, found only "
                         f"{higher[0]!r}")
    return np.concatenate([points[:, [idx["u"], idx["r"]]], kin], axis=1)


def measure(loop, profiles: ProfileBatch, x0s: np.ndarray, settings: EvalSettings,
            **kwargs) -> dict[str, np.ndarray]:
    """Evaluate every (profile, initial condition) pair; metrics shaped (P, I).

    Pairs are ordered profile-major (flat index p·I + i), as in the sweep file.
    `kwargs` go to `evaluate` (chunk_size, dtype, mesh, ...).
    """
    P, I = profiles.size, len(x0s)
    flat_x0 = np.tile(np.asarray(x0s), (P, 1))
    pidx = np.repeat(np.arange(P), I)
    out = evaluate(loop, profiles, flat_x0, pidx, settings, **kwargs)
    return {k: v.reshape(P, I) for k, v in out.items()}


def summary(converged: np.ndarray, failed: np.ndarray, confidence: float = 0.95) -> dict:
    """Converged fraction over all pairs with its Wilson interval, and the failure count."""
    converged = np.asarray(converged, bool)
    n = int(converged.size)
    k = int(converged.sum())
    lo, hi = wilson_interval(k, n, confidence)
    return {"trials": n, "converged": k, "fraction": k / n if n else float("nan"),
            "ci_low": lo, "ci_high": hi, "confidence": confidence,
            "failed": int(np.asarray(failed, bool).sum())}


def _slice_mask(values: np.ndarray, at: float, slab: float | None) -> np.ndarray:
    """Points whose third coordinate is the grid value nearest `at`, or within `slab`."""
    if slab is None:
        u = np.unique(values)
        nearest = u[np.argmin(np.abs(u - at))]
        return values == nearest
    return np.abs(values - at) <= slab


def plot_maps(ic: Mapping[str, np.ndarray], converged: np.ndarray,
              settling_time: np.ndarray, out_dir: str | Path, *, at: Mapping[str, float]
              | None = None, slab: Mapping[str, float] | None = None,
              title: str = "") -> list[Path]:
    """PNG maps of the ROC: slices θ0 × y1_0 (at s1_0 ≈ at["s1"]) and s1_0 × y1_0 (at
    θ0 ≈ at["theta"]), each coloured by the converged fraction over profiles and by the
    median settling time [s] of the converged pairs.

    **Arguments:**

    - `ic`: axis name → (I,) initial values (theta, s1, y1 at least).
    - `converged`, `settling_time`: (P, I) from `measure` (or the sweep file).
    - `out_dir`: folder for `roc_theta_y1.png` and `roc_s1_y1.png`.
    - `at`: slice positions (default 0); `slab`: half-widths for scattered (Sobol) points;
      without it the nearest grid value is used.

    **Returns:** the two PNG paths.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    at = {"theta": 0.0, "s1": 0.0, **(at or {})}
    slab = slab or {}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    conv = np.asarray(converged, bool).reshape(-1, len(ic["theta"]))
    st = np.asarray(settling_time, float).reshape(conv.shape)
    frac = conv.mean(axis=0)
    with np.errstate(all="ignore"):
        med = np.nanmedian(np.where(conv, st, np.nan), axis=0) if conv.any() else \
            np.full(conv.shape[1], np.nan)
    paths = []
    for xa, fixed, name in (("theta", "s1", "roc_theta_y1.png"), ("s1", "theta",
                                                                   "roc_s1_y1.png")):
        mask = _slice_mask(np.asarray(ic[fixed]), at[fixed], slab.get(fixed))
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
        xs, ys = np.asarray(ic[xa])[mask], np.asarray(ic["y1"])[mask]
        for ax, val, label, cmap, lim in (
                (axes[0], frac[mask], "converged fraction", "RdYlGn", (0, 1)),
                (axes[1], med[mask], "median settling time [s]", "viridis", (None, None))):
            sc = ax.scatter(xs, ys, c=val, cmap=cmap, vmin=lim[0], vmax=lim[1], s=36,
                            marker="s", edgecolors="none", plotnonfinite=True)
            fig.colorbar(sc, ax=ax, label=label)
            ax.set_xlabel(f"{xa}_0 [{UNITS[xa]}]")
            ax.set_ylabel("y1_0 [m]")
        where = (f"{fixed}_0 = {np.asarray(ic[fixed])[mask][0]:+.3g}" if slab.get(fixed) is None
                 and mask.any() else f"|{fixed}_0 − {at[fixed]:g}| ≤ {slab.get(fixed)}")
        fig.suptitle(f"{title} region of convergence, {where} ({int(mask.sum())} ICs × "
                     f"{conv.shape[0]} profiles)".strip())
        path = out_dir / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def report_section(artifact: Mapping, lyapunov, roc: Mapping, *, level: str,
                   ic_box: Mapping[str, Sequence[float]], n_profiles: int,
                   definition: str) -> str:
    """Markdown: the certified claim, the sampled Lyapunov check and the measured ROC.

    **Arguments:**

    - `artifact`: the controller artifact (its `certificate` and `parameters`).
    - `lyapunov`: a `_lyapunov.LyapunovReport`.
    - `roc`: `summary(...)` of the measured pairs.
    - `level`, `ic_box` (axis → [low, high]), `n_profiles`, `definition` (the convergence
      definition in words): what was measured.
    """
    cert = artifact.get("certificate", {})
    params = artifact.get("parameters", {})
    certified = bool(cert.get("certified", False))
    failed_checks = [k for k, v in (cert.get("checks") or {}).items()
                     if isinstance(v, Mapping) and not v.get("ok", True)]
    rho = artifact.get("rho", {})
    box = ", ".join(f"{a} ∈ [{lo:g}, {hi:g}] {UNITS[a]}" for a, (lo, hi) in ic_box.items())
    claim = ("certified: V̇ ≤ −α·V on the PWA model with its uncertainty, on the dense ρ "
             "grid, for |ρ̇| ≤ ρ̄ — globally, as the thesis states" if certified else
             "NOT certified" + (f" (failed: {', '.join(failed_checks)})" if failed_checks
                                else ""))
    conf = int(round(100 * roc["confidence"]))
    lines = [
        "## Certificate against measurement",
        "",
        "| | what it says | on what |",
        "|---|---|---|",
        f"| certified claim | {claim}; margin {float(cert.get('margin', float('nan'))):+.3e} | "
        f"formulation {params.get('formulation', '?')}, α = {params.get('alpha', '?')} 1/s, "
        f"ρ ∈ [{rho.get('min', '?')}, {rho.get('max', '?')}], ρ̄ = {rho.get('rate_max', '?')} |",
        f"| sampled check | V̇ ≤ −α·V violated at {100 * lyapunov.fraction:.3g} % of "
        f"{lyapunov.n_checks:,} checks; worst (V̇+αV)/V = {lyapunov.worst_ratio:+.3e} 1/s "
        f"(region {lyapunov.worst_region}, ρ = {lyapunov.worst_rho:+.2f}) | true nonlinear "
        f"kinematic loop (5.12), θ ∈ (−π, π], abs(s1) ≤ {lyapunov.box[1]:g} m, "
        f"abs(y1) ≤ {lyapunov.box[2]:g} m, ρ̇ = ±ρ̄ |",
        f"| measured ROC | {roc['converged']:,} of {roc['trials']:,} pairs converged: "
        f"{100 * roc['fraction']:.1f} % ({conf} % Wilson CI {100 * roc['ci_low']:.1f}–"
        f"{100 * roc['ci_high']:.1f} %); {roc['failed']} failed (NaN/inf) | {level} level, "
        f"{box}, {n_profiles} profiles; converged = {definition} |",
        "",
        "### Sampled Lyapunov check",
        "",
        lyapunov.markdown(),
    ]
    return "\n".join(lines)

"""Region of convergence: initial conditions on a grid or a Sobol sample, fixed or random
profiles, seeded evaluation sets, the converged fraction with an interval that respects how
the pairs were drawn (a bootstrap over profiles), PNG maps, and the report section that puts
the certificate, the sampled Lyapunov check and the measured ROC side by side.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pwapv_contract import IC_AXES, STATE_UNITS

from ._evaluate import ProfileBatch, stack_profiles
from ._paths import random_profile


UNITS = {a: STATE_UNITS[a] for a in IC_AXES}


PROFILE_SEED_STRIDE = 1 << 16  # profile seeds of evaluation set s: s·stride + j, j < stride


@dataclasses.dataclass(frozen=True)
class FractionInterval:
    """The converged fraction of the finished pairs, with its interval and what that is.

    **Fields:**

    - `fraction`: converged pairs / finished pairs (NaN when no pair finished).
    - `low`, `high`: the interval's ends, within [0, 1].
    - `confidence`: its nominal level, in (0, 1).
    - `method`: `"bootstrap-bca"` (two profiles or more), `"wilson"` (one profile, pairs
      independent), `"wilson-profiles"` (every profile converged on the same fraction, so a
      bootstrap has no spread: each profile counts as one trial) or `"none"` (no pair finished).
    - `text`: the interval in words, e.g. "95 % BCa bootstrap CI over 8 profiles"; every printer
      shows it beside the numbers.
    - `converged`, `finished`: pair counts; `unfinished`: pairs not computed (NaN or masked
      out), left out of the fraction; `profiles`: profiles with at least one finished pair.
    """

    fraction: float
    low: float
    high: float
    confidence: float
    method: str
    text: str
    converged: int
    finished: int
    unfinished: int
    profiles: int

    def describe(self, percent: bool = False) -> str:
        """"0.466 [0.280, 0.670] (95 % BCa bootstrap CI over 8 profiles)", plus the number of
        unfinished pairs when there are any; `percent` prints 46.6 % [28.0, 67.0] instead."""
        if percent:
            head = (f"{100 * self.fraction:.1f} % [{100 * self.low:.1f}, {100 * self.high:.1f}]")
        else:
            head = f"{self.fraction:.3f} [{self.low:.3f}, {self.high:.3f}]"
        left = (f"; {self.unfinished:,} unfinished pairs left out" if self.unfinished else "")
        return f"{head} ({self.text}{left})"


def _finished_pairs(converged, mask) -> tuple[np.ndarray, np.ndarray]:
    """(finished, converged-and-finished), both bool (P, I), from bool or 0/1/NaN outcomes."""
    conv = np.asarray(converged)
    if conv.ndim != 2:
        raise ValueError(f"converged: expected an array of shape (profiles, initial "
                         f"conditions), found shape {conv.shape}")
    if conv.dtype == bool:
        done, hits = np.ones(conv.shape, bool), conv.copy()
    else:
        conv = conv.astype(float)
        done = ~np.isnan(conv)
        bad = done & (conv != 0) & (conv != 1)
        if bad.any():
            raise ValueError(f"converged: expected booleans, or 0, 1 and NaN (not computed), "
                             f"found {float(conv[bad][0])!r}")
        hits = done & (conv == 1)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != conv.shape or m.dtype != bool:
            raise ValueError(f"mask: expected booleans of the shape of converged {conv.shape} "
                             f"(True: pair computed), found {m.dtype} of shape {m.shape}")
        done &= m
        hits &= m
    return done, hits


def fraction_interval(converged, mask=None, *, confidence: float = 0.95, seed: int = 0,
                      n_resamples: int = 9999) -> FractionInterval:
    """The converged fraction over the finished pairs, with an interval over profiles.

    Pairs that share a profile are not independent (the path shape decides much of the
    outcome), so with two profiles or more the interval is a bootstrap that resamples whole
    profiles (`scipy.stats.bootstrap`, paired over the per-profile counts); the statistic is
    the pooled fraction Σk_j / Σn_j of the resampled profiles' finished pairs. The method is
    BCa: the pooled fraction is a ratio whose bootstrap distribution is skewed near 0 and 1
    and biased with few profiles, which BCa corrects (on Beta(0.6, 0.6)-clustered Bernoulli
    data, 8 profiles x 64 pairs, 300 replications, its 95 % interval covered the truth 94 % of
    the time, the percentile interval 92 %, the basic interval 86 %). When every profile has
    the same fraction the bootstrap has no spread, and each profile is counted as one trial of
    a Wilson interval instead. With one profile the pairs are independent and the interval is
    Wilson's (`scipy.stats.binomtest(k, n).proportion_ci(method="wilson")`).

    **Arguments:**

    - `converged`: (P, I) outcomes per (profile, initial condition): booleans, or 0/1 with
      NaN for pairs not computed (an interrupted sweep file).
    - `mask`: optional (P, I) booleans, True where the pair was computed.
    - `confidence`: nominal level in (0, 1).
    - `seed`: seed of the bootstrap's resampling, so the interval is reproducible.
    - `n_resamples`: bootstrap resamples (≥ 100).

    **Returns:** a `FractionInterval`; unfinished pairs are left out and counted.
    """
    from scipy import stats

    if not (isinstance(confidence, (int, float)) and 0 < confidence < 1):
        raise ValueError(f"confidence: expected a number in (0, 1), found {confidence!r}")
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, int) or n_resamples < 100:
        raise ValueError(f"n_resamples: expected an integer >= 100, found {n_resamples!r}")
    done, hits = _finished_pairs(converged, mask)
    k_all, n_all = hits.sum(axis=1), done.sum(axis=1)
    k, n = k_all[n_all > 0], n_all[n_all > 0]
    n_prof, K, N = int(k.size), int(k.sum()), int(n.sum())
    level = f"{100 * confidence:g} %"
    counts = dict(converged=K, finished=N, unfinished=int(done.size - N), profiles=n_prof)
    if N == 0:
        return FractionInterval(float("nan"), 0.0, 1.0, confidence, "none",
                                "no finished pairs, no interval", **counts)
    if n_prof == 1:
        ci = stats.binomtest(K, N).proportion_ci(confidence_level=confidence, method="wilson")
        return FractionInterval(K / N, float(ci.low), float(ci.high), confidence, "wilson",
                                f"{level} Wilson CI over {N} pairs of 1 profile", **counts)
    per_profile = k / n
    if np.all(per_profile == per_profile[0]):
        ci = stats.binomtest(int(round(per_profile[0] * n_prof)), n_prof).proportion_ci(
            confidence_level=confidence, method="wilson")
        return FractionInterval(K / N, float(ci.low), float(ci.high), confidence,
                                "wilson-profiles", f"{level} Wilson CI over {n_prof} profiles "
                                "counted as one trial each (all have the same fraction)",
                                **counts)

    def pooled(kb, nb, axis=-1):
        return kb.sum(axis=axis) / nb.sum(axis=axis)

    res = stats.bootstrap((k.astype(float), n.astype(float)), pooled, paired=True,
                          vectorized=True, method="BCa", confidence_level=confidence,
                          n_resamples=n_resamples, rng=np.random.default_rng(seed))
    lo, hi = (float(v) for v in res.confidence_interval)
    method, name = "bootstrap-bca", "BCa bootstrap"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        # BCa's acceleration is undefined when the jackknife has no spread (2 profiles can
        # give that); the percentile interval of the same resamples is still defined.
        res = stats.bootstrap((k.astype(float), n.astype(float)), pooled, paired=True,
                              vectorized=True, method="percentile", confidence_level=confidence,
                              n_resamples=n_resamples, rng=np.random.default_rng(seed))
        lo, hi = (float(v) for v in res.confidence_interval)
        method, name = "bootstrap-percentile", "percentile bootstrap"
    return FractionInterval(K / N, max(0.0, lo), min(1.0, hi), confidence, method,
                            f"{level} {name} CI over {n_prof} profiles", **counts)


class EvalPairs(NamedTuple):
    """A seeded evaluation set: every initial condition paired with every profile.

    **Fields:** `x0s` (B, 3) [θ, s1, y1] and `profile_index` (B,) for `evaluate`, with
    B = n_profiles·n_ic ordered profile-major (pair b = p·n_ic + i), so outcomes reshape to
    (n_profiles, n_ic) for `fraction_interval`; `profiles` the stacked `ProfileBatch`;
    `ics` (n_ic, 3) the distinct initial conditions; `seed` the set's seed.
    """

    x0s: np.ndarray
    profile_index: np.ndarray
    profiles: ProfileBatch
    ics: np.ndarray
    seed: int


def eval_set(n_ic: int, n_profiles: int, seed: int, *, ranges: Mapping[str, Sequence[float]],
             t_final: float, c_min: float, c_max: float, rate_max: float,
             n_pieces: int = 6) -> EvalPairs:
    """Seeded initial conditions, uniform in a box, each paired with seeded random profiles.

    The initial conditions come from `numpy.random.default_rng(seed)`; the profiles are
    `random_profiles(n_profiles, seed·PROFILE_SEED_STRIDE, ...)`, so sets with different seeds
    share no profile (a stride of 2¹⁶ profiles) and profile ids are stable when `n_profiles`
    changes.

    **Arguments:**

    - `n_ic`, `n_profiles`: set sizes (≥ 1; n_profiles ≤ 2¹⁶); `seed`: integer ≥ 0.
    - `ranges`: "theta" [rad], "s1" [m], "y1" [m] → [low, high] of the box.
    - `t_final` [s], `c_min`, `c_max` [1/m], `rate_max` [1/(m·s)], `n_pieces`: as in
      `random_profile`.

    **Returns:** an `EvalPairs` of n_profiles·n_ic pairs.
    """
    for name, v, lo, hi in (("n_ic", n_ic, 1, None), ("n_profiles", n_profiles, 1,
                                                       PROFILE_SEED_STRIDE),
                            ("seed", seed, 0, None)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (
                hi is not None and v > hi):
            raise ValueError(f"eval_set {name}: expected an integer >= {lo}"
                             + (f" and <= {hi}" if hi else "") + f", found {v!r}")
    box = _check_ranges(ranges)
    if set(box) != {"theta", "s1", "y1"}:
        raise ValueError(f"eval_set ranges: expected exactly theta, s1 and y1, found "
                         f"{sorted(box)}")
    lo = np.array([box[a][0] for a in ("theta", "s1", "y1")])
    hi = np.array([box[a][1] for a in ("theta", "s1", "y1")])
    ics = lo + (hi - lo) * np.random.default_rng(int(seed)).uniform(size=(int(n_ic), 3))
    profiles = random_profiles(int(n_profiles), int(seed) * PROFILE_SEED_STRIDE, t_final,
                               c_min, c_max, rate_max, n_pieces=n_pieces)
    return EvalPairs(np.tile(ics, (n_profiles, 1)), np.repeat(np.arange(n_profiles), n_ic),
                     profiles, ics, int(seed))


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


def summary(converged, failed, confidence: float = 0.95, *, mask=None, seed: int = 0
            ) -> dict:
    """Converged fraction of the finished pairs with its interval, and the failure count.

    **Arguments:** `converged`, `failed`: (P, I) per (profile, initial condition), booleans or
    0/1 with NaN for pairs not computed; `mask`: optional (P, I) booleans, True where computed;
    `confidence`, `seed`: as in `fraction_interval`.

    **Returns:** a dict with `trials` (finished pairs), `converged`, `fraction`, `ci_low`,
    `ci_high`, `confidence`, `method`, `interval_text` (what the interval is, for printing),
    `unfinished`, `profiles`, `failed` (finished pairs marked failed) and `interval` (the
    `FractionInterval`).
    """
    ci = fraction_interval(converged, mask, confidence=confidence, seed=seed)
    done, _ = _finished_pairs(converged, mask)
    fail = np.asarray(failed)
    if fail.shape != done.shape:
        raise ValueError(f"failed: expected the shape of converged {done.shape}, found "
                         f"{fail.shape}")
    n_failed = int(np.sum(done & (np.nan_to_num(fail.astype(float), nan=0.0) == 1)))
    return {"trials": ci.finished, "converged": ci.converged, "fraction": ci.fraction,
            "ci_low": ci.low, "ci_high": ci.high, "confidence": ci.confidence,
            "method": ci.method, "interval_text": ci.text, "unfinished": ci.unfinished,
            "profiles": ci.profiles, "failed": n_failed, "interval": ci}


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
    median settling time [s] of the converged pairs (`map_figure`).

    **Arguments:**

    - `ic`: axis name → (I,) initial values (theta, s1, y1 at least).
    - `converged`, `settling_time`: (P, I) per (profile, initial condition), e.g. from the
      sweep file (`open_sweep`: `converged.where(finished)`); NaN marks pairs not computed.
    - `out_dir`: folder for `roc_theta_y1.png` and `roc_s1_y1.png`.
    - `at`: slice positions (default 0); `slab`: half-widths for scattered (Sobol) points;
      without it the nearest grid value is used.

    **Returns:** the two PNG paths.
    """
    at = {"theta": 0.0, "s1": 0.0, **(at or {})}
    maps = roc_maps(converged, settling_time, len(ic["theta"]))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for xa, fixed, name in (("theta", "s1", "roc_theta_y1.png"),
                            ("s1", "theta", "roc_s1_y1.png")):
        fig = map_figure(maps, ic, xa, "y1", {fixed: at[fixed]}, slab, title)
        path = out_dir / name
        fig.savefig(path, dpi=110)
        paths.append(path)
    return paths


class RocMaps(NamedTuple):
    """What the ROC maps show, per initial condition (I,): the converged fraction over the
    `n_prof` profiles, the median settling time [s] of the converged pairs (NaN: none) and
    whether no profile converged."""

    frac: np.ndarray
    median_settling: np.ndarray
    never: np.ndarray
    n_prof: int


def roc_maps(converged: np.ndarray, settling_time: np.ndarray, n_ic: int) -> RocMaps:
    """The values of `plot_maps`: `converged`, `settling_time` are (P, I) (or flat P·I),
    NaN for pairs not computed (an interrupted sweep), which are left out."""
    conv = np.asarray(converged, float).reshape(-1, n_ic)
    st = np.asarray(settling_time, float).reshape(conv.shape)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns stay NaN
        frac = np.nanmean(conv, axis=0)
        med = np.nanmedian(np.where(conv == 1, st, np.nan), axis=0)
    return RocMaps(frac, med, frac == 0, conv.shape[0])


def _category_ticks(bar, n_prof: int, most: int = 9) -> None:
    """Ticks of the converged-fraction colour bar at its categories only (k of `n_prof`
    profiles converged, k = 0 … n_prof), labelled "k/n_prof"; at most `most` labels, the
    ends always among them, the other categories marked by unlabelled minor ticks."""
    step = max(1, math.ceil(n_prof / (most - 1)))
    major = sorted({*range(0, n_prof + 1, step), n_prof})
    bar.set_ticks([k / n_prof for k in major], labels=[f"{k}/{n_prof}" for k in major])
    bar.ax.yaxis.set_ticks([k / n_prof for k in range(n_prof + 1) if k not in major],
                           minor=True)


def map_figure(maps: RocMaps, ic: Mapping[str, np.ndarray], xa: str, ya: str,
               fixed: Mapping[str, float], slab: Mapping[str, float] | None = None,
               title: str = ""):
    """One ROC slice as a `matplotlib.figure.Figure` of two panels: the converged fraction
    over profiles and the median settling time of the converged pairs, at each initial
    condition of the slice, `xa`_0 across and `ya`_0 up.

    **Arguments:** `maps`: `roc_maps` of the sweep; `ic`: axis name → (I,) initial values;
    `fixed`: axis name → position of the slice on each other axis shown (the nearest grid
    value, or with `slab` the points within `slab[axis]` of it); `title`: prefix of the title.
    """
    import matplotlib
    from matplotlib.figure import Figure

    slab = slab or {}
    n_prof = maps.n_prof
    # the fraction over P profiles takes P + 1 values: one colour each
    frac_cmap = matplotlib.colormaps["RdYlGn"].resampled(n_prof + 1)
    mask = np.ones(len(ic[xa]), bool)
    for a, pos in fixed.items():
        mask &= _slice_mask(np.asarray(ic[a]), pos, slab.get(a))
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    axes = fig.subplots(1, 2)
    xs, ys = np.asarray(ic[xa])[mask], np.asarray(ic[ya])[mask]
    for ax, val, label, cmap, lim in (
            (axes[0], maps.frac[mask], f"converged fraction over {n_prof} profiles", frac_cmap,
             (-0.5 / n_prof, 1 + 0.5 / n_prof)),
            (axes[1], maps.median_settling[mask], "median settling time of converged pairs [s]",
             "viridis", (None, None))):
        ax.set_facecolor("0.85")  # grey: no value (not computed, or never converged)
        sc = ax.scatter(xs, ys, c=val, cmap=cmap, vmin=lim[0], vmax=lim[1], s=36,
                        marker="s", edgecolors="none")
        bar = fig.colorbar(sc, ax=ax, label=label)
        if cmap is frac_cmap:
            _category_ticks(bar, n_prof)
        ax.set_xlabel(f"{xa}_0 [{UNITS[xa]}]")
        ax.set_ylabel(f"{ya}_0 [{UNITS[ya]}]")
    nv = maps.never[mask]
    if nv.any():  # shown, not dropped: the settling panel has no value for them
        axes[1].scatter(xs[nv], ys[nv], marker="x", c="k", s=20,
                        label=f"never converged ({int(nv.sum())})")
        axes[1].legend(fontsize=8, loc="upper right")
    where = ", ".join(
        f"{a}_0 = {np.asarray(ic[a])[mask][0]:+.3g}" if a not in slab and mask.any()
        else f"|{a}_0 − {pos:g}| ≤ {slab.get(a)}" for a, pos in fixed.items())
    fig.suptitle(f"{title} region of convergence{', ' if where else ''}{where} "
                 f"({int(mask.sum())} ICs × {n_prof} profiles)".strip())
    return fig


def _certificate_region(artifact: Mapping) -> tuple[str, bool]:
    """Where the artifact's certificate claims V̇ ≤ −α·V, in words, and whether that is global."""
    cert = artifact.get("certificate", {})
    region = cert.get("region")
    if isinstance(region, Mapping) and isinstance(region.get("box"), Mapping):
        b = region["box"]
        return (f"E(c) = {{xᵀQ(c)⁻¹x ≤ {region.get('gamma', 1):g}}} inside abs(θ) ≤ "
                f"{b.get('theta', float('nan')):g} rad, abs(s1) ≤ {b.get('s1', float('nan')):g} m, "
                f"abs(y1) ≤ {b.get('y1', float('nan')):g} m (a region, not global)", False)
    # the fixed-target LMIs constrain no state: the claim is for every x, θ ∈ (−π, π]
    return "every x (θ ∈ (−π, π], any s1, y1): global", True


def certificate_claim(artifact: Mapping, recheck: Mapping | None) -> tuple[str, str, str]:
    """What may be said of an artifact's certificate: (region, claim, margin text).

    Certified / not certified comes from `recheck` alone (see `report_section`); without a
    re-check the claim says "not re-checked", never "certified".
    """
    cert = artifact.get("certificate", {})
    where, is_global = _certificate_region(artifact)
    claimed = bool(cert.get("certified", False))
    if recheck is None:
        claim = ("NOT re-checked: the file claims certified, which is not trusted "
                 "(run `pwapv check`)" if claimed else "NOT certified (the file says so; "
                 "not re-checked)")
        margin = cert.get("margin", float("nan"))
        return where, claim, f"margin {float(margin):+.3e} as stored, not re-checked"
    mismatches = list(recheck.get("mismatches") or [])
    certified = bool(recheck.get("certified", False)) and not mismatches
    failed = [k for k, v in (recheck.get("checks") or {}).items()
              if isinstance(v, Mapping) and not v.get("ok", True)]
    if certified:
        claim = ("certified by the numpy re-check: V̇ ≤ −α·V on the dense ρ grid for "
                 "abs(ρ̇) ≤ ρ̄, " + ("globally" if is_global else "on the region stated"))
    else:
        claim = "NOT certified" + (f" (failed: {', '.join(failed)})" if failed else "")
        if mismatches:
            claim += f"; the file's claims do not hold: {', '.join(mismatches)}"
    return where, claim, f"margin {float(recheck.get('margin', float('nan'))):+.3e} (re-checked)"


def report_section(artifact: Mapping, lyapunov, roc: Mapping, *, level: str,
                   ic_box: Mapping[str, Sequence[float]], n_profiles: int,
                   definition: str, recheck: Mapping | None = None) -> str:
    """Markdown: the certificate as re-checked, the sampled Lyapunov check and the measured ROC.

    **Arguments:**

    - `artifact`: the controller artifact (its `certificate`, `parameters`, `rho`).
    - `lyapunov`: a `_lyapunov.LyapunovReport`.
    - `roc`: `summary(...)` of the measured pairs (its interval's text is printed).
    - `level`, `ic_box` (axis → [low, high]), `n_profiles`, `definition` (the convergence
      definition in words): what was measured.
    - `recheck`: the independent numpy re-check of this artifact (`synthesis.recheck`, or
      `pwapv check`'s), with `certified`, `margin`, `checks` and `mismatches` (the file's
      claims it contradicts). Certified / not certified is stated from it alone: the file's
      own `certificate.certified` is a claim, and without a re-check the section says
      "not re-checked", never "certified". pwapv_jax cannot run the re-check itself (it may
      not import `synthesis`); the application layer does.
    """
    params = artifact.get("parameters", {})
    rho = artifact.get("rho", {})
    where, claim, margin_text = certificate_claim(artifact, recheck)
    unfinished = (f"; {roc['unfinished']:,} pairs not computed, left out"
                  if roc.get("unfinished") else "")
    box = ", ".join(f"{a} ∈ [{lo:g}, {hi:g}] {UNITS[a]}" for a, (lo, hi) in ic_box.items())
    lines = [
        "## Certificate against measurement",
        "",
        "| | certificate (re-check) | sampled check | measured ROC |",
        "|---|---|---|---|",
        f"| result | {claim}; {margin_text} | V̇ ≤ −α·V violated at "
        f"{100 * lyapunov.fraction:.3g} % of {lyapunov.n_checks:,} checks; worst (V̇+αV)/V = "
        f"{lyapunov.worst_ratio:+.3e} 1/s (region {lyapunov.worst_region}, ρ = "
        f"{lyapunov.worst_rho:+.2f}) | {roc['converged']:,} of {roc['trials']:,} pairs "
        f"converged: {100 * roc['fraction']:.1f} % [{100 * roc['ci_low']:.1f}, "
        f"{100 * roc['ci_high']:.1f}] % ({roc['interval_text']}){unfinished}; "
        f"{roc['failed']} failed (NaN/inf) |",
        f"| region | {where} | θ ∈ (−π, π], abs(s1) ≤ {lyapunov.box[1]:g} m, "
        f"abs(y1) ≤ {lyapunov.box[2]:g} m | {box} |",
        f"| on what | formulation {params.get('formulation', '?')}, α = "
        f"{params.get('alpha', '?')} 1/s, ρ ∈ [{rho.get('min', '?')}, {rho.get('max', '?')}], "
        f"ρ̄ = {rho.get('rate_max', '?')} | true nonlinear kinematic loop (5.12), ρ̇ = ±ρ̄ | "
        f"{level} level, {n_profiles} profiles; converged = {definition} |",
        "",
        "### Sampled Lyapunov check",
        "",
        lyapunov.markdown(),
    ]
    return "\n".join(lines)

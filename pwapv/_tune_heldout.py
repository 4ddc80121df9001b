"""The held-out comparison of a `pwapv tune` study: the best trial against the thesis.

The best trial (refined by optax too when `refine.steps > 0`, `refine_best`), the thesis's
parameters and the base config's own are measured on K independent held-out sets, and each is
compared with the reference as a paired difference with its t-interval (`compare_heldout`,
`paired_difference`).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from scipy import stats

import pwapv_jax as pj
import synthesis
from pwapv_contract import (
    Artifact,
)

from ._tune_config import TuneConfig
from ._tune_objective import eval_pairs, Objective


def reference_params(n_regions: int) -> dict:
    """The thesis's hand-picked LMI parameters (chapter 6), read from the `thesis` preset.

    **Arguments:** `n_regions`: number of PWA regions M (the thesis uses one mu for all).

    **Returns:** `{"alpha": 1/s, "mu": M values, "eps": 6 values}`.
    """
    lmi = synthesis.preset("thesis").lmi
    return {"alpha": float(lmi.alpha), "mu": [float(lmi.mu[0])] * n_regions,
            "eps": [float(e) for e in lmi.eps]}


def heldout_pairs(cfg: TuneConfig, path) -> list[pj.EvalPairs]:
    """The K = `heldout.sets` independent held-out sets, seeds heldout.seed + k.

    `pwapv_jax.eval_set` gives sets of different seeds disjoint profile seeds and independent
    initial conditions, and the config check keeps the search set's seed out of this range.
    """
    return [eval_pairs(cfg, cfg.heldout, path, cfg.heldout.seed + k)
            for k in range(cfg.heldout_sets)]


def refine_best(objective: Objective, art: dict) -> tuple[dict, dict]:
    """Refine the gains of `art` by optax on the closed-loop surrogate, then re-certify.

    The refinement set is the first `refine.n_ic` initial conditions of the search set on
    its first profile, over `refine.t_final` seconds at the objective's level. The refined
    gains are re-checked with the numpy LMI re-check (`synthesis.recheck`), which decides
    `certified` exactly as for a synthesized artifact, and with the sampled Lyapunov check
    (`refine.lyapunov_samples` samples of (x, rho), each at rho_dot = +-rho_bar).

    **Returns:** `(refined artifact, record)` with the surrogate history.
    """
    cfg = objective.cfg
    loop = objective.loop(art, cfg.level)
    n = min(cfg.refine_n_ic, cfg.search.n_ic)
    save_every = max(1, int(round(cfg.dt_save / cfg.dt)))
    n_save = max(1, int(round(cfg.refine_t_final / (save_every * cfg.dt))))
    profiles = objective.pairs.profiles
    refined, history = pj.refine_gains(
        loop, profiles.t[:1], profiles.c[:1], objective.pairs.ics[:n], np.zeros(n, dtype=int),
        dt=cfg.dt, n_save=n_save, save_every=save_every, steps=cfg.refine_steps,
        learning_rate=cfg.refine_learning_rate)
    # A new artifact at each step; `art` itself never changes.
    base = art if isinstance(art, Artifact) else Artifact(art)
    unchecked = base.replace(
        decision={**base["decision"], **refined.controller.to_decision()},
        parameters={**base["parameters"], "refined": {
            "steps": cfg.refine_steps, "learning_rate": cfg.refine_learning_rate,
            "surrogate_history": history}})
    cert = synthesis.recheck(unchecked)
    # the solver never saw these gains
    new = unchecked.replace(certificate={**unchecked["certificate"], **cert,
                                         "solver_margin": None})
    # The measured side of the certificate: V_dot <= -alpha V sampled on the true loop.
    sampled = pj.check_artifact(new, n_samples=cfg.refine_lyapunov_samples)
    new = new.replace({"certificate.sampled_lyapunov": {
        "n_checks": sampled.n_checks, "violations": sampled.violations,
        "fraction": sampled.fraction, "worst_ratio": sampled.worst_ratio}})
    return new, {"surrogate_history": history, "certified": cert["certified"],
                 "margin": cert["margin"], "max_abs_K": new["certificate"].get("max_abs_K"),
                 "sampled_violation_fraction": sampled.fraction,
                 "sampled_worst_ratio": sampled.worst_ratio}


@dataclasses.dataclass(frozen=True)
class PairedDifference:
    """A candidate's converged fraction minus the reference's, per held-out set, and its mean.

    The K held-out sets are independent draws of the whole design (fresh profiles and initial
    conditions each), so the K per-set differences are i.i.d., and each, an average over
    n_ic x n_profiles pairs, is close to normal: the interval is Student's t-interval of their
    mean (`scipy.stats.ttest_1samp`), exact for normal differences. A bootstrap over K = 8 sets
    would under-cover. Pairing removes what the two share on a set (its profiles' difficulty).

    **Fields:** `per_set` (K,) differences; `mean`, `low`, `high`; `confidence`; `text`, the
    interval in words.
    """

    per_set: tuple[float, ...]
    mean: float
    low: float
    high: float
    confidence: float
    text: str

    @property
    def verdict(self) -> str:
        """"shown: better", "shown: worse", or "not shown" when the interval holds 0."""
        if self.low > 0:
            return "shown: better"
        if self.high < 0:
            return "shown: worse"
        return "not shown"


def paired_difference(candidate, reference, confidence: float = 0.95) -> PairedDifference:
    """`candidate − reference` per held-out set, with the t-interval of the mean difference.

    **Arguments:** `candidate`, `reference`: (K,) converged fractions on the same K sets
    (K >= 2); `confidence` in (0, 1).
    """
    d = np.asarray(candidate, float) - np.asarray(reference, float)
    if d.ndim != 1 or d.size < 2 or not np.all(np.isfinite(d)):
        raise ValueError(f"paired_difference: expected two equal-length lists of >= 2 finite "
                         f"fractions, found differences {d.tolist()}")
    if np.all(d == d[0]):
        lo = hi = float(d[0])  # no spread: the t-interval shrinks to the point
    else:
        ci = stats.ttest_1samp(d, 0.0).confidence_interval(confidence_level=confidence)
        lo, hi = float(ci.low), float(ci.high)
    return PairedDifference(tuple(float(x) for x in d), float(d.mean()), lo, hi, confidence,
                            f"{100 * confidence:g} % t-interval of the mean over {d.size} "
                            "held-out sets")


@dataclasses.dataclass(frozen=True)
class LevelResult:
    """One candidate at one level on every held-out set.

    **Fields:** `per_set` (K,) converged fractions; `pooled`, the fraction over all sets'
    pairs with its bootstrap interval over their K x n_profiles profiles; `failed`
    (non-finite) pairs; `peak_V` [V], the largest finite peak voltage (None below actuator).
    """

    per_set: tuple[float, ...]
    pooled: pj.FractionInterval
    failed: int
    peak_V: float | None


@dataclasses.dataclass(frozen=True)
class Candidate:
    """A parameter set of the held-out comparison and what it measured.

    **Fields:** `name`; `params` (alpha, mu, eps); `record` (certified, margin, max_abs_K,
    `failure` when it could not be measured, refinement details); `levels`: level →
    `LevelResult` (empty on failure); `artifact`: its controller, or None.
    """

    name: str
    params: dict
    record: dict
    levels: dict
    artifact: dict | None = dataclasses.field(default=None, repr=False)


@dataclasses.dataclass(frozen=True)
class HeldoutComparison:
    """The best trial, the reference and the others on K independent held-out sets.

    **Fields:** `seeds` of the K sets; `n_ic`, `n_profiles` per set; `levels` compared (the
    optimised one first, then the actuator level); `formulation`; `reference` (the name of the
    thesis parameters' candidate); `candidates`; `differences`: (candidate name, level) →
    `PairedDifference` against the reference; `refine`: the refinement record or None;
    `gain`: the backstepping gains in words.
    """

    seeds: tuple[int, ...]
    n_ic: int
    n_profiles: int
    levels: tuple[str, ...]
    formulation: str
    reference: str
    candidates: tuple[Candidate, ...]
    differences: dict
    refine: dict | None = None
    gain: str = "1 1/s"


REFERENCE = "thesis parameters"
BASE_VT = "base virtual-target design"  # the reference of a virtual-target study


def candidate_params(study, objective: Objective) -> list[tuple[str, dict]]:
    """(name, params) of the best trial, the thesis's parameters and, when they differ, the
    base config's own."""
    base = objective.base.lmi
    if objective.vt_keys:
        # A virtual-target base: the thesis's (alpha, mu, eps) mean nothing to its LMIs, so
        # the reference is the base's own design.
        b = objective.base
        own = {"alpha": float(base.alpha), "mu": None, "eps": None,
               "vt": {k: float(getattr(b.target, k, getattr(b.region, k, None)))
                      for k in objective.vt_keys}}
        return [("best trial", study.best_trial.user_attrs["params_full"]), (BASE_VT, own)]
    thesis = reference_params(objective.M)
    out = [("best trial", study.best_trial.user_attrs["params_full"]), (REFERENCE, thesis)]
    own = {"alpha": float(base.alpha), "mu": [float(m) for m in base.mu],
           "eps": [float(e) for e in base.eps]}
    if own != thesis:
        out.append(("base config parameters", own))
    return out


def _joined(sets: list[pj.EvalPairs]) -> pj.EvalPairs:
    """The K held-out sets as one batch (profiles renumbered set after set), so each
    candidate and level is one `evaluate` call in full chunks rather than K small ones."""
    offsets = np.cumsum([0] + [s.profiles.size for s in sets[:-1]])
    profiles = pj.ProfileBatch(jnp.concatenate([s.profiles.t for s in sets]),
                               jnp.concatenate([s.profiles.c for s in sets]))
    return pj.EvalPairs(np.concatenate([s.x0s for s in sets]),
                        np.concatenate([s.profile_index + o for s, o in zip(sets, offsets,
                                                                           strict=True)]),
                        profiles, np.concatenate([s.ics for s in sets]), sets[0].seed)


def _measure_candidate(objective: Objective, name: str, params: dict, art: dict | None,
                       record: dict, joined: pj.EvalPairs, n_sets: int,
                       levels: tuple[str, ...]) -> Candidate:
    if art is None:
        return Candidate(name, params, record, {}, None)
    results = {}
    for level in levels:
        r = objective.evaluate(art, joined, level)
        if "failure" in r:
            return Candidate(name, params, {**record, "failure": r["failure"]}, {}, art)
        conv = r["outcomes"]  # (K * n_profiles, n_ic), set after set
        per_set = conv.reshape(n_sets, -1).mean(axis=1)
        results[level] = LevelResult(tuple(float(f) for f in per_set),
                                     pj.fraction_interval(conv), r["failed"], r["peak_V"])
    return Candidate(name, params, record, results, art)


def heldout_stages(cfg: TuneConfig, candidates: list) -> int:
    """The number of `compare_heldout`'s stages: one per candidate, one for the refinement."""
    return len(candidates) + (cfg.refine_steps > 0)


def compare_heldout(objective: Objective, candidates: list[tuple[str, dict]],
                    stage=lambda name: None) -> HeldoutComparison:
    """Synthesize each candidate and measure it on the K held-out sets at both levels.

    The first candidate is the best trial (refined by optax too when `refine.steps > 0`);
    the one named `REFERENCE` is what every other is compared with, set by set. `stage` is
    called with the name of each step as it starts: one per candidate, and the refinement
    (`heldout_stages` counts them).
    """
    cfg = objective.cfg
    sets = heldout_pairs(cfg, objective.base.path)
    joined = _joined(sets)
    levels = (cfg.level,) if cfg.level == "actuator" else (cfg.level, "actuator")
    measured = []
    for k, (name, params) in enumerate(candidates):
        # the first evaluation at each level compiles (minutes on a small machine)
        stage(f"held-out sets, '{name}': synthesis, then {' and '.join(levels)}"
              + (" (compiling first)" if k == 0 else ""))
        art, rec = objective.synthesize(params)
        measured.append(_measure_candidate(objective, name, params, art, rec, joined,
                                           len(sets), levels))
    refine = None
    if cfg.refine_steps > 0 and measured[0].artifact is not None:
        stage("refining the best trial (optax), then its held-out sets")
        refined, refine = refine_best(objective, measured[0].artifact)
        measured.append(_measure_candidate(objective, "best trial, refined (optax)",
                                           measured[0].params, refined, dict(refine), joined,
                                           len(sets), levels))
    ref = next(c for c in measured if c.name in (REFERENCE, BASE_VT))
    diffs = {(c.name, level): paired_difference(c.levels[level].per_set,
                                                ref.levels[level].per_set)
             for c in measured if c is not ref and c.levels and ref.levels for level in levels}
    return HeldoutComparison(tuple(p.seed for p in sets), cfg.heldout.n_ic,
                             cfg.heldout.n_profiles, levels, objective.base.lmi.formulation,
                             ref.name, tuple(measured), diffs, refine,
                             "alpha/2" if cfg.backstepping_gain == "alpha/2"
                             else f"{cfg.backstepping_gain:g} 1/s")

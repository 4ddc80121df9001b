"""`pwapv tune`: search the LMI hyperparameters (alpha, mu_i, eps_j) against the measured ROC.

Each trial re-solves Problem 5.1 through cvxpy Parameters (`synthesis.Synthesizer.run`) and
measures the closed loop on a fixed, seeded batch of initial conditions and profiles
(`pwapv_jax.eval_set`, `pwapv_jax.evaluate`). Parallel workers are separate processes
(spawned, never forked: a fork after a Clarabel solve hangs) sharing one Optuna journal file,
which is also what an interrupted study resumes from. After the search, the best trial and the
thesis's parameters are compared on K independent held-out sets as a paired difference
(`compare_heldout`), rendered separately (`render_report`). The CLI imports this module only
when `pwapv tune` runs, so its module-level imports of both halves and Optuna cost
`pwapv --help` nothing.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import multiprocessing
import os
import sys
import time
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
import optuna
from matplotlib.ticker import MaxNLocator
from scipy import stats

import pwapv_jax as pj
import synthesis
from pwapv_contract import (
    above,
    Artifact,
    at_least,
    at_most,
    check_memory,
    check_steps,
    ConfigInputError,
    declare,
    finite_number,
    InputError,
    Key,
    LEVELS,
    one_of,
    read_config,
    Rule,
    save_artifact,
    Schema,
    state_bound,
    state_bound_text,
    thesis,
    with_defaults,
)
from pwapv_contract._lock import atomic_output, hold_output, write_atomic
from pwapv_jax._sweep import BYTES_PER_CALL_TRAJECTORY, BYTES_PER_PAIR

from ._console import optuna_log_level, Progress, QUIET, verbosity_of
from ._errors import CommandFailure, EXIT_FAILURE
from ._outputs import check_study_folder


STUDY_NAME = "pwapv-tune"
FAILURE_SCORE = -1.0  # below any real score (a converged fraction minus penalties >= -1 - ...)
MIN_IMPORTANCE_TRIALS = 20
MIN_HELDOUT_SETS = 8  # a paired t-interval over fewer sets is too wide to decide anything
F32_CHECK_PAIRS = 256  # pairs of a float32 search compared against float64 (`check_float32`)


class TuneConfigError(ConfigInputError):
    """A tuning configuration value that is not allowed."""


@dataclasses.dataclass(frozen=True)
class EvalSet:
    """A seeded set of (initial condition, profile) pairs: n_ic x n_profiles trajectories."""

    n_ic: int = 64
    n_profiles: int = 16
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A validated `pwapv tune` configuration (see `pwapv/examples/tune.toml`)."""

    base_preset: str | None = "thesis-robust"
    base_config: str | None = None
    formulation: str | None = None
    alpha: tuple[float, float] = (0.0, 0.05)
    mu_abs: tuple[float, float] = (0.3, 300.0)
    mu_mode: str = "shared"
    eps: tuple[tuple[float, float], ...] = ((1e3, 1e8), (1.0, 1e3), (1.0, 1e3), (1.0, 1e4),
                                            (1.0, 1e3), (1e-2, 10.0))
    tune_eps: bool | None = None
    # The virtual-target search space (base target.mode "soeanto" or "lmi"): [low, high] of
    # each key searched, None = kept at the base's value (see VT_SEARCH).
    k1: tuple[float, float] | None = None
    v_max: tuple[float, float] | None = None
    relax: tuple[float, float] | None = None
    slab_multiplier: tuple[float, float] | None = None
    ellipsoid_multiplier: tuple[float, float] | None = None
    searched: tuple[str, ...] = ()  # the [search] keys the file names
    level: str = "kinematic"
    t_final: float = 200.0
    dt: float = 0.05
    dt_save: float = 1.0
    theta_tol: float = pj.SETTLE_THETA
    pos_tol: float = pj.SETTLE_POS
    window: float = pj.SETTLE_WINDOW
    include_s1: bool = pj.INCLUDE_S1
    backstepping_gain: float | str = 1.0
    theta_range: tuple[float, float] = (-math.pi, math.pi)
    s1_range: tuple[float, float] = (-1.0, 1.0)
    y1_range: tuple[float, float] = (-1.0, 1.0)
    chunk_size: int = 1024
    # The search's evaluation precision; the held-out verdict always runs in float64.
    dtype: str = "float64"
    # The fixed-step method of every evaluation (search and held-out): "rk4" or "dopri8".
    integrator: str = "rk4"
    search: EvalSet = EvalSet()
    heldout: EvalSet = EvalSet(seed=1)
    heldout_sets: int = 8
    v_limit: float = thesis.V_CLAIM
    w_voltage: float = 0.0
    w_gain: float = 0.0
    w_margin: float = 0.0
    sampler_seed: int = 0
    refine_steps: int = 0
    refine_learning_rate: float = 1e-2
    refine_n_ic: int = 16
    refine_t_final: float = 60.0
    refine_lyapunov_samples: int = 1_000_000


def _is_interval(v) -> bool:
    return isinstance(v, (list, tuple)) and len(v) == 2 and all(finite_number(x) for x in v)


_INTERVAL = (Rule(_is_interval, "must be a list [low, high] of two finite numbers"),
             Rule(lambda v: v[0] < v[1], "needs low < high"))
_LOG_INTERVAL = (*_INTERVAL, Rule(lambda v: v[0] > 0, "needs low > 0 (searched on a log "
                                                      "scale)"))


def _range(axis: str) -> Key:
    return declare("list", *_INTERVAL, Rule(lambda v: max(abs(v[0]), abs(v[1])) <=
                                            state_bound(axis),
                                            f"must lie within {state_bound_text(axis)}"),
                   field=f"{axis}_range", unit=state_bound_text(axis).split()[-1])


def _count(low: int, field: str, *more: Rule, text: str = "") -> Key:
    return declare("integer", at_least(low, text or f"must be an integer >= {low}"), *more,
                   field=field)


# The virtual-target search keys (synthesis.VT_TUNABLE holds which mode uses which); those in
# VT_LOG are positive scales, searched on a log scale. The fixed-target keys of [search].
VT_SEARCH = ("k1", "v_max", "relax", "slab_multiplier", "ellipsoid_multiplier")
VT_LOG = ("k1", "v_max", "slab_multiplier")
FIXED_SEARCH = ("mu_abs", "mu_mode", "eps", "tune_eps")

_POSITIVE = above(0, "must be a number > 0")
_NONNEGATIVE = at_least(0, "must be a number >= 0")
_PROFILES_PER_SET = at_most(pj.PROFILE_SEED_STRIDE, f"must be <= {pj.PROFILE_SEED_STRIDE} "
                                                    "(profiles per set)")
# Upper bounds of the tuning counts: beyond them one study runs for days.
TUNE_CAPS = {"heldout.sets": 1000, "refine.steps": 10_000,
             "refine.lyapunov_samples": 100_000_000}

# Each key's `field` is its TuneConfig attribute ("search.n_ic": `TuneConfig.search.n_ic`),
# whose default is the key's.
SCHEMA = Schema("tune config", {section: with_defaults(keys, TuneConfig()) for section, keys in {
    "base": {
        "preset": declare("string", one_of(synthesis.PRESETS), field="base_preset"),
        "config": declare("string", field="base_config",
                          doc="the path of a synthesis TOML file"),
        "formulation": declare("string", one_of(synthesis.FORMULATIONS))},
    "search": {
        "alpha": declare("list", *_INTERVAL, Rule(lambda v: v[0] >= 0, "needs low >= 0 "
                                                                       "(alpha >= 0)"),
                         unit="1/s"),
        "mu_abs": declare("list", *_LOG_INTERVAL),
        "mu_mode": declare("string", one_of(("shared", "per-region"))),
        "eps": Key("list", (Rule(lambda v: len(v) == 6, "must be a list of 6 intervals "
                                                        "[low, high]"),), each=_LOG_INTERVAL),
        "tune_eps": declare("bool"),
        # the virtual-target search space (a base target.mode "soeanto" or "lmi"; VT_SEARCH)
        **{k: declare("list", *(_LOG_INTERVAL if k in VT_LOG else _INTERVAL),
                      Rule(lambda v: v[0] >= 0, "needs low >= 0"))
           for k in VT_SEARCH if k != "relax"},
        "relax": declare("list", *_INTERVAL, Rule(lambda v: v[0] > 0 and v[1] <= 1,
                                                  "must lie in (0, 1]")),
        "sampler_seed": _count(0, "sampler_seed")},
    "objective": {
        "level": declare("string", one_of(LEVELS)),
        **{k: declare("number", _POSITIVE, unit=u) for k, u in (
            ("t_final", "s"), ("dt", "s"), ("dt_save", "s"), ("theta_tol", "rad"),
            ("pos_tol", "m"))},
        "window": declare("number", _NONNEGATIVE, unit="s"),
        "include_s1": declare("bool"),
        "backstepping_gain": declare(("number", "string"), Rule(
            lambda g: g == "alpha/2" or (finite_number(g) and g > 0),
            'must be a number > 0 [1/s] or "alpha/2"')),
        **{f"{axis}_range": _range(axis) for axis in ("theta", "s1", "y1")},
        "chunk_size": _count(1, "chunk_size"),
        "dtype": declare("string", one_of(pj.DTYPES)),
        "integrator": declare("string", one_of(pj.EXPLICIT_METHODS)),
        "n_ic": _count(1, "search.n_ic"),
        "n_profiles": _count(1, "search.n_profiles", _PROFILES_PER_SET),
        "seed": _count(0, "search.seed"),
        "v_limit": declare("number", _POSITIVE, unit="V"),
        **{k: declare("number", _NONNEGATIVE) for k in ("w_voltage", "w_gain", "w_margin")}},
    "heldout": {
        "n_ic": _count(1, "heldout.n_ic"),
        "n_profiles": _count(1, "heldout.n_profiles", _PROFILES_PER_SET),
        "seed": _count(0, "heldout.seed"),
        "sets": _count(MIN_HELDOUT_SETS, "heldout_sets", at_most(TUNE_CAPS["heldout.sets"]),
                       text=f"must be an integer >= {MIN_HELDOUT_SETS} (independent held-out "
                            "sets of the paired comparison)")},
    "refine": {
        "steps": _count(0, "refine_steps", at_most(TUNE_CAPS["refine.steps"])),
        "learning_rate": declare("number", _POSITIVE, field="refine_learning_rate"),
        "n_ic": _count(1, "refine_n_ic"),
        "t_final": declare("number", _POSITIVE, field="refine_t_final", unit="s"),
        "lyapunov_samples": _count(1, "refine_lyapunov_samples",
                                   at_most(TUNE_CAPS["refine.lyapunov_samples"]))},
}.items()}, TuneConfigError)
_fail = SCHEMA.fail


def tune_config_from_dict(data: dict) -> TuneConfig:
    """Validate parsed TOML into a `TuneConfig`; errors name the key, value and rule."""
    kw: dict[str, Any] = {}
    sets: dict[str, dict[str, Any]] = {"search": {}, "heldout": {}}
    for section, table in SCHEMA.given(data).items():
        for name, value in SCHEMA.check_section(section, table).items():
            target = SCHEMA.sections[section][name].field or name
            if isinstance(value, list):  # intervals as tuples of floats
                value = tuple(tuple(map(float, v)) if name == "eps" else float(v)
                              for v in value)
            if "." in target:
                s, k = target.split(".")
                sets[s][k] = value
            else:
                kw[target] = value
    for s, values in sets.items():
        kw[s] = dataclasses.replace(getattr(TuneConfig, s), **values)
    if isinstance(data.get("search"), dict):
        kw["searched"] = tuple(data["search"])
    if "base_config" in kw and "base_preset" not in kw:
        kw["base_preset"] = None
    cfg = TuneConfig(**kw)
    _validate(cfg)
    return cfg


def _validate(cfg: TuneConfig) -> None:
    """The checks across keys (each key's own are `SCHEMA`'s)."""
    if (cfg.base_preset is None) == (cfg.base_config is None):
        _fail("base.preset", cfg.base_preset, "give exactly one of base.preset and base.config")
    seeds = range(cfg.heldout.seed, cfg.heldout.seed + cfg.heldout_sets)
    if cfg.search.seed in seeds:
        _fail("heldout.seed", cfg.heldout.seed,
              f"the held-out sets use seeds {seeds.start}..{seeds.stop - 1} (heldout.seed + k "
              f"for k < heldout.sets), which must not include objective.seed = "
              f"{cfg.search.seed}, the search set")
    _validate_sizes(cfg)
    if cfg.base_config is not None:  # the base synthesis config is valid, before any worker
        try:
            synthesis.load_config(cfg.base_config)
        except synthesis.ConfigError as err:
            raise TuneConfigError(f"tune config key 'base.config': {err}") from None
    _validate_mode(cfg)


def _validate_mode(cfg: TuneConfig) -> None:
    """The search keys, the refinement and the convergence test fit the base's target mode."""
    mode = base_synthesis_config(cfg).target.mode
    used = synthesis.vt_keys(mode)
    for key in cfg.searched:
        if (key in FIXED_SEARCH and mode != "fixed") or (key in VT_SEARCH and key not in used):
            v = getattr(cfg, key)
            _fail(f"search.{key}", list(v) if isinstance(v, tuple) else v,
                  f"is not used by the base's target.mode "
                  f"= '{mode}' (its search keys: {', '.join(('alpha',) + used)})")
    if mode != "fixed" and cfg.refine_steps > 0:
        # refine_best (gains, re-check, sampled check of a refined artifact) has not been
        # tested on the designed target's artifacts: refused rather than trusted.
        _fail("refine.steps", cfg.refine_steps, f"must be 0 with the base's target.mode = "
              f"'{mode}' (the optax refinement is checked for the fixed target only)")
    if mode != "fixed" and not cfg.include_s1:
        _fail("objective.include_s1", cfg.include_s1, f"must be true with the base's "
              f"target.mode = '{mode}' (the designed target regulates s1)")


def eval_settings(cfg: TuneConfig) -> pj.EvalSettings:
    """The `EvalSettings` of every evaluation of the study (search and held-out sets).

    **Raises:** `ValueError` for a time grid `EvalSettings.make` refuses."""
    return pj.EvalSettings.make(cfg.t_final, cfg.dt, cfg.dt_save, cfg.theta_tol, cfg.pos_tol,
                                cfg.window, cfg.include_s1, method=cfg.integrator)


def _validate_sizes(cfg: TuneConfig) -> None:
    """The time grid, the step count per trajectory and the memory of one evaluation, checked
    before any worker starts (a worker's own error would only fail its trials)."""
    try:
        eval_settings(cfg)
    except ValueError as err:
        _fail("objective.dt", cfg.dt, f"must give a valid time grid with objective.dt_save = "
              f"{cfg.dt_save!r} and objective.t_final = {cfg.t_final!r} ({err})")
    try:
        check_steps(cfg.t_final / cfg.dt, f"tune config: objective.t_final = {cfg.t_final:g} s "
                    f"/ objective.dt = {cfg.dt:g} s", hint="raise dt or lower t_final")
        check_steps(cfg.refine_t_final / cfg.dt, f"tune config: refine.t_final = "
                    f"{cfg.refine_t_final:g} s / objective.dt = {cfg.dt:g} s",
                    hint="lower refine.t_final")
        for key, which in (("objective", cfg.search), ("heldout", cfg.heldout)):
            pairs = which.n_ic * which.n_profiles
            check_memory(BYTES_PER_PAIR * pairs, f"tune config: {key}.n_ic = {which.n_ic} x "
                         f"{key}.n_profiles = {which.n_profiles} = {pairs:.3g} pairs",
                         hint="fewer pairs")
        check_memory(BYTES_PER_CALL_TRAJECTORY * cfg.chunk_size,
                     f"tune config key 'objective.chunk_size' = {cfg.chunk_size}",
                     hint="lower objective.chunk_size")
    except InputError as err:
        raise TuneConfigError(str(err)) from None


def load_tune_config(path: str | Path) -> TuneConfig:
    """Read and validate a tuning TOML file."""
    return read_config(path, "tune config", tune_config_from_dict, TuneConfigError)


def base_synthesis_config(cfg: TuneConfig) -> synthesis.Config:
    """The synthesis configuration the study starts from (its values are the baseline)."""
    base = (synthesis.preset(cfg.base_preset) if cfg.base_preset is not None
            else synthesis.load_config(cfg.base_config))
    if cfg.formulation is not None:
        base = base.replace(formulation=cfg.formulation)
    return base


def reference_params(n_regions: int) -> dict:
    """The thesis's hand-picked LMI parameters (chapter 6), read from the `thesis` preset.

    **Arguments:** `n_regions`: number of PWA regions M (the thesis uses one mu for all).

    **Returns:** `{"alpha": 1/s, "mu": M values, "eps": 6 values}`.
    """
    lmi = synthesis.preset("thesis").lmi
    return {"alpha": float(lmi.alpha), "mu": [float(lmi.mu[0])] * n_regions,
            "eps": [float(e) for e in lmi.eps]}


def eval_pairs(cfg: TuneConfig, which: EvalSet, path, seed: int | None = None
               ) -> pj.EvalPairs:
    """The seeded evaluation set `which` (or its size with another `seed`) in the study's box.

    **Arguments:** `path`: the base's `synthesis` path limits (curvature range [1/m] and rate
    [1/(m s)]) that the random profiles respect.
    """
    return pj.eval_set(which.n_ic, which.n_profiles, which.seed if seed is None else seed,
                       ranges={"theta": cfg.theta_range, "s1": cfg.s1_range,
                               "y1": cfg.y1_range},
                       t_final=cfg.t_final, c_min=path.curvature_min, c_max=path.curvature_max,
                       rate_max=path.curvature_rate_max)


def heldout_pairs(cfg: TuneConfig, path) -> list[pj.EvalPairs]:
    """The K = `heldout.sets` independent held-out sets, seeds heldout.seed + k.

    `pwapv_jax.eval_set` gives sets of different seeds disjoint profile seeds and independent
    initial conditions, and the config check keeps the search set's seed out of this range.
    """
    return [eval_pairs(cfg, cfg.heldout, path, cfg.heldout.seed + k)
            for k in range(cfg.heldout_sets)]


class Objective:
    """The study's objective: re-solve the SDP, then measure the closed loop.

    Built once per worker process (the SDP and the JAX executable are compiled there).
    Calling it with an Optuna trial returns the score; every measured number and the
    failure reason, if any, are stored as the trial's user attributes.
    """

    def __init__(self, cfg: TuneConfig):
        self.cfg = cfg
        self.base = base_synthesis_config(cfg)
        self.synth = synthesis.Synthesizer(self.base)
        self.M = self.synth.model.M
        self.vt_keys = synthesis.vt_keys(self.base.target.mode)  # () for the fixed target
        self.tune_eps = (cfg.tune_eps if cfg.tune_eps is not None
                         else self.base.lmi.formulation != "robust")
        self.pairs = eval_pairs(cfg, cfg.search, self.base.path)
        self.settings = eval_settings(cfg)
        self.f32_check: dict | None = None  # set by the first float32 trial (`measure`)

    def suggest(self, trial) -> dict:
        """Draw (alpha, mu, eps) from the configured search space."""
        cfg = self.cfg
        alpha = trial.suggest_float("alpha", *cfg.alpha)
        if self.vt_keys:
            # A virtual-target base: mu and eps are not in its LMIs (synthesis._vt).
            vt = {k: trial.suggest_float(k, *getattr(cfg, k), log=k in VT_LOG)
                  for k in self.vt_keys if getattr(cfg, k) is not None}
            return {"alpha": alpha, "vt": vt, "mu": None, "eps": None}
        if cfg.mu_mode == "shared":
            mu = [-trial.suggest_float("mu_abs", *cfg.mu_abs, log=True)] * self.M
        else:
            mu = [-trial.suggest_float(f"mu_abs_{i}", *cfg.mu_abs, log=True)
                  for i in range(self.M)]
        if self.tune_eps:
            eps = [trial.suggest_float(f"eps_{j + 1}", *cfg.eps[j], log=True) for j in range(6)]
        else:
            eps = list(self.base.lmi.eps)
        return {"alpha": alpha, "mu": mu, "eps": eps}

    def synthesize(self, params: dict) -> tuple[dict | None, dict]:
        """Re-solve Problem 5.1 with `params` (never raises).

        **Returns:** `(validated artifact or None, record)`; the record holds the solver
        status, certificate flag, margin, max |K|, cond Q and the SDP time [s], and
        `failure` when there is no usable artifact.
        """
        t0 = time.perf_counter()
        art = self.synth.run(alpha=params["alpha"], mu=params.get("mu"),
                             eps=params.get("eps"), vt=params.get("vt"))
        c = art["certificate"]
        rec = {"status": c.get("status"), "solved": bool(c.get("solved")),
               "certified": bool(c.get("certified")), "margin": c.get("margin"),
               "max_abs_K": c.get("max_abs_K"), "cond_Q": c.get("cond_Q"),
               "sdp_time_s": time.perf_counter() - t0}
        if self.vt_keys:
            # The values the artifact itself records, so a study shows what was designed.
            par, tgt = art["parameters"], art["target"]
            rec["artifact_values"] = {
                "target_mode": tgt["mode"], "formulation": par["formulation"],
                "alpha": float(par["alpha"]), "k1": tgt.get("k1"), "v_max": tgt.get("v_max"),
                "relax": float(par["relax"]), "ellipsoid_multiplier": float(par["lam"]),
                "slab_multiplier": float(np.max(np.asarray(par["tau"], float)))}
        if not rec["solved"]:
            rec["failure"] = f"SDP not solved: {c.get('status')}"
            return None, rec
        try:
            return Artifact(art), rec
        except ValueError as err:
            rec["failure"] = f"invalid artifact: {err}"
            return None, rec

    def evaluate(self, art: dict, pairs: pj.EvalPairs | None = None, level: str | None = None,
                 dtype: str = "float64") -> dict:
        """Measure one artifact's closed loop on a set (default: the search set and level),
        in `dtype` ("float64", or "float32": `objective.dtype` of the search).

        **Returns:** the converged fraction with its interval over profiles (`fraction`,
        `ci_low`, `ci_high`, `ci_text`), `converged` and `n` pairs, `failed`, `peak_V` [V],
        `over_v_limit` (fraction of pairs above `v_limit`), `eval_time_s` and `outcomes` (the
        (P, I) converged booleans); or `failure` when the evaluation raised.
        """
        pairs = self.pairs if pairs is None else pairs
        try:
            loop = self.loop(art, level or self.cfg.level)
            t1 = time.perf_counter()
            m = pj.evaluate(loop, pairs.profiles, pairs.x0s, pairs.profile_index,
                            self.settings, chunk_size=self.cfg.chunk_size, dtype=dtype)
            elapsed = time.perf_counter() - t1
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as err:
            return {"failure": f"evaluation failed: {type(err).__name__}: {err}"}
        conv = np.asarray(m["converged"], bool).reshape(pairs.profiles.size, -1)
        ci = pj.fraction_interval(conv)
        peak_v = np.asarray(m["peak_V"], float)
        return {"eval_time_s": elapsed, "converged": ci.converged, "n": ci.finished,
                "fraction": ci.fraction, "ci_low": ci.low, "ci_high": ci.high,
                "ci_text": ci.text, "failed": int(np.sum(m["failed"])),
                "peak_V": float(np.nanmax(peak_v)) if np.any(np.isfinite(peak_v)) else None,
                "over_v_limit": float(np.mean(np.nan_to_num(peak_v, nan=0.0)
                                              > self.cfg.v_limit)),
                "outcomes": conv}

    def loop(self, art: dict, level: str) -> pj.ClosedLoop:
        """The closed loop of `art` at `level`, with the configured backstepping gains (used
        by the dynamic and actuator levels)."""
        g = self.cfg.backstepping_gain
        gain = None if g == "alpha/2" else float(g)  # None: ClosedLoop's alpha/2 default
        return pj.ClosedLoop.from_artifact(art, level, k_vel=gain, k_torque=gain)

    def measure(self, params: dict) -> dict:
        """Synthesize with `params` and evaluate on the search set in `objective.dtype`: the
        trial's record. With float32, the worker's first evaluated trial also records
        `f32_check` (`check_float32`)."""
        art, rec = self.synthesize(params)
        if art is not None:
            rec.update(self.evaluate(art, dtype=self.cfg.dtype))
            rec.pop("outcomes", None)
            if (self.cfg.dtype == "float32" and self.f32_check is None
                    and "failure" not in rec):
                self.f32_check = rec["f32_check"] = self.check_float32(art)
        return rec

    def check_float32(self, art) -> dict:
        """`validate_dtype` on the first `F32_CHECK_PAIRS` pairs of the search set, at the
        search's level: the float32 metrics against float64 (converged agreement, largest
        final-state and settling differences)."""
        n = min(F32_CHECK_PAIRS, len(self.pairs.x0s))
        out = pj.validate_dtype(self.loop(art, self.cfg.level), self.pairs.profiles,
                                self.pairs.x0s, self.pairs.profile_index, self.settings,
                                subset=n, chunk_size=n)
        return {k: float(v) for k, v in out.items()}

    def score(self, rec: dict) -> float:
        """Converged fraction minus the configured penalties (FAILURE_SCORE on failure)."""
        if "failure" in rec:
            return FAILURE_SCORE
        cfg = self.cfg
        margin = rec["margin"] if rec["margin"] is not None and math.isfinite(rec["margin"]) else 0
        return float(rec["fraction"] - cfg.w_voltage * rec["over_v_limit"]
                     - cfg.w_gain * math.log10(1.0 + rec["max_abs_K"])
                     - cfg.w_margin * max(0.0, margin))

    def __call__(self, trial) -> float:
        params = self.suggest(trial)
        rec = self.measure(params)
        trial.set_user_attr("params_full", params)
        for key, value in rec.items():
            trial.set_user_attr(key, value)
        return self.score(rec)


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


class _FlockLock:
    """The journal's write lock as an `fcntl.flock` (Optuna's default is a symlink that a
    SIGKILLed writer leaves behind, blocking the next run for its 30 s grace period; the
    kernel drops a flock with its holder). Without fcntl, Optuna's open-file lock.

    It has the two methods `JournalFileBackend` calls on its `lock_obj` (Optuna's base class
    for them is private)."""

    def __init__(self, path: Path):
        self.path = str(path)
        self.fd: int | None = None

    def acquire(self) -> bool:
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(fd, fcntl.LOCK_EX)
        self.fd = fd
        return True

    def release(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            os.close(fd)  # closing drops the flock


def _storage(folder: Path):
    journal = folder / "journal.log"
    try:
        import fcntl  # noqa: F401

        lock = _FlockLock(folder / "journal.log.flock")
    except ImportError:  # pragma: no cover - not POSIX
        lock = optuna.storages.journal.JournalFileOpenLock(str(journal))
    backend = optuna.storages.journal.JournalFileBackend(str(journal), lock_obj=lock)
    return optuna.storages.JournalStorage(backend)


_STATE = optuna.trial.TrialState


def _finished(study) -> int:
    """The trials that count toward `--trials`: COMPLETE ones (a trial whose SDP or
    evaluation failed is COMPLETE with FAILURE_SCORE; an interrupted or crashed one is FAIL
    and does not count)."""
    return sum(t.state == _STATE.COMPLETE for t in study.get_trials(deepcopy=False))


def _failed_since(study, first: int) -> int:
    return sum(t.state == _STATE.FAIL and t.number >= first
               for t in study.get_trials(deepcopy=False))


def worker_seed(sampler_seed: int, worker: int, n_existing: int) -> int:
    """The sampler seed of worker `worker` in a run that finds `n_existing` trials.

    A resumed study gets seeds no earlier run used (a seeded TPE sampler draws the same
    startup parameters from the same seed, so reusing it repeats earlier trials), and a
    rerun of the same study from the same state gets the same seeds.
    """
    return int(np.random.SeedSequence([sampler_seed, worker, n_existing]).generate_state(1)[0])


def _stop_with_parent(parent_pid: int) -> None:
    """Make this worker process end when its parent does, even by SIGKILL.

    On Linux the kernel sends SIGKILL at the parent's death (prctl PR_SET_PDEATHSIG); a
    daemon thread polling `os.getppid()` once a second covers other systems (and a parent
    that died before the prctl: the worker is then re-parented at once).
    """
    import ctypes
    import signal
    import sys
    import threading

    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
            pass

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(EXIT_ORPHANED)
            time.sleep(1.0)

    if os.getppid() != parent_pid:
        os._exit(EXIT_ORPHANED)
    threading.Thread(target=watch, name="pwapv-tune-parent-watch", daemon=True).start()


EXIT_ORPHANED = 75  # a worker that found its parent gone (never seen by a living parent)


def _reserve(study, folder: Path, n_trials: int):
    """Ask for a trial if fewer than `n_trials` are COMPLETE or RUNNING, else None.

    Counting and asking happen under the study's slot lock, so that workers never start
    more trials than are missing (else `--trials 12` with 2 workers finishes 13).
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: one worker at a time is exact
        fcntl = None
    fd = os.open(folder / "slots.flock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX)
        busy = sum(t.state in (_STATE.COMPLETE, _STATE.RUNNING)
                   for t in study.get_trials(deepcopy=False))
        return study.ask() if busy < n_trials else None
    finally:
        os.close(fd)


def _worker(config_path: str, folder: str, n_trials: int, seed: int,
            verbosity: int = 0, on_trial=None, first_trial: int = 0) -> None:
    """One worker: build the objective once, then run trials until `n_trials` are COMPLETE.

    **Arguments:** `seed`: this worker's sampler seed (`worker_seed`); `verbosity` sets
    Optuna's log level (`-q`/`-v`); `on_trial(finished)` is called after each trial
    (in-process runs only: a spawned worker cannot call back); `first_trial`: the number of
    this run's first trial. A trial that raises is told FAIL with its error, and the worker
    stops once this run has `max(n_trials, 3)` such trials (a broken setup must not loop).
    """
    from ._startup import enable_x64

    enable_x64()  # a spawned worker is a process start-up of its own
    optuna.logging.set_verbosity(optuna_log_level(verbosity))
    cfg = load_tune_config(config_path)
    objective = Objective(cfg)
    folder = Path(folder)
    study = optuna.load_study(study_name=STUDY_NAME, storage=_storage(folder),
                              sampler=optuna.samplers.TPESampler(seed=seed))
    while _finished(study) < n_trials and _failed_since(study, first_trial) < max(n_trials, 3):
        trial = _reserve(study, folder, n_trials)
        if trial is None:
            break  # the missing trials are running in other workers
        trial.set_user_attr("sampler_seed", seed)
        try:
            value = objective(trial)
        except Exception as err:  # a bug in one trial: recorded, the study goes on
            trial.set_user_attr("failure", f"error: {type(err).__name__}: {err}")
            study.tell(trial, state=_STATE.FAIL)
        except BaseException:  # Ctrl-C: the trial is lost, not counted
            trial.set_user_attr("failure", "interrupted (worker stopped)")
            study.tell(trial, state=_STATE.FAIL)
            raise
        else:
            try:
                study.tell(trial, value)
            except ValueError:
                # A later run took the study over and marked this trial failed (a worker
                # that outlived its parent): its result belongs to no run, stop quietly.
                if study.get_trials(deepcopy=False)[trial.number].state == _STATE.FAIL:
                    return
                raise
        if on_trial is not None:
            on_trial(_finished(study))


def _worker_process(parent_pid: int, *args, cache: str | None = None) -> None:
    """A spawned worker's entry: stop with the parent; an input error is one line on stderr
    and exit code 2, not a traceback. `cache`: the parent's compilation cache folder (None:
    off), so the workers load what the parent or an earlier run compiled."""
    import sys

    from ._cache import use_cache_folder

    _stop_with_parent(parent_pid)
    use_cache_folder(cache)
    try:
        _worker(*args)
    except InputError as err:
        print(f"pwapv tune: worker: error: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)


class TuneWorkerFailure(CommandFailure):
    """A tune worker process ended with an error (its message was printed on stderr)."""


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# the TOML key of each TuneConfig field ("search.n_ic" -> "objective.n_ic")
_TOML_KEY = {k.field or key: f"{section}.{key}" for section, keys in SCHEMA.sections.items()
             for key, k in keys.items()}


def _config_json(cfg: TuneConfig) -> dict:
    """The config as stored in `tune_config.json`: its fields, plus `base_values`, the values
    of the base synthesis config it starts from (so a resume compares the base file's content,
    not its path: an edited base file would otherwise rank new trials with the old ones)."""
    out = json.loads(json.dumps(dataclasses.asdict(cfg)))
    out["base_values"] = json.loads(json.dumps(dataclasses.asdict(base_synthesis_config(cfg)),
                                               default=str))
    return out


def _difference(key: str, stored: Any, now: Any, cfg: TuneConfig) -> str:
    """One resume difference, in the config's own key names (the base's values by their
    synthesis config key, e.g. `path.speed` for the base file's [path] speed)."""
    if key.startswith("base_values."):
        base = (f"base.config '{cfg.base_config}'" if cfg.base_config is not None
                else f"base.preset '{cfg.base_preset}'")
        return (f"{base} key '{key.removeprefix('base_values.')}': {stored!r} in the study, "
                f"{now!r} now")
    return f"{_TOML_KEY.get(key, key)}: {stored!r} in the study, {now!r} now"


def check_resume_config(folder: Path, cfg: TuneConfig) -> bool:
    """Refuse to resume the study in `folder` with a config other than its own.

    **Returns:** whether `folder` holds a study (its `tune_config.json`) to resume.
    **Raises:** `TuneConfigError` naming every key that differs, with the stored and the
    new value.
    """
    stored_path = folder / "tune_config.json"
    if not stored_path.exists():
        return False
    try:
        stored = json.loads(stored_path.read_text())
    except (OSError, ValueError) as err:
        raise TuneConfigError(f"--out '{folder}': cannot read the study's '{stored_path}' "
                              f"({err}); resume with the original folder intact or choose "
                              f"another --out") from None
    old, new = _flat(stored), _flat(_config_json(cfg))
    if not any(k.startswith("base_values.") for k in old):  # stored before they were recorded
        new = {k: v for k, v in new.items() if not k.startswith("base_values.")}
    diffs = [_difference(k, old.get(k), new.get(k), cfg)
             for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    if diffs:
        raise TuneConfigError(f"--out '{folder}' holds a study started with another config, "
                              f"which cannot be resumed with this one (its trials would be "
                              f"ranked together): {'; '.join(diffs)}; use the study's config "
                              f"or another --out")
    return True


def _repair_journal(path: Path) -> None:
    """Cut a last journal line that a killed writer left without its newline (Optuna would
    otherwise append after it and make the journal unreadable)."""
    if not path.exists() or path.stat().st_size == 0:
        return
    with open(path, "rb+") as fh:
        fh.seek(-1, os.SEEK_END)
        if fh.read(1) == b"\n":
            return
        fh.seek(0)
        data = fh.read()
        fh.truncate(data.rfind(b"\n") + 1)


def _mark_interrupted(storage, study) -> int:
    """Mark the trials a dead run left RUNNING as FAIL ("interrupted"); their number."""
    stale = study.get_trials(deepcopy=False, states=(_STATE.RUNNING,))
    for t in stale:
        storage.set_trial_user_attr(t._trial_id, "failure", "interrupted (worker stopped)")
        storage.set_trial_state_values(t._trial_id, _STATE.FAIL)
    return len(stale)


def _checked_run(config_path, n_trials, workers) -> TuneConfig:
    """The validated config of a run, with `--trials`, `--workers` and the base synthesis
    config checked too: everything a worker would otherwise fail on, one line each."""
    cfg = load_tune_config(config_path)
    if isinstance(n_trials, bool) or not isinstance(n_trials, int) or n_trials < 1:
        raise TuneConfigError(f"--trials = {n_trials!r}: must be an integer >= 1")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise TuneConfigError(f"--workers = {workers!r}: must be an integer >= 1")
    try:
        base = base_synthesis_config(cfg)  # a bad preset or base file fails here, not in workers
    except InputError as err:
        raise TuneConfigError(f"tune config [base]: {err}") from None
    try:  # the seeded sets (profiles that fit in t_final, ...), as each worker draws them
        eval_pairs(cfg, cfg.search, base.path)
        eval_pairs(cfg, cfg.heldout, base.path)
    except ValueError as err:
        raise TuneConfigError(f"tune config [objective]: the evaluation set cannot be drawn: "
                              f"{err}") from None
    return cfg


def run_study(config_path: str | Path, folder: str | Path, n_trials: int, workers: int = 1,
              verbosity: int = 0) -> Any:
    """Create or resume the study in `folder` and run it until `n_trials` trials are COMPLETE.

    Everything that can fail is checked before a worker starts: the config (the base preset
    or file included), `n_trials`, `workers`, the folder, its lock (`OutputInUse` if another
    run holds it) and, on resume, that the config equals the study's `tune_config.json`
    (which is written once, when the study starts, and never replaced). Trials left RUNNING
    by a dead run are marked FAIL and do not count, so a resumed study keeps every finished
    trial and only adds new ones; each worker of each run gets a fresh sampler seed
    (`worker_seed`). Spawned workers end with their parent. `verbosity` (-1, 0, 1) sets
    Optuna's log level and the progress shown on stderr.

    **Raises:** `TuneConfigError` / `InputError` on bad input; `TuneWorkerFailure` when a
    worker process ended with an error.
    """
    cfg = _checked_run(config_path, n_trials, workers)
    folder = check_study_folder(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with hold_output(folder):
        resumed = check_resume_config(folder, cfg)
        if not resumed:
            write_atomic(folder / "tune_config.json",
                         json.dumps(_config_json(cfg), indent=1))
        _repair_journal(folder / "journal.log")
        storage = _storage(folder)
        study = optuna.create_study(study_name=STUDY_NAME, storage=storage,
                                    direction="maximize", load_if_exists=True)
        _mark_interrupted(storage, study)
        first = len(study.get_trials(deepcopy=False))
        seeds = [worker_seed(cfg.sampler_seed, w, first) for w in range(workers)]
        with Progress("tune", "trials", n_trials, verbosity=verbosity, unit="trials",
                      completed=min(_finished(study), n_trials)) as bar:
            if workers == 1:
                _worker(str(config_path), str(folder), n_trials, seeds[0], verbosity,
                        bar.update, first)
            else:
                _run_workers(config_path, folder, n_trials, seeds, verbosity, first, storage,
                             bar)
        return optuna.load_study(study_name=STUDY_NAME, storage=storage)


def _run_workers(config_path, folder: Path, n_trials: int, seeds: list[int], verbosity: int,
                 first: int, storage, bar) -> None:
    """Spawn one worker per seed and wait for them; raise if one ended with an error."""
    from ._cache import active_cache_folder

    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker_process,
                         args=(os.getpid(), str(config_path), str(folder), n_trials, seed,
                               verbosity, None, first),
                         kwargs={"cache": active_cache_folder()})
             for seed in seeds]
    for p in procs:
        p.start()
    try:
        while any(p.is_alive() for p in procs):
            procs[0].join(timeout=2.0)  # the journal tells how far the workers are
            bar.update(min(n_trials, _finished(optuna.load_study(study_name=STUDY_NAME,
                                                                 storage=storage))))
        for p in procs:
            p.join()
    except BaseException:
        for p in procs:
            p.terminate()
        for p in procs:
            p.join()
        raise
    bad = [(w, p.exitcode) for w, p in enumerate(procs) if p.exitcode != 0]
    if bad:
        raise TuneWorkerFailure("; ".join(f"worker {w} ended with exit code {code}"
                                          for w, code in bad)
                                + " (its error is printed above); the finished trials are "
                                  "kept in the study, rerun to resume it")


def trial_rows(study) -> list[dict]:
    """One flat record per finished (COMPLETE or FAIL) trial, in trial order."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        if t.state not in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL):
            continue
        if str(t.user_attrs.get("failure", "")).startswith("interrupted"):
            continue  # a trial a stopped run left unfinished: nothing was measured
        a = t.user_attrs
        p = a.get("params_full", {})
        rows.append({
            "trial": t.number, "state": t.state.name,
            "score": t.value if t.value is not None else float("nan"),
            "alpha": p.get("alpha"), "mu": p.get("mu"), "eps": p.get("eps"),
            "vt": p.get("vt"),  # the virtual-target values, None for a fixed-target base
            "fraction": a.get("fraction"), "ci_low": a.get("ci_low"), "ci_high": a.get("ci_high"),
            "ci_text": a.get("ci_text"), "peak_V": a.get("peak_V"),
            "max_abs_K": a.get("max_abs_K"), "certified": a.get("certified"),
            "margin": a.get("margin"), "failure": a.get("failure", ""),
            "f32_check": a.get("f32_check"),  # a float32 search's check (first trials)
        })
    return rows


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
    fig.savefig(path, dpi=120)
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
    fig.savefig(path, dpi=120)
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


def run_tune(args: argparse.Namespace) -> int:
    """Handler of `pwapv tune CONFIG --trials N --workers W --out FOLDER`."""
    cfg = _checked_run(args.config, args.trials, args.workers)  # before the folder exists
    t0 = time.perf_counter()
    folder = check_study_folder(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    with hold_output(folder):  # the study and its outputs, one run at a time
        study = run_study(args.config, folder, args.trials, args.workers, verbosity_of(args))
        elapsed = time.perf_counter() - t0
        summary = write_outputs(study, cfg, folder, verbosity=verbosity_of(args))
    done = _finished(study)
    if done < args.trials:
        errors = [t.user_attrs.get("failure") for t in study.get_trials(deepcopy=False)
                  if t.state == _STATE.FAIL and not str(t.user_attrs.get("failure", ""))
                  .startswith("interrupted")]
        print(f"pwapv tune: error: stopped with {done} of {args.trials} trials complete: "
              f"{len(errors)} trials raised an error, the last: {errors[-1] if errors else '?'}",
              file=sys.stderr)
        return EXIT_FAILURE
    print(f"{summary['trials']} trials finished ({summary['failures']} failures) in "
          f"{elapsed:.1f} s")
    print(summary["table"])
    print(summary["verdict"])
    print(f"wrote {args.out}/report.md, trials.csv, history.png, importance.png"
          + (", best_controller.json" if (Path(args.out) / "best_controller.json").exists()
             else ""))
    return 0

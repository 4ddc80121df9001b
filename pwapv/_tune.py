"""`pwapv tune`: search the LMI hyperparameters (alpha, mu_i, eps_j) against the measured ROC.

Each trial re-solves Problem 5.1 through cvxpy Parameters (`synthesis.Synthesizer.run`) and
measures the closed loop on a fixed, seeded batch of initial conditions and profiles
(`pwapv_jax._evaluate.evaluate`). Parallel workers are separate processes (spawned, never
forked: a fork after a Clarabel solve hangs) sharing one Optuna journal file, which is also
what an interrupted study resumes from. This module orchestrates both halves, so it imports
`synthesis` and `pwapv_jax` only inside functions.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import multiprocessing
import time
from pathlib import Path
from typing import Any

import numpy as np

from pwapv_contract import read_config


STUDY_NAME = "pwapv-tune"
FAILURE_SCORE = -1.0  # below any real score (a converged fraction minus penalties >= -1 - ...)
LEVELS = ("kinematic", "dynamic", "actuator")


class TuneConfigError(ValueError):
    """A tuning configuration value that is not allowed."""


def _fail(key: str, value: Any, allowed: str) -> None:
    raise TuneConfigError(f"tune config key '{key}' = {value!r}: {allowed}")


@dataclasses.dataclass(frozen=True)
class EvalSet:
    """A seeded set of (initial condition, profile) pairs: n_ic x n_profiles trajectories."""

    n_ic: int = 64
    n_profiles: int = 16
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A validated `pwapv tune` configuration (see `experiments/tune.toml`)."""

    base_preset: str | None = "thesis-robust"
    base_config: str | None = None
    formulation: str | None = None
    alpha: tuple[float, float] = (0.0, 0.05)
    mu_abs: tuple[float, float] = (0.3, 300.0)
    mu_mode: str = "shared"
    eps: tuple[tuple[float, float], ...] = ((1e3, 1e8), (1.0, 1e3), (1.0, 1e3), (1.0, 1e4),
                                            (1.0, 1e3), (1e-2, 10.0))
    tune_eps: bool | None = None
    level: str = "kinematic"
    t_final: float = 200.0
    dt: float = 0.05
    dt_save: float = 1.0
    theta_tol: float = 0.05
    pos_tol: float = 0.02
    window: float = 20.0
    include_s1: bool = False
    theta_range: tuple[float, float] = (-math.pi, math.pi)
    s1_range: tuple[float, float] = (-1.0, 1.0)
    y1_range: tuple[float, float] = (-1.0, 1.0)
    chunk_size: int = 1024
    search: EvalSet = EvalSet()
    heldout: EvalSet = EvalSet(seed=1)
    v_limit: float = 20.0
    w_voltage: float = 0.0
    w_gain: float = 0.0
    w_margin: float = 0.0
    sampler_seed: int = 0
    refine_steps: int = 0
    refine_learning_rate: float = 1e-2
    refine_n_ic: int = 16
    refine_t_final: float = 60.0
    refine_lyapunov_samples: int = 1_000_000


_KEYS = {
    "base": {"preset": "base_preset", "config": "base_config", "formulation": "formulation"},
    "search": {"alpha": "alpha", "mu_abs": "mu_abs", "mu_mode": "mu_mode", "eps": "eps",
               "tune_eps": "tune_eps", "sampler_seed": "sampler_seed"},
    "objective": {"level": "level", "t_final": "t_final", "dt": "dt", "dt_save": "dt_save",
                  "theta_tol": "theta_tol", "pos_tol": "pos_tol", "window": "window",
                  "include_s1": "include_s1", "theta_range": "theta_range",
                  "s1_range": "s1_range", "y1_range": "y1_range", "chunk_size": "chunk_size",
                  "n_ic": "search.n_ic", "n_profiles": "search.n_profiles",
                  "seed": "search.seed", "v_limit": "v_limit", "w_voltage": "w_voltage",
                  "w_gain": "w_gain", "w_margin": "w_margin"},
    "heldout": {"n_ic": "heldout.n_ic", "n_profiles": "heldout.n_profiles",
                "seed": "heldout.seed"},
    "refine": {"steps": "refine_steps", "learning_rate": "refine_learning_rate",
               "n_ic": "refine_n_ic", "t_final": "refine_t_final",
               "lyapunov_samples": "refine_lyapunov_samples"},
}


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _interval(key: str, v, positive: bool = False) -> tuple[float, float]:
    if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(_num(x) for x in v)):
        _fail(key, v, "must be a list [low, high] of two finite numbers")
    lo, hi = float(v[0]), float(v[1])
    if not lo < hi:
        _fail(key, list(v), "needs low < high")
    if positive and lo <= 0:
        _fail(key, list(v), "needs low > 0 (searched on a log scale)")
    return lo, hi


def tune_config_from_dict(data: dict) -> TuneConfig:
    """Validate parsed TOML into a `TuneConfig`; errors name the key, value and rule."""
    kw: dict[str, Any] = {}
    sets = {"search": {}, "heldout": {}}
    for section, table in data.items():
        if section not in _KEYS:
            raise TuneConfigError(f"tune config section '[{section}]' is unknown; allowed: "
                                  + ", ".join(f"[{s}]" for s in _KEYS))
        if not isinstance(table, dict):
            raise TuneConfigError(f"tune config section '[{section}]' must be a table")
        for key, value in table.items():
            if key not in _KEYS[section]:
                raise TuneConfigError(f"tune config key '{section}.{key}' is unknown; allowed: "
                                      + ", ".join(_KEYS[section]))
            target = _KEYS[section][key]
            if "." in target:
                s, k = target.split(".")
                sets[s][k] = value
            else:
                kw[target] = value
    for s, values in sets.items():
        for k, v in values.items():
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if k == "seed" else 1):
                _fail(f"{'objective' if s == 'search' else s}.{k}", v,
                      "must be an integer >= " + ("0" if k == "seed" else "1"))
        kw[s] = dataclasses.replace(getattr(TuneConfig, s), **values)
    if "base_config" in kw and "base_preset" not in kw:
        kw["base_preset"] = None
    cfg = TuneConfig(**{k: tuple(v) if isinstance(v, list) and k != "eps" else v
                        for k, v in kw.items()})
    return _validate(cfg)


def _validate(cfg: TuneConfig) -> TuneConfig:
    if (cfg.base_preset is None) == (cfg.base_config is None):
        _fail("base.preset", cfg.base_preset, "give exactly one of base.preset and base.config")
    alpha = _interval("search.alpha", cfg.alpha)
    if alpha[0] < 0:
        _fail("search.alpha", list(cfg.alpha), "needs low >= 0 (alpha >= 0)")
    mu_abs = _interval("search.mu_abs", cfg.mu_abs, positive=True)
    if cfg.mu_mode not in ("shared", "per-region"):
        _fail("search.mu_mode", cfg.mu_mode, "allowed: shared, per-region")
    if not (isinstance(cfg.eps, (list, tuple)) and len(cfg.eps) == 6):
        _fail("search.eps", cfg.eps, "must be a list of 6 intervals [low, high]")
    eps = tuple(_interval(f"search.eps[{j}]", e, positive=True) for j, e in enumerate(cfg.eps))
    if cfg.tune_eps is not None and not isinstance(cfg.tune_eps, bool):
        _fail("search.tune_eps", cfg.tune_eps, "must be true or false")
    if cfg.level not in LEVELS:
        _fail("objective.level", cfg.level, f"allowed: {', '.join(LEVELS)}")
    for key in ("t_final", "dt", "dt_save", "theta_tol", "pos_tol", "v_limit",
                "refine_learning_rate", "refine_t_final"):
        v = getattr(cfg, key)
        if not _num(v) or v <= 0:
            _fail(key.replace("refine_", "refine."), v, "must be a number > 0")
    for key in ("window", "w_voltage", "w_gain", "w_margin"):
        v = getattr(cfg, key)
        if not _num(v) or v < 0:
            _fail(key, v, "must be a number >= 0")
    for key in ("chunk_size", "refine_n_ic", "refine_lyapunov_samples"):
        v = getattr(cfg, key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            _fail(key.replace("refine_", "refine."), v, "must be an integer >= 1")
    if isinstance(cfg.refine_steps, bool) or not isinstance(cfg.refine_steps, int) \
            or cfg.refine_steps < 0:
        _fail("refine.steps", cfg.refine_steps, "must be an integer >= 0")
    if not isinstance(cfg.include_s1, bool):
        _fail("objective.include_s1", cfg.include_s1, "must be true or false")
    ranges = {k: _interval(f"objective.{k}", getattr(cfg, k))
              for k in ("theta_range", "s1_range", "y1_range")}
    return dataclasses.replace(cfg, alpha=alpha, mu_abs=mu_abs, eps=eps, **ranges)


def load_tune_config(path: str | Path) -> TuneConfig:
    """Read and validate a tuning TOML file."""
    return read_config(path, "tune config", tune_config_from_dict, TuneConfigError)


def base_synthesis_config(cfg: TuneConfig):
    """The synthesis configuration the study starts from (its values are the baseline)."""
    import synthesis

    base = (synthesis.preset(cfg.base_preset) if cfg.base_preset is not None
            else synthesis.load_config(cfg.base_config))
    if cfg.formulation is not None:
        base = base.replace(formulation=cfg.formulation)
    return base


def eval_set(cfg: TuneConfig, which: EvalSet, c_min: float, c_max: float, rate: float):
    """Seeded initial conditions (uniform in the configured box) and random profiles.

    **Returns:** `(x0s (B, 3), profile_index (B,), profiles list)` with B = n_ic x n_profiles:
    every initial condition is paired with every profile.
    """
    from pwapv_jax._paths import random_profile

    rng = np.random.default_rng(which.seed)
    lo = np.array([cfg.theta_range[0], cfg.s1_range[0], cfg.y1_range[0]])
    hi = np.array([cfg.theta_range[1], cfg.s1_range[1], cfg.y1_range[1]])
    ics = lo + (hi - lo) * rng.uniform(size=(which.n_ic, 3))
    profiles = [random_profile(int(rng.integers(2 ** 31)), cfg.t_final, c_min, c_max, rate)
                for _ in range(which.n_profiles)]
    x0s = np.tile(ics, (which.n_profiles, 1))
    pidx = np.repeat(np.arange(which.n_profiles), which.n_ic)
    return x0s, pidx, profiles


class Objective:
    """The study's objective: re-solve the SDP, then measure the closed loop.

    Built once per worker process (the SDP and the JAX executable are compiled there).
    Calling it with an Optuna trial returns the score; every measured number and the
    failure reason, if any, are stored as the trial's user attributes.
    """

    def __init__(self, cfg: TuneConfig):
        import synthesis
        from pwapv_jax._evaluate import EvalSettings, stack_profiles

        self.cfg = cfg
        self.base = base_synthesis_config(cfg)
        self.synth = synthesis.Synthesizer(self.base)
        self.M = self.synth.model.M
        p = self.base.path
        self.tune_eps = (cfg.tune_eps if cfg.tune_eps is not None
                         else self.base.lmi.formulation != "robust")
        x0s, pidx, profiles = eval_set(cfg, cfg.search, p.curvature_min, p.curvature_max,
                                       p.curvature_rate_max)
        self.x0s, self.pidx = x0s, pidx
        self.profiles = stack_profiles(profiles)
        self.settings = EvalSettings.make(cfg.t_final, cfg.dt, cfg.dt_save, cfg.theta_tol,
                                          cfg.pos_tol, cfg.window, cfg.include_s1)

    def suggest(self, trial) -> dict:
        """Draw (alpha, mu, eps) from the configured search space."""
        cfg = self.cfg
        alpha = trial.suggest_float("alpha", *cfg.alpha)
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

    def measure(self, params: dict, x0s=None, pidx=None, profiles=None) -> dict:
        """Synthesize with `params` and evaluate; returns the record (never raises)."""
        t0 = time.perf_counter()
        art = self.synth.run(alpha=params["alpha"], mu=params["mu"], eps=params["eps"])
        c = art["certificate"]
        rec = {"status": c.get("status"), "solved": bool(c.get("solved")),
               "certified": bool(c.get("certified")), "margin": c.get("margin"),
               "max_abs_K": c.get("max_abs_K"), "cond_Q": c.get("cond_Q"),
               "sdp_time_s": time.perf_counter() - t0}
        if not rec["solved"]:
            rec["failure"] = f"SDP not solved: {c.get('status')}"
            return rec
        rec.update(self.measure_artifact(art, x0s, pidx, profiles))
        return rec

    def measure_artifact(self, art: dict, x0s=None, pidx=None, profiles=None) -> dict:
        """Evaluate the closed loop of one artifact on the search set (or the given one)."""
        import pwapv
        from pwapv_jax import fraction_interval
        from pwapv_jax._closed_loop import ClosedLoop
        from pwapv_jax._controller import PWAPVController
        from pwapv_jax._evaluate import evaluate
        from pwapv_jax._model import Plant

        c = art["certificate"]
        rec = {"certified": bool(c.get("certified")), "margin": c.get("margin"),
               "max_abs_K": c.get("max_abs_K")}
        try:
            art = pwapv.validate_artifact(art)
            loop = ClosedLoop.build(PWAPVController.from_artifact(art), Plant.from_artifact(art),
                                    self.cfg.level)
            t1 = time.perf_counter()
            m = evaluate(loop, self.profiles if profiles is None else profiles,
                         self.x0s if x0s is None else x0s,
                         self.pidx if pidx is None else pidx, self.settings,
                         chunk_size=self.cfg.chunk_size)
            rec["eval_time_s"] = time.perf_counter() - t1
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as err:
            rec["failure"] = f"evaluation failed: {type(err).__name__}: {err}"
            return rec
        n = int(m["converged"].size)
        k = int(np.sum(m["converged"]))
        n_prof = int(np.max(self.pidx if pidx is None else pidx)) + 1
        ci = fraction_interval(np.asarray(m["converged"]).reshape(n_prof, -1))
        lo, hi = ci.low, ci.high
        peak_v = m["peak_V"]
        rec.update(converged=k, n=n, fraction=k / n, ci_low=lo, ci_high=hi,
                   failed=int(np.sum(m["failed"])),
                   peak_V=float(np.nanmax(peak_v)) if np.any(np.isfinite(peak_v)) else None,
                   over_v_limit=float(np.mean(np.nan_to_num(peak_v, nan=0.0) > self.cfg.v_limit)),
                   artifact=art)
        return rec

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
        rec.pop("artifact", None)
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
    import copy

    import pwapv
    import synthesis
    from pwapv_jax._closed_loop import ClosedLoop
    from pwapv_jax._controller import PWAPVController
    from pwapv_jax._lyapunov import check_artifact
    from pwapv_jax._model import Plant
    from pwapv_jax._refine import refine_gains

    cfg = objective.cfg
    loop = ClosedLoop.build(PWAPVController.from_artifact(art), Plant.from_artifact(art),
                            cfg.level)
    n = min(cfg.refine_n_ic, cfg.search.n_ic)
    save_every = max(1, int(round(cfg.dt_save / cfg.dt)))
    n_save = max(1, int(round(cfg.refine_t_final / (save_every * cfg.dt))))
    refined, history = refine_gains(
        loop, objective.profiles.t[:1], objective.profiles.c[:1], objective.x0s[:n],
        np.zeros(n, dtype=int), dt=cfg.dt, n_save=n_save, save_every=save_every,
        steps=cfg.refine_steps, learning_rate=cfg.refine_learning_rate)
    new = copy.deepcopy(art)
    c = refined.controller
    new["decision"]["Y"] = {"c0": np.asarray(c.Y0), "c1": np.asarray(c.Y1)}
    new["decision"]["k"] = {"c0": np.asarray(c.k0), "c1": np.asarray(c.k1)}
    new["parameters"]["refined"] = {"steps": cfg.refine_steps,
                                    "learning_rate": cfg.refine_learning_rate,
                                    "surrogate_history": history}
    cert = synthesis.recheck(pwapv.validate_artifact(new))
    new["certificate"].update(cert)
    new["certificate"]["solver_margin"] = None  # the solver never saw these gains
    new = pwapv.validate_artifact(new)
    # The measured side of the certificate: V_dot <= -alpha V sampled on the true loop.
    sampled = check_artifact(new, n_samples=cfg.refine_lyapunov_samples)
    new["certificate"]["sampled_lyapunov"] = {
        "n_checks": sampled.n_checks, "violations": sampled.violations,
        "fraction": sampled.fraction, "worst_ratio": sampled.worst_ratio}
    return new, {"surrogate_history": history, "certified": cert["certified"],
                 "margin": cert["margin"], "sampled_violation_fraction": sampled.fraction,
                 "sampled_worst_ratio": sampled.worst_ratio}


def _storage(folder: Path):
    import optuna

    backend = optuna.storages.journal.JournalFileBackend(str(folder / "journal.log"))
    return optuna.storages.JournalStorage(backend)


def _finished(study) -> int:
    import optuna

    return sum(t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)
               for t in study.get_trials(deepcopy=False))


def _worker(config_path: str, folder: str, n_trials: int, worker_seed: int) -> None:
    """One worker process: build the objective once, then run trials until n_trials finish."""
    import optuna

    from ._startup import enable_x64

    enable_x64()  # a spawned worker is a process start-up of its own
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    cfg = load_tune_config(config_path)
    objective = Objective(cfg)
    study = optuna.load_study(study_name=STUDY_NAME, storage=_storage(Path(folder)),
                              sampler=optuna.samplers.TPESampler(seed=worker_seed))
    states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)
    while _finished(study) < n_trials:
        study.optimize(objective, n_trials=1, catch=(Exception,),
                       callbacks=[optuna.study.MaxTrialsCallback(n_trials, states=states)])


def run_study(config_path: str | Path, folder: str | Path, n_trials: int, workers: int = 1
              ) -> Any:
    """Create or resume the study in `folder` and run it until `n_trials` trials finished.

    Trials left RUNNING by an interrupted run are marked FAIL (their worker is gone), so a
    resumed study keeps every finished trial and only adds new ones.
    """
    import optuna

    cfg = load_tune_config(config_path)
    if isinstance(n_trials, bool) or not isinstance(n_trials, int) or n_trials < 1:
        raise TuneConfigError(f"--trials = {n_trials!r}: must be an integer >= 1")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise TuneConfigError(f"--workers = {workers!r}: must be an integer >= 1")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tune_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1))
    storage = _storage(folder)
    study = optuna.create_study(study_name=STUDY_NAME, storage=storage, direction="maximize",
                                load_if_exists=True)
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        storage.set_trial_user_attr(t._trial_id, "failure", "interrupted (worker stopped)")
        storage.set_trial_state_values(t._trial_id, optuna.trial.TrialState.FAIL)
    if workers == 1:
        _worker(str(config_path), str(folder), n_trials, cfg.sampler_seed)
    else:
        ctx = multiprocessing.get_context("spawn")
        procs = [ctx.Process(target=_worker,
                             args=(str(config_path), str(folder), n_trials, cfg.sampler_seed + w))
                 for w in range(workers)]
        for p in procs:
            p.start()
        try:
            for p in procs:
                p.join()
        except KeyboardInterrupt:
            for p in procs:
                p.terminate()
            raise
    return optuna.load_study(study_name=STUDY_NAME, storage=storage)


def _trial_rows(study) -> list[dict]:
    import optuna

    rows = []
    for t in study.get_trials(deepcopy=False):
        if t.state not in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL):
            continue
        a = t.user_attrs
        p = a.get("params_full", {})
        rows.append({
            "trial": t.number, "state": t.state.name,
            "score": t.value if t.value is not None else float("nan"),
            "alpha": p.get("alpha"), "mu": p.get("mu"), "eps": p.get("eps"),
            "fraction": a.get("fraction"), "ci_low": a.get("ci_low"), "ci_high": a.get("ci_high"),
            "peak_V": a.get("peak_V"), "max_abs_K": a.get("max_abs_K"),
            "certified": a.get("certified"), "margin": a.get("margin"),
            "failure": a.get("failure", ""),
        })
    return rows


def _fmt(v, spec=".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x, spec) for x in v) + "]"
    return format(v, spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def write_outputs(study, cfg: TuneConfig, folder: Path, objective: Objective | None = None,
                  top: int = 10) -> dict:
    """Summary table, history and importance plots, best artifact and held-out comparison."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna

    import pwapv

    rows = _trial_rows(study)
    with open(folder / "trials.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["trial"])
        w.writeheader()
        for r in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, list) else v for k, v in r.items()})
    done = [r for r in rows if r["state"] == "COMPLETE"]
    done.sort(key=lambda r: -r["score"])
    lines = ["| trial | score | alpha | mu | converged (95 % CI) | peak V | max abs K | certified |"
             " failure |", "|---|---|---|---|---|---|---|---|---|"]
    for r in done[:top]:
        frac = (f"{r['fraction']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"
                if r["fraction"] is not None else "-")
        mu = r["mu"][0] if r["mu"] and len(set(r["mu"])) == 1 else r["mu"]
        lines.append(f"| {r['trial']} | {r['score']:.4f} | {_fmt(r['alpha'])} | {_fmt(mu)} | "
                     f"{frac} | {_fmt(r['peak_V'])} | {_fmt(r['max_abs_K'])} | "
                     f"{r['certified']} | {r['failure'] or ''} |")
    n_fail = sum(1 for r in rows if r["failure"])
    summary = {"trials": len(rows), "failures": n_fail, "table": "\n".join(lines)}

    fig, ax = plt.subplots(figsize=(6, 3.5))
    nums = [r["trial"] for r in rows]
    scores = [r["score"] for r in rows]
    ax.plot(nums, scores, "o", ms=3, label="trial score")
    best = np.maximum.accumulate(np.nan_to_num(np.asarray(scores, dtype=float), nan=-np.inf))
    ax.step(nums, best, where="post", label="best so far")
    ax.set_xlabel("trial")
    ax.set_ylabel("score")
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "history.png", dpi=120)
    plt.close(fig)

    try:
        imp = optuna.importance.get_param_importances(study)
    except (RuntimeError, ValueError, ZeroDivisionError) as err:
        imp = {}
        summary["importance_error"] = str(err)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if imp:
        ax.barh(list(imp), list(imp.values()))
        ax.set_xlabel("importance (fANOVA)")
    else:
        ax.text(0.5, 0.5, "importance not available: " + summary.get("importance_error", ""),
                ha="center", va="center", wrap=True)
    fig.tight_layout()
    fig.savefig(folder / "importance.png", dpi=120)
    plt.close(fig)
    summary["importance"] = imp

    report = ["# Tuning study", "", f"{len(rows)} finished trials, {n_fail} failures "
              f"(infeasible SDP, solver failure or evaluation error; scored {FAILURE_SCORE}).",
              "", "## Top trials", "", summary["table"], ""]
    if done:
        objective = objective or Objective(cfg)
        best_params = study.best_trial.user_attrs["params_full"]
        base = objective.base.lmi
        thesis = {"alpha": 0.01, "mu": [-100.0] * objective.M,
                  "eps": [7.2e6, 50.0, 100.0, 500.0, 50.0, 0.5]}
        p = objective.base.path
        x0s, pidx, profiles = eval_set(cfg, cfg.heldout, p.curvature_min, p.curvature_max,
                                       p.curvature_rate_max)
        from pwapv_jax._evaluate import stack_profiles

        batch = stack_profiles(profiles)
        held = {}
        candidates = [("best trial", best_params), ("thesis parameters", thesis)]
        if (list(base.mu), list(base.eps), base.alpha) != (thesis["mu"], thesis["eps"], 0.01):
            candidates.append(("base config parameters", {"alpha": base.alpha,
                                                          "mu": list(base.mu),
                                                          "eps": list(base.eps)}))
        best_art = None
        for name, params in candidates:
            rec = objective.measure(params, x0s, pidx, batch)
            if name == "best trial" and "artifact" in rec:
                best_art = rec["artifact"]
                pwapv.save_artifact(best_art, folder / "best_controller.json")
            rec.pop("artifact", None)
            held[name] = rec
        if cfg.refine_steps > 0 and best_art is not None:
            refined, info = refine_best(objective, best_art)
            pwapv.save_artifact(refined, folder / "refined_controller.json")
            rec = objective.measure_artifact(refined, x0s, pidx, batch)
            rec.update(info)
            held["best trial, refined (optax)"] = rec
            summary["refine"] = info
        summary["heldout"] = held
        report += ["## Held-out comparison", "",
                   f"{cfg.heldout.n_ic} initial conditions x {cfg.heldout.n_profiles} profiles, "
                   f"seed {cfg.heldout.seed} (never seen by the search), level {cfg.level}, "
                   f"formulation {base.formulation}.", "",
                   "| parameters | converged | 95 % CI | certified | margin | max abs K |",
                   "|---|---|---|---|---|---|"]
        for name, rec in held.items():
            if "failure" in rec:
                report.append(f"| {name} | failed: {rec['failure']} | | | | |")
            else:
                report.append(f"| {name} | {rec['fraction']:.3f} | [{rec['ci_low']:.3f}, "
                              f"{rec['ci_high']:.3f}] | {rec['certified']} | "
                              f"{_fmt(rec['margin'])} | {_fmt(rec['max_abs_K'])} |")
        b, t = held["best trial"], held["thesis parameters"]
        if "failure" in b or "failure" in t:
            verdict = "One of the two could not be evaluated; no comparison is possible."
        elif b["ci_low"] > t["ci_high"]:
            verdict = ("The best trial beats the thesis parameters with non-overlapping 95 % "
                       "intervals.")
        else:
            if b["fraction"] <= t["fraction"]:
                why = ("on the held-out set the best trial converges no more often than the "
                       "thesis parameters, so the search's gain did not generalise")
            else:
                why = (f"its converged fraction is higher ({b['fraction']:.3f} against "
                       f"{t['fraction']:.3f}) but the intervals of {b['n']} trajectories each "
                       "overlap; a larger held-out set would be needed to separate them")
            verdict = ("The best trial does NOT beat the thesis parameters with non-overlapping "
                       f"95 % intervals ([{b['ci_low']:.3f}, {b['ci_high']:.3f}] against "
                       f"[{t['ci_low']:.3f}, {t['ci_high']:.3f}]): {why}.")
        summary["verdict"] = verdict
        report += ["", verdict, ""]
        if "refine" in summary:
            r = summary["refine"]
            report += [f"Refined gains (optax, {cfg.refine_steps} steps): surrogate "
                       f"{r['surrogate_history'][0]:.4g} -> {r['surrogate_history'][-1]:.4g}; "
                       f"numpy LMI re-check: {'certified' if r['certified'] else 'NOT certified'}"
                       f" (margin {_fmt(r['margin'])}); sampled Lyapunov check: "
                       f"{r['sampled_violation_fraction']:.4f} of the checks violate "
                       f"V_dot <= -alpha V (worst ratio {r['sampled_worst_ratio']:+.3g} 1/s).", ""]
    report += ["![history](history.png)", "", "![importance](importance.png)", ""]
    (folder / "report.md").write_text("\n".join(report))
    (folder / "summary.json").write_text(json.dumps(
        {k: v for k, v in summary.items() if k != "table"}, indent=1, default=str))
    return summary


def run_tune(args: argparse.Namespace) -> int:
    """Handler of `pwapv tune CONFIG --trials N --workers W --out FOLDER`."""
    cfg = load_tune_config(args.config)
    t0 = time.perf_counter()
    study = run_study(args.config, args.out, args.trials, args.workers)
    elapsed = time.perf_counter() - t0
    summary = write_outputs(study, cfg, Path(args.out))
    print(f"{summary['trials']} trials finished ({summary['failures']} failures) in "
          f"{elapsed:.1f} s")
    print(summary["table"])
    if "verdict" in summary:
        print(summary["verdict"])
    print(f"wrote {args.out}/report.md, trials.csv, history.png, importance.png"
          + (", best_controller.json" if (Path(args.out) / "best_controller.json").exists()
             else ""))
    return 0

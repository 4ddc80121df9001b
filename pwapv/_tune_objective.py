"""The objective of a `pwapv tune` trial: re-solve the SDP, then measure the closed loop.

`Objective` re-solves Problem 5.1 through cvxpy Parameters (`synthesis.Synthesizer.run`) and
measures the closed loop on a fixed, seeded batch of initial conditions and profiles
(`eval_pairs`: `pwapv_jax.eval_set`, `pwapv_jax.evaluate`); its score is the converged
fraction minus the configured penalties.
"""

from __future__ import annotations

import math
import time

import numpy as np

import pwapv_jax as pj
import synthesis
from pwapv_contract import (
    Artifact,
)

from ._tune_config import base_synthesis_config, eval_settings, EvalSet, TuneConfig, VT_LOG


FAILURE_SCORE = -1.0  # below any real score (a converged fraction minus penalties >= -1 - ...)


F32_CHECK_PAIRS = 256  # pairs of a float32 search compared against float64 (`check_float32`)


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

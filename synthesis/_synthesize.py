"""The synthesis pipeline: problem 3.1, problem 3.2, problem 5.1, numpy re-check, artifact."""

from __future__ import annotations

import datetime
import time

import numpy as np

import pwapv_contract

from . import _model
from ._approximation import build_pwa_model, PWAModel
from ._bounds import Bounds, build_bounds
from ._certificate import recheck
from ._config import Config
from ._lmi import LMIProblem, LMISolution, synthesis_grid


class Synthesizer:
    """Problems 3.1 and 3.2 solved once, and Problem 5.1 built once for re-solving.

    **Arguments:**

    - `cfg`: a validated configuration. Its `[lmi]` hyperparameters are only the defaults
      of `run()`; the LMI structure (formulation, grid, limits) is fixed at construction.

    `run(alpha=..., mu=..., eps=...)` re-solves through cvxpy Parameters (DPP) and returns an
    artifact dict; tuning calls it hundreds of times.
    """

    def __init__(self, cfg: Config):
        self.cfg = cfg
        t0 = time.perf_counter()
        self.model: PWAModel = build_pwa_model(cfg)
        self.bounds: Bounds = build_bounds(cfg, self.model)
        self.timings = {"approximation_and_bounds_s": time.perf_counter() - t0}
        p, lmi = cfg.path, cfg.lmi
        self.grid = synthesis_grid(p.curvature_min, p.curvature_max, lmi.grid_points)
        self.problem: LMIProblem | None = None
        if np.all(np.isfinite(self.bounds.W_A)) and np.all(np.isfinite(self.bounds.W_a)):
            t0 = time.perf_counter()
            self.problem = LMIProblem(
                lmi.formulation, self.model, self.bounds.W_A, self.bounds.W_a, self.grid,
                p.curvature_rate_max, lmi.Y_lim, lmi.k_lim, lmi.lambda_max, lmi.cond_max,
                lmi.gain_max, lmi.q_min)
            self.timings["lmi_build_s"] = time.perf_counter() - t0

    def run(self, alpha: float | None = None, mu=None, eps=None) -> dict:
        """Solve Problem 5.1 for (alpha, mu, eps) (defaults from the config) and re-check it.

        **Returns:** a `pwapv-controller/1` artifact dict. A failed or infeasible solve is
        recorded in `certificate` (`solved: false`, the solver's status), never raised.
        """
        lmi = self.cfg.lmi
        alpha = lmi.alpha if alpha is None else float(alpha)
        mu = np.broadcast_to(np.asarray(lmi.mu if mu is None else mu, dtype=float),
                             (self.model.M,)).copy()
        eps = np.asarray(lmi.eps if eps is None else eps, dtype=float)
        if self.problem is None:
            sol = None
        else:
            sol = self.problem.solve(alpha, mu, eps, lmi.solver)
        art = self._artifact(alpha, mu, eps, sol)
        if sol is not None and sol.solved:
            t0 = time.perf_counter()
            check = recheck(pwapv_contract.validate_artifact(art), lmi.dense_factor)
            art["certificate"].update(check)
            art["certificate"]["recheck_time_s"] = time.perf_counter() - t0
        return art

    def _artifact(self, alpha, mu, eps, sol: LMISolution | None) -> dict:
        cfg, model, bounds = self.cfg, self.model, self.bounds
        M, n, m = model.M, _model.N_STATES, _model.N_INPUTS
        if sol is None or not sol.solved:
            nan = np.nan
            decision = {
                "Q": {"c0": np.full((n, n), nan), "c1": np.full((n, n), nan)},
                "Y": {"c0": np.full((M, m, n), nan), "c1": np.full((M, m, n), nan)},
                "k": {"c0": np.full((M, m), nan), "c1": np.full((M, m), nan)},
            }
        else:
            decision = {
                "Q": {"c0": sol.Q0, "c1": sol.Q1},
                "Y": {"c0": sol.Y0, "c1": sol.Y1},
                "k": {"c0": sol.k0, "c1": sol.k1},
            }
            if sol.multipliers:
                decision["multipliers"] = sol.multipliers
        if sol is None:
            record = bounds.record.to_dict() if bounds.record else {}
            cert = {"certified": False, "solved": False,
                    "status": "problem 3.2 failed: " + str(record.get("status")),
                    "solver": record.get("solver"), "iterations": record.get("iterations"),
                    "solve_time_s": record.get("solve_time_s"), "margin": float("inf")}
        else:
            cert = {"certified": False, "solved": bool(sol.solved), **sol.record.to_dict(),
                    "solver_margin": sol.margin,
                    "strictly_feasible_claimed": bool(sol.solved and sol.margin < 0),
                    "margin": sol.margin if sol.solved else float("inf")}
        lmi = cfg.lmi
        return {
            "format": pwapv_contract.FORMAT,
            "pwapv_version": pwapv_contract.__version__,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "n": n, "m": m, "M": M,
            "state_names": list(_model.STATE_NAMES),
            "input_names": list(_model.INPUT_NAMES),
            "regions": {"edges": model.edges, "state_index": _model.THETA, "istar": model.istar,
                        "L": model.L, "l": model.l},
            "rho": {"min": cfg.path.curvature_min, "max": cfg.path.curvature_max,
                    "rate_max": cfg.path.curvature_rate_max, "grid": self.grid},
            "system": {"A": {"c0": model.A0, "c1": model.A1},
                       "a": {"c0": model.a0, "c1": model.a1},
                       "B": {"c0": model.B0, "c1": model.B1}},
            "approximation": {"method": model.method, "samples": cfg.approximation.samples,
                              "poly_order": cfg.approximation.poly_order,
                              "slope": model.slope, "offset": model.offset},
            "uncertainty": {"W_A": bounds.W_A, "W_a": bounds.W_a, "poly": bounds.poly,
                            "containment": bounds.containment,
                            "solve": bounds.record.to_dict() if bounds.record else None},
            "parameters": {"formulation": lmi.formulation, "alpha": alpha, "mu": mu, "eps": eps,
                           "k_lim": lmi.k_lim, "lambda_max": lmi.lambda_max, "Y_lim": lmi.Y_lim,
                           "cond_max": lmi.cond_max, "gain_max": lmi.gain_max,
                           "q_min": lmi.q_min,
                           "grid_points": lmi.grid_points, "dense_factor": lmi.dense_factor},
            "decision": decision,
            "certificate": cert,
            "vehicle": dict(vars(cfg.vehicle)),
            "motor": dict(vars(cfg.motor)),
            "path": dict(vars(cfg.path)),
            "config": cfg.to_dict(),
            "timings": dict(self.timings),
        }


def synthesize(cfg: Config) -> dict:
    """Run the whole synthesis for one configuration and return the artifact dict.

    Never raises on an infeasible LMI or a solver failure: see `certificate.solved`,
    `certificate.status` and `certificate.certified` in the result.
    """
    return Synthesizer(cfg).run()

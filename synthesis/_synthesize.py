"""The synthesis pipeline: problem 3.1, problem 3.2, problem 5.1, numpy re-check, artifact."""

from __future__ import annotations

import datetime
import time

import numpy as np

import pwapv_contract

from . import _config, _model, _vt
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
    `Artifact`; tuning calls it hundreds of times. With a virtual-target mode,
    `run(alpha=..., vt={...})` does the same for the VT problem: `vt` may set `VT_TUNABLE`
    keys (k1 for soeanto, v_max for lmi, relax, slab_multiplier, ellipsoid_multiplier).
    """

    def __init__(self, cfg: Config):
        self.cfg = self.base_cfg = cfg
        t0 = time.perf_counter()
        self.model: PWAModel = build_pwa_model(cfg)
        self.vt: dict | None = None
        if cfg.target.mode != "fixed":
            # The virtual-target design (synthesis._vt): sector bounds over whole slabs
            # replace problem 3.2; the PWA fit is kept as the nominal model of the record.
            self.vt = _vt.design_data(cfg, self.model)
            self.grid = self.vt["grid"]
            self.timings = {"approximation_and_bounds_s": time.perf_counter() - t0}
            t0 = time.perf_counter()
            self.vt_problem = _vt.build_problem(cfg, self.model, self.vt)
            self.timings["lmi_build_s"] = time.perf_counter() - t0
            return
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

    def run(self, alpha: float | None = None, mu=None, eps=None, vt: dict | None = None
            ) -> pwapv_contract.Artifact:
        """Solve Problem 5.1 for (alpha, mu, eps) (defaults from the config) and re-check it.

        `vt`: virtual-target values `{key: value}` (keys of `vt_keys(mode)`), only with a
        virtual-target mode; a key the mode does not use raises `ConfigError`.

        **Returns:** the `pwapv-controller/2` `Artifact`, validated once here (frozen; not
        held to the controller rules). A failed or infeasible solve is recorded in
        `certificate` (`solved: false`, the solver's status), never raised.
        """
        lmi = self.cfg.lmi
        if self.vt is not None:
            return self._run_vt(alpha, vt or {})
        if vt:
            raise _config.ConfigError(f"config key '{next(iter(vt))}' is used only by the "
                                      f"virtual-target modes, not by target.mode = 'fixed'")
        alpha = lmi.alpha if alpha is None else float(alpha)
        mu = np.broadcast_to(np.asarray(lmi.mu if mu is None else mu, dtype=float),
                             (self.model.M,)).copy()
        eps = np.asarray(lmi.eps if eps is None else eps, dtype=float)
        if self.problem is None:
            sol = None
        else:
            sol = self.problem.solve(alpha, mu, eps, lmi.solver)
        def certify(valid: dict) -> dict:
            t0 = time.perf_counter()
            check = recheck(valid, lmi.dense_factor,
                            containment=self.bounds.containment)  # computed just now
            return {**valid["certificate"], **check,
                    "recheck_time_s": time.perf_counter() - t0}

        return pwapv_contract.Artifact.from_synthesis(
            self._artifact(alpha, mu, eps, sol), certify if sol is not None else None)

    def _run_vt(self, alpha: float | None, values: dict) -> pwapv_contract.Artifact:
        """The virtual-target synthesis: two design stages, then the numpy re-check.

        The values of `alpha` and `values` are Parameters of the compiled problem
        (`VTProblem.set_values`): a new value re-solves without a rebuild.
        """
        allowed = vt_keys(self.cfg.target.mode)
        for key in values:
            if key not in allowed:
                raise _config.ConfigError(
                    f"config key '{key}' is not used by target.mode = "
                    f"'{self.cfg.target.mode}'; allowed: {', '.join(allowed)}")
        changes = dict(values)
        if alpha is not None:
            changes["alpha"] = float(alpha)
        # Always from the base: a trial's values never leak into the next trial.
        cfg = self.base_cfg.replace(**changes) if changes else self.base_cfg
        self.cfg = cfg
        self.vt = _vt.design_data(cfg, self.model)
        self.vt_problem.set_values(cfg.lmi.alpha, cfg.target.k1, cfg.target.v_max,
                                   self.vt["rate_max"], self.vt["tau"], self.vt["lam"],
                                   self.vt["Y_lim"])
        r = cfg.region
        t0 = time.perf_counter()
        sol = self.vt_problem.solve(r.tradeoff, r.relax, cfg.lmi.solver, fallback=False,
                                    iterations=r.iterations)
        self.timings["lmi_solve_s"] = time.perf_counter() - t0
        def certify(valid: dict) -> dict:
            t0 = time.perf_counter()
            check = recheck(valid, cfg.lmi.dense_factor)
            cert = {**valid["certificate"], **check}
            cert["region"] = {**valid["certificate"]["region"], **check.get("region", {})}
            cert["recheck_time_s"] = time.perf_counter() - t0
            return cert

        return pwapv_contract.Artifact.from_synthesis(self._vt_artifact(sol), certify)

    def _vt_artifact(self, sol) -> dict:
        cfg, model, vt = self.cfg, self.model, self.vt
        M, n = model.M, len(vt["box"])  # n = 4 with integral action (z = integral of y1)
        t, r, p = cfg.target, cfg.region, cfg.path
        S = _vt.structure(n)
        decision = sol.decision()
        if t.mode == "lmi":
            decision["Y_v"] = {"c0": sol.Yv0, "c1": sol.Yv1}
        box = {"theta": r.box_theta, "s1": r.box_s1, "y1": r.box_y1}
        if cfg.integral.enabled:
            box["z"] = cfg.integral.box
        cert = {"certified": False, "solved": bool(sol.solved), **sol.record.to_dict(),
                "stages": sol.stages, "solver_margin": sol.margin,
                "strictly_feasible_claimed": bool(sol.solved and sol.margin < 0),
                "margin": sol.margin if sol.solved else float("inf"),
                "region": {"gamma": 1.0, "box": box,
                           "contains": vt["contains"].tolist() if cfg.integral.enabled
                           else [list(x) for x in r.contains],
                           "zeta": sol.zeta, "r_bar": sol.r_bar}}
        # The nominal model of the record: w = c u (s_dot = u at x = 0), the PWA fit's slope
        # and offset in the nonlinear rows, no -u c in theta' (the feed-forward cancels it);
        # with integral action the exact row z' = y1.
        A0 = np.broadcast_to(S["A_lin"], (M, n, n)).copy()
        a0 = np.zeros((M, n))
        if t.mode == "soeanto":
            A0[:, 1, 1] = -t.k1
        rows = [_vt.ROWS[name][0] for name in _vt.nonlinear_rows(t.mode)]
        for row in rows:
            A0[:, row, _model.THETA] = model.slope[:, row]
            a0[:, row] = model.offset[:, row]
        A1 = np.broadcast_to(p.speed * S["J"], (M, n, n)).copy()
        B0, B1 = _vt.augment(model.B0, n, (1,)), _vt.augment(model.B1, n, (1,))
        lmi = cfg.lmi
        target = {"mode": t.mode, "k1": t.k1 if t.mode == "soeanto" else None,
                  "v_max": t.v_max if t.mode == "lmi" else None, "feedforward": True,
                  "curvature_slope_max": t.curvature_slope_max,
                  "speed_range": vt["s_range"], "speed_max": vt["speed_max"]}
        sector = {name: {"lo": b["lo"], "hi": b["hi"], "theta": b["theta"]}
                  for name, b in vt["bounds"].items()}
        integral = ({"integral": {"of": "y1", "state": "z", "box": cfg.integral.box}}
                    if cfg.integral.enabled else {})
        return {
            **self._common(target, vt["rate_max"], n),
            **integral,
            "system": {"A": {"c0": A0, "c1": A1}, "a": {"c0": a0, "c1": np.zeros((M, n))},
                       "B": {"c0": B0, "c1": B1}},
            "uncertainty": {"W_A": np.zeros((M, n, n)), "W_a": np.zeros((M, n, n)),
                            "method": "sector", "sector": sector,
                            "containment": {"method": "sector"}, "solve": None},
            "parameters": {"formulation": _config.VT_FORMULATION, "alpha": lmi.alpha,
                           "mu": np.asarray(lmi.mu, dtype=float),
                           "eps": np.asarray(lmi.eps, dtype=float),
                           "k_lim": lmi.k_lim, "lambda_max": lmi.lambda_max,
                           "Y_lim": vt["Y_lim"],
                           "cond_max": lmi.cond_max, "gain_max": lmi.gain_max,
                           "q_min": lmi.q_min, "grid_points": lmi.grid_points,
                           "dense_factor": lmi.dense_factor, "tau": vt["tau"],
                           "lam": vt["lam"], "fixed_margin": r.fixed_margin,
                           "tradeoff": r.tradeoff, "relax": r.relax,
                           "sample_points": r.sample_points},
            "decision": decision,
            "certificate": cert,
            **self._record(),
        }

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
            decision = sol.decision()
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
            **self._common(dict(pwapv_contract._artifact.FIXED_TARGET),
                           cfg.path.curvature_rate_max),
            "system": {"A": {"c0": model.A0, "c1": model.A1},
                       "a": {"c0": model.a0, "c1": model.a1},
                       "B": {"c0": model.B0, "c1": model.B1}},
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
            **self._record(),
        }

    def _common(self, target: dict, rate_max: float, n: int = _model.N_STATES) -> dict:
        """The artifact's fields that every formulation writes alike: the format, the layout,
        the target law, the partition and the curvature range with its rate bound.

        `n`: the design state's size, 3, or 4 with integral action (z appended, with zero
        entries of the slab cover L and of the fit's slope and offset)."""
        cfg, model = self.cfg, self.model
        names = list(_model.STATE_NAMES) + (["z"] if n > _model.N_STATES else [])
        return {
            "format": pwapv_contract.FORMAT,
            "pwapv_version": pwapv_contract.__version__,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "n": n, "m": _model.N_INPUTS, "M": model.M,
            "state_names": names,
            "input_names": list(_model.INPUT_NAMES),
            "target": target,
            "regions": {"edges": model.edges, "state_index": _model.THETA, "istar": model.istar,
                        "L": _vt.augment(model.L, n), "l": model.l},
            "rho": {"min": cfg.path.curvature_min, "max": cfg.path.curvature_max,
                    "rate_max": rate_max, "grid": self.grid},
            "approximation": {"method": model.method, "samples": cfg.approximation.samples,
                              "poly_order": cfg.approximation.poly_order,
                              "slope": _vt.augment(model.slope, n),
                              "offset": _vt.augment(model.offset, n)},
        }

    def _record(self) -> dict:
        """The robot, the path, the whole config and the timings, as run."""
        cfg = self.cfg
        return {"vehicle": dict(vars(cfg.vehicle)), "motor": dict(vars(cfg.motor)),
                "path": dict(vars(cfg.path)), "config": cfg.to_dict(),
                "timings": dict(self.timings)}


# The virtual-target hyperparameters that `Synthesizer.run(vt=...)` varies without a rebuild,
# per target mode (see docs: k1 is soeanto's, v_max is lmi's).
VT_TUNABLE = {"soeanto": ("k1", "relax", "slab_multiplier", "ellipsoid_multiplier"),
              "lmi": ("v_max", "relax", "slab_multiplier", "ellipsoid_multiplier")}


def vt_keys(mode: str) -> tuple[str, ...]:
    """The `Synthesizer.run(vt=...)` keys of target mode `mode` (none for "fixed")."""
    return VT_TUNABLE.get(mode, ())


def synthesize(cfg: Config) -> pwapv_contract.Artifact:
    """Run the whole synthesis for one configuration and return the (frozen) `Artifact`.

    Never raises on an infeasible LMI or a solver failure: see `certificate.solved`,
    `certificate.status` and `certificate.certified` in the result.
    """
    return Synthesizer(cfg).run()

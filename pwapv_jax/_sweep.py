"""The sweep's computation: the problem a sweep config describes, evaluated chunk by chunk.

`build_problem` turns a validated sweep config and a controller artifact into the closed loop,
profiles, initial conditions, settings and perturbations of every (profile, initial
condition) pair; `evaluate_chunks` evaluates the chunks of those pairs not done yet and hands
each finished chunk's values to a callback. The config itself (its schema, `SweepConfig`), the
results file, `--resume` and the output lock are the application's (`pwapv.sweep`,
`pwapv.load_sweep_config`, `pwapv.open_sweep`): this module reads the config's sections as
plain dicts and writes nothing.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from pwapv_contract import ConfigInputError, Schema

from ._integrate import EXPLICIT_METHODS, real_stability
from ._perturb import MISMATCH_PARAMS, TORQUE_FIELDS


SWEEP_CONFIG = "sweep config"  # the file's name in every message about it


class SweepInputError(ConfigInputError):
    """A sweep config, results file or output path that cannot be used; the message names the
    section and key (or the file), the value and what is allowed."""


# The noise keys noise_<channel> and their units; "torque" is both wheels' (T_R, T_L).
NOISE_KEYS = {"theta": "rad", "s1": "m", "y1": "m", "u": "m/s", "r": "rad/s", "torque": "N m"}


def config_error(section: str, key: str, value: Any, allowed: str) -> SweepInputError:
    """The sweep config's one error form (`pwapv_contract.Schema.error_for`): `sweep config
    key '<section>.<key>' = <value>: <allowed>`, for the config's checks here (those that need
    the controller's plant) and the application's."""
    return _KEY_ERRORS.error_for(f"{section}.{key}", value, allowed)


_KEY_ERRORS = Schema(SWEEP_CONFIG, {}, SweepInputError)  # only its error form is used here


# ---- building the problem ----------------------------------------------------------------
@dataclass
class Problem:
    """Everything a sweep evaluates: the loop, profiles, initial conditions, settings."""

    loop: Any
    profiles: Any
    ic_names: tuple[str, ...]
    ic_points: np.ndarray
    x0s: np.ndarray
    settings: Any
    profile_ids: np.ndarray
    profile_seeds: np.ndarray
    perturbations: Any = None  # a batched `Perturbation` over the flat pairs, or None

    def flat_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """`(x0s, profile_index)` of every pair, profile-major: flat pair `profile * n_ic +
        ic` starts at `x0s[ic]` on profile `profile`."""
        P, I = self.profiles.size, len(self.x0s)
        return np.tile(self.x0s, (P, 1)), np.repeat(np.arange(P), I)


def build_problem(cfg, artifact: dict) -> Problem:
    """The closed loop, profiles, initial conditions and settings of a sweep config.

    **Arguments:** `cfg`: a validated sweep config (`pwapv.SweepConfig`: its sections
    `simulation`, `convergence`, `initial_conditions`, `profiles`, `perturbation` as dicts, and
    `perturbed`); `artifact`: the controller dict.

    **Raises:** `SweepInputError` for a step `simulation.dt` that the controller's motor makes
    unstable (saturation, dead-zone, motor mismatch or zero-order hold at the actuator level).
    """
    import jax.numpy as jnp

    from ._baseline import SoeantoLoop
    from ._closed_loop import ClosedLoop
    from ._evaluate import EvalSettings, stack_profiles
    from ._model import Plant
    from ._paths import CurvatureProfile
    from ._roc import ic_grid, ic_sobol, random_profiles, to_state_x0
    from ._scenario import thesis_profile

    s, c, ic, p = cfg.simulation, cfg.convergence, cfg.initial_conditions, cfg.profiles
    plant = Plant.from_artifact(artifact)
    motor = _motor_options(cfg, plant)
    if ("saturation" in s or s.get("dead_zone")) and s["integrator"] in EXPLICIT_METHODS:
        bound = real_stability(s["integrator"])
        limit = bound * float(plant.L_a) / float(plant.R_a)
        if s["dt"] > limit:
            raise config_error("simulation", "dt", s["dt"], f"must be <= {limit:.3g} s with "
                       f"saturation on (while clipped, the motor pole R_a/L_a = "
                       f"{float(plant.R_a / plant.L_a):.3g} 1/s is not cancelled; "
                       f"{s['integrator'].upper()} is stable only for dt·R_a/L_a <= {bound:.4g}; "
                       f"integrator = \"exp-motor\" is not)")
    if s["law"] == "soeanto":
        # the baseline's own default gains are 1 1/s; ClosedLoop's are the thesis's α/2
        loop = SoeantoLoop.build(plant, k1=s["soeanto_k1"], k_u=s.get("k_vel", 1.0),
                                 k_r=s.get("k_vel", 1.0), k_torque=s.get("k_torque", 1.0),
                                 level=s["level"], v_max=s.get("saturation"),
                                 dead_zone=s.get("dead_zone"), **motor)
    else:
        loop = ClosedLoop.from_artifact(artifact, s["level"], s["derivatives"],
                                        k_vel=s.get("k_vel"), k_torque=s.get("k_torque"),
                                        v_max=s.get("saturation"),
                                        dead_zone=s.get("dead_zone"),
                                        estimate_gains=s.get("estimate_gains"),
                                        torque_budget=s.get("torque_budget"), **motor)
    settings = EvalSettings.make(s["t_final"], s["dt"], s["dt_save"], c["theta_tol"],
                                 c["pos_tol"], c["window"], c["include_s1"],
                                 method=s["integrator"], heading=c["heading"])
    ranges = {a: ic[a] for a in ("theta", "s1", "y1", "u", "r") if a in ic}
    if ic["sampling"] == "grid":
        names, pts = ic_grid(ranges, ic["counts"])
    else:
        names, pts = ic_sobol(ranges, ic["n"], seed=s["seed"])
    x0s = to_state_x0(names, pts, s["level"])
    path = artifact["path"]
    c_min = p.get("c_min", float(path["curvature_min"]))
    c_max = p.get("c_max", float(path["curvature_max"]))
    rate = p.get("rate_max", float(path["curvature_rate_max"]))
    if p["kind"] == "random":
        profiles = random_profiles(p["count"], s["seed"], s["t_final"], c_min, c_max, rate,
                                   p["n_pieces"])
        seeds = s["seed"] + np.arange(p["count"])
    elif p["kind"] == "thesis":
        profiles = stack_profiles([thesis_profile(float(path["speed"]), rate)])
        seeds = np.array([-1])
    else:
        profiles = stack_profiles([
            CurvatureProfile(jnp.array([0.0, s["t_final"]]), jnp.array([float(k), float(k)]))
            for k in p["curvatures"]])
        seeds = np.full(len(p["curvatures"]), -1)
    return Problem(loop=loop, profiles=profiles, ic_names=names, ic_points=pts, x0s=x0s,
                   settings=settings, profile_ids=np.arange(profiles.size),
                   profile_seeds=seeds,
                   perturbations=_perturbations(cfg, plant, profiles.size * len(x0s)))


def _motor_options(cfg, plant) -> dict:
    """The loops' `motor_law` and `current_gains` of a config (none for the default); refuses
    an explicit method's step that the current loop's motor pole makes unstable."""
    s, q = cfg.simulation, cfg.perturbation
    if s.get("motor_law", "thesis") == "thesis":
        return {}
    from ._model import current_loop_gains

    kp, ki = (float(g) for g in current_loop_gains(plant))
    kp, ki = s.get("current_kp", kp), s.get("current_ki", ki)
    if s["integrator"] in EXPLICIT_METHODS:
        # the current loop keeps the motor's pole, raised by k_p: (R_a + k_p)/L_a (simulated)
        dist = q.get("distribution", "fixed")
        e_R, e_L = q.get("R_a", 0.0), q.get("L_a", 0.0)
        lam = max((float(plant.R_a) * (1 + a) + kp) / (float(plant.L_a) * (1 + b))
                  for a in ((-e_R, e_R) if dist == "uniform" else (e_R,))
                  for b in ((-e_L, e_L) if dist == "uniform" else (e_L,)))
        bound = real_stability(s["integrator"])
        if s["dt"] * lam > bound:
            raise config_error("simulation", "dt", s["dt"], f"must be <= {bound / lam:.3g} s "
                               f"with motor_law = \"current-loop\" (the motor keeps its pole "
                               f"(R_a + k_p)/L_a = {lam:.3g} 1/s; {s['integrator'].upper()} is "
                               f"stable only for dt·pole <= {bound:.4g}; integrator = "
                               f"\"exp-motor\" integrates it exactly)")
    return {"motor_law": "current-loop", "current_gains": (kp, ki)}


def _perturbations(cfg, plant, n_pairs: int):
    """The batched `Perturbation` of the flat pairs (profile-major, as `pair_order`), or None
    without a `[perturbation]`; refuses an RK4 step that the mismatched motor makes unstable.
    """
    from ._perturb import draw_perturbations

    q, s = cfg.perturbation, cfg.simulation
    if not cfg.perturbed:
        return None
    mismatch = {k: q[k] for k in MISMATCH_PARAMS if k in q}
    dist = q.get("distribution", "fixed")
    explicit = s["integrator"] in EXPLICIT_METHODS
    bound = real_stability(s["integrator"]) if explicit else None
    if s["level"] == "actuator" and explicit and s.get("motor_law", "thesis") == "thesis":
        # The law cancels R_a·i with the design values; with a motor mismatch the pole
        # (R_a − R_a'·K_m/K_m')/L_a (' design) stays: stiff where positive (where negative
        # the loop diverges, which the sweep records as failed).
        def worst(name):
            e = mismatch.get(name, 0.0)
            return (-e, e) if dist == "uniform" else (e,)
        lam = max((1 + eR - (1 + eK)) * float(plant.R_a) / (float(plant.L_a) * (1 + eL))
                  for eR in worst("R_a") for eK in worst("K_m") for eL in worst("L_a"))
        if lam > 0 and s["dt"] * lam > bound:
            raise config_error("simulation", "dt", s["dt"], f"must be <= {bound / lam:.3g} "
                       f"s with this motor mismatch (the law no longer cancels the pole "
                       f"R_a/L_a: {lam:.3g} 1/s remains; {s['integrator'].upper()} is stable only "
                       f"for dt·pole <= {bound:.4g}; integrator = \"exp-motor\" is not)")
    if ("control_rate" in q and s["level"] == "actuator" and explicit
            and s.get("motor_law", "thesis") == "thesis"):
        # a held voltage leaves the motor pole R_a/L_a wholly uncancelled
        lam = float(plant.R_a) * (1 + mismatch.get("R_a", 0.0)) / (
            float(plant.L_a) * (1 + mismatch.get("L_a", 0.0)))
        if s["dt"] * lam > bound:
            raise config_error("simulation", "dt", s["dt"], f"must be <= {bound / lam:.3g} "
                       f"s with perturbation.control_rate at level \"actuator\" (a held "
                       f"voltage leaves the motor pole R_a/L_a = {lam:.3g} 1/s uncancelled; "
                       f"integrator = \"exp-motor\" integrates it exactly)")
    fixed = {k: (tuple(q[k]) if isinstance(q[k], (list, tuple)) else q[k])
             for k in (*TORQUE_FIELDS, "slip", "torque_limit") if k in q}
    # slip_min/slip_max, torque_bias_min/torque_bias_max: drawn per pair (per wheel)
    ranges = {name: (q[f"{name}_min"], q[f"{name}_max"]) for name in ("slip", "torque_bias")
              if f"{name}_min" in q}
    # noise_torque is both wheels'; the sweep's seed seeds the noise too (per pair)
    noise = {("T_R" if ch == "torque" else ch): q[f"noise_{ch}"] for ch in NOISE_KEYS
             if f"noise_{ch}" in q}
    if "noise_torque" in q:
        noise["T_L"] = q["noise_torque"]
    speed = None
    if "speed_min" in q:  # a seeded random u_des(t) per pair
        from ._perturb import random_speed_profiles

        speed = random_speed_profiles(n_pairs, q.get("seed", 0), s["t_final"], q["speed_min"],
                                      q["speed_max"], q["speed_rate"],
                                      q.get("speed_pieces", 6))
    return draw_perturbations(n_pairs, q.get("seed", 0), mismatch, dist, noise=noise,
                              noise_rate=q.get("noise_rate"),
                              control_rate=q.get("control_rate"), speed=speed,
                              control_delay=q.get("control_delay", 0), ranges=ranges,
                              **fixed)


def sync_processes(stage: str) -> None:
    """All processes of a multi-process run meet here (nothing to do in one process)."""
    import jax

    if jax.process_count() > 1:  # pragma: no cover - tested in a subprocess pair
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(stage)


def float32_report(cfg, problem: Problem) -> dict | None:
    """`validate_dtype`'s float32-against-float64 report on the validation subset (None for a
    float64 sweep); a `UserWarning` when they disagree on 'converged'.

    **Arguments:** `cfg`: the sweep config (`simulation.dtype`, `validation.float32_subset`);
    `problem`: `build_problem(cfg, artifact)`.
    """
    from ._evaluate import validate_dtype

    if cfg.simulation["dtype"] != "float32":
        return None
    flat_x0, pidx = problem.flat_pairs()
    f32 = validate_dtype(problem.loop, problem.profiles, flat_x0, pidx, problem.settings,
                         subset=cfg.validation["float32_subset"],
                         chunk_size=min(cfg.validation["float32_subset"], 256),
                         perturbations=problem.perturbations)
    if f32["converged_agreement"] < 1.0:
        warnings.warn(f"float32 and float64 disagree on 'converged' for "
                      f"{100 * (1 - f32['converged_agreement']):.1f} % of the "
                      f"validation subset; consider dtype = \"float64\"",
                      UserWarning, stacklevel=4)
    return f32


def evaluate_chunks(problem: Problem, chunk_size: int, dtype: str, done: np.ndarray, *,
                    mesh=None, on_chunk=None) -> None:
    """Evaluate the chunks of `problem`'s flat pairs (`Problem.flat_pairs`) not `done`.

    **Arguments:** `chunk_size`: pairs per chunk (chunk j holds flat pairs
    `[j * chunk_size, (j + 1) * chunk_size)`); `dtype`: "float64" or "float32"; `done`: (n
    chunks,) bool, the chunks to skip; `mesh`: a device mesh or None; `on_chunk(j, start,
    values)`: called with each finished chunk's metrics (`values`: metric name -> array).
    """
    from ._evaluate import evaluate

    flat_x0, pidx = problem.flat_pairs()
    evaluate(problem.loop, problem.profiles, flat_x0, pidx, problem.settings,
             chunk_size=chunk_size, dtype=dtype, mesh=mesh, on_chunk=on_chunk,
             chunks=[j for j in range(len(done)) if not done[j]],
             perturbations=problem.perturbations)

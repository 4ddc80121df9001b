"""`pwapv sweep`: batched evaluation over initial conditions × profiles, into one netCDF file.

The results are a CF-conventions netCDF file (read it with `open_sweep`): dims `profile` and
`ic` (one value per pair and metric, see `_evaluate`), coordinates for the initial values and
the profile ids, the profiles' knots, and attributes holding the config, the convergence
definition, the artifact's SHA-256 and package versions; every variable and attribute is
described, with units, in `docs/sweep-file.md`.

The file is created whole at the start (every variable written with its fill value, so HDF5
allocates all storage at once and a pair not computed yet reads as NaN), then each finished
chunk's values are written in place, its `chunk_done` flag set, and the file flushed. The
only metadata change after creation is the `complete` attribute, written in place (same
type and size) from 0 to 1 once every chunk is done. So an interruption (Ctrl-C, a kill)
loses at most the chunk being computed, and `--resume` recomputes exactly the chunks not
marked done: the final file is byte-for-byte the file of an uninterrupted run
(tests/test_sweep.py checks it).

The TOML config is documented in `experiments/sweep.toml`.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pwapv_contract import (
    DERIVATIVES,
    divides,
    InputError,
    LEVELS,
    read_file,
    RK4_REAL_STABILITY,
)

from ._evaluate import DTYPES, ENERGY_UNITS, METRICS
from ._integrate import FIXED_STEP_METHODS
from ._metrics import INCLUDE_S1


# the law under test: the artifact's PWAPV controller, or the Soeanto baseline on the
# artifact's robot and path (the same pairs, so the two compare)
LAWS = ("pwapv", "soeanto")
SAMPLINGS = ("grid", "sobol")
PROFILE_KINDS = ("random", "thesis", "constant")
SHARDING = ("auto", "none")
# One name per quantity: the config's axis names (`[initial_conditions]` keys, `_roc.IC_AXES`),
# "_0" for the initial value (the file's coordinates), "_final" for the value at t_final.
IC_COORDS = {"theta": "theta_0", "s1": "s1_0", "y1": "y1_0", "u": "u_0", "r": "r_0"}

_SCHEMA: dict[str, dict[str, tuple]] = {
    # key: (types, default); default None = optional, ... = required
    "simulation": {
        "level": (str, "kinematic"), "derivatives": (str, "thesis"),
        "t_final": ((int, float), 200.0), "dt": ((int, float), 0.05),
        "dt_save": ((int, float), 0.5), "saturation": ((int, float), None),
        "dtype": (str, "float64"), "chunk_size": (int, 1024), "seed": (int, 0),
        "sharding": (str, "auto"), "cpu_devices": ((str, int), "auto"),
        "k_vel": ((int, float), None),
        "k_torque": ((int, float), None),
        "law": (str, "pwapv"), "soeanto_k1": ((int, float), 1.0),
        "integrator": (str, "rk4"), "dead_zone": ((int, float), None),
    },
    "convergence": {
        "theta_tol": ((int, float), 0.05), "pos_tol": ((int, float), 0.02),
        "window": ((int, float), 20.0), "include_s1": (bool, INCLUDE_S1),
    },
    "initial_conditions": {
        "sampling": (str, "grid"), "theta": (list, ...), "s1": (list, ...),
        "y1": (list, ...), "u": (list, None), "r": (list, None), "counts": (dict, None),
        "n": (int, None),
    },
    "profiles": {
        "kind": (str, "random"), "count": (int, 1), "n_pieces": (int, 6),
        "c_min": ((int, float), None), "c_max": ((int, float), None),
        "rate_max": ((int, float), None), "curvatures": (list, None),
    },
    "validation": {"float32_subset": (int, 64)},
}


class SweepInputError(InputError):
    """A sweep config, results file or output path that cannot be used; the message names the
    section and key (or the file), the value and what is allowed."""


def _err(section: str, key: str, value: Any, allowed: str) -> SweepInputError:
    return SweepInputError(f"sweep config: [{section}] {key} = {value!r}: expected {allowed}")


@dataclass(frozen=True)
class SweepConfig:
    """A validated sweep configuration (sections of the TOML file as dicts).

    Build it with `SweepConfig.from_dict` or `load_sweep_config`; every check raises `ValueError`
    naming the section, key, value found and what is allowed.
    """

    simulation: dict = field(default_factory=dict)
    convergence: dict = field(default_factory=dict)
    initial_conditions: dict = field(default_factory=dict)
    profiles: dict = field(default_factory=dict)
    validation: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, raw: dict) -> SweepConfig:
        """Fill defaults and validate a parsed TOML document."""
        if not isinstance(raw, dict):
            raise SweepInputError(f"sweep config: expected a table, found {type(raw).__name__}")
        for section in raw:
            if section not in _SCHEMA:
                raise SweepInputError(f"sweep config: unknown section [{section}]; expected one of "
                                      f"{', '.join(f'[{s}]' for s in _SCHEMA)}")
        out = {}
        for section, keys in _SCHEMA.items():
            given = raw.get(section, {})
            if not isinstance(given, dict):
                raise _err(section, "(section)", given, "a table")
            for key in given:
                if key not in keys:
                    raise SweepInputError(f"sweep config: unknown key [{section}] {key!r}; "
                                          f"expected one of {', '.join(keys)}")
            sec = {}
            for key, (types, default) in keys.items():
                if key not in given:
                    if default is ...:
                        raise SweepInputError(f"sweep config: [{section}] {key} is required")
                    if default is not None:
                        sec[key] = default
                    continue
                value = given[key]
                bad_bool = isinstance(value, bool) and types is not bool
                if bad_bool or not isinstance(value, types):
                    names = (types,) if isinstance(types, type) else types
                    raise _err(section, key, value,
                               " or ".join({int: "an integer", float: "a number",
                                            str: "a string", bool: "true or false",
                                            list: "a list", dict: "a table"}[t]
                                           for t in names))
                sec[key] = float(value) if types == (int, float) else value
            out[section] = sec
        cfg = cls(**out)
        cfg._check()
        return cfg

    def _check(self) -> None:
        s, c, ic, p = self.simulation, self.convergence, self.initial_conditions, self.profiles
        for key, allowed in (("level", LEVELS), ("derivatives", DERIVATIVES),
                             ("dtype", DTYPES), ("sharding", SHARDING), ("law", LAWS)):
            if s[key] not in allowed:
                raise _err("simulation", key, s[key], f"one of {', '.join(allowed)}")
        cpu = s["cpu_devices"]
        if not (cpu == "auto" or (isinstance(cpu, int) and not isinstance(cpu, bool)
                                  and cpu >= 1)):
            raise _err("simulation", "cpu_devices", cpu, '"auto" or a positive integer')
        for key in ("t_final", "dt", "dt_save"):
            if not (math.isfinite(s[key]) and s[key] > 0):
                raise _err("simulation", key, s[key], "a positive number of seconds")
        if s["chunk_size"] < 1:
            raise _err("simulation", "chunk_size", s["chunk_size"], "a positive integer")
        if divides(s["dt"], s["dt_save"]) is None:
            raise _err("simulation", "dt", s["dt"], f"a step that divides dt_save = "
                       f"{s['dt_save']}")
        if divides(s["dt_save"], s["t_final"]) is None:
            raise _err("simulation", "dt_save", s["dt_save"], f"an interval that divides "
                       f"t_final = {s['t_final']}")
        if not (math.isfinite(s["soeanto_k1"]) and s["soeanto_k1"] > 0):
            raise _err("simulation", "soeanto_k1", s["soeanto_k1"], "a positive gain [1/s]")
        if s["law"] == "soeanto" and "saturation" in s:
            raise _err("simulation", "saturation", s["saturation"],
                       "no saturation with law = \"soeanto\" (the baseline has no clip)")
        if s["integrator"] not in FIXED_STEP_METHODS:
            raise _err("simulation", "integrator", s["integrator"],
                       f"one of {', '.join(FIXED_STEP_METHODS)}")
        if s["integrator"] == "exp-motor" and (s["level"], s["law"]) != ("actuator", "pwapv"):
            raise _err("simulation", "integrator", s["integrator"],
                       "\"rk4\" unless level = \"actuator\" and law = \"pwapv\" (exp-motor "
                       "integrates the motor currents of the PWAPV loop)")
        if "dead_zone" in s:
            if (s["level"], s["law"]) != ("actuator", "pwapv"):
                raise _err("simulation", "dead_zone", s["dead_zone"],
                           "no dead-zone unless level = \"actuator\" and law = \"pwapv\"")
            if not (math.isfinite(s["dead_zone"]) and s["dead_zone"] >= 0):
                raise _err("simulation", "dead_zone", s["dead_zone"], "a width >= 0 V")
        if "saturation" in s:
            if s["level"] != "actuator":
                raise _err("simulation", "saturation", s["saturation"],
                           "no saturation unless level = \"actuator\" (voltages exist only "
                           "there)")
            if not s["saturation"] > 0:
                raise _err("simulation", "saturation", s["saturation"], "a positive voltage")
        for key in ("k_vel", "k_torque"):
            if key in s and not s[key] > 0:
                raise _err("simulation", key, s[key], "a positive gain [1/s]")
        for key in ("theta_tol", "pos_tol"):
            if not c[key] > 0:
                raise _err("convergence", key, c[key], "a positive tolerance")
        if not 0 <= c["window"] <= s["t_final"]:
            raise _err("convergence", "window", c["window"],
                       f"a number of seconds in [0, t_final = {s['t_final']}]")
        if ic["sampling"] not in SAMPLINGS:
            raise _err("initial_conditions", "sampling", ic["sampling"],
                       f"one of {', '.join(SAMPLINGS)}")
        for key in ("theta", "s1", "y1", "u", "r"):
            if key in ic:
                v = ic[key]
                if (len(v) != 2 or not all(isinstance(x, (int, float)) and
                                           not isinstance(x, bool) for x in v)
                        or not v[0] <= v[1]):
                    raise _err("initial_conditions", key, v, "[low, high] with low <= high")
        if ("u" in ic or "r" in ic) and s["level"] == "kinematic":
            raise _err("initial_conditions", "u" if "u" in ic else "r", ic.get("u", ic.get(
                "r")), "no u or r at level \"kinematic\" (they are dynamic states)")
        if ("u" in ic) != ("r" in ic):
            raise SweepInputError("sweep config: [initial_conditions] give both u and r or neither")
        axes = [a for a in ("theta", "s1", "y1", "u", "r") if a in ic]
        if ic["sampling"] == "grid":
            counts = ic.get("counts")
            if counts is None or "n" in ic:
                raise SweepInputError("sweep config: [initial_conditions] sampling = \"grid\" "
                                      f"needs counts = {{ {', '.join(f'{a} = ...' for a in axes)} "
                                      "} (and no n)")
            for a in counts:
                if a not in axes:
                    raise _err("initial_conditions", f"counts.{a}", counts[a],
                               f"counts only for the axes given ({', '.join(axes)})")
            for a in axes:
                n = counts.get(a)
                if not isinstance(n, int) or isinstance(n, bool) or n < 1:
                    raise _err("initial_conditions", f"counts.{a}", n, "a positive integer")
        else:
            n = ic.get("n")
            if n is None or "counts" in ic:
                raise SweepInputError("sweep config: [initial_conditions] sampling = \"sobol\" "
                                      "needs n = <a power of two> (and no counts)")
            if n < 1 or n & (n - 1):
                raise _err("initial_conditions", "n", n, "a power of two (Sobol balance)")
        if p["kind"] not in PROFILE_KINDS:
            raise _err("profiles", "kind", p["kind"], f"one of {', '.join(PROFILE_KINDS)}")
        if p["count"] < 1:
            raise _err("profiles", "count", p["count"], "a positive integer")
        if p["kind"] == "thesis" and p["count"] != 1:
            raise _err("profiles", "count", p["count"], "1 with kind = \"thesis\"")
        if p["kind"] == "constant":
            cs = p.get("curvatures")
            if not cs or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                 and math.isfinite(x) for x in cs):
                raise _err("profiles", "curvatures", cs, "a non-empty list of curvatures "
                           "[1/m] with kind = \"constant\"")
        if p["n_pieces"] < 1:
            raise _err("profiles", "n_pieces", p["n_pieces"], "a positive integer")
        if self.validation["float32_subset"] < 1:
            raise _err("validation", "float32_subset", self.validation["float32_subset"],
                       "a positive integer")

    def to_json(self) -> str:
        """Canonical JSON of the whole config (stored in the file, compared on resume)."""
        return json.dumps(asdict(self), sort_keys=True)


def load_sweep_config(path: str | Path) -> SweepConfig:
    """Read and validate a sweep TOML file. **Raises:** `ValueError` with the problem."""
    return SweepConfig.from_dict(read_file(path, "sweep config", SweepInputError, fmt="toml"))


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


def build_problem(cfg: SweepConfig, artifact: dict) -> Problem:
    """The closed loop, profiles, initial conditions and settings of a config."""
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
    if ("saturation" in s or s.get("dead_zone")) and s["integrator"] == "rk4":
        limit = RK4_REAL_STABILITY * float(plant.L_a) / float(plant.R_a)
        if s["dt"] > limit:
            raise _err("simulation", "dt", s["dt"], f"dt <= {limit:.3g} s with saturation on "
                       f"(while clipped, the motor pole R_a/L_a = "
                       f"{float(plant.R_a / plant.L_a):.3g} 1/s is not cancelled; RK4 is "
                       f"stable only for dt·R_a/L_a <= {RK4_REAL_STABILITY}; integrator = "
                       f"\"exp-motor\" is not)")
    if s["law"] == "soeanto":
        # the baseline's own default gains are 1 1/s; ClosedLoop's are the thesis's α/2
        loop = SoeantoLoop.build(plant, k1=s["soeanto_k1"], k_u=s.get("k_vel", 1.0),
                                 k_r=s.get("k_vel", 1.0), k_torque=s.get("k_torque", 1.0),
                                 level=s["level"])
    else:
        loop = ClosedLoop.from_artifact(artifact, s["level"], s["derivatives"],
                                        k_vel=s.get("k_vel"), k_torque=s.get("k_torque"),
                                        v_max=s.get("saturation"),
                                        dead_zone=s.get("dead_zone"))
    settings = EvalSettings.make(s["t_final"], s["dt"], s["dt_save"], c["theta_tol"],
                                 c["pos_tol"], c["window"], c["include_s1"],
                                 method=s["integrator"])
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
                   profile_seeds=seeds)


def _versions() -> dict[str, str]:
    import importlib.metadata as md
    import platform

    out = {"python": platform.python_version()}
    for pkg in ("pwapv-jax", "jax", "jaxlib", "equinox", "numpy", "scipy", "xarray",
                "h5netcdf", "h5py"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:  # pragma: no cover
            out[pkg] = "not installed"
    return out


def sweep_definition_text(cfg: SweepConfig) -> str:
    """The convergence definition in words (stored in the file and printed)."""
    c = cfg.convergence
    pos = "|s1|, |y1|" if c["include_s1"] else "|y1|"
    return (f"|θ| ≤ {c['theta_tol']:g} rad and {pos} ≤ {c['pos_tol']:g} m at every sample "
            f"(every {cfg.simulation['dt_save']:g} s) of the last {c['window']:g} s, and no "
            f"NaN/inf; s1 {'counts' if c['include_s1'] else 'does not count'} "
            f"(include_s1 = {'true' if c['include_s1'] else 'false'})")


FLAG = {"flag_values": np.array([0, 1], dtype=np.int8), "flag_meanings": "false true"}
# (long_name, units, extra attributes) of every metric; `energy`'s units depend on the level
_METRIC_ATTRS = {
    "failed": ("trajectory failed: a state or input was NaN or inf at some sample", "1",
               FLAG),
    "converged": ("trajectory converged (see the global attribute convergence_definition)",
                  "1", FLAG),
    "settling_time": ("first sample time after which the convergence tolerance holds until "
                      "t_final", "s",
                      {"comment": "NaN if the tolerance does not hold at t_final or the "
                                  "trajectory failed"}),
    "theta_final": ("heading error theta at t_final, wrapped into (-pi, pi]", "rad", {}),
    "s1_final": ("along-path error s1 at t_final", "m", {}),
    "y1_final": ("cross-track error y1 at t_final", "m", {}),
    "peak_r": ("maximum over the samples of |r| (r_des at the kinematic level, the yaw-rate "
               "state otherwise)", "rad/s", {}),
    "peak_T": ("maximum over the samples and wheels of |T|", "N m",
               {"comment": "NaN at the kinematic level (no torques)"}),
    "peak_V": ("maximum over the samples and wheels of the applied |V|", "V",
               {"comment": "NaN unless level = actuator"}),
    "energy": ("control energy: integral of the squared input norm over [0, t_final], "
               "trapezoid rule on the samples", None, {}),
    "switches": ("number of samples whose PWAPV region differs from the previous sample's",
                 "1", {}),
    "saturation_time": ("time the voltage clip is active: dt_save times the samples before "
                        "t_final at which it is", "s", {}),
}
_ENERGY_INPUT = {"kinematic": "r_des", "dynamic": "(T_R, T_L)", "actuator": "(V_R, V_L)"}
_IC_LONG_NAMES = {"theta": "initial heading error theta(0)",
                  "s1": "initial along-path error s1(0)",
                  "y1": "initial cross-track error y1(0)",
                  "u": "initial forward speed u(0)", "r": "initial yaw rate r(0)"}
# On-disk encoding of each metric: pairs not computed yet hold the fill value, which xarray
# decodes as NaN (the int8 flags and the integer switch count become floats with NaN).
_ENCODING = {"failed": ("int8", -1), "converged": ("int8", -1), "switches": ("int32", -1)}
# bookkeeping of the writer and `--resume`, left out of `open_sweep`'s Dataset
_PRIVATE_VARS = ("chunk_done",)
_PRIVATE_ATTRS = ("pair_order", "chunk_size")


def empty_dataset(cfg: SweepConfig, problem: Problem, artifact_sha: str,
                  f32_report: dict | None):
    """The Dataset of the sweep with every metric at its fill value (decoded: NaN).

    **Arguments:** `cfg`: the config; `problem`: `build_problem(cfg, artifact)`;
    `artifact_sha`: the controller's SHA-256; `f32_report`: `validate_dtype`'s dict or None.

    **Returns:** an `xarray.Dataset` whose variables carry their netCDF encoding (dtype,
    `_FillValue`), ready for `to_netcdf`.
    """
    import xarray as xr

    from ._roc import UNITS

    P, I = problem.profiles.size, len(problem.x0s)
    level = cfg.simulation["level"]
    chunk = cfg.simulation["chunk_size"]
    n_chunks = -(-P * I // chunk)
    data = {k: (("profile", "ic"), np.full((P, I), np.nan)) for k in METRICS}
    data["profile_t"] = (("profile", "knot"), np.asarray(problem.profiles.t))
    data["profile_c"] = (("profile", "knot"), np.asarray(problem.profiles.c))
    data["chunk_done"] = (("chunk",), np.zeros(n_chunks, dtype=np.int8))
    coords = {"profile": problem.profile_ids, "ic": np.arange(I),
              "profile_seed": ("profile", problem.profile_seeds)}
    for k, a in enumerate(problem.ic_names):
        coords[IC_COORDS[a]] = ("ic", problem.ic_points[:, k])
    ds = xr.Dataset(data, coords=coords)
    for k in METRICS:
        long_name, units, extra = _METRIC_ATTRS[k]
        if k == "energy":
            units = ENERGY_UNITS[level]
            long_name = f"{long_name}, of the input {_ENERGY_INPUT[level]} (level {level})"
        ds[k].attrs.update({"long_name": long_name, "units": units, **extra})
        dtype, fill = _ENCODING.get(k, ("float64", np.nan))
        ds[k].encoding.update({"dtype": dtype, "_FillValue": fill})
    for a in problem.ic_names:
        ds[IC_COORDS[a]].attrs.update({"long_name": _IC_LONG_NAMES[a], "units": UNITS[a]})
    fixed = {
        "profile": ("profile id (the index along the profile dimension)", "1"),
        "ic": ("initial-condition id (the index along the ic dimension)", "1"),
        "profile_seed": ("seed of the random profile; -1 for a thesis or constant profile",
                         "1"),
        "profile_t": ("knot times of the piecewise-linear curvature profile", "s"),
        "profile_c": ("curvature of the profile at its knots", "1/m"),
        "chunk_done": ("chunk written flag (bookkeeping of pwapv sweep --resume)", "1"),
    }
    for k, (long_name, units) in fixed.items():
        ds[k].attrs.update({"long_name": long_name, "units": units})
        ds[k].encoding["_FillValue"] = None  # never missing
    for k in ds.coords:
        ds[k].encoding["_FillValue"] = None
    c = cfg.convergence
    ds.attrs.update({
        "Conventions": "CF-1.10",
        "title": "pwapv sweep: closed-loop metrics over initial conditions x profiles",
        "source": "pwapv sweep (pwapv-jax); pwapv_jax.open_sweep reads it",
        "complete": np.int8(0),
        "level": level,
        "config": cfg.to_json(),
        "artifact_sha256": artifact_sha,
        "versions": json.dumps(_versions(), sort_keys=True),
        "convergence_definition": sweep_definition_text(cfg),
        "convergence_theta_tol": float(c["theta_tol"]),
        "convergence_pos_tol": float(c["pos_tol"]),
        "convergence_window": float(c["window"]),
        "convergence_include_s1": np.int8(c["include_s1"]),
        "metric_sample_interval": float(cfg.simulation["dt_save"]),
        "t_final": float(cfg.simulation["t_final"]),
        "pair_order": "profile-major: flat pair index = profile * n_ic + ic; chunk j holds "
                      "flat pairs [j*chunk_size, (j+1)*chunk_size)",
        "chunk_size": int(chunk),
        "float32_validation": json.dumps(f32_report, sort_keys=True) if f32_report else "",
    })
    return ds


# ---- the file ----------------------------------------------------------------------------
class SweepFile:
    """Open results file; writes one chunk's values in place and marks it done."""

    def __init__(self, path: Path, n_ic: int, chunk_size: int):
        import h5netcdf

        self.path = path
        self.n_ic = n_ic
        self.chunk_size = chunk_size
        self.f = h5netcdf.File(path, "r+")

    def write_chunk(self, j: int, start: int, values: dict[str, np.ndarray]) -> None:
        n = len(next(iter(values.values())))
        flat = np.arange(start, start + n)
        prof, ic = flat // self.n_ic, flat % self.n_ic
        for p in np.unique(prof):
            sel = prof == p
            lo, hi = int(ic[sel][0]), int(ic[sel][-1]) + 1
            for k in METRICS:
                v = values[k][sel]
                if k in _ENCODING:  # raw writes: the on-disk integer type, never the fill
                    v = v.astype(_ENCODING[k][0])
                self.f.variables[k][int(p), lo:hi] = v
        self.f.flush()  # data first, then the flag: a flag never claims unwritten data
        self.f.variables["chunk_done"][j] = 1
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def _mark_complete(path: Path) -> bool:
    """Set the `complete` attribute to 1 if every chunk is done; return whether it is.

    The attribute is overwritten in place (`h5py` `modify`: same type and shape), so the file
    layout is the same whether the sweep ran at once or was resumed.
    """
    import h5py

    with h5py.File(path, "r+") as f:
        done = bool(np.all(f["chunk_done"][:] == 1))
        if done:
            f.attrs.modify("complete", np.array([1], dtype=np.int8))
    return done


def _check_resume(path: Path, cfg: SweepConfig, sha: str, n_chunks: int) -> np.ndarray:
    """Check that `path` continues this sweep; return its `chunk_done` flags (read-only)."""
    import h5netcdf

    try:
        with h5netcdf.File(path, "r") as f:
            attrs = dict(f.attrs)
            done = np.asarray(f.variables["chunk_done"][:]).astype(bool)
    except (OSError, KeyError) as err:
        raise SweepInputError(f"--resume: cannot read '{path}' as a sweep file: {err}") from None
    if "complete" not in attrs:
        raise SweepInputError(f"--resume: '{path}' is a sweep file of an older format (no "
                              f"'complete' attribute; unfinished pairs would read as False); "
                              f"start a new file with another --out")
    if attrs.get("artifact_sha256") != sha:
        raise SweepInputError(f"--resume: '{path}' was made with controller sha256 "
                              f"{attrs.get('artifact_sha256')}, not {sha}; use the same "
                              f"--controller or a new --out")
    old = json.loads(attrs.get("config", "{}"))
    new = json.loads(cfg.to_json())
    if old != new:
        diffs = [f"[{s}] {k}: {old.get(s, {}).get(k)!r} in the file, {new[s].get(k)!r} now"
                 for s in new for k in sorted(set(new[s]) | set(old.get(s, {})))
                 if old.get(s, {}).get(k) != new[s].get(k)]
        raise SweepInputError(f"--resume: the config differs from the one '{path}' was started "
                              f"with: {'; '.join(diffs)}")
    if done.shape != (n_chunks,):
        raise SweepInputError(f"--resume: '{path}' has {done.size} chunks, expected {n_chunks} for "
                              f"this config")
    return done


def open_sweep(path: str | Path, complete: bool = False):
    """Read a `pwapv sweep` results file into memory as an `xarray.Dataset`.

    Pairs not computed yet (an interrupted sweep) are NaN in every metric, `failed` and
    `converged` included (decoded from the file's fill values: the flags read as 0.0 / 1.0 /
    NaN, `switches` as a float count or NaN). The bookkeeping of the writer is left out: the
    `chunk_done` variable (and its `chunk` dimension) and the `pair_order` and `chunk_size`
    attributes; open the file with xarray or h5netcdf directly to see them. The variables and
    attributes are described in `docs/sweep-file.md`.

    **Arguments:**

    - `path`: the netCDF file written by `pwapv sweep` (or `pwapv_jax.sweep`).
    - `complete`: if True, refuse an incomplete file instead of warning.

    **Returns:** the Dataset (dims `profile`, `ic`, `knot`), loaded, with the file closed.

    **Raises:** `ValueError` if the file is not a sweep file of this format, or if it is
    incomplete and `complete` is True. **Warns:** `UserWarning` on an incomplete file, with
    the number of finished pairs.
    """
    import xarray as xr

    path = Path(path)
    try:
        ds = xr.load_dataset(path, engine="h5netcdf")
    except (OSError, ValueError) as err:
        raise SweepInputError(f"open_sweep: cannot read '{path}' as netCDF: {err}") from None
    if "chunk_done" not in ds or "complete" not in ds.attrs or "failed" not in ds:
        raise SweepInputError(f"open_sweep: '{path}' is not a pwapv sweep file of this format "
                              f"(expected a 'complete' attribute and 'chunk_done', 'failed' "
                              f"variables)")
    n_pairs = int(ds.sizes["profile"] * ds.sizes["ic"])
    chunk = int(ds.attrs["chunk_size"])
    done = ds["chunk_done"].values == 1
    finished = int(sum(min(chunk, n_pairs - j * chunk) for j in np.flatnonzero(done)))
    is_complete = bool(ds.attrs["complete"]) and bool(done.all())
    ds = ds.drop_vars(list(_PRIVATE_VARS))
    for key in _PRIVATE_ATTRS:
        ds.attrs.pop(key, None)
    if not is_complete:
        message = (f"'{path}' is an incomplete sweep: {finished:,} of {n_pairs:,} pairs "
                   f"finished ({int(done.sum())} of {done.size} chunks); the other pairs are "
                   f"NaN. Continue it with `pwapv sweep ... --out {path} --resume`")
        if complete:
            raise SweepInputError(f"open_sweep: {message}")
        warnings.warn(message, UserWarning, stacklevel=2)
    return ds


def _traj_rate_column():
    """A rich progress column: trajectories per second (rich's windowed speed estimate)."""
    from rich.progress import ProgressColumn
    from rich.text import Text

    class TrajRate(ProgressColumn):
        def render(self, task):
            speed = task.finished_speed or task.speed
            return Text("-- traj/s" if speed is None else f"{speed:,.0f} traj/s")

    return TrajRate()


def sweep(cfg: SweepConfig, artifact: dict, artifact_sha: str, out: str | Path, *,
          resume: bool = False, progress: bool = True, on_chunk=None, mesh=None) -> Path:
    """Run (or resume) a sweep and write `out`.

    **Arguments:**

    - `cfg`: the validated config; `artifact`: the controller dict; `artifact_sha`: its hash.
    - `out`: netCDF path; must not exist unless `resume`.
    - `resume`: continue a file made with the same config and controller.
    - `progress`: show a rich progress bar (trajectories/s, ETA) on stderr.
    - `on_chunk`: optional callback `(chunk_number)` after a chunk is safely written (tests
      use it to interrupt).
    - `mesh`: a device mesh; default from `[simulation] sharding` ("auto": all devices when
      there are several).

    The file's `complete` attribute becomes 1 once every chunk is written; read the file with
    `open_sweep`.

    **Returns:** the path written. **Raises:** `ValueError` for a bad setup, including
    float64 (the default, and needed to validate float32) while JAX's x64 mode is off.
    """
    import jax

    from ._evaluate import check_dtype, evaluate, validate_dtype
    from ._sharding import make_mesh

    out = Path(out)
    if out.parent and not out.parent.exists():
        raise SweepInputError(f"--out: folder '{out.parent}' does not exist")
    if out.exists() and not resume:
        raise SweepInputError(f"--out: '{out}' exists; pass --resume to continue it or choose "
                              f"another file")
    if resume and not out.exists():
        raise SweepInputError(f"--resume: '{out}' does not exist; run without --resume first")
    s = cfg.simulation
    check_dtype("float64")  # before the file exists: float32 runs are validated in float64
    problem = build_problem(cfg, artifact)
    P, I = problem.profiles.size, len(problem.x0s)
    flat_x0 = np.tile(problem.x0s, (P, 1))
    pidx = np.repeat(np.arange(P), I)
    if mesh is None and s["sharding"] == "auto" and len(jax.devices()) > 1:
        mesh = make_mesh()
    writer = jax.process_index() == 0
    n_chunks = -(-P * I // s["chunk_size"])
    done = np.zeros(n_chunks, bool)
    if resume:  # every process reads the flags (the file must be on a shared filesystem)
        done = _check_resume(out, cfg, artifact_sha, n_chunks)
    else:
        f32 = None
        if s["dtype"] == "float32":
            f32 = validate_dtype(problem.loop, problem.profiles, flat_x0, pidx,
                                 problem.settings, subset=cfg.validation["float32_subset"],
                                 chunk_size=min(cfg.validation["float32_subset"], 256))
            if f32["converged_agreement"] < 1.0:
                warnings.warn(f"float32 and float64 disagree on 'converged' for "
                              f"{100 * (1 - f32['converged_agreement']):.1f} % of the "
                              f"validation subset; consider dtype = \"float64\"",
                              UserWarning, stacklevel=2)
        if writer:
            ds = empty_dataset(cfg, problem, artifact_sha, f32)
            ds.to_netcdf(out, engine="h5netcdf")
    if jax.process_count() > 1:  # pragma: no cover - tested in a subprocess pair
        from jax.experimental import multihost_utils

        # nobody reads the file once process 0 opens it for writing (HDF5 locks it)
        multihost_utils.sync_global_devices("pwapv sweep: file ready")
    f = SweepFile(out, I, s["chunk_size"]) if writer else None
    try:
        todo = [j for j in range(len(done)) if not done[j]]
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        total = P * I
        finished = int(sum(min(s["chunk_size"], total - j * s["chunk_size"])
                           for j in range(len(done)) if done[j]))
        with Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(), _traj_rate_column(),
                      TextColumn("ETA"), TimeRemainingColumn(), TimeElapsedColumn(),
                      disable=not progress, transient=False) as bar:
            task = bar.add_task("sweep", total=total, completed=finished)

            def chunk_done(j, start, values):
                if f is not None:
                    f.write_chunk(j, start, values)
                bar.advance(task, len(values["failed"]))
                if on_chunk is not None:
                    on_chunk(j)

            evaluate(problem.loop, problem.profiles, flat_x0, pidx, problem.settings,
                     chunk_size=s["chunk_size"], dtype=s["dtype"], mesh=mesh,
                     on_chunk=chunk_done, chunks=todo)
    finally:
        if f is not None:
            f.close()
    if writer:
        _mark_complete(out)
    return out

"""`pwapv sweep`: batched evaluation over initial conditions × profiles, into one netCDF file.

The results are an xarray Dataset with dims `profile` and `ic` (one value per pair and
metric, see `_evaluate`), coordinates for the initial values and the profile ids, the
profiles' knots, and attributes holding the config, the artifact's SHA-256 and package
versions. The file is created whole at the start (every variable written with its fill
value, so HDF5 allocates all storage at once), then each finished chunk's values are
written in place, its `chunk_done` flag set, and the file flushed. No metadata changes after
creation, so an interruption (Ctrl-C, a kill) loses at most the chunk being computed, and
`--resume` recomputes exactly the chunks not marked done: the final file is byte-for-byte
the file of an uninterrupted run (tests/test_sweep.py checks it).

The TOML config is documented in `experiments/sweep.toml`.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pwapv_contract import read_file

from ._evaluate import DTYPES, METRICS


LEVELS = ("kinematic", "dynamic", "actuator")
DERIVATIVES = ("thesis", "exact")
SAMPLINGS = ("grid", "sobol")
PROFILE_KINDS = ("random", "thesis", "constant")
SHARDING = ("auto", "none")
# coordinate name of each initial-condition axis in the results file
IC_COORDS = {"theta": "theta0", "s1": "s1_0", "y1": "y1_0", "u": "u0", "r": "r0"}
# RK4's real stability interval is |λ·dt| ≤ 2.785; while the voltage clip is active the
# motor's electrical pole λ = −R_a/L_a is no longer cancelled.
RK4_REAL_STABILITY = 2.785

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
    },
    "convergence": {
        "theta_tol": ((int, float), 0.05), "pos_tol": ((int, float), 0.02),
        "window": ((int, float), 20.0), "include_s1": (bool, True),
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


def _err(section: str, key: str, value: Any, allowed: str) -> ValueError:
    return ValueError(f"sweep config: [{section}] {key} = {value!r}: expected {allowed}")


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
            raise ValueError(f"sweep config: expected a table, found {type(raw).__name__}")
        for section in raw:
            if section not in _SCHEMA:
                raise ValueError(f"sweep config: unknown section [{section}]; expected one of "
                                 f"{', '.join(f'[{s}]' for s in _SCHEMA)}")
        out = {}
        for section, keys in _SCHEMA.items():
            given = raw.get(section, {})
            if not isinstance(given, dict):
                raise _err(section, "(section)", given, "a table")
            for key in given:
                if key not in keys:
                    raise ValueError(f"sweep config: unknown key [{section}] {key!r}; "
                                     f"expected one of {', '.join(keys)}")
            sec = {}
            for key, (types, default) in keys.items():
                if key not in given:
                    if default is ...:
                        raise ValueError(f"sweep config: [{section}] {key} is required")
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
                             ("dtype", DTYPES), ("sharding", SHARDING)):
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
        ratio = s["dt_save"] / s["dt"]
        if round(ratio) < 1 or abs(round(ratio) - ratio) > 1e-9 * ratio:
            raise _err("simulation", "dt", s["dt"], f"a step that divides dt_save = "
                       f"{s['dt_save']}")
        ratio = s["t_final"] / s["dt_save"]
        if round(ratio) < 1 or abs(round(ratio) - ratio) > 1e-9 * ratio:
            raise _err("simulation", "dt_save", s["dt_save"], f"an interval that divides "
                       f"t_final = {s['t_final']}")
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
            raise ValueError("sweep config: [initial_conditions] give both u and r or neither")
        axes = [a for a in ("theta", "s1", "y1", "u", "r") if a in ic]
        if ic["sampling"] == "grid":
            counts = ic.get("counts")
            if counts is None or "n" in ic:
                raise ValueError("sweep config: [initial_conditions] sampling = \"grid\" needs "
                                 f"counts = {{ {', '.join(f'{a} = ...' for a in axes)} }} "
                                 "(and no n)")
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
                raise ValueError("sweep config: [initial_conditions] sampling = \"sobol\" needs "
                                 "n = <a power of two> (and no counts)")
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
    return SweepConfig.from_dict(read_file(path, "sweep config", fmt="toml"))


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

    @property
    def n_pairs(self) -> int:
        return self.profiles.size * len(self.x0s)


def build_problem(cfg: SweepConfig, artifact: dict) -> Problem:
    """The closed loop, profiles, initial conditions and settings of a config."""
    import jax.numpy as jnp

    from ._closed_loop import ClosedLoop
    from ._controller import PWAPVController
    from ._evaluate import EvalSettings, stack_profiles
    from ._model import Plant
    from ._paths import CurvatureProfile
    from ._roc import ic_grid, ic_sobol, random_profiles, to_state_x0
    from ._scenario import thesis_profile

    s, c, ic, p = cfg.simulation, cfg.convergence, cfg.initial_conditions, cfg.profiles
    plant = Plant.from_artifact(artifact)
    if "saturation" in s:
        limit = RK4_REAL_STABILITY * float(plant.L_a) / float(plant.R_a)
        if s["dt"] > limit:
            raise _err("simulation", "dt", s["dt"], f"dt <= {limit:.3g} s with saturation on "
                       f"(while clipped, the motor pole R_a/L_a = "
                       f"{float(plant.R_a / plant.L_a):.3g} 1/s is not cancelled; RK4 is "
                       f"stable only for dt·R_a/L_a <= {RK4_REAL_STABILITY})")
    loop = ClosedLoop.build(PWAPVController.from_artifact(artifact), plant, s["level"],
                            s["derivatives"], k_vel=s.get("k_vel"),
                            k_torque=s.get("k_torque"), v_max=s.get("saturation"))
    settings = EvalSettings.make(s["t_final"], s["dt"], s["dt_save"], c["theta_tol"],
                                 c["pos_tol"], c["window"], c["include_s1"])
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
    return (f"|θ| ≤ {c['theta_tol']:g} rad and {pos} ≤ {c['pos_tol']:g} m at every sample of "
            f"the last {c['window']:g} s, and no NaN/inf")


def empty_dataset(cfg: SweepConfig, problem: Problem, artifact_sha: str,
                  f32_report: dict | None):
    """The Dataset of the sweep with every metric at its fill value (NaN, False, −1)."""
    import xarray as xr

    P, I = problem.profiles.size, len(problem.x0s)
    chunk = cfg.simulation["chunk_size"]
    n_chunks = -(-P * I // chunk)
    data = {}
    for k in METRICS:
        if k in ("failed", "converged"):
            arr = np.zeros((P, I), dtype=bool)
        elif k == "switches":
            arr = np.full((P, I), -1, dtype=np.int64)
        else:
            arr = np.full((P, I), np.nan)
        data[k] = (("profile", "ic"), arr)
    data["profile_t"] = (("profile", "knot"), np.asarray(problem.profiles.t))
    data["profile_c"] = (("profile", "knot"), np.asarray(problem.profiles.c))
    data["chunk_done"] = (("chunk",), np.zeros(n_chunks, dtype=np.int8))
    coords = {"profile": problem.profile_ids, "ic": np.arange(I),
              "profile_seed": ("profile", problem.profile_seeds)}
    for k, a in enumerate(problem.ic_names):
        coords[IC_COORDS[a]] = ("ic", problem.ic_points[:, k])
    ds = xr.Dataset(data, coords=coords)
    units = {"settling_time": "s", "saturation_time": "s", "peak_r": "rad/s",
             "peak_T": "N m", "peak_V": "V", "theta0": "rad", "s1_0": "m", "y1_0": "m",
             "u0": "m/s", "r0": "rad/s", "profile_t": "s", "profile_c": "1/m"}
    for k, u in units.items():
        if k in ds.variables:
            ds[k].attrs["units"] = u
    ds.attrs.update({
        "title": "pwapv sweep: closed-loop metrics over initial conditions x profiles",
        "config": cfg.to_json(),
        "artifact_sha256": artifact_sha,
        "versions": json.dumps(_versions(), sort_keys=True),
        "convergence_definition": sweep_definition_text(cfg),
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
                if k in ("failed", "converged"):
                    v = v.astype(np.int8)
                self.f.variables[k][int(p), lo:hi] = v
        self.f.flush()  # data first, then the flag: a flag never claims unwritten data
        self.f.variables["chunk_done"][j] = 1
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def _check_resume(path: Path, cfg: SweepConfig, sha: str, n_chunks: int) -> np.ndarray:
    """Check that `path` continues this sweep; return its `chunk_done` flags (read-only)."""
    import h5netcdf

    try:
        with h5netcdf.File(path, "r") as f:
            attrs = dict(f.attrs)
            done = np.asarray(f.variables["chunk_done"][:]).astype(bool)
    except (OSError, KeyError) as err:
        raise ValueError(f"--resume: cannot read '{path}' as a sweep file: {err}") from None
    if attrs.get("artifact_sha256") != sha:
        raise ValueError(f"--resume: '{path}' was made with controller sha256 "
                         f"{attrs.get('artifact_sha256')}, not {sha}; use the same --controller "
                         f"or a new --out")
    old = json.loads(attrs.get("config", "{}"))
    new = json.loads(cfg.to_json())
    if old != new:
        diffs = [f"[{s}] {k}: {old.get(s, {}).get(k)!r} in the file, {new[s].get(k)!r} now"
                 for s in new for k in sorted(set(new[s]) | set(old.get(s, {})))
                 if old.get(s, {}).get(k) != new[s].get(k)]
        raise ValueError(f"--resume: the config differs from the one '{path}' was started "
                         f"with: {'; '.join(diffs)}")
    if done.shape != (n_chunks,):
        raise ValueError(f"--resume: '{path}' has {done.size} chunks, expected {n_chunks} for "
                         f"this config")
    return done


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

    **Returns:** the path written. **Raises:** `ValueError` for a bad setup.
    """
    import jax

    from ._evaluate import evaluate, validate_dtype
    from ._sharding import make_mesh

    out = Path(out)
    if out.parent and not out.parent.exists():
        raise ValueError(f"--out: folder '{out.parent}' does not exist")
    if out.exists() and not resume:
        raise ValueError(f"--out: '{out}' exists; pass --resume to continue it or choose "
                         f"another file")
    if resume and not out.exists():
        raise ValueError(f"--resume: '{out}' does not exist; run without --resume first")
    problem = build_problem(cfg, artifact)
    s = cfg.simulation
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
                print(f"pwapv sweep: warning: float32 and float64 disagree on 'converged' for "
                      f"{100 * (1 - f32['converged_agreement']):.1f} % of the validation "
                      f"subset; consider dtype = \"float64\"", file=sys.stderr)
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
    return out

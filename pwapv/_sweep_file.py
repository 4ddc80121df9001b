"""The `pwapv sweep` results file: its netCDF layout, writing it chunk by chunk, reading it.

The results are a CF-conventions netCDF file (read it with `open_sweep`): dims `profile` and
`ic` (one value per pair and metric, see `pwapv_jax.evaluate`), coordinates for the initial
values and the profile ids, the profiles' knots, and attributes holding the config, the
convergence definition, the artifact's SHA-256 and package versions; every variable and
attribute is described, with units, in `docs/sweep-file.md`.

The file is created whole (`empty_dataset`, `create_file`: every variable written with its
fill value, so HDF5 allocates all storage at once; a pair not computed yet reads as NaN in the
float metrics, False in the flags and in its `finished` flag), then each finished chunk's
values are written in place, then its pairs' `finished` flags and its `chunk_done` flag
(`SweepFile`); the only metadata changes after creation are the `complete` attribute
(`mark_complete`) and, on a resume, a line appended to `history` (`SweepFile.append_history`).
`check_resume` reads what a file to be resumed holds. How a run uses them (the temporary
name, the lock, `--resume`) is `pwapv._sweep_run`'s.
"""

from __future__ import annotations

import json
import shlex
import sys
import warnings
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from pwapv_contract import STATE_UNITS
from pwapv_contract._lock import atomic_output
from pwapv_jax._evaluate import ENERGY_UNITS, METRICS
from pwapv_jax._perturb import (
    FIELDS as PERTURBATION_FIELDS,
    MISMATCH_PARAMS,
    NOISE_CHANNELS,
    TORQUE_FIELDS,
)
from pwapv_jax._sweep import NOISE_KEYS, SweepInputError

from ._sweep_config import RANGE_KEYS, sweep_definition_text, SweepConfig


# One name per quantity: the config's axis names (`[initial_conditions]` keys,
# `pwapv_contract.IC_AXES`), "_0" for the initial value (the file's coordinates), "_final"
# for the value at t_final.
IC_COORDS = {"theta": "theta_0", "s1": "s1_0", "y1": "y1_0", "u": "u_0", "r": "r_0"}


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


FLAG = {"flag_values": np.array([0, 1], dtype=np.int8), "flag_meanings": "false true"}
# the metrics that are flags: int8 0/1 on disk, no fill value, decoded as bool
FLAG_METRICS = ("failed", "converged")
# what NaN means in a float metric of a finished pair (NaN where `finished` is false: not
# computed yet)
_NAN_FAILED = "or the trajectory failed (a failed pair keeps its metrics as computed)"
_NAN_MEANS = {
    "settling_time": "the tolerance does not hold at t_final (not converged) " + _NAN_FAILED,
    "peak_T": "the level is kinematic (no torques) " + _NAN_FAILED,
    "peak_V": "the level is not actuator (no voltages) " + _NAN_FAILED,
}
REFERENCES = ("S. LeBel, Path Following Control of Wheeled Mobile Robots Combining "
              "Piecewise-Affine, Linear Parameter-Varying, and Backstepping Theories, M.A.Sc. "
              "thesis, Concordia University, Montreal, 2007")
# (long_name, units, extra attributes) of every metric; `energy`'s units depend on the level
_METRIC_ATTRS = {
    "failed": ("trajectory failed: a state or input was NaN or inf at some sample", "1",
               FLAG),
    "converged": ("trajectory converged (see the global attribute convergence_definition)",
                  "1", FLAG),
    "settling_time": ("first sample time after which the convergence tolerance holds until "
                      "t_final", "s", {}),
    "theta_final": ("heading error theta at t_final, wrapped into (-pi, pi]", "rad", {}),
    "s1_final": ("along-path error s1 at t_final", "m", {}),
    "y1_final": ("cross-track error y1 at t_final", "m", {}),
    "peak_r": ("maximum over every integration step (each step's start and t_final, not only "
               "the samples) of |r| (the applied r_des at the kinematic level, the yaw-rate "
               "state otherwise)", "rad/s", {}),
    "peak_T": ("maximum over every integration step (each step's start and t_final) and the "
               "wheels of |T|", "N m", {}),
    "peak_V": ("maximum over every integration step (each step's start and t_final) and the "
               "wheels of the applied |V| (under control_rate the command held over the step)",
               "V", {}),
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
# On-disk encoding of the non-float metrics (the flags aside): pairs not computed yet hold the
# fill value, which xarray decodes as NaN (the integer switch count becomes a float).
_ENCODING = {"switches": ("int32", -1)}
# bookkeeping of the writer and `--resume`, left out of `open_sweep`'s Dataset
_PRIVATE_VARS = ("chunk_done",)
_PRIVATE_ATTRS = ("pair_order", "chunk_size")


def _utc_now() -> str:
    """The current UTC time, ISO 8601 to the second ("2026-01-31T12:00:00Z")."""
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def default_command() -> str:
    """The command line of this process, as `history` records it when no command is given."""
    argv = list(sys.argv) or [""]
    # "-c" or "" for `python -c` and the interactive interpreter
    head = ["python", argv[0]] if argv[0] in ("-c", "") else [Path(argv[0]).name]
    return shlex.join([h for h in head if h] + argv[1:])


def history_line(command: str | None, when: str | None = None) -> str:
    """One line of the `history` attribute (CF): "<ISO 8601 UTC time>: <command>".

    **Arguments:** `command`: the command that wrote the file (None: this process's
    `sys.argv`); `when`: the ISO 8601 time (None: now).
    """
    return f"{when or _utc_now()}: {command or default_command()}"


def empty_dataset(cfg: SweepConfig, problem, artifact_sha: str,
                  f32_report: dict | None, command: str | None = None):
    """The Dataset of the sweep with every metric at its fill value (decoded: NaN; the flags
    False) and every `finished` flag False.

    **Arguments:** `cfg`: the config; `problem`: `build_problem(cfg, artifact)`;
    `artifact_sha`: the controller's SHA-256; `f32_report`: `validate_dtype`'s dict or None;
    `command`: the command line recorded in `history` (None: this process's `sys.argv`).

    **Returns:** an `xarray.Dataset` whose variables carry their netCDF encoding (dtype,
    `_FillValue`), ready for `to_netcdf`.
    """
    import xarray as xr

    P, I = problem.profiles.size, len(problem.x0s)
    n_chunks = -(-P * I // cfg.simulation["chunk_size"])
    data = {k: (("profile", "ic"), np.zeros((P, I), bool) if k in FLAG_METRICS
                else np.full((P, I), np.nan)) for k in METRICS}
    data["finished"] = (("profile", "ic"), np.zeros((P, I), bool))
    data["profile_t"] = (("profile", "knot"), np.asarray(problem.profiles.t))
    data["profile_c"] = (("profile", "knot"), np.asarray(problem.profiles.c))
    data["chunk_done"] = (("chunk",), np.zeros(n_chunks, dtype=np.int8))
    coords = {"profile": problem.profile_ids, "ic": np.arange(I),
              "profile_seed": ("profile", problem.profile_seeds)}
    for k, a in enumerate(problem.ic_names):
        coords[IC_COORDS[a]] = ("ic", problem.ic_points[:, k])
    ds = xr.Dataset(data, coords=coords)
    if problem.perturbations is not None:
        _add_perturbation_vars(ds, cfg, problem.perturbations, P, I)
    _describe(ds, cfg, problem.ic_names, artifact_sha, f32_report)
    when = _utc_now()
    ds.attrs.update({"date_created": when, "history": history_line(command, when),
                     "references": REFERENCES})
    return ds


def _describe_metric(ds, k: str, level: str) -> None:
    """Long name, units, comment and netCDF encoding of metric `k`, set on `ds` in place."""
    long_name, units, extra = _METRIC_ATTRS[k]
    if k == "energy":
        units = ENERGY_UNITS[level]
        long_name = f"{long_name}, of the input {_ENERGY_INPUT[level]} (level {level})"
    if k in FLAG_METRICS:
        # bool data: xarray stores int8 with the attribute dtype = "bool" and decodes it back
        # to bool; a fill value would make it decode to float, so there is none
        comment = "false in a pair not computed yet (finished = false)"
        ds[k].encoding["_FillValue"] = None
    elif k in _ENCODING:
        dtype, fill = _ENCODING[k]
        comment = f"{fill} (the _FillValue, decoded as NaN) in a pair not computed yet"
        ds[k].encoding.update({"dtype": dtype, "_FillValue": fill})
    else:
        why = _NAN_MEANS.get(k, "the trajectory failed (a failed pair keeps its metrics as "
                                "computed)")
        comment = (f"NaN (the _FillValue) in a pair not computed yet (finished = false); in a "
                   f"finished pair NaN means {why}")
        ds[k].encoding.update({"dtype": "float64", "_FillValue": np.nan})
    ds[k].attrs.update({"long_name": long_name, "units": units, **extra, "comment": comment})


def _describe(ds, cfg: SweepConfig, ic_names, artifact_sha: str,
              f32_report: dict | None) -> None:
    """The text of the sweep file, set on `ds` in place: every variable's long name, units
    and netCDF encoding, and the global attributes (config, definitions, provenance)."""
    level = cfg.simulation["level"]
    for k in METRICS:
        _describe_metric(ds, k, level)
    ds["finished"].attrs.update({
        "long_name": "pair finished: its metrics are computed and written", "units": "1",
        **FLAG, "comment": "set for each pair once its chunk's values are in the file; "
                           "false pairs of an interrupted sweep are computed by --resume"})
    for a in ic_names:
        ds[IC_COORDS[a]].attrs.update({"long_name": _IC_LONG_NAMES[a], "units": STATE_UNITS[a]})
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
    for k in ("finished", *ds.coords):
        ds[k].encoding["_FillValue"] = None
    c = cfg.convergence
    ds.attrs.update({
        "Conventions": "CF-1.10",
        "title": "pwapv sweep: closed-loop metrics over initial conditions x profiles",
        "source": "pwapv sweep (pwapv-jax); pwapv.open_sweep reads it",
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
        "convergence_heading": c["heading"],
        "metric_sample_interval": float(cfg.simulation["dt_save"]),
        "t_final": float(cfg.simulation["t_final"]),
        "pair_order": "profile-major: flat pair index = profile * n_ic + ic; chunk j holds "
                      "flat pairs [j*chunk_size, (j+1)*chunk_size)",
        "chunk_size": int(cfg.simulation["chunk_size"]),
        "float32_validation": json.dumps(f32_report, sort_keys=True) if f32_report else "",
    })
    return ds


# (long_name, units) of the perturbation fields (`_perturb.FIELDS`; the torque fields per
# wheel, suffixes _R and _L)
_PERTURBATION_ATTRS = {
    **{k: (f"relative error of the simulated {k.replace('_', ' ')} (true = design x (1 + "
           f"error))", "1") for k in MISMATCH_PARAMS},
    "torque_bias": ("constant part of the wheel-torque disturbance", "N m"),
    "torque_amplitude": ("amplitude of the wheel-torque disturbance's sinusoid", "N m"),
    "torque_frequency": ("frequency of the wheel-torque disturbance's sinusoid", "Hz"),
    "torque_phase": ("phase of the wheel-torque disturbance's sinusoid", "rad"),
    "slip": ("lateral slip velocity added to dy1/dt", "m/s"),
    "torque_limit": ("limit of each commanded wheel torque (inf: none)", "N m"),
}
_WHEEL = {"R": "right", "L": "left"}


def _add_perturbation_vars(ds, cfg: SweepConfig, pert, P: int, I: int) -> None:
    """The variables `perturbation_<field>` (dims profile, ic) of the `[perturbation]` keys
    given, as simulated for each pair: the drawn mismatch errors, slip and torque biases
    included; the speed profile's knots and, with noise on, each pair's noise key."""
    rows, q = pert.as_rows(), cfg.perturbation
    for key in PERTURBATION_FIELDS:
        drawn = key in RANGE_KEYS and RANGE_KEYS[key][0] in q  # U[<key>_min, <key>_max]
        if key not in q and not drawn:
            continue
        long_name, units = _PERTURBATION_ATTRS[key]
        names = ([(f"{key}_{w}", f"{long_name}, {_WHEEL[w]} wheel") for w in "RL"]
                 if key in TORQUE_FIELDS else [(key, long_name)])
        for name, text in names:
            var = f"perturbation_{name}"
            ds[var] = (("profile", "ic"), np.asarray(rows[name], float).reshape(P, I))
            if drawn:
                lo, hi = RANGE_KEYS[key]
                comment = (f"drawn per pair{' and wheel' if key in TORQUE_FIELDS else ''} "
                           f"from U[{lo}, {hi}] (the config's perturbation.{lo}, "
                           f"perturbation.{hi}), seeded by perturbation.seed")
            elif key in MISMATCH_PARAMS and q.get("distribution") == "uniform":
                comment = ("drawn per pair from U[-w, w], w = the config's value, seeded by "
                           "perturbation.seed")
            else:
                comment = "the config's value, the same for every pair"
            ds[var].attrs.update({"long_name": text, "units": units, "comment": comment})
            ds[var].encoding["_FillValue"] = None  # known for every pair at creation
    _add_sampling_vars(ds, cfg, pert, P, I)
    if pert.varying_speed:  # the speed profile u_des(t) of each pair, at its knots
        ds["perturbation_speed_t"] = (("speed_knot",), np.asarray(pert.speed_t[0], float))
        ds["perturbation_speed_u"] = (("profile", "ic", "speed_knot"), np.asarray(
            pert.speed_u, float).reshape(P, I, -1))
        ds["perturbation_speed_t"].attrs.update({"long_name": "knot times of the desired "
                                                 "speed profile u_des(t)", "units": "s"})
        ds["perturbation_speed_u"].attrs.update({
            "long_name": "desired speed u_des at the knots (linear between them)",
            "units": "m/s", "comment": "drawn per pair (perturbation.speed_min, speed_max, "
            "speed_rate, speed_pieces), seeded by perturbation.seed"})
        for var in ("perturbation_speed_t", "perturbation_speed_u"):
            ds[var].encoding["_FillValue"] = None
    if pert.noisy:  # the key each pair's noise samples are folded from
        var = "perturbation_noise_key"
        ds[var] = (("profile", "ic", "key_word"), np.asarray(pert.noise_key, np.uint32)
                   .reshape(P, I, 2))
        ds[var].attrs.update({
            "long_name": "jax.random key of the pair's measurement noise (sample k is "
                         "std * normal(fold_in(key, k)))", "units": "1",
            "comment": "fold_in(PRNGKey(perturbation.seed), flat pair index)"})
        ds[var].encoding["_FillValue"] = None


def _add_sampling_vars(ds, cfg: SweepConfig, pert, P: int, I: int) -> None:
    """The variables of the noise and zero-order-hold keys given (dims profile, ic), as each
    pair ran: `perturbation_noise_<channel>` (the standard deviation; `noise_torque` as
    `_R`, `_L` on the channels T_R, T_L), `perturbation_noise_rate` (with noise on) and
    `perturbation_control_rate` (with the hold on) [Hz] and `perturbation_control_delay`
    [samples] (where the config gives it), read from the pairs' own
    `Perturbation` arrays (1/period for the rates), so a study's levels are in each file."""
    q = cfg.perturbation
    std = np.asarray(pert.noise_std, float)
    out = []
    for ch, units in NOISE_KEYS.items():
        if f"noise_{ch}" not in q:
            continue
        text = f"standard deviation of the measurement noise on {ch} (what the laws read)"
        if ch == "torque":
            out += [(f"noise_torque_{w}", std[:, NOISE_CHANNELS.index(f"T_{w}")],
                     f"{text}, {_WHEEL[w]} wheel", units) for w in "RL"]
        else:
            out.append((f"noise_{ch}", std[:, NOISE_CHANNELS.index(ch)], text, units))
    if pert.noisy:
        out.append(("noise_rate", 1.0 / np.asarray(pert.noise_period, float),
                    "noise samples per second (each held for 1/noise_rate)", "Hz"))
    if pert.digital:
        out.append(("control_rate", 1.0 / np.asarray(pert.control_period, float),
                    "control rate of the zero-order hold (the law's output held for "
                    "1/control_rate)", "Hz"))
    if "control_delay" in q:
        out.append(("control_delay", np.full(P * I, float(pert.control_delay)),
                    "samples of delay before the held output is applied", "1"))
    for name, values, text, units in out:
        var = f"perturbation_{name}"
        ds[var] = (("profile", "ic"), values.reshape(P, I))
        ds[var].attrs.update({"long_name": text, "units": units,
                              "comment": "the config's value, the same for every pair"})
        ds[var].encoding["_FillValue"] = None  # known for every pair at creation


# ---- the file ----------------------------------------------------------------------------
class SweepFile:
    """Open results file; writes one chunk's values in place and marks its pairs finished and
    the chunk done."""

    def __init__(self, path: Path, n_ic: int, chunk_size: int):
        import h5netcdf

        self.path = path
        self.n_ic = n_ic
        self.chunk_size = chunk_size
        self.f = h5netcdf.File(path, "r+")

    def write_chunk(self, j: int, start: int, values: dict[str, np.ndarray]) -> None:
        n = len(next(iter(values.values())))
        rows = self._rows(start, n)
        for p, lo, hi, sel in rows:
            for k in METRICS:
                v = values[k][sel]
                if k in FLAG_METRICS:  # raw writes: the on-disk integer type
                    v = v.astype(np.int8)
                elif k in _ENCODING:  # never the fill
                    v = v.astype(_ENCODING[k][0])
                self.f.variables[k][p, lo:hi] = v
        self.f.flush()  # data first, then the flags: a flag never claims unwritten data
        if "finished" in self.f.variables:  # absent in a file of an older format
            for p, lo, hi, _ in rows:
                self.f.variables["finished"][p, lo:hi] = np.ones(hi - lo, np.int8)
        self.f.variables["chunk_done"][j] = 1
        self.f.flush()

    def _rows(self, start: int, n: int) -> list[tuple[int, int, int, np.ndarray]]:
        """The flat pairs [start, start + n) as (profile, first ic, last ic + 1, selection
        of the chunk's values) per profile row."""
        flat = np.arange(start, start + n)
        prof, ic = flat // self.n_ic, flat % self.n_ic
        out = []
        for p in np.unique(prof):
            sel = prof == p
            out.append((int(p), int(ic[sel][0]), int(ic[sel][-1]) + 1, sel))
        return out

    def append_history(self, line: str) -> None:
        """Append `line` to the global `history` attribute (CF: one line per run that wrote
        the file; set to `line` in a file of an older format without it)."""
        old = self.f.attrs.get("history", "")
        old = old.decode() if isinstance(old, bytes) else str(old)
        self.f.attrs["history"] = f"{old}\n{line}" if old else line
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def mark_complete(path: Path) -> bool:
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


class NoHeader(Exception):
    """The file is not readable as HDF5 at all: a creation that never finished (a file made
    in place by an older version and killed, or a truncated copy)."""


def check_resume(path: Path, cfg: SweepConfig, sha: str, n_chunks: int) -> np.ndarray:
    """Check that `path` continues this sweep; return its `chunk_done` flags (read-only).

    **Raises:** `NoHeader` when the file cannot be opened as HDF5 (the caller starts afresh);
    `SweepInputError` when it opens but is not this sweep's file.
    """
    import h5netcdf

    try:
        f = h5netcdf.File(path, "r")
    except OSError as err:
        raise NoHeader(str(err)) from None
    try:
        with f:
            attrs = dict(f.attrs)
            names = set(f.variables)
            done = (np.asarray(f.variables["chunk_done"][:]).astype(bool)
                    if "chunk_done" in names else None)
    except OSError as err:
        raise SweepInputError(f"--resume: cannot read '{path}' as a sweep file: {err}") from None
    if done is None or "config" not in attrs:
        # An HDF5 file that is empty, or titled as ours, without the bookkeeping: its
        # creation stopped part-way. Anything else is some other file and is left alone.
        if (not attrs and not names) or str(attrs.get("title", "")).startswith("pwapv sweep"):
            raise NoHeader("the file has no complete header")
        raise SweepInputError(f"--resume: '{path}' is not a pwapv sweep file (no "
                              f"'chunk_done' variable or 'config' attribute); choose another "
                              f"--out")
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

    The flags `failed`, `converged` and `finished` are bool. `finished` is True for the pairs
    computed and written; the others (an interrupted sweep) are NaN in the float metrics and
    `switches` and False in the flags, so select or mask with it (`ds.converged.where(
    ds.finished)`). In a finished pair NaN means "not defined": no settling time (not
    converged), no torque at the kinematic level, or a failed trajectory. A file of an older
    format, without `finished` (its flags stored with the fill value -1), reads the same:
    `finished` is inferred from its `chunk_done` flags and `pair_order` (a pair is finished
    when its chunk is done) and the flags become bool (False where not finished). The
    bookkeeping of the writer is left out: the `chunk_done` variable (and its `chunk`
    dimension) and the `pair_order` and `chunk_size` attributes; open the file with xarray or
    h5netcdf directly to see them. The variables and attributes are described in
    `docs/sweep-file.md`.

    **Arguments:**

    - `path`: the netCDF file written by `pwapv sweep` (or `pwapv.sweep`).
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
    done = ds["chunk_done"].values == 1
    ds = _as_current_format(ds, done)
    n_pairs, finished = int(ds["finished"].size), int(ds["finished"].values.sum())
    is_complete = bool(ds.attrs["complete"]) and bool(done.all())
    ds = ds.drop_vars(list(_PRIVATE_VARS))
    for key in _PRIVATE_ATTRS:
        ds.attrs.pop(key, None)
    if not is_complete:
        message = (f"'{path}' is an incomplete sweep: {finished:,} of {n_pairs:,} pairs "
                   f"finished ({int(done.sum())} of {done.size} chunks); the other pairs are "
                   f"NaN (False in the flags; see `finished`). Continue it with `pwapv sweep "
                   f"... --out {path} --resume`")
        if complete:
            raise SweepInputError(f"open_sweep: {message}")
        warnings.warn(message, UserWarning, stacklevel=2)
    return ds


def _as_current_format(ds, done: np.ndarray):
    """`ds` with bool flags and a `finished` variable: as read for a file of this format; for
    an older one, `finished` inferred from the chunks `done` (`pair_order`: flat pair
    profile * n_ic + ic, chunk j = flat pairs [j*chunk_size, (j+1)*chunk_size)) and the
    flags' 0/1/NaN turned into bool (NaN, not computed: False)."""
    if "finished" not in ds:
        n_prof, n_ic = ds.sizes["profile"], ds.sizes["ic"]
        chunk = np.arange(n_prof * n_ic) // int(ds.attrs["chunk_size"])
        ds["finished"] = (("profile", "ic"), done[chunk].reshape(n_prof, n_ic))
        ds["finished"].attrs.update({
            "long_name": "pair finished: its metrics are computed and written", "units": "1",
            **FLAG, "comment": "inferred by open_sweep from chunk_done (a file without "
                               "the finished variable)"})
    for k in FLAG_METRICS:
        if ds[k].dtype != bool:
            attrs = ds[k].attrs
            ds[k] = (ds[k].fillna(0) == 1) & ds["finished"]
            ds[k].attrs.update(attrs)
    return ds


def create_file(out: Path, ds, on_stage=None) -> None:
    """Write the whole empty file under its temporary name, flush it, then rename it onto
    `out`: `out` exists only with its complete header, whenever the run stops.

    **Arguments:** `ds`: `empty_dataset(...)`; `on_stage`: optional callback, called with
    "created" once the temporary file is whole and before it is renamed (tests kill the run
    there).
    """
    with atomic_output(out) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf")
        if on_stage is not None:
            on_stage("created")

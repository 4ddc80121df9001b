"""`pwapv sweep`: batched evaluation over initial conditions × profiles, into one netCDF file.

The results are a CF-conventions netCDF file (read it with `open_sweep`): dims `profile` and
`ic` (one value per pair and metric, see `_evaluate`), coordinates for the initial values and
the profile ids, the profiles' knots, and attributes holding the config, the convergence
definition, the artifact's SHA-256 and package versions; every variable and attribute is
described, with units, in `docs/sweep-file.md`.

The file is created whole at the start (every variable written with its fill value, so HDF5
allocates all storage at once and a pair not computed yet reads as NaN), under the temporary
name `out` + ".tmp", flushed and renamed onto `out`: `out` never exists without its whole
header. Then each finished chunk's values are written in place, its `chunk_done` flag set,
and the file flushed. The only metadata change after creation is the `complete` attribute,
written in place (same type and size) from 0 to 1 once every chunk is done. So an
interruption (Ctrl-C, a kill) loses at most the chunk being computed, and `--resume`
recomputes exactly the chunks not marked done: the final file is byte-for-byte the file of
an uninterrupted run (tests/test_sweep.py and tests/test_kill.py check it). A `--resume`
that finds only the temporary file, or a file that never got its header, starts afresh with
a note. The writer holds the lock `out` + ".lock" throughout, so two runs never share `out`.

The TOML config is documented in `experiments/sweep.toml`.
"""

from __future__ import annotations

import contextlib
import json
import math
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pwapv_contract import (
    above,
    ABSENT,
    check_memory,
    check_steps,
    ConfigInputError,
    declare,
    DEFAULT_MAX_MEMORY_GB,
    DEFAULT_MAX_STEPS,
    DERIVATIVES,
    divides,
    InputError,
    Key,
    LEVELS,
    one_of,
    read_config,
    REQUIRED,
    Rule,
    Schema,
    state_bound,
    state_bound_text,
)
from pwapv_contract._lock import atomic_output, hold_output, temp_path

from ._evaluate import DTYPES, ENERGY_UNITS, METRICS
from ._integrate import EXPLICIT_METHODS, FIXED_STEP_METHODS, real_stability
from ._metrics import INCLUDE_S1, SETTLE_POS, SETTLE_THETA, SETTLE_WINDOW
from ._model import MOTOR_LAWS
from ._paths import MAX_CURVATURE
from ._perturb import (
    FIELDS as PERTURBATION_FIELDS,
    MISMATCH_PARAMS,
    NOISE_CHANNELS,
    PARAM_LEVEL,
    TORQUE_FIELDS,
)


# the law under test: the artifact's PWAPV controller, or the Soeanto baseline on the
# artifact's robot and path (the same pairs, so the two compare)
LAWS = ("pwapv", "soeanto")
SAMPLINGS = ("grid", "sobol")
PROFILE_KINDS = ("random", "thesis", "constant")
SHARDING = ("auto", "none")
MISMATCH_DISTRIBUTIONS = ("fixed", "uniform")
# One name per quantity: the config's axis names (`[initial_conditions]` keys, `_roc.IC_AXES`),
# "_0" for the initial value (the file's coordinates), "_final" for the value at t_final.
IC_COORDS = {"theta": "theta_0", "s1": "s1_0", "y1": "y1_0", "u": "u_0", "r": "r_0"}

# Bounds of the profile settings [1/m], [1/(m s)]: the synthesis config's physical ranges
# (MAX_CURVATURE is `_paths`'s, the bound of every profile's knots).
MAX_CURVATURE_RATE = 1e4
MAX_PIECES = 1000
# Memory per pair [bytes]: up to 7 initial states, the profile index, 12 metrics and the
# initial-condition coordinates in float64, held about twice while the file is created.
BYTES_PER_PAIR = 2 * 8 * 26
# Working memory of one trajectory in a compiled call [bytes]: the RK4 stages, the metric
# accumulators and XLA's temporaries of a vmapped step; a generous bound, so that a
# chunk_size of 10^9 is refused and the default 1024 needs a few MB.
BYTES_PER_CALL_TRAJECTORY = 4096


class SweepInputError(ConfigInputError):
    """A sweep config, results file or output path that cannot be used; the message names the
    section and key (or the file), the value and what is allowed."""


_POSITIVE_INT = Rule(lambda v: v >= 1, "must be a positive integer")


def _seconds(default: float, doc: str) -> Key:
    return declare("number", above(0, "must be a positive number of seconds"), default=default,
               unit="s", doc=doc)


def _gain(doc: str) -> Key:
    return declare("number", above(0, "must be a positive, finite gain [1/s]"), default=ABSENT,
               unit="1/s", doc=doc)


def _ic_box(axis: str, default: Any) -> Key:
    interval = Rule(lambda v: len(v) == 2 and all(isinstance(x, (int, float)) and not
                                                  isinstance(x, bool) for x in v)
                    and v[0] <= v[1], "must be [low, high] with low <= high")
    bounded = Rule(lambda v: all(abs(x) <= state_bound(axis) for x in v),  # refuses inf, nan
                   f"must be [low, high] within {state_bound_text(axis)}")
    return declare("list", interval, bounded, default=default, unit=state_bound_text(axis)
               .split()[-1], doc=f"the range of the initial {axis}")


def _curvature(doc: str) -> Key:
    return declare("number", Rule(lambda v: abs(v) <= MAX_CURVATURE, f"must be a curvature "
                              f"within |c| <= {MAX_CURVATURE:g} 1/m"),
               default=ABSENT, unit="1/m", doc=doc)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _relative_error(name: str) -> Key:
    return declare("number", Rule(lambda v: _finite(v) and -1 < v < 1,
                                  "must be a relative error in (-1, 1) (with distribution = "
                                  "\"uniform\": a half-width in [0, 1))"),
                   default=ABSENT, unit="1", doc=f"the simulated {name}'s relative error")


def _per_wheel(test, allowed: str, unit: str, doc: str) -> Key:
    """A number (both wheels) or [right, left]."""
    return declare(("number", "list"), Rule(
        lambda v: (_finite(v) and test(v)) or (isinstance(v, (list, tuple)) and len(v) == 2
                                               and all(_finite(x) and test(x) for x in v)),
        f"must be {allowed} [{unit}] or a list [right, left] of two"), default=ABSENT,
        unit=unit, doc=doc)


# Bounds of the disturbance keys: physical ranges far beyond the thesis robot's (its torques
# are ~1e-2 N·m, its speed 0.1 m/s), so that a typo is refused and any study fits.
MAX_TORQUE = 1e3
MAX_FREQUENCY = 1e3
MAX_SLIP = 10.0
MAX_SPEED = 10.0  # [m/s]: the thesis robot's path speed is 0.1 m/s
MAX_SPEED_RATE = 100.0  # [m/s²]
SPEED_KEYS = ("speed_min", "speed_max", "speed_rate", "speed_pieces")
# The noise keys noise_<channel> and their units; "torque" is both wheels' (T_R, T_L).
NOISE_KEYS = {"theta": "rad", "s1": "m", "y1": "m", "u": "m/s", "r": "rad/s", "torque": "N m"}
# The keys of the noise and the zero-order hold (`Perturbation.noise_std` and the rates).
SAMPLING_KEYS = (*(f"noise_{ch}" for ch in NOISE_KEYS), "noise_rate", "control_rate")
PERTURBATION_KEYS = {
    **{name: _relative_error(name) for name in MISMATCH_PARAMS},
    "distribution": declare("string", one_of(MISMATCH_DISTRIBUTIONS), default=ABSENT,
                            doc="the mismatch: fixed errors, or uniform half-widths"),
    "seed": declare("integer", Rule(lambda v: v >= 0, "must be an integer >= 0"),
                    default=ABSENT, doc="seeds the uniform draws and the noise (default 0)"),
    "torque_bias": _per_wheel(lambda v: abs(v) <= MAX_TORQUE, f"a torque within "
                              f"±{MAX_TORQUE:g}", "N m", "the disturbance's constant part"),
    "torque_amplitude": _per_wheel(lambda v: 0 <= v <= MAX_TORQUE, f"an amplitude in "
                                   f"[0, {MAX_TORQUE:g}]", "N m", "the sinusoid's amplitude"),
    "torque_frequency": _per_wheel(lambda v: 0 <= v <= MAX_FREQUENCY, f"a frequency in "
                                   f"[0, {MAX_FREQUENCY:g}]", "Hz", "the sinusoid's frequency"),
    "torque_phase": _per_wheel(lambda v: abs(v) <= 2 * math.pi, "a phase within ±2π", "rad",
                               "the sinusoid's phase"),
    "slip": declare("number", Rule(lambda v: _finite(v) and abs(v) <= MAX_SLIP,
                                   f"must be a velocity within ±{MAX_SLIP:g} m/s"),
                    default=ABSENT, unit="m/s", doc="lateral slip velocity added to dy1/dt"),
    "torque_limit": declare("number", above(0, "must be a positive, finite torque [N m]"),
                            default=ABSENT, unit="N m", doc="wheel-torque clip (dynamic level)"),
    **{f"noise_{ch}": declare("number", Rule(lambda v: _finite(v) and v >= 0, f"must be a "
                                             f"standard deviation >= 0 [{unit}]"),
                              default=ABSENT, unit=unit, doc=f"measurement noise on {ch}")
       for ch, unit in NOISE_KEYS.items()},
    "noise_rate": declare("number", above(0, "must be a positive, finite rate [Hz]"),
                          default=ABSENT, unit="Hz", doc="noise samples per second (held)"),
    "control_rate": declare("number", above(0, "must be a positive, finite rate [Hz]"),
                            default=ABSENT, unit="Hz", doc="the law's sample rate (ZOH)"),
    "speed_min": declare("number", Rule(lambda v: _finite(v) and 0 < v <= MAX_SPEED,
                                        f"must be a speed in (0, {MAX_SPEED:g}] m/s"),
                         default=ABSENT, unit="m/s", doc="the speed profile's lowest u_des"),
    "speed_max": declare("number", Rule(lambda v: _finite(v) and 0 < v <= MAX_SPEED,
                                        f"must be a speed in (0, {MAX_SPEED:g}] m/s"),
                         default=ABSENT, unit="m/s", doc="the speed profile's highest u_des"),
    "speed_rate": declare("number", Rule(lambda v: _finite(v) and 0 <= v <= MAX_SPEED_RATE,
                                         f"must be a rate bound in [0, {MAX_SPEED_RATE:g}] "
                                         "m/s2"),
                          default=ABSENT, unit="m/s2", doc="the bound on |du_des/dt|"),
    "speed_pieces": declare("integer", Rule(lambda v: 1 <= v <= MAX_PIECES,
                                            f"must be an integer in [1, {MAX_PIECES}]"),
                            default=ABSENT, doc="linear pieces of u_des(t) (default 6)"),
}


SCHEMA = Schema("sweep config", {
    "simulation": {
        "level": declare("string", one_of(LEVELS), default="kinematic", doc="the loop's level"),
        "derivatives": declare("string", one_of(DERIVATIVES), default="thesis"),
        "t_final": _seconds(200.0, "the horizon"),
        "dt": _seconds(0.05, "the RK4 step; divides dt_save"),
        "dt_save": _seconds(0.5, "the metrics' sampling interval; divides t_final"),
        "saturation": declare("number", above(0, "must be a positive, finite voltage"),
                          default=ABSENT, unit="V", doc="the voltage clip (actuator level)"),
        "dtype": declare("string", one_of(DTYPES), default="float64"),
        "chunk_size": declare("integer", _POSITIVE_INT, default=1024,
                          doc="trajectories per compiled call"),
        "seed": declare("integer", Rule(lambda v: v >= 0, "must be an integer >= 0"), default=0),
        "sharding": declare("string", one_of(SHARDING), default="auto"),
        "cpu_devices": declare(("string", "integer"), Rule(
            lambda v: v == "auto" or (isinstance(v, int) and v >= 1),
            'must be "auto" or a positive integer'), default="auto"),
        "k_vel": _gain("the velocity loop's gain"),
        "k_torque": _gain("the torque loop's gain"),
        "law": declare("string", one_of(LAWS), default="pwapv"),
        "soeanto_k1": declare("number", above(0, "must be a positive gain [1/s]"), default=1.0,
                          unit="1/s", doc="the baseline's k1"),
        "integrator": declare("string", one_of(FIXED_STEP_METHODS), default="rk4",
                              doc="the fixed-step method (exp-motor: actuator level; dopri8: 8th "
                                  "order, 13 evaluations a step)"),
        "dead_zone": declare("number", Rule(lambda v: v >= 0, "must be a width >= 0 V"),
                             default=ABSENT, unit="V", doc="the voltages' symmetric dead-zone"),
        "motor_law": declare("string", one_of(MOTOR_LAWS), default=ABSENT,
                             doc="the motor layer (actuator level; default \"thesis\", (5.31))"),
        "current_kp": declare("number", Rule(lambda v: _finite(v) and v >= 0,
                                             "must be a gain >= 0 [ohm]"), default=ABSENT,
                              unit="ohm", doc="the current loop's proportional gain"),
        "current_ki": declare("number", above(0, "must be a positive, finite gain [ohm/s]"),
                              default=ABSENT, unit="ohm/s",
                              doc="the current loop's integral gain"),
    },
    "convergence": {
        "theta_tol": declare("number", above(0, "must be a positive, finite tolerance"),
                         default=SETTLE_THETA, unit="rad"),
        "pos_tol": declare("number", above(0, "must be a positive, finite tolerance"),
                       default=SETTLE_POS, unit="m"),
        "window": declare("number", default=SETTLE_WINDOW, unit="s", doc="in [0, t_final]"),
        "include_s1": declare("bool", default=INCLUDE_S1),
    },
    "initial_conditions": {
        "sampling": declare("string", one_of(SAMPLINGS), default="grid"),
        **{axis: _ic_box(axis, REQUIRED) for axis in ("theta", "s1", "y1")},
        **{axis: _ic_box(axis, ABSENT) for axis in ("u", "r")},
        "counts": declare("table", default=ABSENT, doc="grid points per axis (sampling grid)"),
        "n": declare("integer", default=ABSENT, doc="Sobol points, a power of two"),
    },
    "profiles": {
        "kind": declare("string", one_of(PROFILE_KINDS), default="random"),
        "count": declare("integer", _POSITIVE_INT, default=1),
        "n_pieces": declare("integer", Rule(lambda v: 1 <= v <= MAX_PIECES,
                                        f"must be an integer in [1, {MAX_PIECES}]"), default=6),
        "c_min": _curvature("the random profiles' lowest curvature"),
        "c_max": _curvature("the random profiles' highest curvature"),
        "rate_max": declare("number", Rule(lambda v: 0 < v <= MAX_CURVATURE_RATE,
                                       f"must be a rate bound in (0, {MAX_CURVATURE_RATE:g}] "
                                       "1/(m s)"), default=ABSENT, unit="1/(m s)"),
        "curvatures": declare("list", default=ABSENT, unit="1/m", doc="kind constant"),
    },
    "validation": {"float32_subset": declare("integer", _POSITIVE_INT, default=64)},
    "perturbation": PERTURBATION_KEYS,
}, SweepInputError, floats=True)


def _err(section: str, key: str, value: Any, allowed: str) -> SweepInputError:
    return SCHEMA.error_for(f"{section}.{key}", value, allowed)


@dataclass(frozen=True)
class SweepConfig:
    """A validated sweep configuration (sections of the TOML file as dicts, keys as `SCHEMA`
    declares them; an optional key without a default is absent unless given).

    Build it with `SweepConfig.from_dict` or `load_sweep_config`; every check raises
    `SweepInputError` naming the key, the value found and what is allowed.
    """

    simulation: dict = field(default_factory=dict)
    convergence: dict = field(default_factory=dict)
    initial_conditions: dict = field(default_factory=dict)
    profiles: dict = field(default_factory=dict)
    validation: dict = field(default_factory=dict)
    perturbation: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, raw: dict) -> SweepConfig:
        """Fill defaults and validate a parsed TOML document."""
        cfg = cls(**SCHEMA.parse(raw))
        cfg._check()
        return cfg

    def _check(self) -> None:
        """The checks across keys (each key's own are `SCHEMA`'s)."""
        s, c, p = self.simulation, self.convergence, self.profiles
        if divides(s["dt"], s["dt_save"]) is None:
            raise _err("simulation", "dt", s["dt"], f"must be a step that divides dt_save = "
                       f"{s['dt_save']}")
        if divides(s["dt_save"], s["t_final"]) is None:
            raise _err("simulation", "dt_save", s["dt_save"], f"must be an interval that "
                       f"divides t_final = {s['t_final']}")
        if "saturation" in s and s["level"] != "actuator":
            raise _err("simulation", "saturation", s["saturation"],
                       "must not be given unless level = \"actuator\" (voltages exist only "
                       "there)")
        # both laws share the voltage layer and the actuator model (issue 13)
        if s["integrator"] == "exp-motor" and s["level"] != "actuator":
            raise _err("simulation", "integrator", s["integrator"],
                       "must be \"rk4\" or \"dopri8\" unless level = \"actuator\" "
                       "(exp-motor integrates the motor currents)")
        if "dead_zone" in s and s["level"] != "actuator":
            raise _err("simulation", "dead_zone", s["dead_zone"],
                       "must not be given unless level = \"actuator\" (voltages exist only "
                       "there)")
        if not 0 <= c["window"] <= s["t_final"]:
            raise _err("convergence", "window", c["window"],
                       f"must be a number of seconds in [0, t_final = {s['t_final']}]")
        self._check_ic()
        self._check_perturbation()
        self._check_motor()
        if p["kind"] == "thesis" and p["count"] != 1:
            raise _err("profiles", "count", p["count"], "must be 1 with kind = \"thesis\"")
        if p["kind"] == "constant":
            cs = p.get("curvatures")
            if not cs or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                 and math.isfinite(x) for x in cs):
                raise _err("profiles", "curvatures", cs, "must be a non-empty list of "
                           "curvatures [1/m] with kind = \"constant\"")
            if any(abs(x) > MAX_CURVATURE for x in cs):
                raise _err("profiles", "curvatures", cs, f"must hold curvatures within |c| <= "
                           f"{MAX_CURVATURE:g} 1/m")
        if "c_min" in p and "c_max" in p and not p["c_min"] < p["c_max"]:
            raise _err("profiles", "c_min", p["c_min"], f"must be < c_max = {p['c_max']}")

    def _check_motor(self) -> None:
        """The motor layer's keys against the level, the integrator and the hold."""
        s, q = self.simulation, self.perturbation
        law = s.get("motor_law", "thesis")
        for key in ("current_kp", "current_ki"):
            if key in s and law != "current-loop":
                raise _err("simulation", key, s[key], "must not be given unless motor_law = "
                           "\"current-loop\" (the gains of its current loop)")
        if law == "thesis":
            return
        if s["level"] != "actuator":
            raise _err("simulation", "motor_law", law, "must be \"thesis\" unless level = "
                       "\"actuator\" (the motor layer acts on the voltages)")
        if "control_rate" in q:
            raise _err("perturbation", "control_rate", q["control_rate"], "must not be given "
                       "with motor_law = \"current-loop\" (a held law over the current loop "
                       "is not modelled)")
        if s["integrator"] == "exp-motor" and ("saturation" in s or s.get("dead_zone")):
            raise _err("simulation", "integrator", s["integrator"], "must be \"rk4\" or "
                       "\"dopri8\" with motor_law = \"current-loop\" and a voltage clip or "
                       "dead-zone (exp-motor predicts clips for the law (5.31) only)")

    def _check_perturbation(self) -> None:
        """The `[perturbation]` keys against the level (each acts where its quantity exists)
        and the distribution."""
        q, level = self.perturbation, self.simulation["level"]
        order = {"kinematic": 0, "dynamic": 1, "actuator": 2}
        for name in MISMATCH_PARAMS:
            if name in q and order[level] < order[PARAM_LEVEL[name]]:
                where = ("the dynamic and actuator levels (the robot's mechanics)"
                         if PARAM_LEVEL[name] == "dynamic" else
                         "level \"actuator\" (the motors)")
                raise _err("perturbation", name, q[name], f"must not be given at level "
                           f"\"{level}\": the parameter enters only at {where}")
            if name in q and q.get("distribution") == "uniform" and not 0 <= q[name] < 1:
                raise _err("perturbation", name, q[name], "must be a half-width in [0, 1) "
                           "with distribution = \"uniform\"")
        for name in TORQUE_FIELDS:
            if name in q and level == "kinematic":
                raise _err("perturbation", name, q[name], "must not be given at level "
                           "\"kinematic\" (no wheel torques there)")
        if "torque_limit" in q and level != "dynamic":
            raise _err("perturbation", "torque_limit", q["torque_limit"], "must not be given "
                       "unless level = \"dynamic\" (the torques are the inputs only there; "
                       "at the actuator level limit the voltages with simulation.saturation)")
        self._check_sampling()
        given = [k for k in SPEED_KEYS if k in q]
        if given:
            for k in ("speed_min", "speed_max", "speed_rate"):
                if k not in q:
                    raise _err("perturbation", given[0], q[given[0]], "needs perturbation."
                               "speed_min, speed_max and speed_rate (a speed profile within "
                               f"[speed_min, speed_max], |du/dt| <= speed_rate); {k} is missing")
            if not q["speed_min"] <= q["speed_max"]:
                raise _err("perturbation", "speed_min", q["speed_min"], f"must be <= "
                           f"speed_max = {q['speed_max']}")

    def _check_sampling(self) -> None:
        """The noise and zero-order-hold keys: each channel where it is a state, a rate with
        the noise, periods on the step grid (issue 13)."""
        q, s = self.perturbation, self.simulation
        level = s["level"]
        for ch, where in (("u", "kinematic"), ("r", "kinematic")):
            if f"noise_{ch}" in q and level == where:
                raise _err("perturbation", f"noise_{ch}", q[f"noise_{ch}"], "must not be "
                           "given at level \"kinematic\" (u and r are not states there)")
        if "noise_torque" in q and level != "actuator":
            raise _err("perturbation", "noise_torque", q["noise_torque"], "must not be given "
                       "unless level = \"actuator\" (the torques are states only there)")
        noise = [f"noise_{ch}" for ch in NOISE_KEYS if f"noise_{ch}" in q]
        if noise and "noise_rate" not in q:
            raise _err("perturbation", noise[0], q[noise[0]], "needs perturbation.noise_rate "
                       "[Hz] (each noise sample is held for 1/noise_rate)")
        for key in ("noise_rate", "control_rate"):
            if key not in q:
                continue
            period = 1.0 / q[key]
            if divides(s["dt"], period) is None:
                raise _err("perturbation", key, q[key], f"must be a rate whose period 1/{key} "
                           f"= {period:.6g} s is a multiple of simulation.dt = {s['dt']}")
            if key == "control_rate" and divides(period, s["dt_save"]) is None:
                raise _err("perturbation", key, q[key], f"must be a rate whose period 1/{key} "
                           f"= {period:.6g} s divides simulation.dt_save = {s['dt_save']} "
                           f"(each metric sample is a control instant)")

    @property
    def perturbed(self) -> bool:
        """Whether `[perturbation]` gives any perturbation (not only its distribution or
        seed)."""
        # noise_rate alone (a study's base, its noise axis "off") perturbs nothing
        return any(k in self.perturbation for k in (*PERTURBATION_FIELDS, *SAMPLING_KEYS,
                                                    *SPEED_KEYS) if k != "noise_rate")

    def _check_ic(self) -> None:
        level, ic = self.simulation["level"], self.initial_conditions
        if ("u" in ic or "r" in ic) and level == "kinematic":
            raise _err("initial_conditions", "u" if "u" in ic else "r", ic.get("u", ic.get(
                "r")), "must not be given at level \"kinematic\" (u and r are dynamic states)")
        if ("u" in ic) != ("r" in ic):
            one, other = ("u", "r") if "u" in ic else ("r", "u")
            raise _err("initial_conditions", one, ic[one], f"must come with "
                       f"initial_conditions.{other} (give both u and r or neither)")
        axes = [a for a in ("theta", "s1", "y1", "u", "r") if a in ic]
        if ic["sampling"] == "grid":
            counts = ic.get("counts")
            if counts is None or "n" in ic:
                raise _err("initial_conditions", "sampling", "grid", "needs counts = { "
                           f"{', '.join(f'{a} = ...' for a in axes)} }} (and no n)")
            for a in counts:
                if a not in axes:
                    raise _err("initial_conditions", f"counts.{a}", counts[a],
                               f"allowed only for the axes given ({', '.join(axes)})")
            for a in axes:
                n = counts.get(a)
                if not isinstance(n, int) or isinstance(n, bool) or n < 1:
                    raise _err("initial_conditions", f"counts.{a}", n, "must be a positive "
                               "integer")
        else:
            n = ic.get("n")
            if n is None or "counts" in ic:
                raise _err("initial_conditions", "sampling", "sobol", "needs n = <a power of "
                           "two> (and no counts)")
            if n < 1 or n & (n - 1):
                raise _err("initial_conditions", "n", n, "must be a power of two (Sobol "
                           "balance)")

    def to_json(self) -> str:
        """Canonical JSON of the whole config (stored in the file, compared on resume); an
        empty `[perturbation]` is left out, so an unperturbed sweep stores what it always
        did."""
        d = asdict(self)
        if not d["perturbation"]:
            del d["perturbation"]
        return json.dumps(d, sort_keys=True)


    @property
    def n_pairs(self) -> int:
        """The number of (profile, initial condition) pairs the config asks for."""
        return int(self._n_profiles * self._n_ic)

    @property
    def _n_profiles(self) -> int:
        p = self.profiles
        return {"random": p.get("count", 1), "thesis": 1}.get(p["kind"]) \
            or len(p["curvatures"])

    def memory_estimate(self) -> dict[str, float]:
        """Rough memory [bytes] of the sweep, by what drives it.

        **Returns:** `{"pairs": ..., "chunk_size": ..., "profiles": ...}`: every pair's initial
        state, indices and metrics, held about twice while the file is created
        (`BYTES_PER_PAIR`); the working set of one compiled call, which is padded to
        `chunk_size` trajectories (`BYTES_PER_CALL_TRAJECTORY`); the profiles' knots.
        """
        s, p = self.simulation, self.profiles
        knots = 2 * p["n_pieces"] if p["kind"] == "random" else 64
        # the perturbation values: every field per pair (`_perturb.FIELDS`, the torque
        # fields twice; the noise's standard deviations and both rates) while drawn, and
        # the file's variables
        per_pair = BYTES_PER_PAIR + (2 * 8 * (len(PERTURBATION_FIELDS) + len(TORQUE_FIELDS)
                                              + len(NOISE_CHANNELS) + 2)
                                     if self.perturbed else 0)
        return {"pairs": per_pair * self.n_pairs,
                "chunk_size": BYTES_PER_CALL_TRAJECTORY * s["chunk_size"],
                "profiles": 4.0 * 8 * knots * self._n_profiles}

    @property
    def _n_ic(self) -> int:
        ic = self.initial_conditions
        axes = [a for a in ("theta", "s1", "y1", "u", "r") if a in ic]
        return math.prod(ic["counts"][a] for a in axes) if ic["sampling"] == "grid" \
            else ic["n"]

    def check_size(self, max_memory_gb: float = DEFAULT_MAX_MEMORY_GB,
                   max_steps: int = DEFAULT_MAX_STEPS) -> None:
        """Refuse a sweep above the memory limit or with more RK4 steps per trajectory than
        `max_steps`, before anything is allocated (`pwapv sweep --max-memory/--max-steps`).

        **Raises:** `SweepInputError` naming the keys that drive the estimate.
        """
        s, ic = self.simulation, self.initial_conditions
        steps = s["t_final"] / s["dt"]
        parts = self.memory_estimate()
        drivers = {"pairs": ("sweep config: initial_conditions.counts = "
                             + json.dumps(ic["counts"]) if ic["sampling"] == "grid" else
                             f"sweep config: initial_conditions.n = {ic['n']}")
                            + f" x {self._n_profiles} profiles = {self.n_pairs:.3g} pairs",
                   "chunk_size": f"sweep config key 'simulation.chunk_size' = "
                                 f"{s['chunk_size']}",
                   "profiles": f"sweep config key 'profiles.count' = "
                               f"{self.profiles.get('count')}"}
        key = max(parts, key=parts.get)
        try:
            check_steps(steps, f"sweep config: simulation.t_final = {s['t_final']:g} s / "
                        f"simulation.dt = {s['dt']:g} s", max_steps,
                        hint="raise dt or lower t_final")
            check_memory(sum(parts.values()), drivers[key], max_memory_gb,
                         hint=f"lower it (the estimate is {parts[key] / 1e9:.3g} GB for "
                              f"{key.replace('_', ' ')})")
        except InputError as err:
            raise SweepInputError(str(err)) from None

    def design_problems(self, path: dict) -> list[str]:
        """Ways in which the config's profiles leave the curvature range or rate bound of a
        controller's design (`artifact["path"]`); the same words `check_limits` uses.

        **Raises:** `SweepInputError` where the profiles cannot be built at all: c_min >=
        c_max once the artifact fills the missing one, or ramps longer than t_final.
        """
        p, t_final = self.profiles, self.simulation["t_final"]
        lo, hi = float(path["curvature_min"]), float(path["curvature_max"])
        rate_design = float(path["curvature_rate_max"])
        problems = []
        if p["kind"] == "constant":
            c_lo, c_hi, rate = min(p["curvatures"]), max(p["curvatures"]), 0.0
        elif p["kind"] == "random":
            c_lo, c_hi = p.get("c_min", lo), p.get("c_max", hi)
            rate = p.get("rate_max", rate_design)
            if not c_lo < c_hi:
                raise _err("profiles", "c_min" if "c_min" in p else "c_max",
                           p.get("c_min", p.get("c_max")), f"must leave c_min < c_max (the "
                           f"controller's design range [{lo:g}, {hi:g}] fills the one not given)")
            if not rate > 0:
                raise _err("profiles", "rate_max", rate, "must be a positive rate bound (the "
                           "controller's design has 0; give [profiles] rate_max)")
            if (c_hi - c_lo) / rate * p["n_pieces"] >= t_final:
                raise _err("profiles", "n_pieces", p["n_pieces"],
                           f"must be fewer: {p['n_pieces']} ramps across [{c_lo:g}, {c_hi:g}] "
                           f"1/m at rate_max = {rate:g} 1/(m s) take longer than t_final = "
                           f"{t_final:g} s")
        else:
            return problems
        tol = 1e-9
        if c_lo < lo - tol or c_hi > hi + tol:
            problems.append(f"curvature spans [{c_lo:.4g}, {c_hi:.4g}] 1/m, outside the "
                            f"design range [{lo:.4g}, {hi:.4g}]")
        if rate > rate_design * (1 + 1e-9) + tol:
            problems.append(f"|dc/dt| reaches {rate:.4g} 1/(m·s), above the design bound "
                            f"{rate_design:.4g}")
        return problems


def load_sweep_config(path: str | Path) -> SweepConfig:
    """Read and validate a sweep TOML file. **Raises:** `SweepInputError` with the problem."""
    return read_config(path, "sweep config", SweepConfig.from_dict, SweepInputError)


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
    motor = _motor_options(cfg, plant)
    if ("saturation" in s or s.get("dead_zone")) and s["integrator"] in EXPLICIT_METHODS:
        bound = real_stability(s["integrator"])
        limit = bound * float(plant.L_a) / float(plant.R_a)
        if s["dt"] > limit:
            raise _err("simulation", "dt", s["dt"], f"must be <= {limit:.3g} s with saturation on "
                       f"(while clipped, the motor pole R_a/L_a = "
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
                                        dead_zone=s.get("dead_zone"), **motor)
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
                   profile_seeds=seeds,
                   perturbations=_perturbations(cfg, plant, profiles.size * len(x0s)))


def _motor_options(cfg: SweepConfig, plant) -> dict:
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
            raise _err("simulation", "dt", s["dt"], f"must be <= {bound / lam:.3g} s with "
                       f"motor_law = \"current-loop\" (the motor keeps its pole (R_a + k_p)/L_a "
                       f"= {lam:.3g} 1/s; {s['integrator'].upper()} is stable only for dt·pole "
                       f"<= {bound:.4g}; integrator = \"exp-motor\" integrates it exactly)")
    return {"motor_law": "current-loop", "current_gains": (kp, ki)}


def _perturbations(cfg: SweepConfig, plant, n_pairs: int):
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
            raise _err("simulation", "dt", s["dt"], f"must be <= {bound / lam:.3g} "
                       f"s with this motor mismatch (the law no longer cancels the pole "
                       f"R_a/L_a: {lam:.3g} 1/s remains; {s['integrator'].upper()} is stable only "
                       f"for dt·pole <= {bound:.4g}; integrator = \"exp-motor\" is not)")
    if "control_rate" in q and s["level"] == "actuator" and explicit:
        # a held voltage leaves the motor pole R_a/L_a wholly uncancelled
        lam = float(plant.R_a) * (1 + mismatch.get("R_a", 0.0)) / (
            float(plant.L_a) * (1 + mismatch.get("L_a", 0.0)))
        if s["dt"] * lam > bound:
            raise _err("simulation", "dt", s["dt"], f"must be <= {bound / lam:.3g} "
                       f"s with perturbation.control_rate at level \"actuator\" (a held "
                       f"voltage leaves the motor pole R_a/L_a = {lam:.3g} 1/s uncancelled; "
                       f"integrator = \"exp-motor\" integrates it exactly)")
    fixed = {k: (tuple(q[k]) if isinstance(q[k], (list, tuple)) else q[k])
             for k in (*TORQUE_FIELDS, "slip", "torque_limit") if k in q}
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
                              control_rate=q.get("control_rate"), speed=speed, **fixed)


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

    P, I = problem.profiles.size, len(problem.x0s)
    n_chunks = -(-P * I // cfg.simulation["chunk_size"])
    data = {k: (("profile", "ic"), np.full((P, I), np.nan)) for k in METRICS}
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
    return ds


def _describe(ds, cfg: SweepConfig, ic_names, artifact_sha: str,
              f32_report: dict | None) -> None:
    """The text of the sweep file, set on `ds` in place: every variable's long name, units
    and netCDF encoding, and the global attributes (config, definitions, provenance)."""
    from ._roc import UNITS

    level = cfg.simulation["level"]
    for k in METRICS:
        long_name, units, extra = _METRIC_ATTRS[k]
        if k == "energy":
            units = ENERGY_UNITS[level]
            long_name = f"{long_name}, of the input {_ENERGY_INPUT[level]} (level {level})"
        ds[k].attrs.update({"long_name": long_name, "units": units, **extra})
        dtype, fill = _ENCODING.get(k, ("float64", np.nan))
        ds[k].encoding.update({"dtype": dtype, "_FillValue": fill})
    for a in ic_names:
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
    given, as simulated for each pair (the drawn mismatch errors included)."""
    rows = pert.as_rows()
    for key in PERTURBATION_FIELDS:
        if key not in cfg.perturbation:
            continue
        long_name, units = _PERTURBATION_ATTRS[key]
        names = ([(f"{key}_{w}", f"{long_name}, {_WHEEL[w]} wheel") for w in "RL"]
                 if key in TORQUE_FIELDS else [(key, long_name)])
        for name, text in names:
            var = f"perturbation_{name}"
            ds[var] = (("profile", "ic"), np.asarray(rows[name], float).reshape(P, I))
            comment = ("drawn per pair from U[-w, w], w = the config's value, seeded by "
                       "perturbation.seed" if key in MISMATCH_PARAMS and
                       cfg.perturbation.get("distribution") == "uniform" else
                       "the config's value, the same for every pair")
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


def _add_sampling_vars(ds, cfg: SweepConfig, pert, P: int, I: int) -> None:
    """The variables of the noise and zero-order-hold keys given (dims profile, ic), as each
    pair ran: `perturbation_noise_<channel>` (the standard deviation; `noise_torque` as
    `_R`, `_L` on the channels T_R, T_L), `perturbation_noise_rate` (with noise on) and
    `perturbation_control_rate` (with the hold on) [Hz], read from the pairs' own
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
    for name, values, text, units in out:
        var = f"perturbation_{name}"
        ds[var] = (("profile", "ic"), values.reshape(P, I))
        ds[var].attrs.update({"long_name": text, "units": units,
                              "comment": "the config's value, the same for every pair"})
        ds[var].encoding["_FillValue"] = None  # known for every pair at creation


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


class _NoHeader(Exception):
    """The file is not readable as HDF5 at all: a creation that never finished (a file made
    in place by an older version and killed, or a truncated copy)."""


def _check_resume(path: Path, cfg: SweepConfig, sha: str, n_chunks: int) -> np.ndarray:
    """Check that `path` continues this sweep; return its `chunk_done` flags (read-only).

    **Raises:** `_NoHeader` when the file cannot be opened as HDF5 (the caller starts afresh);
    `SweepInputError` when it opens but is not this sweep's file.
    """
    import h5netcdf

    try:
        f = h5netcdf.File(path, "r")
    except OSError as err:
        raise _NoHeader(str(err)) from None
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
            raise _NoHeader("the file has no complete header")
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


def _restart_reason(out: Path, resume: bool, cfg: SweepConfig, sha: str,
                    n_chunks: int) -> tuple[np.ndarray | None, str | None]:
    """What a run finds at `out`: the done flags to continue from, or why it starts afresh.

    **Returns:** `(done, None)` to continue `out`; `(None, note)` to create it afresh, `note`
    saying what was found (None when there was nothing to say). **Raises:**
    `SweepInputError` when `out` must not be touched: it exists and `resume` is off, it is
    another file, or it belongs to another sweep.
    """
    tmp = temp_path(out)
    leftover = tmp.exists()
    if not resume:
        if out.exists():
            raise SweepInputError(f"--out: '{out}' exists; pass --resume to continue it or "
                                  f"choose another file")
        return None, (f"removed '{tmp}', left by a run stopped while creating the file"
                      if leftover else None)
    if not out.exists():
        if leftover:
            return None, (f"--resume: '{out}' was never completed (only the temporary "
                          f"'{tmp}' of a run stopped while creating it is there); starting "
                          f"afresh")
        raise SweepInputError(f"--resume: '{out}' does not exist; run without --resume first")
    try:
        return _check_resume(out, cfg, sha, n_chunks), None
    except _NoHeader as err:
        return None, (f"--resume: '{out}' never got its header ({err}; a run stopped while "
                      f"creating it); nothing in it was finished, starting afresh")


def _create(out: Path, ds) -> None:
    """Write the whole empty file under its temporary name, flush it, then rename it onto
    `out`: `out` exists only with its complete header, whenever the run stops."""
    with atomic_output(out) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf")
        _pause("created")  # tests kill the run here: the temporary file is whole, not renamed


def _pause(stage: str) -> None:
    """Stop at `stage` when the environment variable PWAPV_SWEEP_PAUSE names it (tests kill
    the process there): print a marker line on stderr, then sleep. Stages: "created" (the
    temporary file is whole, not renamed yet) and "renamed" (the file is in place, no chunk
    computed yet)."""
    import os
    import sys
    import time

    if os.environ.get("PWAPV_SWEEP_PAUSE") == stage:
        print(f"PWAPV_SWEEP_PAUSE {stage}", file=sys.stderr, flush=True)
        time.sleep(3600)


def sweep(cfg: SweepConfig, artifact: dict, artifact_sha: str, out: str | Path, *,
          resume: bool = False, progress: bool = True, on_chunk=None, mesh=None,
          on_note=None) -> Path:
    """Run (or resume) a sweep and write `out`.

    **Arguments:**

    - `cfg`: the validated config; `artifact`: the controller dict; `artifact_sha`: its hash.
    - `out`: netCDF path; must not exist unless `resume`.
    - `resume`: continue a file made with the same config and controller. A file that never
      got its header (a run stopped while creating it), or only the temporary file such a
      run leaves, is started afresh, with a note.
    - `progress`: show a rich progress bar (trajectories/s, ETA) on stderr.
    - `on_chunk`: optional callback `(chunk_number)` after a chunk is safely written (tests
      use it to interrupt).
    - `mesh`: a device mesh; default from `[simulation] sharding` ("auto": all devices when
      there are several).
    - `on_note`: optional callback `(text)` for what the run found and did about it (a
      leftover temporary file, a header-less file); default: a `UserWarning`.

    The file is written under the temporary name `out` + ".tmp" and renamed once its header
    is whole; the writing process holds the lock `out` + ".lock" (`pwapv_contract._lock`)
    until the end, so a second run on the same `out` fails at once with "in use by another
    run". The file's `complete` attribute becomes 1 once every chunk is written; read the
    file with `open_sweep`.

    **Returns:** the path written. **Raises:** `ValueError` for a bad setup, including
    float64 (the default, and needed to validate float32) while JAX's x64 mode is off;
    `OutputInUse` (an `InputError`) when another run holds `out`.
    """
    import jax

    out = Path(out)
    if out.parent and not out.parent.exists():
        raise SweepInputError(f"--out: folder '{out.parent}' does not exist")
    if out.is_dir():
        raise SweepInputError(f"--out: '{out}' is a directory; expected a file name")
    writer = jax.process_index() == 0
    with hold_output(out) if writer else contextlib.nullcontext():
        _sweep_locked(cfg, artifact, artifact_sha, out, resume, progress, on_chunk, mesh,
                      on_note, writer)
    return out


def _sweep_locked(cfg, artifact, artifact_sha, out, resume, progress, on_chunk, mesh,
                  on_note, writer) -> None:
    """`sweep` with the output lock held (by the writing process): plan, find what `out`
    holds, create it afresh if needed, run the chunks not done, mark it complete."""
    import jax

    from ._evaluate import check_dtype
    from ._sharding import make_mesh

    s = cfg.simulation
    check_dtype("float64")  # before the file exists: float32 runs are validated in float64
    problem = build_problem(cfg, artifact)
    P, I = problem.profiles.size, len(problem.x0s)
    flat_x0 = np.tile(problem.x0s, (P, 1))
    pidx = np.repeat(np.arange(P), I)
    if mesh is None and s["sharding"] == "auto" and len(jax.devices()) > 1:
        mesh = make_mesh()
    n_chunks = -(-P * I // s["chunk_size"])
    # every process reads the flags (the file must be on a shared filesystem); a non-writer
    # does not look at a fresh run's --out, which only the writer creates
    done, note = (_restart_reason(out, resume, cfg, artifact_sha, n_chunks)
                  if writer or resume else (None, None))
    if note is not None and writer:
        if on_note is None:
            warnings.warn(note, UserWarning, stacklevel=3)
        else:
            on_note(note)
    _sync("pwapv sweep: state read")  # every process has read the old file before it goes
    if done is None:
        done = np.zeros(n_chunks, bool)
        f32 = _float32_report(cfg, problem, flat_x0, pidx)
        if writer:
            out.unlink(missing_ok=True)  # a header-less file found by --resume
            temp_path(out).unlink(missing_ok=True)  # a leftover of a stopped creation
            _create(out, empty_dataset(cfg, problem, artifact_sha, f32))
    _sync("pwapv sweep: file ready")  # nobody reads the file once process 0 opens it (HDF5)
    _pause("renamed")
    f = SweepFile(out, I, s["chunk_size"]) if writer else None
    try:
        _run_chunks(cfg, problem, flat_x0, pidx, done, mesh, f, progress, on_chunk)
    finally:
        if f is not None:
            f.close()
    if writer:
        _mark_complete(out)


def _sync(stage: str) -> None:
    """All processes of a multi-process run meet here (nothing to do in one process)."""
    import jax

    if jax.process_count() > 1:  # pragma: no cover - tested in a subprocess pair
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(stage)


def _float32_report(cfg: SweepConfig, problem: Problem, flat_x0: np.ndarray,
                    pidx: np.ndarray) -> dict | None:
    """`validate_dtype`'s float32-against-float64 report on the validation subset (None for a
    float64 sweep); a `UserWarning` when they disagree on 'converged'."""
    from ._evaluate import validate_dtype

    if cfg.simulation["dtype"] != "float32":
        return None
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


def _run_chunks(cfg: SweepConfig, problem: Problem, flat_x0: np.ndarray, pidx: np.ndarray,
                done: np.ndarray, mesh, f: SweepFile | None, progress: bool, on_chunk) -> None:
    """Evaluate the chunks not `done`, each written to `f` (None: not the writer) as it
    finishes, under a rich progress bar (trajectories/s, ETA) when `progress`."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from ._evaluate import evaluate

    s = cfg.simulation
    todo = [j for j in range(len(done)) if not done[j]]
    total = len(flat_x0)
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
                 on_chunk=chunk_done, chunks=todo, perturbations=problem.perturbations)

"""The `pwapv sweep` configuration: its schema, `SweepConfig`, and the checks across keys.

`load_sweep_config` reads and validates a TOML file (documented in `pwapv/examples/sweep.toml`);
every bad key is a one-line `SweepInputError` naming the key, the value and what is allowed.
`SweepConfig` also estimates a sweep's memory and checks it against the limits
(`check_size`), and names where its profiles leave a controller's design
(`design_problems`). The problem it describes is built by `pwapv_jax.build_problem`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pwapv_contract import (
    ABSENT,
    between,
    check_memory,
    check_steps,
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
    SEED,
    state_bound,
    state_bound_text,
)
from pwapv_contract._limits import STATE_BOUND_DEFAULT
from pwapv_jax._evaluate import DTYPES
from pwapv_jax._integrate import FIXED_STEP_METHODS
from pwapv_jax._metrics import HEADINGS, INCLUDE_S1, SETTLE_POS, SETTLE_THETA, SETTLE_WINDOW
from pwapv_jax._model import MOTOR_LAWS
from pwapv_jax._paths import MAX_CURVATURE
from pwapv_jax._perturb import (
    FIELDS as PERTURBATION_FIELDS,
    MISMATCH_PARAMS,
    NOISE_CHANNELS,
    PARAM_LEVEL,
    TORQUE_FIELDS,
)
from pwapv_jax._sweep import (
    config_error as _err,
    NOISE_KEYS,
    SWEEP_CONFIG,
    SweepInputError as SweepInputError,
)


# the law under test: the artifact's PWAPV controller, or the Soeanto baseline on the
# artifact's robot and path (the same pairs, so the two compare)
LAWS = ("pwapv", "soeanto")
SAMPLINGS = ("grid", "sobol")
PROFILE_KINDS = ("random", "thesis", "constant")
SHARDING = ("auto", "none")
MISMATCH_DISTRIBUTIONS = ("fixed", "uniform")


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


# The stated ranges of the keys no physics bounds tighter: times [s] (the step limit bounds
# t_final / dt further), counts (the memory limit bounds the pairs further), gains, voltages,
# rates and the CPU devices a host is split into (each is a thread pool of XLA's; 10^6 of
# them take minutes to create, and more devices than cores gain nothing).
MAX_SECONDS = 1e9
MAX_COUNT = 10**9
MAX_GAIN = 1e6
MAX_VOLTAGE = 1e4
MAX_RATE = 1e6
MAX_CPU_DEVICES = 256
MAX_SOBOL = 2**40
_COUNT = Rule(lambda v: 1 <= v <= MAX_COUNT, f"must be a positive integer <= {MAX_COUNT:,}")


def _seconds(default: float, doc: str) -> Key:
    return declare("number", Rule(lambda v: _finite(v) and 0 < v <= MAX_SECONDS, f"must be a "
                                  f"positive number of seconds <= {MAX_SECONDS:g}"),
                   default=default, unit="s", doc=doc)


def _gain(doc: str) -> Key:
    return declare("number", between(0, MAX_GAIN, "1/s", low_open=True, what="a gain"),
                   default=ABSENT, unit="1/s", doc=doc)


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
# The drawn fields' ranges: {field: (its [low, high] keys)} (`_perturb.RANGED_FIELDS`).
RANGE_KEYS = {"slip": ("slip_min", "slip_max"),
              "torque_bias": ("torque_bias_min", "torque_bias_max")}


# The slip and the ends of its drawn range (`perturbation.slip`, `.slip_min`, `.slip_max`).
SLIP_RULE = Rule(lambda v: _finite(v) and abs(v) <= MAX_SLIP,
                 f"must be a velocity within ±{MAX_SLIP:g} m/s")

# The keys of the noise and the zero-order hold (`Perturbation.noise_std` and the rates).
SAMPLING_KEYS = (*(f"noise_{ch}" for ch in NOISE_KEYS), "noise_rate", "control_rate",
                 "control_delay")
PERTURBATION_KEYS = {
    **{name: _relative_error(name) for name in MISMATCH_PARAMS},
    "distribution": declare("string", one_of(MISMATCH_DISTRIBUTIONS), default=ABSENT,
                            doc="the mismatch: fixed errors, or uniform half-widths"),
    "seed": declare("integer", SEED, default=ABSENT,
                    doc="seeds the uniform draws and the noise (default 0)"),
    "torque_bias": _per_wheel(lambda v: abs(v) <= MAX_TORQUE, f"a torque within "
                              f"±{MAX_TORQUE:g}", "N m", "the disturbance's constant part"),
    "torque_amplitude": _per_wheel(lambda v: 0 <= v <= MAX_TORQUE, f"an amplitude in "
                                   f"[0, {MAX_TORQUE:g}]", "N m", "the sinusoid's amplitude"),
    "torque_frequency": _per_wheel(lambda v: 0 <= v <= MAX_FREQUENCY, f"a frequency in "
                                   f"[0, {MAX_FREQUENCY:g}]", "Hz", "the sinusoid's frequency"),
    "torque_phase": _per_wheel(lambda v: abs(v) <= 2 * math.pi, "a phase within ±2π", "rad",
                               "the sinusoid's phase"),
    "slip": declare("number", SLIP_RULE, default=ABSENT, unit="m/s",
                    doc="lateral slip velocity added to dy1/dt"),
    "slip_min": declare("number", SLIP_RULE, default=ABSENT, unit="m/s",
                        doc="the lowest slip; each pair draws U[slip_min, slip_max]"),
    "slip_max": declare("number", SLIP_RULE, default=ABSENT, unit="m/s",
                        doc="the highest slip drawn per pair"),
    "torque_bias_min": _per_wheel(lambda v: abs(v) <= MAX_TORQUE, f"a torque within "
                                  f"±{MAX_TORQUE:g}", "N m", "the lowest bias; each pair and "
                                  "wheel draws U[torque_bias_min, torque_bias_max]"),
    "torque_bias_max": _per_wheel(lambda v: abs(v) <= MAX_TORQUE, f"a torque within "
                                  f"±{MAX_TORQUE:g}", "N m", "the highest bias drawn per pair "
                                  "and wheel"),
    "torque_limit": declare("number", between(0, MAX_TORQUE, "N m", low_open=True,
                                              what="a torque"),
                            default=ABSENT, unit="N m", doc="wheel-torque clip (dynamic level)"),
    **{f"noise_{ch}": declare("number", between(0, STATE_BOUND_DEFAULT, unit,
                                                what="a standard deviation"),
                              default=ABSENT, unit=unit, doc=f"measurement noise on {ch}")
       for ch, unit in NOISE_KEYS.items()},
    "noise_rate": declare("number", between(0, MAX_RATE, "Hz", low_open=True, what="a rate"),
                          default=ABSENT, unit="Hz", doc="noise samples per second (held)"),
    "control_rate": declare("number", between(0, MAX_RATE, "Hz", low_open=True,
                                              what="a rate"),
                            default=ABSENT, unit="Hz", doc="the law's sample rate (ZOH)"),
    "control_delay": declare("integer", Rule(lambda v: v in (0, 1), "must be 0 or 1 "
                                             "(samples of delay)"),
                             default=ABSENT, doc="the held output applied one sample late"),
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


SCHEMA = Schema(SWEEP_CONFIG, {
    "simulation": {
        "level": declare("string", one_of(LEVELS), default="kinematic", doc="the loop's level"),
        "derivatives": declare("string", one_of(DERIVATIVES), default="thesis"),
        "t_final": _seconds(200.0, "the horizon"),
        "dt": _seconds(0.05, "the RK4 step; divides dt_save"),
        "dt_save": _seconds(0.5, "the metrics' sampling interval; divides t_final"),
        "saturation": declare("number", between(0, MAX_VOLTAGE, "V", low_open=True,
                                                what="a voltage"),
                          default=ABSENT, unit="V", doc="the voltage clip (actuator level)"),
        "dtype": declare("string", one_of(DTYPES), default="float64"),
        "chunk_size": declare("integer", _COUNT, default=1024,
                          doc="trajectories per compiled call"),
        "seed": declare("integer", SEED, default=0),
        "sharding": declare("string", one_of(SHARDING), default="auto"),
        "cpu_devices": declare(("string", "integer"), Rule(
            lambda v: v == "auto" or (isinstance(v, int) and 1 <= v <= MAX_CPU_DEVICES),
            f'must be "auto" or an integer in [1, {MAX_CPU_DEVICES}] (CPU devices)'),
            default="auto"),
        "k_vel": _gain("the velocity loop's gain"),
        "k_torque": _gain("the torque loop's gain"),
        "estimate_gains": declare(("number", "list"), Rule(
            lambda v: (_finite(v) and 0 < v <= MAX_GAIN) or (
                isinstance(v, (list, tuple)) and len(v) == 2
                and all(_finite(x) and 0 < x <= MAX_GAIN for x in v)),
            f"must be a gain in (0, {MAX_GAIN:g}] [1/s^2] or a list [gamma_u, gamma_r] of two"),
            default=ABSENT, unit="1/s^2",
            doc="the velocity layer's disturbance estimate (dynamic and actuator levels, the "
                "PWAPV law): the estimates of constant body accelerations follow "
                "[gamma_u, gamma_r] * [u - u_des, r - r_des]; absent: none"),
        "torque_budget": declare("number", between(0, MAX_TORQUE, "N m", low_open=True,
                                                   what="a torque"),
                                 default=ABSENT, unit="N m",
                                 doc="the torque a wheel can give (dynamic and actuator "
                                     "levels, the PWAPV law): where the torque law asks more, "
                                     "its turning part is cut first, so the speed keeps its "
                                     "authority; absent: none"),
        "law": declare("string", one_of(LAWS), default="pwapv"),
        "soeanto_k1": declare("number", between(0, MAX_GAIN, "1/s", low_open=True,
                                                what="a gain"), default=1.0,
                          unit="1/s", doc="the baseline's k1"),
        "integrator": declare("string", one_of(FIXED_STEP_METHODS), default="rk4",
                              doc="the fixed-step method (exp-motor: actuator level; dopri8: 8th "
                                  "order, 13 evaluations a step)"),
        "dead_zone": declare("number", between(0, MAX_VOLTAGE, "V", what="a width"),
                             default=ABSENT, unit="V", doc="the voltages' symmetric dead-zone"),
        "motor_law": declare("string", one_of(MOTOR_LAWS), default=ABSENT,
                             doc="the motor layer (actuator level; default \"thesis\", (5.31))"),
        "current_kp": declare("number", between(0, MAX_GAIN, "ohm", what="a gain"),
                              default=ABSENT,
                              unit="ohm", doc="the current loop's proportional gain"),
        "current_ki": declare("number", between(0, MAX_GAIN, "ohm/s", low_open=True,
                                                what="a gain"),
                              default=ABSENT, unit="ohm/s",
                              doc="the current loop's integral gain"),
    },
    "convergence": {
        "theta_tol": declare("number", between(0, 10 * math.pi, "rad", low_open=True,
                                               what="a tolerance"),
                         default=SETTLE_THETA, unit="rad"),
        "pos_tol": declare("number", between(0, STATE_BOUND_DEFAULT, "m", low_open=True,
                                             what="a tolerance"),
                       default=SETTLE_POS, unit="m"),
        "window": declare("number", default=SETTLE_WINDOW, unit="s", doc="in [0, t_final]"),
        "include_s1": declare("bool", default=INCLUDE_S1),
        "heading": declare("string", one_of(HEADINGS), default="body",
                           doc="the angle theta_tol bounds: the heading error theta (body) "
                               "or the course over the ground relative to the path (course: "
                               "atan2(u sin(theta) + slip, u cos(theta)), which a robot under "
                               "a lateral slip can bring to 0 while theta cannot)"),
    },
    "initial_conditions": {
        "sampling": declare("string", one_of(SAMPLINGS), default="grid"),
        **{axis: _ic_box(axis, REQUIRED) for axis in ("theta", "s1", "y1")},
        **{axis: _ic_box(axis, ABSENT) for axis in ("u", "r")},
        "counts": declare("table", default=ABSENT, doc="grid points per axis (sampling grid)"),
        "n": declare("integer", Rule(lambda v: 1 <= v <= MAX_SOBOL, f"must be a power of two "
                                     f"in [1, 2^{MAX_SOBOL.bit_length() - 1}]"),
                     default=ABSENT, doc="Sobol points, a power of two"),
    },
    "profiles": {
        "kind": declare("string", one_of(PROFILE_KINDS), default="random"),
        "count": declare("integer", _COUNT, default=1),
        "n_pieces": declare("integer", Rule(lambda v: 1 <= v <= MAX_PIECES,
                                        f"must be an integer in [1, {MAX_PIECES}]"), default=6),
        "c_min": _curvature("the random profiles' lowest curvature"),
        "c_max": _curvature("the random profiles' highest curvature"),
        "rate_max": declare("number", Rule(lambda v: 0 < v <= MAX_CURVATURE_RATE,
                                       f"must be a rate bound in (0, {MAX_CURVATURE_RATE:g}] "
                                       "1/(m s)"), default=ABSENT, unit="1/(m s)"),
        "curvatures": declare("list", default=ABSENT, unit="1/m", doc="kind constant"),
    },
    "validation": {"float32_subset": declare("integer", _COUNT, default=64)},
    "perturbation": PERTURBATION_KEYS,
}, SweepInputError, floats=True)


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
        if s["dt_save"] > s["t_final"]:
            raise _err("simulation", "dt_save", s["dt_save"], f"must be an interval <= "
                       f"t_final = {s['t_final']} (a multiple of dt that divides t_final)")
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
        """The motor layer's and the disturbance estimate's keys against the level, the law
        and the integrator."""
        s = self.simulation
        for key in ("estimate_gains", "torque_budget"):
            if key in s and (s["level"] == "kinematic" or s["law"] != "pwapv"):
                raise _err("simulation", key, s[key], "must not be given at the kinematic "
                           "level or with law = \"soeanto\" (it acts in the PWAPV law's "
                           "torque layer)")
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
        self._check_ranges()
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

    def _check_ranges(self) -> None:
        """The drawn slip and torque bias: both ends of a range, low <= high (per wheel), no
        fixed value beside the range, no torque bias at the kinematic level."""
        q = self.perturbation
        for name, (lo_key, hi_key) in RANGE_KEYS.items():
            given = [k for k in (lo_key, hi_key) if k in q]
            if not given:
                continue
            if name in q:
                raise _err("perturbation", given[0], q[given[0]], f"must not be given with "
                           f"perturbation.{name} (a fixed value, or a range [{lo_key}, "
                           f"{hi_key}] that each pair draws from)")
            if len(given) == 1:
                other = hi_key if given[0] == lo_key else lo_key
                raise _err("perturbation", given[0], q[given[0]], f"needs perturbation."
                           f"{other} (each pair draws U[{lo_key}, {hi_key}])")
            if name in TORQUE_FIELDS and self.simulation["level"] == "kinematic":
                raise _err("perturbation", lo_key, q[lo_key], "must not be given at level "
                           "\"kinematic\" (no wheel torques there)")
            lo, hi = ((list(v) if isinstance(v, (list, tuple)) else [v, v])
                      for v in (q[lo_key], q[hi_key]))
            if not all(a <= b for a, b in zip(lo, hi)):
                raise _err("perturbation", lo_key, q[lo_key], f"must be <= {hi_key} = "
                           f"{q[hi_key]} (on each wheel)" if name in TORQUE_FIELDS else
                           f"must be <= {hi_key} = {q[hi_key]}")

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
        if "control_delay" in q and "control_rate" not in q:
            raise _err("perturbation", "control_delay", q["control_delay"], "needs "
                       "perturbation.control_rate [Hz] (the delay is one sample of the hold)")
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
                                                    *SPEED_KEYS, *sum(RANGE_KEYS.values(), ()))
                   if k != "noise_rate")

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
                if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_COUNT:
                    raise _err("initial_conditions", f"counts.{a}", n, "must be a positive "
                               f"integer <= {MAX_COUNT:,}")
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
    return read_config(path, SWEEP_CONFIG, SweepConfig.from_dict, SweepInputError)


def sweep_definition_text(cfg: SweepConfig) -> str:
    """The convergence definition in words (stored in the file and printed)."""
    c = cfg.convergence
    pos = "|s1|, |y1|" if c["include_s1"] else "|y1|"
    angle = ("|θ|" if c["heading"] == "body" else
             "|χ| (the course over the ground relative to the path, atan2(u sin θ + slip, "
             "u cos θ))")
    return (f"{angle} ≤ {c['theta_tol']:g} rad and {pos} ≤ {c['pos_tol']:g} m at every sample "
            f"(every {cfg.simulation['dt_save']:g} s) of the last {c['window']:g} s, and no "
            f"NaN/inf; s1 {'counts' if c['include_s1'] else 'does not count'} "
            f"(include_s1 = {'true' if c['include_s1'] else 'false'})")

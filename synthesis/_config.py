"""Synthesis configuration: a TOML file, validated on load, and the built-in `thesis` preset."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from pwapv_contract import (
    above,
    at_least,
    at_most,
    between,
    check_memory,
    ConfigInputError,
    declare,
    DEFAULT_MAX_MEMORY_GB,
    FINITE,
    finite_number,
    InputError,
    Key,
    one_of,
    read_config,
    Rule,
    Schema,
    TARGET_MODES,
    thesis,
    with_defaults,
    within,
)


FORMULATIONS = ("thesis", "two-sided", "robust")
RECOMMENDED = "robust"
APPROXIMATION_METHODS = ("fit", "thesis-table")
TRADEOFFS = ("region-first", "gains-first", "margin")
VT_FORMULATION = "virtual-target"  # parameters.formulation of the new target modes


class ConfigError(ConfigInputError):
    """A configuration value that is not allowed; the message names key, value and rule."""


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """Vehicle constants of (2.13).

    mass [kg], inertia [kg m^2], half_track c [m] (the track is 2c), wheel_radius [m].
    """

    mass: float = thesis.VEHICLE["mass"]
    inertia: float = thesis.VEHICLE["inertia"]
    half_track: float = thesis.VEHICLE["half_track"]
    wheel_radius: float = thesis.VEHICLE["wheel_radius"]


@dataclasses.dataclass(frozen=True)
class Motor:
    """DC-motor constants of (2.14)-(2.16): K_b [V s/rad], K_m [N m/A], R_a [ohm], L_a [H]."""

    K_b: float = thesis.MOTOR["K_b"]
    K_m: float = thesis.MOTOR["K_m"]
    R_a: float = thesis.MOTOR["R_a"]
    L_a: float = thesis.MOTOR["L_a"]


@dataclasses.dataclass(frozen=True)
class PathSpec:
    """Path: forward speed u = s_dot [m/s], curvature range [1/m] and rate bound [1/(m s)]."""

    speed: float = thesis.SPEED
    curvature_min: float = thesis.CURVATURE_MIN
    curvature_max: float = thesis.CURVATURE_MAX
    curvature_rate_max: float = thesis.CURVATURE_RATE_MAX


@dataclasses.dataclass(frozen=True)
class Partition:
    """Slabs of the heading error theta: `edges` cover [-pi, pi]; one slab holds 0 inside."""

    edges: tuple[float, ...] = thesis.EDGES

    @property
    def M(self) -> int:
        return len(self.edges) - 1

    @property
    def istar(self) -> int:
        """Index of the slab that holds theta = 0 strictly inside."""
        return next(i for i in range(self.M) if self.edges[i] < 0.0 < self.edges[i + 1])


@dataclasses.dataclass(frozen=True)
class Approximation:
    """Problem 3.1/3.2 settings: `fit` (least squares) or the printed `thesis-table`.

    `inflate = true` scales each region's W_A, W_a by the square of its worst dense-grid
    gauge, so that the bounds are contained on the check grid and not only at the samples.
    """

    method: str = "fit"
    samples: int = 200
    poly_order: int = 2
    check_factor: int = 20
    inflate: bool = False


@dataclasses.dataclass(frozen=True)
class LMI:
    """Problem 5.1 settings; `mu` has one value per region (a scalar is broadcast on load).

    `cond_max`, `gain_max` and `q_min` are used by the `robust` formulation only: they bound
    the condition number of Q(rho) (through q_min I <= Q <= cond_max q_min I) and the spectral
    norm of K_i(rho). `q_min` sets the scale of V1 = x1^T Q^{-1} x1, which the backstepping
    torques see through dV1/dx1; the LMIs are (nearly) invariant under Q -> s Q, mu -> s mu.
    """

    formulation: str = "thesis"
    alpha: float = thesis.ALPHA
    mu: tuple[float, ...] = (thesis.MU,) * (len(thesis.EDGES) - 1)
    eps: tuple[float, ...] = thesis.EPS
    k_lim: float = thesis.K_LIM
    lambda_max: float = thesis.LAMBDA_MAX
    Y_lim: tuple[float, ...] = thesis.Y_LIM
    grid_points: int = 20
    dense_factor: int = 10
    cond_max: float = 100.0
    gain_max: float = 1.0
    q_min: float = 1.0
    solver: str = "CLARABEL"


@dataclasses.dataclass(frozen=True)
class Target:
    """How the virtual target moves along the path (issue 11).

    `mode`: "fixed" (the thesis: s_dot = u, no certificate exists with alpha > 0), "soeanto"
    (s_dot = u cos(theta) + k1 s1) or "lmi" (s_dot = u + v, v = K_v(c) x designed by the LMIs,
    |v| <= v_max on the certified region). `k1` [1/s] is used by soeanto, `v_max` [m/s] by lmi.
    `curvature_slope_max` [1/m^2] bounds |c'(s)|: with the target's speed designed, curvature
    is a function of arc length and |c_dot| <= curvature_slope_max * max |s_dot| (the default
    20 is the thesis's |c_dot| <= 2 at s_dot = u = 0.1). The new modes use curvature
    feed-forward: r = c s_dot + K_i(c) x + k_i(c).
    """

    mode: str = "fixed"
    k1: float = 0.1
    v_max: float = 0.05
    curvature_slope_max: float = 20.0


@dataclasses.dataclass(frozen=True)
class Region:
    """The certified region and the design trade-off of the virtual-target synthesis.

    `box_theta` [rad] (< pi, so theta never wraps on the region), `box_s1`, `box_y1` [m]: the
    box where every bound used holds; the region E(c) = {x^T Q(c)^-1 x <= 1} lies inside it.
    `contains`: points [theta, s1, y1] that E(c) must hold for every c. `tradeoff`:
    "region-first" (maximise the region, then minimise the gains keeping `relax` of it) or
    "gains-first" (the reverse), or "margin" (the best-margin solution itself, within the
    caps `lmi.Y_lim` and `lmi.k_lim`; no region or gains stage). `fixed_margin`: every LMI
    <= -fixed_margin I in the design stages. `slab_multiplier`, `ellipsoid_multiplier`: the
    fixed S-procedure multipliers tau of the non-central slabs and lambda of E. `iterations`:
    convex-concave steps at most. `sample_points`: points of the sampled Lyapunov check,
    inside E and outside E each.
    """

    box_theta: float = 3.1
    box_s1: float = 2.5
    box_y1: float = 5.0
    contains: tuple = ((3.0, 0.0, 0.0), (-3.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0),
                       (0.0, 0.0, 2.0), (0.0, 0.0, -2.0))
    tradeoff: str = "region-first"
    relax: float = 0.95
    fixed_margin: float = 1e-4
    slab_multiplier: float = 0.3
    ellipsoid_multiplier: float = 0.1
    iterations: int = 6
    sample_points: int = 1_000_000


@dataclasses.dataclass(frozen=True)
class Integral:
    """Integral action on the lateral error (virtual-target formulation only).

    `enabled`: augment the design state with z = integral of y1 dt [m s] (z' = y1), so that
    the state is [theta, s1, y1, z] and the steering r~ = K_i(c) x + k_i(c) acts on z too;
    the LMIs and the whole certificate then live on the augmented state. `box` [m s]: the
    half-width of z in the region's box (Q_zz(c) <= box^2).
    """

    enabled: bool = False
    box: float = 20.0


@dataclasses.dataclass(frozen=True)
class Config:
    """A complete, validated synthesis configuration."""

    vehicle: Vehicle = Vehicle()
    motor: Motor = Motor()
    path: PathSpec = PathSpec()
    partition: Partition = Partition()
    approximation: Approximation = Approximation()
    lmi: LMI = LMI()
    target: Target = Target()
    region: Region = Region()
    integral: Integral = Integral()

    def __post_init__(self):
        _validate(self)

    def replace(self, **changes: Any) -> Config:
        """A validated copy with keys of any section changed, e.g. `replace(formulation="robust")`.

        Key names are unique across sections. Unknown names raise `ConfigError`.
        """
        data: dict[str, dict[str, Any]] = {}
        for key, value in changes.items():
            section = next((s for s, keys in CONFIG_SCHEMA.sections.items() if key in keys), None)
            if section is None:
                raise CONFIG_SCHEMA.unknown(key, [k for keys in CONFIG_SCHEMA.sections.values()
                                           for k in keys], section="")
            data.setdefault(section, {})[key] = value
        return config_from_dict(data, base=self)

    def to_dict(self) -> dict[str, Any]:
        """The configuration as plain TOML-able data (without `[integral]` while it is
        disabled, so that a design without integral action records what it always did)."""
        out = dataclasses.asdict(self)
        if not self.integral.enabled:
            del out["integral"]
        for sec in out.values():
            for k, v in sec.items():
                if isinstance(v, tuple):
                    sec[k] = [list(x) if isinstance(x, tuple) else x for x in v]
        return out


def _broadcast_mu(mu: Any, M: int) -> tuple[float, ...]:
    if isinstance(mu, (int, float)) and not isinstance(mu, bool):
        return (float(mu),) * M
    if isinstance(mu, (list, tuple)):
        return tuple(mu)
    return mu  # left for the schema to reject with the value as given


# Sane physical ranges of a wheeled mobile robot and its path, [low, high] and the unit; a
# value outside is a typo (a unit slip, 1e308, a subnormal 1e-320), and would otherwise only
# overflow the PWA fit or the LMIs into an error about some other key.
PHYSICAL_RANGES: dict[str, tuple[float, float, str]] = {
    "vehicle.mass": (1e-2, 1e4, "kg"),
    "vehicle.inertia": (1e-6, 1e5, "kg m^2"),
    "vehicle.half_track": (1e-3, 10.0, "m"),
    "vehicle.wheel_radius": (1e-3, 5.0, "m"),
    "motor.K_b": (0.0, 100.0, "V s/rad"),
    "motor.K_m": (1e-6, 100.0, "N m/A"),
    "motor.R_a": (0.0, 1e3, "ohm"),
    "motor.L_a": (1e-9, 10.0, "H"),
    "path.speed": (1e-4, 100.0, "m/s"),
    "path.curvature_min": (-1e3, 1e3, "1/m"),
    "path.curvature_max": (-1e3, 1e3, "1/m"),
    "path.curvature_rate_max": (0.0, 1e4, "1/(m s)"),
}
# Upper bounds of the size settings: beyond them the fit is ill-conditioned (theta^k reaches
# pi^16 = 9e7) or the work takes hours; `memory_estimate` bounds the memory separately.
SIZE_CAPS = {"approximation.samples": 1_000_000, "approximation.poly_order": 16,
             "approximation.check_factor": 1000, "lmi.grid_points": 10_000,
             "lmi.dense_factor": 1000, "region.iterations": 100,
             "region.sample_points": 100_000_000}


def _physical(name: str) -> Key:
    low, high, unit = PHYSICAL_RANGES[name]
    return declare("number", FINITE, within(low, high, f"must be in [{low:g}, {high:g}] {unit} "
                                                      "(a physical range for a wheeled mobile "
                                                      "robot)"), unit=unit)


def _count(name: str, low: int) -> Key:
    high = SIZE_CAPS[name]
    return declare("integer", at_least(low, f"must be an integer >= {low} and <= {high:,}"),
                   at_most(high, f"must be an integer in [{low}, {high:,}]"))


# The stated ranges of the design settings: (low, high, unit, low open, high open). The
# decay rate alpha [1/s] of V' <= -alpha V is kept below 1 1/s: the shipped designs use 0.01
# to 0.02 and the tuner searches [0, 0.05]; the LMIs accept any alpha >= 0, but a larger one
# is a typo that leaves the SDP infeasible or numerically broken (1e308 overflows the solver).
# The multipliers, tolerances and caps span many decades around the thesis's values
# (eps_1 = 7.2e6, mu = -100, Y_lim = 20), so that every tuned value fits.
DESIGN_RANGES: dict[str, tuple[float, float, str, bool, bool]] = {
    "lmi.alpha": (0.0, 1.0, "1/s", False, True),
    "lmi.mu": (-1e6, 0.0, "", False, True),
    "lmi.eps": (1e-12, 1e12, "", False, False),
    "lmi.k_lim": (0.0, 1e6, "", True, False),
    "lmi.lambda_max": (0.0, 1e6, "", True, False),
    "lmi.Y_lim": (0.0, 1e6, "", True, False),
    "lmi.cond_max": (1.0, 1e8, "", False, False),
    "lmi.gain_max": (0.0, 1e6, "", True, False),
    "lmi.q_min": (1e-6, 1e6, "", False, False),
    "target.k1": (0.0, 100.0, "1/s", False, False),
    "target.v_max": (0.0, 100.0, "m/s", False, False),
    "target.curvature_slope_max": (0.0, 1e6, "1/m^2", False, False),
    "region.box_s1": (0.0, 1e3, "m", True, False),
    "region.box_y1": (0.0, 1e3, "m", True, False),
    "region.relax": (0.0, 1.0, "", True, False),
    "region.fixed_margin": (0.0, 1.0, "", True, False),
    "region.slab_multiplier": (0.0, 1e3, "", True, False),
    "region.ellipsoid_multiplier": (0.0, 1e3, "", False, False),
    "integral.box": (0.0, 1e6, "m s", True, False),
}


def design_rule(name: str) -> Rule:
    """The rule of design setting `name` (a key of `DESIGN_RANGES`): a finite number in its
    stated range."""
    low, high, unit, low_open, high_open = DESIGN_RANGES[name]
    return between(low, high, unit, low_open, high_open)


def _ranged(name: str) -> Key:
    return declare("number", design_rule(name), unit=DESIGN_RANGES[name][2])


def _vector(n: int | tuple[int, ...], text: str, name: str) -> Key:
    sizes = (n,) if isinstance(n, int) else n
    return Key("list", (Rule(lambda v: len(v) in sizes, text),), each=(design_rule(name),),
               unit=DESIGN_RANGES[name][2])


def _edges_increase(edges: tuple) -> bool:
    return all(b > a for a, b in zip(edges, edges[1:]))


def _sections(**sections: tuple[type, dict[str, Key]]) -> dict[str, dict[str, Key]]:
    """Each section's keys with their defaults taken from its dataclass, which must declare
    exactly these fields (one declaration of each default: the dataclass's)."""
    for name, (cls, keys) in sections.items():
        if {f.name for f in dataclasses.fields(cls)} != set(keys):
            raise TypeError(f"[{name}]: the schema's keys differ from {cls.__name__}'s fields")
    return {name: with_defaults(keys, cls()) for name, (cls, keys) in sections.items()}


CONFIG_SCHEMA = Schema("config", _sections(
    vehicle=(Vehicle, {k: _physical(f"vehicle.{k}") for k in
                       ("mass", "inertia", "half_track", "wheel_radius")}),
    motor=(Motor, {k: _physical(f"motor.{k}") for k in ("K_b", "K_m", "R_a", "L_a")}),
    path=(PathSpec, {k: _physical(f"path.{k}") for k in
                     ("speed", "curvature_min", "curvature_max", "curvature_rate_max")}),
    partition=(Partition, {"edges": declare(
        "list",
        Rule(lambda e: len(e) >= 3 and all(finite_number(x) for x in e),
             "must be a list of at least 3 finite numbers"),
        Rule(_edges_increase, "must be strictly increasing"),
        Rule(lambda e: abs(e[0] + math.pi) <= 1e-9 and abs(e[-1] - math.pi) <= 1e-9,
             "must cover [-pi, pi]: first edge -3.141592653589793, last 3.141592653589793"),
        Rule(lambda e: all(abs(x) > 1e-12 for x in e),
             "0 must lie strictly inside one slab, not on an edge"), unit="rad")}),
    approximation=(Approximation, {
        "method": declare("string", one_of(APPROXIMATION_METHODS)),
        "samples": _count("approximation.samples", 10),
        "poly_order": _count("approximation.poly_order", 0),
        "check_factor": _count("approximation.check_factor", 20),
        "inflate": declare("bool")}),
    lmi=(LMI, {
        "formulation": declare("string", one_of(FORMULATIONS)),
        "alpha": _ranged("lmi.alpha"),
        "mu": Key(("number", "list"), each=(design_rule("lmi.mu"),)),
        "eps": _vector(6, "must be a list of 6 numbers (eps_1 ... eps_6)", "lmi.eps"),
        "k_lim": _ranged("lmi.k_lim"), "lambda_max": _ranged("lmi.lambda_max"),
        "Y_lim": _vector((3, 4), "must be a list of 3 numbers (one per state), or 4 with "
                                 "integral.enabled = true (the 4th for z)", "lmi.Y_lim"),
        "grid_points": _count("lmi.grid_points", 2),
        "dense_factor": _count("lmi.dense_factor", 10),
        "cond_max": _ranged("lmi.cond_max"),
        "gain_max": _ranged("lmi.gain_max"), "q_min": _ranged("lmi.q_min"),
        "solver": declare("string", one_of(("CLARABEL", "SCS")))}),
    target=(Target, {
        "mode": declare("string", one_of(TARGET_MODES)),
        **{k: _ranged(f"target.{k}") for k in ("k1", "v_max", "curvature_slope_max")}}),
    region=(Region, {
        "box_theta": declare("number", above(0, "must be a number > 0"), Rule(
            lambda v: v < math.pi, "must be < pi = 3.141592653589793 (theta must not wrap on "
                                   "the certified region)")),
        "box_s1": _ranged("region.box_s1"), "box_y1": _ranged("region.box_y1"),
        "contains": declare("list", Rule(lambda c: all(
            isinstance(x, tuple) and len(x) == 3 and all(finite_number(e) for e in x) for x in c),
            "must be a list of [theta, s1, y1] points")),
        "tradeoff": declare("string", one_of(TRADEOFFS)),
        **{k: _ranged(f"region.{k}") for k in ("relax", "fixed_margin", "slab_multiplier",
                                               "ellipsoid_multiplier")},
        "iterations": _count("region.iterations", 1),
        "sample_points": _count("region.sample_points", 1000)}),
    integral=(Integral, {"enabled": declare("bool"), "box": _ranged("integral.box")}),
), ConfigError)
_fail = CONFIG_SCHEMA.fail


def _validate(cfg: Config) -> None:
    """Every key's own checks (`CONFIG_SCHEMA`), then the checks across keys."""
    for name in CONFIG_SCHEMA.sections:
        sec = getattr(cfg, name)
        CONFIG_SCHEMA.check_section(name, {f.name: getattr(sec, f.name)
                                    for f in dataclasses.fields(sec)})
    p, a, m = cfg.path, cfg.approximation, cfg.lmi
    if p.curvature_min >= p.curvature_max:
        _fail("path.curvature_min", p.curvature_min,
              f"must be < path.curvature_max = {p.curvature_max!r}")
    if a.method == "thesis-table":
        edges = cfg.partition.edges
        if len(edges) != len(thesis.EDGES) or any(
            abs(x - y) > 1e-9 for x, y in zip(edges, thesis.EDGES)
        ):
            _fail("approximation.method", a.method,
                  "the printed table (6.6)/(6.8)/(6.9) is only valid for the thesis partition "
                  f"{[round(e, 6) for e in thesis.EDGES]}; use method = 'fit'")
        if abs(p.speed - thesis.SPEED) > 1e-12:
            _fail("approximation.method", a.method,
                  "the printed table (6.6) is only valid for path.speed = 0.1")
    M = cfg.partition.M
    if not isinstance(m.mu, tuple) or len(m.mu) != M:
        _fail("lmi.mu", m.mu, f"must be one number or a list of {M} (one per region)")
    t, r = cfg.target, cfg.region
    if t.mode == "soeanto" and t.k1 <= 0:
        _fail("target.k1", t.k1, "must be > 0 for mode 'soeanto' (s1 would not be regulated)")
    if t.mode == "lmi" and t.v_max <= 0:
        _fail("target.v_max", t.v_max, "must be > 0 for mode 'lmi'")
    _validate_integral(cfg)
    box = (r.box_theta, r.box_s1, r.box_y1)
    for j, x in enumerate(r.contains):
        if any(abs(e) > b for e, b in zip(x, box)):
            _fail(f"region.contains[{j}]", list(x),
                  f"must lie inside the box [box_theta, box_s1, box_y1] = {list(box)}")


def _validate_integral(cfg: Config) -> None:
    """`[integral]` only with the virtual-target formulation; a 4-entry `lmi.Y_lim` only
    with it enabled."""
    if cfg.integral.enabled and cfg.target.mode == "fixed":
        _fail("integral.enabled", True, f"is allowed only with the {VT_FORMULATION!r} "
              f"formulation (target.mode = 'soeanto' or 'lmi'), not target.mode = 'fixed'")
    if len(cfg.lmi.Y_lim) == 4 and not cfg.integral.enabled:
        _fail("lmi.Y_lim", list(cfg.lmi.Y_lim), "must be a list of 3 numbers (one per state); "
              "a 4th (for z) only with integral.enabled = true")


def Y_lim_of(cfg: Config) -> tuple[float, ...]:
    """`lmi.Y_lim` for the design state: with integral action a 3-entry cap gets 1e6 (no
    cap) for z."""
    Y = tuple(float(y) for y in cfg.lmi.Y_lim)
    return Y + (1e6,) if cfg.integral.enabled and len(Y) == 3 else Y


# Memory per unit of the size settings [bytes], measured with the peak RSS of `Synthesizer`
# on the thesis data (samples 200 -> 2000: +314 MB, 175 kB per sample; grid_points 20 -> 320
# with 5 regions: +85 MB built, 56 kB per point and region, doubled here for the solve).
BYTES_PER_SAMPLE = 200e3
BYTES_PER_GRID_POINT_REGION = 120e3


def memory_estimate(cfg: Config) -> dict[str, float]:
    """Rough memory [bytes] that synthesizing `cfg` needs, by the setting that drives it.

    **Returns:** `{key: bytes}` for "approximation.samples" (problem 3.2's constraints, one
    pair of LMIs per sample), "approximation.poly_order" (the polynomial terms of every
    sample), "approximation.check_factor" (the dense containment grid), "lmi.grid_points"
    (problem 5.1, its LMIs at every grid point and region) and "lmi.dense_factor" (the
    re-check's dense grid). Within a factor of about two of the measured peak.
    """
    a, m, n = cfg.approximation, cfg.lmi, 3
    M = cfg.partition.M
    return {
        "approximation.samples": BYTES_PER_SAMPLE * a.samples,
        "approximation.poly_order": 10.0 * a.samples * (a.poly_order + 1) * n * 8,
        "approximation.check_factor": 8.0 * a.check_factor * a.samples * n * 8,
        "lmi.grid_points": BYTES_PER_GRID_POINT_REGION * m.grid_points * M,
        "lmi.dense_factor": 8.0 * (m.grid_points - 1) * m.dense_factor * M * 100,
    }


def check_size(cfg: Config, max_memory_gb: float = DEFAULT_MAX_MEMORY_GB) -> None:
    """Refuse a configuration whose estimated memory (`memory_estimate`) is above the limit.

    **Arguments:** `cfg`: a validated config; `max_memory_gb`: the limit [GB] (`pwapv
    synthesize --max-memory`). **Raises:** `ConfigError` naming the key that needs the most.
    """
    parts = memory_estimate(cfg)
    key = max(parts, key=parts.get)
    section, name = key.split(".")
    value = getattr(getattr(cfg, section), name)
    try:
        check_memory(sum(parts.values()), f"config key '{key}' = {value!r}", max_memory_gb,
                     hint=f"lower {key}")
    except InputError as err:
        raise ConfigError(str(err)) from None


def config_from_dict(data: dict[str, Any], base: Config | None = None) -> Config:
    """Build a validated `Config` from parsed TOML; missing keys keep `base`'s values.

    **Arguments:**

    - `data`: a mapping of section name to a mapping of key to value.
    - `base`: the configuration whose values fill missing keys (default: the thesis preset).

    **Raises:** `ConfigError` naming the key, the value and what is allowed.
    """
    base = base or Config()
    kwargs: dict[str, Any] = {}
    for name, table in CONFIG_SCHEMA.given(data).items():
        values = {key: tuple(tuple(x) if isinstance(x, list) else x for x in value)
                  if isinstance(value, list) else value  # nested lists (region.contains) too,
                  for key, value in table.items()}  # so that configs compare equal
        kwargs[name] = dataclasses.replace(getattr(base, name), **values)
    M = len(kwargs.get("partition", base.partition).edges) - 1
    lmi = kwargs.get("lmi", base.lmi)
    if "mu" in data.get("lmi", {}):
        lmi = dataclasses.replace(lmi, mu=_broadcast_mu(data["lmi"]["mu"], M))
    elif len(set(lmi.mu)) == 1:
        # "One value for all regions" carries over to a partition with another region count.
        lmi = dataclasses.replace(lmi, mu=(lmi.mu[0],) * M)
    kwargs["lmi"] = lmi
    return dataclasses.replace(base, **kwargs)


def load_config(path: str | Path) -> Config:
    """Read and validate a synthesis TOML file (see `pwapv/examples/thesis.toml`)."""
    return read_config(path, "config", config_from_dict, ConfigError)


# The recommended sound formulation's LMI settings, on the thesis's own mu = -100. The robust
# LMIs are nearly invariant under Q -> s Q, mu -> s mu, so the pair (q_min, mu) sets the scale
# of V1 = x1^T Q^-1 x1, which the backstepping torques see through dV1/dx1. With q_min = 1 the
# best mu is about -3 and the actuator-level peak voltage is 86 V; with q_min = 30 at mu = -100
# it is 12.9 V, with cond Q <= 2 and |K| <= 0.33 (README, "The formulations on the thesis data").
RECOMMENDED_LMI = {"formulation": RECOMMENDED, "q_min": 30.0}


def recommended(cfg: Config) -> Config:
    """The same data (model, bounds, limits) with the recommended formulation's LMI settings."""
    return cfg.replace(**RECOMMENDED_LMI)


# The recommended virtual-target design (issue 11): Soeanto's target with k1 = 0.1 1/s and
# LMI-designed steering, alpha = 0.02, an 11-point grid holding c = 0 (the re-check covers the
# intervals between the points). The region must hold theta0 = +-3.13 rad (99.6 % of pi; the
# box is |theta| <= 3.1415 < pi), s1 = +-1 m and y1 = +-2 m. The steering is the best-margin
# solution (tradeoff "margin") with |Y_theta| <= 2.375 (K_theta ~ -0.25: the turning
# acceleration K_theta r~ stays under 1 rad/s^2, i.e. under 20 V on the thesis robot; 3 before
# session 6, too fast a steering once the backstepping adds its -dV1/dtheta term) and
# slab multiplier tau = 0.1 (0.3 leaves no feasible point under a cap of 3); README, "The
# design's settling time and voltages" and "The steering cap against actuator-level settling".
# `pwapv/examples/thesis-vt.toml` writes it out.
THESIS_VT = {"mode": "soeanto", "k1": 0.1, "alpha": 0.02, "grid_points": 11,
             "box_theta": 3.1415, "tradeoff": "margin", "slab_multiplier": 0.1,
             "Y_lim": (2.375, 20.0, 20.0), "iterations": 3,
             "contains": ((3.13, 0.0, 0.0), (-3.13, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0),
                          (0.0, 0.0, 2.0), (0.0, 0.0, -2.0))}


# The virtual-target design with integral action on y1 (z = integral of y1 dt, [integral]):
# THESIS_VT on the augmented state [theta, s1, y1, z]. The integral state slows the certified
# decay and shrinks what a common quadratic V can hold: with the w = c s_dot rotation of
# (s1, y1) (|w| <= 0.35 1/s here), z' = y1 and theta held in |theta| <= 3.1415, the central
# slab's LMI alone has no solution for alpha = 0.02 with y1 = +-2 m in E (nor for alpha =
# 0.01 with theta0 = +-2.5 rad and y1 = +-1 m after 10 convex-concave steps). This preset
# takes alpha = 0.005 1/s, E holding theta0 = +-2.5 rad, s1 = +-1 m, y1 = +-1 m (z = 0),
# |z| <= 30 m s, cond Q <= 1e4 (Q_zz is two orders above Q_s1s1) and 8 convex-concave steps.
# `pwapv/examples/thesis-vt-integral.toml` writes it out.
THESIS_VT_INTEGRAL = {**THESIS_VT, "alpha": 0.005, "cond_max": 1e4, "iterations": 8,
                      "enabled": True, "box": 30.0,
                      "contains": ((2.5, 0.0, 0.0), (-2.5, 0.0, 0.0), (0.0, 1.0, 0.0),
                                   (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0))}


PRESETS = {"thesis": Config, "thesis-robust": lambda: recommended(Config()),
           "thesis-vt": lambda: Config().replace(**THESIS_VT),
           "thesis-vt-integral": lambda: Config().replace(**THESIS_VT_INTEGRAL)}


def preset(name: str) -> Config:
    """A built-in configuration. `thesis` holds the chapter 6 values, with c = 0.10 m.

    `thesis-robust` is the same data with the recommended formulation (`recommended`).
    `thesis-vt` is the same data with the recommended virtual-target design (`THESIS_VT`:
    Soeanto's target, k1 = 0.1 1/s, alpha = 0.02, 11 grid points).

    `thesis-vt-integral` is `thesis-vt` with integral action on y1 (`THESIS_VT_INTEGRAL`:
    the state [theta, s1, y1, z], z = integral of y1 dt, alpha = 0.005, a smaller region).

    Only `thesis-vt` and `thesis-vt-integral` are certified on the thesis data (see the
    findings in the docs); `thesis` is the faithful reproduction, and its gains are too large
    to simulate.

    The chapter's text says c = 0.20 m, but its equations (6.19), (6.20) and (6.28) use
    c = 0.10 m (track 2c = 0.20 m).
    """
    if name not in PRESETS:
        raise ConfigError(f"preset '{name}' is unknown; allowed: {', '.join(PRESETS)}")
    return PRESETS[name]()

"""The `pwapv tune` configuration: its schema, `TuneConfig`, and the checks across keys.

`load_tune_config` reads and validates a TOML file (see `pwapv/examples/tune.toml`); every bad
key is a one-line `TuneConfigError` naming the key, the value and the rule. The base synthesis
config a study starts from is `base_synthesis_config`, and the evaluation settings every
evaluation of a study shares are `eval_settings`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pwapv_jax as pj
import synthesis
from pwapv_contract import (
    at_least,
    at_most,
    between,
    check_memory,
    check_steps,
    ConfigInputError,
    declare,
    finite_number,
    InputError,
    interval_text,
    Key,
    LEVELS,
    one_of,
    read_config,
    Rule,
    Schema,
    SEED,
    SEED_MAX,
    state_bound,
    state_bound_text,
    thesis,
    with_defaults,
)

from ._sweep_config import BYTES_PER_CALL_TRAJECTORY, BYTES_PER_PAIR


MIN_HELDOUT_SETS = 8  # a paired t-interval over fewer sets is too wide to decide anything


class TuneConfigError(ConfigInputError):
    """A tuning configuration value that is not allowed."""


@dataclasses.dataclass(frozen=True)
class EvalSet:
    """A seeded set of (initial condition, profile) pairs: n_ic x n_profiles trajectories."""

    n_ic: int = 64
    n_profiles: int = 16
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A validated `pwapv tune` configuration (see `pwapv/examples/tune.toml`)."""

    base_preset: str | None = "thesis-robust"
    base_config: str | None = None
    formulation: str | None = None
    alpha: tuple[float, float] = (0.0, 0.05)
    mu_abs: tuple[float, float] = (0.3, 300.0)
    mu_mode: str = "shared"
    eps: tuple[tuple[float, float], ...] = ((1e3, 1e8), (1.0, 1e3), (1.0, 1e3), (1.0, 1e4),
                                            (1.0, 1e3), (1e-2, 10.0))
    tune_eps: bool | None = None
    # The virtual-target search space (base target.mode "soeanto" or "lmi"): [low, high] of
    # each key searched, None = kept at the base's value (see VT_SEARCH).
    k1: tuple[float, float] | None = None
    v_max: tuple[float, float] | None = None
    relax: tuple[float, float] | None = None
    slab_multiplier: tuple[float, float] | None = None
    ellipsoid_multiplier: tuple[float, float] | None = None
    searched: tuple[str, ...] = ()  # the [search] keys the file names
    level: str = "kinematic"
    t_final: float = 200.0
    dt: float = 0.05
    dt_save: float = 1.0
    theta_tol: float = pj.SETTLE_THETA
    pos_tol: float = pj.SETTLE_POS
    window: float = pj.SETTLE_WINDOW
    include_s1: bool = pj.INCLUDE_S1
    backstepping_gain: float | str = 1.0
    theta_range: tuple[float, float] = (-math.pi, math.pi)
    s1_range: tuple[float, float] = (-1.0, 1.0)
    y1_range: tuple[float, float] = (-1.0, 1.0)
    chunk_size: int = 1024
    # The search's evaluation precision; the held-out verdict always runs in float64.
    dtype: str = "float64"
    # The fixed-step method of every evaluation (search and held-out): "rk4" or "dopri8".
    integrator: str = "rk4"
    search: EvalSet = EvalSet()
    heldout: EvalSet = EvalSet(seed=1)
    heldout_sets: int = 8
    v_limit: float = thesis.V_CLAIM
    w_voltage: float = 0.0
    w_gain: float = 0.0
    w_margin: float = 0.0
    sampler_seed: int = 0
    refine_steps: int = 0
    refine_learning_rate: float = 1e-2
    refine_n_ic: int = 16
    refine_t_final: float = 60.0
    refine_lyapunov_samples: int = 1_000_000
    # Where the study lives: None = the journal file in the --out folder (one host); an
    # Optuna database URL (postgresql://..., sqlite:///...) = shared by runs on any host.
    storage: str | None = None
    grace_period: int = 60  # s without a heartbeat after which a database trial is dead


STORAGE_DRIVERS = ("postgresql", "postgresql+psycopg2", "postgresql+psycopg", "sqlite")


def storage_url_problem(url: str) -> str | None:
    """Why `url` is not a database URL `pwapv tune` can share a study through (None: fine)."""
    import sqlalchemy

    try:
        u = sqlalchemy.engine.make_url(url)
    except Exception:  # sqlalchemy's ArgumentError, or a bad port number
        return "is not a database URL"
    if u.drivername not in STORAGE_DRIVERS:
        return f"has the database driver {u.drivername!r}; allowed: {', '.join(STORAGE_DRIVERS)}"
    if u.drivername == "sqlite":
        return (None if u.database and u.database != ":memory:"
                else "needs a database file (sqlite:///path/to/study.db)")
    if not u.database:
        return "needs a database name (postgresql://user@host:port/database)"
    return None


_STORAGE_TEXT = ("must be an Optuna database URL, postgresql://user@host:port/database or "
                 "sqlite:///path/to/study.db")


def _is_interval(v) -> bool:
    return isinstance(v, (list, tuple)) and len(v) == 2 and all(finite_number(x) for x in v)


_INTERVAL = (Rule(_is_interval, "must be a list [low, high] of two finite numbers"),
             Rule(lambda v: v[0] < v[1], "needs low < high"))
_LOG_INTERVAL = (*_INTERVAL, Rule(lambda v: v[0] > 0, "needs low > 0 (searched on a log "
                                                      "scale)"))


def _range(axis: str) -> Key:
    return declare("list", *_INTERVAL, Rule(lambda v: max(abs(v[0]), abs(v[1])) <=
                                            state_bound(axis),
                                            f"must lie within {state_bound_text(axis)}"),
                   field=f"{axis}_range", unit=state_bound_text(axis).split()[-1])


def _count(low: int, field: str, *more: Rule, text: str = "") -> Key:
    return declare("integer", at_least(low, text or f"must be an integer >= {low}"), *more,
                   field=field)


def _seed(field: str) -> Key:
    return declare("integer", SEED, field=field)


def _in_design(name: str, transform=lambda x: x) -> Rule:
    """A searched interval whose ends both lie in the synthesis key `name`'s stated range
    (`synthesis.DESIGN_RANGES`), after `transform` (-x for mu_abs, searched as |mu|)."""
    low, high, unit, low_open, high_open = synthesis.DESIGN_RANGES[name]
    shown = name
    if transform(1.0) < 0:  # |mu|: the range of -mu, its ends swapped
        low, high, low_open, high_open = -high or 0.0, -low, high_open, low_open
        shown = f"|{name}|"
    rule = between(low, high, unit, low_open, high_open)
    return Rule(lambda v: all(rule.test(x) for x in v),
                f"must lie within {interval_text(low, high, unit, low_open, high_open)} (the "
                f"allowed range of the synthesis config key {shown})")


# The virtual-target search keys (synthesis.VT_TUNABLE holds which mode uses which); those in
# VT_LOG are positive scales, searched on a log scale. The fixed-target keys of [search].
VT_SEARCH = ("k1", "v_max", "relax", "slab_multiplier", "ellipsoid_multiplier")
VT_LOG = ("k1", "v_max", "slab_multiplier")
FIXED_SEARCH = ("mu_abs", "mu_mode", "eps", "tune_eps")
VT_SECTION = {"k1": "target", "v_max": "target", "relax": "region", "slab_multiplier": "region",
              "ellipsoid_multiplier": "region"}  # each VT key's section of the synthesis config

_PROFILES_PER_SET = at_most(pj.PROFILE_SEED_STRIDE, f"must be <= {pj.PROFILE_SEED_STRIDE} "
                                                    "(profiles per set)")
# Upper bounds of the tuning counts: beyond them one study runs for days.
TUNE_CAPS = {"heldout.sets": 1000, "refine.steps": 10_000,
             "refine.lyapunov_samples": 100_000_000}
# The stated ranges of the other numbers: times [s] (the step limit bounds t_final / dt
# further), counts of pairs or trajectories (the memory limit bounds them further), the
# voltage limit [V], the backstepping gain [1/s] and the objective's weights.
MAX_SECONDS = 1e9
MAX_COUNT = 10**9
MAX_VOLTAGE = 1e4
MAX_GAIN = 1e6
MAX_WEIGHT = 1e6
# `pwapv tune --trials` and `--workers` at most: a study of more trials runs for months, and
# each worker is a process of its own (JAX and cvxpy, about 1 GB each).
MAX_TRIALS = 100_000
MAX_WORKERS = 256

# Each key's `field` is its TuneConfig attribute ("search.n_ic": `TuneConfig.search.n_ic`),
# whose default is the key's.
SCHEMA = Schema("tune config", {section: with_defaults(keys, TuneConfig()) for section, keys in {
    "base": {
        "preset": declare("string", one_of(synthesis.PRESETS), field="base_preset"),
        "config": declare("string", field="base_config",
                          doc="the path of a synthesis TOML file"),
        "formulation": declare("string", one_of(synthesis.FORMULATIONS))},
    "search": {
        "alpha": declare("list", *_INTERVAL, Rule(lambda v: v[0] >= 0, "needs low >= 0 "
                                                                       "(alpha >= 0)"),
                         _in_design("lmi.alpha"), unit="1/s"),
        "mu_abs": declare("list", *_LOG_INTERVAL, _in_design("lmi.mu", lambda x: -x)),
        "mu_mode": declare("string", one_of(("shared", "per-region"))),
        "eps": Key("list", (Rule(lambda v: len(v) == 6, "must be a list of 6 intervals "
                                                        "[low, high]"),),
                   each=(*_LOG_INTERVAL, _in_design("lmi.eps"))),
        "tune_eps": declare("bool"),
        # the virtual-target search space (a base target.mode "soeanto" or "lmi"; VT_SEARCH)
        **{k: declare("list", *(_LOG_INTERVAL if k in VT_LOG else _INTERVAL),
                      Rule(lambda v: v[0] >= 0, "needs low >= 0"),
                      _in_design(f"{VT_SECTION[k]}.{k}"))
           for k in VT_SEARCH if k != "relax"},
        "relax": declare("list", *_INTERVAL, Rule(lambda v: v[0] > 0 and v[1] <= 1,
                                                  "must lie in (0, 1]")),
        "sampler_seed": _seed("sampler_seed")},
    "objective": {
        "level": declare("string", one_of(LEVELS)),
        **{k: declare("number", between(0, high, u, low_open=True), unit=u) for k, high, u in (
            ("t_final", MAX_SECONDS, "s"), ("dt", MAX_SECONDS, "s"),
            ("dt_save", MAX_SECONDS, "s"), ("theta_tol", 10 * math.pi, "rad"),
            ("pos_tol", 1e3, "m"))},
        "window": declare("number", between(0, MAX_SECONDS, "s"), unit="s"),
        "include_s1": declare("bool"),
        "backstepping_gain": declare(("number", "string"), Rule(
            lambda g: g == "alpha/2" or (finite_number(g) and 0 < g <= MAX_GAIN),
            f'must be a number in {interval_text(0, MAX_GAIN, "1/s", low_open=True)} or '
            '"alpha/2"')),
        **{f"{axis}_range": _range(axis) for axis in ("theta", "s1", "y1")},
        "chunk_size": _count(1, "chunk_size", at_most(MAX_COUNT)),
        "dtype": declare("string", one_of(pj.DTYPES)),
        "integrator": declare("string", one_of(pj.EXPLICIT_METHODS)),
        "n_ic": _count(1, "search.n_ic", at_most(MAX_COUNT)),
        "n_profiles": _count(1, "search.n_profiles", _PROFILES_PER_SET),
        "seed": _seed("search.seed"),
        "v_limit": declare("number", between(0, MAX_VOLTAGE, "V", low_open=True), unit="V"),
        **{k: declare("number", between(0, MAX_WEIGHT)) for k in ("w_voltage", "w_gain",
                                                                  "w_margin")}},
    "heldout": {
        "n_ic": _count(1, "heldout.n_ic", at_most(MAX_COUNT)),
        "n_profiles": _count(1, "heldout.n_profiles", _PROFILES_PER_SET),
        "seed": _seed("heldout.seed"),
        "sets": _count(MIN_HELDOUT_SETS, "heldout_sets", at_most(TUNE_CAPS["heldout.sets"]),
                       text=f"must be an integer >= {MIN_HELDOUT_SETS} (independent held-out "
                            "sets of the paired comparison)")},
    "study": {
        "storage": declare("string", Rule(lambda v: storage_url_problem(v) is None,
                                          _STORAGE_TEXT), field="storage",
                           doc="where the study lives, shared by runs on any host (default: "
                               "the journal file in the --out folder)"),
        "grace_period": declare("integer", at_least(2, "must be an integer >= 2"),
                                at_most(86_400), field="grace_period", unit="s",
                                doc="a database trial without a heartbeat for this long is "
                                    "marked FAIL, its worker dead, and its slot taken over")},
    "refine": {
        "steps": _count(0, "refine_steps", at_most(TUNE_CAPS["refine.steps"])),
        "learning_rate": declare("number", between(0, 1e3, low_open=True),
                                 field="refine_learning_rate"),
        "n_ic": _count(1, "refine_n_ic", at_most(MAX_COUNT)),
        "t_final": declare("number", between(0, MAX_SECONDS, "s", low_open=True),
                           field="refine_t_final", unit="s"),
        "lyapunov_samples": _count(1, "refine_lyapunov_samples",
                                   at_most(TUNE_CAPS["refine.lyapunov_samples"]))},
}.items()}, TuneConfigError)
_fail = SCHEMA.fail


def tune_config_from_dict(data: dict) -> TuneConfig:
    """Validate parsed TOML into a `TuneConfig`; errors name the key, value and rule."""
    kw: dict[str, Any] = {}
    sets: dict[str, dict[str, Any]] = {"search": {}, "heldout": {}}
    for section, table in SCHEMA.given(data).items():
        for name, value in SCHEMA.check_section(section, table).items():
            target = SCHEMA.sections[section][name].field or name
            if isinstance(value, list):  # intervals as tuples of floats
                value = tuple(tuple(map(float, v)) if name == "eps" else float(v)
                              for v in value)
            if "." in target:
                s, k = target.split(".")
                sets[s][k] = value
            else:
                kw[target] = value
    for s, values in sets.items():
        kw[s] = dataclasses.replace(getattr(TuneConfig, s), **values)
    if isinstance(data.get("search"), dict):
        kw["searched"] = tuple(data["search"])
    if "base_config" in kw and "base_preset" not in kw:
        kw["base_preset"] = None
    cfg = TuneConfig(**kw)
    _validate(cfg)
    return cfg


def _validate(cfg: TuneConfig) -> None:
    """The checks across keys (each key's own are `SCHEMA`'s)."""
    if (cfg.base_preset is None) == (cfg.base_config is None):
        _fail("base.preset", cfg.base_preset, "give exactly one of base.preset and base.config")
    seeds = range(cfg.heldout.seed, cfg.heldout.seed + cfg.heldout_sets)
    if seeds.stop - 1 > SEED_MAX:
        _fail("heldout.seed", cfg.heldout.seed, f"must leave the held-out sets' seeds "
              f"heldout.seed + k (k < heldout.sets = {cfg.heldout_sets}) <= {SEED_MAX} (32 bits)")
    if cfg.search.seed in seeds:
        _fail("heldout.seed", cfg.heldout.seed,
              f"the held-out sets use seeds {seeds.start}..{seeds.stop - 1} (heldout.seed + k "
              f"for k < heldout.sets), which must not include objective.seed = "
              f"{cfg.search.seed}, the search set")
    _validate_sizes(cfg)
    if cfg.base_config is not None:  # the base synthesis config is valid, before any worker
        try:
            synthesis.load_config(cfg.base_config)
        except synthesis.ConfigError as err:
            raise TuneConfigError(f"tune config key 'base.config': {err}") from None
    _validate_mode(cfg)


def _validate_mode(cfg: TuneConfig) -> None:
    """The search keys, the refinement and the convergence test fit the base's target mode."""
    mode = base_synthesis_config(cfg).target.mode
    used = synthesis.vt_keys(mode)
    for key in cfg.searched:
        if (key in FIXED_SEARCH and mode != "fixed") or (key in VT_SEARCH and key not in used):
            v = getattr(cfg, key)
            _fail(f"search.{key}", list(v) if isinstance(v, tuple) else v,
                  f"is not used by the base's target.mode "
                  f"= '{mode}' (its search keys: {', '.join(('alpha',) + used)})")
    if mode != "fixed" and cfg.refine_steps > 0:
        # refine_best (gains, re-check, sampled check of a refined artifact) has not been
        # tested on the designed target's artifacts: refused rather than trusted.
        _fail("refine.steps", cfg.refine_steps, f"must be 0 with the base's target.mode = "
              f"'{mode}' (the optax refinement is checked for the fixed target only)")
    if mode != "fixed" and not cfg.include_s1:
        _fail("objective.include_s1", cfg.include_s1, f"must be true with the base's "
              f"target.mode = '{mode}' (the designed target regulates s1)")


def eval_settings(cfg: TuneConfig) -> pj.EvalSettings:
    """The `EvalSettings` of every evaluation of the study (search and held-out sets).

    **Raises:** `ValueError` for a time grid `EvalSettings.make` refuses."""
    return pj.EvalSettings.make(cfg.t_final, cfg.dt, cfg.dt_save, cfg.theta_tol, cfg.pos_tol,
                                cfg.window, cfg.include_s1, method=cfg.integrator)


def _validate_sizes(cfg: TuneConfig) -> None:
    """The time grid, the step count per trajectory and the memory of one evaluation, checked
    before any worker starts (a worker's own error would only fail its trials)."""
    try:
        eval_settings(cfg)
    except ValueError as err:
        _fail("objective.dt", cfg.dt, f"must give a valid time grid with objective.dt_save = "
              f"{cfg.dt_save!r} and objective.t_final = {cfg.t_final!r} ({err})")
    try:
        check_steps(cfg.t_final / cfg.dt, f"tune config: objective.t_final = {cfg.t_final:g} s "
                    f"/ objective.dt = {cfg.dt:g} s", hint="raise dt or lower t_final")
        check_steps(cfg.refine_t_final / cfg.dt, f"tune config: refine.t_final = "
                    f"{cfg.refine_t_final:g} s / objective.dt = {cfg.dt:g} s",
                    hint="lower refine.t_final")
        for key, which in (("objective", cfg.search), ("heldout", cfg.heldout)):
            pairs = which.n_ic * which.n_profiles
            check_memory(BYTES_PER_PAIR * pairs, f"tune config: {key}.n_ic = {which.n_ic} x "
                         f"{key}.n_profiles = {which.n_profiles} = {pairs:.3g} pairs",
                         hint="fewer pairs")
        check_memory(BYTES_PER_CALL_TRAJECTORY * cfg.chunk_size,
                     f"tune config key 'objective.chunk_size' = {cfg.chunk_size}",
                     hint="lower objective.chunk_size")
    except InputError as err:
        raise TuneConfigError(str(err)) from None


def check_run_counts(n_trials: Any, workers: Any) -> None:
    """Refuse `pwapv tune --trials` above `MAX_TRIALS` or `--workers` above `MAX_WORKERS`
    (the lower bounds are the study's own checks).

    **Raises:** `TuneConfigError` naming the option, the value and the range.
    """
    for option, value, high in (("--trials", n_trials, MAX_TRIALS),
                                ("--workers", workers, MAX_WORKERS)):
        if isinstance(value, int) and not isinstance(value, bool) and value > high:
            raise TuneConfigError(f"{option} = {value}: must be an integer in [1, {high:,}]")


def load_tune_config(path: str | Path) -> TuneConfig:
    """Read and validate a tuning TOML file."""
    return read_config(path, "tune config", tune_config_from_dict, TuneConfigError)


def base_synthesis_config(cfg: TuneConfig) -> synthesis.Config:
    """The synthesis configuration the study starts from (its values are the baseline)."""
    base = (synthesis.preset(cfg.base_preset) if cfg.base_preset is not None
            else synthesis.load_config(cfg.base_config))
    if cfg.formulation is not None:
        base = base.replace(formulation=cfg.formulation)
    return base

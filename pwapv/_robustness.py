"""`pwapv robustness`: degradation curves of several controllers over perturbation axes.

A study (a TOML file, documented in `pwapv/examples/robustness.toml`) names a base sweep and a
list of perturbation axes; each axis sets one sweep config key (`section.key`, any key of
`pwapv._sweep_config.SCHEMA`, so new perturbation keys plug in by config alone) to each of its
levels, the first being the nominal one. For every axis, level and controller (each PWAPV
artifact, and the Soeanto baseline on the artifacts' robot and path) the study runs one sweep
on the same seeded scenarios, in-process through `pwapv.sweep`, each into its own netCDF
file in the study folder, so an interrupted study keeps every finished sweep and `--resume`
skips them (and resumes a partial one, chunk by chunk).

The module is split into planning (`load_study`, `plan_runs`), running (`run_plan`),
computing a result object from the files (`study_result`, `summarize`), and rendering it
(`render_report`, `plot_axis`); only the last two write text or figures.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pwapv_contract import ConfigInputError, read_config, read_file, thesis as _thesis

from ._console import note, PwapvWarning
from ._errors import InputError


# A level that leaves the axis's key unset in the base sweep (e.g. no voltage clip at all).
OFF = "off"
BASELINES = ("soeanto",)
# A study's size at most: every level of every axis is one sweep per controller.
MAX_LEVELS = 100
MAX_AXES = 100
DEFAULT_THRESHOLD = 0.9
V_CLAIM = _thesis.V_CLAIM  # the thesis's |V| < 20 V claim [V]


class RobustnessConfigError(ConfigInputError):
    """A robustness study config that cannot be used; the message names the key, the value
    and what is allowed."""


def _fail(name: str, value: Any, rule: str) -> RobustnessConfigError:
    return RobustnessConfigError(f"robustness config key '{name}' = {value!r}: {rule}")


# ---- the study config ----------------------------------------------------------------------
@dataclass(frozen=True)
class Axis:
    """One perturbation axis: `name` (file and figure names), the sweep config `key`
    ("section.key") it sets, and its `levels`: values of that key, of any type it takes (the
    first is the nominal one, the others in order of increasing severity; `OFF` leaves the
    key unset)."""

    name: str
    key: str
    levels: tuple

    def level_text(self, k: int) -> str:
        """Level `k` as text (`off`, or the value as TOML writes it)."""
        v = self.levels[k]
        if isinstance(v, str):
            return v
        return f"{v:g}" if isinstance(v, float) else json.dumps(v, separators=(",", ":"))


@dataclass(frozen=True)
class Study:
    """A validated study: the base sweep (as a parsed sweep config dict), its axes, and the
    `threshold` (share of the nominal converged fraction a level must keep)."""

    base: dict
    axes: tuple[Axis, ...]
    threshold: float = DEFAULT_THRESHOLD
    source: str = ""


def _sweep_key(name: str, where: str) -> tuple[str, str]:
    """`section.key` checked against the sweep schema. **Raises:** the one-line error."""
    from ._sweep_config import SCHEMA

    section, _, key = name.partition(".")
    if not key or "." in key:
        raise _fail(where, name, "must be a sweep config key written 'section.key', e.g. "
                                 "'simulation.saturation'")
    if section not in SCHEMA.sections:
        raise _fail(where, name, f"names no sweep config section; allowed: "
                                 f"{', '.join(SCHEMA.sections)}")
    if key not in SCHEMA.sections[section]:
        err = SCHEMA.unknown(key, SCHEMA.sections[section], section)
        raise _fail(where, name, f"is not a sweep config key ({str(err).split('; ', 1)[1]})")
    return section, key


def with_level(base: dict, axis: Axis, k: int):
    """The sweep config of `base` with `axis` at level `k` (a `SweepConfig`).

    **Raises:** `RobustnessConfigError` naming the axis and level when the sweep config
    refuses the value (its own message follows).
    """
    from ._sweep_config import SweepConfig, SweepInputError

    section, key = axis.key.split(".")
    raw = {s: dict(v) for s, v in base.items()}
    table = raw.setdefault(section, {})
    if axis.levels[k] == OFF:
        table.pop(key, None)
    else:
        table[key] = axis.levels[k]
    try:
        return SweepConfig.from_dict(raw)
    except SweepInputError as err:
        raise RobustnessConfigError(f"robustness config axis '{axis.name}' level "
                                    f"{axis.level_text(k)}: {err}") from None


def _parse_axis(i: int, raw: Any, names: set) -> Axis:
    where = f"axis[{i}]"
    if not isinstance(raw, dict):
        raise _fail(where, raw, "must be a table with name, key and levels")
    unknown = set(raw) - {"name", "key", "levels"}
    if unknown:
        raise _fail(f"{where}.{sorted(unknown)[0]}", raw[sorted(unknown)[0]],
                    "is unknown; allowed: name, key, levels")
    for k in ("name", "key", "levels"):
        if k not in raw:
            raise RobustnessConfigError(f"robustness config key '{where}.{k}' is required")
    name = raw["name"]
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise _fail(f"{where}.name", name, "must be a name of letters, digits, '_', '-', '.'")
    if name in names:
        raise _fail(f"{where}.name", name, "must differ from the other axes' names")
    if not isinstance(raw["key"], str):
        raise _fail(f"{where}.key", raw["key"], "must be a sweep config key 'section.key'")
    _sweep_key(raw["key"], f"{where}.key")
    levels = raw["levels"]
    if not isinstance(levels, list) or len(levels) < 2:
        raise _fail(f"{where}.levels", levels, "must be a list of at least 2 levels, the "
                                               "nominal one first")
    if len(levels) > MAX_LEVELS:  # each level is a sweep of its own, checked before any runs
        raise RobustnessConfigError(f"robustness config key '{where}.levels' holds "
                                    f"{len(levels)} levels: must be a list of 2 to "
                                    f"{MAX_LEVELS} levels")
    if len({json.dumps(v) for v in levels}) != len(levels):
        raise _fail(f"{where}.levels", levels, "must not repeat a level")
    return Axis(name, raw["key"], tuple(levels))


def parse_study(data: Any, folder: Path = Path(".")) -> Study:
    """A study from parsed TOML `data`; a `base` path is read relative to `folder`.

    **Raises:** `RobustnessConfigError` (or the base sweep config's own error) naming the key,
    the value and what is allowed; every level of every axis is checked by building its
    sweep config, so a bad level fails before any sweep runs.
    """
    from ._sweep_config import SweepInputError

    if not isinstance(data, dict):
        raise RobustnessConfigError("robustness config must be a table")
    unknown = set(data) - {"base", "study", "axis"}
    if unknown:
        name = sorted(unknown)[0]
        raise _fail(name, data[name], "is unknown; allowed: base, [study], [[axis]]")
    if "base" not in data:
        raise RobustnessConfigError("robustness config key 'base' is required (a sweep "
                                    "config file, or its sections as [base.simulation], ...)")
    base = data["base"]
    if isinstance(base, str):
        path = Path(base) if Path(base).is_absolute() else folder / base
        base = read_file(path, "sweep config", SweepInputError, fmt="toml")
    elif not isinstance(base, dict):
        raise _fail("base", base, "must be a sweep config file name or a table of its "
                                  "sections")
    from ._sweep_config import SweepConfig

    SweepConfig.from_dict(base)  # the base itself, with the sweep config's own messages
    study = data.get("study", {})
    if not isinstance(study, dict) or set(study) - {"threshold"}:
        raise _fail("study", study, "must be a table with the optional key threshold")
    threshold = study.get("threshold", DEFAULT_THRESHOLD)
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not (
            0 < threshold <= 1):
        raise _fail("study.threshold", threshold, "must be a share in (0, 1]")
    raw_axes = data.get("axis")
    if not isinstance(raw_axes, list) or not raw_axes:
        raise _fail("axis", raw_axes, "must be one or more [[axis]] tables")
    if len(raw_axes) > MAX_AXES:
        raise RobustnessConfigError(f"robustness config key 'axis' holds {len(raw_axes)} "
                                    f"[[axis]] tables: must be 1 to {MAX_AXES}")
    axes: list[Axis] = []
    for i, raw in enumerate(raw_axes):
        axes.append(_parse_axis(i, raw, {a.name for a in axes}))
        for k in range(len(axes[-1].levels)):
            with_level(base, axes[-1], k)
    return Study(base=base, axes=tuple(axes), threshold=float(threshold))


def load_study(path: str | Path) -> Study:
    """Read and validate a robustness TOML file (see `parse_study`)."""
    path = Path(path)
    study = read_config(path, "robustness config", lambda d: parse_study(d, path.parent),
                        ConfigInputError)
    return Study(study.base, study.axes, study.threshold, str(path))


# ---- the plan: one sweep per (axis, level, controller) -------------------------------------
@dataclass(frozen=True)
class Controller:
    """A law under test: `label` (file names, tables), its artifact `path`, `law` ("pwapv"
    or a baseline), the loaded `artifact` and its `sha`."""

    label: str
    path: str
    law: str
    artifact: dict = field(repr=False, compare=False)
    sha: str = ""


@dataclass(frozen=True)
class Run:
    """One sweep of the plan: `controller`, `axis` name, level index `k`, its `config`
    (a `SweepConfig`) and the results `file` (shared by runs whose configs are equal)."""

    controller: Controller
    axis: str
    k: int
    config: Any
    file: Path


def _robot_path(artifact: dict) -> str:
    return json.dumps([artifact["vehicle"], artifact["motor"], artifact["path"]],
                      sort_keys=True)


def controllers_of(paths: list[str], baseline: str | None) -> list[Controller]:
    """The laws of a study: each artifact, then the baseline once per distinct robot and path.

    **Raises:** `InputError` for an unreadable artifact or a baseline not in `BASELINES`.
    """
    from pwapv_contract import artifact_hash, load_artifact

    if baseline is not None and baseline not in BASELINES:
        raise InputError(f"--baseline {baseline!r}: allowed: {', '.join(BASELINES)}")
    out: list[Controller] = []
    for p in paths:
        stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(p).stem) or "controller"
        label = stem
        n = 2
        while any(c.label == label for c in out) or label in BASELINES:
            label, n = f"{stem}-{n}", n + 1
        out.append(Controller(label, p, "pwapv", load_artifact(p), artifact_hash(p)))
    if baseline is not None:
        robots = {}
        for c in list(out):
            robots.setdefault(_robot_path(c.artifact), c)
        for i, c in enumerate(robots.values()):
            label = baseline if len(robots) == 1 else f"{baseline}-{i + 1}"
            out.append(Controller(label, c.path, baseline, c.artifact, c.sha))
    return out


def _config_for(study: Study, axis: Axis, k: int, law: str):
    cfg = with_level(study.base, axis, k)
    if law == cfg.simulation["law"]:
        return cfg
    from ._sweep_config import SweepConfig

    raw = json.loads(cfg.to_json())
    raw["simulation"]["law"] = law
    return SweepConfig.from_dict(raw)


def plan_runs(study: Study, controllers: list[Controller], folder: Path) -> list[Run]:
    """Every (axis, level, controller) sweep with its file; equal configs share a file (the
    nominal level of two axes, say), so each distinct sweep runs once."""
    runs, files = [], {}
    for axis in study.axes:
        for k in range(len(axis.levels)):
            for c in controllers:
                cfg = _config_for(study, axis, k, c.law)
                key = (c.label, cfg.to_json())
                name = re.sub(r"[^A-Za-z0-9_.=-]", "_",
                              f"{c.label}__{axis.name}={axis.level_text(k)}.nc")
                files.setdefault(key, folder / name)
                runs.append(Run(c, axis.name, k, cfg, files[key]))
    return runs


def check_same_scenarios(runs: list[Run]) -> None:
    """Refuse a plan whose sweeps would not share their scenarios: every sweep must have the
    same initial conditions and profiles (an axis that changes them, or two artifacts whose
    curvature ranges fill the random profiles' defaults differently, would not).

    **Raises:** `InputError` naming the two sweeps and what to set.
    """
    from pwapv_jax import build_problem

    first, ref = None, None
    for run in {r.file: r for r in runs}.values():
        p = build_problem(run.config, run.controller.artifact)
        got = (np.asarray(p.ic_points), np.asarray(p.profiles.t), np.asarray(p.profiles.c))
        if ref is None:
            first, ref = run, got
        elif any(a.shape != b.shape or not np.array_equal(a, b) for a, b in zip(ref, got)):
            raise InputError(f"the sweep '{run.file.name}' (--controller "
                             f"'{run.controller.path}') has other initial conditions or "
                             f"profiles than '{first.file.name}': an axis must not change the "
                             f"scenarios, and every controller must run the same profiles "
                             f"(set profiles.c_min, c_max and rate_max in the base sweep)")


def file_status(path: Path, cfg, sha: str) -> str:
    """"missing", "complete" (the same sweep, finished), or "partial" (anything else there:
    `pwapv.sweep(..., resume=True)` continues it, or refuses it with its reason)."""
    if not path.exists():
        return "missing"
    try:
        import h5py

        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
            done = bool(np.all(f["chunk_done"][:] == 1)) if "chunk_done" in f else False
    except OSError:
        return "partial"
    same = (attrs.get("artifact_sha256") == sha and "config" in attrs
            and json.loads(attrs["config"]) == json.loads(cfg.to_json()))
    complete = int(np.asarray(attrs.get("complete", 0)).ravel()[0]) == 1
    return "complete" if same and complete and done else "partial"


def run_plan(runs: list[Run], resume: bool, on_note=None, log=None) -> dict[str, int]:
    """Run every sweep of the plan not finished yet; returns the counts of sweeps `ran`,
    `resumed` and `skipped` (finished before). An interruption keeps every finished file
    (and the finished chunks of the one in flight)."""
    from . import _sweep_run

    counts = {"ran": 0, "resumed": 0, "skipped": 0}
    todo = list({r.file: r for r in runs}.values())  # each distinct sweep once, in order
    for n, run in enumerate(todo):
        status = file_status(run.file, run.config, run.controller.sha)
        if status == "complete":
            counts["skipped"] += 1
            continue
        t0 = time.perf_counter()
        _sweep_run.sweep(run.config, run.controller.artifact, run.controller.sha, run.file,
                         resume=status == "partial" and resume, progress=False,
                         on_note=on_note)
        done = "resumed" if status == "partial" else "ran"
        counts[done] += 1
        if log is not None:
            log(f"{run.file.name}: {done} in {time.perf_counter() - t0:.1f} s (sweep "
                f"{n + 1} of {len(todo)})")
    return counts


# ---- the result object -----------------------------------------------------------------------
@dataclass(frozen=True)
class Cell:
    """The measured values of one (axis, level, controller): the converged `fraction` with
    its interval [`low`, `high`] over profiles (`interval_text` says which), `pairs`,
    `failed`, the median settling time of the converged pairs [s] (NaN if none), and at the
    actuator level the peak |V| median and 99th percentile [V] and the share of pairs with
    peak |V| <= `V_CLAIM` (NaN below the actuator level)."""

    axis: str
    k: int
    level: str
    controller: str
    file: str
    fraction: float
    low: float
    high: float
    interval_text: str
    pairs: int
    failed: int
    settling_median: float
    v_median: float
    v_p99: float
    v_share: float


@dataclass(frozen=True)
class Kept:
    """The summary of one (controller, axis): the nominal fraction, and two readings of
    "keeps >= threshold x nominal".

    - Point estimates: `through` (the most severe level up to which every level's fraction
      >= threshold x the nominal fraction: a level's text, "none" or "all levels", or
      "undefined" when the nominal fraction is 0 or NaN) and `breaks` (the first level
      below, or None).
    - Intervals (`interval_verdict`): `shown_through` (the most severe level up to which
      every level is shown to keep; same texts) and `shown_below` (the first level shown to
      be below, or None).
    """

    controller: str
    axis: str
    nominal: float
    through: str
    breaks: str | None
    shown_through: str = "undefined"
    shown_below: str | None = None


@dataclass(frozen=True)
class StudyResult:
    """Everything the report shows: the axes, the controllers' labels, the cells, the
    threshold, and the summary (`summarize`)."""

    axes: tuple[Axis, ...]
    controllers: tuple[str, ...]
    cells: tuple[Cell, ...]
    threshold: float
    kept: tuple[Kept, ...] = ()

    def cell(self, axis: str, k: int, controller: str) -> Cell:
        """The cell of (axis, level index, controller)."""
        return next(c for c in self.cells if (c.axis, c.k, c.controller) == (axis, k,
                                                                               controller))


def cell_values(ds) -> dict[str, Any]:
    """The measured values of one complete sweep Dataset (`Cell`'s numeric fields)."""
    import pwapv_jax as pj

    conv = ds["converged"].values == 1
    ci = pj.fraction_interval(ds["converged"].values)
    settle = ds["settling_time"].values[conv]
    v = ds["peak_V"].values.ravel()
    actuator = ds.attrs.get("level") == "actuator" and np.isfinite(v).any()
    return dict(fraction=ci.fraction, low=ci.low, high=ci.high, interval_text=ci.text,
                pairs=int(conv.size), failed=int(np.sum(ds["failed"].values == 1)),
                settling_median=float(np.median(settle)) if settle.size else math.nan,
                v_median=float(np.nanmedian(v)) if actuator else math.nan,
                v_p99=float(np.nanpercentile(v, 99)) if actuator else math.nan,
                # a failed pair (NaN peak) is not under the limit
                v_share=float(np.mean(np.nan_to_num(v, nan=np.inf) <= V_CLAIM))
                if actuator else math.nan)


def kept_through(axis: Axis, fractions: list[float], threshold: float
                 ) -> tuple[str, str | None]:
    """(`through`, `breaks`) of `Kept` from the fractions of an axis's levels (nominal
    first): a level keeps when its fraction >= threshold x the nominal fraction."""
    nominal = fractions[0]
    if not (nominal > 0):
        return "undefined", None
    for k in range(1, len(fractions)):
        if not fractions[k] >= threshold * nominal:
            return ("none" if k == 1 else axis.level_text(k - 1)), axis.level_text(k)
    return "all levels", None


KEEPS, BELOW, UNDECIDED = "keeps", "below", "undecided"


def interval_verdict(level: Cell, nominal: Cell, threshold: float) -> str:
    """Whether a level's converged fraction keeps >= threshold x the nominal one, read from
    both intervals (each the cell's [`low`, `high`]):

    - "keeps" when even the level's lower end is >= threshold x the nominal's upper end;
    - "below" when even the level's upper end is < threshold x the nominal's lower end;
    - "undecided" otherwise (the intervals allow both; NaN ends give "undecided").

    Two separate intervals are compared, not an interval of the ratio, and the levels share
    their seeded pairs: so the verdicts are conservative (a verdict other than "undecided"
    is a difference larger than either interval's own width allows).
    """
    if level.low >= threshold * nominal.high:
        return KEEPS
    if level.high < threshold * nominal.low:
        return BELOW
    return UNDECIDED


def shown_through(axis: Axis, verdicts: list[str], nominal: float) -> tuple[str, str | None]:
    """(`shown_through`, `shown_below`) of `Kept` from the `interval_verdict`s of an axis's
    levels after the nominal one: the most severe level up to which every level "keeps"
    ("none", "all levels", or "undefined" when the `nominal` fraction is 0 or NaN), and the
    first level "below" (None if none is)."""
    if not (nominal > 0):
        return "undefined", None
    below = next((axis.level_text(k) for k, v in enumerate(verdicts, 1) if v == BELOW), None)
    for k, v in enumerate(verdicts, 1):
        if v != KEEPS:
            return ("none" if k == 1 else axis.level_text(k - 1)), below
    return "all levels", below


def summarize(result: StudyResult) -> StudyResult:
    """`result` with its summary: for each controller and axis, `kept_through` on the point
    estimates and `shown_through` on the intervals."""
    kept = []
    for c in result.controllers:
        for axis in result.axes:
            cells = [result.cell(axis.name, k, c) for k in range(len(axis.levels))]
            fr = [x.fraction for x in cells]
            through, breaks = kept_through(axis, fr, result.threshold)
            verdicts = [interval_verdict(x, cells[0], result.threshold) for x in cells[1:]]
            kept.append(Kept(c, axis.name, fr[0], through, breaks,
                             *shown_through(axis, verdicts, fr[0])))
    return StudyResult(result.axes, result.controllers, result.cells, result.threshold,
                       tuple(kept))


def study_result(study: Study, runs: list[Run]) -> StudyResult:
    """Read every sweep file of the plan (complete ones only) into a summarized result."""
    from ._sweep_file import open_sweep

    values: dict[Path, dict] = {}
    cells = []
    for r in runs:
        if r.file not in values:
            values[r.file] = cell_values(open_sweep(r.file, complete=True))
        axis = next(a for a in study.axes if a.name == r.axis)
        cells.append(Cell(r.axis, r.k, axis.level_text(r.k), r.controller.label,
                          r.file.name, **values[r.file]))
    labels = tuple(dict.fromkeys(r.controller.label for r in runs))
    return summarize(StudyResult(study.axes, labels, tuple(cells), study.threshold))


# ---- rendering ------------------------------------------------------------------------------
def _f(v: float, fmt: str) -> str:
    return "—" if not math.isfinite(v) else format(v, fmt)


def axis_table(result: StudyResult, axis: Axis) -> str:
    """The Markdown table of one axis: a row per (level, controller)."""
    rows = [f"| {axis.key} | controller | converged [95 % CI] | of nominal | failed | "
            f"median settling [s] | peak abs V median / p99 [V] | peak abs V ≤ "
            f"{V_CLAIM:g} V | intervals |", "|---|---|---|---|---|---|---|---|---|"]
    for k in range(len(axis.levels)):
        for c in result.controllers:
            x = result.cell(axis.name, k, c)
            nominal = result.cell(axis.name, 0, c)
            nom = nominal.fraction
            share = x.fraction / nom if nom > 0 else math.nan
            verdict = ("nominal" if k == 0 else "—" if not nom > 0 else
                       interval_verdict(x, nominal, result.threshold))
            rows.append(f"| {x.level} | {c} | {x.fraction:.3f} [{x.low:.3f}, {x.high:.3f}] "
                        f"| {_f(share, '.2f')} | {x.failed} | {_f(x.settling_median, '.1f')} "
                        f"| {_f(x.v_median, '.3g')} / {_f(x.v_p99, '.3g')} | "
                        f"{_f(x.v_share, '.3f')} | {verdict} |")
    return "\n".join(rows)


def summary_table(result: StudyResult) -> str:
    """The Markdown summary: per controller and axis, the most severe level that keeps
    >= threshold of the nominal converged fraction."""
    pct = f"{100 * result.threshold:g} %"
    rows = [f"| controller | axis (key) | nominal converged | keeps ≥ {pct} of nominal "
            f"through | first level below | intervals: shown to keep through | intervals: "
            f"first level shown below |", "|---|---|---|---|---|---|---|"]
    keys = {a.name: a.key for a in result.axes}
    for x in result.kept:
        rows.append(f"| {x.controller} | {x.axis} ({keys[x.axis]}) | {x.nominal:.3f} | "
                    f"{x.through} | {x.breaks or '—'} | {x.shown_through} | "
                    f"{x.shown_below or '—'} |")
    return "\n".join(rows)


def render_report(result: StudyResult, figures: dict[str, str], header: str) -> str:
    """report.md: the summary table, then per axis its figure and table."""
    pct = f"{100 * result.threshold:g} %"
    parts = [f"# Robustness study\n\n{header}\n", "## Summary\n",
             f"A level keeps when its converged fraction (point estimate) is at least {pct} "
             f"of the same controller's nominal fraction (the axis's first level). \"keeps "
             f"through\" is the most severe level up to which every level keeps; \"none\": "
             f"already the first level after the nominal one does not; \"all levels\": "
             f"every level does; \"undefined\": the nominal fraction is 0. The point "
             f"estimates ignore the intervals; the last two columns read the intervals "
             f"instead: a level is shown to keep when its interval's lower end is at least "
             f"{pct} of the nominal interval's upper end, and shown below when its upper end "
             f"is under {pct} of the nominal's lower end; otherwise the intervals do not "
             f"decide (\"undecided\" in the axis tables). Two separate intervals are "
             f"compared, so these verdicts are conservative.\n",
             summary_table(result) + "\n"]
    for axis in result.axes:
        parts += [f"## Axis `{axis.name}` ({axis.key})\n",
                  f"Levels in order of severity, nominal first: "
                  f"{', '.join(axis.level_text(k) for k in range(len(axis.levels)))}.\n",
                  f"![{axis.name}]({figures[axis.name]})\n", axis_table(result, axis) + "\n"]
    return "\n".join(parts)


def axis_figure(result: StudyResult, axis: Axis):
    """One `matplotlib.figure.Figure` of `axis`: converged fraction with its interval band,
    median settling time and peak |V| (median, p99 dashed) against the level, every
    controller on shared axes."""
    from matplotlib.figure import Figure

    ks = np.arange(len(axis.levels))
    fig = Figure(figsize=(13, 3.8), layout="tight")
    ax = fig.subplots(1, 3, sharex=True)
    for c in result.controllers:
        cells = [result.cell(axis.name, int(k), c) for k in ks]
        line, = ax[0].plot(ks, [x.fraction for x in cells], "o-", label=c)
        ax[0].fill_between(ks, [x.low for x in cells], [x.high for x in cells],
                           color=line.get_color(), alpha=0.15)
        ax[1].plot(ks, [x.settling_median for x in cells], "o-", color=line.get_color())
        ax[2].plot(ks, [x.v_median for x in cells], "o-", color=line.get_color())
        ax[2].plot(ks, [x.v_p99 for x in cells], "x--", color=line.get_color())
    ax[2].axhline(V_CLAIM, color="grey", lw=0.8)
    titles = ("converged fraction (95 % CI over profiles)", "median settling time [s]",
              "peak |V| [V]: median (o), p99 (x)")
    for a, title in zip(ax, titles, strict=True):
        a.set_title(title, fontsize=9)
        a.set_xticks(ks, [axis.level_text(int(k)) for k in ks])
        a.set_xlabel(f"{axis.key} (severity →)")
        a.grid(alpha=0.3)
    ax[0].set_ylim(-0.02, 1.02)
    ax[0].legend(fontsize=8)
    return fig


def plot_axis(result: StudyResult, axis: Axis, path: Path) -> None:
    """`axis_figure` of `axis`, written to `path` as PNG."""
    axis_figure(result, axis).savefig(path, dpi=110, format="png")


def write_outputs(result: StudyResult, folder: Path, header: str) -> list[Path]:
    """Write one figure per axis and report.md into `folder` (atomically); their paths."""
    from pwapv_contract._lock import atomic_output, write_atomic

    figures, written = {}, []
    for axis in result.axes:
        path = folder / f"fig_{axis.name}.png"
        with atomic_output(path) as tmp:
            plot_axis(result, axis, tmp)
        figures[axis.name] = path.name
        written.append(path)
    written.append(write_atomic(folder / "report.md", render_report(result, figures,
                                                                     header)))
    return written


# ---- the command ---------------------------------------------------------------------------
def _check_folder(folder: Path, resume: bool) -> Path:
    """The study folder: a new or empty one, or with `resume` an existing one."""
    from ._outputs import check_study_folder

    check_study_folder(folder)
    if folder.exists() and not resume and any(p.name != ".lock" for p in folder.iterdir()):
        raise InputError(f"--out '{folder}' exists and is not empty; pass --resume to "
                         f"continue the study there, or choose another folder")
    return folder


def _header(args: argparse.Namespace, runs: list[Run]) -> str:
    return (f"`pwapv robustness {args.config} "
            + " ".join(f"--controller {c}" for c in args.controller)
            + (f" --baseline {args.baseline}" if args.baseline else "")
            + f" --out {args.out}`: {len({r.file for r in runs})} sweeps on the same seeded "
              f"scenarios (each its own file in this folder).")


def run_robustness(args: argparse.Namespace) -> int:
    """`pwapv robustness CONFIG --controller A.json [...] [--baseline soeanto] --out DIR
    [--resume]`; the exit code. Everything is checked (config, levels, artifacts, folder,
    scenarios) before the first sweep runs.

    **Raises:** `InputError` subclasses (exit 2) for a bad config, controller or folder, or
    a folder in use by another run.
    """
    from pwapv_contract._lock import hold_output

    study = load_study(args.config)
    folder = _check_folder(Path(args.out), bool(args.resume))
    controllers = controllers_of(list(args.controller), args.baseline)
    runs = plan_runs(study, controllers, folder)
    import pwapv_jax as pj

    s = study.base.get("simulation", {})
    if s.get("sharding", "auto") == "auto":  # before JAX starts, as `pwapv sweep` does
        cpu = s.get("cpu_devices", "auto")
        pj.split_host_cpu(None if cpu == "auto" else cpu)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    refused = None
    with hold_output(folder):  # the study and its outputs, one run at a time
        try:
            check_same_scenarios(runs)
        except InputError as err:
            refused = err
        if refused is None:
            counts = run_plan(runs, bool(args.resume),
                              on_note=lambda t: warnings.warn(t, PwapvWarning, stacklevel=2),
                              log=lambda t: note(args, "robustness", t))
            result = study_result(study, runs)
            write_outputs(result, folder, _header(args, runs))
    if refused is not None:
        if created:  # leave the file system as it was (the lock is gone by now)
            folder.rmdir()
        raise refused
    print(f"pwapv robustness: wrote {folder}/report.md and {len(study.axes)} figures: "
          f"{counts['ran']} sweeps ran, {counts['resumed']} resumed, {counts['skipped']} "
          f"finished before, in {time.perf_counter() - t0:.1f} s")
    print(summary_table(result))
    return 0

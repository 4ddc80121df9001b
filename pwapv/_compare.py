"""`pwapv compare` and `pwapv.compare_sweeps`: sweep results files side by side.

One row per file: the law and level, the pairs (finished and failed), the converged fraction
of the finished pairs with its interval over profiles (`pwapv_jax.fraction_interval`, with s1
counted or not as the file's convergence definition says), the median settling time of the
converged pairs and, at the actuator level, the peak |V| (median, 99th percentile, maximum)
and the share of pairs whose peak |V| is within the thesis's 20 V. It is the table that
compares a design with the Soeanto et al. baseline on the same pairs.

The module imports numpy and the contract only; the sweep file reader (which loads JAX) and
pandas are imported when a table is made, so `import pwapv` stays light.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TYPE_CHECKING

import numpy as np

from pwapv_contract import InputError, thesis


if TYPE_CHECKING:
    import pandas as pd
    import xarray as xr


# the columns of `compare_sweeps`'s DataFrame, in order
COLUMNS = ("file", "law", "level", "include_s1", "pairs", "finished", "failed", "converged",
           "fraction", "ci_low", "ci_high", "confidence", "interval", "settling_median",
           "peak_V_median", "peak_V_p99", "peak_V_max", "peak_V_within_limit")
FORMATS = ("markdown", "csv")


class CompareInputError(InputError):
    """A file or Dataset that `compare_sweeps` cannot read as a sweep; the message names it."""


def _sources(sweeps) -> list[tuple[str, Any]]:
    """(label, path or Dataset) of each sweep given: a mapping's keys label its values; a
    path is labelled as written, a Dataset by the file it was read from (else `sweep k`)."""
    if isinstance(sweeps, (str, os.PathLike)) or hasattr(sweeps, "data_vars"):
        sweeps = [sweeps]
    if isinstance(sweeps, Mapping):
        items = [(str(k), v) for k, v in sweeps.items()]
    else:
        items = []
        for k, v in enumerate(sweeps):
            source = getattr(v, "encoding", {}).get("source") if hasattr(v, "data_vars") else v
            items.append((str(source) if source is not None else f"sweep {k + 1}", v))
    if not items:
        raise CompareInputError("compare: no sweep files given; expected one or more paths "
                                "(or Datasets) of `pwapv sweep` results files")
    return items


def _open(label: str, src) -> xr.Dataset:
    """The sweep Dataset of a path (read with `open_sweep`, its incomplete-file warning left
    to `compare_sweeps`) or of a Dataset, checked for what the table reads."""
    if isinstance(src, (str, os.PathLike)):
        path = Path(src)
        if not path.exists():
            raise CompareInputError(f"'{path}': no such file; expected a `pwapv sweep` "
                                    f"results file")
        if path.is_dir():
            raise CompareInputError(f"'{path}' is a directory; expected a `pwapv sweep` "
                                    f"results file")
        from ._sweep_file import open_sweep

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                ds = open_sweep(path)
        except InputError as err:
            raise CompareInputError(str(err).removeprefix("open_sweep: ")) from None
    elif hasattr(src, "data_vars"):
        ds = src
    else:
        raise CompareInputError(f"sweep {label!r}: expected a path or an xarray.Dataset, "
                                f"found {type(src).__name__}")
    missing = [k for k in ("converged", "failed", "settling_time", "peak_V") if k not in ds]
    if missing or "config" not in ds.attrs:
        what = ", ".join([*(f"variable '{k}'" for k in missing),
                          *([] if "config" in ds.attrs else ["attribute 'config'"])])
        raise CompareInputError(f"'{label}' is not a pwapv sweep file: no {what}")
    return ds


def sweep_row(ds: xr.Dataset, label: str, *, confidence: float = 0.95, seed: int = 0
              ) -> dict[str, Any]:
    """One row of the comparison: the measured values of one sweep Dataset.

    **Arguments:** `ds`: a sweep Dataset (`pwapv.open_sweep`; one without `finished` counts
    the pairs whose `failed` is not NaN as finished); `label`: its `file` entry;
    `confidence`, `seed`: of the interval (`pwapv_jax.fraction_interval`).

    **Returns:** a dict with the keys `COLUMNS` (see `compare_sweeps`).
    """
    import pwapv_jax as pj

    sim = json.loads(ds.attrs["config"]).get("simulation", {})
    level = str(sim.get("level", ds.attrs.get("level", "")))
    done = (ds["finished"].values.astype(bool) if "finished" in ds
            else ds["failed"].notnull().values)
    conv = (ds["converged"].values == 1) & done
    ci = pj.fraction_interval(conv, done, confidence=confidence, seed=seed)
    settle = ds["settling_time"].values[conv]
    v = ds["peak_V"].values[done]
    actuator = level == "actuator" and bool(np.isfinite(v).any())
    include_s1 = ds.attrs.get("convergence_include_s1",
                              json.loads(ds.attrs["config"]).get("convergence", {})
                              .get("include_s1", True))
    return {
        "file": label, "law": str(sim.get("law", "pwapv")), "level": level,
        "include_s1": bool(include_s1), "pairs": int(done.size), "finished": int(done.sum()),
        "failed": int(np.sum((ds["failed"].values == 1) & done)), "converged": ci.converged,
        "fraction": ci.fraction, "ci_low": ci.low, "ci_high": ci.high,
        "confidence": ci.confidence, "interval": ci.text,
        "settling_median": float(np.median(settle)) if settle.size else math.nan,
        "peak_V_median": float(np.nanmedian(v)) if actuator else math.nan,
        "peak_V_p99": float(np.nanpercentile(v, 99)) if actuator else math.nan,
        "peak_V_max": float(np.nanmax(v)) if actuator else math.nan,
        # a failed pair (NaN peak) is not within the limit
        "peak_V_within_limit": (float(np.mean(np.nan_to_num(v, nan=np.inf)
                                              <= thesis.V_CLAIM)) if actuator else math.nan),
    }


def _pair_set(ds: xr.Dataset) -> tuple:
    """What makes a sweep's pairs: its profiles (seeds, knots) and initial conditions."""
    coords = sorted(k for k in ds.coords if str(k).endswith("_0"))
    return (dict(ds.sizes).get("profile"), dict(ds.sizes).get("ic"),
            *(np.asarray(ds[k].values).tobytes() for k in
              ("profile_seed", "profile_t", "profile_c", *coords) if k in ds.variables))


def _other_pairs_text(labels: list[str], pair_sets: list[tuple]) -> str:
    """The warning for sweeps that do not hold the same pairs: their sizes where those
    differ, else that their profiles or initial values do."""
    shapes = [p[:2] for p in pair_sets]
    if len(set(shapes)) > 1:
        sizes = ", ".join(f"'{f}' {n_p} x {n_i}" for f, (n_p, n_i) in zip(labels, shapes,
                                                                           strict=True))
        what = f"(profiles x initial conditions: {sizes})"
    else:
        what = (f"(each {shapes[0][0]} profiles x {shapes[0][1]} initial conditions, but other "
                f"profiles or initial values)")
    return f"the sweeps do not hold the same pairs {what}; their rows are not paired"


def compare_sweeps(sweeps, *, confidence: float = 0.95, seed: int = 0) -> pd.DataFrame:
    """Sweep results side by side: one row per file, e.g. a design and `--baseline soeanto`
    on the same pairs.

    **Arguments:**

    - `sweeps`: paths of `pwapv sweep` results files or sweep Datasets (`pwapv.open_sweep`),
      as a sequence (a path labels its row as written) or a mapping label → path or Dataset.
    - `confidence`, `seed`: the interval's level and bootstrap seed
      (`pwapv_jax.fraction_interval`).

    **Returns:** a `pandas.DataFrame`, one row per sweep, with the columns `file` (label),
    `law`, `level`, `include_s1` (whether s1 counts in converged), `pairs` (in the file),
    `finished` (computed; the rest of an interrupted sweep is left out of every number),
    `failed`, `converged` (pair counts, finished pairs only), `fraction` (converged /
    finished), `ci_low`, `ci_high`, `confidence`, `interval` (what the interval is, in words),
    `settling_median` [s] (over the converged pairs), and at the actuator level `peak_V_median`,
    `peak_V_p99`, `peak_V_max` [V] (over the finished pairs, failed ones left out) and
    `peak_V_within_limit` (share of finished pairs with peak |V| ≤ 20 V, a failed pair counted
    as over); NaN where not defined. `DataFrame.attrs["same_pairs"]` says whether every sweep
    holds the same profiles and initial conditions.

    **Raises:** `CompareInputError` (an `InputError`) naming a missing file, a directory or a
    file that is not a sweep file. **Warns:** `UserWarning` (`PwapvWarning`) for an incomplete
    sweep, with its finished pairs, and when the sweeps do not hold the same pairs.
    """
    import pandas as pd

    from ._console import warn

    rows, pair_sets = [], []
    for label, src in _sources(sweeps):
        ds = _open(label, src)
        row = sweep_row(ds, label, confidence=confidence, seed=seed)
        if row["finished"] < row["pairs"]:
            warn(f"'{label}' is an incomplete sweep: {row['finished']:,} of {row['pairs']:,} "
                 f"pairs finished; its row counts those only (continue it with `pwapv sweep "
                 f"... --resume`)")
        rows.append(row)
        pair_sets.append(_pair_set(ds))
    same = all(p == pair_sets[0] for p in pair_sets)
    if not same:
        warn(_other_pairs_text([r["file"] for r in rows], pair_sets))
    table = pd.DataFrame(rows, columns=list(COLUMNS))
    table.attrs["same_pairs"] = same
    return table


def _fmt(x: float, spec: str) -> str:
    return "—" if not math.isfinite(x) else format(x, spec)


def markdown_table(table: pd.DataFrame) -> str:
    """`compare_sweeps`'s table as Markdown, one line per row after the header."""
    s1 = set(table["include_s1"])
    level = f"{100 * float(table['confidence'].iloc[0]):g} %" if len(table) else "95 %"
    head = (f"converged, s1 {'counted' if s1 == {True} else 'not counted'} [{level} CI]"
            if len(s1) == 1 else f"converged [{level} CI]")
    lines = [f"| file | law | level | pairs | {head} | median settling [s] | peak abs V median "
             f"/ p99 / max [V] | fraction peak abs V ≤ {thesis.V_CLAIM:g} V |",
             "|---|---|---|---|---|---|---|---|"]
    for r in table.itertuples(index=False):
        pairs = (f"{r.pairs:,}" if r.finished == r.pairs
                 else f"{r.finished:,} of {r.pairs:,} finished")
        pairs += f" ({r.failed:,} failed)" if r.failed else ""
        conv = ("— (no finished pairs)" if not math.isfinite(r.fraction) else
                f"{r.fraction:.3f} [{r.ci_low:.3f}, {r.ci_high:.3f}] ({r.interval})")
        if len(s1) > 1:
            conv += f"; s1 {'counted' if r.include_s1 else 'not counted'}"
        volts = ("— | —" if not math.isfinite(r.peak_V_median) else
                 f"{_fmt(r.peak_V_median, '.3g')} / {_fmt(r.peak_V_p99, '.3g')} / "
                 f"{_fmt(r.peak_V_max, '.3g')} | {r.peak_V_within_limit:.3f}")
        lines.append(f"| {r.file} | {r.law} | {r.level} | {pairs} | {conv} | "
                     f"{_fmt(r.settling_median, '.1f')} | {volts} |")
    return "\n".join(lines)


def render(table: pd.DataFrame, fmt: str) -> str:
    """The table as text: `fmt` "markdown" (`markdown_table`) or "csv" (every column, full
    precision)."""
    if fmt not in FORMATS:
        raise CompareInputError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if fmt == "csv":
        return table.to_csv(index=False, lineterminator="\n").rstrip("\n")
    return markdown_table(table)


def run_compare(args: argparse.Namespace) -> int:
    """`pwapv compare FILE... [--format markdown|csv]`: print the table; the exit code.

    **Arguments** (from the parser): `files` (sweep file paths), `format`.
    """
    paths: Sequence[str] = args.files
    print(render(compare_sweeps(list(paths)), args.format))
    return 0

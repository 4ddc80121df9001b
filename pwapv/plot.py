"""Figures of the results files, for notebooks and scripts.

Every function returns a `matplotlib.figure.Figure` made without pyplot (no global state, no
display needed: it works under the Agg backend and shows inline in Jupyter). The inputs are
what the commands write:

- a `pwapv sweep` file, as an `xarray.Dataset` (`pwapv.open_sweep(path)`; the variables
  are described in docs/sweep-file.md): `roc_map`, `profile_fractions`, `law_fractions`;
- a `pwapv robustness` study (its config, its --out folder and its controllers):
  `read_study`, then `robustness_curve`;
- a `pwapv simulate` result (.npz): `simulation`.

`grid_dims` gives a grid sweep its grid dimensions (one per initial-condition axis).
matplotlib and the numerical layers are imported when a function runs, not with the module.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, TYPE_CHECKING

import numpy as np

from pwapv_contract import IC_AXES, InputError


if TYPE_CHECKING:
    import xarray as xr
    from matplotlib.figure import Figure


__all__ = ["grid_dims", "roc_map", "profile_fractions", "law_fractions", "read_study",
           "robustness_curve", "simulation"]

# The sweep file's initial-condition coordinates, in the order of the grid's axes
# (`pwapv_jax.ic_grid`: a meshgrid with indexing "ij", raveled in C order).


class PlotInputError(InputError):
    """A Dataset or file that the figure cannot be drawn from."""


def _ic_axes(ds: xr.Dataset) -> tuple[str, ...]:
    return tuple(a for a in IC_AXES if f"{a}_0" in ds.coords)


def grid_dims(ds: xr.Dataset) -> xr.Dataset:
    """A grid sweep with the flat `ic` dimension unstacked into one dimension per
    initial-condition axis (`theta_0`, `s1_0`, `y1_0`, and `u_0`, `r_0` when present).

    **Arguments:** `ds`: a sweep Dataset (`pwapv.open_sweep`) whose initial conditions
    are a full grid (`sampling = "grid"`).

    **Returns:** the Dataset with dims (`profile`, `theta_0`, `s1_0`, `y1_0`, ..., `knot`);
    `converged[p, a, b, c]` is the pair of profile p at the grid point (theta_0[a], s1_0[b],
    y1_0[c]). **Raises:** `PlotInputError` if the initial conditions are not a full grid
    in the order the sweep writes it.
    """
    axes = _ic_axes(ds)
    names = [f"{a}_0" for a in axes]
    values = [np.unique(ds[n].values) for n in names]
    shape = tuple(len(v) for v in values)
    mesh = np.stack([m.ravel() for m in np.meshgrid(*values, indexing="ij")], axis=1)
    pts = np.stack([ds[n].values for n in names], axis=1)
    if int(np.prod(shape)) != ds.sizes["ic"] or not np.array_equal(mesh, pts):
        raise PlotInputError(f"grid_dims: the {ds.sizes['ic']} initial conditions are not a "
                             f"full grid over {', '.join(names)} in the sweep's order "
                             f"({' x '.join(map(str, shape))} distinct values); a Sobol "
                             f"sweep has no grid, plot it with roc_map")
    return ds.drop_vars("ic").set_index(ic=names).unstack("ic")


def roc_map(ds: xr.Dataset, x: str = "theta", y: str = "y1", *,
            at: Mapping[str, float] | None = None, slab: Mapping[str, float] | None = None,
            title: str = "") -> Figure:
    """The region of convergence over two initial-condition axes: at each initial
    condition of the slice, the converged fraction over the profiles (left) and the median
    settling time of the converged pairs (right); unfinished pairs are left out.

    **Arguments:**

    - `ds`: a sweep Dataset (`pwapv.open_sweep`), grid or Sobol.
    - `x`, `y`: the axes shown, two of theta, s1, y1 (u, r where the sweep has them).
    - `at`: the position of the slice on each other axis of theta, s1, y1 (default 0: the
      nearest grid value); `slab`: half-widths around `at` for scattered (Sobol) points.
    - `title`: the first words of the title (e.g. the law).
    """
    from pwapv_jax._roc import map_figure, roc_maps

    axes = _ic_axes(ds)
    for name, a in (("x", x), ("y", y)):
        if a not in axes or (name == "y" and a == x):
            raise PlotInputError(f"roc_map: {name} = {a!r}: expected one of "
                                 f"{', '.join(b for b in axes if b != x or name == 'x')}")
    fixed = {a: 0.0 for a in ("theta", "s1", "y1") if a not in (x, y)}
    fixed.update(at or {})
    ic = {a: ds[f"{a}_0"].values for a in axes}
    # roc_maps leaves out NaN pairs: the unfinished ones, False in the bool flag
    maps = roc_maps(ds["converged"].where(_finished(ds)).values, ds["settling_time"].values,
                    ds.sizes["ic"])
    return map_figure(maps, ic, x, y, fixed, slab, title)


def _interval(ds: xr.Dataset, profiles: slice = slice(None)):
    import pwapv_jax as pj

    done = _finished(ds).values[profiles]
    return pj.fraction_interval((ds["converged"].values[profiles] == 1) & done, done)


def _finished(ds: xr.Dataset) -> xr.DataArray:
    """The pairs computed: `finished` (`open_sweep`), or, in a Dataset without it (flags as
    0/1 with NaN for the pairs not computed), where `failed` is not NaN."""
    return ds["finished"] if "finished" in ds else ds["failed"].notnull()


def profile_fractions(ds: xr.Dataset) -> Figure:
    """The converged fraction of each profile over the initial conditions, with its 95 %
    Wilson interval (`pwapv_jax.fraction_interval` of the profile's finished pairs).

    **Arguments:** `ds`: a sweep Dataset (`pwapv.open_sweep`).
    """
    from matplotlib.figure import Figure

    cis = [_interval(ds, slice(p, p + 1)) for p in range(ds.sizes["profile"])]
    frac = np.array([c.fraction for c in cis])
    fig = Figure(figsize=(6, 3.2), layout="constrained")
    ax = fig.subplots()
    ax.errorbar(ds["profile"].values, frac,
                yerr=[frac - [c.low for c in cis], [c.high for c in cis] - frac],
                fmt="o", capsize=3)
    ax.set_xlabel("profile id")
    ax.set_ylabel("converged fraction (95 % Wilson CI)")
    ax.set_ylim(-0.05, 1.05)
    return fig


def law_fractions(sweeps: Mapping[str, xr.Dataset]) -> Figure:
    """The converged fraction of each law (one sweep file each, e.g. a design and
    `--baseline soeanto` on the same pairs), with its 95 % interval over profiles
    (`pwapv_jax.fraction_interval`: a bootstrap over whole profiles).

    **Arguments:** `sweeps`: label → sweep Dataset, in the order to show.
    """
    from matplotlib.figure import Figure

    if not sweeps:
        raise PlotInputError("law_fractions: sweeps is empty; expected label -> Dataset")
    labels = list(sweeps)
    cis = [_interval(sweeps[k]) for k in labels]
    frac = np.array([c.fraction for c in cis])
    fig = Figure(figsize=(1.6 + 1.2 * len(labels), 3.4), layout="constrained")
    ax = fig.subplots()
    ks = np.arange(len(labels))
    ax.bar(ks, frac, color="tab:blue", alpha=0.7)
    ax.errorbar(ks, frac, yerr=[frac - [c.low for c in cis], [c.high for c in cis] - frac],
                fmt="none", ecolor="k", capsize=4)
    ax.set_xticks(ks, labels)
    ax.set_ylabel("converged fraction (95 % CI over profiles)")
    ax.set_ylim(0, 1.05)
    sizes = {(d.sizes["profile"], d.sizes["ic"]) for d in sweeps.values()}
    if len(sizes) == 1:
        (n_p, n_i), = sizes
        ax.set_title(f"{n_p} profiles x {n_i} initial conditions", fontsize=9)
    return fig


def read_study(config: str | os.PathLike, folder: str | os.PathLike,
               controllers: Sequence[str | os.PathLike], baseline: str | None = None):
    """The results of a finished `pwapv robustness` study, as its report shows them.

    **Arguments:** `config`: the study's TOML file; `folder`: its `--out` folder;
    `controllers`, `baseline`: the `--controller` artifacts and `--baseline` it ran with.

    **Returns:** the study result: `.axes` (each with `.name`, `.key`, `.levels`),
    `.controllers` (labels), `.cells` (per axis, level and law: `fraction`, `low`, `high`,
    `settling_median`, peak |V| ...) and `.kept` (the summary table's rows).
    **Raises:** `InputError` for a bad config or artifact; `ValueError` if a sweep file of
    the study is missing or unfinished.
    """
    from pathlib import Path

    from ._robustness import controllers_of, load_study, plan_runs, study_result

    study = load_study(config)
    runs = plan_runs(study, controllers_of([str(c) for c in controllers], baseline),
                     Path(folder))
    return study_result(study, runs)


def robustness_curve(result: Any, axis: str | None = None) -> Figure:
    """The degradation curve of one axis of a robustness study: the converged fraction with
    its interval band, the median settling time and the peak |V| against the level, every
    law on shared axes (the figure of the study's report).

    **Arguments:** `result`: `read_study`'s; `axis`: an axis name (default the first).
    """
    from ._robustness import axis_figure

    names = [a.name for a in result.axes]
    name = names[0] if axis is None else axis
    if name not in names:
        raise PlotInputError(f"robustness_curve: axis = {axis!r}: expected one of "
                             f"{', '.join(names)}")
    return axis_figure(result, result.axes[names.index(name)])


def simulation(result: str | os.PathLike | Mapping[str, Any]) -> Figure:
    """A `pwapv simulate` trajectory: the kinematic errors, the other states (above the
    kinematic level) and the inputs against time.

    **Arguments:** `result`: the .npz file, or its arrays (`t`, `x`, `state_names`,
    `inputs`, `input_names`, optionally `level`).
    """
    from matplotlib.figure import Figure

    from pwapv_contract import STATE_UNITS

    data = dict(np.load(result)) if isinstance(result, (str, os.PathLike)) else dict(result)
    missing = [k for k in ("t", "x", "state_names", "inputs", "input_names") if k not in data]
    if missing:
        raise PlotInputError(f"simulation: the result has no {', '.join(missing)}; expected "
                             f"the .npz of `pwapv simulate`")
    t, x, names = np.asarray(data["t"]), np.asarray(data["x"]), [str(n) for n in
                                                                  data["state_names"]]
    groups = [[n for n in names if n in ("theta", "s1", "y1")],
              [n for n in names if n not in ("theta", "s1", "y1")]]
    groups = [g for g in groups if g]
    fig = Figure(figsize=(8, 2.6 * (len(groups) + 1)), layout="constrained")
    axes = fig.subplots(len(groups) + 1, 1, sharex=True, squeeze=False)[:, 0]
    for ax, group in zip(axes, groups, strict=False):
        for n in group:
            ax.plot(t, x[:, names.index(n)], label=f"{n} [{STATE_UNITS.get(n, '?')}]")
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
    for j, n in enumerate(data["input_names"]):
        axes[-1].plot(t, np.asarray(data["inputs"])[:, j], label=str(n))
    axes[-1].legend(fontsize=8, loc="upper right")
    axes[-1].grid(alpha=0.3)
    axes[-1].set_ylabel("inputs")
    axes[-1].set_xlabel("t [s]")
    level = str(data.get("level", ""))
    axes[0].set_title(f"closed loop{' (' + level + ' level)' if level else ''}", fontsize=9)
    return fig

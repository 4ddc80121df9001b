# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A region-of-convergence map
#
# Runs a grid sweep of a controller (every initial condition of a θ₀ × s1₀ × y1₀ grid, on
# each of a set of random curvature profiles) and maps where it converges.
#
# Inputs, from environment variables:
#
# - `PWAPV_CONTROLLER`: the controller artifact (default `controller.json`, e.g. from
#   `pwapv synthesize --preset thesis-vt --out controller.json`);
# - `PWAPV_SWEEP_CONFIG`: a grid sweep config (default: the shipped `sweep` example, written
#   here by `pwapv example write sweep`; a few minutes on 2 cores);
# - `PWAPV_OUT`: the folder of the results (default `notebook-out/`). A results file already
#   there is read, not recomputed.

# %%
import os
from pathlib import Path

import pwapv
from pwapv import cli, plot


CONTROLLER = os.environ.get("PWAPV_CONTROLLER", "controller.json")
OUT = Path(os.environ.get("PWAPV_OUT", "notebook-out"))
OUT.mkdir(parents=True, exist_ok=True)
CONFIG = os.environ.get("PWAPV_SWEEP_CONFIG")
if CONFIG is None:
    CONFIG = str(OUT / "sweep.toml")
    if not Path(CONFIG).exists():
        assert cli.main(["example", "write", "sweep", str(OUT)]) == 0
RESULTS = OUT / "roc.nc"
if not RESULTS.exists():
    assert cli.main(["sweep", CONFIG, "--controller", CONTROLLER, "--out", str(RESULTS)]) == 0

# %% [markdown]
# ## The results file
# One pair per (profile, initial condition); `open_sweep` loads it as an xarray Dataset
# (the variables: docs/sweep-file.md). On a grid sweep, `plot.grid_dims` turns the flat
# `ic` dimension into one dimension per initial-condition axis.

# %%
ds = pwapv.open_sweep(RESULTS)
grid = plot.grid_dims(ds)
print(dict(grid["converged"].sizes))
print("converged =", ds.attrs["convergence_definition"])

# %% [markdown]
# ## The map: θ₀ × y1₀
# Each square is one initial condition of the slice at the s1₀ grid value nearest 0,
# coloured by the fraction of profiles on which it converged, and by the median settling
# time of those that did (×: no profile converged).

# %%
fig = plot.roc_map(ds, "theta", "y1", title=ds.attrs["level"])
fig.savefig(OUT / "roc_theta_y1.png", dpi=110)
fig

# %% [markdown]
# ## The same fractions from the grid
# With the grid dimensions, the converged fraction over profiles at each (θ₀, y1₀) is one
# xarray reduction; the map above shows these numbers.

# %%
s1_mid = grid["s1_0"].values[abs(grid["s1_0"].values).argmin()]
fraction = grid["converged"].where(grid["finished"]).sel(s1_0=s1_mid).mean("profile")
print(fraction.to_pandas().round(2))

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
# # Two laws on the same pairs, with their intervals
#
# Runs one sweep config twice, with the controller's law and with the Soeanto et al.
# baseline (`--baseline soeanto`) on the controller's robot and path, on the same seeded
# pairs, and compares their converged fractions with 95 % intervals over profiles.
#
# Inputs, from environment variables:
#
# - `PWAPV_CONTROLLER`: the controller artifact (default `controller.json`, e.g. from
#   `pwapv synthesize --preset thesis-vt --out controller.json`);
# - `PWAPV_SWEEP_CONFIG`: a sweep config (default: the shipped `sweep-vt` example, written
#   here by `pwapv example write sweep-vt`; 4,096 pairs per law, minutes on 2 cores);
# - `PWAPV_OUT`: the folder of the results (default `notebook-out/`). Results files already
#   there are read, not recomputed.

# %%
import os
from pathlib import Path

import pwapv
import pwapv_jax
from pwapv import cli, plot


CONTROLLER = os.environ.get("PWAPV_CONTROLLER", "controller.json")
OUT = Path(os.environ.get("PWAPV_OUT", "notebook-out"))
OUT.mkdir(parents=True, exist_ok=True)
CONFIG = os.environ.get("PWAPV_SWEEP_CONFIG")
if CONFIG is None:
    CONFIG = str(OUT / "sweep-vt.toml")
    if not Path(CONFIG).exists():
        assert cli.main(["example", "write", "sweep-vt", str(OUT)]) == 0
RUNS = {"design": [], "soeanto": ["--baseline", "soeanto"]}
sweeps = {}
for label, extra in RUNS.items():
    path = OUT / f"law-{label}.nc"
    if not path.exists():
        argv = ["sweep", CONFIG, "--controller", CONTROLLER, "--out", str(path), *extra]
        assert cli.main(argv) == 0
    sweeps[label] = pwapv.open_sweep(path)

# %% [markdown]
# ## Converged fraction per law
# Pairs that share a profile are not independent (the path's shape decides much of the
# outcome), so each interval resamples whole profiles (`pwapv_jax.fraction_interval`).

# %%
for label, ds in sweeps.items():
    ci = pwapv_jax.fraction_interval(ds["converged"].values, ds["finished"].values)
    print(f"{label}: {ci.describe(percent=True)}")
fig = plot.law_fractions(sweeps)
fig.savefig(OUT / "laws.png", dpi=110)
fig

# %% [markdown]
# ## Per profile
# Each profile's fraction over the initial conditions, with its Wilson interval: where the
# laws differ, and on which paths.

# %%
for label, ds in sweeps.items():
    fig = plot.profile_fractions(ds)
    fig.axes[0].set_title(label, fontsize=9)
    fig.savefig(OUT / f"profiles-{label}.png", dpi=110)
fig

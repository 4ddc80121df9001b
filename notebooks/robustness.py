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
# # A robustness study, plotted
#
# Runs a `pwapv robustness` study (one sweep per perturbation level and law, on the same
# seeded scenarios), reads its results and plots a degradation curve per axis.
#
# Inputs, from environment variables:
#
# - `PWAPV_CONTROLLER`: the controller artifact (default `controller.json`);
# - `PWAPV_STUDY_CONFIG`: a robustness study (default: the shipped `robustness` example,
#   written here with its base sweep by `pwapv example write robustness`; about 25 min on
#   2 cores);
# - `PWAPV_OUT`: the folder of the study (default `notebook-out/study`). A finished study
#   there is read, not recomputed.

# %%
import os
from pathlib import Path

from pwapv import cli, plot


CONTROLLER = os.environ.get("PWAPV_CONTROLLER", "controller.json")
OUT = Path(os.environ.get("PWAPV_OUT", "notebook-out"))
OUT.mkdir(parents=True, exist_ok=True)
CONFIG = os.environ.get("PWAPV_STUDY_CONFIG")
if CONFIG is None:
    CONFIG = str(OUT / "robustness.toml")
    if not Path(CONFIG).exists():
        assert cli.main(["example", "write", "robustness", str(OUT)]) == 0
STUDY = OUT / "study"
LAWS = dict(controllers=[CONTROLLER], baseline="soeanto")
if not (STUDY / "report.md").exists():
    argv = ["robustness", CONFIG, "--controller", CONTROLLER, "--baseline", "soeanto",
            "--out", str(STUDY)]
    if STUDY.exists():
        argv.append("--resume")
    assert cli.main(argv) == 0

# %% [markdown]
# ## The results
# `plot.read_study` reads every sweep of the study into the values of its report: per axis,
# level and law the converged fraction with its interval over profiles, the median settling
# time and, at the actuator level, the peak voltages.

# %%
result = plot.read_study(CONFIG, STUDY, **LAWS)
for cell in result.cells:
    print(f"{cell.axis:>12} {cell.level:>8} {cell.controller:>22}: {cell.fraction:.3f} "
          f"[{cell.low:.3f}, {cell.high:.3f}]")
for kept in result.kept:
    print(f"{kept.controller} on {kept.axis}: keeps {100 * result.threshold:g} % of its "
          f"nominal fraction through {kept.through} (intervals: {kept.shown_through})")

# %% [markdown]
# ## Degradation curves
# One figure per axis: the converged fraction (band: its interval), the median settling
# time and the peak |V| against the level, nominal first, every law on the same axes.

# %%
for axis in result.axes:
    fig = plot.robustness_curve(result, axis.name)
    fig.savefig(OUT / f"curve-{axis.name}.png", dpi=110)
fig

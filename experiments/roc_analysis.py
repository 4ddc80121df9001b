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
# # Region of convergence from a `pwapv sweep` file
#
# Loads the netCDF written by
# `pwapv sweep pwapv/examples/sweep.toml --controller controller.json --out results.nc`
# and plots the measured region of convergence and the distributions of the metrics.
# The file is taken from the environment variable `PWAPV_SWEEP_FILE` (default
# `results.nc`); figures go to `PWAPV_FIGURES` (default `roc-figures/`).

# %%
import json
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from pwapv import open_sweep
from pwapv._sweep_file import IC_COORDS
from pwapv.plot import profile_fractions
from pwapv_jax import fraction_interval, plot_maps, summary


SWEEP_FILE = Path(os.environ.get("PWAPV_SWEEP_FILE", "results.nc"))
FIGURES = Path(os.environ.get("PWAPV_FIGURES", "roc-figures"))
FIGURES.mkdir(parents=True, exist_ok=True)
# warns on an interrupted sweep (how many pairs are finished); its other pairs are NaN
ds = open_sweep(SWEEP_FILE)
config = json.loads(ds.attrs["config"])
print(f"{SWEEP_FILE}: {ds.sizes['profile']} profiles x {ds.sizes['ic']} initial conditions, "
      f"level {config['simulation']['level']}, controller sha256 "
      f"{ds.attrs['artifact_sha256'][:12]}...")
print("converged =", ds.attrs["convergence_definition"])
if not ds.attrs["complete"]:
    print("note: an interrupted sweep (resume it with --resume); its unfinished pairs are "
          "left out")

# %% [markdown]
# ## Converged fraction, with a 95 % bootstrap interval over profiles
# Pairs that share a profile are not independent, so the interval of the overall fraction
# resamples whole profiles (`pwapv_jax.fraction_interval`, BCa); a single profile's interval
# is Wilson's. Pairs not computed (an interrupted sweep) are left out and counted; failed
# pairs (NaN/inf) count as not converged: reported, never dropped.

# %%
done_pairs = ds["failed"].notnull().values  # unfinished pairs are NaN
conv = (ds["converged"].values == 1) & done_pairs
s = summary(conv, ds["failed"].values == 1, mask=done_pairs)
print(f"all pairs: {s['converged']} of {s['trials']} converged = "
      f"{s['interval'].describe(percent=True)}, {s['failed']} failed")
for p in range(ds.sizes["profile"]):
    ci = fraction_interval(conv[p:p + 1], done_pairs[p:p + 1])
    print(f"profile {int(ds['profile'].values[p])}: {ci.describe()}")
fig = profile_fractions(ds)
fig.savefig(FIGURES / "converged_by_profile.png", dpi=110)

# %% [markdown]
# ## Maps: theta_0 × y1_0 and s1_0 × y1_0
# Coloured by the fraction of profiles on which the pair converged, and by the median
# settling time of the converged ones. Sobol samples are shown within a slab around the slice.

# %%
ic = {a: ds[IC_COORDS[a]].values for a in ("theta", "s1", "y1")}
sobol = config["initial_conditions"]["sampling"] == "sobol"
slab = None
if sobol:
    slab = {"theta": 0.15 * np.ptp(ic["theta"]), "s1": 0.15 * np.ptp(ic["s1"])}
paths = plot_maps(ic, conv, ds["settling_time"].values, FIGURES, slab=slab,
                  title=config["simulation"]["level"])
print("wrote", ", ".join(str(p) for p in paths))

# %% [markdown]
# ## Metric distributions

# %%
names = [("settling_time", "settling time"), ("theta_final", "theta_final"),
         ("s1_final", "s1_final"), ("y1_final", "y1_final"), ("peak_r", "peak |r|"),
         ("peak_T", "peak |T|"), ("peak_V", "peak |V|"), ("energy", "control energy"),
         ("switches", "region switches"), ("saturation_time", "saturation time")]
names = [(k, f"{label} [{ds[k].attrs['units']}]") for k, label in names]  # the file's units
values = {k: ds[k].values[done_pairs].astype(float) for k, _ in names}
# a metric this level does not measure (torques at the kinematic level, ...) gets no panel
shown = [(k, label) for k, label in names if np.isfinite(values[k]).any()]
print("not measured at this level:", [k for k, _ in names if (k, _) not in shown] or "none")
cols = 5
rows = -(-len(shown) // cols)
fig, axes = plt.subplots(rows, cols, figsize=(17, 3 * rows), constrained_layout=True,
                         squeeze=False)
for ax in axes.ravel()[len(shown):]:
    ax.remove()
for ax, (k, label) in zip(axes.ravel(), shown):
    v = values[k][np.isfinite(values[k])]
    ax.hist(v, bins=30, color="tab:blue", alpha=0.8)
    ax.set_xlabel(label)
    ax.set_ylabel("pairs")
fig.savefig(FIGURES / "metric_distributions.png", dpi=110)
print({k: float(np.nanmedian(ds[k].values.astype(float))) if np.isfinite(
    ds[k].values.astype(float)).any() else None for k, _ in names})

# %% [markdown]
# ## Certificate against measurement
# The certificate as the numpy re-check finds it (`pwapv check`: the file's own claim is not
# trusted), the sampled check of V̇ ≤ −αV on the true nonlinear kinematic loop and the
# measured ROC, side by side. Set `PWAPV_CONTROLLER` to
# the controller JSON the sweep used (its SHA-256 is checked); `PWAPV_LYAPUNOV_SAMPLES` sets
# the number of (x, ρ) samples (default 10⁶).

# %%
controller = os.environ.get("PWAPV_CONTROLLER")
if controller:
    import pwapv
    from pwapv_jax import check_artifact, report_section

    if pwapv.artifact_hash(controller) != ds.attrs["artifact_sha256"]:
        raise ValueError(f"{controller} is not the controller of {SWEEP_FILE}")
    from pwapv._check import check_artifact as recheck_artifact, report_recheck

    artifact = pwapv.load_artifact(controller)
    recheck = report_recheck(recheck_artifact(artifact))  # certified only from the re-check
    lyap = check_artifact(artifact,
                          n_samples=int(os.environ.get("PWAPV_LYAPUNOV_SAMPLES", 1_000_000)))
    ic_box = {a: config["initial_conditions"][a] for a in ("theta", "s1", "y1")}
    section = report_section(artifact, lyap, s, level=config["simulation"]["level"],
                             ic_box=ic_box, n_profiles=ds.sizes["profile"],
                             definition=ds.attrs["convergence_definition"], recheck=recheck)
    (FIGURES / "report.md").write_text(section + "\n")
    print(section)
else:
    print("set PWAPV_CONTROLLER to add the certificate-against-measurement section")

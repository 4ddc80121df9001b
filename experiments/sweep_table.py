"""A Markdown table of sweep files side by side: the rows of the comparison of the
virtual-target design with the baseline in docs/findings/virtual-target.md.

    python experiments/sweep_table.py vt.nc base.nc vt-actuator.nc base-actuator.nc

Per file: the law and level, the pairs, the converged fraction with its 95 % interval over
profiles (`pwapv_jax.fraction_interval`, with s1 counted or not as the file's convergence
definition says), the median settling time of the converged pairs, and at the actuator level
the peak |V| (median, 99th percentile, max) and the fraction of runs with peak |V| ≤ 20 V.
"""

import json
import sys

import numpy as np

import pwapv
import pwapv_jax as pj
from pwapv_contract import thesis


def row(path: str) -> str:
    """One table row for the sweep file at `path` (refused if incomplete)."""
    ds = pwapv.open_sweep(path, complete=True)
    sim = json.loads(ds.attrs["config"])["simulation"]
    conv = ds["converged"].values == 1
    ci = pj.fraction_interval(conv)
    settle = ds["settling_time"].values[conv]
    med = f"{np.median(settle):.1f}" if settle.size else "—"
    if sim["level"] == "actuator":
        v = ds["peak_V"].values.ravel()
        volts = (f"{np.median(v):.3g} / {np.percentile(v, 99):.3g} / {v.max():.3g} | "
                 f"{np.mean(v <= thesis.V_CLAIM):.3f}")
    else:
        volts = "— | —"
    law = sim.get("law", "pwapv")
    return (f"| {path} | {law} | {sim['level']} | {conv.size:,} | {ci.fraction:.3f} "
            f"[{ci.low:.3f}, {ci.high:.3f}] ({ci.text}) | {med} | {volts} |")


def main(paths: list[str]) -> None:
    print("| file | law | level | pairs | converged, s1 counted [95 % CI] | median settling "
          "[s] | peak abs V median / p99 / max [V] | fraction peak abs V ≤ 20 V |")
    print("|---|---|---|---|---|---|---|---|")
    for path in paths:
        print(row(path))


if __name__ == "__main__":
    main(sys.argv[1:])

"""A Markdown table of sweep files side by side: the same table as `pwapv compare` (this
script is kept for the commands that name it; it calls `pwapv.compare_sweeps`).

    python experiments/sweep_table.py vt.nc base.nc vt-actuator.nc base-actuator.nc

Per file: the law and level, the pairs, the converged fraction with its 95 % interval over
profiles (`pwapv_jax.fraction_interval`, with s1 counted or not as the file's convergence
definition says), the median settling time of the converged pairs, and at the actuator level
the peak |V| (median, 99th percentile, max) and the fraction of runs with peak |V| ≤ 20 V.
"""

import sys

from pwapv.cli import main as pwapv_main


def main(paths: list[str]) -> int:
    """Print the table of the sweep files `paths`; the exit code of `pwapv compare`."""
    return pwapv_main(["compare", *paths])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

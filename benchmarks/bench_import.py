"""Import times in fresh processes (issue 14: `import pwapv_jax` <= 2 s); prints a markdown table.

    python benchmarks/bench_import.py            # 7 fresh processes per module
    python benchmarks/bench_import.py --runs 3 --modules jax pwapv_jax

Each run is a new `python -c` process that times `import MODULE` with `time.perf_counter`
around the import statement (interpreter start-up excluded) and lists which heavy optional
libraries the import left in `sys.modules`. The runs of the modules are interleaved
(jax, equinox, pwapv_jax, pwapv.cli, jax, ...), so a change in the machine's load hits all
of them alike. The first round warms the OS file cache and is reported apart ("first");
the median and minimum are over the other rounds ("cold-ish": a fresh interpreter with a warm
file cache, as a user's second command sees it). `import jax` followed by `import equinox`
is the floor of `import pwapv_jax`, which needs both at import time. A module entry may
name several modules separated by commas (one `import a, b` statement).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent
# "pwapv_jax, diffrax, optax" is what `import pwapv_jax` loaded before diffrax and optax were
# made lazy (issue 14): the before/after pair in one run
MODULES = ("jax", "equinox", "pwapv_jax", "pwapv_jax, diffrax, optax", "pwapv.cli")
# libraries that should load only when used (issue 14's list, plus those found by -X importtime)
HEAVY = ("jax", "equinox", "diffrax", "optimistix", "lineax", "optax", "scipy", "matplotlib",
         "xarray", "h5netcdf", "optuna", "rich", "cvxpy", "pandas")

SCRIPT = """
import sys, time, json
t = time.perf_counter()
import {module}
dt = time.perf_counter() - t
print(json.dumps([dt, [m for m in {heavy!r} if m in sys.modules]]))
"""


def once(module: str) -> tuple[float, list[str]]:
    """Seconds to import `module` in a fresh process, and the heavy libraries it loaded."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("JAX_ENABLE_X64", None)
    res = subprocess.run([sys.executable, "-c", SCRIPT.format(module=module, heavy=HEAVY)],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    if res.returncode != 0:
        raise RuntimeError(f"import {module} failed:\n{res.stderr[-2000:]}")
    dt, loaded = json.loads(res.stdout.strip().splitlines()[-1])
    return dt, loaded


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="fresh processes per module (>= 2)")
    ap.add_argument("--modules", nargs="+", default=list(MODULES))
    args = ap.parse_args(argv)
    if args.runs < 2:
        ap.error(f"--runs: expected at least 2 (the first round is reported apart), found "
                 f"{args.runs}")
    times = {m: [] for m in args.modules}
    loaded = {}
    for _ in range(args.runs):
        for m in args.modules:
            dt, heavy = once(m)
            times[m].append(dt)
            loaded[m] = heavy
    print(f"\n{os.cpu_count()} CPU cores visible; load average {os.getloadavg()[0]:.1f} at "
          f"the end (a shared machine: compare the rows of one run)\n")
    print("| import | median [s] | min [s] | first [s] | heavy libraries loaded |")
    print("|---|---|---|---|---|")
    for m in args.modules:
        rest = times[m][1:]
        print(f"| `import {m}` | {statistics.median(rest):.2f} | {min(rest):.2f} | "
              f"{times[m][0]:.2f} | {', '.join(loaded[m]) or 'none'} |")


if __name__ == "__main__":
    main()

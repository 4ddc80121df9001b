"""A million-trajectory kinematic sweep, timed, with the peak memory of the process.

    python benchmarks/bench_million.py --controller controller.json
    python benchmarks/bench_million.py --controller controller.json --n 4096 --profiles 2
    python benchmarks/bench_million.py --controller controller.json --integrator dopri8 --dt 0.25

Runs `pwapv sweep pwapv/examples/sweep-million.toml` (optionally with fewer Sobol points or
profiles, float32, or another fixed-step integrator and step) as a child process, exactly
as a user would, and reports the wall time, the rate, the child's peak resident set size
(`getrusage(RUSAGE_CHILDREN).ru_maxrss`, which covers the JAX runtime, the compiled
executables and the open netCDF file) and the size of the results file, against issue 14's
targets (10^6 in <= 8 min, peak RSS <= 2 GB). The wall time includes start-up, the import,
compilation and the file's creation: what the user waits for.
"""

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "pwapv" / "examples" / "sweep-million.toml"
TARGET_S = 8 * 60.0
TARGET_RSS_GB = 2.0


def _config(n: int | None, profiles: int | None, dtype: str | None,
            integrator: str | None = None, dt: float | None = None) -> str:
    """The shipped config's text with the overrides applied (keys replaced in place)."""
    lines = []
    section = None
    for line in CONFIG.read_text().splitlines():
        stripped = line.strip()
        if stripped.startswith("["):
            section = stripped.strip("[]")
            lines.append(line)
            if section == "simulation" and dtype:
                lines.append(f'dtype = "{dtype}"')
            if section == "simulation" and integrator:
                lines.append(f'integrator = "{integrator}"')
            continue
        key = stripped.split("=")[0].strip() if "=" in stripped else None
        if section == "initial_conditions" and key == "n" and n:
            line = f"n = {n}"
        if section == "profiles" and key == "count" and profiles:
            line = f"count = {profiles}"
        if section == "simulation" and key == "dt" and dt:
            line = f"dt = {dt!r}"
        lines.append(line)
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", required=True, help="a pwapv-controller artifact")
    ap.add_argument("--n", type=int, default=None, help="Sobol points (a power of two)")
    ap.add_argument("--profiles", type=int, default=None, help="random profiles")
    ap.add_argument("--dtype", choices=("float64", "float32"), default=None)
    ap.add_argument("--integrator", choices=("rk4", "dopri8"), default=None,
                    help="simulation.integrator (shipped: rk4)")
    ap.add_argument("--dt", type=float, default=None, help="simulation.dt [s] (shipped: 0.05)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "million.toml"
        cfg.write_text(_config(args.n, args.profiles, args.dtype, args.integrator, args.dt))
        out = Path(tmp) / "million.nc"
        cmd = [sys.executable, "-c", "import sys; from pwapv.cli import main; "
               "sys.exit(main(sys.argv[1:]))", "sweep", str(cfg), "--controller",
               args.controller, "--out", str(out)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            sys.exit(f"pwapv sweep failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
        rss_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024 / 1e9
        size_mb = out.stat().st_size / 1e6
        import xarray as xr

        with xr.open_dataset(out) as ds:
            pairs = int(ds.sizes["profile"] * ds.sizes["ic"])
            done = int(ds["converged"].notnull().sum())
    summary = [line for line in proc.stderr.splitlines() if "wrote" in line]
    print(f"`{' '.join(['pwapv', 'sweep', 'pwapv/examples/sweep-million.toml'])}` "
          f"(n = {args.n or 'as shipped'}, profiles = {args.profiles or 'as shipped'}, "
          f"dtype = {args.dtype or 'float64'}, integrator = {args.integrator or 'rk4'}, "
          f"dt = {args.dt or 'as shipped'})\n")
    print("| measurement | value | target |")
    print("|---|---|---|")
    print(f"| pairs (computed / in file) | {done:,} / {pairs:,} | 10^6 |")
    scaled = wall * 1_000_000 / pairs
    print(f"| wall time, start-up to exit [s] | {wall:.1f} | "
          f"{TARGET_S:.0f} for 10^6 (this run scaled to 10^6: {scaled:.0f} s) |")
    print(f"| rate [traj/s] | {pairs / wall:,.0f} | {1e6 / TARGET_S:,.0f} |")
    print(f"| peak RSS of the sweep process [GB] | {rss_gb:.2f} | <= {TARGET_RSS_GB:g} |")
    print(f"| results file [MB] | {size_mb:.1f} | |")
    if summary:
        print(f"\n{summary[0].strip()}")


if __name__ == "__main__":
    main()

"""Time to first result: `pwapv sweep` at each level and `pwapv simulate`, cold (a fresh
process, an empty compilation cache) and warm (a second fresh process, the same cache).

    python benchmarks/bench_latency.py                   # 8 pairs, 20 s, all cases
    python benchmarks/bench_latency.py --cases sweep-actuator --t-final 50

Each run is a new `python -c` process around `pwapv.cli.main` with its own empty
`PWAPV_CACHE_DIR` (the warm run reuses the cold run's). The child splits its wall time with
JAX's own monitoring events: "import" is `import pwapv.cli` plus the command's modules
(pwapv_jax, diffrax); "trace" the union of the `/jax/core/compile/jaxpr_trace_duration`
intervals (nested jit traces are counted once), "lower" of `jaxpr_to_mlir_module_duration`,
"compile" of `backend_compile_duration` (in a warm run mostly the loading of cached
programs, `cache_retrieval_time_sec`, shown apart as "load"); "rest" is the command's
time outside these (the integration, the files, eager array work). "process" is the wall
time the parent measured, interpreter start-up included. "stored" and "hits" count the
programs written to and read from the cache (`/jax/compilation_cache/cache_misses`,
`cache_hits`). A program that uses host callbacks (equinox's runtime checks, as in diffrax's
adaptive solver's `SaveAt(ts=...)` check) is never stored, so it compiles in every process.

The machine's load average is printed before and after: on a shared machine the compile
times scale with it.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent
CONTROLLER = ROOT / "tests" / "data" / "jax_demo_controller.json"
CASES = ("sweep-kinematic", "sweep-dynamic", "sweep-actuator", "simulate-actuator",
         "simulate-actuator-rk4")

CHILD = r"""
import json, sys, time
t_start = time.perf_counter()
import jax
events, counts = {}, {}

def on_duration(event, duration, **kw):
    events.setdefault(event, []).append((time.perf_counter() - duration, time.perf_counter()))

jax.monitoring.register_event_duration_secs_listener(on_duration)
jax.monitoring.register_event_listener(lambda e, **kw: counts.__setitem__(e, counts.get(e, 0) + 1))
import pwapv.cli, pwapv_jax, diffrax
import pwapv._sweep, pwapv._simulate
t_imported = time.perf_counter()
rc = pwapv.cli.main(sys.argv[2:])
t_end = time.perf_counter()

def union(name):
    total, end = 0.0, float("-inf")
    for a, b in sorted(events.get("/jax/core/compile/" + name, [])):
        if b > end:
            total += b - max(a, end)
            end = b
    return total

out = {"rc": rc, "import": t_imported - t_start, "command": t_end - t_imported,
       "trace": union("jaxpr_trace_duration"), "lower": union("jaxpr_to_mlir_module_duration"),
       "compile": union("backend_compile_duration"),
       "load": sum(b - a for a, b in events.get(
           "/jax/compilation_cache/cache_retrieval_time_sec", [])),
       "stored": counts.get("/jax/compilation_cache/cache_misses", 0),
       "hits": counts.get("/jax/compilation_cache/cache_hits", 0)}
json.dump(out, open(sys.argv[1], "w"))
"""


def sweep_toml(level: str, t_final: float, pairs: int) -> str:
    """A sweep of `pairs` pairs (2 random profiles x pairs/2 Sobol initial conditions)."""
    dt = 0.02 if level == "actuator" else 0.05
    return "\n".join([
        "[simulation]", f'level = "{level}"', f"t_final = {t_final}", f"dt = {dt}",
        "dt_save = 0.5", f"chunk_size = {pairs}", "seed = 3",
        "[convergence]", "window = 5.0",
        "[initial_conditions]", 'sampling = "sobol"', "theta = [-2.0, 2.0]",
        "s1 = [-0.5, 0.5]", "y1 = [-0.5, 0.5]", f"n = {max(pairs // 2, 1)}",
        "[profiles]", 'kind = "random"', "count = 2", "n_pieces = 2", ""])


def case_args(case: str, work: Path, t_final: float, pairs: int) -> list[str]:
    """The `pwapv` arguments of `case`, its input files written into `work`."""
    out = work / f"{case}.out"
    if case.startswith("sweep-"):
        cfg = work / f"{case}.toml"
        cfg.write_text(sweep_toml(case.split("-", 1)[1], t_final, pairs))
        return ["sweep", str(cfg), "--controller", str(CONTROLLER), "--out", f"{out}.nc",
                "--force", "-q"]
    profile = work / "profile.json"
    profile.write_text(json.dumps({"t": [0.0, 5.0, 5.5, t_final], "c": [0, 0, 1.0, 1.0]}))
    extra = ["--integrator", "rk4"] if case.endswith("-rk4") else []
    return ["simulate", "--controller", str(CONTROLLER), "--profile", str(profile),
            "--level", "actuator", "--x0", "0.5,0.1,0.2", "--t-final", str(t_final),
            "--out", f"{out}.npz", "--force", "-q", *extra]


def run_child(args: list[str], cache: Path, work: Path) -> dict:
    """One fresh process of `pwapv ARGS` with `PWAPV_CACHE_DIR=cache`; its timings."""
    result = work / "child.json"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env.update(PWAPV_CACHE_DIR=str(cache), PYTHONPATH=os.pathsep.join(
        [str(ROOT), env.get("PYTHONPATH", "")]))
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-c", CHILD, str(result), *args], cwd=ROOT, env=env,
                         capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if run.returncode != 0:
        raise SystemExit(f"bench_latency: pwapv {' '.join(args[:1])} failed:\n{run.stderr}")
    data = json.loads(result.read_text())
    data["process"] = wall
    data["rest"] = data["command"] - data["trace"] - data["lower"] - data["compile"]
    return data


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    p.add_argument("--pairs", type=int, default=8, help="pairs of each sweep")
    p.add_argument("--t-final", type=float, default=20.0, help="simulated time [s]")
    a = p.parse_args()
    print(f"command: {shlex.join([sys.executable, *sys.argv])}")
    load0 = os.getloadavg()
    print(f"load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} "
          f"({os.cpu_count()} CPUs)")
    cols = ("process", "import", "trace", "lower", "compile", "load", "rest")
    head = (f"| {'case':<22} | run  | " + " | ".join(f"{c:>7}" for c in cols)
            + " | stored | hits |")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-latency-") as tmp:
        for case in a.cases:
            work = Path(tmp) / case
            work.mkdir()
            args = case_args(case, work, a.t_final, a.pairs)
            cache = work / "cache"
            for run in ("cold", "warm"):
                d = run_child(args, cache, work)
                rows.append(f"| {case:<22} | {run} | "
                            + " | ".join(f"{d[c]:7.2f}" for c in cols)
                            + f" | {d['stored']:>6} | {d['hits']:>4} |")
                print(rows[-1], file=sys.stderr, flush=True)
    load1 = os.getloadavg()
    print(f"\ntimes in seconds; {a.pairs} pairs per sweep, {a.t_final:g} s simulated\n")
    print(head)
    print("|" + "|".join("-" * len(c) for c in head.split("|")[1:-1]) + "|")
    print("\n".join(rows))
    print(f"\nload average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")


if __name__ == "__main__":
    main()

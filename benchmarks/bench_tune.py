"""Tuning throughput: trials (SDP re-solve + closed-loop evaluation) per 10 minutes.

Run: python benchmarks/bench_tune.py [--trials 100] [--workers 2] [--n-ic 1024] [--n-profiles 8]
     [--dtype float32] [--integrator dopri8 --dt 0.25]

Target (issue 14): at least 100 trials within 10 min on 2 cores, each a DPP re-solve of
Problem 5.1 plus a closed-loop evaluation of 8 profiles x 1024 initial conditions (8192
trajectories, kinematic level, 200 s at dt = 0.05 as in pwapv/examples/tune.toml). The
benchmark runs `pwapv/examples/tune.toml` (or `--config`) with `objective.n_ic` and
`objective.n_profiles` replaced by `--n-ic` and `--n-profiles` (a copy in a temporary
folder; `--n-ic 64 --n-profiles 16` is the shipped config's 1024 trajectories of issue 5).
The wall time includes start-up: each worker builds the SDP and compiles the evaluator once.

Besides the wall time it prints where a worker's time goes: start-up (spawn, imports, SDP
build, evaluation set) until its first trial starts; per trial the SDP re-solve with the
numpy re-check and the evaluation (the first trial's evaluation includes the compilation,
reported apart); and the gap between one trial's end and the next one's start (Optuna's
journal storage and the TPE sampler).

`--eval-variants 1024 4096` times instead one trial's evaluation (the base design on the
search set) at each chunk size in float64 and float32, interleaved round by round in one
process, so that the ratios are comparable on a loaded machine.
"""

from __future__ import annotations

import argparse
import math
import re
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def override_objective(text: str, values: dict[str, int]) -> str:
    """`text` (a tune TOML) with the keys `values` of its [objective] table set.

    **Raises:** `ValueError` if a key is not in that table (the copy would silently differ).
    """
    parts = re.split(r"(?m)^(?=\[)", text)
    for i, part in enumerate(parts):
        if part.startswith("[objective]"):
            for key, value in values.items():
                part, n = re.subn(rf"(?m)^{key}\s*=\s*[^#\n]*", f"{key} = {value} ", part)
                if n != 1:
                    raise ValueError(f"bench_tune: key 'objective.{key}' not found once in "
                                     f"the config's [objective] table (found {n} times)")
            parts[i] = part
            return "".join(parts)
    raise ValueError("bench_tune: the config has no [objective] table")


def _worker_profile(trials, t0: float) -> dict[str, list[float]]:
    """Per-worker start-up [s] (run start to first trial start) and gaps between trials [s]."""
    by_worker: dict = {}
    for t in trials:
        if t.datetime_start is not None and t.datetime_complete is not None:
            by_worker.setdefault(t.user_attrs.get("sampler_seed"), []).append(t)
    startup, gaps, first_eval = [], [], []
    for ts in by_worker.values():
        ts.sort(key=lambda t: t.datetime_start)
        startup.append(ts[0].datetime_start.timestamp() - t0)
        first_eval.append(ts[0].user_attrs.get("eval_time_s", float("nan")))
        gaps += [(b.datetime_start - a.datetime_complete).total_seconds()
                 for a, b in zip(ts, ts[1:])]
    return {"startup": startup, "gaps": gaps, "first_eval": first_eval,
            "per_worker": [len(ts) for ts in by_worker.values()]}


def eval_variants(config: Path, chunks: list[int], reps: int) -> None:
    """Time one trial's evaluation (the search set of `config`, the base design) for each
    (chunk size, dtype), interleaved round by round in one process, and print the best time of
    `reps` rounds and its ratio to (first chunk, float64)."""
    import dataclasses

    from pwapv._tune import load_tune_config, Objective

    cfg = load_tune_config(config)
    variants = [(c, d) for c in chunks for d in ("float64", "float32")]
    # one objective (SDP build, evaluation set) per chunk size: the dtype is an argument
    objs = {c: Objective(dataclasses.replace(cfg, chunk_size=c)) for c in chunks}
    first = objs[chunks[0]]
    params = first.suggest(_FixedTrial(first))
    art, rec = first.synthesize(params)
    if art is None:
        raise SystemExit(f"bench_tune: the base design failed: {rec.get('failure')}")
    best = {v: float("inf") for v in variants}
    agree = {}
    for _ in range(reps + 1):  # the first round compiles
        for v in variants:
            r = objs[v[0]].evaluate(art, dtype=v[1])
            best[v] = min(best[v], r["eval_time_s"])
            agree.setdefault(v, r["outcomes"])
    ref = agree[variants[0]]
    print(f"\none trial's evaluation, {ref.size} trajectories, best of {reps} interleaved "
          "rounds (after one compiling round)\n")
    print("| chunk size | dtype | evaluation [s] | speed-up vs first row | converged flags "
          "equal to the first row's |")
    print("|---|---|---|---|---|")
    for v in variants:
        print(f"| {v[0]} | {v[1]} | {best[v]:.3f} | {best[variants[0]] / best[v]:.2f} | "
              f"{np.mean(agree[v] == ref):.4f} |")


class _FixedTrial:
    """An Optuna-like trial that returns the middle (log-middle) of each searched interval."""

    def __init__(self, objective):
        self.objective = objective

    def suggest_float(self, name, low, high, log=False):
        return math.sqrt(low * high) if log else 0.5 * (low + high)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--n-ic", type=int, default=1024, help="objective.n_ic (default 1024)")
    ap.add_argument("--n-profiles", type=int, default=8,
                    help="objective.n_profiles (default 8)")
    ap.add_argument("--chunk", type=int, default=None,
                    help="objective.chunk_size (default: the config's)")
    ap.add_argument("--dtype", choices=("float64", "float32"), default=None,
                    help="objective.dtype (default: the config's)")
    ap.add_argument("--integrator", choices=("rk4", "dopri8"), default=None,
                    help="objective.integrator (default: the config's)")
    ap.add_argument("--dt", type=float, default=None, help="objective.dt [s] (default: the "
                                                           "config's)")
    ap.add_argument("--config", default=str(Path(__file__).parents[1] / "pwapv" / "examples" /
                                            "tune.toml"))
    ap.add_argument("--eval-variants", type=int, nargs="+", metavar="CHUNK", default=None,
                    help="instead of a study: time one trial's evaluation at these chunk "
                         "sizes, float64 and float32, interleaved (e.g. 1024 4096)")
    ap.add_argument("--reps", type=int, default=3, help="rounds of --eval-variants")
    args = ap.parse_args()
    from pwapv._startup import enable_x64
    from pwapv._tune import run_study

    enable_x64()  # as `pwapv tune` does: the parent draws the evaluation set to check it

    values = {"n_ic": args.n_ic, "n_profiles": args.n_profiles}
    if args.chunk is not None:
        values["chunk_size"] = args.chunk
    if args.dtype is not None:
        values["dtype"] = f'"{args.dtype}"'
    if args.integrator is not None:
        values["integrator"] = f'"{args.integrator}"'
    if args.dt is not None:
        values["dt"] = repr(args.dt)
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "tune.toml"
        config.write_text(override_objective(Path(args.config).read_text(), values))
        if args.eval_variants:
            return eval_variants(config, args.eval_variants, args.reps)
        t_wall = time.time()
        t0 = time.perf_counter()
        study = run_study(config, Path(tmp) / "study", args.trials, args.workers)
        wall = time.perf_counter() - t0
        # CPU seconds of this process and its (joined) workers: on a machine shared with
        # other jobs the wall time depends on their load, this much less so.
        cpu = sum(getattr(resource.getrusage(who), f) for who in
                  (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN) for f in ("ru_utime",
                                                                             "ru_stime"))
        trials = [t for t in study.trials if t.state.name in ("COMPLETE", "FAIL")]
    sdp = [t.user_attrs.get("sdp_time_s", float("nan")) for t in trials]
    ev = [t.user_attrs["eval_time_s"] for t in trials if "eval_time_s" in t.user_attrs]
    n = trials[0].user_attrs.get("n", 0) if trials else 0
    prof = _worker_profile(trials, t_wall)
    med = statistics.median
    print(f"\nconfig {args.config} with objective n_ic = {args.n_ic}, n_profiles = "
          f"{args.n_profiles}" + (f", chunk_size = {args.chunk}" if args.chunk else "")
          + (f", dtype = {args.dtype}" if args.dtype else "")
          + (f", integrator = {args.integrator}" if args.integrator else "")
          + (f", dt = {args.dt}" if args.dt else "") + "\n")
    print("| measurement | value | target |")
    print("|---|---|---|")
    print(f"| {len(trials)} trials, {args.workers} workers, wall time [s] | {wall:.1f} | <= 600 |")
    print(f"| CPU time of the run and its workers [s] (2 cores x 600 s = 1200 s) | {cpu:.1f} | "
          "<= 1200 |")
    print(f"| trajectories per trial | {n} | {8 * 1024} |")
    print(f"| median SDP re-solve + numpy re-check per trial [s] | {med(sdp):.3f} | |")
    print(f"| median evaluation per trial [s] | {med(ev):.3f} | |")
    print(f"| first evaluation of each worker, compilation included [s] | "
          f"{', '.join(f'{v:.1f}' for v in prof['first_eval'])} | |")
    print(f"| start-up of each worker until its first trial [s] | "
          f"{', '.join(f'{v:.1f}' for v in prof['startup'])} | |")
    if prof["gaps"]:
        print(f"| median gap between a worker's trials (Optuna storage + sampler) [s] | "
              f"{med(prof['gaps']):.3f} (max {max(prof['gaps']):.2f}) | |")
    print(f"| trials per worker | {', '.join(map(str, prof['per_worker']))} | |")
    failed = sum(t.state.name == "FAIL" or "failure" in t.user_attrs for t in trials)
    print(f"| failed trials | {failed} | |")
    for t in trials:
        c = t.user_attrs.get("f32_check")
        if c:
            print(f"| float32 check, trial {t.number}: converged agreement on {int(c['n'])} "
                  f"pairs; max settling difference [s] | {c['converged_agreement']:.4f}; "
                  f"{c['max_settling_time_diff']:.3g} | |")


if __name__ == "__main__":
    main()

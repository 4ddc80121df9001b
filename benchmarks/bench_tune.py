"""Tuning throughput: trials (SDP re-solve + 1024-trajectory evaluation) per 10 minutes.

Run: python benchmarks/bench_tune.py [--trials 100] [--workers 2]

Target (issue 5): at least 100 trials, each a DPP re-solve of Problem 5.1 plus a
1024-trajectory closed-loop evaluation (experiments/tune.toml: 64 initial conditions x 16
profiles, kinematic level, 200 s at dt = 0.05), within 10 min on 2 cores. The wall time
includes start-up: each worker builds the SDP and compiles the evaluator once.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--config", default=str(Path(__file__).parents[1] / "experiments" /
                                            "tune.toml"))
    args = ap.parse_args()
    from pwapv._tune import run_study

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        study = run_study(args.config, Path(tmp) / "study", args.trials, args.workers)
        wall = time.perf_counter() - t0
        trials = [t for t in study.trials if t.state.name in ("COMPLETE", "FAIL")]
    sdp = [t.user_attrs.get("sdp_time_s", float("nan")) for t in trials]
    ev = [t.user_attrs["eval_time_s"] for t in trials if "eval_time_s" in t.user_attrs]
    n = trials[0].user_attrs.get("n", 0) if trials else 0
    print("| measurement | value | target |")
    print("|---|---|---|")
    print(f"| {len(trials)} trials, {args.workers} workers, wall time [s] | {wall:.1f} | <= 600 |")
    print(f"| trajectories per trial | {n} | 1024 |")
    print(f"| median SDP re-solve + numpy re-check per trial [s] | {statistics.median(sdp):.3f} |"
          " |")
    print(f"| median evaluation per trial [s] | {statistics.median(ev):.3f} | |")
    failed = sum(t.state.name == "FAIL" or "failure" in t.user_attrs for t in trials)
    print(f"| failed trials | {failed} | |")


if __name__ == "__main__":
    main()

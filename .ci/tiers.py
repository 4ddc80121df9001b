"""Run a test tier and report its wall time and peak memory.

    python .ci/tiers.py fast                 # the README's test command, one process
    python .ci/tiers.py slow [--jobs N]      # the `slow` tests, one process per test file

The slow tier runs each file that holds a slow test in a process of its own (so the compiled
code of one file never adds to another's memory), at most N at a time, each under a time
limit. Peak RSS is the largest resident set of any one process of a tier, the pytest
processes and their subprocesses alike (the kernel's `ru_maxrss` of each waited-for child).
The exit code is 0 only if every process passed and at least one test ran.
"""

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent
FAST = [sys.executable, "-m", "pytest", "-q"]
# Slow files run with the report of the slowest tests, so CI's log says where the time goes.
SLOW = [sys.executable, "-m", "pytest", "-q", "-m", "slow", "-p", "no:cacheprovider",
        "--durations=5"]


def _run(cmd: Sequence[str], timeout: float) -> tuple[int, float, float, str]:
    """Run `cmd` in ROOT; return (exit code, wall s, peak RSS in GB, its output)."""
    with tempfile.TemporaryFile(mode="w+") as log:
        start = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        deadline = start + timeout
        status = None
        while status is None:
            pid, st, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                status = (st, usage)
            elif time.monotonic() > deadline:
                os.killpg(proc.pid, 9)  # the whole session: its subprocesses too
                pid, st, usage = os.wait4(proc.pid, 0)
                status = (st, usage)
                log.write(f"\n.ci/tiers.py: killed after the {timeout:.0f} s limit\n")
            else:
                time.sleep(0.2)
        proc.returncode = os.waitstatus_to_exitcode(status[0])
        wall = time.monotonic() - start
        log.seek(0)
        return proc.returncode, wall, status[1].ru_maxrss / 2**20, log.read()


# The slow files by their last measured wall time in CI (two at a time), longest first, so
# that the others fill the second slot beside the long ones instead of waiting behind them at
# the end (test_integrate ran past 30 min before its exp-motor batch test compiled once).
# Last full CI run: test_integrate 637 s, test_tune 313 s, test_evaluate 274 s,
# test_closed_loop 263 s, test_perturb 238 s, test_digital 187 s, test_sharding 155 s,
# test_multirate 153 s, test_motor_layer 152 s, test_target 119 s, test_simulate_cli 112 s,
# test_kill 98 s; since then test_perturb, test_closed_loop and test_integrate compile less
# (measured locally: test_perturb 0.4x, test_closed_loop 0.75x), so test_perturb moves down;
# test_target gained the integral-action and disturbance-estimate cases (about +150 s).
# The rest under 65 s, in name order after these.
LONGEST_FIRST = ("tests/test_integrate.py", "tests/test_tune.py", "tests/test_evaluate.py",
                 "tests/test_closed_loop.py", "tests/test_digital.py", "tests/test_sharding.py",
                 "tests/test_target.py", "tests/test_multirate.py", "tests/test_motor_layer.py",
                 "tests/test_simulate_cli.py", "tests/test_perturb.py", "tests/test_kill.py")


def _slow_files() -> list[str]:
    """The test files that hold at least one slow test (collected once, nothing run)."""
    out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-m", "slow",
                          "-p", "no:cacheprovider"], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    if out.returncode not in (0, 5):
        sys.exit(f".ci/tiers.py: collecting the slow tier failed (exit {out.returncode}):\n"
                 f"{out.stdout[-4000:]}{out.stderr[-4000:]}")
    files = sorted({m.group(1) for m in re.finditer(r"^(tests/[^:\s]+\.py)::", out.stdout,
                                                    re.M)})
    first = [f for f in LONGEST_FIRST if f in files]
    return first + [f for f in files if f not in first]


def _passed(output: str) -> int:
    m = re.search(r"(\d+) passed", output)
    return int(m.group(1)) if m else 0


def fast(timeout: float) -> int:
    rc, wall, rss, output = _run(FAST, timeout)
    print(output, end="")
    print(f".ci/tiers.py: fast tier: exit {rc}, {wall:.0f} s, peak RSS {rss:.2f} GB")
    if rc == 5:
        print(".ci/tiers.py: the fast tier collected no tests (exit 5)", file=sys.stderr)
    return rc


def slow(jobs: int, timeout: float) -> int:
    files = _slow_files()
    if not files:
        print(".ci/tiers.py: the slow tier holds no tests", file=sys.stderr)
        return 1
    print(f".ci/tiers.py: slow tier: {len(files)} files, {jobs} at a time", flush=True)
    start = time.monotonic()

    def one(path):
        result = _run([*SLOW, path], timeout)
        rc, wall, rss, output = result
        # printed whole as each file ends, so that parallel files do not interleave
        print(f"---- {path}: exit {rc}, {wall:.0f} s, peak RSS {rss:.2f} GB\n{output}",
              end="", flush=True)
        return result

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        results = dict(zip(files, pool.map(one, files), strict=True))
    total = time.monotonic() - start
    print("\n.ci/tiers.py: slow tier summary (file, exit, wall s, peak RSS GB, passed)")
    for path, (rc, wall, rss, output) in sorted(results.items(), key=lambda kv: -kv[1][1]):
        print(f"  {path:40s} {rc:4d} {wall:7.0f} {rss:7.2f} {_passed(output):5d}")
    failed = [p for p, r in results.items() if r[0] != 0]
    peak = max(r[2] for r in results.values())
    n = sum(_passed(r[3]) for r in results.values())
    print(f".ci/tiers.py: slow tier: {n} passed in {len(files)} files, {total:.0f} s, "
          f"peak RSS {peak:.2f} GB" + (f"; FAILED: {', '.join(failed)}" if failed else ""))
    return 1 if failed or n == 0 else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tier", choices=("fast", "slow"))
    parser.add_argument("--jobs", type=int, default=1, help="slow-tier files run at once")
    parser.add_argument("--timeout", type=float, default=3600.0,
                        help="limit for one process, in seconds")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs: expected an integer >= 1, got {args.jobs}")
    return fast(args.timeout) if args.tier == "fast" else slow(args.jobs, args.timeout)


if __name__ == "__main__":
    sys.exit(main())

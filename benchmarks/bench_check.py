"""What trusting nothing costs: `pwapv check` / the loaders' re-check on the committed artifacts.

    python benchmarks/bench_check.py

Prints, for the certified virtual-target design and the not-certified robust one, the time of
`load_artifact` alone (validation, sanity rules, integrity digest) and of the re-check
(`pwapv._check.check_artifact`) with the loaders' sample count and with `pwapv check`'s
default; and the one-time cost of importing `synthesis` (cvxpy), which a loader pays only
when a file claims `certified`. Each time is the best of `--repeat` runs, side by side in one
run, on this machine.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path


DATA = Path(__file__).resolve().parent.parent / "tests" / "data"


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    t_import = float(subprocess.run(
        [sys.executable, "-c", "import time; t = time.perf_counter(); import synthesis; "
         "print(time.perf_counter() - t)"], capture_output=True, text=True, check=True).stdout)
    import pwapv_contract as pc
    from pwapv import _check
    from synthesis import _certificate

    print(f"import synthesis (cvxpy), once per process: {t_import:.2f} s")
    print("| artifact | load_artifact | re-check, loader (1e5 samples) | re-check, pwapv check "
          "default | certified |")
    print("|---|---|---|---|---|")
    for name in ("thesis_vt_controller.json", "thesis_robust_controller.json"):
        path = DATA / name
        t_load = best(lambda: pc.load_artifact(path), args.repeat)
        art = pc.load_artifact(path)
        _check.check_artifact(art, sample_points=1000)  # imports, first calls

        def loader():
            # a fresh process has no containment check cached: pay it every time
            _certificate._CONTAINMENT_CACHE.clear()
            _check.check_artifact(art, sample_points=_check.LOADER_SAMPLES)

        t_loader = best(loader, args.repeat)
        res = None

        def full():
            nonlocal res
            _certificate._CONTAINMENT_CACHE.clear()
            res = _check.check_artifact(art)
        t_full = best(full, 1)
        print(f"| {name} | {1e3 * t_load:.1f} ms | {t_loader:.2f} s | {t_full:.2f} s | "
              f"{res.certified} |")


if __name__ == "__main__":
    main()

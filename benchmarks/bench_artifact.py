"""What the frozen `Artifact` costs over the plain validated dict, side by side in one run.

    python benchmarks/bench_artifact.py

For each committed artifact: reading the file and validating it into a plain dict (what
`load_artifact` did before issue 10), and `load_artifact` (the same, then frozen: nested
read-only containers, arrays copied and marked read-only). Best of `--repeat` runs each.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bench_check import best  # this folder is sys.path[0] of a script run here

import pwapv_contract as pc
from pwapv_contract._artifact import _from_json


DATA = Path(__file__).resolve().parent.parent / "tests" / "data"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    print("| artifact | validated dict | frozen Artifact (load_artifact) | ratio |")
    print("|---|---|---|---|")
    for path in sorted(DATA.glob("*controller*.json")):
        def plain(path=path):
            pc.validate_artifact(_from_json(pc.read_file(path, "artifact")), controller=True)

        def frozen(path=path):
            pc.load_artifact(path)

        plain(), frozen()  # warm-up: file cache, first calls
        t_plain, t_frozen = best(plain, args.repeat), best(frozen, args.repeat)
        print(f"| `{path.name}` | {t_plain * 1e3:.2f} ms | {t_frozen * 1e3:.2f} ms | "
              f"{t_frozen / t_plain:.2f} |")


if __name__ == "__main__":
    main()

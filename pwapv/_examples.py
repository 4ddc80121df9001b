"""The example configs shipped with the package (`pwapv/examples/*.toml`) and
`pwapv example list | write`.

Each example documents its keys in its comments. `pwapv example write NAME` copies one into a
folder together with the examples it names by a relative path (a robustness study's `base`
sweep, a tune config's `base.config`), so that the copy runs where it was written.
"""

from __future__ import annotations

import argparse
import os
from importlib import resources
from pathlib import Path

from pwapv_contract._io import parse_text
from pwapv_contract._lock import write_atomic

from ._errors import InputError
from ._outputs import check_output_file


# One line per example for `pwapv example list`; tests/test_examples.py checks that these are
# exactly the shipped files.
DESCRIPTIONS = {
    "thesis": "synthesis: the thesis's chapter 6 design (the `thesis` preset), every key",
    "thesis-vt": "synthesis: the virtual-target design (the `thesis-vt` preset)",
    "thesis-vt-integral": "synthesis: the virtual-target design with integral action on y1",
    "robust": "synthesis: the sound two-sided formulation on the thesis's data",
    "sweep": "sweep: region of convergence over an initial-condition grid, every key",
    "sweep-vt": "sweep: the virtual-target design's region of convergence (kinematic)",
    "sweep-vt-actuator": "sweep: sweep-vt at the actuator level (voltages)",
    "sweep-saturated": "sweep: motor voltages clipped to 8 V, exp-motor at dt = 0.01 s",
    "sweep-million": "sweep: a million kinematic trajectories of 200 s",
    "robustness": "robustness study: voltage clip, dead zone and control rate, every key",
    "robustness-base": "sweep: the base sweep the robustness studies name",
    "robustness-plant": "robustness study: plant mismatch, torque disturbance, slip",
    "robustness-plant2": "robustness study: inertia, half-track, K_b and L_a mismatch",
    "robustness-digital": "robustness study: measurement noise and digital control rates",
    "robustness-speed": "robustness study: a varying desired speed",
    "robustness-torque": "robustness study: a wheel-torque limit (dynamic level)",
    "tune": "tune: alpha, mu, eps of the thesis-robust design, every key",
    "tune-vt": "tune: alpha, k1 and tau of the virtual-target design",
}


class ExampleError(InputError):
    """An example name that is not shipped."""


def _folder():
    return resources.files("pwapv").joinpath("examples")


def example_names() -> tuple[str, ...]:
    """The names of the shipped examples (file names without `.toml`), sorted."""
    return tuple(sorted(p.name[:-5] for p in _folder().iterdir() if p.name.endswith(".toml")))


def example_text(name: str) -> str:
    """The text of example `name` (with or without `.toml`).

    **Raises:** `ExampleError` naming the value and the allowed names.
    """
    stem = name[:-5] if name.endswith(".toml") else name
    if stem not in example_names():
        raise ExampleError(f"example {name!r} is unknown; allowed: "
                           f"{', '.join(example_names())}")
    return _folder().joinpath(f"{stem}.toml").read_text(encoding="utf-8")


def example_path(name: str) -> Path:
    """The installed file of example `name`, for reading in place (e.g. by tests)."""
    example_text(name)  # the name's check
    stem = name[:-5] if name.endswith(".toml") else name
    return Path(os.fspath(_folder().joinpath(f"{stem}.toml")))


def _references(name: str) -> list[str]:
    """The examples that example `name` names by relative path, then theirs, in order."""
    data = parse_text(example_text(name), f"example {name!r}", ExampleError, fmt="toml")
    base = data.get("base")
    named = [base if isinstance(base, str) else None,
             base.get("config") if isinstance(base, dict) else None]
    out: list[str] = []
    for ref in named:
        if isinstance(ref, str) and not Path(ref).is_absolute() and Path(ref).parent == Path():
            stem = ref[:-5] if ref.endswith(".toml") else ref
            if stem in example_names() and stem not in out:
                out += [stem] + [r for r in _references(stem) if r not in out]
    return out


def write_example(name: str, folder: str | os.PathLike = ".", *, force: bool = False
                  ) -> list[Path]:
    """Write example `name` into `folder` as NAME.toml, with the examples it names.

    **Arguments:** `name`: an example name (`example_names()`); `folder`: an existing folder;
    `force`: overwrite an existing NAME.toml. A referenced example that already exists with
    the same text is left as it is; with other text it is overwritten only under `force`.

    **Returns:** the files written. **Raises:** `ExampleError` for an unknown name,
    `InputError` for an existing file without `force` or a folder that cannot be written
    (checked for every file before any is written).
    """
    stem = name[:-5] if name.endswith(".toml") else name
    text = example_text(stem)
    plan = [(Path(folder) / f"{stem}.toml", text)]
    for ref in _references(stem):
        path, ref_text = Path(folder) / f"{ref}.toml", example_text(ref)
        if not (path.is_file() and path.read_text(encoding="utf-8") == ref_text):
            plan.append((path, ref_text))
    for path, _ in plan:
        check_output_file(path, force=force, option="example write")
    for path, body in plan:
        write_atomic(path, body)  # whole or not at all
    return [path for path, _ in plan]


def run_example(args: argparse.Namespace) -> int:
    """`pwapv example list` and `pwapv example write NAME [DIR] [--force]`."""
    if args.action == "list":
        names = example_names()
        width = max(map(len, names))
        for stem in names:
            print(f"{stem:<{width}}  {DESCRIPTIONS.get(stem, '')}".rstrip())
        return 0
    written = write_example(args.name, args.dir, force=args.force)
    print(f"pwapv example: wrote {', '.join(map(str, written))}")  # the outcome line, even -q
    return 0

"""Render the configuration reference (docs/configuration.md's body) from the config schemas.

Every key of the synthesis, sweep and tune configs is declared once, in a
`pwapv_contract.Schema` (type, default, rules, unit, meaning). This script reads those schemas
and prints one table per section. Where a key declares no meaning or unit of its own, the
comment beside it in the shipped, documented example file (`pwapv/examples/*.toml`) is used, so
the page says what the files say and nothing else.

Run `python docs/_gen_config.py` from the repository root to print the Markdown; the docs
build calls `render()` through `docs/_hooks.py`.
"""

from __future__ import annotations

import importlib
import pkgutil
import re
import sys
from pathlib import Path
from typing import Any


ROOT = Path(__file__).resolve().parents[1]

# (title, Schema.what, packages searched for the schema, documented example files)
CONFIGS = (
    ("Synthesis config", "config", ("synthesis",),
     ("pwapv/examples/thesis.toml", "pwapv/examples/thesis-vt.toml",
      "pwapv/examples/robust.toml", "pwapv/examples/thesis-vt-integral.toml")),
    ("Sweep config", "sweep config", ("pwapv_jax", "pwapv"), ("pwapv/examples/sweep.toml",)),
    ("Tune config", "tune config", ("pwapv", "pwapv_jax"),
     ("pwapv/examples/tune.toml", "pwapv/examples/tune-vt.toml")),
)
# Meanings of the keys that neither their schema nor their example file documents. They belong
# in the schemas' `doc=`; until they are there, the page takes them from here.
GLOSSARY = {
    ("config", "vehicle", "mass"): "the robot's mass M",
    ("config", "vehicle", "inertia"): "the robot's yaw inertia I about its vertical axis",
    ("config", "vehicle", "half_track"): "c, half the distance between the wheels",
    ("config", "vehicle", "wheel_radius"): "r_w, the wheels' radius",
    ("config", "motor", "K_b"): "the motors' back-EMF constant",
    ("config", "motor", "K_m"): "the motors' torque constant",
    ("config", "motor", "R_a"): "the motors' armature resistance",
    ("config", "motor", "L_a"): "the motors' armature inductance",
    ("config", "path", "speed"): "the path speed u = ds/dt of the design",
    ("config", "path", "curvature_min"): "the lowest path curvature c the design covers",
    ("config", "path", "curvature_max"): "the highest path curvature c the design covers",
    ("config", "path", "curvature_rate_max"): "the bound on abs(dc/dt) the LMIs assume "
                                              "(fixed target)",
    ("config", "partition", "edges"): "the slab edges in theta: the regions of the PWA model",
    ("config", "region", "contains"): "points [theta, s1, y1] the certified region E must hold",
    ("sweep config", "profiles", "rate_max"): "the random profiles' bound on abs(dc/dt) "
                                              "(default: the controller's)",
    ("tune config", "search", "tune_eps"): "search eps_1 ... eps_6 too (default: for the "
                                           "thesis and two-sided formulations, not robust)",
    ("tune config", "objective", "theta_range"): "the search set's initial theta range",
    ("tune config", "objective", "s1_range"): "the search set's initial s1 range",
    ("tune config", "objective", "y1_range"): "the search set's initial y1 range",
    ("tune config", "objective", "chunk_size"): "trajectories per compiled call",
    ("tune config", "objective", "w_voltage"): "penalty weight of the fraction of trajectories "
                                               "above v_limit",
    ("tune config", "refine", "steps"): "optax Adam steps on the best trial's gains (0: off)",
    ("tune config", "refine", "learning_rate"): "the Adam learning rate",
}
USED_BY = {
    "config": "`pwapv synthesize CONFIG`, and the base of a tune config (`[base] config`)",
    "sweep config": "`pwapv sweep CONFIG`, and the base of a robustness study",
    "tune config": "`pwapv tune CONFIG`",
}


def find_schema(what: str, packages: tuple[str, ...]) -> Any:
    """The `Schema` whose `what` is `what`, searched in the packages and their modules (so the
    page follows a schema that moves between modules)."""
    from pwapv_contract import Schema

    for name in packages:
        pkg = importlib.import_module(name)
        modules = [pkg] + [importlib.import_module(f"{name}.{m.name}")
                           for m in pkgutil.iter_modules(pkg.__path__)]
        for module in modules:
            for value in vars(module).values():
                if isinstance(value, Schema) and value.what == what:
                    return value
    raise LookupError(f"no Schema with what = {what!r} in {', '.join(packages)}")


_KEY_LINE = re.compile(r"^\s*#?\s*([A-Za-z_][A-Za-z0-9_]*)\s*=[^#]*?(?:#\s*(.*))?$")
_SECTION_LINE = re.compile(r"^\s*#?\s*\[([A-Za-z_]+)\]\s*(?:#\s*(.*))?$")
_UNIT_IN_HEADER = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?: [A-Za-z_]+)? \[([^\]]+)\]")


def file_comments(paths: tuple[str, ...]) -> tuple[dict, dict, dict]:
    """`({(section, key): comment}, {(section, key): unit}, {section: comment})` read from
    documented TOML files: the comment beside a key (with the indented comment lines that
    continue it) or else the comment block just above it, units named in a section header's
    comment as `name [unit]`, and the header's comment itself."""
    docs: dict[tuple[str, str], str] = {}
    units: dict[tuple[str, str], str] = {}
    headers: dict[str, str] = {}
    for rel in paths:
        section, last, block = "", None, []
        for line in (ROOT / rel).read_text(encoding="utf-8").splitlines():
            stripped = line.strip()
            if (m := _SECTION_LINE.match(line)) and "=" not in line:
                section, last, block = m.group(1), None, []
                if m.group(2):
                    headers.setdefault(section, m.group(2).strip())
                for name, unit in _UNIT_IN_HEADER.findall(m.group(2) or ""):
                    units.setdefault((section, name), unit)
                continue
            m = _KEY_LINE.match(line)
            commented = stripped.startswith("#")
            if commented and m and m.group(2) and "=" in stripped.lstrip("# ").split("#")[0]:
                # a commented-out key with its comment ("# formulation = ...  # meaning")
                docs.setdefault((section, m.group(1)), m.group(2).strip())
                block, last = [], None
                continue
            if m and not commented and "=" in line.split("#")[0]:
                key, last = (section, m.group(1)), None
                if key not in docs and (m.group(2) or block):
                    docs[key] = (m.group(2) or " ".join(block)).strip()
                    last = key if m.group(2) else None
                block = []
                continue
            if last is not None and stripped.startswith("#") and line.index("#") > 8:
                docs[last] += " " + stripped.lstrip("#").strip()
                continue
            last = None
            if stripped.startswith("#") and not _KEY_LINE.match(line):
                block.append(stripped.lstrip("#").strip())
            elif not stripped.startswith("#"):
                block = []
    return docs, units, headers


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _cell(text: str) -> str:
    # escape what Markdown would read as table columns or as reference links ("[a] [b]")
    return (text.replace("|", "\\|").replace("\n", " ").replace("[", "\\[")
            .replace("]", "\\]"))


def default_text(key: Any) -> str:
    """A key's default as the TOML file would write it; "required" or "(unset)" otherwise."""
    from pwapv_contract._schema import ABSENT, REQUIRED

    if key.default is REQUIRED:
        return "**required**"
    if key.default is ABSENT or key.default is None:
        return "(unset)"
    return "`" + _toml(key.default).replace("|", "\\|") + "`"


def section_table(schema: Any, section: str, docs: dict, units: dict) -> list[str]:
    """One Markdown table of a section's keys."""
    out = ["| key | type | default | unit | allowed | meaning |", "|---|---|---|---|---|---|"]
    for name, key in schema.sections[section].items():
        kinds = (key.kind,) if isinstance(key.kind, str) else key.kind
        allowed = "; ".join(r.text for r in key.rules + key.each)
        meaning = (key.doc or docs.get((section, name))
                   or GLOSSARY.get((schema.what, section, name), ""))
        unit = key.unit or units.get((section, name), "")
        out.append(f"| `{section}.{name}` | {' or '.join(kinds)} | {default_text(key)} | "
                   f"{_cell(unit)} | {_cell(allowed)} | {_cell(meaning)} |")
    return out


def render() -> str:
    """The configuration reference as Markdown, one `##` heading per config kind."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    lines: list[str] = []
    for title, what, packages, examples in CONFIGS:
        schema = find_schema(what, packages)
        docs, units, headers = file_comments(examples)
        shipped = ", ".join(f"`{p}`" for p in examples)
        lines += [f"## {title}", "",
                  f"Read by {USED_BY[what]}. Documented example files: {shipped}. "
                  f"An error names the key as `{what} key '<section>.<key>' = <value>: <rule>`.",
                  ""]
        for section in schema.sections:
            lines += [f"### `[{section}]`", ""]
            if section in headers:
                lines += [f"In the example file: {headers[section]}", ""]
            lines += [*section_table(schema, section, docs, units), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    print(render())

"""Render the API reference (docs/api.md's body): one mkdocstrings entry per public name.

A package's public surface is what its `__init__.py` re-exports (`from ._x import y as y`).
griffe reads those as aliases and mkdocstrings renders an alias only when it is listed in
`__all__`, which these packages do not define; so this script lists the re-exported classes
and functions (read statically with griffe, nothing is imported) and the docs build renders
each one from its docstring.

Run `python docs/_gen_api.py` from the repository root to print the Markdown; the docs build
calls `render()` through `docs/_hooks.py`.
"""

from __future__ import annotations

from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pwapv_contract", "synthesis", "pwapv_jax", "pwapv")


def public_names(package: str) -> list[str]:
    """The classes and functions `package`'s `__init__.py` re-exports, in its order."""
    import griffe

    module = griffe.load(package, search_paths=[str(ROOT)])
    names = []
    for name, member in module.members.items():
        if name.startswith("_") or not member.is_alias:
            continue
        try:
            kind = member.final_target.kind.value
        except (griffe.AliasResolutionError, griffe.CyclicAliasError):
            continue
        if kind in ("class", "function"):
            names.append(name)
    return names


def render() -> str:
    """`## package` then one `::: package.name` entry per public class or function."""
    lines: list[str] = []
    for package in PACKAGES:
        lines += [f"## `{package}`", "", f"::: {package}", "    options:",
                  "      members: false", "      show_root_heading: false", ""]
        for name in public_names(package):
            lines += [f"::: {package}.{name}", "    options:", "      heading_level: 3", ""]
    # the figures: a public module of its own (its `__all__` lists its functions)
    lines += ["## `pwapv.plot`", "", "::: pwapv.plot", "    options:",
              "      show_root_heading: false", "      heading_level: 3", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    print(render())

"""The package layers import only downward (docs/architecture.md, "Layout").

    pwapv            application: the CLI and the jobs that use both halves
    synthesis        cvxpy, never JAX          pwapv_jax   JAX, never cvxpy
    pwapv_contract   the artifact, file reading, the thesis's numbers: numpy only

Every import statement of every module is read with `ast`, function-local ones included, so a
lazy import cannot hide an upward or sideways edge.
"""

import ast
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]
RANK = {"pwapv_contract": 0, "synthesis": 1, "pwapv_jax": 1, "pwapv": 2}
# third-party packages a layer must never import, even lazily
FORBIDDEN = {
    "pwapv_contract": {"jax", "jaxlib", "equinox", "diffrax", "optax", "cvxpy", "clarabel", "scs",
                       "optuna", "matplotlib", "xarray"},
    "synthesis": {"jax", "jaxlib", "equinox", "diffrax", "optax", "jaxtyping"},
    "pwapv_jax": {"cvxpy", "clarabel", "scs"},
    "pwapv": set(),
}


def imported_packages(source: str, package: str) -> set[str]:
    """Top-level names imported anywhere in a module of `package` (relative imports resolve to
    `package` itself)."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            names.add(package if node.level else node.module.split(".")[0])
    return names


def violations(source: str, package: str, where: str) -> list[str]:
    """Each import of `source` that goes up, sideways, or to a forbidden third party."""
    found = []
    for name in sorted(imported_packages(source, package)):
        if name in RANK and name != package and RANK[name] >= RANK[package]:
            found.append(f"{where}: {package} (layer {RANK[package]}) imports {name} "
                         f"(layer {RANK[name]})")
        if name in FORBIDDEN[package]:
            found.append(f"{where}: {package} imports {name}, which it must never use")
    return found


def test_the_checker_flags_an_upward_import():
    # the rule itself must be able to fail
    assert violations("def f():\n    import pwapv_jax\n", "synthesis", "x.py")
    assert violations("from pwapv import cli\n", "pwapv_contract", "x.py")
    assert violations("import jax.numpy as jnp\n", "synthesis", "x.py")
    assert violations("import cvxpy\n", "pwapv_jax", "x.py")
    assert not violations("from pwapv_contract import read_file\n", "pwapv_jax", "x.py")
    assert not violations("from . import _x\n", "synthesis", "x.py")


@pytest.mark.parametrize("package", sorted(RANK))
def test_layers_import_only_downward(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"package {package} has no modules"
    found = []
    for f in files:
        found += violations(f.read_text(), package, str(f.relative_to(ROOT)))
    assert not found, "\n".join(found)


def test_package_graph_has_no_cycle():
    edges = {p: set() for p in RANK}
    for package in RANK:
        for f in (ROOT / package).rglob("*.py"):
            edges[package] |= (imported_packages(f.read_text(), package) & set(RANK)) - {package}
    seen, stack = set(), []

    def visit(p):
        assert p not in stack, f"import cycle: {' -> '.join(stack + [p])}"
        if p in seen:
            return
        stack.append(p)
        for q in edges[p]:
            visit(q)
        stack.pop()
        seen.add(p)

    for p in RANK:
        visit(p)

"""Each shared fact has one definition (issue 10): no two module-level constants of the
packages hold the same tuple, list, set or dict of names (the target modes, the levels, the
units of the states, ...). Numbers are left out: equal numbers with different meanings (an exit
code 2 and the thesis's curvature rate bound 2) are common and no fact. A module that needs a
fact imports it from its one home (`pwapv_contract` for what both halves share)."""

import ast
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pwapv", "pwapv_jax", "synthesis", "pwapv_contract")
# Known and left: "module:NAME" -> why it is not yet one definition.
KNOWN: dict[str, str] = {}  # place -> why it may repeat a collection (none today)


def _collections(tree: ast.Module, where: str):
    """(value, "where:NAME") of the module-level constants whose value is a literal
    collection of two or more strings (or a dict with string keys and values)."""
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else (
            [node.target] if isinstance(node, ast.AnnAssign) and node.value else [])
        for t in targets:
            if not isinstance(t, ast.Name):
                continue
            try:
                value = ast.literal_eval(node.value)
            except (ValueError, TypeError, SyntaxError):
                continue
            items = list(value.items()) if isinstance(value, dict) else value
            if isinstance(value, (tuple, list, set, frozenset, dict)) and len(items) >= 2 \
                    and all(isinstance(x, str) for x in _flat(items)):
                yield repr(value), f"{where}:{t.id}"


def _flat(items):
    for x in items:
        if isinstance(x, tuple):
            yield from _flat(x)
        else:
            yield x


def duplicated_facts(sources: dict[str, str]) -> dict[str, list[str]]:
    """`{value: [places]}` for every value defined in more than one place of `sources`
    (path -> text), the `KNOWN` places left out."""
    seen: dict[str, list[str]] = {}
    for where, text in sources.items():
        for value, place in _collections(ast.parse(text), where):
            if place not in KNOWN:
                seen.setdefault(value, []).append(place)
    return {v: p for v, p in seen.items() if len(p) > 1}


def test_each_collection_of_names_is_defined_once():
    sources = {str(p.relative_to(ROOT)): p.read_text()
               for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}
    found = duplicated_facts(sources)
    assert not found, "defined more than once (import it from one home):\n" + "\n".join(
        f"{v}: {', '.join(p)}" for v, p in found.items())


def test_the_scan_finds_a_copy():
    a = 'MODES = ("fixed", "soeanto", "lmi")\nN = 3\n'
    b = 'TARGET_MODES = ("fixed", "soeanto", "lmi")\nK = 3\nONE = ("fixed",)\n'
    assert duplicated_facts({"a.py": a, "b.py": b}) == {
        "('fixed', 'soeanto', 'lmi')": ["a.py:MODES", "b.py:TARGET_MODES"]}
    units = 'U = {"theta": "rad", "s1": "m"}\n'
    assert list(duplicated_facts({"a.py": units, "b.py": units}).values()) == [
        ["a.py:U", "b.py:U"]]
    assert duplicated_facts({"a.py": a}) == {}


# Named numbers with one home: these defaults must refer to it (a Name or an attribute such
# as `pj.SETTLE_WINDOW`), never repeat the number as a literal.
NAMED_DEFAULTS = {
    "pwapv/_tune_config.py": ("theta_tol", "pos_tol", "window", "v_limit"),
}


def _literal_defaults(text: str, names: tuple[str, ...]) -> list[str]:
    """The `names` among annotated assignments anywhere in `text` whose value is a number."""
    return [node.target.id for node in ast.walk(ast.parse(text))
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
            and node.target.id in names and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, (int, float))]


def test_the_convergence_and_voltage_defaults_name_their_home():
    found = {path: _literal_defaults((ROOT / path).read_text(), names)
             for path, names in NAMED_DEFAULTS.items()}
    assert not any(found.values()), f"numbers repeated instead of imported: {found}"
    assert _literal_defaults("class C:\n    window: float = 20.0\n", ("window",)) == ["window"]
    assert _literal_defaults("class C:\n    window: float = W\n", ("window",)) == []

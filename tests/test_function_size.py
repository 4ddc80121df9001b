"""No library function is over 100 lines, and none over about 60 mixes computing with I/O or
text output (issue 10).

**The length rule.** Every function (or method, nested ones included) of the library, from
its `def` to its last line, has at most `MAX_ANY_LINES` = 100 lines.

**The I/O rule.** A function (or method, nested ones included) of more than `MAX_LINES` lines,
from its `def` to its last line, must not do I/O or text output. It does when its body
(nested functions included) contains any of:

- a builtin writer or reader: `open`, `print`, `input`;
- a file or stream method: `.write`, `.writelines`, `.write_text`, `.write_bytes`,
  `.read_text`, `.read_bytes`, `.savefig`, `.to_netcdf`, `.to_csv`, `.unlink`, `.mkdir`,
  `.rename`, `.flush`;
- a serialiser to text or files: `json.dump`, `json.dumps`, `np.save`, `np.savez`,
  `np.savez_compressed`, `np.savetxt`;
- the console's printers (`pwapv._console`): `note`, `warn`, `Progress` and its `.stage`;
- report text: an f-string or a `str.format` call that is appended to a list (`.append`,
  `.extend`, `+=`) or joined with a line break (`"\\n".join`).

Not counted: an f-string in a `raise` statement or an exception's constructor (an error
message is the error tier, not output) and an f-string used as a name (a cvxpy variable's
name, a dict key, a dataset variable's attribute): those are not report text.

**Exempt from the I/O rule.** Long pure computation (within the length rule) is allowed by
the issue, and the rule finds it pure by itself: the numpy re-checks
(`synthesis._certificate.recheck`, `vt_recheck`, `vt_lyapunov_samples`, `lmi_lhs`,
`synthesis._pwq.pwq_recheck`, `pwq_samples`, `solve_pwq`), the LMI builder
`LMIProblem.__init__`, `pwapv_jax.evaluate`, `sampled_check`, `fraction_interval`,
`_exp_motor`, `build_problem` and the demo artifact's
data. `EXEMPT` lists functions that do I/O and are long for a stated reason; it is empty.
"""

import ast
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pwapv", "pwapv_jax", "synthesis", "pwapv_contract")
MAX_LINES = 60
MAX_ANY_LINES = 100
EXEMPT: dict[str, str] = {}  # "package/module.py:qualname" -> why

_CALLS = {"open", "print", "input", "note", "warn", "Progress"}
_METHODS = {"write", "writelines", "write_text", "write_bytes", "read_text", "read_bytes",
            "savefig", "to_netcdf", "to_csv", "unlink", "mkdir", "rename", "flush", "stage"}
_SERIALISERS = {("json", "dump"), ("json", "dumps"), ("np", "save"), ("np", "savez"),
                ("np", "savez_compressed"), ("np", "savetxt")}


def _is_text(node: ast.AST) -> bool:
    """An f-string or a `"...".format(...)` call."""
    return isinstance(node, ast.JoinedStr) or (
        isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
        and node.func.attr == "format" and isinstance(node.func.value, ast.Constant))


def _has_text(node: ast.AST) -> bool:
    return any(_is_text(n) for n in ast.walk(node))


def _reason(node: ast.AST) -> str | None:
    """Why `node` is I/O or text output (None if it is not), by the module docstring's rule."""
    if isinstance(node, ast.AugAssign) and isinstance(node.op, ast.Add) \
            and isinstance(node.value, (ast.List, ast.Tuple)) and _has_text(node.value):
        return "report text (+=)"
    if not isinstance(node, ast.Call):
        return None
    f = node.func
    if isinstance(f, ast.Name):
        return f"{f.id}()" if f.id in _CALLS else None
    if not isinstance(f, ast.Attribute):
        return None
    owner = f.value.id if isinstance(f.value, ast.Name) else None
    if (owner, f.attr) in _SERIALISERS:
        return f"{owner}.{f.attr}()"
    if f.attr in _METHODS:
        return f".{f.attr}()"
    if f.attr in ("append", "extend") and any(_has_text(a) for a in node.args):
        return f"report text (.{f.attr})"
    if (f.attr == "join" and isinstance(f.value, ast.Constant)
            and "\n" in str(f.value.value) and any(_has_text(a) for a in node.args)):
        return "report text (join)"
    return None


def io_reasons(fn: ast.AST) -> list[str]:
    """What in the body of `fn` is I/O or text output, error messages left out."""
    messages = set()
    for node in ast.walk(fn):
        if isinstance(node, ast.Raise) or (
                isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                and node.func.id.endswith(("Error", "Exception"))):
            messages |= {id(n) for n in ast.walk(node)}
    return [f"line {node.lineno}: {why}" for node in ast.walk(fn)
            if id(node) not in messages and (why := _reason(node))]


def long_io_functions(source: str, where: str = "<source>") -> dict[str, list[str]]:
    """`{"where:qualname (N lines)": reasons}` for every function of `source` over
    `MAX_LINES` lines that does I/O or text output."""
    tree = ast.parse(source)
    out = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                length = child.end_lineno - child.lineno + 1
                if length > MAX_LINES:
                    reasons = io_reasons(child)
                    if reasons and f"{where}:{name}" not in EXEMPT:
                        out[f"{where}:{name} ({length} lines)"] = reasons
                visit(child, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            else:
                visit(child, prefix)

    visit(tree, "")
    return out


def long_functions(source: str, where: str = "<source>") -> list[str]:
    """`"where:qualname (N lines)"` for every function of `source` over `MAX_ANY_LINES`."""
    out = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                length = child.end_lineno - child.lineno + 1
                if length > MAX_ANY_LINES:
                    out.append(f"{where}:{name} ({length} lines)")
                visit(child, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return out


def test_no_library_function_is_over_100_lines():
    found = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found += long_functions(path.read_text(), str(path.relative_to(ROOT)))
    assert not found, "split these into well-named helpers:\n" + "\n".join(found)


def test_the_length_rule():
    pure = _function([], MAX_ANY_LINES + 1)
    assert long_functions(pure, "m.py") == [f"m.py:f ({MAX_ANY_LINES + 1} lines)"]
    assert not long_functions(_function([], MAX_ANY_LINES))  # at the limit: allowed
    method = "class A:\n    " + pure.replace("\n", "\n    ")
    assert long_functions(method, "m.py") == [f"m.py:A.f ({MAX_ANY_LINES + 1} lines)"]


def test_no_long_function_mixes_computing_with_io():
    found = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found.update(long_io_functions(path.read_text(), str(path.relative_to(ROOT))))
    assert not found, "split these into a computed result and its rendering:\n" + "\n".join(
        f"{k}: {', '.join(v[:3])}" for k, v in found.items())


def _function(body: list[str], n_lines: int) -> str:
    """A function of exactly `n_lines` lines: `body`, padded with pure lines."""
    pad = [f"    x{i} = {i}" for i in range(n_lines - 1 - len(body))]
    return "\n".join(["def f(lines, path, cp):", *pad, *body]) + "\n"


@pytest.mark.parametrize("body, flagged", [
    (["    print(x0)"], True),
    (["    path.write_text('a')"], True),
    (["    json.dumps({})"], True),
    (["    lines.append(f'{x0} m')"], True),
    (["    lines += [f'{x0} m']"], True),
    (["    return '\\n'.join(f'{v}' for v in lines)"], True),
    (["    note(None, 'sweep', 'text')"], True),
    (["    raise ValueError(f'key {x0}: expected')"], False),
    (["    err = KeyError(f'key {x0}')"], False),
    (["    v = cp.Variable(3, name=f'Y0_{x0}')"], False),
    (["    d = {f'k_{x0}': 1}"], False),
    (["    return x0 + 1"], False),
])
def test_the_rule(body, flagged):
    long, short = _function(body, MAX_LINES + 1), _function(body, MAX_LINES)
    assert bool(long_io_functions(long)) is flagged
    assert not long_io_functions(short)  # at the limit: allowed


def test_methods_and_nested_functions_are_found():
    inner = _function(["    print(x0)"], MAX_LINES + 1).replace("\n", "\n    ")
    src = "class A:\n    " + inner
    assert list(long_io_functions(src, "m.py")) == [f"m.py:A.f ({MAX_LINES + 1} lines)"]

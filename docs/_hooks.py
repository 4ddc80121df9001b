"""mkdocs hooks: fill the generated pages (the CLI and configuration references).

A page that holds a marker line `<!-- generated: NAME -->` gets the Markdown of
`docs/_gen_NAME.py`'s `render()` in its place, computed from the code at build time.
"""

import importlib.util
import re
import sys
from pathlib import Path


DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
MARKER = re.compile(r"^<!-- generated: ([a-z_]+) -->$", re.MULTILINE)
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # the worktree's packages, not an installed copy


def generated(name: str) -> str:
    """`render()` of docs/_gen_<name>.py."""
    path = DOCS / f"_gen_{name}.py"
    spec = importlib.util.spec_from_file_location(f"_gen_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.render()


def on_page_markdown(markdown, page, config, files):
    return MARKER.sub(lambda m: generated(m.group(1)), markdown)

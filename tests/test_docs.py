"""The user-facing documentation speaks of the software, not of how it was made.

README.md, every page under docs/ (the robustness reports that `pwapv robustness` writes
included) and the sources of the generated pages (the CLI's `--help` texts and the config
schemas, rendered by docs/_gen_cli.py and docs/_gen_config.py) must not use the vocabulary of
development history: sessions, issue numbers, load averages, commit hashes, "work round".
That history belongs in CHANGELOG.md, which is not checked. The README stays a short entry
point (at most 200 lines); the rest lives in docs/.
"""

import importlib.util
import re
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 200

# Each pattern with what it stands for; case-insensitive.
FORBIDDEN = {
    "session": r"\bsessions?\b",
    "issue number": r"\bissues?\s+#?\d+",
    "load average": r"\bload\s+average|\bload\s*[≈=]",
    # 7 to 40 hex digits with at least one digit and one letter a-f: a commit hash, not a
    # number (1000000) nor a word (defaced)
    "commit hash": r"\b(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b",
    "work round": r"\bwork\s+round\b",
}


def history_words(text: str) -> list[str]:
    """Every `kind: 'match'` of the forbidden vocabulary in `text`, with its line number."""
    found = []
    for lineno, line in enumerate(text.splitlines(), 1):
        for kind, pattern in FORBIDDEN.items():
            for m in re.finditer(pattern, line, flags=re.IGNORECASE):
                found.append(f"line {lineno}: {kind}: {m.group(0)!r}")
    return found


def doc_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def _generator(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "docs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("path", doc_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_docs_have_no_development_history(path):
    found = history_words(path.read_text(encoding="utf-8"))
    assert not found, f"{path.relative_to(ROOT)} (move history to CHANGELOG.md): {found}"


@pytest.mark.parametrize("name", ["_gen_cli", "_gen_config"])
def test_generated_pages_have_no_development_history(name):
    found = history_words(_generator(name).render())
    assert not found, f"docs/{name}.py renders: {found}"


def test_readme_is_short():
    n = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines, more than {README_MAX_LINES}"


def test_the_vocabulary_check_can_fail():
    """Each pattern catches its kind and lets the ordinary text of the docs through."""
    caught = ("in session 5", "Sessions 6 to 8", "issue 14", "issues 10 and 14", "issue #3",
              "load average 0.8", "load ≈ 10", "load = 3", "commit 2e349dd", "f79c899",
              "a work round for")
    for text in caught:
        assert history_words(text), text
    passed = ("10⁶ samples", "1000000 pairs", "the decade", "SHA-256 of the content",
              "a load of the file", "download", "2026-12-15", "dt = 0.05 s", "0xff")
    for text in passed:
        assert not history_words(text), text


def test_the_config_reference_documents_every_key():
    """Every schema key appears in the generated configuration reference with a meaning."""
    gen = _generator("_gen_config")
    text = gen.render()
    for _, what, packages, _ in gen.CONFIGS:
        schema = gen.find_schema(what, packages)
        for section, keys in schema.sections.items():
            for name in keys:
                row = next((line for line in text.splitlines()
                            if line.startswith(f"| `{section}.{name}` |")), None)
                assert row is not None, f"{what}: {section}.{name} missing"
                cells = re.split(r"(?<!\\)\|", row.strip())[1:-1]  # unescaped pipes
                assert len(cells) == 6 and cells[-1].strip(), \
                    f"{what}: {section}.{name} has no meaning: {row}"

"""Render the command-line reference (docs/cli.md's body) from `pwapv`'s argparse parser.

Each section is the `--help` text of `pwapv` or one of its commands, exactly as the command
prints it (at 100 columns), so the page cannot drift from the parser.

Run `python docs/_gen_cli.py` from the repository root to print the Markdown; the docs build
calls `render()` through `docs/_hooks.py`.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
WIDTH = "100"


def commands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """`{name: parser}` of the subcommands, in the order `pwapv --help` lists them."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def render() -> str:
    """Every command's `--help` as Markdown, one `##` heading per command."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from pwapv.cli import build_parser

    before = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH  # argparse wraps at the terminal's width
    try:
        parser = build_parser()
        parts = [("pwapv", parser)]
        for n, p in commands(parser).items():  # each command, then its own subcommands
            parts += [(f"pwapv {n}", p)] + [(f"pwapv {n} {m}", q)
                                            for m, q in commands(p).items()]
        lines: list[str] = []
        for title, p in parts:
            lines += [f"## `{title}`", "", "```text", p.format_help().rstrip(), "```", ""]
    finally:
        if before is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = before
    return "\n".join(lines)


if __name__ == "__main__":
    print(render())

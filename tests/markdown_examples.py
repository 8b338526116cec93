"""The examples of README.md and of the documentation's pages: how they are found and run.

Every fenced code block whose info string is exactly ``python``, in
``README.md`` and in the Markdown pages under ``docs/``, is an example and
runs. The blocks of one page run in order in one fresh interpreter and share
one namespace (a block may use the names of the blocks above it), with the
repository root as the working directory and first on ``sys.path``; a
failing block's traceback names the page and the line. A block with any
other info string is shown and not run: ``text`` for output, pseudo-code and
signatures, ``bash`` for shell commands, ``py`` for Python that is not meant
to run on its own (an abridged excerpt). Keep examples tiny (short horizons,
few particles, one outer step) so that a page runs in seconds on a CPU.
"""

from __future__ import annotations

import pathlib
import re
import textwrap
from typing import NamedTuple

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})(?P<info>.*)$")


class Block(NamedTuple):
    """A fenced code block: its page, the line of its first code line, its info string and code."""

    path: str
    line: int
    info: str
    code: str


def fenced_blocks(text: str, path: str) -> list[Block]:
    """The fenced code blocks of a Markdown text, nested fences kept inside the block that holds them."""
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        opening = _FENCE.match(lines[i])
        if not opening:
            i += 1
            continue
        indent, fence, info = opening["indent"], opening["fence"], opening["info"].strip()
        closing = re.compile(rf"^[ \t]*{re.escape(fence[0])}{{{len(fence)},}}[ \t]*$")
        end = i + 1
        while end < len(lines) and not closing.match(lines[end]):
            end += 1
        body = [line[len(indent):] if line.startswith(indent) else line for line in lines[i + 1 : end]]
        blocks.append(Block(path, i + 2, info, textwrap.dedent("\n".join(body))))
        i = end + 1
    return blocks


def _pages() -> list[pathlib.Path]:
    pages = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]
    return [page for page in pages if "_build" not in page.relative_to(ROOT).parts]


def _examples() -> dict[str, list[Block]]:
    """Each page with examples -> its ``python`` blocks, in order."""
    found = {}
    for page in _pages():
        name = str(page.relative_to(ROOT))
        blocks = [b for b in fenced_blocks(page.read_text(encoding="utf-8"), name) if b.info == "python"]
        if blocks:
            found[name] = blocks
    return found


EXAMPLES = _examples()

# Runs the blocks of one page in one namespace; each is compiled with its page as the file name and
# padded to its line there, so that a traceback points into the page.
RUNNER = """
import json, sys
namespace = {"__name__": "__main__"}
for path, line, code in json.load(sys.stdin):
    exec(compile("\\n" * (line - 1) + code, path, "exec"), namespace)
"""

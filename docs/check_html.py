"""Check a built site for Markdown that did not render: a table left as raw pipes.

    python docs/check_html.py docs/_build/html

Exits non-zero and names each page and line where a table's separator row (``|---|``)
appears in the text outside code blocks (a header with an unescaped ``|``, a table not
preceded by a blank line, ...). ``.ci/run`` runs it after the Sphinx build."""

from __future__ import annotations

import html
import re
import sys
from pathlib import Path

_CODE = re.compile(r"<(pre|code)\b.*?</\1>", re.S)
_TAG = re.compile(r"<[^>]+>")
_SEPARATOR = re.compile(r"\|\s*:?-{3,}:?\s*\|")


def unrendered_tables(page: str) -> list[str]:
    """The lines of ``page`` (HTML) whose text holds a Markdown table's separator row."""
    text = html.unescape(_TAG.sub(" ", _CODE.sub(" ", page)))
    return [line.strip() for line in text.splitlines() if _SEPARATOR.search(line)]


def main(root: str) -> int:
    found = []
    for path in sorted(Path(root).rglob("*.html")):
        for line in unrendered_tables(path.read_text(encoding="utf-8")):
            found.append(f"{path.relative_to(root)}: {line[:120]}")
    for item in found:
        print(item)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "docs/_build/html"))

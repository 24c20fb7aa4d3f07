"""Check a built site: every table rendered, and every page readable offline.

    python docs/check_html.py docs/_build/html

Exits non-zero and names each page and line where a table's separator row (``|---|``)
appears in the text outside code blocks (a header with an unescaped ``|``, a table not
preceded by a blank line, ...), each script or stylesheet a page loads from the network
(the math must render with no network: MathJax is served from the site), and each local
script or stylesheet that is missing. ``.ci/run`` runs it after the Sphinx build."""

from __future__ import annotations

import html
import re
import sys
from pathlib import Path

_CODE = re.compile(r"<(pre|code)\b.*?</\1>", re.S)
_TAG = re.compile(r"<[^>]+>")
_SEPARATOR = re.compile(r"\|\s*:?-{3,}:?\s*\|")
_ASSET = re.compile(r"<script\b[^>]*\bsrc=\"([^\"]+)\"|<link\b[^>]*\brel=\"stylesheet\"[^>]*"
                    r"\bhref=\"([^\"]+)\"")


def unrendered_tables(page: str) -> list[str]:
    """The lines of ``page`` (HTML) whose text holds a Markdown table's separator row."""
    text = html.unescape(_TAG.sub(" ", _CODE.sub(" ", page)))
    return [line.strip() for line in text.splitlines() if _SEPARATOR.search(line)]


def assets(page: str) -> list[str]:
    """The scripts and stylesheets ``page`` (HTML) loads."""
    return [a or b for a, b in _ASSET.findall(page)]


def missing_assets(page: str, path: Path) -> list[str]:
    """Each asset of ``page`` (at ``path``) from the network, or not on disk."""
    out = []
    for url in assets(page):
        if re.match(r"(https?:)?//", url):
            out.append(f"loaded from the network: {url}")
        elif not (path.parent / url.split("?")[0].split("#")[0]).is_file():
            out.append(f"missing: {url}")
    return out


def main(root: str) -> int:
    found = []
    for path in sorted(Path(root).rglob("*.html")):
        page = path.read_text(encoding="utf-8")
        for line in unrendered_tables(page) + missing_assets(page, path):
            found.append(f"{path.relative_to(root)}: {line[:120]}")
    for item in found:
        print(item)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "docs/_build/html"))

"""The product text: the README is a front page whose example runs and whose table is the
committed results file; the documentation's results tables are results files; no
development-log words anywhere in the product."""

import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
RESULTS = "\n".join(p.read_text() for p in sorted((ROOT / "experiments").glob("*/*.md")))


def tables(text):
    """Every Markdown table, as its list of row lines."""
    out, rows = [], []
    for line in text.splitlines() + [""]:
        if line.strip().startswith("|"):
            rows.append(line.strip())
        elif rows:
            out.append(rows)
            rows = []
    return out


def test_readme_is_a_front_page():
    assert len(README.encode()) <= 12_000
    for section in ("## Install", "## Commands", "## A grasp offset from your own readings",
                    "## Table I", "## Documentation", "## Citing", "## License"):
        assert section in README, section
    assert (ROOT / "LICENSE").exists() and (ROOT / "CHANGELOG.md").exists()


def test_readme_table_is_the_committed_results_file():
    """Table I's rows are those of experiments/results/peg_in_hole.md, to the character."""
    table1 = [t for t in tables(README) if any("APE" in row for row in t)]
    assert len(table1) == 1
    results = (ROOT / "experiments" / "results" / "peg_in_hole.md").read_text()
    for row in table1[0]:
        assert row in results, row


def test_docs_tables_of_numbers_are_results_files():
    """A table with measured numbers on a documentation page is a results file, included,
    or its rows are that file's rows (reference tables carry no decimals)."""
    for page in sorted((ROOT / "docs").rglob("*.md")):
        if "_build" in page.parts or "generated" in page.parts:
            continue
        for table in tables(page.read_text()):
            for row in table:
                if re.search(r"\d\.\d", row):
                    assert row in RESULTS, f"{page.relative_to(ROOT)}: {row}"


DEV_LOG = re.compile(r"\bissue #?\d+|\bthis stop\b|\bthe run before\b|\bI inspected\b|"
                     r"\bprevious run\b|\bearlier runs? (measured|there)", re.I)


def product_files():
    yield ROOT / "README.md"
    yield from (ROOT / "docs").rglob("*.md")
    yield ROOT / "experiments" / "README.md"
    for folder in ("torchgpe", "examples", "experiments", "benchmarks", "tests"):
        yield from (p for p in (ROOT / folder).rglob("*.py") if p.name != "test_docs.py")


def test_no_development_log_words_in_the_product():
    found = []
    for path in product_files():
        if "_build" in path.parts or "generated" in path.parts:
            continue
        for k, line in enumerate(path.read_text().splitlines(), 1):
            if DEV_LOG.search(line):
                found.append(f"{path.relative_to(ROOT)}:{k}: {line.strip()}")
    assert not found, "\n".join(found)


def test_readme_example_runs():
    """The front page's example, as written: it converges near the truth it simulated,
    within one standard deviation, and prints what the README says it prints (every number
    within 0.01 of the printed one: the last digit may round the other way elsewhere)."""
    quick = re.search(r"## A grasp offset from your own readings\n\n```python\n(.*?)```"
                      r"\n\nIt prints[^\n]*\n\n```text\n(.*?)```", README, re.S)
    code, printed = quick.group(1), quick.group(2)
    code += ("\nassert bool(((result.xi - truth).abs() <= result.covariance.diagonal()"
             ".sqrt()).all()), (result.xi, truth)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    number = r"-?\d+\.\d+"
    assert re.sub(number, "#", out.stdout) == re.sub(number, "#", printed), out.stdout
    got = [float(v) for v in re.findall(number, out.stdout)]
    want = [float(v) for v in re.findall(number, printed)]
    assert max(abs(a - b) for a, b in zip(got, want)) <= 0.01 + 1e-9, out.stdout



def _check_html():
    """``docs/check_html.py`` (a script, not a package module), loaded."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("check_html", ROOT / "docs" / "check_html.py")
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    return check


def test_the_html_check_finds_a_table_left_as_raw_pipes():
    """docs/check_html.py (run by .ci/run on the built site) flags a table's separator row
    in a page's text, and not one inside a code block or a rendered table."""
    check = _check_html()
    raw = "<p>| peg | max |dxi| |\n|---|---|\n| box | 0 |</p>"
    assert check.unrendered_tables(raw) == ["|---|---|"]
    rendered = "<table><tr><th>peg</th></tr><tr><td>box</td></tr></table>"
    code = "<pre>| a | b |\n|---|---|</pre><code>|---|</code>"
    assert check.unrendered_tables(rendered + code) == []


def test_the_html_check_finds_assets_from_the_network_or_missing(tmp_path):
    """docs/check_html.py flags a script or stylesheet from a CDN (the site must read
    offline, math included) and a local one that is not there."""
    check = _check_html()
    (tmp_path / "_static").mkdir()
    (tmp_path / "_static" / "mathjax.js").write_text("")
    page = ('<script src="_static/mathjax.js"></script><script src="_static/gone.js"></script>'
            '<script src="https://cdn.example/mathjax.js"></script>'
            '<link rel="stylesheet" href="//cdn.example/a.css" />')
    found = check.missing_assets(page, tmp_path / "index.html")
    assert found == ["missing: _static/gone.js",
                     "loaded from the network: https://cdn.example/mathjax.js",
                     "loaded from the network: //cdn.example/a.css"]


def test_the_documented_default_horizon_is_the_code_s():
    """The value docs/concepts/estimation.md gives DEFAULT_HORIZON (a py:data entry, which
    autodoc cannot give a float) is the constructors' default."""
    import inspect

    from torchgpe.estimation import DEFAULT_HORIZON, ContactModel

    page = (ROOT / "docs" / "concepts" / "estimation.md").read_text()
    value = re.search(r"py:data:: torchgpe\.estimation\.DEFAULT_HORIZON\n\s+:value: (\S+)",
                      page).group(1)
    assert float(value) == DEFAULT_HORIZON
    for fn in (ContactModel.__init__, ContactModel.from_meshes):
        assert inspect.signature(fn).parameters["horizon"].default == DEFAULT_HORIZON


def _docs_pages():
    skip = {"_build", "generated", "auto_examples", "_templates"}
    return [p for p in sorted((ROOT / "docs").rglob("*.md"))
            if not skip & set(p.relative_to(ROOT / "docs").parts)]


@pytest.mark.parametrize("page", [p for p in _docs_pages()
                                  if "```python" in p.read_text()],
                         ids=lambda p: str(p.relative_to(ROOT / "docs")))
def test_every_code_block_of_a_docs_page_runs(page):
    """A page's Python blocks, in order, as one script, run as written. (Every other code
    on the site is a literalinclude of a script the suite runs: examples, experiments'
    quick runs, the tests.)"""
    code = "\n".join(re.findall(r"```python\n(.*?)```", page.read_text(), re.S))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]


def test_docs_code_is_run_or_included_from_run_scripts():
    """Every Python block on the site is run by the test above, or included from a file
    (literalinclude) that exists; the README's by test_readme_example_runs."""
    pages = _docs_pages()
    assert sum("```python" in p.read_text() for p in pages) >= 2
    for p in pages:
        for target in re.findall(r"```\{literalinclude\} (\S+)", p.read_text()):
            assert (p.parent / target).resolve().is_file(), (p, target)


# ------------------------------------------------------------ numbers in the prose
_PROSE_NUMBER = re.compile(
    r"(?<![\w.\-/^])(\d+\.\d+(?:e-?\d+)?|\d+e-?\d+|\d+(?=\s?(?:ms|mm|deg|s|N|x|%|Hz)\b))"
    r"(?![\w.]*\.\d)(?!\.\d)")
_LITERAL = re.compile(r"(?<![\w.])-?(\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)")


def _prose(text):
    """``text`` (Markdown) without what is not prose: code, math, directives, tables,
    link targets, version numbers and the arXiv identifier."""
    text = re.sub(r"```.*?```", " ", text, flags=re.S)
    text = re.sub(r"\$\$.*?\$\$|\$[^$\n]+\$", " ", text, flags=re.S)
    text = re.sub(r"`[^`\n]+`", " ", text)
    text = re.sub(r"\]\([^)]*\)", "]", text)
    text = re.sub(r"<!--.*?-->", " ", text, flags=re.S)
    text = re.sub(r"\b\d+\.\d+\.\d+\b", " ", text)
    text = re.sub(r"arXiv \d+\.\d+", " ", text)
    return "\n".join(line for line in text.splitlines() if not line.strip().startswith("|"))


def _values(text):
    return {float(m) for m in _LITERAL.findall(text) if m not in ("", ".")}


def _given(token, pool):
    """A value of ``pool`` that prints as ``token`` at its precision."""
    x = float(token)
    if "e" in token:
        return any(abs(v - x) <= 0.05 * abs(x) for v in pool)
    decimals = len(token.split(".")[1]) if "." in token else 0
    half = 0.5 * 10 ** -decimals + 1e-12 * max(1.0, abs(x))
    return any(abs(v - x) <= half for v in pool)


def _number_sources():
    """``(given, csvs)``: the values the code's literals and the results' Markdown give
    (as printed), and each results CSV's (full precision) by its path."""
    code = []
    for folder in ("torchgpe", "examples", "experiments", "benchmarks", "tests", ".ci",
                   "docs"):
        code += [p for p in (ROOT / folder).rglob("*.py") if "_build" not in p.parts]
    code += [ROOT / "pyproject.toml", ROOT / "setup.py", ROOT / ".ci" / "run"]
    given = _values("\n".join(p.read_text() for p in code if p.is_file()))
    results = ROOT / "experiments" / "results"
    for p in results.glob("*.md"):
        given |= _values(p.read_text())
    return given, {p: _values(p.read_text()) for p in sorted(results.glob("*.csv"))}


def _pool(page, text, given, csvs):
    """What may give the numbers of ``page``: ``given``, and on a results page the CSVs
    of the files it names."""
    if page.parent.name == "results" and page.parent.parent.name == "docs":
        return given.union(*(v for p, v in csvs.items() if p.stem in text))
    return given


def test_numbers_in_the_prose_come_from_results_or_code():
    """A number in the README's and the documentation's prose (one with a decimal point or
    an exponent, or a count with a unit: ms, mm, deg, s, N, x, %, Hz) is one that a results
    file prints (``experiments/results/*.md``, at the number's precision; a results page
    also the CSVs of the files it names) or the code gives (a literal in the package, the
    scripts or the tests). A measured number that no file holds has gone stale, or was never
    reproducible."""
    given, csvs = _number_sources()
    pages = _docs_pages() + [ROOT / "README.md", ROOT / "experiments" / "README.md"]
    untied = []
    for page in pages:
        text = page.read_text()
        pool = _pool(page, text, given, csvs)
        for line in _prose(text).splitlines():
            for token in _PROSE_NUMBER.findall(line):
                if not _given(token, pool):
                    untied.append(f"{page.relative_to(ROOT)}: {token}: {line.strip()[:100]}")
    assert not untied, "\n".join(untied)


def test_the_prose_number_check_finds_a_number_no_file_gives():
    assert _PROSE_NUMBER.findall(_prose("took 3.96 mm and 12 ms; MuJoCo 4.2.0; `p = 2.5`; "
                                        "$x^2.5$ 1e-11 arXiv 2305.16778\n| 7.7 |")) == \
        ["3.96", "12", "1e-11"]
    assert _given("0.27", {0.266}) and not _given("0.27", {0.264, 0.3})
    assert _given("1e-11", {1e-11}) and not _given("1e-11", {1e-9})

"""The product text: the README is a front page whose example runs and whose table is the
committed results file; the documentation's results tables are results files; no
development-log words anywhere in the product."""

import pathlib
import re
import subprocess
import sys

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
    """The front page's example, as written: it converges near the truth it simulated."""
    code = re.search(r"## A grasp offset from your own readings\n\n```python\n(.*?)```",
                     README, re.S).group(1)
    code += ("\nassert bool(((result.xi - truth).abs() <= 3 * result.covariance.diagonal()"
             ".sqrt()).all()), (result.xi, truth)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "CONVERGED" in out.stdout


"""Shared writer of benchmark tables: one CSV and one Markdown file per run."""

from __future__ import annotations

import csv
import os


def write_results(out_dir: str, name: str, rows: list[dict], columns, preamble: str = ""):
    """Write ``rows`` to ``out_dir/name.csv`` (all keys) and ``name.md``.

    ``columns`` lists ``(header, key, format)`` for the Markdown table.
    """
    os.makedirs(out_dir, exist_ok=True)
    fields = list(dict.fromkeys(k for r in rows for k in r))  # every row's keys, in order
    with open(os.path.join(out_dir, name + ".csv"), "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    with open(os.path.join(out_dir, name + ".md"), "w") as fh:
        if preamble:
            fh.write(preamble + "\n\n")
        fh.write("| " + " | ".join(_escape(h) for h, _, _ in columns) + " |\n")
        fh.write("|" + "---|" * len(columns) + "\n")
        for r in rows:
            fh.write("| " + " | ".join(_cell(r.get(k, float("nan")), f) for _, k, f in columns)
                     + " |\n")


def _escape(text: str) -> str:
    """A cell's text with its pipes escaped (a bare ``|`` would end the cell)."""
    return text.replace("|", "\\|")


def _cell(value, fmt: str) -> str:
    """A table cell; NaN (not measured) or absent shows as a dash."""
    if value is None or (isinstance(value, float) and value != value):
        return "-"
    return _escape(format(value, fmt))


def coverage_curve(ax, d2, dof: int, *args, **kwargs):
    """Plot the empirical fraction of squared Mahalanobis distances ``d2`` against their
    chi-square(``dof``) cdf on ``ax``: the diagonal for a calibrated covariance. Further
    arguments go to ``ax.plot``."""
    import numpy as np
    from scipy.stats import chi2

    d2 = np.sort(np.asarray(d2))
    q = (np.arange(len(d2)) + 0.5) / len(d2)
    ax.plot(chi2.cdf(np.minimum(d2, 1e6), dof), q, *args, **kwargs)

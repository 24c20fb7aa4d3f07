"""Sphinx configuration of the torchgpe documentation (``sphinx-build -W docs docs/_build``)."""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))

from importlib.metadata import PackageNotFoundError, version as _version

project = "torchgpe"
author = "the torchgpe authors"
copyright = "2026, the torchgpe authors"
try:
    release = _version("torchgpe")
except PackageNotFoundError:  # a tree that was never installed
    release = "unknown"
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx_gallery.gen_gallery",
    "sphinx-mathjax-offline",  # MathJax served from the built site: math renders offline
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "auto_examples/*.ipynb", "auto_examples/*.py",
                    "auto_examples/*.zip", "auto_examples/*.json", "sg_execution_times.rst",
                    "figures.py"]
html_theme = "furo"
html_static_path = ["_static"]
html_css_files = ["tables.css"]  # wide results tables fit the page
html_title = f"torchgpe {release}"
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3

autosummary_generate = True
autosummary_ignore_module_all = False
templates_path = ["_templates"]
autosummary_imported_members = False
autodoc_default_options = {"members": True, "show-inheritance": True,
                           "member-order": "bysource"}
autodoc_typehints = "description"
autodoc_class_signature = "mixed"  # the constructor's signature and defaults on the class
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_use_ivar = True  # "Attributes:" as fields: no second entry beside autodoc's
autodoc_inherit_docstrings = False  # not torch.autograd.Function's docstrings

# the examples run at build time (each under 10 s; about half a minute in all), so that
# their pages show what they print and their figure; the suite runs them too
# (tests/test_scripts.py). A slower one would be left out of filename_pattern: its page
# then shows the source alone.
sphinx_gallery_conf = {
    "examples_dirs": "../examples",
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"\.py$",  # every example runs
    "plot_gallery": "True",
    "abort_on_example_error": True,
    "matplotlib_animations": False,
    "download_all_examples": False,
    "within_subsection_order": "FileNameSortKey",
    "write_computation_times": False,  # its page loads jQuery from a CDN
}

# ---------------------------------------------------------------- the public API, all of it
PUBLIC = ["torchgpe.geometry", "torchgpe.contact", "torchgpe.forces", "torchgpe.estimation",
          "torchgpe.applications", "torchgpe.backend", "torchgpe.datasets"]


def _public_names():
    """(documented name, object) for every name in the ``__all__`` of the public packages."""
    import importlib
    import types

    out = []
    for package in PUBLIC:
        module = importlib.import_module(package)
        for name in module.__all__:
            obj = getattr(module, name)
            if not isinstance(obj, types.ModuleType):
                out.append((f"{package}.{name}", obj))
    return out


def _write_top_level(app):
    """``api_top_level.rst``: each ``torchgpe.X`` and the page that documents it."""
    import torchgpe

    where = {id(obj): name for name, obj in _public_names()}
    rows, own = [], []
    for name in torchgpe.__all__:
        if name == "__version__":
            continue
        target = where.get(id(getattr(torchgpe, name)))
        if target is None:  # defined for the whole package (SolverStatus): documented here
            own.append(f"torchgpe.{name}")
            target = f"torchgpe.{name}"
        rows.append(f"   * - ``torchgpe.{name}``\n     - :py:obj:`{target}`")
    text = ("The top level\n=============\n\n``import torchgpe as tg`` gives these names; "
            "each is the object documented in its subpackage.\n\n.. list-table::\n"
            "   :header-rows: 1\n\n   * - name\n     - documented as\n" + "\n".join(rows) + "\n")
    if own:
        text += ("\nUsed by every solver:\n\n.. autosummary::\n   :toctree: generated\n\n"
                 + "".join(f"   {name}\n" for name in own))
    path = os.path.join(app.srcdir, "api_top_level.rst")
    if not os.path.exists(path) or open(path).read() != text:
        with open(path, "w") as f:
            f.write(text)


def _check_every_name_documented(app, env):
    """A warning (an error under ``-W``) for a public name with no entry in the reference."""
    from sphinx.util import logging

    objects = env.get_domain("py").objects
    import torchgpe

    names = [name for name, _ in _public_names()]
    names += [f"torchgpe.{n}" for n in torchgpe.__all__ if n != "__version__"
              and not any(obj is getattr(torchgpe, n) for _, obj in _public_names())]
    missing = [name for name in names if name not in objects]
    for name in missing:
        logging.getLogger(__name__).warning(f"public name {name} is not documented")


def _draw_figures(app):
    """The diagrams (``docs/figures.py``), drawn by the library at each build."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("figures", os.path.join(app.srcdir,
                                                                          "figures.py"))
    figures = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(figures)
    figures.main(os.path.join(app.srcdir, "_figures"))


def setup(app):
    # written before autosummary reads the sources (its own builder-inited handler)
    _write_top_level(app)
    _draw_figures(app)
    app.connect("env-updated", _check_every_name_documented)

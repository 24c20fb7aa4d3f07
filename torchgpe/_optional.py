"""Optional dependencies: each is imported where it is used, through :func:`require`, which
names the extra that installs it."""

from __future__ import annotations

import importlib

# module -> (pip distribution, torchgpe extra)
OPTIONAL = {
    "cvxpy": ("cvxpy", "cvxpy"),
    "cvxpylayers": ("cvxpylayers", "cvxpy"),
    "moreau": ("moreau", "cvxpy"),
    "coacd": ("coacd", "coacd"),
    "mujoco": ("mujoco", "mujoco"),
    "ray": ("ray", "ray"),
    "matplotlib": ("matplotlib", "plot"),
    "numba": ("numba", "bench"),
}


def require(module: str, purpose: str):
    """``import module``, or an ``ImportError`` that says what needs it (``purpose``) and
    which extra installs it: ``pip install "torchgpe[extra]"``."""
    top = module.split(".")[0]
    if top not in OPTIONAL:
        raise ValueError(f"module {module!r} is not an optional dependency of torchgpe")
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        dist, extra = OPTIONAL[top]
        raise ImportError(f"{purpose} needs {dist!r}, which is not installed: "
                          f"pip install \"torchgpe[{extra}]\" (or pip install {dist})") from exc

"""The ``torchgpe`` operator namespace, and the C library its CPU kernels call."""

from __future__ import annotations

import ctypes

import torch

from .. import _kernels

__all__ = ["LIB", "OPS", "define", "kernels_available", "c_doubles", "ptr"]

#: the namespace every op is defined in (``torch.ops.torchgpe``)
LIB = torch.library.Library("torchgpe", "DEF")
#: the qualified names of the ops defined so far, in order
OPS: list[str] = []
_DOUBLES: dict = {}


def define(schema: str) -> str:
    """Define an op of the namespace from its schema; returns its qualified name."""
    LIB.define(schema)
    name = "torchgpe::" + schema.split("(", 1)[0]
    OPS.append(name)
    return name


@torch.compiler.assume_constant_result
def kernels_available() -> bool:
    """Whether the ops' CPU kernels can run (the compiled library is loaded; under
    ``torch.compile`` a constant of the graph, read once when it is traced)."""
    return _kernels.available()


def c_doubles(values: tuple) -> ctypes.Array:
    """A C array of the doubles ``values`` (one per distinct tuple, kept alive)."""
    array = _DOUBLES.get(values)
    if array is None:
        array = _DOUBLES[values] = (ctypes.c_double * len(values))(*values)
    return array


def ptr(t: torch.Tensor | None):
    """A tensor's data pointer (None for None)."""
    return None if t is None else t.data_ptr()

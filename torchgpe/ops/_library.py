"""The ``torchgpe`` operator namespace, and the C library its CPU kernels call."""

from __future__ import annotations

import ctypes

import torch

from .. import _kernels

__all__ = ["LIB", "OPS", "define", "eager", "kernels_available", "c_doubles", "ptr",
           "register_twin", "twin"]

#: the namespace every op is defined in (``torch.ops.torchgpe``)
LIB = torch.library.Library("torchgpe", "DEF")
#: the qualified names of the ops defined so far, in order
OPS: list[str] = []
_DOUBLES: dict = {}
_TWINS: dict = {}


def define(schema: str) -> str:
    """Define an op of the namespace from its schema; returns its qualified name."""
    LIB.define(schema)
    name = "torchgpe::" + schema.split("(", 1)[0]
    OPS.append(name)
    return name


def register_twin(qualname: str, fn) -> None:
    """Register ``fn``, the PyTorch twin of the op ``qualname`` (same arguments, same
    outputs), as the op's implementation on every device but the CPU
    (``CompositeExplicitAutograd``), and as the CPU's where the compiled kernels are not
    available. The domain module that holds the twin registers it."""
    _TWINS[qualname] = fn
    LIB.impl(qualname.split("::")[1], fn, "CompositeExplicitAutograd")


def twin(qualname: str):
    """The registered PyTorch twin of ``qualname``, or None."""
    return _TWINS.get(qualname)


@torch.compiler.assume_constant_result
def kernels_available() -> bool:
    """Whether the ops' CPU kernels can run (the compiled library is loaded; under
    ``torch.compile`` a constant of the graph, read once when it is traced)."""
    return _kernels.available()


def eager(t: torch.Tensor) -> bool:
    """Whether a call on ``t`` may run its CPU kernel directly: a plain CPU tensor (no
    fake or functional tensor, no torch.func wrapper), outside graph capture and any
    dispatch mode. Everywhere else an op goes through the dispatcher, which
    ``torch.compile`` records as one node of its graph. (The dispatcher's own cost,
    about 20 us a call, is a third of one pair's growth distance; its choice here is the
    CPU kernel all the same.)"""
    return (type(t) is torch.Tensor or type(t) is torch.nn.Parameter) and t.is_cpu and \
        not torch.compiler.is_compiling() and torch._C._len_torch_dispatch_stack() == 0 \
        and not torch._C._functorch.is_functorch_wrapped_tensor(t)


def c_doubles(values: tuple) -> ctypes.Array:
    """A C array of the doubles ``values`` (one per distinct tuple, kept alive)."""
    array = _DOUBLES.get(values)
    if array is None:
        array = _DOUBLES[values] = (ctypes.c_double * len(values))(*values)
    return array


def check_workspace(failed: bool, kernel: str) -> None:
    """Raise ``MemoryError`` where the kernel (named as ``kernel``) could not allocate its
    workspace (``failed``: its return code says so)."""
    if failed:
        raise MemoryError(f"{kernel} could not allocate its workspace")


def ptr(t: torch.Tensor | None):
    """A tensor's data pointer (None for None)."""
    return None if t is None else t.data_ptr()

"""ctypes wrappers of the native force solver's compiled kernel (``_socp_kernel.c``).

The library is built at install time and loaded by :mod:`torchgpe._kernels`; where it is
not available the native backend runs its pure-PyTorch solver (``_pdip.py``).
"""

from __future__ import annotations

import ctypes

import torch

from .. import _kernels
from ._pdip import TOLERANCES

__all__ = ["kernel_available", "socp_sensitivity", "socp_solve"]

_TOLS = None  # the stopping rules as a C array, one source (_pdip.TOLERANCES)


def kernel_available() -> bool:
    """Whether the compiled CPU kernel is in use."""
    return _kernels.available()


def socp_solve(Q, c, tau, tau_rel: float = 0.0, initial=None, *, max_iter: int,
               warm_budget: int):
    """Central point of the barrier problem (see ``_socp_kernel.c``).

    Q (B, 3m, 3m), c (B, 3m), tau (B,) absolute barrier weights, initial (B, 3m) or None:
    float64 CPU tensors; ``tau_rel`` a barrier weight relative to each problem's scale,
    added to ``tau``. Returns g, z (B, 3m), the absolute barrier weights (B,), iterations
    (B,) int64 and status (B,) int64 (:class:`~torchgpe.SolverStatus`).
    """
    global _TOLS
    if _TOLS is None:
        _TOLS = (ctypes.c_double * len(TOLERANCES))(*TOLERANCES)
    B, n = c.shape
    Q, c, tau = Q.contiguous(), c.contiguous(), tau.contiguous()
    if initial is not None:
        initial = initial.contiguous()
    g, z, tau_out = torch.empty_like(c), torch.empty_like(c), torch.empty_like(tau)
    iters = torch.empty(B, dtype=torch.int64)
    status = torch.empty(B, dtype=torch.int64)
    _kernels.calls["socp_solve"] += 1
    rc = _kernels.library().tg_socp_solve(
        B, n // 3, Q.data_ptr(), c.data_ptr(), tau.data_ptr(), float(tau_rel),
        None if initial is None else initial.data_ptr(), int(max_iter), int(warm_budget), _TOLS,
        g.data_ptr(), z.data_ptr(), tau_out.data_ptr(), iters.data_ptr(), status.data_ptr())
    if rc != 0:
        raise MemoryError("the native force solver's C kernel could not allocate its workspace")
    return g, z, tau_out, iters, status


def socp_sensitivity(Q, g, z, tau, rhs):
    """``u`` of :func:`torchgpe.forces._native.sensitivity_solve`, computed by the kernel.

    Q (B, 3m, 3m), g, z, rhs (B, 3m), tau (B,): float64 CPU tensors. Returns u (B, 3m) and
    a (B,) bool mask of the problems whose system was singular (their u is NaN).
    """
    B, n = g.shape
    Q, g, z, tau, rhs = (t.detach().contiguous() for t in (Q, g, z, tau, rhs))
    u = torch.empty_like(rhs)
    _kernels.calls["socp_sensitivity"] += 1
    bad = _kernels.library().tg_socp_sensitivity(B, n // 3, Q.data_ptr(), g.data_ptr(),
                                                 z.data_ptr(), tau.data_ptr(), rhs.data_ptr(),
                                                 u.data_ptr())
    if bad < 0:
        raise MemoryError("the native force solver's C kernel could not allocate its workspace")
    return u, ~torch.isfinite(u).all(-1)

"""The contact-force SOCP's ops: ``torchgpe::socp_solve`` and
``torchgpe::socp_sensitivity`` (``forces/_socp_kernel.c``).

``socp_solve(Q (B, 3m, 3m), c (B, 3m), tau (B,), tau_rel, initial (B, 3m) or None,
max_iter, warm_budget, tolerances)`` finds one central point of the barrier problem
(``forces/_native.py``): ``tau`` are absolute barrier weights, ``tau_rel`` one relative to
each problem's scale, added to them, ``initial`` a warm start in the cone variables, and
``tolerances`` the stopping rules (``forces._pdip.TOLERANCES``). It returns ``(g, z,
tau_used, iterations, status)``: the primal and dual points (B, 3m), the barrier weights
used (B,), and int64 iteration counts and :class:`~torchgpe.SolverStatus` codes (B,).

``socp_sensitivity(Q, g, z, tau, rhs)`` solves ``H u = rhs`` with ``H = Q + tau hess
phi(g)`` at a central point, through the well-conditioned augmented system; ``u`` is NaN
where that system is singular. Both take float64 tensors.

On the CPU both run the C kernel; on any other device (and on a CPU without the compiled
kernels) their PyTorch twins, which ``forces/_native.py`` registers
(:func:`~torchgpe.ops._library.register_twin`): the dispatcher chooses.
"""

from __future__ import annotations

import torch

from .. import _kernels
from ._library import c_doubles, check_workspace, define, eager, ptr, twin

__all__ = ["socp_sensitivity", "socp_solve"]

SOCP_SOLVE = define("socp_solve(Tensor Q, Tensor c, Tensor tau, float tau_rel, Tensor? initial, "
                    "int max_iter, int warm_budget, float[] tolerances) -> "
                    "(Tensor, Tensor, Tensor, Tensor, Tensor)")
SOCP_SENSITIVITY = define("socp_sensitivity(Tensor Q, Tensor g, Tensor z, Tensor tau, "
                          "Tensor rhs) -> Tensor")


def _solve_outputs(c, tau):
    B = c.shape[0]
    return (torch.empty_like(c), torch.empty_like(c), torch.empty_like(tau),
            c.new_empty(B, dtype=torch.int64), c.new_empty(B, dtype=torch.int64))


def _socp_solve_cpu(Q, c, tau, tau_rel, initial, max_iter, warm_budget, tolerances):
    if not _kernels.available():  # no compiled kernels: the PyTorch twin
        return twin(SOCP_SOLVE)(Q, c, tau, tau_rel, initial, max_iter, warm_budget, tolerances)
    B, n = c.shape
    Q, c, tau = Q.contiguous(), c.contiguous(), tau.contiguous()
    initial = None if initial is None else initial.contiguous()
    g, z, tau_out, iters, status = outs = _solve_outputs(c, tau)
    _kernels.calls["socp_solve"] += 1
    rc = _kernels.library().tg_socp_solve(
        B, n // 3, Q.data_ptr(), c.data_ptr(), tau.data_ptr(), float(tau_rel), ptr(initial),
        int(max_iter), int(warm_budget), c_doubles(tuple(tolerances)), g.data_ptr(),
        z.data_ptr(), tau_out.data_ptr(), iters.data_ptr(), status.data_ptr())
    check_workspace(rc != 0, "the native force solver's C kernel")
    return outs


torch.library.impl(SOCP_SOLVE, "CPU", _socp_solve_cpu)


@torch.library.register_fake(SOCP_SOLVE)
def _socp_solve_fake(Q, c, tau, tau_rel, initial, max_iter, warm_budget, tolerances):
    return _solve_outputs(c, tau)


def _socp_sensitivity_cpu(Q, g, z, tau, rhs):
    if not _kernels.available():  # no compiled kernels: the PyTorch twin
        return twin(SOCP_SENSITIVITY)(Q, g, z, tau, rhs)
    B, n = g.shape
    Q, g, z, tau, rhs = (t.contiguous() for t in (Q, g, z, tau, rhs))
    u = torch.empty_like(rhs)
    _kernels.calls["socp_sensitivity"] += 1
    bad = _kernels.library().tg_socp_sensitivity(B, n // 3, Q.data_ptr(), g.data_ptr(),
                                                 z.data_ptr(), tau.data_ptr(), rhs.data_ptr(),
                                                 u.data_ptr())
    check_workspace(bad < 0, "the native force solver's C kernel")
    return u


torch.library.impl(SOCP_SENSITIVITY, "CPU", _socp_sensitivity_cpu)


@torch.library.register_fake(SOCP_SENSITIVITY)
def _socp_sensitivity_fake(Q, g, z, tau, rhs):
    return torch.empty_like(rhs)


def socp_solve(Q, c, tau, tau_rel, initial, *, max_iter: int, warm_budget: int, tolerances):
    """``torch.ops.torchgpe.socp_solve`` (module docstring)."""
    if eager(c):
        return _socp_solve_cpu(Q, c, tau, tau_rel, initial, max_iter, warm_budget, tolerances)
    return torch.ops.torchgpe.socp_solve.default(Q, c, tau, float(tau_rel), initial,
                                                 int(max_iter), int(warm_budget),
                                                 list(tolerances))


def socp_sensitivity(Q, g, z, tau, rhs):
    """``torch.ops.torchgpe.socp_sensitivity`` (module docstring)."""
    if eager(g):
        return _socp_sensitivity_cpu(Q, g, z, tau, rhs)
    return torch.ops.torchgpe.socp_sensitivity.default(Q, g, z, tau, rhs)

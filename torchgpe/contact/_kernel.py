"""ctypes wrapper of the compiled growth-distance kernel (``_gd_kernel.c``).

One call solves a flat batch (the contract of
:func:`torchgpe.contact._solver.solve_growth_distance`, which is the PyTorch reference
path) and also returns the support terms at the solution that the implicit derivatives
need (those of :func:`torchgpe.contact._solver.solution_terms`).
"""

from __future__ import annotations

import ctypes
import torch

from .. import _kernels
from ..ops import kernels_available
from ..geometry._support import SupportTerms
from . import _solver
from ._solver import SolveResult, kernel_params

__all__ = ["kernel_posed", "kernel_solve", "lane_width", "use_kernel"]

_PARAMS: dict = {}


def use_kernel(*tensors: torch.Tensor) -> bool:
    """Whether a solve on these tensors runs on the compiled kernel (CPU, float32/64)."""
    t = tensors[0]
    return t.is_cpu and (t.dtype == torch.float64 or t.dtype == torch.float32) and \
        kernels_available()


def _params(dtype, max_iterations: int, tol: float):
    key = (dtype, int(max_iterations), float(tol), _solver.KERNEL_LANES)
    if key not in _PARAMS:
        values = kernel_params(dtype, int(max_iterations), float(tol))
        _PARAMS[key] = (ctypes.c_double * len(values))(*map(float, values))
    return _PARAMS[key]


def lane_width(dtype: torch.dtype) -> int:
    """Pairs the compiled solver advances together in ``dtype`` under
    ``_solver.KERNEL_LANES`` on this CPU (0: one at a time, or no kernels)."""
    if not _kernels.available():
        return 0
    itemsize = torch.tensor([], dtype=dtype).element_size()
    return int(_kernels.library().tg_gd_lane_width(int(_solver.KERNEL_LANES), itemsize))


def _body(V, p):
    """Contiguous vertices and exponents with their per-element strides (0: shared)."""
    V = V.detach().contiguous()
    p = p.detach().contiguous()
    n = V.shape[-2]
    V_stride = 0 if V.ndim == 2 else n * 3
    p_stride = 0 if p.numel() == 1 else 1
    return V, n, V_stride, p, p_stride


def kernel_solve(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, *, max_iterations: int, tol: float,
                 terms: bool):
    """Solve eq. 7 for a flat batch on the kernel.

    Inputs as :func:`~torchgpe.contact._solver.solve_growth_distance`; ``x0 (B, 3)`` or
    None (the cold start of :func:`~torchgpe.contact._solver.cold_start`, computed in the
    kernel). Returns ``(SolveResult, arm_i, arm_j, extra)``; ``extra`` is None, or with ``terms=True`` the tuple
    ``(y, Ainv, xl_i, T_i, xl_j, T_j)`` of :func:`~torchgpe.contact._solver.solution_terms`
    (``Ainv`` in the (B x 6) layout), with ``SupportTerms`` whose per-vertex fields are
    batch-major (B x n) here.
    """
    dtype = dhat.dtype
    B = dhat.shape[0]
    dhat, R_i, R_j = (t.detach().contiguous() for t in (dhat, R_i, R_j))
    Vi, n_i, Vi_s, pi, pi_s = _body(V_i, p_i)
    Vj, n_j, Vj_s, pj, pj_s = _body(V_j, p_j)
    if x0 is not None:
        x0 = x0.detach().to(dtype).contiguous()
    new = dhat.new_empty
    x, arm_i, arm_j = new(B, 3), new(B, 3), new(B, 3)
    sig, res = new(B), new(B)
    iters = torch.empty(B, dtype=torch.int64)
    status = torch.empty(B, dtype=torch.int64)
    if terms:
        y, Ainv, xl_i, xl_j, s_i, s_j = (new(B, 3), new(B, 6), new(B, 3), new(B, 3),
                                         new(B, 3), new(B, 3))
        h_i, h_j, H_i, H_j = new(B), new(B), new(B, 3, 3), new(B, 3, 3)
        w_i, e_i, lu_i = new(B, n_i), new(B, n_i), new(B, n_i)
        w_j, e_j, lu_j = new(B, n_j), new(B, n_j), new(B, n_j)
        extra = [y, Ainv, xl_i, h_i, s_i, H_i, w_i, e_i, lu_i, xl_j, h_j, s_j, H_j, w_j, e_j,
                 lu_j]
        ptrs = [t.data_ptr() for t in extra]
    else:
        ptrs = [None] * 16
    fn = (_kernels.library().tg_gd_solve_f64 if dtype == torch.float64
          else _kernels.library().tg_gd_solve_f32)
    _kernels.calls["growth_distance"] += 1
    rc = fn(B, torch.get_num_threads(), _params(dtype, max_iterations, tol), dhat.data_ptr(),
            R_i.data_ptr(), Vi.data_ptr(), n_i, Vi_s, pi.data_ptr(), pi_s,
            R_j.data_ptr(), Vj.data_ptr(), n_j, Vj_s, pj.data_ptr(), pj_s,
            None if x0 is None else x0.data_ptr(), x.data_ptr(), sig.data_ptr(),
            iters.data_ptr(), res.data_ptr(), status.data_ptr(), arm_i.data_ptr(),
            arm_j.data_ptr(), *ptrs)
    if rc != 0:
        raise MemoryError("the growth-distance kernel could not allocate its workspace")
    sol = SolveResult(x, sig, iters, res, status)
    if not terms:
        return sol, arm_i, arm_j, None
    T_i = SupportTerms(h_i, s_i, H_i, w_i, e_i, lu_i)
    T_j = SupportTerms(h_j, s_j, H_j, w_j, e_j, lu_j)
    return sol, arm_i, arm_j, (y, Ainv, xl_i, T_i, xl_j, T_j)


def kernel_posed(X, dX, V_i, p_i, c_i, X_j, V_j, p_j, c_j, deg2: float, x0, *,
                 max_iterations: int, tol: float):
    """Object poses against one environment pose, every piece pair, on the kernel.

    ``X (Bo, 7)``, optional tangents ``dX (Bo, k, 7)``; pieces as centred vertices
    ``(m, n, 3)``, exponents ``(m,)`` and centres ``(m, 3)``; ``X_j (7,)``; ``x0 (B, 3)``
    world initial normals or None, ``B = Bo m_i m_j`` (environment piece fastest). Returns
    ``(sigma, x, point, witness_i, witness_j, iterations, residual, status)`` over ``B``
    and, with ``dX``, ``(d_sigma (B, k), d_x (B, k, 3), d_point (B, k, 3))`` (else None).
    """
    dtype = X.dtype
    Bo, m_i, n_i, m_j, n_j = X.shape[0], V_i.shape[0], V_i.shape[1], V_j.shape[0], V_j.shape[1]
    B = Bo * m_i * m_j
    k = 0 if dX is None else dX.shape[1]
    args = [t.detach().to(dtype).contiguous() for t in (X, V_i, p_i, c_i, X_j, V_j, p_j, c_j)]
    X, V_i, p_i, c_i, X_j, V_j, p_j, c_j = args
    if dX is not None:
        dX = dX.detach().contiguous()
    if x0 is not None:
        x0 = x0.detach().to(dtype).contiguous()
    new = X.new_empty
    sigma, res = new(B), new(B)
    x, point, wit_i, wit_j = new(B, 3), new(B, 3), new(B, 3), new(B, 3)
    iters = torch.empty(B, dtype=torch.int64)
    status = torch.empty(B, dtype=torch.int64)
    tangents = (new(B, k), new(B, k, 3), new(B, k, 3)) if k else None
    fn = (_kernels.library().tg_gd_posed_f64 if dtype == torch.float64
          else _kernels.library().tg_gd_posed_f32)
    _kernels.calls["growth_distance_posed"] += 1
    rc = fn(Bo, torch.get_num_threads(), _params(dtype, max_iterations, tol), X.data_ptr(), k,
            None if dX is None else dX.data_ptr(), m_i, n_i, V_i.data_ptr(), p_i.data_ptr(),
            c_i.data_ptr(), X_j.data_ptr(), m_j, n_j, V_j.data_ptr(), p_j.data_ptr(),
            c_j.data_ptr(), float(deg2), None if x0 is None else x0.data_ptr(),
            sigma.data_ptr(), x.data_ptr(), point.data_ptr(), wit_i.data_ptr(),
            wit_j.data_ptr(), iters.data_ptr(), res.data_ptr(), status.data_ptr(),
            *([t.data_ptr() for t in tangents] if k else [None] * 3))
    if rc != 0:
        raise MemoryError("the growth-distance kernel could not allocate its workspace")
    return (sigma, x, point, wit_i, wit_j, iters, res, status), tangents

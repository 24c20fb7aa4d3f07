"""ctypes wrapper of the compiled growth-distance kernel (``_gd_kernel.c``).

One call solves a flat batch (the contract of
:func:`torchgpe.contact._solver.solve_growth_distance`, which is the PyTorch reference
path) and also returns the support terms at the solution that the implicit derivatives
need (those of :func:`torchgpe.contact._solver.solution_terms`).
"""

from __future__ import annotations

import ctypes
from typing import NamedTuple

import torch

from .. import _kernels
from ..geometry._support import SupportTerms
from . import _solver
from ._solver import SolveResult, kernel_params

__all__ = ["PairsCheckError", "PairsSpec", "kernel_pairs", "kernel_pairs_vjp", "kernel_posed",
           "kernel_solve", "lane_width", "use_kernel"]

_PARAMS: dict = {}


def use_kernel(*tensors: torch.Tensor) -> bool:
    """Whether a solve on these tensors runs on the compiled kernel (CPU, float32/64)."""
    t = tensors[0]
    return t.is_cpu and (t.dtype == torch.float64 or t.dtype == torch.float32) and \
        _kernels.available()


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


class PairsSpec(NamedTuple):
    """What a pairs call needs besides its differentiable tensors (see :func:`kernel_pairs`)."""

    Bo: int  # pose pairs
    m_i: int  # pieces
    m_j: int
    X_stride: int  # 7: one pose_i per pair, 0: one shared
    Xj_stride: int
    o_i: torch.Tensor | None  # (m_i, 3) offsets subtracted from the raw vertices, or None
    c_i: torch.Tensor  # (m_i, 3) growth centres
    o_j: torch.Tensor | None
    c_j: torch.Tensor
    deg_rel: float  # relative centre distance below which a pair is DEGENERATE
    x0: torch.Tensor | None  # (B, 3) world initial normals
    out_shape: tuple  # the result's shape, B = prod(out_shape)
    max_iterations: int
    tol: float


def _pairs_inputs(spec: PairsSpec, X, Xj, V_i, p_i, V_j, p_j):
    """The leading arguments of tg_gd_pairs(_vjp), and the tensors they point into."""
    keep = [t if t.is_contiguous() else t.contiguous() for t in (X, Xj, V_i, p_i, V_j, p_j)]
    X, Xj, V_i, p_i, V_j, p_j = keep
    keep = list(keep)
    m_i, m_j = spec.m_i, spec.m_j
    consts = [None if t is None else t if t.is_contiguous() else t.contiguous()
              for t in (spec.o_i, spec.c_i, spec.o_j, spec.c_j)]
    keep += consts  # (alive until the call returns)
    ptr = [None if t is None else t.data_ptr() for t in consts]
    dtype = X.dtype
    args = [spec.Bo, torch.get_num_threads(), _params(dtype, spec.max_iterations, spec.tol),
            X.data_ptr(), spec.X_stride, Xj.data_ptr(), spec.Xj_stride,
            m_i, V_i.shape[-2], V_i.data_ptr(), ptr[0], p_i.data_ptr(), ptr[1],
            m_j, V_j.shape[-2], V_j.data_ptr(), ptr[2], p_j.data_ptr(), ptr[3], spec.deg_rel]
    return args, keep


#: tg_gd_pairs' check codes: 10 * argument + check
PAIRS_ARGUMENTS = {1: "pose_i", 2: "pose_j", 3: "geom_i", 4: "geom_j"}
PAIRS_CHECKS = {1: "contains non-finite values (NaN or inf)",
                2: "has a zero quaternion (entries 3:7 must be nonzero)",
                3: "has p <= 2 or a non-finite p (eq. 4 needs p > 2)",
                4: "has non-finite vertices", 5: "has a growth centre outside its hull"}


class PairsCheckError(ValueError):
    """A check of tg_gd_pairs failed (``code``: 10 * argument + check)."""

    def __init__(self, code: int):
        self.code = code
        super().__init__(f"{PAIRS_ARGUMENTS.get(code // 10, '?')} "
                         f"{PAIRS_CHECKS.get(code % 10, f'failed check {code}')}")


def _raise(rc: int):
    if rc == -1:
        raise MemoryError("the growth-distance kernel could not allocate its workspace")
    if rc != 0:
        raise PairsCheckError(rc)


def kernel_pairs(spec: PairsSpec, X, Xj, V_i, p_i, V_j, p_j, *, views: bool = True,
                 prepared=None, arms=None):
    """growth_distance on the kernel, checks included: ``X (Bo or 1, 7)``, ``Xj``, raw
    vertices ``V (m, n, 3)`` or ``(n, 3)`` and exponents ``(m,)`` or ``()``. Returns
    ``(sigma, x, point, witness_i, witness_j, iterations, residual, status)`` shaped
    ``spec.out_shape`` (+ (3,)); raises :class:`PairsCheckError` where a check fails.
    With ``views`` the outputs are views of three buffers (cheaper; not for outputs of an
    autograd Function, which must not be views if they are to be modified in place).
    ``prepared`` is a list that receives the call's leading arguments and the tensors
    they point into (:func:`_pairs_inputs`), for a later :func:`kernel_pairs_vjp`.
    ``arms``, a contiguous ``spec.out_shape + (6,)`` tensor or None, receives the world
    arms ``a_i, a_j`` at each solution (what the backward of sigma alone needs)."""
    args, keep = _pairs_inputs(spec, X, Xj, V_i, p_i, V_j, p_j)
    if prepared is not None:
        prepared[:] = (args, keep)
    shape, dtype = tuple(spec.out_shape), keep[0].dtype
    shape3 = shape + (3,)
    if views:  # three allocations, split by unbind (a third of the cost of eight)
        x, point, wit_i, wit_j = torch.empty((4,) + shape3, dtype=dtype).unbind(0)
        sigma, res = torch.empty((2,) + shape, dtype=dtype).unbind(0)
        iters, status = torch.empty((2,) + shape, dtype=torch.int64).unbind(0)
    else:  # separate tensors: outputs of an autograd Function may then be modified in place
        x, point, wit_i, wit_j = (torch.empty(shape3, dtype=dtype),
                                  torch.empty(shape3, dtype=dtype),
                                  torch.empty(shape3, dtype=dtype),
                                  torch.empty(shape3, dtype=dtype))
        sigma, res = torch.empty(shape, dtype=dtype), torch.empty(shape, dtype=dtype)
        iters = torch.empty(shape, dtype=torch.int64)
        status = torch.empty(shape, dtype=torch.int64)
    x0 = None if spec.x0 is None else spec.x0.data_ptr()
    lib = _kernels.library()
    fn = lib.tg_gd_pairs_f64 if dtype == torch.float64 else lib.tg_gd_pairs_f32
    _kernels.calls["growth_distance_pairs"] += 1
    _raise(fn(*args, x0, sigma.data_ptr(), x.data_ptr(), point.data_ptr(), wit_i.data_ptr(),
              wit_j.data_ptr(), iters.data_ptr(), res.data_ptr(), status.data_ptr(),
              None if arms is None else arms.data_ptr()))
    return sigma, x, point, wit_i, wit_j, iters, res, status


def kernel_pairs_vjp(spec: PairsSpec, X, Xj, V_i, p_i, V_j, p_j, sigma, x, status, cotangents,
                     needs, prepared=None, arms=None):
    """Reverse mode of :func:`kernel_pairs`: ``cotangents`` of (sigma, x, point,
    witness_i, witness_j), each a tensor or None; ``needs`` six flags for the gradients of
    (X, Xj, V_i, p_i, V_j, p_j). Returns those gradients (None where not needed), shaped
    like the inputs. ``prepared``: what the forward's :func:`kernel_pairs` put in its
    ``prepared`` list, for these same tensors (their arguments are then not rebuilt).
    ``arms``: the forward's arms, or None (the supports are then evaluated again)."""
    args, keep = prepared if prepared else _pairs_inputs(spec, X, Xj, V_i, p_i, V_j, p_j)
    grads = [torch.empty_like(t) if need else None for t, need in zip(keep, needs)]
    cots = [None if g is None else g if g.is_contiguous() else g.contiguous()
            for g in cotangents]
    lib = _kernels.library()
    fn = lib.tg_gd_pairs_vjp_f64 if keep[0].dtype == torch.float64 else lib.tg_gd_pairs_vjp_f32
    _kernels.calls["growth_distance_pairs_vjp"] += 1
    _raise(fn(*args, sigma.data_ptr(), x.data_ptr(), status.data_ptr(),
              None if arms is None else arms.data_ptr(),
              *(None if g is None else g.data_ptr() for g in cots),
              *(None if g is None else g.data_ptr() for g in grads)))
    return grads

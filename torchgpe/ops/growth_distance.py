"""The growth distance's ops: ``torchgpe::gd_pairs`` and its reverse mode
``torchgpe::gd_pairs_vjp`` (``contact/_gd_kernel.c``, ``tg_gd_pairs`` and
``tg_gd_pairs_vjp``).

A call solves eq. 7 for every pair of pieces of two bodies at ``B`` pose pairs, from the
poses and the raw vertices, with every check of the contract inside the kernel:

- ``pose_i (Bi, 7)``, ``pose_j (Bj, 7)``: ``Bi``, ``Bj`` either 1 (one pose shared by
  every pair) or ``Bo``, the number of pose pairs;
- a body is either one piece, raw vertices ``V (n, 3)`` (``raw`` true: the centre ``c
  (3,)`` is subtracted in the kernel) and ``p ()``, or ``m`` centred pieces ``V (m, n,
  3)`` (``raw`` false) with ``p (m,)`` and centres ``c (m, 3)``;
- ``x0 (B, 3)`` world initial normals, or None (the kernel's cold start);
- ``out_shape``: the result's shape, ``Bo`` times the piece dimensions of the compounds
  (``B = Bo m_i m_j`` elements, environment piece fastest);
- ``params``: the solver's constants (``contact._solver.kernel_params``).

It returns four buffers, which :func:`unpack` views as the result's fields:
``vectors (4, *out_shape, 3)`` holds ``normal``, ``point``, ``witness_i`` and
``witness_j``; ``scalars (2, *out_shape)`` ``sigma`` and ``residual``; ``counts (2,
*out_shape)`` the int64 ``iterations`` and :class:`~torchgpe.SolverStatus` codes; and
``arms (*out_shape, 6)`` the world arms ``a_i, a_j`` that the reverse mode reads. (Four
allocations instead of nine: for one pair, allocations are a large part of the call.)
A failed check raises :class:`PairsCheckError`.
"""

from __future__ import annotations

import torch

from .. import _kernels
from ._library import c_doubles, define, eager, ptr

__all__ = ["PairsCheckError", "gd_pairs", "gd_pairs_vjp", "unpack"]

#: tg_gd_pairs' check codes: 10 * argument + check
PAIRS_ARGUMENTS = {1: "pose_i", 2: "pose_j", 3: "geom_i", 4: "geom_j"}
PAIRS_CHECKS = {1: "contains non-finite values (NaN or inf)",
                2: "has a zero quaternion (entries 3:7 must be nonzero)",
                3: "has p <= 2 or a non-finite p (eq. 4 needs p > 2)",
                4: "has non-finite vertices", 5: "has a growth centre outside its hull"}


class PairsCheckError(ValueError):
    """A check of ``tg_gd_pairs`` failed (``code``: 10 * argument + check)."""

    def __init__(self, code: int):
        self.code = code
        super().__init__(f"{PAIRS_ARGUMENTS.get(code // 10, '?')} "
                         f"{PAIRS_CHECKS.get(code % 10, f'failed check {code}')}")


def _raise(rc: int):
    if rc == -1:
        raise MemoryError("the growth-distance kernel could not allocate its workspace")
    if rc != 0:
        raise PairsCheckError(rc)


_BODIES = ("Tensor pose_i, Tensor pose_j, Tensor V_i, bool raw_i, Tensor p_i, Tensor c_i, "
           "Tensor V_j, bool raw_j, Tensor p_j, Tensor c_j")
GD_PAIRS = define(f"gd_pairs({_BODIES}, Tensor? x0, SymInt[] out_shape, float deg_rel, "
                  "float[] params) -> (Tensor, Tensor, Tensor, Tensor)")
GD_PAIRS_VJP = define(f"gd_pairs_vjp({_BODIES}, float deg_rel, float[] params, "
                      "Tensor vectors, Tensor scalars, Tensor counts, Tensor arms, "
                      "Tensor? g_vectors, Tensor? g_scalars, bool[] needs) -> Tensor")


def unpack(vectors, scalars, counts) -> dict:
    """The result's fields, views of :data:`GD_PAIRS`' buffers: ``sigma``, ``normal``,
    ``point``, ``witness_i``, ``witness_j``, ``residual``, ``iterations``, ``status``
    (one view each where autograd records them, so that each can be modified in place)."""
    split = (lambda t: [t.select(0, k) for k in range(t.shape[0])]) if vectors.requires_grad \
        else torch.Tensor.unbind
    normal, point, witness_i, witness_j = split(vectors)
    sigma, residual = split(scalars)
    iterations, status = counts.unbind(0)
    return dict(sigma=sigma, normal=normal, point=point, witness_i=witness_i,
                witness_j=witness_j, residual=residual, iterations=iterations, status=status)


def _contiguous(t):
    return None if t is None else t if t.is_contiguous() else t.contiguous()


def _leading(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params, B):
    """The leading arguments of tg_gd_pairs(_vjp), and the tensors they point into."""
    keep = [_contiguous(t) for t in (pose_i, pose_j, V_i, p_i, V_j, p_j, c_i, c_j)]
    X, Xj, Vi, pi, Vj, pj, ci, cj = keep
    oi, oj = ci if o_i else None, cj if o_j else None
    m_i, m_j = ci.numel() // 3, cj.numel() // 3
    Bo = B // (m_i * m_j) if B else 0
    args = [Bo, torch.get_num_threads(), c_doubles(tuple(params)), X.data_ptr(),
            0 if X.shape[0] == 1 else 7, Xj.data_ptr(), 0 if Xj.shape[0] == 1 else 7,
            m_i, Vi.shape[-2], Vi.data_ptr(), ptr(oi), pi.data_ptr(), ci.data_ptr(),
            m_j, Vj.shape[-2], Vj.data_ptr(), ptr(oj), pj.data_ptr(), cj.data_ptr(),
            float(deg_rel)]
    return args, keep


def _pairs_outputs(like: torch.Tensor, out_shape):
    shape = tuple(out_shape)
    return (like.new_empty((4,) + shape + (3,)), like.new_empty((2,) + shape),
            like.new_empty((2,) + shape, dtype=torch.int64), like.new_empty(shape + (6,)))


def _rows(buffer: torch.Tensor | None, rows: int) -> list:
    """Pointers to the ``rows`` equal parts of a contiguous buffer (None for None)."""
    if buffer is None:
        return [None] * rows
    base, step = buffer.data_ptr(), buffer.numel() // rows * buffer.element_size()
    return [base + r * step for r in range(rows)]


def _gd_pairs_cpu(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, x0, out_shape,
                  deg_rel, params):
    vectors, scalars, counts, arms = outs = _pairs_outputs(pose_i, out_shape)
    args, _keep = _leading(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                           params, arms.numel() // 6)
    x0 = _contiguous(x0)
    x, point, wit_i, wit_j = _rows(vectors, 4)
    sigma, res = _rows(scalars, 2)
    iters, status = _rows(counts, 2)
    lib = _kernels.library()
    fn = lib.tg_gd_pairs_f64 if pose_i.dtype == torch.float64 else lib.tg_gd_pairs_f32
    _kernels.calls["growth_distance_pairs"] += 1
    _raise(fn(*args, ptr(x0), sigma, x, point, wit_i, wit_j, iters, res, status,
              arms.data_ptr()))
    return outs


torch.library.impl(GD_PAIRS, "CPU", _gd_pairs_cpu)


@torch.library.register_fake(GD_PAIRS)
def _gd_pairs_fake(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, x0, out_shape,
                   deg_rel, params):
    return _pairs_outputs(pose_i, out_shape)


def _vjp_output(inputs, needs):
    """One flat buffer for the gradients asked for (one allocation, split by
    :func:`gd_pairs_vjp`)."""
    return inputs[0].new_empty(sum(t.numel() for t, need in zip(inputs, needs) if need))


def _split_gradients(flat, inputs, needs) -> list:
    sizes = [t.numel() for t, need in zip(inputs, needs) if need]
    parts = iter(flat.split(sizes) if len(sizes) > 1 else (flat,))
    return [next(parts).view(t.shape) if need else None for t, need in zip(inputs, needs)]


def _gd_pairs_vjp_cpu(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                      params, vectors, scalars, counts, arms, g_vectors, g_scalars, needs):
    args, keep = _leading(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                          params, arms.numel() // 6)
    flat = _vjp_output(keep[:6], needs)
    at, size = flat.data_ptr(), flat.element_size()
    pointers = []
    for t, need in zip(keep[:6], needs):
        pointers.append(at if need else None)
        at += t.numel() * size if need else 0
    vectors, scalars, counts, arms, g_vectors, g_scalars = (
        _contiguous(t) for t in (vectors, scalars, counts, arms, g_vectors, g_scalars))
    g_x, g_point, g_wi, g_wj = _rows(g_vectors, 4)
    lib = _kernels.library()
    fn = lib.tg_gd_pairs_vjp_f64 if pose_i.dtype == torch.float64 else lib.tg_gd_pairs_vjp_f32
    _kernels.calls["growth_distance_pairs_vjp"] += 1
    _raise(fn(*args, _rows(scalars, 2)[0], vectors.data_ptr(), _rows(counts, 2)[1],
              arms.data_ptr(), _rows(g_scalars, 2)[0], g_x, g_point, g_wi, g_wj, *pointers))
    return flat


torch.library.impl(GD_PAIRS_VJP, "CPU", _gd_pairs_vjp_cpu)


@torch.library.register_fake(GD_PAIRS_VJP)
def _gd_pairs_vjp_fake(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                       params, vectors, scalars, counts, arms, g_vectors, g_scalars, needs):
    return _vjp_output((pose_i, pose_j, V_i, p_i, V_j, p_j), needs)


def gd_pairs(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, x0, out_shape,
             deg_rel: float, params):
    """``torch.ops.torchgpe.gd_pairs`` (module docstring): ``(vectors, scalars, counts,
    arms)``."""
    if eager(pose_i):
        return _gd_pairs_cpu(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, x0,
                             out_shape, deg_rel, params)
    return torch.ops.torchgpe.gd_pairs.default(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j,
                                               p_j, c_j, x0, out_shape, deg_rel, params)


def gd_pairs_vjp(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params,
                 outputs, g_vectors, g_scalars, needs):
    """``torch.ops.torchgpe.gd_pairs_vjp``: the gradients of (pose_i, pose_j, V_i, p_i,
    V_j, p_j) where ``needs`` (six flags) asks for them, else None, from the
    cotangents of :data:`GD_PAIRS`' ``vectors`` and ``scalars`` (None: zero; the
    residual's is not read), at the forward's four ``outputs``."""
    args = (pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params, *outputs,
            g_vectors, g_scalars, list(needs))
    flat = _gd_pairs_vjp_cpu(*args) if eager(pose_i) else \
        torch.ops.torchgpe.gd_pairs_vjp.default(*args)
    return _split_gradients(flat, (pose_i, pose_j, V_i, p_i, V_j, p_j), needs)

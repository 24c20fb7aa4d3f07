"""The growth distance's ops: ``torchgpe::gd_pairs`` and its reverse mode
``torchgpe::gd_pairs_vjp`` (``contact/_gd_kernel.c``, ``tg_gd_pairs`` and
``tg_gd_pairs_vjp``).

A call solves eq. 7 for every pair of pieces of two bodies at ``B`` pose pairs, from the
poses and the raw vertices, with every check of the contract inside the kernel:

- ``pose_i (Bi, 7)``, ``pose_j (Bj, 7)``: ``Bi``, ``Bj`` either 1 (one pose shared by
  every pair) or ``Bo``, the number of pose pairs;
- a body is either one piece, raw vertices ``V (n, 3)`` with the centre ``o (3,)``
  subtracted in the kernel and ``p ()``, or ``m`` centred pieces ``V (m, n, 3)`` with
  ``o`` None and ``p (m,)``; ``c (m, 3)`` (or ``(3,)``) are the growth centres;
- ``x0 (B, 3)`` world initial normals, or None (the kernel's cold start);
- ``out_shape``: the result's shape, ``Bo`` times the piece dimensions of the compounds
  (``B = Bo m_i m_j`` elements, environment piece fastest);
- ``params``: the solver's constants (``contact._solver.kernel_params``).

It returns ``(sigma, normal, point, witness_i, witness_j, iterations, residual, status,
arms)`` shaped ``out_shape`` (``+ (3,)``; ``arms`` ``+ (6,)``: the world arms ``a_i, a_j``
that the reverse mode reads). A failed check raises :class:`PairsCheckError`.
"""

from __future__ import annotations

import torch

from .. import _kernels
from ._library import c_doubles, define, ptr

__all__ = ["PairsCheckError", "gd_pairs", "gd_pairs_vjp"]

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


_BODIES = ("Tensor pose_i, Tensor pose_j, Tensor V_i, Tensor? o_i, Tensor p_i, Tensor c_i, "
           "Tensor V_j, Tensor? o_j, Tensor p_j, Tensor c_j")
GD_PAIRS = define(f"gd_pairs({_BODIES}, Tensor? x0, SymInt[] out_shape, float deg_rel, "
                  "float[] params) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, "
                  "Tensor, Tensor, Tensor)")
GD_PAIRS_VJP = define(f"gd_pairs_vjp({_BODIES}, float deg_rel, float[] params, "
                      "Tensor sigma, Tensor normal, Tensor status, Tensor arms, "
                      "Tensor? g_sigma, Tensor? g_normal, Tensor? g_point, "
                      "Tensor? g_witness_i, Tensor? g_witness_j, bool[] needs) -> "
                      "(Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)")


def _contiguous(t):
    return None if t is None else t if t.is_contiguous() else t.contiguous()


def _leading(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params, B):
    """The leading arguments of tg_gd_pairs(_vjp), and the tensors they point into."""
    keep = [_contiguous(t) for t in (pose_i, pose_j, V_i, p_i, V_j, p_j, o_i, c_i, o_j, c_j)]
    X, Xj, Vi, pi, Vj, pj, oi, ci, oj, cj = keep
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
    new = like.new_empty
    return (new(shape), new(shape + (3,)), new(shape + (3,)), new(shape + (3,)),
            new(shape + (3,)), new(shape, dtype=torch.int64), new(shape),
            new(shape, dtype=torch.int64), new(shape + (6,)))


@torch.library.impl(GD_PAIRS, "CPU")
def _gd_pairs_cpu(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, x0, out_shape,
                  deg_rel, params):
    outs = _pairs_outputs(pose_i, out_shape)
    sigma, x, point, wit_i, wit_j, iters, res, status, arms = outs
    args, _keep = _leading(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                           params, sigma.numel())
    x0 = _contiguous(x0)
    lib = _kernels.library()
    fn = lib.tg_gd_pairs_f64 if pose_i.dtype == torch.float64 else lib.tg_gd_pairs_f32
    _kernels.calls["growth_distance_pairs"] += 1
    _raise(fn(*args, ptr(x0), sigma.data_ptr(), x.data_ptr(), point.data_ptr(),
              wit_i.data_ptr(), wit_j.data_ptr(), iters.data_ptr(), res.data_ptr(),
              status.data_ptr(), arms.data_ptr()))
    return outs


@torch.library.register_fake(GD_PAIRS)
def _gd_pairs_fake(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, x0, out_shape,
                   deg_rel, params):
    return _pairs_outputs(pose_i, out_shape)


def _vjp_outputs(inputs, needs):
    return tuple(t.new_empty(t.shape) if need else t.new_empty(0)
                 for t, need in zip(inputs, needs))


@torch.library.impl(GD_PAIRS_VJP, "CPU")
def _gd_pairs_vjp_cpu(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                      params, sigma, normal, status, arms, g_sigma, g_normal, g_point,
                      g_witness_i, g_witness_j, needs):
    args, keep = _leading(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                          params, sigma.numel())
    grads = _vjp_outputs(keep[:6], needs)
    cots = [_contiguous(g) for g in (g_sigma, g_normal, g_point, g_witness_i, g_witness_j)]
    sigma, normal, status, arms = (_contiguous(t) for t in (sigma, normal, status, arms))
    lib = _kernels.library()
    fn = lib.tg_gd_pairs_vjp_f64 if pose_i.dtype == torch.float64 else lib.tg_gd_pairs_vjp_f32
    _kernels.calls["growth_distance_pairs_vjp"] += 1
    _raise(fn(*args, sigma.data_ptr(), normal.data_ptr(), status.data_ptr(), arms.data_ptr(),
              *(ptr(g) for g in cots),
              *(g.data_ptr() if need else None for g, need in zip(grads, needs))))
    return grads


@torch.library.register_fake(GD_PAIRS_VJP)
def _gd_pairs_vjp_fake(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                       params, sigma, normal, status, arms, g_sigma, g_normal, g_point,
                       g_witness_i, g_witness_j, needs):
    return _vjp_outputs((pose_i, pose_j, V_i, p_i, V_j, p_j), needs)


def gd_pairs(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, x0, out_shape,
             deg_rel: float, params):
    """``torch.ops.torchgpe.gd_pairs`` (module docstring)."""
    return torch.ops.torchgpe.gd_pairs.default(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j,
                                               p_j, c_j, x0, out_shape, deg_rel, params)


def gd_pairs_vjp(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params,
                 sigma, normal, status, arms, cotangents, needs):
    """``torch.ops.torchgpe.gd_pairs_vjp``: the gradients of (pose_i, pose_j, V_i, p_i,
    V_j, p_j) where ``needs`` (six flags) asks for them, else empty tensors, from the
    ``cotangents`` of (sigma, normal, point, witness_i, witness_j), each a tensor or None."""
    return torch.ops.torchgpe.gd_pairs_vjp.default(
        pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params, sigma,
        normal, status, arms, *cotangents, list(needs))

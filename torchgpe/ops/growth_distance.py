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

import ctypes

import torch

from .. import _kernels
from .._kernels import STRUCTS
from ._library import c_doubles, check_workspace, define, eager, ptr

__all__ = ["FIELDS", "PairsCheckError", "field", "gd_pairs", "gd_pairs_vjp", "gd_posed",
           "gd_solve", "lane_width", "unpack"]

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
    check_workspace(rc == -1, "the growth-distance kernel")
    if rc != 0:
        raise PairsCheckError(rc)


_BODIES = ("Tensor pose_i, Tensor pose_j, Tensor V_i, bool raw_i, Tensor p_i, Tensor c_i, "
           "Tensor V_j, bool raw_j, Tensor p_j, Tensor c_j")
GD_PAIRS = define(f"gd_pairs({_BODIES}, Tensor? x0, SymInt[] out_shape, float deg_rel, "
                  "float[] params) -> (Tensor, Tensor, Tensor, Tensor)")
GD_PAIRS_VJP = define(f"gd_pairs_vjp({_BODIES}, float deg_rel, float[] params, "
                      "Tensor vectors, Tensor scalars, Tensor counts, Tensor arms, "
                      "Tensor? g_vectors, Tensor? g_scalars, bool[] needs) -> Tensor")


#: each field of a pairs result: (buffer, row) in :data:`GD_PAIRS`' outputs
FIELDS = {"normal": (0, 0), "point": (0, 1), "witness_i": (0, 2), "witness_j": (0, 3),
          "sigma": (1, 0), "residual": (1, 1), "iterations": (2, 0), "status": (2, 1)}


def unpack(vectors, scalars, counts) -> dict:
    """The result's fields, views of :data:`GD_PAIRS`' buffers: ``sigma``, ``normal``,
    ``point``, ``witness_i``, ``witness_j``, ``residual``, ``iterations``, ``status``
    (one view each, so that each can be modified in place where autograd records them;
    :func:`field` makes one alone)."""
    buffers = (vectors, scalars, counts)
    return {name: buffers[b].select(0, row) for name, (b, row) in FIELDS.items()}


def field(buffers, name: str) -> torch.Tensor:
    """The field ``name`` of a pairs result, the view of its buffer (``buffers``: the op's
    first three outputs)."""
    b, row = FIELDS[name]
    return buffers[b].select(0, row)


def _contiguous(t):
    return None if t is None else t if t.is_contiguous() else t.contiguous()


def _leading(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params, B):
    """The leading arguments of tg_gd_pairs(_vjp): the thread count, the solver constants,
    the poses and the two bodies (``tg_gd_poses_t``, ``tg_gd_body_t``) and ``deg_rel``;
    and the tensors they point into."""
    keep = [_contiguous(t) for t in (pose_i, pose_j, V_i, p_i, V_j, p_j, c_i, c_j)]
    X, Xj, Vi, pi, Vj, pj, ci, cj = keep
    m_i, m_j = ci.numel() // 3, cj.numel() // 3
    poses = STRUCTS["tg_gd_poses_t"](
        count=B // (m_i * m_j) if B else 0, X=X.data_ptr(), X_stride=0 if X.shape[0] == 1 else 7,
        Xj=Xj.data_ptr(), Xj_stride=0 if Xj.shape[0] == 1 else 7)
    body = STRUCTS["tg_gd_body_t"]
    body_i = body(m=m_i, n=Vi.shape[-2], V=Vi.data_ptr(), origin=ptr(ci) if o_i else None,
                  p=pi.data_ptr(), c=ci.data_ptr())
    body_j = body(m=m_j, n=Vj.shape[-2], V=Vj.data_ptr(), origin=ptr(cj) if o_j else None,
                  p=pj.data_ptr(), c=cj.data_ptr())
    args = [torch.get_num_threads(), c_doubles(tuple(params)), ctypes.byref(poses),
            ctypes.byref(body_i), ctypes.byref(body_j), float(deg_rel)]
    return args, keep + [poses, body_i, body_j]


def _solution(vectors, scalars, counts, arms):
    """``tg_gd_solution_t`` over :data:`GD_PAIRS`' four buffers (contiguous)."""
    x, point, wit_i, wit_j = _rows(vectors, 4)
    sigma, res = _rows(scalars, 2)
    iters, status = _rows(counts, 2)
    return STRUCTS["tg_gd_solution_t"](sigma=sigma, x=x, point=point, wit_i=wit_i,
                                       wit_j=wit_j, res=res, arms=ptr(arms), iters=iters,
                                       status=status)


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
                  deg_rel, params, prepared=None):
    outs = _pairs_outputs(pose_i, out_shape)
    leading = _leading(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params,
                       outs[3].numel() // 6)
    if prepared is not None:
        prepared.append(leading)
    x0 = _contiguous(x0)
    lib = _kernels.library()
    fn = lib.tg_gd_pairs_f64 if pose_i.dtype == torch.float64 else lib.tg_gd_pairs_f32
    _kernels.calls["growth_distance_pairs"] += 1
    _raise(fn(*leading[0], ptr(x0), ctypes.byref(_solution(*outs))))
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


def _run_vjp(args, keep, vectors, scalars, counts, arms, g_vectors, g_scalars, grads):
    """tg_gd_pairs_vjp into ``grads`` (six tensors or None, contiguous) from the kernel's
    leading ``args`` (:func:`_leading`). It reads the solution's ``sigma``, ``normal``,
    ``status`` and ``arms`` (``tg_gd_solution_t``'s other fields NULL) and the cotangents
    of ``sigma``, ``normal``, ``point`` and the witnesses."""
    # (every contiguous copy held until the call returns)
    vectors, scalars, counts, arms, g_vectors, g_scalars = (
        _contiguous(t) for t in (vectors, scalars, counts, arms, g_vectors, g_scalars))
    solution = STRUCTS["tg_gd_solution_t"](sigma=scalars.data_ptr(), x=vectors.data_ptr(),
                                           arms=arms.data_ptr(),
                                           status=_rows(counts, 2)[1])
    g_x, g_point, g_wi, g_wj = _rows(g_vectors, 4)
    g_sigma = ptr(g_scalars)
    cotangents = STRUCTS["tg_gd_cotangents_t"](sigma=g_sigma, x=g_x, point=g_point,
                                               wit_i=g_wi, wit_j=g_wj)
    gX, gXj, gV_i, gp_i, gV_j, gp_j = (None if g is None else g.data_ptr() for g in grads)
    gradients = STRUCTS["tg_gd_gradients_t"](X=gX, Xj=gXj, V_i=gV_i, p_i=gp_i, V_j=gV_j,
                                             p_j=gp_j)
    lib = _kernels.library()
    fn = lib.tg_gd_pairs_vjp_f64 if keep[0].dtype == torch.float64 else \
        lib.tg_gd_pairs_vjp_f32
    _kernels.calls["growth_distance_pairs_vjp"] += 1
    _raise(fn(*args, ctypes.byref(solution), ctypes.byref(cotangents),
              ctypes.byref(gradients)))


def _gd_pairs_vjp_cpu(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                      params, vectors, scalars, counts, arms, g_vectors, g_scalars, needs):
    args, keep = _leading(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                          params, arms.numel() // 6)
    flat = _vjp_output(keep[:6], needs)
    grads = _split_gradients(flat, keep[:6], needs)
    _run_vjp(args, keep, vectors, scalars, counts, arms, g_vectors, g_scalars, grads)
    return flat


torch.library.impl(GD_PAIRS_VJP, "CPU", _gd_pairs_vjp_cpu)


@torch.library.register_fake(GD_PAIRS_VJP)
def _gd_pairs_vjp_fake(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel,
                       params, vectors, scalars, counts, arms, g_vectors, g_scalars, needs):
    return _vjp_output((pose_i, pose_j, V_i, p_i, V_j, p_j), needs)


def gd_pairs(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, x0, out_shape,
             deg_rel: float, params, prepared: list | None = None):
    """``torch.ops.torchgpe.gd_pairs`` (module docstring): ``(vectors, scalars, counts,
    arms)``. Where the call runs its CPU kernel directly, a list ``prepared`` receives the
    kernel's arguments, which :func:`gd_pairs_vjp` of the same call then reuses (its
    inputs unchanged: the derivative rule holds them)."""
    if eager(pose_i):
        return _gd_pairs_cpu(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, x0,
                             out_shape, deg_rel, params, prepared)
    return torch.ops.torchgpe.gd_pairs.default(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j,
                                               p_j, c_j, x0, out_shape, deg_rel, params)


def gd_pairs_vjp(pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params,
                 outputs, g_vectors, g_scalars, needs, prepared: list | None = None):
    """``torch.ops.torchgpe.gd_pairs_vjp``: the gradients of (pose_i, pose_j, V_i, p_i,
    V_j, p_j) where ``needs`` (six flags) asks for them, else None, from the
    cotangents of :data:`GD_PAIRS`' ``vectors`` and ``scalars`` (None: zero; the
    residual's is not read), at the forward's four ``outputs`` (``vectors`` and
    ``scalars`` may be any buffers holding at least ``normal`` and ``sigma``, ``counts``
    the status). ``prepared``: what :func:`gd_pairs` left there, or None."""
    if not eager(pose_i):
        flat = torch.ops.torchgpe.gd_pairs_vjp.default(
            pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params, *outputs,
            g_vectors, g_scalars, list(needs))
        return _split_gradients(flat, (pose_i, pose_j, V_i, p_i, V_j, p_j), needs)
    args, keep = prepared[0] if prepared else _leading(
        pose_i, pose_j, V_i, o_i, p_i, c_i, V_j, o_j, p_j, c_j, deg_rel, params,
        outputs[3].numel() // 6)
    # (each shaped as its input: the contiguous copies keep the shapes)
    grads = [torch.empty_like(t) if need else None for t, need in zip(keep[:6], needs)]
    _run_vjp(args, keep, *outputs, g_vectors, g_scalars, grads)
    return grads


# ---- the general path's flat solve (tg_gd_solve) and the posed batches with tangents
# (tg_gd_posed): values only, their derivatives are the domain's (GrowthDistance)
GD_SOLVE = define("gd_solve(Tensor dhat, Tensor R_i, Tensor V_i, Tensor p_i, Tensor R_j, "
                  "Tensor V_j, Tensor p_j, Tensor? x0, float[] params, bool terms) -> "
                  "(Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor[])")
GD_POSED = define("gd_posed(Tensor X, Tensor? dX, Tensor V_i, Tensor p_i, Tensor c_i, "
                  "Tensor X_j, Tensor V_j, Tensor p_j, Tensor c_j, float deg2, Tensor? x0, "
                  "float[] params) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, "
                  "Tensor, Tensor, Tensor[])")


def _solve_outputs(dhat, V_i, V_j, terms: bool):
    B, new = dhat.shape[0], dhat.new_empty
    outs = (new(B, 3), new(B), new(B, dtype=torch.int64), new(B), new(B, dtype=torch.int64),
            new(B, 3), new(B, 3))
    if not terms:
        return outs + ([],)
    n_i, n_j = V_i.shape[-2], V_j.shape[-2]
    # y, Ainv (6 entries of the symmetric inverse), then per body: xl, h, s, H, w, e, lu
    extra = [new(B, 3), new(B, 6)]
    for n in (n_i, n_j):
        extra += [new(B, 3), new(B), new(B, 3), new(B, 3, 3), new(B, n), new(B, n), new(B, n)]
    return outs + (extra,)


_TERMS = ("y", "Ainv", "xl_i", "h_i", "s_i", "H_i", "w_i", "e_i", "lu_i", "xl_j", "h_j", "s_j",
          "H_j", "w_j", "e_j", "lu_j")


def _gd_solve_cpu(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, params, terms):
    outs = _solve_outputs(dhat, V_i, V_j, terms)
    x, sig, iters, res, status, arm_i, arm_j, extra = outs
    dhat, R_i, R_j, V_i, p_i, V_j, p_j, x0 = (_contiguous(t) for t in (dhat, R_i, R_j, V_i,
                                                                        p_i, V_j, p_j, x0))

    def body(R, V, p):
        return STRUCTS["tg_gd_flat_body_t"](
            n=V.shape[-2], V_stride=0 if V.ndim == 2 else V.shape[-2] * 3,
            p_stride=0 if p.numel() == 1 else 1, R=R.data_ptr(), V=V.data_ptr(),
            p=p.data_ptr())

    body_i, body_j = body(R_i, V_i, p_i), body(R_j, V_j, p_j)
    solution = STRUCTS["tg_gd_flat_solution_t"](
        x=x.data_ptr(), sig=sig.data_ptr(), res=res.data_ptr(), arm_i=arm_i.data_ptr(),
        arm_j=arm_j.data_ptr(), iters=iters.data_ptr(), status=status.data_ptr())
    support = STRUCTS["tg_gd_terms_t"](**{k: t.data_ptr() for k, t in zip(_TERMS, extra)})
    lib = _kernels.library()
    fn = lib.tg_gd_solve_f64 if dhat.dtype == torch.float64 else lib.tg_gd_solve_f32
    _kernels.calls["growth_distance"] += 1
    _raise(fn(dhat.shape[0], torch.get_num_threads(), c_doubles(tuple(params)),
              dhat.data_ptr(), ctypes.byref(body_i), ctypes.byref(body_j), ptr(x0),
              ctypes.byref(solution), ctypes.byref(support)))
    return outs


torch.library.impl(GD_SOLVE, "CPU", _gd_solve_cpu)


@torch.library.register_fake(GD_SOLVE)
def _gd_solve_fake(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, params, terms):
    return _solve_outputs(dhat, V_i, V_j, terms)


def gd_solve(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, params, terms: bool):
    """``torch.ops.torchgpe.gd_solve``: eq. 7 for a flat batch of ``B`` pairs (the contract
    of ``contact._solver.solve_growth_distance``): ``dhat (B, 3)``, rotations ``(B, 3,
    3)``, centred vertices ``(n, 3)`` shared or ``(B, n, 3)``, exponents ``(1,)`` or
    ``(B,)``, ``x0 (B, 3)`` or None (the cold start). Returns ``(x, sig, iterations,
    residual, status, arm_i, arm_j, terms)``, ``terms`` empty, or with ``terms=True`` the
    support terms at the solution (``y, Ainv`` then ``xl, h, s, H, w, e, lu`` of each
    body, per-vertex fields batch-major)."""
    args = (dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, params, bool(terms))
    return _gd_solve_cpu(*args) if eager(dhat) else torch.ops.torchgpe.gd_solve.default(*args)


def _posed_outputs(X, dX, V_i, c_j):
    B = X.shape[0] * V_i.shape[0] * c_j.shape[0]
    new = X.new_empty
    outs = (new(B), new(B, 3), new(B, 3), new(B, 3), new(B, 3), new(B, dtype=torch.int64),
            new(B), new(B, dtype=torch.int64))
    k = 0 if dX is None else dX.shape[1]
    return outs + ([new(B, k), new(B, k, 3), new(B, k, 3)] if k else [],)


def _gd_posed_cpu(X, dX, V_i, p_i, c_i, X_j, V_j, p_j, c_j, deg2, x0, params):
    outs = _posed_outputs(X, dX, V_i, c_j)
    X, dX, V_i, p_i, c_i, X_j, V_j, p_j, c_j, x0 = (
        _contiguous(t) for t in (X, dX, V_i, p_i, c_i, X_j, V_j, p_j, c_j, x0))
    poses = STRUCTS["tg_gd_poses_t"](count=X.shape[0], X=X.data_ptr(), X_stride=7,
                                     Xj=X_j.data_ptr(), Xj_stride=0)
    body = STRUCTS["tg_gd_body_t"]
    body_i = body(m=V_i.shape[0], n=V_i.shape[1], V=V_i.data_ptr(), origin=None,
                  p=p_i.data_ptr(), c=c_i.data_ptr())
    body_j = body(m=V_j.shape[0], n=V_j.shape[1], V=V_j.data_ptr(), origin=None,
                  p=p_j.data_ptr(), c=c_j.data_ptr())
    sigma, normal, point, wit_i, wit_j, iters, res, status, d = outs
    solution = STRUCTS["tg_gd_solution_t"](
        sigma=sigma.data_ptr(), x=normal.data_ptr(), point=point.data_ptr(),
        wit_i=wit_i.data_ptr(), wit_j=wit_j.data_ptr(), res=res.data_ptr(), arms=None,
        iters=iters.data_ptr(), status=status.data_ptr())
    d_sigma, d_x, d_point = (t.data_ptr() for t in d) if d else (None, None, None)
    tangents = STRUCTS["tg_gd_tangents_t"](k=0 if dX is None else dX.shape[1], dX=ptr(dX),
                                           d_sigma=d_sigma, d_x=d_x, d_point=d_point)
    lib = _kernels.library()
    fn = lib.tg_gd_posed_f64 if X.dtype == torch.float64 else lib.tg_gd_posed_f32
    _kernels.calls["growth_distance_posed"] += 1
    _raise(fn(torch.get_num_threads(), c_doubles(tuple(params)), ctypes.byref(poses),
              ctypes.byref(body_i), ctypes.byref(body_j), float(deg2), ptr(x0),
              ctypes.byref(tangents), ctypes.byref(solution)))
    return outs


torch.library.impl(GD_POSED, "CPU", _gd_posed_cpu)


@torch.library.register_fake(GD_POSED)
def _gd_posed_fake(X, dX, V_i, p_i, c_i, X_j, V_j, p_j, c_j, deg2, x0, params):
    return _posed_outputs(X, dX, V_i, c_j)


def gd_posed(X, dX, V_i, p_i, c_i, X_j, V_j, p_j, c_j, deg2: float, x0, params):
    """``torch.ops.torchgpe.gd_posed``: object poses ``X (Bo, 7)`` against one
    environment pose ``X_j (7,)``, every piece pair (``B = Bo m_i m_j``, environment piece
    fastest), with tangents along ``dX (Bo, k, 7)`` or None; pieces as centred vertices
    ``(m, n, 3)``, exponents ``(m,)`` and centres ``(m, 3)``; ``deg2`` the squared centre
    distance below which a pair is degenerate; ``x0 (B, 3)`` world initial normals or
    None. Returns ``(sigma, normal, point, witness_i, witness_j, iterations, residual,
    status, tangents)`` over ``B``, ``tangents`` empty or ``[d_sigma (B, k), d_normal (B,
    k, 3), d_point (B, k, 3)]``."""
    args = (X, dX, V_i, p_i, c_i, X_j, V_j, p_j, c_j, float(deg2), x0, params)
    return _gd_posed_cpu(*args) if eager(X) else torch.ops.torchgpe.gd_posed.default(*args)


def lane_width(dtype: torch.dtype, mode: int) -> int:
    """Pairs the compiled solver advances together in ``dtype`` under the lanes ``mode``
    (0 off, 1 16-byte vectors, 2 the widest this CPU has); 0 without the kernels."""
    if not _kernels.available():
        return 0
    itemsize = torch.tensor([], dtype=dtype).element_size()
    return int(_kernels.library().tg_gd_lane_width(int(mode), itemsize))

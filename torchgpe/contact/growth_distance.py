"""Growth distance between posed support-function bodies (paper Sec. III-C/D).

``growth_distance`` validates, broadcasts and flattens; ``GrowthDistance`` (an
``autograd.Function``) runs the batched Newton solve and differentiates it implicitly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from .._status import SolverStatus
from .._validation import (all_true, check_float_tensor, check_int, check_same_dtype_device,
                           tolerance)
from ..geometry._support import support_jvp_params, support_vjp_params
from ..geometry.pose import quaternion_to_matrix, quaternion_to_matrix_tangent
from ..geometry.support_geometry import SupportCompound, SupportGeometry
from ..ops import kernels_available
from ..ops.growth_distance import (FIELDS, PairsCheckError, field, gd_pairs, gd_pairs_vjp,
                                   gd_posed, gd_solve, unpack)
from . import _solver
from ._solver import (_sym33, _sym_mv, cold_start, kernel_params, newton_direction,
                      posed_support_terms, solution_terms, solve_growth_distance)

__all__ = ["GrowthDistance", "GrowthDistanceResult", "growth_distance"]


def use_kernel(t: torch.Tensor) -> bool:
    """Whether a solve on ``t`` runs on the compiled kernel (CPU, float32/64)."""
    return t.is_cpu and (t.dtype == torch.float64 or t.dtype == torch.float32) and \
        kernels_available()


def kernel_solve(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, *, max_iterations: int, tol: float,
                 terms: bool):
    """:func:`~torchgpe.contact._solver.solve_growth_distance` for a flat batch on the
    kernel (``torchgpe::gd_solve``; ``x0`` None: the cold start, in the kernel). Returns
    ``(SolveResult, arm_i, arm_j, extra)``; ``extra`` None, or with ``terms=True`` the
    tuple ``(y, Ainv, xl_i, T_i, xl_j, T_j)`` of
    :func:`~torchgpe.contact._solver.solution_terms` (``Ainv`` in the (B x 6) layout),
    with ``SupportTerms`` whose per-vertex fields are batch-major (B x n) here."""
    from ..geometry._support import SupportTerms

    if x0 is not None:
        x0 = x0.to(dhat.dtype)
    x, sig, iters, res, status, arm_i, arm_j, extra = gd_solve(
        dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, _params(dhat.dtype, max_iterations, tol), terms)
    sol = _solver.SolveResult(x, sig, iters, res, status)
    if not terms:
        return sol, arm_i, arm_j, None
    y, Ainv, xl_i, *T_i = extra[:9]
    xl_j, *T_j = extra[9:]
    return sol, arm_i, arm_j, (y, Ainv, xl_i, SupportTerms(*T_i), xl_j, SupportTerms(*T_j))


def _mv(M, v):
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _dot(a, b):
    return (a * b).sum(-1)


def _outer(a, b):
    return a.unsqueeze(-1) * b.unsqueeze(-2)


# Numbers of differentiable outputs, solver statistics and saved tensors returned by
# GrowthDistance.forward. The saved ones are returned as outputs because new-style Functions pass state
# from forward to setup_context only through outputs.
_N_DIFF = 4  # x, sig, arm_i, arm_j
_N_STATS = 3
_N_SAVED = 16


class GrowthDistance(torch.autograd.Function):
    """Growth-distance root of eq. 7 with implicit derivatives (eq. 9). Low-level.

    Prefer :func:`growth_distance`. Inputs are flat batches (B = batch size)::

        dhat (B x 3)       unit (c_i - c_j)/|c_i - c_j|, c = growth centres in the world
        R_i, R_j (B x 3 x 3) rotations
        V_i, V_j           centred vertices, (n x 3) shared or (B x n x 3)
        p_i, p_j           exponents, (1,) shared or (B,)
        x0 (B x 3)         unit initial normals (not differentiated), or None: the
                           cold start (the sharp hulls' normal)
        max_iterations, tol

    Outputs ``x (B x 3)`` (unit normal from i to j), ``sig (B,)`` (= ``sigma / |c_i - c_j|``),
    the arms ``R_i s_i(R_i^T x)`` and ``R_j s_j(-R_j^T x)`` (B x 3: witness points minus
    centres), then non-differentiable ``iterations, residual, status`` (int64
    :class:`~torchgpe.SolverStatus`) and saved intermediates. On CPU the solve and the
    terms at the solution come from the compiled kernel (``_gd_kernel.c``), elsewhere from
    the PyTorch path (``_solver.py``); the derivative rules below are shared.
    Gradients of non-converged elements are zero (they are flagged, never silently used).
    """

    @staticmethod
    def forward(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, max_iterations, tol):
        if use_kernel(dhat):
            sol, arm_i, arm_j, (y, Ainv, xl_i, T_i, xl_j, T_j) = kernel_solve(
                dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, max_iterations=max_iterations,
                tol=tol, terms=True)
            saved = (y, Ainv, xl_i, T_i.h, T_i.s, T_i.H, T_i.w, T_i.e, T_i.lu,
                     xl_j, T_j.h, T_j.s, T_j.H, T_j.w, T_j.e, T_j.lu)
        else:
            if x0 is None:
                x0 = cold_start(dhat, R_i, V_i, R_j, V_j)
            sol = solve_growth_distance(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0,
                                        max_iterations=max_iterations, tol=tol)
            with torch.no_grad():
                T_i, xl_i, arm_i, T_j, xl_j, arm_j, Ainv = solution_terms(
                    R_i, V_i, p_i, R_j, V_j, p_j, sol.x, sol.sig)
                y = arm_i - arm_j
            # per-vertex terms are (n x B); outputs must be batch-first (for the vmap rule)
            saved = (y, Ainv, xl_i, T_i.h, T_i.s, T_i.H, T_i.w.T, T_i.e.T, T_i.lu.T,
                     xl_j, T_j.h, T_j.s, T_j.H, T_j.w.T, T_j.e.T, T_j.lu.T)
        return (sol.x, sol.sig, arm_i, arm_j,
                sol.iterations, sol.residual, sol.status) + saved

    @staticmethod
    def setup_context(ctx, inputs, output):
        dhat, R_i, V_i, p_i, R_j, V_j, p_j, _, _, _ = inputs
        x, sig = output[:2]
        conv = output[_N_DIFF + 2] == int(SolverStatus.CONVERGED)
        saved = output[_N_DIFF + _N_STATS:]
        ctx.mark_non_differentiable(*output[_N_DIFF:])
        ctx.save_for_backward(R_i, V_i, p_i, R_j, V_j, p_j, x, sig, conv, *saved)
        ctx.save_for_forward(R_i, V_i, p_i, R_j, V_j, p_j, x, sig, conv, *saved)

    @staticmethod
    def _unpack(tensors):
        from ..geometry._support import SupportTerms

        (R_i, V_i, p_i, R_j, V_j, p_j, x, sig, conv, y, Ainv,
         xl_i, hi, si, Hi, wi, ei, lui, xl_j, hj, sj, Hj, wj, ej, luj) = tensors
        return (R_i, V_i, p_i, R_j, V_j, p_j, x, sig, conv, y, Ainv,
                xl_i, SupportTerms(hi, si, Hi, wi.T, ei.T, lui.T),
                xl_j, SupportTerms(hj, sj, Hj, wj.T, ej.T, luj.T))

    # Implicit backward (eq. 9). With G(z, theta) = [sig*y(x; theta) + dhat; |x|^2 - 1] = 0
    # at z* = (x*, sig*): dz*/dtheta = -J^{-1} dG/dtheta, so for an output cotangent g,
    #     theta_bar = -(dG/dtheta)^T u,   J^T u = g.
    # J^T = [[A, 2x], [y^T, 0]] with A x = 0 gives, through A_hat = A + lam x x^T,
    #     u1 = A_hat^{-1} g_x + c x,   c = (g_sig - y . A_hat^{-1} g_x) / (x . y)
    # (u2 is not needed: the |x|^2 - 1 row does not depend on theta). The arms
    # a_i = R_i s_i(R_i^T x), a_j = R_j s_j(-R_j^T x) (witness points minus centres) depend on
    # x, whose cotangent gains R_i H_i R_i^T g_ai - R_j H_j R_j^T g_aj, and directly on theta;
    # y = a_i - a_j, so both reach R, V, p through the same analytic vjp of the arms.
    @staticmethod
    def backward(ctx, g_x, g_sig, g_ai, g_aj, *unused):
        (R_i, V_i, p_i, R_j, V_j, p_j, x, sig, conv, y, Ainv,
         xl_i, T_i, xl_j, T_j) = GrowthDistance._unpack(ctx.saved_tensors)
        zeros = torch.zeros_like(x)
        g_x = zeros if g_x is None else g_x
        g_sig = torch.zeros_like(sig) if g_sig is None else g_sig
        g_ai = zeros if g_ai is None else g_ai
        g_aj = zeros if g_aj is None else g_aj
        la_i = (g_ai.unsqueeze(-2) @ R_i).squeeze(-2)  # R_i^T g_ai
        la_j = (g_aj.unsqueeze(-2) @ R_j).squeeze(-2)
        g_x = g_x + _mv(R_i, _mv(T_i.H, la_i)) - _mv(R_j, _mv(T_j.H, la_j))
        b = _sym_mv(Ainv.T, g_x.T).T
        c = (g_sig - _dot(y, b)) / _dot(x, y)
        u1 = b + c.unsqueeze(-1) * x
        conv1 = conv.unsqueeze(-1)
        cot = torch.where(conv1, -u1, zeros)  # cotangent of G1
        need = ctx.needs_input_grad
        # total cotangents on the two arms at fixed x
        cy_i = torch.where(conv1, sig.unsqueeze(-1) * cot + g_ai, zeros)
        cy_j = torch.where(conv1, -sig.unsqueeze(-1) * cot + g_aj, zeros)
        g_i = (cy_i.unsqueeze(-2) @ R_i).squeeze(-2)  # R_i^T cy_i
        g_j = (cy_j.unsqueeze(-2) @ R_j).squeeze(-2)
        gR_i = _outer(cy_i, T_i.s) + _outer(x, _mv(T_i.H, g_i)) if need[1] else None
        gR_j = _outer(cy_j, T_j.s) - _outer(x, _mv(T_j.H, g_j)) if need[4] else None
        gV_i, gp_i = support_vjp_params(V_i, p_i, xl_i, T_i, g_i, need[2], need[3])
        gV_j, gp_j = support_vjp_params(V_j, p_j, xl_j, T_j, g_j, need[5], need[6])
        return (cot if need[0] else None, gR_i, gV_i, gp_i, gR_j, gV_j, gp_j,
                None, None, None)

    # Forward mode: dz* = -J^{-1} (dG/dtheta . dtheta), the same closed-form solve as a
    # Newton step (``newton_direction``), with the analytic jvp of the arms; then
    # d a_i = (d a_i at fixed x) + R_i H_i R_i^T dx and d a_j = ... - R_j H_j R_j^T dx.
    @staticmethod
    def jvp(ctx, d_dhat, dR_i, dV_i, dp_i, dR_j, dV_j, dp_j, *unused):
        (R_i, V_i, p_i, R_j, V_j, p_j, x, sig, conv, y, Ainv,
         xl_i, T_i, xl_j, T_j) = GrowthDistance._unpack(ctx.saved_tensors)
        d_arm = []
        for sign, R, V, p, xl, T, dR, dV, dp in (
                (1.0, R_i, V_i, p_i, xl_i, T_i, dR_i, dV_i, dp_i),
                (-1.0, R_j, V_j, p_j, xl_j, T_j, dR_j, dV_j, dp_j)):
            da = torch.zeros_like(x)
            ds_local = support_jvp_params(V, p, xl, T, dV, dp)
            if dR is not None:
                dxl = sign * (x.unsqueeze(-2) @ dR).squeeze(-2)  # d(sign R^T x)
                term = _mv(T.H, dxl)
                ds_local = term if ds_local is None else ds_local + term
                da = da + _mv(dR, T.s)
            if ds_local is not None:
                da = da + _mv(R, ds_local)
            d_arm.append(da)
        r = sig.unsqueeze(-1) * (d_arm[0] - d_arm[1])
        if d_dhat is not None:
            r = r + d_dhat
        dx, dsig = newton_direction(Ainv.T, x.T, y.T, r.T)
        dx = dx.T.contiguous()
        zero = ~conv
        dx = torch.where(zero.unsqueeze(-1), torch.zeros_like(dx), dx)
        dsig = torch.where(zero, torch.zeros_like(dsig), dsig)
        d_ai = d_arm[0] + _mv(R_i, _mv(T_i.H, (dx.unsqueeze(-2) @ R_i).squeeze(-2)))
        d_aj = d_arm[1] - _mv(R_j, _mv(T_j.H, (dx.unsqueeze(-2) @ R_j).squeeze(-2)))
        d_ai = torch.where(zero.unsqueeze(-1), torch.zeros_like(d_ai), d_ai)
        d_aj = torch.where(zero.unsqueeze(-1), torch.zeros_like(d_aj), d_aj)
        return (dx, dsig, d_ai, d_aj) + (None,) * (_N_STATS + _N_SAVED)

    @staticmethod
    def vmap(info, in_dims, *args):
        # Fold the vmapped dimension into the flat batch: every per-element input becomes
        # (S*B, ...); shared vertices/exponents are expanded. Outputs come back as (S, B, ...).
        S = info.batch_size
        dhat, d_dim = args[0], in_dims[0]
        B = dhat.shape[1] if d_dim is not None else dhat.shape[0]
        if d_dim is not None:
            dhat = dhat.movedim(d_dim, 0)
        per_elem_rank = {0: 2, 1: 3, 2: 3, 3: 1, 4: 3, 5: 3, 6: 1, 7: 2}
        folded = []
        for k, (a, d) in enumerate(zip(args[:8], in_dims[:8])):
            if a is None:  # no initial normals
                folded.append(None)
                continue
            a = a.movedim(d, 0) if d is not None else a.unsqueeze(0).expand((S,) + a.shape)
            rank = per_elem_rank[k]
            if a.ndim - 1 < rank:  # shared vertices (n,3) -> (S, B, n, 3)
                a = a.unsqueeze(1).expand((S, B) + a.shape[1:])
            elif a.shape[1] == 1 and B != 1:  # shared p (1,) -> (S, B)
                a = a.expand((S, B) + a.shape[2:])
            folded.append(a.reshape((S * B,) + a.shape[2:]))
        outs = GrowthDistance.apply(*folded, *args[8:])
        outs = tuple(o.reshape((S, B) + o.shape[1:]) for o in outs)
        return outs, (0,) * len(outs)


@dataclass
class GrowthDistanceResult:
    """Contact features between two bodies, shaped ``batch (+ pieces_i) (+ pieces_j)``.

    Attributes:
        sigma: (...) growth factor; ``< 1`` means penetration, ``> 1`` separation.
        normal: (... x 3) unit normal from body i towards body j: body i's support point in
            ``+normal`` (and body j's in ``-normal``) is the contact.
        point: (... x 3) where the bodies, scaled by ``sigma`` about their centres, meet.
        witness_i, witness_j: (... x 3) support points of the unscaled bodies.
        status: (...) int64 :class:`~torchgpe.SolverStatus` per element. ``DEGENERATE``
            marks coincident centres, where ``sigma = 0`` is exact but the normal is
            undefined.
        iterations: (...) int64 Newton iterations.
        residual: (...) final ``||F||`` of eq. 7 scaled by the centre distance.

    Every field of an element that did not converge carries zero gradient (reverse and
    forward mode); its values stay finite.
    """

    sigma: torch.Tensor
    normal: torch.Tensor
    point: torch.Tensor
    witness_i: torch.Tensor
    witness_j: torch.Tensor
    status: torch.Tensor
    iterations: torch.Tensor
    residual: torch.Tensor

    @classmethod
    def _of_buffers(cls, buffers) -> "GrowthDistanceResult":
        """A result over the pairs op's buffers, each field the view of its buffer, made
        where it is first read (one pair's call is short enough for eight views to
        count)."""
        result = object.__new__(cls)
        result.__dict__["_buffers"] = buffers
        return result

    def __getattr__(self, name):  # only for the fields not read yet of _of_buffers
        buffers = self.__dict__.get("_buffers")
        if buffers is None or name not in FIELDS:
            raise AttributeError(f"'{type(self).__name__}' object has no attribute '{name}'")
        if torch.is_grad_enabled() or not buffers[0].requires_grad:
            value = field(buffers, name)
        else:  # read under no_grad: the view a result made at once would have been
            with torch.enable_grad():
                value = field(buffers, name)
        self.__dict__[name] = value
        return value

    @property
    def converged(self) -> torch.Tensor:
        """(...) bool, ``status == int(SolverStatus.CONVERGED)``."""
        return self.status == int(SolverStatus.CONVERGED)

    @property
    def gap(self) -> torch.Tensor:
        """``sigma - 1``: negative when the bodies penetrate."""
        return torch.neg(1.0 - self.sigma)  # (1 - x stays on forward AD's fast path)


def _differentiable(tensors) -> bool:
    """Whether any derivative (reverse, forward or functorch) may be taken of the result."""
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return True
    if torch.autograd.forward_ad._current_level >= 0:
        return True
    try:
        return torch._C._functorch.peek_interpreter_stack() is not None
    except AttributeError:  # pragma: no cover - older torch: stay on the safe side
        return True


def _pieces(name: str, geom):
    """(m x n x 3) centred vertices, (m,) p, (m x 3) centres, and whether it is a compound.

    Checked at every call (learnable geometry changes between calls): ``p > 2``, finite
    vertices, and the growth centre inside the hull along 26 directions.
    """
    if isinstance(geom, SupportGeometry):
        geom.check_p()
        out = (geom.centered_vertices.unsqueeze(0), geom.p.reshape(1),
               geom.center.unsqueeze(0), False)
    elif isinstance(geom, SupportCompound):
        geom.check_p()
        V, p, c = geom.stacked()
        out = (V, p, c, True)
    else:
        raise ValueError(f"{name} must be a SupportGeometry or SupportCompound, got "
                         f"{type(geom).__name__}")
    _check_vertices(name, out[0])
    return out


_DIRECTIONS: dict = {}


def _check_vertices(name: str, V: torch.Tensor) -> None:
    """``ValueError`` for non-finite vertices, or a growth centre that is not inside a
    piece's hull: along one of the 26 directions of a cube's faces, edges and corners no
    vertex lies beyond it (a cheap necessary test: a collapsed, zeroed or shifted body)."""
    Vd = V.detach()
    if not all_true(torch.isfinite(Vd).all()):
        raise ValueError(f"{name} has non-finite vertices (a learning step that diverged?)")
    key = (Vd.dtype, Vd.device)
    if key not in _DIRECTIONS:
        d = torch.tensor([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                          if (a, b, c) != (0, 0, 0)], dtype=Vd.dtype, device=Vd.device)
        _DIRECTIONS[key] = d.T.contiguous()
    reach = (Vd @ _DIRECTIONS[key]).amax(-2)  # (m, 26): the farthest vertex per direction
    if not all_true((reach > 0).all()):
        bad = sorted({int(i) for i in (reach <= 0).any(-1).nonzero().reshape(-1)})
        raise ValueError(f"{name}: the growth centre is not inside the hull of piece(s) {bad} "
                         "(its vertices collapsed or moved off the centre; re-centre the body)")


def _check_pose(name: str, pose, ref: torch.Tensor) -> torch.Tensor:
    check_float_tensor(name, pose, last_dims=(7,))
    check_same_dtype_device("the geometry", ref, **{name: pose})
    if not all_true(pose[..., 3:].detach().abs().amax(-1) > 0):
        raise ValueError(f"{name} has a zero quaternion (entries 3:7 must be nonzero)")
    return pose


class _Pairs(NamedTuple):
    """Flat per-pair inputs of the solve, set up once by :func:`_prepare`."""

    inputs: tuple  # (dhat, R_i, V_i, p_i, R_j, V_j, p_j) flat over B pairs
    x0: torch.Tensor | None
    cw_i: torch.Tensor  # (B, 3) world centres
    cw_j: torch.Tensor
    dist: torch.Tensor  # (B,) centre distance (0 where degenerate)
    degenerate: torch.Tensor
    out_shape: tuple
    max_iterations: int
    tol: float
    tangents: tuple | None  # (dcw_i (B, k, 3), dR_i (B, k, 3, 3)) with dpose_i


def _check_args(geom_i, pose_i, geom_j, pose_j, max_iterations, tol):
    """The bodies' pieces (:func:`_pieces`) and the tolerance, after checking every argument."""
    body_i = _pieces("geom_i", geom_i)
    body_j = _pieces("geom_j", geom_j)
    check_same_dtype_device("geom_i", body_i[0], geom_j=body_j[0])
    _check_pose("pose_i", pose_i, body_i[0])
    _check_pose("pose_j", pose_j, body_i[0])
    check_int("max_iterations", max_iterations, 1)
    tol = tolerance(body_i[0].dtype, "residual") if tol is None else float(tol)
    if not tol > 0:
        raise ValueError(f"tol must be positive, got {tol}")
    return body_i, body_j, tol


def _initial_normals(initial_normal, out_shape, B: int, dtype):
    check_float_tensor("initial_normal", initial_normal, last_dims=(3,))
    try:
        return initial_normal.detach().to(dtype).expand(out_shape + (3,)).reshape(B, 3)
    except RuntimeError:
        raise ValueError(f"initial_normal of shape {tuple(initial_normal.shape)} does not "
                         f"broadcast to the result shape {tuple(out_shape)} + (3,)") from None


def _posed_on_kernel(geom_i, pose_i, dpose_i, geom_j, pose_j, max_iterations, tol,
                     initial_normal):
    """:func:`growth_distance` values (and tangents along ``dpose_i``) in one kernel call,
    every step from the poses to the contact features inside it; None where it does not
    apply (not the CPU kernel, a batch of environment poses, or derivatives wanted)."""
    if not (isinstance(pose_i, torch.Tensor) and isinstance(pose_j, torch.Tensor)) or \
            pose_j.ndim != 1 or not use_kernel(pose_i):
        return None  # (bad arguments get their errors from the general path)
    (V_i, p_i, c_i, comp_i), (V_j, p_j, c_j, comp_j), tol = _check_args(
        geom_i, pose_i, geom_j, pose_j, max_iterations, tol)
    if dpose_i is None and _differentiable((pose_i, pose_j, V_i, p_i, c_i, V_j, p_j, c_j)):
        return None
    dtype = V_i.dtype
    if pose_i.dtype != dtype or not use_kernel(V_i):
        return None
    batch = pose_i.shape[:-1]
    m_i, m_j = V_i.shape[0], V_j.shape[0]
    out_shape = batch + ((m_i,) if comp_i else ()) + ((m_j,) if comp_j else ())
    Bo = 1
    for d in batch:
        Bo *= d
    B = Bo * m_i * m_j
    x0 = None if initial_normal is None else _initial_normals(initial_normal, out_shape, B, dtype)
    scale = max(float(V_i.detach().abs().max()), float(V_j.detach().abs().max()))
    deg2 = (tolerance(dtype, "degenerate") * scale) ** 2
    k = 0 if dpose_i is None else dpose_i.shape[-2]
    *values, tangents = gd_posed(
        pose_i.reshape(Bo, 7), None if dpose_i is None else dpose_i.reshape(Bo, k, 7),
        *(t.to(dtype) for t in (V_i, p_i, c_i, pose_j, V_j, p_j, c_j)), deg2, x0,
        _params(dtype, max_iterations, tol))
    sigma, x, point, wit_i, wit_j, iters, res, status = (
        t.reshape(out_shape + t.shape[1:]) for t in values)
    result = GrowthDistanceResult(sigma=sigma, normal=x, point=point, witness_i=wit_i,
                                  witness_j=wit_j, status=status, iterations=iters, residual=res)
    if not tangents:
        return result, None
    return result, tuple(t.reshape(out_shape + t.shape[1:]) for t in tangents)


def _prepare(geom_i, pose_i, geom_j, pose_j, max_iterations, tol, initial_normal,
             dpose_i=None) -> _Pairs:
    """Validate, broadcast and flatten the inputs of :func:`growth_distance` (and tangents
    ``dpose_i (..., k, 7)`` of ``pose_i``, for :func:`growth_distance_tangent`)."""
    body_i, body_j, tol = _check_args(geom_i, pose_i, geom_j, pose_j, max_iterations, tol)
    return _prepare_bodies(body_i, pose_i, body_j, pose_j, max_iterations, tol, initial_normal,
                           dpose_i)


def _prepare_bodies(body_i, pose_i, body_j, pose_j, max_iterations, tol, initial_normal,
                    dpose_i=None) -> _Pairs:
    """:func:`_prepare` for checked bodies ``(V, p, c, compound)`` (:func:`_pieces`)."""
    (V_i, p_i, c_i, comp_i), (V_j, p_j, c_j, comp_j) = body_i, body_j
    dtype = V_i.dtype

    try:
        batch = torch.broadcast_shapes(pose_i.shape[:-1], pose_j.shape[:-1])
    except RuntimeError:
        raise ValueError(f"pose_i batch shape {tuple(pose_i.shape[:-1])} and pose_j batch shape "
                         f"{tuple(pose_j.shape[:-1])} do not broadcast") from None
    m_i, m_j = V_i.shape[0], V_j.shape[0]
    full = batch + (m_i, m_j)
    out_shape = batch + ((m_i,) if comp_i else ()) + ((m_j,) if comp_j else ())
    B = 1
    for d in full:
        B *= d

    if dpose_i is None:
        R_i = quaternion_to_matrix(pose_i[..., 3:])
    else:
        R_i, dR_i = quaternion_to_matrix_tangent(pose_i[..., 3:], dpose_i[..., 3:])
    R_j = quaternion_to_matrix(pose_j[..., 3:])
    cw_i = pose_i[..., None, :3] + _mv(R_i.unsqueeze(-3), c_i)  # (..., m_i, 3)
    cw_j = pose_j[..., None, :3] + _mv(R_j.unsqueeze(-3), c_j)
    cw_i = cw_i.unsqueeze(-2).expand(full + (3,)).reshape(B, 3)
    cw_j = cw_j.unsqueeze(-3).expand(full + (3,)).reshape(B, 3)
    Ri = R_i[..., None, None, :, :].expand(full + (3, 3)).reshape(B, 3, 3)
    tangents = None
    if dpose_i is not None:  # (..., k, 7) -> per pair (B, k, 3) centre and (B, k, 3, 3) R_i
        k = dpose_i.shape[-2]
        dc = dpose_i[..., :, None, :3] + (dR_i.unsqueeze(-3) @ c_i.unsqueeze(-1)).squeeze(-1)
        dc = dc.movedim(-3, -2).unsqueeze(-3)  # (..., m_i, 1, k, 3)
        dcw = dc.expand(full + (k, 3)).reshape(B, k, 3)
        dR = dR_i[..., None, None, :, :, :].expand(full + (k, 3, 3)).reshape(B, k, 3, 3)
        tangents = (dcw, dR)
    Rj = R_j[..., None, None, :, :].expand(full + (3, 3)).reshape(B, 3, 3)

    def per_pair(V, p, m, axis):
        if m == 1:
            return V[0], p
        piece = torch.arange(m, device=V.device)
        shape = [1] * len(full)
        shape[len(batch) + axis] = m
        piece = piece.reshape(shape).expand(full).reshape(B)
        return V[piece], p[piece]

    Vi, pi = per_pair(V_i, p_i, m_i, 0)
    Vj, pj = per_pair(V_j, p_j, m_j, 1)

    dvec = cw_i - cw_j
    dd = _dot(dvec, dvec)
    # (a tensor, not a float: vmap over the vertices cannot read values)
    scale = torch.maximum(V_i.detach().abs().amax(), V_j.detach().abs().amax())
    degenerate = dd <= (tolerance(dtype, "degenerate") * scale) ** 2
    dist = torch.where(degenerate, torch.zeros_like(dd),
                       torch.sqrt(torch.where(degenerate, torch.ones_like(dd), dd)))
    fallback = torch.zeros_like(dvec)
    fallback[:, 0] = -1.0
    dhat = torch.where(degenerate.unsqueeze(-1), fallback,
                       dvec / torch.where(degenerate, torch.ones_like(dist), dist).unsqueeze(-1))

    if initial_normal is not None:
        x0 = _initial_normals(initial_normal, out_shape, B, dtype)
        n0 = x0.norm(dim=-1, keepdim=True)
        x0 = torch.where(n0 > 0, x0 / torch.where(n0 > 0, n0, torch.ones_like(n0)), -dhat.detach())
    else:
        x0 = None  # the cold start (in the kernel, or in GrowthDistance.forward)

    return _Pairs((dhat, Ri, Vi, pi, Rj, Vj, pj), x0, cw_i, cw_j, dist, degenerate, out_shape,
                  int(max_iterations), tol, tangents)


def _raw_body(geom):
    """``(vertices, raw, p, centres, pieces, compound)`` for the kernel: a body's own raw
    vertices (n, 3) (``raw``: its centre is subtracted in the kernel), or a compound's
    stacked, centred ones."""
    if isinstance(geom, SupportGeometry):
        return geom.vertices, True, geom.p, geom.center, 1, False
    if isinstance(geom, SupportCompound):
        V, p, c = geom.stacked()
        return V, False, p, c, V.shape[0], True
    return None


def _kernel_applies(tensors) -> bool:
    """Whether the pairs op's CPU kernel can take these tensors (CPU, one float dtype, no
    forward AD or functorch transform in effect: those take the general path)."""
    t0 = tensors[0]
    if not use_kernel(t0):
        return False
    dtype = t0.dtype
    for t in tensors:
        if t.dtype != dtype or not t.is_cpu:
            return False
    if torch.compiler.is_compiling():  # (graph capture: no transform is in effect)
        return True
    if torch.autograd.forward_ad._current_level >= 0:
        return False
    try:
        return torch._C._functorch.peek_interpreter_stack() is None
    except AttributeError:  # pragma: no cover - older torch
        return False


def _pairs_save(ctx, inputs, output):
    """What the derivative rule of ``torchgpe::gd_pairs`` keeps of a call."""
    pose_i, pose_j, V_i, raw_i, p_i, c_i, V_j, raw_j, p_j, c_j, x0, out_shape, deg_rel, \
        params = inputs
    vectors, scalars, counts, arms = output
    # the solution, copied: a user may modify the outputs in place (arms is internal)
    ctx.save_for_backward(pose_i, pose_j, V_i, p_i, c_i, V_j, p_j, c_j, x0, vectors.clone(),
                          scalars.clone(), counts.clone(), arms)
    ctx.raw, ctx.out_shape, ctx.deg_rel, ctx.params = (raw_i, raw_j), tuple(out_shape), \
        deg_rel, params


def _pairs_backward(ctx, g_vectors, g_scalars, *unused):
    """The derivative rule of ``torchgpe::gd_pairs``: its reverse mode is the op
    ``torchgpe::gd_pairs_vjp`` (the rule of :meth:`GrowthDistance.backward` composed with
    the centres, the rotations and the outputs' maps, in C). A backward that is itself
    differentiated (``create_graph=True``) runs the general path and differentiates that
    instead, so that higher derivatives stay exact."""
    pose_i, pose_j, V_i, p_i, c_i, V_j, p_j, c_j, x0, *outputs = ctx.saved_tensors
    raw_i, raw_j = ctx.raw
    need = ctx.needs_input_grad
    # (the op's inputs, or the Function's: differentiable tensors first)
    needs = (need[0], need[1], need[2], need[4], need[6], need[8]) if len(need) == 14 else \
        need[:6]
    inputs = (pose_i, pose_j, V_i, p_i, V_j, p_j)
    if torch.is_grad_enabled():  # create_graph: differentiate the general path
        grads = _differentiable_backward(ctx, inputs, (raw_i, c_i, raw_j, c_j, x0), g_vectors,
                                         g_scalars, needs)
    else:
        grads = gd_pairs_vjp(pose_i, pose_j, V_i, raw_i, p_i, c_i, V_j, raw_j, p_j, c_j,
                             ctx.deg_rel, ctx.params, outputs, g_vectors, g_scalars, needs,
                             getattr(ctx, "prepared", None))
    gX, gXj, gV_i, gp_i, gV_j, gp_j = grads
    return (gX, gXj, gV_i, None, gp_i, None, gV_j, None, gp_j, None, None, None, None, None)


# the rule, registered on the op for a caller of torch.ops.torchgpe.gd_pairs itself
torch.library.register_autograd("torchgpe::gd_pairs", _pairs_backward, setup_context=_pairs_save)


class _PairsFunction(torch.autograd.Function):
    """``torchgpe::gd_pairs`` with its derivative rule (:func:`_pairs_backward`), applied
    as a Function: ``growth_distance`` calls this, not the op's registered autograd
    kernel, whose argument handling (``torch._library.utils.fill_defaults``) costs more
    than one pair's solve (``benchmarks/bench_ops.py``). Its arguments are the op's,
    the differentiable tensors first and the constants as one tuple; where the op runs
    its kernel directly, the backward reuses the forward's kernel arguments. Both trace
    under ``torch.compile``."""

    @staticmethod
    def forward(ctx, X, Xj, V_i, p_i, V_j, p_j, c_i, c_j, x0, consts):
        raw_i, raw_j, out_shape, deg_rel, params = consts
        inputs = (X, Xj, V_i, raw_i, p_i, c_i, V_j, raw_j, p_j, c_j, x0, out_shape, deg_rel,
                  params)
        ctx.prepared = []
        outputs = gd_pairs(*inputs, ctx.prepared)
        ctx.set_materialize_grads(False)  # unused outputs: no zero cotangents
        ctx.mark_non_differentiable(outputs[2], outputs[3])
        _pairs_save(ctx, inputs, outputs)
        return outputs

    @staticmethod
    def backward(ctx, g_vectors, g_scalars, *unused):
        grads = _pairs_backward(ctx, g_vectors, g_scalars)
        return grads[0], grads[1], grads[2], grads[4], grads[6], grads[8], None, None, None, \
            None


def _differentiable_backward(ctx, inputs, consts, g_vectors, g_scalars, needs):
    """The backward of :class:`_PairsFunction` as a differentiable function: the general path's
    autograd graph, differentiated with ``create_graph``."""
    X, Xj, V_i, p_i, V_j, p_j = inputs
    raw_i, c_i, raw_j, c_j, x0 = consts
    max_iterations, tol = int(ctx.params[11]), float(ctx.params[0])

    def body(V, raw, p, c):
        m = c.numel() // 3
        Vc = (V - c if raw else V).reshape(m, V.shape[-2], 3)
        return Vc, p.reshape(m), c.reshape(m, 3), V.ndim == 3

    shape = ctx.out_shape
    batch = shape[:len(shape) - (V_i.ndim == 3) - (V_j.ndim == 3)]

    def posed(X):
        return X.reshape(batch + (7,)) if X.shape[0] > 1 or not batch else X.reshape(7)

    r = _general(body(V_i, raw_i, p_i, c_i), posed(X), body(V_j, raw_j, p_j, c_j), posed(Xj),
                 max_iterations, tol, None if x0 is None else x0.reshape(shape + (3,)))
    outs = (r.sigma, r.normal, r.point, r.witness_i, r.witness_j)
    cots = (None if g_scalars is None else g_scalars[0],
            *((None,) * 4 if g_vectors is None else g_vectors.unbind(0)))
    pairs = [(o, g) for o, g in zip(outs, cots) if g is not None]
    wanted = [t for t, need in zip(inputs, needs) if need]
    got = iter(torch.autograd.grad([o for o, _ in pairs], wanted, [g for _, g in pairs],
                                   create_graph=True, allow_unused=True))
    grads = [next(got) if need else None for need in needs]
    return [torch.zeros_like(t) if need and g is None else g
            for t, g, need in zip(inputs, grads, needs)]


def _params(dtype, max_iterations: int, tol: float) -> tuple:
    """The solver's constants for the ops (``kernel_params``), one tuple per setting."""
    key = (dtype, int(max_iterations), float(tol), _solver.KERNEL_LANES)
    if key not in _PARAMS:
        _PARAMS[key] = tuple(float(v) for v in kernel_params(dtype, int(max_iterations),
                                                             float(tol)))
    return _PARAMS[key]


_PARAMS: dict = {}


def _pose_rows(pose, own, batch):
    """``pose (*own, 7)`` as the op's ``(1 or Bo, 7)`` rows for the result's ``batch``."""
    if own == batch:
        return pose if pose.ndim == 2 else pose.reshape(-1, 7)
    if pose.numel() == 7:
        return pose.reshape(1, 7)
    return pose.expand(batch + (7,)).reshape(-1, 7)


def _on_kernel(geom_i, pose_i, geom_j, pose_j, max_iterations, tol, initial_normal):
    """:func:`growth_distance` as one call of the ``torchgpe::gd_pairs`` op (and one of its
    vjp for the backward), with every check of the contract done inside the kernel; None
    where it does not apply (another device or dtype, forward AD, a functorch transform,
    or arguments that the general path must reject with its own message)."""
    if not (isinstance(pose_i, torch.Tensor) and isinstance(pose_j, torch.Tensor)) or \
            pose_i.ndim == 0 or pose_j.ndim == 0 or pose_i.shape[-1] != 7 or \
            pose_j.shape[-1] != 7:
        return None
    body_i, body_j = _raw_body(geom_i), _raw_body(geom_j)
    if body_i is None or body_j is None:
        return None
    V_i, raw_i, p_i, c_i, m_i, comp_i = body_i
    V_j, raw_j, p_j, c_j, m_j, comp_j = body_j
    if not _kernel_applies((V_i, V_j, pose_i, pose_j, p_i, p_j)):
        return None
    if not (isinstance(max_iterations, int) and max_iterations >= 1) or \
            not (tol is None or (isinstance(tol, (int, float)) and tol > 0)):
        return None
    dtype = V_i.dtype
    tol = tolerance(dtype, "residual") if tol is None else float(tol)
    batch_i, batch_j = pose_i.shape[:-1], pose_j.shape[:-1]
    if batch_i == batch_j:
        batch = batch_i
    else:
        try:
            batch = torch.broadcast_shapes(batch_i, batch_j)
        except RuntimeError:
            return None
    X, Xj = _pose_rows(pose_i, batch_i, batch), _pose_rows(pose_j, batch_j, batch)
    Bo = 1
    for d in batch:
        Bo *= d
    out_shape = batch + ((m_i,) if comp_i else ()) + ((m_j,) if comp_j else ())
    x0 = None
    if initial_normal is not None:
        x0 = _initial_normals(initial_normal, out_shape, Bo * m_i * m_j, dtype)
    deg_rel, params = tolerance(dtype, "degenerate"), _params(dtype, max_iterations, tol)
    try:
        if torch.is_grad_enabled() and (X.requires_grad or Xj.requires_grad or
                                        V_i.requires_grad or p_i.requires_grad or
                                        V_j.requires_grad or p_j.requires_grad):
            outs = _PairsFunction.apply(X, Xj, V_i, p_i, V_j, p_j, c_i, c_j, x0,
                                        (raw_i, raw_j, list(out_shape), deg_rel, params))
        else:
            outs = gd_pairs(X, Xj, V_i, raw_i, p_i, c_i, V_j, raw_j, p_j, c_j, x0,
                            list(out_shape), deg_rel, params)
    except PairsCheckError:
        _check_args(geom_i, pose_i, geom_j, pose_j, max_iterations, tol)  # its own message
        raise
    if not torch.compiler.is_compiling():
        return GrowthDistanceResult._of_buffers(outs[:3])
    f = unpack(*outs[:3])
    return GrowthDistanceResult(sigma=f["sigma"], normal=f["normal"], point=f["point"],
                                witness_i=f["witness_i"], witness_j=f["witness_j"],
                                status=f["status"], iterations=f["iterations"],
                                residual=f["residual"])


def growth_distance(geom_i, pose_i: torch.Tensor, geom_j, pose_j: torch.Tensor, *,
                    max_iterations: int = 50, tol: float | None = None,
                    initial_normal: torch.Tensor | None = None) -> GrowthDistanceResult:
    """Growth distance and contact features between two posed bodies (eq. 7).

    Solves eq. 7 by batched trust-region-dogleg Newton under ``no_grad`` and differentiates
    the solution implicitly (eq. 9): gradients (reverse and forward mode) flow from every
    field of the result to both poses, both bodies' vertices and both ``p``.

    Args:
        geom_i, geom_j: ``SupportGeometry`` or ``SupportCompound``.
        pose_i, pose_j: (... x 7) poses ``(x, y, z, qw, qx, qy, qz)``; leading dims broadcast.
        max_iterations: Newton iteration cap.
        tol: residual threshold; default from ``torchgpe._validation.TOLERANCES``.
        initial_normal: optional (... x 3) warm start for the normal (broadcast to the
            result shape); default: the direction from centre i to centre j.

    Returns:
        :class:`GrowthDistanceResult` with shape ``batch (+ (m_i,)) (+ (m_j,))``, a piece
        dimension for each compound.
    """
    fast = _on_kernel(geom_i, pose_i, geom_j, pose_j, max_iterations, tol, initial_normal)
    if fast is not None:  # the CPU: one kernel call from the poses (and one for backward)
        return _certified(fast, geom_i, pose_i, geom_j, pose_j)
    body_i, body_j, tol = _check_args(geom_i, pose_i, geom_j, pose_j, max_iterations, tol)
    return _certified(_general(body_i, pose_i, body_j, pose_j, max_iterations, tol,
                               initial_normal), geom_i, pose_i, geom_j, pose_j)


@torch.no_grad()
def _misses(result, geom_i, pose_i, geom_j, pose_j) -> torch.Tensor:
    """``|c_i + sigma a_i - c_j - sigma a_j| / |c_i - c_j|`` in float64 (``result``'s
    shape): how far the grown bodies' support points at the reported normal and
    ``sigma`` miss each other, with the centres, rotations and supports computed in
    float64 from the poses and vertices as given (not from their float32 rotations)."""
    from ..geometry._support import support_terms

    d = torch.float64
    shape = result.sigma.shape
    compounds = (isinstance(geom_i, SupportCompound), isinstance(geom_j, SupportCompound))
    n_tail = sum(compounds)
    batch = shape[:len(shape) - n_tail]
    sides = []
    for geom, pose, compound, axis, sign in ((geom_i, pose_i, compounds[0], 0, 1.0),
                                             (geom_j, pose_j, compounds[1], n_tail - 1, -1.0)):
        V, p, c, _ = _pieces("geometry", geom)
        V, p, c = V.detach().to(d), p.detach().to(d), c.detach().to(d)
        pose = pose.detach().to(d).expand(batch + (7,))
        R = quaternion_to_matrix(pose[..., 3:] / pose[..., 3:].norm(dim=-1, keepdim=True))
        pad = [1] * n_tail
        if compound:  # this body's piece axis in the result
            pad[axis] = V.shape[0]
        piece = torch.arange(V.shape[0]).reshape(pad).expand(shape)
        R = R.reshape(batch + (1,) * n_tail + (3, 3)).expand(shape + (3, 3))
        t = pose[..., :3].reshape(batch + (1,) * n_tail + (3,)).expand(shape + (3,))
        sides.append((V, p, c, piece.reshape(-1), R.reshape(-1, 3, 3), t.reshape(-1, 3), sign))
    x = result.normal.detach().to(d).reshape(-1, 3)
    x = x / x.norm(dim=-1, keepdim=True)
    arms, centres = [], []
    for V, p, c, piece, R, t, sign in sides:
        xl = sign * (x.unsqueeze(-2) @ R).squeeze(-2)
        s = support_terms(V[piece], p[piece], xl).s
        arms.append((R @ s.unsqueeze(-1)).squeeze(-1))
        centres.append(t + (R @ c[piece].unsqueeze(-1)).squeeze(-1))
    sigma = result.sigma.detach().to(d).reshape(-1, 1)
    gap = centres[0] - centres[1]
    miss = (sigma * (arms[0] - arms[1]) + gap).norm(dim=-1) / gap.norm(dim=-1)
    return miss.reshape(shape)


def _certified(result, geom_i, pose_i, geom_j, pose_j):
    """``result`` with a float32 solution marked ``NUMERICAL_FAILURE`` where its support
    points miss by more than the float32 certificate's tolerance (:func:`_misses`):
    float32 rotations of a needle or a plate move its support points further than that,
    so the solve of the rounded problem can converge to a wrong normal."""
    if result.sigma.dtype != torch.float32 or not result.sigma.numel():
        return result
    conv = result.status == int(SolverStatus.CONVERGED)
    if not bool(conv.any()):
        return result
    from ._solver import certify_tolerance

    miss = _misses(result, geom_i, pose_i, geom_j, pose_j)
    bad = conv & ~(miss <= certify_tolerance(torch.float32))
    if not bool(bad.any()):
        return result
    from dataclasses import replace

    def cut(t):  # a failed element carries no derivative (as every unconverged one)
        keep = bad.reshape(bad.shape + (1,) * (t.ndim - bad.ndim))
        return torch.where(keep, t.detach(), t) if t.requires_grad else t

    return replace(result, sigma=cut(result.sigma), normal=cut(result.normal),
                   point=cut(result.point), witness_i=cut(result.witness_i),
                   witness_j=cut(result.witness_j),
                   status=torch.where(bad, int(SolverStatus.NUMERICAL_FAILURE),
                                      result.status))


def _general(body_i, pose_i, body_j, pose_j, max_iterations, tol, initial_normal):
    """:func:`growth_distance` for checked bodies on the general path: flat pairs set up by
    tensor ops, the solve (kernel or PyTorch) and autograd through :class:`GrowthDistance`
    (reverse, forward and functorch modes)."""
    pairs = _prepare_bodies(body_i, pose_i, body_j, pose_j, max_iterations, tol,
                            initial_normal)
    inputs, x0, cw_i, cw_j, dist, degenerate, out_shape = pairs[:7]
    max_iterations, tol = pairs.max_iterations, pairs.tol
    dhat, Ri, Vi, pi, Rj, Vj, pj = inputs
    differentiable = _differentiable(inputs)
    if differentiable:
        x, sig, arm_i, arm_j, iters, res, status = GrowthDistance.apply(
            *inputs, x0, int(max_iterations), tol)[:_N_DIFF + _N_STATS]
    elif use_kernel(dhat):  # inference: no implicit-derivative set-up
        (x, sig, iters, res, status), arm_i, arm_j, _ = kernel_solve(
            *inputs, x0, max_iterations=int(max_iterations), tol=tol, terms=False)
    else:
        if x0 is None:
            x0 = cold_start(dhat, Ri, Vi, Rj, Vj)
        x, sig, iters, res, status = solve_growth_distance(
            *inputs, x0, max_iterations=int(max_iterations), tol=tol)
        _, _, arm_i, _, _, arm_j = posed_support_terms(Ri, Vi, pi, Rj, Vj, pj, x, hessian=False)
    status = torch.where(degenerate, int(SolverStatus.DEGENERATE), status)
    sigma = dist * sig
    witness_i = cw_i + arm_i
    witness_j = cw_j + arm_j
    point = cw_i + sigma.unsqueeze(-1) * arm_i
    if differentiable:
        # an element that did not converge carries no derivative at all: not through the
        # centre distance, the centres or a degenerate pair's normal either
        conv = (status == int(SolverStatus.CONVERGED)).unsqueeze(-1)
        sigma, x, point, witness_i, witness_j = (
            torch.where(conv, t, t.detach()) for t in
            (sigma.unsqueeze(-1), x, point, witness_i, witness_j))
        sigma = sigma.squeeze(-1)

    def shaped(t):
        return t.reshape(out_shape + t.shape[1:])

    return GrowthDistanceResult(
        sigma=shaped(sigma), normal=shaped(x), point=shaped(point),
        witness_i=shaped(witness_i), witness_j=shaped(witness_j),
        status=shaped(status), iterations=shaped(iters), residual=shaped(res))


def growth_distance_tangent(geom_i, pose_i: torch.Tensor, dpose_i: torch.Tensor, geom_j,
                            pose_j: torch.Tensor, *, max_iterations: int = 50,
                            tol: float | None = None,
                            initial_normal: torch.Tensor | None = None):
    """:func:`growth_distance` and its directional derivatives along ``k`` tangents of
    ``pose_i``, all in one pass (values only: nothing is recorded for autograd).

    This is forward mode with ``k`` directions at once and no dual numbers: the solve runs
    once, and the implicit derivative (the rule of :meth:`GrowthDistance.jvp`, body j and
    both bodies' shapes held fixed) takes a fixed number of tensor ops whatever ``k`` is.
    The Gauss-Newton estimator's Jacobian uses it.

    Args:
        dpose_i: (..., k, 7) tangents of ``pose_i (..., 7)``.
        others: as :func:`growth_distance`.

    Returns:
        ``(result, d_sigma (out, k), d_normal (out, k, 3), d_point (out, k, 3))`` with
        ``out`` the result's shape; tangents are zero where an element did not converge.
    """
    check_float_tensor("dpose_i", dpose_i, last_dims=(7,), min_ndim=2)
    if dpose_i.shape[:-2] != pose_i.shape[:-1]:
        raise ValueError(f"dpose_i must have shape pose_i.shape[:-1] + (k, 7), got "
                         f"{tuple(dpose_i.shape)} for pose_i {tuple(pose_i.shape)}")
    with torch.no_grad():
        compiled = _posed_on_kernel(geom_i, pose_i.detach(), dpose_i.detach(), geom_j,
                                    pose_j.detach(), max_iterations, tol, initial_normal)
        if compiled is not None:  # the CPU kernel does it all, tangents included
            result, (d_sigma, d_normal, d_point) = compiled
            return _certified_tangent(result, d_sigma, d_normal, d_point, geom_i, pose_i,
                                      geom_j, pose_j)
        pairs = _prepare(geom_i, pose_i.detach(), geom_j, pose_j.detach(), max_iterations, tol,
                         initial_normal, dpose_i=dpose_i.detach())
        dhat, R_i, V_i, p_i, R_j, V_j, p_j = pairs.inputs
        out = GrowthDistance.forward(*pairs.inputs, pairs.x0, pairs.max_iterations, pairs.tol)
        x, sig, arm_i, arm_j, iters, res, status = out[:_N_DIFF + _N_STATS]
        y, Ainv = out[_N_DIFF + _N_STATS:_N_DIFF + _N_STATS + 2]
        s_i, H_i = out[_N_DIFF + _N_STATS + 4], out[_N_DIFF + _N_STATS + 5]
        status = torch.where(pairs.degenerate, int(SolverStatus.DEGENERATE), status)
        dist = pairs.dist
        dcw, dR = pairs.tangents  # (B, k, 3), (B, k, 3, 3)
        # the arm a_i = R_i s_i(R_i^T x) at fixed x: d a_i = dR s + R H (dR^T x)
        dxl = (x[:, None, None, :] @ dR).squeeze(-2)  # (B, k, 3): rows (dR^T x)^T
        da = (dR @ s_i[:, None, :, None]).squeeze(-1) + dxl @ (R_i @ H_i).transpose(-1, -2)
        # the unit centre direction dhat = dvec / |dvec|, dvec = c_i - c_j
        d_dist = (dcw * dhat.unsqueeze(1)).sum(-1)  # (B, k)
        safe = torch.where(pairs.degenerate, torch.ones_like(dist), dist)
        d_dhat = (dcw - d_dist.unsqueeze(-1) * dhat.unsqueeze(1)) / safe[:, None, None]
        r = sig[:, None, None] * da + d_dhat  # dG/dtheta . dtheta
        # newton_direction: d sig = -(x.r)/(x.y), dx = -A_hat^{-1} (r + y d sig)
        dsig = -(r * x.unsqueeze(1)).sum(-1) / (x * y).sum(-1, keepdim=True)
        A = _sym33(Ainv.T).permute(2, 0, 1)  # (B, 3, 3) symmetric
        dx = -(r + y.unsqueeze(1) * dsig.unsqueeze(-1)) @ A
        # the arm's total derivative gains R_i H_i R_i^T dx
        RHRt = R_i @ H_i @ R_i.transpose(-1, -2)
        d_arm = da + dx @ RHRt  # (symmetric)
        sigma = dist * sig
        d_sigma = d_dist * sig.unsqueeze(-1) + dist.unsqueeze(-1) * dsig
        d_point = dcw + d_sigma.unsqueeze(-1) * arm_i.unsqueeze(1) + sigma[:, None, None] * d_arm
        conv = status == int(SolverStatus.CONVERGED)
        keep = conv[:, None, None]
        dx = torch.where(keep, dx, torch.zeros_like(dx))
        d_point = torch.where(keep, d_point, torch.zeros_like(d_point))
        d_sigma = torch.where(conv.unsqueeze(-1), d_sigma, torch.zeros_like(d_sigma))
        cw_i, cw_j = pairs.cw_i, pairs.cw_j
        result = GrowthDistanceResult(
            sigma=sigma, normal=x, point=cw_i + sigma.unsqueeze(-1) * arm_i,
            witness_i=cw_i + arm_i, witness_j=cw_j + arm_j, status=status, iterations=iters,
            residual=res)
    shape = pairs.out_shape
    result = GrowthDistanceResult(*(t.reshape(shape + t.shape[1:]) for t in (
        result.sigma, result.normal, result.point, result.witness_i, result.witness_j,
        result.status, result.iterations, result.residual)))
    return _certified_tangent(result, d_sigma.reshape(shape + d_sigma.shape[1:]),
                              dx.reshape(shape + dx.shape[1:]),
                              d_point.reshape(shape + d_point.shape[1:]), geom_i, pose_i,
                              geom_j, pose_j)


def _certified_tangent(result, d_sigma, d_normal, d_point, geom_i, pose_i, geom_j, pose_j):
    """:func:`_certified` for :func:`growth_distance_tangent`'s outputs: an element it
    marks failed has zero tangents, as every unconverged element has."""
    out = _certified(result, geom_i, pose_i, geom_j, pose_j)
    if out is not result:
        lost = (result.status == int(SolverStatus.CONVERGED)) & ~out.converged
        d_sigma = d_sigma.masked_fill(lost.unsqueeze(-1), 0.0)
        d_normal = d_normal.masked_fill(lost[..., None, None], 0.0)
        d_point = d_point.masked_fill(lost[..., None, None], 0.0)
    return out, d_sigma, d_normal, d_point

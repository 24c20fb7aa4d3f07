"""Batched trust-region-dogleg Newton for the growth-distance root (paper eq. 7-8).

Everything here runs under ``torch.no_grad`` on flat batches; see ``growth_distance.py`` for
the public wrapper and the implicit-function-theorem derivatives.

The residual is eq. 7 divided by the centre distance ``|p_i - p_j|``::

    F(x, sig) = [ sig * y(x) + dhat ;  |x|^2 - 1 ],     y(x) = R_i s_i(R_i^T x) - R_j s_j(-R_j^T x)

where ``dhat = (c_i - c_j)/|c_i - c_j|`` and ``sig = sigma / |c_i - c_j|``. Scaling by the
distance makes near-coincident centres as well conditioned as any other case. ``y(x)`` is
0-homogeneous in ``x``, so after every accepted step ``x`` is projected back onto the unit
sphere; this zeroes the second block of ``F`` and never increases ``|F|``.

Because ``H_i x = 0`` for 1-homogeneous support functions, the Jacobian (eq. 8)
``J = [[A, y], [2 x^T, 0]]`` with ``A = sig (H_i + H_j)`` (world frame) is solved in closed
form through the positive definite ``A_hat = A + lam x x^T`` (``lam > 0``)::

    J [dx; ds] = -[r; 0]   <=>   ds = -(x.r)/(x.y),   dx = -A_hat^{-1} (r + y ds)

which needs only a 3x3 inverse per element (adjugate formula, fully vectorised).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .._validation import tolerance
from ..geometry._support import SupportTerms, support_terms

__all__ = ["SolveResult", "solve_growth_distance", "body_terms", "inv3", "bordered_inverse",
           "newton_direction"]

_ETA = 1e-4  # minimum actual/predicted reduction ratio to accept a step
_DELTA_MAX = 4.0


class SolveResult(NamedTuple):
    x: torch.Tensor  # (B, 3) unit normal
    sig: torch.Tensor  # (B,) sigma / |c_i - c_j|
    iterations: torch.Tensor  # (B,) int64
    residual: torch.Tensor  # (B,) ||F||
    converged: torch.Tensor  # (B,) bool


def _mv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def body_terms(V, p, R, x, sign: float, hessian: bool):
    """Support terms of a posed body at world direction ``sign * x``.

    Returns the local terms, the local direction, the world support point ``R s`` (without
    translation) and, with ``hessian``, the world Jacobian ``R H R^T`` of ``s`` w.r.t. the
    local direction mapped to the world.
    """
    xl = (x.unsqueeze(-2) @ R).squeeze(-2)
    if sign < 0:
        xl = -xl
    T = support_terms(V, p, xl, hessian=hessian)
    s_w = _mv(R, T.s)
    H_w = R @ T.H @ R.transpose(-1, -2) if hessian else None
    return T, xl, s_w, H_w


def inv3(M: torch.Tensor) -> torch.Tensor:
    """Inverse of (B x 3 x 3) matrices by the adjugate formula, and their determinants."""
    c0, c1, c2 = M[..., :, 0], M[..., :, 1], M[..., :, 2]
    r0 = torch.linalg.cross(c1, c2)
    r1 = torch.linalg.cross(c2, c0)
    r2 = torch.linalg.cross(c0, c1)
    det = _dot(c0, r0)
    return torch.stack((r0, r1, r2), dim=-2) / det[..., None, None], det


def bordered_inverse(A: torch.Tensor, x: torch.Tensor):
    """``(A + lam x x^T)^{-1}`` with ``lam = trace(A)/3`` (A symmetric PSD, A x = 0)."""
    tr = A.diagonal(dim1=-2, dim2=-1).sum(-1)
    lam = torch.clamp(tr / 3.0, min=torch.finfo(A.dtype).tiny)
    Ahat = A + lam[..., None, None] * (x.unsqueeze(-1) * x.unsqueeze(-2))
    return inv3(Ahat)


def newton_direction(Ainv: torch.Tensor, x: torch.Tensor, y: torch.Tensor, r: torch.Tensor):
    """Solve ``J [dx; ds] = -[r; 0]`` given ``Ainv = A_hat^{-1}`` (see module docstring)."""
    ds = -_dot(x, r) / _dot(x, y)
    dx = -_mv(Ainv, r + y * ds.unsqueeze(-1))
    return dx, ds


def _take(t, idx):
    return t if t is None or t.shape[0] == 1 or t.ndim == 0 else t[idx]


def _take_v(V, idx):
    return V if V.ndim == 2 else V[idx]


@torch.no_grad()
def solve_growth_distance(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, *, max_iterations: int,
                          tol: float) -> SolveResult:
    """Solve eq. 7 for a flat batch, with continuation in ``p`` for sharp bodies.

    A direct dogleg solve is tried first. Elements that do not converge within a short
    budget are solved again along ``p_k = min(p, P0 * 4^k)``, each stage warm-started from
    the previous one, which keeps large ``p`` (nearly polytopic bodies, where the support
    point is almost piecewise constant in ``x``) robust. Intermediate stages use a loose
    tolerance; only the final stage, at the requested ``p``, decides convergence.
    Arguments as in :func:`dogleg_solve`; ``iterations`` counts all stages.
    """
    first_budget = min(max_iterations, _DIRECT_BUDGET)
    sol = dogleg_solve(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0,
                       max_iterations=first_budget, tol=tol)
    p_max = max(float(p_i.max()), float(p_j.max()))
    retry = ~sol.converged
    if p_max <= _P0 or not bool(retry.any()):
        return sol
    idx = retry.nonzero().squeeze(-1)
    sub = lambda t: t if t.shape[0] == 1 or t.ndim == 0 else t[idx]  # noqa: E731
    sub_v = lambda V: V if V.ndim == 2 else V[idx]  # noqa: E731
    args = (dhat[idx], R_i[idx], sub_v(V_i), sub(p_i), R_j[idx], sub_v(V_j), sub(p_j))
    x = x0[idx]
    total = sol.iterations[idx].clone()
    stage_p = _P0
    while True:
        last = stage_p >= p_max
        pi = torch.clamp(args[3], max=stage_p)
        pj = torch.clamp(args[6], max=stage_p)
        budget = max_iterations if last else _STAGE_BUDGET
        st = dogleg_solve(args[0], args[1], args[2], pi, args[4], args[5], pj, x,
                          max_iterations=budget, tol=tol if last else _STAGE_TOL)
        total = total + st.iterations
        x = st.x
        if last:
            break
        stage_p *= _P_FACTOR
    out = SolveResult(sol.x.clone(), sol.sig.clone(), sol.iterations.clone(),
                      sol.residual.clone(), sol.converged.clone())
    out.x[idx], out.sig[idx], out.iterations[idx] = st.x, st.sig, total
    out.residual[idx], out.converged[idx] = st.residual, st.converged
    return out


_STEP_RESIDUAL_FACTOR = 50.0
_DIRECT_BUDGET = 20
_STAGE_BUDGET = 20
_STAGE_TOL = 1e-3
_P0 = 8.0
_P_FACTOR = 2.5


@torch.no_grad()
def dogleg_solve(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, *, max_iterations: int,
                 tol: float) -> SolveResult:
    """Solve eq. 7 for a flat batch by trust-region dogleg from ``x0``.

    Args:
        dhat: (B x 3) unit vectors ``(c_i - c_j)/|c_i - c_j|``.
        R_i, R_j: (B x 3 x 3) rotations.
        V_i, V_j: centred vertices, (n x 3) shared or (B x n x 3).
        p_i, p_j: exponents (1,) or (B,).
        x0: (B x 3) unit initial normals (pointing from body i towards body j).
        max_iterations: iteration cap.
        tol: convergence threshold on ``||F||``.
    """
    B = dhat.shape[0]
    dtype, device = dhat.dtype, dhat.device
    eps = torch.finfo(dtype).eps

    out_x = x0.clone()
    out_sig = torch.zeros(B, dtype=dtype, device=device)
    out_it = torch.full((B,), max_iterations, dtype=torch.int64, device=device)
    out_res = torch.full((B,), float("inf"), dtype=dtype, device=device)
    out_conv = torch.zeros(B, dtype=torch.bool, device=device)

    def evaluate(idx, x, t, ell):
        Vi, pi, Rj = _take_v(V_i, idx), _take(p_i, idx), R_j[idx]
        _, _, si, Hi = body_terms(Vi, pi, R_i[idx], x, 1.0, True)
        _, _, sj, Hj = body_terms(_take_v(V_j, idx), _take(p_j, idx), Rj, x, -1.0, True)
        y = (si - sj) / ell.unsqueeze(-1)
        A = (t / ell)[:, None, None] * (Hi + Hj)
        F = t.unsqueeze(-1) * y + dhat[idx]
        return y, A, F

    idx = torch.arange(B, device=device)
    x = x0
    # initial scale and growth factor: ell = h_K(x0) so that t = O(1)
    _, _, si, _ = body_terms(V_i, p_i, R_i, x, 1.0, False)
    _, _, sj, _ = body_terms(V_j, p_j, R_j, x, -1.0, False)
    y0 = si - sj
    ell = torch.clamp(_dot(x, y0), min=torch.finfo(dtype).tiny)
    ytil = y0 / ell.unsqueeze(-1)
    t = torch.clamp(-_dot(ytil, dhat) / _dot(ytil, ytil), min=eps)
    y, A, F = evaluate(idx, x, t, ell)
    fn2 = _dot(F, F)
    delta = torch.full((B,), 0.5, dtype=dtype, device=device)

    # MINPACK-style step test: a full Newton step below ``step_tol`` at a small residual
    # means the iterate is as exact as the floating-point conditioning allows.
    step_tol = tolerance(dtype, "step")
    small_newton = torch.zeros(B, dtype=torch.bool, device=device)
    for it in range(max_iterations + 1):
        res = fn2.sqrt()
        done = ((res <= tol) | (small_newton & (res <= _STEP_RESIDUAL_FACTOR * tol))) & (t > 0)
        finished = done | (it == max_iterations) | (delta < 10 * eps) | ~torch.isfinite(fn2)
        if bool(finished.any()):
            f_idx = idx[finished]
            out_x[f_idx] = x[finished]
            out_sig[f_idx] = t[finished] / ell[finished]
            out_res[f_idx] = res[finished]
            out_conv[f_idx] = done[finished]
            out_it[f_idx] = it
            keep = ~finished
            if not bool(keep.any()):
                break
            idx, x, t, ell, y, A, F, fn2, delta = (
                v[keep] for v in (idx, x, t, ell, y, A, F, fn2, delta))
            small_newton = small_newton[keep]

        # --- dogleg step for the model |F + J p|^2 ----------------------------------------
        Ainv, det = bordered_inverse(A, x)
        dxN, dtN = newton_direction(Ainv, x, y, F)
        gx = _mv(A, F)  # J^T F (the F2 block is zero after projection)
        gt = _dot(y, F)
        Jg_top = _mv(A, gx) + y * gt.unsqueeze(-1)
        Jg_bot = 2.0 * _dot(x, gx)
        g2 = _dot(gx, gx) + gt * gt
        Jg2 = _dot(Jg_top, Jg_top) + Jg_bot * Jg_bot
        alpha = g2 / torch.clamp(Jg2, min=torch.finfo(dtype).tiny)
        gnorm = torch.sqrt(g2)
        nC = alpha * gnorm
        nN = torch.sqrt(_dot(dxN, dxN) + dtN * dtN)
        newton_ok = torch.isfinite(nN) & (det > 0)
        use_newton = newton_ok & (nN <= delta)
        small_newton = use_newton & (nN <= step_tol)
        use_sd = ~use_newton & ((nC >= delta) | ~newton_ok)
        # steepest descent clipped to the trust region (or the full Cauchy step)
        sd_scale = torch.where(nC >= delta, delta / torch.clamp(gnorm, min=torch.finfo(dtype).tiny),
                               alpha)
        # dogleg segment from Cauchy point to Newton point, |pC + tau (pN - pC)| = delta
        pCx, pCt = -alpha.unsqueeze(-1) * gx, -alpha * gt
        ddx = torch.where(newton_ok.unsqueeze(-1), dxN, torch.zeros_like(dxN)) - pCx
        ddt = torch.where(newton_ok, dtN, torch.zeros_like(dtN)) - pCt
        qa = _dot(ddx, ddx) + ddt * ddt
        qb = 2.0 * (_dot(pCx, ddx) + pCt * ddt)
        qc = _dot(pCx, pCx) + pCt * pCt - delta * delta
        disc = torch.clamp(qb * qb - 4 * qa * qc, min=0.0)
        tau = torch.clamp((-qb + disc.sqrt()) / torch.clamp(2 * qa, min=torch.finfo(dtype).tiny),
                          0.0, 1.0)
        px = torch.where(use_newton.unsqueeze(-1), dxN,
                         torch.where(use_sd.unsqueeze(-1), -sd_scale.unsqueeze(-1) * gx,
                                     pCx + tau.unsqueeze(-1) * ddx))
        pt = torch.where(use_newton, dtN, torch.where(use_sd, -sd_scale * gt, pCt + tau * ddt))
        px = torch.nan_to_num(px)
        pt = torch.nan_to_num(pt)
        step = torch.sqrt(_dot(px, px) + pt * pt)

        model_top = F + _mv(A, px) + y * pt.unsqueeze(-1)
        model_bot = 2.0 * _dot(x, px)
        pred = fn2 - (_dot(model_top, model_top) + model_bot * model_bot)

        # --- trial point (projected), evaluated with Hessians so accepted steps reuse them -
        xt = x + px
        xt = xt / torch.clamp(xt.norm(dim=-1, keepdim=True), min=torch.finfo(dtype).tiny)
        tt = t + pt
        yt, At, Ft = evaluate(idx, xt, tt, ell)
        fn2t = _dot(Ft, Ft)
        rho = (fn2 - fn2t) / torch.clamp(pred, min=torch.finfo(dtype).tiny)
        ok = torch.isfinite(fn2t) & (tt > 0)
        rho = torch.where(ok, rho, torch.full_like(rho, -1.0))
        accept = rho > _ETA
        delta = torch.where(rho < 0.25, 0.25 * step,
                            torch.where((rho > 0.75) & (step >= 0.99 * delta),
                                        torch.clamp(2 * delta, max=_DELTA_MAX), delta))
        a1 = accept.unsqueeze(-1)
        x = torch.where(a1, xt, x)
        t = torch.where(accept, tt, t)
        y = torch.where(a1, yt, y)
        F = torch.where(a1, Ft, F)
        A = torch.where(a1.unsqueeze(-1), At, A)
        fn2 = torch.where(accept, fn2t, fn2)

    return SolveResult(out_x, out_sig, out_it, out_res, out_conv)


def solution_terms(R_i, V_i, p_i, R_j, V_j, p_j, x, sig):
    """Support terms and the bordered inverse at a solution, for the implicit derivatives.

    Returns (T_i, xl_i, T_j, xl_j, y, Ainv) where ``y = R_i s_i - R_j s_j`` and ``Ainv`` is
    ``A_hat^{-1}`` of ``J = [[sig (H_i + H_j), y], [2 x^T, 0]]`` in the variables (x, sig).
    """
    T_i, xl_i, si, Hi = body_terms(V_i, p_i, R_i, x, 1.0, True)
    T_j, xl_j, sj, Hj = body_terms(V_j, p_j, R_j, x, -1.0, True)
    A = sig[:, None, None] * (Hi + Hj)
    Ainv, _ = bordered_inverse(A, x)
    return T_i, xl_i, T_j, xl_j, si - sj, Ainv


__all__ += ["solution_terms", "SupportTerms"]

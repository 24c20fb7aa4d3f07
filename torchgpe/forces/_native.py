"""The native backend of the contact-force SOCP: solvers and implicit derivatives.

On CPU the solve is the compiled primal-dual interior-point kernel (``_socp_kernel.c``,
via ``_ckernel``); this module holds its PyTorch counterpart (a batched log-barrier Newton
solver, for other devices and for machines without a C compiler), the implicit derivatives
shared by both, and the autograd Function :class:`NativeForces`.

After the change of variables ``g_k = (mu f_n, f_t1, f_t2)`` every friction cone is the
standard second-order cone ``g0 >= ||(g1, g2)||``, and eq. 10 (with the quadratic penalty
form of the complementarity constraint) reads::

    min_g  1/2 g^T Q g - c^T g + tau * sum_k phi(g_k),   phi(g) = -log(g0^2 - g1^2 - g2^2)

``tau = 0`` is the exact SOCP; the barrier method follows the central path from a large
``tau`` down to ``tau_final`` (a duality gap of ``2 m tau``). A positive ``smoothing``
stops the path there on purpose: the solution is then a smooth function of the data
(the "smoothed friction cone" of the paper, Sec. IV-B.2).

The derivatives come from the optimality condition ``Q g - c + tau grad phi(g) = 0``::

    H dg = dc - dQ g,   H = Q + tau hess phi(g)

so ``g_bar -> c_bar = H^{-1} g_bar``, ``Q_bar = -c_bar g^T``. ``H`` is solved through a
well-conditioned augmented system (:func:`sensitivity_solve`): next to a cone's boundary
``H`` itself has a condition number of order ``1/tau``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from . import _ckernel

_WARM_BUDGET = 8  # Newton steps a warm start gets at the final barrier weight
# barrier weight, relative to the problem's scale, of the central point that stands for the
# exact SOCP in the compiled kernel (solution and derivatives within O(1e-12) of the SOCP's)
_EXACT_TAU = 1e-12

__all__ = ["BarrierResult", "barrier_solve", "NativeForces", "central_dual", "sensitivity_solve"]


class BarrierResult(NamedTuple):
    g: torch.Tensor  # (B, 3m)
    g_diff: torch.Tensor  # (B, 3m) the centred point used for the derivatives
    tau: torch.Tensor  # (B,) its barrier weight
    iterations: torch.Tensor  # (B,) Newton steps
    converged: torch.Tensor  # (B,) bool


def _cone_parts(g):
    B, n = g.shape
    G = g.reshape(B, n // 3, 3)
    return G[..., 0], G[..., 1:]


def _barrier_terms(g, need_hessian: bool):
    """phi, grad phi (B, 3m) and the block-diagonal hess phi (B, m, 3, 3) of all cones."""
    g0, g1 = _cone_parts(g)
    delta = g0 * g0 - (g1 * g1).sum(-1)  # (B, m)
    Jg = torch.cat((g0.unsqueeze(-1), -g1), -1)  # (B, m, 3)
    phi = -torch.log(delta).sum(-1)
    grad = (-2.0 / delta).unsqueeze(-1) * Jg
    hess = None
    if need_hessian:
        J = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=g.dtype, device=g.device))
        hess = (2.0 / delta)[..., None, None] * J + (4.0 / delta ** 2)[..., None, None] * (
            Jg.unsqueeze(-1) * Jg.unsqueeze(-2))
    return phi, grad.reshape(g.shape), hess, delta


def _block_diag(blocks):
    """(B, m, 3, 3) blocks -> (B, 3m, 3m)."""
    B, m = blocks.shape[:2]
    out = blocks.new_zeros(B, m, 3, m, 3)
    idx = torch.arange(m, device=blocks.device)
    out[:, idx, :, idx, :] = blocks.transpose(0, 1)
    return out.reshape(B, 3 * m, 3 * m)


def _max_step(g, dg):
    """Largest alpha in (0, inf] keeping g + alpha dg in every cone, per element (B,)."""
    g0, g1 = _cone_parts(g)
    d0, d1 = _cone_parts(dg)
    # (g0 + a d0)^2 - |g1 + a d1|^2 = 0 and g0 + a d0 >= 0
    a = d0 * d0 - (d1 * d1).sum(-1)
    b = 2 * (g0 * d0 - (g1 * d1).sum(-1))
    c = g0 * g0 - (g1 * g1).sum(-1)
    disc = b * b - 4 * a * c
    sq = torch.sqrt(torch.clamp(disc, min=0.0))
    inf = torch.full_like(a, float("inf"))
    tiny = torch.finfo(g.dtype).tiny
    # the smallest positive root of a t^2 + b t + c (c > 0 inside the cone)
    r1 = torch.where(a.abs() > tiny, (-b - sq) / (2 * a), -c / torch.where(b.abs() > tiny, b, -inf))
    r2 = torch.where(a.abs() > tiny, (-b + sq) / (2 * a), inf)
    cand = torch.stack((r1, r2), -1)
    cand = torch.where((cand > 0) & torch.isfinite(cand), cand, inf.unsqueeze(-1))
    root = torch.where(disc >= 0, cand.min(-1).values, inf)
    # also keep g0 + a d0 > 0 (the roots above may belong to the negative cone)
    neg = torch.where(d0 < 0, -g0 / d0, inf)
    return torch.minimum(root, neg).min(-1).values


@torch.no_grad()
def barrier_solve(Q, c, *, tau_final: float, smoothing: float = 0.0, max_newton: int = 200,
                  tau_factor: float = 0.01, newton_tol: float = 1e-4,
                  final_tol: float = 1e-13, diff_tau: float = 1e-10,
                  initial: torch.Tensor | None = None) -> BarrierResult:
    """Solve ``min 1/2 g^T Q g - c^T g + tau phi(g)`` along ``tau -> tau_end``.

    Args:
        Q: (B, 3m, 3m) symmetric positive definite.
        c: (B, 3m).
        tau_final: final barrier weight relative to the problem's scale ``tr(Q)/3m * F^2``
            (force scale ``F = |c| / (tr(Q)/3m)``), used when ``smoothing == 0``.
        smoothing: if positive, the final barrier weight itself (absolute): the problem
            then has this fixed smoothing, independent of the data.
        diff_tau: relative barrier weight of the centred point kept for the derivatives of
            an exact solve (returned as ``g_diff``, ``tau``): at the final weight the
            distance of active cones to their boundary is below float64 resolution, while
            here the sensitivities are accurate and differ from the exact SOCP's by
            O(diff_tau).
        initial: optional (B, 3m) warm start (e.g. the solution of a nearby problem). Where
            it lies strictly inside every cone, Newton starts there at the final barrier
            weight; where that has not converged within 8 steps (a poor warm start) and
            where it is not interior, the cold start is used.
    """
    B, n = c.shape
    m = n // 3
    dtype = c.dtype
    trQ = Q.diagonal(dim1=-2, dim2=-1).sum(-1) / n
    F = torch.clamp(c.norm(dim=-1) / trQ, min=1e-12) + 1e-300  # force scale
    scale = trQ * F * F
    g = torch.zeros_like(c)
    g.view(B, m, 3)[..., 0] = F.unsqueeze(-1)
    tau = scale.clone()  # start on the central path at tau ~ the objective's scale
    tau_end = torch.full_like(scale, smoothing) if smoothing > 0 else tau_final * scale
    tau = torch.maximum(tau, tau_end)
    if initial is not None:
        # pull the start a little into every cone: Newton is slow right at a boundary
        initial = initial.clone()
        initial.view(B, m, 3)[..., 0] += 1e-3 * F.unsqueeze(-1)
        w0, w1 = _cone_parts(initial)
        inside = ((w0 * w0 - (w1 * w1).sum(-1)) > 1e-12 * (F * F).unsqueeze(-1)) & (w0 > 0)
        warm = inside.all(-1) & torch.isfinite(initial).all(-1)
        g_cold, tau_cold = g.clone(), tau.clone()
        g = torch.where(warm.unsqueeze(-1), initial.to(dtype), g)
        tau = torch.where(warm, tau_end, tau)
    tau_diff = torch.maximum(diff_tau * scale, tau_end) if smoothing <= 0 else tau_end
    g_diff = torch.zeros_like(c)
    tau_kept = tau_end.clone()
    kept = torch.zeros(B, dtype=torch.bool, device=c.device)
    it = torch.zeros(B, dtype=torch.int64, device=c.device)
    done = torch.zeros(B, dtype=torch.bool, device=c.device)

    def objective(g, tau):
        phi, _, _, delta = _barrier_terms(g, False)
        val = 0.5 * (g * (Q @ g.unsqueeze(-1)).squeeze(-1)).sum(-1) - (c * g).sum(-1)
        return torch.where((delta > 0).all(-1), val + tau * phi,
                           torch.full_like(val, float("inf")))

    for k in range(max_newton):
        if initial is not None and k == _WARM_BUDGET:
            # a warm start not centred within the budget was a poor one: start it cold
            reset = warm & ~done
            if bool(reset.any()):
                g = torch.where(reset.unsqueeze(-1), g_cold, g)
                tau = torch.where(reset, tau_cold, tau)
                kept = kept & ~reset
        phi, gphi, hphi, _ = _barrier_terms(g, True)
        Qg = (Q @ g.unsqueeze(-1)).squeeze(-1)
        grad = Qg - c + tau.unsqueeze(-1) * gphi
        H = Q + tau[:, None, None] * _block_diag(hphi)
        # Jacobi scaling: cones next to their boundary make H's diagonal span many orders
        # of magnitude, which a plain Cholesky factorisation does not survive
        d = torch.rsqrt(H.diagonal(dim1=-2, dim2=-1))
        Hs = d.unsqueeze(-1) * H * d.unsqueeze(-2)
        L, info = torch.linalg.cholesky_ex(Hs)
        if bool((info != 0).any()):  # lost definiteness to rounding at tiny tau: shift it
            eye = torch.eye(n, dtype=dtype, device=c.device)
            L2, info2 = torch.linalg.cholesky_ex(Hs + 1e-12 * eye)
            L, info = torch.where((info != 0)[:, None, None], L2, L), torch.where(
                info != 0, info2, info)
        dg = -d * torch.cholesky_solve((d * grad).unsqueeze(-1), L).squeeze(-1)
        dec2 = -(grad * dg).sum(-1)  # Newton decrement squared
        max_step = _max_step(g, dg)
        last_stage = tau <= tau_end * (1 + 1e-12)
        # loose centring on the way, tight only where a point is kept (the derivative stage
        # and the last one), where Newton is quadratic
        at_diff = ~kept & (tau <= tau_diff * (1 + 1e-12))
        tight = at_diff | last_stage
        centred = dec2 <= torch.where(tight, final_tol, newton_tol * tau / scale) * scale
        keep_now = centred & at_diff
        # kept points take one more full Newton step: quadratic convergence squares the error
        g_full = torch.where((max_step > 1.0).unsqueeze(-1), g + dg, g)
        g_diff = torch.where(keep_now.unsqueeze(-1), g_full, g_diff)
        tau_kept = torch.where(keep_now, tau, tau_kept)
        kept = kept | keep_now
        newly_done = centred & last_stage & ~done
        g = torch.where(newly_done.unsqueeze(-1), g_full, g)
        done = done | newly_done
        if bool(done.all()):
            break
        # centred but not at the end: shrink tau (long steps along the central path)
        shrink = centred & ~last_stage & ~done
        tau = torch.where(shrink, torch.maximum(tau * tau_factor, tau_end), tau)
        step = ~centred & ~done & (info == 0)
        # damped Newton: feasible step, then backtracking on the barrier objective
        # (g, Qg and max_step are unchanged for the elements that step)
        alpha = torch.clamp(0.99 * max_step, max=1.0)
        f0 = 0.5 * (g * Qg).sum(-1) - (c * g).sum(-1) + tau * phi
        # near the centre the decrease is below the objective's rounding: Newton is in its
        # quadratic region there, so only feasibility is required
        tiny_dec = dec2 <= 1e-9 * scale
        for _ in range(30):
            f_trial = objective(g + alpha.unsqueeze(-1) * dg, tau)
            ok = (f_trial <= f0 - 0.25 * alpha * dec2) | (tiny_dec & torch.isfinite(f_trial))
            if bool((ok | ~step).all()):
                break
            alpha = torch.where(ok | ~step, alpha, 0.5 * alpha)
        g = torch.where(step.unsqueeze(-1), g + alpha.unsqueeze(-1) * dg, g)
        it = it + step.to(torch.int64)
    g_diff = torch.where(kept.unsqueeze(-1), g_diff, g)
    return BarrierResult(g, g_diff, tau_kept, it, done)


def central_dual(g, tau):
    """``z = 2 tau g^-1``, the dual of a barrier solution ``g`` (B, 3m) at weight ``tau`` (B,)."""
    g0, g1 = _cone_parts(g)
    delta = g0 * g0 - (g1 * g1).sum(-1)
    Jg = torch.cat((g0.unsqueeze(-1), -g1), -1)
    return ((2.0 * tau.unsqueeze(-1) / delta).unsqueeze(-1) * Jg).reshape(g.shape)


def sensitivity_solve(Q, g, z, tau, rhs):
    """Solve ``H u = rhs`` with ``H = Q + tau hess phi(g)`` at a central point ``(g, z)``.

    On the central path ``z_k = 2 tau J g_k / delta_k`` (``delta_k = g_k0^2 - |g_k1|^2``), so
    ``hess phi`` is ``a_k diag(-1, 1, 1) + beta_k v_k v_k^T`` with ``a_k = 2 tau / delta_k
    = z_k0 / g_k0``, ``v_k = J g_k / |g_k|`` and ``beta_k = a_k^2 |g_k|^2 / tau``, of order
    ``lambda^2 / tau`` next to a cone's boundary. ``a_k`` is taken from the dual ``z``:
    ``delta_k`` itself is lost to cancellation there at small ``tau``. ``H`` is far too badly
    conditioned to factorise at small ``tau``; splitting the rank-one part off gives the
    equivalent, well-conditioned augmented (KKT-like) system::

        [[M, V], [V^T, -diag(1/beta)]] [u; nu] = [rhs; 0],   M = Q + blockdiag(a_k diag(-1, 1, 1))

    whose limit as ``tau -> 0`` is the sensitivity system of the exact SOCP.
    """
    B, n = g.shape
    m = n // 3
    g0, g1 = _cone_parts(g)
    a = z.view(B, m, 3)[..., 0] / g0  # (B, m)
    Jg = torch.cat((g0.unsqueeze(-1), -g1), -1)  # (B, m, 3)
    nrm2 = (Jg * Jg).sum(-1)
    beta = a * a * nrm2 / tau.unsqueeze(-1)
    v = Jg / nrm2.sqrt().unsqueeze(-1)
    Jd = torch.tensor([-1.0, 1.0, 1.0], dtype=g.dtype, device=g.device)
    M = Q + _block_diag(a[..., None, None] * torch.diag(Jd))
    V = g.new_zeros(B, m, 3, m)
    idx = torch.arange(m, device=g.device)
    V[:, idx, :, idx] = v.transpose(0, 1)
    V = V.reshape(B, n, m)
    K = torch.cat((torch.cat((M, V), -1),
                   torch.cat((V.transpose(-1, -2), torch.diag_embed(-1.0 / beta)), -1)), -2)
    sol = torch.linalg.solve(K, torch.cat((rhs, rhs.new_zeros(B, m)), -1))
    return sol[:, :n]


def _sensitivity(Q, g, z, tau, rhs):
    """:func:`sensitivity_solve`, by the compiled kernel on CPU."""
    if g.device.type == "cpu" and _ckernel.kernel_available():
        return _ckernel.socp_sensitivity(Q, g, z, tau, rhs)
    return sensitivity_solve(Q, g, z, tau, rhs)


def _solve(Q, c, smoothing, max_newton, initial):
    """(g, converged, iterations, g_diff, z_diff, tau) of the barrier problem, no grad."""
    if Q.device.type == "cpu" and _ckernel.kernel_available():
        # the compiled primal-dual solver: one central point, for f and derivatives
        tau = torch.full_like(c[:, 0], smoothing)
        g, z, tau, it, status = _ckernel.socp_solve(
            Q, c, tau, 0.0 if smoothing > 0 else _EXACT_TAU, initial,
            max_iter=max_newton, warm_budget=_WARM_BUDGET)
        return g, status == 1, it, g, z, tau
    res = barrier_solve(Q, c, tau_final=1e-13, smoothing=smoothing, max_newton=max_newton,
                        initial=initial)
    return (res.g, res.converged, res.iterations, res.g_diff,
            central_dual(res.g_diff, res.tau), res.tau)


class NativeForces(torch.autograd.Function):
    """Forces ``f*(P, gamma, w)`` of eq. 10 in the cone variables ``g = D f``, differentiated
    implicitly (module docstring).

    With ``Ps = P D^-1`` the problem is ``Q = Ps^T Ps + diag(w D^-2)``, ``c = Ps^T gamma``,
    and ``f = D^-1 g``. The backward and forward-mode rules go straight from ``f_bar`` to
    ``P_bar, gamma_bar, w_bar`` (``u = D^-1 H^-1 D^-1 f_bar``)::

        gamma_bar = P u,   P_bar = gamma u^T - P (u f^T + f u^T),   w_bar = -u * f

    Inputs ``P (B, n, 3m)``, ``gamma (B, n)``, ``w (B, 3m)`` (per force component), then
    ``D_inv (3m,)``, ``smoothing``, ``max_newton`` and an optional warm start ``initial
    (B, 3m)`` in the cone variables (none of them differentiated). Outputs ``f (B, 3m)``,
    then non-differentiable ``converged (B,)`` and the iteration counts (B,).

    On CPU the compiled primal-dual kernel (``_socp_kernel.c``) solves for one central
    point, at ``smoothing`` or, for the exact SOCP, at ``_EXACT_TAU`` relative to the
    problem's scale, which serves for both the solution and its derivatives. Elsewhere (or
    without a C compiler) the pure-PyTorch barrier method above runs. The barrier weight of
    an exact solve scales with the data; the derivatives hold it fixed, which is the
    ``tau -> 0`` limit that approximates the exact SOCP's derivative.
    """

    @staticmethod
    def forward(P, gamma, w, D_inv, smoothing, max_newton, initial=None):
        Ps = P * D_inv
        Q = Ps.transpose(-1, -2) @ Ps + torch.diag_embed(w * (D_inv * D_inv))
        c = (gamma.unsqueeze(-2) @ Ps).squeeze(-2)
        g, conv, it, g_diff, z_diff, tau = _solve(Q, c, smoothing, max_newton, initial)
        return g * D_inv, conv, it, Q, g_diff * D_inv, z_diff, tau

    @staticmethod
    def setup_context(ctx, inputs, output):
        P, gamma, _, D_inv = inputs[:4]
        _, conv, it, Q, f_diff, z_diff, tau = output
        ctx.mark_non_differentiable(conv, it, Q, f_diff, z_diff, tau)
        saved = (P, gamma, D_inv, Q, f_diff, z_diff, conv, tau)
        ctx.save_for_backward(*saved)
        ctx.save_for_forward(*saved)

    @staticmethod
    def _u(ctx, rhs):
        """``D^-1 H^-1 rhs`` at the derivative point, zero where the solve failed."""
        _, _, D_inv, Q, f, z, conv, tau = ctx.saved_tensors
        u = _sensitivity(Q, f / D_inv, z, tau, rhs)
        return torch.where(conv.unsqueeze(-1), u * D_inv, torch.zeros_like(u))

    @staticmethod
    def backward(ctx, f_bar, *unused):
        P, gamma, D_inv, _, f, _, _, _ = ctx.saved_tensors
        u = NativeForces._u(ctx, f_bar * D_inv)
        gamma_bar = (P @ u.unsqueeze(-1)).squeeze(-1)
        Pu, Pf = P @ u.unsqueeze(-1), P @ f.unsqueeze(-1)  # (B, n, 1)
        P_bar = (gamma.unsqueeze(-1) - Pf) * u.unsqueeze(-2) - Pu * f.unsqueeze(-2)
        return P_bar, gamma_bar, -u * f, None, None, None, None

    @staticmethod
    def jvp(ctx, dP, dgamma, dw, *unused):
        P, gamma, D_inv, _, f, _, _, _ = ctx.saved_tensors
        # rhs = D^-1 [dP^T (gamma - P f) + P^T (dgamma - dP f) - dw * f]
        r = torch.zeros_like(gamma)
        rhs = torch.zeros_like(f)
        if dP is not None:
            res = gamma - (P @ f.unsqueeze(-1)).squeeze(-1)
            rhs = rhs + (res.unsqueeze(-2) @ dP).squeeze(-2)
            r = r - (dP @ f.unsqueeze(-1)).squeeze(-1)
        if dgamma is not None:
            r = r + dgamma
        rhs = rhs + (r.unsqueeze(-2) @ P).squeeze(-2)
        if dw is not None:
            rhs = rhs - dw * f
        return NativeForces._u(ctx, rhs * D_inv), None, None, None, None, None, None

"""The native backend of the contact-force SOCP: the solve and its implicit derivatives.

After the change of variables ``g_k = (mu f_n, f_t1, f_t2)`` every friction cone is the
standard second-order cone ``g0 >= ||(g1, g2)||``, and eq. 10 (with the quadratic penalty
form of the complementarity constraint) reads::

    min_g  1/2 g^T Q g - c^T g + tau * sum_k phi(g_k),   phi(g) = -log(g0^2 - g1^2 - g2^2)

``tau = 0`` is the exact SOCP. The solver is a primal-dual interior-point method that
finds one point ``(g, z)`` of the central path (``Q g - c = z``, ``g_k o z_k = 2 tau e``):
at ``tau = smoothing``, the smoothed friction cone of the paper (Sec. IV-B.2), whose
solution is a smooth function of the data; or, for the exact SOCP, at ``tau = _EXACT_TAU``
times the problem's scale, a duality gap of ``2 m tau``. On CPU it runs as the compiled
kernel ``_socp_kernel.c`` (the ops ``torchgpe::socp_solve`` and ``torchgpe::socp_sensitivity``
of :mod:`torchgpe.ops.forces`), elsewhere (or without the built kernel) as its
PyTorch twin ``_pdip.pdip_solve``; both are tested against each other.

The derivatives come from the optimality condition ``Q g - c + tau grad phi(g) = 0``::

    H dg = dc - dQ g,   H = Q + tau hess phi(g)

so ``g_bar -> c_bar = H^{-1} g_bar``, ``Q_bar = -c_bar g^T``. ``H`` is solved through a
well-conditioned augmented system (:func:`sensitivity_solve`): next to a cone's boundary
``H`` itself has a condition number of order ``1/tau``.
"""

from __future__ import annotations

import torch

from .._status import SolverStatus
from .._validation import all_true
from .. import ops
from ._pdip import TOLERANCES, add_block_diagonal, pdip_solve

_WARM_BUDGET = 8  # iterations a warm start gets before it restarts cold
# barrier weight, relative to the problem's scale, of the central point that stands for the
# exact SOCP (solution and derivatives within O(1e-12) of the SOCP's)
_EXACT_TAU = 1e-12

__all__ = ["ForceSolveError", "NativeForces", "kernel_available", "kernel_solve",
           "sensitivity_solve"]
_TOLERANCES = [float(v) for v in TOLERANCES]
_CONVERGED = int(SolverStatus.CONVERGED)  # (a plain int: graph capture compares with it)


def kernel_available() -> bool:
    """Whether the force solve and its sensitivity run on the compiled CPU kernel."""
    return ops.kernels_available()


def kernel_solve(Q, c, tau, tau_rel: float = 0.0, initial=None, *, max_iter: int,
                 warm_budget: int):
    """The central point by the op ``torchgpe::socp_solve`` (the compiled kernel on the
    CPU), with the signature of its PyTorch twin :func:`~torchgpe.forces._pdip.pdip_solve`."""
    return ops.forces.socp_solve(Q, c, tau, tau_rel, initial, max_iter=max_iter,
                                 warm_budget=warm_budget, tolerances=_TOLERANCES)


def _socp_solve_twin(Q, c, tau, tau_rel, initial, max_iter, warm_budget, tolerances):
    return pdip_solve(Q, c, tau, tau_rel, initial, max_iter=max_iter, warm_budget=warm_budget)


def _socp_sensitivity_twin(Q, g, z, tau, rhs):
    u, singular = sensitivity_solve(Q, g, z, tau, rhs)
    return torch.where(singular.unsqueeze(-1), torch.full_like(u, float("nan")), u)


class ForceSolveError(RuntimeError):
    """A force solve did not converge (raised instead of returning NaN or a wrong answer)."""


def _cone_parts(g):
    B, n = g.shape
    G = g.reshape(B, n // 3, 3)
    return G[..., 0], G[..., 1:]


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
    M = add_block_diagonal(Q, a[..., None, None] * torch.diag(Jd))
    V = g.new_zeros(B, m, 3, m)
    idx = torch.arange(m, device=g.device)
    V[:, idx, :, idx] = v.transpose(0, 1)
    V = V.reshape(B, n, m)
    K = torch.cat((torch.cat((M, V), -1),
                   torch.cat((V.transpose(-1, -2), torch.diag_embed(-1.0 / beta)), -1)), -2)
    sol, info = torch.linalg.solve_ex(K, torch.cat((rhs, rhs.new_zeros(B, m)), -1))
    return sol[:, :n], (info != 0) | ~torch.isfinite(sol).all(-1)


def _wrapped(t) -> bool:
    """Whether ``t`` is a functorch tensor (batched under vmap, or a grad wrapper)."""
    try:
        return torch._C._functorch.is_functorch_wrapped_tensor(t)
    except AttributeError:  # pragma: no cover - older torch
        return False


def _sensitivity(Q, g, z, tau, rhs):
    """:func:`sensitivity_solve` by the op ``torchgpe::socp_sensitivity`` on the CPU (its
    compiled kernel, or its twin without the kernels); both raise on a singular system
    rather than hand back NaN derivatives."""
    if g.device.type == "cpu" and (torch.compiler.is_compiling() or not any(
            _wrapped(t) for t in (Q, g, z, tau, rhs))):
        u = ops.forces.socp_sensitivity(Q.detach(), g.detach(), z.detach(), tau.detach(),
                                        rhs.detach())
        singular = ~torch.isfinite(u).all(-1)
    else:  # (other devices and vmap / jacrev / jacfwd: the twin itself, which autograd
        # records, so that a backward differentiated again stays exact there)
        u, singular = sensitivity_solve(Q, g, z, tau, rhs)
    if not all_true(~singular):
        raise ForceSolveError(
            f"the force solve's sensitivity system is singular for {int(singular.sum())} of "
            f"{singular.numel()} problems: their derivatives do not exist")
    return u


def _solve(Q, c, smoothing, max_newton, initial):
    """(g, status, iterations, z, tau): one central point, for f and the derivatives;
    ``status`` a (B,) int64 :class:`~torchgpe.SolverStatus`."""
    tau = torch.full_like(c[:, 0], smoothing)  # (the op: C on the CPU, else the twin)
    g, z, tau, it, status = kernel_solve(Q, c, tau, 0.0 if smoothing > 0 else _EXACT_TAU,
                                         initial, max_iter=max_newton,
                                         warm_budget=_WARM_BUDGET)
    return g, status, it, z, tau


def _implicit_u(D_inv, Q, f, z, conv, tau, rhs):
    """``D^-1 H^-1 rhs`` at the derivative point ``(g = D f, z)``, zero where the solve
    failed."""
    g = f / D_inv
    if torch.compiler.is_compiling():  # no data-dependent branch in a captured graph
        keep = conv.unsqueeze(-1)
        one = torch.ones_like(g)
        u = _sensitivity(Q, torch.where(keep, g, one), z.where(keep, one), tau, rhs)
        return torch.where(keep, u, torch.zeros_like(u)) * D_inv
    if bool(conv.all()):
        u = _sensitivity(Q, g, z, tau, rhs)
        return u * D_inv
    u = torch.zeros_like(rhs)  # failed problems (flagged) have no central point: zero
    idx = conv.nonzero().squeeze(-1)
    if idx.numel():
        u[idx] = _sensitivity(Q[idx], g[idx], z[idx], tau[idx], rhs[idx])
    return u * D_inv


class NativeForces(torch.autograd.Function):
    """Forces ``f*(P, gamma, w)`` of eq. 10 in the cone variables ``g = D f``, differentiated
    implicitly (module docstring).

    With ``Ps = P D^-1`` the problem is ``Q = Ps^T Ps + diag(w D^-2)``, ``c = Ps^T gamma``,
    and ``f = D^-1 g``. The backward and forward-mode rules go straight from ``f_bar`` to
    ``P_bar, gamma_bar, w_bar`` (``u = D^-1 H^-1 D^-1 f_bar``)::

        gamma_bar = P u,   P_bar = gamma u^T - P (u f^T + f u^T),   w_bar = -u * f

    Inputs ``P (B, n, 3m)``, ``gamma (B, n)``, ``w (B, 3m)`` (per force component), then
    ``D_inv (3m,)``, ``smoothing``, ``max_newton`` and an optional warm start ``initial
    (B, 3m)`` in the cone variables (none of them differentiated). Outputs ``f (B, 3m)``
    (zero, with zero derivatives, where the solve failed), then non-differentiable
    ``status (B,)`` (:class:`~torchgpe.SolverStatus`), the iteration counts (B,), and the
    ``Q``, dual ``z`` and barrier weight ``tau`` that the derivatives use.

    One central point (module docstring) serves for both the solution and its derivatives.
    The barrier weight of an exact solve scales with the data; the derivatives hold it
    fixed, which is the ``tau -> 0`` limit that approximates the exact SOCP's derivative.
    """

    @staticmethod
    def forward(P, gamma, w, D_inv, smoothing, max_newton, initial=None):
        Ps = P * D_inv
        Q = Ps.transpose(-1, -2) @ Ps + torch.diag_embed(w * (D_inv * D_inv))
        c = (gamma.unsqueeze(-2) @ Ps).squeeze(-2)
        g, status, it, z, tau = _solve(Q, c, smoothing, max_newton, initial)
        conv = (status == _CONVERGED).unsqueeze(-1)
        return torch.where(conv, g * D_inv, torch.zeros_like(g)), status, it, Q, z, tau

    @staticmethod
    def vmap(info, in_dims, P, gamma, w, D_inv, smoothing, max_newton, initial=None):
        # fold the vmapped dimension into the batch (every problem is independent)
        S = info.batch_size
        B = next(t.shape[1 if d is not None else 0] for t, d in
                 ((P, in_dims[0]), (gamma, in_dims[1]), (w, in_dims[2])))

        def fold(t, d):
            if t is None:
                return None
            t = t.movedim(d, 0) if d is not None else t.unsqueeze(0).expand((S,) + t.shape)
            return t.reshape((S * B,) + t.shape[2:])

        D = D_inv if in_dims[3] is None else D_inv.movedim(in_dims[3], 0)[0]
        outs = NativeForces.apply(fold(P, in_dims[0]), fold(gamma, in_dims[1]),
                                  fold(w, in_dims[2]), D, smoothing, max_newton,
                                  fold(initial, in_dims[6] if len(in_dims) > 6 else None))
        return tuple(o.reshape((S, B) + o.shape[1:]) for o in outs), (0,) * len(outs)

    @staticmethod
    def setup_context(ctx, inputs, output):
        P, gamma, _, D_inv = inputs[:4]
        f, status, it, Q, z, tau = output
        conv = status == _CONVERGED
        ctx.mark_non_differentiable(status, it, Q, z, tau)
        saved = (P, gamma, D_inv, Q, f, z, conv, tau)
        ctx.save_for_backward(*saved)
        ctx.save_for_forward(*saved)

    @staticmethod
    def backward(ctx, f_bar, *unused):
        P, gamma, D_inv, Q, f, z, conv, tau = ctx.saved_tensors
        u = _implicit_u(D_inv, Q, f, z, conv, tau, f_bar * D_inv)
        Pu, Pf = P @ u.unsqueeze(-1), P @ f.unsqueeze(-1)  # (B, n, 1)
        P_bar = (gamma.unsqueeze(-1) - Pf) * u.unsqueeze(-2) - Pu * f.unsqueeze(-2)
        return P_bar, Pu.squeeze(-1), -u * f, None, None, None, None

    @staticmethod
    def jvp(ctx, dP, dgamma, dw, *unused):
        P, gamma, D_inv, Q, f, z, conv, tau = ctx.saved_tensors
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
        return (_implicit_u(D_inv, Q, f, z, conv, tau, rhs * D_inv),
                None, None, None, None, None)


class _TracedNativeForces(torch.autograd.Function):
    """:class:`NativeForces` for ``torch.compile``: the same forward and backward, without
    the forward-mode and vmap rules, which graph capture does not take (neither is in
    effect while a graph is captured)."""

    forward = staticmethod(NativeForces.forward)
    setup_context = staticmethod(NativeForces.setup_context)
    backward = staticmethod(NativeForces.backward)


def native_forces(*args):
    """``NativeForces.apply(*args)``, or its traceable twin while ``torch.compile``
    captures a graph."""
    if torch.compiler.is_compiling():
        return _TracedNativeForces.apply(*args)
    return NativeForces.apply(*args)


# the PyTorch twins: the ops' implementations off the CPU, and on it without the kernels
ops.register_twin("torchgpe::socp_solve", _socp_solve_twin)
ops.register_twin("torchgpe::socp_sensitivity", _socp_sensitivity_twin)

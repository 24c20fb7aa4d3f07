"""Kernels for the prescribed support function (paper eq. 4-5) and its derivatives.

All kernels work on a fixed rank: directions ``x (B x 3)``, vertices ``V (n x 3)`` shared by
the batch or ``V (B x n x 3)`` per element, exponents ``p (B,)`` or ``p (1,)``.
Vertices are *centred*: the origin must lie strictly inside their hull.

Notation (per element, ``a_k = max(v_k . x, 0)``)::

    h   = (sum_k a_k^p)^(1/p)               support value            (eq. 4)
    u_k = a_k / h  in [0, 1]
    w_k = u_k^(p-1),  s = sum_k w_k v_k     support point  s = dh/dx  (eq. 5)
    e_k = u_k^(p-2)
    H   = ds/dx = (p-1)/h (sum_k e_k v_k v_k^T - s s^T)     (symmetric, H x = 0)

``h`` is computed as ``M * (sum_k (a_k/M)^p)^(1/p)`` with ``M = max_k a_k``, so nothing
overflows for large ``p``. Inactive vertices (``a_k = 0``) are masked with the "double
``where``" pattern so that autograd through these formulas stays finite (no ``0 * inf``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["SupportTerms", "support_terms", "support_vjp_params", "support_jvp_params"]


class SupportTerms(NamedTuple):
    """Support function value and intermediates at a batch of (local) directions."""

    h: torch.Tensor  # (B,)
    s: torch.Tensor  # (B, 3)
    H: torch.Tensor | None  # (B, 3, 3) or None
    w: torch.Tensor  # (B, n)   u^(p-1)
    e: torch.Tensor  # (B, n)   u^(p-2), zero for inactive vertices
    lu: torch.Tensor  # (B, n)  log u, finite (arbitrary) for inactive vertices


def _dots(V: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``v_k . x`` for every vertex: (B, n)."""
    if V.ndim == 2:
        return x @ V.transpose(0, 1)
    return torch.bmm(V, x.unsqueeze(-1)).squeeze(-1)


def _weighted_sum(weights: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
    """``sum_k weights_k v_k``: (B, 3)."""
    if V.ndim == 2:
        return weights @ V
    return torch.bmm(weights.unsqueeze(-2), V).squeeze(-2)


def _weighted_outer(weights: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
    """``sum_k weights_k v_k v_k^T``: (B, 3, 3)."""
    if V.ndim == 2:
        outer = (V.unsqueeze(-1) * V.unsqueeze(-2)).reshape(V.shape[0], 9)
        return (weights @ outer).reshape(-1, 3, 3)
    return torch.bmm(V.transpose(1, 2) * weights.unsqueeze(-2), V)


def support_terms(V: torch.Tensor, p: torch.Tensor, x: torch.Tensor,
                  hessian: bool = False) -> SupportTerms:
    """Evaluate ``h``, ``s`` (and ``H``) of the centred body ``V`` at directions ``x``.

    Args:
        V: vertices, (n x 3) shared or (B x n x 3).
        p: exponents, (B,) or (1,).
        x: directions, (B x 3), nonzero.
        hessian: also return ``H = ds/dx``.
    """
    ax = _dots(V, x)
    active = ax > 0
    la = torch.log(torch.where(active, ax, torch.ones_like(ax)))
    neg_inf = torch.full_like(la, float("-inf"))
    lM = torch.where(active, la, neg_inf).amax(-1, keepdim=True)
    la = torch.where(active, la, lM)  # finite stand-in, masked out below
    pp = p.unsqueeze(-1)
    r_p = torch.where(active, torch.exp(pp * (la - lM)), torch.zeros_like(la))
    lh = lM + torch.log(r_p.sum(-1, keepdim=True)) / pp
    lu = la - lh
    e = torch.where(active, torch.exp((pp - 2.0) * lu), torch.zeros_like(lu))
    w = e * torch.exp(lu)
    s = _weighted_sum(w, V)
    h = torch.exp(lh.squeeze(-1))
    H = None
    if hessian:
        H = ((p - 1.0) / h)[:, None, None] * (
            _weighted_outer(e, V) - s.unsqueeze(-1) * s.unsqueeze(-2))
    return SupportTerms(h, s, H, w, e, lu)


def _reduce_to(t: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Sum a (B, ...) gradient down to a broadcast input of leading size 1 (or no batch)."""
    if t.shape == shape:
        return t
    return t.sum(0).reshape(shape)


def support_vjp_params(V: torch.Tensor, p: torch.Tensor, x: torch.Tensor, T: SupportTerms,
                       g: torch.Tensor, need_V: bool = True, need_p: bool = True):
    """Vector-Jacobian product of ``s(x; V, p)`` with cotangent ``g (B x 3)``, w.r.t. V and p.

    With ``q_k = (p-1) e_k / h``::

        dL/dv_k = [q_k (v_k . g) - (p-1)(s . g) w_k / h] x + w_k g
        dL/dp   = g . m - (p-1)/p * L * (g . s),  m = sum_k w_k log(u_k) v_k,
                                                  L = sum_k u_k^p log(u_k)

    Returns gradients shaped like ``V`` and ``p`` (batch-summed for shared inputs).
    """
    gV = gp = None
    pm1 = p - 1.0
    sg = (T.s * g).sum(-1)
    if need_V:
        vg = _dots(V, g)
        coef = (pm1 / T.h).unsqueeze(-1) * (T.e * vg - sg.unsqueeze(-1) * T.w)
        if V.ndim == 2:
            gV = coef.transpose(0, 1) @ x + T.w.transpose(0, 1) @ g
        else:
            gV = coef.unsqueeze(-1) * x.unsqueeze(-2) + T.w.unsqueeze(-1) * g.unsqueeze(-2)
    if need_p:
        wl = T.w * T.lu  # zero for inactive vertices since w = 0 there
        m = _weighted_sum(wl, V)
        L = (wl * torch.exp(T.lu)).sum(-1)
        gp = (g * m).sum(-1) - pm1 / p * L * sg
        gp = _reduce_to(gp, p.shape)
    return gV, gp


def support_jvp_params(V: torch.Tensor, p: torch.Tensor, x: torch.Tensor, T: SupportTerms,
                       dV: torch.Tensor | None, dp: torch.Tensor | None) -> torch.Tensor | None:
    """Jacobian-vector product of ``s(x; V, p)`` for tangents ``dV`` and ``dp``: (B x 3).

    The transpose of :func:`support_vjp_params`::

        ds = sum_k q_k (dv_k . x) v_k - (p-1)/h s sum_k w_k (dv_k . x) + sum_k w_k dv_k
             + dp [m - (p-1)/p L s]
    """
    out = None
    pm1 = p - 1.0
    if dV is not None:
        dvx = _dots(dV, x)
        q = (pm1 / T.h).unsqueeze(-1) * T.e
        out = (_weighted_sum(q * dvx, V)
               - ((pm1 / T.h) * (T.w * dvx).sum(-1)).unsqueeze(-1) * T.s
               + _weighted_sum(T.w, dV))
    if dp is not None:
        wl = T.w * T.lu
        m = _weighted_sum(wl, V)
        L = (wl * torch.exp(T.lu)).sum(-1)
        term = dp.unsqueeze(-1) * (m - (pm1 / p * L).unsqueeze(-1) * T.s)
        out = term if out is None else out + term
    return out

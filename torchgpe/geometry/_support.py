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
overflows for large ``p``. Inactive vertices (``a_k = 0``) get finite stand-in values that
are then masked out, so that autograd through these formulas stays finite (no ``0 * inf``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["SupportTerms", "support_terms", "support_vjp_params", "support_jvp_params"]


class SupportTerms(NamedTuple):
    """Support function value and intermediates at a batch of (local) directions.

    Per-vertex fields are vertex-major (n x B): reductions over vertices and the products
    with shared (n x 3) vertices are then long contiguous loops / plain GEMMs.
    """

    h: torch.Tensor  # (B,)
    s: torch.Tensor  # (B, 3)
    H: torch.Tensor | None  # (B, 3, 3) or None
    w: torch.Tensor  # (n, B)  u^(p-1)
    e: torch.Tensor  # (n, B)  u^(p-2), zero for inactive vertices
    lu: torch.Tensor  # (n, B) log u, finite (arbitrary) for inactive vertices


def _dots(V: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``v_k . x`` for every vertex and element: (n, B)."""
    if V.ndim == 2:
        return V @ x.T
    return torch.einsum("bnk,bk->nb", V, x)


def _weighted_sum(weights: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
    """``sum_k weights_k v_k`` for (n x B) weights: (B, 3)."""
    if V.ndim == 2:
        return weights.T @ V
    return torch.einsum("nb,bnk->bk", weights, V)


def _weighted_outer(weights: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
    """``sum_k weights_k v_k v_k^T`` for (n x B) weights: (B, 3, 3)."""
    if V.ndim == 2:
        outer = (V.unsqueeze(-1) * V.unsqueeze(-2)).reshape(V.shape[0], 9)
        return (weights.T @ outer).reshape(-1, 3, 3)
    return torch.bmm(V.transpose(1, 2) * weights.T.unsqueeze(-2), V)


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
    inactive = ax <= 0
    la = torch.log(ax.masked_fill(inactive, 1.0))  # 0 for inactive vertices
    lM = la.masked_fill(inactive, float("-inf")).amax(0)
    la = la + inactive.to(la.dtype) * lM  # finite stand-in (lM), masked out below
    r_p = torch.exp(p * (la - lM)).masked_fill(inactive, 0.0)
    lh = lM + torch.log(r_p.sum(0)) / p
    lu = la - lh
    e = torch.exp((p - 2.0) * lu).masked_fill(inactive, 0.0)
    w = e * torch.exp(lu)
    s = _weighted_sum(w, V)
    h = torch.exp(lh)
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


def _moments_p(V, T: SupportTerms):
    """``m = sum_k w_k log(u_k) v_k`` (B x 3) and ``L = sum_k u_k^p log(u_k)`` (B,)."""
    wl = T.w * T.lu  # zero for inactive vertices since w = 0 there
    return _weighted_sum(wl, V), (wl * torch.exp(T.lu)).sum(0)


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
        coef = (pm1 / T.h) * (T.e * _dots(V, g) - sg * T.w)  # (n, B)
        if V.ndim == 2:
            gV = coef @ x + T.w @ g
        else:
            gV = coef.T.unsqueeze(-1) * x.unsqueeze(-2) + T.w.T.unsqueeze(-1) * g.unsqueeze(-2)
    if need_p:
        m, L = _moments_p(V, T)
        gp = _reduce_to((g * m).sum(-1) - pm1 / p * L * sg, p.shape)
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
        out = ((pm1 / T.h).unsqueeze(-1) * (_weighted_sum(T.e * dvx, V)
                                             - (T.w * dvx).sum(0).unsqueeze(-1) * T.s)
               + _weighted_sum(T.w, dV))
    if dp is not None:
        m, L = _moments_p(V, T)
        term = dp.unsqueeze(-1) * (m - (pm1 / p * L).unsqueeze(-1) * T.s)
        out = term if out is None else out + term
    return out

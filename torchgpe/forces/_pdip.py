"""Batched primal-dual interior-point solver of the force SOCP in PyTorch (any device).

The same algorithm as the compiled CPU kernel ``_socp_kernel.c`` (see its header for the
method), vectorised over the batch, with per-element convergence: it finds the point of
the central path at barrier weight ``tau``,

    min_g  1/2 g'Q g - c'g - tau sum_k log(g_k0^2 - |g_k1|^2),   g_k in SOC (3-d),

i.e. ``Q g - c - z = 0`` and ``g_k o z_k = 2 tau e``. Cone elements are ``(B, m, 3)``.
"""

from __future__ import annotations

import torch

from .. import _kernels
from .._status import SolverStatus

__all__ = ["pdip_solve"]

# The stopping rules, shared with the compiled kernel (which receives them as an array):
# stationarity relative to its terms' size, centrality relative to the target, the bound
# under which a centrality that has stopped shrinking counts (its rounding floor), the gap
# when tau = 0, and the looser bounds within which a stalled iteration (no 2x progress in
# STALL iterations: a nearly singular Q) still counts as converged; and the floor of the
# scaled barrier weight (a smoothing below it, relative to the problem's scale, is the
# exact SOCP to within the tolerances, and is solved as that).
TOLERANCES = (1e-12, 1e-9, 1e-3, 1e-13, 1e-8, 0.25, 5, 1e-12)
#: the fraction of the step to the cones' boundary (_ckernels.h)
_TO_BOUNDARY = _kernels.CONSTANTS["TG_SOCP_TO_BOUNDARY"]
(_TOL_D, _TOL_C, _TOL_C_FLOOR, _TOL_GAP, _TOL_D_STALL, _TOL_C_STALL, _STALL,
 _TAU_FLOOR) = TOLERANCES


def _jdet(x):
    r = x[..., 1:].norm(dim=-1)
    return (x[..., 0] - r) * (x[..., 0] + r)


def _jdot(x, y):  # x' J y
    return x[..., 0] * y[..., 0] - (x[..., 1:] * y[..., 1:]).sum(-1)


def _exit_rate(lam, det_lam, d, J):
    """Largest rate 1/t_max at which lam + t d leaves a cone (<= 0: never), over the
    directions and cones of d (B, k, m, 3), lam (B, m, 3) inside with det_lam (B, m): (B,)."""
    b = (d * (J * lam).unsqueeze(1)).sum(-1)
    a = (d * J * d).sum(-1)
    c = det_lam.unsqueeze(1)
    return ((torch.clamp(b * b - a * c, min=0.0).sqrt() - b) / c).flatten(1).amax(-1)


def _jdiv(lam, det_lam, r):
    """lam \\ r (Jordan division)."""
    u0 = _jdot(lam, r) / det_lam
    u1 = (r[..., 1:] - u0.unsqueeze(-1) * lam[..., 1:]) / lam[..., :1]
    return torch.cat((u0.unsqueeze(-1), u1), -1)


def _jprod(x, y):
    """x o y (Jordan product)."""
    p0 = (x * y).sum(-1, keepdim=True)
    return torch.cat((p0, x[..., :1] * y[..., 1:] + y[..., :1] * x[..., 1:]), -1)


def _mv(M, x):  # (..., m, 3, 3) @ (..., m, 3)
    return (M @ x.unsqueeze(-1)).squeeze(-1)


def _scaled_solve(L, d, rhs):
    """``H^-1 rhs`` for ``D H D = L L^T``, ``D = diag(d)``: rhs and result (B, m, 3)."""
    B = rhs.shape[0]
    x = torch.cholesky_solve((d * rhs.reshape(B, -1)).unsqueeze(-1), L).squeeze(-1)
    return (d * x).view(rhs.shape)


_BLOCK_INDEX: dict = {}


def add_block_diagonal(M, blocks):
    """``M + blockdiag(blocks)``: M (B, 3m, 3m), blocks (B, m, 3, 3)."""
    B, m = blocks.shape[:2]
    n = 3 * m
    key = (m, M.device)
    if key not in _BLOCK_INDEX:  # flat positions of the blocks' entries, (m, 3, 3) order
        rows = 3 * torch.arange(m, device=M.device)[:, None, None] + torch.arange(
            3, device=M.device)[None, :, None]
        _BLOCK_INDEX[key] = (rows * n + rows.transpose(1, 2)).reshape(-1)
    return M.reshape(B, n * n).index_add(1, _BLOCK_INDEX[key],
                                         blocks.reshape(B, 9 * m)).view(B, n, n)


def _interior(x):
    return ((x[..., 0] > 0) & (_jdet(x) > 1e-300) & torch.isfinite(x).all(-1)).all(-1)


def _cold_start(Qs, cs, e):
    """CVXOPT's start: (Q + I) x = c, g = x and z = -x shifted into their cones."""
    n = cs.shape[-1]
    eye = torch.eye(n, dtype=cs.dtype, device=cs.device)
    L, info = torch.linalg.cholesky_ex(Qs + eye)
    x = torch.cholesky_solve(cs.unsqueeze(-1), L).squeeze(-1).view(cs.shape[0], n // 3, 3)
    r = x[..., 1:].norm(dim=-1)
    ap, ad = (r - x[..., 0]).amax(-1), (r + x[..., 0]).amax(-1)
    nrm = torch.clamp((x[..., 0].abs() + r).amax(-1), min=1.0)
    sp = torch.where(ap >= -1e-8 * nrm, 1.0 + ap, torch.zeros_like(ap))
    sd = torch.where(ad >= -1e-8 * nrm, 1.0 + ad, torch.zeros_like(ad))
    return x + sp[:, None, None] * e, -x + sd[:, None, None] * e, info == 0


@torch.no_grad()
def pdip_solve(Q, c, tau, tau_rel: float = 0.0, initial=None, *, max_iter: int,
               warm_budget: int):
    """Central point of the barrier problem; the PyTorch twin of ``_ckernel.socp_solve``.

    Q (B, 3m, 3m), c (B, 3m), tau (B,) absolute barrier weights, ``tau_rel`` a weight
    relative to each problem's scale (added), initial (B, 3m) or None. Returns g, z
    (B, 3m), the absolute barrier weights (B,), iterations (B,) int64 and status (B,)
    int64 (1 converged, 0 iteration cap, -1 numerical failure).
    """
    B, n = c.shape
    m = n // 3
    dev, dt = c.device, c.dtype
    e = torch.tensor([1.0, 0.0, 0.0], dtype=dt, device=dev)
    J = torch.tensor([1.0, -1.0, -1.0], dtype=dt, device=dev)
    Jm = torch.diag(J)
    # equilibrate: cones by their blocks' mean diagonal, g by the force scale F
    sc = Q.diagonal(dim1=-2, dim2=-1).reshape(B, m, 3).mean(-1).rsqrt()  # (B, m)
    s3 = sc.unsqueeze(-1).expand(B, m, 3).reshape(B, n)
    Qs = s3.unsqueeze(-1) * Q * s3.unsqueeze(-2)
    c1 = s3 * c
    # the force scale: the data's, or the barrier's where the data are smaller (zero
    # readings: the forces are then of order sqrt(tau))
    F = torch.maximum(c1.norm(dim=-1), tau.clamp_min(0).sqrt()).clamp_min(1e-150)
    cs = c1 / F.unsqueeze(-1)
    tau_s = tau / (F * F) + tau_rel
    tau_s = torch.where(tau_s > 0, tau_s.clamp_min(_TAU_FLOOR), tau_s)
    mu_t = 2.0 * tau_s

    g_cold, z_cold, ok_cold = _cold_start(Qs, cs, e)
    g, z = g_cold.clone(), z_cold.clone()
    warm = torch.zeros(B, dtype=torch.bool, device=dev)
    if initial is not None:
        g0 = (initial / (s3 * F.unsqueeze(-1))).view(B, m, 3).clone()
        r = g0[..., 1:].norm(dim=-1)
        g0[..., 0] = torch.maximum(g0[..., 0], (1.0 + 1e-6) * r + 1e-9)  # off the boundary
        warm = _interior(g0) & (mu_t > 0)
        z0 = mu_t[:, None, None] * (J * g0) / _jdet(g0).unsqueeze(-1)  # mu_t g0^-1
        g = torch.where(warm[:, None, None], g0, g)
        z = torch.where(warm[:, None, None], z0, z)
    failed = ~ok_cold & ~warm
    done = failed.clone()
    conv = torch.zeros(B, dtype=torch.bool, device=dev)
    it = torch.zeros(B, dtype=torch.int64, device=dev)
    prev_cent = torch.full((B,), float("inf"), dtype=dt, device=dev)
    best = prev_cent.clone()
    since = torch.zeros(B, dtype=torch.int64, device=dev)

    for k in range(max_iter):
        if k == warm_budget and initial is not None:  # poor warm starts start again cold
            reset = warm & ~done
            g = torch.where(reset[:, None, None], g_cold, g)
            z = torch.where(reset[:, None, None], z_cold, z)
            prev_cent = torch.where(reset, torch.full_like(prev_cent, float("inf")), prev_cent)
            best = torch.where(reset, torch.full_like(best, float("inf")), best)
            since = torch.where(reset, torch.zeros_like(since), since)
            failed = failed | (reset & ~ok_cold)
            done = done | failed
        r = (Qs @ g.reshape(B, n, 1)).reshape(B, m, 3) - cs.view(B, m, 3)
        rd = r - z
        # Nesterov-Todd scaling: W^-1, W^-2 (B, m, 3, 3), lam = W z = W^-1 g
        X = torch.stack((g, z), 1)  # (B, 2, m, 3)
        nX = _jdet(X).sqrt()
        Xb = X / nX.unsqueeze(-1)
        sb, zb = Xb.unbind(1)
        gam = (0.5 * (1.0 + (sb * zb).sum(-1))).sqrt()
        wb = (sb + J * zb) / (2.0 * gam).unsqueeze(-1)
        jv = J * (wb + e) / (2.0 * (wb[..., :1] + 1.0)).sqrt()
        jw = J * wb
        ie = (nX[:, 1] / nX[:, 0]).sqrt()[..., None, None]
        Winv = ie * (2.0 * jv.unsqueeze(-1) * jv.unsqueeze(-2) - Jm)
        W2 = ie * ie * (2.0 * jw.unsqueeze(-1) * jw.unsqueeze(-2) - Jm)
        lam = _mv(Winv, g)
        det_lam = nX[:, 0] * nX[:, 1]  # det(W^-1 g) = sqrt(det g det z)
        ll = (lam * lam).sum(-1)  # (B, m)
        mu = ll.mean(-1)
        cent = torch.maximum((ll - mu_t.unsqueeze(-1)).abs(),
                             2.0 * lam[..., 0] * lam[..., 1:].abs().amax(-1)).amax(-1)
        rd_max = rd.abs().flatten(1).amax(-1)
        # relative to the size of the residual's terms (the rounding floor of Q g)
        rd_scale = torch.clamp(torch.maximum(z.abs().flatten(1).amax(-1), (Qs.abs() @ g.reshape(
            B, n, 1).abs()).flatten(1).amax(-1)), min=1.0)
        # centred: to _TOL_C, or to rounding (the error has stopped shrinking)
        centred = torch.where(mu_t > 0, (cent <= _TOL_C * mu_t) | (
            (cent <= _TOL_C_FLOOR * mu_t) & (cent > 0.5 * prev_cent)), mu <= _TOL_GAP)
        prev_cent = cent
        # a stalled iteration (no 2x progress in _STALL iterations) still counts within
        # looser bounds: a nearly singular Q whose rounding floor is above _TOL_D
        merit = torch.maximum(rd_max / rd_scale, torch.where(mu_t > 0, cent / mu_t, mu))
        better = merit < 0.5 * best
        best = torch.where(better, merit, best)
        since = torch.where(better, torch.zeros_like(since), since + 1)
        stalled = (since >= _STALL) & (rd_max <= _TOL_D_STALL * rd_scale) & torch.where(
            mu_t > 0, cent <= _TOL_C_STALL * mu_t, mu <= _TOL_D_STALL)
        newly = ~done & (((rd_max <= _TOL_D * rd_scale) & centred) | stalled)
        bad = ~done & ~(torch.isfinite(mu) & torch.isfinite(rd_max))
        conv = conv | newly
        failed = failed | bad
        done = done | newly | bad
        if bool(done.all()):
            break
        it = it + (~done).to(torch.int64)
        # H = Q + blockdiag(W^-2), Jacobi-scaled Cholesky
        H = add_block_diagonal(Qs, W2)
        dH = H.diagonal(dim1=-2, dim2=-1).rsqrt()
        L, info = torch.linalg.cholesky_ex(dH.unsqueeze(-1) * H * dH.unsqueeze(-2))
        failed = failed | (~done & (info != 0))
        done = done | failed

        # predictor (affine scaling), then the Mehrotra corrector while far from the target
        dga = _scaled_solve(L, dH, -r)
        dsa = _mv(Winv, dga)
        dza = -lam - dsa
        rate = torch.clamp(_exit_rate(lam, det_lam, torch.stack((dsa, dza), 1), J), min=1.0)
        sig = (1.0 - 1.0 / rate) ** 3
        corr = (mu > mu_t) & (sig * mu > mu_t)
        target = torch.where(corr, sig * mu, mu_t)
        rc = target[:, None, None] * e - corr[:, None, None] * _jprod(dsa, dza)
        u = _jdiv(lam, det_lam, rc) - lam
        dg = _scaled_solve(L, dH, _mv(Winv, u) - rd)
        ds = _mv(Winv, dg)
        dzs = u - ds
        dz = _mv(Winv, dzs)
        rate = torch.clamp(_exit_rate(lam, det_lam, torch.stack((ds, dzs), 1), J),
                           min=1.0 / _TO_BOUNDARY)
        alpha = torch.where(done, torch.zeros_like(rate), _TO_BOUNDARY / rate)[:, None, None]
        # (a step that rounding pushed out of a cone shows as NaN at the next check)
        g, z = g + alpha * dg, z + alpha * dz
    status = torch.where(conv, int(SolverStatus.CONVERGED),
                         torch.where(failed, int(SolverStatus.NUMERICAL_FAILURE),
                                     int(SolverStatus.MAX_ITERATIONS))).to(torch.int64)
    g_out = g.reshape(B, n) * s3 * F.unsqueeze(-1)
    z_out = z.reshape(B, n) * F.unsqueeze(-1) / s3
    return g_out, z_out, tau_s * F * F, it, status

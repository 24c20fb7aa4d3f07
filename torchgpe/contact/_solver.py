"""Batched trust-region-dogleg Newton for the growth-distance root (paper eq. 7-8).

Everything here runs under ``torch.no_grad``; ``growth_distance.py`` holds the public
wrapper and the implicit-function-theorem derivatives.

The residual is eq. 7 divided by the centre distance ``|c_i - c_j|``::

    F(x, sig) = [ sig * y(x) + dhat ;  |x|^2 - 1 ],     y(x) = R_i s_i(R_i^T x) - R_j s_j(-R_j^T x)

with ``dhat = (c_i - c_j)/|c_i - c_j|`` and ``sig = sigma / |c_i - c_j|``, so that near-
coincident centres are as well conditioned as any other case. ``y`` is 0-homogeneous in
``x``: after every step ``x`` is projected back onto the unit sphere, which zeroes the second
block of ``F`` and never increases ``|F|``. The iteration runs in body i's frame (one
rotation per iteration instead of two); ``|F|`` is rotation invariant.

Because ``H x = 0`` for 1-homogeneous support functions, the Jacobian (eq. 8)
``J = [[A, y], [2 x^T, 0]]``, ``A = sig (H_i + H_j)``, is solved in closed form through the
positive definite ``A_hat = A + lam x x^T`` (``lam > 0``)::

    J [dx; ds] = -[r; 0]   <=>   ds = -(x.r)/(x.y),   dx = -A_hat^{-1} (r + y ds)

Layout: for speed on CPU the kernels here are *component-major*: vectors are (3 x B),
matrices (3 x 3 x B), per-element vertex sets (n x 3 x B); small-dimension arithmetic is
written out so that every torch op is a long contiguous loop over the batch.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .. import _kernels
from .._status import SolverStatus
from .._validation import tolerance
from ..geometry._support import SupportTerms, support_terms

__all__ = ["SolveResult", "SupportTerms", "solve_growth_distance", "posed_support_terms",
           "solution_terms", "bordered_inverse", "newton_direction", "sym_from_matrix",
           "polytope_guess", "cold_start"]

_ETA = 1e-4  # minimum actual/predicted reduction ratio to accept a step
_DELTA0 = 0.25
_DELTA_MAX = 4.0
# the trust region's update, shared with the compiled kernel (_ckernels.h)
_SHRINK_BELOW = _kernels.CONSTANTS["TG_DOGLEG_SHRINK_BELOW"]
_GROW_ABOVE = _kernels.CONSTANTS["TG_DOGLEG_GROW_ABOVE"]
_AT_BOUNDARY = _kernels.CONSTANTS["TG_DOGLEG_AT_BOUNDARY"]
_STEP_RESIDUAL_FACTOR = 50.0  # residual allowance of the MINPACK-style step test
_DIRECT_BUDGET = 40  # iterations before an element is re-solved by continuation in p
_STAGE_BUDGET = 20
_STAGE_TOL = 1e-3
_P0 = 8.0
_P_FACTOR = 2.5
_COMPACT_FRACTION = 0.15  # drop finished elements once they are this share of the batch
# float64 solves of at least this many pairs start with float32 iterations (below it the
# cost is per-op overhead, which a second stage only adds to)
_FLOAT32_PRESOLVE_MIN_BATCH = 2048
# the compiled solver advances several pairs at once, one per vector lane, where every
# piece has an integral p (pieces of one body may differ: a user's mesh pieces; the
# results are the one-at-a-time path's, bit for bit): 2 in the widest vectors the CPU has
# (AVX2: 4 float64), 1 in 16-byte vectors (2 float64), 0 one pair at a time
KERNEL_LANES = 2


class SolveResult(NamedTuple):
    x: torch.Tensor  # (B, 3) unit normal (world)
    sig: torch.Tensor  # (B,) sigma / |c_i - c_j|
    iterations: torch.Tensor  # (B,) int64
    residual: torch.Tensor  # (B,) ||F||
    status: torch.Tensor  # (B,) int64 SolverStatus

    @property
    def converged(self) -> torch.Tensor:
        return self.status == int(SolverStatus.CONVERGED)


def kernel_params(dtype: torch.dtype, max_iterations: int, tol: float) -> tuple[float, ...]:
    """Every algorithm constant of the solver, in the order of ``_gd_kernel.c``'s
    ``params[]``: the compiled kernel reads them from here, as the PyTorch path does."""
    return (tol, tolerance(dtype, "step"), _ETA, _DELTA0, _DELTA_MAX, _STEP_RESIDUAL_FACTOR,
            _DIRECT_BUDGET, _STAGE_BUDGET, _STAGE_TOL, _P0, _P_FACTOR, max_iterations,
            int(SolverStatus.CONVERGED), int(SolverStatus.MAX_ITERATIONS),
            int(SolverStatus.NUMERICAL_FAILURE), int(SolverStatus.DEGENERATE),
            certify_tolerance(dtype), float(KERNEL_LANES))


def certify_tolerance(dtype: torch.dtype) -> float:
    """The largest residual of eq. 7, evaluated in float64, that a float32 solution may
    have and still count as converged (float64 solutions are not re-checked: inf)."""
    return 50.0 * tolerance(dtype, "residual") if dtype == torch.float32 else float("inf")


# ---------------------------------------------------------------- small-dimension algebra
# Component-major stacks: vectors (3, B), symmetric 3x3 matrices (6, B) holding the entries
# (00, 01, 02, 11, 12, 22), general 3x3 matrices (9, B) row-major. Each helper is a handful
# of torch ops whatever the batch size, and every op is a contiguous loop over the batch.
_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_SYM33 = ((0, 1, 2), (1, 3, 4), (2, 4, 5))  # (a, b) -> index into the 6 entries
_SYM_OF_9 = (0, 1, 2, 4, 5, 8)  # the 6 entries inside a row-major 3x3
_IDX = {}


def _index(name, values, device):
    key = (name, device)
    if key not in _IDX:
        _IDX[key] = torch.tensor(values, device=device)
    return _IDX[key]


def _dot(a, b):
    return (a * b).sum(0)


def _sym33(S):
    """(6, B) -> (3, 3, B)."""
    return S[_index("sym33", _SYM33, S.device)]


def _sym_mv(S, v):
    return (_sym33(S) * v.unsqueeze(0)).sum(1)


def _mat_mv(M, v):
    return (M.view(3, 3, -1) * v.unsqueeze(0)).sum(1)


def _mat_mtv(M, v):
    return (M.view(3, 3, -1) * v.unsqueeze(1)).sum(0)


def _sym_congruence(M, S):
    """``M S M^T`` (6, B) for a general M (9, B) and symmetric S (6, B)."""
    M33 = M.view(3, 3, -1)
    T = (M33.unsqueeze(2) * _sym33(S).unsqueeze(0)).sum(1)  # T[a, c] = sum_k M[a, k] S[k, c]
    out = (T.unsqueeze(1) * M33.unsqueeze(0)).sum(2)  # out[a, b] = sum_c T[a, c] M[b, c]
    return out.reshape(9, -1)[_index("sym_of_9", _SYM_OF_9, S.device)]


_COF = ((3, 5, 4, 4), (2, 4, 1, 5), (1, 4, 2, 3), (0, 5, 2, 2), (1, 2, 0, 4), (0, 3, 1, 1))


def _sym_inv(S):
    """Inverse (6, B) and determinant (B,) of symmetric 3x3 matrices (adjugate formula)."""
    i = _index("cof", _COF, S.device)
    c = S[i[:, 0]] * S[i[:, 1]] - S[i[:, 2]] * S[i[:, 3]]  # cofactors, same layout
    det = (S[:3] * c[:3]).sum(0)
    return c / det, det


def bordered_inverse(A, x):
    """``(A + lam x x^T)^{-1}`` (6, B), ``lam = trace(A)/3``, for symmetric PSD ``A`` (6, B)
    with ``A x = 0``; also returns the determinant of ``A + lam x x^T``."""
    lam = torch.clamp((A[0] + A[3] + A[5]) / 3.0, min=torch.finfo(x.dtype).tiny)
    i = _index("pairs", _PAIRS, x.device)
    return _sym_inv(A + lam * (x[i[:, 0]] * x[i[:, 1]]))


def newton_direction(Ainv, x, y, r):
    """Solve ``J [dx; ds] = -[r; 0]`` given ``Ainv = A_hat^{-1}`` (module docstring).

    All inputs are component-major stacks: Ainv (6, B), x, y, r (3, B).
    """
    ds = -_dot(x, r) / _dot(x, y)
    dx = -_sym_mv(Ainv, r + y * ds)
    return dx, ds


def sym_from_matrix(M):
    """(6, B) entries of a (3 x 3 x B) component-major symmetric matrix."""
    return M.reshape(9, -1)[_index("sym_of_9", _SYM_OF_9, M.device)]


# ---------------------------------------------------------------- support kernel (no grad)
class _Body(NamedTuple):
    V: torch.Tensor  # (n, 3) shared or (n, 3, B)
    VV: torch.Tensor  # (6, n) shared or (n, 6, B): unique vertex outer products
    p: torch.Tensor | float  # float (shared) or (B,)


def _make_body(V, p) -> _Body:
    """Component-major body data from (n x 3) / (B x n x 3) vertices and (1,) / (B,) p."""
    if V.ndim == 2:
        VV = torch.stack([V[:, a] * V[:, b] for a, b in _PAIRS]).contiguous()
    else:
        V = V.permute(1, 2, 0).contiguous()  # (n, 3, B)
        VV = torch.stack([V[:, a] * V[:, b] for a, b in _PAIRS], dim=1)
    p = float(p) if p.numel() == 1 else p
    return _Body(V, VV, p)


def _to_float32(body: _Body) -> _Body:
    p = body.p.float() if isinstance(body.p, torch.Tensor) else body.p
    return _Body(body.V.float(), body.VV.float(), p)


def _take_body(body: _Body, keep) -> _Body:
    if body.V.ndim == 2 and not isinstance(body.p, torch.Tensor):
        return body
    V, VV = (body.V, body.VV) if body.V.ndim == 2 else (body.V[..., keep], body.VV[..., keep])
    p = body.p[keep] if isinstance(body.p, torch.Tensor) else body.p
    return _Body(V, VV, p)


def _clamp_p(body: _Body, p_max: float) -> _Body:
    p = min(body.p, p_max) if not isinstance(body.p, torch.Tensor) else body.p.clamp(max=p_max)
    return _Body(body.V, body.VV, p)


def _support(body: _Body, x):
    """Support point (3, B) and ds/dx (6, B) at local directions x (3, B).

    Log-domain eq. 4: exponents are floored at ``zmin`` so that no ``exp`` underflows (slow
    on CPUs, and irrelevant: such terms are below 1e-260 in float64). For ``p < 3`` inactive
    vertices are removed by an exact mask, since ``u^(p-2)`` of the floored ``u`` is not
    negligible there; for ``p >= 3`` the floor already makes them vanish.
    """
    V, p = body.V, body.p
    dtype = x[0].dtype
    zmin = -600.0 if dtype == torch.float64 else -80.0
    tiny = 1e-290 if dtype == torch.float64 else 1e-35
    if V.ndim == 2:
        a = V @ x
    else:
        a = (V * x.unsqueeze(0)).sum(1)
    la = torch.log(a.clamp_min(tiny))
    lM = la.amax(0)
    z = (la - lM).mul_(p).clamp_min_(zmin)
    lh = lM + torch.log(torch.exp_(z).sum(0)) / p
    lu = la.sub_(lh)
    e = torch.exp_(lu.mul_(p - 2.0).clamp_min_(zmin))
    p_min = p if not isinstance(p, torch.Tensor) else (float(p.min()) if p.numel() else 3.0)
    if p_min < 3.0:
        e.mul_((a > 0).to(dtype))
    inv_h = torch.exp(-lh)
    w = a.mul_(e).mul_(inv_h)  # u^(p-1) = u^(p-2) * a / h
    if V.ndim == 2:
        s = V.T @ w
        M = body.VV @ e
    else:
        s = (w[:, None] * V).sum(0)
        M = (e[:, None] * body.VV).sum(0)
    i = _index("pairs", _PAIRS, x.device)
    H = (M - s[i[:, 0]] * s[i[:, 1]]) * ((p - 1.0) * inv_h)
    return s, H


# ---------------------------------------------------------------- the solver
def ellipsoid_guess(dhat, R_i, V_i, R_j, V_j):
    """Initial normals: the exact answer if both bodies were their second-moment ellipsoids.

    For ``K = {y : y^T Q^{-1} y <= 1}`` the boundary point in direction ``e`` has normal
    ``Q^{-1} e``; ``Q = Q_i + Q_j`` with ``Q = R (V^T V / n) R^T`` approximates the
    Minkowski difference of the two bodies.
    """
    def moment(V, R):
        S = V.transpose(-1, -2) @ V / V.shape[-2]
        return R @ S @ R.transpose(-1, -2)

    Q = moment(V_i, R_i) + moment(V_j, R_j)
    x0 = -torch.linalg.solve(Q, dhat.unsqueeze(-1)).squeeze(-1)
    n = x0.norm(dim=-1, keepdim=True)
    good = torch.isfinite(n) & (n > 0)
    return torch.where(good, x0 / torch.where(good, n, torch.ones_like(n)), -dhat)


#: portal-refinement iterations of the polytope start (each phase), as the kernel's
_POLYTOPE_ITERATIONS = 32


def _vertex_support(V, n):
    """The vertex of ``V`` ((n, 3) shared or (B, n, 3)) farthest along ``n (B, 3)``: the
    first of the largest dot products, as the kernel's strict comparison picks."""
    dots = n @ V.T if V.dim() == 2 else (V @ n.unsqueeze(-1)).squeeze(-1)
    idx = dots.argmax(-1)
    if V.dim() == 2:
        return V[idx]
    return V.gather(1, idx.view(-1, 1, 1).expand(-1, 1, 3)).squeeze(1)


@torch.no_grad()
def polytope_guess(dhat, R_i, V_i, R_j, V_j):
    """Initial normals from the sharp hulls: where the ray from the centres towards body
    j leaves the Minkowski difference ``A - B`` of the two vertex sets, its outward face
    normal, found by portal refinement (XenoCollide's MPR) in body i's frame. The smooth
    bodies' optimal normal lies close to it (the dogleg then takes about 5 iterations at
    p = 20 and at p = 150, against 10 and 26 from :func:`ellipsoid_guess`). Returns
    ``(x (B, 3) world unit normals, found (B,))``; where no portal is found, ``x`` is the
    ellipsoid guess. The kernel's ``polytope_guess`` is the same algorithm, step for step."""
    dtype = dhat.dtype
    eps, tiny = torch.finfo(dtype).eps, torch.finfo(dtype).tiny
    RiT = R_i.transpose(-1, -2)
    d = (RiT @ dhat.unsqueeze(-1)).squeeze(-1)
    Rij = RiT @ R_j
    B = d.shape[0]

    def radius(V):
        r = (V * V).sum(-1).amax(-1)
        return r.expand(B) if r.dim() == 0 else r

    L = 2 * (radius(V_i).sqrt() + radius(V_j).sqrt())
    T = -L.unsqueeze(-1) * d
    v0 = -T

    def support(n):
        va = _vertex_support(V_i, n)
        nj = (Rij.transpose(-1, -2) @ n.unsqueeze(-1)).squeeze(-1)
        vb = (Rij @ _vertex_support(V_j, -nj).unsqueeze(-1)).squeeze(-1)
        return va - vb - T

    def cross(a, b):
        return torch.linalg.cross(a, b, dim=-1)

    def dot(a, b):
        return (a * b).sum(-1)

    def pick(mask, a, b):
        return torch.where(mask.unsqueeze(-1), a, b)

    ok = torch.isfinite(L) & (L > 0)
    v1 = support(T)
    n = cross(v1, v0)
    ok &= dot(n, n) > eps * eps * L ** 4
    v2 = support(n)
    n = cross(v1 - v0, v2 - v0)
    flip = dot(n, v0) > 0
    v1, v2, n = pick(flip, v2, v1), pick(flip, v1, v2), pick(flip, -n, n)
    active, found = ok.clone(), torch.zeros_like(ok)
    v3 = v2
    for _ in range(_POLYTOPE_ITERATIONS):  # phase 1: a portal the ray passes through
        if not bool(active.any()):
            break
        v3 = pick(active, support(n), v3)
        c1 = active & (dot(cross(v1, v3), v0) < 0)
        c2 = active & ~c1 & (dot(cross(v3, v2), v0) < 0)
        v2 = pick(c1, v3, v2)
        v1 = pick(c2, v3, v1)
        n = pick(c1, cross(v1 - v0, v3 - v0), pick(c2, cross(v3 - v0, v2 - v0), n))
        done = active & ~c1 & ~c2
        found |= done
        active &= ~done
    ok &= found
    active = ok.clone()
    nn = torch.ones_like(L)
    for _ in range(_POLYTOPE_ITERATIONS):  # phase 2: refine the portal to a face of M
        if not bool(active.any()):
            break
        n = pick(active, cross(v2 - v1, v3 - v1), n)
        nn = torch.where(active, n.norm(dim=-1), nn)
        bad = active & ~(nn > tiny)
        ok &= ~bad
        active &= ~bad
        v4 = support(n)
        conv = active & (dot(v4 - v1, n) <= 64 * eps * L * nn)
        active &= ~conv
        c = cross(v4, v0)
        a1, a2, a3 = dot(v1, c) > 0, dot(v2, c) > 0, dot(v3, c) > 0
        v1 = pick(active & ((a1 & a2) | (~a1 & ~a3)), v4, v1)
        v3 = pick(active & a1 & ~a2, v4, v3)
        v2 = pick(active & ~a1 & a3, v4, v2)
    nn = torch.where(dot(n, v1 - v0) < 0, -nn, nn)
    xl = n / nn.unsqueeze(-1)
    ok &= (dot(xl, d) < 0) & torch.isfinite(xl).all(-1)
    x = (R_i @ xl.unsqueeze(-1)).squeeze(-1)
    if bool(ok.all()):  # the usual case: no fallback to compute
        return x, ok
    return torch.where(ok.unsqueeze(-1), x, ellipsoid_guess(dhat, R_i, V_i, R_j, V_j)), ok


def cold_start(dhat, R_i, V_i, R_j, V_j):
    """The initial normals of a solve without a warm start: :func:`polytope_guess`, else
    :func:`ellipsoid_guess`."""
    return polytope_guess(dhat, R_i, V_i, R_j, V_j)[0]


@torch.no_grad()
def solve_growth_distance(dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0, *, max_iterations: int,
                          tol: float) -> SolveResult:
    """Solve eq. 7 for a flat batch, with continuation in ``p`` for sharp bodies.

    A direct dogleg solve is tried first. Elements that do not converge within a short
    budget are solved again along ``p_k = min(p, P0 * 2.5^k)``, each stage warm-started from
    the previous one, which keeps large ``p`` (nearly polytopic bodies, whose support point
    is almost piecewise constant in ``x``) robust. Intermediate stages use a loose
    tolerance; only the final stage, at the requested ``p``, decides convergence. The
    continuation starts from the ellipsoid guess (:func:`ellipsoid_guess`), not from
    ``x0``: a warm start that failed the direct solve is no better a start than that.

    Args:
        dhat: (B x 3) unit vectors ``(c_i - c_j)/|c_i - c_j|``.
        R_i, R_j: (B x 3 x 3) rotations.
        V_i, V_j: centred vertices, (n x 3) shared or (B x n x 3).
        p_i, p_j: exponents (1,) or (B,).
        x0: (B x 3) unit initial normals (pointing from body i towards body j).
        max_iterations: iteration cap (of the final stage).
        tol: convergence threshold on ``||F||``.

    Returns:
        :class:`SolveResult`; ``iterations`` counts all stages.
    """
    # body i's frame: x_l = R_i^T x, body j rotated by R_ij = R_i^T R_j
    Rij = (R_i.transpose(1, 2) @ R_j).reshape(-1, 9).T.contiguous()  # (9, B) row-major
    RiT = R_i.transpose(1, 2)
    d_l = (RiT @ dhat.unsqueeze(-1)).squeeze(-1).T.contiguous()
    x_l = (RiT @ x0.unsqueeze(-1)).squeeze(-1).T.contiguous()
    bi, bj = _make_body(V_i, p_i), _make_body(V_j, p_j)

    first = min(max_iterations, _DIRECT_BUDGET)
    it32 = 0
    if d_l.dtype == torch.float64 and d_l.shape[1] >= _FLOAT32_PRESOLVE_MIN_BATCH:
        # most iterations run in float32 (half the memory traffic, cheaper exp/log); the
        # float64 iterations that follow start in Newton's quadratic region and decide
        # convergence at the float64 tolerance
        x32, _, it32, _, _ = _dogleg(d_l.float(), Rij.float(), _to_float32(bi),
                                     _to_float32(bj), x_l.float(), first,
                                     tolerance(torch.float32, "residual"))
        x32 = x32.double()
        good = torch.isfinite(x32).all(0) & (it32 > 0)  # keep exact warm starts exact
        x_l = torch.where(good, x32 / x32.norm(dim=0), x_l)
    x, sig, it, res, status = _dogleg(d_l, Rij, bi, bj, x_l, first, tol)
    it = it + it32
    p_max = max(float(p_i.max()), float(p_j.max())) if p_i.numel() and p_j.numel() else 0.0
    retry = status != int(SolverStatus.CONVERGED)
    if p_max > _P0 and bool(retry.any()):
        idx = retry.nonzero().squeeze(-1)
        sub = (d_l[:, idx], Rij[:, idx], _take_body(bi, idx), _take_body(bj, idx))
        Vi_r = V_i if V_i.ndim == 2 else V_i[idx]
        Vj_r = V_j if V_j.ndim == 2 else V_j[idx]
        cold = ellipsoid_guess(dhat[idx], R_i[idx], Vi_r, R_j[idx], Vj_r)
        xs = (RiT[idx] @ cold.unsqueeze(-1)).squeeze(-1).T.contiguous()
        total, stage_p = it[idx], _P0
        while True:
            last = stage_p >= p_max
            out = _dogleg(sub[0], sub[1], _clamp_p(sub[2], stage_p), _clamp_p(sub[3], stage_p),
                          xs, max_iterations if last else _STAGE_BUDGET,
                          tol if last else _STAGE_TOL)
            total = total + out[2]
            xs = out[0]
            if last:
                break
            stage_p *= _P_FACTOR
        x[:, idx], sig[idx], it[idx], res[idx], status[idx] = (out[0], out[1], total, out[3],
                                                                out[4])
    x_world = (R_i @ x.T.unsqueeze(-1)).squeeze(-1)
    status = certify_float32(status, dhat, R_i, V_i, p_i, R_j, V_j, p_j, x_world, sig)
    return SolveResult(x_world, sig, it, res, status)


@torch.no_grad()
def certify_float32(status, dhat, R_i, V_i, p_i, R_j, V_j, p_j, x, sig):
    """``status`` with the float32 solutions whose eq. 7 residual, evaluated in float64,
    exceeds :func:`certify_tolerance` marked ``NUMERICAL_FAILURE`` (float rounding through
    a needle's or a plate's sharp faces can fake convergence); the kernel does the same."""
    if x.dtype != torch.float32:
        return status
    conv = status == int(SolverStatus.CONVERGED)
    d = torch.float64
    xd = x.to(d)
    xd = xd / xd.norm(dim=-1, keepdim=True)
    _, _, arm_i, _, _, arm_j = posed_support_terms(
        R_i.to(d), V_i.to(d), p_i.to(d), R_j.to(d), V_j.to(d), p_j.to(d), xd, hessian=False)
    res = (sig.to(d).unsqueeze(-1) * (arm_i - arm_j) + dhat.to(d)).norm(dim=-1)
    bad = conv & ~(res <= certify_tolerance(torch.float32))
    return torch.where(bad, int(SolverStatus.NUMERICAL_FAILURE), status)


def _dogleg(d, Rij, bi: _Body, bj: _Body, x0, max_iterations: int, tol: float):
    """Trust-region dogleg on eq. 7 in body i's frame.

    ``d`` (3, B), ``Rij`` (9, B), ``x0`` (3, B). Returns (x (3, B), sig, it, res, status).
    """
    B = d.shape[1]
    dtype, device = d.dtype, d.device
    eps = torch.finfo(dtype).eps
    tiny = torch.finfo(dtype).tiny
    step_tol = tolerance(dtype, "step")

    out_x = x0.clone()
    out_sig = torch.zeros(B, dtype=dtype, device=device)
    out_it = torch.full((B,), max_iterations, dtype=torch.int64, device=device)
    out_res = torch.full((B,), float("inf"), dtype=dtype, device=device)
    out_status = torch.full((B,), int(SolverStatus.NUMERICAL_FAILURE), dtype=torch.int64,
                            device=device)

    def raw_y(x, R, bi, bj):
        si, Hi = _support(bi, x)
        sj, Hj = _support(bj, -_mat_mtv(R, x))
        return si - _mat_mv(R, sj), Hi, _sym_congruence(R, Hj)

    def evaluate(x, t, ell, R, dd, bi, bj, raw=None):
        y, Hi, Hj = raw_y(x, R, bi, bj) if raw is None else raw
        inv_ell = 1.0 / ell
        y = torch.nan_to_num(y * inv_ell)
        c = t * inv_ell
        A = (Hi + Hj) * c
        return y, A, t * y + dd

    R, dd, x = Rij, d, x0
    raw = raw_y(x, R, bi, bj)
    y0 = raw[0]
    # A start with y.d >= 0 has no t > 0 to offer (t would clamp to 0, where the Jacobian in
    # x vanishes and the iteration cannot move): a stale warm start. x = -d always has
    # y.d = -x.y < 0, so restart those there.
    dead = _dot(y0, dd) >= 0
    if bool(dead.any()):
        x = torch.where(dead, -dd, x)
        out_x = x.clone()
        raw = raw_y(x, R, bi, bj)
        y0 = raw[0]
    ell = torch.clamp(_dot(x, y0), min=tiny)  # h_K(x0): makes t = O(1)
    t = torch.clamp(-_dot(y0, dd) * ell / _dot(y0, y0), min=eps)
    y, A, F = evaluate(x, t, ell, R, dd, bi, bj, raw)
    fn2 = _dot(F, F)
    delta = torch.full((B,), _DELTA0, dtype=dtype, device=device)
    small_newton = torch.zeros(B, dtype=torch.bool, device=device)
    idx = torch.arange(B, device=device)
    alive = torch.ones(B, dtype=torch.bool, device=device)

    for it in range(max_iterations + 1):
        res = fn2.sqrt()
        done = ((res <= tol) | (small_newton & (res <= _STEP_RESIDUAL_FACTOR * tol))) & (t > 0)
        stop = alive & (done | (it == max_iterations) | (delta < 10 * eps)
                        | ~torch.isfinite(fn2))
        if bool(stop.any()):
            f_idx = idx[stop]
            out_x[:, f_idx] = x[:, stop]
            out_sig[f_idx] = (t / ell)[stop]
            out_res[f_idx] = res[stop]
            finite = torch.isfinite(fn2)
            out_status[f_idx] = torch.where(
                done, SolverStatus.CONVERGED,
                torch.where((it == max_iterations) & finite, SolverStatus.MAX_ITERATIONS,
                            SolverStatus.NUMERICAL_FAILURE))[stop]
            out_it[f_idx] = it
            alive = alive & ~stop
            n_alive = int(alive.sum())
            if n_alive == 0:
                break
            if alive.numel() - n_alive >= _COMPACT_FRACTION * alive.numel():
                keep = alive.nonzero().squeeze(-1)
                idx, t, ell, fn2, delta, small_newton = (
                    v[keep] for v in (idx, t, ell, fn2, delta, small_newton))
                x, y, F, dd, A, R = (v[:, keep] for v in (x, y, F, dd, A, R))
                bi, bj = _take_body(bi, keep), _take_body(bj, keep)
                alive = torch.ones(keep.numel(), dtype=torch.bool, device=device)

        # --- dogleg step for the model |F + J p|^2 ------------------------------------
        Ainv, det = bordered_inverse(A, x)
        dxN, dtN = newton_direction(Ainv, x, y, F)
        gx = _sym_mv(A, F)  # J^T F (the |x|^2 - 1 block is zero after projection)
        gt = _dot(y, F)
        Jg = _sym_mv(A, gx) + y * gt
        Jg_b = 2.0 * _dot(x, gx)
        g2 = _dot(gx, gx) + gt * gt
        alpha = g2 / torch.clamp(_dot(Jg, Jg) + Jg_b * Jg_b, min=tiny)
        gnorm = torch.sqrt(g2)
        nC = alpha * gnorm
        nN = torch.sqrt(_dot(dxN, dxN) + dtN * dtN)
        newton_ok = torch.isfinite(nN) & (det > 0)
        use_newton = newton_ok & (nN <= delta)
        small_newton = use_newton & (nN <= step_tol)
        clip = nC >= delta
        use_sd = ~use_newton & (clip | ~newton_ok)
        sd_scale = torch.where(clip, delta / torch.clamp(gnorm, min=tiny), alpha)
        # dogleg segment from the Cauchy point to the Newton point: |pC + tau dd| = delta
        nok = newton_ok.to(dtype)
        dxN = torch.nan_to_num(dxN) * nok
        dtN = torch.nan_to_num(dtN) * nok
        pCx, pCt = -alpha * gx, -alpha * gt
        ddx = dxN - pCx
        ddt = dtN - pCt
        qa = _dot(ddx, ddx) + ddt * ddt
        qb = 2.0 * (_dot(pCx, ddx) + pCt * ddt)
        qc = _dot(pCx, pCx) + pCt * pCt - delta * delta
        disc = torch.clamp(qb * qb - 4 * qa * qc, min=0.0)
        tau = torch.clamp((-qb + disc.sqrt()) / torch.clamp(2 * qa, min=tiny), 0.0, 1.0)
        # blend the three candidate steps with exact 0/1 weights
        wN, wS = use_newton.to(dtype), use_sd.to(dtype)
        wD = 1.0 - wN - wS
        cS = sd_scale * wS
        tauD = tau * wD
        px = torch.nan_to_num(dxN * wN - cS * gx + (pCx + tau * ddx) * wD)
        pt = torch.nan_to_num(dtN * wN - cS * gt + pCt * wD + tauD * ddt)
        step = torch.sqrt(_dot(px, px) + pt * pt)

        model = F + _sym_mv(A, px) + y * pt
        model_b = 2.0 * _dot(x, px)
        pred = fn2 - (_dot(model, model) + model_b * model_b)

        # --- trial point (projected), evaluated with ds/dx so an accepted step reuses it
        xt = x + px
        inv_n = torch.rsqrt(torch.clamp(_dot(xt, xt), min=tiny))
        xt = xt * inv_n
        tt = t + pt
        yt, At, Ft = evaluate(xt, tt, ell, R, dd, bi, bj)
        fn2t = _dot(Ft, Ft)
        rho = (fn2 - fn2t) / torch.clamp(pred, min=tiny)
        ok = torch.isfinite(fn2t) & (tt > 0)
        rho = torch.where(ok, rho, torch.full_like(rho, -1.0))
        accept = rho > _ETA
        grow = (rho > _GROW_ABOVE) & (step >= _AT_BOUNDARY * delta)
        delta = torch.where(rho < _SHRINK_BELOW, _SHRINK_BELOW * step,
                            torch.where(grow, torch.clamp(2 * delta, max=_DELTA_MAX), delta))
        acc = accept.to(dtype)
        x = torch.lerp(x, xt, acc)
        inv_n = torch.rsqrt(_dot(x, x))  # the 0/1 blend keeps x unit; renormalise rounding
        x = x * inv_n
        t = torch.lerp(t, tt, acc)
        y = torch.lerp(y, yt, acc)
        F = torch.lerp(F, torch.nan_to_num(Ft), acc)
        A = torch.lerp(A, torch.nan_to_num(At), acc)
        fn2 = torch.where(accept, fn2t, fn2)

    return out_x, out_sig, out_it, out_res, out_status


# ---------------------------------------------------------------- at the solution
def posed_support_terms(R_i, V_i, p_i, R_j, V_j, p_j, x, hessian: bool):
    """Both bodies' support terms at the contact normal ``x`` (B x 3), batch-major.

    Returns ``(T_i, xl_i, arm_i, T_j, xl_j, arm_j)``: local terms (:class:`SupportTerms`),
    local directions ``xl_i = R_i^T x`` and ``xl_j = -R_j^T x``, and the arms
    ``arm = R s`` (B x 3), the witness points minus the growth centres.
    """
    xl_i = (x.unsqueeze(-2) @ R_i).squeeze(-2)
    xl_j = -(x.unsqueeze(-2) @ R_j).squeeze(-2)
    T_i = support_terms(V_i, p_i, xl_i, hessian=hessian)
    T_j = support_terms(V_j, p_j, xl_j, hessian=hessian)
    arm_i = (R_i @ T_i.s.unsqueeze(-1)).squeeze(-1)
    arm_j = (R_j @ T_j.s.unsqueeze(-1)).squeeze(-1)
    return T_i, xl_i, arm_i, T_j, xl_j, arm_j


def solution_terms(R_i, V_i, p_i, R_j, V_j, p_j, x, sig):
    """:func:`posed_support_terms` with Hessians, and the bordered inverse at a solution.

    Returns ``(T_i, xl_i, arm_i, T_j, xl_j, arm_j, Ainv)``; ``Ainv`` (B x 6: the entries
    00, 01, 02, 11, 12, 22 of a symmetric matrix) is the ``A_hat^{-1}`` of
    ``J = [[sig (H_i + H_j), y], [2 x^T, 0]]`` in the variables (x, sig), ``y = arm_i - arm_j``.
    """
    terms = posed_support_terms(R_i, V_i, p_i, R_j, V_j, p_j, x, hessian=True)
    T_i, T_j = terms[0], terms[3]
    A = sig[:, None, None] * (R_i @ T_i.H @ R_i.transpose(1, 2) + R_j @ T_j.H @ R_j.transpose(1, 2))
    Ainv, _ = bordered_inverse(sym_from_matrix(A.permute(1, 2, 0)), x.T.contiguous())
    return terms + (Ainv.T.contiguous(),)

"""A numba port of the growth-distance kernel's direct solve, for the mechanism comparison.

It is ``_gd_kernel_impl.h``'s ``solve_one`` without the continuation in p (which the
benchmark problems never need): the same support function, ellipsoid guess and trust-region
dogleg, line for line, in ``@njit(cache=True)`` functions, batched by ``prange``. It exists
only to be measured against the C kernel (``bench_kernel_mechanisms.py``); torchgpe does
not use it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

EPS = 2.220446049250313e-16
TINY = 2.2250738585072014e-308
ZMIN = -600.0


@njit(cache=True, inline="always")
def _ipow(r, k):
    out, base = 1.0, r
    while k:
        if k & 1:
            out *= base
        base *= base
        k >>= 1
    return out


@njit(cache=True)
def _support(V, p, p_int, r_min, x, s, H, a, rp):
    n = V.shape[0]
    amax = 0.0
    for k in range(n):
        ak = V[k, 0] * x[0] + V[k, 1] * x[1] + V[k, 2] * x[2]
        a[k] = ak
        if ak > amax:
            amax = ak
    for q in range(3):
        s[q] = 0.0
    for q in range(6):
        H[q] = 0.0
    if not amax > 0:
        return 0.0
    inv_amax = 1.0 / amax
    S = 0.0
    for k in range(n):
        r = a[k] * inv_amax
        if r > r_min:
            t2 = _ipow(r, p_int - 2) if p_int else math.exp((p - 2) * math.log(r))
            rp[k] = t2
            S += t2 * r * r
        else:
            rp[k] = 0.0
    logS_p = math.log(S) / p
    h = amax * math.exp(logS_p)
    inv_h = 1.0 / h
    g = amax * inv_h
    C = _ipow(g, p_int - 2) if p_int else math.exp(-(p - 2) * logS_p)
    M0 = M1 = M2 = M3 = M4 = M5 = 0.0
    for k in range(n):
        if rp[k] == 0.0:
            continue
        v0, v1, v2 = V[k, 0], V[k, 1], V[k, 2]
        e = rp[k] * C
        w = e * a[k] * inv_amax * g
        s[0] += w * v0
        s[1] += w * v1
        s[2] += w * v2
        M0 += e * v0 * v0
        M1 += e * v0 * v1
        M2 += e * v0 * v2
        M3 += e * v1 * v1
        M4 += e * v1 * v2
        M5 += e * v2 * v2
    c = (p - 1) * inv_h
    H[0] = (M0 - s[0] * s[0]) * c
    H[1] = (M1 - s[0] * s[1]) * c
    H[2] = (M2 - s[0] * s[2]) * c
    H[3] = (M3 - s[1] * s[1]) * c
    H[4] = (M4 - s[1] * s[2]) * c
    H[5] = (M5 - s[2] * s[2]) * c
    return h


@njit(cache=True, inline="always")
def _smv(S, x, y):
    y[0] = S[0] * x[0] + S[1] * x[1] + S[2] * x[2]
    y[1] = S[1] * x[0] + S[3] * x[1] + S[4] * x[2]
    y[2] = S[2] * x[0] + S[4] * x[1] + S[5] * x[2]


@njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _congruence(R, S, out, T):
    for r in range(3):
        T[3 * r + 0] = R[r, 0] * S[0] + R[r, 1] * S[1] + R[r, 2] * S[2]
        T[3 * r + 1] = R[r, 0] * S[1] + R[r, 1] * S[3] + R[r, 2] * S[4]
        T[3 * r + 2] = R[r, 0] * S[2] + R[r, 1] * S[4] + R[r, 2] * S[5]
    ia = (0, 0, 0, 1, 1, 2)
    ib = (0, 1, 2, 1, 2, 2)
    for q in range(6):
        out[q] = (T[3 * ia[q]] * R[ib[q], 0] + T[3 * ia[q] + 1] * R[ib[q], 1]
                  + T[3 * ia[q] + 2] * R[ib[q], 2])


@njit(cache=True)
def _sym_inv(S, inv):
    c0 = S[3] * S[5] - S[4] * S[4]
    c1 = S[2] * S[4] - S[1] * S[5]
    c2 = S[1] * S[4] - S[2] * S[3]
    c3 = S[0] * S[5] - S[2] * S[2]
    c4 = S[1] * S[2] - S[0] * S[4]
    c5 = S[0] * S[3] - S[1] * S[1]
    det = S[0] * c0 + S[1] * c1 + S[2] * c2
    inv[0], inv[1], inv[2], inv[3], inv[4], inv[5] = (c0 / det, c1 / det, c2 / det, c3 / det,
                                                      c4 / det, c5 / det)
    return det


@njit(cache=True)
def _raw_y(Vi, pi, pii, rmi, Vj, pj, pij, rmj, Rij, x, y, Hs, a, rp, w):
    si, Hi, sj, Hj, xj, Hc, T = w[0:3], w[3:9], w[9:12], w[12:18], w[18:21], w[21:27], w[27:36]
    _support(Vi, pi, pii, rmi, x, si, Hi, a, rp)
    for q in range(3):
        xj[q] = -(Rij[0, q] * x[0] + Rij[1, q] * x[1] + Rij[2, q] * x[2])
    _support(Vj, pj, pij, rmj, xj, sj, Hj, a, rp)
    for q in range(3):
        y[q] = si[q] - (Rij[q, 0] * sj[0] + Rij[q, 1] * sj[1] + Rij[q, 2] * sj[2])
    _congruence(Rij, Hj, Hc, T)
    for q in range(6):
        Hs[q] = Hi[q] + Hc[q]


@njit(cache=True)
def _solve_pair(Vi, pi, Vj, pj, Ri, Rj, dh, prm, a, rp):
    """x (world), sig, iterations, status (0 converged, 1 cap, 2 numerical) of one pair."""
    tol, step_tol, eta, delta0, delta_max, srf = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    max_it = int(prm[6])
    Rij, d = np.empty((3, 3)), np.empty(3)  # (the set-up's few allocations, once per pair)
    for r in range(3):
        d[r] = Ri[0, r] * dh[0] + Ri[1, r] * dh[1] + Ri[2, r] * dh[2]
        for c in range(3):
            Rij[r, c] = Ri[0, r] * Rj[0, c] + Ri[1, r] * Rj[1, c] + Ri[2, r] * Rj[2, c]
    pii = int(pi) if pi == int(pi) and pi <= 1024 else 0
    pij = int(pj) if pj == int(pj) and pj <= 1024 else 0
    rmi, rmj = math.exp(ZMIN / pi), math.exp(ZMIN / pj)
    # ellipsoid guess
    Si, Sj = np.zeros(6), np.zeros(6)
    ia = (0, 0, 0, 1, 1, 2)
    ib = (0, 1, 2, 1, 2, 2)
    for k in range(Vi.shape[0]):
        for q in range(6):
            Si[q] += Vi[k, ia[q]] * Vi[k, ib[q]]
    for k in range(Vj.shape[0]):
        for q in range(6):
            Sj[q] += Vj[k, ia[q]] * Vj[k, ib[q]]
    Sc, Qi = np.empty(6), np.empty(6)
    _congruence(Rij, Sj / Vj.shape[0], Sc, np.empty(9))
    Q = Si / Vi.shape[0] + Sc
    _sym_inv(Q, Qi)
    x = np.empty(3)
    _smv(Qi, d, x)
    nx = math.sqrt(_dot(x, x))
    for q in range(3):
        x[q] = -x[q] / nx if nx > 0 else -d[q]
    # one allocation per pair, sliced: the work arrays and _raw_y's scratch
    buf = np.empty(150)
    w = buf[0:36]
    yr, Hs, y, A, F = buf[36:39], buf[39:45], buf[45:48], buf[48:54], buf[54:57]
    _raw_y(Vi, pi, pii, rmi, Vj, pj, pij, rmj, Rij, x, yr, Hs, a, rp, w)
    if _dot(yr, d) >= 0:
        for q in range(3):
            x[q] = -d[q]
        _raw_y(Vi, pi, pii, rmi, Vj, pj, pij, rmj, Rij, x, yr, Hs, a, rp, w)
    ell = max(_dot(x, yr), TINY)
    t = max(-_dot(yr, d) * ell / _dot(yr, yr), EPS)

    def scaled(yr_, Hs_, t_, y_, A_, F_):
        c = t_ / ell
        for q in range(3):
            y_[q] = yr_[q] / ell
            F_[q] = t_ * y_[q] + d[q]
        for q in range(6):
            A_[q] = Hs_[q] * c
        return _dot(F_, F_)

    fn2 = scaled(yr, Hs, t, y, A, F)
    delta = delta0
    small_newton = False
    Ainv, S6, rr, dxN, gx, Ag = buf[57:63], buf[63:69], buf[69:72], buf[72:75], buf[75:78], \
        buf[78:81]
    px, xt, yrt, Hst, yt, At, Ft, Ap = buf[81:84], buf[84:87], buf[87:90], buf[90:96], \
        buf[96:99], buf[99:105], buf[105:108], buf[108:111]
    it = 0
    while True:
        res = math.sqrt(fn2)
        done = (res <= tol or (small_newton and res <= srf * tol)) and t > 0
        if done or it == max_it or delta < 10 * EPS or not math.isfinite(fn2):
            status = 0 if done else (1 if it == max_it and math.isfinite(fn2) else 2)
            xw = np.empty(3)
            for r in range(3):
                xw[r] = Ri[r, 0] * x[0] + Ri[r, 1] * x[1] + Ri[r, 2] * x[2]
            return xw, t / ell, it, status
        lam = max((A[0] + A[3] + A[5]) / 3, TINY)
        S6[0], S6[1], S6[2] = A[0] + lam * x[0] * x[0], A[1] + lam * x[0] * x[1], \
            A[2] + lam * x[0] * x[2]
        S6[3], S6[4], S6[5] = A[3] + lam * x[1] * x[1], A[4] + lam * x[1] * x[2], \
            A[5] + lam * x[2] * x[2]
        det = _sym_inv(S6, Ainv)
        dtN = -_dot(x, F) / _dot(x, y)
        for q in range(3):
            rr[q] = F[q] + y[q] * dtN
        _smv(Ainv, rr, dxN)
        for q in range(3):
            dxN[q] = -dxN[q]
        _smv(A, F, gx)
        gt = _dot(y, F)
        _smv(A, gx, Ag)
        Jg0, Jg1, Jg2 = Ag[0] + y[0] * gt, Ag[1] + y[1] * gt, Ag[2] + y[2] * gt
        Jg_b = 2 * _dot(x, gx)
        g2 = _dot(gx, gx) + gt * gt
        den = Jg0 * Jg0 + Jg1 * Jg1 + Jg2 * Jg2 + Jg_b * Jg_b
        alpha = g2 / (den if den >= TINY else TINY)
        gnorm = math.sqrt(g2)
        nC = alpha * gnorm
        nN = math.sqrt(_dot(dxN, dxN) + dtN * dtN)
        newton_ok = math.isfinite(nN) and det > 0
        use_newton = newton_ok and nN <= delta
        small_newton = use_newton and nN <= step_tol
        clip = nC >= delta
        use_sd = (not use_newton) and (clip or not newton_ok)
        if use_newton:
            for q in range(3):
                px[q] = dxN[q]
            pt = dtN
        elif use_sd:
            sc = delta / (gnorm if gnorm >= TINY else TINY) if clip else alpha
            for q in range(3):
                px[q] = -sc * gx[q]
            pt = -sc * gt
        else:
            pC0, pC1, pC2, pCt = -alpha * gx[0], -alpha * gx[1], -alpha * gx[2], -alpha * gt
            d0, d1, d2, ddt = dxN[0] - pC0, dxN[1] - pC1, dxN[2] - pC2, dtN - pCt
            qa = d0 * d0 + d1 * d1 + d2 * d2 + ddt * ddt
            qb = 2 * (pC0 * d0 + pC1 * d1 + pC2 * d2 + pCt * ddt)
            qc = pC0 * pC0 + pC1 * pC1 + pC2 * pC2 + pCt * pCt - delta * delta
            disc = max(qb * qb - 4 * qa * qc, 0.0)
            tau = (-qb + math.sqrt(disc)) / max(2 * qa, TINY)
            tau = min(max(tau, 0.0), 1.0)
            px[0], px[1], px[2] = pC0 + tau * d0, pC1 + tau * d1, pC2 + tau * d2
            pt = pCt + tau * ddt
        for q in range(3):
            px[q] = px[q] if math.isfinite(px[q]) else 0.0
        pt = pt if math.isfinite(pt) else 0.0
        step = math.sqrt(_dot(px, px) + pt * pt)
        _smv(A, px, Ap)
        m0, m1, m2 = F[0] + Ap[0] + y[0] * pt, F[1] + Ap[1] + y[1] * pt, F[2] + Ap[2] + y[2] * pt
        mb = 2 * _dot(x, px)
        pred = fn2 - (m0 * m0 + m1 * m1 + m2 * m2 + mb * mb)
        for q in range(3):
            xt[q] = x[q] + px[q]
        inv_n = 1 / math.sqrt(max(_dot(xt, xt), TINY))
        for q in range(3):
            xt[q] *= inv_n
        tt = t + pt
        _raw_y(Vi, pi, pii, rmi, Vj, pj, pij, rmj, Rij, xt, yrt, Hst, a, rp, w)
        fn2t = scaled(yrt, Hst, tt, yt, At, Ft)
        rho = (fn2 - fn2t) / (pred if pred >= TINY else TINY)
        if not (math.isfinite(fn2t) and tt > 0):
            rho = -1.0
        grow = rho > 0.75 and step >= 0.99 * delta
        if rho < 0.25:
            delta = 0.25 * step
        elif grow:
            delta = min(2 * delta, delta_max)
        if rho > eta:
            nxt = 1 / math.sqrt(_dot(xt, xt))
            for q in range(3):
                x[q] = xt[q] * nxt
                y[q] = yt[q]
                F[q] = Ft[q]
            for q in range(6):
                A[q] = At[q]
            t = tt
            fn2 = fn2t
        it += 1


@njit(cache=True, parallel=True)
def solve_batch(dhat, R_i, V_i, p_i, R_j, V_j, p_j, prm, x, sig, iters, status):
    """The direct solve of B pairs (shared vertices and p), over numba's threads."""
    n_max = max(V_i.shape[0], V_j.shape[0])
    for b in prange(dhat.shape[0]):
        a, rp = np.empty(n_max), np.empty(n_max)
        xw, s, it, st = _solve_pair(V_i, p_i, V_j, p_j, R_i[b], R_j[b], dhat[b], prm, a, rp)
        x[b, 0], x[b, 1], x[b, 2] = xw[0], xw[1], xw[2]
        sig[b] = s
        iters[b] = it
        status[b] = st

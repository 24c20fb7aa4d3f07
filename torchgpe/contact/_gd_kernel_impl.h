/* Body of the growth-distance kernel, included by _gd_kernel.c once per precision with
 * REAL (double / float), SUFFIX (f64 / f32), ZMIN, UMIN and the machine constants set.
 *
 * It is the per-pair twin of torchgpe/contact/_solver.py (the PyTorch reference path):
 * the same residual, the same trust-region dogleg, the same continuation in p, the same
 * stopping rules, with every algorithm constant passed in from Python (params[], laid out
 * as _kernels.GD_PARAMS). See _solver.py's docstring for the mathematics.
 */
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define FN(name) CAT(name, SUFFIX)

typedef struct {
    const REAL *V; /* (n, 3) centred vertices */
    int64_t n;
    REAL p;
    REAL r_min; /* below this vertex ratio r^p is under exp(ZMIN): skipped */
    int64_t p_int; /* p where it is an integer up to MAX_INT_POWER (r^p by squaring), else 0 */
} FN(body_t);

/* r^k by binary powering (k >= 1) */
static inline REAL FN(ipow)(REAL r, int64_t k) {
    REAL out = 1, base = r;
    while (k) {
        if (k & 1) out *= base;
        base *= base;
        k >>= 1;
    }
    return out;
}

static void FN(set_p)(FN(body_t) *b, REAL p) {
    b->p = p;
    b->r_min = EXP((REAL)ZMIN / p);
    b->p_int = (p == (REAL)(int64_t)p && p <= MAX_INT_POWER) ? (int64_t)p : 0;
}

/* Support point s (3) and ds/dx H (6: 00 01 02 11 12 22) of a centred body at direction
 * x. Optionally the per-vertex terms w = u^(p-1), e = u^(p-2), lu = log u (0 where
 * inactive). Returns h, or 0 where no vertex is active (x = 0 or a bad body). */
static REAL FN(support)(const FN(body_t) *b, const REAL *x, REAL *s, REAL *H, REAL *a,
                        REAL *rp, REAL *w_out, REAL *e_out, REAL *lu_out) {
    const REAL *V = b->V;
    const int64_t n = b->n;
    const REAL p = b->p;
    REAL amax = 0;
    for (int64_t k = 0; k < n; ++k) {
        const REAL *v = V + 3 * k;
        REAL ak = v[0] * x[0] + v[1] * x[1] + v[2] * x[2];
        a[k] = ak;
        if (ak > amax) amax = ak;
    }
    for (int q = 0; q < 3; ++q) s[q] = 0;
    if (H)
        for (int q = 0; q < 6; ++q) H[q] = 0;
    if (w_out)
        for (int64_t k = 0; k < n; ++k) w_out[k] = e_out[k] = lu_out[k] = 0;
    if (!(amax > 0)) return 0;
    const REAL inv_amax = 1 / amax;
    const REAL r_min = b->r_min;
    REAL S = 0;
    for (int64_t k = 0; k < n; ++k) {
        REAL r = a[k] * inv_amax;
        if (r > r_min) {
            REAL t = b->p_int ? FN(ipow)(r, b->p_int) : EXP(p * LOG(r));
            rp[k] = t;
            S += t;
        } else {
            rp[k] = 0;
        }
    }
    const REAL logS_p = LOG(S) / p;          /* S >= 1 (the largest vertex gives 1) */
    const REAL h = amax * EXP(logS_p);
    const REAL inv_h = 1 / h;
    const REAL inv_S = 1 / S;
    REAL M[6] = {0, 0, 0, 0, 0, 0};
    for (int64_t k = 0; k < n; ++k) {
        if (rp[k] == 0) continue;
        const REAL *v = V + 3 * k;
        REAL u = a[k] * inv_h;
        REAL up = rp[k] * inv_S;             /* u^p */
        REAL e = up / (u * u);               /* u^(p-2); u^2 >= r_min^2 stays normal */
        REAL w = e * u;
        s[0] += w * v[0];
        s[1] += w * v[1];
        s[2] += w * v[2];
        if (H) {
            M[0] += e * v[0] * v[0];
            M[1] += e * v[0] * v[1];
            M[2] += e * v[0] * v[2];
            M[3] += e * v[1] * v[1];
            M[4] += e * v[1] * v[2];
            M[5] += e * v[2] * v[2];
        }
        if (w_out) {
            w_out[k] = w;
            e_out[k] = e;
            lu_out[k] = LOG(u);
        }
    }
    if (H) {
        const REAL c = (p - 1) * inv_h;
        H[0] = (M[0] - s[0] * s[0]) * c;
        H[1] = (M[1] - s[0] * s[1]) * c;
        H[2] = (M[2] - s[0] * s[2]) * c;
        H[3] = (M[3] - s[1] * s[1]) * c;
        H[4] = (M[4] - s[1] * s[2]) * c;
        H[5] = (M[5] - s[2] * s[2]) * c;
    }
    return h;
}

/* ---- small algebra: row-major 3x3 R, symmetric S6 = (00 01 02 11 12 22) */
static inline void FN(mv)(const REAL *R, const REAL *x, REAL *y) {
    y[0] = R[0] * x[0] + R[1] * x[1] + R[2] * x[2];
    y[1] = R[3] * x[0] + R[4] * x[1] + R[5] * x[2];
    y[2] = R[6] * x[0] + R[7] * x[1] + R[8] * x[2];
}
static inline void FN(mtv)(const REAL *R, const REAL *x, REAL *y) {
    y[0] = R[0] * x[0] + R[3] * x[1] + R[6] * x[2];
    y[1] = R[1] * x[0] + R[4] * x[1] + R[7] * x[2];
    y[2] = R[2] * x[0] + R[5] * x[1] + R[8] * x[2];
}
static inline void FN(smv)(const REAL *S, const REAL *x, REAL *y) {
    y[0] = S[0] * x[0] + S[1] * x[1] + S[2] * x[2];
    y[1] = S[1] * x[0] + S[3] * x[1] + S[4] * x[2];
    y[2] = S[2] * x[0] + S[4] * x[1] + S[5] * x[2];
}
static inline REAL FN(dot)(const REAL *a, const REAL *b) {
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}
/* R S R^T for symmetric S */
static void FN(congruence)(const REAL *R, const REAL *S, REAL *out) {
    REAL T[9]; /* T = R S */
    for (int r = 0; r < 3; ++r) {
        const REAL *Rr = R + 3 * r;
        T[3 * r + 0] = Rr[0] * S[0] + Rr[1] * S[1] + Rr[2] * S[2];
        T[3 * r + 1] = Rr[0] * S[1] + Rr[1] * S[3] + Rr[2] * S[4];
        T[3 * r + 2] = Rr[0] * S[2] + Rr[1] * S[4] + Rr[2] * S[5];
    }
    static const int ia[6] = {0, 0, 0, 1, 1, 2}, ib[6] = {0, 1, 2, 1, 2, 2};
    for (int q = 0; q < 6; ++q) {
        const REAL *Ta = T + 3 * ia[q], *Rb = R + 3 * ib[q];
        out[q] = Ta[0] * Rb[0] + Ta[1] * Rb[1] + Ta[2] * Rb[2];
    }
}
/* inverse of a symmetric 3x3 (adjugate); returns the determinant */
static REAL FN(sym_inv)(const REAL *S, REAL *inv) {
    REAL c[6];
    c[0] = S[3] * S[5] - S[4] * S[4];
    c[1] = S[2] * S[4] - S[1] * S[5];
    c[2] = S[1] * S[4] - S[2] * S[3];
    c[3] = S[0] * S[5] - S[2] * S[2];
    c[4] = S[1] * S[2] - S[0] * S[4];
    c[5] = S[0] * S[3] - S[1] * S[1];
    REAL det = S[0] * c[0] + S[1] * c[1] + S[2] * c[2];
    for (int q = 0; q < 6; ++q) inv[q] = c[q] / det;
    return det;
}
/* (A + lam x x^T)^-1, lam = max(trace(A)/3, tiny); returns the determinant */
static REAL FN(bordered_inverse)(const REAL *A, const REAL *x, REAL *inv) {
    REAL lam = (A[0] + A[3] + A[5]) / 3;
    if (!(lam >= TINY)) lam = TINY;
    REAL S[6] = {A[0] + lam * x[0] * x[0], A[1] + lam * x[0] * x[1], A[2] + lam * x[0] * x[2],
                 A[3] + lam * x[1] * x[1], A[4] + lam * x[1] * x[2], A[5] + lam * x[2] * x[2]};
    return FN(sym_inv)(S, inv);
}
static inline REAL FN(finite_or_zero)(REAL v) { return isfinite(v) ? v : 0; }

/* ---- the residual in body i's frame */
typedef struct {
    const REAL *d;   /* (3) R_i^T dhat */
    const REAL *Rij; /* (9) R_i^T R_j */
    FN(body_t) bi, bj;
    REAL *a, *rp;    /* scratch (n_max) */
} FN(pair_t);

/* raw y = s_i(x) - Rij s_j(-Rij^T x) and H_i + Rij H_j Rij^T */
static void FN(raw_y)(FN(pair_t) *P, const REAL *x, REAL *y, REAL *Hs) {
    REAL si[3], Hi[6], xj[3], sj[3], Hj[6], t[3], Hc[6];
    FN(support)(&P->bi, x, si, Hi, P->a, P->rp, 0, 0, 0);
    FN(mtv)(P->Rij, x, xj);
    xj[0] = -xj[0]; xj[1] = -xj[1]; xj[2] = -xj[2];
    FN(support)(&P->bj, xj, sj, Hj, P->a, P->rp, 0, 0, 0);
    FN(mv)(P->Rij, sj, t);
    for (int q = 0; q < 3; ++q) y[q] = si[q] - t[q];
    FN(congruence)(P->Rij, Hj, Hc);
    for (int q = 0; q < 6; ++q) Hs[q] = Hi[q] + Hc[q];
}

/* y, A, F at (x, t) from raw terms (y_raw, Hs) */
static REAL FN(scaled)(const REAL *d, const REAL *y_raw, const REAL *Hs, REAL t, REAL ell,
                       REAL *y, REAL *A, REAL *F) {
    REAL inv_ell = 1 / ell, c = t * inv_ell;
    for (int q = 0; q < 3; ++q) {
        y[q] = FN(finite_or_zero)(y_raw[q] * inv_ell);
        F[q] = t * y[q] + d[q];
    }
    for (int q = 0; q < 6; ++q) A[q] = Hs[q] * c;
    return FN(dot)(F, F);
}

typedef struct {
    REAL sig, res;
    int64_t it, status;
} FN(outcome_t);

/* Trust-region dogleg on eq. 7 from the unit x (3, updated in place). */
static FN(outcome_t) FN(dogleg)(FN(pair_t) *P, REAL *x, int64_t max_it, REAL tol,
                                const double *prm) {
    const REAL *d = P->d;
    const REAL eps = EPS, tiny = TINY;
    const REAL step_tol = (REAL)prm[P_STEP_TOL], eta = (REAL)prm[P_ETA];
    const REAL delta_max = (REAL)prm[P_DELTA_MAX];
    const REAL srf = (REAL)prm[P_STEP_RESIDUAL_FACTOR];
    REAL yr[3], Hs[6], y[3], A[6], F[3];
    FN(raw_y)(P, x, yr, Hs);
    if (FN(dot)(yr, d) >= 0) { /* a stale warm start: restart at -d */
        for (int q = 0; q < 3; ++q) x[q] = -d[q];
        FN(raw_y)(P, x, yr, Hs);
    }
    REAL ell = FN(dot)(x, yr);
    if (!(ell >= tiny)) ell = tiny;
    REAL t = -FN(dot)(yr, d) * ell / FN(dot)(yr, yr);
    if (!(t >= eps)) t = eps;
    REAL fn2 = FN(scaled)(d, yr, Hs, t, ell, y, A, F);
    REAL delta = (REAL)prm[P_DELTA0];
    int small_newton = 0;
    FN(outcome_t) out;
    for (int64_t it = 0;; ++it) {
        REAL res = SQRT(fn2);
        int done = (res <= tol || (small_newton && res <= srf * tol)) && t > 0;
        if (done || it == max_it || delta < 10 * eps || !isfinite(fn2)) {
            out.sig = t / ell;
            out.res = res;
            out.it = it;
            out.status = done ? (int64_t)prm[P_ST_CONVERGED]
                         : (it == max_it && isfinite(fn2)) ? (int64_t)prm[P_ST_MAX_ITERATIONS]
                                                           : (int64_t)prm[P_ST_NUMERICAL];
            return out;
        }
        /* dogleg step for the model |F + J p|^2 */
        REAL Ainv[6];
        REAL det = FN(bordered_inverse)(A, x, Ainv);
        REAL dtN = -FN(dot)(x, F) / FN(dot)(x, y);
        REAL rr[3] = {F[0] + y[0] * dtN, F[1] + y[1] * dtN, F[2] + y[2] * dtN}, dxN[3];
        FN(smv)(Ainv, rr, dxN);
        dxN[0] = -dxN[0]; dxN[1] = -dxN[1]; dxN[2] = -dxN[2];
        REAL gx[3], Ag[3];
        FN(smv)(A, F, gx);
        REAL gt = FN(dot)(y, F);
        FN(smv)(A, gx, Ag);
        REAL Jg[3] = {Ag[0] + y[0] * gt, Ag[1] + y[1] * gt, Ag[2] + y[2] * gt};
        REAL Jg_b = 2 * FN(dot)(x, gx);
        REAL g2 = FN(dot)(gx, gx) + gt * gt;
        REAL den = FN(dot)(Jg, Jg) + Jg_b * Jg_b;
        REAL alpha = g2 / (den >= tiny ? den : tiny);
        REAL gnorm = SQRT(g2);
        REAL nC = alpha * gnorm;
        REAL nN = SQRT(FN(dot)(dxN, dxN) + dtN * dtN);
        int newton_ok = isfinite(nN) && det > 0;
        int use_newton = newton_ok && nN <= delta;
        small_newton = use_newton && nN <= step_tol;
        int clip = nC >= delta;
        int use_sd = !use_newton && (clip || !newton_ok);
        REAL px[3], pt;
        if (use_newton) {
            for (int q = 0; q < 3; ++q) px[q] = dxN[q];
            pt = dtN;
        } else if (use_sd) {
            REAL sc = clip ? delta / (gnorm >= tiny ? gnorm : tiny) : alpha;
            for (int q = 0; q < 3; ++q) px[q] = -sc * gx[q];
            pt = -sc * gt;
        } else { /* from the Cauchy point to the Newton point: |pC + tau dd| = delta */
            REAL pCx[3] = {-alpha * gx[0], -alpha * gx[1], -alpha * gx[2]}, pCt = -alpha * gt;
            REAL ddx[3] = {dxN[0] - pCx[0], dxN[1] - pCx[1], dxN[2] - pCx[2]}, ddt = dtN - pCt;
            REAL qa = FN(dot)(ddx, ddx) + ddt * ddt;
            REAL qb = 2 * (FN(dot)(pCx, ddx) + pCt * ddt);
            REAL qc = FN(dot)(pCx, pCx) + pCt * pCt - delta * delta;
            REAL disc = qb * qb - 4 * qa * qc;
            if (!(disc > 0)) disc = 0;
            REAL q2 = 2 * qa;
            REAL tau = (-qb + SQRT(disc)) / (q2 >= tiny ? q2 : tiny);
            tau = tau < 0 ? 0 : (tau > 1 ? 1 : tau);
            for (int q = 0; q < 3; ++q) px[q] = pCx[q] + tau * ddx[q];
            pt = pCt + tau * ddt;
        }
        for (int q = 0; q < 3; ++q) px[q] = FN(finite_or_zero)(px[q]);
        pt = FN(finite_or_zero)(pt);
        REAL step = SQRT(FN(dot)(px, px) + pt * pt);
        REAL Ap[3];
        FN(smv)(A, px, Ap);
        REAL model[3] = {F[0] + Ap[0] + y[0] * pt, F[1] + Ap[1] + y[1] * pt,
                         F[2] + Ap[2] + y[2] * pt};
        REAL model_b = 2 * FN(dot)(x, px);
        REAL pred = fn2 - (FN(dot)(model, model) + model_b * model_b);
        /* trial point (projected) */
        REAL xt[3] = {x[0] + px[0], x[1] + px[1], x[2] + px[2]};
        REAL nx2 = FN(dot)(xt, xt);
        REAL inv_n = 1 / SQRT(nx2 >= tiny ? nx2 : tiny);
        for (int q = 0; q < 3; ++q) xt[q] *= inv_n;
        REAL tt = t + pt;
        REAL yrt[3], Hst[6], yt[3], At[6], Ft[3];
        FN(raw_y)(P, xt, yrt, Hst);
        REAL fn2t = FN(scaled)(d, yrt, Hst, tt, ell, yt, At, Ft);
        REAL rho = (fn2 - fn2t) / (pred >= tiny ? pred : tiny);
        if (!(isfinite(fn2t) && tt > 0)) rho = -1;
        int accept = rho > eta;
        int grow = rho > (REAL)0.75 && step >= (REAL)0.99 * delta;
        if (rho < (REAL)0.25)
            delta = (REAL)0.25 * step;
        else if (grow)
            delta = 2 * delta < delta_max ? 2 * delta : delta_max;
        if (accept) {
            REAL nxt = 1 / SQRT(FN(dot)(xt, xt));
            for (int q = 0; q < 3; ++q) {
                x[q] = xt[q] * nxt;
                y[q] = yt[q];
                F[q] = Ft[q];
            }
            for (int q = 0; q < 6; ++q) A[q] = At[q];
            t = tt;
            fn2 = fn2t;
        }
    }
}

/* initial normal: exact for the bodies' second-moment ellipsoids (local frame of i) */
static void FN(ellipsoid_guess)(FN(pair_t) *P, REAL *x) {
    REAL Si[6] = {0, 0, 0, 0, 0, 0}, Sj[6] = {0, 0, 0, 0, 0, 0}, Sc[6], Q[6], Qinv[6];
    static const int ia[6] = {0, 0, 0, 1, 1, 2}, ib[6] = {0, 1, 2, 1, 2, 2};
    for (int body = 0; body < 2; ++body) {
        const FN(body_t) *b = body ? &P->bj : &P->bi;
        REAL *S = body ? Sj : Si;
        for (int64_t k = 0; k < b->n; ++k) {
            const REAL *v = b->V + 3 * k;
            for (int q = 0; q < 6; ++q) S[q] += v[ia[q]] * v[ib[q]];
        }
        for (int q = 0; q < 6; ++q) S[q] /= (REAL)b->n;
    }
    FN(congruence)(P->Rij, Sj, Sc);
    for (int q = 0; q < 6; ++q) Q[q] = Si[q] + Sc[q];
    FN(sym_inv)(Q, Qinv);
    FN(smv)(Qinv, P->d, x);
    REAL n = SQRT(FN(dot)(x, x));
    if (isfinite(n) && n > 0) {
        for (int q = 0; q < 3; ++q) x[q] = -x[q] / n;
    } else {
        for (int q = 0; q < 3; ++q) x[q] = -P->d[q];
    }
}

/* Direct solve, then continuation in p for elements that did not converge. */
static FN(outcome_t) FN(solve_pair)(FN(pair_t) *P, REAL *x, const double *prm) {
    const int64_t max_it = (int64_t)prm[P_MAX_ITERATIONS];
    const REAL tol = (REAL)prm[P_TOL];
    const int64_t direct = max_it < (int64_t)prm[P_DIRECT_BUDGET] ? max_it
                                                                  : (int64_t)prm[P_DIRECT_BUDGET];
    FN(outcome_t) out = FN(dogleg)(P, x, direct, tol, prm);
    const REAL p_i = P->bi.p, p_j = P->bj.p;
    const REAL p_max = p_i > p_j ? p_i : p_j;
    if (out.status == (int64_t)prm[P_ST_CONVERGED] || !(p_max > (REAL)prm[P_P0])) return out;
    int64_t total = out.it;
    FN(ellipsoid_guess)(P, x);
    REAL stage_p = (REAL)prm[P_P0];
    for (;;) {
        int last = stage_p >= p_max;
        FN(set_p)(&P->bi, p_i < stage_p ? p_i : stage_p);
        FN(set_p)(&P->bj, p_j < stage_p ? p_j : stage_p);
        out = FN(dogleg)(P, x, last ? max_it : (int64_t)prm[P_STAGE_BUDGET],
                         last ? tol : (REAL)prm[P_STAGE_TOL], prm);
        total += out.it;
        if (last) break;
        stage_p *= (REAL)prm[P_P_FACTOR];
    }
    out.it = total;
    return out;
}

typedef struct {
    int64_t lo, hi, n_max;
    const double *prm;
    const REAL *dhat, *R_i, *V_i, *p_i, *R_j, *V_j, *p_j, *x0;
    int64_t n_i, n_j, V_i_stride, V_j_stride, p_i_stride, p_j_stride;
    REAL *x, *sig, *res, *arm_i, *arm_j;
    int64_t *iters, *status;
    /* derivative terms (NULL: not wanted) */
    REAL *y, *Ainv, *xl_i, *h_i, *s_i, *H_i, *w_i, *e_i, *lu_i;
    REAL *xl_j, *h_j, *s_j, *H_j, *w_j, *e_j, *lu_j;
    int failed; /* workspace allocation failed */
} FN(job_t);

static void FN(sym6_to_full)(const REAL *S, REAL *M) {
    M[0] = S[0]; M[1] = S[1]; M[2] = S[2];
    M[3] = S[1]; M[4] = S[3]; M[5] = S[4];
    M[6] = S[2]; M[7] = S[4]; M[8] = S[5];
}

static void FN(run)(FN(job_t) *J) {
    REAL *scratch = (REAL *)malloc(sizeof(REAL) * 2 * (size_t)(J->n_max > 0 ? J->n_max : 1));
    if (!scratch) {
        J->failed = 1;
        return;
    }
    for (int64_t b = J->lo; b < J->hi; ++b) {
        const REAL *Ri = J->R_i + 9 * b, *Rj = J->R_j + 9 * b, *dh = J->dhat + 3 * b;
        REAL Rij[9], d[3], x[3];
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c)
                Rij[3 * r + c] = Ri[r] * Rj[c] + Ri[3 + r] * Rj[3 + c] + Ri[6 + r] * Rj[6 + c];
        FN(mtv)(Ri, dh, d);
        FN(pair_t) P;
        P.d = d;
        P.Rij = Rij;
        P.bi.V = J->V_i + J->V_i_stride * b;
        P.bi.n = J->n_i;
        P.bj.V = J->V_j + J->V_j_stride * b;
        P.bj.n = J->n_j;
        FN(set_p)(&P.bi, J->p_i[J->p_i_stride * b]);
        FN(set_p)(&P.bj, J->p_j[J->p_j_stride * b]);
        P.a = scratch;
        P.rp = scratch + J->n_max;
        if (J->x0) {
            FN(mtv)(Ri, J->x0 + 3 * b, x);
            REAL n = SQRT(FN(dot)(x, x));
            if (n > 0 && isfinite(n)) {
                for (int q = 0; q < 3; ++q) x[q] /= n;
            } else {
                for (int q = 0; q < 3; ++q) x[q] = -d[q];
            }
        } else {
            FN(ellipsoid_guess)(&P, x);
        }
        FN(outcome_t) o = FN(solve_pair)(&P, x, J->prm);
        /* restore the bodies' own p (continuation clamps them) */
        FN(set_p)(&P.bi, J->p_i[J->p_i_stride * b]);
        FN(set_p)(&P.bj, J->p_j[J->p_j_stride * b]);
        REAL xw[3];
        FN(mv)(Ri, x, xw);
        for (int q = 0; q < 3; ++q) J->x[3 * b + q] = xw[q];
        J->sig[b] = o.sig;
        J->res[b] = o.res;
        J->iters[b] = o.it;
        J->status[b] = o.status;
        /* terms at the solution, in each body's own frame */
        REAL xli[3] = {x[0], x[1], x[2]}, xlj[3];
        FN(mtv)(Rij, x, xlj);
        xlj[0] = -xlj[0]; xlj[1] = -xlj[1]; xlj[2] = -xlj[2];
        const int terms = J->y != 0;
        REAL si[3], sj[3], Hi[6], Hj[6];
        REAL hi = FN(support)(&P.bi, xli, si, Hi, P.a, P.rp, terms ? J->w_i + J->n_i * b : 0,
                              terms ? J->e_i + J->n_i * b : 0, terms ? J->lu_i + J->n_i * b : 0);
        REAL hj = FN(support)(&P.bj, xlj, sj, Hj, P.a, P.rp, terms ? J->w_j + J->n_j * b : 0,
                              terms ? J->e_j + J->n_j * b : 0, terms ? J->lu_j + J->n_j * b : 0);
        REAL ai[3], aj[3];
        FN(mv)(Ri, si, ai);
        FN(mv)(Rj, sj, aj);
        for (int q = 0; q < 3; ++q) {
            J->arm_i[3 * b + q] = ai[q];
            J->arm_j[3 * b + q] = aj[q];
        }
        if (!terms) continue;
        REAL Hc[6], A[6], Ainv_l[6], Ainv_w[6];
        FN(congruence)(Rij, Hj, Hc);
        for (int q = 0; q < 6; ++q) A[q] = o.sig * (Hi[q] + Hc[q]);
        FN(bordered_inverse)(A, x, Ainv_l);
        FN(congruence)(Ri, Ainv_l, Ainv_w);
        for (int q = 0; q < 6; ++q) J->Ainv[6 * b + q] = Ainv_w[q];
        for (int q = 0; q < 3; ++q) {
            J->y[3 * b + q] = ai[q] - aj[q];
            J->xl_i[3 * b + q] = xli[q];
            J->xl_j[3 * b + q] = xlj[q];
            J->s_i[3 * b + q] = si[q];
            J->s_j[3 * b + q] = sj[q];
        }
        J->h_i[b] = hi;
        J->h_j[b] = hj;
        FN(sym6_to_full)(Hi, J->H_i + 9 * b);
        FN(sym6_to_full)(Hj, J->H_j + 9 * b);
    }
    free(scratch);
}

static void *FN(worker)(void *arg) {
    FN(run)((FN(job_t) *)arg);
    return 0;
}

/* Solve B pairs on up to nthreads threads. Returns 0, or -1 if a workspace could not be
 * allocated (or a thread not started; its share then runs on the calling thread). */
int64_t FN(tg_gd_solve)(int64_t B, int64_t nthreads, const double *prm, const REAL *dhat,
                        const REAL *R_i, const REAL *V_i, int64_t n_i, int64_t V_i_stride,
                        const REAL *p_i, int64_t p_i_stride, const REAL *R_j, const REAL *V_j,
                        int64_t n_j, int64_t V_j_stride, const REAL *p_j, int64_t p_j_stride,
                        const REAL *x0, REAL *x, REAL *sig, int64_t *iters, REAL *res,
                        int64_t *status, REAL *arm_i, REAL *arm_j, REAL *y, REAL *Ainv,
                        REAL *xl_i, REAL *h_i, REAL *s_i, REAL *H_i, REAL *w_i, REAL *e_i,
                        REAL *lu_i, REAL *xl_j, REAL *h_j, REAL *s_j, REAL *H_j, REAL *w_j,
                        REAL *e_j, REAL *lu_j) {
    FN(job_t) base = {0, B, n_i > n_j ? n_i : n_j, prm, dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0,
                      n_i, n_j, V_i_stride, V_j_stride, p_i_stride, p_j_stride,
                      x, sig, res, arm_i, arm_j, iters, status,
                      y, Ainv, xl_i, h_i, s_i, H_i, w_i, e_i, lu_i,
                      xl_j, h_j, s_j, H_j, w_j, e_j, lu_j, 0};
    if (nthreads > B / MIN_PAIRS_PER_THREAD) nthreads = B / MIN_PAIRS_PER_THREAD;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    if (nthreads <= 1) {
        FN(run)(&base);
        return base.failed ? -1 : 0;
    }
    FN(job_t) jobs[MAX_THREADS];
    pthread_t th[MAX_THREADS];
    int started[MAX_THREADS];
    for (int64_t k = 0; k < nthreads; ++k) {
        jobs[k] = base;
        jobs[k].lo = B * k / nthreads;
        jobs[k].hi = B * (k + 1) / nthreads;
        started[k] = k > 0 && pthread_create(&th[k], 0, FN(worker), &jobs[k]) == 0;
    }
    for (int64_t k = 0; k < nthreads; ++k)
        if (!started[k]) FN(run)(&jobs[k]);
    int failed = 0;
    for (int64_t k = 0; k < nthreads; ++k) {
        if (started[k]) pthread_join(th[k], 0);
        failed |= jobs[k].failed;
    }
    return failed ? -1 : 0;
}

#undef FN
#undef CAT
#undef CAT_

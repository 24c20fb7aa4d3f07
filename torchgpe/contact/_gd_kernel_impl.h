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
    int64_t n_max;
    const double *prm;
    const REAL *dhat, *R_i, *V_i, *p_i, *R_j, *V_j, *p_j, *x0;
    int64_t n_i, n_j, V_i_stride, V_j_stride, p_i_stride, p_j_stride;
    REAL *x, *sig, *res, *arm_i, *arm_j;
    int64_t *iters, *status;
    /* derivative terms (NULL: not wanted) */
    REAL *y, *Ainv, *xl_i, *h_i, *s_i, *H_i, *w_i, *e_i, *lu_i;
    REAL *xl_j, *h_j, *s_j, *H_j, *w_j, *e_j, *lu_j;
} FN(job_t);

static void FN(sym6_to_full)(const REAL *S, REAL *M) {
    M[0] = S[0]; M[1] = S[1]; M[2] = S[2];
    M[3] = S[1]; M[4] = S[3]; M[5] = S[4];
    M[6] = S[2]; M[7] = S[4]; M[8] = S[5];
}

#ifdef TG_CERTIFY_IN_DOUBLE
/* The smooth support point s (3) of float vertices V (n, 3) at a double direction x, in
 * double: s = sum_k r_k^(p-1) v_k / (sum_k r_k^p)^((p-1)/p), r_k = max(v_k.x, 0)/max. */
static void FN(support_in_double)(const REAL *V, int64_t n, double p, const double *x,
                                  double *s) {
    double amax = 0;
    for (int64_t k = 0; k < n; ++k) {
        double a = V[3 * k] * x[0] + V[3 * k + 1] * x[1] + V[3 * k + 2] * x[2];
        if (a > amax) amax = a;
    }
    s[0] = s[1] = s[2] = 0;
    if (!(amax > 0)) return;
    double sum = 0;
    for (int64_t k = 0; k < n; ++k) {
        double a = (V[3 * k] * x[0] + V[3 * k + 1] * x[1] + V[3 * k + 2] * x[2]) / amax;
        if (!(a > 0)) continue;
        double w = pow(a, p - 1);
        sum += w * a;
        for (int q = 0; q < 3; ++q) s[q] += w * V[3 * k + q];
    }
    double f = pow(sum, -(p - 1) / p);
    for (int q = 0; q < 3; ++q) s[q] *= f;
}

/* |sig (a_i - a_j) + dhat| of eq. 7 in double at a float solution (x world, sig) */
static double FN(residual_in_double)(const REAL *Ri, const REAL *Rj, const REAL *dh,
                                     const REAL *Vi, int64_t n_i, REAL p_i, const REAL *Vj,
                                     int64_t n_j, REAL p_j, const REAL *x, REAL sig) {
    double xd[3] = {x[0], x[1], x[2]}, nx = sqrt(xd[0] * xd[0] + xd[1] * xd[1] + xd[2] * xd[2]);
    double xi[3], xj[3], si[3], sj[3], F[3];
    for (int q = 0; q < 3; ++q) xd[q] /= nx;
    for (int q = 0; q < 3; ++q) {
        xi[q] = Ri[q] * xd[0] + Ri[3 + q] * xd[1] + Ri[6 + q] * xd[2];
        xj[q] = -(Rj[q] * xd[0] + Rj[3 + q] * xd[1] + Rj[6 + q] * xd[2]);
    }
    FN(support_in_double)(Vi, n_i, p_i, xi, si);
    FN(support_in_double)(Vj, n_j, p_j, xj, sj);
    for (int q = 0; q < 3; ++q) {
        double ai = Ri[3 * q] * si[0] + Ri[3 * q + 1] * si[1] + Ri[3 * q + 2] * si[2];
        double aj = Rj[3 * q] * sj[0] + Rj[3 * q + 1] * sj[1] + Rj[3 * q + 2] * sj[2];
        F[q] = (double)sig * (ai - aj) + dh[q];
    }
    return sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2]);
}
#endif

/* One pair's solution and the terms at it. */
typedef struct {
    REAL x[3];        /* unit normal, world */
    REAL sig, res;
    int64_t it, status;
    REAL xl_i[3], xl_j[3]; /* the support directions in each body's frame */
    REAL s_i[3], s_j[3];   /* support points, body frames */
    REAL H_i[6], H_j[6];   /* ds/dx, body frames */
    REAL h_i, h_j;
    REAL a_i[3], a_j[3];   /* arms R s (world) */
    REAL Ainv[6];          /* A_hat^{-1}, world (with terms) */
} FN(sol_t);

/* Solve one pair: rotations Ri, Rj, unit world dhat, centred vertices and exponents,
 * optional world initial normal x0 (else the ellipsoid guess). With terms, also A_hat^-1
 * and the per-vertex terms (w, e, lu: NULL for none). scratch holds 2 n_max. */
static void FN(solve_one)(const REAL *Ri, const REAL *Rj, const REAL *dh, const REAL *Vi,
                          int64_t n_i, REAL p_i, const REAL *Vj, int64_t n_j, REAL p_j,
                          const REAL *x0, REAL *scratch, int64_t n_max, const double *prm,
                          int terms, REAL *w_i, REAL *e_i, REAL *lu_i, REAL *w_j, REAL *e_j,
                          REAL *lu_j, FN(sol_t) *S) {
    REAL Rij[9], d[3], x[3];
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
            Rij[3 * r + c] = Ri[r] * Rj[c] + Ri[3 + r] * Rj[3 + c] + Ri[6 + r] * Rj[6 + c];
    FN(mtv)(Ri, dh, d);
    FN(pair_t) P;
    P.d = d;
    P.Rij = Rij;
    P.bi.V = Vi;
    P.bi.n = n_i;
    P.bj.V = Vj;
    P.bj.n = n_j;
    FN(set_p)(&P.bi, p_i);
    FN(set_p)(&P.bj, p_j);
    P.a = scratch;
    P.rp = scratch + n_max;
    if (x0) {
        FN(mtv)(Ri, x0, x);
        REAL n = SQRT(FN(dot)(x, x));
        if (n > 0 && isfinite(n)) {
            for (int q = 0; q < 3; ++q) x[q] /= n;
        } else {
            for (int q = 0; q < 3; ++q) x[q] = -d[q];
        }
    } else {
        FN(ellipsoid_guess)(&P, x);
    }
    FN(outcome_t) o = FN(solve_pair)(&P, x, prm);
    /* restore the bodies' own p (continuation clamps them) */
    FN(set_p)(&P.bi, p_i);
    FN(set_p)(&P.bj, p_j);
    FN(mv)(Ri, x, S->x);
#ifdef TG_CERTIFY_IN_DOUBLE
    /* a float solution counts as converged only if eq. 7 holds in double too (float
     * rounding through a needle's or a plate's sharp faces can fake convergence) */
    if (o.status == (int64_t)prm[P_ST_CONVERGED] &&
        !(FN(residual_in_double)(Ri, Rj, dh, Vi, n_i, p_i, Vj, n_j, p_j, S->x, o.sig) <=
          prm[P_CERTIFY_TOL]))
        o.status = (int64_t)prm[P_ST_NUMERICAL];
#endif
    S->sig = o.sig;
    S->res = o.res;
    S->it = o.it;
    S->status = o.status;
    /* terms at the solution, in each body's own frame */
    for (int q = 0; q < 3; ++q) S->xl_i[q] = x[q];
    FN(mtv)(Rij, x, S->xl_j);
    for (int q = 0; q < 3; ++q) S->xl_j[q] = -S->xl_j[q];
    S->h_i = FN(support)(&P.bi, S->xl_i, S->s_i, S->H_i, P.a, P.rp, w_i, e_i, lu_i);
    S->h_j = FN(support)(&P.bj, S->xl_j, S->s_j, S->H_j, P.a, P.rp, w_j, e_j, lu_j);
    FN(mv)(Ri, S->s_i, S->a_i);
    FN(mv)(Rj, S->s_j, S->a_j);
    if (!terms) return;
    REAL Hc[6], A[6], Ainv_l[6];
    FN(congruence)(Rij, S->H_j, Hc);
    for (int q = 0; q < 6; ++q) A[q] = o.sig * (S->H_i[q] + Hc[q]);
    FN(bordered_inverse)(A, x, Ainv_l);
    FN(congruence)(Ri, Ainv_l, S->Ainv);
}

/* ---- threads: a range function over [lo, hi) run on up to nthreads threads */
typedef void (*FN(range_fn))(const void *ctx, int64_t lo, int64_t hi, int *failed);
typedef struct {
    FN(range_fn) fn;
    const void *ctx;
    int64_t lo, hi;
    int failed; /* a workspace allocation failed */
} FN(task_t);

static void *FN(task_main)(void *arg) {
    FN(task_t) *t = (FN(task_t) *)arg;
    t->fn(t->ctx, t->lo, t->hi, &t->failed);
    return 0;
}

/* Returns 0, or -1 if a workspace could not be allocated (a thread that does not start
 * has its share run on the calling thread). */
static int64_t FN(parallel_for)(FN(range_fn) fn, const void *ctx, int64_t B, int64_t nthreads) {
    if (nthreads > B / MIN_PAIRS_PER_THREAD) nthreads = B / MIN_PAIRS_PER_THREAD;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    if (nthreads < 1) nthreads = 1;
    FN(task_t) tasks[MAX_THREADS];
    pthread_t th[MAX_THREADS];
    int started[MAX_THREADS];
    for (int64_t k = 0; k < nthreads; ++k) {
        FN(task_t) t = {fn, ctx, B * k / nthreads, B * (k + 1) / nthreads, 0};
        tasks[k] = t;
        started[k] = k > 0 && pthread_create(&th[k], 0, FN(task_main), &tasks[k]) == 0;
    }
    for (int64_t k = 0; k < nthreads; ++k)
        if (!started[k]) FN(task_main)(&tasks[k]);
    int failed = 0;
    for (int64_t k = 0; k < nthreads; ++k) {
        if (started[k]) pthread_join(th[k], 0);
        failed |= tasks[k].failed;
    }
    return failed ? -1 : 0;
}

static void FN(run)(const void *ctx, int64_t lo, int64_t hi, int *failed) {
    const FN(job_t) *J = (const FN(job_t) *)ctx;
    REAL *scratch = (REAL *)malloc(sizeof(REAL) * 2 * (size_t)(J->n_max > 0 ? J->n_max : 1));
    if (!scratch) {
        *failed = 1;
        return;
    }
    for (int64_t b = lo; b < hi; ++b) {
        const int terms = J->y != 0;
        FN(sol_t) S;
        FN(solve_one)(J->R_i + 9 * b, J->R_j + 9 * b, J->dhat + 3 * b,
                      J->V_i + J->V_i_stride * b, J->n_i, J->p_i[J->p_i_stride * b],
                      J->V_j + J->V_j_stride * b, J->n_j, J->p_j[J->p_j_stride * b],
                      J->x0 ? J->x0 + 3 * b : 0, scratch, J->n_max, J->prm, terms,
                      terms ? J->w_i + J->n_i * b : 0, terms ? J->e_i + J->n_i * b : 0,
                      terms ? J->lu_i + J->n_i * b : 0, terms ? J->w_j + J->n_j * b : 0,
                      terms ? J->e_j + J->n_j * b : 0, terms ? J->lu_j + J->n_j * b : 0, &S);
        for (int q = 0; q < 3; ++q) {
            J->x[3 * b + q] = S.x[q];
            J->arm_i[3 * b + q] = S.a_i[q];
            J->arm_j[3 * b + q] = S.a_j[q];
        }
        J->sig[b] = S.sig;
        J->res[b] = S.res;
        J->iters[b] = S.it;
        J->status[b] = S.status;
        if (!terms) continue;
        for (int q = 0; q < 6; ++q) J->Ainv[6 * b + q] = S.Ainv[q];
        for (int q = 0; q < 3; ++q) {
            J->y[3 * b + q] = S.a_i[q] - S.a_j[q];
            J->xl_i[3 * b + q] = S.xl_i[q];
            J->xl_j[3 * b + q] = S.xl_j[q];
            J->s_i[3 * b + q] = S.s_i[q];
            J->s_j[3 * b + q] = S.s_j[q];
        }
        J->h_i[b] = S.h_i;
        J->h_j[b] = S.h_j;
        FN(sym6_to_full)(S.H_i, J->H_i + 9 * b);
        FN(sym6_to_full)(S.H_j, J->H_j + 9 * b);
    }
    free(scratch);
}

/* ---- posed batches: object poses (and their tangents) against one environment pose */
typedef struct {
    int64_t n_max, k, m_i, n_i, m_j, n_j;
    const double *prm;
    const REAL *X, *dX, *V_i, *p_i, *c_i, *Xj, *V_j, *p_j, *c_j, *x0;
    REAL deg2;
    REAL *sigma, *x, *point, *wit_i, *wit_j, *res, *d_sigma, *d_x, *d_point;
    int64_t *iters, *status;
} FN(posed_t);

/* R of the quaternion q (w, x, y, z; any nonzero norm) and, with dq, its tangent dR */
static void FN(quat_matrix)(const REAL *q, const REAL *dq, REAL *R, REAL *dR) {
    /* scaled by the largest component first: |q|^2 neither overflows nor underflows */
    REAL amax = 0;
    for (int i = 0; i < 4; ++i) amax = fabs(q[i]) > amax ? fabs(q[i]) : amax;
    REAL qs[4] = {q[0] / amax, q[1] / amax, q[2] / amax, q[3] / amax};
    REAL nq = SQRT(qs[0] * qs[0] + qs[1] * qs[1] + qs[2] * qs[2] + qs[3] * qs[3]);
    REAL w = qs[0] / nq, x = qs[1] / nq, y = qs[2] / nq, z = qs[3] / nq;
    nq *= amax; /* |q|, for the tangent's normalisation */
    R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z); R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z); R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y); R[7] = 2 * (y * z + w * x); R[8] = 1 - 2 * (x * x + y * y);
    if (!dq) return;
    REAL ud = (w * dq[0] + x * dq[1] + y * dq[2] + z * dq[3]);
    REAL dw = (dq[0] - w * ud) / nq, dx = (dq[1] - x * ud) / nq;
    REAL dy = (dq[2] - y * ud) / nq, dz = (dq[3] - z * ud) / nq;
    dR[0] = -4 * (y * dy + z * dz);
    dR[1] = 2 * (x * dy + dx * y - w * dz - dw * z);
    dR[2] = 2 * (x * dz + dx * z + w * dy + dw * y);
    dR[3] = 2 * (x * dy + dx * y + w * dz + dw * z);
    dR[4] = -4 * (x * dx + z * dz);
    dR[5] = 2 * (y * dz + dy * z - w * dx - dw * x);
    dR[6] = 2 * (x * dz + dx * z - w * dy - dw * y);
    dR[7] = 2 * (y * dz + dy * z + w * dx + dw * x);
    dR[8] = -4 * (x * dx + y * dy);
}

static void FN(run_posed)(const void *ctx, int64_t lo, int64_t hi, int *failed) {
    const FN(posed_t) *J = (const FN(posed_t) *)ctx;
    REAL *scratch = (REAL *)malloc(sizeof(REAL) * 2 * (size_t)(J->n_max > 0 ? J->n_max : 1));
    if (!scratch) {
        *failed = 1;
        return;
    }
    const int64_t k = J->k, per = J->m_i * J->m_j;
    const int64_t conv = (int64_t)J->prm[P_ST_CONVERGED];
    REAL Rj[9];
    FN(quat_matrix)(J->Xj + 3, 0, Rj, 0);
    for (int64_t b = lo; b < hi; ++b) {
        const int64_t o = b / per, a = (b / J->m_j) % J->m_i, c = b % J->m_j;
        const REAL *X = J->X + 7 * o;
        REAL Ri[9], cw_i[3], cw_j[3], dvec[3], dh[3];
        FN(quat_matrix)(X + 3, 0, Ri, 0);
        FN(mv)(Ri, J->c_i + 3 * a, cw_i);
        FN(mv)(Rj, J->c_j + 3 * c, cw_j);
        for (int q = 0; q < 3; ++q) {
            cw_i[q] += X[q];
            cw_j[q] += J->Xj[q];
            dvec[q] = cw_i[q] - cw_j[q];
        }
        const REAL dd = FN(dot)(dvec, dvec);
        const int degenerate = dd <= J->deg2;
        const REAL dist = degenerate ? 0 : SQRT(dd);
        for (int q = 0; q < 3; ++q) dh[q] = degenerate ? (q == 0 ? -1 : 0) : dvec[q] / dist;
        FN(sol_t) S;
        FN(solve_one)(Ri, Rj, dh, J->V_i + 3 * J->n_i * a, J->n_i, J->p_i[a],
                      J->V_j + 3 * J->n_j * c, J->n_j, J->p_j[c], J->x0 ? J->x0 + 3 * b : 0,
                      scratch, J->n_max, J->prm, k > 0, 0, 0, 0, 0, 0, 0, &S);
        const int64_t status = degenerate ? (int64_t)J->prm[P_ST_DEGENERATE] : S.status;
        const REAL sigma = dist * S.sig;
        J->sigma[b] = sigma;
        J->res[b] = S.res;
        J->iters[b] = S.it;
        J->status[b] = status;
        for (int q = 0; q < 3; ++q) {
            J->x[3 * b + q] = S.x[q];
            J->point[3 * b + q] = cw_i[q] + sigma * S.a_i[q];
            J->wit_i[3 * b + q] = cw_i[q] + S.a_i[q];
            J->wit_j[3 * b + q] = cw_j[q] + S.a_j[q];
        }
        if (k == 0) continue;
        /* the implicit tangents (GrowthDistance.jvp with body j fixed), per direction */
        REAL y[3], xy;
        for (int q = 0; q < 3; ++q) y[q] = S.a_i[q] - S.a_j[q];
        xy = FN(dot)(S.x, y);
        for (int64_t t = 0; t < k; ++t) {
            REAL *ds = J->d_sigma + k * b + t, *dx = J->d_x + 3 * (k * b + t);
            REAL *dp = J->d_point + 3 * (k * b + t);
            if (status != conv) {
                *ds = 0;
                for (int q = 0; q < 3; ++q) dx[q] = dp[q] = 0;
                continue;
            }
            const REAL *dX = J->dX + 7 * (k * o + t);
            REAL R_[9], dR[9], dcw[3], dxl[3], tmp[3], tmp2[3], da[3], r[3], dxw[3];
            FN(quat_matrix)(X + 3, dX + 3, R_, dR);
            FN(mv)(dR, J->c_i + 3 * a, dcw);
            for (int q = 0; q < 3; ++q) dcw[q] += dX[q];
            FN(mtv)(dR, S.x, dxl);        /* dR^T x */
            FN(smv)(S.H_i, dxl, tmp);      /* H_i dR^T x */
            FN(mv)(Ri, tmp, da);
            FN(mv)(dR, S.s_i, tmp);
            for (int q = 0; q < 3; ++q) da[q] += tmp[q];
            const REAL d_dist = FN(dot)(dh, dcw);
            for (int q = 0; q < 3; ++q)
                r[q] = S.sig * da[q] + (degenerate ? 0 : (dcw[q] - d_dist * dh[q]) / dist);
            const REAL dsig = -FN(dot)(S.x, r) / xy;
            for (int q = 0; q < 3; ++q) tmp[q] = r[q] + y[q] * dsig;
            FN(smv)(S.Ainv, tmp, dxw);
            for (int q = 0; q < 3; ++q) dxw[q] = -dxw[q];
            FN(mtv)(Ri, dxw, tmp);
            FN(smv)(S.H_i, tmp, tmp2);
            FN(mv)(Ri, tmp2, tmp); /* R_i H_i R_i^T dx */
            const REAL dsg = d_dist * S.sig + dist * dsig;
            *ds = dsg;
            for (int q = 0; q < 3; ++q) {
                dx[q] = dxw[q];
                dp[q] = dcw[q] + dsg * S.a_i[q] + sigma * (da[q] + tmp[q]);
            }
        }
    }
    free(scratch);
}

/* Bo object poses X (Bo, 7) against the environment pose Xj (7): every object piece (m_i,
 * centred vertices V_i (m_i, n_i, 3), exponents p_i, centres c_i (m_i, 3)) against every
 * environment piece, B = Bo m_i m_j pairs (environment piece fastest). Pairs whose centre
 * distance^2 is at most deg2 are DEGENERATE. x0 (B, 3) world initial normals or NULL. With
 * k > 0, dX (Bo, k, 7) are tangents of X and d_sigma (B, k), d_x, d_point (B, k, 3) their
 * directional derivatives (zero where not converged). Returns 0 or -1 (workspace). */
int64_t FN(tg_gd_posed)(int64_t Bo, int64_t nthreads, const double *prm, const REAL *X,
                        int64_t k, const REAL *dX, int64_t m_i, int64_t n_i, const REAL *V_i,
                        const REAL *p_i, const REAL *c_i, const REAL *Xj, int64_t m_j,
                        int64_t n_j, const REAL *V_j, const REAL *p_j, const REAL *c_j,
                        double deg2, const REAL *x0, REAL *sigma, REAL *x, REAL *point,
                        REAL *wit_i, REAL *wit_j, int64_t *iters, REAL *res, int64_t *status,
                        REAL *d_sigma, REAL *d_x, REAL *d_point) {
    FN(posed_t) job = {n_i > n_j ? n_i : n_j, k, m_i, n_i, m_j, n_j, prm, X, dX, V_i, p_i,
                       c_i, Xj, V_j, p_j, c_j, x0, (REAL)deg2, sigma, x, point, wit_i, wit_j,
                       res, d_sigma, d_x, d_point, iters, status};
    return FN(parallel_for)(FN(run_posed), &job, Bo * m_i * m_j, nthreads);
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
    FN(job_t) job = {n_i > n_j ? n_i : n_j, prm, dhat, R_i, V_i, p_i, R_j, V_j, p_j, x0,
                     n_i, n_j, V_i_stride, V_j_stride, p_i_stride, p_j_stride,
                     x, sig, res, arm_i, arm_j, iters, status,
                     y, Ainv, xl_i, h_i, s_i, H_i, w_i, e_i, lu_i,
                     xl_j, h_j, s_j, H_j, w_j, e_j, lu_j};
    return FN(parallel_for)(FN(run), &job, B, nthreads);
}

#undef FN
#undef CAT
#undef CAT_

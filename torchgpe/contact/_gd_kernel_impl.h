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

/* set_p unless b has that p already (a body whose p is NaN has none yet) */
static inline void FN(keep_p)(FN(body_t) *b, REAL p) {
    if (!(b->p == p)) FN(set_p)(b, p);
}

/* Support point s (3) and ds/dx H (6: 00 01 02 11 12 22) of a centred body at direction
 * x. Optionally the per-vertex terms w = u^(p-1), e = u^(p-2) (w_out, e_out) and
 * lu = log u (lu_out; only the p gradient needs it), 0 where inactive. Returns h, or 0
 * where no vertex is active (x = 0 or a bad body). */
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
        for (int64_t k = 0; k < n; ++k) w_out[k] = e_out[k] = 0;
    if (lu_out)
        for (int64_t k = 0; k < n; ++k) lu_out[k] = 0;
    if (!(amax > 0)) return 0;
    const REAL inv_amax = 1 / amax;
    const REAL r_min = b->r_min;
    /* with r_k = a_k / max_k a_k: S = sum_k r_k^p, h = amax S^(1/p), u_k = r_k S^(-1/p),
     * and e_k = u_k^(p-2) = r_k^(p-2) S^(-(p-2)/p): one power per vertex, no division.
     * rp[k] holds r_k^(p-2) (0 where r_k^p is negligible). */
    REAL S = 0;
    for (int64_t k = 0; k < n; ++k) {
        REAL r = a[k] * inv_amax;
        if (r > r_min) {
            REAL t2 = b->p_int ? FN(ipow)(r, b->p_int - 2) : EXP((p - 2) * LOG(r));
            rp[k] = t2;
            S += t2 * r * r;
        } else {
            rp[k] = 0;
        }
    }
    const REAL logS_p = LOG(S) / p;          /* S >= 1 (the largest vertex gives 1) */
    const REAL h = amax * EXP(logS_p);
    const REAL inv_h = 1 / h;
    const REAL g = amax * inv_h;             /* S^(-1/p) */
    const REAL C = b->p_int ? FN(ipow)(g, b->p_int - 2) : EXP(-(p - 2) * logS_p);
    REAL M[6] = {0, 0, 0, 0, 0, 0};
    for (int64_t k = 0; k < n; ++k) {
        if (rp[k] == 0) continue;
        const REAL *v = V + 3 * k;
        REAL r = a[k] * inv_amax;
        REAL u = r * g;
        REAL e = rp[k] * C;                  /* u^(p-2), normal: r > r_min */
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
        }
        if (lu_out) lu_out[k] = LOG(u);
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
/* ---- the residual in body i's frame */
typedef struct {
    const REAL *d;   /* (3) R_i^T dhat */
    FN(body_t) bi, bj; /* both in the frame of i: bj's vertices are R_i^T R_j V_j */
    REAL *a, *rp;    /* scratch (n_max) */
    REAL s_i[3], s_j[3]; /* the support points at the solve's normal (set by its end) */
} FN(pair_t);

/* raw y = s_i(x) - s_j(-x) and H_i + H_j (frame i); the support points s_i(x) and
 * s_j(-x) go to si, sj */
static void FN(raw_y)(FN(pair_t) *P, const REAL *x, REAL *y, REAL *Hs, REAL *si, REAL *sj) {
    REAL Hi[6], xj[3] = {-x[0], -x[1], -x[2]}, Hj[6];
    FN(support)(&P->bi, x, si, Hi, P->a, P->rp, 0, 0, 0);
    FN(support)(&P->bj, xj, sj, Hj, P->a, P->rp, 0, 0, 0);
    for (int q = 0; q < 3; ++q) y[q] = si[q] - sj[q];
    for (int q = 0; q < 6; ++q) Hs[q] = Hi[q] + Hj[q];
}

typedef struct {
    REAL sig, res;
    int64_t it, status;
} FN(outcome_t);

/* ---- the trust-region dogleg (_gd_dogleg.h), for one pair at a time */
#define DT REAL
#define DM int64_t
#define DSUF _one
#define DATTR
#define DZERO ((REAL)0)
#define DMZERO ((int64_t)0)
#define DSEL(m, a, b) ((m) ? (a) : (b))
#define DSELM(m, a, b) ((m) ? (a) : (b))
#define DNOT(m) (!(m))
#define DSQRT(v) SQRT(v)
#include "_gd_dogleg.h"
#define DOGLEG_ONE(name) CAT(FN(name), _one)

/* Trust-region dogleg on eq. 7 from the unit x (3, updated in place); the support points
 * at the solution go to P. */
static FN(outcome_t) FN(dogleg)(FN(pair_t) *P, REAL *x, int64_t max_it, REAL tol,
                                const double *prm) {
    DOGLEG_ONE(dogleg_t) D;
    DOGLEG_ONE(dogleg_out_t) o = {0, 0, 0, 0};
    DOGLEG_ONE(dogleg_start)(&D, x, P->d, max_it, tol);
    for (;;) {
        REAL yr[3], Hs[6], si[3], sj[3];
        FN(raw_y)(P, D.xe, yr, Hs, si, sj);
        if (DOGLEG_ONE(dogleg_step)(&D, 1, yr, Hs, si, sj, prm, &o)) break;
    }
    for (int q = 0; q < 3; ++q) {
        x[q] = D.x[q];
        P->s_i[q] = D.s_i[q];
        P->s_j[q] = D.s_j[q];
    }
    FN(outcome_t) out = {o.sig, o.res, o.it, (int64_t)o.status};
    return out;
}

/* initial normal: exact for the bodies' second-moment ellipsoids (local frame of i) */
static void FN(ellipsoid_guess)(FN(pair_t) *P, REAL *x) {
    REAL Si[6] = {0, 0, 0, 0, 0, 0}, Sj[6] = {0, 0, 0, 0, 0, 0}, Q[6], Qinv[6];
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
    for (int q = 0; q < 6; ++q) Q[q] = Si[q] + Sj[q];
    DOGLEG_ONE(sym_inv)(Q, Qinv);
    FN(smv)(Qinv, P->d, x);
    REAL n = SQRT(FN(dot)(x, x));
    if (isfinite(n) && n > 0) {
        for (int q = 0; q < 3; ++q) x[q] = -x[q] / n;
    } else {
        for (int q = 0; q < 3; ++q) x[q] = -P->d[q];
    }
}

/* ---- the sharp hulls' growth distance, as a start: the normal of the Minkowski
 * difference M = A - B of the two vertex sets (frame i) where the ray from the origin (both
 * centres) towards c_j leaves it, found by portal refinement (XenoCollide / MPR) on M
 * shifted so that the ray's far point T is the origin. On a smooth body of exponent p
 * the optimal normal lies close to it; the dogleg starts there. */
static inline void FN(cross)(const REAL *a, const REAL *b, REAL *c) {
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}

/* support vertex of M in direction n, minus T */
static void FN(mink_support)(const FN(pair_t) *P, const REAL *n, const REAL *T, REAL *out) {
    const REAL *V = P->bi.V;
    int64_t ka = 0, kb = 0;
    REAL best = -INFINITY;
    for (int64_t k = 0; k < P->bi.n; ++k) {
        REAL a = V[3 * k] * n[0] + V[3 * k + 1] * n[1] + V[3 * k + 2] * n[2];
        if (a > best) { best = a; ka = k; }
    }
    V = P->bj.V;
    best = -INFINITY;
    for (int64_t k = 0; k < P->bj.n; ++k) {
        REAL a = -(V[3 * k] * n[0] + V[3 * k + 1] * n[1] + V[3 * k + 2] * n[2]);
        if (a > best) { best = a; kb = k; }
    }
    for (int q = 0; q < 3; ++q) out[q] = P->bi.V[3 * ka + q] - V[3 * kb + q] - T[q];
}

/* x (unit, local frame of i) from the sharp hulls; returns 0 (x untouched) where the
 * refinement does not find a portal */
static int FN(polytope_guess)(const FN(pair_t) *P, REAL *x, int64_t max_it) {
    REAL r_i = 0, r_j = 0;
    for (int64_t k = 0; k < P->bi.n; ++k) {
        REAL r = FN(dot)(P->bi.V + 3 * k, P->bi.V + 3 * k);
        if (r > r_i) r_i = r;
    }
    for (int64_t k = 0; k < P->bj.n; ++k) {
        REAL r = FN(dot)(P->bj.V + 3 * k, P->bj.V + 3 * k);
        if (r > r_j) r_j = r;
    }
    const REAL L = 2 * (SQRT(r_i) + SQRT(r_j));
    if (!(L > 0) || !isfinite(L)) return 0;
    const REAL tiny = TINY, eps = EPS;
    REAL T[3], v0[3], v1[3], v2[3], v3[3], v4[3], n[3], c[3], e1[3], e2[3];
    for (int q = 0; q < 3; ++q) {
        T[q] = -L * P->d[q]; /* along c_j - c_i */
        v0[q] = -T[q];
    }
    FN(mink_support)(P, T, T, v1);
    FN(cross)(v1, v0, n);
    if (!(FN(dot)(n, n) > eps * eps * L * L * L * L)) return 0; /* the ray meets a vertex */
    FN(mink_support)(P, n, T, v2);
    for (int q = 0; q < 3; ++q) { e1[q] = v1[q] - v0[q]; e2[q] = v2[q] - v0[q]; }
    FN(cross)(e1, e2, n);
    if (FN(dot)(n, v0) > 0) {
        for (int q = 0; q < 3; ++q) {
            REAL t = v1[q]; v1[q] = v2[q]; v2[q] = t;
            n[q] = -n[q];
        }
    }
    int found = 0;
    for (int64_t it = 0; it < max_it; ++it) {
        FN(mink_support)(P, n, T, v3);
        FN(cross)(v1, v3, c);
        if (FN(dot)(c, v0) < 0) {
            for (int q = 0; q < 3; ++q) { v2[q] = v3[q]; e1[q] = v1[q] - v0[q]; e2[q] = v3[q] - v0[q]; }
            FN(cross)(e1, e2, n);
            continue;
        }
        FN(cross)(v3, v2, c);
        if (FN(dot)(c, v0) < 0) {
            for (int q = 0; q < 3; ++q) { v1[q] = v3[q]; e1[q] = v3[q] - v0[q]; e2[q] = v2[q] - v0[q]; }
            FN(cross)(e1, e2, n);
            continue;
        }
        found = 1;
        break;
    }
    if (!found) return 0;
    REAL nn = 0;
    for (int64_t it = 0; it < max_it; ++it) {
        for (int q = 0; q < 3; ++q) { e1[q] = v2[q] - v1[q]; e2[q] = v3[q] - v1[q]; }
        FN(cross)(e1, e2, n);
        nn = SQRT(FN(dot)(n, n));
        if (!(nn > tiny)) return 0;
        FN(mink_support)(P, n, T, v4);
        for (int q = 0; q < 3; ++q) e1[q] = v4[q] - v1[q];
        if (FN(dot)(e1, n) <= 64 * eps * L * nn) break; /* the portal is a face of M */
        FN(cross)(v4, v0, c);
        if (FN(dot)(v1, c) > 0) {
            if (FN(dot)(v2, c) > 0) { for (int q = 0; q < 3; ++q) v1[q] = v4[q]; }
            else { for (int q = 0; q < 3; ++q) v3[q] = v4[q]; }
        } else {
            if (FN(dot)(v3, c) > 0) { for (int q = 0; q < 3; ++q) v2[q] = v4[q]; }
            else { for (int q = 0; q < 3; ++q) v1[q] = v4[q]; }
        }
    }
    for (int q = 0; q < 3; ++q) e1[q] = v1[q] - v0[q];
    if (FN(dot)(n, e1) < 0) nn = -nn; /* outward: away from the centres */
    REAL xn[3] = {n[0] / nn, n[1] / nn, n[2] / nn};
    if (!(FN(dot)(xn, P->d) < 0) || !isfinite(xn[0] + xn[1] + xn[2])) return 0;
    for (int q = 0; q < 3; ++q) x[q] = xn[q];
    return 1;
}

/* The direct solve's budget */
static int64_t FN(direct_budget)(const double *prm) {
    const int64_t max_it = (int64_t)prm[P_MAX_ITERATIONS];
    return max_it < (int64_t)prm[P_DIRECT_BUDGET] ? max_it : (int64_t)prm[P_DIRECT_BUDGET];
}

/* After the direct solve (outcome out, x its normal): the continuation in p where it did
 * not converge. */
static FN(outcome_t) FN(continue_in_p)(FN(pair_t) *P, REAL *x, FN(outcome_t) out,
                                       const double *prm) {
    const int64_t max_it = (int64_t)prm[P_MAX_ITERATIONS];
    const REAL tol = (REAL)prm[P_TOL];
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

/* A pair being solved: its residual, the rotation between the frames, the normal */
typedef struct {
    FN(pair_t) P;
    REAL Rij[9], d[3], x[3];
    REAL p_i, p_j; /* the bodies' own exponents (the continuation clamps P's) */
} FN(pairsolve_t);

/* Set up one pair: rotations Ri, Rj, unit world dhat, centred vertices and exponents,
 * optional world initial normal x0 (else the polytope guess, or the ellipsoid guess where
 * it finds no portal). scratch holds 5 n_max and must outlive the solve. */
static void FN(solve_begin)(FN(pairsolve_t) *PS, const REAL *Ri, const REAL *Rj,
                            const REAL *dh, const REAL *Vi, int64_t n_i, REAL p_i,
                            const REAL *Vj, int64_t n_j, REAL p_j, const REAL *x0,
                            REAL *scratch, int64_t n_max) {
    REAL *Rij = PS->Rij, *d = PS->d, *x = PS->x;
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
            Rij[3 * r + c] = Ri[r] * Rj[c] + Ri[3 + r] * Rj[3 + c] + Ri[6 + r] * Rj[6 + c];
    FN(mtv)(Ri, dh, d);
    /* body j's vertices in the frame of i, once: then no evaluation rotates */
    REAL *Vj_i = scratch + 2 * n_max;
    for (int64_t k = 0; k < n_j; ++k) FN(mv)(Rij, Vj + 3 * k, Vj_i + 3 * k);
    FN(pair_t) *P = &PS->P;
    P->d = d;
    P->bi.V = Vi;
    P->bi.n = n_i;
    P->bj.V = Vj_i;
    P->bj.n = n_j;
    FN(keep_p)(&P->bi, p_i); /* (a lane or loop that solves pair after pair keeps P) */
    FN(keep_p)(&P->bj, p_j);
    PS->p_i = p_i;
    PS->p_j = p_j;
    P->a = scratch;
    P->rp = scratch + n_max;
    if (x0) {
        FN(mtv)(Ri, x0, x);
        REAL n = SQRT(FN(dot)(x, x));
        if (n > 0 && isfinite(n)) {
            for (int q = 0; q < 3; ++q) x[q] /= n;
        } else {
            for (int q = 0; q < 3; ++q) x[q] = -d[q];
        }
    } else if (!FN(polytope_guess)(P, x, POLYTOPE_ITERATIONS)) {
        FN(ellipsoid_guess)(P, x);
    }
}

/* Finish a pair from its direct solve's outcome o (PS->x its normal): the continuation in
 * p where needed, then the solution and, with terms, the terms at it: A_hat^-1 and the
 * per-vertex terms (w, e, lu: NULL for none). Vj: body j's own vertices. */
static void FN(solve_end)(FN(pairsolve_t) *PS, FN(outcome_t) o, const REAL *Ri,
                          const REAL *Rj, const REAL *dh, const REAL *Vj, const double *prm,
                          int terms, REAL *w_i, REAL *e_i, REAL *lu_i, REAL *w_j, REAL *e_j,
                          REAL *lu_j, FN(sol_t) *S) {
    FN(pair_t) *P = &PS->P;
    const REAL *Rij = PS->Rij, *x = PS->x;
    o = FN(continue_in_p)(P, PS->x, o, prm);
    /* restore the bodies' own p (continuation clamps them) */
    FN(keep_p)(&P->bi, PS->p_i);
    FN(keep_p)(&P->bj, PS->p_j);
    FN(mv)(Ri, x, S->x);
#ifdef TG_CERTIFY_IN_DOUBLE
    /* a float solution counts as converged only if eq. 7 holds in double too (float
     * rounding through a needle's or a plate's sharp faces can fake convergence) */
    if (o.status == (int64_t)prm[P_ST_CONVERGED] &&
        !(FN(residual_in_double)(Ri, Rj, dh, P->bi.V, P->bi.n, PS->p_i, Vj, P->bj.n, PS->p_j,
                                 S->x, o.sig) <= prm[P_CERTIFY_TOL]))
        o.status = (int64_t)prm[P_ST_NUMERICAL];
#else
    (void)dh;
#endif
    S->sig = o.sig;
    S->res = o.res;
    S->it = o.it;
    S->status = o.status;
    /* terms at the solution, in each body's own frame */
    for (int q = 0; q < 3; ++q) S->xl_i[q] = x[q];
    FN(mtv)(Rij, x, S->xl_j);
    for (int q = 0; q < 3; ++q) S->xl_j[q] = -S->xl_j[q];
    if (!terms) { /* the arms alone: the support points of the solve's last evaluation */
        FN(mv)(Ri, P->s_i, S->a_i);
        FN(mv)(Ri, P->s_j, S->a_j); /* (frame i) */
        return;
    }
    P->bj.V = Vj; /* the terms in body j's own frame */
    S->h_i = FN(support)(&P->bi, S->xl_i, S->s_i, S->H_i, P->a, P->rp, w_i, e_i, lu_i);
    S->h_j = FN(support)(&P->bj, S->xl_j, S->s_j, S->H_j, P->a, P->rp, w_j, e_j, lu_j);
    FN(mv)(Ri, S->s_i, S->a_i);
    FN(mv)(Rj, S->s_j, S->a_j);
    REAL Hc[6], A[6], Ainv_l[6];
    FN(congruence)(Rij, S->H_j, Hc);
    for (int q = 0; q < 6; ++q) A[q] = o.sig * (S->H_i[q] + Hc[q]);
    DOGLEG_ONE(bordered_inverse)(A, x, Ainv_l);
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

/* [0, B) as nthreads ranges (fixed by B and nthreads alone, so that results do not depend
 * on which thread runs which). With OpenMP the ranges run on the OpenMP threads of the
 * process (PyTorch's, which then do not spin beside the kernel's own), each thread taking
 * ranges t, t + team, ...; without it, on POSIX threads started here (a thread that does
 * not start has its share run on the calling thread). Returns 0, or -1 if a workspace
 * could not be allocated. */
static int64_t FN(parallel_for)(FN(range_fn) fn, const void *ctx, int64_t B, int64_t nthreads) {
    if (B <= 0) return 0; /* an empty batch: nothing to read or write */
    if (nthreads > B / MIN_PAIRS_PER_THREAD) nthreads = B / MIN_PAIRS_PER_THREAD;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    if (nthreads < 1) nthreads = 1;
    FN(task_t) tasks[MAX_THREADS];
    for (int64_t k = 0; k < nthreads; ++k) {
        FN(task_t) t = {fn, ctx, B * k / nthreads, B * (k + 1) / nthreads, 0};
        tasks[k] = t;
    }
#ifdef _OPENMP
    if (nthreads > 1) {
#pragma omp parallel num_threads((int)nthreads)
        {
            const int64_t team = omp_get_num_threads(), t = omp_get_thread_num();
            for (int64_t k = t; k < nthreads; k += team) FN(task_main)(&tasks[k]);
        }
    } else {
        FN(task_main)(&tasks[0]);
    }
#else
    pthread_t th[MAX_THREADS];
    int started[MAX_THREADS];
    for (int64_t k = 0; k < nthreads; ++k)
        started[k] = k > 0 && pthread_create(&th[k], 0, FN(task_main), &tasks[k]) == 0;
    for (int64_t k = 0; k < nthreads; ++k)
        if (!started[k]) FN(task_main)(&tasks[k]);
    for (int64_t k = 0; k < nthreads; ++k)
        if (started[k]) pthread_join(th[k], 0);
#endif
    int failed = 0;
    for (int64_t k = 0; k < nthreads; ++k) failed |= tasks[k].failed;
    return failed ? -1 : 0;
}

/* ---- posed batches: object poses (and their tangents) against one environment pose */
typedef struct {
    int64_t n_max, k, m_i, n_i, m_j, n_j;
    const double *prm;
    const REAL *X, *dX, *V_i, *p_i, *c_i, *Xj, *V_j, *p_j, *c_j, *x0;
    int64_t X_stride, Xj_stride; /* 7 per object, or 0: one pose shared by all */
    REAL deg2;
    REAL *sigma, *x, *point, *wit_i, *wit_j, *res, *d_sigma, *d_x, *d_point;
    int64_t *iters, *status;
    /* NULL: slot c is environment piece c; else piece_j[(o % map_rows) m_j + c] */
    const int64_t *piece_j;
    int64_t map_rows;
    REAL *arms; /* (B, 6) the world arms a_i, a_j at the solution, or NULL */
    REAL Rj[9]; /* the rotation of Xj's first pose (every pair's where Xj_stride is 0) */
} FN(posed_t);

/* R of the quaternion q (w, x, y, z; any nonzero norm) and, with dq, its tangent dR */
static void FN(quat_matrix)(const REAL *q, const REAL *dq, REAL *R, REAL *dR) {
    /* scaled by the largest component first: |q|^2 neither overflows nor underflows */
    REAL amax = 0;
    for (int i = 0; i < 4; ++i) amax = fabs(q[i]) > amax ? fabs(q[i]) : amax;
    const REAL inv_amax = 1 / amax;
    REAL qs[4] = {q[0] * inv_amax, q[1] * inv_amax, q[2] * inv_amax, q[3] * inv_amax};
    REAL nq = SQRT(qs[0] * qs[0] + qs[1] * qs[1] + qs[2] * qs[2] + qs[3] * qs[3]);
    const REAL inv_nq = 1 / nq;
    REAL w = qs[0] * inv_nq, x = qs[1] * inv_nq, y = qs[2] * inv_nq, z = qs[3] * inv_nq;
    R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z); R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z); R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y); R[7] = 2 * (y * z + w * x); R[8] = 1 - 2 * (x * x + y * y);
    if (!dq) return;
    const REAL inv_q = inv_nq * inv_amax; /* 1 / |q|, for the tangent's normalisation */
    REAL ud = (w * dq[0] + x * dq[1] + y * dq[2] + z * dq[3]);
    REAL dw = (dq[0] - w * ud) * inv_q, dx = (dq[1] - x * ud) * inv_q;
    REAL dy = (dq[2] - y * ud) * inv_q, dz = (dq[3] - z * ud) * inv_q;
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

/* A pair's frame: R_i of the pose X, the world growth centres cw_i = t_i + R_i c_i and
 * cw_j = t_j + R_j c_j, the centre distance and the unit direction dh = (cw_i - cw_j) /
 * dist (-e_x, dist = 0 where dist^2 <= deg2). Returns whether the pair is degenerate. */
static int FN(pair_frame)(const REAL *X, const REAL *Xj, const REAL *c_i, const REAL *c_j,
                          const REAL *Rj, REAL deg2, REAL *Ri, REAL *cw_i, REAL *cw_j,
                          REAL *dh, REAL *dist) {
    REAL dvec[3];
    FN(quat_matrix)(X + 3, 0, Ri, 0);
    FN(mv)(Ri, c_i, cw_i);
    FN(mv)(Rj, c_j, cw_j);
    for (int q = 0; q < 3; ++q) {
        cw_i[q] += X[q];
        cw_j[q] += Xj[q];
        dvec[q] = cw_i[q] - cw_j[q];
    }
    const REAL dd = FN(dot)(dvec, dvec);
    const int degenerate = dd <= deg2;
    *dist = degenerate ? 0 : SQRT(dd);
    const REAL inv_dist = degenerate ? 0 : 1 / *dist;
    for (int q = 0; q < 3; ++q) dh[q] = degenerate ? (q == 0 ? -1 : 0) : dvec[q] * inv_dist;
    return degenerate;
}

/* One pair of a batch: its solve and, for a posed batch, its indices and frame */
typedef struct {
    int64_t b, o, a, c;
    REAL Ri[9], Rj[9], cw_i[3], cw_j[3], dh[3], dist;
    int degenerate;
    FN(pairsolve_t) PS;
} FN(batch_pair_t);

/* Set up pair b of a posed batch (a FN(posed_t)) with its scratch (5 n_max). */
static void FN(posed_begin)(const void *ctx, int64_t b, REAL *scratch, FN(batch_pair_t) *Q) {
    const FN(posed_t) *J = (const FN(posed_t) *)ctx;
    const int64_t per = J->m_i * J->m_j;
    const int64_t o = b / per, a = (b / J->m_j) % J->m_i, slot = b % J->m_j;
    const int64_t c = J->piece_j ? J->piece_j[(o % J->map_rows) * J->m_j + slot] : slot;
    const REAL *X = J->X + J->X_stride * o, *Xj = J->Xj + J->Xj_stride * o;
    Q->b = b;
    Q->o = o;
    Q->a = a;
    Q->c = c;
    if (J->Xj_stride) FN(quat_matrix)(Xj + 3, 0, Q->Rj, 0);
    else
        for (int q = 0; q < 9; ++q) Q->Rj[q] = J->Rj[q];
    Q->degenerate = FN(pair_frame)(X, Xj, J->c_i + 3 * a, J->c_j + 3 * c, Q->Rj, J->deg2,
                                   Q->Ri, Q->cw_i, Q->cw_j, Q->dh, &Q->dist);
    FN(solve_begin)(&Q->PS, Q->Ri, Q->Rj, Q->dh, J->V_i + 3 * J->n_i * a, J->n_i, J->p_i[a],
                    J->V_j + 3 * J->n_j * c, J->n_j, J->p_j[c], J->x0 ? J->x0 + 3 * b : 0,
                    scratch, J->n_max);
}

/* Finish pair Q from its direct solve's outcome: the solution, the outputs and, with k
 * tangents, their directional derivatives. */
static void FN(posed_end)(const void *ctx, FN(batch_pair_t) *Q, FN(outcome_t) out) {
    const FN(posed_t) *J = (const FN(posed_t) *)ctx;
    const int64_t k = J->k, b = Q->b, o = Q->o, a = Q->a;
    const int64_t conv = (int64_t)J->prm[P_ST_CONVERGED];
    const REAL *X = J->X + J->X_stride * o;
    const REAL *Ri = Q->Ri, *cw_i = Q->cw_i, *cw_j = Q->cw_j, *dh = Q->dh, dist = Q->dist;
    const int degenerate = Q->degenerate;
    FN(sol_t) S;
    FN(solve_end)(&Q->PS, out, Ri, Q->Rj, dh, J->V_j + 3 * J->n_j * Q->c, J->prm, k > 0, 0, 0,
                  0, 0, 0, 0, &S);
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
    if (J->arms)
        for (int q = 0; q < 3; ++q) {
            J->arms[6 * b + q] = S.a_i[q];
            J->arms[6 * b + 3 + q] = S.a_j[q];
        }
    if (k == 0) return;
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

/* ---- flat batches (tg_gd_solve): pair b's set-up and finish */
static void FN(run_begin)(const void *ctx, int64_t b, REAL *scratch, FN(batch_pair_t) *Q) {
    const FN(job_t) *J = (const FN(job_t) *)ctx;
    Q->b = b;
    FN(solve_begin)(&Q->PS, J->R_i + 9 * b, J->R_j + 9 * b, J->dhat + 3 * b,
                    J->V_i + J->V_i_stride * b, J->n_i, J->p_i[J->p_i_stride * b],
                    J->V_j + J->V_j_stride * b, J->n_j, J->p_j[J->p_j_stride * b],
                    J->x0 ? J->x0 + 3 * b : 0, scratch, J->n_max);
}

static void FN(run_end)(const void *ctx, FN(batch_pair_t) *Q, FN(outcome_t) o) {
    const FN(job_t) *J = (const FN(job_t) *)ctx;
    const int64_t b = Q->b;
    const int terms = J->y != 0;
    FN(sol_t) S;
    FN(solve_end)(&Q->PS, o, J->R_i + 9 * b, J->R_j + 9 * b, J->dhat + 3 * b,
                  J->V_j + J->V_j_stride * b, J->prm, terms,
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
    if (!terms) return;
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

/* A batch for the lanes: pairs [0, B) of a job, each set up by begin (its solve state to
 * Q->PS) and finished by end, with n_i, n_j vertices (n_max the larger) and one exponent
 * per body; prm the solver's parameters */
typedef struct {
    const void *job;
    void (*begin)(const void *job, int64_t b, REAL *scratch, FN(batch_pair_t) *Q);
    void (*end)(const void *job, FN(batch_pair_t) *Q, FN(outcome_t) o);
    const double *prm;
    int64_t n_i, n_j, n_max;
    REAL p_i, p_j;
    int uniform_i, uniform_j; /* one exponent for every pair (else: each lane its own) */
} FN(lane_batch_t);

/* ---- lock-step lanes (_gd_lanes.h): the vector width without and with AVX2 */
#define LW LANES_BASE
#define LSUF _base
#define LTARGET
#include "_gd_lanes.h"
#undef LW
#undef LSUF
#undef LTARGET
#ifdef TG_X86
#define LW LANES_AVX2
#define LSUF _avx2
#define LTARGET __attribute__((target("avx2")))
#include "_gd_lanes.h"
#undef LW
#undef LSUF
#undef LTARGET
#endif

/* Whether a batch may run in lanes: asked for (prm[P_LANES] 1: 16-byte vectors, 2: the
 * widest the CPU has), and an integral exponent (at least 3, r^p by squaring) for every
 * piece of each body (p_i, m_i values; likewise j); B->uniform_i (_j): whether body i's
 * pieces (j's) share one. */
static int FN(lanes_usable)(const double *prm, const REAL *p_i, int64_t m_i, const REAL *p_j,
                            int64_t m_j, FN(lane_batch_t) *B) {
    if (!(prm[P_LANES] > 0)) return 0;
    const REAL *ps[2] = {p_i, p_j};
    const int64_t ms[2] = {m_i, m_j};
    int *uniform[2] = {&B->uniform_i, &B->uniform_j};
    for (int body = 0; body < 2; ++body) {
        *uniform[body] = 1;
        for (int64_t a = 0; a < ms[body]; ++a) {
            const REAL p = ps[body][a];
            if (!(p >= 3 && p <= MAX_INT_POWER && p == (REAL)(int64_t)p)) return 0;
            if (p != ps[body][0]) *uniform[body] = 0;
        }
    }
    return 1;
}

/* Pairs [lo, hi) of a batch in lanes; returns 0, or -1 if a workspace could not be
 * allocated */
static int FN(run_lanes)(const FN(lane_batch_t) *B, int64_t lo, int64_t hi) {
#ifdef TG_X86
    const int wide = B->prm[P_LANES] > 1 && tg_cpu_avx2();
#else
    const int wide = 0;
#endif
    const size_t lw = wide ? LANES_AVX2 : LANES_BASE;
    const size_t n_max = (size_t)(B->n_max > 0 ? B->n_max : 1);
    /* per lane: 5 n_max scratch; vectors: 3 (n_i + n_j) + 2 n_max, 64-byte aligned */
    const size_t nvec = 3 * (size_t)(B->n_i + B->n_j) + 2 * n_max;
    REAL *scratch = (REAL *)malloc(sizeof(REAL) * 5 * n_max * lw);
    char *raw = (char *)malloc(sizeof(REAL) * lw * nvec + 64);
    if (!scratch || !raw) {
        free(scratch);
        free(raw);
        return -1;
    }
    REAL *vec = (REAL *)(((uintptr_t)raw + 63) & ~(uintptr_t)63);
#ifdef TG_X86
    if (wide) CAT(FN(run_lanes), _avx2)(B, lo, hi, scratch, vec);
    else
#endif
        CAT(FN(run_lanes), _base)(B, lo, hi, scratch, vec);
    free(scratch);
    free(raw);
    return 0;
}

/* Pairs [lo, hi) of a batch: in lanes where they may run so, else one at a time; returns
 * 0, or -1 if a workspace could not be allocated */
static int FN(run_batch)(const FN(lane_batch_t) *B, int64_t lo, int64_t hi, int lanes) {
    if (lanes) return FN(run_lanes)(B, lo, hi);
    REAL *scratch = (REAL *)malloc(sizeof(REAL) * 5 * (size_t)(B->n_max > 0 ? B->n_max : 1));
    if (!scratch) return -1;
    FN(batch_pair_t) Q;
    Q.PS.P.bi.p = Q.PS.P.bj.p = NAN;
    for (int64_t b = lo; b < hi; ++b) {
        B->begin(B->job, b, scratch, &Q);
        FN(outcome_t) o = FN(dogleg)(&Q.PS.P, Q.PS.x, FN(direct_budget)(B->prm),
                                     (REAL)B->prm[P_TOL], B->prm);
        B->end(B->job, &Q, o);
    }
    free(scratch);
    return 0;
}

static void FN(run_posed)(const void *ctx, int64_t lo, int64_t hi, int *failed) {
    const FN(posed_t) *J = (const FN(posed_t) *)ctx;
    FN(lane_batch_t) B = {J, FN(posed_begin), FN(posed_end), J->prm,
                          J->n_i, J->n_j, J->n_max, J->p_i[0], J->p_j[0], 1, 1};
    if (FN(run_batch)(&B, lo, hi,
                      FN(lanes_usable)(J->prm, J->p_i, J->m_i, J->p_j, J->m_j, &B)))
        *failed = 1;
}

/* flat batches: lanes where the range's pairs have integral exponents */
static void FN(run)(const void *ctx, int64_t lo, int64_t hi, int *failed) {
    const FN(job_t) *J = (const FN(job_t) *)ctx;
    const REAL *p_i = J->p_i + J->p_i_stride * lo, *p_j = J->p_j + J->p_j_stride * lo;
    const int64_t m_i = J->p_i_stride ? hi - lo : 1, m_j = J->p_j_stride ? hi - lo : 1;
    FN(lane_batch_t) B = {J, FN(run_begin), FN(run_end), J->prm, J->n_i, J->n_j, J->n_max,
                          p_i[0], p_j[0], 1, 1};
    if (FN(run_batch)(&B, lo, hi, FN(lanes_usable)(J->prm, p_i, m_i, p_j, m_j, &B)))
        *failed = 1;
}

/* tg_gd_posed over m_j slots per object pose, slot c of pose o being the environment piece
 * piece_j[(o % map_rows) m_j + c] (V_j, p_j, c_j hold every piece): the pairs the broad
 * phase kept at each step. piece_j NULL: slot c is piece c. */
int64_t FN(tg_gd_posed_mapped)(int64_t nthreads, const double *prm, const tg_gd_poses_t *poses,
                               const tg_gd_body_t *body_i, const tg_gd_body_t *body_j,
                               double deg2, const REAL *x0, const tg_gd_tangents_t *tangents,
                               const tg_gd_solution_t *out, const int64_t *piece_j,
                               int64_t map_rows) {
    const int64_t n_i = body_i->n, n_j = body_j->n, m_i = body_i->m, m_j = body_j->m;
    const REAL *Xj = (const REAL *)poses->Xj;
    FN(posed_t) job = {n_i > n_j ? n_i : n_j, tangents ? tangents->k : 0, m_i, n_i, m_j, n_j,
                       prm, (const REAL *)poses->X,
                       tangents ? (const REAL *)tangents->dX : 0, (const REAL *)body_i->V,
                       (const REAL *)body_i->p, (const REAL *)body_i->c, Xj,
                       (const REAL *)body_j->V, (const REAL *)body_j->p,
                       (const REAL *)body_j->c, x0, poses->X_stride, poses->Xj_stride,
                       (REAL)deg2, (REAL *)out->sigma, (REAL *)out->x, (REAL *)out->point,
                       (REAL *)out->wit_i, (REAL *)out->wit_j, (REAL *)out->res,
                       tangents ? (REAL *)tangents->d_sigma : 0,
                       tangents ? (REAL *)tangents->d_x : 0,
                       tangents ? (REAL *)tangents->d_point : 0, out->iters, out->status,
                       piece_j, map_rows > 0 ? map_rows : 1, (REAL *)out->arms};
    if (poses->count > 0) FN(quat_matrix)(Xj + 3, 0, job.Rj, 0); /* (Xj: one pose) */
    return FN(parallel_for)(FN(run_posed), &job, poses->count * m_i * m_j, nthreads);
}

/* The poses' objects (X (count, 7), X_stride 7) against one environment pose (Xj (7),
 * Xj_stride 0): every piece of body i (centred vertices, origin NULL) against every piece
 * of body j, B = count m_i m_j pairs (environment piece fastest), into out (its arms
 * NULL or not, as tg_gd_pairs). Pairs whose centre distance^2 is at most deg2 are
 * DEGENERATE. x0 (B, 3) world initial normals or NULL. tangents (NULL or k = 0: none):
 * directional derivatives along dX, zero where not converged. tg_gd_posed_mapped: piece j
 * of slot c is piece_j[(o % map_rows) m_j + c] (body_j holds every piece): the pairs the
 * broad phase kept at each step. Returns 0 or -1 (workspace). */
int64_t FN(tg_gd_posed)(int64_t nthreads, const double *prm, const tg_gd_poses_t *poses,
                        const tg_gd_body_t *body_i, const tg_gd_body_t *body_j, double deg2,
                        const REAL *x0, const tg_gd_tangents_t *tangents,
                        const tg_gd_solution_t *out) {
    return FN(tg_gd_posed_mapped)(nthreads, prm, poses, body_i, body_j, deg2, x0, tangents,
                                  out, 0, 1);
}


/* Solve B pairs on up to nthreads threads. Returns 0, or -1 if a workspace could not be
 * allocated (or a thread not started; its share then runs on the calling thread). */
int64_t FN(tg_gd_solve)(int64_t B, int64_t nthreads, const double *prm, const REAL *dhat,
                        const tg_gd_flat_body_t *body_i, const tg_gd_flat_body_t *body_j,
                        const REAL *x0, const tg_gd_flat_solution_t *out,
                        const tg_gd_terms_t *terms) {
    static const tg_gd_terms_t none = {0};
    const tg_gd_terms_t *t = terms ? terms : &none;
    const int64_t n_i = body_i->n, n_j = body_j->n;
#define R_(p) ((REAL *)(p))
    FN(job_t) job = {n_i > n_j ? n_i : n_j, prm, dhat, (const REAL *)body_i->R,
                     (const REAL *)body_i->V, (const REAL *)body_i->p,
                     (const REAL *)body_j->R, (const REAL *)body_j->V,
                     (const REAL *)body_j->p, x0, n_i, n_j, body_i->V_stride,
                     body_j->V_stride, body_i->p_stride, body_j->p_stride, R_(out->x),
                     R_(out->sig), R_(out->res), R_(out->arm_i), R_(out->arm_j), out->iters,
                     out->status, R_(t->y), R_(t->Ainv), R_(t->xl_i), R_(t->h_i), R_(t->s_i),
                     R_(t->H_i), R_(t->w_i), R_(t->e_i), R_(t->lu_i), R_(t->xl_j), R_(t->h_j),
                     R_(t->s_j), R_(t->H_j), R_(t->w_j), R_(t->e_j), R_(t->lu_j)};
#undef R_
    return FN(parallel_for)(FN(run), &job, B, nthreads);
}

/* ---- differentiable pairs (growth_distance's autograd path on the CPU): checks, forward
 * from poses and raw vertices, and the reverse-mode product of the whole map */

/* The checks of growth_distance's contract, once per call. Returns 0 or a positive code
 * (CHECK_*, for which body or pose) that Python turns into its ValueError. */
static int64_t FN(check_poses)(const REAL *X, int64_t count) {
    for (int64_t o = 0; o < count; ++o) {
        const REAL *x = X + 7 * o;
        REAL amax = 0;
        for (int q = 0; q < 7; ++q)
            if (!isfinite(x[q])) return CHECK_POSE_NONFINITE;
        for (int q = 3; q < 7; ++q) amax = fabs(x[q]) > amax ? fabs(x[q]) : amax;
        if (!(amax > 0)) return CHECK_POSE_ZERO_QUAT;
    }
    return CHECK_OK;
}

/* centred vertices Vc = V - o (o NULL: V as is) of m pieces, checked: p > 2 and finite,
 * finite vertices, and along each of the 26 directions of a cube's faces, edges and
 * corners some vertex lies beyond the centre (growth_distance._check_vertices) */
static int64_t FN(centred_body)(int64_t m, int64_t n, const REAL *V, const REAL *o,
                                const REAL *p, REAL *Vc, REAL *scale) {
    for (int64_t a = 0; a < m; ++a)
        if (!(isfinite(p[a]) && p[a] > 2)) return CHECK_P;
    for (int64_t t = 0; t < m * n * 3; ++t)
        if (!isfinite(V[t])) return CHECK_VERTICES_NONFINITE;
    REAL big = 0;
    for (int64_t a = 0; a < m; ++a) {
        for (int64_t v = 0; v < n; ++v)
            for (int q = 0; q < 3; ++q) {
                REAL c = V[3 * (a * n + v) + q] - (o ? o[3 * a + q] : 0);
                Vc[3 * (a * n + v) + q] = c;
                big = fabs(c) > big ? fabs(c) : big;
            }
        for (int d = 0; d < 27; ++d) {
            const REAL dir[3] = {(REAL)(d / 9 - 1), (REAL)((d / 3) % 3 - 1), (REAL)(d % 3 - 1)};
            if (d == 13) continue; /* (0, 0, 0) */
            REAL reach = -INFINITY;
            for (int64_t v = 0; v < n; ++v) {
                REAL r = FN(dot)(Vc + 3 * (a * n + v), dir);
                reach = r > reach ? r : reach;
            }
            if (!(reach > 0)) return CHECK_CENTRE_OUTSIDE;
        }
    }
    *scale = big;
    return CHECK_OK;
}

/* A pairs call's inputs (tg_gd_poses_t and two tg_gd_body_t) as this type's arrays */
typedef struct {
    int64_t Bo, X_stride, Xj_stride, m_i, n_i, m_j, n_j;
    const REAL *X, *Xj, *V_i, *o_i, *p_i, *c_i, *V_j, *o_j, *p_j, *c_j;
} FN(pairs_in_t);

static FN(pairs_in_t) FN(pairs_in)(const tg_gd_poses_t *poses, const tg_gd_body_t *body_i,
                                   const tg_gd_body_t *body_j) {
    const FN(pairs_in_t) in = {
        poses->count, poses->X_stride, poses->Xj_stride, body_i->m, body_i->n, body_j->m,
        body_j->n, (const REAL *)poses->X, (const REAL *)poses->Xj, (const REAL *)body_i->V,
        (const REAL *)body_i->origin, (const REAL *)body_i->p, (const REAL *)body_i->c,
        (const REAL *)body_j->V, (const REAL *)body_j->origin, (const REAL *)body_j->p,
        (const REAL *)body_j->c};
    return in;
}

/* Checks, centred copies and deg2 for a pairs call. Returns 0, -1 (memory) or a code
 * 10 * which + CHECK_* (which: 1 pose_i, 2 pose_j, 3 geom_i, 4 geom_j). */
static int64_t FN(pairs_setup)(const FN(pairs_in_t) *in, double deg_rel, REAL **Vc,
                               REAL *deg2) {
    const int64_t Bo = in->Bo, m_i = in->m_i, n_i = in->n_i, m_j = in->m_j, n_j = in->n_j;
    int64_t rc;
    if ((rc = FN(check_poses)(in->X, in->X_stride ? Bo : 1))) return 10 + rc;
    if ((rc = FN(check_poses)(in->Xj, in->Xj_stride ? Bo : 1))) return 20 + rc;
    *Vc = (REAL *)malloc(sizeof(REAL) * 3 * (size_t)(m_i * n_i + m_j * n_j));
    if (!*Vc) return -1;
    REAL s_i = 0, s_j = 0;
    if ((rc = FN(centred_body)(m_i, n_i, in->V_i, in->o_i, in->p_i, *Vc, &s_i))) rc += 30;
    else if ((rc = FN(centred_body)(m_j, n_j, in->V_j, in->o_j, in->p_j, *Vc + 3 * m_i * n_i,
                                    &s_j)))
        rc += 40;
    if (rc) {
        free(*Vc);
        *Vc = 0;
        return rc;
    }
    REAL scale = s_i > s_j ? s_i : s_j, d = (REAL)deg_rel * scale;
    *deg2 = d * d;
    return 0;
}

/* growth_distance of the poses' pairs (tg_gd_poses_t) between the pieces of body i and
 * those of body j (tg_gd_body_t), into out (tg_gd_solution_t; B = count m_i m_j pairs,
 * piece j fastest, as tg_gd_posed); where out->arms is not NULL, the world arms a_i, a_j
 * (B, 6) at each solution, for tg_gd_pairs_vjp. x0 (B, 3) initial normals or NULL. The
 * inputs are checked first (see pairs_setup for the return codes). */
int64_t FN(tg_gd_pairs)(int64_t nthreads, const double *prm, const tg_gd_poses_t *poses,
                        const tg_gd_body_t *body_i, const tg_gd_body_t *body_j,
                        double deg_rel, const REAL *x0, const tg_gd_solution_t *out) {
    const FN(pairs_in_t) in = FN(pairs_in)(poses, body_i, body_j);
    const int64_t m_i = in.m_i, n_i = in.n_i, m_j = in.m_j, n_j = in.n_j;
    REAL *Vc, deg2;
    int64_t rc = FN(pairs_setup)(&in, deg_rel, &Vc, &deg2);
    if (rc) return rc;
    FN(posed_t) job = {n_i > n_j ? n_i : n_j, 0, m_i, n_i, m_j, n_j, prm, in.X, 0, Vc, in.p_i,
                       in.c_i, in.Xj, Vc + 3 * m_i * n_i, in.p_j, in.c_j, x0, in.X_stride,
                       in.Xj_stride, deg2, (REAL *)out->sigma, (REAL *)out->x,
                       (REAL *)out->point, (REAL *)out->wit_i, (REAL *)out->wit_j,
                       (REAL *)out->res, 0, 0, 0, out->iters, out->status, 0, 1,
                       (REAL *)out->arms};
    if (in.Bo > 0) FN(quat_matrix)(in.Xj + 3, 0, job.Rj, 0); /* (no pose in an empty batch) */
    rc = FN(parallel_for)(FN(run_posed), &job, in.Bo * m_i * m_j, nthreads);
    free(Vc);
    return rc;
}

/* the cotangent of the unit quaternion map: g_q = dR/dq^T G for R(q / |q|), G (9) */
static void FN(quat_vjp)(const REAL *q, const REAL *G, REAL *gq) {
    REAL amax = 0;
    for (int i = 0; i < 4; ++i) amax = fabs(q[i]) > amax ? fabs(q[i]) : amax;
    const REAL inv_amax = 1 / amax;
    REAL qs[4] = {q[0] * inv_amax, q[1] * inv_amax, q[2] * inv_amax, q[3] * inv_amax};
    REAL nq = SQRT(qs[0] * qs[0] + qs[1] * qs[1] + qs[2] * qs[2] + qs[3] * qs[3]);
    const REAL inv_nq = 1 / nq, inv_q = inv_nq * inv_amax;
    REAL w = qs[0] * inv_nq, x = qs[1] * inv_nq, y = qs[2] * inv_nq, z = qs[3] * inv_nq;
    REAL gw = 2 * (-z * G[1] + y * G[2] + z * G[3] - x * G[5] - y * G[6] + x * G[7]);
    REAL gx = 2 * (y * G[1] + z * G[2] + y * G[3] - 2 * x * G[4] - w * G[5] + z * G[6] +
                   w * G[7] - 2 * x * G[8]);
    REAL gy = 2 * (-2 * y * G[0] + x * G[1] + w * G[2] + x * G[3] + z * G[5] - w * G[6] +
                   z * G[7] - 2 * y * G[8]);
    REAL gz = 2 * (-2 * z * G[0] - w * G[1] + x * G[2] + w * G[3] - 2 * z * G[4] + y * G[5] +
                   x * G[6] + y * G[7]);
    REAL ud = w * gw + x * gx + y * gy + z * gz; /* through u = q / |q| */
    gq[0] = (gw - w * ud) * inv_q;
    gq[1] = (gx - x * ud) * inv_q;
    gq[2] = (gy - y * ud) * inv_q;
    gq[3] = (gz - z * ud) * inv_q;
}

/* the vjp of a centred body's support point s(xl; V, p) with local cotangent g
 * (geometry._support.support_vjp_params), accumulated into gV (n, 3) and gp (1), either
 * NULL where not wanted (lu is read only for gp) */
static void FN(support_vjp)(const FN(body_t) *b, const REAL *xl, REAL h, const REAL *s,
                            const REAL *w, const REAL *e, const REAL *lu, const REAL *g,
                            REAL *gV, REAL *gp) {
    const REAL pm1 = b->p - 1, sg = FN(dot)(s, g), c = pm1 / h;
    REAL m[3] = {0, 0, 0}, L = 0;
    for (int64_t k = 0; k < b->n; ++k) {
        if (w[k] == 0) continue;
        const REAL *v = b->V + 3 * k;
        if (gV) {
            const REAL coef = c * (e[k] * FN(dot)(v, g) - sg * w[k]);
            for (int q = 0; q < 3; ++q) gV[3 * k + q] += coef * xl[q] + w[k] * g[q];
        }
        if (gp) {
            const REAL wl = w[k] * lu[k];
            for (int q = 0; q < 3; ++q) m[q] += wl * v[q];
            L += wl * (w[k] / e[k]); /* u = w / e */
        }
    }
    if (gp) *gp += FN(dot)(g, m) - pm1 / b->p * L * sg;
}

typedef struct {
    int64_t n_max, Bo, m_i, n_i, m_j, n_j, X_stride, Xj_stride;
    const double *prm;
    const REAL *X, *Xj, *V_i, *p_i, *c_i, *V_j, *p_j, *c_j;
    REAL deg2;
    const REAL *sigma, *x, *arms, *g_sigma, *g_x, *g_point, *g_wi, *g_wj;
    const int64_t *status;
    REAL *gX, *gXj, *gV_i, *gp_i, *gV_j, *gp_j;
    int64_t nthreads;   /* the ranges: [Bo t / nthreads, Bo (t + 1) / nthreads) */
    REAL **partial;     /* (nthreads) each range's private sums of the shared gradients */
} FN(pairs_vjp_t);

/* one range of objects [lo, hi): shared gradients (vertices, exponents, a shared pose)
 * go to the range's private buffer, summed in range order afterwards (so that the result
 * does not depend on which thread finishes first) */
static void FN(run_pairs_vjp)(const void *ctx, int64_t lo, int64_t hi, int *failed) {
    const FN(pairs_vjp_t) *J = (const FN(pairs_vjp_t) *)ctx;
    const int64_t m_i = J->m_i, n_i = J->n_i, m_j = J->m_j, n_j = J->n_j;
    const int64_t nV_i = 3 * m_i * n_i, nV_j = 3 * m_j * n_j;
    const int64_t n_acc = nV_i + m_i + nV_j + m_j + 14;
    REAL *acc = (REAL *)calloc((size_t)n_acc, sizeof(REAL));
    REAL *scratch = (REAL *)malloc(sizeof(REAL) * (size_t)(2 * J->n_max + 3 * n_i + 3 * n_j + 1));
    int64_t slot = 0;
    while (slot + 1 < J->nthreads && J->Bo * (slot + 1) / J->nthreads <= lo)
        ++slot;
    if (!acc || !scratch) {
        free(acc);
        free(scratch);
        *failed = 1;
        return;
    }
    J->partial[slot] = acc;
    REAL *aV_i = acc, *ap_i = aV_i + nV_i, *aV_j = ap_i + m_i, *ap_j = aV_j + nV_j;
    REAL *aX = ap_j + m_j, *aXj = aX + 7;
    REAL *w_i = scratch + 2 * J->n_max, *e_i = w_i + n_i, *lu_i = e_i + n_i;
    REAL *w_j = lu_i + n_i, *e_j = w_j + n_j, *lu_j = e_j + n_j;
    const int64_t conv = (int64_t)J->prm[P_ST_CONVERGED], per = m_i * m_j;
    static const REAL zero3[3] = {0, 0, 0};
    FN(body_t) bi, bj;
    bi.p = bj.p = NAN;
    /* With the cotangent of sigma alone the support's Hessian drops out: the adjoint of
     * the normal is then a multiple of x, and H x = 0 (s is 0-homogeneous); so with the
     * forward's arms no support is evaluated unless a body's own gradient needs its
     * per-vertex terms. */
    const int need_H = J->g_x || J->g_point || J->g_wi || J->g_wj || !J->arms;
    const int geo_i = J->gV_i || J->gp_i, geo_j = J->gV_j || J->gp_j;
    for (int64_t o = lo; o < hi; ++o) {
        const REAL *X = J->X + J->X_stride * o, *Xj = J->Xj + J->Xj_stride * o;
        REAL *gX = J->X_stride ? J->gX + 7 * o : aX, *gXj = J->Xj_stride ? J->gXj + 7 * o : aXj;
        if (J->X_stride) /* each object's rows are zeroed by the thread that owns them */
            for (int q = 0; q < 7; ++q) gX[q] = 0;
        if (J->Xj_stride)
            for (int q = 0; q < 7; ++q) gXj[q] = 0;
        REAL GRi[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}, GRj[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
        REAL Rj[9];
        FN(quat_matrix)(Xj + 3, 0, Rj, 0);
        int any = 0;
        for (int64_t pc = 0; pc < per; ++pc) {
            const int64_t b = o * per + pc, a = pc / m_j, c = pc % m_j;
            if (J->status[b] != conv) continue; /* no derivative at all (the contract) */
            any = 1;
            REAL Ri[9], cw_i[3], cw_j[3], dh[3], dist;
            FN(pair_frame)(X, Xj, J->c_i + 3 * a, J->c_j + 3 * c, Rj, J->deg2, Ri, cw_i, cw_j,
                           dh, &dist);
            bi.V = J->V_i + 3 * n_i * a;
            bi.n = n_i;
            bj.V = J->V_j + 3 * n_j * c;
            bj.n = n_j;
            FN(keep_p)(&bi, J->p_i[a]);
            FN(keep_p)(&bj, J->p_j[c]);
            const REAL *x = J->x + 3 * b;
            const REAL sigma = J->sigma[b], sig = sigma / dist;
            REAL xl_i[3], xl_j[3], s_i[3], s_j[3], Hi[6], Hj[6], a_i[3], a_j[3], y[3];
            FN(mtv)(Ri, x, xl_i);
            FN(mtv)(Rj, x, xl_j);
            for (int q = 0; q < 3; ++q) xl_j[q] = -xl_j[q];
            /* per-vertex terms only for the bodies' own gradients (lu only for p's) */
            REAL h_i = 0, h_j = 0;
            if (need_H || geo_i) {
                h_i = FN(support)(&bi, xl_i, s_i, need_H ? Hi : 0, scratch, scratch + J->n_max,
                                  geo_i ? w_i : 0, e_i, J->gp_i ? lu_i : 0);
                FN(mv)(Ri, s_i, a_i);
            } else {
                for (int q = 0; q < 3; ++q) a_i[q] = J->arms[6 * b + q];
                FN(mtv)(Ri, a_i, s_i);
            }
            if (need_H || geo_j) {
                h_j = FN(support)(&bj, xl_j, s_j, need_H ? Hj : 0, scratch, scratch + J->n_max,
                                  geo_j ? w_j : 0, e_j, J->gp_j ? lu_j : 0);
                FN(mv)(Rj, s_j, a_j);
            } else {
                for (int q = 0; q < 3; ++q) a_j[q] = J->arms[6 * b + 3 + q];
                FN(mtv)(Rj, a_j, s_j);
            }
            for (int q = 0; q < 3; ++q) y[q] = a_i[q] - a_j[q];
            /* A_hat^-1 in the world (solve_one's terms) */
            REAL Ainv[6];
            if (need_H) {
                REAL Rij[9], Hc[6], A[6], Ainv_l[6];
                for (int r = 0; r < 3; ++r)
                    for (int cc = 0; cc < 3; ++cc)
                        Rij[3 * r + cc] =
                            Ri[r] * Rj[cc] + Ri[3 + r] * Rj[3 + cc] + Ri[6 + r] * Rj[6 + cc];
                FN(congruence)(Rij, Hj, Hc);
                for (int q = 0; q < 6; ++q) A[q] = sig * (Hi[q] + Hc[q]);
                DOGLEG_ONE(bordered_inverse)(A, xl_i, Ainv_l);
                FN(congruence)(Ri, Ainv_l, Ainv);
            }
            /* output cotangents -> those of (x, sig, a_i, a_j) and of the centres */
            const REAL *gs = J->g_sigma ? J->g_sigma + b : 0;
            const REAL *gx = J->g_x ? J->g_x + 3 * b : zero3;
            const REAL *gpt = J->g_point ? J->g_point + 3 * b : zero3;
            const REAL *gwi = J->g_wi ? J->g_wi + 3 * b : zero3;
            const REAL *gwj = J->g_wj ? J->g_wj + 3 * b : zero3;
            const REAL g_sigma = (gs ? *gs : 0) + FN(dot)(gpt, a_i);
            REAL g_ai[3], g_cwi[3], g_cwj[3];
            for (int q = 0; q < 3; ++q) {
                g_ai[q] = sigma * gpt[q] + gwi[q];
                g_cwi[q] = gpt[q] + gwi[q];
                g_cwj[q] = gwj[q];
            }
            const REAL g_dist = g_sigma * sig, g_sig = g_sigma * dist;
            /* GrowthDistance.backward */
            REAL la[3], t1[3], t2[3], gxt[3], bb[3] = {0, 0, 0}, cot[3], cy_i[3], cy_j[3];
            REAL g_i[3], g_j[3];
            if (need_H) {
                FN(mtv)(Ri, g_ai, la);
                FN(smv)(Hi, la, t1);
                FN(mv)(Ri, t1, t2);
                for (int q = 0; q < 3; ++q) gxt[q] = gx[q] + t2[q];
                FN(mtv)(Rj, gwj, la);
                FN(smv)(Hj, la, t1);
                FN(mv)(Rj, t1, t2);
                for (int q = 0; q < 3; ++q) gxt[q] -= t2[q];
                FN(smv)(Ainv, gxt, bb);
            }
            const REAL cc = (g_sig - FN(dot)(y, bb)) / FN(dot)(x, y);
            for (int q = 0; q < 3; ++q) {
                cot[q] = -(bb[q] + cc * x[q]);
                cy_i[q] = sig * cot[q] + g_ai[q];
                cy_j[q] = -sig * cot[q] + gwj[q];
            }
            FN(mtv)(Ri, cy_i, g_i);
            FN(mtv)(Rj, cy_j, g_j);
            REAL Hg_i[3] = {0, 0, 0}, Hg_j[3] = {0, 0, 0};
            if (need_H) {
                FN(smv)(Hi, g_i, Hg_i);
                FN(smv)(Hj, g_j, Hg_j);
            }
            if (geo_i)
                FN(support_vjp)(&bi, xl_i, h_i, s_i, w_i, e_i, lu_i, g_i,
                                J->gV_i ? aV_i + 3 * n_i * a : 0, J->gp_i ? ap_i + a : 0);
            if (geo_j)
                FN(support_vjp)(&bj, xl_j, h_j, s_j, w_j, e_j, lu_j, g_j,
                                J->gV_j ? aV_j + 3 * n_j * c : 0, J->gp_j ? ap_j + c : 0);
            /* dh = dvec / dist, dvec = cw_i - cw_j */
            const REAL cd = FN(dot)(cot, dh);
            for (int q = 0; q < 3; ++q) {
                const REAL gdv = (cot[q] - cd * dh[q]) / dist + g_dist * dh[q];
                g_cwi[q] += gdv;
                g_cwj[q] -= gdv;
            }
            /* the centres cw = t + R c and the arms' rotations */
            const REAL *ci = J->c_i + 3 * a, *cj = J->c_j + 3 * c;
            for (int r = 0; r < 3; ++r) {
                gX[r] += g_cwi[r];
                gXj[r] += g_cwj[r];
                for (int q = 0; q < 3; ++q) {
                    GRi[3 * r + q] += cy_i[r] * s_i[q] + x[r] * Hg_i[q] + g_cwi[r] * ci[q];
                    GRj[3 * r + q] += cy_j[r] * s_j[q] - x[r] * Hg_j[q] + g_cwj[r] * cj[q];
                }
            }
        }
        if (!any) continue;
        REAL gq[4];
        FN(quat_vjp)(X + 3, GRi, gq);
        for (int q = 0; q < 4; ++q) gX[3 + q] += gq[q];
        FN(quat_vjp)(Xj + 3, GRj, gq);
        for (int q = 0; q < 4; ++q) gXj[3 + q] += gq[q];
    }
    free(scratch); /* acc stays, for the entry's ordered sum */
}

/* The reverse-mode product of tg_gd_pairs: from the cotangents (tg_gd_cotangents_t) at a
 * solution of the same inputs (its sigma, x and status; its arms, or NULL when the
 * supports are evaluated again), the gradients (tg_gd_gradients_t) to the poses, the raw
 * vertices and the exponents; any may be NULL (not wanted), the others are overwritten.
 * Elements that did not converge contribute nothing. Returns 0, -1 (memory), or a check
 * code as tg_gd_pairs. */
int64_t FN(tg_gd_pairs_vjp)(int64_t nthreads, const double *prm, const tg_gd_poses_t *poses,
                            const tg_gd_body_t *body_i, const tg_gd_body_t *body_j,
                            double deg_rel, const tg_gd_solution_t *solution,
                            const tg_gd_cotangents_t *cotangents,
                            const tg_gd_gradients_t *gradients) {
    const FN(pairs_in_t) in = FN(pairs_in)(poses, body_i, body_j);
    const int64_t Bo = in.Bo, m_i = in.m_i, n_i = in.n_i, m_j = in.m_j, n_j = in.n_j;
    const REAL *sigma = (const REAL *)solution->sigma, *x = (const REAL *)solution->x;
    const REAL *arms = (const REAL *)solution->arms;
    const int64_t *status = solution->status;
    const REAL *g_sigma = (const REAL *)cotangents->sigma, *g_x = (const REAL *)cotangents->x;
    const REAL *g_point = (const REAL *)cotangents->point;
    const REAL *g_wi = (const REAL *)cotangents->wit_i, *g_wj = (const REAL *)cotangents->wit_j;
    REAL *gX = (REAL *)gradients->X, *gXj = (REAL *)gradients->Xj;
    REAL *gV_i = (REAL *)gradients->V_i, *gp_i = (REAL *)gradients->p_i;
    REAL *gV_j = (REAL *)gradients->V_j, *gp_j = (REAL *)gradients->p_j;
    REAL *Vc, deg2;
    int64_t rc = FN(pairs_setup)(&in, deg_rel, &Vc, &deg2);
    if (rc) return rc;
    if (gX && !in.X_stride) memset(gX, 0, sizeof(REAL) * 7); /* per-object rows: threads */
    if (gXj && !in.Xj_stride) memset(gXj, 0, sizeof(REAL) * 7);
    if (gV_i) memset(gV_i, 0, sizeof(REAL) * 3 * (size_t)(m_i * n_i));
    if (gp_i) memset(gp_i, 0, sizeof(REAL) * (size_t)m_i);
    if (gV_j) memset(gV_j, 0, sizeof(REAL) * 3 * (size_t)(m_j * n_j));
    if (gp_j) memset(gp_j, 0, sizeof(REAL) * (size_t)m_j);
    /* per-object pose gradients that are not wanted go to a scrap row per object: keep
     * them real buffers so that the range function needs no tests */
    REAL *tmpX = 0, *tmpXj = 0;
    const size_t rows = (size_t)(Bo > 0 ? Bo : 1);
    if (!gX && in.X_stride) tmpX = (REAL *)malloc(sizeof(REAL) * 7 * rows);
    if (!gXj && in.Xj_stride) tmpXj = (REAL *)malloc(sizeof(REAL) * 7 * rows);
    if ((!gX && in.X_stride && !tmpX) || (!gXj && in.Xj_stride && !tmpXj)) {
        free(Vc); free(tmpX); free(tmpXj);
        return -1;
    }
    /* the thread count parallel_for will use (it clamps the same way) */
    if (nthreads > Bo / MIN_PAIRS_PER_THREAD) nthreads = Bo / MIN_PAIRS_PER_THREAD;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    if (nthreads < 1) nthreads = 1;
    REAL *partial[MAX_THREADS];
    for (int64_t t = 0; t < MAX_THREADS; ++t) partial[t] = 0;
    FN(pairs_vjp_t) job = {n_i > n_j ? n_i : n_j, Bo, m_i, n_i, m_j, n_j, in.X_stride,
                           in.Xj_stride, prm, in.X, in.Xj, Vc, in.p_i, in.c_i,
                           Vc + 3 * m_i * n_i, in.p_j, in.c_j, deg2, sigma, x, arms,
                           g_sigma, g_x, g_point, g_wi, g_wj, status,
                           gX ? gX : tmpX, gXj ? gXj : tmpXj, gV_i, gp_i, gV_j, gp_j, nthreads,
                           partial};
    rc = FN(parallel_for)(FN(run_pairs_vjp), &job, Bo, nthreads);
    const int64_t nV_i = 3 * m_i * n_i, nV_j = 3 * m_j * n_j;
    for (int64_t t = 0; t < nthreads; ++t) { /* in range order: deterministic */
        REAL *acc = partial[t];
        if (!acc) continue;
        REAL *aV_i = acc, *ap_i = aV_i + nV_i, *aV_j = ap_i + m_i, *ap_j = aV_j + nV_j;
        REAL *aX = ap_j + m_j, *aXj = aX + 7;
        if (gV_i)
            for (int64_t q = 0; q < nV_i; ++q) gV_i[q] += aV_i[q];
        if (gp_i)
            for (int64_t q = 0; q < m_i; ++q) gp_i[q] += ap_i[q];
        if (gV_j)
            for (int64_t q = 0; q < nV_j; ++q) gV_j[q] += aV_j[q];
        if (gp_j)
            for (int64_t q = 0; q < m_j; ++q) gp_j[q] += ap_j[q];
        if (!in.X_stride && gX)
            for (int q = 0; q < 7; ++q) gX[q] += aX[q];
        if (!in.Xj_stride && gXj)
            for (int q = 0; q < 7; ++q) gXj[q] += aXj[q];
        free(acc);
    }
    free(Vc);
    free(tmpX);
    free(tmpXj);
    return rc;
}

#undef FN
#undef CAT
#undef CAT_

/* Lock-step solves of a batch of pairs, LW at a time, one per lane of vector
 * registers: the supports of all LW pairs' points are evaluated together, and the dogleg
 * (_gd_dogleg.h, the one-pair code for a vector type) steps all lanes at once. A lane
 * whose pair finishes takes the next pair, so lanes stay busy however many iterations
 * each pair needs.
 *
 * Every lane does the one-pair path's operations in its order (no fused multiply-add: the
 * kernels build with -ffp-contract=off), and its logarithms and exponentials are the
 * scalar calls, so a pair's result is the one-pair path's bit for bit whatever its
 * neighbours. The supports need integral exponents (lanes_usable); other batches take the
 * scalar path. Where a body's pieces share one exponent the powers take it as a number;
 * else each lane powers by its own pair's (the same products in the same order).
 *
 * Included by _gd_kernel_impl.h once per lane width, with LW (lanes), LSUF (the name
 * suffix) and LTARGET (the functions' attributes: an instruction set) set.
 */
#define LFN(name) CAT(FN(name), LSUF)
#define VR LFN(vr)
#define VM LFN(vm)

typedef REAL VR __attribute__((vector_size(sizeof(REAL) * LW)));
typedef IREAL VM __attribute__((vector_size(sizeof(REAL) * LW)));

/* m ? a : b, lane by lane (m: all bits set or none) */
LTARGET static inline VR LFN(vsel)(VM m, VR a, VR b) {
    return (VR)(((VM)a & m) | ((VM)b & ~m));
}

/* r^k by binary powering, as FN(ipow) */
LTARGET static inline VR LFN(ipow)(VR r, int64_t k) {
    VR out = {0}, base = r;
    out = out + 1;
    while (k) {
        if (k & 1) out = out * base;
        base = base * base;
        k >>= 1;
    }
    return out;
}

/* r^k lane by lane, k (each lane's, k_max the largest): the products of FN(ipow) for
 * each lane's own k, a lane's done once its bits are */
LTARGET static inline VR LFN(ipow_lanes)(VR r, VM k, int64_t k_max) {
    VR out = {0}, base = r;
    out = out + 1;
    const VM zero = {0};
    for (int64_t bit = 1; bit <= k_max; bit <<= 1) {
        out = LFN(vsel)((k & (IREAL)bit) != zero, out * base, out);
        base = base * base;
    }
    return out;
}

/* A body's exponents in the lanes: one for the batch (e2 >= 0: p - 2), or each lane's own
 * (e2 < 0: e2v, at most e2_max); p and r_min per lane either way */
typedef struct {
    VR p, r_min;
    VM e2v;
    int64_t e2, e2_max;
} LFN(expo_t);

LTARGET static inline VR LFN(pow_e2)(VR r, const LFN(expo_t) *X) {
    return X->e2 >= 0 ? LFN(ipow)(r, X->e2) : LFN(ipow_lanes)(r, X->e2v, X->e2_max);
}

/* FN(support) on LW directions x (3) at once, lane l with its own vertices V (n, 3; lane
 * l of each) and exponent (X): the support point s (3) and ds/dx H (6). A, RP: scratch
 * (n). */
LTARGET static void LFN(support)(const VR *V, int64_t n, const LFN(expo_t) *X,
                                 const VR *x, VR *A, VR *RP, VR *s, VR *H) {
    const VR p = X->p, r_min = X->r_min;
    const VR zero = {0}, one = zero + 1;
    VR amax = zero;
    for (int64_t k = 0; k < n; ++k) {
        const VR *v = V + 3 * k;
        VR ak = v[0] * x[0] + v[1] * x[1] + v[2] * x[2];
        A[k] = ak;
        amax = LFN(vsel)(ak > amax, ak, amax);
    }
    const VM pos = amax > zero;
    const VR inv_amax = one / LFN(vsel)(pos, amax, one);
    VR S = zero;
    for (int64_t k = 0; k < n; ++k) {
        VR r = A[k] * inv_amax;
        VR rp = LFN(vsel)(r > r_min, LFN(pow_e2)(r, X), zero);
        RP[k] = rp;
        S = S + rp * r * r;
    }
    VR h;
    for (int l = 0; l < LW; ++l) /* the scalar calls: h = amax S^(1/p) */
        h[l] = pos[l] ? amax[l] * EXP(LOG(S[l]) / p[l]) : 1;
    const VR inv_h = one / h;
    const VR g = amax * inv_h; /* S^(-1/p) */
    const VR C = LFN(pow_e2)(g, X);
    VR s0 = zero, s1 = zero, s2 = zero, M0 = zero, M1 = zero, M2 = zero, M3 = zero,
       M4 = zero, M5 = zero;
    for (int64_t k = 0; k < n; ++k) {
        const VR *v = V + 3 * k;
        const VM act = RP[k] != zero;
        VR r = A[k] * inv_amax;
        VR u = r * g;
        VR e = LFN(vsel)(act, RP[k] * C, zero);
        VR w = LFN(vsel)(act, e * u, zero);
        s0 = s0 + w * v[0];
        s1 = s1 + w * v[1];
        s2 = s2 + w * v[2];
        M0 = M0 + e * v[0] * v[0];
        M1 = M1 + e * v[0] * v[1];
        M2 = M2 + e * v[0] * v[2];
        M3 = M3 + e * v[1] * v[1];
        M4 = M4 + e * v[1] * v[2];
        M5 = M5 + e * v[2] * v[2];
    }
    const VR c = (p - one) * inv_h;
    s[0] = LFN(vsel)(pos, s0, zero);
    s[1] = LFN(vsel)(pos, s1, zero);
    s[2] = LFN(vsel)(pos, s2, zero);
    H[0] = LFN(vsel)(pos, (M0 - s0 * s0) * c, zero);
    H[1] = LFN(vsel)(pos, (M1 - s0 * s1) * c, zero);
    H[2] = LFN(vsel)(pos, (M2 - s0 * s2) * c, zero);
    H[3] = LFN(vsel)(pos, (M3 - s1 * s1) * c, zero);
    H[4] = LFN(vsel)(pos, (M4 - s1 * s2) * c, zero);
    H[5] = LFN(vsel)(pos, (M5 - s2 * s2) * c, zero);
}

/* Lanes' vertices and the bodies' exponents */
typedef struct {
    VR *Vi, *Vj, *A, *RP; /* (n_i, 3), (n_j, 3) per lane; scratch (n_max) */
    int64_t n_i, n_j;
    LFN(expo_t) Xi, Xj;
} LFN(lanes_t);

/* lane l takes body b's exponent */
LTARGET static void LFN(set_lane_p)(LFN(expo_t) *X, int l, const FN(body_t) *b) {
    X->p[l] = b->p;
    X->r_min[l] = b->r_min;
    X->e2v[l] = (IREAL)(b->p_int - 2);
    if (b->p_int - 2 > X->e2_max) X->e2_max = b->p_int - 2;
}

/* Put pair Q's vertices (body j's in the frame of i) in lane l */
LTARGET static void LFN(load_lane)(LFN(lanes_t) *L, int l, const FN(batch_pair_t) *Q) {
    const REAL *Vi = Q->PS.P.bi.V, *Vj = Q->PS.P.bj.V;
    for (int64_t t = 0; t < 3 * L->n_i; ++t) L->Vi[t][l] = Vi[t];
    for (int64_t t = 0; t < 3 * L->n_j; ++t) L->Vj[t][l] = Vj[t];
}

/* the dogleg (_gd_dogleg.h) on LW pairs, one per lane */
LTARGET static inline VR LFN(vsqrt)(VR v) {
    VR r;
    for (int l = 0; l < LW; ++l) r[l] = SQRT(v[l]);
    return r;
}
#define DT VR
#define DM VM
#define DSUF LSUF
#define DATTR LTARGET
#define DZERO ((VR){0})
#define DMZERO ((VM){0})
#define DSEL(m, a, b) LFN(vsel)((m), (a), (b))
#define DSELM(m, a, b) (((m) & (a)) | (~(m) & (b)))
#define DNOT(m) (~(m))
#define DSQRT(v) LFN(vsqrt)(v)
#include "_gd_dogleg.h"

/* Start pair b in lane l */
LTARGET static void LFN(start_lane)(const FN(lane_batch_t) *B, LFN(lanes_t) *L,
                                    LFN(dogleg_t) *D, int l, int64_t b, REAL *scratch,
                                    FN(batch_pair_t) *Q) {
    const double *prm = B->prm;
    B->begin(B->job, b, scratch, Q);
    for (int q = 0; q < 3; ++q) {
        D->x[q][l] = D->xe[q][l] = Q->PS.x[q];
        D->d[q][l] = Q->PS.d[q];
    }
    D->it[l] = 0;
    D->max_it[l] = (IREAL)FN(direct_budget)(prm);
    D->tol[l] = (REAL)prm[P_TOL];
    D->phase[l] = DOGLEG_FIRST;
    D->small_newton[l] = 0;
    LFN(set_lane_p)(&L->Xi, l, &Q->PS.P.bi);
    LFN(set_lane_p)(&L->Xj, l, &Q->PS.P.bj);
    LFN(load_lane)(L, l, Q);
}

/* Pairs [lo, hi) of a batch (FN(lane_batch_t)); scratch: 5 n_max per lane; vec: 3 (n_i +
 * n_j) + 2 n_max vectors, aligned to 64 bytes. */
LTARGET static void LFN(run_lanes)(const FN(lane_batch_t) *B, int64_t lo, int64_t hi,
                                   REAL *scratch, REAL *vec) {
    const double *prm = B->prm;
    const int64_t n_max = B->n_max;
    LFN(lanes_t) L;
    L.n_i = B->n_i;
    L.n_j = B->n_j;
    L.Vi = (VR *)vec;
    L.Vj = L.Vi + 3 * L.n_i;
    L.A = L.Vj + 3 * L.n_j;
    L.RP = L.A + n_max;
    const VR zero = {0};
    for (int64_t t = 0; t < 3 * (L.n_i + L.n_j); ++t) L.Vi[t] = zero; /* lanes never filled */
    {   /* every lane at the first pair's exponents until it takes a pair */
        FN(body_t) b;
        LFN(expo_t) *X[2] = {&L.Xi, &L.Xj};
        const REAL p0[2] = {B->p_i, B->p_j};
        const int one[2] = {B->uniform_i, B->uniform_j};
        for (int q = 0; q < 2; ++q) {
            FN(set_p)(&b, p0[q]);
            X[q]->e2_max = 0;
            for (int l = 0; l < LW; ++l) LFN(set_lane_p)(X[q], l, &b);
            X[q]->e2 = one[q] ? b.p_int - 2 : -1;
        }
    }
    FN(batch_pair_t) Q[LW];
    for (int l = 0; l < LW; ++l) Q[l].PS.P.bi.p = Q[l].PS.P.bj.p = NAN;
    LFN(dogleg_t) D;
    LFN(dogleg_out_t) out;
    memset(&D, 0, sizeof D);
    memset(&out, 0, sizeof out);
    VM live = {0};
    int n_live = 0;
    int64_t next = lo;
    for (int l = 0; l < LW && next < hi; ++l) {
        LFN(start_lane)(B, &L, &D, l, next++, scratch + 5 * n_max * l, &Q[l]);
        live[l] = -1;
        ++n_live;
    }
    while (n_live) {
        VR xj[3], si[3], sj[3], Hi[6], Hj[6], yr[3], Hs[6];
        for (int q = 0; q < 3; ++q) xj[q] = -D.xe[q];
        LFN(support)(L.Vi, L.n_i, &L.Xi, D.xe, L.A, L.RP, si, Hi);
        LFN(support)(L.Vj, L.n_j, &L.Xj, xj, L.A, L.RP, sj, Hj);
        for (int q = 0; q < 3; ++q) yr[q] = si[q] - sj[q];
        for (int q = 0; q < 6; ++q) Hs[q] = Hi[q] + Hj[q];
        const VM stop = LFN(dogleg_step)(&D, live, yr, Hs, si, sj, prm, &out);
        for (int l = 0; l < LW; ++l) {
            if (!stop[l]) continue;
            FN(pairsolve_t) *PS = &Q[l].PS;
            for (int q = 0; q < 3; ++q) {
                PS->x[q] = D.x[q][l];
                PS->P.s_i[q] = D.s_i[q][l];
                PS->P.s_j[q] = D.s_j[q][l];
            }
            FN(outcome_t) o = {out.sig[l], out.res[l], (int64_t)out.it[l],
                               (int64_t)out.status[l]};
            B->end(B->job, &Q[l], o);
            if (next < hi) {
                LFN(start_lane)(B, &L, &D, l, next++, scratch + 5 * n_max * l, &Q[l]);
            } else {
                live[l] = 0;
                --n_live;
            }
        }
    }
}

#undef VR
#undef VM
#undef LFN

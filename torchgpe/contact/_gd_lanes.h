/* Lock-step solves of a posed batch, LW pairs at a time: each pair runs the scalar
 * dogleg's state and step (dogleg_t), and the supports of all LW pairs' points are
 * evaluated together in vector registers, one pair per lane. A lane whose pair finishes
 * takes the next pair, so lanes stay busy however many iterations each pair needs.
 *
 * Every lane does the scalar support's operations in the scalar's order (no fused
 * multiply-add: the kernels build with -ffp-contract=off), and its logarithm and
 * exponential are the scalar calls, so a pair's result is the scalar path's bit for bit
 * whatever its neighbours. The supports need one integral exponent per body across the
 * batch (lanes_usable); other batches take the scalar path.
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

/* FN(support) on LW directions x (3) at once, lane l with its own vertices V (n, 3; lane
 * l of each): the support point s (3) and ds/dx H (6). A, RP: scratch (n). */
LTARGET static void LFN(support)(const VR *V, int64_t n, REAL p, REAL r_min, int64_t e2,
                                 const VR *x, VR *A, VR *RP, VR *s, VR *H) {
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
        VR rp = LFN(vsel)(r > r_min, LFN(ipow)(r, e2), zero);
        RP[k] = rp;
        S = S + rp * r * r;
    }
    VR h;
    for (int l = 0; l < LW; ++l) /* the scalar calls: h = amax S^(1/p) */
        h[l] = pos[l] ? amax[l] * EXP(LOG(S[l]) / p) : 1;
    const VR inv_h = one / h;
    const VR g = amax * inv_h; /* S^(-1/p) */
    const VR C = LFN(ipow)(g, e2);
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
    const VR c = (p - 1) * inv_h;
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
    int64_t n_i, n_j, e2_i, e2_j;
    REAL p_i, p_j, r_min_i, r_min_j;
} LFN(lanes_t);

/* Put pair Q's vertices (body j's in the frame of i) in lane l */
LTARGET static void LFN(load_lane)(LFN(lanes_t) *L, int l, const FN(posed_pair_t) *Q) {
    const REAL *Vi = Q->PS.P.bi.V, *Vj = Q->PS.P.bj.V;
    for (int64_t t = 0; t < 3 * L->n_i; ++t) L->Vi[t][l] = Vi[t];
    for (int64_t t = 0; t < 3 * L->n_j; ++t) L->Vj[t][l] = Vj[t];
}

/* Pairs [lo, hi) of a posed batch; scratch: 5 n_max per lane; vec: lanes_floats(J)
 * REALs aligned to 64 bytes; Rj the shared environment rotation. */
LTARGET static void LFN(run_posed_lanes)(const FN(posed_t) *J, int64_t lo, int64_t hi,
                                         const REAL *Rj, REAL *scratch, REAL *vec) {
    const double *prm = J->prm;
    const int64_t n_max = J->n_max, direct = FN(direct_budget)(prm);
    const REAL tol = (REAL)prm[P_TOL];
    LFN(lanes_t) L;
    L.n_i = J->n_i;
    L.n_j = J->n_j;
    L.Vi = (VR *)vec;
    L.Vj = L.Vi + 3 * L.n_i;
    L.A = L.Vj + 3 * L.n_j;
    L.RP = L.A + n_max;
    const VR zero = {0};
    for (int64_t t = 0; t < 3 * (L.n_i + L.n_j); ++t) L.Vi[t] = zero; /* lanes never filled */
    {
        FN(body_t) b;
        FN(set_p)(&b, J->p_i[0]);
        L.p_i = b.p;
        L.r_min_i = b.r_min;
        L.e2_i = b.p_int - 2;
        FN(set_p)(&b, J->p_j[0]);
        L.p_j = b.p;
        L.r_min_j = b.r_min;
        L.e2_j = b.p_int - 2;
    }
    FN(posed_pair_t) Q[LW];
    FN(dogleg_t) D[LW];
    int active[LW], n_active = 0;
    int64_t next = lo;
    for (int l = 0; l < LW; ++l) {
        active[l] = next < hi;
        if (!active[l]) continue;
        FN(posed_begin)(J, next++, Rj, scratch + 5 * n_max * l, &Q[l]);
        FN(dogleg_start)(&D[l], Q[l].PS.x, direct, tol);
        LFN(load_lane)(&L, l, &Q[l]);
        ++n_active;
    }
    while (n_active) {
        VR x[3], xj[3], si[3], sj[3], Hi[6], Hj[6];
        for (int l = 0; l < LW; ++l)
            for (int q = 0; q < 3; ++q) x[q][l] = active[l] ? D[l].xe[q] : 0;
        for (int q = 0; q < 3; ++q) xj[q] = -x[q];
        LFN(support)(L.Vi, L.n_i, L.p_i, L.r_min_i, L.e2_i, x, L.A, L.RP, si, Hi);
        LFN(support)(L.Vj, L.n_j, L.p_j, L.r_min_j, L.e2_j, xj, L.A, L.RP, sj, Hj);
        for (int l = 0; l < LW; ++l) {
            if (!active[l]) continue;
            REAL yr[3], Hs[6], s_i[3], s_j[3];
            for (int q = 0; q < 3; ++q) {
                s_i[q] = si[q][l];
                s_j[q] = sj[q][l];
                yr[q] = s_i[q] - s_j[q];
            }
            for (int q = 0; q < 6; ++q) Hs[q] = Hi[q][l] + Hj[q][l];
            FN(outcome_t) out;
            if (!FN(dogleg_step)(&D[l], &Q[l].PS.P, yr, Hs, s_i, s_j, prm, &out)) continue;
            for (int q = 0; q < 3; ++q) Q[l].PS.x[q] = D[l].x[q];
            FN(posed_end)(J, &Q[l], out);
            if (next < hi) {
                FN(posed_begin)(J, next++, Rj, scratch + 5 * n_max * l, &Q[l]);
                FN(dogleg_start)(&D[l], Q[l].PS.x, direct, tol);
                LFN(load_lane)(&L, l, &Q[l]);
            } else {
                active[l] = 0;
                --n_active;
            }
        }
    }
}

#undef VR
#undef VM
#undef LFN

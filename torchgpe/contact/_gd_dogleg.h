/* The trust-region dogleg on eq. 7 (see _solver.py) as a state and a step, written once
 * for a value type that is either one REAL (one pair) or a vector of REALs (one pair per
 * lane): each step consumes the residual terms at the state's point xe (raw_y there) and
 * sets the next point to evaluate, so that a caller may evaluate the supports of several
 * pairs' points together. Every branch of the scalar algorithm is computed and selected
 * per element, so that a lane does exactly what one pair alone does, bit for bit.
 *
 * Included by _gd_kernel_impl.h and _gd_lanes.h with these set (and undefined at the
 * end): DT (value type), DM (mask type: the
 * integer type or vector of a comparison of DTs), DSUF (name suffix), DATTR (function
 * attributes), DZERO / DMZERO (zero DT / DM), DSEL(m, a, b) and DSELM(m, a, b) (a
 * where m, else b, for DT and for DM), DNOT(m), DSQRT(v).
 */
#define DFN(name) CAT(FN(name), DSUF)
#define DFIN(v) ((v) - (v) == 0) /* v is finite */

typedef struct {
    DT x[3];  /* the iterate (unit, frame of i) */
    DT xe[3]; /* the point whose raw_y the next step takes */
    DT d[3];  /* R_i^T dhat */
    DT t, ell, delta, fn2, tt, pred, step, tol;
    DT y[3], A[6], F[3];
    DT s_i[3], s_j[3]; /* the support points at the iterate */
    DM it, max_it;
    DM phase; /* DOGLEG_FIRST: at the start; _RESTART: at -d (a stale start); _TRIAL */
    DM small_newton;
} DFN(dogleg_t);

/* what the elements that stopped stopped with */
typedef struct {
    DT sig, res, status;
    DM it;
} DFN(dogleg_out_t);

DATTR static inline DT DFN(dot)(const DT *a, const DT *b) {
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

DATTR static inline void DFN(smv)(const DT *S, const DT *x, DT *y) {
    y[0] = S[0] * x[0] + S[1] * x[1] + S[2] * x[2];
    y[1] = S[1] * x[0] + S[3] * x[1] + S[4] * x[2];
    y[2] = S[2] * x[0] + S[4] * x[1] + S[5] * x[2];
}

/* inverse of a symmetric 3x3 S (00 01 02 11 12 22) by its adjugate; returns the
 * determinant */
DATTR static inline DT DFN(sym_inv)(const DT *S, DT *inv) {
    DT c[6];
    c[0] = S[3] * S[5] - S[4] * S[4];
    c[1] = S[2] * S[4] - S[1] * S[5];
    c[2] = S[1] * S[4] - S[2] * S[3];
    c[3] = S[0] * S[5] - S[2] * S[2];
    c[4] = S[1] * S[2] - S[0] * S[4];
    c[5] = S[0] * S[3] - S[1] * S[1];
    DT det = S[0] * c[0] + S[1] * c[1] + S[2] * c[2];
    for (int q = 0; q < 6; ++q) inv[q] = c[q] / det;
    return det;
}

/* (A + lam x x^T)^-1, lam = max(trace(A)/3, tiny); returns the determinant */
DATTR static inline DT DFN(bordered_inverse)(const DT *A, const DT *x, DT *inv) {
    const DT tiny = DZERO + TINY;
    DT lam = (A[0] + A[3] + A[5]) / 3;
    lam = DSEL(lam >= tiny, lam, tiny);
    DT S[6] = {A[0] + lam * x[0] * x[0], A[1] + lam * x[0] * x[1], A[2] + lam * x[0] * x[2],
               A[3] + lam * x[1] * x[1], A[4] + lam * x[1] * x[2], A[5] + lam * x[2] * x[2]};
    return DFN(sym_inv)(S, inv);
}

/* y, A, F at (x, t) from raw terms (y_raw, Hs); returns |F|^2 */
DATTR static inline DT DFN(scaled)(const DT *d, const DT *y_raw, const DT *Hs, DT t, DT ell,
                                   DT *y, DT *A, DT *F) {
    const DT zero = DZERO;
    DT inv_ell = 1 / ell, c = t * inv_ell;
    for (int q = 0; q < 3; ++q) {
        DT v = y_raw[q] * inv_ell;
        y[q] = DSEL(DFIN(v), v, zero);
        F[q] = t * y[q] + d[q];
    }
    for (int q = 0; q < 6; ++q) A[q] = Hs[q] * c;
    return DFN(dot)(F, F);
}

/* A solve from the unit x with normal data d (3, R_i^T dhat), up to max_it iterations to
 * the residual tol */
DATTR static inline void DFN(dogleg_start)(DFN(dogleg_t) *D, const DT *x, const DT *d,
                                           DM max_it, DT tol) {
    for (int q = 0; q < 3; ++q) {
        D->x[q] = D->xe[q] = x[q];
        D->d[q] = d[q];
    }
    D->max_it = max_it;
    D->tol = tol;
    D->it = DMZERO;
    D->phase = DMZERO + DOGLEG_FIRST;
    D->small_newton = DMZERO;
}

/* The stopping test at the iterate of the elements in `live`, and for those that go on
 * the dogleg step for the model |F + J p|^2 and its trial point (to xe). Returns the mask
 * of the live elements that stop (their outcome in out). */
DATTR static DM DFN(dogleg_propose)(DFN(dogleg_t) *D, DM live, const double *prm,
                                    DFN(dogleg_out_t) *out) {
    const DT *x = D->x, *y = D->y, *A = D->A, *F = D->F;
    const DT zero = DZERO, one = zero + 1;
    const DT eps = zero + EPS, tiny = zero + TINY;
    const DT step_tol = zero + (REAL)prm[P_STEP_TOL];
    const DT srf = zero + (REAL)prm[P_STEP_RESIDUAL_FACTOR];
    const DT fn2 = D->fn2, t = D->t, delta = D->delta, tol = D->tol;
    const DM it = D->it;
    DT res = DSQRT(fn2);
    DM done = ((res <= tol) | (D->small_newton & (res <= srf * tol))) & (t > zero);
    DM stop = live & (done | (it == D->max_it) | (delta < 10 * eps) | DNOT(DFIN(fn2)));
    out->sig = DSEL(stop, t / D->ell, out->sig);
    out->res = DSEL(stop, res, out->res);
    out->it = DSELM(stop, it, out->it);
    {
        const DT conv = zero + (REAL)prm[P_ST_CONVERGED];
        const DT maxit = zero + (REAL)prm[P_ST_MAX_ITERATIONS];
        const DT numerical = zero + (REAL)prm[P_ST_NUMERICAL];
        DT status = DSEL(done, conv, DSEL((it == D->max_it) & DFIN(fn2), maxit, numerical));
        out->status = DSEL(stop, status, out->status);
    }
    const DM go = live & DNOT(stop);
    DT Ainv[6];
    DT det = DFN(bordered_inverse)(A, x, Ainv);
    DT dtN = -DFN(dot)(x, F) / DFN(dot)(x, y);
    DT rr[3] = {F[0] + y[0] * dtN, F[1] + y[1] * dtN, F[2] + y[2] * dtN}, dxN[3];
    DFN(smv)(Ainv, rr, dxN);
    dxN[0] = -dxN[0]; dxN[1] = -dxN[1]; dxN[2] = -dxN[2];
    DT gx[3], Ag[3];
    DFN(smv)(A, F, gx);
    DT gt = DFN(dot)(y, F);
    DFN(smv)(A, gx, Ag);
    DT Jg[3] = {Ag[0] + y[0] * gt, Ag[1] + y[1] * gt, Ag[2] + y[2] * gt};
    DT Jg_b = 2 * DFN(dot)(x, gx);
    DT g2 = DFN(dot)(gx, gx) + gt * gt;
    DT den = DFN(dot)(Jg, Jg) + Jg_b * Jg_b;
    DT alpha = g2 / DSEL(den >= tiny, den, tiny);
    DT gnorm = DSQRT(g2);
    DT nC = alpha * gnorm;
    DT nN = DSQRT(DFN(dot)(dxN, dxN) + dtN * dtN);
    DM newton_ok = DFIN(nN) & (det > zero);
    DM use_newton = newton_ok & (nN <= delta);
    D->small_newton = DSELM(go, use_newton & (nN <= step_tol), D->small_newton);
    DM clip = nC >= delta;
    DM use_sd = DNOT(use_newton) & (clip | DNOT(newton_ok));
    /* steepest descent, clipped or to the Cauchy point */
    DT sc = DSEL(clip, delta / DSEL(gnorm >= tiny, gnorm, tiny), alpha);
    /* from the Cauchy point to the Newton point: |pC + tau dd| = delta */
    DT pCx[3] = {-alpha * gx[0], -alpha * gx[1], -alpha * gx[2]}, pCt = -alpha * gt;
    DT ddx[3] = {dxN[0] - pCx[0], dxN[1] - pCx[1], dxN[2] - pCx[2]}, ddt = dtN - pCt;
    DT qa = DFN(dot)(ddx, ddx) + ddt * ddt;
    DT qb = 2 * (DFN(dot)(pCx, ddx) + pCt * ddt);
    DT qc = DFN(dot)(pCx, pCx) + pCt * pCt - delta * delta;
    DT disc = qb * qb - 4 * qa * qc;
    disc = DSEL(disc > zero, disc, zero);
    DT q2 = 2 * qa;
    DT tau = (-qb + DSQRT(disc)) / DSEL(q2 >= tiny, q2, tiny);
    tau = DSEL(tau < zero, zero, DSEL(tau > one, one, tau));
    DT px[3], pt;
    for (int q = 0; q < 3; ++q) {
        DT v = DSEL(use_newton, dxN[q], DSEL(use_sd, -sc * gx[q], pCx[q] + tau * ddx[q]));
        px[q] = DSEL(DFIN(v), v, zero);
    }
    pt = DSEL(use_newton, dtN, DSEL(use_sd, -sc * gt, pCt + tau * ddt));
    pt = DSEL(DFIN(pt), pt, zero);
    DT step = DSQRT(DFN(dot)(px, px) + pt * pt);
    DT Ap[3];
    DFN(smv)(A, px, Ap);
    DT model[3] = {F[0] + Ap[0] + y[0] * pt, F[1] + Ap[1] + y[1] * pt,
                   F[2] + Ap[2] + y[2] * pt};
    DT model_b = 2 * DFN(dot)(x, px);
    DT pred = fn2 - (DFN(dot)(model, model) + model_b * model_b);
    /* trial point (projected) */
    DT xt[3] = {x[0] + px[0], x[1] + px[1], x[2] + px[2]};
    DT nx2 = DFN(dot)(xt, xt);
    DT inv_n = 1 / DSQRT(DSEL(nx2 >= tiny, nx2, tiny));
    for (int q = 0; q < 3; ++q) D->xe[q] = DSEL(go, xt[q] * inv_n, D->xe[q]);
    D->step = DSEL(go, step, D->step);
    D->pred = DSEL(go, pred, D->pred);
    D->tt = DSEL(go, t + pt, D->tt);
    D->phase = DSELM(go, DMZERO + DOGLEG_TRIAL, D->phase);
    return stop;
}

/* One step of the elements in `live`: the terms at xe (raw y yr, Hs and the support
 * points si, sj), then the next point (xe). Returns the mask of those that stop (their
 * outcome in out, their normal and support points in x, s_i, s_j). */
DATTR static DM DFN(dogleg_step)(DFN(dogleg_t) *D, DM live, const DT *yr, const DT *Hs,
                                 const DT *si, const DT *sj, const double *prm,
                                 DFN(dogleg_out_t) *out) {
    const DT *d = D->d;
    const DT zero = DZERO, one = zero + 1;
    const DT eps = zero + EPS, tiny = zero + TINY;
    const DM trial = live & (D->phase == DMZERO + DOGLEG_TRIAL);
    const DT dyd = DFN(dot)(yr, d);
    const DM restart = live & (D->phase == DMZERO + DOGLEG_FIRST) & (dyd >= zero);
    const DM init = live & DNOT(trial) & DNOT(restart);
    /* a stale warm start: evaluate at -d instead */
    for (int q = 0; q < 3; ++q) {
        D->x[q] = DSEL(restart, -d[q], D->x[q]);
        D->xe[q] = DSEL(restart, -d[q], D->xe[q]);
    }
    D->phase = DSELM(restart, DMZERO + DOGLEG_RESTART, D->phase);
    /* the first evaluation: the scale ell, t and the residual */
    DT ell0 = DFN(dot)(D->x, yr);
    ell0 = DSEL(ell0 >= tiny, ell0, tiny);
    DT t0 = -dyd * ell0 / DFN(dot)(yr, yr);
    t0 = DSEL(t0 >= eps, t0, eps);
    DT y0[3], A0[6], F0[3];
    DT fn2_0 = DFN(scaled)(d, yr, Hs, t0, ell0, y0, A0, F0);
    /* a trial point: accepted or not, and the radius */
    const DT eta = zero + (REAL)prm[P_ETA], delta_max = zero + (REAL)prm[P_DELTA_MAX];
    const DT tt = D->tt, pred = D->pred, step = D->step, delta = D->delta;
    DT yt[3], At[6], Ft[3];
    DT fn2t = DFN(scaled)(d, yr, Hs, tt, D->ell, yt, At, Ft);
    DT rho = (D->fn2 - fn2t) / DSEL(pred >= tiny, pred, tiny);
    rho = DSEL(DFIN(fn2t) & (tt > zero), rho, -one);
    DM accept = trial & (rho > eta);
    const DT grow_above = zero + (REAL)TG_DOGLEG_GROW_ABOVE;
    const DT at_boundary = zero + (REAL)TG_DOGLEG_AT_BOUNDARY;
    const DT shrink = zero + (REAL)TG_DOGLEG_SHRINK_BELOW;
    DM grow = (rho > grow_above) & (step >= at_boundary * delta);
    DT grown = DSEL(2 * delta < delta_max, 2 * delta, delta_max);
    DT delta_t = DSEL(rho < shrink, shrink * step, DSEL(grow, grown, delta));
    D->delta = DSEL(init, zero + (REAL)prm[P_DELTA0], DSEL(trial, delta_t, delta));
    const DT *xt = D->xe;
    DT nxt = 1 / DSQRT(DFN(dot)(xt, xt));
    const DM took = init | accept; /* s is 0-homogeneous: s(xt) = s(x) */
    for (int q = 0; q < 3; ++q) {
        D->x[q] = DSEL(accept, xt[q] * nxt, D->x[q]);
        D->y[q] = DSEL(init, y0[q], DSEL(accept, yt[q], D->y[q]));
        D->F[q] = DSEL(init, F0[q], DSEL(accept, Ft[q], D->F[q]));
        D->s_i[q] = DSEL(took, si[q], D->s_i[q]);
        D->s_j[q] = DSEL(took, sj[q], D->s_j[q]);
    }
    for (int q = 0; q < 6; ++q) D->A[q] = DSEL(init, A0[q], DSEL(accept, At[q], D->A[q]));
    D->ell = DSEL(init, ell0, D->ell);
    D->t = DSEL(init, t0, DSEL(accept, tt, D->t));
    D->fn2 = DSEL(init, fn2_0, DSEL(accept, fn2t, D->fn2));
    D->it = DSELM(trial, D->it + 1, D->it);
    return DFN(dogleg_propose)(D, init | trial, prm, out);
}

#undef DFN
#undef DFIN
#undef DT
#undef DM
#undef DSUF
#undef DATTR
#undef DZERO
#undef DMZERO
#undef DSEL
#undef DSELM
#undef DNOT
#undef DSQRT

/* The estimator's lean Jacobian for the common model in one call (CPU, float64): a held
 * object posed by X (with k tangents dX), its growth distance to a posed environment
 * (tg_gd_posed), a 6-axis wrist force/torque sensor, the native contact-force solve
 * (tg_socp_solve) and its implicit tangents (tg_socp_sensitivity), the residuals of eq. 11
 * and their Jacobian. It is the compiled twin of ContactModel.linearize for a
 * WristForceTorqueSensor and the native force layer (torchgpe/estimation/model.py), which
 * is the reference it is tested against; every formula below has its PyTorch original
 * named next to it. Plain C99, no Python headers; built at install time (setup.py).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

int64_t tg_gd_posed_mapped_f64(int64_t Bo, int64_t nthreads, const double *prm,
                               const double *X, int64_t k, const double *dX, int64_t m_i,
                               int64_t n_i, const double *V_i, const double *p_i,
                               const double *c_i, const double *Xj, int64_t m_j, int64_t n_j,
                               const double *V_j, const double *p_j, const double *c_j,
                               double deg2, const double *x0, double *sigma, double *x,
                               double *point, double *wit_i, double *wit_j, int64_t *iters,
                               double *res, int64_t *status, double *d_sigma, double *d_x,
                               double *d_point, const int64_t *piece_j, int64_t map_rows);
int64_t tg_socp_solve(int64_t B, int64_t m, const double *Q_all, const double *c_all,
                      const double *tau_all, double tau_rel, const double *init_all,
                      int64_t max_iter, int64_t warm_budget, const double *tols,
                      double *g_out, double *z_out, double *tau_out, int64_t *iters_out,
                      int64_t *status_out);
int64_t tg_socp_sensitivity_multi(int64_t B, int64_t m, int64_t nrhs, const double *Q_all,
                                  const double *g_all, const double *z_all,
                                  const double *tau_all, const double *rhs_all,
                                  double *u_out);

#define NM 6 /* readings of a wrist force/torque sensor */

static void rotation(const double *q, double *R) { /* geometry.pose.quaternion_to_matrix */
    double a = 0; /* scaled by the largest component first: no overflow or underflow */
    for (int i = 0; i < 4; ++i) a = fabs(q[i]) > a ? fabs(q[i]) : a;
    double qs[4] = {q[0] / a, q[1] / a, q[2] / a, q[3] / a};
    double nq = sqrt(qs[0] * qs[0] + qs[1] * qs[1] + qs[2] * qs[2] + qs[3] * qs[3]);
    double w = qs[0] / nq, x = qs[1] / nq, y = qs[2] / nq, z = qs[3] / nq;
    R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z); R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z); R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y); R[7] = 2 * (y * z + w * x); R[8] = 1 - 2 * (x * x + y * y);
}

/* forces.maps.contact_frame_tangent: columns (n, t1, t2) of C (row-major 3x3) and, for
 * each of k tangents dnf of the force normal, dC */
static void frame(const double *nf, const double *dnf, int64_t k, double *C, double *dC) {
    double nn = sqrt(nf[0] * nf[0] + nf[1] * nf[1] + nf[2] * nf[2]);
    double n[3] = {nf[0] / nn, nf[1] / nn, nf[2] / nn};
    int south = n[2] < -1.0 + 5e-7;
    double c = south ? 1.0 / (1.0 - n[2]) : 1.0 / (1.0 + n[2]);
    double sg = south ? 1.0 : -1.0; /* the sign of the third entries */
    double t1[3] = {1 - n[0] * n[0] * c, -n[0] * n[1] * c, sg * n[0]};
    double t2[3] = {south ? n[0] * n[1] * c : -n[0] * n[1] * c,
                    south ? -(1 - n[1] * n[1] * c) : 1 - n[1] * n[1] * c, -n[1]};
    for (int r = 0; r < 3; ++r) {
        C[3 * r] = n[r];
        C[3 * r + 1] = t1[r];
        C[3 * r + 2] = t2[r];
    }
    for (int64_t t = 0; t < k; ++t) {
        const double *d = dnf + 3 * t;
        double nd = n[0] * d[0] + n[1] * d[1] + n[2] * d[2];
        double dn[3] = {(d[0] - n[0] * nd) / nn, (d[1] - n[1] * nd) / nn, (d[2] - n[2] * nd) / nn};
        double dc = south ? c * c * dn[2] : -c * c * dn[2];
        double sxy = dn[0] * n[1] * c + n[0] * dn[1] * c + n[0] * n[1] * dc;
        double dxx = 2 * n[0] * dn[0] * c + n[0] * n[0] * dc;
        double dyy = 2 * n[1] * dn[1] * c + n[1] * n[1] * dc;
        double dt1[3] = {-dxx, -sxy, sg * dn[0]};
        double dt2[3] = {south ? sxy : -sxy, south ? dyy : -dyy, -dn[1]};
        double *D = dC + 9 * t;
        for (int r = 0; r < 3; ++r) {
            D[3 * r] = dn[r];
            D[3 * r + 1] = dt1[r];
            D[3 * r + 2] = dt2[r];
        }
    }
}

/* forces.maps.wrench_map: the 6 x 3 block P_k = -[Rs^T C; Rs^T (r x C)] written into
 * columns 3j.. of the (6, ld) matrix P */
static void wrench(const double *Rs, const double *r, const double *C, double *P, int64_t ld) {
    for (int col = 0; col < 3; ++col) {
        double v[3] = {C[col], C[3 + col], C[6 + col]};
        double w[3] = {r[1] * v[2] - r[2] * v[1], r[2] * v[0] - r[0] * v[2],
                       r[0] * v[1] - r[1] * v[0]};
        for (int a = 0; a < 3; ++a) {
            P[a * ld + col] = -(Rs[a] * v[0] + Rs[3 + a] * v[1] + Rs[6 + a] * v[2]);
            P[(3 + a) * ld + col] = -(Rs[a] * w[0] + Rs[3 + a] * w[1] + Rs[6 + a] * w[2]);
        }
    }
}

static void whiten(const double *W, double *P, int64_t cols, double *tmp) {
    if (!W) return;
    for (int64_t j = 0; j < cols; ++j) {
        for (int a = 0; a < NM; ++a) {
            double s = 0;
            for (int b = 0; b < NM; ++b) s += W[a * NM + b] * P[b * cols + j];
            tmp[a] = s;
        }
        for (int a = 0; a < NM; ++a) P[a * cols + j] = tmp[a];
    }
}

/* E elements (starts of problems) of T steps each; m = m_i m_j contacts; R = T (6 + m)
 * residuals. Inputs: object poses X (E T, 7) and their tangents dX (E T, k, 7); the bodies
 * as tg_gd_posed takes them; x0 (E T m, 3) initial normals or NULL; sensor poses S (E T,
 * 7); readings gamma (E T, 6); the whitener W (6, 6) or NULL; the force layer's D_inv (3m),
 * ridge, smoothing, tau_rel, iteration cap, warm budget and tolerances; f0 (E T, 3m) warm
 * start or NULL; k1, k2, the horizon of the contacts' activity (inf: none); piece_j
 * (T, m_j) the environment piece of each slot at each step, or NULL (m_j pieces, slot c
 * = piece c). Outputs: residual (E, R), J (E, R, k), forces (E T, 3m), the
 * whitened predictions (E T, 6), gaps (E T, m), normals (E T m, 3), the growth distances'
 * status (E T m) and the force solves' (E T: 1 converged; a problem whose solve failed, or
 * whose sensitivity system is singular, is not 1 and has zero forces and tangents).
 * Returns 0, or -1 where a workspace could not be allocated. */
int64_t tg_wrist_model_linearize(
    int64_t E, int64_t T, int64_t k, int64_t nthreads, const double *gd_prm, const double *X,
    const double *dX, int64_t m_i, int64_t n_i, const double *V_i, const double *p_i,
    const double *c_i, const double *Xj, int64_t m_j, int64_t n_j, const double *V_j,
    const double *p_j, const double *c_j, double deg2, const double *x0, const double *S,
    const double *gamma, const double *W, const double *D_inv, double reg, double smoothing,
    double tau_rel, int64_t max_newton, int64_t warm_budget, const double *socp_tols,
    const double *f0, double k1, double k2, double horizon, const int64_t *piece_j,
    double *residual, double *J,
    double *forces, double *pred, double *gaps, double *normals, int64_t *gd_status,
    int64_t *force_status) {
    const int64_t m = m_i * m_j, n3 = 3 * m, N = E * T, Bp = N * m, R = T * (NM + m);
    const size_t nn = (size_t)n3 * n3;
    /* workspace */
    size_t sz = (size_t)Bp * (1 + 3 + 3 + 3 + k + 3 * k + 3 * k) + (size_t)N * (NM * n3)
                + (size_t)N * k * NM * n3 + (size_t)N * (nn + 4 * n3 + 2) + (size_t)k * n3
                + 64 + 18 * (size_t)k + 2 * (size_t)NM * (k + 1);
    double *work = (double *)malloc(sizeof(double) * sz);
    int64_t *iwork = (int64_t *)malloc(sizeof(int64_t) * (size_t)(2 * Bp + N + 1));
    if (!work || !iwork) {
        free(work);
        free(iwork);
        return -1;
    }
    double *sigma = work, *point = sigma + Bp, *wi = point + 3 * Bp, *wj = wi + 3 * Bp;
    double *dsig = wj + 3 * Bp, *dx = dsig + Bp * k, *dpt = dx + 3 * Bp * k;
    double *P = dpt + 3 * Bp * k, *dP = P + (size_t)N * NM * n3;
    double *Q = dP + (size_t)N * k * NM * n3, *c = Q + (size_t)N * nn, *g = c + (size_t)N * n3;
    double *z = g + (size_t)N * n3, *g0 = z + (size_t)N * n3, *taus = g0 + (size_t)N * n3;
    double *tau_out = taus + N;
    double *rhs = tau_out + N, *tmp = rhs + (size_t)k * n3;
    double *C = tmp + 2 * NM * (k + 1), *dC = C + 9;
    int64_t *gd_iters = iwork, *f_iters = iwork + Bp;
    if (k > 64) { /* the tangents of one normal live on the stack below */
        free(work);
        free(iwork);
        return -1;
    }
    double *gd_res = (double *)malloc(sizeof(double) * (size_t)(Bp + 1));
    double *u = (double *)malloc(sizeof(double) * (size_t)(k * n3 + 1));
    double *act = (double *)malloc(sizeof(double) * (size_t)(Bp + 1)); /* contact activity */
    /* per step: the contacts with a non-zero activity (those the force solve sees; the
     * others' columns of P are zero, their forces and tangents none) and their count */
    int64_t *live = (int64_t *)malloc(sizeof(int64_t) * (size_t)(Bp + N + n3 + 1));
    if (!gd_res || !u || !act || !live) {
        free(work); free(iwork); free(gd_res); free(u); free(act); free(live);
        return -1;
    }
    int64_t *n_live = live + Bp, *full = n_live + N; /* full: compact -> full index */
    int64_t rc = tg_gd_posed_mapped_f64(N, nthreads, gd_prm, X, k, dX, m_i, n_i, V_i, p_i, c_i,
                                        Xj, m_j, n_j, V_j, p_j, c_j, deg2, x0, sigma, normals,
                                        point, wi, wj, gd_iters, gd_res, gd_status, dsig, dx,
                                        dpt, piece_j, T);
    if (rc != 0) goto done;
    /* the sensor map and its tangents (WristForceTorqueSensor.linearize), the penalty
     * weights, then the force problem (NativeForces.forward) per step */
    for (int64_t e = 0; e < N; ++e) {
        double Rs[9], r[3], nf[3], dnf[3 * 64];
        rotation(S + 7 * e + 3, Rs);
        double *Pe = P + (size_t)e * NM * n3, *dPe = dP + (size_t)e * k * NM * n3;
        for (int64_t q = 0; q < m; ++q) {
            const int64_t b = e * m + q;
            gaps[b] = sigma[b] - 1.0;
            for (int a = 0; a < 3; ++a) {
                nf[a] = -normals[3 * b + a];
                r[a] = point[3 * b + a] - S[7 * e + a];
            }
            for (int64_t t = 0; t < k; ++t)
                for (int a = 0; a < 3; ++a) dnf[3 * t + a] = -dx[3 * (b * k + t) + a];
            frame(nf, dnf, k, C, dC);
            wrench(Rs, r, C, Pe + 3 * q, n3);
            for (int64_t t = 0; t < k; ++t) {
                /* dP_k = -[Rs^T dC; Rs^T (dr x C + r x dC)] */
                double *dPt = dPe + (size_t)t * NM * n3 + 3 * q;
                const double *dr = dpt + 3 * (b * k + t), *D = dC + 9 * t;
                for (int col = 0; col < 3; ++col) {
                    double v[3] = {C[col], C[3 + col], C[6 + col]};
                    double dv[3] = {D[col], D[3 + col], D[6 + col]};
                    double w[3] = {dr[1] * v[2] - dr[2] * v[1] + r[1] * dv[2] - r[2] * dv[1],
                                   dr[2] * v[0] - dr[0] * v[2] + r[2] * dv[0] - r[0] * dv[2],
                                   dr[0] * v[1] - dr[1] * v[0] + r[0] * dv[1] - r[1] * dv[0]};
                    for (int a = 0; a < 3; ++a) {
                        dPt[a * n3 + col] = -(Rs[a] * dv[0] + Rs[3 + a] * dv[1] + Rs[6 + a] * dv[2]);
                        dPt[(3 + a) * n3 + col] =
                            -(Rs[a] * w[0] + Rs[3 + a] * w[1] + Rs[6 + a] * w[2]);
                    }
                }
            }
            /* the contact's activity (model.contact_activity): P A, dP A + P dA */
            double ac = 1.0, dac = 0.0;
            if (isfinite(horizon)) {
                double uu = (horizon - gaps[b]) / (0.5 * horizon);
                uu = uu < 0 ? 0 : (uu > 1 ? 1 : uu);
                ac = uu * uu * uu * (10.0 + uu * (-15.0 + 6.0 * uu));
                dac = (-2.0 / horizon) * 30.0 * (uu * (1.0 - uu)) * (uu * (1.0 - uu));
            }
            act[b] = ac;
            if (ac != 1.0 || dac != 0.0) {
                for (int64_t t = 0; t < k; ++t) {
                    double *dPt = dPe + (size_t)t * NM * n3 + 3 * q;
                    const double da = dac * dsig[b * k + t];
                    for (int a = 0; a < NM; ++a)
                        for (int col = 0; col < 3; ++col)
                            dPt[a * n3 + col] = ac * dPt[a * n3 + col] + da * Pe[a * n3 + 3 * q + col];
                }
                for (int a = 0; a < NM; ++a)
                    for (int col = 0; col < 3; ++col) Pe[a * n3 + 3 * q + col] *= ac;
            }
        }
        whiten(W, Pe, n3, tmp);
        for (int64_t t = 0; t < k; ++t) whiten(W, dPe + (size_t)t * NM * n3, n3, tmp);
        double ge[NM];
        for (int a = 0; a < NM; ++a) {
            double s = 0;
            if (W)
                for (int b2 = 0; b2 < NM; ++b2) s += W[a * NM + b2] * gamma[NM * e + b2];
            else
                s = gamma[NM * e + a];
            ge[a] = s;
            pred[NM * e + a] = s; /* the whitened reading, for now */
        }
        /* Q = Ps^T Ps + diag(w_rep D_inv^2), c = Ps^T gamma, Ps = P D_inv, over the live
         * contacts only (compact index ci <-> i = 3 live[q] + comp; a contact beyond the
         * horizon is a block of its own, decoupled from the readings: it changes no other
         * contact's solution and takes no force) */
        int64_t *le = live + e * m, nl = 0;
        for (int64_t q = 0; q < m; ++q)
            if (act[e * m + q] > 0) le[nl++] = q;
        n_live[e] = nl;
        const int64_t nc = 3 * nl;
        for (int64_t ci = 0; ci < nc; ++ci) full[ci] = 3 * le[ci / 3] + ci % 3;
        double *Qe = Q + (size_t)e * nn, *ce = c + (size_t)e * n3;
        for (int64_t ci = 0; ci < nc; ++ci) {
            const int64_t i = full[ci];
            for (int64_t cj = 0; cj <= ci; ++cj) {
                const int64_t j = full[cj];
                double s = 0;
                for (int a = 0; a < NM; ++a) s += Pe[a * n3 + i] * Pe[a * n3 + j];
                s *= D_inv[i] * D_inv[j];
                Qe[ci * nc + cj] = Qe[cj * nc + ci] = s;
            }
            double pos = gaps[e * m + i / 3] > 0 ? gaps[e * m + i / 3] : 0;
            Qe[ci * nc + ci] += (k2 * pos * pos + reg) * D_inv[i] * D_inv[i];
            double s = 0;
            for (int a = 0; a < NM; ++a) s += Pe[a * n3 + i] * ge[a];
            ce[ci] = s * D_inv[i];
            if (f0) g0[e * n3 + ci] = f0[e * n3 + i] / D_inv[i];
        }
        taus[e] = smoothing;
    }
    int64_t all_live = 1;
    for (int64_t e = 0; e < N; ++e) all_live &= n_live[e] == m;
    if (all_live) {
        rc = tg_socp_solve(N, m, Q, c, taus, tau_rel, f0 ? g0 : 0, max_newton, warm_budget,
                           socp_tols, g, z, tau_out, f_iters, force_status);
        if (rc != 0) goto done;
    } else {
        for (int64_t e = 0; e < N; ++e) {
            if (n_live[e] == 0) { /* nothing within the horizon: no forces */
                force_status[e] = 1;
                tau_out[e] = smoothing;
                f_iters[e] = 0;
                continue;
            }
            rc = tg_socp_solve(1, n_live[e], Q + (size_t)e * nn, c + (size_t)e * n3, taus + e,
                               tau_rel, f0 ? g0 + e * n3 : 0, max_newton, warm_budget,
                               socp_tols, g + e * n3, z + e * n3, tau_out + e, f_iters + e,
                               force_status + e);
            if (rc != 0) goto done;
        }
    }
    /* the force tangents (NativeForces.jvp), the predictions and the residuals */
    const double sk1 = sqrt(k1);
    for (int64_t e = 0; e < N; ++e) {
        const int64_t el = e / T, st = e % T;
        const double *Pe = P + (size_t)e * NM * n3, *dPe = dP + (size_t)e * k * NM * n3;
        const double *ge_w = pred + NM * e; /* the whitened reading */
        double *f = forces + e * n3, res[NM], Pf[NM];
        const int64_t *le = live + e * m, nc = 3 * n_live[e];
        int conv = force_status[e] == 1; /* a failed problem: zero forces, flagged */
        for (int pass = 0; pass < 2; ++pass) {
            for (int64_t i = 0; i < n3; ++i) f[i] = 0.0;
            for (int64_t ci = 0; ci < nc && conv; ++ci) {
                const int64_t i = 3 * le[ci / 3] + ci % 3;
                f[i] = g[e * n3 + ci] * D_inv[i];
            }
            for (int a = 0; a < NM; ++a) {
                double s = 0;
                for (int64_t i = 0; i < n3; ++i) s += Pe[a * n3 + i] * f[i];
                Pf[a] = s;
                res[a] = ge_w[a] - s;
            }
            for (int64_t i = 0; i < k * n3; ++i) u[i] = 0;
            if (!conv || k == 0 || nc == 0) break;
            /* rhs = D_inv [dP^T res - P^T (dP f) - dw f], dw = 2 k2 relu(gap) dgap per cone */
            for (int64_t t = 0; t < k; ++t) {
                const double *dPt = dPe + (size_t)t * NM * n3;
                double dPf[NM];
                for (int a = 0; a < NM; ++a) {
                    double s = 0;
                    for (int64_t i = 0; i < n3; ++i) s += dPt[a * n3 + i] * f[i];
                    dPf[a] = s;
                }
                for (int64_t ci = 0; ci < nc; ++ci) {
                    const int64_t i = 3 * le[ci / 3] + ci % 3;
                    double s = 0;
                    for (int a = 0; a < NM; ++a)
                        s += dPt[a * n3 + i] * res[a] - Pe[a * n3 + i] * dPf[a];
                    const int64_t b = e * m + i / 3;
                    double pos = gaps[b] > 0 ? gaps[b] : 0;
                    s -= 2 * k2 * pos * dsig[b * k + t] * f[i];
                    rhs[t * nc + ci] = s * D_inv[i];
                }
            }
            /* one elimination for the k tangents (compact), then spread to every contact */
            int64_t bad = tg_socp_sensitivity_multi(1, nc / 3, k, Q + (size_t)e * nn,
                                                    g + e * n3, z + e * n3, tau_out + e, rhs,
                                                    u);
            if (bad < 0) { rc = -1; goto done; }
            if (bad == 0) {
                for (int64_t t = k - 1; t >= 0; --t)
                    for (int64_t ci = nc - 1; ci >= 0; --ci) {
                        /* in place, last entries first: a target is never below its
                         * source, nor a source still to be read */
                        const double v = u[t * nc + ci];
                        u[t * nc + ci] = 0.0;
                        u[t * n3 + 3 * le[ci / 3] + ci % 3] = v;
                    }
                break;
            }
            conv = 0; /* no derivatives: flagged as a numerical failure */
            force_status[e] = -1;
        }
        double *r_el = residual + el * R, *J_el = J + el * R * k;
        for (int a = 0; a < NM; ++a) {
            const int64_t row = st * NM + a;
            r_el[row] = res[a];
            pred[NM * e + a] = Pf[a];
            for (int64_t t = 0; t < k; ++t) {
                const double *dPt = dPe + (size_t)t * NM * n3;
                double s = 0;
                for (int64_t i = 0; i < n3; ++i)
                    s += dPt[a * n3 + i] * f[i] + Pe[a * n3 + i] * u[t * n3 + i] * D_inv[i];
                J_el[row * k + t] = -s;
            }
        }
        for (int64_t q = 0; q < m; ++q) {
            const int64_t b = e * m + q, row = T * NM + st * m + q;
            const double gap = gaps[b];
            r_el[row] = gap < 0 ? -sk1 * gap : 0;
            for (int64_t t = 0; t < k; ++t) J_el[row * k + t] = gap < 0 ? -sk1 * dsig[b * k + t] : 0;
        }
        for (int64_t i = 0; i < n3; ++i) f[i] *= act[e * m + i / 3]; /* the forces seen */
    }
    rc = 0;
done:
    free(work);
    free(iwork);
    free(gd_res);
    free(u);
    free(act);
    free(live);
    return rc;
}

/* ---- the Gauss-Newton estimator for a PlanarGraspOffset, all in C ----
 * The compiled twin of GaussNewtonEstimator.solve (torchgpe/estimation/estimator.py) for
 * the model above with the 3-DoF planar grasp offset: the same Levenberg-Marquardt with
 * Nielsen's damping, damping candidates, the box trust region, projected bounds,
 * dropped starts and stopping rules, step for step. */

/* Hamilton product a * b (w, x, y, z) */
static void qmul(const double *a, const double *b, double *o) {
    o[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
    o[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
    o[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1];
    o[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0];
}

/* a * b and its 3 tangents along db (3 x 7), a fixed (pose_compose_tangent; b's quaternion
 * is unit and its tangents orthogonal to it) */
static void compose_tangent(const double *a, const double *b, const double *db, double *o,
                            double *dout) {
    double Ra[9], qa[4], amax = 0, na = 0;
    for (int i = 0; i < 4; ++i) amax = fabs(a[3 + i]) > amax ? fabs(a[3 + i]) : amax;
    for (int i = 0; i < 4; ++i) na += (a[3 + i] / amax) * (a[3 + i] / amax);
    na = sqrt(na) * amax;
    for (int i = 0; i < 4; ++i) qa[i] = (a[3 + i] / amax) / (na / amax);
    rotation(a + 3, Ra);
    for (int r = 0; r < 3; ++r)
        o[r] = a[r] + Ra[3 * r] * b[0] + Ra[3 * r + 1] * b[1] + Ra[3 * r + 2] * b[2];
    qmul(qa, b + 3, o + 3);
    for (int t = 0; t < 3; ++t) {
        const double *d = db + 7 * t;
        double *D = dout + 7 * t;
        for (int r = 0; r < 3; ++r)
            D[r] = Ra[3 * r] * d[0] + Ra[3 * r + 1] * d[1] + Ra[3 * r + 2] * d[2];
        qmul(qa, d + 3, D + 3);
    }
}

/* PlanarGraspOffset.linearize, then pose_compose_tangent with the frame pose */
static void planar_pose(const double *nominal, int axis, const double *xi, const double *frame,
                        double *X, double *dX) {
    int a0 = axis == 0 ? 1 : 0, a1 = axis == 2 ? 1 : 2;
    double off[7] = {0, 0, 0, cos(0.5 * xi[2]), 0, 0, 0}, doff[21], pose[7], dpose[21];
    off[a0] = xi[0];
    off[a1] = xi[1];
    off[4 + axis] = sin(0.5 * xi[2]);
    memset(doff, 0, sizeof(doff));
    doff[a0] = 1.0;
    doff[7 + a1] = 1.0;
    doff[14 + 3] = -0.5 * sin(0.5 * xi[2]);
    doff[14 + 4 + axis] = 0.5 * cos(0.5 * xi[2]);
    compose_tangent(nominal, off, doff, pose, dpose);
    compose_tangent(frame, pose, dpose, X, dX);
}

/* x = A^-1 b for a small n x n system (Gaussian elimination, partial pivoting) */
static void small_solve(const double *A_in, const double *b, int n, double *x) {
    double A[16 * 17];
    for (int i = 0; i < n; ++i) {
        for (int j = 0; j < n; ++j) A[i * (n + 1) + j] = A_in[i * n + j];
        A[i * (n + 1) + n] = b[i];
    }
    for (int c = 0; c < n; ++c) {
        int p = c;
        for (int i = c + 1; i < n; ++i)
            if (fabs(A[i * (n + 1) + c]) > fabs(A[p * (n + 1) + c])) p = i;
        if (p != c)
            for (int j = 0; j <= n; ++j) {
                double t = A[c * (n + 1) + j];
                A[c * (n + 1) + j] = A[p * (n + 1) + j];
                A[p * (n + 1) + j] = t;
            }
        for (int i = c + 1; i < n; ++i) {
            double f = A[i * (n + 1) + c] / A[c * (n + 1) + c];
            for (int j = c; j <= n; ++j) A[i * (n + 1) + j] -= f * A[c * (n + 1) + j];
        }
    }
    for (int i = n - 1; i >= 0; --i) {
        double s = A[i * (n + 1) + n];
        for (int j = i + 1; j < n; ++j) s -= A[i * (n + 1) + j] * x[j];
        x[i] = s / A[i * (n + 1) + i];
    }
}

/* model evaluation of a set of trials: compacted copies in, tg_wrist_model_linearize */
typedef struct {
    int64_t T, m_i, n_i, m_j, n_j, nthreads, max_newton, warm_budget;
    const double *gd_prm, *V_i, *p_i, *c_i, *Xj, *V_j, *p_j, *c_j, *W, *D_inv, *socp_tols;
    double deg2, reg, smoothing, tau_rel, k1, k2, horizon;
    const int64_t *piece_j;
} model_t;

static int64_t evaluate(const model_t *M, int64_t Et, const double *X, const double *dX,
                        const double *x0, const double *S, const double *gamma,
                        const double *f0, double *res, double *J, double *forces, double *pred,
                        double *gaps, double *normals, int64_t *gd_status, int64_t *f_status) {
    return tg_wrist_model_linearize(Et, M->T, 3, M->nthreads, M->gd_prm, X, dX, M->m_i, M->n_i,
                                    M->V_i, M->p_i, M->c_i, M->Xj, M->m_j, M->n_j, M->V_j,
                                    M->p_j, M->c_j, M->deg2, x0, S, gamma, M->W, M->D_inv,
                                    M->reg, M->smoothing, M->tau_rel, M->max_newton,
                                    M->warm_budget, M->socp_tols, f0, M->k1, M->k2,
                                    M->horizon, M->piece_j, res, J,
                                    forces, pred, gaps, normals, gd_status, f_status);
}

/* A Gaussian prior's cost 1/2 |U (x - mu)|^2 (terms.PriorTerm), and with g, UtU (x - mu). */
static double prior_cost(const double *U, const double *UtU, const double *mu, const double *x,
                         double *g) {
    double d[3] = {x[0] - mu[0], x[1] - mu[1], x[2] - mu[2]}, c = 0;
    for (int a = 0; a < 3; ++a) {
        double u = U[3 * a] * d[0] + U[3 * a + 1] * d[1] + U[3 * a + 2] * d[2];
        c += u * u;
        if (g) g[a] = UtU[3 * a] * d[0] + UtU[3 * a + 1] * d[1] + UtU[3 * a + 2] * d[2];
    }
    return 0.5 * c;
}

/* Levenberg-Marquardt over E = P S elements (S starts per problem), xi (E, 3) in/out.
 * Frames F, sensor poses S_ and readings G are per problem (P, T, .). The state at the end
 * (residuals, cost, forces, predictions, gaps, normals, converged) is written to the out_*
 * arrays, with the iterations and done & ~dropped per element; a failed force solve makes
 * its element's state unconverged (untrusted), as in the Python loop. prior_mean (P, 3)
 * and prior_U (3, 3), or NULL: a PriorTerm, whose cost, J^T J and J^T r join the model's
 * (the residuals written out are the model's only). Returns 0, or -1 where a workspace
 * could not be allocated. */
int64_t tg_planar_wrist_lm(
    int64_t P, int64_t S, int64_t T, int64_t nthreads, const double *gd_prm,
    int64_t m_i, int64_t n_i, const double *V_i, const double *p_i, const double *c_i,
    const double *Xj, int64_t m_j, int64_t n_j, const double *V_j, const double *p_j,
    const double *c_j, double deg2, const double *nominal, int64_t axis, const double *F,
    const double *S_, const double *G, const double *W, const double *D_inv, double reg,
    double smoothing, double tau_rel, int64_t max_newton, int64_t warm_budget,
    const double *socp_tols, double k1, double k2, double horizon, const int64_t *piece_j,
    int64_t max_iterations,
    double tol,
    double step_tol, double damping, int64_t C, const double *factors, const double *max_step,
    const double *lower, const double *upper, int64_t drop_starts, double lambda_max,
    const double *prior_mean, const double *prior_U, double *xi, double *o_res, double *o_cost, double *o_forces, double *o_pred,
    double *o_gaps, double *o_normals, int64_t *o_conv, int64_t *o_iters, int64_t *o_done,
    double *o_J) {
    enum { n = 3 };
    const int64_t E = P * S, m = m_i * m_j, R = T * (NM + m), EC = E * C;
    model_t M = {T, m_i, n_i, m_j, n_j, nthreads, max_newton, warm_budget, gd_prm, V_i, p_i,
                 c_i, Xj, V_j, p_j, c_j, W, D_inv, socp_tols, deg2, reg, smoothing, tau_rel,
                 k1, k2, horizon, piece_j};
    const int64_t per_x = T * 7, per_dx = T * 21, per_f = T * 3 * m, per_nrm = T * m * 3;
    /* per-element state and per-trial scratch */
    size_t sz = (size_t)E * (R * n + 4 + n + n * n) + (size_t)EC * (per_x + per_dx + per_nrm + per_f +
                T * 7 + T * NM + R + R * n + per_f + T * NM + T * m + per_nrm + 3 * n + 4);
    double *work = (double *)malloc(sizeof(double) * (sz + 1));
    int64_t *iw = (int64_t *)malloc(sizeof(int64_t) * (size_t)(EC * (T * m + T + 2) + E * 4 + 1));
    if (!work || !iw) {
        free(work);
        free(iw);
        return -1;
    }
    double *J = work, *lam = J + E * R * n, *nu = lam + E, *gain = nu + E, *cost = gain + E;
    double *Jtr_all = cost + E, *JtJs = Jtr_all + E * n;
    double *tX = JtJs + E * n * n, *tdX = tX + EC * per_x, *tx0 = tdX + EC * per_dx;
    double *tf0 = tx0 + EC * per_nrm, *tS = tf0 + EC * per_f, *tG = tS + EC * T * 7;
    double *t_res = tG + EC * T * NM, *t_J = t_res + EC * R, *t_f = t_J + EC * R * n;
    double *t_pred = t_f + EC * per_f, *t_gaps = t_pred + EC * T * NM;
    double *t_nrm = t_gaps + EC * T * m, *steps = t_nrm + EC * per_nrm, *t_cost = steps + EC * n;
    int64_t *t_gds = iw, *t_fs = t_gds + EC * T * m, *t_idx = t_fs + EC * T;
    int64_t *t_conv = t_idx + EC, *done = t_conv + EC, *dropped = done + E;
    int64_t rc = 0;
    double UtU[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    if (prior_mean)
        for (int a = 0; a < 3; ++a)
            for (int b = 0; b < 3; ++b)
                for (int r = 0; r < 3; ++r) UtU[3 * a + b] += prior_U[3 * r + a] * prior_U[3 * r + b];
    /* the starts' first evaluation (no warm start) */
    for (int64_t e = 0; e < E; ++e) {
        const int64_t p = e / S;
        for (int64_t t = 0; t < T; ++t)
            planar_pose(nominal, (int)axis, xi + n * e, F + (p * T + t) * 7,
                        tX + (e * T + t) * 7, tdX + (e * T + t) * 21);
        memcpy(tS + e * T * 7, S_ + p * T * 7, sizeof(double) * (size_t)(T * 7));
        memcpy(tG + e * T * NM, G + p * T * NM, sizeof(double) * (size_t)(T * NM));
    }
    rc = evaluate(&M, E, tX, tdX, 0, tS, tG, 0, o_res, J, o_forces, o_pred, o_gaps, o_normals,
                  t_gds, t_fs);
    if (rc != 0) goto fail;
    for (int64_t e = 0; e < E; ++e) {
        double c = 0;
        for (int64_t r = 0; r < R; ++r) c += o_res[e * R + r] * o_res[e * R + r];
        o_cost[e] = 0.5 * c;
        if (prior_mean) o_cost[e] += prior_cost(prior_U, UtU, prior_mean + 3 * (e / S), xi + n * e, 0);
        int ok = 1; /* every contact feature and every force solve (a failure: flagged) */
        for (int64_t q = 0; q < T * m; ++q) ok &= t_gds[e * T * m + q] == 0;
        for (int64_t t = 0; t < T; ++t) ok &= t_fs[e * T + t] == 1;
        o_conv[e] = ok;
        lam[e] = damping;
        nu[e] = 2.0;
        done[e] = dropped[e] = 0;
        o_iters[e] = 0;
    }
    if (rc != 0) goto fail;
    double max_factor = factors[0];
    for (int64_t c = 1; c < C; ++c) if (factors[c] > max_factor) max_factor = factors[c];
    for (int64_t it = 0; it < max_iterations; ++it) {
        /* normal equations, steps per candidate, the model's remaining gain */
        for (int64_t e = 0; e < E; ++e) {
            double *JtJ = JtJs + e * n * n, Jtr[n], D[n], Dmax = 0;
            const double *Je = J + e * R * n, *re = o_res + e * R;
            for (int a = 0; a < n; ++a) {
                double s = 0;
                for (int64_t r = 0; r < R; ++r) s += Je[r * n + a] * re[r];
                Jtr[a] = s;
                for (int b = 0; b < n; ++b) {
                    double q = 0;
                    for (int64_t r = 0; r < R; ++r) q += Je[r * n + a] * Je[r * n + b];
                    JtJ[a * n + b] = q;
                }
            }
            if (prior_mean) { /* the prior's rows: J^T J += U^T U, J^T r += U^T U (xi - mu) */
                double gp[n];
                prior_cost(prior_U, UtU, prior_mean + 3 * (e / S), xi + n * e, gp);
                for (int a = 0; a < n; ++a) {
                    Jtr[a] += gp[a];
                    for (int b = 0; b < n; ++b) JtJ[a * n + b] += UtU[a * n + b];
                }
            }
            for (int a = 0; a < n; ++a) {
                D[a] = JtJ[a * n + a] > 1e-30 ? JtJ[a * n + a] : 1e-30;
                if (D[a] > Dmax) Dmax = D[a];
            }
            for (int64_t c = 0; c < C; ++c) {
                double A[n * n];
                for (int a = 0; a < n * n; ++a) A[a] = JtJ[a];
                for (int a = 0; a < n; ++a)
                    A[a * n + a] += lam[e] * factors[c] * D[a] + 1e-14 * Dmax;
                double s[n];
                small_solve(A, Jtr, n, s);
                for (int a = 0; a < n; ++a) steps[(e * C + c) * n + a] = -s[a];
            }
            double A2[n * n], gn[n];
            for (int a = 0; a < n * n; ++a) A2[a] = JtJ[a];
            for (int a = 0; a < n; ++a) A2[a * n + a] += 1e-14 * D[a];
            small_solve(A2, Jtr, n, gn);
            double gsum = 0;
            for (int a = 0; a < n; ++a) gsum += Jtr[a] * gn[a];
            gain[e] = 0.5 * gsum;
            for (int a = 0; a < n; ++a) Jtr_all[e * n + a] = Jtr[a];
            if (!done[e] && gain[e] <= tol * o_cost[e] && o_conv[e]) done[e] = 1;
        }
        if (drop_starts && S > 1) {
            for (int64_t p = 0; p < P; ++p) {
                double best = INFINITY;
                for (int64_t s = 0; s < S; ++s) {
                    int64_t e = p * S + s;
                    if (done[e] && !dropped[e] && o_conv[e] && o_cost[e] < best) best = o_cost[e];
                }
                for (int64_t s = 0; s < S; ++s) {
                    int64_t e = p * S + s;
                    if (!done[e] && o_conv[e] && o_cost[e] - gain[e] > best * (1 + 1e-9)) {
                        dropped[e] = 1;
                        done[e] = 1;
                    }
                }
            }
        }
        /* shape the steps; collect the active trials */
        int64_t Et = 0;
        for (int64_t e = 0; e < E; ++e) {
            for (int64_t c = 0; c < C; ++c) {
                double *st = steps + (e * C + c) * n;
                if (done[e]) for (int a = 0; a < n; ++a) st[a] = 0;
                if (max_step) {
                    double ratio = 0;
                    for (int a = 0; a < n; ++a)
                        if (fabs(st[a]) / max_step[a] > ratio) ratio = fabs(st[a]) / max_step[a];
                    if (ratio > 1)
                        for (int a = 0; a < n; ++a) st[a] /= ratio;
                }
                if (lower)
                    for (int a = 0; a < n; ++a) {
                        double v = xi[e * n + a] + st[a];
                        v = v < lower[a] ? lower[a] : (v > upper[a] ? upper[a] : v);
                        st[a] = v - xi[e * n + a];
                    }
                if (done[e]) continue;
                const int64_t p = e / S, k = Et++;
                t_idx[k] = e * C + c;
                double xt[n];
                for (int a = 0; a < n; ++a) xt[a] = xi[e * n + a] + st[a];
                for (int64_t t = 0; t < T; ++t)
                    planar_pose(nominal, (int)axis, xt, F + (p * T + t) * 7,
                                tX + (k * T + t) * 7, tdX + (k * T + t) * 21);
                memcpy(tS + k * T * 7, S_ + p * T * 7, sizeof(double) * (size_t)(T * 7));
                memcpy(tG + k * T * NM, G + p * T * NM, sizeof(double) * (size_t)(T * NM));
                memcpy(tx0 + k * per_nrm, o_normals + e * per_nrm, sizeof(double) * (size_t)per_nrm);
                memcpy(tf0 + k * per_f, o_forces + e * per_f, sizeof(double) * (size_t)per_f);
            }
        }
        if (Et > 0) {
            rc = evaluate(&M, Et, tX, tdX, tx0, tS, tG, tf0, t_res, t_J, t_f, t_pred, t_gaps,
                          t_nrm, t_gds, t_fs);
            if (rc != 0) goto fail;
        }
        for (int64_t k = 0; k < Et; ++k) {
            double c = 0;
            for (int64_t r = 0; r < R; ++r) c += t_res[k * R + r] * t_res[k * R + r];
            t_cost[k] = 0.5 * c;
            if (prior_mean) {
                const int64_t e = t_idx[k] / C;
                double xt[n];
                for (int a = 0; a < n; ++a) xt[a] = xi[e * n + a] + steps[t_idx[k] * n + a];
                t_cost[k] += prior_cost(prior_U, UtU, prior_mean + 3 * (e / S), xt, 0);
            }
            int ok = 1;
            for (int64_t q = 0; q < T * m; ++q) ok &= t_gds[k * T * m + q] == 0;
            for (int64_t t = 0; t < T; ++t) ok &= t_fs[k * T + t] == 1;
            t_conv[k] = ok;
        }
        if (rc != 0) goto fail;
        /* pick the best accepted candidate per element; update */
        int64_t k = 0, all_done = 1;
        for (int64_t e = 0; e < E; ++e) {
            const double *JtJ = JtJs + e * n * n, *Jtr = Jtr_all + e * n;
            const double trusted = o_conv[e] ? o_cost[e] : INFINITY;
            int64_t pick = -1, first = k;
            double best = INFINITY, pick_pred = 0, pick_act = 0;
            for (int64_t c = 0; c < C; ++c) {
                if (done[e]) continue;
                const int64_t kk = k++;
                const double *st = steps + (e * C + c) * n;
                double pr = 0, q = 0;
                for (int a = 0; a < n; ++a) {
                    pr -= st[a] * Jtr[a];
                    double Js = 0;
                    for (int b = 0; b < n; ++b) Js += JtJ[a * n + b] * st[b];
                    q += st[a] * Js;
                }
                pr -= 0.5 * q;
                double act = trusted - t_cost[kk];
                int ok = act > 0 && isfinite(t_cost[kk]) && t_conv[kk];
                if (ok && t_cost[kk] < best) {
                    best = t_cost[kk];
                    pick = c;
                    pick_pred = pr;
                    pick_act = act;
                }
            }
            const int accept = pick >= 0;
            const int64_t pc = accept ? pick : 0;
            const double *st = steps + (e * C + pc) * n;
            if (accept) {
                double rho = pick_act / (pick_pred > 1e-300 ? pick_pred : 1e-300);
                double t3 = 2 * rho - 1, shrink = 1 - t3 * t3 * t3;
                if (shrink < 1.0 / 3) shrink = 1.0 / 3;
                lam[e] = lam[e] * factors[pick] * shrink;
                nu[e] = 2.0;
            } else if (!done[e]) {
                lam[e] = lam[e] * max_factor * nu[e];
                nu[e] = 2 * nu[e];
            }
            lam[e] = lam[e] < 1e-12 ? 1e-12 : (lam[e] > lambda_max ? lambda_max : lam[e]);
            const int small = accept && pick_act <= tol * o_cost[e];
            double smax = 0;
            for (int a = 0; a < n; ++a) if (fabs(st[a]) > smax) smax = fabs(st[a]);
            if (accept) {
                const int64_t kk = first + pick;
                for (int a = 0; a < n; ++a) xi[e * n + a] += st[a];
                memcpy(o_res + e * R, t_res + kk * R, sizeof(double) * (size_t)R);
                memcpy(J + e * R * n, t_J + kk * R * n, sizeof(double) * (size_t)(R * n));
                memcpy(o_forces + e * per_f, t_f + kk * per_f, sizeof(double) * (size_t)per_f);
                memcpy(o_pred + e * T * NM, t_pred + kk * T * NM, sizeof(double) * (size_t)(T * NM));
                memcpy(o_gaps + e * T * m, t_gaps + kk * T * m, sizeof(double) * (size_t)(T * m));
                memcpy(o_normals + e * per_nrm, t_nrm + kk * per_nrm,
                       sizeof(double) * (size_t)per_nrm);
                o_cost[e] = t_cost[kk];
                o_conv[e] = t_conv[kk];
            }
            if (!done[e]) o_iters[e] += 1;
            if (small || smax <= step_tol || lam[e] >= lambda_max) done[e] = 1;
            all_done &= done[e] != 0;
        }
        if (all_done) break;
    }
    for (int64_t e = 0; e < E; ++e) o_done[e] = done[e] && !dropped[e];
    /* the model's residual Jacobian at every start's final xi (its covariance's), or NULL */
    if (o_J) memcpy(o_J, J, sizeof(double) * (size_t)(E * R * n));
    free(work);
    free(iw);
    return 0;
fail:
    free(work);
    free(iw);
    return rc;
}

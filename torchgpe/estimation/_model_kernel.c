/* The estimator's lean Jacobian in one call (CPU, float64): a held object posed by X
 * (with k tangents dX), its growth distance to a posed environment (tg_gd_posed), a
 * built-in sensor read through the wrench at one frame (reading = A w: a wrist
 * force/torque sensor, A = I, or joint torques, A = -J^T blockdiag(R, R)), the native
 * contact-force solve (tg_socp_solve) and its implicit tangents (tg_socp_sensitivity),
 * the residuals of eq. 11 and their Jacobian; then the Levenberg-Marquardt estimator over
 * it for a PoseOffset. It is the compiled twin of ContactModel.linearize and
 * GaussNewtonEstimator.solve (torchgpe/estimation/model.py, _lm.py), the references it is
 * tested against; every formula below has its PyTorch original named next to it. Plain
 * C99, no Python headers; its interface is declared in ../_ckernels.h; built at install
 * time (setup.py).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "../_ckernels.h"

#define NW 6 /* the rows of a wrench */
#define MAXK 64 /* tangents of one contact on the stack */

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

/* P <- W P for the (nr, cols) matrix P, W (nr, nr) or NULL */
static void whiten(const double *W, int64_t nr, double *P, int64_t cols, double *tmp) {
    if (!W) return;
    for (int64_t j = 0; j < cols; ++j) {
        for (int64_t a = 0; a < nr; ++a) {
            double s = 0;
            for (int64_t b = 0; b < nr; ++b) s += W[a * nr + b] * P[b * cols + j];
            tmp[a] = s;
        }
        for (int64_t a = 0; a < nr; ++a) P[a * cols + j] = tmp[a];
    }
}

/* out (nr, cols) = A (nr, 6) Pw (6, cols), or a copy of Pw where A is NULL (nr = 6) */
static void read_out(const double *A, int64_t nr, const double *Pw, int64_t cols, double *out) {
    if (!A) {
        memcpy(out, Pw, sizeof(double) * (size_t)(NW * cols));
        return;
    }
    for (int64_t a = 0; a < nr; ++a)
        for (int64_t j = 0; j < cols; ++j) {
            double s = 0;
            for (int b = 0; b < NW; ++b) s += A[a * NW + b] * Pw[b * cols + j];
            out[a * cols + j] = s;
        }
}

static void mv3(const double *R, const double *x, double *y) {
    for (int a = 0; a < 3; ++a) y[a] = R[3 * a] * x[0] + R[3 * a + 1] * x[1] + R[3 * a + 2] * x[2];
}

/* A contact's weight at gap g (model.contact_activity) and its derivative (*da): 1 up to
 * horizon / 2, a quintic smoothstep to 0 at the horizon; 1 for an infinite horizon */
static double activity(double gap, double horizon, double *da) {
    *da = 0.0;
    if (!isfinite(horizon)) return 1.0;
    double uu = (horizon - gap) / (0.5 * horizon);
    uu = uu < 0 ? 0 : (uu > 1 ? 1 : uu);
    *da = (-2.0 / horizon) * 30.0 * (uu * (1.0 - uu)) * (uu * (1.0 - uu));
    return uu * uu * uu * (10.0 + uu * (-15.0 + 6.0 * uu));
}

/* ContactModel.linearize in one call: E elements (starts of problems) of T steps each;
 * m = m_i m_j contacts (m_j slots where the model maps pieces, piece_j); nr readings per
 * step; R = T (nr + m) residuals. Inputs: object poses X (E T, 7) and their k tangents dX
 * (E T, k, 7); x0 (E T m, 3) initial normals or NULL; the steps' sensor data (tg_steps_t,
 * per E T step); f0 (E T, 3m) warm start or NULL. Outputs (tg_model_out_t): residual (E,
 * R), jacobian (E, R, k), forces (E T, 3m), the whitened predictions (E T, nr), gaps (E T,
 * m), normals (E T m, 3), the growth distances' status (E T m) and the force solves' (E
 * T), SolverStatus codes; a step whose solve failed, or whose sensitivity system is
 * singular, has zero forces and tangents. Returns 0, or -1 where a workspace could not be
 * allocated (or k exceeds MAXK, or readout is NULL with nr != 6). */
int64_t tg_model_linearize(const tg_model_t *M, int64_t E, int64_t T, int64_t k,
                           const double *X, const double *dX, const double *x0,
                           const tg_steps_t *D, const double *f0, const tg_model_out_t *O) {
    const int64_t m_i = M->m_i, m_j = M->m_j, nr = M->num_readings;
    const int64_t m = m_i * m_j, n3 = 3 * m, N = E * T, Bp = N * m, R = T * (nr + m);
    const size_t nn = (size_t)n3 * n3;
    const double *S = D->wrench_pose, *A = D->readout, *Phi = D->feature_pose;
    const double *gamma = D->readings, *W = M->whitener, *D_inv = M->cone_inverse;
    const double horizon = M->horizon, k1 = M->k1, k2 = M->k2;
    double *residual = O->residual, *J = O->jacobian, *forces = O->forces;
    double *pred = O->predictions, *gaps = O->gaps, *normals = O->normals;
    int64_t *gd_status = O->gd_status, *force_status = O->force_status;
    if (k > MAXK || (!A && nr != NW)) return -1;
    /* workspace */
    size_t sz = (size_t)Bp * (1 + 3 + 3 + 3 + k + 3 * k + 3 * k) + (size_t)N * (nr * n3)
                + (size_t)N * k * nr * n3 + (size_t)N * (nn + 4 * n3 + 2) + (size_t)k * n3
                + 64 + 18 * (size_t)k + 4 * (size_t)(nr + NW) * (k + 1)
                + (size_t)NW * n3 * (k + 1);
    double *work = (double *)malloc(sizeof(double) * sz);
    int64_t *iwork = (int64_t *)malloc(sizeof(int64_t) * (size_t)(2 * Bp + N + 1));
    double *gd_res = (double *)malloc(sizeof(double) * (size_t)(Bp + 1));
    double *u = (double *)malloc(sizeof(double) * (size_t)(k * n3 + 1));
    double *act = (double *)malloc(sizeof(double) * (size_t)(Bp + 1)); /* contact activity */
    /* per step: the contacts with a non-zero activity (those the force solve sees; the
     * others' columns of P are zero, their forces and tangents none) and their count */
    int64_t *live = (int64_t *)malloc(sizeof(int64_t) * (size_t)(Bp + N + n3 + 1));
    int64_t rc = -1;
    if (!work || !iwork || !gd_res || !u || !act || !live) goto done;
    double *sigma = work, *point = sigma + Bp, *wi = point + 3 * Bp, *wj = wi + 3 * Bp;
    double *dsig = wj + 3 * Bp, *dx = dsig + Bp * k, *dpt = dx + 3 * Bp * k;
    double *P = dpt + 3 * Bp * k, *dP = P + (size_t)N * nr * n3;
    double *Q = dP + (size_t)N * k * nr * n3, *c = Q + (size_t)N * nn, *g = c + (size_t)N * n3;
    double *z = g + (size_t)N * n3, *g0 = z + (size_t)N * n3, *taus = g0 + (size_t)N * n3;
    double *tau_out = taus + N;
    double *rhs = tau_out + N, *tmp = rhs + (size_t)k * n3;
    double *C = tmp + 4 * (nr + NW) * (k + 1), *dC = C + 9;
    double *Pw = dC + 9 * k, *dPw = Pw + NW * n3; /* one step's wrench map */
    int64_t *gd_iters = iwork, *f_iters = iwork + Bp;
    int64_t *n_live = live + Bp, *full = n_live + N; /* full: compact -> full index */
    {
        const tg_gd_poses_t poses = {N, X, 7, M->pose_j, 0};
        const tg_gd_body_t body_i = {m_i, M->n_i, M->V_i, 0, M->p_i, M->c_i};
        const tg_gd_body_t body_j = {m_j, M->n_j, M->V_j, 0, M->p_j, M->c_j}; /* m_j slots */
        const tg_gd_tangents_t tangents = {k, dX, dsig, dx, dpt};
        const tg_gd_solution_t feats = {sigma, normals, point, wi, wj, gd_res, 0, gd_iters,
                                        gd_status};
        rc = tg_gd_posed_mapped_f64(M->nthreads, M->gd_params, &poses, &body_i, &body_j,
                                    M->deg2, x0, &tangents, &feats, M->piece_j, T);
    }
    if (rc != 0) goto done;
    /* the sensor map and its tangents (the sensors' linearize), the penalty weights, then
     * the force problem (NativeForces.forward) per step */
    for (int64_t e = 0; e < N; ++e) {
        double Rs[9], Rf[9], r[3], nf[3], dnf[3 * MAXK], v[3];
        rotation(S + 7 * e + 3, Rs);
        if (Phi) rotation(Phi + 7 * e + 3, Rf);
        double *Pe = P + (size_t)e * nr * n3, *dPe = dP + (size_t)e * k * nr * n3;
        for (int64_t q = 0; q < m; ++q) {
            const int64_t b = e * m + q;
            gaps[b] = sigma[b] - 1.0;
            /* the environment pushes the object along -normal; the features in the
             * world (feature_pose o .) */
            for (int a = 0; a < 3; ++a) nf[a] = -normals[3 * b + a];
            if (Phi) {
                mv3(Rf, nf, v);
                memcpy(nf, v, sizeof(v));
                mv3(Rf, point + 3 * b, r);
                for (int a = 0; a < 3; ++a) r[a] += Phi[7 * e + a] - S[7 * e + a];
            } else {
                for (int a = 0; a < 3; ++a) r[a] = point[3 * b + a] - S[7 * e + a];
            }
            for (int64_t t = 0; t < k; ++t) {
                for (int a = 0; a < 3; ++a) v[a] = -dx[3 * (b * k + t) + a];
                if (Phi) mv3(Rf, v, dnf + 3 * t);
                else memcpy(dnf + 3 * t, v, sizeof(v));
            }
            frame(nf, dnf, k, C, dC);
            wrench(Rs, r, C, Pw + 3 * q, n3);
            for (int64_t t = 0; t < k; ++t) {
                /* dP_k = -[Rs^T dC; Rs^T (dr x C + r x dC)] */
                double *dPt = dPw + (size_t)t * NW * n3 + 3 * q, dr[3];
                if (Phi) mv3(Rf, dpt + 3 * (b * k + t), dr);
                else memcpy(dr, dpt + 3 * (b * k + t), sizeof(dr));
                const double *Dt = dC + 9 * t;
                for (int col = 0; col < 3; ++col) {
                    double cv[3] = {C[col], C[3 + col], C[6 + col]};
                    double dv[3] = {Dt[col], Dt[3 + col], Dt[6 + col]};
                    double w[3] = {dr[1] * cv[2] - dr[2] * cv[1] + r[1] * dv[2] - r[2] * dv[1],
                                   dr[2] * cv[0] - dr[0] * cv[2] + r[2] * dv[0] - r[0] * dv[2],
                                   dr[0] * cv[1] - dr[1] * cv[0] + r[0] * dv[1] - r[1] * dv[0]};
                    for (int a = 0; a < 3; ++a) {
                        dPt[a * n3 + col] = -(Rs[a] * dv[0] + Rs[3 + a] * dv[1] + Rs[6 + a] * dv[2]);
                        dPt[(3 + a) * n3 + col] =
                            -(Rs[a] * w[0] + Rs[3 + a] * w[1] + Rs[6 + a] * w[2]);
                    }
                }
            }
        }
        /* the readings through the wrench (JointTorqueSensor.linearize: A P_w, A dP_w) */
        const double *Ae = A ? A + (size_t)e * nr * NW : 0;
        read_out(Ae, nr, Pw, n3, Pe);
        for (int64_t t = 0; t < k; ++t)
            read_out(Ae, nr, dPw + (size_t)t * NW * n3, n3, dPe + (size_t)t * nr * n3);
        /* the contacts' activity (model.contact_activity): P A, dP A + P dA */
        for (int64_t q = 0; q < m; ++q) {
            const int64_t b = e * m + q;
            double dac;
            const double ac = activity(gaps[b], horizon, &dac);
            act[b] = ac;
            if (ac != 1.0 || dac != 0.0) {
                for (int64_t t = 0; t < k; ++t) {
                    double *dPt = dPe + (size_t)t * nr * n3 + 3 * q;
                    const double da = dac * dsig[b * k + t];
                    for (int64_t a = 0; a < nr; ++a)
                        for (int col = 0; col < 3; ++col)
                            dPt[a * n3 + col] = ac * dPt[a * n3 + col] + da * Pe[a * n3 + 3 * q + col];
                }
                for (int64_t a = 0; a < nr; ++a)
                    for (int col = 0; col < 3; ++col) Pe[a * n3 + 3 * q + col] *= ac;
            }
        }
        whiten(W, nr, Pe, n3, tmp);
        for (int64_t t = 0; t < k; ++t) whiten(W, nr, dPe + (size_t)t * nr * n3, n3, tmp);
        for (int64_t a = 0; a < nr; ++a) {
            double s = 0;
            if (W)
                for (int64_t b2 = 0; b2 < nr; ++b2) s += W[a * nr + b2] * gamma[nr * e + b2];
            else
                s = gamma[nr * e + a];
            pred[nr * e + a] = s; /* the whitened reading, for now */
        }
        const double *ge = pred + nr * e;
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
                for (int64_t a = 0; a < nr; ++a) s += Pe[a * n3 + i] * Pe[a * n3 + j];
                s *= D_inv[i] * D_inv[j];
                Qe[ci * nc + cj] = Qe[cj * nc + ci] = s;
            }
            double pos = gaps[e * m + i / 3] > 0 ? gaps[e * m + i / 3] : 0;
            Qe[ci * nc + ci] += (k2 * pos * pos + M->regularization) * D_inv[i] * D_inv[i];
            double s = 0;
            for (int64_t a = 0; a < nr; ++a) s += Pe[a * n3 + i] * ge[a];
            ce[ci] = s * D_inv[i];
            if (f0) g0[e * n3 + ci] = f0[e * n3 + i] / D_inv[i];
        }
        taus[e] = M->smoothing;
    }
    int64_t all_live = 1;
    for (int64_t e = 0; e < N; ++e) all_live &= n_live[e] == m;
    if (all_live) {
        rc = tg_socp_solve(N, m, Q, c, taus, M->tau_rel, f0 ? g0 : 0, M->max_newton,
                           M->warm_budget, M->socp_tols, g, z, tau_out, f_iters, force_status);
        if (rc != 0) goto done;
    } else {
        for (int64_t e = 0; e < N; ++e) {
            if (n_live[e] == 0) { /* nothing within the horizon: no forces */
                force_status[e] = TG_CONVERGED;
                tau_out[e] = M->smoothing;
                f_iters[e] = 0;
                continue;
            }
            rc = tg_socp_solve(1, n_live[e], Q + (size_t)e * nn, c + (size_t)e * n3, taus + e,
                               M->tau_rel, f0 ? g0 + e * n3 : 0, M->max_newton,
                               M->warm_budget, M->socp_tols, g + e * n3, z + e * n3,
                               tau_out + e, f_iters + e, force_status + e);
            if (rc != 0) goto done;
        }
    }
    /* the force tangents (NativeForces.jvp), the predictions and the residuals */
    const double sk1 = sqrt(k1);
    double *res = tmp, *Pf = tmp + nr, *dPf = tmp + 2 * nr;
    for (int64_t e = 0; e < N; ++e) {
        const int64_t el = e / T, st = e % T;
        const double *Pe = P + (size_t)e * nr * n3, *dPe = dP + (size_t)e * k * nr * n3;
        const double *ge_w = pred + nr * e; /* the whitened reading */
        double *f = forces + e * n3;
        const int64_t *le = live + e * m, nc = 3 * n_live[e];
        int conv = force_status[e] == TG_CONVERGED; /* a failed problem: zero forces */
        for (int pass = 0; pass < 2; ++pass) {
            for (int64_t i = 0; i < n3; ++i) f[i] = 0.0;
            for (int64_t ci = 0; ci < nc && conv; ++ci) {
                const int64_t i = 3 * le[ci / 3] + ci % 3;
                f[i] = g[e * n3 + ci] * D_inv[i];
            }
            for (int64_t a = 0; a < nr; ++a) {
                double s = 0;
                for (int64_t i = 0; i < n3; ++i) s += Pe[a * n3 + i] * f[i];
                Pf[a] = s;
                res[a] = ge_w[a] - s;
            }
            for (int64_t i = 0; i < k * n3; ++i) u[i] = 0;
            if (!conv || k == 0 || nc == 0) break;
            /* rhs = D_inv [dP^T res - P^T (dP f) - dw f], dw = 2 k2 relu(gap) dgap per cone */
            for (int64_t t = 0; t < k; ++t) {
                const double *dPt = dPe + (size_t)t * nr * n3;
                for (int64_t a = 0; a < nr; ++a) {
                    double s = 0;
                    for (int64_t i = 0; i < n3; ++i) s += dPt[a * n3 + i] * f[i];
                    dPf[a] = s;
                }
                for (int64_t ci = 0; ci < nc; ++ci) {
                    const int64_t i = 3 * le[ci / 3] + ci % 3;
                    double s = 0;
                    for (int64_t a = 0; a < nr; ++a)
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
                        const double val = u[t * nc + ci];
                        u[t * nc + ci] = 0.0;
                        u[t * n3 + 3 * le[ci / 3] + ci % 3] = val;
                    }
                break;
            }
            conv = 0; /* no derivatives: flagged as a numerical failure */
            force_status[e] = TG_NUMERICAL_FAILURE;
        }
        double *r_el = residual + el * R, *J_el = J + el * R * k;
        for (int64_t a = 0; a < nr; ++a) {
            const int64_t row = st * nr + a;
            r_el[row] = res[a];
            pred[nr * e + a] = Pf[a];
            for (int64_t t = 0; t < k; ++t) {
                const double *dPt = dPe + (size_t)t * nr * n3;
                double s = 0;
                for (int64_t i = 0; i < n3; ++i)
                    s += dPt[a * n3 + i] * f[i] + Pe[a * n3 + i] * u[t * n3 + i] * D_inv[i];
                J_el[row * k + t] = -s;
            }
        }
        for (int64_t q = 0; q < m; ++q) {
            const int64_t b = e * m + q, row = T * nr + st * m + q;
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

/* ---- the Gauss-Newton estimator for a PoseOffset, all in C ----
 * The compiled twin of GaussNewtonEstimator.solve (torchgpe/estimation/estimator.py) for
 * the model above with a PoseOffset of n parameters: the same Levenberg-Marquardt with
 * Nielsen's damping, damping candidates, the box trust region, projected bounds,
 * dropped starts and stopping rules, step for step. */

/* Hamilton product a * b (w, x, y, z) */
static void qmul(const double *a, const double *b, double *o) {
    o[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
    o[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
    o[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1];
    o[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0];
}

/* a * b and its k tangents along db (k x 7), a fixed (pose_compose_tangent; b's quaternion
 * is unit and its tangents orthogonal to it) */
static void compose_tangent(const double *a, const double *b, const double *db, int k,
                            double *o, double *dout) {
    double Ra[9], qa[4], amax = 0, na = 0;
    for (int i = 0; i < 4; ++i) amax = fabs(a[3 + i]) > amax ? fabs(a[3 + i]) : amax;
    for (int i = 0; i < 4; ++i) na += (a[3 + i] / amax) * (a[3 + i] / amax);
    na = sqrt(na) * amax;
    for (int i = 0; i < 4; ++i) qa[i] = (a[3 + i] / amax) / (na / amax);
    rotation(a + 3, Ra);
    for (int r = 0; r < 3; ++r)
        o[r] = a[r] + Ra[3 * r] * b[0] + Ra[3 * r + 1] * b[1] + Ra[3 * r + 2] * b[2];
    qmul(qa, b + 3, o + 3);
    for (int t = 0; t < k; ++t) {
        const double *d = db + 7 * t;
        double *D = dout + 7 * t;
        for (int r = 0; r < 3; ++r)
            D[r] = Ra[3 * r] * d[0] + Ra[3 * r + 1] * d[1] + Ra[3 * r + 2] * d[2];
        qmul(qa, d + 3, D + 3);
    }
}

/* PoseOffset.linearize (the offset nominal o Trans(t) o Rot(exp(w)), [t; w] = basis xi,
 * basis (6, n) row-major), then pose_compose_tangent with the frame pose */
static void offset_pose(const double *nominal, const double *basis, int n, const double *xi,
                        const double *frame, double *X, double *dX) {
    double tw[6];
    for (int r = 0; r < 6; ++r) {
        double s = 0;
        for (int a = 0; a < n; ++a) s += basis[r * n + a] * xi[a];
        tw[r] = s;
    }
    const double *w = tw + 3, th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    double s, c, c2; /* sin(th/2)/th, cos(th/2), (ds/dth)/th (parameterization._exp_*) */
    if (th2 < 1e-6) {
        s = 0.5 - th2 / 48 + th2 * th2 / 3840;
        c = 1 - th2 / 8 + th2 * th2 / 384;
        c2 = -1.0 / 24 + th2 / 960;
    } else {
        const double th = sqrt(th2), h = 0.5 * th;
        s = sin(h) / th;
        c = cos(h);
        c2 = (h * c - sin(h)) / (th * th2);
    }
    double off[7] = {tw[0], tw[1], tw[2], c, s * w[0], s * w[1], s * w[2]};
    double doff[7 * TG_LM_MAX_PARAMETERS], pose[7], dpose[7 * TG_LM_MAX_PARAMETERS];
    for (int a = 0; a < n; ++a) {
        double *d = doff + 7 * a, bw[3] = {basis[3 * n + a], basis[4 * n + a], basis[5 * n + a]};
        for (int r = 0; r < 3; ++r) d[r] = basis[r * n + a];
        const double wb = w[0] * bw[0] + w[1] * bw[1] + w[2] * bw[2];
        d[3] = -0.5 * s * wb;
        for (int r = 0; r < 3; ++r) d[4 + r] = s * bw[r] + c2 * w[r] * wb;
    }
    compose_tangent(nominal, off, doff, n, pose, dpose);
    compose_tangent(frame, pose, dpose, n, X, dX);
}

/* x = A^-1 b for a small n x n system (Gaussian elimination, partial pivoting) */
static void small_solve(const double *A_in, const double *b, int n, double *x) {
    double A[TG_LM_MAX_PARAMETERS * (TG_LM_MAX_PARAMETERS + 1)];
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

/* A Gaussian prior's cost 1/2 |U (x - mu)|^2 (terms.PriorTerm), and with g, UtU (x - mu). */
static double prior_cost(const double *U, const double *UtU, const double *mu, const double *x,
                         int n, double *g) {
    double d[TG_LM_MAX_PARAMETERS], c = 0;
    for (int a = 0; a < n; ++a) d[a] = x[a] - mu[a];
    for (int a = 0; a < n; ++a) {
        double u = 0, v = 0;
        for (int b = 0; b < n; ++b) {
            u += U[n * a + b] * d[b];
            v += UtU[n * a + b] * d[b];
        }
        c += u * u;
        if (g) g[a] = v;
    }
    return 0.5 * c;
}

/* the per-step sensor data of trial k, copied from its problem p's */
typedef struct {
    int64_t T, nr;
    const tg_steps_t *src;
    double *S, *A, *Phi, *G;
} trial_steps_t;

static void copy_steps(const trial_steps_t *ts, int64_t k, int64_t p) {
    const int64_t T = ts->T, nr = ts->nr;
    memcpy(ts->S + k * T * 7, ts->src->wrench_pose + p * T * 7, sizeof(double) * (size_t)(T * 7));
    memcpy(ts->G + k * T * nr, ts->src->readings + p * T * nr, sizeof(double) * (size_t)(T * nr));
    if (ts->src->readout)
        memcpy(ts->A + k * T * nr * NW, ts->src->readout + p * T * nr * NW,
               sizeof(double) * (size_t)(T * nr * NW));
    if (ts->src->feature_pose)
        memcpy(ts->Phi + k * T * 7, ts->src->feature_pose + p * T * 7,
               sizeof(double) * (size_t)(T * 7));
}

/* The LM state per element (start) and the functions of one iteration, named and
 * ordered as estimation/_lm.py's: normal_equations, stop_and_drop, candidate_steps, (the
 * model at the trials), complete_step. */
typedef struct {
    int n;
    int64_t S, C, R;
    const tg_lm_options_t *opt;
    const double *UtU;
    double *xi, *res, *J, *cost, *lam, *nu, *gain, *Jtr, *JtJ, *D, *steps;
    int64_t *conv, *done, *dropped, *iters;
} lm_t;

/* J^T J, J^T r (the prior's rows joined), D = diag(J^T J) and the Gauss-Newton gain */
/* the coordinates of element e that a bound holds: at it, with the descent direction
 * -J^T r out of the box (the projected LM solves on the others only) */
static void held_coordinates(const lm_t *L, int64_t e, const double *Jtr, int *held) {
    const double *x = L->xi + L->n * e, *lo = L->opt->lower, *hi = L->opt->upper;
    for (int a = 0; a < L->n; ++a)
        held[a] = lo && ((x[a] <= lo[a] && Jtr[a] > 0) || (x[a] >= hi[a] && Jtr[a] < 0));
}

static void normal_equations(const lm_t *L, int64_t e) {
    const int n = L->n;
    const int64_t R = L->R;
    double *JtJ = L->JtJ + e * n * n, *Jtr = L->Jtr + e * n, *D = L->D + e * n;
    const double *Je = L->J + e * R * n, *re = L->res + e * R;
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
    if (L->opt->prior_mean) { /* the prior's rows: J^T J += U^T U, J^T r += U^T U (xi - mu) */
        double gp[TG_LM_MAX_PARAMETERS];
        prior_cost(L->opt->prior_sqrt_precision, L->UtU, L->opt->prior_mean + n * (e / L->S),
                   L->xi + n * e, n, gp);
        for (int a = 0; a < n; ++a) {
            Jtr[a] += gp[a];
            for (int b = 0; b < n; ++b) JtJ[a * n + b] += L->UtU[a * n + b];
        }
    }
    for (int a = 0; a < n; ++a) D[a] = JtJ[a * n + a] > 1e-30 ? JtJ[a * n + a] : 1e-30;
    /* the gain over the coordinates a bound does not hold (at a bound, with the descent
     * direction out of the box): what a projected step can still gain */
    double A[TG_LM_MAX_PARAMETERS * TG_LM_MAX_PARAMETERS], gn[TG_LM_MAX_PARAMETERS];
    double g[TG_LM_MAX_PARAMETERS];
    int held[TG_LM_MAX_PARAMETERS];
    held_coordinates(L, e, Jtr, held);
    for (int a = 0; a < n; ++a)
        for (int b = 0; b < n; ++b)
            A[a * n + b] = (held[a] || held[b]) ? (a == b ? 1.0 : 0.0) : JtJ[a * n + b];
    for (int a = 0; a < n; ++a) {
        if (!held[a]) A[a * n + a] += TG_LM_RIDGE * D[a];
        g[a] = held[a] ? 0.0 : Jtr[a];
    }
    small_solve(A, g, n, gn);
    double gsum = 0;
    for (int a = 0; a < n; ++a) gsum += g[a] * gn[a];
    L->gain[e] = 0.5 * gsum;
}

/* done once the model can gain at most tol relative; hopeless starts dropped (per
 * problem p of S starts) */
static void stop_and_drop(const lm_t *L, int64_t P) {
    const int64_t S = L->S;
    for (int64_t e = 0; e < P * S; ++e)
        if (!L->done[e] && L->gain[e] <= L->opt->tol * L->cost[e] && L->conv[e]) L->done[e] = 1;
    if (L->opt->target)
        for (int64_t e = 0; e < P * S; ++e)
            if (!L->done[e] && L->conv[e] && L->cost[e] - L->gain[e] > L->opt->target[e / S]) {
                L->dropped[e] = 1;
                L->done[e] = 1;
            }
    if (!L->opt->drop_starts || S <= 1) return;
    for (int64_t p = 0; p < P; ++p) {
        double best = INFINITY;
        for (int64_t s = 0; s < S; ++s) {
            const int64_t e = p * S + s;
            if (L->done[e] && !L->dropped[e] && L->conv[e] && L->cost[e] < best) best = L->cost[e];
        }
        for (int64_t s = 0; s < S; ++s) {
            const int64_t e = p * S + s;
            if (!L->done[e] && L->conv[e]
                && L->cost[e] - L->gain[e] > best * (1 + TG_LM_DROP_MARGIN)) {
                L->dropped[e] = 1;
                L->done[e] = 1;
            }
        }
    }
}

/* one damped step per candidate (C, n), zero where done, in the box trust region and
 * projected onto the bounds */
static void candidate_steps(const lm_t *L, int64_t e) {
    const int n = L->n;
    const tg_lm_options_t *opt = L->opt;
    const double *JtJ = L->JtJ + e * n * n, *Jtr = L->Jtr + e * n, *D = L->D + e * n;
    double Dmax = 0;
    for (int a = 0; a < n; ++a) if (D[a] > Dmax) Dmax = D[a];
    double A[TG_LM_MAX_PARAMETERS * TG_LM_MAX_PARAMETERS], st[TG_LM_MAX_PARAMETERS];
    double g[TG_LM_MAX_PARAMETERS];
    int held[TG_LM_MAX_PARAMETERS];
    held_coordinates(L, e, Jtr, held);
    for (int a = 0; a < n; ++a) g[a] = held[a] ? 0.0 : Jtr[a];
    for (int64_t c = 0; c < L->C; ++c) {
        double *out = L->steps + (e * L->C + c) * n;
        for (int a = 0; a < n; ++a)
            for (int b = 0; b < n; ++b)
                A[a * n + b] = (held[a] || held[b]) ? (a == b ? 1.0 : 0.0) : JtJ[a * n + b];
        for (int a = 0; a < n; ++a)
            if (!held[a]) A[a * n + a] += L->lam[e] * opt->factors[c] * D[a] + TG_LM_RIDGE * Dmax;
        small_solve(A, g, n, st);
        for (int a = 0; a < n; ++a) out[a] = L->done[e] ? 0.0 : -st[a];
        if (opt->max_step) {
            double ratio = 0;
            for (int a = 0; a < n; ++a)
                if (fabs(out[a]) / opt->max_step[a] > ratio) ratio = fabs(out[a]) / opt->max_step[a];
            if (ratio > 1)
                for (int a = 0; a < n; ++a) out[a] /= ratio;
        }
        if (opt->lower)
            for (int a = 0; a < n; ++a) {
                double v = L->xi[e * n + a] + out[a];
                v = v < opt->lower[a] ? opt->lower[a] : (v > opt->upper[a] ? opt->upper[a] : v);
                out[a] = v - L->xi[e * n + a];
            }
    }
}

/* the best accepted candidate of element e (its trials at t_cost + first, t_conv +
 * first), Nielsen's damping update and the stopping tests; returns the candidate taken
 * (-1: none) */
static int64_t complete_step(const lm_t *L, int64_t e, const double *t_cost,
                             const int64_t *t_conv, int64_t first) {
    const int n = L->n;
    const tg_lm_options_t *opt = L->opt;
    const double *JtJ = L->JtJ + e * n * n, *Jtr = L->Jtr + e * n;
    const double trusted = L->conv[e] ? L->cost[e] : INFINITY;
    int64_t pick = -1;
    double best = INFINITY, pick_pred = 0, pick_act = 0, max_factor = opt->factors[0];
    for (int64_t c = 1; c < L->C; ++c)
        if (opt->factors[c] > max_factor) max_factor = opt->factors[c];
    for (int64_t c = 0; c < L->C && !L->done[e]; ++c) {
        const int64_t kk = first + c;
        const double *st = L->steps + (e * L->C + c) * n;
        double pr = 0, q = 0;
        for (int a = 0; a < n; ++a) {
            pr -= st[a] * Jtr[a];
            double Js = 0;
            for (int b = 0; b < n; ++b) Js += JtJ[a * n + b] * st[b];
            q += st[a] * Js;
        }
        pr -= 0.5 * q;
        const double act = trusted - t_cost[kk];
        if (act > 0 && isfinite(t_cost[kk]) && t_conv[kk] && t_cost[kk] < best) {
            best = t_cost[kk];
            pick = c;
            pick_pred = pr;
            pick_act = act;
        }
    }
    const int accept = pick >= 0;
    const double *st = L->steps + (e * L->C + (accept ? pick : 0)) * n;
    if (accept) {
        double rho = pick_act / (pick_pred > 1e-300 ? pick_pred : 1e-300);
        double t3 = 2 * rho - 1, shrink = 1 - t3 * t3 * t3;
        if (shrink < TG_LM_MIN_SHRINK) shrink = TG_LM_MIN_SHRINK;
        L->lam[e] = L->lam[e] * opt->factors[pick] * shrink;
        L->nu[e] = 2.0;
    } else if (!L->done[e]) {
        L->lam[e] = L->lam[e] * max_factor * L->nu[e];
        L->nu[e] = 2 * L->nu[e];
    }
    L->lam[e] = L->lam[e] < TG_LM_LAMBDA_MIN ? TG_LM_LAMBDA_MIN
                : (L->lam[e] > TG_LM_LAMBDA_MAX ? TG_LM_LAMBDA_MAX : L->lam[e]);
    const int small = accept && pick_act <= opt->tol * L->cost[e];
    double smax = 0;
    for (int a = 0; a < n; ++a) if (fabs(st[a]) > smax) smax = fabs(st[a]);
    if (accept) {
        for (int a = 0; a < n; ++a) L->xi[e * n + a] += st[a];
        L->cost[e] = t_cost[first + pick];
        L->conv[e] = t_conv[first + pick];
    }
    if (!L->done[e]) L->iters[e] += 1;
    if (small || smax <= opt->step_tol || L->lam[e] >= TG_LM_LAMBDA_MAX) L->done[e] = 1;
    return pick;
}

/* Levenberg-Marquardt over E = P S elements (S starts per problem), xi (E, n) in/out.
 * The holding frames' poses (P, T, 7) and the steps' sensor data are per problem. The
 * state at the end (residuals, cost, forces, predictions, gaps, normals, converged) is
 * written to out, with the iterations and done & ~dropped per element; a failed force
 * solve makes its element's state unconverged (untrusted), as in the Python loop.
 * prior_mean (P, n) and prior_sqrt_precision (n, n), or NULL: a PriorTerm, whose cost,
 * J^T J and J^T r join the model's (the residuals written out are the model's only).
 * out->jacobian, or NULL: the model's residual Jacobian at every start's final xi.
 * Returns 0, TG_LM_OUT_OF_MEMORY where a workspace could not be allocated, or
 * TG_LM_BAD_SIZE, before anything is read, where n is out of range or a buffer's size
 * (tg_lm_options_t) disagrees with it. */
/* The force solves' warm start from an iterate's forces f (T, 3m) and gaps (T, m): its
 * solutions, the forces the readings saw divided by each contact's weight (0 where it had
 * none: beyond the horizon it was not solved) */
static void warm_forces(const tg_model_t *M, int64_t T, const double *f, const double *gaps,
                        double *f0) {
    const int64_t m = M->m_i * M->m_j;
    for (int64_t q = 0; q < T * m; ++q) {
        double da;
        const double a = activity(gaps[q], M->horizon, &da);
        for (int c = 0; c < 3; ++c) f0[3 * q + c] = a > 0 ? f[3 * q + c] / a : 0.0;
    }
}

static int lm_sizes_ok(const tg_lm_options_t *opt, int64_t P) {
    const int64_t n = opt->num_parameters;
    if (n < 1 || n > TG_LM_MAX_PARAMETERS) return 0;
    if (!opt->nominal || opt->nominal_size != 7 || !opt->basis || opt->basis_size != 6 * n)
        return 0;
    if (!opt->factors || opt->num_factors < 1) return 0;
    if (opt->max_step_size != (opt->max_step ? n : 0)) return 0;
    if (opt->lower_size != (opt->lower ? n : 0) || opt->upper_size != (opt->upper ? n : 0))
        return 0;
    if (!opt->lower != !opt->upper) return 0;
    if (opt->prior_mean_size != (opt->prior_mean ? P * n : 0)) return 0;
    if (opt->prior_sqrt_precision_size != (opt->prior_mean ? n * n : 0)) return 0;
    if (opt->target_size != (opt->target ? P : 0)) return 0;
    return !opt->prior_mean || opt->prior_sqrt_precision;
}

int64_t tg_lm_solve(const tg_model_t *M, const tg_lm_options_t *opt, int64_t P, int64_t S,
                    int64_t T, const double *F, const tg_steps_t *steps, double *xi,
                    const tg_lm_out_t *out) {
    if (!lm_sizes_ok(opt, P)) return TG_LM_BAD_SIZE;
    const int n = (int)opt->num_parameters;
    const int64_t C = opt->num_factors, nr = M->num_readings;
    const int64_t E = P * S, m = M->m_i * M->m_j, R = T * (nr + m), EC = E * C;
    const double *prior_mean = opt->prior_mean, *prior_U = opt->prior_sqrt_precision;
    double *o_res = out->residual, *o_cost = out->cost, *o_forces = out->forces;
    double *o_pred = out->predictions, *o_gaps = out->gaps, *o_normals = out->normals;
    int64_t *o_conv = out->converged, *o_iters = out->iterations;
    const int64_t per_x = T * 7, per_dx = T * 7 * n, per_f = T * 3 * m, per_nrm = T * m * 3;
    const int64_t per_A = steps->readout ? T * nr * NW : 0;
    const int64_t per_Phi = steps->feature_pose ? T * 7 : 0;
    /* per-element state and per-trial scratch */
    size_t sz = (size_t)E * (R * n + 4 + 2 * n + n * n)
                + (size_t)EC * (per_x + per_dx + per_nrm + per_f + T * 7 + per_A + per_Phi
                                + T * nr + R + R * n + per_f + T * nr + T * m + per_nrm + 3 * n + 4);
    double *work = (double *)malloc(sizeof(double) * (sz + 1));
    int64_t *iw = (int64_t *)malloc(sizeof(int64_t) * (size_t)(EC * (T * m + T + 2) + E * 4 + 1));
    if (!work || !iw) {
        free(work);
        free(iw);
        return TG_LM_OUT_OF_MEMORY;
    }
    double *J = work, *lam = J + E * R * n, *nu = lam + E, *gain = nu + E, *cost = gain + E;
    double *Jtr_all = cost + E, *JtJs = Jtr_all + E * n;
    double *Ds = JtJs + E * n * n, *tX = Ds + E * n, *tdX = tX + EC * per_x;
    double *tx0 = tdX + EC * per_dx;
    double *tf0 = tx0 + EC * per_nrm, *tS = tf0 + EC * per_f, *tA = tS + EC * T * 7;
    double *tPhi = tA + EC * per_A, *tG = tPhi + EC * per_Phi;
    double *t_res = tG + EC * T * nr, *t_J = t_res + EC * R, *t_f = t_J + EC * R * n;
    double *t_pred = t_f + EC * per_f, *t_gaps = t_pred + EC * T * nr;
    double *t_nrm = t_gaps + EC * T * m, *steps_ = t_nrm + EC * per_nrm, *t_cost = steps_ + EC * n;
    int64_t *t_gds = iw, *t_fs = t_gds + EC * T * m, *t_idx = t_fs + EC * T;
    int64_t *t_conv = t_idx + EC, *done = t_conv + EC, *dropped = done + E;
    int64_t rc = 0;
    const trial_steps_t ts = {T, nr, steps, tS, tA, tPhi, tG};
    const tg_steps_t trial_steps = {tS, steps->readout ? tA : 0, steps->feature_pose ? tPhi : 0,
                                    tG};
    const tg_model_out_t first_out = {o_res, J, o_forces, o_pred, o_gaps, o_normals, t_gds, t_fs};
    const tg_model_out_t trial_out = {t_res, t_J, t_f, t_pred, t_gaps, t_nrm, t_gds, t_fs};
    double UtU[TG_LM_MAX_PARAMETERS * TG_LM_MAX_PARAMETERS];
    if (prior_mean)
        for (int a = 0; a < n; ++a)
            for (int b = 0; b < n; ++b) {
                double v = 0;
                for (int r = 0; r < n; ++r) v += prior_U[n * r + a] * prior_U[n * r + b];
                UtU[n * a + b] = v;
            }
    /* the starts' first evaluation (no warm start) */
    for (int64_t e = 0; e < E; ++e) {
        const int64_t p = e / S;
        for (int64_t t = 0; t < T; ++t)
            offset_pose(opt->nominal, opt->basis, n, xi + n * e, F + (p * T + t) * 7,
                        tX + (e * T + t) * 7, tdX + (e * T + t) * 7 * n);
        copy_steps(&ts, e, p);
    }
    rc = tg_model_linearize(M, E, T, n, tX, tdX, 0, &trial_steps, 0, &first_out);
    if (rc != 0) goto fail;
    for (int64_t e = 0; e < E; ++e) {
        double c = 0;
        for (int64_t r = 0; r < R; ++r) c += o_res[e * R + r] * o_res[e * R + r];
        o_cost[e] = 0.5 * c;
        if (prior_mean) o_cost[e] += prior_cost(prior_U, UtU, prior_mean + n * (e / S), xi + n * e, n, 0);
        int ok = 1; /* every contact feature and every force solve (a failure: flagged) */
        for (int64_t q = 0; q < T * m; ++q) ok &= t_gds[e * T * m + q] == TG_CONVERGED;
        for (int64_t t = 0; t < T; ++t) ok &= t_fs[e * T + t] == TG_CONVERGED;
        o_conv[e] = ok;
        lam[e] = opt->damping;
        nu[e] = 2.0;
        done[e] = dropped[e] = 0;
        o_iters[e] = 0;
    }
    const lm_t L = {n, S, C, R, opt, UtU, xi, o_res, J, o_cost, lam, nu, gain, Jtr_all, JtJs,
                    Ds, steps_, o_conv, done, dropped, o_iters};
    for (int64_t it = 0; it < opt->max_iterations; ++it) {
        for (int64_t e = 0; e < E; ++e) normal_equations(&L, e);
        stop_and_drop(&L, P);
        /* the candidates' trials of the active elements, then the model there */
        int64_t Et = 0;
        for (int64_t e = 0; e < E; ++e) {
            candidate_steps(&L, e);
            if (done[e]) continue;
            const int64_t p = e / S;
            for (int64_t c = 0; c < C; ++c) {
                const int64_t k = Et++;
                const double *st = steps_ + (e * C + c) * n;
                t_idx[k] = e * C + c;
                double xt[TG_LM_MAX_PARAMETERS];
                for (int a = 0; a < n; ++a) xt[a] = xi[e * n + a] + st[a];
                for (int64_t t = 0; t < T; ++t)
                    offset_pose(opt->nominal, opt->basis, n, xt, F + (p * T + t) * 7,
                                tX + (k * T + t) * 7, tdX + (k * T + t) * 7 * n);
                copy_steps(&ts, k, p);
                memcpy(tx0 + k * per_nrm, o_normals + e * per_nrm, sizeof(double) * (size_t)per_nrm);
                warm_forces(M, T, o_forces + e * per_f, o_gaps + e * T * m, tf0 + k * per_f);
            }
        }
        if (Et > 0) {
            rc = tg_model_linearize(M, Et, T, n, tX, tdX, tx0, &trial_steps, tf0, &trial_out);
            if (rc != 0) goto fail;
        }
        for (int64_t k = 0; k < Et; ++k) {
            double c = 0;
            for (int64_t r = 0; r < R; ++r) c += t_res[k * R + r] * t_res[k * R + r];
            t_cost[k] = 0.5 * c;
            if (prior_mean) {
                const int64_t e = t_idx[k] / C;
                double xt[TG_LM_MAX_PARAMETERS];
                for (int a = 0; a < n; ++a) xt[a] = xi[e * n + a] + steps_[t_idx[k] * n + a];
                t_cost[k] += prior_cost(prior_U, UtU, prior_mean + n * (e / S), xt, n, 0);
            }
            int ok = 1;
            for (int64_t q = 0; q < T * m; ++q) ok &= t_gds[k * T * m + q] == TG_CONVERGED;
            for (int64_t t = 0; t < T; ++t) ok &= t_fs[k * T + t] == TG_CONVERGED;
            t_conv[k] = ok;
        }
        int64_t first = 0, all_done = 1;
        for (int64_t e = 0; e < E; ++e) {
            const int active = !done[e];
            const int64_t pick = complete_step(&L, e, t_cost, t_conv, first);
            if (pick >= 0) { /* the trial's model state becomes the element's */
                const int64_t kk = first + pick;
                memcpy(o_res + e * R, t_res + kk * R, sizeof(double) * (size_t)R);
                memcpy(J + e * R * n, t_J + kk * R * n, sizeof(double) * (size_t)(R * n));
                memcpy(o_forces + e * per_f, t_f + kk * per_f, sizeof(double) * (size_t)per_f);
                memcpy(o_pred + e * T * nr, t_pred + kk * T * nr, sizeof(double) * (size_t)(T * nr));
                memcpy(o_gaps + e * T * m, t_gaps + kk * T * m, sizeof(double) * (size_t)(T * m));
                memcpy(o_normals + e * per_nrm, t_nrm + kk * per_nrm,
                       sizeof(double) * (size_t)per_nrm);
            }
            if (active) first += C;
            all_done &= done[e] != 0;
        }
        if (all_done) break;
    }
    for (int64_t e = 0; e < E; ++e) out->done[e] = done[e] && !dropped[e];
    if (out->jacobian) memcpy(out->jacobian, J, sizeof(double) * (size_t)(E * R * n));
    free(work);
    free(iw);
    return 0;
fail:
    free(work);
    free(iw);
    return rc;
}

/* Batched primal-dual interior-point solver for the contact-force SOCP (CPU, float64).
 *
 * Per problem b it finds the point of the central path at barrier weight tau[b]:
 *
 *     min_g  1/2 g'Q g - c'g - tau sum_k log(g_k0^2 - |g_k1|^2),   g_k in SOC (3-d)
 *
 * i.e. Q g - c - z = 0 with g_k o z_k = 2 tau e (Jordan product, e = (1, 0, 0)) and g, z in
 * the interior of the cones. tau > 0 is the smoothed friction cone; a tiny tau (relative to
 * the problem's scale) is the exact SOCP up to O(tau), and the central point there is where
 * the implicit derivatives are taken (see _native.py).
 *
 * Method: Nesterov-Todd scaling, Mehrotra predictor-corrector while the duality measure is
 * above the target, then plain Newton on the centring equations (quadratic convergence).
 * The reduced system (Q + W^-2) dg = rhs is factorised once per iteration by a
 * Jacobi-scaled Cholesky. The problem is equilibrated first (each cone scaled by the
 * mean diagonal of its block of Q, then g by the force scale), so that the tolerances are
 * relative; the barrier weight is tau (absolute) plus tau_rel times that scale.
 *
 * Warm start: where init is given and strictly inside every cone, the iteration starts
 * there with z = 2 tau g^-1 (the central dual of the target); if it has not converged
 * within warm_budget iterations it restarts from the cold start (CVXOPT's, cold_start).
 *
 * Converged (tolerances passed in from _pdip.TOLERANCES): stationarity to 1e-12 of its
 * terms' size and centrality to 1e-9 (or to its
 * rounding floor, below 1e-3); a stalled iteration on a nearly singular Q counts within
 * 1e-8 and 25%. Status per problem: a SolverStatus (_ckernels.h).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "../_ckernels.h"

#define RUNNING (-1) /* a problem's status while it iterates */

static int cholesky(double *A, int n) {
    for (int j = 0; j < n; ++j) {
        double *Aj = A + (size_t)j * n;
        double s = Aj[j];
        for (int k = 0; k < j; ++k) s -= Aj[k] * Aj[k];
        if (!(s > 0.0)) return -1;
        double d = sqrt(s);
        Aj[j] = d;
        for (int i = j + 1; i < n; ++i) {
            double *Ai = A + (size_t)i * n;
            double t = Ai[j];
            for (int k = 0; k < j; ++k) t -= Ai[k] * Aj[k];
            Ai[j] = t / d;
        }
    }
    return 0;
}

static void cholesky_solve(const double *L, int n, double *x) {
    for (int i = 0; i < n; ++i) {
        const double *Li = L + (size_t)i * n;
        double t = x[i];
        for (int k = 0; k < i; ++k) t -= Li[k] * x[k];
        x[i] = t / Li[i];
    }
    for (int i = n - 1; i >= 0; --i) {
        double t = x[i];
        for (int k = i + 1; k < n; ++k) t -= L[(size_t)k * n + i] * x[k];
        x[i] = t / L[(size_t)i * n + i];
    }
}

/* y = M x for a symmetric 3x3 M */
static inline void mv3(const double *M, const double *x, double *y) {
    y[0] = M[0] * x[0] + M[1] * x[1] + M[2] * x[2];
    y[1] = M[3] * x[0] + M[4] * x[1] + M[5] * x[2];
    y[2] = M[6] * x[0] + M[7] * x[1] + M[8] * x[2];
}

/* det of a cone element, (x0 - |x1|)(x0 + |x1|) */
static inline double jdet(const double *x) {
    double r = sqrt(x[1] * x[1] + x[2] * x[2]);
    return (x[0] - r) * (x[0] + r);
}

/* the rate 1/t_max at which x + t d leaves the cone (<= 0: never), x inside */
static inline double exit_rate(const double *x, const double *d) {
    double c = jdet(x);
    double b = x[0] * d[0] - x[1] * d[1] - x[2] * d[2];
    double a = d[0] * d[0] - d[1] * d[1] - d[2] * d[2];
    double disc = b * b - a * c;
    if (disc < 0.0) disc = 0.0;
    return (sqrt(disc) - b) / c;
}

/* u = lam \ r (Jordan division) */
static inline void jdiv(const double *lam, const double *r, double *u) {
    double det = jdet(lam);
    u[0] = (lam[0] * r[0] - lam[1] * r[1] - lam[2] * r[2]) / det;
    u[1] = (r[1] - u[0] * lam[1]) / lam[0];
    u[2] = (r[2] - u[0] * lam[2]) / lam[0];
}

static inline int interior(const double *x) {
    return x[0] > 0.0 && jdet(x) > 1e-300 && isfinite(x[0] + x[1] + x[2]);
}

/* The cold start (as CVXOPT's coneqp): the Newton system with W = I, (Q + I) x = c, gives
 * g = x and z = -x, each shifted into the interior of its cones by (1 + its distance) e.
 * H is a workspace; returns -1 if Q + I cannot be factorised. */
static int cold_start(const double *Q, const double *c, double *g, double *z, double *H,
                      int n) {
    const int m = n / 3;
    memcpy(H, Q, sizeof(double) * (size_t)n * n);
    for (int i = 0; i < n; ++i) H[(size_t)i * n + i] += 1.0;
    if (cholesky(H, n) != 0) return -1;
    memcpy(g, c, sizeof(double) * n);
    cholesky_solve(H, n, g);
    double ap = -INFINITY, ad = -INFINITY, nrm = 1.0;
    for (int k = 0; k < m; ++k) {
        const double *x = g + 3 * k;
        double r = sqrt(x[1] * x[1] + x[2] * x[2]);
        if (r - x[0] > ap) ap = r - x[0];
        if (r + x[0] > ad) ad = r + x[0];
        if (fabs(x[0]) + r > nrm) nrm = fabs(x[0]) + r;
    }
    for (int i = 0; i < n; ++i) z[i] = -g[i];
    double sp = ap >= -1e-8 * nrm ? 1.0 + ap : 0.0, sd = ad >= -1e-8 * nrm ? 1.0 + ad : 0.0;
    for (int k = 0; k < m; ++k) { g[3 * k] += sp; z[3 * k] += sd; }
    return 0;
}

/* z = mu g^-1 (the central dual), g inside */
static void central_dual(const double *g, double *z, int m, double mu) {
    for (int k = 0; k < m; ++k) {
        const double *gk = g + 3 * k;
        double s = mu / jdet(gk);
        z[3 * k] = s * gk[0]; z[3 * k + 1] = -s * gk[1]; z[3 * k + 2] = -s * gk[2];
    }
}

int64_t tg_socp_solve(int64_t B, int64_t m, const double *Q_all, const double *c_all,
                      const double *tau_all, double tau_rel, const double *init_all,
                      int64_t max_iter, int64_t warm_budget, const double *tols,
                      double *g_out, double *z_out,
                      double *tau_out, int64_t *iters_out, int64_t *status_out) {
    const int n = (int)(3 * m);
    const size_t nn = (size_t)n * n;
    double *work = (double *)malloc(sizeof(double) * (2 * nn + 16 * (size_t)n + 19 * (size_t)m));
    if (!work) return -1;
    double *Qs = work, *H = Qs + nn;
    double *c = H + nn, *g = c + n, *z = g + n, *r = z + n, *lam = r + n, *dH = lam + n;
    double *dga = dH + n, *dsa = dga + n, *dza = dsa + n, *u = dza + n, *rhs = u + n;
    double *dg = rhs + n, *dz = dg + n, *ds = dz + n, *dzs = ds + n, *g0 = dzs + n;
    double *Winv = g0 + n, *W2 = Winv + 9 * m, *sc = W2 + 9 * m;
    /* the stopping rules' tolerances, set in _pdip.py (TOLERANCES) for both solvers:
     * stationarity, centrality, its rounding-floor bound, the gap when tau = 0, and the
     * looser bounds within which a stalled iteration (no 2x progress in `stall` iterations:
     * a nearly singular Q whose rounding floor is above tol_d) still counts as converged */
    const double tol_d = tols[0], tol_c = tols[1], tol_c_floor = tols[2], tol_gap = tols[3];
    const double tol_d_stall = tols[4], tol_c_stall = tols[5];
    const int stall = (int)tols[6];
    const double tau_floor = tols[7];

    for (int64_t b = 0; b < B; ++b) {
        const double *Q = Q_all + (size_t)b * nn, *cb = c_all + (size_t)b * n;
        /* equilibrate: each cone scaled by sc_k = 1 / sqrt(mean diagonal of its block of Q)
         * (a positive scaling maps a cone onto itself), then g by the force scale F */
        for (int k = 0; k < m; ++k) {
            double d = 0.0;
            for (int i = 3 * k; i < 3 * k + 3; ++i) d += Q[(size_t)i * n + i];
            sc[k] = 1.0 / sqrt(d / 3.0);
        }
        double cn = 0.0;
        for (int i = 0; i < n; ++i) cn += (sc[i / 3] * cb[i]) * (sc[i / 3] * cb[i]);
        /* the force scale: the data's, or the barrier's where the data are smaller (zero
         * readings: the forces are then of order sqrt(tau)) */
        double F = sqrt(cn);
        if (tau_all[b] > 0 && sqrt(tau_all[b]) > F) F = sqrt(tau_all[b]);
        if (!(F > 1e-150)) F = 1e-150;
        for (int i = 0; i < n; ++i) {
            for (int j = 0; j < n; ++j)
                Qs[(size_t)i * n + j] = Q[(size_t)i * n + j] * sc[i / 3] * sc[j / 3];
            c[i] = sc[i / 3] * cb[i] / F;
        }
        double tau_s = tau_all[b] / (F * F) + tau_rel; /* scaled barrier weight */
        if (tau_s > 0 && tau_s < tau_floor) tau_s = tau_floor;  /* the exact SOCP, to tolerance */
        const double mu_t = 2.0 * tau_s;                      /* target g_k'z_k */

        int warm = 0;
        if (init_all) {
            const double *w0 = init_all + (size_t)b * n;
            warm = mu_t > 0.0;
            for (int i = 0; i < n; ++i) g0[i] = w0[i] / (sc[i / 3] * F);
            for (int k = 0; k < m && warm; ++k) {
                /* a little into the cone where it is at the boundary: Newton is slow there */
                double *x = g0 + 3 * k, r = sqrt(x[1] * x[1] + x[2] * x[2]);
                if (x[0] < (1.0 + 1e-6) * r + 1e-9) x[0] = (1.0 + 1e-6) * r + 1e-9;
                warm = interior(x);
            }
        }
        if (warm) {
            memcpy(g, g0, sizeof(double) * n);
            central_dual(g, z, (int)m, mu_t);
        } else if (cold_start(Qs, c, g, z, H, n) != 0) {
            iters_out[b] = 0; status_out[b] = TG_NUMERICAL_FAILURE; tau_out[b] = tau_s * F * F;
            for (int i = 0; i < n; ++i) g_out[(size_t)b * n + i] = z_out[(size_t)b * n + i] = NAN;
            continue;
        }

        int64_t status = RUNNING, it = 0;
        double prev_cent = INFINITY, best = INFINITY;
        int since = 0;
        for (int64_t iter = 0; iter < max_iter; ++iter) {
            if (warm && iter == warm_budget) { /* a poor warm start: start again cold */
                if (cold_start(Qs, c, g, z, H, n) != 0) { status = TG_NUMERICAL_FAILURE; break; }
                warm = 0;
                prev_cent = best = INFINITY;
                since = 0;
            }
            /* residuals r = Q g - c, rd = r - z, relative to the size of their terms (the
             * rounding floor of an ill-conditioned Q g) */
            double rd_max = 0.0, rd_scale = 1.0;
            for (int i = 0; i < n; ++i) {
                const double *Qi = Qs + (size_t)i * n;
                double t = -c[i], size = 0.0;
                for (int j = 0; j < n; ++j) { t += Qi[j] * g[j]; size += fabs(Qi[j] * g[j]); }
                r[i] = t;
                double e = fabs(t - z[i]);
                if (e > rd_max) rd_max = e;
                if (fabs(z[i]) > rd_scale) rd_scale = fabs(z[i]);
                if (size > rd_scale) rd_scale = size;
            }
            /* Nesterov-Todd scaling per cone: W^-1 (3x3), W^-2 and lam = W z = W^-1 g */
            double mu = 0.0, cent = 0.0;
            for (int k = 0; k < m; ++k) {
                const double *s = g + 3 * k, *zk = z + 3 * k;
                double ns = sqrt(jdet(s)), nz = sqrt(jdet(zk));
                double sb[3] = {s[0] / ns, s[1] / ns, s[2] / ns};
                double zb[3] = {zk[0] / nz, zk[1] / nz, zk[2] / nz};
                double gam = sqrt(0.5 * (1.0 + sb[0] * zb[0] + sb[1] * zb[1] + sb[2] * zb[2]));
                /* NT point wbar = (sb + J zb) / (2 gam): eta^2 P(wbar) z = s, with
                 * W = eta (2 v v' - J), v = (wbar + e) / sqrt(2 (wbar0 + 1)) */
                double wb[3] = {(sb[0] + zb[0]) / (2 * gam), (sb[1] - zb[1]) / (2 * gam),
                                (sb[2] - zb[2]) / (2 * gam)};
                double nv = 1.0 / sqrt(2.0 * (wb[0] + 1.0));
                double jv[3] = {(wb[0] + 1.0) * nv, -wb[1] * nv, -wb[2] * nv}; /* J v */
                double jw[3] = {wb[0], -wb[1], -wb[2]};                          /* J wbar */
                double ie = sqrt(nz / ns);                                       /* 1 / eta */
                double *Wi = Winv + 9 * k, *W2k = W2 + 9 * k;
                for (int i = 0; i < 3; ++i)
                    for (int j = 0; j < 3; ++j) {
                        double Jij = i == j ? (i == 0 ? 1.0 : -1.0) : 0.0;
                        Wi[3 * i + j] = ie * (2.0 * jv[i] * jv[j] - Jij);      /* W^-1 */
                        W2k[3 * i + j] = ie * ie * (2.0 * jw[i] * jw[j] - Jij); /* W^-2 */
                    }
                double *lk = lam + 3 * k;
                mv3(Wi, s, lk);
                double ll = lk[0] * lk[0] + lk[1] * lk[1] + lk[2] * lk[2];
                mu += ll;
                if (mu_t > 0.0) {
                    double e0 = fabs(ll - mu_t), e1 = 2.0 * lk[0] * fabs(lk[1]), e2 = 2.0 * lk[0] * fabs(lk[2]);
                    double e = e0 > e1 ? e0 : e1;
                    if (e2 > e) e = e2;
                    if (e > cent) cent = e;
                }
            }
            mu /= (double)m;
            /* centred: to tol_c, or to rounding (the error has stopped shrinking) */
            int centred = mu_t > 0.0 ? (cent <= tol_c * mu_t ||
                                        (cent <= tol_c_floor * mu_t && cent > 0.5 * prev_cent))
                                     : mu <= tol_gap;
            prev_cent = cent;
            double merit = fmax(rd_max / rd_scale, mu_t > 0.0 ? cent / mu_t : mu);
            if (merit < 0.5 * best) { best = merit; since = 0; } else ++since;
            if (rd_max <= tol_d * rd_scale && centred) { status = TG_CONVERGED; break; }
            if (since >= stall && rd_max <= tol_d_stall * rd_scale &&
                (mu_t > 0.0 ? cent <= tol_c_stall * mu_t : mu <= tol_d_stall)) { status = TG_CONVERGED; break; }
            if (!isfinite(mu) || !isfinite(rd_max)) { status = TG_NUMERICAL_FAILURE; break; }
            it = iter + 1;

            /* H = Q + blockdiag(W^-2), Jacobi-scaled, factorised */
            memcpy(H, Qs, sizeof(double) * nn);
            for (int k = 0; k < m; ++k)
                for (int i = 0; i < 3; ++i)
                    for (int j = 0; j < 3; ++j)
                        H[(size_t)(3 * k + i) * n + 3 * k + j] += W2[9 * k + 3 * i + j];
            for (int i = 0; i < n; ++i) dH[i] = 1.0 / sqrt(H[(size_t)i * n + i]);
            for (int i = 0; i < n; ++i)
                for (int j = 0; j < n; ++j) H[(size_t)i * n + j] *= dH[i] * dH[j];
            if (cholesky(H, n) != 0) {
                for (int i = 0; i < n; ++i) {
                    /* lost definiteness to rounding: shift it a little and refactorise */
                    for (int j = 0; j <= i; ++j) {
                        double h = Qs[(size_t)i * n + j];
                        if (i / 3 == j / 3) h += W2[9 * (i / 3) + 3 * (i % 3) + j % 3];
                        H[(size_t)i * n + j] = H[(size_t)j * n + i] = h * dH[i] * dH[j];
                    }
                    H[(size_t)i * n + i] += 1e-12;
                }
                if (cholesky(H, n) != 0) { status = TG_NUMERICAL_FAILURE; break; }
            }

            double target = mu_t;
            int corrector = 0;
            if (mu > mu_t) {
                /* predictor (affine scaling): H dga = -r, ds = W^-1 dga, dz = -lam - ds */
                for (int i = 0; i < n; ++i) dga[i] = -r[i] * dH[i];
                cholesky_solve(H, n, dga);
                for (int i = 0; i < n; ++i) dga[i] *= dH[i];
                double rate = 1.0;
                for (int k = 0; k < m; ++k) {
                    mv3(Winv + 9 * k, dga + 3 * k, dsa + 3 * k);
                    for (int i = 0; i < 3; ++i) dza[3 * k + i] = -lam[3 * k + i] - dsa[3 * k + i];
                    double e1 = exit_rate(lam + 3 * k, dsa + 3 * k);
                    double e2 = exit_rate(lam + 3 * k, dza + 3 * k);
                    if (e1 > rate) rate = e1;
                    if (e2 > rate) rate = e2;
                }
                double alpha = 1.0 / rate, sig = 1.0 - alpha;
                sig = sig * sig * sig;
                if (sig * mu > mu_t) { target = sig * mu; corrector = 1; }
            }
            /* u = lam \ (target e - ds o dz) - lam, with the Mehrotra term while far away */
            for (int k = 0; k < m; ++k) {
                double rc[3] = {target, 0.0, 0.0};
                if (corrector) {
                    const double *a = dsa + 3 * k, *d = dza + 3 * k;
                    rc[0] -= a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
                    rc[1] -= a[0] * d[1] + d[0] * a[1];
                    rc[2] -= a[0] * d[2] + d[0] * a[2];
                }
                jdiv(lam + 3 * k, rc, u + 3 * k);
                for (int i = 0; i < 3; ++i) u[3 * k + i] -= lam[3 * k + i];
                /* rhs = -rd + W^-1 u */
                mv3(Winv + 9 * k, u + 3 * k, rhs + 3 * k);
            }
            for (int i = 0; i < n; ++i) dg[i] = (rhs[i] - (r[i] - z[i])) * dH[i];
            cholesky_solve(H, n, dg);
            for (int i = 0; i < n; ++i) dg[i] *= dH[i];
            double rate = 1.0 / TG_SOCP_TO_BOUNDARY; /* full steps where the boundary is far */
            for (int k = 0; k < m; ++k) {
                mv3(Winv + 9 * k, dg + 3 * k, ds + 3 * k);
                for (int i = 0; i < 3; ++i) dzs[3 * k + i] = u[3 * k + i] - ds[3 * k + i];
                mv3(Winv + 9 * k, dzs + 3 * k, dz + 3 * k);
                double e1 = exit_rate(lam + 3 * k, ds + 3 * k);
                double e2 = exit_rate(lam + 3 * k, dzs + 3 * k);
                if (e1 > rate) rate = e1;
                if (e2 > rate) rate = e2;
            }
            double alpha = TG_SOCP_TO_BOUNDARY / rate;
            for (int i = 0; i < n; ++i) { g[i] += alpha * dg[i]; z[i] += alpha * dz[i]; }
            for (int k = 0; k < m; ++k)
                if (!interior(g + 3 * k) || !interior(z + 3 * k)) { status = TG_NUMERICAL_FAILURE; break; }
            if (status != RUNNING) break;
        }
        if (status == RUNNING) status = TG_MAX_ITERATIONS;
        for (int i = 0; i < n; ++i) {
            g_out[(size_t)b * n + i] = g[i] * sc[i / 3] * F;
            z_out[(size_t)b * n + i] = z[i] * F / sc[i / 3];
        }
        tau_out[b] = tau_s * F * F;
        iters_out[b] = it;
        status_out[b] = status;
    }
    free(work);
    return 0;
}

/* Derivatives at a central point (g, z) of barrier weight tau: per problem, solve
 *
 *     [[M, V], [V', -diag(1/beta)]] [u; nu] = [rhs; 0],  M = Q + blockdiag(a_k diag(-1, 1, 1))
 *
 * with a_k = z_k0 / g_k0, v_k = J g_k / |g_k|, beta_k = a_k^2 |g_k|^2 / tau (the
 * well-conditioned form of (Q + tau hess phi(g)) u = rhs; see sensitivity_solve in
 * _native.py) by Gaussian elimination with partial pivoting. Returns the number of
 * problems whose system was singular (their u is NaN). */
int64_t tg_socp_sensitivity_multi(int64_t B, int64_t m, int64_t nrhs, const double *Q_all,
                                  const double *g_all, const double *z_all,
                                  const double *tau_all, const double *rhs_all,
                                  double *u_out);

/* One problem's system with nrhs right-hand sides rhs (nrhs, n) -> u (nrhs, n), sharing
 * one elimination (the same pivots and operations as nrhs separate solves). K holds
 * N (N + nrhs) doubles. Returns 1 if the system is singular (u is NaN), else 0. */
static int sensitivity_solve(int64_t m, const double *Q, const double *g, const double *z,
                             double tau, int64_t nrhs, const double *rhs, double *u,
                             double *K) {
    const int n = (int)(3 * m), N = (int)(4 * m), W = N + (int)nrhs; /* [K | X] row width */
    memset(K, 0, sizeof(double) * (size_t)N * W);
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j) K[(size_t)i * W + j] = Q[(size_t)i * n + j];
    for (int k = 0; k < m; ++k) {
        const double *gk = g + 3 * k;
        double a = z[3 * k] / gk[0];
        double nrm2 = gk[0] * gk[0] + gk[1] * gk[1] + gk[2] * gk[2], nrm = sqrt(nrm2);
        double beta = a * a * nrm2 / tau;
        double v[3] = {gk[0] / nrm, -gk[1] / nrm, -gk[2] / nrm};
        K[(size_t)(3 * k) * W + 3 * k] -= a;
        K[(size_t)(3 * k + 1) * W + 3 * k + 1] += a;
        K[(size_t)(3 * k + 2) * W + 3 * k + 2] += a;
        for (int i = 0; i < 3; ++i) {
            K[(size_t)(3 * k + i) * W + n + k] = v[i];
            K[(size_t)(n + k) * W + 3 * k + i] = v[i];
        }
        K[(size_t)(n + k) * W + n + k] = -1.0 / beta;
    }
    for (int64_t r = 0; r < nrhs; ++r)
        for (int i = 0; i < n; ++i) K[(size_t)i * W + N + r] = rhs[(size_t)r * n + i];
    int ok = 1;
    for (int col = 0; col < N && ok; ++col) {
        int piv = col;
        double best = fabs(K[(size_t)col * W + col]);
        for (int i = col + 1; i < N; ++i)
            if (fabs(K[(size_t)i * W + col]) > best) { best = fabs(K[(size_t)i * W + col]); piv = i; }
        if (!(best > 0.0) || !isfinite(best)) { ok = 0; break; }
        if (piv != col)
            for (int j = col; j < W; ++j) {
                double t = K[(size_t)col * W + j];
                K[(size_t)col * W + j] = K[(size_t)piv * W + j];
                K[(size_t)piv * W + j] = t;
            }
        const double *Kc = K + (size_t)col * W;
        for (int i = col + 1; i < N; ++i) {
            double *Ki = K + (size_t)i * W;
            double f = Ki[col] / Kc[col];
            if (f == 0.0) continue;
            for (int j = col; j < W; ++j) Ki[j] -= f * Kc[j];
        }
    }
    for (int64_t r = 0; r < nrhs; ++r) {
        if (ok) /* back substitution in the rhs column, in place */
            for (int i = N - 1; i >= 0; --i) {
                const double *Ki = K + (size_t)i * W;
                double t = Ki[N + r];
                for (int j = i + 1; j < N; ++j) t -= Ki[j] * K[(size_t)j * W + N + r];
                K[(size_t)i * W + N + r] = t / Ki[i];
            }
        for (int i = 0; i < n; ++i) u[(size_t)r * n + i] = ok ? K[(size_t)i * W + N + r] : NAN;
    }
    return !ok;
}

int64_t tg_socp_sensitivity(int64_t B, int64_t m, const double *Q_all, const double *g_all,
                            const double *z_all, const double *tau_all, const double *rhs_all,
                            double *u_out) {
    return tg_socp_sensitivity_multi(B, m, 1, Q_all, g_all, z_all, tau_all, rhs_all, u_out);
}

/* tg_socp_sensitivity with nrhs right-hand sides per problem: rhs_all (B, nrhs, n) ->
 * u_out (B, nrhs, n), one elimination per problem. */
int64_t tg_socp_sensitivity_multi(int64_t B, int64_t m, int64_t nrhs, const double *Q_all,
                                  const double *g_all, const double *z_all,
                                  const double *tau_all, const double *rhs_all,
                                  double *u_out) {
    const int64_t n = 3 * m, N = 4 * m;
    double *K = (double *)malloc(sizeof(double) * ((size_t)N * (N + nrhs) + 1));
    if (!K) return -1;
    int64_t singular = 0;
    for (int64_t b = 0; b < B; ++b)
        singular += sensitivity_solve(m, Q_all + (size_t)b * n * n, g_all + (size_t)b * n,
                                      z_all + (size_t)b * n, tau_all[b], nrhs,
                                      rhs_all + (size_t)b * nrhs * n,
                                      u_out + (size_t)b * nrhs * n, K);
    free(K);
    return singular;
}

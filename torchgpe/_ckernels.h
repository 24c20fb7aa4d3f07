/* The one declaration of torchgpe's compiled interface: the status codes, the constants
 * both paths read, the structures the model and estimator kernels take, and the
 * prototype of every exported function. Every kernel source includes this file, so the
 * compiler checks each definition against its prototype; torchgpe/_kernels.py builds its
 * ctypes structures and signatures from it (and the tests compare its constants with the
 * Python ones). Keep to the plain forms it parses: `#define TG_NAME number`, one
 * `typedef struct { type name, name; ... } tg_name_t;` per structure and one prototype
 * per function, each argument `type name` (the growth distance's are written out for
 * double and float: its body is compiled once per type).
 */
#ifndef TG_CKERNELS_H
#define TG_CKERNELS_H
#include <stdint.h>

/* SolverStatus (torchgpe/_status.py), per element of every solver */
#define TG_CONVERGED 0
#define TG_MAX_ITERATIONS 1
#define TG_NUMERICAL_FAILURE 2
#define TG_DEGENERATE 3
#define TG_INCONSISTENT 4 /* the estimators' fit test (Python only) */
#define TG_NO_CONTACT 5   /* the estimators' no-contact test (Python only) */

/* the Levenberg-Marquardt estimator (estimation/estimator.py) */
#define TG_LM_MAX_PARAMETERS 16 /* xi's length on the compiled path */
#define TG_LM_OUT_OF_MEMORY -1  /* tg_lm_solve: a workspace could not be allocated */
#define TG_LM_BAD_SIZE -2       /* tg_lm_solve: a buffer's size disagrees with num_parameters */
#define TG_LM_LAMBDA_MIN 1e-12
#define TG_LM_LAMBDA_MAX 1e10
#define TG_LM_MIN_SHRINK 0.3333333333333333 /* Nielsen's damping update */
#define TG_LM_DROP_MARGIN 1e-9              /* a start is dropped beyond best (1 + this) */
#define TG_LM_RIDGE 1e-14                   /* relative ridge of the normal equations */

/* the growth distance's trust region (contact/_solver.py) */
#define TG_DOGLEG_SHRINK_BELOW 0.25 /* rho below: the radius shrinks to this times the step */
#define TG_DOGLEG_GROW_ABOVE 0.75   /* rho above, with a step at the boundary: it doubles */
#define TG_DOGLEG_AT_BOUNDARY 0.99  /* a step of at least this times the radius */

/* the contact-force SOCP (forces/_pdip.py) */
#define TG_SOCP_TO_BOUNDARY 0.99 /* fraction of the step to the cones' boundary */

/* A contact model: the held object's bodies (m_i pieces of n_i vertices), the
 * environment's (m_j of n_j, posed by pose_j), the sensor's readings per step, the force
 * layer and the penalties (torchgpe/ops/model.py: CompiledModel). */
typedef struct {
    int64_t nthreads;
    const double *gd_params;
    int64_t m_i, n_i;
    const double *V_i, *p_i, *c_i;
    const double *pose_j;
    int64_t m_j, n_j;
    const double *V_j, *p_j, *c_j;
    double deg2;
    const int64_t *piece_j;
    int64_t num_readings;
    const double *whitener;
    const double *cone_inverse;
    double regularization, smoothing, tau_rel;
    int64_t max_newton, warm_budget;
    const double *socp_tols;
    double k1, k2, horizon;
} tg_model_t;

/* What the sensor reads at each of N steps: reading = readout (wrench at wrench_pose),
 * readout (N, num_readings, 6) or NULL (the wrench itself); the contact features are in
 * the frame feature_pose (N, 7), or NULL (the world). */
typedef struct {
    const double *wrench_pose, *readout, *feature_pose, *readings;
} tg_steps_t;

/* The outputs of tg_model_linearize (E elements of T steps, m contacts, k tangents). */
typedef struct {
    double *residual, *jacobian, *forces, *predictions, *gaps, *normals;
    int64_t *gd_status, *force_status;
} tg_model_out_t;

/* A PoseOffset (estimation/parameterization.py) and the estimator's options. Every
 * buffer comes with its number of elements (0 for NULL), which tg_lm_solve checks against
 * num_parameters (n): nominal 7, basis 6 n, factors num_factors >= 1, max_step, lower and
 * upper n or 0, prior_mean P n or 0, prior_sqrt_precision n n or 0 (with prior_mean),
 * target P or 0: per problem, a start stops (dropped) once its cost less all its
 * Gauss-Newton model can still gain is above it (a sharpening stage that cannot pay). */
typedef struct {
    int64_t num_parameters;
    const double *nominal, *basis;
    int64_t nominal_size, basis_size;
    int64_t max_iterations;
    double tol, step_tol, damping;
    int64_t num_factors;
    const double *factors, *max_step, *lower, *upper;
    int64_t max_step_size, lower_size, upper_size;
    int64_t drop_starts;
    const double *prior_mean, *prior_sqrt_precision;
    int64_t prior_mean_size, prior_sqrt_precision_size;
    const double *target;
    int64_t target_size;
} tg_lm_options_t;

/* The outputs of tg_lm_solve (per start). */
typedef struct {
    double *residual, *cost, *forces, *predictions, *gaps, *normals, *jacobian;
    int64_t *converged, *iterations, *done;
} tg_lm_out_t;

const char *tg_source_digest(void);

/* pairs per lock-step group of the growth-distance solver for a KERNEL_LANES mode (0 off,
 * 1 16-byte vectors, 2 the widest the CPU has) and an element size (8 float64, 4 float32) */
int64_t tg_gd_lane_width(int64_t mode, int64_t itemsize);

/* the growth distance (contact/_gd_kernel.c, one body per type: _gd_kernel_impl.h). The
 * arrays of reals in its structures are double for the _f64 entries, float for _f32. */

/* A body of a pairs call: m pieces of n vertices, V (m, n, 3) raw vertices minus origin
 * (m, 3) where not NULL, exponents p (m,), growth centres c (m, 3). */
typedef struct {
    int64_t m, n;
    const void *V, *origin, *p, *c;
} tg_gd_body_t;

/* count pose pairs: X (count or 1, 7) with X_stride 7 or 0 (one pose shared), Xj alike */
typedef struct {
    int64_t count;
    const void *X;
    int64_t X_stride;
    const void *Xj;
    int64_t Xj_stride;
} tg_gd_poses_t;

/* per pair (B = count m_i m_j, piece j fastest): sigma, the normal x (3), the point (3),
 * the witnesses (3 each), the residual, and the world arms a_i, a_j (6) or NULL; the
 * iterations and the status */
typedef struct {
    void *sigma, *x, *point, *wit_i, *wit_j, *res, *arms;
    int64_t *iters, *status;
} tg_gd_solution_t;

/* the cotangents of a solution's sigma, x, point, wit_i, wit_j (NULL: zero) */
typedef struct {
    const void *sigma, *x, *point, *wit_i, *wit_j;
} tg_gd_cotangents_t;

/* the gradients of a pairs call's poses (shaped as X, Xj), raw vertices (m, n, 3) and
 * exponents (m,); NULL: not wanted */
typedef struct {
    void *X, *Xj, *V_i, *p_i, *V_j, *p_j;
} tg_gd_gradients_t;

/* k tangents of the poses X, dX (count, k, 7), and the solution's directional
 * derivatives along them, d_sigma (B, k), d_x, d_point (B, k, 3); k = 0: none */
typedef struct {
    int64_t k;
    const void *dX;
    void *d_sigma, *d_x, *d_point;
} tg_gd_tangents_t;

/* a body of a flat solve (B pairs): rotations R (B, 3, 3), n centred vertices V (n, 3)
 * shared (V_stride 0) or (B, n, 3) (V_stride 3 n), exponents p (1,) shared (p_stride 0)
 * or (B,) (p_stride 1) */
typedef struct {
    int64_t n, V_stride, p_stride;
    const void *R, *V, *p;
} tg_gd_flat_body_t;

/* a flat solve's outputs per pair: the normal x (3), sig, the residual, the body-frame
 * arms arm_i, arm_j (3 each); the iterations and the status */
typedef struct {
    void *x, *sig, *res, *arm_i, *arm_j;
    int64_t *iters, *status;
} tg_gd_flat_solution_t;

/* the support terms at a flat solve's solution (NULL each: not wanted): y (3), Ainv (6),
 * then per body xl (3), h, s (3), H (3, 3), w, e, lu (n) */
typedef struct {
    void *y, *Ainv, *xl_i, *h_i, *s_i, *H_i, *w_i, *e_i, *lu_i, *xl_j, *h_j, *s_j, *H_j,
        *w_j, *e_j, *lu_j;
} tg_gd_terms_t;

int64_t tg_gd_posed_mapped_f64(int64_t nthreads, const double *prm,
                               const tg_gd_poses_t *poses, const tg_gd_body_t *body_i,
                               const tg_gd_body_t *body_j, double deg2, const double *x0,
                               const tg_gd_tangents_t *tangents,
                               const tg_gd_solution_t *out, const int64_t *piece_j,
                               int64_t map_rows);

int64_t tg_gd_posed_f64(int64_t nthreads, const double *prm, const tg_gd_poses_t *poses,
                        const tg_gd_body_t *body_i, const tg_gd_body_t *body_j, double deg2,
                        const double *x0, const tg_gd_tangents_t *tangents,
                        const tg_gd_solution_t *out);

int64_t tg_gd_solve_f64(int64_t B, int64_t nthreads, const double *prm, const double *dhat,
                        const tg_gd_flat_body_t *body_i, const tg_gd_flat_body_t *body_j,
                        const double *x0, const tg_gd_flat_solution_t *out,
                        const tg_gd_terms_t *terms);

int64_t tg_gd_pairs_f64(int64_t nthreads, const double *prm, const tg_gd_poses_t *poses,
                        const tg_gd_body_t *body_i, const tg_gd_body_t *body_j,
                        double deg_rel, const double *x0, const tg_gd_solution_t *out);

int64_t tg_gd_pairs_vjp_f64(int64_t nthreads, const double *prm,
                            const tg_gd_poses_t *poses, const tg_gd_body_t *body_i,
                            const tg_gd_body_t *body_j, double deg_rel,
                            const tg_gd_solution_t *solution,
                            const tg_gd_cotangents_t *cotangents,
                            const tg_gd_gradients_t *gradients);

int64_t tg_gd_posed_mapped_f32(int64_t nthreads, const double *prm,
                               const tg_gd_poses_t *poses, const tg_gd_body_t *body_i,
                               const tg_gd_body_t *body_j, double deg2, const float *x0,
                               const tg_gd_tangents_t *tangents,
                               const tg_gd_solution_t *out, const int64_t *piece_j,
                               int64_t map_rows);

int64_t tg_gd_posed_f32(int64_t nthreads, const double *prm, const tg_gd_poses_t *poses,
                        const tg_gd_body_t *body_i, const tg_gd_body_t *body_j, double deg2,
                        const float *x0, const tg_gd_tangents_t *tangents,
                        const tg_gd_solution_t *out);

int64_t tg_gd_solve_f32(int64_t B, int64_t nthreads, const double *prm, const float *dhat,
                        const tg_gd_flat_body_t *body_i, const tg_gd_flat_body_t *body_j,
                        const float *x0, const tg_gd_flat_solution_t *out,
                        const tg_gd_terms_t *terms);

int64_t tg_gd_pairs_f32(int64_t nthreads, const double *prm, const tg_gd_poses_t *poses,
                        const tg_gd_body_t *body_i, const tg_gd_body_t *body_j,
                        double deg_rel, const float *x0, const tg_gd_solution_t *out);

int64_t tg_gd_pairs_vjp_f32(int64_t nthreads, const double *prm,
                            const tg_gd_poses_t *poses, const tg_gd_body_t *body_i,
                            const tg_gd_body_t *body_j, double deg_rel,
                            const tg_gd_solution_t *solution,
                            const tg_gd_cotangents_t *cotangents,
                            const tg_gd_gradients_t *gradients);

int64_t tg_model_linearize(const tg_model_t *model, int64_t E, int64_t T, int64_t k,
                           const double *X, const double *dX, const double *x0,
                           const tg_steps_t *steps, const double *f0,
                           const tg_model_out_t *out);

int64_t tg_lm_solve(const tg_model_t *model, const tg_lm_options_t *options, int64_t P,
                    int64_t S, int64_t T, const double *frames, const tg_steps_t *steps,
                    double *xi, const tg_lm_out_t *out);

int64_t tg_socp_solve(int64_t B, int64_t m, const double *Q_all, const double *c_all,
                      const double *tau_all, double tau_rel, const double *init_all,
                      int64_t max_iter, int64_t warm_budget, const double *tols,
                      double *g_out, double *z_out, double *tau_out, int64_t *iters_out,
                      int64_t *status_out);

int64_t tg_socp_sensitivity(int64_t B, int64_t m, const double *Q_all, const double *g_all,
                            const double *z_all, const double *tau_all,
                            const double *rhs_all, double *u_out);

int64_t tg_socp_sensitivity_multi(int64_t B, int64_t m, int64_t nrhs, const double *Q_all,
                                  const double *g_all, const double *z_all,
                                  const double *tau_all, const double *rhs_all,
                                  double *u_out);

#endif

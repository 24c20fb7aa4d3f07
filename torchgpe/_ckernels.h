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

/* the growth distance (contact/_gd_kernel.c, one body per type: _gd_kernel_impl.h) */
int64_t tg_gd_posed_mapped_f64(int64_t Bo, int64_t nthreads, const double *prm,
                               const double *X, int64_t k, const double *dX, int64_t m_i,
                               int64_t n_i, const double *V_i, const double *p_i,
                               const double *c_i, const double *Xj, int64_t m_j,
                               int64_t n_j, const double *V_j, const double *p_j,
                               const double *c_j, double deg2, const double *x0,
                               double *sigma, double *x, double *point, double *wit_i,
                               double *wit_j, int64_t *iters, double *res, int64_t *status,
                               double *d_sigma, double *d_x, double *d_point,
                               const int64_t *piece_j, int64_t map_rows);

int64_t tg_gd_posed_f64(int64_t Bo, int64_t nthreads, const double *prm, const double *X,
                        int64_t k, const double *dX, int64_t m_i, int64_t n_i,
                        const double *V_i, const double *p_i, const double *c_i,
                        const double *Xj, int64_t m_j, int64_t n_j, const double *V_j,
                        const double *p_j, const double *c_j, double deg2,
                        const double *x0, double *sigma, double *x, double *point,
                        double *wit_i, double *wit_j, int64_t *iters, double *res,
                        int64_t *status, double *d_sigma, double *d_x, double *d_point);

int64_t tg_gd_solve_f64(int64_t B, int64_t nthreads, const double *prm, const double *dhat,
                        const double *R_i, const double *V_i, int64_t n_i,
                        int64_t V_i_stride, const double *p_i, int64_t p_i_stride,
                        const double *R_j, const double *V_j, int64_t n_j,
                        int64_t V_j_stride, const double *p_j, int64_t p_j_stride,
                        const double *x0, double *x, double *sig, int64_t *iters,
                        double *res, int64_t *status, double *arm_i, double *arm_j,
                        double *y, double *Ainv, double *xl_i, double *h_i, double *s_i,
                        double *H_i, double *w_i, double *e_i, double *lu_i, double *xl_j,
                        double *h_j, double *s_j, double *H_j, double *w_j, double *e_j,
                        double *lu_j);

int64_t tg_gd_pairs_f64(int64_t Bo, int64_t nthreads, const double *prm, const double *X,
                        int64_t X_stride, const double *Xj, int64_t Xj_stride, int64_t m_i,
                        int64_t n_i, const double *V_i, const double *o_i,
                        const double *p_i, const double *c_i, int64_t m_j, int64_t n_j,
                        const double *V_j, const double *o_j, const double *p_j,
                        const double *c_j, double deg_rel, const double *x0, double *sigma,
                        double *x, double *point, double *wit_i, double *wit_j,
                        int64_t *iters, double *res, int64_t *status, double *arms);

int64_t tg_gd_pairs_vjp_f64(int64_t Bo, int64_t nthreads, const double *prm,
                            const double *X, int64_t X_stride, const double *Xj,
                            int64_t Xj_stride, int64_t m_i, int64_t n_i, const double *V_i,
                            const double *o_i, const double *p_i, const double *c_i,
                            int64_t m_j, int64_t n_j, const double *V_j, const double *o_j,
                            const double *p_j, const double *c_j, double deg_rel,
                            const double *sigma, const double *x, const int64_t *status,
                            const double *arms,
                            const double *g_sigma, const double *g_x,
                            const double *g_point, const double *g_wi, const double *g_wj,
                            double *gX, double *gXj, double *gV_i, double *gp_i,
                            double *gV_j, double *gp_j);

int64_t tg_gd_posed_mapped_f32(int64_t Bo, int64_t nthreads, const double *prm,
                               const float *X, int64_t k, const float *dX, int64_t m_i,
                               int64_t n_i, const float *V_i, const float *p_i,
                               const float *c_i, const float *Xj, int64_t m_j, int64_t n_j,
                               const float *V_j, const float *p_j, const float *c_j,
                               double deg2, const float *x0, float *sigma, float *x,
                               float *point, float *wit_i, float *wit_j, int64_t *iters,
                               float *res, int64_t *status, float *d_sigma, float *d_x,
                               float *d_point, const int64_t *piece_j, int64_t map_rows);

int64_t tg_gd_posed_f32(int64_t Bo, int64_t nthreads, const double *prm, const float *X,
                        int64_t k, const float *dX, int64_t m_i, int64_t n_i,
                        const float *V_i, const float *p_i, const float *c_i,
                        const float *Xj, int64_t m_j, int64_t n_j, const float *V_j,
                        const float *p_j, const float *c_j, double deg2, const float *x0,
                        float *sigma, float *x, float *point, float *wit_i, float *wit_j,
                        int64_t *iters, float *res, int64_t *status, float *d_sigma,
                        float *d_x, float *d_point);

int64_t tg_gd_solve_f32(int64_t B, int64_t nthreads, const double *prm, const float *dhat,
                        const float *R_i, const float *V_i, int64_t n_i,
                        int64_t V_i_stride, const float *p_i, int64_t p_i_stride,
                        const float *R_j, const float *V_j, int64_t n_j,
                        int64_t V_j_stride, const float *p_j, int64_t p_j_stride,
                        const float *x0, float *x, float *sig, int64_t *iters, float *res,
                        int64_t *status, float *arm_i, float *arm_j, float *y, float *Ainv,
                        float *xl_i, float *h_i, float *s_i, float *H_i, float *w_i,
                        float *e_i, float *lu_i, float *xl_j, float *h_j, float *s_j,
                        float *H_j, float *w_j, float *e_j, float *lu_j);

int64_t tg_gd_pairs_f32(int64_t Bo, int64_t nthreads, const double *prm, const float *X,
                        int64_t X_stride, const float *Xj, int64_t Xj_stride, int64_t m_i,
                        int64_t n_i, const float *V_i, const float *o_i, const float *p_i,
                        const float *c_i, int64_t m_j, int64_t n_j, const float *V_j,
                        const float *o_j, const float *p_j, const float *c_j,
                        double deg_rel, const float *x0, float *sigma, float *x,
                        float *point, float *wit_i, float *wit_j, int64_t *iters,
                        float *res, int64_t *status, float *arms);

int64_t tg_gd_pairs_vjp_f32(int64_t Bo, int64_t nthreads, const double *prm,
                            const float *X, int64_t X_stride, const float *Xj,
                            int64_t Xj_stride, int64_t m_i, int64_t n_i, const float *V_i,
                            const float *o_i, const float *p_i, const float *c_i,
                            int64_t m_j, int64_t n_j, const float *V_j, const float *o_j,
                            const float *p_j, const float *c_j, double deg_rel,
                            const float *sigma, const float *x, const int64_t *status,
                            const float *arms,
                            const float *g_sigma, const float *g_x, const float *g_point,
                            const float *g_wi, const float *g_wj, float *gX, float *gXj,
                            float *gV_i, float *gp_i, float *gV_j, float *gp_j);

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

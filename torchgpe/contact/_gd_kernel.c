/* Batched growth-distance solver (paper eq. 7-8) for CPU: one trust-region-dogleg Newton
 * loop per pair, with the continuation in p, warm starts, the convergence report and the
 * terms that the implicit derivatives (eq. 9) need. Plain C99 with POSIX threads; no
 * Python or PyTorch headers. Built at install time (setup.py) and called through ctypes
 * by torchgpe/_kernels.py. The body (_gd_kernel_impl.h) is compiled once for double
 * (tg_gd_solve_f64) and once for float (tg_gd_solve_f32).
 */
#include <math.h>
#include <pthread.h>
#ifdef _OPENMP
#include <omp.h>
#endif
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "../_ckernels.h"

/* params[] layout (torchgpe/contact/_solver.py: kernel_params) */
enum { P_TOL, P_STEP_TOL, P_ETA, P_DELTA0, P_DELTA_MAX, P_STEP_RESIDUAL_FACTOR,
       P_DIRECT_BUDGET, P_STAGE_BUDGET, P_STAGE_TOL, P_P0, P_P_FACTOR, P_MAX_ITERATIONS,
       P_ST_CONVERGED, P_ST_MAX_ITERATIONS, P_ST_NUMERICAL, P_ST_DEGENERATE, P_CERTIFY_TOL,
       P_LANES, P_COUNT };

/* growth_distance's input checks (tg_gd_pairs): a code per failed check */
enum { CHECK_OK, CHECK_POSE_NONFINITE, CHECK_POSE_ZERO_QUAT, CHECK_P, CHECK_VERTICES_NONFINITE,
       CHECK_CENTRE_OUTSIDE };

/* the dogleg's phases (dogleg_t): the point it evaluates next is the start, -d after a
 * stale start, or a trial point */
enum { DOGLEG_FIRST, DOGLEG_RESTART, DOGLEG_TRIAL };

#define MAX_THREADS 64
#define MIN_PAIRS_PER_THREAD 256 /* below this a thread costs more than it saves */
#define MAX_INT_POWER 1024       /* integral p up to this: r^p by squaring, no exp/log */
#define POLYTOPE_ITERATIONS 32   /* portal refinement of the start, each phase (_solver.py) */

/* Lanes of the lock-step solves (_gd_lanes.h): 16-byte vectors everywhere, 32-byte ones
 * where the CPU has AVX2 (checked at run time) */
#if defined(__x86_64__) || defined(__i386__)
#define TG_X86
static int tg_cpu_avx2(void) {
    static int known = -1;
    if (known < 0) known = __builtin_cpu_supports("avx2") ? 1 : 0;
    return known;
}
#endif

#define REAL double
#define IREAL int64_t
#define LANES_BASE 2
#define LANES_AVX2 4
#define SUFFIX _f64
#define EXP exp
#define LOG log
#define SQRT sqrt
#define EPS 2.220446049250313e-16
#define TINY 2.2250738585072014e-308
#define ZMIN (-600.0) /* exponent floor: exp(-600) ~ 1e-261 is negligible, never subnormal */
#include "_gd_kernel_impl.h"
#undef REAL
#undef IREAL
#undef LANES_BASE
#undef LANES_AVX2
#undef SUFFIX
#undef EXP
#undef LOG
#undef SQRT
#undef EPS
#undef TINY
#undef ZMIN

#define REAL float
#define IREAL int32_t
#define LANES_BASE 4
#define LANES_AVX2 8
#define SUFFIX _f32
#define TG_CERTIFY_IN_DOUBLE /* float solutions are certified in double */
#define EXP expf
#define LOG logf
#define SQRT sqrtf
#define EPS 1.1920929e-07f
#define TINY 1.17549435e-38f
#define ZMIN (-80.0f)
#include "_gd_kernel_impl.h"

int64_t tg_gd_lane_width(int64_t mode, int64_t itemsize) {
    if (mode <= 0) return 0;
    int64_t bytes = 16;
#ifdef TG_X86
    if (mode > 1 && tg_cpu_avx2()) bytes = 32;
#endif
    return itemsize > 0 ? bytes / itemsize : 0;
}

#ifndef TG_SOURCE_DIGEST
#define TG_SOURCE_DIGEST "unknown"
#endif
/* digest of the kernel sources this library was built from (setup.py) */
const char *tg_source_digest(void) { return TG_SOURCE_DIGEST; }

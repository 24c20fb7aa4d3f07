// Times DGD (HybridRobotics/differentiable-growth-distance) on the pairs of a pose file
// written by benchmarks/bench_vs_dgd.py, on two bodies:
//   * trn:  DGD's trust-region Newton on the identical smooth body, eq. 4 of Lee et al.
//           (h(n) = (sum_i max(v_i.n, 0)^p)^(1/p)), through the adapter below (torchgpe's
//           own code, written against DGD's ConvexSet interface);
//   * cp:   DGD's cutting plane on the sharp polytope of the same vertices.
// Each pair is solved cold (a fresh Output), one thread; the time of a method is the best
// of `passes` passes over all pairs. "grad" adds GdGradient (the growth distance's
// derivative with respect to both rigid-body motions).
//
// Input (text): p, then per body: n, n x 3 centred vertices, inradius; then N and N lines
// of c1 (3) R1 (9, row-major) c2 (3) R2 (9). Output: "time <method> <us per pair>" lines,
// then with --values, "value <pair> <trn sigma> <trn iterations> <cp sigma>" lines.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

#include "dgd/dgd.h"
#include "dgd/geometry/3d/polytope.h"
#include "dgd/solvers/bundle_scheme_impl.h"
#include "dgd/solvers/derivative_impl.h"

namespace {

using dgd::Real;
using dgd::Vec3r;

// x^k for an integer k >= 0, by squaring.
inline Real ipow(Real x, int k) {
  Real r = 1.0;
  while (k) {
    if (k & 1) r *= x;
    x *= x;
    k >>= 1;
  }
  return r;
}

// The prescribed support function of eq. 4 (integral p), with its gradient (the support
// point) and Hessian (d sp / d n), about the body's origin (its growth centre).
class PrescribedSupport final : public dgd::ConvexSet<3> {
 public:
  PrescribedSupport(std::vector<Vec3r> vert, int p, Real inradius)
      : dgd::ConvexSet<3>(inradius), vert_(std::move(vert)), p_(p) {}

  // Terms are scaled by the largest a = v.n (> 0 for a body about an interior centre),
  // so that a^p neither underflows nor overflows at large p:
  //   h = m (sum (a/m)^p)^(1/p),  sp = h^(1-p) sum a^(p-1) v.
  Real SupportFunction(const Vec3r& n, Vec3r& sp,
                       dgd::SupportFunctionHint<3>* = nullptr) const override {
    const Real m = max_dot(n), im = Real(1.0) / m;
    Real g = 0.0;
    Vec3r s1 = Vec3r::Zero();
    for (const auto& v : vert_) {
      const Real b = v.dot(n) * im;
      if (b <= 0.0) continue;
      const Real bm = ipow(b, p_ - 1);
      g += bm * b;
      s1 += bm * v;
    }
    sp = s1 * (std::pow(g, Real(1.0) / p_) / g);
    return m * std::pow(g, Real(1.0) / p_);
  }

  Real SupportFunction(const Vec3r& n, dgd::SupportFunctionDerivatives<3>& d,
                       dgd::SupportFunctionHint<3>* = nullptr) const override {
    const Real m = max_dot(n), im = Real(1.0) / m;
    Real g = 0.0;
    Vec3r s1 = Vec3r::Zero();
    dgd::Matr<3, 3> s2 = dgd::Matr<3, 3>::Zero();
    for (const auto& v : vert_) {
      const Real b = v.dot(n) * im;
      if (b <= 0.0) continue;
      const Real bm2 = ipow(b, p_ - 2), bm = bm2 * b;
      g += bm * b;
      s1 += bm * v;
      s2.noalias() += bm2 * v * v.transpose();
    }
    const Real r = std::pow(g, Real(1.0) / p_);  // h / m
    d.sp = s1 * (r / g);
    // d sp / d n = (p - 1) h^(1-p) (S2 - S1 S1^T / g), in the scaled sums:
    // (p - 1) / m * (r / g) (S2' - S1' S1'^T / g)
    d.d_sp_n = ((p_ - 1) * im * r / g) * (s2 - s1 * s1.transpose() / g);
    d.differentiable = true;
    return m * r;
  }

  bool RequireUnitNormal() const override { return false; }
  bool IsPolytopic() const override { return false; }

 private:
  Real max_dot(const Vec3r& n) const {
    Real m = vert_[0].dot(n);
    for (const auto& v : vert_) m = std::max(m, v.dot(n));
    return m;
  }

  std::vector<Vec3r> vert_;
  int p_;
};

struct Body {
  std::vector<Vec3r> vert;
  Real inradius;
};

template <class F>
double best_us_per_pair(F&& run, int n, int passes) {
  run();  // warm-up
  double best = 1e300;
  for (int k = 0; k < passes; ++k) {
    const auto t0 = std::chrono::steady_clock::now();
    run();
    const auto t1 = std::chrono::steady_clock::now();
    best = std::min(best, std::chrono::duration<double, std::micro>(t1 - t0).count() / n);
  }
  return best;
}

volatile double sink = 0.0;

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) {
    std::cerr << "usage: " << argv[0] << " POSES [--passes K] [--values]\n";
    return 2;
  }
  int passes = 5;
  bool values = false;
  for (int k = 2; k < argc; ++k) {
    if (!std::strcmp(argv[k], "--passes") && k + 1 < argc) passes = std::atoi(argv[++k]);
    if (!std::strcmp(argv[k], "--values")) values = true;
  }
  std::ifstream in(argv[1]);
  if (!in) {
    std::cerr << "cannot read " << argv[1] << "\n";
    return 2;
  }
  int p;
  in >> p;
  Body body[2];
  for (auto& b : body) {
    int n;
    in >> n;
    b.vert.resize(n);
    for (auto& v : b.vert) in >> v[0] >> v[1] >> v[2];
    in >> b.inradius;
  }
  int N;
  in >> N;
  std::vector<dgd::Transform3r> tf1(N), tf2(N);
  for (int k = 0; k < N; ++k) {
    for (auto* tf : {&tf1[k], &tf2[k]}) {
      tf->setIdentity();
      Vec3r c;
      in >> c[0] >> c[1] >> c[2];
      for (int r = 0; r < 3; ++r)
        for (int s = 0; s < 3; ++s) in >> (*tf)(r, s);
      tf->block<3, 1>(0, 3) = c;
    }
  }
  if (!in) {
    std::cerr << "malformed pose file\n";
    return 2;
  }
  const PrescribedSupport smooth1(body[0].vert, p, body[0].inradius);
  const PrescribedSupport smooth2(body[1].vert, p, body[1].inradius);
  const dgd::Polytope sharp1(body[0].vert, body[0].inradius);
  const dgd::Polytope sharp2(body[1].vert, body[1].inradius);
  const dgd::Settings settings;
  using S = PrescribedSupport;
  using P = dgd::Polytope;

  std::vector<double> trn_sigma(N), cp_sigma(N);
  std::vector<int> trn_iter(N);
  std::vector<int> trn_ok(N);
  const double t_trn = best_us_per_pair([&] {
    for (int k = 0; k < N; ++k) {
      dgd::Output<3> out;
      trn_sigma[k] = dgd::GrowthDistanceTrnTpl<3, S, S>(&smooth1, tf1[k], &smooth2, tf2[k],
                                                         settings, out);
      trn_iter[k] = out.iter;
      trn_ok[k] = out.status == dgd::SolutionStatus::Optimal;
    }
  }, N, passes);
  const double t_trn_grad = best_us_per_pair([&] {
    for (int k = 0; k < N; ++k) {
      dgd::Output<3> out;
      dgd::TotalDerivative<3> td;
      dgd::GrowthDistanceTrnTpl<3, S, S>(&smooth1, tf1[k], &smooth2, tf2[k], settings, out);
      dgd::GdGradientTpl(tf1[k], tf2[k], settings, out, td);
      sink = sink + td.d_gd_tf1[0];
    }
  }, N, passes);
  const double t_cp = best_us_per_pair([&] {
    for (int k = 0; k < N; ++k) {
      dgd::Output<3> out;
      cp_sigma[k] = dgd::GrowthDistanceCpTpl<dgd::BcSolverType::LU, 3, P, P>(
          &sharp1, tf1[k], &sharp2, tf2[k], settings, out);
    }
  }, N, passes);
  const double t_cp_grad = best_us_per_pair([&] {
    for (int k = 0; k < N; ++k) {
      dgd::Output<3> out;
      dgd::TotalDerivative<3> td;
      dgd::GrowthDistanceCpTpl<dgd::BcSolverType::LU, 3, P, P>(&sharp1, tf1[k], &sharp2,
                                                               tf2[k], settings, out);
      dgd::GdGradientTpl(tf1[k], tf2[k], settings, out, td);
      sink = sink + td.d_gd_tf1[0];
    }
  }, N, passes);
  int ok = 0;
  double iters = 0.0;
  for (int k = 0; k < N; ++k) {
    ok += trn_ok[k];
    iters += trn_iter[k];
  }
  std::printf("time trn %.4f\ntime trn_grad %.4f\ntime cp %.4f\ntime cp_grad %.4f\n", t_trn,
              t_trn_grad, t_cp, t_cp_grad);
  std::printf("stat trn_optimal %d\nstat trn_iterations %.3f\n", ok, iters / N);
  if (values)
    for (int k = 0; k < N; ++k)
      std::printf("value %d %.17g %d %.17g\n", k, trn_sigma[k], trn_iter[k], cp_sigma[k]);
  return 0;
}

"""The estimate's covariance: against a finite-difference Hessian of the cost, coverage on a
problem whose model is exact, and the calibration from known truths."""

from __future__ import annotations

import math

import pytest
import torch

import torchgpe as tg
from torchgpe.estimation import (CovarianceCalibration, calibrate_covariance, chi2_quantile,
                                 coverage, mahalanobis2)
from torchgpe.estimation.uncertainty import laplace_covariance

F64 = torch.float64
STD = 0.0005  # reading noise (N, N m) of the exact-model problem
XI_TRUE = torch.tensor([1.5e-3, -1.0e-3, math.radians(2.0)], dtype=F64)
TILTS = ((0.0, 0.4, 0.0), (0.0, -0.4, 0.0), (-0.4, 0.25, 0.0))


@pytest.fixture(scope="module")
def exact_problem():
    """A box held in a gripper touches a table with one corner per step; the readings are
    the model's own at ``XI_TRUE``, with a force inside the cone. One contact and no
    penalties (k1 = k2 = 0): the residuals are smooth, zero at the truth, and the model
    whitens by the true noise covariance, so the Laplace covariance is exact to first order."""
    box = tg.SupportGeometry.box([0.02, 0.015, 0.05], p=20.0)
    table = tg.SupportGeometry.box([0.3, 0.3, 0.05], p=20.0)
    nominal = torch.tensor([0.0, 0.0, -0.06, 1.0, 0.0, 0.0, 0.0], dtype=F64)
    model = tg.ContactModel(box, table, tg.PlanarGraspOffset(nominal), tg.WristForceTorqueSensor(),
                            k1=0.0, k2=0.0, smoothing=1e-9,
                            covariance=STD ** 2 * torch.eye(6, dtype=F64),
                            environment_pose=torch.tensor([0, 0, -0.05, 1, 0, 0, 0], dtype=F64))
    q = tg.axis_angle_to_quaternion(torch.tensor(TILTS, dtype=F64))
    fp = torch.cat((torch.tensor([[0.01, 0.0, 0.12], [-0.01, 0.0, 0.12], [0.0, 0.01, 0.12]],
                                 dtype=F64), q), -1)
    with torch.no_grad():
        X = tg.pose_compose(fp, model.parameterization(XI_TRUE).expand(3, 7))
        r = tg.growth_distance(box, X, table, model.environment_pose)
        P = model.sensor(r.point.reshape(3, 1, 3), -r.normal.reshape(3, 1, 3), fp)
        gamma = (P @ torch.tensor([8.0, 0.6, -0.4], dtype=F64)).squeeze(-1)
    assert float(model(XI_TRUE, fp, gamma).cost) < 1e-14  # the cone barrier's ridge
    return model, fp, gamma


def test_covariance_is_the_inverse_finite_difference_hessian(exact_problem):
    """At a zero residual the Gauss-Newton J^T J is the cost's Hessian: the covariance
    equals the inverse of a central-difference Hessian of the cost."""
    model, fp, gamma = exact_problem
    cov = laplace_covariance(model, XI_TRUE, fp, gamma)
    h = torch.tensor([2e-5, 2e-5, 2e-4], dtype=F64)
    E = torch.diag(h)

    def cost(x):
        return float(model(x, fp, gamma).cost)

    H = torch.empty(3, 3, dtype=F64)
    for a in range(3):
        for b in range(3):
            H[a, b] = (cost(XI_TRUE + E[a] + E[b]) - cost(XI_TRUE + E[a] - E[b])
                       - cost(XI_TRUE - E[a] + E[b]) + cost(XI_TRUE - E[a] - E[b])) \
                / (4 * h[a] * h[b])
    torch.testing.assert_close(cov, torch.linalg.inv(H), rtol=2e-3, atol=0)


def _draws(exact_problem, model, draws):
    _, fp, gamma = exact_problem
    noisy = gamma + STD * torch.randn((draws,) + gamma.shape,
                                      generator=torch.Generator().manual_seed(21), dtype=F64)
    lim = torch.tensor([5e-3, 5e-3, 0.1], dtype=F64)
    est = tg.GaussNewtonEstimator(model, tg.uniform_prior(-lim, lim), bounds=(-3 * lim, 3 * lim),
                                  covariance=True, num_starts=1)
    r = est(fp.expand((draws,) + fp.shape), noisy)
    assert bool(r.converged.all())
    return r.xi.detach() - XI_TRUE, r.covariance


DRAWS = 2000


def _band(level):  # three binomial standard deviations of a coverage over DRAWS draws
    return 3 * math.sqrt(level * (1 - level) / DRAWS)


def test_coverage_is_nominal_where_the_model_is_exact(exact_problem):
    """2000 draws of Gaussian reading noise: the truth lies inside the 68% and 95% ellipsoids
    of the estimate's covariance to three binomial standard deviations (3.1 and 1.5
    points), and the predicted spread is the empirical one to 5% (three standard
    deviations of a standard deviation over 2000 draws)."""
    model = exact_problem[0]
    err, cov = _draws(exact_problem, model, DRAWS)
    for level in (0.68, 0.95):
        assert abs(coverage(err, cov, level) - level) <= _band(level), level
    predicted = cov.median(0).values.diagonal().sqrt()
    torch.testing.assert_close(err.std(0), predicted, rtol=0.05, atol=0)


def test_coverage_with_the_estimated_noise_scale_follows_its_dof(exact_problem):
    """Without a reading covariance the estimator scales (J^T J)^-1 by s^2 = ||r||^2 / dof
    of each draw, dof = T n - n_xi - (the force fits' 3 per free contact and step); d^2 /
    n_xi then follows F(n_xi, dof) (a linear model's exact law), so its quantiles cover at
    the nominal rate. Leaving the forces' 9 out (dof 15 for 6) covered 30% at 68%."""
    from scipy.stats import f as f_dist

    model = exact_problem[0]
    plain = tg.ContactModel(model.object_geometry, model.environment_geometry,
                            model.parameterization, model.sensor, k1=0.0, k2=0.0,
                            smoothing=1e-9, environment_pose=model.environment_pose)
    err, cov = _draws(exact_problem, plain, DRAWS)
    _, fp, gamma = exact_problem
    n, dof = 3, 3 * 6 - 3 - 3 * 3
    assert float(plain.force_dof(XI_TRUE, fp, gamma)) == pytest.approx(9.0, abs=1e-6)
    d2 = mahalanobis2(err, cov)
    for level in (0.68, 0.95):
        covered = float((d2 / n <= f_dist.ppf(level, n, dof)).double().mean())
        assert abs(covered - level) <= _band(level), (level, covered)


def _spd(gen, n, scale):
    A = torch.randn(n, n, generator=gen, dtype=F64)
    return scale * (A @ A.T / n + 0.2 * torch.eye(n, dtype=F64))


def test_calibration_recovers_a_missing_model_error(gen):
    """Errors drawn from N(0, Sigma + M) with only Sigma reported: the fit finds M and a
    scale near 1, and fresh draws are covered at the nominal level."""
    n, N = 3, 4000
    units = torch.tensor([1e-3, 1e-3, 1e-2], dtype=F64)  # metres and radians mixed
    U = torch.diag(units)
    M = U @ _spd(gen, n, 4.0) @ U
    sig = torch.stack([U @ _spd(gen, n, 0.5) @ U for _ in range(N)])
    L = torch.linalg.cholesky(sig + M)
    err = (L @ torch.randn(N, n, 1, generator=gen, dtype=F64)).squeeze(-1)
    assert coverage(err, sig, 0.95) < 0.6  # overconfident as reported
    cal = calibrate_covariance(err[:2000], sig[:2000], level=0.95)
    assert isinstance(cal, CovarianceCalibration) and cal.num_samples == 2000
    assert 0.85 < cal.scale < 1.15
    torch.testing.assert_close(cal.model_error, M, rtol=0.2, atol=0.1 * float(M.abs().max()))
    assert bool((torch.linalg.eigvalsh(cal.model_error / (units[:, None] * units)) >= -1e-9).all())
    for level in (0.68, 0.95):
        assert abs(coverage(err[2000:], cal.apply(sig[2000:]), level) - level) < 0.03


def test_calibration_shrinks_an_overcautious_covariance(gen):
    n, N = 3, 2000
    sig = torch.eye(n, dtype=F64).expand(N, n, n)
    err = 0.3 * torch.randn(N, n, generator=gen, dtype=F64)
    cal = calibrate_covariance(err, sig)
    assert float(cal.model_error.abs().max()) < 1e-12
    assert 0.07 < cal.scale < 0.11  # 0.3^2
    assert abs(coverage(err, cal.apply(sig), 0.95) - 0.95) < 0.01


def test_estimator_applies_a_calibration(exact_problem):
    model, fp, gamma = exact_problem
    lim = torch.tensor([5e-3, 5e-3, 0.1], dtype=F64)
    prior = tg.uniform_prior(-lim, lim)
    cal = CovarianceCalibration(torch.diag(torch.tensor([1e-6, 4e-6, 1e-4], dtype=F64)), 2.0,
                                0.95, 10)
    plain = tg.GaussNewtonEstimator(model, prior, covariance=True, num_starts=1)(fp, gamma)
    calibrated = tg.GaussNewtonEstimator(model, prior, covariance=cal, num_starts=1)(fp, gamma)
    torch.testing.assert_close(calibrated.covariance,
                               2.0 * (plain.covariance + cal.model_error))
    with pytest.raises(TypeError, match="covariance"):
        tg.GaussNewtonEstimator(model, prior, covariance="yes")


def test_mahalanobis_and_errors():
    e = torch.tensor([[1.0, 0.0], [0.0, 2.0]], dtype=F64)
    cov = torch.stack([torch.eye(2, dtype=F64), torch.full((2, 2), float("inf"), dtype=F64)])
    d2 = mahalanobis2(e, cov)
    assert float(d2[0]) == 1.0 and math.isinf(float(d2[1]))
    sing = torch.zeros(2, 2, 2, dtype=F64)
    assert bool(torch.isinf(mahalanobis2(e, sing)).all())
    assert abs(chi2_quantile(0.95, 3) - 7.8147) < 1e-3
    with pytest.raises(ValueError, match="covariance"):
        mahalanobis2(e, torch.eye(2, dtype=F64))
    with pytest.raises(ValueError, match="level"):
        chi2_quantile(1.5, 3)
    with pytest.raises(ValueError, match="dof"):
        chi2_quantile(0.5, 0)
    with pytest.raises(ValueError, match="at least 19"):
        calibrate_covariance(e, torch.eye(2, dtype=F64).expand(2, 2, 2))
    with pytest.raises(ValueError, match=r"\(N, n\)"):
        calibrate_covariance(e.expand(2, 2, 2), torch.eye(2, dtype=F64).expand(2, 2, 2, 2))


@pytest.mark.parametrize("path", ["compiled", "pytorch-loop"])
@pytest.mark.parametrize("with_prior", [False, True])
def test_covariance_comes_from_the_last_lm_jacobian(path, with_prior, monkeypatch):
    from torchgpe import _kernels

    if path == "compiled" and not _kernels.available():
        pytest.skip("kernels disabled")
    """With covariance_from_last_step the covariance is built from the LM's own last
    Jacobian, not one more: it equals laplace_covariance at the estimate to the solvers'
    tolerance, on both paths, with and without a prior term (whose rows the compiled path
    adds after the call)."""
    import torchgpe.estimation.gauss_newton as gn_mod
    import torchgpe.estimation.uncertainty as unc_mod
    from torchgpe.datasets import peg_in_hole as pih

    from _problems import XI_TRUE as XI_PEG, make_model, synthetic_problem

    spec, model = make_model()
    if with_prior:
        model = model.with_terms([tg.PriorTerm(torch.zeros(3, dtype=F64),
                                               std=torch.tensor([2e-3, 2e-3, 0.03], dtype=F64))])
    fp, gamma = synthetic_problem(model, spec, XI_PEG[0])
    noisy = gamma + 0.05 * torch.randn((3,) + gamma.shape,
                                       generator=torch.Generator().manual_seed(3), dtype=F64)
    calls = []
    real = gn_mod.model_jacobian
    for mod in (gn_mod, unc_mod):
        monkeypatch.setattr(mod, "model_jacobian",
                            lambda *a, **k: calls.append(1) or real(*a, **k))
    prior, bounds = pih.offset_prior()
    r = tg.make_estimator(model, prior, bounds=bounds, covariance=True,
                          covariance_from_last_step=True,
                          backend="torch" if path == "pytorch-loop" else None)(
        fp, noisy, generator=torch.Generator().manual_seed(0))
    n_calls = len(calls)
    ref = laplace_covariance(model, r.xi.detach(), fp, noisy)
    torch.testing.assert_close(r.covariance, ref, rtol=2e-5, atol=0)
    if path == "compiled":
        assert n_calls == 0  # no Jacobian beyond the compiled LM's own


def test_calibration_is_not_inflated_by_a_few_overconfident_estimates(gen):
    """90% of the estimates have honest covariances; 10% report a covariance 1e4 times
    too small. Covering them by the unexplained moment and a scale widens every
    covariance (median std 1.9 for errors of spread 1); a model-error floor covers them at
    the errors' own size instead."""
    n, N = 3, 4000
    honest = torch.eye(n, dtype=F64).expand(N, n, n).clone()
    err = torch.randn(N, n, generator=gen, dtype=F64)
    tiny = torch.rand(N, generator=gen) < 0.1
    sig = torch.where(tiny[:, None, None], 1e-4 * honest, honest)
    cal = calibrate_covariance(err[:2000], sig[:2000], level=0.95)
    out = cal.apply(sig[2000:])
    assert coverage(err[2000:], out, 0.95) >= 0.93
    median_std = float(out.diagonal(dim1=-2, dim2=-1).sqrt().median())
    assert median_std < 1.2  # the errors' spread is 1

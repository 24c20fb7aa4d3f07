"""The estimators' honesty: the fit test against a known noise (INCONSISTENT), the
escalation with more starts, the no-contact status, and the readings' units."""

import pytest
import torch
from scipy.stats import chi2

import torchgpe as tg
from torchgpe import SolverStatus
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.estimation.fit import fit_test

F64 = torch.float64
BACKENDS = ("compiled", "torch")


@pytest.fixture(scope="module")
def sim():
    """Readings simulated by the rect peg's own model (so that its noise explains them)."""
    spec = pih.rect_peg()
    data = pih.generate_datasets(spec, 4, seed=0)
    model = pih.nominal_model(spec)
    s = tg.simulate_readings(model, data.xi, data.gripper_poses, noise_std=0.02,
                             generator=torch.Generator().manual_seed(7))
    return spec, model, data, s


def _estimator(model, method="gauss-newton", **kw):
    prior, bounds = pih.offset_prior()
    if method == "particle-filter":
        kw.setdefault("num_particles", 25)
    return tg.make_estimator(model, prior, method, bounds=bounds, **kw)


def test_the_fit_test_is_the_chi_square_of_the_whitened_residual(sim):
    spec, model, data, s = sim
    r = _estimator(model, noise=0.02)(s.frame_poses, s.gamma,
                                      generator=torch.Generator().manual_seed(1))
    assert r.fit is not None and bool(r.converged.all())
    # by hand: the model at the estimate (its stage's bodies), the readings' rows / noise
    model_k = model if int(r.stage[0]) == 0 else model.sharpened(*r.schedule[int(r.stage[0])])
    out = model_k(r.xi.detach(), s.frame_poses, s.gamma)
    T, n = s.gamma.shape[-2:]
    stat = (out.residual[..., :T * n] / 0.02).square().sum(-1)
    dof = T * n - 3 - model_k.force_dof(r.xi.detach(), s.frame_poses, s.gamma)
    i = int((r.stage == r.stage[0]).nonzero()[0])
    torch.testing.assert_close(r.fit.statistic[i], stat[i], rtol=1e-6, atol=0)
    torch.testing.assert_close(r.fit.dof[i], dof[i], rtol=1e-9, atol=1e-9)
    assert float(r.fit.p_value[i]) == pytest.approx(float(chi2.sf(float(stat[i]),
                                                                  float(dof[i]))), rel=1e-9)
    # the noise explains readings of this very model: no estimate is inconsistent
    assert bool((r.fit.p_value > 1e-3).all())


@pytest.mark.parametrize("method", ["gauss-newton", "particle-filter"])
def test_a_noise_that_cannot_explain_the_residual_is_inconsistent(sim, method):
    spec, model, data, s = sim
    r = _estimator(model, method, noise=0.002)(s.frame_poses, s.gamma,
                                               generator=torch.Generator().manual_seed(1))
    assert r.status.tolist() == [int(SolverStatus.INCONSISTENT)] * 4
    assert not bool(r.converged.any()) and bool((r.fit.p_value < 1e-3).all())
    # the same with the noise as the model's covariance
    cov_model = tg.ContactModel(model.object_geometry, model.environment_geometry,
                                model.parameterization, model.sensor, friction=spec.friction,
                                covariance=(0.002 ** 2) * torch.eye(6, dtype=F64),
                                environment_pose=model.environment_pose)
    r2 = _estimator(cov_model, method)(s.frame_poses, s.gamma,
                                       generator=torch.Generator().manual_seed(1))
    assert r2.status.tolist() == [int(SolverStatus.INCONSISTENT)] * 4


def test_a_wrong_minimum_is_escalated_to_the_right_one():
    """Readings of the model itself (with sharp cones, so that its noise explains them):
    from the prior's centre alone, one problem ends in a wrong minimum. With a known noise
    the fit test rejects it (INCONSISTENT) and more starts from the prior find the
    minimum the noise explains; without a noise level, two starts that disagree call for
    the same escalation."""
    spec = pih.rect_peg()
    data = pih.generate_datasets(spec, 4, seed=0)
    model = pih.nominal_model(spec, smoothing=1e-7)
    s = tg.simulate_readings(model, data.xi, data.gripper_poses, noise_std=1e-3,
                             generator=torch.Generator().manual_seed(7))
    # (classic LM on both paths: the same iterations, compiled or not)
    kw = dict(num_starts=1, noise=1e-3, sharpen=None, damping_factors=(1.0,))
    stuck = _estimator(model, escalation_draws=0, **kw)(
        s.frame_poses, s.gamma, generator=torch.Generator().manual_seed(3))
    fixed = _estimator(model, **kw)(s.frame_poses, s.gamma,
                                    generator=torch.Generator().manual_seed(3))
    err = lambda r: (r.xi.detach() - data.xi).norm(dim=-1)  # noqa: E731
    assert stuck.status.tolist() == [0, 0, int(SolverStatus.INCONSISTENT), 0]
    assert float(err(stuck)[2]) > 1.5e-2 and float(stuck.fit.p_value[2]) < 1e-10
    assert fixed.status.tolist() == [0, 0, 0, 0] and float(err(fixed)[2]) < 3e-3
    assert bool((fixed.fit.p_value > 1e-3).all())
    assert int(fixed.iterations[2]) > int(stuck.iterations[2])  # the escalation's work
    # no noise level: starts that end at different costs call for the escalation (which
    # the iterations show), and the best minimum wins
    two = torch.tensor([[0.0, 0.0, 0.0], [2.9e-3, -2.9e-3, 0.05]], dtype=F64)
    runs = [_estimator(model, num_starts=2, sharpen=None, escalation_draws=k,
                       damping_factors=(1.0,))(
        s.frame_poses, s.gamma, initial_xi=two, generator=torch.Generator().manual_seed(3))
        for k in (0, 32)]
    assert int(runs[1].iterations[2]) > int(runs[0].iterations[2])
    assert float(runs[1].cost[2]) <= float(runs[0].cost[2]) and float(err(runs[1])[2]) < 3e-3


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", ["gauss-newton", "particle-filter"])
def test_readings_without_contact_give_no_contact(sim, backend, method, monkeypatch):
    from torchgpe import _kernels

    if backend == "compiled" and not _kernels.available():
        pytest.skip("kernels disabled")
    spec, _, data, s = sim
    model = pih.nominal_model(spec)
    if backend == "torch":
        model.backend = "torch"
    zero = torch.zeros_like(s.gamma)
    r = _estimator(model, method)(s.frame_poses, zero, generator=torch.Generator().manual_seed(1))
    assert r.status.tolist() == [int(SolverStatus.NO_CONTACT)] * 4
    assert r.backend == ("torch" if backend == "torch" else "compiled")
    # with a noise level, noise alone is no contact either; real readings are
    noise = 0.01 * torch.randn(zero.shape, generator=torch.Generator().manual_seed(2),
                               dtype=F64)
    r = _estimator(model, method, noise=0.01)(s.frame_poses, zero + noise,
                                              generator=torch.Generator().manual_seed(1))
    assert r.status.tolist() == [int(SolverStatus.NO_CONTACT)] * 4
    r = _estimator(model, method, noise=0.02)(s.frame_poses, s.gamma,
                                              generator=torch.Generator().manual_seed(1))
    assert int(SolverStatus.NO_CONTACT) not in r.status.tolist()


def test_no_pair_within_the_horizon_is_no_contact(sim):
    spec, _, data, s = sim
    base = pih.nominal_model(spec)
    model = tg.ContactModel(base.object_geometry, base.environment_geometry,
                            base.parameterization, base.sensor, friction=spec.friction,
                            horizon=0.05, environment_pose=base.environment_pose)
    lifted = s.frame_poses.clone()
    lifted[..., 2] += 0.2  # 20 cm above the hole, with readings as if in contact
    r = _estimator(model)(lifted, s.gamma, generator=torch.Generator().manual_seed(1))
    assert r.status.tolist() == [int(SolverStatus.NO_CONTACT)] * 4
    r = _estimator(model)(s.frame_poses, s.gamma, generator=torch.Generator().manual_seed(1))
    assert int(SolverStatus.NO_CONTACT) not in r.status.tolist()


def test_noise_and_reading_scale_are_checked(sim):
    spec, model, data, s = sim
    for bad in (0.0, -1.0, [0.1, 0.2], float("nan")):
        with pytest.raises(ValueError, match="noise"):
            _estimator(model, noise=bad)
    cov_model = tg.ContactModel(model.object_geometry, model.environment_geometry,
                                model.parameterization, model.sensor,
                                covariance=torch.eye(6, dtype=F64))
    with pytest.raises(ValueError, match="noise is given twice"):
        _estimator(cov_model, noise=0.1)
    with pytest.raises(ValueError, match="not both"):
        tg.ContactModel(model.object_geometry, model.environment_geometry,
                        model.parameterization, model.sensor, covariance=torch.eye(6, dtype=F64),
                        reading_scale=0.5)
    with pytest.raises(ValueError, match="reading_scale"):
        tg.ContactModel(model.object_geometry, model.environment_geometry,
                        model.parameterization, model.sensor, reading_scale=[1.0, 2.0])
    with pytest.raises(ValueError, match="fit_level"):
        _estimator(model, fit_level=2.0)


def test_a_reading_scale_whitens_without_claiming_the_noise(sim):
    """``reading_scale=s`` gives the residuals of ``covariance=s^2 I`` but leaves the noise
    unknown: no fit test, and the covariance's ``s^2`` from the residual."""
    spec, model, data, s = sim
    args = (model.object_geometry, model.environment_geometry, model.parameterization,
            model.sensor)
    kw = dict(friction=spec.friction, environment_pose=model.environment_pose)
    scaled = tg.ContactModel(*args, reading_scale=0.5, **kw)
    noisy = tg.ContactModel(*args, covariance=0.25 * torch.eye(6, dtype=F64), **kw)
    xi = data.xi + 1e-4
    a, b = scaled(xi, s.frame_poses, s.gamma), noisy(xi, s.frame_poses, s.gamma)
    torch.testing.assert_close(a.residual, b.residual, rtol=1e-12, atol=1e-15)
    assert not scaled.whitens_noise and noisy.whitens_noise
    r = _estimator(scaled, covariance=True)(s.frame_poses, s.gamma,
                                            generator=torch.Generator().manual_seed(1))
    assert r.fit is None
    r_n = _estimator(scaled, covariance=True, noise=0.02)(
        s.frame_poses, s.gamma, generator=torch.Generator().manual_seed(1))
    assert r_n.fit is not None and bool((r_n.fit.p_value > 1e-3).all())

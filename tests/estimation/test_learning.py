"""Learning through the estimator: the implicit derivative of xi* with respect to learned
geometry, the learned initialiser, and batched dataset generation."""

import pytest
import torch

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.applications.learning import (DiagonalWhitener, LearnedInitializer, learnable_noise,
                                          train_initializer)
from torchgpe.geometry import learnable_geometry

from _problems import F64, XI_TRUE, make_model, synthetic_problem


def test_implicit_derivative_of_the_estimate_wrt_learned_tensors():
    """d xi* / d (log-scales, raw p) from the estimator's implicit backward, against central
    differences of re-estimation (tight LM tolerances, so that the re-estimates are the
    optimum itself, on readings whose optimum is well conditioned: in a flat valley of
    the cost the exact optimum's derivative is large and LM stops anywhere in the valley)."""
    spec, model = make_model()
    fp, gamma = synthetic_problem(model, spec, XI_TRUE[0])
    gamma = gamma + 0.02 * torch.randn(gamma.shape, generator=torch.Generator().manual_seed(3),
                                       dtype=F64)
    learnable_geometry(model.object_geometry.pieces[0])
    prior, bounds = pih.offset_prior()
    est = tg.make_estimator(model, prior, num_starts=1, newton_polish=4, bounds=bounds,
                            tol=1e-12, step_tol=1e-12)
    with torch.no_grad():
        start = est(fp, gamma).xi.unsqueeze(0)
    params = [q for q in model.parameters() if q.requires_grad]
    assert len(params) == 2
    w = torch.tensor([1.0, -2.0, 30.0], dtype=F64)
    grads = torch.autograd.grad((est(fp, gamma, initial_xi=start).xi * w).sum(), params)

    def weighted():
        with torch.no_grad():
            return float((est(fp, gamma, initial_xi=start).xi * w).sum())

    for prm, grad, index, h in ((params[0], grads[0], (0,), 1e-4),
                                (params[0], grads[0], (1,), 1e-4),
                                (params[0], grads[0], (2,), 1e-4),
                                (params[1], grads[1], (), 1e-3)):
        with torch.no_grad():
            base = prm[index].clone()
            prm[index] = base + h
            up = weighted()
            prm[index] = base - h
            down = weighted()
            prm[index] = base
        assert float(grad[index]) != 0
        assert (up - down) / (2 * h) == pytest.approx(float(grad[index]), rel=3e-3, abs=1e-8)


@pytest.mark.parametrize("make", [pih.rect_peg, pih.hex_peg])
def test_implicit_derivative_on_simulated_contact_data(make):
    """On MuJoCo data the optimum has contacts within a relative gap of ~1e-5 of zero,
    where the penalties switch on: the implicit derivative (default step) must still match
    re-estimation there. A true peg 3% longer than the nominal model, d xi* / d (z scale)."""
    nominal = make()
    true = pih.perturbed_peg(nominal, (0.95, 1.05, 1.03), 1.2e-3)
    data = pih.generate_datasets(true, 3, seed=1)
    gamma = data.noisy_gamma(1e-3, torch.Generator().manual_seed(0))
    model = pih.nominal_model(nominal)
    learnable_geometry(model.object_geometry.pieces[0], p=False)
    # (bounds wider than the prior: the longer peg's optimum lies beyond the prior's box)
    prior, bounds = pih.offset_prior(bounds_factor=3.0)
    est = tg.make_estimator(model, prior, num_starts=1, newton_polish=3, bounds=bounds,
                            tol=1e-10, step_tol=1e-12)
    with torch.no_grad():
        start = tg.make_estimator(model, prior, bounds=bounds)(
            data.gripper_poses, gamma, generator=torch.Generator().manual_seed(0)).xi
    start = est(data.gripper_poses, gamma, initial_xi=start.unsqueeze(-2)).xi.detach()
    xi = est(data.gripper_poses, gamma, initial_xi=start.unsqueeze(-2)).xi
    s = model.object_geometry.pieces[0].parametrizations.vertices.original
    implicit = torch.stack([torch.stack([torch.autograd.grad(xi[i, j], s, retain_graph=True)[0][2]
                                         for j in range(3)]) for i in range(3)])
    with torch.no_grad():
        base = s[2].clone()
        s[2] = base + 1e-4
        up = est(data.gripper_poses, gamma, initial_xi=start.unsqueeze(-2)).xi
        s[2] = base - 1e-4
        down = est(data.gripper_poses, gamma, initial_xi=start.unsqueeze(-2)).xi
        s[2] = base
    fd = (up - down) / 2e-4
    # dz / d(z scale) is about the peg's half-height (0.05 m): a longer peg, a higher grasp
    assert bool((fd[:, 1] > 0.03).all())
    # the differences are as precise as the re-estimates: PyTorch's growth distance stops
    # at its tolerance, about 1e-7 m of xi here, 5e-4 after the division by 2e-4
    atol = 2e-4 if est.path()[0] == "compiled" else 1e-3
    torch.testing.assert_close(implicit, fd, rtol=0.03, atol=atol)


# ---------------------------------------------------------------- learnable reading weights
def _well_conditioned_problem():
    spec, model = make_model()
    fp, gamma = synthetic_problem(model, spec, XI_TRUE[0])
    gamma = gamma + 0.02 * torch.randn(gamma.shape, generator=torch.Generator().manual_seed(3),
                                       dtype=F64)
    return model, fp, gamma


def test_learnable_noise_keeps_the_estimate_and_differentiates_it():
    """With std = 1 the estimate equals the plain model's (the compiled path still runs under
    no_grad); d xi* / d log_std matches re-estimation."""
    plain, fp, gamma = _well_conditioned_problem()
    model, _, _ = _well_conditioned_problem()
    learnable_noise(model, std=1.0)
    assert [n for n, _ in model.named_parameters()] == ["parametrizations.whitener.original"]
    torch.testing.assert_close(model.whitener, torch.eye(6, dtype=F64), rtol=0, atol=0)
    prior, bounds = pih.offset_prior()
    kw = dict(num_starts=1, newton_polish=4, bounds=bounds, tol=1e-12, step_tol=1e-12)
    with torch.no_grad():
        ref = tg.make_estimator(plain, prior, **kw)(fp, gamma).xi
        got = tg.make_estimator(model, prior, **kw)(fp, gamma).xi
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)
    est = tg.make_estimator(model, prior, **kw)
    start = ref.unsqueeze(0)
    log_std = model.parametrizations.whitener.original
    w = torch.tensor([1.0, -2.0, 30.0], dtype=F64)
    grad, = torch.autograd.grad((est(fp, gamma, initial_xi=start).xi * w).sum(), log_std)
    assert float(grad.abs().max()) > 0
    for c, h in ((0, 1e-4), (4, 1e-4)):
        with torch.no_grad():
            base = log_std[c].clone()
            log_std[c] = base + h
            up = float((est(fp, gamma, initial_xi=start).xi * w).sum())
            log_std[c] = base - h
            down = float((est(fp, gamma, initial_xi=start).xi * w).sum())
            log_std[c] = base
        assert (up - down) / (2 * h) == pytest.approx(float(grad[c]), rel=3e-3, abs=1e-9)


def test_whitener_parametrization_gradcheck_and_errors():
    log_std = torch.randn(6, dtype=F64, generator=torch.Generator().manual_seed(0))
    assert torch.autograd.gradcheck(DiagonalWhitener(), (log_std.requires_grad_(),))
    _, model = make_model(covariance=torch.diag(torch.arange(1.0, 7.0, dtype=F64)))
    learnable_noise(model)  # from the model's diagonal covariance
    torch.testing.assert_close(torch.exp(model.parametrizations.whitener.original),
                               torch.arange(1.0, 7.0, dtype=F64).sqrt())
    with pytest.raises(ValueError, match="already"):
        learnable_noise(model)
    full = torch.eye(6, dtype=F64) + 0.1
    _, dense = make_model(covariance=full)
    with pytest.raises(ValueError, match="not diagonal"):
        learnable_noise(dense)
    _, fresh = make_model()
    with pytest.raises(ValueError, match="std"):
        learnable_noise(fresh, std=-1.0)


# ---------------------------------------------------------------- the learned initialiser
def _linear_problems(n, gen):
    """Readings and frame poses that are a fixed smooth function of xi (T = 3, n = 6)."""
    xi = (2 * torch.rand(n, 3, generator=gen, dtype=F64) - 1) * torch.tensor(
        [3e-3, 3e-3, 0.05], dtype=F64)
    A = torch.randn(3, 18, generator=torch.Generator().manual_seed(7), dtype=F64)
    gamma = (xi / torch.tensor([3e-3, 3e-3, 0.05], dtype=F64)) @ A
    gamma = torch.tanh(gamma).reshape(n, 3, 6) * 10
    fp = torch.zeros(n, 3, 7, dtype=F64)
    fp[..., 3] = 1.0
    fp[..., 2] = xi[:, 1:2] * 0.5  # the touch height follows dz
    return fp, gamma, xi


def test_learned_initializer_trains_and_starts_the_estimator():
    gen = torch.Generator().manual_seed(0)
    fp, gamma, xi = _linear_problems(512, gen)
    vfp, vg, vxi = _linear_problems(64, gen)
    lim = torch.tensor([3e-3, 3e-3, 0.05], dtype=F64)
    init = LearnedInitializer(3, 6, 3, hidden=(64, 64), low=-lim, high=lim)
    with torch.no_grad():
        before = float((((init(vfp, vg) - vxi) / lim) ** 2).sum(-1).mean())
    hist = train_initializer(init, fp, gamma, xi, epochs=60, noise_std=1e-3,
                             validation=(vfp, vg, vxi), generator=torch.Generator().manual_seed(1))
    assert len(hist["train"]) == len(hist["validation"]) == 60
    with torch.no_grad():
        after = float((((init(vfp, vg) - vxi) / lim) ** 2).sum(-1).mean())
    assert after < 0.02 * before and after == pytest.approx(min(hist["validation"]))
    starts = init.starts(vfp[:5], vg[:5])
    assert starts.shape == (5, 1, 3) and not starts.requires_grad
    # a channel that is constant in the noise-free data is scaled by the noise, not by 1/0
    gamma_c = gamma.clone()
    gamma_c[..., 1] = 0.0
    init.fit_normalization(fp, gamma_c, noise_std=1e-3)
    assert float(init.in_std[1]) == pytest.approx(1e-3, rel=1e-12)


def test_learned_initializer_bad_input_is_named():
    with pytest.raises(ValueError, match="num_steps"):
        LearnedInitializer(0, 6, 3)
    with pytest.raises(ValueError, match="hidden"):
        LearnedInitializer(3, 6, 3, hidden=(0,))
    with pytest.raises(ValueError, match="low and high"):
        LearnedInitializer(3, 6, 3, low=torch.ones(3, dtype=F64), high=torch.zeros(3, dtype=F64))
    init = LearnedInitializer(3, 6, 3)
    fp = torch.zeros(2, 4, 7, dtype=F64)
    with pytest.raises(ValueError, match="3 steps"):
        init(fp, torch.zeros(2, 4, 6, dtype=F64))
    with pytest.raises(ValueError, match="gamma"):
        init(torch.zeros(2, 3, 7, dtype=F64), torch.zeros(2, 3, 5, dtype=F64))
    fp, gamma, xi = _linear_problems(8, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="same number"):
        train_initializer(init, fp, gamma, xi[:4])
    with pytest.raises(ValueError, match="epochs"):
        train_initializer(init, fp, gamma, xi, epochs=0)

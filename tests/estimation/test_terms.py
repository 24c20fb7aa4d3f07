"""Additional cost terms on xi (PriorTerm): the cost, the Jacobian against forward-mode AD,
both estimators, the compiled path stepping aside, and the implicit derivative of xi*."""

from __future__ import annotations

import pytest
import torch

import torchgpe as tg
from torchgpe import _kernels
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.estimation import ContactModel, PriorTerm, model_jacobian
from _problems import F64, XI_TRUE, make_model, reference_problem


@pytest.fixture(scope="module")
def problem():
    return reference_problem()


def test_prior_adds_its_quadratic_and_its_rows(problem):
    _, model, fp, gamma = problem
    mu = torch.tensor([1e-3, 2e-3, 0.01], dtype=F64)
    Lam = torch.tensor([[4e6, 1e6, 0.0], [1e6, 9e6, 0.0], [0.0, 0.0, 1e3]], dtype=F64)
    prior_model = model.with_terms([PriorTerm(mu, Lam)])
    xi = torch.tensor([[0.0, 1e-3, 0.02], [2e-3, -1e-3, -0.01]], dtype=F64)
    a, b = model(xi, fp, gamma), prior_model(xi, fp, gamma)
    d = xi - mu
    quad = 0.5 * ((d @ Lam) * d).sum(-1)
    torch.testing.assert_close(b.cost, a.cost + quad, rtol=1e-12, atol=0)
    assert b.residual.shape[-1] == a.residual.shape[-1] + 3
    # the lean Jacobian (and its residuals) against forward-mode AD through forward()
    o_l, J_l = model_jacobian(prior_model, xi, fp, gamma, method="lean")
    o_a, J_a = model_jacobian(prior_model, xi, fp, gamma, method="forward-ad")
    torch.testing.assert_close(J_l, J_a, rtol=1e-9, atol=1e-10 * float(J_a.abs().max()))
    torch.testing.assert_close(o_l.cost, o_a.cost, rtol=1e-12, atol=0)


def test_both_estimators_follow_a_strong_prior_and_ignore_a_weak_one(problem):
    spec, model, fp, gamma = problem
    prior, bounds = pih.offset_prior()
    mu = XI_TRUE[0] + torch.tensor([1.5e-3, -1e-3, 0.02], dtype=F64)
    # on the model's own bodies (a sharpening stage is kept or not by a threshold on the
    # cost, which a weak prior may tip)
    base = tg.make_estimator(model, prior, bounds=bounds, sharpen=None)(fp, gamma).xi.detach()
    weak = model.with_terms([PriorTerm(mu, std=torch.tensor([1e3, 1e3, 1e5], dtype=F64))])
    xi_w = tg.make_estimator(weak, prior, bounds=bounds, sharpen=None)(fp, gamma).xi.detach()
    torch.testing.assert_close(xi_w, base, rtol=0, atol=1e-6)
    strong = model.with_terms([PriorTerm(mu, std=torch.tensor([1e-6, 1e-6, 1e-5], dtype=F64))])
    for method, kw in (("gauss-newton", {}), ("particle-filter", {"num_particles": 50})):
        xi_s = tg.make_estimator(strong, prior, method, bounds=bounds, **kw)(
            fp, gamma, generator=torch.Generator().manual_seed(0)).xi.detach()
        far = (base - mu).abs()
        assert bool(((xi_s - mu).abs() < 0.5 * far).all()), (method, xi_s, mu)


def test_implicit_derivative_through_a_learnable_prior_mean(problem):
    """d xi* / d mean against central differences of re-estimates (Newton-polished)."""
    spec, model, fp, gamma = problem
    noisy = gamma + 0.05 * torch.randn(gamma.shape, generator=torch.Generator().manual_seed(2),
                                       dtype=F64)
    prior, bounds = pih.offset_prior()
    std = torch.tensor([1e-3, 1e-3, 0.02], dtype=F64)

    def estimate(mean, learnable=False):
        term = PriorTerm(mean, std=std, learnable=learnable)
        est = tg.make_estimator(model.with_terms([term]), prior, bounds=bounds, newton_polish=3)
        return est(fp, noisy, initial_xi=XI_TRUE[0].unsqueeze(0)).xi, term

    mu = XI_TRUE[0] + torch.tensor([5e-4, -5e-4, 0.005], dtype=F64)
    xi, term = estimate(mu, learnable=True)
    (g,) = torch.autograd.grad(xi[1], [term.mean])
    fd = torch.zeros(3, dtype=F64)
    for k, h in enumerate((1e-5, 1e-5, 1e-4)):
        e = torch.zeros(3, dtype=F64)
        e[k] = h
        fd[k] = (estimate(mu + e)[0][1] - estimate(mu - e)[0][1]).detach() / (2 * h)
    torch.testing.assert_close(g, fd, rtol=2e-3, atol=1e-4 * float(fd.abs().max()))


def test_prior_term_names_bad_input():
    with pytest.raises(ValueError, match="exactly one"):
        PriorTerm(torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="positive definite"):
        PriorTerm(torch.zeros(3, dtype=F64), -torch.eye(3, dtype=F64))
    with pytest.raises(ValueError, match="symmetric"):
        PriorTerm(torch.zeros(2, dtype=F64), torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=F64))
    with pytest.raises(ValueError, match="std"):
        PriorTerm(torch.zeros(3, dtype=F64), std=torch.tensor([1.0, 0.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match="mean"):
        PriorTerm(torch.zeros(2, 3, dtype=F64), std=torch.ones(3, dtype=F64))
    _, model = make_model()
    with pytest.raises(TypeError, match="terms"):
        ContactModel(model.object_geometry, model.environment_geometry,
                     model.parameterization, model.sensor, terms=[object()])
    with pytest.raises(TypeError, match="terms"):
        model.with_terms([object()])


@pytest.mark.skipif(not _kernels.available(), reason="kernels disabled")
@pytest.mark.parametrize("peg", ["rect", "hexa"])
def test_compiled_estimator_with_a_prior_takes_the_python_loops_steps(peg, monkeypatch):
    """One PriorTerm runs inside the compiled LM (tg_lm_solve); it takes the same
    iterations as the PyTorch loop and lands within 1e-9 of it, on MuJoCo data; a second
    term, or another kind, makes it step aside."""
    spec = pih.rect_peg() if peg == "rect" else pih.hex_peg()
    data = pih.generate_datasets(spec, 3, seed=4)
    model = pih.nominal_model(spec)
    gamma = data.noisy_gamma(0.05, torch.Generator().manual_seed(0))
    prior, bounds = pih.offset_prior()
    mean = data.xi[0] + torch.tensor([1e-3, -1e-3, 0.01], dtype=F64)  # shared
    term = PriorTerm(mean, std=torch.tensor([2e-3, 2e-3, 0.03], dtype=F64))
    pm = model.with_terms([term])

    def run(backend=None):  # (explicit damping factors: "auto" picks per path)
        est = tg.make_estimator(pm, prior, bounds=bounds, damping_factors=(1.0,),
                                backend=backend)
        return est(data.gripper_poses, gamma, generator=torch.Generator().manual_seed(1))

    before = _kernels.calls["lm_solve"]
    r_c = run()
    assert _kernels.calls["lm_solve"] > before  # (one call per stage that ran)
    before = _kernels.calls["lm_solve"]
    r_p = run("torch")
    assert _kernels.calls["lm_solve"] == before
    assert torch.equal(r_c.iterations, r_p.iterations) and torch.equal(r_c.status, r_p.status)
    assert torch.equal(r_c.stage, r_p.stage)
    torch.testing.assert_close(r_c.xi, r_p.xi, rtol=0, atol=1e-9)
    torch.testing.assert_close(r_c.cost, r_p.cost, rtol=1e-9, atol=0)
    two = ContactModel(model.object_geometry, model.environment_geometry,
                       model.parameterization, model.sensor, k1=model.k1, k2=model.k2,
                       environment_pose=model.environment_pose, force_layer=model.force_layer,
                       terms=[term, term])
    before = _kernels.calls["lm_solve"]
    tg.make_estimator(two, prior, bounds=bounds)(data.gripper_poses[:1], gamma[:1])
    assert _kernels.calls["lm_solve"] == before

"""Learning through the estimator: the implicit derivative of xi* with respect to learned
geometry, the learned initialiser, and batched dataset generation."""

import pytest
import torch

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih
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
    prior, bounds = pih.offset_prior()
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
    torch.testing.assert_close(implicit, fd, rtol=0.03, atol=2e-4)

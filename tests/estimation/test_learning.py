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

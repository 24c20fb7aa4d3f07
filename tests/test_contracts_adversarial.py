"""Contracts found by an adversarial pass: an out-of-bounds read, stale remembered
models, moves that tunnel, and errors that named nothing (each test fails without its
fix)."""

from __future__ import annotations

import copy

import pytest
import torch

import torchgpe as tg
from torchgpe import _kernels

from estimation._problems import reference_problem

F64 = torch.float64


# ------------------------------------------------------------ a prior of the wrong width
@pytest.mark.parametrize("width", [2, 4])
@pytest.mark.parametrize("method", ["gauss-newton", "particle-filter"])
def test_a_prior_of_the_wrong_width_is_named_with_both_sizes(width, method):
    _, model, fp, gamma = reference_problem()
    prior = tg.uniform_prior([-1e-3] * width, [1e-3] * width)
    kwargs = {"max_step": [1e-3] * 3} if method == "gauss-newton" else {}
    with pytest.raises(ValueError, match=rf"prior .*3 parameters.*\(1, {width}\)"):
        tg.make_estimator(model, prior, method=method, **kwargs)


def test_a_prior_probe_leaves_the_global_generator_alone():
    _, model, _, _ = reference_problem()
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    tg.make_estimator(model, tg.uniform_prior([-1e-3] * 3, [1e-3] * 3))
    assert torch.equal(torch.rand(3), expected)


@pytest.mark.skipif(not _kernels.available(), reason="the compiled kernels are off")
@pytest.mark.parametrize("buffer", ["max_step", "lower", "basis"])
def test_the_compiled_estimator_checks_every_buffer_size(buffer):
    # a buffer resized behind the estimator's back: the C side refuses it, naming sizes,
    # instead of reading past its end
    _, model, fp, gamma = reference_problem()
    prior, bounds = tg.offset_prior([1e-3, 1e-3, 0.01])
    est = tg.make_estimator(model, prior, bounds=bounds, backend="compiled", num_starts=1)
    if buffer == "basis":  # a column more, num_parameters unchanged
        param = copy.deepcopy(model.parameterization)
        param.basis = torch.cat((param.basis, param.basis[:, :1]), 1)
        est.model = model = copy.copy(model)
        model._modules = dict(model._modules, parameterization=param)
    else:
        setattr(est, buffer, torch.ones(4, dtype=F64))
    with pytest.raises(ValueError, match="disagree with its 3 parameters"):
        est(fp, gamma)


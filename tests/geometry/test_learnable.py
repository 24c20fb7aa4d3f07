"""Learnable geometry: valid under any step, and exact gradients of its parametrizations
(the implicit derivative of the estimate in them: tests/estimation/test_learning.py)."""

import pytest
import torch

import torchgpe as tg
from torchgpe.geometry import (ExponentAbove, ScaledAboutCenter, learnable_geometry,
                               learned_scale)
from torchgpe.geometry.support_geometry import _interior_margin

F64 = torch.float64


def _box():
    return tg.SupportGeometry.box([0.02, 0.015, 0.05], p=20.0)


@pytest.mark.parametrize("mode", ["axis", "radial"])
def test_registration_keeps_the_body_and_exposes_unconstrained_parameters(mode):
    body = _box()
    V0, p0 = body.vertices.clone(), body.p.clone()
    learnable_geometry(body, vertices=mode)
    torch.testing.assert_close(body.vertices, V0, rtol=0, atol=1e-15)
    torch.testing.assert_close(body.p, p0, rtol=1e-14, atol=0)
    names = [n for n, _ in body.named_parameters()]
    assert names == ["parametrizations.vertices.original", "parametrizations.p.original"]
    assert learned_scale(body).shape == ((3,) if mode == "axis" else (8, 1))


@pytest.mark.parametrize("mode", ["axis", "radial"])
def test_any_step_leaves_a_valid_body(mode):
    """Huge unconstrained values still give p > p_min, bounded scales and the centre
    strictly inside the hull; the growth distance still converges."""
    body = learnable_geometry(_box(), vertices=mode, max_change=0.3, p_min=4.0)
    gen = torch.Generator().manual_seed(0)
    probe = tg.SupportGeometry.prism(6, 0.01, 0.01, p=10.0)
    for big in (1e6, -1e6):
        with torch.no_grad():
            for prm in body.parameters():
                prm.copy_(big * torch.randn(prm.shape, generator=gen, dtype=F64).sign())
        assert 4.0 <= float(body.p.detach()) <= 1000.0
        a = learned_scale(body)
        assert bool(((a >= 1 / 1.3 - 1e-12) & (a <= 1.3 + 1e-12)).all())
        V, c = body.vertices.detach().numpy(), body.center.numpy()
        assert _interior_margin(V, c) > 1e-3
        pose = torch.tensor([0.2, 0.1, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=F64)
        assert bool(tg.growth_distance(body, tg.identity_pose(), probe, pose).converged)


def test_parametrizations_gradcheck():
    base = _box().vertices
    c = torch.tensor([0.001, -0.002, 0.003], dtype=F64)
    for mode, shape in (("axis", (3,)), ("radial", (8, 1))):
        par = ScaledAboutCenter(base, c, mode, max_change=0.4)
        s = torch.randn(shape, dtype=F64, generator=torch.Generator().manual_seed(1))
        assert torch.autograd.gradcheck(par, (s.requires_grad_(),))
    raw = torch.tensor(1.3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(ExponentAbove(3.0), (raw,))


def test_the_support_function_gradient_reaches_the_unconstrained_tensors():
    body = learnable_geometry(_box())
    x = torch.tensor([[0.3, -0.5, 0.8], [1.0, 0.2, -0.1]], dtype=F64)
    s, raw = body.parametrizations.vertices.original, body.parametrizations.p.original

    def h(s_, raw_):
        with torch.no_grad():
            s.copy_(s_)
            raw.copy_(raw_)
            return body.support(x).sum()

    gs, graw = torch.autograd.grad(body.support(x).sum(), [s, raw])
    s0, raw0 = s.detach().clone(), raw.detach().clone()
    for k in range(3):
        e = torch.zeros(3, dtype=F64)
        e[k] = 1e-6
        fd = (float(h(s0 + e, raw0)) - float(h(s0 - e, raw0))) / 2e-6
        assert fd == pytest.approx(float(gs[k]), rel=1e-6, abs=1e-12)
    fd = (float(h(s0, raw0 + 1e-6)) - float(h(s0, raw0 - 1e-6))) / 2e-6
    assert fd == pytest.approx(float(graw), rel=1e-6, abs=1e-12)


def test_right_inverse_recovers_assigned_scales():
    body = learnable_geometry(_box())
    a = torch.tensor([1.1, 0.95, 1.05], dtype=F64)
    body.vertices = body.center + (_box().vertices - body.center) * a
    torch.testing.assert_close(learned_scale(body), a, rtol=1e-12, atol=0)


def test_bad_arguments_are_named():
    with pytest.raises(TypeError, match="body"):
        learnable_geometry(torch.zeros(3))
    with pytest.raises(ValueError, match="vertices"):
        learnable_geometry(_box(), vertices="free")
    with pytest.raises(ValueError, match="max_change"):
        learnable_geometry(_box(), max_change=0.0)
    with pytest.raises(ValueError, match="minimum"):
        learnable_geometry(_box(), p_min=2.0)
    with pytest.raises(ValueError, match="nothing to learn"):
        learnable_geometry(_box(), vertices=None, p=False)
    body = learnable_geometry(_box())
    with pytest.raises(ValueError, match="already"):
        learnable_geometry(body)
    with pytest.raises(ValueError, match="ScaledAboutCenter"):
        learned_scale(_box())


def test_fixed_p_is_not_learned():
    body = learnable_geometry(tg.SupportGeometry.box([0.1, 0.1, 0.1], learnable=True), p=False)
    assert [n for n, q in body.named_parameters() if q.requires_grad] == [
        "parametrizations.vertices.original"]

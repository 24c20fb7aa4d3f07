"""The contact horizon, the broad phase and the culled model: the same estimate as the full
model, on both paths, for Gauss-Newton and the particle filter, batched."""

from __future__ import annotations

import math

import pytest
import torch

import torchgpe as tg
from torchgpe.estimation import PlanarGraspOffset, WristForceTorqueSensor, contact_activity

F64 = torch.float64


def _grid_model(horizon=0.5, rows=4, cols=4, **kwargs):
    """A peg over a grid of slabs (rows x cols pieces), their tops at z = 0."""
    pieces = []
    for i in range(rows):
        for j in range(cols):
            c = torch.tensor([0.04 * i - 0.06, 0.04 * j - 0.06, -0.01], dtype=F64)
            pieces.append(tg.SupportGeometry.fit_polytope(
                tg.SupportGeometry.box([0.018, 0.018, 0.01]).vertices + c, 150.0))
    peg = tg.SupportGeometry.fit_polytope(tg.SupportGeometry.box([0.01, 0.01, 0.02]).vertices,
                                          150.0)
    param = PlanarGraspOffset(torch.tensor([0, 0, -0.05, 1, 0, 0, 0], dtype=F64))
    return tg.ContactModel(peg, tg.SupportCompound(pieces), param, WristForceTorqueSensor(),
                           horizon=horizon, **kwargs)


def _pose(x, y, tilt):
    q = tg.axis_angle_to_quaternion(torch.tensor([tilt, 0.3 * tilt, 0.0], dtype=F64))
    return torch.cat((torch.tensor([x, y, 0.1], dtype=F64), q))


def _data(model, batch=2, noise=0.02, seed=0):
    """Touches at three places, moved down to contact, readings made by the model."""
    fp = torch.stack([_pose(-0.02, 0.0, 0.3), _pose(0.0, 0.01, -0.3),
                      _pose(-0.01, -0.01, 0.15)])
    gen = torch.Generator().manual_seed(seed)
    xi = torch.stack([torch.tensor([0.002, -0.001, 0.02], dtype=F64),
                      torch.tensor([-0.001, 0.002, -0.03], dtype=F64)])[:batch]
    sim = tg.simulate_readings(model, xi, fp, approach=[0.0, 0.0, -1.0], travel=0.1,
                               generator=gen)
    gamma = sim.gamma + noise * torch.randn(sim.gamma.shape, generator=gen, dtype=F64)
    return xi, sim.frame_poses, gamma


def test_contact_activity_is_one_then_falls_smoothly_to_zero():
    g = torch.linspace(-0.2, 1.2, 301, dtype=F64, requires_grad=True)
    a, da = contact_activity(g, 1.0)
    assert bool((a[g <= 0.5] == 1).all()) and bool((a[g >= 1.0] == 0).all())
    assert bool(((a >= 0) & (a <= 1)).all()) and bool((da <= 0).all())
    (grad,) = torch.autograd.grad(a.sum(), g)
    torch.testing.assert_close(grad, da, rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(lambda x: contact_activity(x, 0.8)[0],
                                    (torch.tensor([0.45, 0.5, 0.6, 0.79, 0.81], dtype=F64,
                                                  requires_grad=True),))
    ones, zeros = contact_activity(g.detach(), float("inf"))
    assert bool((ones == 1).all()) and bool((zeros == 0).all())


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), "far"])
def test_horizon_is_checked(bad):
    with pytest.raises(ValueError, match="horizon"):
        _grid_model(horizon=bad, rows=1, cols=2)


def test_horizon_model_compiled_and_pytorch_paths_agree_and_match_forward_ad(monkeypatch):
    """A horizon short enough that some pairs sit in the fall-off band: the compiled
    linearize, the eager lean one and forward-mode AD agree."""
    from torchgpe import _kernels
    from torchgpe.estimation import model_jacobian

    model = _grid_model(horizon=0.3, rows=2, cols=3)
    xi, fp, gamma = _data(model)
    # (off the truth, where the touching pairs sit on relu's kink at gap 0)
    starts = xi.unsqueeze(-2) + torch.tensor([[0.001, 0.0005, -0.01], [0.003, -0.002, 0.04]],
                                             dtype=F64)
    fp3, g3 = fp.unsqueeze(-3), gamma.unsqueeze(-3)
    o, J = model.linearize(starts, fp3, g3)
    a, _ = contact_activity(o.gaps, model.horizon)
    assert bool(((a > 0) & (a < 1)).any()) and bool((a == 0).any())
    o_ad, J_ad = model_jacobian(model, starts, fp3, g3, method="forward-ad")
    torch.testing.assert_close(J, J_ad, rtol=1e-7, atol=1e-9 * float(J_ad.abs().max()))
    torch.testing.assert_close(o.forces, o_ad.forces, rtol=1e-8, atol=1e-10)
    if _kernels.available():
        monkeypatch.setattr(model, "backend", "torch")
        o_e, J_e = model.linearize(starts, fp3, g3)
        # the compiled force solve leaves the contacts beyond the horizon out, the PyTorch
        # one keeps them as blocks of their own: one solution, to the solver's tolerance
        torch.testing.assert_close(J, J_e, rtol=1e-7, atol=1e-9 * float(J_e.abs().max()))
        torch.testing.assert_close(o.residual, o_e.residual, rtol=1e-7, atol=1e-10)
        torch.testing.assert_close(o.forces, o_e.forces, rtol=1e-7, atol=1e-9)


def test_broad_phase_is_conservative_over_the_box():
    """Every dropped pair keeps its gap above the horizon at the box's corners and at
    random points in it, at every step."""
    model = _grid_model()
    xi, fp, _ = _data(model, batch=1, noise=0.0)
    low = torch.tensor([-0.009, -0.009, -math.radians(9)], dtype=F64)
    near = model.broad_phase(fp, low, -low)
    assert near.shape == (3, 16) and 0 < int(near.sum(-1).max()) < 16
    gen = torch.Generator().manual_seed(3)
    corners = torch.tensor([[sx, sy, st] for sx in (-1, 1) for sy in (-1, 1) for st in (-1, 1)],
                           dtype=F64) * (-low)
    inside = (2 * torch.rand(300, 3, generator=gen, dtype=F64) - 1) * (-low)
    pts = torch.cat((corners, inside))
    gaps = model.gaps(pts, fp[0])  # (points, T, m)
    dropped = ~near  # (T, m)
    assert bool((gaps[:, dropped] > model.horizon).all())
    assert float(gaps[:, dropped].min()) > model.horizon
    # without a horizon, or without a reach, nothing is dropped
    inf = _grid_model(horizon=float("inf"))
    assert bool(inf.broad_phase(fp, low, -low).all())
    with pytest.raises(ValueError, match="low"):
        model.broad_phase(fp, low[:2], -low)


def _estimates(model, method, xi, fp, gamma, broad_phase, **kwargs):
    prior, bounds = tg.offset_prior([0.003, 0.003, math.radians(3)])
    est = tg.make_estimator(model, prior, method, bounds=bounds, broad_phase=broad_phase,
                            **kwargs)
    return est(fp, gamma, generator=torch.Generator().manual_seed(5))


@pytest.mark.parametrize("method, kwargs", [("gauss-newton", {}),
                                            ("particle-filter", dict(num_particles=25,
                                                                     num_rounds=4))])
def test_culled_estimate_equals_the_full_one(method, kwargs):
    model = _grid_model()
    xi, fp, gamma = _data(model)
    culled = _estimates(model, method, xi, fp, gamma, True, **kwargs)
    full = _estimates(model, method, xi, fp, gamma, False, **kwargs)
    assert culled.contact_pairs < full.contact_pairs == 16
    torch.testing.assert_close(culled.xi, full.xi, rtol=0, atol=1e-9)
    torch.testing.assert_close(culled.cost, full.cost, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(culled.forces, full.forces, rtol=0, atol=1e-8)
    assert culled.forces.shape == full.forces.shape == (2, 3, 48)
    assert torch.equal(culled.status, full.status)


def test_culled_estimate_equals_the_full_one_on_the_pytorch_path(monkeypatch):
    model = _grid_model()
    model.backend = "torch"
    xi, fp, gamma = _data(model, batch=1)
    culled = _estimates(model, "gauss-newton", xi, fp, gamma, True, num_starts=1)
    full = _estimates(model, "gauss-newton", xi, fp, gamma, False, num_starts=1)
    assert culled.contact_pairs < full.contact_pairs
    torch.testing.assert_close(culled.xi, full.xi, rtol=0, atol=1e-9)


def test_broad_phase_runs_once_per_stage_model_and_not_for_one_piece(monkeypatch):
    """An estimate's stages and escalation share their broad phases (one per stage model,
    box and data), and a scene of one environment piece has nothing to drop: no broad
    phase at all, and the model itself is solved."""
    from torchgpe.estimation import ContactModel
    from torchgpe.estimation.result import broad_phase_model

    calls = []
    run = ContactModel.broad_phase

    def counted(self, *args, **kwargs):
        calls.append(id(self))
        return run(self, *args, **kwargs)

    monkeypatch.setattr(ContactModel, "broad_phase", counted)
    model = _grid_model()
    xi, fp, gamma = _data(model, batch=1)
    est_kw = dict(escalation_draws=16)
    r = _estimates(model, "gauss-newton", xi, fp, gamma, True, **est_kw)
    # the sharpened stages' bodies (polytope fits at a larger p) lie in the model's, grown
    # as the broad phase grows them: its one broad phase serves every stage
    assert calls == [id(model)]
    assert r.contact_pairs < 16 and r.stage is not None
    one = _grid_model(rows=1, cols=1)
    calls.clear()
    low = torch.tensor([-0.003, -0.003, -0.05], dtype=F64)
    assert broad_phase_model(one, low, -low, fp, xi) is one and not calls


def test_grown_within_is_containment_of_the_grown_bodies():
    """A sharpened polytope fit grows within its source (``k^(1/(2p))`` grows less than
    ``n^(1/p)`` shrinks); larger vertices, a wider horizon or another parameterization do
    not."""
    from torchgpe.estimation.model import grown_within

    model = _grid_model(rows=1, cols=2)
    sharp = model.sharpened(1000.0 / 150.0)
    assert grown_within(sharp, model) and grown_within(model, model)
    assert not grown_within(model, sharp)  # the smoother body bulges more
    big = model.sharpened(1.0)  # the same bodies, then the peg 1% larger about its centre
    assert grown_within(big, model)
    big.object_geometry.pieces[0].vertices.mul_(1.01)
    assert not grown_within(big, model)
    wide = model.sharpened(1.0)
    wide.horizon = 0.75
    assert not grown_within(wide, model) and grown_within(model, wide)
    assert not grown_within(_grid_model(rows=1, cols=2), model)  # its own parameterization


def test_culled_model_contract():
    model = _grid_model(rows=2, cols=3)
    xi, fp, gamma = _data(model, batch=1)
    near = torch.zeros(3, 6, dtype=torch.bool)
    near[:, 0] = True
    near[1, 4] = True
    culled = model.culled(near)
    assert culled.piece_map.shape == (3, 2) and culled.num_contacts == 2
    assert model.culled(near) is culled  # remembered
    lone = torch.zeros(3, 6, dtype=torch.bool)  # no step can touch anything: one slot
    assert model.culled(lone).piece_map.shape == (3, 1)
    assert model.culled(torch.ones(3, 6, dtype=torch.bool)) is model
    with pytest.raises(ValueError, match="steps"):
        culled(xi, fp[..., :2, :], gamma[..., :2, :])
    with pytest.raises(ValueError, match="near"):
        model.culled(torch.ones(3, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="culled already"):
        culled.culled(near)
    # the culled model's gradients reach the shared bodies
    xi_r = xi.clone().requires_grad_(True)
    culled(xi_r, fp, gamma).cost.sum().backward()
    assert xi_r.grad is not None and bool(torch.isfinite(xi_r.grad).all())

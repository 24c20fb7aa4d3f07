"""Readings made by the model (simulate_readings), gaps without readings, offset_prior and
a ready model from a user's meshes."""

from __future__ import annotations

import math

import pytest
import torch

import torchgpe as tg

trimesh = pytest.importorskip("trimesh")

F64 = torch.float64
NOMINAL = torch.tensor([0.0, 0.0, -0.06, 1.0, 0.0, 0.0, 0.0], dtype=F64)


def _floor_model(**kwargs):
    peg = trimesh.creation.box((0.03, 0.02, 0.06))
    return tg.ContactModel.from_meshes(peg, "floor", tg.PlanarGraspOffset(NOMINAL), **kwargs)


def _frames():
    def pose(tx, ty):
        q = tg.axis_angle_to_quaternion(torch.tensor([tx, ty, 0.0], dtype=F64))
        return torch.cat((torch.tensor([0.0, 0.0, 0.2], dtype=F64), q))

    return torch.stack([pose(0.3, 0.1), pose(-0.3, 0.2), pose(0.1, -0.4), pose(-0.2, -0.3)])


XI = torch.tensor([[0.001, -0.0015, 0.02], [-0.002, 0.001, -0.03]], dtype=F64)


def test_noise_free_readings_are_estimated_back():
    """Exact cones: the model reproduces its own readings, and the estimate comes back to
    the truth (1e-6 in xi; measured 1e-12)."""
    model = _floor_model(smoothing=0.0)
    sim = tg.simulate_readings(model, XI, _frames(), approach=[0, 0, -1.0], travel=0.3,
                               generator=torch.Generator().manual_seed(0))
    assert sim.contacts.sum(-1).eq(1).all()  # one corner on the floor at each touch
    assert float(sim.gaps.amin(-1).abs().max()) < 1e-9
    out = model(XI, sim.frame_poses, sim.gamma)
    torch.testing.assert_close(out.forces, sim.forces, rtol=0, atol=1e-8)
    prior, bounds = tg.offset_prior([0.003, 0.003, math.radians(3)])
    est = tg.make_estimator(model, prior, bounds=bounds, tol=1e-12, step_tol=1e-12)
    r = est(sim.frame_poses, sim.gamma, generator=torch.Generator().manual_seed(1))
    assert bool(r.converged.all())
    torch.testing.assert_close(r.xi, XI, rtol=0, atol=1e-6)


def test_simulated_forces_lie_in_the_cones_and_no_contact_reads_zero():
    model = _floor_model()
    fp = _frames()
    sim = tg.simulate_readings(model, XI, fp, generator=torch.Generator().manual_seed(0))
    assert not bool(sim.contacts.any()) and bool((sim.gamma == 0).all())  # 0.2 m up
    moved = tg.simulate_readings(model, XI, fp, approach=torch.tensor([0, 0, -1.0], dtype=F64),
                                 travel=0.3, generator=torch.Generator().manual_seed(0))
    f = moved.forces.reshape(2, 4, -1, 3)
    assert bool((f[..., 0] >= 1.0).all() & (f[..., 0] <= 5.0).all())
    assert bool((f[..., 1:].norm(dim=-1) <= 0.8 * 0.5 * f[..., 0] + 1e-12).all())
    noisy = tg.simulate_readings(model, XI, moved.frame_poses, forces=moved.forces,
                                 noise_std=0.1, generator=torch.Generator().manual_seed(2))
    d = noisy.gamma - moved.gamma
    assert 0.05 < float(d.std()) < 0.2
    # a touch that meets nothing within the travel stays put and reads zero
    short = tg.simulate_readings(model, XI, fp, approach=[0, 0, -1.0], travel=0.01)
    assert not bool(short.contacts.any()) and torch.equal(short.frame_poses, fp.expand(2, 4, 7))


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(noise_std=-1.0), ValueError, "noise_std"),
    (dict(noise_std=[0.1, 0.2]), ValueError, "noise_std"),
    (dict(forces=torch.zeros(4, 5, dtype=F64)), ValueError, "forces"),
    (dict(approach=[0.0, 0.0, 0.0]), ValueError, "approach"),
    (dict(approach=[0.0, 1.0]), ValueError, "approach"),
    (dict(travel=0.0), ValueError, "travel"),
    (dict(force_range=(2.0, 1.0)), ValueError, "force_range"),
    (dict(friction_fraction=1.0), ValueError, "friction_fraction"),
    (dict(generator=3), TypeError, "generator"),
])
def test_simulate_readings_names_bad_input(kwargs, error, match):
    with pytest.raises(error, match=match):
        tg.simulate_readings(_floor_model(), XI, _frames(), **kwargs)


def test_simulate_readings_names_bad_model_and_data():
    with pytest.raises(TypeError, match="model"):
        tg.simulate_readings("model", XI, _frames())
    with pytest.raises(ValueError, match="xi"):
        tg.simulate_readings(_floor_model(), XI[:, :2], _frames())
    with pytest.raises(TypeError, match="dtype"):
        tg.simulate_readings(_floor_model(), XI.float(), _frames())
    low = _frames().clone()
    low[:, 2] = -0.01  # inside the floor
    with pytest.raises(ValueError, match="penetrate"):
        tg.simulate_readings(_floor_model(), XI, low, approach=[0, 0, -1.0])


def test_gaps_need_no_readings_and_are_differentiable():
    model = _floor_model()
    fp = _frames()
    xi = XI.clone().requires_grad_(True)
    gaps = model.gaps(xi, fp)
    assert gaps.shape == (2, 4, 1)
    gaps.sum().backward()
    assert xi.grad is not None and bool(torch.isfinite(xi.grad).all())
    out = model(XI, fp, torch.zeros(4, 6, dtype=F64))
    torch.testing.assert_close(model.gaps(XI, fp), out.gaps)
    with pytest.raises(ValueError, match="frame_poses"):
        model.gaps(XI, fp[:, :6])


def test_offset_prior_in_estimation():
    prior, (low, high) = tg.offset_prior([0.003, 0.003, 0.05], bounds_factor=2.0)
    torch.testing.assert_close(high, torch.tensor([0.006, 0.006, 0.1], dtype=F64))
    torch.testing.assert_close(low, -high)
    s = prior((100,), torch.Generator().manual_seed(0))
    assert bool((s.abs() <= torch.tensor([0.003, 0.003, 0.05], dtype=F64)).all())
    from torchgpe.datasets import peg_in_hole as pih

    p2, b2 = pih.offset_prior()  # the bounds: the prior's support (the MAP under it)
    torch.testing.assert_close(b2[1], torch.tensor([0.003, 0.003, math.radians(3)], dtype=F64))
    torch.testing.assert_close(b2[1], p2.high)
    for bad in ([0.0, 1.0], [[1.0]], [float("nan")]):
        with pytest.raises(ValueError, match="limits"):
            tg.offset_prior(bad)
    with pytest.raises(ValueError, match="bounds_factor"):
        tg.offset_prior([1.0], bounds_factor=0.5)
    model = _floor_model()
    with pytest.raises(TypeError, match="uniform_prior"):
        tg.make_estimator(model, (low, high))


def test_model_from_meshes_settings_and_errors(tmp_path):
    box = trimesh.creation.box((0.03, 0.02, 0.06))
    path = tmp_path / "peg.stl"
    box.export(path)
    wall = trimesh.creation.box((0.2, 0.02, 0.1)).apply_translation((0, 0.05, 0))
    model = tg.ContactModel.from_meshes(str(path), wall, tg.PlanarGraspOffset(NOMINAL))
    assert model.horizon == 0.25 and len(model.environment_geometry) == 1  # a convex wall
    for pc in (model.object_geometry.pieces[0], model.environment_geometry.pieces[0]):
        lo, hi = pc.support_bounds
        assert 1 - lo <= 5e-3 + 1e-9 and hi - 1 <= 5e-3 + 1e-9
    floor = _floor_model(friction=0.3, horizon=1.0)
    assert floor.horizon == 1.0 and float(floor.force_layer.friction[0]) == pytest.approx(0.3)
    top = floor.environment_geometry.pieces[0].support(torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    assert abs(float(top)) < 1e-12  # the floor's top is z = 0
    with pytest.raises(TypeError, match="object_mesh"):
        tg.ContactModel.from_meshes(42, "floor", tg.PlanarGraspOffset(NOMINAL))
    with pytest.raises(TypeError, match="environment"):
        tg.ContactModel.from_meshes(box, 42, tg.PlanarGraspOffset(NOMINAL))
    with pytest.raises(ValueError, match="floor_size"):
        tg.ContactModel.from_meshes(box, "floor", tg.PlanarGraspOffset(NOMINAL),
                                    floor_size=-1.0)

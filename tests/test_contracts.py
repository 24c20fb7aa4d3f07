"""Contracts under bad input: each reproducer gives a ValueError/TypeError that
names the argument, or the promised result."""

from __future__ import annotations

import pytest
import torch

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih

F64 = torch.float64


@pytest.fixture(scope="module")
def peg():
    spec = pih.rect_peg()
    model = pih.nominal_model(spec)
    prior, bounds = pih.offset_prior()
    data = pih.generate_datasets(spec, 3, seed=0)
    gamma = data.noisy_gamma(1e-3, torch.Generator().manual_seed(0))
    return model, prior, bounds, data.gripper_poses, gamma


def test_errors_name_the_argument(peg):
    model, prior, bounds, fp, gamma = peg
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0)
    with pytest.raises(ValueError, match=r"x \(2,\), pose \(3,\)"):
        box.support(torch.randn(2, 3, dtype=F64), tg.identity_pose((3,)))
    layer = tg.ContactForceLayer(3, 9, 0.5)
    with pytest.raises(ValueError, match="initial_forces"):
        layer(torch.randn(9, 9, dtype=F64), torch.randn(9, dtype=F64), torch.zeros(3, dtype=F64),
              initial_forces=torch.zeros(4, 9, dtype=F64))
    est = tg.make_estimator(model, prior, bounds=bounds)
    pf = tg.make_estimator(model, prior, "particle-filter", bounds=bounds, num_particles=4,
                           num_rounds=1)
    for e in (est, pf):
        with pytest.raises(ValueError, match="frame_poses .*gamma"):
            e(fp[:2], gamma)
        with pytest.raises(ValueError, match="initial_xi"):
            e(fp, gamma, initial_xi=torch.zeros(2, 3, 3, dtype=F64))
        zero_q = fp.clone()
        zero_q[0, 0, 3:] = 0
        with pytest.raises(ValueError, match="frame_poses has a zero quaternion"):
            e(zero_q, gamma)
        with pytest.raises(TypeError, match="frame_poses"):
            e(fp.float(), gamma.float())
    for bad in (float("nan"), float("inf"), 0, 2.5):
        with pytest.raises(ValueError, match="max_iterations"):
            tg.growth_distance(box, tg.identity_pose(), box, tg.identity_pose(),
                               max_iterations=bad)
        with pytest.raises(ValueError, match="max_iterations"):
            tg.GaussNewtonEstimator(model, prior, max_iterations=bad)
    with pytest.raises(ValueError, match="half_extents"):
        tg.SupportGeometry.box([0.1, float("inf"), 0.1])
    with pytest.raises(ValueError, match="smoothing"):
        tg.ContactForceLayer(3, 9, 0.5, smoothing=float("inf"))


@pytest.mark.parametrize("solver", ["native", "MOREAU", "DIFFCP"])
def test_empty_batches_give_empty_results(solver, peg):
    layer = tg.ContactForceLayer(3, 9, 0.5, solver=solver)
    f = layer(torch.zeros(0, 9, 9, dtype=F64), torch.zeros(0, 9, dtype=F64),
              torch.zeros(0, 3, dtype=F64))
    assert f.shape == (0, 9)
    if solver == "native":
        model, prior, bounds, fp, gamma = peg
        for method in ("gauss-newton", "particle-filter"):
            r = tg.make_estimator(model, prior, method, bounds=bounds)(fp[:0], gamma[:0])
            assert r.xi.shape == (0, 3) and r.status.shape == (0,)


def test_learnable_geometry_is_checked_at_call_time():
    """After a learning step gone wrong: NaN vertices, zeroed vertices, a body moved off
    its growth centre: a ValueError naming the geometry, never NaN or a wrong 'converged'."""
    other = tg.SupportGeometry.box([0.04, 0.04, 0.04], p=20.0)
    pose = tg.identity_pose()
    pose[0] = 0.2
    for breaks, match in ((lambda v: v.__setitem__((0, 0), float("nan")), "non-finite"),
                          (lambda v: v.zero_(), "growth centre"),
                          (lambda v: v.add_(torch.tensor([0.2, 0.0, 0.0], dtype=F64)),
                           "growth centre")):
        box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0, learnable=True)
        tg.growth_distance(box, pose, other, tg.identity_pose())  # fine before
        with torch.no_grad():
            breaks(box.vertices)
        for geoms in ((box, other), (other, box), (tg.SupportCompound([other, box]), other)):
            name = "geom_i" if geoms[0] is not other else "geom_j"
            if isinstance(geoms[0], tg.SupportCompound):
                name = "geom_i"
            with pytest.raises(ValueError, match=f"{name}.*{match}|{name}: the {match}"):
                tg.growth_distance(geoms[0], pose, geoms[1], tg.identity_pose())


def test_defaults_constructor_prior_and_numpy_inputs(peg):
    """A new user's path: ContactModel.from_polytopes with the defaults is the experiments'
    model but for its horizon (every constructor's default; the experiments' is inf, as
    eq. 10); numpy inputs work where tensors do; the prior takes its ranges."""
    import numpy as np

    from torchgpe.estimation.model import DEFAULT_HORIZON

    model, prior, bounds, fp, gamma = peg
    spec = pih.rect_peg()
    args = (spec.peg_vertices, [np.asarray(v) for v in spec.hole_pieces],
            tg.PlanarGraspOffset(np.asarray(spec.parameterization(F64).nominal)),
            tg.WristForceTorqueSensor())
    default = tg.ContactModel.from_polytopes(*args, environment_pose=pih.hole_pose(F64))
    assert default.horizon == DEFAULT_HORIZON and model.horizon == float("inf")
    user = tg.ContactModel.from_polytopes(*args, environment_pose=pih.hole_pose(F64),
                                          horizon=float("inf"))
    assert (user.k1, user.k2) == (model.k1, model.k2)
    xi = torch.tensor([[1e-3, -5e-4, 0.01]], dtype=F64).expand(3, 3)
    torch.testing.assert_close(user(xi, fp, gamma).cost, model(xi, fp, gamma).cost,
                               rtol=1e-12, atol=0)
    est = tg.make_estimator(user, prior, bounds=bounds)
    a = est(fp, gamma, generator=torch.Generator().manual_seed(1))
    b = est(fp.numpy(), gamma.numpy(), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a.xi, b.xi, rtol=0, atol=0)
    wide, wide_bounds = pih.offset_prior(max_shift=0.01, max_angle_deg=10.0, bounds_factor=2.0)
    torch.testing.assert_close(wide.high, torch.tensor([0.01, 0.01, np.radians(10.0)],
                                                       dtype=F64))
    torch.testing.assert_close(wide_bounds[1], 2 * wide.high.to(F64))
    with pytest.raises(ValueError, match="bounds_factor"):
        pih.offset_prior(bounds_factor=0.5)


def test_repeated_vertices_count_once():
    """Padded or duplicated vertex rows do not change the body (eq. 4 sums over distinct
    vertices; the centroid is theirs)."""
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0)
    padded = torch.cat((box.vertices, box.vertices[:3], box.vertices[:1]))
    again = tg.SupportGeometry(padded, p=20.0, center="centroid")
    assert again.num_vertices == 8
    x = torch.randn(16, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    torch.testing.assert_close(again.support(x), box.support(x), rtol=1e-14, atol=0)
    torch.testing.assert_close(again.center, box.vertices.mean(0), rtol=0, atol=1e-16)


def test_sensor_protocol_and_float32_covariance_layer():
    from torchgpe.estimation import JointTorqueSensor, Sensor

    assert isinstance(tg.WristForceTorqueSensor(), Sensor)
    assert issubclass(JointTorqueSensor, torch.nn.Module)
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0)
    nominal = tg.identity_pose()
    with pytest.raises(TypeError, match="sensor must implement"):
        tg.ContactModel(box, box, tg.PlanarGraspOffset(nominal), torch.nn.Linear(3, 3))
    layer = tg.ContactForceLayer(2, 6, 0.5, covariance=2 * torch.eye(6, dtype=F64)).to(
        torch.float32)
    f = layer(torch.randn(6, 6), torch.randn(6), torch.zeros(2))
    assert f.dtype == torch.float32 and bool(torch.isfinite(f).all())


def test_force_layer_and_geometry_under_vmap_jacrev_jacfwd():
    """ContactForceLayer supports torch.func.vmap, jacrev and jacfwd (as growth_distance
    does), and growth_distance vmaps over a geometry's vertices."""
    gen = torch.Generator().manual_seed(0)
    layer = tg.ContactForceLayer(2, 6, 0.5, smoothing=1e-3)
    P = torch.randn(4, 6, 6, generator=gen, dtype=F64)
    g = torch.randn(4, 6, generator=gen, dtype=F64)
    w = torch.tensor([0.0, 3.0], dtype=F64)
    v = torch.func.vmap(lambda P, g: layer(P, g, w))(P, g)
    torch.testing.assert_close(v, layer(P, g, w), rtol=0, atol=0)
    h = 1e-6
    J_fd = torch.stack([(layer(P[0], g[0] + h * e, w) - layer(P[0], g[0] - h * e, w)) / (2 * h)
                        for e in torch.eye(6, dtype=F64)], -1)
    for jac in (torch.func.jacrev, torch.func.jacfwd):
        J = jac(lambda g: layer(P[0], g, w))(g[0])
        torch.testing.assert_close(J, J_fd, rtol=1e-6, atol=1e-8)
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0, learnable=True)
    other = tg.SupportGeometry.box([0.04, 0.04, 0.04], p=20.0)
    pose = tg.identity_pose()
    pose[0] = 0.2
    Vs = box.vertices.detach() * torch.tensor([1.0, 1.1, 1.2], dtype=F64).reshape(3, 1, 1)

    def sigma(V):
        with torch.nn.utils.stateless._reparametrize_module(box, {"vertices": V}):
            return tg.growth_distance(box, pose, other, tg.identity_pose()).sigma

    torch.testing.assert_close(torch.func.vmap(sigma)(Vs), torch.stack([sigma(V) for V in Vs]),
                               rtol=1e-12, atol=0)

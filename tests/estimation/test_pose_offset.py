"""PoseOffset: closed forms, its planar special case, the bounds the broad phase reads,
and the compiled estimate for any basis."""

import math

import pytest
import torch

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.geometry import pose_apply, quaternion_to_matrix

F64 = torch.float64


def _nominal(gen):
    q = torch.randn(4, generator=gen, dtype=F64)
    return torch.cat((0.05 * torch.randn(3, generator=gen, dtype=F64), q / q.norm()))


def _planar_reference(nominal, axis, xi):
    """The planar offset written out: nominal o Trans(t_a e_a + t_b e_b) o Rot(axis, theta)."""
    a, b = (i for i in range(3) if i != axis)
    t = torch.zeros(xi.shape[:-1] + (3,), dtype=F64)
    t[..., a], t[..., b] = xi[..., 0], xi[..., 1]
    q = torch.zeros(xi.shape[:-1] + (4,), dtype=F64)
    q[..., 0], q[..., 1 + axis] = torch.cos(xi[..., 2] / 2), torch.sin(xi[..., 2] / 2)
    return tg.pose_compose(nominal.expand(xi.shape[:-1] + (7,)), torch.cat((t, q), -1))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_planar_form_is_the_planar_grasp_offset(gen, axis):
    nominal = _nominal(gen)
    xi = torch.randn(40, 3, generator=gen, dtype=F64) * torch.tensor([0.01, 0.01, 0.5], dtype=F64)
    xi[0], xi[1, 2], xi[2, 2] = 0.0, 1e-7, -4e-4  # the exponential map's series branch
    param = tg.PoseOffset.planar(nominal, axis)
    assert isinstance(param, tg.PlanarGraspOffset) and param.num_parameters == 3
    torch.testing.assert_close(param(xi), _planar_reference(nominal, axis, xi), rtol=0,
                               atol=1e-12)


@pytest.mark.parametrize("shape", [(), (1,), (20,), (3, 4)])
def test_full_offset_linearize_matches_finite_differences(gen, shape):
    param = tg.PoseOffset.full(_nominal(gen))
    xi = 0.05 * torch.randn(shape + (6,), generator=gen, dtype=F64)
    pose, d_pose = param.linearize(xi)
    torch.testing.assert_close(pose, param(xi), rtol=0, atol=1e-15)
    eps, eye = 1e-6, torch.eye(6, dtype=F64)
    fd = torch.stack([(param(xi + eps * eye[a]) - param(xi - eps * eye[a])) / (2 * eps)
                      for a in range(6)], -2)
    torch.testing.assert_close(d_pose, fd, rtol=0, atol=1e-8)


def test_offset_is_a_rigid_motion_of_its_twist(gen):
    """[t; w] = basis xi: the offset moves a point p to t + R(w) p, R(w) the rotation by
    |w| about w/|w| (Rodrigues' formula as the reference)."""
    basis = torch.randn(6, 4, generator=gen, dtype=F64)
    identity = torch.tensor([0, 0, 0, 1.0, 0, 0, 0], dtype=F64)
    param = tg.PoseOffset(identity, basis)
    xi = 0.3 * torch.randn(4, generator=gen, dtype=F64)
    tw = basis @ xi
    w = tw[3:]
    theta = w.norm()
    K = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=F64) / theta
    R = torch.eye(3, dtype=F64) + torch.sin(theta) * K + (1 - torch.cos(theta)) * K @ K
    pose = param(xi)
    torch.testing.assert_close(pose[:3], tw[:3], rtol=0, atol=1e-15)
    torch.testing.assert_close(quaternion_to_matrix(pose[3:]), R, rtol=0, atol=1e-13)


def test_gradcheck_at_and_away_from_zero(gen):
    param = tg.PoseOffset.full(_nominal(gen))
    for xi in (torch.zeros(2, 6, dtype=F64), 0.1 * torch.randn(3, 6, generator=gen, dtype=F64)):
        assert torch.autograd.gradcheck(param, (xi.requires_grad_(),))


def test_reach_holds_every_point_of_the_box(gen):
    param = tg.PoseOffset(_nominal(gen), torch.randn(6, 5, generator=gen, dtype=F64))
    low = -torch.rand(5, generator=gen, dtype=F64) * 0.1
    high = torch.rand(5, generator=gen, dtype=F64) * 0.1
    points = 0.05 * torch.randn(30, 3, generator=gen, dtype=F64)
    centre, radius = param.reach(low, high, points)
    xi = low + (high - low) * torch.rand(500, 1, 5, generator=gen, dtype=F64)
    moved = pose_apply(param(xi), points)
    assert bool(((moved - centre).norm(dim=-1) <= radius * (1 + 1e-12)).all())


@pytest.mark.parametrize("basis, match", [
    (torch.zeros(5, 2), "shape"), (torch.zeros(6, 7), "shape"), (torch.zeros(6, 0), "shape"),
    (torch.tensor([[1.0, 2.0]] + [[0.0, 0.0]] * 5), "rank"),
    (torch.full((6, 1), float("nan")), "basis"), ([1, 2, 3], "basis")])
def test_bad_basis_is_named(basis, match):
    nominal = torch.tensor([0, 0, 0, 1.0, 0, 0, 0], dtype=F64)
    with pytest.raises((ValueError, TypeError), match=match):
        tg.PoseOffset(nominal, torch.as_tensor(basis, dtype=F64))
    with pytest.raises(ValueError, match="nominal"):
        tg.PoseOffset(torch.zeros(6, dtype=F64), torch.eye(6, dtype=F64))


def _six_dof_problem():
    spec = pih.rect_peg()
    model3 = pih.nominal_model(spec)
    nominal = model3.parameterization.nominal
    model = tg.ContactModel(model3.object_geometry, model3.environment_geometry,
                            tg.PoseOffset.full(nominal), model3.sensor, k1=model3.k1,
                            k2=model3.k2, environment_pose=model3.environment_pose)
    data = pih.generate_datasets(spec, 2, seed=2)
    # a 6-DoF truth, touched from above the planar data's poses
    truth = torch.tensor([[1.0e-3, -5e-4, 8e-4, 0.01, -0.02, 0.015],
                          [-8e-4, 1e-3, -6e-4, -0.015, 0.01, -0.02]], dtype=F64)
    return model, data.gripper_poses, truth


def test_full_offset_estimate_compiled_and_pytorch_agree():
    from torchgpe import _kernels

    model, fp, truth = _six_dof_problem()
    lifted = fp.clone()
    lifted[..., 2] += 4e-3
    sim = tg.simulate_readings(model, truth, lifted, generator=torch.Generator().manual_seed(1),
                               approach=torch.tensor([0, 0, -1.0], dtype=F64), travel=0.02)
    fp, gamma = sim.frame_poses, sim.gamma
    assert bool((gamma.norm(dim=-1) > 0).all())
    lim = torch.tensor([3e-3] * 3 + [math.radians(3)] * 3, dtype=F64)
    prior = tg.uniform_prior(-lim, lim)
    runs = {}
    for backend in ("compiled", "torch"):
        if backend == "compiled" and not _kernels.available():
            continue
        # a few iterations: step for step the same (the full solve drifts apart at the
        # rounding level along this problem's flattest direction, cond(J^T J) ~ 7e4)
        est = tg.make_estimator(model, prior, bounds=(-3 * lim, 3 * lim), max_iterations=6,
                                damping_factors=(1.0,), backend=backend)
        before = _kernels.calls["lm_solve"]
        runs[backend] = est(fp, gamma, generator=torch.Generator().manual_seed(0))
        assert runs[backend].backend == backend
        assert (_kernels.calls["lm_solve"] - before) == (backend == "compiled")
    if "compiled" in runs:
        a, b = runs["compiled"], runs["torch"]
        torch.testing.assert_close(a.xi, b.xi, rtol=0, atol=1e-10)
        # (costs near 3e-5 agree to rounding: 1e-13 absolute)
        torch.testing.assert_close(a.start_costs, b.start_costs, rtol=1e-9, atol=1e-12)
        assert torch.equal(a.iterations, b.iterations)
        xi = a.xi.detach().unsqueeze(-2) + 1e-3 * torch.randn(
            2, 3, 6, generator=torch.Generator().manual_seed(2), dtype=F64)
        o, J = model.linearize(xi, fp.unsqueeze(-3), gamma.unsqueeze(-3))
        model.backend = "torch"
        o_t, J_t = model.linearize(xi, fp.unsqueeze(-3), gamma.unsqueeze(-3))
        torch.testing.assert_close(J, J_t, rtol=1e-9, atol=1e-12 * float(J_t.abs().max()))
        torch.testing.assert_close(o.residual, o_t.residual, rtol=1e-9, atol=1e-13)

"""External contact localisation: the link-contact sensor, the contact particle filter on a
contact of known point, the point-to-surface pose fit, and the MuJoCo scene end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchgpe as tg
from torchgpe.applications import ContactParticleFilter, fit_planar_pose_to_points
from torchgpe.estimation import LinkContactJointTorqueSensor
from torchgpe.estimation.model import _forward_ad_tangents

pk = pytest.importorskip("pytorch_kinematics")
from torchgpe.datasets import localisation as loc  # noqa: E402
from torchgpe.datasets import panda  # noqa: E402

F64 = torch.float64
HAND_POSE = torch.tensor(loc.HAND_CENTRE + (1.0, 0.0, 0.0, 0.0), dtype=F64)


@pytest.fixture(scope="module")
def chain():
    return panda.panda_chain()


def test_link_contact_sensor(chain):
    """P is minus the joint-torque map of the same world contact, and its closed-form
    tangents match forward-mode AD."""
    sensor = LinkContactJointTorqueSensor(chain, "tool")
    g = torch.Generator().manual_seed(0)
    q = torch.as_tensor(panda.HOME_Q) + 0.1 * torch.randn(3, 7, generator=g, dtype=F64)
    pts = 0.05 * torch.randn(3, 2, 3, generator=g, dtype=F64)  # link frame
    nrm = torch.nn.functional.normalize(torch.randn(3, 2, 3, generator=g, dtype=F64), dim=-1)
    P = sensor(pts, nrm, q)
    link = sensor.link_pose(q).unsqueeze(-2)
    R = tg.quaternion_to_matrix(link[..., 3:])
    ref = -tg.JointTorqueSensor(chain, "tool")(tg.pose_apply(link, pts),
                                               (R @ nrm.unsqueeze(-1)).squeeze(-1), q)
    torch.testing.assert_close(P, ref, rtol=0, atol=1e-14)
    torch.testing.assert_close(tg.pose_compose(sensor.frame_pose(q), sensor.link_pose(q)),
                               tg.identity_pose((3,), dtype=F64), rtol=0, atol=1e-14)
    dp = torch.randn(3, 3, 2, 3, generator=g, dtype=F64)
    dn = torch.randn(3, 3, 2, 3, generator=g, dtype=F64)
    P2, dP = sensor.linearize(pts, nrm, q, dp, dn)
    torch.testing.assert_close(P2, P, rtol=0, atol=1e-14)
    _, dP_ref = _forward_ad_tangents(sensor, [(pts, 2), (nrm, 2), (q, 1)], [dp, dn, None], 3)
    torch.testing.assert_close(dP, dP_ref, rtol=0, atol=1e-13)


def test_cpf_finds_a_known_contact_point(chain):
    """Noise-free torques of a force in the cone at a known point of the hand's hull: the
    particle filter returns that point (to the particle resolution) and the force."""
    hand = loc.hand_geometry()
    cpf = ContactParticleFilter(chain, "tool", hand, surface_pose=HAND_POSE, noise_std=0.02,
                                num_particles=300, num_rounds=5)
    sensor = tg.JointTorqueSensor(chain, "tool")
    q = torch.as_tensor(panda.HOME_Q).unsqueeze(0).repeat(2, 1)
    q[1, 0] += 0.2
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0.1, 0.05], [0.1, -1.0, 0.2]],
                                                   dtype=F64), dim=-1)
    link = sensor.frame_pose(q)
    R = tg.quaternion_to_matrix(link[:, 3:])
    point = tg.pose_apply(link, tg.pose_apply(HAND_POSE, hand.support_point(d)))
    normal = (R @ d.unsqueeze(-1)).squeeze(-1)
    P = sensor(point.unsqueeze(1), -normal.unsqueeze(1), q)  # a push into the surface
    f = torch.tensor([12.0, 2.0, -1.5], dtype=F64)
    tau = (P @ f).squeeze(-1)
    est = cpf(q, tau, generator=torch.Generator().manual_seed(0))
    assert float((est.point - point).norm(dim=-1).max()) < 2e-3
    assert float(est.residual.max()) < 1e-3
    f_world = (tg.forces.contact_frame(-normal) @ f.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(est.force, f_world, rtol=0, atol=0.5)
    with pytest.raises(ValueError, match="tau"):
        cpf(q, tau[:, :6])
    assert (est.status == tg.SolverStatus.CONVERGED).all()
    # each problem draws from its own stream: alone, or anywhere in a batch, the same answer
    three = cpf(q[[1, 0, 1]], tau[[1, 0, 1]], generator=torch.Generator().manual_seed(0))
    alone = cpf(q[1], tau[1], generator=torch.Generator().manual_seed(0))
    for field in ("point", "normal", "force", "residual"):
        torch.testing.assert_close(getattr(three, field)[0], getattr(alone, field),
                                   rtol=0, atol=0)
        torch.testing.assert_close(getattr(three, field)[2], getattr(alone, field),
                                   rtol=0, atol=0)
    # no torques: no contact to localise, whatever particle explains them
    quiet = cpf(q, torch.zeros_like(tau), generator=torch.Generator().manual_seed(0))
    assert (quiet.status == tg.SolverStatus.DEGENERATE).all()
    empty = cpf(q[:0], tau[:0])
    assert empty.point.shape == (0, 3) and empty.status.shape == (0,)


def test_fit_planar_pose_to_surface_points():
    """Points on the surface of a posed post, off its faces' centres (where a yaw moves
    them off the surface), give back the pose from three starts. The points are where
    rays from the post's centre leave it: a point probe at ``L u`` has growth distance
    ``sigma`` (the body's gauge), so ``(L / sigma) u`` is on the surface."""
    spec = loc.PostSpec()
    post = tg.SupportGeometry.fit_polytope(torch.as_tensor(spec.vertices()), 60.0)
    xi = torch.tensor([0.02, -0.015, math.radians(12.0)], dtype=F64)
    pose = spec.parameterization()(xi)
    u = torch.nn.functional.normalize(torch.tensor(
        [[-1.0, 0.5, 0], [0.6, -1.0, 0.0], [-0.6, 1.0, 0.0]], dtype=F64), dim=-1)
    dot = tg.SupportGeometry.box(torch.full((3,), 1e-7, dtype=F64), p=4.0)
    far = tg.pose_apply(pose, 0.1 * u)
    probe = torch.cat((far, torch.tensor([[1.0, 0, 0, 0]], dtype=F64).expand(3, 4)), -1)
    sigma = tg.growth_distance(post, pose.expand(3, 7), dot, probe).sigma
    pts = tg.pose_apply(pose, (0.1 / sigma).unsqueeze(-1) * u)
    lim = loc.post_prior()[0].high
    starts = torch.tensor([[0.0, 0, 0], [0, 0, 0.35], [0, 0, -0.35]], dtype=F64)
    est = fit_planar_pose_to_points(pts.unsqueeze(0), post, spec.parameterization(),
                                    lim / math.sqrt(3), point_std=1e-4, starts=starts)
    torch.testing.assert_close(est[0, :2], xi[:2], rtol=0, atol=3e-4)
    assert abs(float(est[0, 2] - xi[2])) < math.radians(0.5)


def test_localisation_scene_and_model():
    """MuJoCo's torques are explained by the model at the true post pose, and Ours
    localises the post from three contacts."""
    spec = loc.PostSpec()
    xi = np.array([0.03, -0.02, math.radians(15.0)])
    tau, q, pts, ncon = loc.simulate_contacts(spec, xi)
    assert tau.shape == (3, 7) and (ncon >= 1).all()
    model = loc.localisation_model(spec)
    qt, taut = torch.as_tensor(q), torch.as_tensor(tau)
    out = model(torch.as_tensor(xi), qt, taut)
    assert float(out.residual[:21].norm()) < 0.05 * float(taut.norm())
    prior, bounds = loc.post_prior()
    r = tg.make_estimator(model, prior, bounds=bounds, num_starts=10)(
        qt, taut, generator=torch.Generator().manual_seed(0))
    err = r.xi.detach() - torch.as_tensor(xi)
    assert float(err[:2].norm()) < 2e-3 and abs(float(err[2])) < math.radians(2.0)

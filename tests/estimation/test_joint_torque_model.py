"""The joint-torque measurement model inside ContactModel (torques of a Panda)."""

from __future__ import annotations

import pytest
import torch

import torchgpe as tg
from torchgpe.estimation import JointTorqueSensor, model_jacobian
from torchgpe.forces.maps import joint_torque_map

F64 = torch.float64
pk = pytest.importorskip("pytorch_kinematics")


@pytest.fixture(scope="module")
def chain():
    from torchgpe.forces.robots import panda_urdf
    return pk.build_serial_chain_from_urdf(panda_urdf(), "link8").to(dtype=F64)


def test_sensor_matches_joint_torque_map(chain, gen):
    sensor = JointTorqueSensor(chain, "link8")
    q = 0.5 * torch.randn(4, 7, generator=gen, dtype=F64)
    pose = sensor.frame_pose(q)
    T = chain.forward_kinematics(q).get_matrix()
    torch.testing.assert_close(pose[:, :3], T[:, :3, 3])
    torch.testing.assert_close(tg.quaternion_to_matrix(pose[:, 3:]), T[:, :3, :3])
    local = 0.05 * torch.randn(4, 2, 3, generator=gen, dtype=F64)
    points = tg.pose_apply(pose.unsqueeze(-2), local)
    normals = torch.nn.functional.normalize(torch.randn(4, 2, 3, generator=gen, dtype=F64), dim=-1)
    P = sensor(points, normals, q)
    assert P.shape == (4, 7, 6)
    for k in range(2):
        torch.testing.assert_close(P[..., 3 * k:3 * k + 3],
                                   joint_torque_map(chain, q, "link8", local[:, k], normals[:, k]))
    with pytest.raises(ValueError, match="link"):
        JointTorqueSensor(chain, "gripper")


def test_contact_model_with_joint_torques(chain, gen):
    """An uncertain tool on the flange pressing a table: residuals and Jacobian."""
    tool = tg.SupportGeometry.box([0.02, 0.02, 0.04], p=20.0)
    table = tg.SupportGeometry.box([0.3, 0.3, 0.05], p=20.0)
    nominal = torch.tensor([0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0], dtype=F64)
    sensor = JointTorqueSensor(chain, "link8")
    model = tg.ContactModel(tool, table, tg.PlanarGraspOffset(nominal), sensor, k1=0.0,
                            k2=0.0, smoothing=1e-9,
                            environment_pose=torch.tensor([0.5, 0.0, 0.2, 1, 0, 0, 0],
                                                          dtype=F64))
    q = torch.tensor([[0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.8],
                      [0.2, 0.4, -0.1, -1.9, 0.1, 2.2, 0.6]], dtype=F64)
    xi_true = torch.tensor([0.004, -0.003, 0.05], dtype=F64)
    # readings made by the model's own map at the truth: a known force in the cone
    with torch.no_grad():
        X = tg.pose_compose(sensor.frame_pose(q), model.parameterization(xi_true).expand(2, 7))
        r = tg.growth_distance(tool, X, table, model.environment_pose)
        P = sensor(r.point.unsqueeze(-2), -r.normal.unsqueeze(-2), q)
        gamma = (P @ torch.tensor([4.0, 0.5, -0.3], dtype=F64)).squeeze(-1)
    out = model(xi_true, q, gamma)
    assert out.residual.shape == (14 + 2,)
    assert float(out.cost) < 1e-12
    xi = xi_true + torch.tensor([1e-3, 2e-3, -0.02], dtype=F64)
    first, J = model_jacobian(model, xi, q, gamma)
    torch.testing.assert_close(first.residual, model(xi, q, gamma).residual)
    h = 1e-7
    J_fd = torch.stack([(model(xi + h * e, q, gamma).residual
                         - model(xi - h * e, q, gamma).residual) / (2 * h)
                        for e in torch.eye(3, dtype=F64)], -1)
    torch.testing.assert_close(J, J_fd, rtol=1e-4, atol=1e-5 * float(J_fd.abs().max()))

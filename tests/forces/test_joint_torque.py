"""Joint-torque map through pytorch-kinematics on a Panda URDF built from its DH table."""

import pytest
import torch

from torchgpe.forces import contact_frame
from torchgpe.forces.maps import joint_torque_map
from torchgpe.forces.robots import panda_urdf
from _helpers import make_generator

pk = pytest.importorskip("pytorch_kinematics")
F64 = torch.float64


@pytest.fixture(scope="module")
def chain():
    return pk.build_serial_chain_from_urdf(panda_urdf(), "link8").to(dtype=F64)


def test_panda_zero_pose_flange(chain):
    T = chain.forward_kinematics(torch.zeros(1, 7, dtype=F64)).get_matrix()[0]
    torch.testing.assert_close(T[:3, 3], torch.tensor([0.088, 0.0, 0.926], dtype=F64))


@pytest.mark.parametrize("link, dof", [("link4", 4), ("link7", 7)])
def test_joint_torques_match_finite_differences(chain, link, dof):
    gen = make_generator(50)
    q = 0.6 * torch.randn(3, 7, generator=gen, dtype=F64)
    point = torch.tensor([0.01, 0.02, 0.03], dtype=F64)
    normal = torch.tensor([0.3, -0.2, 0.9], dtype=F64)
    normal = normal / normal.norm()
    f = torch.tensor([2.0, 0.3, -0.4], dtype=F64)
    P = joint_torque_map(chain, q, link, point, normal)
    assert P.shape == (3, 7, 3)
    sub = pk.SerialChain(chain, link, "link0").to(dtype=F64)

    def position(qq):
        T = sub.forward_kinematics(qq[:, :dof]).get_matrix()
        return T[:, :3, :3] @ point + T[:, :3, 3]

    J = torch.zeros(3, 3, 7, dtype=F64)
    for j in range(7):
        e = torch.zeros(7, dtype=F64)
        e[j] = 1e-6
        J[:, :, j] = (position(q + e) - position(q - e)) / 2e-6
    tau = (P @ f.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(tau, (J.transpose(-1, -2) @ (contact_frame(normal) @ f)),
                               rtol=1e-7, atol=1e-9)
    assert (tau[:, dof:] == 0).all()


def test_joint_torque_map_gradients(chain):
    q = torch.full((1, 7), 0.3, dtype=F64, requires_grad=True)
    point = torch.tensor([0.01, 0.0, 0.05], dtype=F64, requires_grad=True)
    normal = torch.tensor([0.0, 0.6, 0.8], dtype=F64, requires_grad=True)
    P = joint_torque_map(chain, q, "link6", point, normal)
    P.sum().backward()
    for t in (q, point, normal):
        assert t.grad is not None and torch.isfinite(t.grad).all()


def test_joint_torque_map_errors(chain):
    with pytest.raises(ValueError, match="one batch dimension"):
        joint_torque_map(chain, torch.zeros(2, 2, 7, dtype=F64), "link4",
                         torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match="point_local must have shape"):
        joint_torque_map(chain, torch.zeros(1, 7, dtype=F64), "link4",
                         torch.zeros(2, dtype=F64), torch.ones(3, dtype=F64))


def _mjcf_from_dh(dh, num_revolute, site_link, site_pos):
    """The same chain as robots.dh_to_urdf, as nested MJCF bodies with hinge joints."""
    import math
    body = ""
    for k in reversed(range(len(dh))):
        a, d, alpha = dh[k]
        xyz = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
        quat = (math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0)
        joint = f'<joint name="j{k + 1}" type="hinge" axis="0 0 1"/>' if k < num_revolute else ""
        site = (f'<site name="contact" pos="{site_pos[0]} {site_pos[1]} {site_pos[2]}"/>'
                if site_link == f"link{k + 1}" else "")
        body = (f'<body name="link{k + 1}" pos="{xyz[0]!r} {xyz[1]!r} {xyz[2]!r}" '
                f'quat="{quat[0]!r} {quat[1]!r} {quat[2]!r} {quat[3]!r}">{joint}'
                f'<inertial pos="0 0 0" mass="0.1" diaginertia="1e-3 1e-3 1e-3"/>{site}'
                f'{body}</body>')
    return f"<mujoco><worldbody>{body}</worldbody></mujoco>"


@pytest.mark.parametrize("link", ["link3", "link7"])
def test_joint_torques_match_mujoco_jac_site(chain, link):
    mujoco = pytest.importorskip("mujoco")
    import numpy as np

    from torchgpe.forces.robots import PANDA_DH

    point = (0.02, -0.01, 0.04)
    model = mujoco.MjModel.from_xml_string(_mjcf_from_dh(PANDA_DH, 7, link, point))
    data = mujoco.MjData(model)
    gen = make_generator(51)
    q = 0.8 * torch.randn(4, 7, generator=gen, dtype=F64)
    normal = torch.tensor([0.2, 0.5, -0.8], dtype=F64)
    normal = normal / normal.norm()
    f = torch.tensor([1.5, -0.4, 0.25], dtype=F64)
    P = joint_torque_map(chain, q, link, torch.tensor(point, dtype=F64), normal)
    f_world = (contact_frame(normal) @ f).numpy()
    for b in range(4):
        data.qpos[:] = q[b].numpy()
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        jacp = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jacp, None, model.site("contact").id)
        torch.testing.assert_close(P[b] @ f, torch.tensor(jacp.T @ f_world, dtype=F64),
                                   rtol=1e-7, atol=1e-9)

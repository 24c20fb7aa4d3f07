"""Contact frames and the force/torque map, against closed forms and MuJoCo's sensors."""

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

import torchgpe as tg
from torchgpe.forces import contact_frame, wrench_map
from _helpers import make_generator

F64 = torch.float64


def _unit(shape, gen):
    v = torch.randn(shape + (3,), generator=gen, dtype=F64)
    return v / v.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("reference", [None, torch.tensor([1.0, 0.0, 0.0], dtype=F64)])
def test_contact_frame_is_a_right_handed_rotation_with_normal_first(reference):
    gen = make_generator(30)
    n = _unit((500,), gen)
    n[0] = torch.tensor([0.0, 0.0, -1.0], dtype=F64)  # the charts' singular points
    n[1] = -n[0]
    n[2] = torch.tensor([-1.0, 0.0, 0.0], dtype=F64)
    C = contact_frame(n, reference)
    torch.testing.assert_close(C.transpose(-1, -2) @ C, torch.eye(3, dtype=F64).expand(500, 3, 3))
    torch.testing.assert_close(torch.linalg.det(C), torch.ones(500, dtype=F64))
    torch.testing.assert_close(C[..., 0], n)


def test_contact_frame_is_smooth_away_from_minus_reference():
    gen = make_generator(31)
    n = _unit((6,), gen)
    n[:, 2] = n[:, 2].abs()  # upper hemisphere: far from -z
    n = n.requires_grad_()
    assert gradcheck(lambda v: contact_frame(v / v.norm(dim=-1, keepdim=True)), (n,))
    near = torch.tensor([[1e-4, 0.0, -1.0]], dtype=F64, requires_grad=True)
    contact_frame(near).sum().backward()
    assert torch.isfinite(near.grad).all()


def test_wrench_closed_form_and_tangent_invariance():
    gen = make_generator(32)
    point = torch.randn(10, 3, generator=gen, dtype=F64)
    normal = _unit((10,), gen)
    sensor = torch.cat((torch.randn(10, 3, generator=gen, dtype=F64),
                        tg.random_quaternion((10,), generator=gen)), -1)
    f = torch.randn(10, 3, generator=gen, dtype=F64)
    P = wrench_map(point, normal, sensor)
    assert P.shape == (10, 6, 3)
    C = contact_frame(normal)
    fw = (C @ f.unsqueeze(-1)).squeeze(-1)
    Rs = tg.quaternion_to_matrix(sensor[:, 3:])
    expect = -torch.cat(((Rs.transpose(-1, -2) @ fw.unsqueeze(-1)).squeeze(-1),
                         (Rs.transpose(-1, -2) @ torch.linalg.cross(point - sensor[:, :3], fw)
                          .unsqueeze(-1)).squeeze(-1)), -1)
    torch.testing.assert_close((P @ f.unsqueeze(-1)).squeeze(-1), expect)
    # another tangent convention, the same world force: the same reading
    C2 = contact_frame(normal, torch.tensor([0.3, -0.8, 0.5], dtype=F64))
    f2 = (C2.transpose(-1, -2) @ fw.unsqueeze(-1)).squeeze(-1)
    P2 = wrench_map(point, normal, sensor, torch.tensor([0.3, -0.8, 0.5], dtype=F64))
    torch.testing.assert_close((P2 @ f2.unsqueeze(-1)).squeeze(-1), expect)


def test_wrench_map_gradcheck():
    gen = make_generator(33)
    point = torch.randn(3, 3, generator=gen, dtype=F64, requires_grad=True)
    normal = _unit((3,), gen)
    normal[:, 2] = normal[:, 2].abs()
    normal.requires_grad_()
    sensor = torch.cat((torch.randn(3, 3, generator=gen, dtype=F64),
                        tg.random_quaternion((3,), generator=gen)), -1).requires_grad_()
    assert gradcheck(wrench_map, (point, normal, sensor))


def test_wrench_map_errors():
    ok3 = torch.zeros(3, dtype=F64)
    pose = tg.identity_pose()
    with pytest.raises(ValueError, match="point must have shape"):
        wrench_map(torch.zeros(2, dtype=F64), ok3 + 1, pose)
    with pytest.raises(ValueError, match="sensor_pose must have shape"):
        wrench_map(ok3, ok3 + 1, torch.zeros(6, dtype=F64))
    with pytest.raises(ValueError, match="force_normal has dtype"):
        wrench_map(ok3, (ok3 + 1).float(), pose)


MJCF = """
<mujoco>
  <option gravity="0 0 0" timestep="0.002"/>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="target" mocap="true" pos="0.1 0.02 0.098" quat="0.995 0.03 0.08 0.02"/>
    <body name="hand" pos="0.1 0.02 0.098" quat="0.995 0.03 0.08 0.02">
      <freejoint/>
      <geom type="box" size="0.01 0.01 0.01" pos="0 0 0.05" mass="0.1" contype="0"
            conaffinity="0"/>
      <body name="peg">
        <site name="ft" pos="0.01 -0.005 0.03" quat="0.9 0.1 -0.3 0.2"/>
        <geom name="peg" type="box" size="0.02 0.02 0.1" pos="0.03 0 0" mass="0.1"/>
      </body>
    </body>
  </worldbody>
  <equality><weld body1="hand" body2="target" solref="0.01 1"/></equality>
  <sensor><force site="ft"/><torque site="ft"/></sensor>
</mujoco>
"""


def test_wrench_map_matches_mujoco_force_torque_sensor():
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_string(MJCF)
    data = mujoco.MjData(model)
    for _ in range(3000):  # settle quasi-statically
        mujoco.mj_step(model, data)
    assert data.ncon >= 1
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, data.site_xmat[0])
    sensor = torch.tensor(np.concatenate((data.site_xpos[0], quat)), dtype=F64)
    predicted = torch.zeros(6, dtype=F64)
    peg = model.geom("peg").id
    for k in range(data.ncon):
        con = data.contact[k]
        f6 = np.zeros(6)
        mujoco.mj_contactForce(model, data, k, f6)
        frame = con.frame.reshape(3, 3)  # rows: normal (geom1 -> geom2), tangents
        f_on_geom2 = frame.T @ f6[:3]
        f_on_peg = f_on_geom2 if con.geom2 == peg else -f_on_geom2
        n_force = torch.tensor(frame[0] if con.geom2 == peg else -frame[0], dtype=F64)
        point = torch.tensor(con.pos, dtype=F64)
        C = contact_frame(n_force)
        fk = C.T @ torch.tensor(f_on_peg, dtype=F64)  # [f_n, f_t1, f_t2]
        predicted += wrench_map(point, n_force, sensor) @ fk
    measured = torch.tensor(data.sensordata[:6], dtype=F64)
    assert measured[:3].norm() > 1.0  # a real load
    torch.testing.assert_close(predicted, measured, rtol=1e-6, atol=1e-8)

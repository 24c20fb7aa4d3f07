"""Peg-in-hole touches made by a simulated Franka Panda, read by its joint torque sensors.

The arm is built in MuJoCo from the same modified-DH chain as
:func:`torchgpe.forces.robots.panda_urdf` (so MuJoCo's link frames are the kinematic
model's), with the link masses, centres of mass and inertias identified by Gaz et al.
(RA-L 2019, the values MuJoCo Menagerie's ``panda.xml`` carries) and the Franka Hand's
approximate inertia. Seven position actuators (joint impedance, stiffness 2000-4500 N m/rad)
drive it; gravity is off, as it is for the gravity-compensated torques the robot reports.

The gripper frame (:data:`~torchgpe.forces.robots.PANDA_GRIPPER`, the ``tool`` link) holds
the peg of :mod:`torchgpe.datasets.peg_in_hole` rigidly at the uncertain grasp offset
``xi``; the hole stands at :data:`HOLE_POSE`. Each of the three guarded touches of the
peg study is a straight-line move of the gripper, turned into joint targets by inverse
kinematics (pytorch-kinematics), until the external torque passes a threshold; the arm
then holds and settles.

Readings at each settled touch:

* ``tau (7,)``: the external joint torques, ``tau_ext`` as the Panda reports it. In
  simulation this is MuJoCo's constraint force in joint space, ``qfrc_constraint``, which
  with no joint limits or equality constraints is ``sum_c J_c^T f_c`` over the contacts
  (verified against ``mj_contactForce`` and ``mj_jac`` in the tests);
* ``wrench (6,)``: a force/torque sensor at the gripper frame (MuJoCo's sign), for the
  comparison with a wrist sensor;
* ``q (7,)``: the settled joint angles, which is all the estimator gets of the arm's pose.

Requires ``mujoco`` and ``pytorch_kinematics``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .._optional import require
from ..forces.robots import PANDA_DH, PANDA_GRIPPER, panda_urdf, serial_chain_from_urdf
from .peg_in_hole import (NoisyReadings, PegInHoleSpec, _approach_pose, _quat_str,
                          peg_and_hole_xml, sample_offsets)

__all__ = ["HOLE_POSE", "HOME_Q", "PANDA_INERTIA", "panda_chain", "panda_scene_xml",
           "solve_ik", "simulate_panda_touches", "PandaDataset", "generate_panda_datasets",
           "panda_models", "contact_joint_torques"]

#: World pose of the hole frame (its top face at z = 0.25 m), in reach of the gripper.
HOLE_POSE = np.array([0.5, 0.0, 0.25, 1.0, 0.0, 0.0, 0.0])
#: Start configuration: the gripper above the hole, pointing down.
HOME_Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, math.pi / 4])

#: (mass kg, centre of mass (3,), full inertia (Ixx, Iyy, Izz, Ixy, Ixz, Iyz)) of link1..7
#: in their DH frames, as identified by Gaz et al. 2019; then the Franka Hand (mass, com,
#: diagonal inertia, in its own frame: the flange turned -45 deg).
PANDA_INERTIA = (
    (4.970684, (0.003875, 0.002081, -0.04762), (0.70337, 0.70661, 0.009117, -1.39e-4, 6.772e-3, 0.019169)),
    (0.646926, (-0.003141, -0.02872, 0.003495), (7.962e-3, 2.811e-2, 2.5995e-2, -3.925e-3, 1.0254e-2, 7.04e-4)),
    (3.228604, (2.7518e-2, 3.9252e-2, -6.6502e-2), (3.7242e-2, 3.6155e-2, 1.083e-2, -4.761e-3, -1.1396e-2, -1.2805e-2)),
    (3.587895, (-5.317e-2, 1.04419e-1, 2.7454e-2), (2.5853e-2, 1.9552e-2, 2.8323e-2, 7.796e-3, -1.332e-3, 8.641e-3)),
    (1.225946, (-1.1953e-2, 4.1065e-2, -3.8437e-2), (3.5549e-2, 2.9474e-2, 8.627e-3, -2.117e-3, -4.037e-3, 2.29e-4)),
    (1.666555, (6.0149e-2, -1.4117e-2, -1.0517e-2), (1.964e-3, 4.354e-3, 5.433e-3, 1.09e-4, -1.158e-3, 3.41e-4)),
    (0.735522, (1.0517e-2, -4.252e-3, 6.1597e-2), (1.2516e-2, 1.0027e-2, 4.815e-3, -4.28e-4, -1.196e-3, -7.41e-4)),
)
HAND_INERTIA = (0.73, (-0.01, 0.0, 0.03), (0.001, 0.0025, 0.0017))
#: joint stiffness (N m/rad) of the position actuators; damping is a tenth of it (N m s/rad)
STIFFNESS = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)


def panda_chain(dtype=torch.float64):
    """The pytorch-kinematics chain base -> gripper frame (``tool``) of the simulated arm."""
    return serial_chain_from_urdf(panda_urdf(PANDA_GRIPPER), "tool", dtype)


def _rpy_quat(rpy) -> np.ndarray:
    """w-x-y-z quaternion of URDF ``rpy`` (``R = Rz(yaw) Ry(pitch) Rx(roll)``)."""
    r, p, y = (0.5 * v for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), \
        math.sin(y)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def _vec(v) -> str:
    return " ".join(f"{float(x):.12g}" for x in v)


def arm_xml(tool_xml: str) -> str:
    """The arm's MJCF body tree (link1 .. link8, the hand's inertia, the gripper frame
    ``tool``), with ``tool_xml`` inside the ``tool`` body."""
    body, close = "", ""
    for k, (a, d, alpha) in enumerate(PANDA_DH):
        pos = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
        quat = (math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0)
        body += f'<body name="link{k + 1}" pos="{_vec(pos)}" quat="{_vec(quat)}">'
        if k < 7:
            m, com, I = PANDA_INERTIA[k]
            body += (f'<inertial mass="{m}" pos="{_vec(com)}" fullinertia="{_vec(I)}"/>'
                     f'<joint name="joint{k + 1}" axis="0 0 1" armature="0.1" damping="1"/>')
        close += "</body>"
    hm, hc, hI = HAND_INERTIA
    xyz, rpy = PANDA_GRIPPER
    hand_quat = (math.cos(-math.pi / 8), 0, 0, math.sin(-math.pi / 8))
    body += (f'<body name="hand" quat="{_vec(hand_quat)}">'
             f'<inertial mass="{hm}" pos="{_vec(hc)}" diaginertia="{_vec(hI)}"/></body>'
             f'<body name="tool" pos="{_vec(xyz)}" quat="{_vec(_rpy_quat(rpy))}">'
             f'<site name="ft"/>{tool_xml}</body>')
    return body + close


def arm_actuators_xml() -> str:
    """The seven position actuators (joint impedance :data:`STIFFNESS`, damping a tenth)."""
    return "\n".join(f'<position joint="joint{k + 1}" kp="{kp}" kv="{kp / 10}"/>'
                     for k, kp in enumerate(STIFFNESS))


#: MuJoCo options of the arm scenes (gravity off, stiff elliptic-cone contacts)
ARM_OPTION = ('<option gravity="0 0 0" timestep="{timestep}" cone="elliptic" impratio="10" '
              'integrator="implicitfast"/>')


def panda_scene_xml(spec: PegInHoleSpec, grasp_offset: np.ndarray, *,
                    hole_pose: np.ndarray = HOLE_POSE, timestep: float = 0.001) -> str:
    """MJCF of the arm holding the peg at ``grasp_offset`` (7,) in the gripper frame, and
    the hole at ``hole_pose`` (7,). Only the peg and the hole collide."""
    assets, walls, contact = peg_and_hole_xml(spec)
    peg = (f'<body name="peg" pos="{_vec(grasp_offset[:3])}" quat="{_vec(grasp_offset[3:])}">'
           f'<geom name="peg" type="mesh" mesh="peg" mass="0.1" {contact}/></body>')
    return f"""
<mujoco model="panda_peg_in_hole_{spec.name}">
  {ARM_OPTION.format(timestep=timestep)}
  <asset>{assets}</asset>
  <worldbody>
    <body name="hole" pos="{_vec(hole_pose[:3])}" quat="{_quat_str(hole_pose[3:])}">{walls}</body>
    {arm_xml(peg)}
  </worldbody>
  <actuator>{arm_actuators_xml()}</actuator>
  <sensor><force site="ft"/><torque site="ft"/></sensor>
</mujoco>"""


def solve_ik(chain, targets: torch.Tensor, q0: torch.Tensor, *, tol: float = 1e-7):
    """Joint angles (K, 7) that put the gripper frame at ``targets (K, 7)``, started from
    ``q0 (7,)`` (pytorch-kinematics' damped pseudo-inverse IK); ``RuntimeError`` if any
    target is missed by more than ``tol`` (m, rad)."""
    import pytorch_kinematics as pk

    dtype = q0.dtype
    tf = pk.Transform3d(pos=targets[:, :3], rot=targets[:, 3:], dtype=dtype)
    ik = pk.PseudoInverseIK(chain, retry_configs=q0.reshape(1, -1), max_iterations=200,
                            pos_tolerance=tol, rot_tolerance=tol, lr=0.5,
                            early_stopping_no_improvement=None)
    sol = ik.solve(tf)
    if not bool(sol.converged.all()):
        worst = float(torch.maximum(sol.err_pos, sol.err_rot).max())
        raise RuntimeError(f"inverse kinematics missed a target by {worst:.3g}")
    return sol.solutions[:, 0]


def _world(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    from ..geometry.pose import pose_compose

    return pose_compose(torch.as_tensor(pose_a), torch.as_tensor(pose_b)).numpy()


def contact_joint_torques(model, data) -> np.ndarray:
    """``sum_c J_c^T f_c`` (nv,) from MuJoCo's contact forces (``mj_contactForce``) and
    point Jacobians (``mj_jac``): the independent check of ``qfrc_constraint``."""
    mujoco = require("mujoco", "simulating touches")

    tau = np.zeros(model.nv)
    f6 = np.zeros(6)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for i in range(data.ncon):
        c = data.contact[i]
        mujoco.mj_contactForce(model, data, i, f6)
        frame = c.frame.reshape(3, 3)  # rows: normal, tangents (world)
        f_world = frame.T @ f6[:3]  # on geom2 (the normal points from geom1 to geom2)
        for geom, sign in ((c.geom1, -1.0), (c.geom2, 1.0)):
            body = model.geom_bodyid[geom]
            mujoco.mj_jac(model, data, jacp, jacr, c.pos, body)
            tau += sign * jacp.T @ f_world
    return tau


def _external_force(model, data, site: int) -> float:
    """``|F|`` of the external wrench at ``site`` estimated from the joint torques,
    ``(J^T)^+ tau_ext``, as the Panda's ``O_F_ext_hat_K``."""
    mujoco = require("mujoco", "simulating touches")

    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, site)
    w = np.linalg.lstsq(np.vstack((jacp, jacr)).T, data.qfrc_constraint, rcond=None)[0]
    return float(np.linalg.norm(w[:3]))


def arm_guarded_move(model, chain, start: np.ndarray, direction, q_start: torch.Tensor, *,
                     torque_threshold: float | None = None, speed: float, settle_s: float,
                     max_travel: float, waypoint: float = 2.5e-4,
                     force_threshold: float | None = None, slow_speed: float | None = None,
                     backoff: float = 0.003):
    """One guarded move of the arm in a fresh ``MjData``: the gripper frame from ``start``
    (7,) along ``direction`` (3,) by inverse kinematics (waypoints every ``waypoint`` m,
    solved from ``q_start``), joint targets interpolated at ``speed`` until
    ``|qfrc_constraint|`` passes ``torque_threshold`` (N m), or the external force
    estimated at the gripper site ``ft`` from the torques passes ``force_threshold`` (N),
    then ``settle_s`` held. With ``slow_speed``, the move runs at ``speed`` to the first
    touch, backs off ``backoff`` m and goes on at ``slow_speed``: the reading is then that
    of a quasi-static press, not of the impact.

    Returns ``(data, q_first)``: the settled state (after ``mj_forward``) and the joint
    angles at ``start`` (a warm start for the next move). ``RuntimeError`` past
    ``max_travel`` without contact.
    """
    mujoco = require("mujoco", "simulating touches")

    dt = model.opt.timestep
    d = np.asarray(direction, dtype=float)
    steps = np.arange(0.0, max_travel + 1e-12, waypoint)
    line = np.repeat(np.asarray(start, dtype=float)[None], len(steps), 0)
    line[:, :3] += steps[:, None] * d
    q_line = solve_ik(chain, torch.as_tensor(line), q_start).numpy()  # (K, 7)
    data = mujoco.MjData(model)
    data.qpos[:] = q_line[0]
    data.ctrl[:] = q_line[0]
    mujoco.mj_forward(model, data)
    travelled = 0.0
    if (torque_threshold is None) == (force_threshold is None):
        raise ValueError("give one of torque_threshold and force_threshold")
    site = model.site("ft").id

    def in_contact():
        if torque_threshold is not None:
            return np.linalg.norm(data.qfrc_constraint) >= torque_threshold
        return data.ncon > 0 and _external_force(model, data, site) >= force_threshold

    def move(rate, until):
        nonlocal travelled
        while not until():
            travelled += rate * dt
            if travelled > max_travel:
                raise RuntimeError(f"the guarded move from {np.round(start[:3], 4)} along "
                                   f"{d} made no contact within {max_travel} m")
            s = max(travelled, 0.0) / waypoint
            k = min(int(s), len(steps) - 2)
            w = s - k
            data.ctrl[:] = (1 - w) * q_line[k] + w * q_line[k + 1]
            mujoco.mj_step(model, data)

    if slow_speed is None:
        move(speed, in_contact)
    else:  # fast to the first touch, back off, then slowly to the threshold
        move(speed, lambda: data.ncon > 0)
        target = travelled - backoff
        move(-speed, lambda: travelled <= target)
        for _ in range(int(0.1 / dt)):
            mujoco.mj_step(model, data)
        move(slow_speed, in_contact)
    for _ in range(int(settle_s / dt)):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    return data, torch.as_tensor(q_line[0])


@dataclass
class _Touch:
    q: np.ndarray
    tau: np.ndarray
    wrench: np.ndarray
    ncon: int


def simulate_panda_touches(spec: PegInHoleSpec, xi: np.ndarray, *, chain=None,
                           torque_threshold: float = 8.0, speed: float = 0.002,
                           settle_s: float = 0.5, max_travel: float = 0.02,
                           hole_pose: np.ndarray = HOLE_POSE, callback=None):
    """The peg study's three guarded touches, made by the arm, with the peg at ``xi`` (3,).

    Each touch: inverse kinematics of the gripper's straight line (waypoints every 0.25
    mm), joint targets interpolated along it at ``speed`` (m/s) until the external torque's
    norm passes ``torque_threshold`` (N m), then ``settle_s`` seconds held.

    Returns ``(tau (T, 7), wrench (T, 6), q (T, 7), num_contacts (T,))`` at the settled
    touches (see the module docstring). ``callback(model, data)``, optional, is called at
    each settled touch (for example to check more of MuJoCo's state).
    """
    mujoco = require("mujoco", "simulating touches")

    chain = panda_chain() if chain is None else chain
    offset = spec.parameterization()(torch.as_tensor(xi, dtype=torch.float64)).numpy()
    model = mujoco.MjModel.from_xml_string(panda_scene_xml(spec, offset, hole_pose=hole_pose))
    out = []
    q_prev = torch.as_tensor(HOME_Q, dtype=torch.float64)
    for touch in spec.touches:
        start = _world(hole_pose, _approach_pose(spec, touch))
        data, q_prev = arm_guarded_move(model, chain, start, touch.direction, q_prev,
                                        torque_threshold=torque_threshold, speed=speed,
                                        settle_s=settle_s, max_travel=max_travel)
        if callback is not None:
            callback(model, data)
        out.append(_Touch(data.qpos.copy(), data.qfrc_constraint.copy(),
                          data.sensordata[:6].copy(), data.ncon))
    return (np.stack([t.tau for t in out]), np.stack([t.wrench for t in out]),
            np.stack([t.q for t in out]), np.array([t.ncon for t in out]))


@dataclass
class PandaDataset(NoisyReadings):
    """``N`` datasets of one peg made by the arm (float64 tensors).

    Attributes:
        xi: (N, 3) true grasp offsets.
        gamma: (N, T, 7) external joint torques without noise (``noisy_gamma`` adds it).
        wrench: (N, T, 6) the gripper F/T sensor's readings without noise.
        q: (N, T, 7) settled joint angles.
        gripper_poses: (N, T, 7) the gripper frame by forward kinematics of ``q``.
        num_contacts: (N, T) MuJoCo contact counts.
    """

    spec: PegInHoleSpec
    xi: torch.Tensor
    gamma: torch.Tensor
    wrench: torch.Tensor
    q: torch.Tensor
    gripper_poses: torch.Tensor
    num_contacts: torch.Tensor

    def noisy_wrench(self, std, generator: torch.Generator) -> torch.Tensor:
        """(N, T, 6) F/T readings with i.i.d. Gaussian noise."""
        noise = torch.randn(self.wrench.shape, generator=generator, dtype=self.wrench.dtype)
        return self.wrench + torch.as_tensor(std, dtype=self.wrench.dtype) * noise


def generate_panda_datasets(spec: PegInHoleSpec, n: int = 10, *, seed: int = 0,
                            progress: bool = False) -> PandaDataset:
    """Simulate ``n`` datasets; the offsets are those of
    :func:`~torchgpe.datasets.peg_in_hole.generate_datasets` with the same ``seed``."""
    from ..estimation import JointTorqueSensor

    gen = torch.Generator().manual_seed(7919 + seed)
    xi = sample_offsets(n, gen)
    chain = panda_chain()
    it = range(n)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc=f"MuJoCo Panda {spec.name} touches", leave=False)
    out = [simulate_panda_touches(spec, xi[i].numpy(), chain=chain) for i in it]
    tau, wrench, q, k = (torch.as_tensor(np.stack(a)) for a in zip(*out))
    poses = JointTorqueSensor(chain, "tool").frame_pose(q)
    return PandaDataset(spec, xi, tau, wrench, q, poses, k)


def panda_models(spec: PegInHoleSpec, *, p: float = 150.0, reading_scale: float = 1.0,
                 terms=(), dtype=torch.float64, **kw):
    """``(joint_torque_model, wrist_model)``: the nominal peg-in-hole model read by the
    arm's joint torques (per-step data: ``q``) and by the gripper F/T sensor (per-step
    data: the gripper poses), both with the hole at :data:`HOLE_POSE`.

    ``reading_scale`` (m) divides the joint torques (the model's ``reading_scale``,
    which makes no claim on the noise): a torque is a force times a lever arm of 0.3-0.6 m here, so
    at 1 the readings weigh less against eq. 11's penalties than a wrist sensor's forces
    do. It trades the penalties' bias against the noise, so it is chosen per noise level
    on a validation split (``experiments/joint_torque.py``). ``terms`` (e.g. a
    :class:`~torchgpe.estimation.PriorTerm`) join both models.
    """
    from ..estimation import ContactModel, JointTorqueSensor
    from .peg_in_hole import nominal_model

    if not (reading_scale > 0 and math.isfinite(reading_scale)):
        raise ValueError(f"reading_scale must be finite and > 0, got {reading_scale}")
    wrist = nominal_model(spec, p=p, dtype=dtype, **kw)
    hole = torch.as_tensor(HOLE_POSE, dtype=dtype)
    common = dict(friction=spec.friction, k1=wrist.k1, k2=wrist.k2,
                  smoothing=wrist.force_layer.smoothing, environment_pose=hole,
                  horizon=wrist.horizon,
                  terms=list(terms))
    wrist = ContactModel(wrist.object_geometry, wrist.environment_geometry,
                         wrist.parameterization, wrist.sensor, **common)
    joint = ContactModel(wrist.object_geometry, wrist.environment_geometry,
                         wrist.parameterization, JointTorqueSensor(panda_chain(dtype), "tool"),
                         reading_scale=None if reading_scale == 1.0 else reading_scale,
                         **common)
    return joint, wrist

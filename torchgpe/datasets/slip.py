"""A grasp that slips: peg-in-hole touches in one continuous MuJoCo run, sampled at a
sensor rate, for tracking (Sec. II, "object tracking").

The peg of :mod:`torchgpe.datasets.peg_in_hole` hangs from the gripper through three
joints that are the grasp offset itself: a slide along the gripper's x, a slide along its
z and a hinge about its y (the finger-closing axis), in the order of
:class:`~torchgpe.estimation.PlanarGraspOffset`, so the joints' positions are ``xi``. Each
joint has Coulomb friction (``frictionloss``) and damping: the fingers' grip. A press
harder than the grip makes the peg slip in the hand, and the slip persists.

One run makes the peg study's three touches in turn without letting go: start 3 mm above
touch ``k``, move down until the sensed force passes 8 N, press 1.5 mm further (where the
load passes the grip's friction, the peg slips), scrub +-1 mm along the gripper's x for
2 s while pressing, lift, and move on. The F/T sensor
sits at a site on a body fixed to the gripper that carries the jointed peg, so it reads
the wrench the grip transmits. Every ``1 / rate`` seconds the run records the gripper
pose, the reading, the true ``xi`` and whether there is contact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .._optional import require
from .peg_in_hole import (PegInHoleSpec, _approach_pose, _invert, _quat_str, _rotation,
                          held_object_scene_xml, peg_and_hole_xml)

__all__ = ["Grip", "slip_scene_xml", "SlipSequence", "simulate_slip_sequence"]


@dataclass(frozen=True)
class Grip:
    """The grip's friction (N, N, N m) and damping of the three grasp joints."""

    friction_x: float = 6.0
    friction_z: float = 12.0
    friction_theta: float = 0.25
    damping: float = 20.0


def slip_scene_xml(spec: PegInHoleSpec, xi0: np.ndarray, grip: Grip = Grip(),
                   timestep: float = 0.001) -> str:
    """MJCF of the jointed grasp, the peg starting at offset ``xi0`` (3,)."""
    assets, walls, contact = peg_and_hole_xml(spec)
    nominal = spec.nominal
    inv = _invert(nominal)
    d = grip.damping
    arm = 2.0  # joint armature (kg; kg m^2 / 100 for the hinge): the grip's friction
    # constraint then holds (MuJoCo softens a constraint by the inverse inertia it acts
    # on, and the peg alone weighs 0.1 kg)
    hold = 'solreffriction="0.002 1" solimpfriction="0.999 0.9999 0.001"'
    wrist = f"""<body name="wrist" pos="{_quat_str(nominal[:3])}" quat="{_quat_str(nominal[3:])}">
        <site name="ft" pos="{_quat_str(inv[:3])}" quat="{_quat_str(inv[3:])}"/>
        <body name="peg">
          <joint name="grasp_x" type="slide" axis="1 0 0" frictionloss="{grip.friction_x}"
                 damping="{d}" {hold} armature="{arm}"/>
          <joint name="grasp_z" type="slide" axis="0 0 1" frictionloss="{grip.friction_z}"
                 damping="{d}" {hold} armature="{arm}"/>
          <joint name="grasp_theta" type="hinge" axis="0 1 0"
                 frictionloss="{grip.friction_theta}" damping="{0.05 * d}" {hold}
                 armature="{0.01 * arm}"/>
          <geom name="peg" type="mesh" mesh="peg" mass="0.1" {contact}/>
        </body>
      </body>"""
    return held_object_scene_xml(f"slip_{spec.name}", timestep, assets, walls, wrist)


@dataclass
class SlipSequence:
    """A tracking run (float64 tensors), ``S`` samples.

    Attributes:
        t: (S,) sample times (s).
        gripper_poses: (S, 7) gripper poses.
        gamma: (S, 6) F/T readings without noise.
        xi: (S, 3) the true grasp offsets (the grasp joints).
        in_contact: (S,) bool, the peg touches the hole.
        rate: samples per second.
    """

    t: torch.Tensor
    gripper_poses: torch.Tensor
    gamma: torch.Tensor
    xi: torch.Tensor
    in_contact: torch.Tensor
    rate: float

    def noisy_gamma(self, std, generator: torch.Generator) -> torch.Tensor:
        noise = torch.randn(self.gamma.shape, generator=generator, dtype=self.gamma.dtype)
        return self.gamma + torch.as_tensor(std, dtype=self.gamma.dtype) * noise


def simulate_slip_sequence(spec: PegInHoleSpec, xi0: np.ndarray, *, grip: Grip = Grip(),
                           rate: float = 100.0, force_threshold: float = 8.0,
                           press: float = 0.0015, speed: float = 0.005,
                           scrub: float = 0.001, scrub_s: float = 2.0, above: float = 0.003,
                           lift: float = 0.005, transfer_s: float = 0.3) -> SlipSequence:
    """One continuous run of the three touches (see the module docstring)."""
    mujoco = require("mujoco", "simulating touches")

    model = mujoco.MjModel.from_xml_string(slip_scene_xml(spec, xi0, grip))
    data = mujoco.MjData(model)
    dt = model.opt.timestep
    every = max(int(round(1.0 / (rate * dt))), 1)
    jx, jz, jt = (model.joint(n).qposadr[0] for n in ("grasp_x", "grasp_z", "grasp_theta"))
    data.qpos[jx], data.qpos[jz], data.qpos[jt] = xi0
    rec = {k: [] for k in ("t", "pose", "gamma", "xi", "contact")}
    step = [0]

    def advance():
        mujoco.mj_step(model, data)
        step[0] += 1
        if step[0] % every == 0:
            q = data.qpos[3:7] / np.linalg.norm(data.qpos[3:7])
            rec["t"].append(data.time)
            rec["pose"].append(np.concatenate((data.qpos[:3], q)))
            rec["gamma"].append(data.sensordata[:6].copy())
            rec["xi"].append(np.array([data.qpos[jx], data.qpos[jz], data.qpos[jt]]))
            rec["contact"].append(data.ncon > 0)

    def set_target(pose):
        data.mocap_pos[0], data.mocap_quat[0] = pose[:3], pose[3:]

    def glide(a, b, seconds):  # a straight line, the (small) rotation interpolated
        n = max(int(seconds / dt), 1)
        for i in range(1, n + 1):
            s = i / n
            p = a.copy()
            p[:3] = (1 - s) * a[:3] + s * b[:3]
            q = (1 - s) * a[3:] + s * b[3:]
            p[3:] = q / np.linalg.norm(q)
            set_target(p)
            advance()

    first = _approach_pose(spec, spec.touches[0])
    first[2] -= 0.008 - above  # the approach poses put the tip 8 mm above the wall
    data.qpos[:7] = first
    set_target(first)
    mujoco.mj_forward(model, data)
    current = first
    for touch in spec.touches:
        start = _approach_pose(spec, touch)
        start[2] -= 0.008 - above
        glide(current, start, transfer_s)
        pose = start.copy()
        d = np.asarray(touch.direction, dtype=float)
        travelled = 0.0
        while np.linalg.norm(data.sensordata[:3]) < force_threshold:
            travelled += speed * dt
            if travelled > 0.03:
                raise RuntimeError(f"touch {touch} made no contact")
            pose[:3] = start[:3] + travelled * d
            set_target(pose)
            advance()
        # press on: where the load passes the grip's friction, the peg slips
        base = pose.copy()
        base[:3] = pose[:3] + press * d
        glide(pose, base, 0.5)
        # scrub along the gripper's x while pressing
        n = int(scrub_s / dt)
        R = _rotation(base[3:])
        for i in range(n):
            p = base.copy()
            p[:3] = base[:3] + scrub * math.sin(2 * math.pi * i / n) * R[:, 0]
            set_target(p)
            advance()
        up = base.copy()
        up[2] += lift + press
        glide(base, up, 0.3)
        current = up
    t, poses, gamma, xi, contact = (np.asarray(rec[k]) for k in ("t", "pose", "gamma", "xi",
                                                                   "contact"))
    return SlipSequence(torch.as_tensor(t), torch.as_tensor(poses), torch.as_tensor(gamma),
                        torch.as_tensor(xi), torch.as_tensor(contact), float(rate))

"""
Your own robot: a grasp offset from joint torques
=================================================

A robot given by its URDF (here a four-joint arm written out in the script: a vertical
lift, a yaw and two pitch joints) holds a box at an unknown planar offset and senses its
contacts through its joint torques alone. Six touches on a floor are made by the model
itself (``simulate_readings``), and Gauss-Newton recovers the offset with its covariance.

    python examples/own_robot_joint_torques.py
"""
import math
import os
import tempfile

import matplotlib.pyplot as plt
import torch
import trimesh

import torchgpe as tg
from torchgpe.forces import serial_chain_from_urdf

F64 = torch.float64
URDF = """<robot name="arm">
  <link name="base"/><link name="carriage"/><link name="upper"/><link name="fore"/><link name="tool"/>
  <joint name="lift" type="prismatic"><parent link="base"/><child link="carriage"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="100" velocity="1"/></joint>
  <joint name="yaw" type="revolute"><parent link="carriage"/><child link="upper"/>
    <origin xyz="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="50" velocity="1"/></joint>
  <joint name="shoulder" type="revolute"><parent link="upper"/><child link="fore"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="50" velocity="1"/></joint>
  <joint name="wrist" type="revolute"><parent link="fore"/><child link="tool"/>
    <origin xyz="0.25 0 0"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="20" velocity="1"/></joint>
</robot>"""

# The robot and what it holds: a 3 x 2 x 8 cm box, 6 cm below the tool frame, at an
# unknown planar offset (x, z, angle), sensed through the four joint torques.
chain = serial_chain_from_urdf(URDF, "tool")  # exact in float64 (see its docstring)
sensor = tg.JointTorqueSensor(chain, "tool")
box_file = os.path.join(tempfile.mkdtemp(), "box.stl")
trimesh.creation.box((0.03, 0.02, 0.08)).export(box_file)
grasp = tg.PlanarGraspOffset(torch.tensor([0.0, 0.0, -0.06, 1.0, 0.0, 0.0, 0.0],
                                          dtype=F64))
model = tg.ContactModel.from_meshes(box_file, "floor", grasp, sensor, floor_size=2.0)
truth = torch.tensor([0.002, -0.001, math.radians(2.0)], dtype=F64)

# Six touches: yaw, shoulder and wrist angles; the lift is lowered until the box just
# touches the floor (a guarded move, here by bisection on the model's gaps).
angles = torch.tensor([[0.2, 0.3, -0.1], [-0.3, 0.1, 0.25], [0.5, 0.4, -0.6],
                       [-0.1, -0.2, 0.5], [0.1, 0.5, -1.0], [-0.4, -0.3, 0.9]],
                      dtype=F64)
low, high = torch.full((6,), -1.0, dtype=F64), torch.full((6,), 1.0, dtype=F64)
for _ in range(50):
    lift = 0.5 * (low + high)
    gaps = model.gaps(truth, torch.cat((lift[:, None], angles), -1))
    touching = gaps.amin(-1) <= 0
    low, high = torch.where(touching, lift, low), torch.where(touching, high, lift)
q = torch.cat((low[:, None], angles), -1)  # the highest lift found that touches
touches = tg.simulate_readings(model, truth, q, noise_std=0.002,
                               generator=torch.Generator().manual_seed(0))

prior, bounds = tg.offset_prior([0.003, 0.003, math.radians(3.0)])
estimator = tg.make_estimator(model, prior, bounds=bounds, covariance=True)
result = estimator(touches.frame_poses, touches.gamma,
                   generator=torch.Generator().manual_seed(1))
std = result.covariance.diagonal().sqrt()
print(f"{chain.n_joints}-joint arm, readings {tuple(touches.gamma.shape)} (touches x "
      f"joints), path {result.backend}, status {tg.SolverStatus(int(result.status)).name}")
for name, unit, f, k in (("x", "mm", 1e3, 0), ("z", "mm", 1e3, 1),
                         ("theta", "deg", 180 / math.pi, 2)):
    print(f"{name:5s} truth {f * truth[k]:7.3f} {unit}  "
          f"estimate {f * result.xi[k]:7.3f} +- {f * std[k]:.3f}")

fig, ax = plt.subplots(figsize=(6, 3))
scale = torch.tensor([1e3, 1e3, 180 / math.pi], dtype=F64)
ax.bar([k - 0.2 for k in range(3)], truth * scale, 0.4, label="truth")
ax.bar([k + 0.2 for k in range(3)], result.xi.detach() * scale, 0.4,
       yerr=std * scale, capsize=4, label="estimate +- std")
ax.set_xticks(range(3), ["x (mm)", "z (mm)", "theta (deg)"])
ax.axhline(0.0, color="0.6", lw=0.8)
ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

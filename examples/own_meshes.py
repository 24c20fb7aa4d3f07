"""
Your own meshes and readings
============================

Your own meshes, end to end: two mesh files and readings made by the model itself, to
the grasp-offset estimate and its covariance.

    python examples/own_meshes.py
"""
import math
import os
import tempfile

import numpy as np
import matplotlib.pyplot as plt
import torch
import trimesh

import torchgpe as tg

# Two mesh files, as you would have them (made here with trimesh): a box held in the
# gripper, and a step block (non-convex: CoACD cuts it into convex pieces, cached on
# disk).
folder = tempfile.mkdtemp()
object_file = os.path.join(folder, "box.stl")
block_file = os.path.join(folder, "step.stl")
trimesh.creation.box((0.03, 0.02, 0.08)).export(object_file)
profile = np.array([[-0.1, -0.04], [0.1, -0.04], [0.1, 0.03], [0.0, 0.03], [0.0, 0.0],
                    [-0.1, 0.0]])
step = trimesh.creation.extrude_triangulation(
    profile, [[0, 1, 4], [0, 4, 5], [1, 2, 4], [2, 3, 4]], 0.2)
step.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))
step.apply_translation((0, 0.1, 0)).export(block_file)

# The model: the box 6 cm below the gripper at an unknown planar offset, the block
# below.
F64 = torch.float64
grasp = tg.PlanarGraspOffset(torch.tensor([0.0, 0.0, -0.06, 1.0, 0.0, 0.0, 0.0],
                                          dtype=F64))
model = tg.ContactModel.from_meshes(object_file, block_file, grasp)

# Four touches: the gripper (x, y, tilts) over the block, moved down until the box
# touches.
touches = torch.tensor([[0.05, 0.0, 0.3, 0.1], [-0.05, 0.02, -0.3, 0.2],
                        [-0.02, -0.03, 0.2, -0.3], [0.06, 0.03, -0.2, -0.3]], dtype=F64)
tilts = torch.cat((touches[:, 2:], torch.zeros(4, 1, dtype=F64)), -1)
frames = torch.cat((touches[:, :2], torch.full((4, 1), 0.2, dtype=F64),
                    tg.axis_angle_to_quaternion(tilts)), -1)
truth = torch.tensor([0.002, -0.001, math.radians(2.0)], dtype=F64)
touches = tg.simulate_readings(model, truth, frames, approach=[0.0, 0.0, -1.0],
                               travel=0.3, noise_std=0.01,
                               generator=torch.Generator().manual_seed(0))

prior, bounds = tg.offset_prior([0.003, 0.003, math.radians(3.0)])
estimator = tg.make_estimator(model, prior, bounds=bounds, covariance=True)
result = estimator(touches.frame_poses, touches.gamma,
                   generator=torch.Generator().manual_seed(1))
std = result.covariance.diagonal().sqrt()
print(f"{len(model.environment_geometry)} pieces, {result.contact_pairs} pairs per "
      f"touch kept; status {tg.SolverStatus(int(result.status)).name}")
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

"""
A dish grasp from a mesh file
=============================

Estimate how a dish sits in the gripper, from a mesh file, in a few lines.

A user's own dish mesh (here a revolved profile written to an OBJ file, as a stand-in for
a scan or a CAD export) becomes a smooth convex model; MuJoCo simulates four guarded
floor touches with an unknown grasp; Gauss-Newton recovers the grasp offset from the
wrist readings, and the gripper pose that stands the dish in a rack slot follows.

    python examples/estimate_dish_grasp.py [path/to/dish.obj]
"""

import os
import sys
import tempfile

import matplotlib.pyplot as plt
import numpy as np
import torch

import torchgpe as tg
from torchgpe.datasets import dishes

if len(sys.argv) > 1:
    path = sys.argv[1]  # axis z, the foot on z = 0, metres
else:
    path = os.path.join(tempfile.mkdtemp(), "plate.obj")
    dishes.revolve_profile([(0.0, 0.003), (0.05, 0.003), (0.052, 0.0), (0.062, 0.0),
                            (0.11, 0.018), (0.07, 0.006), (0.0, 0.006)]).export(path)

spec = dishes.dish_from_mesh(path, "my plate")              # grasp frame, touches
model = dishes.nominal_model(spec)                           # smoothed hull vs the floor
geom = model.object_geometry.pieces[0]
print(f"model: {geom.num_vertices} vertices, support within "
      f"[{geom.support_bounds[0]:.4f}, {geom.support_bounds[1]:.4f}] of the mesh hull's")

truth = np.array([0.008, -0.006, np.radians(6.0)])           # unknown to the estimator
gamma, poses = dishes.simulate_touches(spec, truth)          # 4 touches, wrist F/T
gamma = torch.as_tensor(gamma) + 1e-3 * torch.randn(4, 6, generator=torch.Generator().manual_seed(0),
                                                    dtype=torch.float64)
prior, bounds = dishes.offset_prior()
est = tg.make_estimator(model, prior, "gauss-newton", bounds=bounds)
r = est(torch.as_tensor(poses)[None], gamma[None], generator=torch.Generator().manual_seed(1))
xi = r.xi[0].numpy()
print(f"true offset      dx {truth[0] * 1e3:6.2f} mm  dz {truth[1] * 1e3:6.2f} mm  "
      f"theta {np.degrees(truth[2]):6.2f} deg")
print(f"estimated offset dx {xi[0] * 1e3:6.2f} mm  dz {xi[1] * 1e3:6.2f} mm  "
      f"theta {np.degrees(xi[2]):6.2f} deg  ({r.status[0].item() == 0 and 'converged'})")
rack = dishes.rack_for(spec)
print("gripper pose for slot 1:", np.round(dishes.placement_pose(spec, rack, xi, slot=1), 4))

# the readings against those the model predicts at the estimate, touch by touch
with torch.no_grad():
    predicted = model(r.xi[0], torch.as_tensor(poses), gamma).predicted  # P f* (eq. 10)
fig, ax = plt.subplots(figsize=(7, 3))
at = np.arange(24)
ax.bar(at - 0.2, gamma.reshape(-1), 0.4, label="measured")
ax.bar(at + 0.2, predicted.reshape(-1), 0.4, label="predicted at the estimate")
ax.set_xticks(at[::6] + 2.5, [f"touch {k + 1}" for k in range(4)])
ax.set_ylabel("fx, fy, fz (N), tx, ty, tz (N m)", fontsize=8)
ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

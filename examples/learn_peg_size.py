"""
Learning a peg's size from readings
===================================

Learn a peg's size from force/torque readings of known touches, then estimate with it.

The ContactModel is an nn.Module: its peg gets learnable per-axis scales (and p), Adam
lowers the eq. 11 cost at the known grasp offsets of a calibration run, and the learned
model then estimates unknown offsets. MuJoCo simulates a peg 5-8% off its CAD size.

    python examples/learn_peg_size.py [--steps 100]
"""
import argparse

import matplotlib.pyplot as plt
import torch

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.geometry import learnable_geometry, learned_scale

ap = argparse.ArgumentParser()
ap.add_argument("--steps", type=int, default=100)
args = ap.parse_args()
nominal, true_scale = pih.rect_peg(), (0.95, 1.05, 1.08)
true = pih.perturbed_peg(nominal, true_scale, clearance=1e-3)  # the real peg
calib, test = pih.generate_datasets(true, 5, seed=1), pih.generate_datasets(true, 10, seed=0)
gamma_calib, gamma_test = (d.noisy_gamma(1e-3, torch.Generator().manual_seed(0))
                           for d in (calib, test))

model = pih.nominal_model(nominal)  # the CAD model, an nn.Module
peg = learnable_geometry(model.object_geometry.pieces[0])  # valid under any step
opt = torch.optim.Adam(model.parameters(), lr=0.02)
costs = []
for step in range(args.steps + 1):
    opt.zero_grad()
    loss = model(calib.xi, calib.gripper_poses, gamma_calib).cost.mean()  # at known xi
    loss.backward()
    opt.step()
    costs.append(loss.item())
    if step % 25 == 0:
        print(f"step {step:3d}  cost {loss.item():.3e}  scale "
              f"{[round(v, 3) for v in learned_scale(peg).tolist()]}")
print(f"true scale {list(true_scale)}")

prior, bounds = pih.offset_prior()
for name, m in (("nominal", pih.nominal_model(nominal)), ("learned", model)):
    with torch.no_grad():
        xi = tg.make_estimator(m, prior, bounds=bounds)(
            test.gripper_poses, gamma_test, generator=torch.Generator().manual_seed(0)).xi
    err = 1e3 * (xi[:, :2] - test.xi[:, :2]).norm(dim=-1).median()
    print(f"{name} model: median position error {err:.3f} mm")

fig, ax = plt.subplots(figsize=(6, 3.2))
ax.semilogy(costs)
ax.set(xlabel="Adam step", ylabel="cost at the known offsets")
fig.tight_layout()
plt.show()

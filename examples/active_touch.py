"""
Choosing the next touch
=======================

A touch loop: plan the next touch from the current belief, make it, estimate, repeat.
The model itself stands in for the robot here (:func:`torchgpe.simulate_readings` with a
guarded move), so the loop runs anywhere; with a robot, the touch is a real guarded move
and its settled pose and reading go to the estimator the same way.

The readings are whitened by their noise (the model's ``covariance``) and the prior enters
as a :class:`~torchgpe.PriorTerm`, so the estimate is the posterior's mode and its Laplace
covariance (``covariance=True``) the belief that plans the next touch. It prints the
median errors over four grasp offsets after each touch, planned and, against it, the same
number of touches taken in the candidates' own order.

    python examples/active_touch.py
"""
import math

import matplotlib.pyplot as plt
import torch

import torchgpe as tg
from torchgpe.applications import plan_next_touch

F64 = torch.float64
noise = 0.01
peg = tg.SupportGeometry.box([0.01, 0.01, 0.04], p=100.0)  # a 2 x 2 x 8 cm peg
floor = tg.SupportGeometry.box([0.3, 0.3, 0.05], p=100.0)
grasp = tg.PlanarGraspOffset(torch.tensor([0, 0, -0.06, 1, 0, 0, 0], dtype=F64))
limits = torch.tensor([0.003, 0.003, math.radians(3.0)], dtype=F64)  # known to 3 mm, 3 deg
prior_std = limits / math.sqrt(3.0)  # the uniform box's standard deviations
model = tg.ContactModel(peg, floor, grasp, tg.WristForceTorqueSensor(),
                        covariance=noise ** 2 * torch.eye(6, dtype=F64),
                        environment_pose=torch.tensor([0, 0, -0.05, 1, 0, 0, 0], dtype=F64))
model = model.with_terms([tg.PriorTerm(torch.zeros(3, dtype=F64), std=prior_std)])
prior, bounds = tg.offset_prior(limits)
estimator = tg.make_estimator(model, prior, bounds=bounds, covariance=True)

# 48 candidate guarded moves: the gripper 20 cm up, tilted about 16 horizontal axes by
# 10, 20 or 30 deg, moving straight down
axes = [2 * math.pi * k / 16 for k in range(16)]
tilts = torch.tensor([[t * math.cos(a), t * math.sin(a), 0.0] for a in axes
                      for t in (math.radians(10), math.radians(20), math.radians(30))], dtype=F64)
candidates = torch.cat((torch.tensor([[0.0, 0.0, 0.2]], dtype=F64).expand(len(tilts), 3),
                        tg.axis_angle_to_quaternion(tilts)), -1)
down = [0.0, 0.0, -1.0]


def touch_loop(choose, truth, touches=4, seed=0):
    gen = torch.Generator().manual_seed(seed)  # the robot's noise
    draws = torch.Generator().manual_seed(seed)  # the estimator's extra starts, if it needs any
    belief = (torch.zeros(3, dtype=F64), torch.diag(prior_std ** 2))
    frames, readings, errors = [], [], []
    for k in range(touches):
        pick = choose(k, belief)
        made = tg.simulate_readings(model, truth, candidates[pick][None], approach=down,
                                    travel=0.3, noise_std=noise, generator=gen)  # the robot
        frames.append(made.frame_poses[0])
        readings.append(made.gamma[0])
        starts = torch.cat((belief[0][None], estimator.initial_starts((), gen)[:2]))
        result = estimator(torch.stack(frames), torch.stack(readings), initial_xi=starts,
                           generator=draws)
        belief = (result.xi.detach(), result.covariance)
        e = result.xi.detach() - truth
        errors.append((1e3 * float(e[:2].norm()), math.degrees(float(e[2].abs()))))
    return errors


def planned(k, belief):
    return plan_next_touch(model, belief, candidates, down, force=5.0, travel=0.3).best


def in_order(k, belief):
    return 3 * k  # the first axes at 10 deg: touches taken in the candidates' order


# four grasp offsets (x, z in m, angle in rad) inside the prior; the median errors
truths = (2 * torch.rand(4, 3, generator=torch.Generator().manual_seed(1), dtype=F64) - 1) * limits
fig, (ax_p, ax_r) = plt.subplots(1, 2, figsize=(8, 3.2))
for name, choose in (("planned", planned), ("in order", in_order)):
    errors = torch.tensor([touch_loop(choose, t, seed=i) for i, t in enumerate(truths)])
    med = errors.median(0).values
    print(f"{name:9s}" + "  ".join(f"{k + 1}: {p:.2f} mm {r:.2f} deg"
                                   for k, (p, r) in enumerate(med.tolist())))
    touches = range(1, len(med) + 1)
    ax_p.plot(touches, med[:, 0], "o-", label=name)
    ax_r.plot(touches, med[:, 1], "o-", label=name)
ax_p.set(xlabel="touches", ylabel="median position error (mm)")
ax_r.set(xlabel="touches", ylabel="median rotation error (deg)")
ax_p.legend()
fig.tight_layout()
plt.show()

"""
Growth distances and their gradients
====================================

Growth distances and their gradients between a box and a hexagonal prism.

    python examples/demo_growth_distance.py
"""

import matplotlib.pyplot as plt
import torch

import torchgpe as tg


def main():
    dtype = torch.float64
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=10.0, learnable=True)
    hexa = tg.SupportGeometry.prism(6, 0.03, 0.04, p=10.0)

    # three poses of the prism: separated, touching-ish, penetrating
    pose_box = tg.identity_pose(dtype=dtype)
    q = tg.axis_angle_to_quaternion(torch.tensor([0.2, -0.1, 0.3], dtype=dtype))
    pose_hexa = torch.stack([torch.cat((torch.tensor([x, 0.01, 0.0], dtype=dtype), q))
                             for x in (0.15, 0.075, 0.04)]).requires_grad_()

    res = tg.growth_distance(box, pose_box, hexa, pose_hexa)
    res.sigma.sum().backward()  # one backward pass reaches the poses and the box
    grad_pose = pose_hexa.grad

    torch.set_printoptions(precision=4, sci_mode=False)
    for k in range(3):
        state = "separated" if res.sigma[k] > 1 else "penetrating"
        print(f"pose {k}: sigma = {res.sigma[k].item():.5f} ({state}), converged = "
              f"{bool(res.converged[k])} in {int(res.iterations[k])} iterations")
        print(f"  normal  = {res.normal[k].detach()}")
        print(f"  point   = {res.point[k].detach()}")
        print(f"  d sigma / d position_j = {grad_pose[k, :3]}")
    print("d sum(sigma) / d box p        =", f"{box.p.grad.item():.5f}")
    print("d sum(sigma) / d box vertices =\n", box.vertices.grad)

    # a sweep of the prism along x in one batched call, and d sigma / dx from autograd
    x = torch.linspace(0.02, 0.2, 100, dtype=dtype)
    sweep = torch.cat((torch.stack((x, torch.full_like(x, 0.01), torch.zeros_like(x)), -1),
                       q.expand(100, 4)), -1).requires_grad_()
    s = tg.growth_distance(box, pose_box, hexa, sweep).sigma
    (ds,) = torch.autograd.grad(s.sum(), sweep)
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(x, s.detach(), label="sigma")
    ax.plot(x, ds[:, 0] / 10, label="d sigma / dx (1/m), divided by 10")
    ax.plot(pose_hexa[:, 0].detach(), res.sigma.detach(), "ko", label="the three poses")
    ax.axhline(1.0, color="0.6", lw=0.8)
    ax.set_xlabel("prism position x (m)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    plt.show()


if __name__ == "__main__":
    main()

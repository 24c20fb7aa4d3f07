"""
Fitting a body by gradient descent
==================================

Learn a body's vertices and p by gradient descent through growth_distance.

A hidden "true" box (p = 12) is probed by a known hexagonal prism at random poses; we
record the growth factors and contact normals, then fit a learnable body that starts as
a p = 5 cube. Gradients reach its vertices and p through the implicit derivatives.

    python examples/fit_geometry.py [--steps 150]
"""

import argparse

import matplotlib.pyplot as plt
import torch

import torchgpe as tg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--probes", type=int, default=256)
    args = ap.parse_args()
    dtype = torch.float64
    gen = torch.Generator().manual_seed(0)

    truth = tg.SupportGeometry.box([0.5, 0.3, 0.2], p=12.0)
    probe = tg.SupportGeometry.prism(6, 0.15, 0.1, p=10.0)
    dirs = torch.randn(args.probes, 3, generator=gen, dtype=dtype)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    poses = torch.cat((1.2 * dirs, tg.random_quaternion((args.probes,), generator=gen)), -1)
    with torch.no_grad():
        measured = tg.growth_distance(truth, tg.identity_pose(), probe, poses)

    model = tg.SupportGeometry.box([0.35, 0.35, 0.35], p=5.0, learnable=True)
    opt = torch.optim.Adam([{"params": [model.vertices], "lr": 5e-3},
                            {"params": [model.p], "lr": 0.1}])
    test_dirs = tg.geometry.fibonacci_sphere(500)

    def shape_error():
        with torch.no_grad():
            return float((model.support(test_dirs) - truth.support(test_dirs)).abs().max())

    print(f"start: max |h_model - h_true| over directions = {shape_error():.4f}, "
          f"p = {float(model.p.detach()):.2f}")
    history = []
    for step in range(args.steps + 1):
        opt.zero_grad()
        r = tg.growth_distance(model, tg.identity_pose(), probe, poses)
        ok = r.converged
        loss = ((r.sigma - measured.sigma)[ok] ** 2).mean() + \
            (1 - (r.normal * measured.normal).sum(-1))[ok].mean()
        loss.backward()
        opt.step()
        with torch.no_grad():
            model.p.clamp_(min=2.5)
        history.append((loss.item(), shape_error()))
        if step % 25 == 0:
            print(f"step {step:4d}  loss {loss.item():.3e}  p {float(model.p.detach()):6.2f}  "
                  f"shape error {history[-1][1]:.4f}  converged {ok.double().mean().item():.3f}")
    v = model.vertices.detach()
    print("learned half extents (mean |vertex| per axis):", v.abs().mean(0))
    print(f"end: max |h_model - h_true| = {shape_error():.4f} (true half extents 0.5, 0.3, 0.2)")

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.semilogy([h[0] for h in history], label="loss")
    ax.semilogy([h[1] for h in history], label="max |h_model - h_true|")
    ax.set_xlabel("Adam step")
    ax.legend(fontsize=8)
    fig.tight_layout()
    plt.show()


if __name__ == "__main__":
    main()

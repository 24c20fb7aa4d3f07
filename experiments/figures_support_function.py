"""Reproduce Fig. 1 and Fig. 2 of the paper.

Fig. 1: the shape traced by the support points s = dh/dx of the proposed support function
(eq. 4) and of a naive log-sum-exp ("softmax") support function, for the square vertex set
{[1, 1], [1, -1], [-1, 1], [-1, -1]}. The proposed one is always a convex body (Theorem 2);
the log-sum-exp one is not 1-homogeneous, and its curve is not the boundary of the set it
smooths (it shrinks to the centre for small sharpness).

Fig. 2: a polytope smoothed by eq. 4 for p = 5, 10, 20, 40.

    python experiments/figures_support_function.py
Writes experiments/results/fig1_support_functions.png and fig2_smoothing.png.
"""

import argparse
import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

import torchgpe as tg  # noqa: E402
from torchgpe.geometry._support import support_terms  # noqa: E402


def proposed_curve(V, p, dirs):
    return support_terms(V, torch.tensor([p], dtype=V.dtype), dirs).s


def lse_curve(V, beta, dirs):
    """Support points of h(x) = log(sum_i exp(beta v_i.x)) / beta: softmax-weighted vertices."""
    w = torch.softmax(beta * dirs @ V.T, dim=-1)
    return w @ V


def fig1(out):
    V = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]], dtype=torch.float64)
    th = torch.linspace(0, 2 * math.pi, 721, dtype=torch.float64)
    dirs = torch.stack((th.cos(), th.sin()), -1)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
    for p in (2.5, 4, 8, 16, 64):
        s = proposed_curve(V, p, dirs)
        axes[0].plot(s[:, 0], s[:, 1], label=f"p = {p:g}")
    for beta in (0.5, 1, 2, 4, 16):
        s = lse_curve(V, beta, dirs)
        axes[1].plot(s[:, 0], s[:, 1], label=f"beta = {beta:g}")
    for ax, title in zip(axes, ("proposed: (sum max(v.x, 0)^p)^(1/p)",
                                "naive softmax: log(sum exp(beta v.x))/beta")):
        sq = V[[0, 1, 3, 2, 0]]
        ax.plot(sq[:, 0], sq[:, 1], "k--", lw=0.8, label="convex hull")
        ax.set_aspect("equal")
        ax.set_xlim(-1.8, 1.8)
        ax.set_ylim(-1.8, 1.8)
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8, loc="upper right")
    fig.suptitle("Fig. 1: support points s(x) = dh/dx over all directions x")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "fig1_support_functions.png"), dpi=130)
    plt.close(fig)


def fig2(out):
    gen = torch.Generator().manual_seed(3)
    pts = torch.randn(14, 3, generator=gen, dtype=torch.float64)
    pts = pts / pts.norm(dim=-1, keepdim=True) * torch.tensor([1.4, 1.0, 0.7], dtype=torch.float64)
    fig = plt.figure(figsize=(13, 3.6))
    for k, p in enumerate((5, 10, 20, 40)):
        body = tg.SupportGeometry.from_points(pts, float(p), center="centroid")
        surf = body.surface_points(3000).numpy()
        mesh = trimesh.Trimesh(surf, ConvexHull(surf).simplices)
        mesh.fix_normals()  # consistent winding, for shading
        ax = fig.add_subplot(1, 4, k + 1, projection="3d")
        ax.plot_trisurf(surf[:, 0], surf[:, 1], surf[:, 2], triangles=mesh.faces,
                        color="tab:blue", linewidth=0, antialiased=True, shade=True)
        v = body.vertices.numpy()
        ax.scatter(v[:, 0], v[:, 1], v[:, 2], c="r", s=8)
        ax.set_title(f"p = {p}")
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=25, azim=35)
        lim = 1.05
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_zlim(-lim, lim)
        ax.set_axis_off()
    fig.suptitle("Fig. 2: one vertex set (red) smoothed by eq. 4")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "fig2_smoothing.png"), dpi=130)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    fig1(args.out)
    fig2(args.out)
    print(f"wrote {args.out}/fig1_support_functions.png and fig2_smoothing.png")


if __name__ == "__main__":
    main()

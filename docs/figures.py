"""The documentation's diagrams, drawn from the library's own computations.

    python docs/figures.py [OUT_DIR]

Writes ``frames.png`` (the frames a contact model composes: world, environment, the
holding frame and its sensor, the nominal grasp, the object under an offset ``xi``) and
``growth_distance.png`` (two bodies, the factor ``sigma`` by which they grow until they
touch, the contact point and the normal, as ``tg.growth_distance`` returns them). The
Sphinx build runs it (``docs/conf.py``) into ``docs/_figures``.
"""

from __future__ import annotations

import math
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

import torchgpe as tg  # noqa: E402
from torchgpe.geometry import quaternion_multiply  # noqa: E402

F64 = torch.float64


def _pose(x, z, angle):
    """(7,) pose at (x, 0, z), turned by ``angle`` about +y (the drawing's plane is x-z)."""
    q = tg.axis_angle_to_quaternion(torch.tensor([0.0, angle, 0.0], dtype=F64))
    return torch.cat((torch.tensor([x, 0.0, z], dtype=F64), q))


def outline(body, pose, scale=1.0, n=400):
    """(x, z) of the body's boundary in the plane y = 0 (the bodies are symmetric in y),
    grown by ``scale`` about its growth centre: support points over in-plane directions."""
    t = torch.linspace(0, 2 * math.pi, n, dtype=F64)
    dirs = torch.stack((t.cos(), torch.zeros_like(t), t.sin()), -1)
    s = body.support_point(dirs, pose.expand(n, 7))
    centre = tg.pose_apply(pose, body.center.to(F64))
    s = centre + scale * (s - centre)
    return s[:, 0].numpy(), s[:, 2].numpy()


def _triad(ax, pose, label, length=0.012, color="k", where=(0.003, 0.003)):
    """The x (red) and z (blue) axes of ``pose`` in the drawing's plane, and its name at
    ``where`` (an offset from the origin; a line leads to a name placed far off)."""
    R = tg.quaternion_to_matrix(pose[3:])
    o = pose[:3]
    for axis, c in ((0, "tab:red"), (2, "tab:blue")):
        d = R[:, axis] * length
        ax.annotate("", xy=(o[0] + d[0], o[2] + d[2]), xytext=(o[0], o[2]),
                    arrowprops=dict(arrowstyle="-|>", color=c, lw=1.6))
    ax.plot([o[0]], [o[2]], "o", color=color, ms=3)
    far = math.hypot(*where) > 0.02
    ax.annotate(label, xy=(o[0], o[2]), xytext=(o[0] + where[0], o[2] + where[1]),
                fontsize=8.5, color=color, va="center",
                arrowprops=dict(arrowstyle="-", color=color, lw=0.6) if far else None)


def frames_figure(path):
    """The quickstart's scene (a 2 x 2 x 8 cm peg above a floor), tilted, with an offset
    exaggerated so that it shows."""
    peg = tg.SupportGeometry.box([0.01, 0.01, 0.04], p=100.0)
    floor = tg.SupportGeometry.box([0.09, 0.01, 0.02], p=100.0)
    grasp = tg.PlanarGraspOffset(torch.tensor([0, 0, -0.06, 1, 0, 0, 0], dtype=F64))
    env_pose = _pose(0.0, -0.02, 0.0)
    holding = _pose(0.0, 0.135, 0.25)                       # the gripper's (settled) pose
    xi = torch.tensor([0.006, -0.008, math.radians(12.0)], dtype=F64)
    nominal = tg.pose_compose(holding, grasp(torch.zeros(3, dtype=F64)))
    obj = tg.pose_compose(holding, grasp(xi))

    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    ax.fill(*outline(floor, env_pose), color="0.85", zorder=0)
    ax.plot(*outline(peg, nominal), "--", color="0.45", lw=1.2)
    ax.fill(*outline(peg, obj), color="tab:orange", alpha=0.35, lw=0)
    ax.plot(*outline(peg, obj), color="tab:orange", lw=1.5)
    # a schematic gripper: palm and two fingers about the holding frame
    palm = tg.pose_apply(holding, torch.tensor([[-0.02, 0, 0.0], [0.02, 0, 0.0],
                                                 [0.02, 0, 0.012], [-0.02, 0, 0.012]],
                                                dtype=F64))
    ax.fill(palm[:, 0], palm[:, 2], color="0.55", zorder=1)
    _triad(ax, torch.tensor([-0.085, 0, 0.165, 1, 0, 0, 0], dtype=F64), "world",
           where=(0.003, -0.008))
    _triad(ax, env_pose, "environment_pose", where=(0.004, -0.012))
    _triad(ax, holding, "frame_poses[t]: the holding frame\n(the wrist sensor sits at\n"
           "its offset in it)", where=(0.03, 0.03))
    _triad(ax, nominal, "frame_poses[t] ∘ grasp(0):\nthe grasp's nominal pose", color="0.35",
           where=(-0.095, 0.035))
    _triad(ax, obj, "the object:\nframe_poses[t] ∘ grasp(xi)", color="tab:orange",
           where=(0.045, -0.025))
    ax.set_aspect("equal")
    ax.set_xlim(-0.1, 0.12)
    ax.set_ylim(-0.045, 0.19)
    ax.set_xticks([-0.1, -0.05, 0.0, 0.05, 0.1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title("Frames of a contact model (x-z plane; offset exaggerated)", fontsize=10)
    fig.text(0.01, 0.01, "xi = (dx, dz, theta) moves the object from the grasp's nominal pose"
             " in the holding frame; red: x axes, blue: z axes", fontsize=7.5)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def growth_distance_figure(path):
    """A box and a turned hexagonal prism, separated (``sigma > 1``): both grown by
    ``sigma`` about their centres, they touch at ``point`` with ``normal``."""
    box = tg.SupportGeometry.box([0.04, 0.02, 0.025], p=12.0)
    hexa = tg.SupportGeometry.prism(6, 0.035, 0.02, p=12.0)
    # the prism's axis along y (out of the drawing), turned in the x-z plane
    q = quaternion_multiply(
        tg.axis_angle_to_quaternion(torch.tensor([0.0, 0.5, 0.0], dtype=F64)),
        tg.axis_angle_to_quaternion(torch.tensor([math.pi / 2, 0.0, 0.0], dtype=F64)))
    pose_i = _pose(0.0, 0.0, 0.25)
    pose_j = torch.cat((torch.tensor([0.13, 0.0, 0.045], dtype=F64), q))
    res = tg.growth_distance(box, pose_i, hexa, pose_j)
    sigma = float(res.sigma)

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for body, pose, c, name in ((box, pose_i, "tab:blue", "body i"),
                                (hexa, pose_j, "tab:green", "body j")):
        ax.fill(*outline(body, pose), color=c, alpha=0.3, lw=0)
        ax.plot(*outline(body, pose), color=c, lw=1.5, label=name)
        ax.plot(*outline(body, pose, sigma), "--", color=c, lw=1.0)
        centre = tg.pose_apply(pose, body.center.to(F64))
        ax.plot([centre[0]], [centre[2]], "+", color=c, ms=9)
    point, normal = res.point, res.normal
    ax.plot([point[0]], [point[2]], "o", color="tab:red", ms=5, label="point")
    for w, name, dx, dz in ((res.witness_i, "witness_i", 0.0, -0.01),
                            (res.witness_j, "witness_j", 0.016, 0.006)):
        ax.plot([w[0]], [w[2]], "s", color="k", ms=3.5)
        ax.text(w[0] + dx, w[2] + dz, name, fontsize=8, ha="center")
    tip = (point[0] + 0.03 * normal[0], point[2] + 0.03 * normal[2])
    ax.annotate("", xy=tip, xytext=(point[0], point[2]),
                arrowprops=dict(arrowstyle="-|>", color="tab:red", lw=1.6))
    ax.text(point[0] - 0.004, point[2] + 0.012, "normal (i to j)", fontsize=8.5,
            color="tab:red", ha="center")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.legend(loc="lower left", fontsize=8, frameon=False)
    ax.set_title(f"Grown by sigma = {sigma:.3f} about their centres (+), the bodies "
                 "touch (dashed)", fontsize=9.5)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return res


def main(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    frames_figure(os.path.join(out, "frames.png"))
    growth_distance_figure(os.path.join(out, "growth_distance.png"))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__),
                                                            "_figures"))

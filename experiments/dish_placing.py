"""Dish placing (paper Sec. V-B) in MuJoCo: estimate the grasp from floor touches, then
stand the dish in a narrow rack slot.

For each dish (dinner plate, deep plate, saucer; ``torchgpe.datasets.dishes``) MuJoCo
simulates ``N`` random grasps (+-15 mm, +-10 deg in the gripper's closing plane) and four
guarded floor touches each. Two noise levels are added to the wrist readings: low (0.001
on every channel) and an ATI-class level (0.05 N, 0.005 N m). Four conditions place the
same grasps into the middle slot of a rack whose gap is the dish's depth plus 6 mm:

  nominal   the gripper pose for xi = 0 (no estimation)
  Ours      Gauss-Newton (10 starts, see NUM_STARTS) on the touches
  PF50      the particle filter, 50 particles
  true      the true offset: the upper bound, which checks the placement itself

Success is :func:`torchgpe.datasets.dishes.placement_success` 2 s after release.

    python experiments/dish_placing.py            # 30 grasps per dish, about 15 min
    python experiments/dish_placing.py --quick    # CI: 2 grasps per dish, ATI noise

Writes experiments/results/dish_placing.{csv,md,png}; the CSV columns are
dish,noise,method,success_rate,pos_err_mm,rot_err_deg,at_ms (errors are medians of the
grasp-offset error, at_ms the mean time of one estimate alone).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

import torchgpe as tg  # noqa: E402
from torchgpe.datasets import dishes  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _results import write_results  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results")
ATI = (0.05, 0.05, 0.05, 0.005, 0.005, 0.005)
NOISES = (("low", (1e-3,) * 6), ("ATI", ATI))
SLOT = 1
#: Gauss-Newton starts. The paper's 3 were for peg-in-hole's +-3 mm, +-3 deg; over this
#: wider prior 3 starts left 6-9 of 30 grasps in a wrong minimum (a turn of 7-9 deg that a
#: shift nearly cancels), 10 left 1 (measured on the deep plate and the saucer).
NUM_STARTS = 10


def estimators(spec):
    """Ours and PF50 on the nominal model. The residuals are not whitened by the noise
    covariance: with a 0.005 N m torque noise that would weigh the readings 4e4 times
    above the penalties of eq. 11 (k1, k2), and the estimates then penetrate the floor
    (measured: the median surface error grew from 3 to 10 mm on the plates)."""
    model = dishes.nominal_model(spec)
    prior, bounds = dishes.offset_prior()
    return model, {
        "Ours": tg.make_estimator(model, prior, "gauss-newton", bounds=bounds,
                                  num_starts=NUM_STARTS),
        "PF50": tg.make_estimator(model, prior, "particle-filter", bounds=bounds,
                                  num_particles=50),
    }


def surface_error(spec, xi, truth):
    """(N,) the largest displacement of a dish vertex between the dish held at ``xi`` and at
    ``truth`` (gripper frame): the error that matters for the placement, where a turn and a
    shift that nearly cancel on a round dish count as nearly nothing."""
    par = spec.parameterization()
    V = torch.as_tensor(np.asarray(spec.mesh.vertices))
    out = []
    for a, b in zip(par(xi), par(truth)):
        Ra, Rb = tg.quaternion_to_matrix(a[3:]), tg.quaternion_to_matrix(b[3:])
        out.append(((V @ Ra.T + a[:3]) - (V @ Rb.T + b[:3])).norm(dim=-1).max())
    return torch.stack(out)


def estimate_each(est, poses, gamma, seed):
    """Estimates one grasp at a time (the time of one estimate alone)."""
    out, times = [], []
    est(poses[:1], gamma[:1], generator=torch.Generator().manual_seed(seed))  # warm-up
    for i in range(poses.shape[0]):
        t0 = time.perf_counter()
        r = est(poses[i:i + 1], gamma[i:i + 1], generator=torch.Generator().manual_seed(seed + i))
        times.append(time.perf_counter() - t0)
        out.append(r.xi[0])
    return torch.stack(out), 1e3 * float(np.mean(times))


def run(num_grasps: int, noises, seed: int):
    torch.set_num_threads(1)
    rows, picture = [], {}
    specs = (dishes.dinner_plate(), dishes.deep_plate(), dishes.saucer())
    bar = tqdm(total=len(specs) * num_grasps * (2 + 2 * len(noises)), desc="placements",
               unit="placement")
    for spec in specs:
        rack = dishes.rack_for(spec)
        data = dishes.generate_grasps(spec, num_grasps, seed=seed, progress=True)
        truth = data.xi
        placed = {}

        def place(label, xi_used, key):
            outcomes = []
            for i in range(num_grasps):
                outcomes.append(dishes.simulate_placement(spec, rack, truth[i].numpy(),
                                                          xi_used[i].numpy(), slot=SLOT))
                bar.update(1)
            placed[key] = outcomes
            return outcomes

        for label, xi_used in (("nominal", torch.zeros_like(truth)), ("true", truth)):
            outcomes = place(label, xi_used, (label, None))
            pos = (xi_used[:, :2] - truth[:, :2]).norm(dim=-1) * 1e3
            rot = (xi_used[:, 2] - truth[:, 2]).abs() * 180 / math.pi
            surf = surface_error(spec, xi_used, truth) * 1e3
            for noise, _ in noises:
                rows.append(dict(dish=spec.name, noise=noise, method=label,
                                 success_rate=float(np.mean([o.success for o in outcomes])),
                                 pos_err_mm=float(pos.median()), rot_err_deg=float(rot.median()),
                                 at_ms=0.0, surface_err_mm=float(surf.median())))
        for noise, std in noises:
            gamma = data.noisy_gamma(torch.tensor(std), torch.Generator().manual_seed(seed + 17))
            model, ests = estimators(spec)
            for label, est in ests.items():
                xi, at_ms = estimate_each(est, data.gripper_poses, gamma, seed)
                outcomes = place(label, xi, (label, noise))
                pos = (xi[:, :2] - truth[:, :2]).norm(dim=-1) * 1e3
                rot = (xi[:, 2] - truth[:, 2]).abs() * 180 / math.pi
                surf = surface_error(spec, xi, truth) * 1e3
                rows.append(dict(dish=spec.name, noise=noise, method=label,
                                 success_rate=float(np.mean([o.success for o in outcomes])),
                                 pos_err_mm=float(pos.median()), rot_err_deg=float(rot.median()),
                                 at_ms=at_ms, surface_err_mm=float(surf.median())))
        picture[spec.name] = (spec, rack, placed, dishes.dish_geometry(spec))
    bar.close()
    order = {"nominal": 0, "Ours": 1, "PF50": 2, "true": 3}
    rows.sort(key=lambda r: (r["dish"], r["noise"], order[r["method"]]))
    return rows, picture


def table_markdown(rows, num_grasps: int) -> str:
    names = []
    for r in rows:
        if r["dish"] not in names:
            names.append(r["dish"])
    noises = []
    for r in rows:
        if r["noise"] not in noises:
            noises.append(r["noise"])
    by = {(r["dish"], r["noise"], r["method"]): r for r in rows}
    head = "| dish | noise | " + " | ".join(f"{m} success" for m in ("nominal", "Ours", "PF50", "true")) \
        + " | Ours pos / rot / surface err | PF50 pos / rot / surface err | Ours / PF50 ms |"
    lines = [head, "|" + "---|" * 9]
    for d in names:
        for n in noises:
            c = {m: by[d, n, m] for m in ("nominal", "Ours", "PF50", "true")}
            lines.append(
                f"| {d} | {n} | " + " | ".join(f"{c[m]['success_rate']:.0%}" for m in c) +
                f" | {c['Ours']['pos_err_mm']:.1f} mm / {c['Ours']['rot_err_deg']:.2f} deg / "
                f"{c['Ours']['surface_err_mm']:.1f} mm"
                f" | {c['PF50']['pos_err_mm']:.1f} mm / {c['PF50']['rot_err_deg']:.2f} deg / "
                f"{c['PF50']['surface_err_mm']:.1f} mm"
                f" | {c['Ours']['at_ms']:.1f} / {c['PF50']['at_ms']:.1f} |")
    return (f"Dish placing, {num_grasps} MuJoCo grasps per dish (+-15 mm, +-10 deg), 4 floor "
            "touches each; slot gap = dish depth + 6 mm. Success 2 s after release. Errors: "
            "medians of the grasp-offset error (pos, rot) and of the largest dish-vertex "
            "displacement (surface); times: one estimate alone, 1 thread.\n\n"
            + "\n".join(lines) + "\n")


def _silhouette(ax, vertices, faces, colour, label):
    """The dish's triangles projected on the y-z plane, filled: its silhouette."""
    from matplotlib.collections import PolyCollection

    tris = vertices[faces][:, :, 1:3] * 100
    ax.add_collection(PolyCollection(tris, facecolors=colour, edgecolors="none", alpha=0.5,
                                     label=label))


def figure(picture, path):
    """Top: each dish's section through its axis, with the smoothed model's outline.
    Bottom: the rack seen along its slots, with the final dish of a successful placement
    (Ours) and of a failed one (nominal), where there is one."""
    import trimesh

    names = list(picture)
    fig, axes = plt.subplots(2, len(names), figsize=(4.6 * len(names), 8.2),
                             gridspec_kw={"height_ratios": [1, 2.4]})
    axes = np.atleast_2d(axes).reshape(2, len(names))
    for col, name in enumerate(names):
        spec, rack, placed, geom = picture[name]
        ax = axes[0, col]
        inv = dishes._invert(spec.dish_frame)  # grasp frame -> dish frame
        R, t = dishes._rotation(inv[3:]), inv[:3]
        mesh = spec.mesh.copy()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        mesh.apply_transform(T)
        for a, b in trimesh.intersections.mesh_plane(mesh, [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]):
            ax.plot([a[0] * 100, b[0] * 100], [a[2] * 100, b[2] * 100], "-", color="0.25", lw=2)
        ang = np.linspace(0, 2 * np.pi, 600)
        d_dish = np.stack((np.cos(ang), np.zeros_like(ang), np.sin(ang)), -1)
        sup = geom.support_point(torch.as_tensor(d_dish @ R)).detach().numpy() @ R.T + t
        ax.plot(sup[:, 0] * 100, sup[:, 2] * 100, "-", color="tab:blue", lw=1.0)
        lo, hi = geom.support_bounds
        ax.set_title(f"{name}: section (black), model (blue)\n{geom.num_vertices} vertices, "
                     f"p = {float(geom.p):.0f}, support within [{lo:.3f}, {hi:.3f}]", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("r (cm)")
        ax.set_ylabel("z (cm)")
        ax = axes[1, col]
        for y in rack.tine_rows():
            ax.add_patch(plt.Rectangle(((y - rack.tine_size / 2) * 100, rack.base_top * 100),
                                       rack.tine_size * 100, rack.tine_height * 100,
                                       color="0.55"))
        half = (rack.slots + 1) * rack.pitch / 2 + 0.02
        ax.add_patch(plt.Rectangle((-half * 100, 0), 2 * half * 100, rack.base_top * 100,
                                   color="tan"))
        faces = np.asarray(spec.mesh.faces)
        for method, want, colour in (("Ours", True, "tab:green"), ("nominal", False, "tab:red")):
            outcomes = [o for k, v in placed.items() if k[0] == method for o in v]
            pick = next((o for o in outcomes if o.success == want), None)
            if pick is None:
                continue
            Rw = dishes._rotation(pick.dish_pose[3:])
            w = np.asarray(spec.mesh.vertices) @ Rw.T + pick.dish_pose[:3]
            _silhouette(ax, w, faces, colour,
                        f"{method}: {'success' if pick.success else pick.reason}")
        ax.set_aspect("equal")
        ax.set_xlim(-half * 100, half * 100)
        ax.set_ylim(-0.5, (rack.base_top + 2.1 * spec.radius) * 100)
        ax.set_xlabel("y (cm), across the slots")
        ax.set_ylabel("z (cm)")
        ax.set_title(f"the rack from the front, gap {rack.width * 1e3:.0f} mm", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 grasps per dish, ATI noise (CI)")
    ap.add_argument("--grasps", type=int, default=None, help="grasps per dish (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args(argv)
    n = args.grasps or (2 if args.quick else 30)
    noises = NOISES[1:] if args.quick else NOISES
    t0 = time.perf_counter()
    rows, picture = run(n, noises, args.seed)
    name = "dish_placing" + ("_quick" if args.quick else "")
    os.makedirs(args.out, exist_ok=True)
    csv_rows = [{k: r[k] for k in ("dish", "noise", "method", "success_rate", "pos_err_mm",
                                   "rot_err_deg", "at_ms")} for r in rows]
    write_results(args.out, name, csv_rows,
                  [("dish", "dish", "s"), ("noise", "noise", "s"), ("method", "method", "s"),
                   ("success rate", "success_rate", ".2f"), ("pos err mm", "pos_err_mm", ".2f"),
                   ("rot err deg", "rot_err_deg", ".2f"), ("AT ms", "at_ms", ".1f")])
    md = table_markdown(rows, n)
    with open(os.path.join(args.out, name + ".md"), "a") as fh:
        fh.write("\n" + md)
    figure(picture, os.path.join(args.out, name + ".png"))
    print(md)
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()

"""Peg-in-hole grasp-offset estimation, Table I of the paper, on MuJoCo data.

For each peg (rectangular, 8 vertices, hole of 4 pieces; hexagonal, 12 vertices, hole of 6
pieces) MuJoCo simulates 10 datasets of three guarded touches with the sharp geometry
(``torchgpe.datasets.peg_in_hole``). Gaussian noise of standard deviation 0.001 (low) and
0.1 (high) is added to the 18 readings. Ours (Gauss-Newton/LM, 3 starts), PF25 and PF50
estimate the grasp offset from the readings, the settled gripper poses and the nominal
geometry, all in this run on the same data.

Metrics per (peg, noise, method):
  at_ms          mean wall time of one estimate alone (1 thread)
  at_batched_ms  wall time of one call estimating all datasets at once, per dataset
  ape, are, ac   mean of -log(.) of position error (m), rotation error (rad), final cost
  pos_err_mm, rot_err_deg   medians
  coverage68, coverage95    fractions of the truths inside the estimate's 68% / 95%
                 chi-square ellipsoid (from the batched call): Ours' Laplace covariance
                 calibrated on a calibration split (30 datasets of seed 1, see
                 experiments/covariance_calibration.py), the PF's particle covariance

A second table repeats the comparison on 50 datasets per peg (seed 100, so that it is not
the luck of 10 draws): APE, ARE and the median errors of one batched call per method.
Ours' rows also say how many estimates kept each stage of its continuation (the model's
bodies, sharp cones, sharp bodies and cones).

    python experiments/peg_in_hole.py            # full: 10 datasets per peg, and 50
    python experiments/peg_in_hole.py --quick    # CI: 2 datasets per peg (no second table)

Writes experiments/results/peg_in_hole.{csv,md}, peg_in_hole_50.{csv,md} and
peg_in_hole.png.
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
from torchgpe.datasets import peg_in_hole as pih  # noqa: E402
from torchgpe.estimation import coverage  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _results import write_results  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from covariance_calibration import fit_calibrations  # noqa: E402

NOISES = (("low", 0.001), ("high", 0.1))
METHODS = (("Ours", "gauss-newton", {"num_starts": 3}),
           ("PF25", "particle-filter", {"num_particles": 25}),
           ("PF50", "particle-filter", {"num_particles": 50}))
# Table I of the paper: (shape, noise) -> method -> (AT ms, APE, ARE, AC)
PAPER = {
    ("rect", "low"): {"Ours": (9.22, 4.54, 3.72, 5.74), "PF25": (44.1, 1.91, 1.06, -0.912),
                      "PF50": (89.1, 2.08, 0.94, -0.66)},
    ("rect", "high"): {"Ours": (10.7, 3.34, 2.47, 2.03), "PF25": (43.7, 1.99, 0.83, -0.70),
                       "PF50": (89.3, 2.22, 1.16, -0.19)},
    ("hex", "low"): {"Ours": (18.6, 3.71, 2.58, 3.28), "PF25": (100, 2.21, 0.87, -0.59),
                     "PF50": (197, 2.37, 1.10, 0.36)},
    ("hex", "high"): {"Ours": (16.6, 3.87, 2.50, 1.66), "PF25": (99.4, 2.47, 1.06, 0.46),
                      "PF50": (192, 2.34, 1.07, 0.19)},
}
OUT = os.path.join(os.path.dirname(__file__), "results")


def errors(xi, truth):
    pos = (xi[..., :2] - truth[..., :2]).norm(dim=-1)
    rot = (xi[..., 2] - truth[..., 2]).abs()
    return pos, rot


def run(num_datasets: int, seed: int, cal_datasets: int = 30, cal_copies: int = 5):
    torch.set_num_threads(1)
    rows, figure_data = [], {}
    specs = (pih.rect_peg(), pih.hex_peg())
    prior, bounds = pih.offset_prior()
    total = len(specs) * len(NOISES) * len(METHODS)
    bar = tqdm(total=total, desc="peg-in-hole", unit="row")
    for spec in specs:
        data = pih.generate_datasets(spec, num_datasets, seed=seed, progress=True)
        model = pih.nominal_model(spec)
        cals = fit_calibrations(spec, {"Ours": tg.make_estimator(
            model, prior, "gauss-newton", bounds=bounds, covariance=True)}, cal_datasets,
            cal_copies)
        for noise_name, std in NOISES:
            gamma = data.noisy_gamma(std, torch.Generator().manual_seed(seed + 17))
            for label, method, kwargs in METHODS:
                est = tg.make_estimator(model, prior, method, bounds=bounds, **kwargs)
                est(data.gripper_poses[0], gamma[0],  # warm-up, not timed
                    generator=torch.Generator().manual_seed(999))
                # one batched call over all datasets (the amortized time)
                t0 = time.perf_counter()
                est(data.gripper_poses, gamma, generator=torch.Generator().manual_seed(1000 + seed))
                at_batched = (time.perf_counter() - t0) / num_datasets
                # the covariance's coverage, from one more batched call (untimed)
                cov_est = est if label != "Ours" else tg.make_estimator(
                    model, prior, method, bounds=bounds, covariance=cals[noise_name, "Ours"],
                    **kwargs)
                rc = cov_est(data.gripper_poses, gamma,
                             generator=torch.Generator().manual_seed(1000 + seed))
                e = rc.xi.detach() - data.xi
                # each dataset alone: the metrics and the per-estimate time
                xi, cost, times = [], [], []
                singles = range(num_datasets)
                for i in singles:
                    t0 = time.perf_counter()
                    r = est(data.gripper_poses[i], gamma[i],
                            generator=torch.Generator().manual_seed(2000 + seed + i))
                    times.append(time.perf_counter() - t0)
                    xi.append(r.xi)
                    cost.append(r.cost)
                xi, cost = torch.stack(xi), torch.stack(cost)
                pos, rot = errors(xi, data.xi)
                stages = "" if rc.stage is None else "/".join(
                    str(int((rc.stage == k).sum())) for k in range(len(rc.schedule)))
                rows.append(dict(
                    shape=spec.name, noise=noise_name, method=label,
                    at_ms=1e3 * float(np.mean(times)), at_batched_ms=1e3 * at_batched,
                    ape=float((-pos.log()).mean()), are=float((-rot.log()).mean()),
                    ac=float((-cost.log()).mean()),
                    pos_err_mm=1e3 * float(pos.median()),
                    rot_err_deg=math.degrees(float(rot.median())),
                    coverage68=coverage(e, rc.covariance, 0.68),
                    coverage95=coverage(e, rc.covariance, 0.95), stages=stages))
                if noise_name == "low" and label == "Ours":
                    figure_data[spec.name] = (spec, data, xi)
                bar.update(1)
    bar.close()
    return rows, figure_data


def run_wide(num_datasets: int, seed: int):
    """APE/ARE and median errors on ``num_datasets`` per peg, one batched call per method."""
    torch.set_num_threads(1)
    rows = []
    prior, bounds = pih.offset_prior()
    specs = (pih.rect_peg(), pih.hex_peg())
    bar = tqdm(total=len(specs) * len(NOISES) * len(METHODS), desc="peg-in-hole, 50", unit="row")
    for spec in specs:
        data = pih.generate_datasets(spec, num_datasets, seed=seed, progress=True)
        model = pih.nominal_model(spec)
        for noise_name, std in NOISES:
            gamma = data.noisy_gamma(std, torch.Generator().manual_seed(seed + 17))
            for label, method, kwargs in METHODS:
                est = tg.make_estimator(model, prior, method, bounds=bounds, **kwargs)
                r = est(data.gripper_poses, gamma,
                        generator=torch.Generator().manual_seed(3000 + seed))
                pos, rot = errors(r.xi.detach(), data.xi)
                stages = "" if r.stage is None else "/".join(
                    str(int((r.stage == k).sum())) for k in range(len(r.schedule)))
                rows.append(dict(shape=spec.name, noise=noise_name, method=label,
                                 ape=float((-pos.log()).mean()),
                                 are=float((-rot.log()).mean()),
                                 pos_err_mm=1e3 * float(pos.median()),
                                 rot_err_deg=math.degrees(float(rot.median())),
                                 converged=float(r.converged.double().mean()), stages=stages))
                bar.update(1)
    bar.close()
    return rows


def table_markdown(rows, num_datasets: int, quick: bool) -> str:
    by = {(r["shape"], r["noise"], r["method"]): r for r in rows}
    names = [m for m, _, _ in METHODS]
    head = ("| | | " + " | ".join(f"{n} ({lvl})" for lvl, _ in NOISES for n in names) + " |\n"
            + "|---|---|" + "---|" * (len(names) * len(NOISES)) + "\n")
    lines = []
    for shape, title in (("rect", "Rect"), ("hex", "Hexa")):
        for key, label, fmt in (("at_ms", "AT (ms)", ".1f"), ("at_batched_ms", "AT batched (ms)",
                                                               ".1f"),
                                ("ape", "APE", ".2f"), ("are", "ARE", ".2f"), ("ac", "AC", ".2f"),
                                ("pos_err_mm", "median pos err (mm)", ".2f"),
                                ("rot_err_deg", "median rot err (deg)", ".2f"),
                                ("coverage95", "inside 95% ellipsoid", ".2f")):
            cells = [format(by[(shape, lvl, n)][key], fmt) for lvl, _ in NOISES for n in names]
            lines.append(f"| {title} | {label} | " + " | ".join(cells) + " |")
    paper = []
    for shape, title in (("rect", "Rect"), ("hex", "Hexa")):
        for j, label in enumerate(("AT (ms)", "APE", "ARE", "AC")):
            cells = [format(PAPER[(shape, lvl)][n][j], "g") for lvl, _ in NOISES for n in names]
            paper.append(f"| {title} | {label} | " + " | ".join(cells) + " |")
    mode = "quick (CI) mode" if quick else "full mode"
    return (f"Peg-in-hole, {num_datasets} MuJoCo datasets per peg, {mode}; noise std: low "
            "0.001, high 0.1. 1 thread. APE/ARE/AC = mean of -log(error in m / rad / cost), "
            "bigger is better.\n\n**This run**\n\n" + head + "\n".join(lines)
            + "\n\n**Paper, Table I**\n\n" + head + "\n".join(paper) + "\n")


def outline(points_xz):
    from scipy.spatial import ConvexHull
    h = ConvexHull(points_xz)
    v = points_xz[h.vertices]
    return np.vstack((v, v[:1]))


def section_y0(vertices):
    """(k, 2) x-z points spanning a convex polytope's section by the plane y = 0, or None.

    The section is the hull of where the segments between vertex pairs meet the plane.
    """
    pts = []
    for a in range(len(vertices)):
        for b in range(a, len(vertices)):
            ya, yb = vertices[a, 1], vertices[b, 1]
            if abs(ya) < 1e-12:
                pts.append(vertices[a, [0, 2]])
            elif ya * yb < 0:
                s = ya / (ya - yb)
                pts.append((vertices[a] + s * (vertices[b] - vertices[a]))[[0, 2]])
    if len(pts) < 3:
        return None
    pts = np.asarray(pts)
    if np.linalg.matrix_rank(pts - pts.mean(0), tol=1e-9) < 2:
        return None
    return pts


def figure(figure_data, path):
    """Touch 1 of the first dataset in the x-z plane (the hole cut at y = 0), and a zoom on
    the contact, with the true and estimated peg poses."""
    fig, axes = plt.subplots(2, len(figure_data), figsize=(5 * len(figure_data), 8.4),
                             squeeze=False)
    for col, (name, (spec, data, xi_est)) in enumerate(figure_data.items()):
        i, t = 0, 0
        grip = data.gripper_poses[i, t]
        outlines = []
        for xi in (data.xi[i], xi_est[i]):
            pose = pih.peg_world_pose(spec, xi, grip)
            pts = tg.geometry.pose_apply(pose, torch.as_tensor(spec.peg_vertices)).numpy()
            outlines.append(1e3 * outline(pts[:, [0, 2]]))
        low = outlines[0][np.argmin(outlines[0][:, 1])]
        for row, (ax, half) in enumerate(((axes[0, col], None), (axes[1, col], 4.0))):
            for piece in spec.hole_pieces:
                sec = section_y0(piece)
                if sec is not None:
                    o = 1e3 * outline(sec)
                    ax.fill(o[:, 0], o[:, 1], color="0.85", ec="0.5", lw=0.8)
            ax.plot(*outlines[0].T, color="k", lw=1.6, label="true")
            ax.plot(*outlines[1].T, color="tab:red", lw=1.2, ls="--", label="estimate")
            ax.set_aspect("equal")
            if half is None:
                ax.set_xlim(-50, 80)
                ax.set_ylim(-45, 110)
                err = errors(xi_est[i], data.xi[i])
                ax.set_title(f"{name} peg, touch 1, section y = 0: error {1e3 * float(err[0]):.2f}"
                             f" mm, {math.degrees(float(err[1])):.2f} deg", fontsize=9)
            else:
                ax.set_xlim(low[0] - half, low[0] + half)
                ax.set_ylim(low[1] - half, low[1] + half)
                ax.set_title("zoom on the contact (+-4 mm)", fontsize=9)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("z (mm)")
            ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 datasets per peg (CI)")
    ap.add_argument("--datasets", type=int, default=None, help="datasets per peg (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--wide", type=int, default=50,
                    help="datasets per peg of the second table (0: none)")
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args(argv)
    n = args.datasets or (2 if args.quick else 10)
    rows, figure_data = run(n, args.seed, *((12, 2) if args.quick else (30, 5)))
    name = "peg_in_hole_quick" if args.quick else "peg_in_hole"
    columns = [("shape", "shape", "s"), ("noise", "noise", "s"), ("method", "method", "s"),
               ("at_ms", "at_ms", ".1f"), ("at_batched_ms", "at_batched_ms", ".1f"),
               ("ape", "ape", ".2f"), ("are", "are", ".2f"), ("ac", "ac", ".2f"),
               ("pos_err_mm", "pos_err_mm", ".2f"), ("rot_err_deg", "rot_err_deg", ".2f"),
               ("coverage68", "coverage68", ".2f"), ("coverage95", "coverage95", ".2f"),
               ("stages kept (base/cones/bodies)", "stages", "s")]
    write_results(args.out, name, rows, columns)
    with open(os.path.join(args.out, name + ".md"), "a") as fh:
        fh.write("\n" + table_markdown(rows, n, args.quick))
    figure(figure_data, os.path.join(args.out, name + ".png"))
    print(table_markdown(rows, n, args.quick))
    if not args.quick and args.wide:
        wide = run_wide(args.wide, args.seed + 100)
        write_results(args.out, "peg_in_hole_50", wide, [
            ("shape", "shape", "s"), ("noise", "noise", "s"), ("method", "method", "s"),
            ("ape", "ape", ".2f"), ("are", "are", ".2f"), ("pos_err_mm", "pos_err_mm", ".3f"),
            ("rot_err_deg", "rot_err_deg", ".3f"), ("converged", "converged", ".2f"),
            ("stages kept (base/cones/bodies)", "stages", "s")])
        with open(os.path.join(args.out, "peg_in_hole_50.md"), "a") as fh:
            fh.write(f"\nPeg-in-hole, {args.wide} MuJoCo datasets per peg (seed "
                     f"{args.seed + 100}), one batched call per method; noise std: low 0.001, "
                     "high 0.1. APE/ARE = mean of -log(error in m / rad), bigger is better.\n")
    return rows


if __name__ == "__main__":
    main()

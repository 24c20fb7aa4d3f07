"""A 6-DoF grasp offset from four touches, on MuJoCo data: Ours (PoseOffset.full) vs PF50.

The peg (rectangular or hexagonal, as in Table I) is held in MuJoCo at a grasp offset
uniform in +-3 mm and +-3 deg about every axis (``PoseOffset.full``: translation and
rotation vector in the nominal's frame). Four guarded touches are made: Table I's three
and a fourth onto the -y wall, tilted the other way. Gaussian noise of 0.001 (low) and 0.1
(high, Table I's) is added to the readings. Ours (Gauss-Newton/LM, 5 starts) and PF50
estimate all six dimensions from the readings, the settled gripper poses and the nominal
geometry, on the same data in the same run. The model's bodies are fitted at ``p = 400``
(``--p``; Table I's 150 rounds the peg's corners by enough to bias the yaw about its long
axis, which these touches see only through the corners: measured on the hex peg at low
noise, 0.71 deg median at p = 150, 0.35 deg at 400).

Metrics per (shape, noise, method): pos_err_mm and rot_err_deg, the medians of the offset's
position error (mm) and rotation angle error (deg), and at_ms, the mean wall time of one
estimate (1 thread).

    python experiments/grasp_offset_6dof.py           # 10 datasets per peg
    python experiments/grasp_offset_6dof.py --quick   # CI: 2 datasets, rect only

Writes experiments/results/grasp_offset_6dof.{csv,md}.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np
import torch
from tqdm import tqdm

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _results import write_results  # noqa: E402

NOISES = (("low", 0.001), ("high", 0.1))
LIMIT = torch.tensor([3e-3] * 3 + [math.radians(3.0)] * 3, dtype=torch.float64)


def four_touches(spec):
    """Table I's three touches and a fourth, the third mirrored onto the -y wall."""
    third = spec.touches[2]
    tilt = tuple(-t for t in third.tilt[:2]) + (0.0,)
    tip = (third.tip[0], -third.tip[1], third.tip[2])
    return list(spec.touches) + [pih.Touch(tilt=tilt, tip=tip)]


def datasets(spec, n: int, seed: int):
    """``n`` 6-DoF truths (their own stream) and MuJoCo's readings and gripper poses."""
    gen = torch.Generator().manual_seed(6007 + seed)
    xi = (2 * torch.rand(n, 6, generator=gen, dtype=torch.float64) - 1) * LIMIT
    param = tg.PoseOffset.full(torch.as_tensor(spec.nominal, dtype=torch.float64))
    touches = four_touches(spec)
    gammas, poses = [], []
    for i in tqdm(range(n), desc=f"MuJoCo {spec.name} 6-DoF touches", leave=False):
        gamma, pose, _, _ = pih.simulate_touches(spec, xi[i].numpy(), parameterization=param,
                                                 touches=touches)
        gammas.append(gamma)
        poses.append(pose)
    return xi, torch.as_tensor(np.stack(gammas)), torch.as_tensor(np.stack(poses))


def errors(param, xi_est, xi_true):
    """(position error mm, rotation error deg) of the offsets, per problem."""
    a, b = param(xi_est), param(xi_true)
    pos = 1e3 * (a[..., :3] - b[..., :3]).norm(dim=-1)
    dot = (a[..., 3:] * b[..., 3:]).sum(-1).abs().clamp(max=1.0)
    return pos, torch.rad2deg(2 * torch.acos(dot))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", type=int, default=10)
    ap.add_argument("--pegs", nargs="+", default=["rect", "hexa"])
    ap.add_argument("--p", type=float, default=400.0, help="the bodies' exponent")
    ap.add_argument("--quick", action="store_true", help="2 datasets, rect only")
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    if args.quick:
        args.datasets, args.pegs = 2, ["rect"]
    torch.set_num_threads(1)
    rows = []
    for peg in args.pegs:
        spec = pih.rect_peg() if peg == "rect" else pih.hex_peg()
        planar = pih.nominal_model(spec, p=args.p)
        model = tg.ContactModel(planar.object_geometry, planar.environment_geometry,
                                tg.PoseOffset.full(planar.parameterization.nominal),
                                planar.sensor, k1=planar.k1, k2=planar.k2,
                                environment_pose=planar.environment_pose,
                                horizon=planar.horizon)
        xi, gamma0, poses = datasets(spec, args.datasets, seed=0)
        prior, bounds = tg.offset_prior(LIMIT)
        methods = (("Ours", tg.make_estimator(model, prior, bounds=bounds, num_starts=5)),
                   ("PF50", tg.make_estimator(model, prior, "particle-filter", bounds=bounds,
                                              num_particles=50)))
        for noise, std in NOISES:
            gen = torch.Generator().manual_seed(11)
            gamma = gamma0 + std * torch.randn(gamma0.shape, generator=gen, dtype=gamma0.dtype)
            for name, est in methods:
                est(poses[:1], gamma[:1], generator=torch.Generator().manual_seed(0))  # warm-up
                estimates, times = [], []
                for i in range(args.datasets):
                    t0 = time.perf_counter()
                    r = est(poses[i], gamma[i], generator=torch.Generator().manual_seed(i))
                    times.append(time.perf_counter() - t0)
                    estimates.append(r.xi.detach())
                pos, rot = errors(model.parameterization, torch.stack(estimates), xi)
                row = dict(shape=peg, noise=noise, method=name,
                           pos_err_mm=float(pos.median()), rot_err_deg=float(rot.median()),
                           at_ms=1e3 * sum(times) / len(times))
                rows.append(row)
                print(f"{peg:5s} {noise:4s} {name:4s}: {row['pos_err_mm']:.3f} mm, "
                      f"{row['rot_err_deg']:.3f} deg, {row['at_ms']:.1f} ms ({r.backend})",
                      flush=True)
    name = "grasp_offset_6dof" + ("_quick" if args.quick else "")
    write_results(
        args.out, name, rows,
        [("shape", "shape", "s"), ("noise", "noise", "s"), ("method", "method", "s"),
         ("median pos. err. (mm)", "pos_err_mm", ".3f"),
         ("median rot. err. (deg)", "rot_err_deg", ".3f"), ("AT (ms)", "at_ms", ".1f")],
        preamble=f"6-DoF grasp offset (+-3 mm, +-3 deg), four MuJoCo touches, "
                 f"{args.datasets} datasets per peg, 1 thread, bodies at p = {args.p:g}; "
                 "Ours: PoseOffset.full, 5 starts.")


if __name__ == "__main__":
    main()

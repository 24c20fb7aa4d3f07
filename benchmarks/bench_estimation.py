"""Benchmark: batched CPU estimation throughput, Gauss-Newton (Ours) against PF50.

Estimates per second against the number of problems per call (1 to 256 by default), on the
peg-in-hole data (MuJoCo, 10 datasets per peg, their readings re-noised with independent
seeds to make up larger batches), one thread, both estimators on the same fast paths in
the same run. The ratio PF50 time / Ours time is printed per batch.

    python benchmarks/bench_estimation.py            # rect and hexa, batches 1..256
    python benchmarks/bench_estimation.py --quick    # a few seconds
    python benchmarks/bench_estimation.py --models   # one estimate per sensor and offset

Writes ``experiments/results/bench_estimation.{csv,md,png}``. ``--models`` instead times one
estimate (one problem per call, the median over the problems) for each sensor on the same
touches: the gripper's F/T sensor and the arm's joint torques (MuJoCo Panda data), link-
contact localisation (the arm's torques, MuJoCo), and the 6-DoF ``PoseOffset.full``
against the planar offset on readings the model makes at the truth (noise-free, so that
their errors are the solver's, with exact cones); ``experiments/results/bench_models.{csv,md}``.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import torch

import torchgpe as tg
from torchgpe.datasets import localisation as loc
from torchgpe.datasets import panda
from torchgpe.datasets import peg_in_hole as pih
from _results import write_results


def problems(spec, n: int, std: float):
    """``n`` problems: the 10 datasets' gripper poses and readings, re-noised per copy."""
    data = pih.generate_datasets(spec, 10, seed=0)
    copies = math.ceil(n / 10)
    gamma = torch.cat([data.noisy_gamma(std, torch.Generator().manual_seed(100 + k))
                       for k in range(copies)])[:n]
    poses = data.gripper_poses.repeat(copies, 1, 1)[:n]
    return poses, gamma


def time_call(est, poses, gamma, repeats: int) -> float:
    est(poses[:1], gamma[:1], generator=torch.Generator().manual_seed(0))  # warm-up
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        est(poses, gamma, generator=torch.Generator().manual_seed(k + 1))
        times.append(time.perf_counter() - t0)
    return min(times)


def median_time(est, frames, gamma, repeats: int = 3) -> float:
    """The median over problems of one estimate's best time (s), one problem per call."""
    est(frames[:1], gamma[:1], generator=torch.Generator().manual_seed(0))  # warm-up
    per = []
    for i in range(frames.shape[0]):
        best = float("inf")
        for k in range(repeats):
            t0 = time.perf_counter()
            est(frames[i], gamma[i], generator=torch.Generator().manual_seed(k))
            best = min(best, time.perf_counter() - t0)
        per.append(best)
    return sorted(per)[len(per) // 2]


def offset_errors(model, xi_est, xi_true):
    """Position (mm) and rotation (deg) errors of the estimated offsets, per problem."""
    a, b = model.parameterization(xi_est), model.parameterization(xi_true)
    pos = 1e3 * (a[..., :3] - b[..., :3]).norm(dim=-1)
    dot = (a[..., 3:] * b[..., 3:]).sum(-1).abs().clamp(max=1.0)
    return pos, torch.rad2deg(2 * torch.acos(dot))


def model_rows(pegs, n: int):
    """One estimate per sensor and offset, same touches: see the module's docstring."""
    rows = []
    for peg in pegs:
        spec = pih.rect_peg() if peg == "rect" else pih.hex_peg()
        prior, bounds = pih.offset_prior()
        data = panda.generate_panda_datasets(spec, n, seed=0, progress=True)
        joint, wrist = panda.panda_models(spec, reading_scale=0.5)
        t_ft = median_time(tg.make_estimator(wrist, prior, bounds=bounds), data.gripper_poses,
                           data.wrench)
        t_jt = median_time(tg.make_estimator(joint, prior, bounds=bounds), data.q, data.gamma)
        rows.append(dict(peg=peg, case="F/T (gripper)", backend=wrist.path()[0],
                         ms=1e3 * t_ft, ratio=1.0, pos_err_mm=float("nan"),
                         rot_err_deg=float("nan")))
        rows.append(dict(peg=peg, case="joint torques (arm)", backend=joint.path()[0],
                         ms=1e3 * t_jt, ratio=t_jt / t_ft, pos_err_mm=float("nan"),
                         rot_err_deg=float("nan")))
        # the same F/T estimate with the LM loop in PyTorch over the compiled model (one
        # compiled linearize per iteration), against the LM in C
        t_loop = median_time(tg.make_estimator(wrist, prior, bounds=bounds, backend="torch"),
                             data.gripper_poses, data.wrench)
        rows.append(dict(peg=peg, case="F/T, LM loop in PyTorch", backend="torch LM",
                         ms=1e3 * t_loop, ratio=t_loop / t_ft, pos_err_mm=float("nan"),
                         rot_err_deg=float("nan")))
        # the 6-DoF offset against the planar one, on readings the model makes at the truth
        # (a guarded move down onto each touch, forces inside the cones): timed on the
        # default model, the errors with exact cones (smoothing 0: the model then explains
        # its readings exactly, so that the errors are the solver's)
        table = pih.generate_datasets(spec, n, seed=0)
        lifted = table.gripper_poses.clone()
        lifted[..., 2] += 2e-3
        lim = torch.tensor([3e-3] * 3 + [math.radians(3)] * 3, dtype=torch.float64)
        for smoothing in (None, 0.0):
            kw = {} if smoothing is None else {"smoothing": smoothing}
            planar = pih.nominal_model(spec, **kw)
            full = tg.ContactModel(planar.object_geometry, planar.environment_geometry,
                                   tg.PoseOffset.full(planar.parameterization.nominal),
                                   planar.sensor, k1=planar.k1, k2=planar.k2,
                                   environment_pose=planar.environment_pose,
                                   horizon=planar.horizon, **kw)
            sim = tg.simulate_readings(planar, table.xi, lifted,
                                       generator=torch.Generator().manual_seed(0),
                                       approach=torch.tensor([0, 0, -1.0], dtype=torch.float64),
                                       travel=0.01)
            fp, gamma = sim.frame_poses, sim.gamma
            est_p = tg.make_estimator(planar, prior, bounds=bounds)
            est_f = tg.make_estimator(full, tg.uniform_prior(-lim, lim),
                                      bounds=(-3 * lim, 3 * lim))
            twist = table.xi @ planar.parameterization.basis.T  # the truth in 6 DoF
            if smoothing is None:
                t_p, t_f = median_time(est_p, fp, gamma), median_time(est_f, fp, gamma)
            for case, model, est, truth in (("planar offset", planar, est_p, table.xi),
                                            ("PoseOffset.full", full, est_f, twist)):
                r = est(fp, gamma, generator=torch.Generator().manual_seed(0))
                if smoothing is None:
                    t = t_p if case == "planar offset" else t_f
                    rows.append(dict(peg=peg, case=case, backend=r.backend, ms=1e3 * t,
                                     ratio=t / t_p, pos_err_mm=float("nan"),
                                     rot_err_deg=float("nan")))
                else:
                    pos, rot = offset_errors(model, r.xi.detach(), truth)
                    rows[-2 if case == "planar offset" else -1].update(
                        pos_err_mm=float(pos.median()), rot_err_deg=float(rot.median()))
    spec = loc.PostSpec()
    data = loc.generate_localisation_datasets(spec, n, seed=0, progress=True)
    model = loc.localisation_model(spec)
    prior, bounds = loc.post_prior()
    t = median_time(tg.make_estimator(model, prior, bounds=bounds), data.q, data.gamma)
    ft = [r["ms"] for r in rows if r["case"] == "F/T (gripper)"]
    rows.append(dict(peg="post", case="link-contact localisation", backend=model.path()[0],
                     ms=1e3 * t, ratio=1e3 * t / (sum(ft) / len(ft)), pos_err_mm=float("nan"),
                     rot_err_deg=float("nan")))
    for r in rows:
        print(f"{r['peg']:5s} {r['case']:26s} {r['backend']:9s} {r['ms']:8.2f} ms  "
              f"x{r['ratio']:.2f}  err {r['pos_err_mm']:.4f} mm {r['rot_err_deg']:.4f} deg",
              flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4, 16, 64, 256])
    ap.add_argument("--pegs", nargs="+", default=["rect", "hexa"])
    ap.add_argument("--std", type=float, default=1e-3, help="reading noise (low: 1e-3)")
    ap.add_argument("--quick", action="store_true", help="small sweep for CI")
    ap.add_argument("--models", action="store_true",
                    help="one estimate per sensor and offset (see the docstring)")
    ap.add_argument("--problems", type=int, default=10, help="problems per case (--models)")
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    if args.quick:
        args.batch_sizes, args.pegs = [1, 4], ["rect"]
    torch.set_num_threads(1)
    if args.models:
        rows = model_rows(args.pegs, args.problems)
        write_results(
            args.out, "bench_models", rows,
            [("peg", "peg", "s"), ("case", "case", "s"), ("path", "backend", "s"),
             ("ms/estimate", "ms", ".2f"), ("ratio", "ratio", ".2f"),
             ("median pos. err. (mm)", "pos_err_mm", ".4f"),
             ("median rot. err. (deg)", "rot_err_deg", ".4f")],
            preamble="One estimate per call, 1 thread, the median over the problems. Ratio: "
                     "joint torques, and the LM loop in PyTorch over the compiled model, "
                     "against F/T (the LM in C) on the same touches; PoseOffset.full "
                     "against the planar offset on the same readings (made by the model at "
                     "the truth, noise-free; errors with exact cones); localisation against "
                     "the pegs' mean F/T time.")
        return
    rows = []
    for peg in args.pegs:
        spec = pih.rect_peg() if peg == "rect" else pih.hex_peg()
        model = pih.nominal_model(spec)
        prior, bounds = pih.offset_prior()
        ours = tg.make_estimator(model, prior, "gauss-newton", bounds=bounds)
        pf50 = tg.make_estimator(model, prior, "particle-filter", bounds=bounds,
                                 num_particles=50)
        for batch in args.batch_sizes:
            poses, gamma = problems(spec, batch, args.std)
            repeats = 3 if batch <= 64 else 1
            t_ours = time_call(ours, poses, gamma, repeats)
            t_pf = time_call(pf50, poses, gamma, repeats)
            row = dict(peg=peg, batch=batch, ours_ms_per_estimate=1e3 * t_ours / batch,
                       pf50_ms_per_estimate=1e3 * t_pf / batch,
                       ours_estimates_per_s=batch / t_ours, pf50_estimates_per_s=batch / t_pf,
                       pf50_over_ours=t_pf / t_ours)
            rows.append(row)
            print(f"{peg} batch {batch:5d}: Ours {row['ours_ms_per_estimate']:8.2f} ms/estimate "
                  f"({row['ours_estimates_per_s']:7.1f}/s)  PF50 "
                  f"{row['pf50_ms_per_estimate']:8.2f} ms/estimate "
                  f"({row['pf50_estimates_per_s']:7.1f}/s)  PF50/Ours {row['pf50_over_ours']:.2f}",
                  flush=True)
    name = "bench_estimation" + ("_quick" if args.quick else "")
    write_results(
        args.out, name, rows,
        [("peg", "peg", "s"), ("batch", "batch", "d"),
         ("Ours ms/estimate", "ours_ms_per_estimate", ".2f"),
         ("PF50 ms/estimate", "pf50_ms_per_estimate", ".2f"),
         ("Ours estimates/s", "ours_estimates_per_s", ".1f"),
         ("PF50 estimates/s", "pf50_estimates_per_s", ".1f"),
         ("PF50 / Ours", "pf50_over_ours", ".2f")],
        preamble=f"Peg-in-hole estimation throughput, 1 thread, reading noise {args.std:g}; "
                 "one call estimates the whole batch (Ours: 3 starts).")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for peg in args.pegs:
        rs = [r for r in rows if r["peg"] == peg]
        b = [r["batch"] for r in rs]
        ax.loglog(b, [r["ours_estimates_per_s"] for r in rs], "o-", label=f"Ours ({peg})")
        ax.loglog(b, [r["pf50_estimates_per_s"] for r in rs], "s--", label=f"PF50 ({peg})")
    ax.set_xlabel("problems per call")
    ax.set_ylabel("estimates per second (1 thread)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, name + ".png"), dpi=120)


if __name__ == "__main__":
    main()

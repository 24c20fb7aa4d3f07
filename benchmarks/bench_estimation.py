"""Benchmark: batched CPU estimation throughput, Gauss-Newton (Ours) against PF50.

Estimates per second against the number of problems per call (1 to 256 by default), on the
peg-in-hole data (MuJoCo, 10 datasets per peg, their readings re-noised with independent
seeds to make up larger batches), one thread, both estimators on the same fast paths in
the same run. The ratio PF50 time / Ours time is printed per batch.

    python benchmarks/bench_estimation.py            # rect and hexa, batches 1..256
    python benchmarks/bench_estimation.py --quick    # a few seconds

Writes ``experiments/results/bench_estimation.{csv,md,png}``.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import torch

import torchgpe as tg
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


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4, 16, 64, 256])
    ap.add_argument("--pegs", nargs="+", default=["rect", "hexa"])
    ap.add_argument("--std", type=float, default=1e-3, help="reading noise (low: 1e-3)")
    ap.add_argument("--quick", action="store_true", help="small sweep for CI")
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    if args.quick:
        args.batch_sizes, args.pegs = [1, 4], ["rect"]
    torch.set_num_threads(1)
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

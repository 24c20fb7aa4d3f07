"""Benchmark: ContactForceLayer backends, forward+backward, native vs MOREAU vs DIFFCP.

Batch sizes 1, 9, 100, 300 and m = 4, 6 contacts (n = 6 force/torque rows per contact
step, 3 steps: n = 18), all backends in the same run on the same data; prints the ratio of
each backend's time to MOREAU's and the largest force difference to the native solution.
"native" is the default native backend (its compiled C kernel on CPU); "native-pytorch" is
the same backend on its pure-PyTorch path (what runs on other devices, or without a C
compiler). The kernel is built before timing starts.

    python benchmarks/bench_force_layer.py            # full
    python benchmarks/bench_force_layer.py --quick    # seconds

Writes experiments/results/bench_force_layer.{csv,md}.
"""

from __future__ import annotations

import argparse
import os
import time

import contextlib
from unittest import mock

import numpy as np
import torch

from _results import write_results
from torchgpe import _kernels
from torchgpe.forces import ContactForceLayer
from torchgpe.forces import _native as _ckernel


def problem(batch, m, n, seed=0):
    gen = torch.Generator().manual_seed(seed)
    P = torch.randn(batch, n, 3 * m, generator=gen, dtype=torch.float64)
    f = torch.zeros(batch, m, 3, dtype=torch.float64)
    f[..., 0] = 1 + 4 * torch.rand(batch, m, generator=gen, dtype=torch.float64)
    f[..., 1:] = 0.3 * torch.randn(batch, m, 2, generator=gen, dtype=torch.float64)
    gamma = (P @ f.reshape(batch, -1, 1)).squeeze(-1)
    gamma = gamma + 0.05 * torch.randn(batch, n, generator=gen, dtype=torch.float64)
    w = torch.zeros(batch, m, dtype=torch.float64)
    w[:, -1] = 1e3
    return P, gamma, w


def time_fb(layer, P, gamma, w, min_time):
    def run():
        Pp, gp = P.clone().requires_grad_(), gamma.clone().requires_grad_()
        f = layer(Pp, gp, w)
        f.sum().backward()
        return f.detach()

    f = run()  # warm-up
    times = []
    t_start = time.perf_counter()
    while len(times) < 3 or time.perf_counter() - t_start < min_time:
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), f


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 9, 100, 300])
    ap.add_argument("--contacts", type=int, nargs="+", default=[4, 6])
    ap.add_argument("--min-time", type=float, default=1.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    if args.quick:
        args.batch_sizes, args.contacts, args.min_time = [1, 9], [4], 0.0
    torch.set_num_threads(1)
    if not _ckernel.kernel_available():
        print("warning: no C kernel; 'native' runs its PyTorch path too")
    rows = []
    for m in args.contacts:
        for batch in args.batch_sizes:
            P, gamma, w = problem(batch, m, 18)
            res = {}
            for solver in ("native", "native-pytorch", "MOREAU", "DIFFCP"):
                layer = ContactForceLayer(m, 18, 0.5, solver=solver.split("-")[0])
                path = (mock.patch.object(_kernels, "available", lambda: False)
                        if solver == "native-pytorch" else contextlib.nullcontext())
                with path:
                    res[solver] = time_fb(layer, P, gamma, w, args.min_time)
            base = res["MOREAU"][0]
            for solver, (t, f) in res.items():
                row = dict(m=m, batch=batch, solver=solver, fwd_bwd_ms=t * 1e3,
                           ratio_to_moreau=t / base,
                           max_abs_diff_to_native=float((f - res["native"][1]).abs().max()))
                rows.append(row)
                print(f"m={m} batch={batch:4d} {solver:14s} fwd+bwd {t * 1e3:9.2f} ms  "
                      f"x{t / base:6.2f} of MOREAU  |f - f_native| {row['max_abs_diff_to_native']:.1e}",
                      flush=True)
    write_results(args.out, "bench_force_layer" + ("_quick" if args.quick else ""), rows, [
        ("m", "m", "d"), ("batch", "batch", "d"), ("solver", "solver", "s"),
        ("fwd+bwd ms", "fwd_bwd_ms", ".2f"), ("/ MOREAU", "ratio_to_moreau", ".2f"),
        ("max abs f diff to native", "max_abs_diff_to_native", ".1e")])

if __name__ == "__main__":
    main()

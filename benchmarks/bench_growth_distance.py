"""Benchmark: batched growth distance (forward, forward+backward) against coal's GJK.

Times torchgpe per pair for batch sizes 1..65536, on 1 and 2 threads, in float32 and
float64: the compiled kernel (the default on CPU) and, as its baseline in the same run,
the pure-PyTorch reference path. Forward+backward takes gradients to both poses and both
vertex sets. In the same run coal's ``distance`` is called per pair from Python on the
same polytopes (the sharp hulls of the same vertices); the ratios are printed and written.

    python benchmarks/bench_growth_distance.py            # full sweep
    python benchmarks/bench_growth_distance.py --quick    # a few seconds

Writes ``experiments/results/bench_growth_distance.{csv,md}``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

import torchgpe as tg
from torchgpe import _kernels
from _results import write_results


def make_problem(batch: int, dtype, p: float, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=p, learnable=True).to(dtype)
    hexa = tg.SupportGeometry.prism(6, 0.03, 0.04, p=p, learnable=True).to(dtype)
    pos = 0.08 * torch.randn(batch, 3, generator=gen, dtype=torch.float64)
    pose_i = torch.cat((torch.zeros(batch, 3, dtype=torch.float64),
                        tg.random_quaternion((batch,), generator=gen)), -1).to(dtype)
    pose_j = torch.cat((pos, tg.random_quaternion((batch,), generator=gen)), -1).to(dtype)
    return box, hexa, pose_i, pose_j


def time_call(fn, min_time: float, min_repeats: int = 3) -> float:
    """Median seconds per call, after one warm-up call."""
    fn()
    times = []
    start = time.perf_counter()
    while len(times) < min_repeats or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


class reference_path:
    """Route the solvers to their pure-PyTorch paths (the kernels' baseline)."""

    def __enter__(self):
        self.saved = _kernels._lib
        _kernels._lib = None

    def __exit__(self, *exc):
        _kernels._lib = self.saved


def bench_torchgpe(batch, dtype, p, min_time, reference=False):
    if reference:
        with reference_path():
            return bench_torchgpe(batch, dtype, p, min_time)
    box, hexa, pose_i, pose_j = make_problem(batch, dtype, p)

    def forward():
        with torch.no_grad():
            return tg.growth_distance(box, pose_i, hexa, pose_j)

    def forward_backward():
        pi = pose_i.detach().requires_grad_()
        pj = pose_j.detach().requires_grad_()
        r = tg.growth_distance(box, pi, hexa, pj)
        (r.sigma.sum() + r.point.sum()).backward()
        box.vertices.grad = hexa.vertices.grad = None

    res = forward()
    conv = float(res.converged.double().mean())
    iters = float(res.iterations.double().mean())
    return (time_call(forward, min_time) / batch, time_call(forward_backward, min_time) / batch,
            conv, iters)


def bench_coal(n_pairs: int, p: float):
    import coal

    box, hexa, pose_i, pose_j = make_problem(n_pairs, torch.float64, p)

    def convex(geom):
        pts = coal.StdVec_Vec3s()
        for v in geom.vertices.detach().numpy():
            pts.append(np.asarray(v, dtype=np.float64))
        return coal.Convex.convexHull(pts, False, "")

    ca, cb = convex(box), convex(hexa)
    Ri = tg.quaternion_to_matrix(pose_i[:, 3:]).numpy()
    Rj = tg.quaternion_to_matrix(pose_j[:, 3:]).numpy()
    ti, tj = pose_i[:, :3].numpy().copy(), pose_j[:, :3].numpy().copy()
    req = coal.DistanceRequest()
    Ti, Tj = coal.Transform3s(), coal.Transform3s()

    def run():
        out = 0.0
        for k in range(n_pairs):
            Ti.setRotation(Ri[k])
            Ti.setTranslation(ti[k])
            Tj.setRotation(Rj[k])
            Tj.setTranslation(tj[k])
            res = coal.DistanceResult()
            out += coal.distance(ca, Ti, cb, Tj, req, res)
        return out

    run()  # warm-up
    best = float("inf")
    for _ in range(3):  # the fastest of three passes (one pass moved by 1.5x between runs)
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return best / n_pairs


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-sizes", type=int, nargs="+",
                    default=[1, 16, 256, 1024, 4096, 16384, 65536])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--p", type=float, default=20.0)
    ap.add_argument("--min-time", type=float, default=1.0, help="seconds per measurement")
    ap.add_argument("--coal-pairs", type=int, default=20000)
    ap.add_argument("--quick", action="store_true", help="small sweep for CI")
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    if args.quick:
        args.batch_sizes, args.threads, args.min_time, args.coal_pairs = [1, 256], [1], 0.05, 500

    assert _kernels.available(), _kernels.unavailable_reason()
    torch.set_num_threads(1)
    coal_s = bench_coal(args.coal_pairs, args.p)
    print(f"coal distance per pair (Python loop, same polytopes): {coal_s * 1e6:.2f} us")
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for dname in args.dtypes:
            dtype = getattr(torch, dname)
            for batch in args.batch_sizes:
                fwd, fb, conv, iters = bench_torchgpe(batch, dtype, args.p, args.min_time)
                ref_fwd, ref_fb, _, _ = bench_torchgpe(batch, dtype, args.p, args.min_time,
                                                       reference=True)
                row = dict(threads=threads, dtype=dname, batch=batch, p=args.p,
                           forward_us=fwd * 1e6, forward_backward_us=fb * 1e6,
                           reference_forward_backward_us=ref_fb * 1e6,
                           speedup_over_reference=ref_fb / fb,
                           coal_us=coal_s * 1e6, ratio_fb_over_coal=fb / coal_s,
                           converged=conv, mean_iterations=iters)
                rows.append(row)
                print(f"threads={threads} {dname:7s} batch={batch:6d}  fwd {fwd * 1e6:9.2f} us/pair"
                      f"  fwd+bwd {fb * 1e6:9.2f} us/pair (PyTorch path {ref_fb * 1e6:9.2f},"
                      f" {ref_fb / fb:5.1f}x)  ratio vs coal {fb / coal_s:7.2f}"
                      f"  converged {conv:.4f}  iters {iters:.1f}", flush=True)
    big = max(args.batch_sizes)
    by = {(r["threads"], r["dtype"], r["batch"]): r for r in rows}
    for dname in args.dtypes:
        if (1, dname, big) in by and (2, dname, big) in by:
            print(f"{dname} batch {big}: 2 threads / 1 thread speed-up "
                  f"{by[1, dname, big]['forward_backward_us'] / by[2, dname, big]['forward_backward_us']:.2f}x")
    write_results(
        args.out, "bench_growth_distance" + ("_quick" if args.quick else ""), rows,
        [("threads", "threads", "d"), ("dtype", "dtype", "s"), ("batch", "batch", "d"),
         ("forward us/pair", "forward_us", ".2f"), ("fwd+bwd us/pair", "forward_backward_us", ".2f"),
         ("PyTorch path fwd+bwd us/pair", "reference_forward_backward_us", ".2f"),
         ("kernel speed-up", "speedup_over_reference", ".1f"),
         ("fwd+bwd / coal", "ratio_fb_over_coal", ".2f"), ("converged", "converged", ".4f"),
         ("iterations", "mean_iterations", ".1f")],
        preamble=f"Growth distance, box (8 vertices) vs hexagonal prism (12), p = {args.p:g}, "
                 "random poses; fwd+bwd: gradients to both poses and both vertex sets. "
                 "Compiled kernel and, in the same run, the PyTorch reference path; "
                 f"coal GJK on the same polytopes: {coal_s * 1e6:.2f} us/pair.")

if __name__ == "__main__":
    main()

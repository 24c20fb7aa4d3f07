"""Benchmark: torchgpe's growth distance against DGD on the identical body, back to back.

DGD (HybridRobotics/differentiable-growth-distance, header-only C++ with Eigen) is timed by
``bench_vs_dgd/harness.cc``, compiled here against DGD's headers: its trust-region Newton
on the same smooth body (eq. 4, through the harness's own adapter of the prescribed
support function to DGD's ``ConvexSet``), and its cutting plane on the sharp polytope of
the same vertices. torchgpe is timed in the same run on the same poses: a batched call,
forward alone, with the backward of sigma to both poses, and with the vertex and ``p``
gradients as well. One thread, float64. The accuracy column is the largest relative
difference of sigma to DGD's trust-region Newton over every pair.

    git clone https://github.com/HybridRobotics/differentiable-growth-distance
    DGD_INCLUDE=differentiable-growth-distance/include python benchmarks/bench_vs_dgd.py
    python benchmarks/bench_vs_dgd.py --quick     # without DGD: torchgpe's rows only

Needs Eigen (Debian: libeigen3-dev) and a C++17 compiler for the DGD rows. Writes
``experiments/results/bench_vs_dgd.{csv,md}``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import torch

import torchgpe as tg
from bench_growth_distance import make_problem, time_call
from _results import write_results

HERE = os.path.dirname(os.path.abspath(__file__))
CXXFLAGS = ["-O3", "-DNDEBUG", "-std=c++17", "-fno-math-errno"]
#: DGD is built twice: portable (as torchgpe's kernels are) and for this CPU
NATIVE = ["-march=native"]


def inradius(body) -> float:
    """The sharp hull's inradius about the growth centre (a lower bound for the smooth
    body's, which contains the hull)."""
    from scipy.spatial import ConvexHull

    v = body.centered_vertices.detach().numpy()
    eq = ConvexHull(v).equations  # n . x + d <= 0 inside
    return float((-eq[:, 3]).min())


def write_poses(path, box, hexa, pose_i, pose_j, p):
    def centre_rotation(body, pose):
        R = tg.quaternion_to_matrix(pose[:, 3:]).detach()
        c = pose[:, :3].detach() + (R @ body.center.detach().to(R.dtype)[:, None]).squeeze(-1)
        return c.numpy(), R.reshape(-1, 9).numpy()

    c1, R1 = centre_rotation(box, pose_i)
    c2, R2 = centre_rotation(hexa, pose_j)
    with open(path, "w") as fh:
        fh.write(f"{int(p)}\n")
        for body in (box, hexa):
            v = body.centered_vertices.detach().numpy()
            fh.write(f"{len(v)}\n")
            fh.writelines(" ".join(repr(float(x)) for x in row) + "\n" for row in v)
            fh.write(f"{inradius(body)!r}\n")
        fh.write(f"{len(c1)}\n")
        rows = np.concatenate((c1, R1, c2, R2), 1)
        fh.writelines(" ".join(repr(float(x)) for x in row) + "\n" for row in rows)


def build_harness(dgd_include: str, eigen_include: str, out_dir: str, extra=()) -> str:
    exe = os.path.join(out_dir, "bench_vs_dgd_harness" + "".join(extra).replace("=", "_"))
    cmd = [os.environ.get("CXX", "g++"), *CXXFLAGS, *extra, f"-I{dgd_include}",
           f"-I{eigen_include}",
           os.path.join(HERE, "bench_vs_dgd", "harness.cc"), "-o", exe]
    subprocess.run(cmd, check=True)
    return exe


def run_dgd(exe: str, poses: str, passes: int):
    out = subprocess.run([exe, poses, "--passes", str(passes), "--values"], check=True,
                         capture_output=True, text=True).stdout
    times, stats, sigma = {}, {}, []
    for line in out.splitlines():
        words = line.split()
        if words[0] == "time":
            times[words[1]] = float(words[2])
        elif words[0] == "stat":
            stats[words[1]] = float(words[2])
        elif words[0] == "value":
            sigma.append(float(words[2]))
    return times, stats, np.array(sigma)


def bench_torchgpe(box, hexa, pose_i, pose_j, min_time):
    def forward():
        with torch.no_grad():
            return tg.growth_distance(box, pose_i, hexa, pose_j)

    def backward_through(geometry: bool):
        """fwd + the backward of sigma to both poses, and with ``geometry`` to both
        vertex sets and p as well (set once, outside the timed call)."""
        for b in (box, hexa):
            b.vertices.requires_grad_(geometry)
            b.p.requires_grad_(geometry)

        def call():
            pi, pj = pose_i.detach().requires_grad_(), pose_j.detach().requires_grad_()
            tg.growth_distance(box, pi, hexa, pj).sigma.sum().backward()
            for b in (box, hexa):
                b.vertices.grad = b.p.grad = None
        return call

    res = forward()
    n = pose_i.shape[0]
    t_fwd = time_call(forward, min_time) / n
    t_pose = time_call(backward_through(False), min_time) / n
    t_full = time_call(backward_through(True), min_time) / n
    return (t_fwd * 1e6, t_pose * 1e6, t_full * 1e6, res.sigma.numpy(),
            float(res.converged.double().mean()), float(res.iterations.double().mean()))


class _Trivial(torch.autograd.Function):
    """The least an autograd Function of the same call costs: two poses in, one value per
    pair out, and a backward that returns a gradient for each pose."""

    @staticmethod
    def forward(ctx, pose_i, pose_j):
        return (pose_i * pose_j).sum(-1)

    @staticmethod
    def backward(ctx, g):
        return g[:, None].expand(-1, 7).clone(), g[:, None].expand(-1, 7).clone()


def bench_one_pair(p: float, min_time: float, rounds: int = 5):
    """One differentiable pair, one call: ``growth_distance(...).sigma.sum().backward()``
    against the same call of :class:`_Trivial`, in alternating rounds (the median of each
    round's median). Returns ``(trivial_us, torchgpe_us, torchgpe_forward_us)``."""
    box, hexa, pose_i, pose_j = make_problem(1, torch.float64, p)
    for b in (box, hexa):
        b.vertices.requires_grad_(False)
        b.p.requires_grad_(False)
    a, b = pose_i.detach().requires_grad_(), pose_j.detach().requires_grad_()

    def trivial():
        _Trivial.apply(a, b).sum().backward()

    def ours():
        tg.growth_distance(box, a, hexa, b).sigma.sum().backward()

    def ours_forward():
        with torch.no_grad():
            tg.growth_distance(box, pose_i, hexa, pose_j)

    t = np.array([[time_call(f, min_time / rounds) for f in (trivial, ours, ours_forward)]
                  for _ in range(rounds)])
    return tuple(float(v) * 1e6 for v in np.median(t, 0))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--p", type=int, nargs="+", default=[20, 10, 150])
    ap.add_argument("--passes", type=int, default=5, help="DGD passes (best is kept)")
    ap.add_argument("--min-time", type=float, default=1.0, help="seconds per torchgpe timing")
    ap.add_argument("--dgd-include", default=os.environ.get("DGD_INCLUDE"))
    ap.add_argument("--eigen-include", default=os.environ.get("EIGEN_INCLUDE",
                                                              "/usr/include/eigen3"))
    ap.add_argument("--quick", action="store_true", help="256 pairs, p = 20")
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    if args.quick:
        args.batch, args.p, args.passes, args.min_time = 256, [20], 2, 0.05
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    have_dgd = bool(args.dgd_include) and os.path.exists(
        os.path.join(args.dgd_include or "", "dgd", "dgd.h"))
    if not have_dgd:
        print("DGD headers not found: clone https://github.com/HybridRobotics/"
              "differentiable-growth-distance and pass --dgd-include <clone>/include (or set "
              "DGD_INCLUDE); the DGD rows are skipped.", file=sys.stderr)
    elif not os.path.exists(os.path.join(args.eigen_include, "Eigen", "Dense")):
        print(f"Eigen not found at {args.eigen_include} (Debian: apt install libeigen3-dev; "
              "or pass --eigen-include); the DGD rows are skipped.", file=sys.stderr)
        have_dgd = False
    work = tempfile.mkdtemp()
    try:
        exe = build_harness(args.dgd_include, args.eigen_include, work) if have_dgd else None
        exe_native = (build_harness(args.dgd_include, args.eigen_include, work, NATIVE)
                      if have_dgd else None)
        rows = []
        for p in args.p:
            box, hexa, pose_i, pose_j = make_problem(args.batch, torch.float64, float(p))
            fwd, pose_b, full_b, sigma, conv, iters = bench_torchgpe(box, hexa, pose_i, pose_j,
                                                                      args.min_time)
            trn = cp = None
            if exe:
                poses = os.path.join(work, f"poses_p{p}.txt")
                write_poses(poses, box, hexa, pose_i, pose_j, p)
                times, stats, dgd_sigma = run_dgd(exe, poses, args.passes)
                times_n, stats_n, _ = run_dgd(exe_native, poses, args.passes)
                trn, cp = (times["trn"], times["trn_grad"]), (times["cp"], times["cp_grad"])
                trn_n = (times_n["trn"], times_n["trn_grad"])
                cp_n = (times_n["cp"], times_n["cp_grad"])
                rel = np.abs(sigma - dgd_sigma) / np.abs(dgd_sigma)
                nan = float("nan")
                for tag, t_trn, t_cp, st in (("", trn, cp, stats),
                                             (", -march=native", trn_n, cp_n, stats_n)):
                    rows.append(dict(p=p, solver="DGD trust-region Newton, identical smooth "
                                                 "body" + tag,
                                     forward_us=t_trn[0], derivatives_us=t_trn[1], full_us=nan,
                                     ratio_to_dgd_trn=t_trn[1] / trn[1],
                                     ratio_to_native=t_trn[1] / trn_n[1],
                                     iterations=st["trn_iterations"],
                                     converged=st["trn_optimal"] / args.batch,
                                     max_rel_diff=nan, median_rel_diff=nan))
                for tag, t_cp in (("", cp), (", -march=native", cp_n)):
                    rows.append(dict(p=p, solver="DGD cutting plane, sharp polytope" + tag,
                                     forward_us=t_cp[0], derivatives_us=t_cp[1], full_us=nan,
                                     ratio_to_dgd_trn=t_cp[1] / trn[1],
                                     ratio_to_native=t_cp[1] / trn_n[1], iterations=nan,
                                     converged=nan, max_rel_diff=nan, median_rel_diff=nan))
            rows.append(dict(p=p, solver="torchgpe (batched call)", forward_us=fwd,
                             derivatives_us=pose_b, full_us=full_b,
                             ratio_to_dgd_trn=pose_b / trn[1] if trn else float("nan"),
                             ratio_to_native=pose_b / trn_n[1] if trn else float("nan"),
                             iterations=iters, converged=conv,
                             max_rel_diff=float(rel.max()) if trn else float("nan"),
                             median_rel_diff=float(np.median(rel)) if trn else float("nan")))
            for r in rows[-5 if trn else -1:]:
                print(f"p={p:4d} {r['solver']:48s} fwd {r['forward_us']:7.3f} us  "
                      f"+derivatives {r['derivatives_us']:7.3f} us  full {r['full_us']:7.3f} us  "
                      f"/ DGD TRN {r['ratio_to_dgd_trn']:.2f}  max rel diff "
                      f"{r['max_rel_diff']:.1e}", flush=True)
            if trn:
                print(f"p={p:4d} torchgpe forward / DGD cutting plane forward: {fwd / cp[0]:.2f} "
                      f"({fwd / cp_n[0]:.2f} native); with vertex and p gradients / DGD TRN: "
                      f"{full_b / trn[1]:.2f} ({full_b / trn_n[1]:.2f} native); pose "
                      f"derivatives / DGD TRN native: {pose_b / trn_n[1]:.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    triv, one, one_fwd = bench_one_pair(20.0, 3 * args.min_time)
    print(f"one pair, fwd + backward of sigma to both poses: torchgpe {one:.1f} us, a trivial "
          f"autograd.Function {triv:.1f} us ({one / triv:.2f}x); forward alone (no_grad) "
          f"{one_fwd:.1f} us")
    write_results(
        args.out, "bench_one_pair" + ("_quick" if args.quick else ""),
        [dict(call="a trivial autograd.Function (two poses in, one value out)", us=triv,
              ratio=1.0),
         dict(call="torchgpe growth_distance, fwd + backward to both poses", us=one,
              ratio=one / triv),
         dict(call="torchgpe growth_distance, forward alone (no_grad)", us=one_fwd,
              ratio=one_fwd / triv)],
        [("call", "call", "s"), ("us", "us", ".1f"), ("/ trivial Function", "ratio", ".2f")],
        preamble="One box/prism pair (p = 20, float64, one thread), one call: "
                 "`f(pose_i, pose_j).sum().backward()` for both functions, timed in "
                 "alternating rounds in the same run (median of the rounds' medians).")
    flags = " ".join(CXXFLAGS)
    from torchgpe.contact._solver import KERNEL_LANES
    from torchgpe.ops.growth_distance import lane_width
    lanes = lane_width(torch.float64, KERNEL_LANES)
    write_results(
        args.out, "bench_vs_dgd" + ("_quick" if args.quick else ""), rows,
        [("p", "p", "d"), ("solver", "solver", "s"), ("forward us/pair", "forward_us", ".2f"),
         ("+ pose derivatives us/pair", "derivatives_us", ".2f"),
         ("+ vertex and p gradients us/pair", "full_us", ".2f"),
         ("/ DGD TRN (with derivatives)", "ratio_to_dgd_trn", ".2f"),
         ("/ DGD TRN -march=native", "ratio_to_native", ".2f"),
         ("iterations", "iterations", ".1f"), ("converged", "converged", ".4f"),
         ("max rel. diff. of sigma to DGD TRN", "max_rel_diff", ".1e"),
         ("median", "median_rel_diff", ".1e")],
        preamble=f"Box (8 vertices) against hexagonal prism (12), {args.batch} random pose "
                 "pairs (those of bench_growth_distance.py), float64, one thread. DGD: each "
                 "pair solved cold, best of "
                 f"{args.passes} passes; its derivatives: GdGradient (sigma to both rigid-body "
                 "motions). torchgpe: one batched call; derivatives: the backward of sigma to "
                 "both poses (and, last column, to both vertex sets and p). Flags: harness "
                 f"`{flags}` with Eigen, and again with `{' '.join(NATIVE)}` (the rows so "
                 "marked); torchgpe's kernels `-O3 -std=c99 -fno-math-errno "
                 "-ffp-contract=off` (setup.py), solving "
                 + (f"{lanes} pairs at a time in vector lanes (the widest this CPU has, "
                    "chosen at run time)." if lanes else "one pair at a time.")),


if __name__ == "__main__":
    main()

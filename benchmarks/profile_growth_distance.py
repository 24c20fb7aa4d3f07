"""A steady loop of batched growth distances with the backward to both poses, for a
profiler: 16384 box/prism pairs (those of bench_growth_distance.py), one thread.

    perf record -g python benchmarks/profile_growth_distance.py 20
    perf report --no-children --sort symbol
"""

import sys

import torch

import torchgpe as tg
from bench_growth_distance import make_problem


def main():
    p = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
    calls = int(sys.argv[2]) if len(sys.argv) > 2 else 40
    torch.set_num_threads(1)
    box, hexa, pose_i, pose_j = make_problem(16384, torch.float64, p)
    for _ in range(calls):
        a, b = pose_i.detach().requires_grad_(), pose_j.detach().requires_grad_()
        tg.growth_distance(box, a, hexa, b).sigma.sum().backward()
        box.vertices.grad = hexa.vertices.grad = box.p.grad = hexa.p.grad = None


if __name__ == "__main__":
    main()

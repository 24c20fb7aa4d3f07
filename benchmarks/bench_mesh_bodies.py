"""Benchmark: building a body from a fine mesh (``SupportGeometry.from_mesh``, the default
tolerance of 0.5%, its certified support bounds included).

Meshes built with trimesh: capsules of about 1200 and 2000 hull vertices, a 2000-vertex
cylinder, icosphere(3), the hull of 2000 points on an ellipsoid (nearly every vertex
kept) and a tube. Per mesh: hull and kept vertices, the chosen ``p``, the bounds and the
median build time over ``--repeats`` runs (one thread).

    python benchmarks/bench_mesh_bodies.py            # 6 meshes, 3 builds each
    python benchmarks/bench_mesh_bodies.py --quick    # 2 meshes, 1 build each

Writes ``experiments/results/bench_mesh_bodies{,_quick}.{csv,md}``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch
import trimesh
from tqdm import tqdm

import torchgpe as tg
from _results import write_results


def meshes():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2000, 3))
    points = points / np.linalg.norm(points, axis=1, keepdims=True) * [0.03, 0.05, 0.08]
    return {
        "capsule (1226 hull vertices)": trimesh.creation.capsule(0.1, 0.02, count=[36, 34]),
        "capsule (2018)": trimesh.creation.capsule(0.1, 0.02, count=[48, 42]),
        "cylinder (2000)": trimesh.creation.cylinder(0.03, 0.1, sections=1000),
        "icosphere(3) (642)": trimesh.creation.icosphere(3, radius=0.05),
        "ellipsoid points (2000)": trimesh.Trimesh(points).convex_hull,
        "tube (256)": trimesh.creation.annulus(0.03, 0.04, 0.1, sections=128),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="2 meshes, 1 build each")
    parser.add_argument("--out", default="experiments/results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows, cases = [], meshes()
    if args.quick:
        cases = {k: cases[k] for k in ("capsule (2018)", "tube (256)")}
        args.repeats = 1
    name_out = "bench_mesh_bodies_quick" if args.quick else "bench_mesh_bodies"
    for name, mesh in tqdm(cases.items()):
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            body = tg.SupportGeometry.from_mesh(mesh)
            times.append(time.perf_counter() - t)
        lo, hi = body.support_bounds
        rows.append(dict(mesh=name, hull=len(mesh.convex_hull.vertices),
                         kept=body.num_vertices, p=float(body.p), lo=lo, hi=hi,
                         seconds=statistics.median(times)))
    write_results(args.out, name_out, rows, [
        ("mesh", "mesh", "s"), ("hull vertices", "hull", "d"), ("kept", "kept", "d"),
        ("p", "p", ".0f"), ("lo", "lo", ".4f"), ("hi", "hi", ".4f"),
        ("build (s)", "seconds", ".2f")],
        preamble=f"`SupportGeometry.from_mesh` at the default tolerance, median of "
                 f"{args.repeats} builds, one thread (`python benchmarks/bench_mesh_bodies.py`).")
    with open(os.path.join(args.out, name_out + ".md")) as fh:
        print(fh.read())


if __name__ == "__main__":
    main()

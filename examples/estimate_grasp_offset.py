"""
A peg grasp offset from MuJoCo touches
======================================

Estimate a peg's grasp offset from three touches simulated by MuJoCo.

MuJoCo simulates the sharp peg and hole; the estimator sees only the 18 force/torque
readings (plus noise), the settled gripper poses and the nominal geometry, smoothed by
``p`` (a real model mismatch). Runs in well under a minute on a laptop CPU.

    python examples/estimate_grasp_offset.py [--shape hex] [--noise 0.001]
"""

import argparse
import math
import time

import matplotlib.pyplot as plt
import torch

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shape", choices=("rect", "hex"), default="rect")
    ap.add_argument("--noise", type=float, default=0.001, help="std of the reading noise")
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args(argv)

    spec = pih.rect_peg() if args.shape == "rect" else pih.hex_peg()
    data = pih.generate_datasets(spec, 1, seed=args.seed)  # one dataset: three touches
    gamma = data.noisy_gamma(args.noise, torch.Generator().manual_seed(args.seed))[0]
    print(f"{spec.name} peg, {len(spec.hole_pieces)} hole pieces, MuJoCo contacts per touch: "
          f"{data.num_contacts[0].tolist()}")
    print("readings (N, N m), one row per touch:")
    for row in gamma:
        print("  " + " ".join(f"{v:8.3f}" for v in row.tolist()))

    model = pih.nominal_model(spec)  # smooth bodies fitted to the nominal polytopes
    prior, bounds = pih.offset_prior()
    estimator = tg.GaussNewtonEstimator(model, prior, num_starts=3, bounds=bounds)
    t0 = time.perf_counter()
    result = estimator(data.gripper_poses[0], gamma, generator=torch.Generator().manual_seed(0))
    elapsed = time.perf_counter() - t0

    truth, est = data.xi[0], result.xi
    print(f"\nestimate in {elapsed:.2f} s, {int(result.iterations)} LM iterations, "
          f"converged={bool(result.converged)}, cost {float(result.cost):.3g}")
    print(f"{'':>10} {'dx (mm)':>9} {'dz (mm)':>9} {'theta (deg)':>12}")
    for name, xi in (("truth", truth), ("estimate", est)):
        print(f"{name:>10} {1e3 * float(xi[0]):9.3f} {1e3 * float(xi[1]):9.3f} "
              f"{math.degrees(float(xi[2])):12.3f}")
    pos_err = 1e3 * float((est[:2] - truth[:2]).norm())
    rot_err = math.degrees(float((est[2] - truth[2]).abs()))
    print(f"error: {pos_err:.3f} mm, {rot_err:.3f} deg")

    # every start's final cost: the estimate is the lowest
    fig, ax = plt.subplots(figsize=(5, 3))
    costs = result.start_costs.detach()
    ax.bar(range(len(costs)), costs, color=["tab:blue" if c > costs.min() else "tab:green"
                                            for c in costs.tolist()])
    ax.set(xlabel="start", ylabel="final cost (eq. 11)", yscale="log")
    ax.set_title("the estimate is the start with the least cost", fontsize=9)
    fig.tight_layout()
    plt.show()
    return pos_err, rot_err


if __name__ == "__main__":
    main()

"""Is the estimate's covariance honest? Calibration on the peg-in-hole MuJoCo data.

For each peg, the 10 Table I datasets (``torchgpe.datasets.peg_in_hole``) are re-noised
``K`` times with independent seeds, at both of Table I's noise levels. Ours (Gauss-Newton
with ``covariance=True``: the Laplace approximation) and PF50 (the particles' weighted
covariance) estimate every copy. For each estimate the squared Mahalanobis distance of the
true offset, ``d^2 = e^T Sigma^-1 e`` (3 degrees of freedom), is compared with the
chi-square quantiles: a calibrated covariance puts 68% of the truths inside ``d^2 <= 3.53``
and 95% inside ``d^2 <= 7.81``.

    python experiments/covariance_calibration.py           # K = 20: 800 estimates per method
    python experiments/covariance_calibration.py --quick   # CI: K = 2, rect only

Writes experiments/results/covariance_calibration.{csv,md,png}.
"""

from __future__ import annotations

import argparse
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

import torchgpe as tg  # noqa: E402
from torchgpe.datasets import peg_in_hole as pih  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _results import write_results  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results")
NOISES = (("low", 0.001), ("high", 0.1))
CHI2_3 = {0.68: 3.5059, 0.95: 7.8147}  # chi-square quantiles, 3 degrees of freedom


def mahalanobis2(xi, truth, cov):
    e = (xi - truth).unsqueeze(-1)
    sol = torch.linalg.solve(cov, e)
    return (e * sol).sum((-1, -2))


def run(copies: int, pegs):
    torch.set_num_threads(1)
    rows, d2s = [], {}
    bar = tqdm(total=len(pegs) * len(NOISES) * 2, desc="calibration", unit="condition")
    for spec in pegs:
        data = pih.generate_datasets(spec, 10, seed=0, progress=True)
        model = pih.nominal_model(spec)
        prior, bounds = pih.offset_prior()
        ests = {"Ours": tg.make_estimator(model, prior, "gauss-newton", bounds=bounds,
                                          covariance=True),
                "PF50": tg.make_estimator(model, prior, "particle-filter", bounds=bounds,
                                          num_particles=50)}
        poses = data.gripper_poses.repeat(copies, 1, 1)
        truth = data.xi.repeat(copies, 1)
        for noise, std in NOISES:
            gamma = torch.cat([data.noisy_gamma(std, torch.Generator().manual_seed(1000 + k))
                               for k in range(copies)])
            for label, est in ests.items():
                r = est(poses, gamma, generator=torch.Generator().manual_seed(5))
                d2 = mahalanobis2(r.xi.detach(), truth, r.covariance)
                d2 = torch.where(torch.isfinite(d2), d2, torch.full_like(d2, float("inf")))
                d2s[spec.name, noise, label] = d2.numpy()
                rows.append(dict(shape=spec.name, noise=noise, method=label, n=int(d2.numel()),
                                 inside_68=float((d2 <= CHI2_3[0.68]).double().mean()),
                                 inside_95=float((d2 <= CHI2_3[0.95]).double().mean()),
                                 median_d2=float(d2.median()),
                                 median_std_pos_mm=float(r.covariance[:, :2, :2].diagonal(
                                     dim1=-2, dim2=-1).sum(-1).sqrt().median() * 1e3)))
                bar.update(1)
    bar.close()
    return rows, d2s


def figure(d2s, path):
    keys = sorted({(s, n) for s, n, _ in d2s})
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.4), squeeze=False)
    from scipy.stats import chi2

    for ax, (shape, noise) in zip(axes[0], keys):
        for label, colour in (("Ours", "tab:blue"), ("PF50", "tab:orange")):
            d2 = np.sort(d2s[shape, noise, label])
            q = (np.arange(len(d2)) + 0.5) / len(d2)
            ax.plot(chi2.cdf(np.minimum(d2, 1e6), 3), q, "-", color=colour, label=label)
        ax.plot([0, 1], [0, 1], "k:", lw=1, label="calibrated")
        ax.set_title(f"{shape}, {noise} noise", fontsize=9)
        ax.set_xlabel("chi2(3) cdf of d^2")
        ax.set_ylabel("fraction of estimates")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="K = 2, rect only (CI)")
    ap.add_argument("--copies", type=int, default=None, help="noise draws per dataset")
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args(argv)
    copies = args.copies or (2 if args.quick else 20)
    pegs = (pih.rect_peg(),) if args.quick else (pih.rect_peg(), pih.hex_peg())
    rows, d2s = run(copies, pegs)
    name = "covariance_calibration" + ("_quick" if args.quick else "")
    write_results(args.out, name, rows,
                  [("shape", "shape", "s"), ("noise", "noise", "s"), ("method", "method", "s"),
                   ("estimates", "n", "d"), ("inside 68%", "inside_68", ".2f"),
                   ("inside 95%", "inside_95", ".2f"), ("median d^2", "median_d2", ".2f"),
                   ("median std, position (mm)", "median_std_pos_mm", ".3f")],
                  preamble="Calibration of the estimate's covariance on the peg-in-hole "
                           f"MuJoCo data: 10 datasets x {copies} noise draws per (peg, noise). "
                           "A calibrated covariance has 0.68 and 0.95 inside (chi-square, 3 "
                           "dof; median d^2 2.37).")
    figure(d2s, os.path.join(args.out, name + ".png"))
    for r in rows:
        print(f"{r['shape']:4s} {r['noise']:4s} {r['method']}: inside 68% {r['inside_68']:.2f}, "
              f"95% {r['inside_95']:.2f}, median d^2 {r['median_d2']:.2f}")


if __name__ == "__main__":
    main()

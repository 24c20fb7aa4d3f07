"""Is the estimate's covariance honest? Calibration on the peg-in-hole MuJoCo data.

Two splits of the Table I scenes (``torchgpe.datasets.peg_in_hole``), from separate seeds:

* **calibration**: 30 datasets (seed 1) re-noised 5 times, with their known offsets;
* **test**: 30 datasets (seed 0; the first 10 are Table I's) re-noised ``K`` times.

Ours (Gauss-Newton with ``covariance=True``, the Laplace approximation) and PF50 (the
particles' weighted covariance) estimate every copy at both noise levels. The remedy,
:func:`torchgpe.estimation.calibrate_covariance`, is fitted on the calibration split at each
noise level and applied to the test split. For each test estimate the squared Mahalanobis
distance of the truth, ``d^2 = e^T Sigma^-1 e`` (3 degrees of freedom), is compared with
the chi-square quantiles: a calibrated covariance puts 68% of the truths inside
``d^2 <= 3.51`` and 95% inside ``d^2 <= 7.81``.

    python experiments/covariance_calibration.py           # K = 10: 300 test estimates each
    python experiments/covariance_calibration.py --quick   # CI: rect only, small splits

Writes experiments/results/covariance_calibration.{csv,md,png}.
"""

from __future__ import annotations

import argparse
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

import torchgpe as tg  # noqa: E402
from torchgpe.datasets import peg_in_hole as pih  # noqa: E402
from torchgpe.estimation import calibrate_covariance, coverage, mahalanobis2  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _results import coverage_curve, write_results  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results")
NOISES = (("low", 0.001), ("high", 0.1))
CAL_SEED = 1


def noisy_copies(data, std, copies, seed0):
    """(copies N, T, n) readings: ``copies`` noise draws of every dataset, and the truths
    and poses repeated to match."""
    gamma = torch.cat([data.noisy_gamma(std, torch.Generator().manual_seed(seed0 + k))
                       for k in range(copies)])
    return data.gripper_poses.repeat(copies, 1, 1), gamma, data.xi.repeat(copies, 1)


def estimate_errors(est, data, std, copies, seed0):
    """Errors (N, 3) and covariances (N, 3, 3) of ``est`` on ``copies`` noise draws."""
    poses, gamma, truth = noisy_copies(data, std, copies, seed0)
    r = est(poses, gamma, generator=torch.Generator().manual_seed(5))
    return r.xi.detach() - truth, r.covariance


def fit_calibrations(spec, ests, num_datasets=30, copies=5):
    """{(noise, method): CovarianceCalibration} fitted on the calibration split (seed 1)."""
    data = pih.generate_datasets(spec, num_datasets, seed=CAL_SEED)
    cals = {}
    for noise, std in NOISES:
        for label, est in ests.items():
            e, cov = estimate_errors(est, data, std, copies, 5000)
            cals[noise, label] = calibrate_covariance(e, cov, level=0.95)
    return cals


def run(pegs, test_datasets, copies, cal_datasets, cal_copies):
    torch.set_num_threads(1)
    rows, d2s = [], {}
    bar = tqdm(total=len(pegs) * len(NOISES) * 2, desc="calibration", unit="condition")
    for spec in pegs:
        model = pih.nominal_model(spec)
        prior, bounds = pih.offset_prior()
        ests = {"Ours": tg.make_estimator(model, prior, "gauss-newton", bounds=bounds,
                                          covariance=True),
                "PF50": tg.make_estimator(model, prior, "particle-filter", bounds=bounds,
                                          num_particles=50)}
        cals = fit_calibrations(spec, ests, cal_datasets, cal_copies)
        data = pih.generate_datasets(spec, test_datasets, seed=0, progress=True)
        for noise, std in NOISES:
            for label, est in ests.items():
                e, cov = estimate_errors(est, data, std, copies, 1000)
                cal = cals[noise, label]
                for variant, c in (("as estimated", cov), ("calibrated", cal.apply(cov))):
                    d2 = mahalanobis2(e, c)
                    d2s[spec.name, noise, label, variant] = d2.numpy()
                    rows.append(dict(
                        shape=spec.name, noise=noise, method=label, variant=variant,
                        n=int(d2.numel()), inside_68=coverage(e, c, 0.68),
                        inside_95=coverage(e, c, 0.95), median_d2=float(d2.median()),
                        median_std_pos_mm=float(c[:, :2, :2].diagonal(dim1=-2, dim2=-1).sum(
                            -1).sqrt().median() * 1e3),
                        scale=cal.scale if variant == "calibrated" else 1.0,
                        model_error_mm=float(cal.model_error[:2, :2].trace().sqrt() * 1e3)
                        if variant == "calibrated" else 0.0))
                bar.update(1)
    bar.close()
    return rows, d2s


def figure(d2s, path):
    keys = sorted({(s, n) for s, n, _, _ in d2s})
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.4), squeeze=False)
    for ax, (shape, noise) in zip(axes[0], keys):
        for label, colour in (("Ours", "tab:blue"), ("PF50", "tab:orange")):
            for variant, style in (("as estimated", ":"), ("calibrated", "-")):
                coverage_curve(ax, d2s[shape, noise, label, variant], 3, style, color=colour,
                               label=f"{label}, {variant}")
        ax.plot([0, 1], [0, 1], "k-", lw=0.6, label="nominal")
        ax.set_title(f"{shape}, {noise} noise", fontsize=9)
        ax.set_xlabel("chi2(3) cdf of d^2")
        ax.set_ylabel("fraction of estimates")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="rect only, small splits (CI)")
    ap.add_argument("--copies", type=int, default=None, help="noise draws per test dataset")
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args(argv)
    quick = args.quick
    copies = args.copies or (2 if quick else 10)
    pegs = (pih.rect_peg(),) if quick else (pih.rect_peg(), pih.hex_peg())
    rows, d2s = run(pegs, 6 if quick else 30, copies, 12 if quick else 30, 2 if quick else 5)
    name = "covariance_calibration" + ("_quick" if quick else "")
    write_results(args.out, name, rows,
                  [("shape", "shape", "s"), ("noise", "noise", "s"), ("method", "method", "s"),
                   ("covariance", "variant", "s"), ("test estimates", "n", "d"),
                   ("inside 68%", "inside_68", ".2f"), ("inside 95%", "inside_95", ".2f"),
                   ("median d^2", "median_d2", ".2f"),
                   ("median std, position (mm)", "median_std_pos_mm", ".3f"),
                   ("scale", "scale", ".3g"), ("model error, position (mm)", "model_error_mm",
                                               ".3f")],
                  preamble="Calibration of the estimate's covariance on the peg-in-hole "
                           "MuJoCo data. The remedy (calibrate_covariance) is fitted on a "
                           "calibration split (seed 1) and evaluated on a test split (seed "
                           f"0, {copies} noise draws per dataset). A calibrated covariance "
                           "has 0.68 and 0.95 inside (chi-square, 3 dof; median d^2 2.37).")
    figure(d2s, os.path.join(args.out, name + ".png"))
    for r in rows:
        print(f"{r['shape']:4s} {r['noise']:4s} {r['method']} {r['variant']:12s}: inside 68% "
              f"{r['inside_68']:.2f}, 95% {r['inside_95']:.2f}, median d^2 {r['median_d2']:.2f}")


if __name__ == "__main__":
    main()

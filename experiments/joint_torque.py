"""Grasp-offset estimation from a simulated Panda's joint torques, and the covariance's
calibration there.

MuJoCo simulates the arm (``torchgpe.datasets.panda``) holding the Table I pegs at an
uncertain grasp offset and making the three guarded touches of the peg study. Each settled
touch gives the 7 external joint torques (``tau_ext``) and, for the comparison, the reading
of an F/T sensor at the gripper. Gaussian noise of 0.05 and 0.2 (N m for torques; N and N m
for the F/T sensor) is added.

Splits, from separate seeds: **test** (seed 0) and **calibration** (seed 1), each ``N``
datasets with ``K`` noise draws. On the calibration split only:

* the joint-torque model's ``reading_scale`` is chosen per noise level from
  ``(1, 0.5, 0.25)`` m, by Ours' median error (see ``panda_models``);
* Ours' covariance calibration (``calibrate_covariance``) is fitted.

Ours (Gauss-Newton, 3 starts, Laplace covariance, calibrated) and PF50 (its particles'
covariance) then estimate the test split. "Ours+prior" adds the prior that the PF samples
from (uniform over 3 mm and 3 deg) to eq. 11 as a Gaussian ``PriorTerm`` of the same mean
and standard deviation, in the readings' units (divided by the noise level, times the
reading scale): the MAP estimate where the readings say little. Columns: median position and rotation error,
APE/ARE (mean -log of the error in m / rad), ``at_ms`` (median time of one estimate alone,
1 thread), and the fractions of test truths inside the 68% and 95% chi-square ellipsoids.

    python experiments/joint_torque.py            # both pegs, N = 20, K = 3 (about 5 min)
    python experiments/joint_torque.py --quick    # CI: rect, N = 3, K = 2

Writes experiments/results/joint_torque.{csv,md,png}, and
``joint_torque_noise_free.{csv,md}``: the model's own bias, Ours on the test split's
noise-free readings, joint torques at every reading scale and the wrist sensor, with and
without the continuation to sharper cones and bodies (``sharpen=()``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

import torchgpe as tg  # noqa: E402
from torchgpe.datasets import panda  # noqa: E402
from torchgpe.datasets import peg_in_hole as pih  # noqa: E402
from torchgpe.estimation import calibrate_covariance, coverage, mahalanobis2  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _results import coverage_curve, write_results  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results")
NOISES = (0.05, 0.2)
SCALES = (1.0, 0.5, 0.25)
SENSORS = ("joint torque", "wrist F/T")
TIMED = 5  # test problems timed alone
METHODS = ("Ours", "Ours+prior", "PF50")


def readings(data, sensor, std, copies, seed0):
    """(frames, gamma, truth) for ``copies`` noise draws of every dataset."""
    frames = data.q if sensor == "joint torque" else data.gripper_poses
    noisy = data.noisy_gamma if sensor == "joint torque" else data.noisy_wrench
    gamma = torch.cat([noisy(std, torch.Generator().manual_seed(seed0 + k))
                       for k in range(copies)])
    return frames.repeat(copies, 1, 1), gamma, data.xi.repeat(copies, 1)


def errors(xi, truth):
    return (xi[:, :2] - truth[:, :2]).norm(dim=-1), (xi[:, 2] - truth[:, 2]).abs()


def score(xi, truth):
    pos, rot = errors(xi, truth)
    return float(pos.median()) / 1e-3 + math.degrees(float(rot.median()))


def prior_term(std, scale):
    """The PF's uniform prior as a Gaussian term, in the (unwhitened) readings' units."""
    lim = pih.offset_prior()[0].high
    return tg.PriorTerm(torch.zeros(3, dtype=torch.float64),
                        std=lim / math.sqrt(3.0) * (scale or 1.0) / std)


def estimator(model, method, covariance=True):
    prior, bounds = pih.offset_prior()
    if method.startswith("Ours"):
        return tg.make_estimator(model, prior, "gauss-newton", bounds=bounds,
                                 covariance=covariance)
    return tg.make_estimator(model, prior, "particle-filter", bounds=bounds, num_particles=50)


def evaluation_split(spec, num_datasets):
    """The test split of a peg (seed 0): the datasets both tables estimate."""
    return panda.generate_panda_datasets(spec, num_datasets, seed=0, progress=True)


def run(pegs, num_datasets, copies, tests):
    """The table's rows; ``tests``: each peg's :func:`evaluation_split`, by name."""
    rows, extra, d2s = [], [], {}
    bar = tqdm(total=len(pegs) * len(NOISES) * len(SENSORS) * len(METHODS), desc="joint torque",
               unit="row")
    for spec in pegs:
        test = tests[spec.name]
        cal = panda.generate_panda_datasets(spec, num_datasets, seed=1, progress=True)
        for std in NOISES:
            for sensor in SENSORS:
                # (at least 20 calibration estimates: the conformal step's rank needs 19
                # at level 0.95)
                cal_copies = max(copies, -(-20 // num_datasets))
                cal_data = readings(cal, sensor, std, cal_copies, 5000)
                test_data = readings(test, sensor, std, copies, 1000)
                jt = sensor == "joint torque"
                if jt:  # the reading scale, chosen on calibration
                    scores = {}
                    for s in SCALES:
                        model = panda.panda_models(spec, reading_scale=s)[0]
                        r = estimator(model, "Ours", False)(
                            *cal_data[:2], generator=torch.Generator().manual_seed(3))
                        scores[s] = score(r.xi.detach(), cal_data[2])
                    scale = min(scores, key=scores.get)
                else:
                    scale = None
                models = {
                    "plain": panda.panda_models(spec, reading_scale=scale or 1.0)[0 if jt else 1],
                    "prior": panda.panda_models(spec, reading_scale=scale or 1.0,
                                                terms=[prior_term(std, scale)])[0 if jt else 1]}
                for method in METHODS:
                    model = models["prior" if method == "Ours+prior" else "plain"]
                    est = estimator(model, method)
                    r = est(*cal_data[:2], generator=torch.Generator().manual_seed(4))
                    calib = calibrate_covariance(r.xi.detach() - cal_data[2], r.covariance)
                    if method != "PF50":
                        est = estimator(model, method, calib)
                    frames, gamma, truth = test_data
                    r = est(frames, gamma, generator=torch.Generator().manual_seed(5))
                    e = r.xi.detach() - truth
                    times = []
                    for i in range(min(TIMED, len(truth))):
                        t0 = time.perf_counter()
                        est(frames[i], gamma[i], generator=torch.Generator().manual_seed(6 + i))
                        times.append(time.perf_counter() - t0)
                    pos, rot = errors(r.xi.detach(), truth)
                    raw = r.covariance if method == "PF50" else None
                    if method != "PF50":  # the Laplace covariance, before the calibration
                        inv = 1.0 / calib.scale
                        raw = inv * r.covariance - calib.model_error
                    rows.append(dict(
                        shape=spec.name, sensor=sensor, noise=std, method=method,
                        pos_err_mm=1e3 * float(pos.median()),
                        rot_err_deg=math.degrees(float(rot.median())),
                        ape=float((-pos.log()).mean()), are=float((-rot.log()).mean()),
                        at_ms=1e3 * float(np.median(times)),
                        coverage68=coverage(e, r.covariance, 0.68),
                        coverage95=coverage(e, r.covariance, 0.95)))
                    extra.append(dict(shape=spec.name, sensor=sensor, noise=std, method=method,
                                      reading_scale=scale, raw68=coverage(e, raw, 0.68),
                                      raw95=coverage(e, raw, 0.95),
                                      converged=float(r.converged.double().mean())))
                    d2s[spec.name, std, sensor, method] = mahalanobis2(e, r.covariance).numpy()
                    bar.update(1)
    bar.close()
    return rows, extra, d2s


def noise_free(pegs, tests):
    """Median errors of Ours on the test splits' noise-free readings (``tests``: each
    peg's :func:`evaluation_split`, by name): what the model itself biases."""
    rows = []
    prior, bounds = pih.offset_prior()
    for spec in pegs:
        test = tests[spec.name]
        cases = [("joint torque", s) for s in SCALES] + [("wrist F/T", None)]
        for sensor, scale in cases:
            jt = sensor == "joint torque"
            model = panda.panda_models(spec, reading_scale=scale or 1.0)[0 if jt else 1]
            frames, gamma, truth = readings(test, sensor, 0.0, 1, 0)
            for continuation in (True, False):
                kw = {} if continuation else {"sharpen": ()}
                r = tg.make_estimator(model, prior, bounds=bounds, **kw)(
                    frames, gamma, generator=torch.Generator().manual_seed(5))
                pos, rot = errors(r.xi.detach(), truth)
                rows.append(dict(shape=spec.name, sensor=sensor, reading_scale=scale or 1.0,
                                 continuation="yes" if continuation else "no",
                                 pos_err_mm=1e3 * float(pos.median()),
                                 rot_err_deg=math.degrees(float(rot.median())),
                                 converged=float(r.converged.double().mean())))
    return rows


def figure(d2s, path):
    keys = sorted({(s, n) for s, n, _, _ in d2s})
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.4), squeeze=False)
    colours = {"Ours": "tab:blue", "Ours+prior": "tab:green", "PF50": "tab:orange"}
    styles = {(s, m): (colours[m], "-" if s == "joint torque" else ":")
              for s in SENSORS for m in METHODS}
    for ax, (shape, noise) in zip(axes[0], keys):
        for (sensor, method), (colour, ls) in styles.items():
            coverage_curve(ax, d2s[shape, noise, sensor, method], 3, ls, color=colour,
                           label=f"{method}, {sensor}")
        ax.plot([0, 1], [0, 1], "k-", lw=0.6, label="nominal")
        ax.set_title(f"{shape}, noise {noise}", fontsize=9)
        ax.set_xlabel("chi2(3) cdf of d^2 (normalised error)")
        ax.set_ylabel("fraction of test estimates")
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="rect peg, 3 datasets, 2 draws (CI)")
    ap.add_argument("--datasets", type=int, default=None)
    ap.add_argument("--copies", type=int, default=None)
    ap.add_argument("--out", default=OUT)
    ap.add_argument("--noise-free-only", action="store_true",
                    help="only the noise-free table (the model's own bias)")
    args = ap.parse_args(argv)
    n = args.datasets or (3 if args.quick else 20)
    k = args.copies or (2 if args.quick else 3)
    pegs = (pih.rect_peg(),) if args.quick else (pih.rect_peg(), pih.hex_peg())
    name = "joint_torque" + ("_quick" if args.quick else "")
    torch.set_num_threads(1)
    tests = {spec.name: evaluation_split(spec, n) for spec in pegs}
    bias = noise_free(pegs, tests)
    write_results(args.out, name + "_noise_free", bias,
                  [("shape", "shape", "s"), ("sensor", "sensor", "s"),
                   ("reading scale (m)", "reading_scale", "g"),
                   ("continuation", "continuation", "s"),
                   ("median pos. err. (mm)", "pos_err_mm", ".3f"),
                   ("median rot. err. (deg)", "rot_err_deg", ".3f"),
                   ("converged", "converged", ".2f")],
                  preamble=f"Simulated Panda, the {n} test datasets' noise-free readings "
                           "(seed 0): the model's own bias. Ours, 3 starts; continuation: "
                           "the estimator's default sharpening stages, or none "
                           "(sharpen=()). 1 thread.")
    for r in bias:
        print(f"noise-free {r['shape']:4s} {r['sensor']:12s} s = {r['reading_scale']:<4g} "
              f"continuation {r['continuation']:3s}: {r['pos_err_mm']:.3f} mm "
              f"{r['rot_err_deg']:.3f} deg")
    if args.noise_free_only:
        return bias
    rows, extra, d2s = run(pegs, n, k, tests)
    notes = "; ".join(f"{e['shape']} {e['sensor']} {e['noise']} {e['method']}: "
                      + (f"reading scale {e['reading_scale']} m, " if e['reading_scale'] else "")
                      + f"uncalibrated coverage {e['raw68']:.2f}/{e['raw95']:.2f}, converged "
                        f"{e['converged']:.2f}" for e in extra)
    write_results(args.out, name, rows,
                  [("shape", "shape", "s"), ("sensor", "sensor", "s"), ("noise", "noise", "g"),
                   ("method", "method", "s"), ("pos_err_mm", "pos_err_mm", ".2f"),
                   ("rot_err_deg", "rot_err_deg", ".2f"), ("ape", "ape", ".2f"),
                   ("are", "are", ".2f"), ("at_ms", "at_ms", ".1f"),
                   ("coverage68", "coverage68", ".2f"), ("coverage95", "coverage95", ".2f")],
                  preamble=f"Simulated Panda, {n} test datasets x {k} noise draws per peg "
                           "(seed 0); reading scale and covariance calibration fitted on a "
                           f"calibration split (seed 1, {n} x {k}). Errors are test medians; "
                           "coverage: Ours calibrated, PF50 its particle covariance. 1 thread."
                           f"\n\nPer row: {notes}.")
    figure(d2s, os.path.join(args.out, name + ".png"))
    for r, e in zip(rows, extra):
        print(f"{r['shape']:4s} {r['sensor']:12s} {r['noise']:<4g} {r['method']}: "
              f"{r['pos_err_mm']:.2f} mm {r['rot_err_deg']:.2f} deg, {r['at_ms']:.1f} ms, "
              f"coverage {r['coverage68']:.2f}/{r['coverage95']:.2f} (uncalibrated "
              f"{e['raw68']:.2f}/{e['raw95']:.2f})")
    return rows


if __name__ == "__main__":
    main()

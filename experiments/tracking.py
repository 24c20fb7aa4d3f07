"""Tracking a slipping grasp at sensor rate.

MuJoCo runs the peg study's three touches in one go with a grasp that slips
(``torchgpe.datasets.slip``: the grasp offset is three jointed, frictional degrees of
freedom, so presses and scrubs move the peg in the hand). The wrist F/T sensor is sampled
at 100 Hz and 500 Hz, with Gaussian noise of 0.05 (N, N m). The true initial offset is
drawn from the Table I prior (uniform over 3 mm and 3 deg), which is also every tracker's
initial belief (its mean and covariance).

The trackers update on in-contact samples (a sensed force above 2 N) and hold their
belief in between, where the readings say nothing about the grasp and it does not slip.

* **Ours (tracker)**: ``GaussNewtonTracker``, one LM start warm-started at the last
  estimate, the motion prior from the last posterior plus a random walk (0.1 mm, 0.1 mm,
  0.1 deg per 10 ms), on the whitened nominal model (compiled path). The whitening's
  reading std is chosen per peg on a validation sequence (seed 1) from 0.05 (the sensor's
  noise), 0.2, 0.5 and 1: a touch repeats the model's mismatch in each of its ~100
  samples, which the sensor's own noise would count as 100 independent pieces of
  evidence.
* **Ours (from scratch)**: the Table I estimator (3 starts from the prior, no motion prior)
  at every in-contact sample, on the current sample and the latest in-contact sample of
  each earlier touch (a touch: a run of samples with a sensed force above 2 N); out of
  contact the last estimate stands.
* **PF tracker**: ``ParticleFilterTracker``, 200 particles, the same random walk and model.

Errors are medians over the samples after the first touch; ``update_ms`` is the median
wall time of one in-contact update (1 thread; ``update_p95_ms`` its 95th percentile),
against the sensor period.

    python experiments/tracking.py            # rect and hex, 100 and 500 Hz (about 8 min)
    python experiments/tracking.py --quick    # CI: rect, 100 Hz, the first touch only

Writes experiments/results/tracking.{csv,md,png}.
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
from torchgpe.datasets import peg_in_hole as pih  # noqa: E402
from torchgpe.datasets import slip  # noqa: E402
from torchgpe.applications import (GaussNewtonTracker, ParticleFilterTracker,  # noqa: E402
                                   whitened_model)

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _results import write_results  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results")
NOISE = 0.05
MODEL_STDS = (0.05, 0.2, 0.5, 1.0)  # candidates for the trackers' reading std
WALK_PER_10MS = torch.tensor([1e-4, 1e-4, math.radians(0.1)], dtype=torch.float64)
CONTACT_N = 2.0


def touches(gamma):
    """Touch index per sample (-1: no contact), from the sensed force."""
    on = gamma[:, :3].norm(dim=-1) > CONTACT_N
    idx, k, prev = torch.full((len(on),), -1, dtype=torch.int64), -1, False
    for i, c in enumerate(on.tolist()):
        if c and not prev:
            k += 1
        if c:
            idx[i] = k
        prev = c
    return idx


def sequence(spec, rate, seed, quick):
    gen = torch.Generator().manual_seed(seed)
    xi0 = pih.sample_offsets(1, gen)[0]
    seq = slip.simulate_slip_sequence(spec, xi0.numpy(), rate=rate)
    if quick:  # the first touch only
        keep = seq.t < 3.0
        seq = slip.SlipSequence(seq.t[keep], seq.gripper_poses[keep], seq.gamma[keep],
                                seq.xi[keep], seq.in_contact[keep], rate)
    return seq, seq.noisy_gamma(NOISE, torch.Generator().manual_seed(seed + 1))


def belief(rate):
    # bounds three times the initial prior's support: the grasp slips beyond it
    prior, bounds = pih.offset_prior(bounds_factor=3.0)
    cov0 = torch.diag(((prior.high - prior.low) ** 2 / 12.0))
    Q = torch.diag((WALK_PER_10MS * math.sqrt(100.0 / rate)) ** 2)
    return cov0, Q, bounds


def gated(tracker, seq, gamma, touch):
    """Estimates (S, 3) and in-contact update times of ``tracker`` over a sequence."""
    est, times = [], []
    for i in range(len(seq.t)):
        t0 = time.perf_counter()
        if touch[i] >= 0:
            xi = tracker(seq.gripper_poses[i:i + 1], gamma[i:i + 1]).xi
            times.append(time.perf_counter() - t0)
        else:  # out of contact: no information on the grasp, and no slip
            tracker.predict()
            xi = tracker.xi
        est.append(xi.detach())
    return torch.stack(est), times


def from_scratch(estimator, seq, gamma, touch):
    """The Table I estimator at every in-contact sample, on the latest in-contact sample
    of every touch so far; out of contact the last estimate stands."""
    est, times, last_of_touch = [], [], {}
    for i in range(len(seq.t)):
        k = int(touch[i])
        if k >= 0:
            t0 = time.perf_counter()
            last_of_touch[k] = i
            rows = [last_of_touch[j] for j in sorted(last_of_touch)]
            xi = estimator(seq.gripper_poses[rows], gamma[rows],
                           generator=torch.Generator().manual_seed(i)).xi.detach()
            times.append(time.perf_counter() - t0)
        else:
            xi = est[-1] if est else torch.zeros(3, dtype=torch.float64)
        est.append(xi)
    return torch.stack(est), times


def select_model_std(spec, quick):
    """The trackers' reading std, chosen on a validation sequence (seed 1, 100 Hz) by
    the GN tracker's median error (mm + deg)."""
    seq, gamma = sequence(spec, 100.0, 1, quick)
    touch = touches(gamma)
    first = int((touch >= 0).nonzero()[0])
    cov0, Q, bounds = belief(100.0)
    model = pih.nominal_model(spec)
    scores = {}
    for s in MODEL_STDS:
        tr = GaussNewtonTracker(whitened_model(model, s), torch.zeros(3, dtype=torch.float64),
                                cov0, Q, bounds=bounds)
        est, _ = gated(tr, seq, gamma, touch)
        pos = (est[first:, :2] - seq.xi[first:, :2]).norm(dim=-1)
        rot = (est[first:, 2] - seq.xi[first:, 2]).abs()
        scores[s] = 1e3 * float(pos.median()) + math.degrees(float(rot.median()))
    return min(scores, key=scores.get), scores


def run_scenario(spec, rate, seed, quick, bar, model_std=NOISE):
    seq, gamma = sequence(spec, rate, seed, quick)
    model = pih.nominal_model(spec)
    wmodel = whitened_model(model, model_std)
    prior, _ = pih.offset_prior()
    cov0, Q, bounds = belief(rate)
    touch = touches(gamma)
    first = int((touch >= 0).nonzero()[0])
    trackers = {
        "Ours (tracker)": GaussNewtonTracker(wmodel, torch.zeros(3, dtype=torch.float64), cov0,
                                             Q, bounds=bounds),
        "PF tracker": ParticleFilterTracker(wmodel, torch.zeros(3, dtype=torch.float64), cov0,
                                            Q, num_particles=200,
                                            generator=torch.Generator().manual_seed(seed + 2)),
    }
    scratch = tg.make_estimator(model, prior, bounds=bounds)
    out = {}
    for name in list(trackers) + ["Ours (from scratch)"]:
        if name in trackers:
            est, times = gated(trackers[name], seq, gamma, touch)
        else:
            est, times = from_scratch(scratch, seq, gamma, touch)
        pos = (est[:, :2] - seq.xi[:, :2]).norm(dim=-1)
        rot = (est[:, 2] - seq.xi[:, 2]).abs()
        out[name] = (est, pos, rot, np.asarray(times))
        bar.update(1)
    return seq, first, out


def figure(curves, path):
    fig, axes = plt.subplots(2, len(curves), figsize=(4.6 * len(curves), 5.6), squeeze=False)
    colours = {"Ours (tracker)": "tab:blue", "Ours (from scratch)": "tab:green",
               "PF tracker": "tab:orange"}
    for col, (label, (seq, first, out)) in enumerate(curves.items()):
        t = seq.t.numpy()
        for row, (idx, unit) in enumerate(((1, "position error (mm)"), (2, "angle error (deg)"))):
            ax = axes[row, col]
            for name, vals in out.items():
                v = vals[idx].numpy() * (1e3 if idx == 1 else 180 / math.pi)
                ax.plot(t, v, color=colours[name], lw=0.9, label=name)
            ax.fill_between(t, 0, 1, where=seq.in_contact.numpy(), color="0.9",
                            transform=ax.get_xaxis_transform(), label="in contact")
            ax.set_yscale("log")
            ax.set_xlabel("time (s)")
            ax.set_ylabel(unit)
            if row == 0:
                ax.set_title(label, fontsize=9)
            ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="rect, 100 Hz, first touch (CI)")
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cases = [(pih.rect_peg(), 100.0)] if args.quick else [
        (pih.rect_peg(), 100.0), (pih.rect_peg(), 500.0), (pih.hex_peg(), 100.0),
        (pih.hex_peg(), 500.0)]
    rows, curves, chosen = [], {}, {}
    for spec, _ in cases:
        if spec.name not in chosen:
            chosen[spec.name] = select_model_std(spec, args.quick)
    bar = tqdm(total=3 * len(cases), desc="tracking", unit="method")
    for spec, rate in cases:
        seq, first, out = run_scenario(spec, rate, 0, args.quick, bar,
                                       model_std=chosen[spec.name][0])
        label = f"{spec.name} peg slip, {rate:.0f} Hz"
        curves[label] = (seq, first, out)
        for name, (est, pos, rot, times) in out.items():
            rows.append(dict(scenario=f"{spec.name} peg slip", method=name, rate_hz=rate,
                             pos_err_mm=1e3 * float(pos[first:].median()),
                             rot_err_deg=math.degrees(float(rot[first:].median())),
                             update_ms=1e3 * float(np.median(times)),
                             update_p95_ms=1e3 * float(np.percentile(times, 95))))
    bar.close()
    name = "tracking" + ("_quick" if args.quick else "")
    write_results(args.out, name, rows,
                  [("scenario", "scenario", "s"), ("method", "method", "s"),
                   ("rate_hz", "rate_hz", ".0f"), ("pos_err_mm", "pos_err_mm", ".2f"),
                   ("rot_err_deg", "rot_err_deg", ".2f"), ("update_ms", "update_ms", ".2f"),
                   ("update_p95_ms", "update_p95_ms", ".2f")],
                  preamble="Tracking a slipping grasp (MuJoCo), F/T noise 0.05; the trackers' "
                           "reading std chosen on a validation sequence (seed 1): "
                           + ", ".join(f"{k} {v[0]:g} (scores {', '.join(f'{s:g}: {x:.2f}' for s, x in v[1].items())})"
                                       for k, v in chosen.items()) + ". Errors: "
                           "medians over the samples after the first touch. update_ms: "
                           "median time of one in-contact update (p95: its 95th percentile), "
                           "1 thread (the sensor period is "
                           "10 ms at 100 Hz, 2 ms at 500 Hz).")
    figure(curves, os.path.join(args.out, name + ".png"))
    for r in rows:
        print(f"{r['scenario']} {r['rate_hz']:.0f} Hz {r['method']:20s}: {r['pos_err_mm']:.2f} mm "
              f"{r['rot_err_deg']:.2f} deg, update {r['update_ms']:.2f} ms (p95 "
              f"{r['update_p95_ms']:.2f}) "
              f"(period {1e3 / r['rate_hz']:.1f} ms)")
    return rows


if __name__ == "__main__":
    main()

"""External contact localisation from a simulated Panda's joint torques.

A post (a 6 x 4 x 20 cm box) stands at an unknown planar pose, uniform in +-5 cm and
+-30 deg about its nominal pose. The arm's hand touches it ``k`` times (k = 1-3: from the
front, then from either side), each a guarded move planned from the nominal pose only,
until the external force estimated from the joint torques passes 15 N
(``torchgpe.datasets.localisation``). Gaussian noise of 0.05 or 0.2 N m is added to the 7
torques per contact.

* **Ours**: eq. 11 over the post's pose ``(dx, dy, dyaw)``, the post the uncertain
  "object" and the hand's hull the "environment" (``LinkContactJointTorqueSensor``), with
  the prior (uniform) as a Gaussian ``PriorTerm`` of its mean and standard deviation (in
  the readings' units), 10 starts.
* **CPF**: the contact particle filter (Manuelli & Tedrake 2016) localises each contact
  point on the hand's hull (400 particles, 4 resampling rounds, a friction-cone QP per
  particle), then the pose that puts the points on the post's surface, under the same
  prior (``fit_planar_pose_to_points``, 3 starts).

Columns: median post position and yaw errors (yaw modulo the post's 180 deg symmetry),
median contact-point error against MuJoCo's centres of pressure, and the median time per
estimate (all of its contacts, 1 thread).

**The information bound** (``contact_localisation_bound``): what the readings and the prior
allow at all. At each trial's true pose, the readings' Fisher information (the model's
whitened residual Jacobian there, the contact forces profiled out as the estimator fits
them) plus the prior's, inverted: the error covariance of an efficient estimator. The
table gives the median position and yaw errors of draws from it (2000 per trial), to set
beside the estimators' medians.

    python experiments/contact_localisation.py              # 30 trials (about 6 min)
    python experiments/contact_localisation.py --bound-only # the bound alone (about 2 min)
    python experiments/contact_localisation.py --quick      # CI: 3 trials

Writes experiments/results/contact_localisation.{csv,md,png} and
contact_localisation_bound.{csv,md}.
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
from torchgpe.datasets import localisation as loc  # noqa: E402
from torchgpe.datasets.panda import panda_chain  # noqa: E402
from torchgpe.applications import ContactParticleFilter, fit_planar_pose_to_points  # noqa: E402
from torchgpe.estimation import model_jacobian  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _results import write_results  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results")
NOISES = (0.05, 0.2)
CONTACTS = (1, 2, 3)


def pose_errors(xi, truth):
    pos = (xi[:, :2] - truth[:, :2]).norm(dim=-1)
    dyaw = torch.remainder(xi[:, 2] - truth[:, 2] + math.pi / 2, math.pi) - math.pi / 2
    return pos, dyaw.abs()


def prior_std():
    prior, _ = loc.post_prior()
    return prior.high / math.sqrt(3.0)


def ours_contact_points(model, xi, q):
    """World contact points (N, k, 3) of the model at ``xi (N, 3)``."""
    with torch.no_grad():
        sensor = model.sensor
        X = tg.pose_compose(sensor.frame_pose(q),
                            model.parameterization(xi).unsqueeze(-2).expand(q.shape[:-1] + (7,)))
        r = tg.growth_distance(model.object_geometry, X, model.environment_geometry,
                               model.environment_pose)
        return tg.pose_apply(sensor.link_pose(q), r.point.reshape(q.shape[:-1] + (3,)))


def localisation_model(spec, noise: float):
    """The estimator's model at reading noise ``noise``: the prior as a Gaussian term in
    the readings' units."""
    return loc.localisation_model(spec, terms=[tg.PriorTerm(
        torch.zeros(3, dtype=torch.float64), std=prior_std() / noise)])


def information_bound(spec, data, num_trials: int, draws: int = 2000, seed: int = 0):
    """Rows of the information bound (module docstring) per noise and contact count."""
    gen = torch.Generator().manual_seed(seed)
    rows = []
    for noise in NOISES:
        model = localisation_model(spec, noise)
        for k in CONTACTS:
            pos, rot = [], []
            for i in range(num_trials):
                # every row (readings, penetrations, the prior's) is in reading units
                _, J = model_jacobian(model, data.xi[i], data.q[i, :k], data.gamma[i, :k])
                cov = torch.linalg.inv(J.T @ J) * noise ** 2
                e = torch.randn(draws, 3, generator=gen, dtype=torch.float64) @ \
                    torch.linalg.cholesky(0.5 * (cov + cov.T)).T
                pos.append(e[:, :2].norm(dim=-1))
                rot.append(e[:, 2].abs())
            rows.append(dict(object="box post", noise=noise, contacts=k,
                             method="information bound",
                             pos_err_mm=1e3 * float(torch.cat(pos).median()),
                             rot_err_deg=math.degrees(float(torch.cat(rot).median()))))
    return rows


def run(num_trials: int, seed: int = 0, data=None):
    torch.set_num_threads(1)
    spec = loc.PostSpec()
    if data is None:
        data = loc.generate_localisation_datasets(spec, num_trials, 3, seed=seed,
                                                  progress=True)
    prior, bounds = loc.post_prior()
    std_xi = prior_std()
    chain = panda_chain()
    hand_pose = torch.tensor(loc.HAND_CENTRE + (1.0, 0.0, 0.0, 0.0), dtype=torch.float64)
    post = tg.SupportGeometry.fit_polytope(torch.as_tensor(spec.vertices()), 60.0)
    yaw = math.radians(20.0)
    fit_starts = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, yaw], [0.0, 0.0, -yaw]],
                              dtype=torch.float64)
    rows, traces = [], {}
    bar = tqdm(total=len(NOISES) * len(CONTACTS) * 2, desc="localisation", unit="row")
    for noise in NOISES:
        gamma = data.noisy_gamma(noise, torch.Generator().manual_seed(seed + 11))
        model = localisation_model(spec, noise)
        ours = tg.make_estimator(model, prior, bounds=bounds, num_starts=10)
        cpf = ContactParticleFilter(chain, "tool", loc.hand_geometry(), surface_pose=hand_pose,
                                    friction=spec.friction, noise_std=noise)
        for k in CONTACTS:
            q, g, true_pts = data.q[:, :k], gamma[:, :k], data.contact_point[:, :k]
            for method in ("Ours", "CPF"):
                xi, pts, times = [], [], []
                for i in range(num_trials):
                    gen = torch.Generator().manual_seed(100 + i)
                    t0 = time.perf_counter()
                    if method == "Ours":
                        r = ours(q[i], g[i], generator=gen)
                        x = r.xi.detach()
                        times.append(time.perf_counter() - t0)
                        p = ours_contact_points(model, x.unsqueeze(0), q[i].unsqueeze(0))[0]
                    else:
                        c = cpf(q[i], g[i], generator=gen)
                        x = fit_planar_pose_to_points(c.point.unsqueeze(0), post,
                                                      spec.parameterization(), std_xi,
                                                      starts=fit_starts, bounds=bounds)[0]
                        times.append(time.perf_counter() - t0)
                        p = c.point
                    xi.append(x)
                    pts.append(p)
                xi, pts = torch.stack(xi), torch.stack(pts)
                pos, rot = pose_errors(xi, data.xi)
                cerr = (pts - true_pts).norm(dim=-1)
                rows.append(dict(object="box post", noise=noise, contacts=k, method=method,
                                 pos_err_mm=1e3 * float(pos.median()),
                                 rot_err_deg=math.degrees(float(rot.median())),
                                 contact_err_mm=1e3 * float(cerr.median()),
                                 at_ms=1e3 * float(np.median(times))))
                traces[noise, k, method] = (1e3 * pos.numpy(), np.degrees(rot.numpy()))
                bar.update(1)
    bar.close()
    return rows, traces


def figure(traces, path):
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, (idx, label) in zip(axes, ((0, "position error (mm)"), (1, "yaw error (deg)"))):
        width = 0.18
        for j, (noise, method) in enumerate([(n, m) for n in NOISES for m in ("Ours", "CPF")]):
            med = [float(np.median(traces[noise, k, method][idx])) for k in CONTACTS]
            ax.bar(np.arange(len(CONTACTS)) + (j - 1.5) * width, med, width,
                   label=f"{method}, {noise} N m")
        ax.set_xticks(range(len(CONTACTS)), [f"{k} contact{'s' if k > 1 else ''}"
                                             for k in CONTACTS])
        ax.set_yscale("log")
        ax.set_ylabel("median " + label)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 trials (CI)")
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--bound-only", action="store_true",
                    help="the information bound alone (no estimators)")
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args(argv)
    n = args.trials or (3 if args.quick else 30)
    name = "contact_localisation" + ("_quick" if args.quick else "")
    spec = loc.PostSpec()
    torch.set_num_threads(1)
    data = loc.generate_localisation_datasets(spec, n, 3, seed=0, progress=True)
    bound = information_bound(spec, data, n)
    write_results(args.out, name + "_bound", bound,
                  [("object", "object", "s"), ("noise", "noise", "g"),
                   ("contacts", "contacts", "d"), ("method", "method", "s"),
                   ("pos_err_mm", "pos_err_mm", ".2f"), ("rot_err_deg", "rot_err_deg", ".2f")],
                  preamble=f"The information bound of the localisation study ({n} trials, "
                           "the same as the estimators'): at each true pose the readings' "
                           "Fisher information, the forces profiled out, plus the prior's, "
                           "inverted; the median errors of 2000 draws per trial from that "
                           "covariance.")
    for r in bound:
        print(f"noise {r['noise']:<4g} k={r['contacts']} bound: {r['pos_err_mm']:.2f} mm "
              f"{r['rot_err_deg']:.2f} deg")
    if args.bound_only:
        return bound
    rows, traces = run(n, data=data)
    write_results(args.out, name, rows,
                  [("object", "object", "s"), ("noise", "noise", "g"),
                   ("contacts", "contacts", "d"), ("method", "method", "s"),
                   ("pos_err_mm", "pos_err_mm", ".2f"), ("rot_err_deg", "rot_err_deg", ".2f"),
                   ("contact_err_mm", "contact_err_mm", ".2f"), ("at_ms", "at_ms", ".0f")],
                  preamble=f"External contact localisation, simulated Panda, {n} trials "
                           "(post pose uniform in +-5 cm, +-30 deg). Medians; time per "
                           "estimate on 1 thread.")
    figure(traces, os.path.join(args.out, name + ".png"))
    for r in rows:
        print(f"noise {r['noise']:<4g} k={r['contacts']} {r['method']:4s}: {r['pos_err_mm']:.2f} "
              f"mm {r['rot_err_deg']:.2f} deg, contact {r['contact_err_mm']:.2f} mm, "
              f"{r['at_ms']:.0f} ms")
    return rows


if __name__ == "__main__":
    main()

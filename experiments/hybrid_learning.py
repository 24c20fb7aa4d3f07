"""Hybrid learning through the differentiable estimator, on MuJoCo peg-in-hole data.

Three experiments, each against the pure model on a held-out test split. Train, validation
and test splits come from separate seeds (train 1, validation 2, test 0 for the geometry;
3, 4, 5 for the initialiser); nothing is tuned on a test split. Readings carry Table I's
low noise (std 0.001), drawn from seeded streams.

1. Learned geometry. The true peg differs from the nominal model: each half-extent is
   scaled by a factor drawn in [0.9, 1.1] and the hole's clearance drawn in [0.5, 1.5] mm
   (nominal 1 mm), seeded per shape (``torchgpe.datasets.perturbed_peg``). From K
   calibration datasets with known grasp offsets the peg's per-axis scales and ``p`` are
   learned (``torchgpe.geometry.learnable_geometry``) in two ways:
   - ``cost``: Adam on the eq. 11 cost at the known offsets (one model call per step);
   - ``implicit``: Adam on the estimation error ``|xi*(theta) - xi_true|`` (mm and deg),
     through the implicit derivative of the estimate, with adaptive gradient clipping.
   Every 10 steps the model estimates the validation split, and the state with the lowest
   validation error (median mm + median deg) is kept, the start included. Each variant's
   learning rate is chosen per shape from three, by the same validation error at K = 10. Both are then
   used to estimate the test split, against the nominal model and the oracle (the true
   peg's own fitted model).
2. A learned initialiser: an MLP (``LearnedInitializer``) from the readings and gripper
   poses to ``xi``, trained on simulated datasets of the nominal scenes (Table I's pegs),
   then: the MLP alone, Gauss-Newton from 3 prior starts (Table I's estimator),
   Gauss-Newton from the MLP's output (1 start), and PF50; and the MLP (alone, and as the
   start) on experiment 1's perturbed peg, out of its training distribution.
3. End to end: starting from experiment 1's best non-end-to-end model (``cost``, K = 10),
   the geometry and the six reading weights (``learnable_noise``, 10x the learning rate)
   are trained through the estimator on the same K = 10 calibration datasets (the
   learning rate chosen from three on the validation split).

CSV columns: experiment, variant, shape, pos_err_mm, rot_err_deg (test medians),
fail_rate (worse than 2 mm or 1 deg), lm_iters (mean iterations of the returned start),
at_ms (mean time of one estimate alone, 1 thread; the MLP's forward included where used).

    python experiments/hybrid_learning.py            # full: about 10 min on 2 cores
    python experiments/hybrid_learning.py --quick    # CI: a few datasets, a few steps

Writes experiments/results/hybrid_learning.{csv,md}, hybrid_learning_geometry.{csv,md}
and hybrid_learning.png (``_quick`` names in quick mode; ``--out`` another folder).
"""

from __future__ import annotations

import argparse
import copy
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
from torchgpe.applications.learning import (LearnedInitializer, learnable_noise,  # noqa: E402
                                          train_initializer)
from torchgpe.geometry import learnable_geometry, learned_scale  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from _results import write_results  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results")
NOISE = 1e-3  # Table I's low noise
TRUE_SEEDS = {"rect": 11, "hex": 12}
W_ERR = torch.tensor([1e3, 1e3, 180.0 / math.pi], dtype=torch.float64)  # m, m, rad -> mm, deg
FAIL_MM, FAIL_DEG = 2.0, 1.0
# the learning rates are chosen per shape on the validation split, at K = k_e2e, from these
FULL = dict(k_values=(1, 3, 10, 30), k_e2e=10, val=10, test=30, cost_steps=150,
            cost_lrs=(5e-3, 0.02, 0.05), implicit_steps=100, implicit_lrs=(1e-3, 3e-3, 1e-2),
            eval_every=10, init_train=1500, init_val=100, init_test=50, epochs=300,
            e2e_steps=100, e2e_lrs=(3e-4, 1e-3, 3e-3))
QUICK = dict(k_values=(1, 3), k_e2e=3, val=2, test=3, cost_steps=10, cost_lrs=(0.02,),
             implicit_steps=4, implicit_lrs=(3e-3,), eval_every=2, init_train=32, init_val=4,
             init_test=3, epochs=5, e2e_steps=3, e2e_lrs=(1e-3,))


def nominal_spec(shape):
    return pih.rect_peg() if shape == "rect" else pih.hex_peg()


def true_spec(shape):
    """The true peg and hole of the learned-geometry scenes: seeded scales and clearance."""
    g = torch.Generator().manual_seed(TRUE_SEEDS[shape])
    scale = (0.9 + 0.2 * torch.rand(3, generator=g, dtype=torch.float64)).tolist()
    clearance = float(0.5e-3 + 1e-3 * torch.rand((), generator=g, dtype=torch.float64))
    return pih.perturbed_peg(nominal_spec(shape), scale, clearance), scale, clearance


def errors(xi, truth):
    pos = 1e3 * (xi[..., :2] - truth[..., :2]).norm(dim=-1)
    rot = torch.rad2deg((xi[..., 2] - truth[..., 2]).abs())
    return pos, rot


def row(experiment, variant, shape, xi, truth, iters=None, at_ms=float("nan"), **extra):
    pos, rot = errors(xi.detach(), truth)
    return dict(experiment=experiment, variant=variant, shape=shape,
                pos_err_mm=float(pos.median()), rot_err_deg=float(rot.median()),
                fail_rate=float(((pos > FAIL_MM) | (rot > FAIL_DEG)).double().mean()),
                lm_iters=float("nan") if iters is None else float(iters.double().mean()),
                at_ms=at_ms, **extra)


class Split:
    """A dataset split with its seeded noisy readings."""

    def __init__(self, spec, n, seed, progress=True):
        self.data = pih.generate_datasets(spec, n, seed=seed, progress=progress)
        self.fp = self.data.gripper_poses
        self.gamma = self.data.noisy_gamma(NOISE, torch.Generator().manual_seed(100 + seed))
        self.xi = self.data.xi

    def take(self, k):
        s = copy.copy(self)
        s.fp, s.gamma, s.xi = self.fp[:k], self.gamma[:k], self.xi[:k]
        return s


def gn(model, num_starts=3, **kw):
    prior, bounds = pih.offset_prior()
    return tg.make_estimator(model, prior, num_starts=num_starts, bounds=bounds, **kw)


def estimate_all(model, split, seed=0):
    with torch.no_grad():
        return gn(model)(split.fp, split.gamma, generator=torch.Generator().manual_seed(seed))


def estimate_each(est, split, starts=None, init=None, seed=0):
    """Each problem alone (timed): ``(xi, iterations, mean ms)``."""
    xs, its, times = [], [], []
    with torch.no_grad():
        for i in range(split.xi.shape[0]):
            t0 = time.perf_counter()
            if init is not None:
                start = init.starts(split.fp[i], split.gamma[i])
                r = est(split.fp[i], split.gamma[i], initial_xi=start)
            else:
                r = est(split.fp[i], split.gamma[i],
                        generator=torch.Generator().manual_seed(seed + i))
            times.append(time.perf_counter() - t0)
            xs.append(r.xi)
            its.append(r.iterations)
    return torch.stack(xs), torch.stack(its), 1e3 * float(np.mean(times))


def val_error(model, split):
    pos, rot = errors(estimate_all(model, split).xi, split.xi)
    return float(pos.median()), float(rot.median())


# ---------------------------------------------------------------- experiment 1: geometry
def learnable_model(spec):
    model = pih.nominal_model(spec)
    learnable_geometry(model.object_geometry.pieces[0], vertices="axis", p=True)
    return model


class Checkpoint:
    """Keeps the model state of the evaluation with the lowest validation error (median
    position error in mm plus median rotation error in deg); step 0, the start, included."""

    def __init__(self, model, val):
        self.model, self.val, self.curve = model, val, []
        self.best, self.state = math.inf, None

    def __call__(self, step):
        pos, rot = val_error(self.model, self.val)
        self.curve.append((step, pos, rot))
        if pos + rot < self.best:
            self.best = pos + rot
            self.state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}

    def steps(self, steps: int, every: int):
        """Yield the training steps ``0 .. steps - 1``, evaluating before every
        ``every``-th and after the last."""
        for step in range(steps):
            if step % every == 0:
                self(step)
            yield step
        self(steps)

    def restore(self):
        """Load the best state; returns this checkpoint (``curve``, ``best``)."""
        self.model.load_state_dict(self.state)
        return self


def fit_cost(model, train, val, steps, lr, eval_every):
    """Adam on the mean eq. 11 cost at the known offsets."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    check = Checkpoint(model, val)
    for _ in check.steps(steps, eval_every):
        opt.zero_grad()
        loss = model(train.xi, train.fp, train.gamma).cost.mean()
        loss.backward()
        opt.step()
    return check.restore()


def estimation_loss(est, model, train):
    """Mean of sqrt(|W (xi* - xi_true)|^2 + eps) over the problems, through xi*; xi* from
    a fresh 3-start estimate, then one differentiable warm-started solve."""
    with torch.no_grad():
        start = estimate_all(model, train).xi
    res = est(train.fp, train.gamma, initial_xi=start.unsqueeze(-2))
    e2 = (((res.xi - train.xi) * W_ERR) ** 2).sum(-1)
    return (e2 + 1e-4).sqrt().mean()


def fit_implicit(model, train, val, steps, lr, eval_every, params=None):
    """Adam (cosine decay) on the estimation error, through the implicit derivative.

    A gradient longer than 3x the median of the last 10 is clipped to that: near a
    geometry where one problem's optimum switches contacts, its ``d xi*/d theta`` is
    briefly thousands of times the others' (measured: 3000x the median of 30 problems),
    and one such step inflated Adam's second moments until it stalled (rect, K = 30).
    """
    est = gn(model, num_starts=1)
    opt = torch.optim.Adam(model.parameters() if params is None else params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(steps, 1), eta_min=lr / 100)
    check = Checkpoint(model, val)
    learned = [q for q in model.parameters() if q.requires_grad]
    norms = []
    for _ in check.steps(steps, eval_every):
        opt.zero_grad()
        estimation_loss(est, model, train).backward()
        norms.append(float(torch.cat([q.grad.flatten() for q in learned]).norm()))
        limit = 3.0 * float(np.median(norms[-10:]))
        if norms[-1] > limit:
            torch.nn.utils.clip_grad_norm_(learned, limit)
        opt.step()
        sched.step()
    return check.restore()


def geometry_summary(model):
    peg = model.object_geometry.pieces[0]
    return learned_scale(peg).tolist(), float(peg.p.detach())


def run_geometry(shape, cfg, rows, geo_rows, lr_rows, curves, models):
    spec, scale, clearance = true_spec(shape)
    kmax = max(cfg["k_values"])
    train = Split(spec, kmax, seed=1)
    val = Split(spec, cfg["val"], seed=2)
    test = Split(spec, cfg["test"], seed=0)
    nominal = nominal_spec(shape)

    def test_row(variant, model, **extra):
        estimate_each(gn(model), test.take(1), seed=900)  # warm-up, not timed
        xi, its, ms = estimate_each(gn(model), test)
        rows.append(row("geometry", variant, shape, xi, test.xi, its, ms, **extra))

    test_row("nominal model", pih.nominal_model(nominal))
    test_row("oracle (true peg's model)", pih.nominal_model(spec))
    geo_rows.append(dict(shape=shape, variant="truth", K=0, lr=float("nan"), scale_x=scale[0],
                         scale_y=scale[1], scale_z=scale[2], p=float("nan"),
                         clearance_mm=1e3 * clearance, fit_s=0.0))
    def fit(variant, k, lr):
        model = learnable_model(nominal)
        t0 = time.perf_counter()
        if variant == "cost":
            check = fit_cost(model, train.take(k), val, cfg["cost_steps"], lr,
                             cfg["eval_every"])
        else:
            check = fit_implicit(model, train.take(k), val, cfg["implicit_steps"], lr,
                                 cfg["eval_every"])
        return model, check, time.perf_counter() - t0

    k_sel = cfg["k_e2e"]
    for variant in ("cost", "implicit"):
        tried = {lr: fit(variant, k_sel, lr) for lr in cfg[f"{variant}_lrs"]}
        lr = select_lr(shape, variant, k_sel, tried, lr_rows)
        for k in cfg["k_values"]:
            model, check, fit_s = tried[lr] if k == k_sel else fit(variant, k, lr)
            (sx, sy, sz), p = geometry_summary(model)
            geo_rows.append(dict(shape=shape, variant=variant, K=k, lr=lr, scale_x=sx,
                                 scale_y=sy, scale_z=sz, p=p, clearance_mm=float("nan"),
                                 fit_s=fit_s))
            curves[(shape, variant, k)] = check.curve
            models[(shape, variant, k)] = model
            test_row(f"{variant} K={k}", model)
    return train, val, test


def select_lr(shape, variant, k, tried, lr_rows):
    """The learning rate whose fit has the lowest validation error (never the test's)."""
    for lr, (_, check, _) in tried.items():
        lr_rows.append(dict(shape=shape, variant=variant, K=k, lr=lr,
                            val_mm_plus_deg=check.best))
    return min(tried, key=lambda lr: tried[lr][1].best)


# ---------------------------------------------------------------- experiment 2: initialiser
def run_initializer(shape, cfg, rows, histories, shifted):
    """``shifted``: experiment 1's test split (the perturbed peg), out of the MLP's
    training distribution."""
    spec = nominal_spec(shape)
    train = pih.generate_datasets(spec, cfg["init_train"], seed=3, progress=True)
    val = Split(spec, cfg["init_val"], seed=4)
    test = Split(spec, cfg["init_test"], seed=5)
    prior, bounds = pih.offset_prior()
    torch.manual_seed(3)  # the MLP's initial weights (nn.Linear draws from the global stream)
    init = LearnedInitializer(3, 6, 3, low=prior.low, high=prior.high)
    t0 = time.perf_counter()
    hist = train_initializer(init, train.gripper_poses, train.gamma, train.xi,
                             epochs=cfg["epochs"], noise_std=NOISE,
                             validation=(val.fp, val.gamma, val.xi),
                             generator=torch.Generator().manual_seed(3), progress=True)
    hist["fit_s"] = time.perf_counter() - t0
    histories[shape] = hist
    model = pih.nominal_model(spec)
    # the MLP alone
    times = []
    with torch.no_grad():
        for i in range(test.xi.shape[0]):
            t1 = time.perf_counter()
            init(test.fp[i], test.gamma[i])
            times.append(time.perf_counter() - t1)
        xi_mlp = init(test.fp, test.gamma)
    rows.append(row("initialiser", "MLP alone", shape, xi_mlp, test.xi, None,
                    1e3 * float(np.mean(times))))
    with torch.no_grad():
        xi_shift = init(shifted.fp, shifted.gamma)
    rows.append(row("initialiser", "MLP alone, perturbed peg (out of distribution)", shape,
                    xi_shift, shifted.xi))
    xi, its, ms = estimate_each(gn(model, 1), shifted, init=init)
    rows.append(row("initialiser", "GN from the MLP, perturbed peg (out of distribution)",
                    shape, xi, shifted.xi, its, ms))
    for variant, est, use_init in (
            ("GN, 3 prior starts", gn(model, 3), False),
            ("GN, 1 start from the MLP", gn(model, 1), True),
            ("PF50", tg.make_estimator(model, prior, "particle-filter", num_particles=50,
                                       bounds=bounds), False)):
        warm = Split.take(test, 1)  # warm-up, not timed
        estimate_each(est, warm, init=init if use_init else None, seed=900)
        xi, its, ms = estimate_each(est, test, init=init if use_init else None, seed=2000)
        rows.append(row("initialiser", variant, shape, xi, test.xi,
                        None if variant == "PF50" else its, ms))


# ---------------------------------------------------------------- experiment 3: end to end
def run_end_to_end(shape, cfg, rows, geo_rows, lr_rows, curves, models, splits):
    train, val, test = splits
    k = cfg["k_e2e"]

    def fit(lr):
        model = copy.deepcopy(models[(shape, "cost", k)])  # the best non-end-to-end model
        learnable_noise(model)
        groups = [{"params": list(model.object_geometry.parameters()), "lr": lr},
                  {"params": [model.parametrizations.whitener.original], "lr": 10 * lr}]
        t0 = time.perf_counter()
        check = fit_implicit(model, train.take(k), val, cfg["e2e_steps"], lr,
                             cfg["eval_every"], params=groups)
        return model, check, time.perf_counter() - t0

    tried = {lr: fit(lr) for lr in cfg["e2e_lrs"]}
    lr = select_lr(shape, "end to end", k, tried, lr_rows)
    model, check, fit_s = tried[lr]
    curves[(shape, "e2e", k)] = check.curve
    (sx, sy, sz), p = geometry_summary(model)
    std = torch.exp(model.parametrizations.whitener.original.detach())
    geo_rows.append(dict(shape=shape, variant="end-to-end (geometry + noise)", K=k, lr=lr,
                         scale_x=sx, scale_y=sy, scale_z=sz, p=p, clearance_mm=float("nan"),
                         fit_s=fit_s))
    xi, its, ms = estimate_each(gn(model), test)
    rows.append(row("end-to-end", f"geometry + reading weights, from cost K={k}", shape, xi,
                    test.xi, its, ms))
    return std


# ---------------------------------------------------------------- output
def figure(curves, histories, cfg, path):
    shapes = sorted({s for s, _, _ in curves})
    fig, axes = plt.subplots(1, len(shapes) + 1, figsize=(5 * (len(shapes) + 1), 4))
    k = cfg["k_e2e"]
    for ax, shape in zip(axes, shapes):
        for (s, variant, kk), curve in curves.items():
            if s != shape or kk != k:
                continue
            c = np.array(curve)
            ax.plot(c[:, 0], c[:, 1], "o-", ms=3, label=f"{variant} (K={kk})")
        ax.set_xlabel("training step")
        ax.set_ylabel("validation median position error (mm)")
        ax.set_yscale("log")
        ax.set_title(f"{shape}: learned geometry")
        ax.legend()
    ax = axes[-1]
    for shape, hist in histories.items():
        ax.plot(hist["train"], label=f"{shape} train")
        if hist["validation"]:
            ax.plot(hist["validation"], "--", label=f"{shape} validation")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (prior half-widths^2)")
    ax.set_title("MLP initialiser")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def k_table(rows, cfg):
    lines = ["| shape | K | nominal (mm) | cost (mm) | implicit (mm) | cost / nominal | "
             "implicit / nominal |", "|---|---|---|---|---|---|---|"]
    for shape in ("rect", "hex"):
        by = {r["variant"]: r for r in rows if r["shape"] == shape and
              r["experiment"] == "geometry"}
        if "nominal model" not in by:
            continue
        nom = by["nominal model"]["pos_err_mm"]
        for k in cfg["k_values"]:
            c, i = by[f"cost K={k}"]["pos_err_mm"], by[f"implicit K={k}"]["pos_err_mm"]
            lines.append(f"| {shape} | {k} | {nom:.3f} | {c:.3f} | {i:.3f} | {c / nom:.2f} | "
                         f"{i / nom:.2f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="CI mode: a few datasets and steps")
    ap.add_argument("--shapes", nargs="+", default=["rect", "hex"], choices=["rect", "hex"])
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args()
    out, name = args.out, "hybrid_learning" + ("_quick" if args.quick else "")
    torch.set_num_threads(1)
    cfg = QUICK if args.quick else FULL
    rows, geo_rows, lr_rows = [], [], []
    curves, models, histories, stds = {}, {}, {}, {}
    t_start = time.perf_counter()
    bar = tqdm(total=3 * len(args.shapes), desc="hybrid learning", unit="part")
    for shape in args.shapes:
        splits = run_geometry(shape, cfg, rows, geo_rows, lr_rows, curves, models)
        bar.update(1)
        stds[shape] = run_end_to_end(shape, cfg, rows, geo_rows, lr_rows, curves, models,
                                     splits)
        bar.update(1)
        run_initializer(shape, cfg, rows, histories, splits[2])
        bar.update(1)
    bar.close()
    total_s = time.perf_counter() - t_start
    os.makedirs(out, exist_ok=True)
    mode = "quick (CI) mode" if args.quick else "full mode"
    preamble = (f"Hybrid learning on MuJoCo peg-in-hole data, {mode}, {total_s:.0f} s in all "
                f"(1 thread for torch; data on a process pool). Noise std {NOISE}. Test-split "
                f"medians; fail = worse than {FAIL_MM} mm or {FAIL_DEG} deg; at_ms = one "
                "estimate alone.")
    cols = [("experiment", "experiment", "s"), ("variant", "variant", "s"),
            ("shape", "shape", "s"), ("pos err (mm)", "pos_err_mm", ".3f"),
            ("rot err (deg)", "rot_err_deg", ".3f"), ("fail rate", "fail_rate", ".2f"),
            ("LM iters", "lm_iters", ".1f"), ("AT (ms)", "at_ms", ".2f")]
    write_results(out, name, rows, cols, preamble)
    write_results(out, name + "_geometry", geo_rows,
                  [(c, c, f) for c, f in (("shape", "s"), ("variant", "s"), ("K", "d"),
                                          ("lr", "g"), ("scale_x", ".4f"), ("scale_y", ".4f"),
                                          ("scale_z", ".4f"), ("p", ".1f"),
                                          ("clearance_mm", ".3f"), ("fit_s", ".1f"))],
                  "Learned per-axis scales of the peg against the truth (scale about the "
                  "nominal fitted body).")
    with open(os.path.join(out, name + ".md"), "a") as fh:
        fh.write("\n**Learning rates tried, at K = %d** (validation error, median mm + median "
                 "deg, of each fit's best checkpoint; the lowest is used)\n\n"
                 % cfg["k_e2e"])
        fh.write("| shape | variant | lr | validation mm + deg |\n|---|---|---|---|\n")
        for r in lr_rows:
            fh.write(f"| {r['shape']} | {r['variant']} | {r['lr']:g} | "
                     f"{r['val_mm_plus_deg']:.4f} |\n")
        fh.write("\n**Learned geometry: test median position error against K**\n\n")
        fh.write(k_table(rows, cfg) + "\n")
        fh.write("\n**End to end: learned reading standard deviations** (relative; "
                 "force x y z, torque x y z)\n\n")
        for shape, std in stds.items():
            fh.write(f"- {shape}: " + ", ".join(f"{v:.3g}" for v in std.tolist()) + "\n")
    figure(curves, histories, cfg, os.path.join(out, name + ".png"))
    with open(os.path.join(out, name + ".md")) as fh:
        print(fh.read())


if __name__ == "__main__":
    main()

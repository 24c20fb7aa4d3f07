"""Active touch in MuJoCo: touches planned by expected information gain against a fixed
plan and random touches, on the peg-in-hole scene (rect peg), a dish (dinner plate), and
the 6-DoF grasp offset of both pegs, where four fixed touches do not pin the pose.

For each of ``N`` random grasp offsets (reading noise std 0.001; 0.1 in the 6-DoF scenes'
high-noise form) the robot starts from the prior and touches up to 8 times; after each touch the Gauss-Newton
estimator re-estimates from all touches so far, warm-started at the previous estimate
(plus draws of the prior). Strategies:

* **planned**: greedy, :func:`torchgpe.applications.plan_next_touch` over the 64 candidate
  guarded moves (the peg's lowest point over the hole's walls at 16 azimuths, 2 tilts and
  3 turns of the tilt's axis, keeping those tilted by at least 5 deg about the closing
  axis; the dish tilted about 16 horizontal axes by 4 angles) not touched yet, with the
  belief after the previous touch. A touch is not repeated: the plan takes the readings'
  noise as independent, and a repeated touch repeats the model's mismatch exactly, which
  the plan would count as new evidence (with repeats allowed it picked one touch up to six
  times in eight, and its error stopped falling at the mismatch's level);
* **fixed**: the scene's own touch plan (Table I's 3 touches for the peg, the dish's 4),
  then the same plan again at other tilts;
* **random**: uniform from the same candidates, without repeats.

The peg runs twice: with Table I's model (``p = 150``) and a sharper one (``p = 400``).

**The 6-DoF scenes** (``rect6``, ``hexa6``): the peg held at an offset uniform in +-3 mm
and +-3 deg about every axis (``PoseOffset.full``, as ``grasp_offset_6dof.py``, bodies at
``p = 400``, 5 starts), at Table I's high noise (0.1) and at low noise (0.001). The fixed
plan is that experiment's four touches, then again at other tilts; the candidates put the
peg's lowest point over the hole's wall at 16 azimuths (the hole's own outline for the hex
peg). There a fourth strategy runs: **PF50** (50 particles, the same model and prior) given
the fixed plan's touches, the filter baseline of ``grasp_offset_6dof.py``. The target is
1 mm and 1 deg (the planar scenes': 0.3 mm and 0.3 deg); errors are the offset's
translation (mm) and rotation angle (deg).

Readings are modelled with their effective noise ``s``, measured first on a calibration
split (the fixed plan on 8 other offsets: ``s^2 = ||r||^2 / dof`` at the estimates, noise
and model mismatch together, each on the model of the continuation stage its estimate
comes from). The estimate is the MAP one: the prior (its uniform box as a
Gaussian of the same variances) enters as a :class:`~torchgpe.PriorTerm` weighted for
readings of noise ``s``. The belief is that estimate with the Laplace information of the
readings at it, ``J^T J / s^2``, plus the prior's, on the model of its stage (sharper
bodies and cones where the estimator kept them); the plan predicts with that model too.
The plan's predicted force is the median settled force of the screening touches. Candidates are screened once at the nominal grasp:
one whose MuJoCo touch fails, or stops more than 2 mm from the model's predicted stop
(another part of the scene touched first), is left out.

Reported per (shape, strategy, touches k): the median position and rotation errors over
the offsets, and the median planning time of one touch. The final covariances' 95%
coverage is calibrated by leave-one-out (each offset's covariance calibrated, with
:func:`torchgpe.estimation.calibrate_covariance`, on the other offsets' final estimates).

**The bound** (``--bound-only``, the 6-DoF scenes given by ``--scenes``): what the
touches can tell at all, at the true offset and the scene's own noise (not the effective
one): from the prior, each touch's posterior as the planner predicts it, with the belief
centred on the truth, for an oracle (greedy, the plan at the truth) and the fixed plan,
from the readings alone and with where each move stops (the touching pairs' penetration
rows, the estimator's own account of a touch: ``plan_next_touch(stop_evidence=True)``);
the medians of the errors of draws from each posterior (1000 per offset), then over the
offsets.

    python experiments/active_touch.py            # 24 offsets, 8 touches (about 16 min)
    python experiments/active_touch.py --bound-only --scenes rect6_high hexa6_high
    python experiments/active_touch.py --scenes rect6_high hexa6_high   # some scenes only
    python experiments/active_touch.py --quick    # CI: 2 offsets, 3 touches, 8 candidates,
                                                  # the rect peg, the dish, rect6_high

Writes experiments/results/active_touch.{csv,png} and active_touch_summary.{csv,md}
(``--bound-only``: active_touch_bound.{csv,md}).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass, field

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

import torchgpe as tg  # noqa: E402
from torchgpe.applications import plan_next_touch  # noqa: E402
from torchgpe.datasets import dishes  # noqa: E402
from torchgpe.datasets import peg_in_hole as pih  # noqa: E402
from torchgpe.estimation import calibrate_covariance, coverage, model_jacobian  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
sys.path.insert(0, os.path.dirname(__file__))
from _results import write_results  # noqa: E402
from grasp_offset_6dof import errors as offset_errors, four_touches  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results")
NOISE = 0.001
TARGET_MM, TARGET_DEG = 0.3, 0.3
STRATEGIES = ("planned", "fixed", "random")
DOWN = (0.0, 0.0, -1.0)
F64 = torch.float64
PEG_P = (150.0, 400.0)  # the peg model's exponents: Table I's, and a sharper one
LIMIT6 = torch.tensor([3e-3] * 3 + [math.radians(3.0)] * 3, dtype=F64)  # 6-DoF offsets
SCENES = ("peg_p150", "peg_p400", "dish", "rect6_high", "hexa6_high", "rect6_low",
          "hexa6_low")


@dataclass
class Scene:
    """What the loop needs of a scene: its model, prior, candidates and simulator."""

    name: str
    model: object  # the nominal model, readings in their units
    prior: object
    bounds: tuple
    limits: torch.Tensor  # the prior's half-widths (uniform box)
    candidates: list  # Touch
    fixed: list  # Touch, at least max_touches
    simulate: object  # (xi (3,) numpy, touch) -> (gamma (6,), gripper pose (7,)) or None
    start: object  # touch -> (7,) start pose of the move
    offsets: object  # (n, generator) -> (n, 3)
    travel: float
    num_starts: int = 3
    frames: torch.Tensor = field(default=None)
    noise: float = NOISE  # the readings' noise std
    target: tuple = (TARGET_MM, TARGET_DEG)
    strategies: tuple = STRATEGIES
    calibration_touches: int = 3  # the fixed plan's first touches that measure the noise
    errors: object = None  # (estimate (n,), truth (n,)) -> (position mm, rotation deg)


def planar_errors(xi, truth):
    err = (xi - truth).abs()
    return 1e3 * float(err[:2].norm()), math.degrees(float(err[2]))


def _peg_scene(max_touches: int, p: float = PEG_P[0]) -> Scene:
    spec = pih.rect_peg()
    # the tilt about the closing axis must exceed the grasp's rotation (3 deg) well, or a
    # rotation of the grasp tips the touching edge from one corner to the other (a contact
    # the smooth model cannot follow)
    candidates = _wall_candidates(spec, min_closing_tilt=math.radians(5.0))
    fixed = []
    for tilt in (10.0, 14.0, 18.0):  # the Table I plan, then again at other tilts
        fixed += pih.rect_peg(tilt_deg=tilt).touches
    prior, bounds = pih.offset_prior()

    def simulate(xi, touch):
        try:
            g, p, _, _ = pih.simulate_touches(spec, xi, touches=[touch])
        except RuntimeError:  # no contact within the move's travel
            return None
        return g[0], p[0]

    return Scene(f"peg_p{int(p)}", pih.nominal_model(spec, p=p), prior, bounds,
                 pih._offset_limits(pih.MAX_SHIFT, pih.MAX_ANGLE_DEG), candidates,
                 fixed[:max(max_touches, 3)], simulate, lambda t: pih.start_pose(spec, t),
                 pih.sample_offsets, travel=spec.max_travel, errors=planar_errors)


def _wall_candidates(spec, min_closing_tilt: float = 0.0):
    """The peg's lowest point over the hole's wall, 9 mm beyond the opening's edge, at 16
    azimuths (the opening: the peg's outline grown by the clearance), tilted by 10 and 15
    deg towards the wall, the tilt's axis turned by 0 and +-30 deg (towards a corner);
    those tilted by less than ``min_closing_tilt`` (rad) about the closing axis are left
    out."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(np.asarray(spec.peg_vertices)[:, :2])
    normals, offsets = hull.equations[:, :2], -hull.equations[:, 2] + 1e-3
    candidates = []
    for k in range(16):
        phi = 2 * math.pi * k / 16
        u = np.array([math.cos(phi), math.sin(phi)])
        along = normals @ u
        edge = float(np.min(offsets[along > 1e-12] / along[along > 1e-12]))
        tip = (edge + 0.009) * u
        for tilt_deg in (10.0, 15.0):
            for twist_deg in (0.0, 30.0, -30.0):
                t, w = math.radians(tilt_deg), phi + math.radians(twist_deg)
                axis = np.array([-math.sin(w), math.cos(w)])  # lowers the side towards w
                if abs(t * axis[1]) < min_closing_tilt:
                    continue
                candidates.append(pih.Touch(tilt=(t * axis[0], t * axis[1], 0.0),
                                            tip=(float(tip[0]), float(tip[1]), 0.008)))
    return candidates


def _peg6_scene(max_touches: int, shape: str, noise: float, p: float = 400.0) -> Scene:
    """The 6-DoF grasp offset (``PoseOffset.full``) of the rect or hex peg."""

    spec = pih.rect_peg() if shape == "rect" else pih.hex_peg()
    planar = pih.nominal_model(spec, p=p)
    param = tg.PoseOffset.full(planar.parameterization.nominal)
    model = tg.ContactModel(planar.object_geometry, planar.environment_geometry, param,
                            planar.sensor, k1=planar.k1, k2=planar.k2,
                            environment_pose=planar.environment_pose, horizon=planar.horizon)
    fixed = []
    for tilt in (10.0, 14.0, 18.0):  # the 6-DoF experiment's four, then at other tilts
        fixed += four_touches(pih.rect_peg(tilt_deg=tilt) if shape == "rect"
                              else pih.hex_peg(tilt_deg=tilt))
    prior, bounds = tg.offset_prior(LIMIT6)
    sim_param = tg.PoseOffset.full(torch.as_tensor(spec.nominal, dtype=F64))

    def simulate(xi, touch):
        try:
            g, pose, _, _ = pih.simulate_touches(spec, xi, parameterization=sim_param,
                                                 touches=[touch])
        except RuntimeError:
            return None
        return g[0], pose[0]

    def offsets(n, generator):
        return (2 * torch.rand(n, 6, generator=generator, dtype=F64) - 1) * LIMIT6

    def errors(xi, truth):
        pos, rot = offset_errors(param, xi[None], truth[None])
        return float(pos[0]), float(rot[0])

    level = "high" if noise >= 0.01 else "low"
    return Scene(f"{shape}6_{level}", model, prior, bounds, LIMIT6, _wall_candidates(spec),
                 fixed[:max(max_touches, 4)], simulate, lambda t: pih.start_pose(spec, t),
                 offsets, travel=spec.max_travel, num_starts=5, noise=noise,
                 target=(1.0, 1.0), strategies=STRATEGIES + ("PF50",),
                 calibration_touches=4, errors=errors)


def _dish_scene(max_touches: int) -> Scene:
    spec = dishes.dinner_plate()
    candidates = []
    for k in range(16):
        phi = 2 * math.pi * k / 16
        for tilt_deg in (10.0, 17.0, 24.0, 31.0):
            t = math.radians(tilt_deg)
            candidates.append(pih.Touch(tilt=(t * math.cos(phi), t * math.sin(phi), 0.0),
                                        tip=(0.0, 0.0, 0.008)))
    fixed = []
    for tilt in (25.0, 15.0):  # the dish's plan (4 touches), then again at another tilt
        fixed += dishes.dinner_plate(tilt_deg=tilt).touches
    prior, bounds = dishes.offset_prior()

    def simulate(xi, touch):
        try:
            g, p = dishes.simulate_touches(spec, xi, touches=[touch])
        except RuntimeError:
            return None
        return g[0], p[0]

    return Scene("dish", dishes.nominal_model(spec), prior, bounds,
                 pih._offset_limits(dishes.MAX_SHIFT, dishes.MAX_ANGLE_DEG), candidates,
                 fixed[:max(max_touches, 4)], simulate, lambda t: dishes.start_pose(spec, t),
                 dishes.sample_offsets, travel=0.15, num_starts=10, calibration_touches=4,
                 errors=planar_errors)


def _direction(n: int) -> torch.Tensor:
    return torch.tensor(DOWN, dtype=F64).expand(n, 3)


def screen(scene: Scene, limit: int) -> float:
    """Keep the candidates (at most ``limit``) whose MuJoCo touch at the nominal grasp
    stops within 2 mm of the model's predicted stop; sets ``scene.frames`` and returns the
    median settled force of those touches (N), the plan's predicted force."""
    frames = torch.stack([torch.as_tensor(scene.start(t)) for t in scene.candidates])
    # the model's own guarded moves at the nominal grasp
    predicted = tg.simulate_readings(scene.model, torch.zeros(len(scene.limits), dtype=F64),
                                     frames[:, None], approach=DOWN, travel=scene.travel)
    keep, forces = [], []
    for k, touch in enumerate(tqdm(scene.candidates, desc=f"screening {scene.name}",
                                   leave=False)):
        if len(keep) == limit:
            break
        out = scene.simulate(np.zeros(len(scene.limits)), touch)
        if out is None or not bool(predicted.contacts[k, 0].any()):
            continue
        if abs(float(out[1][2] - predicted.frame_poses[k, 0, 2])) <= 2e-3:
            keep.append(k)
            forces.append(float(np.linalg.norm(out[0][:3])))
    scene.candidates = [scene.candidates[k] for k in keep]
    scene.frames = frames[keep]
    return float(np.median(forces))


def prior_gaussian(scene: Scene):
    """The uniform prior box as a Gaussian of the same variances."""
    return (torch.zeros(len(scene.limits), dtype=F64),
            torch.diag(scene.limits.to(F64) ** 2 / 3))


def estimation_model(scene: Scene, sigma: float):
    """The model the loop estimates with: the nominal one (Table I's, readings in their
    units) with the prior as a Gaussian term weighted for readings of noise ``sigma``:
    the cost is ``1/2 ||r||^2 + sigma^2/2 (xi - mu)^T Sigma_0^-1 (xi - mu)``, the
    posterior's negative log up to the factor ``sigma^2``."""
    mean, cov = prior_gaussian(scene)
    return scene.model.with_terms([tg.PriorTerm(mean, std=cov.diagonal().sqrt() / sigma)])


def belief_after(scene: Scene, model, xi, poses, gammas, sigma: float):
    """``(mean, covariance)``: the estimate, with the information of its readings'
    rows (and penetration rows) at it, for readings of noise ``sigma``, plus the prior's."""
    _, J = model_jacobian(model, xi, poses, gammas)
    rows = poses.shape[0] * (model.num_measurements + model.num_contacts)
    Jd = J[:rows] / sigma
    cov = torch.linalg.inv(Jd.T @ Jd + torch.linalg.inv(prior_gaussian(scene)[1]))
    return xi.detach(), 0.5 * (cov + cov.T)


def stage_model(model, result):
    """The model of the continuation stage ``result`` comes from (the estimator keeps a
    sharper model's estimate where it explains the readings much better)."""
    stage = int(result.stage) if result.stage is not None else 0
    return model if stage == 0 else model.sharpened(*result.schedule[stage])


def estimate(scene: Scene, est, poses, gammas, previous, generator):
    starts = est.initial_starts((), generator)[: scene.num_starts - 1 if previous is not None
                                               else scene.num_starts]
    if previous is not None:
        starts = torch.cat((previous[None], starts))
    return est(poses, gammas, initial_xi=starts, generator=generator)


def effective_noise(scene: Scene, num: int, seed: int) -> float:
    """The readings' effective noise, measured on ``num`` calibration offsets (their own
    seed) with the fixed plan's first touches: ``s^2 = ||r||^2 / dof`` of the reading rows
    at the estimates, each on the model its estimate comes from (the noise and that
    model's mismatch together)."""
    gen = torch.Generator().manual_seed(seed)
    truths = scene.offsets(num, gen)
    est = tg.make_estimator(scene.model, scene.prior, "gauss-newton", bounds=scene.bounds,
                            num_starts=scene.num_starts)
    T = scene.calibration_touches
    n, r2, dof = scene.model.num_measurements, 0.0, 0.0
    for i in tqdm(range(num), desc=f"noise of {scene.name}", leave=False):
        outs = [scene.simulate(truths[i].numpy(), t) for t in scene.fixed[:T]]
        if any(o is None for o in outs):
            continue
        gam = torch.as_tensor(np.stack([o[0] for o in outs])) + scene.noise * torch.randn(
            T, n, generator=gen, dtype=F64)
        poses = torch.as_tensor(np.stack([o[1] for o in outs]))
        result = estimate(scene, est, poses, gam, None, gen)
        xi = result.xi.detach()
        # the residual of the model the estimate comes from: the estimator's continuation
        # ends at sharper bodies and cones where they explain the readings much better
        model = stage_model(scene.model, result)
        r = model(xi, poses, gam).residual[: T * n]
        r2 += float((r * r).sum())
        dof += T * n - len(scene.limits) - float(model.force_dof(xi, poses, gam))
    return math.sqrt(r2 / max(dof, 1.0))


def run_offset(scene: Scene, model, strategy: str, truth, force: float, max_touches: int,
               seed: int, sigma: float):
    """One touch loop; returns per-touch rows (errors, planning ms) and the final belief's
    error and covariance."""
    noise_gen = torch.Generator().manual_seed(seed)  # the readings' noise: fixed and PF50
    gen = torch.Generator().manual_seed(seed + 7)  # see the same readings; the estimators' draws
    rng = np.random.default_rng(seed)
    if strategy == "PF50":  # the filter, on the fixed plan's touches
        est = tg.make_estimator(scene.model, scene.prior, "particle-filter",
                                bounds=scene.bounds, num_particles=50)
    else:
        est = tg.make_estimator(model, scene.prior, "gauss-newton", bounds=scene.bounds,
                                num_starts=scene.num_starts)
    belief = prior_gaussian(scene)
    poses, gammas, rows = [], [], []
    previous, unused = None, list(range(len(scene.candidates)))
    current = model  # the model of the last estimate's stage: the plan's and the belief's
    for k in range(1, max_touches + 1):
        plan_ms = float("nan")
        if strategy == "planned":  # among the touches not made yet
            t0 = time.perf_counter()
            plan = plan_next_touch(current, belief, scene.frames[unused],
                                   _direction(len(unused)), force=force,
                                   noise_std=sigma, travel=scene.travel)
            plan_ms = 1e3 * (time.perf_counter() - t0)
            touch = scene.candidates[unused.pop(plan.best)]
        elif strategy == "random":
            touch = scene.candidates[unused.pop(int(rng.integers(len(unused))))]
        else:  # fixed, and the filter given the fixed plan's touches
            touch = scene.fixed[k - 1]
        out = scene.simulate(truth.numpy(), touch)
        if out is not None:  # a move that met nothing tells nothing (to this estimator)
            gammas.append(torch.as_tensor(out[0]) + scene.noise * torch.randn(
                model.num_measurements, generator=noise_gen, dtype=F64))
            poses.append(torch.as_tensor(out[1]))
        if poses:
            P, G = torch.stack(poses), torch.stack(gammas)
            if strategy == "PF50":
                r = est(P, G, generator=gen)
                belief = (r.xi.detach(), r.covariance)
            else:
                result = estimate(scene, est, P, G, previous, gen)
                previous = result.xi.detach()
                current = stage_model(model, result)
                belief = belief_after(scene, current, previous, P, G, sigma)
        pos_mm, rot_deg = scene.errors(belief[0], truth)
        rows.append(dict(shape=scene.name, strategy=strategy, touches=k,
                         pos_err_mm=pos_mm, rot_err_deg=rot_deg, plan_ms=plan_ms))
    return rows, (belief[0] - truth, belief[1])


def needed(med_rows, target, stay: bool = False):
    """The fewest touches at which both medians are within ``target`` (mm, deg; with
    ``stay``: and remain so at every later touch), or None."""
    ok = [r["pos_err_mm"] <= target[0] and r["rot_err_deg"] <= target[1] for r in med_rows]
    for i, r in enumerate(med_rows):
        if ok[i] and (not stay or all(ok[i:])):
            return r["touches"]
    return None


def loo_coverage(errors, covs, level=0.95):
    """Coverage of each final covariance calibrated on the other offsets' estimates."""
    inside = []
    for i in range(len(errors)):
        rest = [j for j in range(len(errors)) if j != i]
        cal = calibrate_covariance(errors[rest], covs[rest], level=level)
        inside.append(coverage(errors[i:i + 1], cal.apply(covs[i:i + 1]), level))
    return float(np.mean(inside))


def bound(scene: Scene, force: float, truths, touches: int, draws: int = 1000,
          seed: int = 5):
    """Rows of the bound (module docstring) of a 6-DoF scene: per evidence, strategy and
    touch count, the median errors over ``truths``."""
    gen = torch.Generator().manual_seed(seed)
    cov0 = prior_gaussian(scene)[1]
    param = scene.model.parameterization
    fixed = torch.stack([torch.as_tensor(scene.start(t)) for t in scene.fixed[:touches]])
    rows = []
    for evidence in ("readings", "readings and stops"):
        for strategy in ("oracle", "fixed"):
            err = np.zeros((len(truths), touches, 2))
            for i, truth in enumerate(tqdm(truths, desc=f"bound {scene.name} {strategy}",
                                           leave=False)):
                cov, unused = cov0.clone(), list(range(len(scene.frames)))
                for k in range(touches):
                    frames = scene.frames[unused] if strategy == "oracle" else fixed[k:k + 1]
                    plan = plan_next_touch(scene.model, (truth, cov), frames,
                                           _direction(len(frames)), force=force,
                                           noise_std=scene.noise, travel=scene.travel,
                                           stop_evidence=evidence != "readings")
                    best = int(plan.order[0]) if strategy == "oracle" else 0
                    cov = 0.5 * (plan.covariance[best] + plan.covariance[best].T)
                    if strategy == "oracle":
                        unused.pop(best)
                    E = torch.randn(draws, len(truth), generator=gen, dtype=F64) @ \
                        torch.linalg.cholesky(cov).T
                    pos, rot = offset_errors(param, truth + E, truth.expand(draws, len(truth)))
                    err[i, k] = float(pos.median()), float(rot.median())
            med = np.median(err, 0)
            curve = [dict(pos_err_mm=med[k, 0], rot_err_deg=med[k, 1], touches=k + 1)
                     for k in range(touches)]
            rows.append(dict(shape=scene.name, noise=scene.noise, evidence=evidence,
                             strategy=strategy, pos_4=med[3, 0], rot_4=med[3, 1],
                             pos_8=med[-1, 0], rot_8=med[-1, 1],
                             to_target=needed(curve, scene.target)))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--offsets", type=int, default=24)
    ap.add_argument("--touches", type=int, default=8)
    ap.add_argument("--candidates", type=int, default=64)
    ap.add_argument("--calibration", type=int, default=8,
                    help="offsets that measure the readings' effective noise")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES))
    ap.add_argument("--bound-only", action="store_true",
                    help="the bound of the 6-DoF scenes given by --scenes (no loops)")
    ap.add_argument("--quick", action="store_true",
                    help="CI: 2 offsets, 3 touches; the rect peg, the dish, the 6-DoF rect peg")
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args()
    if args.quick:
        args.offsets, args.touches, args.candidates, args.calibration = 2, 3, 8, 2
        args.scenes = ["peg_p150", "dish", "rect6_high"]
    torch.set_num_threads(1)
    rows, summary, curves = [], [], {}
    makers = {"peg_p150": lambda k: _peg_scene(k, PEG_P[0]),
              "peg_p400": lambda k: _peg_scene(k, PEG_P[1]), "dish": _dish_scene,
              "rect6_high": lambda k: _peg6_scene(k, "rect", 0.1),
              "hexa6_high": lambda k: _peg6_scene(k, "hexa", 0.1),
              "rect6_low": lambda k: _peg6_scene(k, "rect", NOISE),
              "hexa6_low": lambda k: _peg6_scene(k, "hexa", NOISE)}
    if args.bound_only:
        rows = []
        for name in [n for n in args.scenes if "6_" in n]:
            scene = makers[name](args.touches)
            force = screen(scene, args.candidates)
            truths = scene.offsets(args.offsets,
                                   torch.Generator().manual_seed(104729 + args.seed))
            rows += bound(scene, force, truths, args.touches)
        for r in rows:
            r["to_target"] = "-" if r["to_target"] is None else str(r["to_target"])
        write_results(
            args.out, "active_touch_bound", rows,
            [("shape", "shape", "s"), ("noise", "noise", "g"), ("evidence", "evidence", "s"),
             ("strategy", "strategy", "s"), ("pos err after 4 (mm)", "pos_4", ".2f"),
             ("rot err after 4 (deg)", "rot_4", ".2f"),
             (f"pos err after {args.touches} (mm)", "pos_8", ".2f"),
             (f"rot err after {args.touches} (deg)", "rot_8", ".2f"),
             ("touches to 1 mm, 1 deg", "to_target", "s")],
            preamble=f"The bound of the 6-DoF scenes ({args.offsets} offsets, the loops'): "
                     "at the true offset and the scene's own noise, each touch's posterior "
                     "as the planner predicts it, from the readings alone or with where "
                     "each move stops; an oracle (the greedy plan at the truth) and the "
                     "fixed plan; medians over the offsets of the median errors of 1000 "
                     "draws from each posterior. `-`: not within the touches.")
        print(open(os.path.join(args.out, "active_touch_bound.md")).read())
        return
    for name in args.scenes:
        scene = makers[name](args.touches)
        if args.quick:  # 8 candidates, spread round the scene
            scene.candidates = scene.candidates[::max(1, len(scene.candidates) // 8)]
        force = screen(scene, args.candidates)
        sigma = effective_noise(scene, args.calibration, 7919 + args.seed)
        model = estimation_model(scene, sigma)
        truths = scene.offsets(args.offsets, torch.Generator().manual_seed(104729 + args.seed))
        for strategy in scene.strategies:
            per, finals = [], []
            for i in tqdm(range(args.offsets), desc=f"{scene.name} {strategy}", leave=False):
                r, final = run_offset(scene, model, strategy, truths[i], force, args.touches,
                                      1000 * args.seed + i, sigma)
                per += r
                finals.append(final)
            med = []
            for k in range(1, args.touches + 1):
                at = [r for r in per if r["touches"] == k]
                med.append(dict(shape=scene.name, strategy=strategy, touches=k,
                                pos_err_mm=float(np.median([r["pos_err_mm"] for r in at])),
                                rot_err_deg=float(np.median([r["rot_err_deg"] for r in at])),
                                plan_ms=float(np.median([r["plan_ms"] for r in at]))))
            rows += med
            curves[scene.name, strategy] = med
            e = torch.stack([f[0] for f in finals])
            c = torch.stack([f[1] for f in finals])
            plans = [r["plan_ms"] for r in per if r["plan_ms"] == r["plan_ms"]]
            summary.append(dict(
                shape=scene.name, strategy=strategy, candidates=len(scene.candidates),
                target=f"{scene.target[0]:g} mm, {scene.target[1]:g} deg",
                noise=scene.noise, touches_to_target=needed(med, scene.target),
                touches_to_stay=needed(med, scene.target, stay=True),
                final_pos_err_mm=med[-1]["pos_err_mm"],
                final_rot_err_deg=med[-1]["rot_err_deg"],
                plan_ms_median=float(np.median(plans)) if plans else float("nan"),
                plan_ms_max=float(np.max(plans)) if plans else float("nan"),
                coverage95_as_estimated=coverage(e, c, 0.95),
                coverage95_calibrated=loo_coverage(e, c) if len(e) >= 20 else float("nan"),
                force=force, sigma=sigma))
            print(summary[-1], flush=True)
    name = "active_touch" + ("_quick" if args.quick else "")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, name + ".csv"), "w") as fh:
        keys = ("shape", "strategy", "touches", "pos_err_mm", "rot_err_deg", "plan_ms")
        fh.write(",".join(keys) + "\n")
        for r in rows:
            fh.write(",".join(f"{r[k]:.6g}" if isinstance(r[k], float) else str(r[k])
                              for k in keys) + "\n")
    for r in summary:
        for key in ("touches_to_target", "touches_to_stay"):
            r[key] = "-" if r[key] is None else str(r[key])
    firsts = [r for k, r in enumerate(summary)
              if k == 0 or summary[k - 1]["shape"] != r["shape"]]
    write_results(
        args.out, name + "_summary", summary,
        [("shape", "shape", "s"), ("noise", "noise", "g"), ("strategy", "strategy", "s"),
         ("candidates", "candidates", "d"), ("target", "target", "s"),
         ("touches to the target (medians)", "touches_to_target", "s"),
         ("... and within it from there on", "touches_to_stay", "s"),
         (f"pos err after {args.touches} (mm)", "final_pos_err_mm", ".2f"),
         (f"rot err after {args.touches} (deg)", "final_rot_err_deg", ".2f"),
         ("plan ms (median)", "plan_ms_median", ".1f"), ("plan ms (max)", "plan_ms_max", ".1f"),
         ("95% coverage, as estimated", "coverage95_as_estimated", ".2f"),
         ("95% coverage, calibrated (leave-one-out)", "coverage95_calibrated", ".2f")],
        preamble=f"Active touch in MuJoCo, {args.offsets} grasp offsets per scene, up to "
                 f"{args.touches} touches; median errors over the offsets. PF50: the particle "
                 "filter given the fixed plan's touches. `-`: the target is not reached "
                 "within the touches. Effective reading noise (calibration split): "
                 + ", ".join(f"{r['shape']} {r['sigma']:.4f}" for r in firsts)
                 + "; predicted force (N, the median settled force of the screening touches): "
                 + ", ".join(f"{r['shape']} {r['force']:.1f}" for r in firsts) + ".")
    targets = {r["shape"]: tuple(float(v.split()[0]) for v in r["target"].split(", "))
               for r in summary}
    figure(curves, args.touches, os.path.join(args.out, name + ".png"), targets)
    print(open(os.path.join(args.out, name + "_summary.md")).read())


def figure(curves, touches, path, targets):
    shapes = list(dict.fromkeys(s for s, _ in curves))
    fig, axes = plt.subplots(2, len(shapes), figsize=(4.6 * len(shapes), 7), squeeze=False)
    for col, shape in enumerate(shapes):
        for strategy, style in zip(STRATEGIES + ("PF50",), ("o-", "s--", "^:", "x-.")):
            if (shape, strategy) not in curves:
                continue
            med = curves[shape, strategy]
            k = [r["touches"] for r in med]
            axes[0, col].semilogy(k, [r["pos_err_mm"] for r in med], style, label=strategy)
            axes[1, col].semilogy(k, [r["rot_err_deg"] for r in med], style, label=strategy)
        axes[0, col].axhline(targets[shape][0], color="gray", lw=0.8)
        axes[1, col].axhline(targets[shape][1], color="gray", lw=0.8)
        axes[0, col].set_title(shape)
        axes[0, col].set_ylabel("median position error (mm)")
        axes[1, col].set_ylabel("median rotation error (deg)")
        axes[1, col].set_xlabel("touches")
        for ax in axes[:, col]:
            ax.set_xticks(range(1, touches + 1))
            ax.grid(alpha=0.3)
            ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()

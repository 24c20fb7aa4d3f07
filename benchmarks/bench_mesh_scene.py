"""Benchmark: a user's own mesh scene against the Table I hole, in one run.

The scene is built with trimesh: a 24 x 24 x 4 cm shape sorter (a plate with six holes:
triangular, rectangular, elliptic, hexagonal, round and square, cut with manifold3d
booleans), decomposed by CoACD into
convex pieces (at least 25), and its three pegs (a triangular prism, a box, an elliptic
cylinder), each held at an uncertain planar offset (3 mm, 3 deg) and touched three times
on the rim of its own hole in MuJoCo, which collides the pieces themselves. Per peg:

- time per estimate (one problem per call, 3 starts; PF50) of the all-default model
  (``ContactModel.from_meshes``: bodies within 0.5% of the hulls, horizon 0.25) with the
  broad phase, of the same model without it, and of the Table I rect peg's model on its
  own data, interleaved dataset by dataset;
- the culled estimate against the unculled one, on every dataset;
- the median errors of the all-default model and of the peg-in-hole recipe
  (``ContactModel.from_polytopes`` at p = 150) on the same data;
- whether a wrong estimate (more than 1 mm or 1 deg off) comes back ``CONVERGED``: the
  all-default model with every estimator default (no noise level), and with the readings'
  noise given (``noise=``), each with and without the escalation (``escalation_draws=0``),
  written to ``bench_mesh_scene_status.{md,csv}``;
- where an estimate's time goes (the all-default model with the broad phase, timed around
  the broad phase, the compiled LM calls, which hold the growth distances and the force
  solves, and the other model evaluations: the fit test, the escalation's screen; the
  rest is Python), the constructor with its defaults against ``from_meshes`` on the same
  data, and a one-pair scene (the box peg on the floor, ``from_meshes(peg, "floor")``,
  readings simulated by the model) with and without the broad phase, written to
  ``bench_mesh_scene_profile.{md,csv}``.

    python benchmarks/bench_mesh_scene.py            # 3 pegs x 10 datasets
    python benchmarks/bench_mesh_scene.py --quick    # 1 peg x 3 datasets

Needs ``mujoco``, ``coacd`` and ``manifold3d``. The decomposition is cached on disk
(``TORCHGPE_CACHE``). Writes ``experiments/results/bench_mesh_scene.{csv,md}``.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np
import torch

import torchgpe as tg
from torchgpe.datasets import peg_in_hole as pih
from _results import write_results

CLEARANCE = 1e-3
HALF_HEIGHT = 0.05
THRESHOLD = 0.1  # CoACD's concavity threshold for the plate


def _ring(name: str) -> np.ndarray:
    """The peg's cross-section (k, 2) about its centre."""
    if name == "triangle":
        a = np.arange(3) * 2 * np.pi / 3
        return 0.022 * np.stack((np.cos(a), np.sin(a)), -1)
    if name == "box":
        return np.array([[0.016, 0.012], [-0.016, 0.012], [-0.016, -0.012], [0.016, -0.012]])
    a = np.arange(24) * 2 * np.pi / 24
    return np.stack((0.024 * np.cos(a), 0.014 * np.sin(a)), -1)


HOLES = {"triangle": (-0.07, 0.06), "box": (0.07, 0.06), "ellipse": (0.0, -0.07)}
# two more holes that no peg of the benchmark goes into, as on a toy shape sorter
OTHER_HOLES = {(-0.075, -0.065): ("hexagon", 0.02), (0.075, -0.065): ("circle", 0.018),
               (0.0, 0.0): ("square", 0.015)}


def _prism(ring: np.ndarray, z0: float, z1: float) -> np.ndarray:
    return np.concatenate((np.c_[ring, np.full(len(ring), z1)],
                           np.c_[ring, np.full(len(ring), z0)]))


def fixture_mesh():
    """The shape sorter, its top at z = 0, watertight."""
    import trimesh

    plate = trimesh.creation.box((0.24, 0.24, 0.04)).apply_translation((0, 0, -0.02))
    cutters = []
    for name, (cx, cy) in HOLES.items():
        inner = pih._offset_polygon(_ring(name), CLEARANCE) + np.array([cx, cy])
        cutters.append(trimesh.convex.convex_hull(_prism(inner, -0.1, 0.05)))
    for (cx, cy), (shape, r) in OTHER_HOLES.items():
        k = {"hexagon": 6, "circle": 32, "square": 4}[shape]
        a = np.arange(k) * 2 * np.pi / k + (np.pi / 4 if shape == "square" else 0.0)
        ring = r * np.stack((np.cos(a), np.sin(a)), -1) + np.array([cx, cy])
        cutters.append(trimesh.convex.convex_hull(_prism(ring, -0.1, 0.05)))
    return trimesh.boolean.difference([plate] + cutters, engine="manifold")


def peg_spec(name: str, pieces) -> pih.PegInHoleSpec:
    """The peg, the fixture's pieces and three touches on its hole's rim."""
    cx, cy = HOLES[name]
    inner = pih._offset_polygon(_ring(name), CLEARANCE)
    touches = [pih.Touch(t.tilt, (t.tip[0] + cx, t.tip[1] + cy, t.tip[2]), t.direction)
               for t in pih._touches(float(inner[:, 0].max()) + 0.008,
                                     float(inner[:, 1].max()) + 0.008, 10.0)]
    return pih.PegInHoleSpec(name, _prism(_ring(name), -HALF_HEIGHT, HALF_HEIGHT),
                             [np.asarray(p) for p in pieces], touches)


def _estimate(est, fp, gamma):
    t0 = time.perf_counter()
    r = est(fp, gamma, generator=torch.Generator().manual_seed(0))
    return r, time.perf_counter() - t0


def _errors(r, xi):
    d = (r.xi - xi).abs()
    return 1e3 * float(d[:2].norm()), math.degrees(float(d[2]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pegs", nargs="+", default=list(HOLES))
    ap.add_argument("--datasets", type=int, default=10)
    ap.add_argument("--std", type=float, default=1e-3, help="reading noise (low: 1e-3)")
    ap.add_argument("--quick", action="store_true", help="1 peg, 3 datasets")
    ap.add_argument("--out", default=os.path.join("experiments", "results"))
    args = ap.parse_args()
    if args.quick:
        args.pegs, args.datasets = ["box"], 3
    torch.set_num_threads(1)
    from torchgpe.geometry import convex_decomposition

    mesh = fixture_mesh()
    decomposition = dict(threshold=THRESHOLD)
    pieces = convex_decomposition(mesh, **decomposition)
    print(f"fixture: {len(pieces)} CoACD pieces")
    prior, bounds = pih.offset_prior()
    table1 = pih.rect_peg()
    t1_model = pih.nominal_model(table1)
    t1_data = pih.generate_datasets(table1, args.datasets, seed=0)
    t1_gamma = t1_data.noisy_gamma(args.std, torch.Generator().manual_seed(1))
    rows, status_rows, profile_rows = [], [], []
    for name in args.pegs:
        import trimesh

        spec = peg_spec(name, pieces)
        data = pih.generate_datasets(spec, args.datasets, seed=0)
        gamma = data.noisy_gamma(args.std, torch.Generator().manual_seed(1))
        peg_mesh = trimesh.convex.convex_hull(spec.peg_vertices)
        param = spec.parameterization()
        defaults = tg.ContactModel.from_meshes(peg_mesh, mesh, param, friction=spec.friction,
                                               decomposition=decomposition)
        recipe = tg.ContactModel.from_polytopes(spec.peg_vertices, spec.hole_pieces, param,
                                                tg.WristForceTorqueSensor(), p=150.0,
                                                friction=spec.friction)
        models = {"defaults, broad phase": (defaults, True),
                  "defaults, every pair": (defaults, False),
                  "recipe p=150": (recipe, True), "Table I rect": (t1_model, True)}
        est = {k: {m: tg.make_estimator(model, prior, m, bounds=bounds, broad_phase=bp,
                                        **({"num_particles": 50} if m == "particle-filter"
                                           else {}))
                   for m in ("gauss-newton", "particle-filter")}
               for k, (model, bp) in models.items()}
        times = {(k, m): [] for k in models for m in ("gauss-newton", "particle-filter")}
        errors = {k: [] for k in models}
        pairs, diff = {}, 0.0
        for i in range(len(data.xi)):  # interleaved, dataset by dataset
            for m in ("gauss-newton", "particle-filter"):
                out = {}
                for k in models:
                    fp, g, xi = ((t1_data.gripper_poses[i % len(t1_data.xi)],
                                  t1_gamma[i % len(t1_data.xi)], t1_data.xi[i % len(t1_data.xi)])
                                 if k == "Table I rect" else
                                 (data.gripper_poses[i], gamma[i], data.xi[i]))
                    if i == 0:
                        _estimate(est[k][m], fp, g)  # warm-up
                    r, dt = _estimate(est[k][m], fp, g)
                    times[(k, m)].append(dt)
                    out[k] = r
                    if m == "gauss-newton":
                        errors[k].append(_errors(r, xi))
                        pairs[k] = r.contact_pairs
                if m == "gauss-newton":
                    diff = max(diff, float((out["defaults, broad phase"].xi
                                            - out["defaults, every pair"].xi).abs().max()))
        t1 = {m: statistics.median(times[("Table I rect", m)])
              for m in ("gauss-newton", "particle-filter")}
        for k in models:
            gn = statistics.median(times[(k, "gauss-newton")])
            pf = statistics.median(times[(k, "particle-filter")])
            row = dict(peg=name, model=k, pieces=len(models[k][0].environment_geometry),
                       pairs=pairs[k], gn_ms=1e3 * gn, gn_over_table1=gn / t1["gauss-newton"],
                       pf50_ms=1e3 * pf, pf50_over_table1=pf / t1["particle-filter"],
                       median_pos_err_mm=statistics.median(e[0] for e in errors[k]),
                       median_rot_err_deg=statistics.median(e[1] for e in errors[k]),
                       culled_vs_full_max_dxi=diff if k.startswith("defaults") else float("nan"))
            rows.append(row)
            print(f"{name:8s} {k:22s} pieces {row['pieces']:3d} pairs/step {row['pairs']:3d}  "
                  f"GN {row['gn_ms']:7.1f} ms ({row['gn_over_table1']:5.2f}x Table I)  PF50 "
                  f"{row['pf50_ms']:7.1f} ms ({row['pf50_over_table1']:5.2f}x)  err "
                  f"{row['median_pos_err_mm']:.3f} mm {row['median_rot_err_deg']:.3f} deg")
        print(f"{name:8s} culled against unculled: max |dxi| {diff:.2e}")
        profile_rows.extend(_profile_rows(name, spec, peg_mesh, mesh, decomposition, defaults,
                                          data, gamma, prior, bounds, t1["gauss-newton"]))
        status_rows.extend(_status_rows(name, defaults, data, gamma, prior, bounds, args.std))
    write_results(args.out, "bench_mesh_scene", rows, [
        ("peg", "peg", "s"), ("model", "model", "s"), ("pieces", "pieces", "d"),
        ("pairs/step", "pairs", "d"), ("GN ms", "gn_ms", ".1f"),
        ("GN / Table I", "gn_over_table1", ".2f"), ("PF50 ms", "pf50_ms", ".1f"),
        ("PF50 / Table I", "pf50_over_table1", ".2f"),
        ("median pos. err. (mm)", "median_pos_err_mm", ".3f"),
        ("median rot. err. (deg)", "median_rot_err_deg", ".3f"),
        ("max abs. xi difference, culled - full", "culled_vs_full_max_dxi", ".1e")],
        preamble=f"Mesh scene ({len(pieces)} CoACD pieces) against the Table I rect hole, "
                 f"{args.datasets} datasets per peg, noise {args.std}, one thread, medians "
                 "per estimate (one problem per call).")
    write_results(args.out, "bench_mesh_scene_status", status_rows, [
        ("peg", "peg", "s"), ("estimator", "estimator", "s"), ("estimates", "n", "d"),
        ("wrong (> 1 mm or 1 deg)", "wrong", "d"), ("wrong and CONVERGED", "wrong_converged", "d"),
        ("flagged (not CONVERGED)", "flagged", "d"), ("statuses", "statuses", "s"),
        ("median ms", "ms", ".1f")],
        preamble=f"Mesh scene ({len(pieces)} CoACD pieces), the all-default model "
                 f"(`ContactModel.from_meshes`), Gauss-Newton with 3 starts, {args.datasets} "
                 f"datasets per peg at noise {args.std}: does a wrong estimate come back "
                 "CONVERGED?")
    write_results(args.out, "bench_mesh_scene_profile", profile_rows, [
        ("peg", "peg", "s"), ("measured", "measured", "s"), ("part", "part", "s"),
        ("ms per estimate", "ms", ".2f"), ("share", "share", ".2f"),
        ("/ Table I rect", "vs_table1", ".2f"), ("/ from_meshes", "vs_from_meshes", ".2f"),
        ("/ no broad phase", "vs_no_broad_phase", ".2f")],
        preamble=f"Mesh scene ({len(pieces)} CoACD pieces), {args.datasets} datasets per peg "
                 f"at noise {args.std}, one thread, Gauss-Newton with every default: where "
                 "an estimate's time goes (mean per estimate, the parts timed around their "
                 "functions), the constructor with its defaults against `from_meshes` "
                 "(medians), and a one-pair scene with and without the broad phase "
                 "(medians, interleaved).")


class _Timers:
    """Wall time spent in a few functions (patched for the measurement, then restored)."""

    def __init__(self, targets):
        self.seconds = {label: 0.0 for label in targets}
        self._saved = []
        for label, (owner, attr) in targets.items():
            fn = getattr(owner, attr)
            self._saved.append((owner, attr, fn))
            setattr(owner, attr, self._timed(label, fn))

    def _timed(self, label, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - t0
        return timed

    def restore(self):
        for owner, attr, fn in self._saved:
            setattr(owner, attr, fn)


def _profile_rows(name, spec, peg_mesh, mesh, decomposition, defaults, data, gamma, prior,
                  bounds, t1_seconds):
    """Where an all-default estimate's time goes; the constructor against from_meshes; the
    one-pair floor scene with and without the broad phase."""
    import torchgpe.ops.model as ops_model

    est = tg.make_estimator(defaults, prior, bounds=bounds)
    n = len(data.xi)
    for i in range(min(n, 2)):  # warm-up
        _estimate(est, data.gripper_poses[i], gamma[i])
    timers = _Timers({"broad phase": (tg.ContactModel, "broad_phase"),
                      "compiled LM (growth distances + force solves)":
                          (ops_model, "_lm_solve_cpu"),
                      "other model evaluations (fit test, screen)":
                          (ops_model, "_model_linearize_cpu")})
    total = 0.0
    try:
        for i in range(n):
            total += _estimate(est, data.gripper_poses[i], gamma[i])[1]
    finally:
        timers.restore()
    rows = [dict(peg=name, measured="profile", part=k, ms=1e3 * v / n, share=v / total)
            for k, v in timers.seconds.items()]
    rest = total - sum(timers.seconds.values())
    rows.append(dict(peg=name, measured="profile", part="Python (the rest)", ms=1e3 * rest / n,
                     share=rest / total))
    rows.append(dict(peg=name, measured="profile", part="total", ms=1e3 * total / n,
                     share=1.0, vs_table1=total / n / t1_seconds))
    # the constructor with its defaults, on the same scene and data
    param = spec.parameterization()
    built = tg.ContactModel(tg.SupportGeometry.from_mesh(peg_mesh),
                            tg.SupportCompound.from_mesh_decomposition(mesh, **decomposition),
                            param, tg.WristForceTorqueSensor(), friction=spec.friction)
    ests = {"from_meshes": est, "constructor": tg.make_estimator(built, prior, bounds=bounds)}
    times = {k: [] for k in ests}
    for i in range(n):
        for k, e in ests.items():
            times[k].append(_estimate(e, data.gripper_poses[i], gamma[i])[1])
    base = statistics.median(times["from_meshes"])
    for k in ests:
        t = statistics.median(times[k])
        rows.append(dict(peg=name, measured="constructor", part=k, ms=1e3 * t,
                         vs_from_meshes=t / base))
    if name != "box":
        return rows
    # one pair: the box peg on the floor
    floor = tg.ContactModel.from_meshes(peg_mesh, "floor", param, friction=spec.friction)
    touches = [(0.0, 0.0, 0.3), (0.01, -0.01, -0.3), (-0.01, 0.01, 0.15)]
    fp = []
    for x, y, tilt in touches:
        q = tg.axis_angle_to_quaternion(torch.tensor([tilt, 0.3 * tilt, 0.0],
                                                     dtype=torch.float64))
        fp.append(torch.cat((torch.tensor([x, y, 0.3], dtype=torch.float64), q)))
    xi = torch.tensor([0.002, -0.001, 0.02], dtype=torch.float64)
    sim = tg.simulate_readings(floor, xi, torch.stack(fp), approach=[0.0, 0.0, -1.0],
                               travel=0.5, generator=torch.Generator().manual_seed(0))
    g = sim.gamma + 1e-3 * torch.randn(sim.gamma.shape, generator=torch.Generator()
                                       .manual_seed(1), dtype=torch.float64)
    ests = {bp: tg.make_estimator(floor, prior, bounds=bounds, broad_phase=bp)
            for bp in (False, True)}
    times = {bp: [] for bp in ests}
    for rep in range(3 * n):
        for bp, e in ests.items():
            times[bp].append(_estimate(e, sim.frame_poses, g)[1])
    base = statistics.median(times[False])
    for bp in ests:
        t = statistics.median(times[bp])
        rows.append(dict(peg=name, measured="one pair (floor)",
                         part="broad phase" if bp else "no broad phase", ms=1e3 * t,
                         vs_no_broad_phase=t / base))
    return rows


def _status_rows(name, model, data, gamma, prior, bounds, std):
    """Wrong estimates and their statuses, per estimator configuration."""
    out = []
    configs = (("every default", {}), ("every default, no escalation", {"escalation_draws": 0}),
               ("noise given", {"noise": std}),
               ("noise given, no escalation", {"noise": std, "escalation_draws": 0}))
    for label, kw in configs:
        est = tg.make_estimator(model, prior, bounds=bounds, **kw)
        wrong = wrong_conv = flagged = 0
        statuses, times = {}, []
        for i in range(len(data.xi)):
            r, dt = _estimate(est, data.gripper_poses[i], gamma[i])
            times.append(dt)
            pos, rot = _errors(r, data.xi[i])
            bad = pos > 1.0 or rot > 1.0
            st = tg.SolverStatus(int(r.status)).name
            statuses[st] = statuses.get(st, 0) + 1
            wrong += bad
            wrong_conv += bad and st == "CONVERGED"
            flagged += st != "CONVERGED"
        out.append(dict(peg=name, estimator=label, n=len(data.xi), wrong=wrong,
                        wrong_converged=wrong_conv, flagged=flagged,
                        statuses=", ".join(f"{k} {v}" for k, v in sorted(statuses.items())),
                        ms=1e3 * statistics.median(times)))
        print(f"{name:8s} {label:30s} wrong {wrong}, wrong and CONVERGED {wrong_conv}, "
              f"flagged {flagged} ({out[-1]['statuses']})")
    return out


if __name__ == "__main__":
    main()

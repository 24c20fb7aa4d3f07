"""Examples, figure script and benchmark run end to end (short forms)."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_process(*args, timeout=300, env=None):
    """Run a script from the repository root; it must succeed. Returns the process."""
    out = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True,
                         timeout=timeout, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def run(*args, timeout=300):
    return run_process(*args, timeout=timeout).stdout


def assert_within_three_std(out: str, slack: float = 0.0):
    """The examples' lines after the first, ``name truth T unit estimate E +- S``: every
    estimate within three standard deviations (plus ``slack``) of its truth."""
    for line in out.splitlines()[1:]:
        words = line.split()
        truth, estimate, std = float(words[2]), float(words[5]), float(words[7])
        assert abs(estimate - truth) <= 3 * std + slack, line


def test_demo_prints_distances_and_gradients():
    """The demo's three growth distances are those of a direct call, and ordered as its
    poses are (separated, near, penetrating)."""
    import torch

    import torchgpe as tg

    out = run("examples/demo_growth_distance.py")
    assert "d sigma / d position_j" in out and "converged = True" in out
    printed = [float(ln.split("sigma =")[1].split()[0]) for ln in out.splitlines()
               if ln.startswith("pose") and "sigma =" in ln]
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=10.0)
    hexa = tg.SupportGeometry.prism(6, 0.03, 0.04, p=10.0)
    q = tg.axis_angle_to_quaternion(torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64))
    poses = torch.stack([torch.cat((torch.tensor([x, 0.01, 0.0], dtype=torch.float64), q))
                         for x in (0.15, 0.075, 0.04)])
    sigma = tg.growth_distance(box, tg.identity_pose(), hexa, poses).sigma
    assert printed == pytest.approx(sigma.tolist(), abs=1e-5)
    assert printed[0] > 1 > printed[2]


def test_fit_geometry_learns(tmp_path):
    out = run("examples/fit_geometry.py", "--steps", "30", "--probes", "64")
    lines = [ln for ln in out.splitlines() if ln.startswith("step")]
    first, last = (float(ln.split("loss")[1].split()[0]) for ln in (lines[0], lines[-1]))
    assert last < 0.2 * first


def test_figures(tmp_path):
    run("experiments/figures_support_function.py", "--out", str(tmp_path))
    for name in ("fig1_support_functions.png", "fig2_smoothing.png"):
        assert (tmp_path / name).stat().st_size > 10_000


def test_benchmark_quick(tmp_path):
    pytest.importorskip("coal")
    import csv

    out = run("benchmarks/bench_growth_distance.py", "--quick", "--out", str(tmp_path))
    assert "ratio vs coal" in out and "PyTorch path" in out
    with open(tmp_path / "bench_growth_distance_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(float(r["converged"]) == 1.0 for r in rows)
    # the compiled path is faster than the PyTorch reference at every size it timed
    assert all(float(r["speedup_over_reference"]) > 1.0 for r in rows
               if r["speedup_over_reference"])


def test_grasp_offset_6dof_quick(tmp_path):
    pytest.importorskip("mujoco")
    import csv
    out = run("experiments/grasp_offset_6dof.py", "--quick", "--out", str(tmp_path), timeout=600)
    assert "Ours" in out and "PF50" in out
    with open(tmp_path / "grasp_offset_6dof_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["shape", "noise", "method", "pos_err_mm", "rot_err_deg", "at_ms"]
    assert len(rows) == 4 and {r["method"] for r in rows} == {"Ours", "PF50"}
    low = {r["method"]: r for r in rows if r["noise"] == "low"}
    assert float(low["Ours"]["pos_err_mm"]) < 1.0 and float(low["Ours"]["rot_err_deg"]) < 1.0
    assert float(low["Ours"]["at_ms"]) < float(low["PF50"]["at_ms"])


def test_estimation_benchmark_quick(tmp_path):
    import csv

    out = run("benchmarks/bench_estimation.py", "--quick", "--out", str(tmp_path))
    assert "PF50/Ours" in out
    for ext in ("md", "png"):
        assert (tmp_path / f"bench_estimation_quick.{ext}").exists()
    with open(tmp_path / "bench_estimation_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(float(r["pf50_over_ours"]) > 1.0 for r in rows)  # Ours is faster
    for r in rows:
        assert float(r["ours_estimates_per_s"]) == pytest.approx(
            1e3 / float(r["ours_ms_per_estimate"]), rel=1e-6)


def test_kernel_mechanisms_benchmark_quick(tmp_path):
    """numba's port of the solve agrees with the C kernel; every mechanism gets a row."""
    pytest.importorskip("numba")
    out = run("benchmarks/bench_kernel_mechanisms.py", "--quick", "--out", str(tmp_path))
    for line in out.splitlines():
        if "max |sigma diff|" in line:
            assert float(line.split("max |sigma diff|")[1].split(";")[0]) < 1e-9
    assert "max |sigma diff|" in out and "numba: cold first call" in out
    assert "torch.library custom op" in out
    rows = (tmp_path / "bench_kernel_mechanisms_quick.csv").read_text().splitlines()
    assert len(rows) == 5


def test_ops_benchmark_quick(tmp_path):
    """The ops seam's benchmark: every row measured, ratios against the first of each kind."""
    import csv

    out = run("benchmarks/bench_ops.py", "--quick", "--out", str(tmp_path))
    assert "a Python-registered op" in out and "register_autograd" in out
    with open(tmp_path / "bench_ops_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 7  # two per-call rows (no C++ build with --quick), five of one pair
    for r in rows:
        assert float(r["us"]) > 0 and float(r["vs"]) > 0


def test_mesh_bodies_benchmark_quick(tmp_path):
    """Bodies from fine meshes: each row within the default tolerance, its bounds kept."""
    run("benchmarks/bench_mesh_bodies.py", "--quick", "--out", str(tmp_path))
    rows = (tmp_path / "bench_mesh_bodies_quick.csv").read_text().splitlines()
    assert len(rows) == 3
    for row in rows[1:]:
        lo, hi = (float(v) for v in row.split(",")[4:6])
        assert 1 - 5e-3 <= lo <= 1 <= hi <= 1 + 5e-3


def test_dish_placing_quick(tmp_path):
    """The dish-placing experiment's short form: 2 grasps per dish, ATI noise; the true
    offset (the placement controller's own check) places every dish."""
    pytest.importorskip("mujoco")
    out = run("experiments/dish_placing.py", "--quick", "--out", str(tmp_path), timeout=600)
    assert "nominal success" in out
    import csv

    with open(tmp_path / "dish_placing_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["dish", "noise", "method", "success_rate", "pos_err_mm",
                             "rot_err_deg", "at_ms"]
    assert len(rows) == 12
    assert all(float(r["success_rate"]) == 1.0 for r in rows if r["method"] == "true")
    ours = [r for r in rows if r["method"] == "Ours"]
    assert all(float(r["at_ms"]) > 0 for r in ours)
    assert (tmp_path / "dish_placing_quick.png").stat().st_size > 20_000


def test_covariance_calibration_quick(tmp_path):
    import csv

    out = run("experiments/covariance_calibration.py", "--quick", "--out", str(tmp_path))
    assert "inside 68%" in out and "PF50" in out and "calibrated" in out
    text = (tmp_path / "covariance_calibration_quick.csv").read_text()
    assert text.startswith("shape,noise,method,variant,n,inside_68")
    rows = list(csv.DictReader(text.splitlines()))
    assert len(rows) == 8
    by = {(r["noise"], r["method"], r["variant"]): r for r in rows}
    assert all(float(r["scale"]) > 0 for r in rows)
    # at low noise the Laplace covariance is overconfident (model error dominates): the
    # calibration widens it and moves its coverage up
    raw, cal = by["low", "Ours", "as estimated"], by["low", "Ours", "calibrated"]
    assert float(cal["median_d2"]) < float(raw["median_d2"])
    assert float(cal["inside_95"]) > float(raw["inside_95"])


def test_joint_torque_quick(tmp_path):
    pytest.importorskip("mujoco")
    import csv
    out = run("experiments/joint_torque.py", "--quick", "--out", str(tmp_path), timeout=600)
    assert "joint torque" in out and "wrist F/T" in out
    with open(tmp_path / "joint_torque_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["shape", "sensor", "noise", "method", "pos_err_mm", "rot_err_deg",
                             "ape", "are", "at_ms", "coverage68", "coverage95"]
    assert len(rows) == 12 and {r["method"] for r in rows} == {"Ours", "Ours+prior", "PF50"}
    for r in rows:
        assert float(r["at_ms"]) > 0 and 0 <= float(r["coverage95"]) <= 1
        assert float(r["pos_err_mm"]) < 5.0  # mm, 3 datasets at the quick size
    assert (tmp_path / "joint_torque_quick.png").stat().st_size > 10_000


def test_contact_localisation_quick(tmp_path):
    pytest.importorskip("mujoco")
    import csv
    out = run("experiments/contact_localisation.py", "--quick", "--out", str(tmp_path),
              timeout=600)
    assert "CPF" in out and "Ours" in out
    with open(tmp_path / "contact_localisation_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["object", "noise", "contacts", "method", "pos_err_mm",
                             "rot_err_deg", "contact_err_mm", "at_ms"]
    assert len(rows) == 12
    three = [r for r in rows if r["contacts"] == "3" and r["method"] == "Ours"]
    assert all(float(r["pos_err_mm"]) < 5.0 for r in three)  # three contacts locate the post
    assert (tmp_path / "contact_localisation_quick.png").stat().st_size > 10_000
    with open(tmp_path / "contact_localisation_quick_bound.csv") as fh:
        bound = {(r["noise"], r["contacts"]): (float(r["pos_err_mm"]), float(r["rot_err_deg"]))
                 for r in csv.DictReader(fh)}
    assert len(bound) == 6
    for noise in ("0.05", "0.2"):  # more contacts, more information: a lower bound
        assert bound[noise, "3"][0] < bound[noise, "1"][0]
        assert bound[noise, "3"][1] < bound[noise, "1"][1]
    for k in ("2", "3"):  # more noise, less information (one contact: the prior's)
        assert bound["0.2", k][1] > bound["0.05", k][1]


def test_tracking_quick(tmp_path):
    pytest.importorskip("mujoco")
    import csv
    out = run("experiments/tracking.py", "--quick", "--out", str(tmp_path), timeout=600)
    assert "PF tracker" in out and "from scratch" in out
    with open(tmp_path / "tracking_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0])[:6] == ["scenario", "method", "rate_hz", "pos_err_mm", "rot_err_deg",
                                 "update_ms"]
    assert len(rows) == 3 and all(float(r["update_ms"]) > 0 for r in rows)
    by = {r["method"]: r for r in rows}
    # a tracker follows the slipping grasp better than estimating each sample afresh
    assert float(by["Ours (tracker)"]["pos_err_mm"]) < float(by["Ours (from scratch)"]["pos_err_mm"])
    assert (tmp_path / "tracking_quick.png").stat().st_size > 10_000


def test_active_touch_quick(tmp_path):
    pytest.importorskip("mujoco")
    import csv
    run("experiments/active_touch.py", "--quick", "--out", str(tmp_path), timeout=600)
    with open(tmp_path / "active_touch_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["shape", "strategy", "touches", "pos_err_mm", "rot_err_deg",
                             "plan_ms"]
    # the rect peg and the dish with 3 strategies, the 6-DoF peg with PF50 too; 3 touches
    assert len(rows) == (3 + 3 + 4) * 3
    assert {r["strategy"] for r in rows if r["shape"] == "rect6_high"} == {
        "planned", "fixed", "random", "PF50"}
    planned = [r for r in rows if r["strategy"] == "planned"]
    assert all(0 < float(r["plan_ms"]) < 1000 for r in planned)
    assert all(r["plan_ms"] == "nan" for r in rows if r["strategy"] != "planned")
    # a few touches bring the peg's estimate within millimetres of the truth
    last = [r for r in rows if r["shape"].startswith("peg") and r["touches"] == "3"]
    assert all(float(r["pos_err_mm"]) < 3.0 for r in last)
    assert (tmp_path / "active_touch_quick_summary.md").exists()
    assert (tmp_path / "active_touch_quick.png").stat().st_size > 10_000


def test_active_touch_example():
    """The planned loop ends closer than the same number of touches in order (4 offsets)."""
    import re
    out = run("examples/active_touch.py")
    rows = {line.split()[0]: [float(v) for v in re.findall(r"(\d+\.\d+) mm", line)]
            for line in out.strip().splitlines()}
    assert len(rows["planned"]) == 4 and rows["planned"][-1] < rows["in"][-1]


def test_dish_example():
    out = run("examples/estimate_dish_grasp.py")
    assert "converged" in out

    def offsets(label):
        words = out.split(label)[1].split()
        return float(words[1]), float(words[4]), float(words[7])  # dx mm, dz mm, theta deg

    truth, est = offsets("true offset"), offsets("estimated offset")
    # (the 64-vertex dish model's own floor is 1-2 mm; the prior's centre is 8 mm off)
    assert abs(est[0] - truth[0]) < 2.5 and abs(est[1] - truth[1]) < 2.5  # mm
    assert abs(est[2] - truth[2]) < 1.5  # degrees


def test_force_layer_benchmark_quick(tmp_path):
    import csv

    out = run("benchmarks/bench_force_layer.py", "--quick", "--out", str(tmp_path))
    assert "of MOREAU" in out
    with open(tmp_path / "bench_force_layer_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    # every backend answers the native solve's problem: the cone solvers to their
    # accuracy at default settings, the PyTorch twin to rounding
    limits = {"native": 0.0, "native-pytorch": 1e-9, "MOREAU": 1e-4, "DIFFCP": 5e-4}
    for r in rows:
        assert float(r["max_abs_diff_to_native"]) <= limits[r["solver"]], r


def test_contact_force_demo():
    out = run("examples/demo_contact_forces.py")
    assert "predicted force/torque reading" in out
    err = float(out.split("net contact force error:")[1].split()[0])
    assert err < 0.02


def test_grasp_offset_example_is_accurate():
    pytest.importorskip("mujoco")
    out = run("examples/estimate_grasp_offset.py")
    err = out.split("error:")[1].split()
    assert float(err[0]) < 2.0 and float(err[2]) < 1.0  # mm, degrees at low noise
    assert "converged=True" in out


def test_peg_in_hole_quick(tmp_path):
    pytest.importorskip("mujoco")
    import csv
    out = run("experiments/peg_in_hole.py", "--quick", "--out", str(tmp_path), timeout=600)
    assert "Paper, Table I" in out
    with open(tmp_path / "peg_in_hole_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["shape", "noise", "method", "at_ms", "at_batched_ms", "ape",
                             "are", "ac", "pos_err_mm", "rot_err_deg", "coverage68",
                             "coverage95", "stages"]
    assert all(0.0 <= float(r["coverage95"]) <= 1.0 for r in rows)
    assert len(rows) == 12 and {r["method"] for r in rows} == {"Ours", "PF25", "PF50"}
    for r in rows:
        assert all(float(r[k]) == float(r[k]) for k in ("ape", "are", "ac"))  # not NaN
        if r["method"] == "Ours" and r["noise"] == "low":
            assert float(r["pos_err_mm"]) < 2.0 and float(r["rot_err_deg"]) < 1.0
            if r["shape"] == "rect":  # the continuation keeps the sharp bodies
                assert r["stages"] == "0/0/2"
                assert float(r["pos_err_mm"]) < 0.2 and float(r["rot_err_deg"]) < 0.2
        if r["method"] != "Ours":
            assert r["stages"] == ""
    assert (tmp_path / "peg_in_hole_quick.png").stat().st_size > 10_000
    assert (tmp_path / "peg_in_hole_quick.md").exists()


def test_learn_peg_size_example():
    pytest.importorskip("mujoco")
    out = run("examples/learn_peg_size.py", "--steps", "50")
    err = {ln.split()[0]: float(ln.split("error")[1].split()[0])
           for ln in out.splitlines() if "median position error" in ln}
    assert err["learned"] < 0.5 * err["nominal"]


def test_hybrid_learning_quick(tmp_path):
    pytest.importorskip("mujoco")
    import csv
    out = run("experiments/hybrid_learning.py", "--quick", "--out", str(tmp_path), timeout=600)
    assert "Learned geometry: test median position error against K" in out
    with open(tmp_path / "hybrid_learning_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["experiment", "variant", "shape", "pos_err_mm", "rot_err_deg",
                             "fail_rate", "lm_iters", "at_ms"]
    assert {r["experiment"] for r in rows} == {"geometry", "initialiser", "end-to-end"}
    by = {(r["shape"], r["variant"]): r for r in rows}
    for shape in ("rect", "hex"):
        nominal = float(by[shape, "nominal model"]["pos_err_mm"])
        # even K = 3 datasets and 10 steps of the cost variant help
        assert float(by[shape, "cost K=3"]["pos_err_mm"]) < nominal
        gn = by[shape, "GN, 3 prior starts"]
        assert float(gn["pos_err_mm"]) < 2.0 and 0 <= float(gn["fail_rate"]) <= 1
    with open(tmp_path / "hybrid_learning_quick_geometry.csv") as fh:
        geo = list(csv.DictReader(fh))
    assert {r["variant"] for r in geo} >= {"truth", "cost", "implicit"}
    assert (tmp_path / "hybrid_learning_quick.png").stat().st_size > 10_000


def test_own_meshes_example():
    """Two mesh files and readings from the model: the estimate is within three of its
    standard deviations of the truth on every coordinate, and converged."""
    pytest.importorskip("coacd")
    out = run("examples/own_meshes.py")
    assert "status CONVERGED" in out
    assert_within_three_std(out, slack=1e-3)


def test_own_robot_joint_torques_example():
    """A URDF arm reading joint torques, readings from the model: compiled, converged, and
    within three standard deviations of the truth on every coordinate."""
    out = run("examples/own_robot_joint_torques.py")
    assert "path compiled, status CONVERGED" in out
    assert_within_three_std(out)


def test_bench_vs_dgd_quick_without_dgd(tmp_path):
    """Without DGD's headers the benchmark says how to get them, skips DGD's rows and
    still times torchgpe on the same poses."""
    import csv

    env = {k: v for k, v in os.environ.items() if k != "DGD_INCLUDE"}
    out = run_process("benchmarks/bench_vs_dgd.py", "--quick", "--out", str(tmp_path), env=env)
    assert "DGD headers not found" in out.stderr and "--dgd-include" in out.stderr
    with open(tmp_path / "bench_vs_dgd_quick.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["solver"] for r in rows] == ["torchgpe (batched call)"]
    assert float(rows[0]["converged"]) == 1.0 and float(rows[0]["forward_us"]) > 0


def test_profile_loop_runs():
    run("benchmarks/profile_growth_distance.py", "20", "1")

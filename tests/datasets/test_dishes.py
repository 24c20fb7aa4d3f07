"""Dish placing: mesh dishes, the mesh-to-geometry construction, the touches, the rack and
the success test."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

import torchgpe as tg
from torchgpe.geometry.support_geometry import fibonacci_sphere

trimesh = pytest.importorskip("trimesh")
from torchgpe.datasets import dishes  # noqa: E402

F64 = torch.float64


def _hull_support(points: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    return ((points - c) @ d.T).max(0)


@pytest.mark.parametrize("budget", [None, 64, 32, 16])
def test_from_mesh_vertex_budget_and_support_bounds(budget):
    """A 64-section cylinder (128 hull vertices): the kept vertices respect the budget, and
    the model's support stays within its reported bounds of the mesh hull's support, in
    4000 directions about the growth centre; the lower bound is tight for the selection."""
    mesh = trimesh.creation.cylinder(radius=0.13, height=0.02, sections=64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = tg.SupportGeometry.from_mesh(mesh, 300.0, max_vertices=budget)
    assert g.num_vertices <= (budget or 128)
    lo, hi = g.support_bounds
    assert 0 < lo <= 1 <= hi
    d = fibonacci_sphere(4000, dtype=F64)
    c = g.center.numpy()
    ratio = (g.support(d) - d @ g.center).numpy() / _hull_support(np.asarray(mesh.vertices), c,
                                                                   d.numpy())
    assert ratio.min() >= lo - 1e-9 and ratio.max() <= hi + 1e-9
    if budget is not None and budget < 128:
        assert ratio.min() < lo + 0.5 * (1 - lo) + 1e-3  # the bound is not loose
    # a budget that breaks the default tolerance says so, with the bound it reached
    assert bool(caught) == (max(1 - lo, hi - 1) > 5e-3)


def test_from_mesh_reads_a_user_file_and_names_bad_input(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    path = tmp_path / "user_dish.stl"
    mesh.export(path)
    with pytest.warns(UserWarning, match="outside the tolerance"):  # 20 vertices, p = 50
        g = tg.SupportGeometry.from_mesh(str(path), 50.0, max_vertices=20, center="centroid")
    assert g.num_vertices == 20 and g.support_bounds[0] > 0.8
    with pytest.raises(ValueError, match="mesh"):
        tg.SupportGeometry.from_mesh(str(tmp_path / "missing.stl"), 50.0)
    with pytest.raises(ValueError, match="max_vertices"):
        tg.SupportGeometry.from_mesh(mesh, 50.0, max_vertices=3)
    with pytest.raises(TypeError, match="mesh"):
        tg.SupportGeometry.from_mesh(np.zeros((4, 3)), 50.0)


def test_fit_polytope_carries_its_bound():
    box = np.array([[x, y, z] for x in (-1, 1) for y in (-2, 2) for z in (-3, 3)], float)
    g = tg.SupportGeometry.fit_polytope(torch.as_tensor(box), 40.0)
    lo, hi = g.support_bounds
    # a box has at most 4 vertices near any direction: the facet count's bound is nearly it
    assert lo == pytest.approx(4 ** (-1 / 80))
    assert 4 ** (1 / 80) - 1e-9 <= hi <= 4 ** (1 / 80) * 1.011
    d = fibonacci_sphere(2000, dtype=F64)
    ratio = g.support(d).numpy() / _hull_support(box, np.zeros(3), d.numpy())
    assert ratio.min() >= lo - 1e-6 and ratio.max() <= hi + 1e-6


@pytest.mark.parametrize("make, diameter, depth", [(dishes.dinner_plate, 0.26, 0.02),
                                                   (dishes.deep_plate, 0.20, 0.05),
                                                   (dishes.saucer, 0.16, 0.016)])
def test_dishes_are_watertight_revolved_meshes_with_a_bounded_model(make, diameter, depth):
    spec = make()
    assert spec.mesh.is_watertight and spec.mesh.volume > 0
    assert 2 * spec.radius == pytest.approx(diameter, abs=1e-9)
    assert spec.depth == pytest.approx(depth, abs=1e-3)
    # the grasp frame: its origin on the rim, the closing axis tilted from the dish axis by
    # the rim's slope
    tilt = math.degrees(math.acos(abs(float(spec.axis[1]))))
    assert 10 < tilt < 60
    from scipy.spatial import Delaunay

    assert Delaunay(np.asarray(spec.mesh.vertices)).find_simplex(np.zeros(3)) >= 0  # on the rim
    g = dishes.dish_geometry(spec)
    assert g.num_vertices <= 64 and g.support_bounds[0] > 0.99 and g.support_bounds[1] < 1.01


def test_user_mesh_file_makes_a_dish(tmp_path):
    mesh = dishes.revolve_profile([(0.0, 0.0), (0.09, 0.0), (0.1, 0.015), (0.095, 0.016),
                                   (0.0, 0.004)])
    path = tmp_path / "bowl.obj"
    mesh.export(path)
    spec = dishes.dish_from_mesh(str(path), "user bowl")
    assert spec.radius == pytest.approx(0.1) and len(spec.touches) == 4
    with pytest.warns(UserWarning, match="outside the tolerance"):  # p = 100 is too smooth
        model = dishes.nominal_model(spec, p=100.0)
    assert model.num_contacts == 1 and model.num_measurements == 6


def _mug():
    """A mug (a cup with a handle on +y), foot on z = 0: its widest point is the handle."""
    cup = dishes.revolve_profile([(0.0, 0.0), (0.04, 0.0), (0.04, 0.09), (0.036, 0.09),
                                  (0.036, 0.004), (0.0, 0.004)])
    handle = trimesh.creation.box((0.012, 0.05, 0.05)).apply_translation((0.0, 0.055, 0.045))
    return trimesh.util.concatenate([cup, handle])


def test_a_handled_object_takes_its_grasp_frame():
    """The rim is not found where the handle is the widest part; the grasp frame given
    (the rim's wall on +x, fingers closing along x, the wrist above) is used as is."""
    mesh = _mug()
    q = tg.axis_angle_to_quaternion(torch.tensor([0.0, 0.0, -math.pi / 2], dtype=F64))
    frame = torch.cat((torch.tensor([0.038, 0.0, 0.08], dtype=F64), q))
    spec = dishes.dish_from_mesh(mesh, "mug", grasp_frame=frame)
    grasp_point = np.array([0.038, 0.0, 0.08])
    moved = spec.mesh.vertices[np.argmin(np.linalg.norm(np.asarray(mesh.vertices) - grasp_point,
                                                        axis=1))]
    near = np.asarray(mesh.vertices)[np.argmin(np.linalg.norm(np.asarray(mesh.vertices)
                                                              - grasp_point, axis=1))]
    R = tg.quaternion_to_matrix(q).numpy()
    np.testing.assert_allclose(moved, R.T @ (near - grasp_point), atol=1e-12)
    np.testing.assert_allclose(spec.axis, R.T @ np.array([0.0, 0.0, 1.0]), atol=1e-12)
    model = dishes.nominal_model(spec, max_vertices=None)
    assert model.num_contacts == 1
    with pytest.raises(ValueError, match="grasp_frame"):
        dishes.dish_from_mesh(mesh, grasp_frame=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="far outside"):
        dishes.dish_from_mesh(mesh, grasp_frame=[38.0, 0.0, 80.0, 1.0, 0.0, 0.0, 0.0])


def test_revolve_profile_rejects_bad_profiles():
    with pytest.raises(ValueError, match="profile"):
        dishes.revolve_profile([(0.0, 0.0), (-0.1, 0.0), (0.0, 0.01)])


mujoco = pytest.importorskip("mujoco")


def test_touches_settle_at_the_force_threshold_and_the_model_explains_them():
    """Four guarded touches reach 15 N; the nominal model at the true offset predicts the
    readings to a few percent (the residual model mismatch), and Gauss-Newton recovers the
    dish's surface to millimetres."""
    spec = dishes.saucer()
    data = dishes.generate_grasps(spec, 2, seed=3)
    forces = data.gamma[..., :3].norm(dim=-1)
    assert bool(((forces > 13) & (forces < 17)).all())
    model = dishes.nominal_model(spec)
    out = model(data.xi, data.gripper_poses, data.gamma)
    rel = (out.predicted - data.gamma).norm(dim=-1) / data.gamma.norm(dim=-1)
    assert float(rel.max()) < 0.1
    prior, bounds = dishes.offset_prior()
    est = tg.make_estimator(model, prior, bounds=bounds)
    r = est(data.gripper_poses, data.noisy_gamma(1e-3, torch.Generator().manual_seed(0)),
            generator=torch.Generator().manual_seed(1))
    assert bool(r.converged.all())
    assert float((r.xi[:, :2] - data.xi[:, :2]).norm(dim=-1).max()) < 5e-3


def _final_pose_in_slot(spec, rack, slot, dy=0.0, dz=0.0, lean_deg=0.0):
    """A dish pose standing in ``slot`` (its lowest point ``dz`` above the base, shifted
    ``dy`` across the slots, leaning ``lean_deg`` about x)."""
    goal = dishes.placement_pose(spec, rack, np.zeros(3), slot, lift=0.0)
    X = dishes._compose(goal, spec.parameterization()(torch.zeros(3, dtype=F64)).numpy())
    if lean_deg:
        q = tg.axis_angle_to_quaternion(torch.tensor([math.radians(lean_deg), 0, 0],
                                                     dtype=F64)).numpy()
        low = np.array([0.0, rack.slot_y(slot), rack.base_top])
        R = dishes._rotation(q)
        X = np.concatenate((R @ (X[:3] - low) + low, dishes._compose(np.r_[0, 0, 0, q],
                                                                     np.r_[0, 0, 0, X[3:]])[3:]))
    X[1] += dy
    X[2] += dz
    return X


def test_success_test_on_known_good_and_known_bad_states():
    spec = dishes.dinner_plate()
    rack = dishes.rack_for(spec)
    good = _final_pose_in_slot(spec, rack, 1)
    assert dishes.placement_success(spec, rack, good, 1, 0.0)[0]
    assert dishes.placement_success(spec, rack, _final_pose_in_slot(spec, rack, 1, lean_deg=1.5),
                                    1, 0.0)[0]
    bad = {
        "the neighbouring slot": (_final_pose_in_slot(spec, rack, 1, dy=rack.pitch), 0.0),
        "on a tine": (_final_pose_in_slot(spec, rack, 1, dy=rack.width / 2 + 0.004,
                                          dz=rack.tine_height), 0.0),
        "hovering": (_final_pose_in_slot(spec, rack, 1, dz=0.01), 0.0),
        "lying down": (_final_pose_in_slot(spec, rack, 1, lean_deg=80), 0.0),
        "driven into a tine": (good, 2e-3),
    }
    for what, (pose, penetration) in bad.items():
        ok, reason = dishes.placement_success(spec, rack, pose, 1, penetration)
        assert not ok, what
        assert reason


def test_placement_with_the_true_offset_succeeds_and_a_wrong_one_fails():
    """The placement controller itself, in MuJoCo: the true offset stands the dish in the
    slot; an offset 15 mm and 10 deg off drives it into the rack or out of the slot."""
    spec = dishes.deep_plate()
    rack = dishes.rack_for(spec)
    xi = np.array([0.01, -0.01, math.radians(8.0)])
    good = dishes.simulate_placement(spec, rack, xi, xi, hold_s=1.0)
    assert good.success, good.reason
    assert good.max_rack_penetration < 1e-3
    bad = dishes.simulate_placement(spec, rack, xi, xi - np.array([0.015, -0.015,
                                                                   math.radians(10.0)]),
                                    hold_s=1.0)
    assert not bad.success

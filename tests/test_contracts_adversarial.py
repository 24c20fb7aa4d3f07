"""Contracts found by an adversarial pass: an out-of-bounds read, stale remembered
models, moves that tunnel, and errors that named nothing (each test fails without its
fix)."""

from __future__ import annotations

import contextlib
import math
import copy

import pytest
import torch

import torchgpe as tg
from torchgpe import _kernels

from estimation._problems import reference_problem

F64 = torch.float64


# ------------------------------------------------------------ a prior of the wrong width
@pytest.mark.parametrize("width", [2, 4])
@pytest.mark.parametrize("method", ["gauss-newton", "particle-filter"])
def test_a_prior_of_the_wrong_width_is_named_with_both_sizes(width, method):
    _, model, fp, gamma = reference_problem()
    prior = tg.uniform_prior([-1e-3] * width, [1e-3] * width)
    kwargs = {"max_step": [1e-3] * 3} if method == "gauss-newton" else {}
    with pytest.raises(ValueError, match=rf"prior .*3 parameters.*\(1, {width}\)"):
        tg.make_estimator(model, prior, method=method, **kwargs)


def test_a_prior_probe_leaves_the_global_generator_alone():
    _, model, _, _ = reference_problem()
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    tg.make_estimator(model, tg.uniform_prior([-1e-3] * 3, [1e-3] * 3))
    assert torch.equal(torch.rand(3), expected)


@pytest.mark.skipif(not _kernels.available(), reason="the compiled kernels are off")
@pytest.mark.parametrize("buffer", ["max_step", "lower", "basis"])
def test_the_compiled_estimator_checks_every_buffer_size(buffer):
    # a buffer resized behind the estimator's back: the C side refuses it, naming sizes,
    # instead of reading past its end
    _, model, fp, gamma = reference_problem()
    prior, bounds = tg.offset_prior([1e-3, 1e-3, 0.01])
    est = tg.make_estimator(model, prior, bounds=bounds, backend="compiled", num_starts=1)
    if buffer == "basis":  # a column more, num_parameters unchanged
        param = copy.deepcopy(model.parameterization)
        param.basis = torch.cat((param.basis, param.basis[:, :1]), 1)
        est.model = model = copy.copy(model)
        model._modules = dict(model._modules, parameterization=param)
    else:
        setattr(est, buffer, torch.ones(4, dtype=F64))
    with pytest.raises(ValueError, match="disagree with its 3 parameters"):
        est(fp, gamma)



# ------------------------------------------------------------ the remembered culled model
def _estimate(model, fp, gamma, broad_phase, backend):
    prior, bounds = tg.offset_prior([0.003, 0.003, 0.05])
    est = tg.make_estimator(model, prior, bounds=bounds, broad_phase=broad_phase,
                            backend=backend)
    return est(fp, gamma, generator=torch.Generator().manual_seed(0)).xi


def _grid_case():
    from estimation.test_broad_phase import _data, _grid_model

    model = _grid_model()
    raised = _grid_model(environment_pose=torch.tensor([0, 0, 0.002, 1, 0, 0, 0], dtype=F64))
    _, fp, gamma = _data(raised, batch=1)
    return model, raised, fp, gamma


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("change", ["environment_pose", "parameterization", "sensor"])
def test_the_culled_model_follows_the_live_model(backend, change):
    model, raised, fp, gamma = _grid_case()
    _estimate(model, fp, gamma, True, backend)  # remembers a culled model
    if change == "environment_pose":
        model.environment_pose = raised.environment_pose.clone()
    elif change == "parameterization":
        model.parameterization = tg.PlanarGraspOffset(
            torch.tensor([0, 0, -0.052, 1, 0, 0, 0], dtype=F64))
    else:
        model.sensor = tg.WristForceTorqueSensor(
            torch.tensor([0.0, 0.0, 0.003, 1.0, 0.0, 0.0, 0.0], dtype=F64))
    culled = _estimate(model, fp, gamma, True, backend)
    full = _estimate(model, fp, gamma, False, backend)
    torch.testing.assert_close(culled, full, rtol=0, atol=1e-9)
    if change == "environment_pose":  # and a fresh model agrees
        torch.testing.assert_close(culled, _estimate(raised, fp, gamma, True, backend),
                                   rtol=0, atol=1e-9)


def test_the_culled_model_follows_a_dtype_change():
    model, _, fp, gamma = _grid_case()
    _estimate(model, fp, gamma, True, "auto")
    model.float()
    fresh = _grid_case()[0].float()
    fp32, g32 = fp.float(), gamma.float()
    torch.testing.assert_close(_estimate(model, fp32, g32, True, "torch"),
                               _estimate(fresh, fp32, g32, True, "torch"), rtol=0, atol=0)


# ------------------------------------------------------------------ guarded moves
@pytest.mark.parametrize("start", [0.25, 0.2, 0.1234])
def test_a_guarded_move_cannot_step_over_a_thin_part(start):
    # a 1 mm pin moved up to 0.3 m onto a 2 mm plate: a scan of the travel steps over it
    pin = tg.SupportGeometry.box([0.0005, 0.0005, 0.0005], p=100.0)
    plate = tg.SupportGeometry.box([0.1, 0.1, 0.001], p=100.0)
    grasp = tg.PlanarGraspOffset(torch.tensor([0, 0, -0.02, 1, 0, 0, 0], dtype=F64))
    model = tg.ContactModel(pin, plate, grasp, tg.WristForceTorqueSensor())
    fp = torch.tensor([[0.0, 0.0, start, 1, 0, 0, 0], [0.01, 0.0, start, 1, 0, 0, 0],
                       [0.2, 0.0, start, 1, 0, 0, 0]], dtype=F64)  # the last one misses
    sim = tg.simulate_readings(model, torch.zeros(3, dtype=F64), fp, approach=[0, 0, -1.0],
                               travel=0.3, generator=torch.Generator().manual_seed(0))
    assert sim.contacts[:, 0].tolist() == [True, True, False]
    assert float(sim.gaps[:2].abs().max()) < 1e-9
    assert bool((sim.gamma[:2].norm(dim=-1) > 0).all()) and float(sim.gamma[2].abs().max()) == 0
    torch.testing.assert_close(sim.frame_poses[2], fp[2])  # no touch: where it was


# ------------------------------------------------------- float32 needles, certified
@pytest.mark.parametrize("kernels", ["auto", "torch"])
def test_a_float32_needle_is_converged_only_where_its_witnesses_meet(kernels):
    # a 1000:1 needle against itself: float32 rotations move its support points further
    # than the certificate allows, so a converged float32 solve must still meet in float64
    from torchgpe.contact.growth_distance import _misses, growth_distance_tangent
    from torchgpe.contact._solver import certify_tolerance

    from _helpers import reference_path

    needle = tg.SupportGeometry.box([0.05, 5e-5, 5e-5], p=10.0)
    n32 = copy.deepcopy(needle).float()
    gen = torch.Generator().manual_seed(9)
    pa, pb = (torch.cat((0.05 * torch.randn(200, 3, generator=gen, dtype=F64),
                         tg.random_quaternion((200,), generator=gen, dtype=F64)), -1)
              for _ in range(2))
    pa, pb = pa.float(), pb.float()
    ctx = reference_path() if kernels == "torch" else contextlib.nullcontext()
    with ctx:
        r = tg.growth_distance(n32, pa, n32, pb)
        rt, d_sigma, _, _ = growth_distance_tangent(
            n32, pa, torch.eye(7)[:3].expand(200, 3, 7).contiguous(), n32, pb)
    for res in (r, rt):
        miss = _misses(res, n32, pa, n32, pb)
        assert bool((miss[res.converged] <= certify_tolerance(torch.float32)).all())
    assert float(d_sigma[~rt.converged].abs().max()) == 0
    assert int(r.converged.sum()) >= 1  # the certificate does not refuse everything
    r64 = tg.growth_distance(needle, pa.double(), needle, pb.double())
    assert int(r64.converged.sum()) >= 180  # float64 solves most, and they meet
    assert float(_misses(r64, needle, pa, needle, pb)[r64.converged].max()) < 1e-8


# ------------------------------------------------------------------------ robots
_AXES_URDF = """<robot name="r">
  <link name="base"/><link name="a"/><link name="b"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0.1 0.2 0.3" rpy="0.3 -0.2 0.1"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0.05 0 0.4"/><axis xyz="1 1 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <transmission name="t1"><type>transmission_interface/SimpleTransmission</type>
    <joint name="j1"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="m1"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>
  <gazebo reference="a"><material>Gazebo/Grey</material></gazebo>
</robot>"""


def _rodrigues(axis, angle):
    k = torch.tensor(axis, dtype=F64)
    k = k / k.norm()
    K = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=F64)
    return torch.eye(3, dtype=F64) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def test_serial_chain_from_urdf_is_exact_in_float64_and_quiet(capfd):
    from torchgpe.forces.robots import _rpy_matrix, serial_chain_from_urdf

    chain = serial_chain_from_urdf(_AXES_URDF, "b")
    assert capfd.readouterr().err == ""  # no "Unknown tag" lines
    q = (0.7, -1.1)
    T = chain.forward_kinematics(torch.tensor([q], dtype=F64)).get_matrix()[0]

    def frame(xyz, rpy, axis, angle):
        M = torch.eye(4, dtype=F64)
        M[:3, :3] = torch.tensor(_rpy_matrix(rpy), dtype=F64) @ _rodrigues(axis, angle)
        M[:3, 3] = torch.tensor(xyz, dtype=F64)
        return M

    expected = (frame([0.1, 0.2, 0.3], [0.3, -0.2, 0.1], [0, 0.6, 0.8], q[0])
                @ frame([0.05, 0, 0.4], [0, 0, 0], [1, 1, 1], q[1]))
    torch.testing.assert_close(T, expected, rtol=0, atol=1e-14)
    R = T[:3, :3]
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=F64), rtol=0, atol=1e-14)


# ------------------------------------------------------------ errors that name things
@pytest.mark.parametrize("build", [
    lambda n: tg.PoseOffset(n, torch.eye(6, dtype=F64)[:, :2]),
    lambda n: tg.PoseOffset.full(n),
    lambda n: tg.PlanarGraspOffset(n),
])
@pytest.mark.parametrize("nominal", [[0, 0, -0.05, 0, 0, 0, 0],
                                     [0, 0, float("nan"), 1, 0, 0, 0]])
def test_a_nominal_without_a_rotation_is_named(build, nominal):
    with pytest.raises(ValueError, match="nominal"):
        build(torch.tensor(nominal, dtype=F64))


@pytest.mark.parametrize("thickness", [0.0, 1e-12, 1e-10])
def test_a_nearly_flat_mesh_is_told_it_is_flat(thickness):
    import trimesh

    verts = trimesh.creation.box([0.1, 0.1, 1.0]).vertices * [1.0, 1.0, thickness]
    mesh = trimesh.Trimesh(verts, trimesh.creation.box().faces, process=False)
    for build in (lambda: tg.SupportGeometry.from_mesh(mesh),
                  lambda: tg.ContactModel.from_meshes(mesh, "floor", tg.PlanarGraspOffset(
                      torch.tensor([0, 0, -0.05, 1, 0, 0, 0], dtype=F64)))):
        with pytest.raises(ValueError, match="flat|coplanar|3-D convex hull") as err:
            build()
        assert "center='centroid'" not in str(err.value)
    tg.SupportGeometry.from_mesh(trimesh.creation.box([0.1, 0.1, 1e-4]))  # thin is fine


def test_a_one_piece_compound_reads_as_its_body():
    import pickle

    import trimesh

    model = tg.ContactModel.from_meshes(trimesh.creation.box([0.02, 0.02, 0.08]), "floor",
                                        tg.PlanarGraspOffset(torch.tensor(
                                            [0, 0, -0.06, 1, 0, 0, 0], dtype=F64)))
    body = model.object_geometry
    piece = body.pieces[0]
    assert body.num_vertices == piece.num_vertices
    assert body.p is piece.p and body.center is piece.center
    assert body.support_bounds == piece.support_bounds is not None
    assert pickle.loads(pickle.dumps(body)).num_vertices == piece.num_vertices
    two = tg.SupportCompound([tg.SupportGeometry.box([1, 1, 1]),
                              tg.SupportGeometry.box([1, 1, 2])])
    with pytest.raises(AttributeError, match=r"2 pieces.*pieces\[k\]\.p"):
        two.p
    with pytest.raises(AttributeError, match="no attribute 'unknown'"):
        body.unknown


@pytest.mark.parametrize("sections", [32, 96])
def test_the_dish_model_meets_its_own_tolerance_by_default(sections, recwarn):
    from torchgpe.datasets import dishes

    profile = [(0.0, 0.003), (0.058, 0.003), (0.060, 0.0), (0.072, 0.0), (0.074, 0.003),
               (0.130, 0.020), (0.085, 0.007), (0.0, 0.007)]
    spec = dishes.dish_from_mesh(dishes.revolve_profile(profile, sections=sections))
    lo, hi = dishes.nominal_model(spec).object_geometry.support_bounds
    assert 1 - dishes.DISH_TOLERANCE <= lo and hi <= 1 + dishes.DISH_TOLERANCE
    assert not [w for w in recwarn if "tolerance" in str(w.message)]

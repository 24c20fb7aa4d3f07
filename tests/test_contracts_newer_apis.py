"""Contracts of the newer APIs: every case here was a silent wrong answer, a crash or an
unnamed error before its fix (each test fails without it)."""

from __future__ import annotations

import copy
import io
import math
import pickle
import threading

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import torchgpe as tg
from torchgpe.applications import GaussNewtonTracker, ParticleFilterTracker, whitened_model
from torchgpe.estimation.model import compiled_model

from estimation._problems import XI_TRUE, make_model, reference_problem, synthetic_problem

F64 = torch.float64


def _agrees_with_the_torch_path(model):
    """The compiled model's residuals (built from the model at this call) are the PyTorch
    path's: no state of an earlier call survives an edit."""
    spec, _, fp, gamma = reference_problem()
    with torch.no_grad():
        compiled = model(XI_TRUE[0], fp, gamma).residual
        model.backend = "torch"
        try:
            reference = model(XI_TRUE[0], fp, gamma).residual
        finally:
            model.backend = "auto"
    torch.testing.assert_close(compiled, reference, rtol=1e-9, atol=1e-12)


# -------------------------------------------- edits the compiled model must see
def _edit(model, route: str, factor: float):
    """Scale one environment piece's vertices by ``factor`` about its growth centre (so
    that the centre stays inside, however many edits) along ``route``."""
    piece = model.environment_geometry.pieces[0]
    c = piece.center.detach().clone()
    if route == "data_mul":
        piece.vertices.data.sub_(c).mul_(factor).add_(c)
    elif route == "data_assign":
        piece.vertices.data = (piece.vertices.data - c) * factor + c
    elif route == "numpy_view":
        view = piece.vertices.numpy()
        view -= c.numpy()
        view *= factor
        view += c.numpy()
    elif route == "friction":
        model.force_layer.friction.data.mul_(factor)
    elif route == "center":
        piece.center.data.add_(1e-4 * (factor - 1))
    else:
        raise AssertionError(route)


@pytest.mark.parametrize("route", ["data_mul", "data_assign", "numpy_view", "friction"])
def test_the_compiled_model_follows_edits_that_bypass_the_version_counter(route):
    _, model = make_model()
    _agrees_with_the_torch_path(model)
    _edit(model, route, 1.05)
    assert torch.equal(compiled_model(model).V_j[0, :model.environment_geometry.pieces[0]
                                                 .num_vertices],
                       model.environment_geometry.pieces[0].centered_vertices.detach())
    _agrees_with_the_torch_path(model)


def test_the_compiled_model_follows_vector_to_parameters():
    _, model = make_model(learnable=True)
    _agrees_with_the_torch_path(model)
    params = list(model.parameters())
    with torch.no_grad():
        torch.nn.utils.vector_to_parameters(
            1.03 * torch.nn.utils.parameters_to_vector(params), params)
    _agrees_with_the_torch_path(model)


def test_a_deep_copy_edited_once_is_estimated_on_its_own_geometry():
    """The copy's version counters match the original's again after one edit: the old key
    handed it the original's arguments, and the estimator reported CONVERGED for the old
    peg. The estimate must equal a fresh model's."""
    spec, model, fp, gamma = reference_problem()
    prior = tg.uniform_prior(-torch.tensor([3e-3, 3e-3, 0.05]), torch.tensor([3e-3, 3e-3, 0.05]))
    # the original's tensors at version 1, the peg's at 2; a deep copy's tensors are at
    # version 1, and one edit brings its peg to 2
    with torch.no_grad():
        for t in model.buffers():
            t.add_(0)
        model.object_geometry.pieces[0].vertices.mul_(1.0)
    gen = torch.Generator().manual_seed(0)
    tg.make_estimator(model, prior)(fp, gamma, generator=gen)  # fills the cache
    twin = copy.deepcopy(model)
    with torch.no_grad():
        twin.object_geometry.pieces[0].vertices.mul_(1.02)
    fresh = copy.deepcopy(twin)
    a = tg.make_estimator(twin, prior)(fp, gamma, generator=torch.Generator().manual_seed(1))
    b = tg.make_estimator(fresh, prior)(fp, gamma, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a.xi, b.xi, rtol=0, atol=1e-12)


def test_a_model_used_by_the_compiled_path_pickles():
    spec, model, fp, gamma = reference_problem()
    out = model(XI_TRUE[0], fp, gamma)  # the compiled path fills the cache
    for blob in (pickle.dumps(model), _saved(model)):
        back = pickle.loads(blob) if isinstance(blob, bytes) else torch.load(
            blob, weights_only=False)
        torch.testing.assert_close(back(XI_TRUE[0], fp, gamma).residual, out.residual)


def _saved(model):
    buf = io.BytesIO()
    torch.save(model, buf)
    buf.seek(0)
    return buf


ROUTES = st.sampled_from(["data_mul", "data_assign", "numpy_view", "friction", "center",
                          "none"])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(ROUTES, st.floats(0.9, 1.1)), min_size=1, max_size=6))
def test_the_compiled_model_under_random_edit_streams(edits):
    _, model = make_model()
    for route, factor in edits:
        if route != "none":
            _edit(model, route, factor)
    _agrees_with_the_torch_path(model)


# ----------------------------------------------------------------- joint-torque memo
@pytest.fixture(scope="module")
def panda_chain():
    from torchgpe.forces.robots import panda_urdf, serial_chain_from_urdf

    return serial_chain_from_urdf(panda_urdf(), "link8")


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2 ** 31 - 1))
def test_joint_torque_memo_under_streams_of_fresh_tensors(panda_chain, seed):
    """Fresh ``q`` tensors reuse freed storage; each must get its own kinematics."""
    sensor = tg.JointTorqueSensor(panda_chain, "link8")
    gen = torch.Generator().manual_seed(seed)
    for _ in range(12):
        q = 0.5 * torch.randn(3, 7, generator=gen, dtype=F64)
        pose, A = sensor._values(q)
        ref_pose, ref_A = sensor._wrench_to_torque(q)
        torch.testing.assert_close(pose, ref_pose, rtol=0, atol=0)
        torch.testing.assert_close(A, ref_A, rtol=0, atol=0)
        del q, pose, A


def test_joint_torque_memo_sees_an_edit_through_numpy_and_threads(panda_chain):
    sensor = tg.JointTorqueSensor(panda_chain, "link8")
    q = torch.zeros(2, 7, dtype=F64)
    sensor._values(q)
    q.numpy()[:] = 0.3
    torch.testing.assert_close(sensor._values(q)[1], sensor._wrench_to_torque(q)[1],
                               rtol=0, atol=0)
    errors = []

    def worker(seed):
        gen = torch.Generator().manual_seed(seed)
        for _ in range(20):
            qq = torch.randn(2, 7, generator=gen, dtype=F64)
            if not torch.equal(sensor._values(qq)[1], sensor._wrench_to_torque(qq)[1]):
                errors.append(seed)

    threads = [threading.Thread(target=worker, args=(s,)) for s in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    pickle.loads(pickle.dumps(sensor))  # the memo's lock does not travel


# --------------------------------------------------------------------------- friction
def _force_problem(gen, m=2, n=6):
    P = torch.randn(4, n, 3 * m, generator=gen, dtype=F64)
    f = torch.zeros(4, 3 * m, dtype=F64)
    f[:, 0::3] = 2.0
    f[:, 1::3] = 1.2  # outside a cone of mu = 0.3: the answer depends on mu
    return P, (P @ f.unsqueeze(-1)).squeeze(-1), torch.zeros(4, m, dtype=F64)


@pytest.mark.parametrize("route", ["in_place", "load_state_dict"])
def test_the_force_layer_solves_for_its_current_friction(gen, route):
    P, gamma, w = _force_problem(gen)
    layer = tg.ContactForceLayer(2, 6, 0.8)
    layer(P, gamma, w)
    if route == "in_place":
        layer.friction.mul_(0.3 / 0.8)
    else:
        layer.load_state_dict(tg.ContactForceLayer(2, 6, 0.3).state_dict())
    ref = tg.ContactForceLayer(2, 6, 0.3)
    torch.testing.assert_close(layer(P, gamma, w), ref(P, gamma, w), rtol=0, atol=1e-12)
    f, *_ = layer.linearize(P, gamma, w, torch.zeros(4, 1, 6, 6, dtype=F64),
                            torch.zeros(4, 1, 2, dtype=F64))
    torch.testing.assert_close(f, ref(P, gamma, w), rtol=0, atol=1e-9)


def test_a_friction_that_left_its_range_is_named(gen):
    layer = tg.ContactForceLayer(2, 6, 0.5)
    layer.friction.fill_(-1.0)
    with pytest.raises(ValueError, match="friction"):
        layer(*_force_problem(gen))


# ------------------------------------------------------------------------ support bounds
def _ratio(g, mesh, d):
    hull = np.asarray(mesh.vertices) - g.center.numpy()
    return (g.support(d) - d @ g.center).numpy() / (hull @ d.numpy().T).max(0)


@pytest.mark.parametrize("name", ["box", "cylinder", "icosphere", "capsule"])
@pytest.mark.parametrize("p", [10.0, 20.0, 50.0, 150.0, None])
def test_support_bounds_hold_on_round_and_flat_meshes(name, p):
    """Every near-maximal vertex adds to eq. 4: a round mesh bulges far beyond the facet
    count's bound (an icosphere at p = 10 by 1.17). The reported bounds must hold, be
    tight, and (p chosen by the tolerance) be within the default 0.5%."""
    import warnings

    import trimesh

    from torchgpe.geometry.support_geometry import MESH_TOLERANCE, fibonacci_sphere

    mesh = {"box": lambda: trimesh.creation.box([0.1, 0.06, 0.04]),
            "cylinder": lambda: trimesh.creation.cylinder(0.03, 0.1, sections=32),
            "icosphere": lambda: trimesh.creation.icosphere(3, 0.05),
            "capsule": lambda: trimesh.creation.capsule(0.1, 0.03)}[name]()
    d = fibonacci_sphere(4000, dtype=F64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = tg.SupportGeometry.from_mesh(mesh, p)
    lo, hi = g.support_bounds
    ratio = _ratio(g, mesh, d)
    assert ratio.min() >= lo - 1e-9 and ratio.max() <= hi + 1e-9
    assert hi <= ratio.max() * 1.02  # and it is tight (4000 directions miss the peak)
    within = max(1 - lo, hi - 1) <= MESH_TOLERANCE * (1 + 1e-9)
    assert within == (not caught)  # a fixed p that breaks the tolerance says so
    if p is None:
        assert within and g.p > 10


# ------------------------------------------------------------------- non-finite readings
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_contact_model_names_non_finite_readings_and_frames(bad):
    spec, model, fp, gamma = reference_problem()
    g = gamma.clone()
    g[0, 1] = bad
    with pytest.raises(ValueError, match="gamma"):
        model(XI_TRUE[0], fp, g)
    f = fp.clone()
    f[1, 0] = bad
    with pytest.raises(ValueError, match="frame_poses"):
        model(XI_TRUE[0], f, gamma)


@pytest.mark.parametrize("tracker_cls", [ParticleFilterTracker, GaussNewtonTracker])
def test_trackers_refuse_non_finite_readings_before_the_belief_moves(tracker_cls):
    spec, model, fp, gamma = reference_problem()
    model = whitened_model(model, 0.1)
    kw = {"generator": torch.Generator().manual_seed(0), "num_particles": 20} \
        if tracker_cls is ParticleFilterTracker else {}
    tr = tracker_cls(model, torch.zeros(3, dtype=F64), torch.diag(torch.tensor(
        [1e-6, 1e-6, 1e-4], dtype=F64)), 1e-8 * torch.eye(3, dtype=F64), **kw)
    before = copy.deepcopy(tr.__dict__.get("particles", tr.xi))
    g = gamma[:1].clone()
    g[0, 0] = float("nan")
    with pytest.raises(ValueError, match="gamma"):
        tr(fp[:1], g)
    after = tr.__dict__.get("particles", tr.xi)
    assert torch.equal(before, after)


# --------------------------------------------------------------- covariance statistics
@pytest.mark.parametrize("N", [19, 21, 40, 101])
def test_calibration_covers_its_level_in_sample(gen, N):
    """The split-conformal rank ceil((N + 1) level): in-sample coverage >= level (the
    interpolated quantile gave 0.90 at N = 10 and 0.905 at N = 21 for 0.95)."""
    from torchgpe.estimation import calibrate_covariance, coverage

    err = torch.randn(N, 3, generator=gen, dtype=F64) * torch.tensor([1.0, 2.0, 0.5])
    cov = 0.3 * torch.eye(3, dtype=F64).expand(N, 3, 3)
    cal = calibrate_covariance(err, cov, level=0.95)
    assert coverage(err, cal.apply(cov), 0.95) >= 0.95


def test_calibration_refuses_too_few_estimates_for_its_level(gen):
    from torchgpe.estimation import calibrate_covariance

    err = torch.randn(10, 3, generator=gen, dtype=F64)
    with pytest.raises(ValueError, match="at least 19"):
        calibrate_covariance(err, torch.eye(3, dtype=F64).expand(10, 3, 3), level=0.95)


def test_an_indefinite_covariance_is_no_covariance():
    from torchgpe.estimation import coverage, mahalanobis2

    e = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=F64)
    indefinite = torch.diag(torch.tensor([1.0, -1.0], dtype=F64)).expand(2, 2, 2)
    assert bool(torch.isinf(mahalanobis2(e, indefinite)).all())
    assert coverage(e, indefinite, 0.9) == 0.0


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(level=1.5), ValueError, "level"), (dict(level=float("nan")), ValueError, "level"),
    (dict(zero_column=True), ValueError, "error"),
    (dict(float32=True), TypeError, "dtype")])
def test_calibration_names_its_bad_arguments(gen, kwargs, error, match):
    from torchgpe.estimation import calibrate_covariance

    err = torch.randn(40, 2, generator=gen, dtype=F64)
    if kwargs.pop("zero_column", False):
        err[:, 1] = 0
    if kwargs.pop("float32", False):
        err = err.float()
    with pytest.raises(error, match=match):
        calibrate_covariance(err, torch.eye(2, dtype=F64).expand(40, 2, 2), **kwargs)


@pytest.mark.parametrize("dof", [float("inf"), float("nan"), 0, 1.5, "2"])
def test_chi2_quantile_names_dof(dof):
    from torchgpe.estimation import chi2_quantile

    with pytest.raises(ValueError, match="dof"):
        chi2_quantile(0.9, dof)


def test_float32_laplace_covariance_matches_float64():
    """A well-posed J whose columns differ in units (metres against radians): the raw
    J^T J condition test called it unobservable in float32."""
    from types import SimpleNamespace

    from torchgpe.estimation.uncertainty import covariance_from_jacobian

    gen = torch.Generator().manual_seed(3)
    J = torch.randn(30, 3, generator=gen, dtype=F64) * torch.tensor([3e3, 3e3, 2.0])
    model = SimpleNamespace(whitener=torch.eye(6), num_measurements=6)
    c64 = covariance_from_jacobian(model, J, torch.zeros(30, dtype=F64), 5)
    c32 = covariance_from_jacobian(model, J.float(), torch.zeros(30), 5)
    assert c32.dtype == torch.float32 and bool(torch.isfinite(c32).all())
    torch.testing.assert_close(c32.double(), c64, rtol=1e-4, atol=0)
    singular = J.clone()
    singular[:, 2] = singular[:, 0] * 1e-3
    assert bool(torch.isinf(covariance_from_jacobian(model, singular.float(),
                                                     torch.zeros(30), 5)).all())


# ----------------------------------------------------------------------- the initialiser
def _init_data(N=8, T=3):
    gen = torch.Generator().manual_seed(0)
    return (torch.randn(N, T, 7, generator=gen, dtype=F64),
            torch.randn(N, T, 6, generator=gen, dtype=F64),
            torch.randn(N, 3, generator=gen, dtype=F64))


@pytest.mark.parametrize("case, match", [("one", "xi"), ("width", "xi"), ("nan", "xi"),
                                         ("validation", "validation xi"),
                                         ("noise", "noise_std")])
def test_train_initializer_names_bad_training_data(case, match):
    from torchgpe.applications import LearnedInitializer, train_initializer

    init = LearnedInitializer(3, 6, 3, hidden=(8,))
    fp, g, xi = _init_data()
    kw = {}
    if case == "one":
        fp, g, xi = fp[:1], g[:1], xi[:1]
    elif case == "width":
        xi = xi[:, :1]
    elif case == "nan":
        xi = xi.clone()
        xi[2, 0] = float("nan")
    elif case == "validation":
        kw["validation"] = (fp, g, xi[:, :2])
    else:
        kw["noise_std"] = [0.1, 0.2]
    with pytest.raises(ValueError, match=match):
        train_initializer(init, fp, g, xi, epochs=1, **kw)


def test_learnable_noise_names_a_wrong_channel_count():
    from torchgpe.applications import learnable_noise

    _, model = make_model()
    with pytest.raises(ValueError, match="std"):
        learnable_noise(model, std=[0.1, 0.2])


# -------------------------------------------------------------------- convex decomposition
@pytest.mark.parametrize("case, match", [("out_of_range", "index"), ("negative", "index"),
                                         ("no_faces", "faces"), ("open", "watertight")])
def test_convex_decomposition_rejects_what_coacd_would_crash_or_hang_on(case, match):
    import trimesh

    from torchgpe.geometry import convex_decomposition

    box = trimesh.creation.box([1.0, 1.0, 1.0])
    v, f = np.asarray(box.vertices), np.asarray(box.faces).copy()
    if case == "out_of_range":
        f[0, 0] = 99
    elif case == "negative":
        f[0, 0] = -1
    elif case == "no_faces":
        f = np.zeros((0, 3), dtype=np.int64)
    else:
        f = f[:-1]
    with pytest.raises(ValueError, match=match):
        convex_decomposition((v, f), cache_dir=False)


def test_convex_decomposition_warns_on_an_open_mesh_it_decomposes_as_it_is():
    import trimesh

    from torchgpe.geometry import convex_decomposition

    box = trimesh.creation.box([1.0, 1.0, 1.0])
    open_box = (np.asarray(box.vertices), np.asarray(box.faces)[:-1])
    with pytest.warns(UserWarning, match="not watertight"):
        pieces = convex_decomposition(open_box, cache_dir=False, preprocess_mode="off",
                                      threshold=0.5)
    assert len(pieces) >= 1


# ------------------------------------------------------------------- trackers and priors
def test_gauss_newton_tracker_runs_in_float32():
    spec, model = make_model(dtype=torch.float32)
    _, model64 = make_model()
    fp, gamma = synthetic_problem(model64, spec, XI_TRUE[0])
    model = whitened_model(model, 0.1)
    tr = GaussNewtonTracker(model, torch.zeros(3), torch.diag(torch.tensor(
        [1e-6, 1e-6, 1e-4])), 1e-8 * torch.eye(3))
    for t in range(3):
        tr(fp[t:t + 1].float(), gamma[t:t + 1].float())
    assert bool(torch.isfinite(tr.xi).all())


@pytest.mark.parametrize("size", [1, 4])
def test_a_prior_of_the_wrong_size_is_refused(size):
    _, model = make_model()
    term = tg.PriorTerm(torch.zeros(size, dtype=F64), std=torch.ones(size, dtype=F64))
    with pytest.raises(ValueError, match="terms"):
        model.with_terms([term])
    with pytest.raises(ValueError, match="terms"):
        tg.ContactModel(model.object_geometry, model.environment_geometry,
                        model.parameterization, model.sensor, terms=[term])


def test_the_compiled_estimator_checks_its_prior_buffers():
    spec, model, fp, gamma = reference_problem()
    model = model.with_terms([tg.PriorTerm(torch.zeros(3, dtype=F64),
                                           std=torch.ones(3, dtype=F64))])
    model.terms[0].mean = torch.zeros(1, dtype=F64)  # shrunk behind the model's back
    prior = tg.uniform_prior(-torch.ones(3), torch.ones(3))
    with pytest.raises(ValueError, match="PriorTerm"):
        tg.make_estimator(model, prior, num_starts=1)(fp, gamma)


def test_priors_and_bounds_take_lists_arrays_and_tensors_and_name_a_wrong_type():
    _, model = make_model()
    lo, hi = [-1e-3, -1e-3, -0.01], [1e-3, 1e-3, 0.01]
    for box in ((lo, hi), (np.array(lo), np.array(hi)), (torch.tensor(lo), torch.tensor(hi))):
        tg.make_estimator(model, tg.uniform_prior(*box), bounds=box)
    with pytest.raises(TypeError, match="prior"):
        tg.make_estimator(model, (lo, hi))
    with pytest.raises(TypeError, match="low"):
        tg.uniform_prior("abc", hi)
    with pytest.raises(TypeError, match="bounds"):
        tg.make_estimator(model, tg.uniform_prior(lo, hi), bounds=3.0)


# -------------------------------------------------------------------------- mesh helpers
@pytest.mark.parametrize("profile, sections, match", [
    ([(0.0, 0.0), (0.1, 0.0), (0.1, 0.01)], 0, "sections"),
    ([(0.0, 0.0), (0.1, 0.0), (0.1, 0.01)], 1, "sections"),
    ([(0.0, 0.0), (0.1, 0.0), (0.1, 0.01)], 3.5, "sections"),
    ([(0.0, 0.0), (0.0, 0.1), (0.0, 0.2)], 16, "axis"),
    ([(0.0, 0.0), (float("nan"), 0.0), (0.1, 0.01)], 16, "finite"),
    ([(0.0, 0.0), (0.05, 0.0), (0.1, 0.0)], 16, "area"),
    ([(0.0, 0.0), (0.1, 0.1), (0.1, 0.0), (0.02, 0.12)], 16, "cross")])
def test_revolve_profile_names_bad_profiles(profile, sections, match):
    from torchgpe.datasets.dishes import revolve_profile

    with pytest.raises(ValueError, match=match):
        revolve_profile(profile, sections)


@pytest.fixture(scope="module")
def plate_mesh():
    from torchgpe.datasets.dishes import revolve_profile

    return revolve_profile([(0.0, 0.0), (0.09, 0.0), (0.1, 0.015), (0.095, 0.016),
                            (0.0, 0.004)])


@pytest.mark.parametrize("kwargs, match", [
    (dict(friction=-1.0), "friction"), (dict(mass=0.0), "mass"),
    (dict(tilt_deg=float("nan")), "tilt_deg"), (dict(grasp_inset=0.1), "grasp_inset")])
def test_dish_from_mesh_names_bad_settings(plate_mesh, kwargs, match):
    from torchgpe.datasets.dishes import dish_from_mesh

    with pytest.raises(ValueError, match=match):
        dish_from_mesh(plate_mesh, **kwargs)


def test_mesh_readers_name_a_wrong_type_and_an_unreadable_file(tmp_path):
    from torchgpe.datasets.dishes import dish_from_mesh

    with pytest.raises(TypeError, match="mesh"):
        dish_from_mesh(42)
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid nothing\nthis is not an stl\n")
    for call in (lambda: dish_from_mesh(str(bad)),
                 lambda: tg.SupportGeometry.from_mesh(str(bad), 20.0)):
        with pytest.raises(ValueError, match="mesh"):
            call()


@pytest.mark.parametrize("budget", [4, 5])
def test_from_mesh_names_a_vertex_budget_below_the_axis_extremes(budget):
    import trimesh

    with pytest.raises(ValueError, match="max_vertices"):
        tg.SupportGeometry.from_mesh(trimesh.creation.icosphere(2, 0.05), 20.0,
                                     max_vertices=budget)


@pytest.mark.parametrize("kwargs", [dict(p_min=300.0, p_max=400.0), dict(vertices="bogus")])
def test_learnable_geometry_leaves_the_body_unchanged_when_it_refuses(kwargs):
    from torch.nn.utils import parametrize

    from torchgpe.geometry import learnable_geometry

    body = tg.SupportGeometry.box([0.02, 0.03, 0.04], p=20.0)
    with pytest.raises(ValueError):
        learnable_geometry(body, **kwargs)
    assert not parametrize.is_parametrized(body) and not list(body.parameters())
    learnable_geometry(body)  # a corrected retry works
    assert parametrize.is_parametrized(body, "vertices")


# ------------------------------------------------------------------------------ robots
def test_serial_chain_from_urdf_takes_a_path_and_names_a_wrong_end_link(tmp_path):
    from torchgpe.forces.robots import (PANDA_GRASPTARGET, PANDA_GRIPPER, panda_urdf,
                                        serial_chain_from_urdf)

    path = tmp_path / "panda.urdf"
    path.write_text(panda_urdf(PANDA_GRASPTARGET))
    chain = serial_chain_from_urdf(path, "tool")
    same = serial_chain_from_urdf(str(path), "tool")
    q = torch.zeros(1, 7, dtype=F64)
    T = chain.forward_kinematics(q).get_matrix()
    torch.testing.assert_close(T, same.forward_kinematics(q).get_matrix())
    flange = serial_chain_from_urdf(panda_urdf(), "link8").forward_kinematics(q).get_matrix()
    offset = torch.linalg.solve(flange[0], T[0])
    assert float(offset[2, 3]) == pytest.approx(0.105, abs=1e-12)
    grip = serial_chain_from_urdf(panda_urdf(PANDA_GRIPPER), "tool").forward_kinematics(q)
    assert float(torch.linalg.solve(flange[0], grip.get_matrix()[0])[2, 3]) == pytest.approx(
        0.1034, abs=1e-12)
    with pytest.raises(ValueError, match="end_link"):
        serial_chain_from_urdf(path, "gripper")
    with pytest.raises(ValueError, match="urdf"):
        serial_chain_from_urdf(tmp_path / "missing.urdf", "tool")


# ---------------------------------------------------------------------- estimators, misc
def test_the_particle_filter_takes_the_documented_covariance_keyword():
    spec, model, fp, gamma = reference_problem()
    prior = tg.uniform_prior(-torch.tensor([3e-3, 3e-3, 0.05]), torch.tensor([3e-3, 3e-3, 0.05]))
    kw = dict(num_particles=10, num_rounds=2)
    gen = torch.Generator
    with_cov = tg.make_estimator(model, prior, "particle-filter", covariance=True, **kw)(
        fp, gamma, generator=gen().manual_seed(0))
    without = tg.make_estimator(model, prior, "particle-filter", covariance=False, **kw)(
        fp, gamma, generator=gen().manual_seed(0))
    assert with_cov.covariance.shape == (3, 3) and without.covariance is None
    torch.testing.assert_close(with_cov.xi, without.xi, rtol=0, atol=0)


def test_map_tasks_names_bad_workers_and_weights():
    from torchgpe.datasets import map_tasks

    with pytest.raises(ValueError, match="max_workers"):
        map_tasks(abs, [(1,), (2,)], max_workers=True)
    with pytest.raises(ValueError, match="weights"):
        map_tasks(abs, [(1,), (2,)], executor="serial", weights=[1], progress=True)


# ---------------------------------------------------------------- NaN at every entry point
NON_FINITE = st.sampled_from([float("nan"), float("inf"), -float("inf")])


@settings(max_examples=20, deadline=None)
@given(NON_FINITE, st.integers(0, 2), st.sampled_from(["xi", "frame_poses", "gamma"]))
def test_non_finite_values_are_named_at_the_model(value, index, which):
    spec, model, fp, gamma = _REF
    args = {"xi": XI_TRUE[0].clone(), "frame_poses": fp.clone(), "gamma": gamma.clone()}
    args[which].view(-1)[index] = value
    with pytest.raises(ValueError, match=which):
        model(args["xi"], args["frame_poses"], args["gamma"])
    if which != "xi":
        prior = tg.uniform_prior(-torch.ones(3) * 1e-3, torch.ones(3) * 1e-3)
        for method in ("gauss-newton", "particle-filter"):
            with pytest.raises(ValueError, match=which):
                tg.make_estimator(model, prior, method)(args["frame_poses"], args["gamma"])


_REF = reference_problem()


@settings(max_examples=10, deadline=None)
@given(NON_FINITE, st.sampled_from(["error", "covariance"]))
def test_non_finite_calibration_data_are_left_out_or_named(value, which):
    from torchgpe.estimation import calibrate_covariance

    gen = torch.Generator().manual_seed(0)
    err = torch.randn(40, 2, generator=gen, dtype=F64)
    cov = torch.eye(2, dtype=F64).expand(40, 2, 2).clone()
    (err if which == "error" else cov)[0, 0] = value
    cal = calibrate_covariance(err, cov)  # the bad estimate is left out, as documented
    assert cal.num_samples == 39 and math.isfinite(cal.scale)


def test_constructors_take_lists_arrays_and_tensors_and_name_a_wrong_type():
    pose = [0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0]
    for value in (pose, np.array(pose), torch.tensor(pose, dtype=F64)):
        tg.PlanarGraspOffset(value)
        tg.WristForceTorqueSensor(offset=value)
        tg.PriorTerm(value[:3], std=[1.0, 2.0, 3.0])
    _, model = make_model()
    again = tg.ContactModel(model.object_geometry, model.environment_geometry,
                            model.parameterization, model.sensor,
                            environment_pose=list(model.environment_pose.tolist()))
    torch.testing.assert_close(again.environment_pose, model.environment_pose)
    for bad in ("abc", {"x": 1}, [object()]):
        with pytest.raises(ValueError, match="nominal"):
            tg.PlanarGraspOffset(bad)
        with pytest.raises(ValueError, match="mean"):
            tg.PriorTerm(bad, std=[1.0])

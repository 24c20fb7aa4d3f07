"""Continuation in p and in the cone smoothing: bodies at another p, sharpened models, and
the estimator's stages (both paths, the implicit derivative at the final stage)."""

import pytest
import torch

import torchgpe as tg
from torchgpe import _kernels
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.geometry import SupportGeometry
from torchgpe.geometry.support_geometry import support_ratio_bound

F64 = torch.float64


@pytest.fixture(scope="module")
def rect():
    spec = pih.rect_peg()
    return spec, pih.generate_datasets(spec, 3, seed=0)


def test_a_fitted_polytope_at_another_p_is_the_fit_at_that_p():
    spec = pih.hex_peg()
    v = torch.as_tensor(spec.peg_vertices, dtype=F64)
    body = SupportGeometry.fit_polytope(v, 150.0)
    sharp, ref = body.at_p(1000.0), SupportGeometry.fit_polytope(v, 1000.0)
    torch.testing.assert_close(sharp.vertices, ref.vertices, rtol=0, atol=1e-15)
    assert float(sharp.p) == 1000.0 and torch.equal(sharp.center, ref.center)
    assert sharp.support_bounds == pytest.approx(ref.support_bounds, rel=1e-12)
    # a body given by its vertices keeps them
    box = SupportGeometry.box([0.01, 0.02, 0.03], 20.0)
    assert torch.equal(box.at_p(200.0).vertices, box.vertices)
    assert box.at_p(200.0).support_bounds is None


def test_a_mesh_body_at_another_p_keeps_certified_bounds():
    trimesh = pytest.importorskip("trimesh")
    body = SupportGeometry.from_mesh(trimesh.creation.cylinder(0.02, 0.1, sections=32))
    sharp = body.at_p(1000.0)
    lo, hi = sharp.support_bounds
    # within the looser independent bound of the same vertices and source (support_ratio_bound
    # is within 0.5% of the supremum), and above every sampled direction's ratio
    V = sharp.centered_vertices.numpy()
    source = body._bounds_source[1]
    assert 1.0 < hi <= support_ratio_bound(V, source, 1000.0) + 1e-12
    d = torch.nn.functional.normalize(torch.randn(4000, 3, generator=torch.Generator()
                                                  .manual_seed(0), dtype=F64), dim=-1)
    ratio = (sharp.support(d) - d @ sharp.center) / torch.as_tensor(
        (source @ d.numpy().T).max(0))
    assert float(ratio.min()) >= lo - 1e-12 and float(ratio.max()) <= hi + 1e-12
    assert max(1 - lo, hi - 1) < max(1 - body.support_bounds[0], body.support_bounds[1] - 1)


def test_at_p_is_differentiable_in_a_learnable_body():
    v = torch.as_tensor(pih.rect_peg().peg_vertices, dtype=F64)
    body = SupportGeometry.fit_polytope(v, 150.0, learnable=True)
    d = torch.nn.functional.normalize(torch.randn(5, 3, generator=torch.Generator()
                                                  .manual_seed(1), dtype=F64), dim=-1)

    def support(vertices):
        body.vertices.data.copy_(vertices.detach())  # the same body, with these values
        sharp = body.at_p(400.0)
        # the derivative flows to the body's parameter
        g, = torch.autograd.grad(sharp.support(d).sum(), body.vertices, create_graph=False)
        return g

    g = support(body.vertices.detach().clone())
    h = 1e-7
    e = torch.zeros_like(body.vertices)
    e[0, 0] = h
    base = body.vertices.detach().clone()
    with torch.no_grad():
        body.vertices.copy_(base + e)
        up = body.at_p(400.0).support(d).sum()
        body.vertices.copy_(base - e)
        down = body.at_p(400.0).support(d).sum()
        body.vertices.copy_(base)
    assert float(g[0, 0]) == pytest.approx(float((up - down) / (2 * h)), rel=1e-5, abs=1e-9)


def test_a_sharpened_model_shares_all_but_its_bodies_and_cones(rect):
    spec, _ = rect
    model = pih.nominal_model(spec)
    sharp = model.sharpened(20 / 3, 1e-4)
    assert sharp.sensor is model.sensor and sharp.parameterization is model.parameterization
    for pc in list(sharp.object_geometry.pieces) + list(sharp.environment_geometry.pieces):
        assert float(pc.p) == 1000.0
    assert sharp.force_layer.smoothing == pytest.approx(1e-7)
    assert model.force_layer.smoothing == 1e-3 and float(model.object_geometry.p) == 150.0
    capped = model.sharpened(100.0, max_p=600.0)
    assert float(capped.object_geometry.p) == 600.0 and capped.force_layer is model.force_layer
    with pytest.raises(ValueError, match="p_factor"):
        model.sharpened(0.5)
    with pytest.raises(ValueError, match="smoothing_factor"):
        model.sharpened(2.0, -1.0)


def test_the_estimator_sharpens_where_the_data_pays_for_it(rect):
    """Low noise on MuJoCo data (sharp geometry): the sharper stages are kept and the error
    falls several times; high noise: the cost hardly changes, the model's own bodies stay.
    The result names the schedule and each problem's stage."""
    spec, data = rect
    model = pih.nominal_model(spec)
    prior, bounds = pih.offset_prior()
    low = data.noisy_gamma(1e-3, torch.Generator().manual_seed(17))
    plain = tg.make_estimator(model, prior, bounds=bounds, sharpen=None)(
        data.gripper_poses, low, generator=torch.Generator().manual_seed(1))
    est = tg.make_estimator(model, prior, bounds=bounds)
    sharp = est(data.gripper_poses, low, generator=torch.Generator().manual_seed(1))
    assert sharp.schedule == ((1.0, 1.0), (1.0, 1e-4), (20 / 3, 1e-4))
    assert sharp.stage.tolist() == [2, 2, 2] and plain.stage.tolist() == [0, 0, 0]
    assert bool(sharp.converged.all())
    err = lambda r: (r.xi.detach() - data.xi)[:, :2].norm(dim=-1)  # noqa: E731
    assert float(err(sharp).max()) < 0.2 * float(err(plain).min())
    high = data.noisy_gamma(0.1, torch.Generator().manual_seed(17))
    r = est(data.gripper_poses, high, generator=torch.Generator().manual_seed(1))
    assert r.stage.tolist() == [0, 0, 0]


def test_readings_from_the_smooth_model_keep_its_bodies(rect):
    """When the model is the truth (readings simulated from it), a sharper body explains
    them worse: the p stage is not kept."""
    spec, data = rect
    model = pih.nominal_model(spec)
    prior, bounds = pih.offset_prior()
    sim = tg.simulate_readings(model, data.xi, data.gripper_poses, noise_std=1e-3,
                               generator=torch.Generator().manual_seed(2))
    r = tg.make_estimator(model, prior, bounds=bounds)(sim.frame_poses, sim.gamma,
                                                       generator=torch.Generator().manual_seed(3))
    assert bool((r.stage <= 1).all()) and bool(r.converged.all())


@pytest.mark.skipif(not _kernels.available(), reason="kernels disabled")
def test_both_paths_take_the_same_stages(rect):
    spec, data = rect
    prior, bounds = pih.offset_prior()
    gamma = data.noisy_gamma(1e-3, torch.Generator().manual_seed(5))
    runs = []
    for backend in ("compiled", "torch"):
        est = tg.make_estimator(pih.nominal_model(spec), prior, bounds=bounds,
                                damping_factors=(1.0,), backend=backend)
        runs.append(est(data.gripper_poses, gamma, generator=torch.Generator().manual_seed(3)))
    a, b = runs
    assert a.backend == "compiled" and b.backend == "torch"
    assert torch.equal(a.stage, b.stage) and torch.equal(a.iterations, b.iterations)
    torch.testing.assert_close(a.xi, b.xi, rtol=0, atol=1e-9)
    torch.testing.assert_close(a.cost, b.cost, rtol=1e-9, atol=1e-15)


def test_the_implicit_derivative_holds_at_the_final_stage(rect):
    """d xi* / d gamma at a sharpened stage against central differences of re-estimates
    (both at the same stage; tight tolerances and a Newton polish)."""
    spec, data = rect
    model = pih.nominal_model(spec)
    prior, bounds = pih.offset_prior()
    fp, gamma = data.gripper_poses[0], data.noisy_gamma(
        1e-3, torch.Generator().manual_seed(17))[0]
    est = tg.make_estimator(model, prior, bounds=bounds, tol=1e-12, newton_polish=2)
    g = gamma.clone().requires_grad_(True)
    r = est(fp, g, generator=torch.Generator().manual_seed(1))
    assert int(r.stage) == 2
    d = torch.randn(gamma.shape, generator=torch.Generator().manual_seed(4), dtype=F64)
    (jvp,) = torch.autograd.grad(r.xi, g, torch.ones(3, dtype=F64))
    analytic = float((jvp * d).sum())
    h = 1e-5
    with torch.no_grad():
        up = est(fp, gamma + h * d, initial_xi=r.xi.detach()[None])
        down = est(fp, gamma - h * d, initial_xi=r.xi.detach()[None])
    assert int(up.stage) == int(down.stage) == 2
    numeric = float((up.xi - down.xi).sum() / (2 * h))
    assert analytic == pytest.approx(numeric, rel=2e-2, abs=1e-3 * abs(numeric) + 1e-9)


def test_sharpen_options_are_checked(rect):
    spec, _ = rect
    model = pih.nominal_model(spec)
    prior, bounds = pih.offset_prior()
    for bad in ("sharp", [(0.5, 1.0)], [(2.0, 2.0)], [1.0]):
        with pytest.raises(ValueError, match="sharpen"):
            tg.make_estimator(model, prior, bounds=bounds, sharpen=bad)
    with pytest.raises(ValueError, match="sharpen_ratio"):
        tg.make_estimator(model, prior, bounds=bounds, sharpen_ratio=1.5)
    est = tg.make_estimator(model, prior, bounds=bounds, sharpen=[(2, 0.5)])
    assert est.schedule() == ((1.0, 1.0), (2.0, 0.5))
    assert tg.make_estimator(model, prior, sharpen=None).schedule() == ((1.0, 1.0),)

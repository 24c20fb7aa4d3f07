"""The bi-level estimator: model Jacobians, recovery of a known xi, implicit derivatives."""

from __future__ import annotations

import math

import pytest
import torch

import torchgpe as tg
from torchgpe import _kernels
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.estimation import (PlanarGraspOffset, cost_gradient, cost_hessian,
                                 model_jacobian)

from _problems import F64, XI_TRUE, make_model, reference_problem, synthetic_problem


@pytest.fixture(scope="module")
def problem():
    spec, model = make_model()
    data = [synthetic_problem(model, spec, XI_TRUE[i]) for i in range(XI_TRUE.shape[0])]
    fp = torch.stack([d[0] for d in data])
    gamma = torch.stack([d[1] for d in data])
    return spec, model, fp, gamma


def test_planar_grasp_offset():
    nominal = torch.tensor([0.0, 0.0, -0.06, 1.0, 0.0, 0.0, 0.0], dtype=F64)
    param = PlanarGraspOffset(nominal, closing_axis=1)
    torch.testing.assert_close(param(torch.zeros(3, dtype=F64)), nominal)
    pose = param(torch.tensor([0.01, 0.02, 0.3], dtype=F64))
    torch.testing.assert_close(pose[:3], torch.tensor([0.01, 0.0, -0.04], dtype=F64))
    R = tg.quaternion_to_matrix(pose[3:])
    torch.testing.assert_close(R @ torch.tensor([0.0, 1.0, 0.0], dtype=F64),
                               torch.tensor([0.0, 1.0, 0.0], dtype=F64))  # about y only
    assert math.isclose(float(torch.acos((R.trace() - 1) / 2)), 0.3, rel_tol=1e-12)
    xi = torch.randn(4, 3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(param, (xi,))
    with pytest.raises(ValueError, match="closing_axis"):
        PlanarGraspOffset(nominal, closing_axis=3)
    with pytest.raises(ValueError, match="xi"):
        param(torch.zeros(2, dtype=F64))


def test_sensor_map_stacks_wrench_maps(gen):
    sensor = tg.WristForceTorqueSensor()
    pts = torch.randn(5, 4, 3, generator=gen, dtype=F64)
    nrm = torch.nn.functional.normalize(torch.randn(5, 4, 3, generator=gen, dtype=F64), dim=-1)
    fp = torch.cat((torch.randn(5, 3, generator=gen, dtype=F64),
                    tg.random_quaternion((5,), generator=gen, dtype=F64)), -1)
    P = sensor(pts, nrm, fp)
    assert P.shape == (5, 6, 12)
    for k in range(4):
        torch.testing.assert_close(P[..., 3 * k:3 * k + 3], tg.wrench_map(pts[:, k], nrm[:, k], fp))


def test_residuals_vanish_at_the_truth(problem):
    _, model, fp, gamma = problem
    out = model(XI_TRUE, fp, gamma)
    assert bool(out.converged.all())
    assert float(out.gaps.min()) > -1e-9
    assert float(out.cost.max()) < 1e-10  # the ridge and barrier of the force problem
    off = model(XI_TRUE + torch.tensor([5e-4, 0.0, 0.0], dtype=F64), fp, gamma)
    assert bool((off.cost > 1e-5).all())


def test_forward_mode_jacobian_matches_finite_differences(problem):
    _, model, fp, gamma = problem
    xi = XI_TRUE + torch.tensor([3e-4, -2e-4, 0.01], dtype=F64)
    out, J = model_jacobian(model, xi, fp, gamma)
    torch.testing.assert_close(out.residual, model(xi, fp, gamma).residual)
    h = 1e-7
    cols = []
    for j in range(3):
        e = torch.zeros(3, dtype=F64)
        e[j] = h
        cols.append((model(xi + e, fp, gamma).residual - model(xi - e, fp, gamma).residual)
                    / (2 * h))
    J_fd = torch.stack(cols, -1)
    torch.testing.assert_close(J, J_fd, rtol=1e-4, atol=1e-4 * float(J_fd.abs().max()))


@pytest.mark.parametrize("factors", ["auto", (1.0,), (0.1, 1.0, 10.0)])
def test_gauss_newton_recovers_a_known_offset(problem, factors):
    _, model, fp, gamma = problem
    prior, bounds = pih.offset_prior()
    est = tg.GaussNewtonEstimator(model, prior, bounds=bounds, max_iterations=50, tol=1e-12,
                                  step_tol=1e-11, damping_factors=factors)
    res = est(fp, gamma, generator=torch.Generator().manual_seed(3))
    assert res.xi.shape == (2, 3) and res.forces.shape == (2, 3, 3 * model.num_contacts)
    assert res.start_costs.shape == (2, 3)
    assert bool(res.converged.all())
    # exact up to the ridge and barrier of the force problem (cost ~1e-11 at the truth)
    err = (res.xi - XI_TRUE).abs()
    assert float(err[:, :2].max()) < 2e-6 and float(err[:, 2].max()) < 2e-5
    assert float(res.cost.max()) < 1e-10
    # one problem alone gives the same estimate as in the batch
    one = est(fp[1], gamma[1], generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(one.xi, res.xi[1], rtol=0, atol=1e-7)


def test_particle_filter_shares_the_interface(problem):
    _, model, fp, gamma = problem
    prior, bounds = pih.offset_prior()
    gn = tg.make_estimator(model, prior, "gauss-newton", bounds=bounds)
    pf = tg.make_estimator(model, prior, "particle-filter", num_particles=25, bounds=bounds)
    assert isinstance(pf, tg.ParticleFilterEstimator)
    r_pf = pf(fp, gamma, generator=torch.Generator().manual_seed(1))
    r_gn = gn(fp, gamma, generator=torch.Generator().manual_seed(1))
    for r in (r_pf, r_gn):
        assert r.xi.shape == (2, 3) and r.cost.shape == (2,)
        assert bool(torch.isfinite(r.cost).all())
    # the particle filter gets near the truth, Gauss-Newton to it
    assert float((r_pf.xi[:, :2] - XI_TRUE[:, :2]).norm(dim=-1).max()) < 2e-3
    assert float(r_gn.cost.max()) <= float(r_pf.cost.max())
    with pytest.raises(ValueError, match="method"):
        tg.make_estimator(model, prior, "annealing")


def test_cost_gradient_and_hessian(problem):
    _, model, fp, gamma = problem
    xi = XI_TRUE[0] + torch.tensor([2e-4, 1e-4, -0.005], dtype=F64)
    g, out, _ = cost_gradient(model, xi, fp[0], gamma[0])
    h = 1e-7
    g_fd = torch.stack([(model(xi + h * e, fp[0], gamma[0]).cost
                         - model(xi - h * e, fp[0], gamma[0]).cost) / (2 * h)
                        for e in torch.eye(3, dtype=F64)])
    torch.testing.assert_close(g, g_fd, rtol=1e-5, atol=1e-7 * float(g_fd.abs().max()))
    H = cost_hessian(model, xi, fp[0], gamma[0])
    torch.testing.assert_close(H, H.transpose(-1, -2))
    assert bool((torch.linalg.eigvalsh(H) > 0).all())


def _estimate(model, fp, gamma, xi0):
    # bounds wider than the prior: an interior optimum (the bound's case is tested apart)
    prior, bounds = pih.offset_prior(bounds_factor=3.0)
    est = tg.GaussNewtonEstimator(model, prior, bounds=bounds, max_iterations=80, tol=1e-12,
                                  step_tol=1e-12, newton_polish=3)
    return est(fp, gamma, initial_xi=xi0.unsqueeze(-2))


def test_implicit_derivative_matches_finite_differences_of_the_estimate():
    """d xi* / d gamma and d xi* / d (peg vertices, p) against re-estimation."""
    spec, model = make_model(learnable=True)
    fp, gamma = synthetic_problem(model, spec, XI_TRUE[0])
    gamma = gamma + 0.05 * torch.randn(gamma.shape, generator=torch.Generator().manual_seed(4),
                                       dtype=F64)  # a real residual: second-order terms count
    with torch.no_grad():
        xi_star = _estimate(model, fp, gamma, XI_TRUE[0]).xi
    g = gamma.clone().requires_grad_()
    res = _estimate(model, fp, g, xi_star)
    peg = model.object_geometry.pieces[0]
    w = torch.tensor([1.0, -2.0, 30.0], dtype=F64)  # mixes metres and radians
    loss = (res.xi * w).sum()
    d_gamma, d_vert, d_p = torch.autograd.grad(loss, [g, peg.vertices, peg.p])

    data = gamma.clone()  # the readings the finite differences perturb in place

    def fd(t, index, h):
        """Central difference of the weighted estimate in ``t[index]`` (restored after)."""
        with torch.no_grad():
            base = t[index].clone()
            vals = []
            for s in (1.0, -1.0):
                t[index] = base + s * h
                vals.append(float((_estimate(model, fp, data, xi_star).xi * w).sum()))
            t[index] = base
        return (vals[0] - vals[1]) / (2 * h)

    for t, c in ((0, 2), (1, 4), (2, 0)):
        assert fd(data, (t, c), 1e-4) == pytest.approx(float(d_gamma[t, c]), rel=1e-4,
                                                        abs=1e-9)
    assert fd(peg.vertices, (5, 0), 1e-5) == pytest.approx(float(d_vert[5, 0]), rel=1e-3,
                                                            abs=1e-8)
    assert fd(peg.p, (), 1e-3) == pytest.approx(float(d_p), rel=1e-3, abs=1e-9)


def test_implicit_derivative_in_every_direction_of_readings_frames_and_vertices():
    """d xi* / d (gamma, frame poses, peg vertices) along random directions that touch
    every reading, every frame-pose entry and every vertex, against central differences
    of re-estimation (directional derivatives: <grad, u> = d/dh xi*(theta + h u))."""
    spec, model = make_model(learnable=True)
    fp, gamma = synthetic_problem(model, spec, XI_TRUE[0])
    gamma = gamma + 0.05 * torch.randn(gamma.shape, generator=torch.Generator().manual_seed(4),
                                       dtype=F64)
    with torch.no_grad():
        xi_star = _estimate(model, fp, gamma, XI_TRUE[0]).xi
    g, f = gamma.clone().requires_grad_(), fp.clone().requires_grad_()
    peg = model.object_geometry.pieces[0]
    w = torch.tensor([1.0, -2.0, 30.0], dtype=F64)
    loss = (_estimate(model, f, g, xi_star).xi * w).sum()
    d_gamma, d_fp, d_vert = torch.autograd.grad(loss, [g, f, peg.vertices])
    assert float(d_fp.abs().max()) > 0
    gen = torch.Generator().manual_seed(7)
    data_g, data_f = gamma.clone(), fp.clone()

    def weighted():
        with torch.no_grad():
            return float((_estimate(model, data_f, data_g, xi_star).xi * w).sum())

    def directional(t, u, h):
        with torch.no_grad():
            base = t.clone()
            t.copy_(base + h * u)
            up = weighted()
            t.copy_(base - h * u)
            down = weighted()
            t.copy_(base)
        return (up - down) / (2 * h)

    for t, grad, scale_u, h in ((data_g, d_gamma, 1.0, 1e-4), (data_f, d_fp, 1.0, 1e-6),
                                (peg.vertices, d_vert, 1.0, 1e-6)):
        for _ in range(2):
            u = scale_u * torch.randn(t.shape, generator=gen, dtype=F64)
            if t is data_f:
                u[..., 3:] *= 0.1  # (quaternion entries: a small rotation)
            expect = float((grad * u).sum())
            assert directional(t, u, h) == pytest.approx(expect, rel=2e-3, abs=1e-8)


def test_bad_input_is_named(problem):
    spec, model, fp, gamma = problem
    prior, bounds = pih.offset_prior()
    est = tg.GaussNewtonEstimator(model, prior)
    with pytest.raises(ValueError, match="gamma"):
        est(fp, gamma[..., :5])
    with pytest.raises(ValueError, match="steps"):
        est(fp[:, :2], gamma)
    with pytest.raises(TypeError, match="frame_poses"):
        est(fp.float(), gamma.float())
    with pytest.raises(ValueError, match="num_starts"):
        tg.GaussNewtonEstimator(model, prior, num_starts=0)
    with pytest.raises(ValueError, match="bounds"):
        tg.GaussNewtonEstimator(model, prior, bounds=(torch.zeros(3), torch.zeros(3)))
    with pytest.raises(ValueError, match="num_particles"):
        tg.ParticleFilterEstimator(model, prior, num_particles=1)
    for bad in ("fast", (1.0, -2.0), ()):
        with pytest.raises(ValueError, match="damping_factors"):
            tg.GaussNewtonEstimator(model, prior, damping_factors=bad)
    with pytest.raises(TypeError, match="object_geometry"):
        tg.ContactModel("peg", model.environment_geometry, model.parameterization,
                        model.sensor)
    with pytest.raises(ValueError, match="k1"):
        tg.ContactModel(model.object_geometry, model.environment_geometry,
                        model.parameterization, model.sensor, k1=-1.0)
    with pytest.raises(ValueError, match="initial_xi"):
        est(fp, gamma, initial_xi=torch.zeros(2, 3, 2, dtype=F64))


def test_float32_model_estimates_in_float32(problem):
    """A float32 model gives float32 estimates of the float64 truth, on the same
    closed-form problem (measured: 8e-7 m, 8e-6 rad)."""
    spec, model64, fp, gamma = problem
    _, model = make_model(dtype=torch.float32)
    prior, bounds = pih.offset_prior(torch.float32)
    est = tg.GaussNewtonEstimator(model, prior, bounds=bounds)
    res = est(fp.float(), gamma.float(), generator=torch.Generator().manual_seed(3))
    assert res.xi.dtype == torch.float32 and res.forces.dtype == torch.float32
    err = (res.xi.double() - XI_TRUE).abs()
    assert bool(res.converged.all())
    assert float(err[:, :2].max()) < 5e-6 and float(err[:, 2].max()) < 5e-5


def test_particle_filter_survives_unconverged_particles(problem, monkeypatch):
    """Particles whose contact features fail get no weight; all failing: uniform resampling,
    an infinite cost and converged = False, never NaN."""
    _, model, fp, gamma = problem
    prior, bounds = pih.offset_prior()
    pf = tg.ParticleFilterEstimator(model, prior, num_particles=8, num_rounds=3, bounds=bounds)
    forward = type(model).forward

    def failing(self, *args, **kwargs):
        out = forward(self, *args, **kwargs)
        return out._replace(converged=torch.zeros_like(out.converged))

    monkeypatch.setattr(type(model), "forward", failing)
    res = pf(fp, gamma, generator=torch.Generator().manual_seed(0))
    assert not bool(res.converged.any()) and bool(torch.isinf(res.cost).all())
    assert bool(torch.isfinite(res.xi).all())


@pytest.mark.parametrize("method", ["gauss-newton", "particle-filter"])
def test_one_bad_problem_does_not_take_down_the_batch(method):
    """A dataset whose readings are all zero (a touch that missed) and one with a 1e6
    outlier sit in a batch with good ones: every problem gets its estimate, and the good
    ones are those they get alone."""
    spec = pih.rect_peg()
    data = pih.generate_datasets(spec, 3, seed=0)
    gamma = data.noisy_gamma(1e-3, torch.Generator().manual_seed(1)).clone()
    fp = data.gripper_poses
    gamma = torch.cat((gamma, torch.zeros_like(gamma[:1]), gamma[:1]))
    gamma[4, 1, 2] = 1e6
    fp = torch.cat((fp, fp[:1], fp[:1]))
    model = pih.nominal_model(spec)
    prior, bounds = pih.offset_prior()
    est = tg.make_estimator(model, prior, method, bounds=bounds)
    if method == "gauss-newton":
        xi0 = est.initial_starts((5,), torch.Generator().manual_seed(2))
        res = est(fp, gamma, initial_xi=xi0)
    else:
        res = est(fp, gamma, generator=torch.Generator().manual_seed(2))
    assert res.xi.shape == (5, 3) and bool(torch.isfinite(res.xi).all())
    assert bool(torch.isfinite(res.cost).all())
    if method == "gauss-newton":  # (the PF's random draws depend on the batch)
        # the compiled path is batch-independent to rounding; PyTorch's growth distance
        # takes batch-size-dependent routes (a float32 presolve, compaction) that agree to
        # its tolerance
        atol = 1e-9 if res.backend == "compiled" else 1e-5
        for i in range(3):
            alone = est(fp[i], gamma[i], initial_xi=xi0[i])
            torch.testing.assert_close(res.xi[i], alone.xi, rtol=0, atol=atol)


def test_estimation_status(problem):
    _, model, fp, gamma = problem
    prior, bounds = pih.offset_prior()
    full = tg.GaussNewtonEstimator(model, prior, bounds=bounds)(
        fp, gamma, generator=torch.Generator().manual_seed(3))
    capped = tg.GaussNewtonEstimator(model, prior, bounds=bounds, max_iterations=1)(
        fp, gamma, generator=torch.Generator().manual_seed(3))
    assert full.status.dtype == torch.int64
    assert bool((full.status == tg.SolverStatus.CONVERGED).all()) and bool(full.converged.all())
    assert bool((capped.status == tg.SolverStatus.MAX_ITERATIONS).all())
    assert not bool(capped.converged.any())
    pf = tg.ParticleFilterEstimator(model, prior, bounds=bounds, num_particles=8, num_rounds=2)(
        fp, gamma, generator=torch.Generator().manual_seed(3))
    assert torch.equal(pf.converged, torch.isfinite(pf.cost))


def test_laplace_covariance_is_s2_inverse_fisher_of_the_reference_jacobian(problem):
    """The covariance is s^2 (J^T J)^-1 with J from forward-mode AD (the reference), s^2
    the readings' residual variance over T n - n_xi - force_dof, the force fits' degrees of
    freedom from central differences of the predicted readings in the readings
    (sum_i d pred_i / d gamma_i at xi*); the particle filter's is a valid covariance."""
    from torchgpe.estimation import model_jacobian

    spec, model, fp, gamma = problem
    noisy = gamma + 0.05 * torch.randn(gamma.shape, generator=torch.Generator().manual_seed(3),
                                       dtype=F64)
    prior, bounds = pih.offset_prior()
    r = tg.make_estimator(model, prior, bounds=bounds, covariance=True)(fp, noisy)
    xi = r.xi.detach()
    out, J = model_jacobian(model, xi, fp, noisy, method="forward-ad")
    T, n = noisy.shape[-2], noisy.shape[-1]
    h, force_dof = 1e-6, 0.0
    with torch.no_grad():
        for t in range(T):
            for i in range(n):
                e = torch.zeros_like(noisy)
                e[..., t, i] = h
                force_dof = force_dof + (model(xi, fp, noisy + e).predicted[..., t, i]
                                         - model(xi, fp, noisy - e).predicted[..., t, i]) / (2 * h)
    torch.testing.assert_close(model.force_dof(xi, fp, noisy), force_dof, rtol=1e-5, atol=1e-7)
    s2 = (out.residual[..., :T * n] ** 2).sum(-1) / (T * n - 3 - force_dof)
    ref = s2[..., None, None] * torch.linalg.inv(J.transpose(-1, -2) @ J)
    torch.testing.assert_close(r.covariance, ref, rtol=1e-6, atol=0)
    assert tg.make_estimator(model, prior, bounds=bounds)(fp, noisy).covariance is None
    pf = tg.make_estimator(model, prior, "particle-filter", bounds=bounds,
                           num_particles=50)(fp, noisy, generator=torch.Generator().manual_seed(0))
    assert pf.covariance.shape == r.covariance.shape
    assert bool((torch.linalg.eigvalsh(pf.covariance) >= -1e-18).all())



def test_the_compiled_model_follows_the_model():
    """The compiled kernels' model is remembered while the model is unchanged, and built
    again when a body changes in place (an optimizer step), k1 does or a buffer is
    replaced by a new tensor; the compiled residuals stay the PyTorch path's."""
    from torchgpe.estimation.model import compiled_model

    spec, model, fp, gamma = reference_problem()

    def agree():
        before = _kernels.calls["model_linearize"]
        with torch.no_grad():
            compiled = model(XI_TRUE[0], fp, gamma).residual
        if _kernels.available():  # (without the kernels both runs take PyTorch)
            assert _kernels.calls["model_linearize"] == before + 1
        model.backend = "torch"
        try:
            with torch.no_grad():
                reference = model(XI_TRUE[0], fp, gamma).residual
        finally:
            model.backend = "auto"
        torch.testing.assert_close(compiled, reference, rtol=1e-9, atol=1e-12)

    agree()
    a = compiled_model(model)
    assert compiled_model(model) is a
    with torch.no_grad():
        model.object_geometry.pieces[0].vertices.mul_(1.01)
    torch.testing.assert_close(compiled_model(model).V_i, 1.01 * a.V_i)
    agree()
    model.k1 = 2 * model.k1
    assert compiled_model(model).k1 == model.k1
    agree()
    piece = model.environment_geometry.pieces[0]
    piece.vertices = 1.02 * piece.vertices
    torch.testing.assert_close(compiled_model(model).V_j[0, :piece.num_vertices],
                               piece.centered_vertices.to(torch.float64))
    agree()


def test_one_call_checks_a_compiled_model_once_and_a_culled_model_shares_its_bodies(
        monkeypatch):
    """Within a one_call scope (an estimate) a model's compiled form is compared with its
    values once, at the first call; after the scope an edit through ``.data`` is seen
    again. A culled model reuses its source's compiled bodies (no restack), with its own
    piece map."""
    from torchgpe.estimation import model as model_module
    from torchgpe.estimation.model import compiled_bodies, compiled_model, one_call

    spec, model, fp, gamma = reference_problem()
    compiled_model(model)
    compares = []
    real = model_module._same_values
    monkeypatch.setattr(model_module, "_same_values",
                        lambda a, b: compares.append(1) or real(a, b))
    with one_call():
        a = compiled_model(model)
        n = len(compares)
        with one_call():  # nested: the outer scope's
            assert all(compiled_model(model) is a for _ in range(5))
        assert len(compares) == n == 2  # (the bodies' values and the model's, once each)
    with torch.no_grad():
        model.object_geometry.pieces[0].vertices.data.mul_(1.01)
    torch.testing.assert_close(compiled_model(model).V_i, 1.01 * a.V_i)
    near = torch.zeros(fp.shape[-2], len(model.environment_geometry), dtype=torch.bool)
    near[:, 0] = True
    culled = model.culled(near)
    c = compiled_model(culled)
    bodies = compiled_bodies(model.object_geometry, model.environment_geometry)
    assert c.V_j is bodies[3] and compiled_model(model).V_j is bodies[3]
    assert c.piece_j.shape == (fp.shape[-2], 1) and compiled_model(model).piece_j is None


def test_a_buffer_that_requires_grad_takes_the_differentiable_path():
    """Geometry set from learned tensors (a buffer holding a tensor that requires grad)
    gets its gradient, the same as a learnable Parameter's: the model must not route it
    to the values-only compiled path."""
    spec, plain = make_model()
    _, learnable = make_model(learnable=True)
    fp, gamma = synthetic_problem(plain, spec, XI_TRUE[0])
    xi = XI_TRUE[0] + torch.tensor([3e-4, -2e-4, 0.01], dtype=F64)
    scale = torch.ones(3, dtype=F64, requires_grad=True)
    piece = plain.object_geometry.pieces[0]
    V0, c = piece.vertices.clone(), piece.center
    piece.vertices = c + (V0 - c) * scale
    plain(xi, fp, gamma).cost.backward()
    learnable(xi, fp, gamma).cost.backward()
    Vl = learnable.object_geometry.pieces[0].vertices
    expected = ((V0 - c) * Vl.grad).sum(0)  # the chain rule through the scaling
    assert float(scale.grad.abs().max()) > 0
    torch.testing.assert_close(scale.grad, expected, rtol=1e-8, atol=1e-12)


def test_implicit_derivative_at_a_bound_holds_the_bound():
    """An estimate held at a bound (a box constraint that binds): that coordinate's
    derivative is 0, and the others' match re-estimation (the reduced system)."""
    spec, model = make_model(learnable=True)
    xi_true = torch.tensor([1.2e-3, -0.8e-3, math.radians(2.9)], dtype=F64)
    fp, gamma = synthetic_problem(model, spec, xi_true)
    prior = tg.uniform_prior(-torch.tensor([3e-3, 3e-3, math.radians(2.0)], dtype=F64),
                             torch.tensor([3e-3, 3e-3, math.radians(2.0)], dtype=F64))
    est = tg.GaussNewtonEstimator(model, prior, bounds=(prior.low, prior.high), tol=1e-12,
                                  step_tol=1e-12, newton_polish=0, max_iterations=80,
                                  sharpen=None)
    start = torch.tensor([[1e-3, -1e-3, 0.0]], dtype=F64)
    g = gamma.clone().requires_grad_()
    r = est(fp, g, initial_xi=start)
    assert float(r.xi[2].detach()) == pytest.approx(math.radians(2.0), abs=1e-15)  # at the bound
    d = torch.autograd.grad(r.xi, g, torch.tensor([1.0, 0.0, 0.0], dtype=F64))[0]
    d_theta = torch.autograd.grad(est(fp, g, initial_xi=start).xi[2], g)[0]
    assert float(d_theta.abs().max()) <= 1e-200  # (zero, to the rounding of a zero step)
    direction = torch.randn(gamma.shape, generator=torch.Generator().manual_seed(2), dtype=F64)
    h = 1e-4
    with torch.no_grad():
        up = est(fp, gamma + h * direction, initial_xi=start).xi
        down = est(fp, gamma - h * direction, initial_xi=start).xi
    assert float(up[2]) == float(down[2]) == pytest.approx(math.radians(2.0), abs=1e-15)
    assert float((d * direction).sum()) == pytest.approx(float((up[0] - down[0]) / (2 * h)),
                                                         rel=1e-3, abs=1e-9)

"""The lean Jacobian (closed-form tangents, many directions at once) against forward-mode AD.

Every tangent helper is compared with ``torch.func.jvp`` of the function it differentiates,
and ``ContactModel.linearize`` with ``model_jacobian(method="forward-ad")`` (forward-mode AD
through ``ContactModel.forward``), to rounding, on penetrating and separated peg-in-hole
states, with a covariance, a parameterization without ``linearize`` and on both solver paths.
"""

from __future__ import annotations

import pytest
import torch
import torch.autograd.forward_ad as fwAD

import torchgpe as tg
from torchgpe.contact.growth_distance import growth_distance_tangent
from torchgpe.datasets import peg_in_hole as pih
from torchgpe.estimation import model_jacobian
from torchgpe.forces.maps import contact_frame_tangent, wrench_map_tangent
from torchgpe.geometry.pose import pose_compose_tangent, quaternion_to_matrix_tangent

from _helpers import reference_path

F64 = torch.float64


def test_pose_tangents_match_jvp(gen):
    q = torch.randn(5, 4, generator=gen, dtype=F64)
    dq = torch.randn(5, 3, 4, generator=gen, dtype=F64)
    R, dR = quaternion_to_matrix_tangent(q, dq)
    torch.testing.assert_close(R, tg.quaternion_to_matrix(q), rtol=0, atol=1e-15)
    for j in range(3):
        ref = torch.func.jvp(tg.quaternion_to_matrix, (q,), (dq[:, j],))[1]
        torch.testing.assert_close(dR[:, j], ref, rtol=1e-12, atol=1e-13)
    a, b = torch.randn(2, 5, 7, generator=gen, dtype=F64)
    db = torch.randn(5, 3, 7, generator=gen, dtype=F64)
    X, dX = pose_compose_tangent(a, b, db)
    torch.testing.assert_close(X, tg.pose_compose(a, b), rtol=0, atol=1e-15)
    for j in range(3):
        ref = torch.func.jvp(lambda b: tg.pose_compose(a, b), (b,), (db[:, j],))[1]
        torch.testing.assert_close(dX[:, j], ref, rtol=1e-12, atol=1e-13)


def test_wrench_map_tangent_matches_jvp_in_both_charts(gen):
    n = torch.randn(6, 3, generator=gen, dtype=F64)
    n[0] = torch.tensor([1e-4, 0.0, -1.0])  # the south chart of the contact frame
    n[1] = torch.tensor([0.0, 0.0, -1.0])
    dn = torch.randn(6, 2, 3, generator=gen, dtype=F64)
    p = torch.randn(6, 3, generator=gen, dtype=F64)
    dp = torch.randn(6, 2, 3, generator=gen, dtype=F64)
    sp = torch.randn(6, 7, generator=gen, dtype=F64)
    F, dF = contact_frame_tangent(n, dn)
    P, dP = wrench_map_tangent(p, n, sp, dp, dn)
    torch.testing.assert_close(F, tg.contact_frame(n), rtol=0, atol=0)
    torch.testing.assert_close(P, tg.wrench_map(p, n, sp), rtol=0, atol=1e-15)
    for j in range(2):
        refF = torch.func.jvp(tg.contact_frame, (n,), (dn[:, j],))[1]
        refP = torch.func.jvp(lambda a, b: tg.wrench_map(a, b, sp), (p, n),
                              (dp[:, j], dn[:, j]))[1]
        torch.testing.assert_close(dF[:, j], refF, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(dP[:, j], refP, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("path", ["kernel", "pytorch"])
def test_growth_distance_tangent_matches_forward_ad(gen, path):
    model = pih.nominal_model(pih.hex_peg())
    gi, gj, pj = model.object_geometry, model.environment_geometry, model.environment_pose
    B, k = 24, 3
    X = torch.zeros(B, 7, dtype=F64)
    X[:, :2] = 0.003 * torch.randn(B, 2, generator=gen, dtype=F64)
    X[:, 2] = 0.03 * torch.rand(B, generator=gen, dtype=F64) - 0.01  # in and out of the hole
    X[:, 3:] = torch.tensor([1.0, 0, 0, 0]) + 0.05 * torch.randn(B, 4, generator=gen, dtype=F64)
    dX = torch.randn(B, k, 7, generator=gen, dtype=F64)
    ctx = reference_path() if path == "pytorch" else torch.no_grad()
    with ctx:
        res, d_sigma, d_normal, d_point = growth_distance_tangent(gi, X, dX, gj, pj)
        assert bool(res.converged.all())
        for j in range(k):
            with fwAD.dual_level():
                r = tg.growth_distance(gi, fwAD.make_dual(X, dX[:, j]), gj, pj)
                ref = [fwAD.unpack_dual(t) for t in (r.sigma, r.normal, r.point)]
            torch.testing.assert_close(res.sigma, ref[0].primal, rtol=1e-12, atol=1e-13)
            for got, want in ((d_sigma[..., j], ref[0].tangent), (d_normal[..., j, :], ref[1].tangent),
                              (d_point[..., j, :], ref[2].tangent)):
                torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-10 * float(want.abs().max()))


def test_growth_distance_tangent_zero_where_not_converged(gen):
    box = tg.SupportGeometry.box([0.05, 0.03, 0.02], p=20.0)
    hexa = tg.SupportGeometry.box([0.04, 0.04, 0.04], p=20.0)
    X = tg.identity_pose((4,))
    X[:, 0] = torch.tensor([0.2, 0.3, 0.0, 0.25])  # the third pair has coincident centres
    pj = tg.identity_pose()
    res, ds, dn, dp = growth_distance_tangent(box, X, torch.randn(4, 2, 7, generator=gen,
                                                                  dtype=F64), hexa, pj,
                                              max_iterations=1)
    bad = ~res.converged
    assert bool(bad.any()) and int(res.status[2]) == int(tg.SolverStatus.DEGENERATE)
    assert bool((ds[bad] == 0).all() and (dn[bad] == 0).all() and (dp[bad] == 0).all())
    with pytest.raises(ValueError, match="dpose_i"):
        growth_distance_tangent(box, X, torch.zeros(4, 7, dtype=F64), hexa, pj)


class _NoLinearize(torch.nn.Module):
    """A PlanarGraspOffset behind a plain forward: the lean path's forward-AD fallback."""

    num_parameters = 3

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, xi):
        return self.inner(xi)


def _peg_data(peg, n=6):
    spec = pih.rect_peg() if peg == "rect" else pih.hex_peg()
    data = pih.generate_datasets(spec, n, seed=0)
    gamma = data.noisy_gamma(1e-3, torch.Generator().manual_seed(1))
    return spec, data.gripper_poses, gamma


def _model(spec, *, covariance: bool):
    """The peg's nominal model, optionally with a reading covariance (a whitener)."""
    model = pih.nominal_model(spec)
    if not covariance:
        return model
    cov = torch.diag(torch.tensor([1.0, 2.0, 0.5, 1e-3, 2e-3, 1e-3], dtype=F64))
    return tg.ContactModel(model.object_geometry, model.environment_geometry,
                           model.parameterization, model.sensor, friction=spec.friction,
                           k1=model.k1, k2=model.k2, smoothing=1e-3, covariance=cov,
                           environment_pose=model.environment_pose)


@pytest.mark.parametrize("peg", ["rect", "hexa"])
@pytest.mark.parametrize("variant", ["plain", "covariance", "fallback-parameterization"])
def test_linearize_matches_forward_ad(gen, peg, variant):
    spec, fp, gamma = _peg_data(peg)
    model = _model(spec, covariance=variant == "covariance")
    if variant == "fallback-parameterization":
        model.parameterization = _NoLinearize(model.parameterization)
    # starts spread over the prior: contacts penetrating, touching and separated
    xi = 0.004 * torch.randn(fp.shape[0], 3, 3, generator=gen, dtype=F64)
    xi[..., 2] *= 10
    o_ad, J_ad = model_jacobian(model, xi, fp.unsqueeze(-3), gamma.unsqueeze(-3),
                                method="forward-ad")
    o, J = model_jacobian(model, xi, fp.unsqueeze(-3), gamma.unsqueeze(-3), method="lean")
    assert bool((o_ad.gaps < 0).any()) and bool((o_ad.gaps > 0).any())
    _assert_linearizations_agree(o, J, o_ad, J_ad)


def test_auto_takes_the_lean_path_and_cvxpy_models_the_reference(monkeypatch):
    spec, fp, gamma = _peg_data("rect", 2)
    model = pih.nominal_model(spec)
    calls = []
    orig = type(model).linearize
    monkeypatch.setattr(type(model), "linearize",
                        lambda self, *a, **k: calls.append(1) or orig(self, *a, **k))
    xi = torch.zeros(2, 3, dtype=F64)
    model_jacobian(model, xi, fp, gamma)
    assert calls == [1]
    with pytest.raises(ValueError, match="method"):
        model_jacobian(model, xi, fp, gamma, method="fast")


@pytest.mark.parametrize("peg", ["rect", "hexa"])
@pytest.mark.parametrize("variant", ["plain", "covariance", "warm"])
def test_compiled_model_kernel_matches_the_eager_lean_path(gen, peg, variant, monkeypatch):
    """The wrist-sensor model's linearize runs as one compiled call; it agrees with the
    eager lean path (which is checked against forward-mode AD above)."""
    from torchgpe import _kernels

    if not _kernels.available():
        pytest.skip("kernels disabled")
    spec, fp, gamma = _peg_data(peg)
    model = _model(spec, covariance=variant == "covariance")
    xi = 0.004 * torch.randn(fp.shape[0], 3, 3, generator=gen, dtype=F64)
    xi[..., 2] *= 10
    fp3, g3 = fp.unsqueeze(-3), gamma.unsqueeze(-3)
    kw = {}
    if variant == "warm":
        first, _ = model.linearize(xi + 1e-4, fp3, g3)
        kw = {"initial_normal": first.normals, "initial_forces": first.forces}
    before = _kernels.calls["model_linearize"]
    o, J = model.linearize(xi, fp3, g3, **kw)
    assert _kernels.calls["model_linearize"] == before + 1
    monkeypatch.setattr(model, "backend", "torch")
    o_e, J_e = model.linearize(xi, fp3, g3, **kw)
    assert _kernels.calls["model_linearize"] == before + 1
    _assert_linearizations_agree(o, J, o_e, J_e)


def _assert_linearizations_agree(o, J, o_ref, J_ref):
    """Model outputs agree to 1e-9 (relative) and Jacobians to 1e-6: both paths solve the
    same implicit sensitivity systems, whose conditioning near a friction cone's face
    amplifies the force solve's tolerance (3e-7 measured on one row of the hex data with
    a reading covariance)."""
    torch.testing.assert_close(J, J_ref, rtol=1e-6, atol=1e-8 * float(J_ref.abs().max()))
    for name in ("residual", "cost", "forces", "predicted", "gaps", "normals"):
        a, b = getattr(o, name), getattr(o_ref, name)
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10 * max(float(b.abs().max()), 1.0))
    assert torch.equal(o.converged, o_ref.converged)


@pytest.mark.parametrize("peg", ["rect", "hexa"])
@pytest.mark.parametrize("options", [{"damping_factors": (0.125, 1.0, 8.0)},
                                     {"damping_factors": (1.0,), "drop_starts": False},
                                     {"max_step": None, "num_starts": 5}])
def test_compiled_estimator_matches_the_python_loop(peg, options, monkeypatch):
    """GaussNewtonEstimator runs as one compiled call for a PlanarGraspOffset with a wrist
    sensor: the same iterations, estimates and costs as its PyTorch loop, alone and batched."""
    from torchgpe import _kernels

    if not _kernels.available():
        pytest.skip("kernels disabled")
    spec, fp, gamma = _peg_data(peg, 4)
    gamma = gamma + 0.05 * torch.randn(gamma.shape, generator=torch.Generator().manual_seed(5),
                                       dtype=F64)
    model = pih.nominal_model(spec)
    # bounds wider than the prior (at the prior's support, one rect start lands where the
    # two paths' warm-started growth distances disagree on convergence; see CHANGELOG)
    prior, bounds = pih.offset_prior(bounds_factor=3.0)
    kw = dict(options)
    if "max_step" in kw and kw["max_step"] is None:
        kw.pop("max_step")
    kw.setdefault("damping_factors", (1.0,))  # ("auto" differs between the two paths)
    est = tg.GaussNewtonEstimator(model, prior, bounds=bounds, **kw)
    runs = {}
    for mode in ("compiled", "python"):
        with pytest.MonkeyPatch.context() as mp:
            if mode == "python":  # the PyTorch loop on the PyTorch model
                mp.setattr(model, "backend", "torch")
            before = _kernels.calls["lm_solve"]
            batch = est(fp, gamma, generator=torch.Generator().manual_seed(3))
            one = est(fp[2], gamma[2], generator=torch.Generator().manual_seed(4))
            # one compiled call per stage and escalation that ran; none on the PyTorch loop
            assert (_kernels.calls["lm_solve"] - before >= 2) == (mode == "compiled")
        runs[mode] = (batch, one)
    for a, b in zip(runs["compiled"], runs["python"]):
        torch.testing.assert_close(a.xi, b.xi, rtol=0, atol=1e-9)
        torch.testing.assert_close(a.cost, b.cost, rtol=1e-9, atol=1e-14)
        torch.testing.assert_close(a.start_costs, b.start_costs, rtol=1e-9, atol=1e-14)
        torch.testing.assert_close(a.forces, b.forces, rtol=1e-7, atol=1e-9)
        assert torch.equal(a.iterations, b.iterations) and torch.equal(a.converged, b.converged)
        assert torch.equal(a.stage, b.stage) and torch.equal(a.status, b.status)


def test_compiled_inference_matches_the_model_forward(gen, monkeypatch):
    """ContactModel.forward without derivatives (the particle filter) runs the compiled
    model; with derivatives wanted it stays on the differentiable path."""
    from torchgpe import _kernels

    if not _kernels.available():
        pytest.skip("kernels disabled")
    spec, fp, gamma = _peg_data("hexa", 3)
    model = pih.nominal_model(spec)
    xi = 0.004 * torch.randn(3, 5, 3, generator=gen, dtype=F64)
    before = _kernels.calls["model_linearize"]
    with torch.no_grad():
        fast = model(xi, fp.unsqueeze(-3), gamma.unsqueeze(-3))
    assert _kernels.calls["model_linearize"] == before + 1
    slow = model(xi.requires_grad_(), fp.unsqueeze(-3), gamma.unsqueeze(-3))
    assert _kernels.calls["model_linearize"] == before + 1 and slow.cost.requires_grad
    for a, b in zip(fast, slow):
        b = b.detach()
        if a.is_floating_point():
            torch.testing.assert_close(a, b, rtol=1e-9,
                                       atol=1e-10 * max(float(b.abs().max()), 1.0))
        else:
            assert torch.equal(a, b)

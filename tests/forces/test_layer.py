"""ContactForceLayer: agreement with a direct cvxpy solve, derivatives, errors."""

import contextlib
import copy
import os

import cvxpy as cp
import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from torchgpe import SolverStatus, _kernels
from torchgpe.forces import ContactForceLayer, ForceSolveError
from torchgpe.forces import _native as _ckernel
from _helpers import make_generator, reference_path

F64 = torch.float64
MU = 0.5


def instance(seed, B=6, m=3, n=9, inactive=True, noise=0.05):
    """Random measurement maps and measurements from forces inside, on and at the cones."""
    gen = make_generator(seed)
    P = torch.randn(B, n, 3 * m, generator=gen, dtype=F64)
    f = torch.zeros(B, m, 3, dtype=F64)
    f[..., 0] = 1.0 + 4.0 * torch.rand(B, m, generator=gen, dtype=F64)
    ang = 6.28 * torch.rand(B, m, generator=gen, dtype=F64)
    ratio = torch.rand(B, m, generator=gen, dtype=F64) * 1.6 * MU  # some slide (> mu)
    f[..., 1], f[..., 2] = f[..., 0] * ratio * ang.cos(), f[..., 0] * ratio * ang.sin()
    w = torch.zeros(B, m, dtype=F64)
    if inactive:
        w[:, -1] = 1e4  # an inactive contact: forced to the apex
    gamma = (P @ f.reshape(B, -1, 1)).squeeze(-1) + noise * torch.randn(B, n, generator=gen,
                                                                         dtype=F64)
    return P, gamma, w


def direct(P, gamma, w, mu=MU, eps=1e-9):
    """The same problem solved by cvxpy/Clarabel at tight tolerances, one at a time."""
    out = []
    m = w.shape[-1]
    for Pk, gk, wk in zip(P.numpy(), gamma.numpy(), w.numpy()):
        f = cp.Variable(3 * m)
        sw = np.sqrt(np.repeat(wk, 3) + eps)
        prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(gk - Pk @ f)
                                      + 0.5 * cp.sum_squares(cp.multiply(sw, f))),
                          [cp.SOC(mu * f[3 * k], f[3 * k + 1:3 * k + 3]) for k in range(m)])
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        out.append(f.value)
    return torch.tensor(np.array(out), dtype=F64)


def _fd_gamma(solve, gamma, weights, h):
    """Central differences of ``(solve(gamma) * weights).sum(-1)`` in each entry of gamma."""
    fd = torch.zeros_like(gamma)
    for i in range(gamma.shape[-1]):
        e = torch.zeros_like(gamma)
        e[:, i] = h
        fd[:, i] = ((solve(gamma + e) - solve(gamma - e)) * weights).sum(-1) / (2 * h)
    return fd


# tolerances are the measured accuracies: the tight Clarabel reference itself is good to
# about 1e-6; MOREAU and DIFFCP at their default settings to about 1e-4
@pytest.mark.parametrize("solver, tol", [("native", 1e-5), ("MOREAU", 2e-4), ("DIFFCP", 2e-4)])
def test_agrees_with_direct_cvxpy(solver, tol):
    P, gamma, w = instance(40)
    layer = ContactForceLayer(3, 9, MU, solver=solver)
    f = layer(P, gamma, w)
    torch.testing.assert_close(f, direct(P, gamma, w), rtol=0, atol=tol)
    assert f.shape == (6, 9)


def test_native_is_feasible_and_reports_iterations():
    P, gamma, w = instance(41, B=20)
    f, info = ContactForceLayer(3, 9, MU, solver="native")(P, gamma, w, return_info=True)
    fk = f.reshape(20, 3, 3)
    assert (fk[..., 1:].norm(dim=-1) <= MU * fk[..., 0] + 1e-9).all()
    assert info.converged.all() and (info.iterations > 0).all()
    # the heavily penalised contact carries almost nothing
    assert fk[:, -1].abs().max() < 0.01 * fk[:, :-1, 0].max()


def _smooth_instance():
    # all contacts sticking strictly inside their cones: the solution map is smooth
    P, gamma, w = instance(42, B=2, m=2, n=6, inactive=False, noise=0.0)
    f = torch.tensor([[2.0, 0.2, -0.1, 3.0, -0.3, 0.2]], dtype=F64).expand(2, 6)
    gamma = (P @ f.unsqueeze(-1)).squeeze(-1)
    return P, gamma, torch.full((2, 2), 0.1, dtype=F64)


def test_native_gradcheck():
    P, gamma, w = _smooth_instance()
    layer = ContactForceLayer(2, 6, MU, solver="native")
    args = tuple(t.clone().requires_grad_() for t in (P, gamma, w))
    assert gradcheck(layer, args, atol=1e-6, rtol=1e-5)
    assert gradcheck(layer, args, atol=1e-6, rtol=1e-5, check_forward_ad=True,
                     check_backward_ad=False, check_undefined_grad=False,
                     check_batched_grad=False)


@pytest.mark.parametrize("solver", ["native", "MOREAU", "DIFFCP"])
def test_gradients_match_finite_differences_of_a_tight_direct_solve(solver):
    P, gamma, w = _smooth_instance()
    layer = ContactForceLayer(2, 6, MU, solver=solver)
    weights = torch.linspace(-1.0, 2.0, 6, dtype=F64)
    g = gamma.clone().requires_grad_()
    (layer(P, g, w) * weights).sum().backward()
    # the problem is smooth here; central differences are O(h^2)
    fd = _fd_gamma(lambda g_: direct(P, g_, w), gamma, weights, 1e-3)
    tol = dict(rtol=1e-5, atol=1e-6) if solver == "native" else dict(rtol=2e-3, atol=1e-4)
    torch.testing.assert_close(g.grad, fd, **tol)


def test_two_moreau_layers_do_not_share_a_problem():
    # regression: a second MOREAU layer built from the same cp.Problem returned wrong
    # answers; every layer builds its own Problem
    P, gamma, w = instance(43)
    a = ContactForceLayer(3, 9, MU, solver="MOREAU")
    b = ContactForceLayer(3, 9, MU, solver="MOREAU")
    ref = direct(P, gamma, w)
    torch.testing.assert_close(a(P, gamma, w), ref, rtol=0, atol=2e-4)
    torch.testing.assert_close(b(P, gamma, w), ref, rtol=0, atol=2e-4)
    assert a._layer is not b._layer


@pytest.mark.parametrize("solver", ["native", "MOREAU"])
def test_float32_in_float32_out_and_broadcasting(solver):
    P, gamma, w = instance(44, B=4)
    layer = ContactForceLayer(3, 9, MU, solver=solver)
    f32 = layer(P.float(), gamma.float(), w.float())
    assert f32.dtype == torch.float32
    f = layer(P[:1], gamma.reshape(2, 2, 9), w[0])  # (1,) x (2, 2) x () batch
    assert f.shape == (2, 2, 9)


def test_covariance_is_whitened():
    P, gamma, w = instance(45, B=3)
    gen = make_generator(46)
    A = torch.randn(9, 9, generator=gen, dtype=F64)
    cov = A @ A.T + 0.5 * torch.eye(9, dtype=F64)
    Lw = torch.linalg.inv(torch.linalg.cholesky(cov))
    f = ContactForceLayer(3, 9, MU, solver="native", covariance=cov)(P, gamma, w)
    ref = direct(Lw @ P, (Lw @ gamma.unsqueeze(-1)).squeeze(-1), w)
    torch.testing.assert_close(f, ref, rtol=0, atol=1e-5)


def test_smoothing_native_matches_diffcp_and_vanishes():
    P, gamma, w = instance(47, B=3)
    smooth = ContactForceLayer(3, 9, MU, solver="native", smoothing=1e-2)(P, gamma, w)
    ref = ContactForceLayer(3, 9, MU, solver="DIFFCP", smoothing=1e-2)(P, gamma, w)
    torch.testing.assert_close(smooth, ref, rtol=0, atol=1e-4)
    fk = smooth.reshape(3, 3, 3)
    assert (fk[..., 1:].norm(dim=-1) < MU * fk[..., 0]).all()  # strictly inside
    exact = ContactForceLayer(3, 9, MU, solver="native")(P, gamma, w)
    small = ContactForceLayer(3, 9, MU, solver="native", smoothing=1e-7)(P, gamma, w)
    assert (small - exact).abs().max() < 0.1 * (smooth - exact).abs().max()


def test_default_backend_is_native():
    assert ContactForceLayer(2, 6, MU).solver == "native"


def native_path(kernel: bool):
    """The native backend on its compiled kernel, or on its pure-PyTorch path (as on GPU,
    or without the build)."""
    return contextlib.nullcontext() if kernel else reference_path()


def test_compiled_kernel_is_used_on_cpu():
    """The install-time build must be in use (CI installs with a compiler), and a layer call
    must really launch it: a dispatch that silently routed to the PyTorch path fails here."""
    if os.environ.get("TORCHGPE_NO_CKERNEL", "") not in ("", "0"):
        pytest.skip("kernels disabled by TORCHGPE_NO_CKERNEL")
    assert _kernels.available(), _kernels.unavailable_reason()
    P, gamma, w = instance(60, B=3)
    before = dict(_kernels.calls)
    f = ContactForceLayer(3, 9, MU)(P.requires_grad_(), gamma, w)
    f.sum().backward()
    assert _kernels.calls["socp_solve"] == before.get("socp_solve", 0) + 1
    assert _kernels.calls["socp_sensitivity"] == before.get("socp_sensitivity", 0) + 1


@pytest.mark.parametrize("smoothing", [0.0, 1e-2])
def test_pytorch_path_agrees_with_the_kernel(smoothing):
    """The compiled primal-dual kernel and its PyTorch twin: same f and gradients (both
    modes) on sticking, sliding and apex contacts."""
    weights = torch.linspace(-1.0, 2.0, 9, dtype=F64)
    P, gamma, w = instance(56, B=8, m=3, n=12)
    tangent = torch.randn(12, generator=make_generator(57), dtype=F64)
    out, iterations = {}, {}
    for kernel in (False, True):
        with native_path(kernel):
            layer = ContactForceLayer(3, 12, MU, solver="native", smoothing=smoothing)
            Pg, gg = P.clone().requires_grad_(), gamma.clone().requires_grad_()
            f = layer(Pg, gg, w)
            (f * weights).sum().backward()
            with torch.autograd.forward_ad.dual_level():
                fd = layer(P, torch.autograd.forward_ad.make_dual(gamma, tangent.expand(8, 12)), w)
                jvp = torch.autograd.forward_ad.unpack_dual(fd).tangent
            # a warm start from the solution of a nearby problem: same answer, same path
            _, info = layer(P, 1.001 * gamma, w, initial_forces=f.detach(), return_info=True)
            iterations[kernel] = info.iterations
            out[kernel] = (f.detach(), Pg.grad, gg.grad, jvp)
    (f_p, *grads_p), (f_k, *grads_k) = out[False], out[True]
    assert (iterations[False] - iterations[True]).abs().max() <= 1
    torch.testing.assert_close(f_p, f_k, rtol=0, atol=1e-9)
    for a, b in zip(grads_p, grads_k):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-8)
    if smoothing == 0:  # and both are the exact SOCP's derivatives, to finite differences
        layer = ContactForceLayer(3, 12, MU, solver="native")
        fd = _fd_gamma(lambda g_: layer(P, g_, w), gamma, weights, 1e-4)
        torch.testing.assert_close(grads_k[1], fd, rtol=0, atol=1e-6)


def test_pytorch_path_gradcheck():
    P, gamma, w = _smooth_instance()
    args = tuple(t.clone().requires_grad_() for t in (P, gamma, w))
    with native_path(kernel=False):
        layer = ContactForceLayer(2, 6, MU, solver="native")
        assert gradcheck(layer, args, atol=1e-6, rtol=1e-5)
        assert gradcheck(layer, args, atol=1e-6, rtol=1e-5, check_forward_ad=True,
                         check_backward_ad=False, check_undefined_grad=False,
                         check_batched_grad=False)
        torch.testing.assert_close(layer(P, gamma, w), direct(P, gamma, w), rtol=0, atol=1e-5)


def test_missing_kernels_fall_back_to_pytorch(monkeypatch):
    monkeypatch.delenv("TORCHGPE_NO_CKERNEL", raising=False)
    monkeypatch.setattr(_kernels, "_tried", False)
    monkeypatch.setattr(_kernels, "_lib", None)
    monkeypatch.setattr(_kernels, "_library_path", lambda: None)
    with pytest.warns(RuntimeWarning, match="installed without its compiled kernels"):
        assert not _ckernel.kernel_available()
    P, gamma, w = instance(58, B=2)
    f = ContactForceLayer(3, 9, MU)(P, gamma, w)  # still solves, on the PyTorch path
    torch.testing.assert_close(f, direct(P, gamma, w), rtol=0, atol=1e-5)


def test_sensitivity_singular_system_raises_on_both_paths():
    """Neither path hands back NaN derivatives for a singular sensitivity system."""
    from torchgpe.forces._native import _sensitivity

    Q = torch.zeros(1, 3, 3, dtype=F64)
    g = torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)
    z = torch.tensor([[0.0, 0.0, 0.0]], dtype=F64)  # a_k = 0: M = Q = 0, singular
    tau, rhs = torch.ones(1, dtype=F64), torch.ones(1, 3, dtype=F64)
    for kernel in (False, True):
        with native_path(kernel), pytest.raises(ForceSolveError, match="singular"):
            _sensitivity(Q, g, z, tau, rhs)


def test_errors_and_failures():
    P, gamma, w = instance(48, B=2)
    layer = ContactForceLayer(3, 9, MU, solver="native")
    with pytest.raises(ValueError, match=r"P must have shape \(\.\.\., 9, 9\)"):
        layer(P[..., :6], gamma, w)
    with pytest.raises(ValueError, match="gamma must have shape"):
        layer(P, gamma[..., :5], w)
    with pytest.raises(ValueError, match="w must be >= 0"):
        layer(P, gamma, -w - 1)
    with pytest.raises(ValueError, match="non-finite"):
        layer(P, gamma * float("nan"), w)
    with pytest.raises(ValueError, match="do not broadcast"):
        layer(P, gamma.expand(3, 2, 9)[:, :1].expand(3, 3, 9), w)
    with pytest.raises(ValueError, match="w has dtype"):
        layer(P, gamma, w.float())
    with pytest.raises(ValueError, match="friction"):
        ContactForceLayer(3, 9, 0.0)
    with pytest.raises(ValueError, match="friction"):
        ContactForceLayer(3, 9, [0.5, 0.5])
    with pytest.raises(ValueError, match="solver"):
        ContactForceLayer(3, 9, MU, solver="SCS")
    with pytest.raises(ValueError, match="smoothing"):
        ContactForceLayer(3, 9, MU, solver="MOREAU", smoothing=0.1)
    with pytest.raises(ValueError, match="covariance"):
        ContactForceLayer(3, 9, MU, covariance=-torch.eye(9, dtype=F64))
    with pytest.raises(ForceSolveError, match="did not converge"):
        ContactForceLayer(3, 9, MU, solver="native", max_iterations=2)(P, gamma, w)
    assert copy.deepcopy(layer)(P, gamma, w).shape == (2, 9)


def test_native_gradients_with_inactive_and_sliding_contacts():
    # one sticking contact, one pushed onto its cone's boundary (sliding), one heavily
    # penalised at the apex: the cases where a log-barrier derivative is hard to get right
    gen = make_generator(49)
    P = torch.randn(1, 12, 9, generator=gen, dtype=F64)
    f = torch.tensor([[2.0, 0.3, -0.2, 3.0, 1.5, 0.0, 1.0, 0.1, 0.1]], dtype=F64)
    gamma = (P @ f.unsqueeze(-1)).squeeze(-1) + P[:, :, 3:6] @ torch.tensor([0.0, 0.8, 0.0],
                                                                            dtype=F64)
    w = torch.tensor([[0.0, 0.0, 1e4]], dtype=F64)
    sol = direct(P, gamma, w).reshape(3, 3)
    assert abs(sol[1, 1:].norm() - MU * sol[1, 0]) < 1e-6  # sliding
    assert sol[2].abs().max() < 2e-3  # at the apex
    weights = torch.linspace(-1.0, 2.0, 9, dtype=F64)
    fd = _fd_gamma(lambda g_: direct(P, g_, w), gamma, weights, 1e-4)
    grads = {}
    for solver in ("native", "MOREAU"):
        g = gamma.clone().requires_grad_()
        (ContactForceLayer(3, 12, MU, solver=solver)(P, g, w) * weights).sum().backward()
        grads[solver] = g.grad
    torch.testing.assert_close(grads["native"], fd, rtol=0, atol=1e-4)
    torch.testing.assert_close(grads["native"], grads["MOREAU"], rtol=0, atol=1e-4)


TIGHT_CLARABEL = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12,
                  "max_iter": 500}


def _objective(P, gamma, w, f, eps=1e-9):
    r = gamma - (P @ f.unsqueeze(-1)).squeeze(-1)
    return 0.5 * (r * r).sum(-1) + 0.5 * ((w.repeat_interleave(3, -1) + eps) * f * f).sum(-1)


def test_native_agrees_with_tight_diffcp():
    """f to 1e-6 and gradients to 1e-5 against cvxpylayers' DIFFCP with Clarabel at 1e-12
    tolerances, on 20 problems with sticking, sliding and apex (w = 1e4) contacts.

    Where the two differ by more, native's answer is at least as good: strictly feasible,
    with an objective lower than DIFFCP's (Clarabel stops about 1e-5 short on a few
    problems) or within native's own duality gap of it (2 m tau, about 1e-10 relative: the problem is
    that flat along the difference).
    """
    weights = torch.linspace(-1.0, 2.0, 9, dtype=F64)
    agree, total = 0, 0
    for seed in range(50, 55):
        P, gamma, w = instance(seed, B=4, m=3, n=12)
        out = {}
        for name, layer in (("native", ContactForceLayer(3, 12, MU, solver="native")),
                            ("DIFFCP", ContactForceLayer(3, 12, MU, solver="DIFFCP",
                                                         cone_solver_args=TIGHT_CLARABEL))):
            Pg, gg = P.clone().requires_grad_(), gamma.clone().requires_grad_()
            f = layer(Pg, gg, w)
            (f * weights).sum().backward()
            out[name] = (f.detach(), Pg.grad.flatten(1), gg.grad)
        (f_n, dP_n, dg_n), (f_d, dP_d, dg_d) = out["native"], out["DIFFCP"]
        df = (f_n - f_d).abs().amax(-1)
        close = df <= 1e-6
        agree, total = agree + int(close.sum()), total + close.numel()
        torch.testing.assert_close(dg_n[close], dg_d[close], rtol=0, atol=1e-5)
        torch.testing.assert_close(dP_n[close], dP_d[close], rtol=0, atol=1e-5)
        # the rest: native is the better solution of the same problem
        obj_n, obj_d = _objective(P, gamma, w, f_n), _objective(P, gamma, w, f_d)
        assert bool((obj_n[~close] <= obj_d[~close] * (1 + 1e-9)).all())
        G = f_n.reshape(4, 3, 3)
        assert bool((G[..., 1:].norm(dim=-1) <= MU * G[..., 0]).all())  # strictly feasible
        assert float(df.max()) < 3e-5
    assert agree >= 0.75 * total
    with pytest.raises(ValueError, match="cone_solver_args"):
        ContactForceLayer(3, 12, MU, solver="native", cone_solver_args=TIGHT_CLARABEL)


@pytest.mark.parametrize("kernel", [True, False])
def test_native_solver_converges_on_badly_scaled_problems(kernel):
    """Robustness: 480 random problems with 1-8 contacts, often fewer measurement rows than
    force components (rank-deficient P), data scaled over 1e-3..1e3, friction 0.05-2, penalties
    up to 1e6 and smoothing 1e-6..1: every solve converges, to a point that satisfies the
    optimality conditions of the central path (an independent certificate)."""
    from torchgpe.forces._pdip import pdip_solve

    if kernel and not _ckernel.kernel_available():
        pytest.skip("no C kernel")
    solve = _ckernel.kernel_solve if kernel else pdip_solve
    gen = make_generator(70)
    for trial in range(30):
        m = int(torch.randint(1, 9, (1,), generator=gen))
        n = int(torch.randint(1, 3 * m + 4, (1,), generator=gen))
        B = 16
        P = torch.randn(B, n, 3 * m, generator=gen, dtype=F64) * 10 ** (6 * torch.rand(
            1, generator=gen, dtype=F64) - 3)
        gamma = torch.randn(B, n, generator=gen, dtype=F64) * 10 ** (6 * torch.rand(
            1, generator=gen, dtype=F64) - 3)
        w = torch.where(torch.rand(B, m, generator=gen) < 0.3,
                        10 ** (8 * torch.rand(B, m, generator=gen, dtype=F64) - 2), 0.0)
        mu = 0.05 + 1.95 * float(torch.rand(1, generator=gen))
        d_inv = torch.tensor([1.0 / mu, 1.0, 1.0], dtype=F64).repeat(m)
        Ps = P * d_inv
        Q = Ps.mT @ Ps + torch.diag_embed((w.repeat_interleave(3, -1) + 1e-9) * d_inv ** 2)
        c = (gamma.unsqueeze(-2) @ Ps).squeeze(-2)
        smoothing = 0.0 if trial % 2 == 0 else 10 ** (6 * float(torch.rand(1, generator=gen)) - 6)
        g, z, tau, it, status = solve(Q, c, torch.full((B,), smoothing, dtype=F64),
                                      0.0 if smoothing else 1e-12, max_iter=300, warm_budget=8)
        assert bool((status == SolverStatus.CONVERGED).all()), (trial, status.tolist())
        G, Z = g.view(B, m, 3), z.view(B, m, 3)
        for X in (G, Z):  # strictly inside every cone
            assert bool((X[..., 0] > X[..., 1:].norm(dim=-1)).all())
        # stationarity, relative to the size of its terms
        size = ((Q.abs() @ g.abs().unsqueeze(-1)).squeeze(-1) + c.abs() + z.abs()).amax(-1)
        rd = ((Q @ g.unsqueeze(-1)).squeeze(-1) - c - z).abs().amax(-1)
        assert bool((rd <= 1e-7 * size).all())
        # central: g_k o z_k = 2 tau e, to 25% (most to 1e-9; nearly singular Q less)
        gz = (G * Z).sum(-1)
        assert bool(((gz - 2 * tau.unsqueeze(-1)).abs() <= 0.25 * 2 * tau.unsqueeze(-1)).all())


@pytest.mark.parametrize("kernel", [True, False])
def test_smoothed_solve_survives_zero_readings_and_outliers(kernel):
    """With the smoothing the estimator uses, zero readings (a touch that missed) and 1e6-1e12
    outliers solve: zero readings match DIFFCP's smoothed problem, and far above the barrier's
    scale the forces are the exact SOCP's, scaled (the barrier is then below the solver's
    tolerances)."""
    if kernel and not _ckernel.kernel_available():
        pytest.skip("no C kernel")
    P, gamma, w = instance(48, B=4, m=4, n=6)
    layer = ContactForceLayer(4, 6, MU, smoothing=1e-3)
    ctx = contextlib.nullcontext() if kernel else reference_path()
    with ctx:
        zero = layer(P, torch.zeros_like(gamma), w)
        exact = ContactForceLayer(4, 6, MU)(P, gamma, w)
        for s in (1e6, 1e12):
            big = layer(P, s * gamma, w)
            # (to the exact solve's own barrier: O(sqrt(1e-12)) of the force scale)
            torch.testing.assert_close(big / s, exact, rtol=1e-5, atol=1e-5)
        mixed = layer(P, torch.stack((gamma[0], 0 * gamma[1], 1e9 * gamma[2], gamma[3])), w)
    ref = ContactForceLayer(4, 6, MU, solver="DIFFCP", smoothing=1e-3,
                            cone_solver_args={"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12,
                                              "tol_feas": 1e-12})(P, torch.zeros_like(gamma), w)
    torch.testing.assert_close(zero, ref, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(mixed[1], zero[1], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("kernel", [True, False])
def test_flagged_failures_stay_in_their_own_problem(kernel):
    """on_failure='flag': a problem whose solve fails is reported in its own status, with
    zero forces and zero gradients; the others are exactly what they are alone."""
    from torchgpe import SolverStatus

    if kernel and not _ckernel.kernel_available():
        pytest.skip("no C kernel")
    P, gamma, w = instance(49, B=8)  # 13-21 iterations each (cold)
    ctx = contextlib.nullcontext() if kernel else reference_path()
    with ctx:
        full = ContactForceLayer(3, 9, MU)(P, gamma, w)
        tight = ContactForceLayer(3, 9, MU, max_iterations=18, on_failure="flag")
        Pg = P.clone().requires_grad_()
        f, info = tight(Pg, gamma, w, return_info=True)
        bad = ~info.converged
        assert bool(bad.any()) and bool((~bad).any())
        assert set(info.status[bad].tolist()) <= {int(SolverStatus.MAX_ITERATIONS),
                                                  int(SolverStatus.NUMERICAL_FAILURE)}
        assert bool((f[bad] == 0).all())
        torch.testing.assert_close(f[~bad], full[~bad], rtol=1e-9, atol=1e-10)
        (grad,) = torch.autograd.grad((f * torch.randn_like(f)).sum(), Pg)
        assert bool((grad[bad] == 0).all()) and bool((grad[~bad] != 0).any())
        with pytest.raises(ForceSolveError, match="MAX_ITERATIONS|NUMERICAL_FAILURE"):
            ContactForceLayer(3, 9, MU, max_iterations=18)(P, gamma, w)
    with pytest.raises(ValueError, match="on_failure"):
        ContactForceLayer(3, 9, MU, on_failure="ignore")
    with pytest.raises(ValueError, match="smoothing"):
        ContactForceLayer(3, 9, MU, smoothing=float("inf"))


@pytest.mark.parametrize("solver", ["MOREAU", "DIFFCP"])
def test_cvxpylayers_backends_scale_the_data_and_never_return_a_wrong_answer(solver):
    """The issue's reproducers (a 1e12 reading, a 1e150 map) give the exact answer, and on
    badly scaled random problems every answer either agrees with native or is flagged."""
    from torchgpe import SolverStatus

    eye = torch.eye(3, dtype=F64)
    layer = ContactForceLayer(1, 3, MU, solver=solver, on_failure="flag")
    f = layer(eye, torch.tensor([1e12, 0.0, 0.0], dtype=F64), torch.zeros(1, dtype=F64))
    torch.testing.assert_close(f[0] / 1e12, torch.tensor(1.0, dtype=F64), rtol=1e-4, atol=0)
    f = layer(1e150 * eye, torch.tensor([1e150, 0.0, 0.0], dtype=F64), torch.zeros(1, dtype=F64))
    torch.testing.assert_close(f[0], torch.tensor(1.0, dtype=F64), rtol=1e-4, atol=0)
    gen = make_generator(71)
    native = ContactForceLayer(3, 6, MU)
    other = ContactForceLayer(3, 6, MU, solver=solver, on_failure="flag")
    flagged = 0
    for _ in range(4):
        sP, sg = (10 ** (12 * torch.rand(2, generator=gen, dtype=F64) - 6)).tolist()
        P = sP * torch.randn(8, 6, 9, generator=gen, dtype=F64)
        gamma = sg * torch.randn(8, 6, generator=gen, dtype=F64)
        w = torch.zeros(8, 3, dtype=F64)
        ref = native(P, gamma, w)
        f, info = other(P, gamma, w, return_info=True)
        ok = info.status == SolverStatus.CONVERGED
        flagged += int((~ok).sum())
        # relative to the problem's force scale (the solution's, or the data's where the
        # answer is the cones' apex): the issue's "off by 100% of the data scale"
        scale = torch.maximum(ref.abs().amax(-1),
                              gamma.abs().amax(-1) / P.abs().amax((-1, -2)))
        err = (f - ref).abs().amax(-1) / scale
        assert bool((err[ok] < 2e-2).all()), err[ok].max()
        assert bool((f[~ok] == 0).all())
    assert flagged < 16  # most are solved


@pytest.mark.parametrize("smoothing", [0.0, 1e-3])
def test_native_derivatives_at_sliding_and_near_boundary_contacts_match_finite_differences(
        smoothing):
    """Directional derivatives in P, gamma and w, where the cone's boundary decides the
    answer: a contact pushed to slide, one a hair inside its cone, one at the apex. The
    finite differences are of the native solve itself (converged to ~1e-12, so a step of
    1e-6 resolves a relative derivative error of 1e-5; a 0.1% error in the sensitivity
    system fails here)."""
    gen = make_generator(50)
    P = torch.randn(3, 12, 9, generator=gen, dtype=F64)
    f = torch.tensor([3.0, 0.0, 0.0, 2.0, MU * 2.0 * 0.999, 0.0, 1.0, 0.1, 0.1], dtype=F64)
    push = P[:, :, 0:3] @ torch.tensor([0.0, 3.0, 0.0], dtype=F64)  # drives contact 0 out
    gamma = (P @ f.reshape(-1, 1)).squeeze(-1) + push
    w = torch.tensor([[0.01, 0.01, 50.0]], dtype=F64).expand(3, 3).clone()
    layer = ContactForceLayer(3, 12, MU, smoothing=smoothing)
    weights = torch.linspace(-1.0, 2.0, 9, dtype=F64)
    with torch.no_grad():
        g0 = layer(P, gamma, w).reshape(3, 3, 3)
    if smoothing == 0:
        assert float((g0[:, 0, 1:].norm(dim=-1) - MU * g0[:, 0, 0]).abs().max()) < 1e-8
    args = [t.clone().requires_grad_() for t in (P, gamma, w)]
    grads = torch.autograd.grad((layer(*args) * weights).sum(), args)
    h = 1e-6
    for i, grad in enumerate(grads):
        u = torch.randn(args[i].shape, generator=gen, dtype=F64)
        if i == 2:
            u = u.abs() + 1.0  # (weights stay >= 0)
        vals = []
        for s in (1.0, -1.0):
            moved = [t.detach().clone() for t in (P, gamma, w)]
            moved[i] = moved[i] + s * h * u
            with torch.no_grad():
                vals.append(float((layer(*moved) * weights).sum()))
        fd = (vals[0] - vals[1]) / (2 * h)
        assert fd == pytest.approx(float((grad * u).sum()), rel=1e-5, abs=1e-8)


@pytest.mark.parametrize("solver", ["MOREAU"])
def test_cvxpylayers_backends_are_accurate_with_heavily_weighted_contacts(solver):
    """40 problems (m = 4, n = 6, mu = 0.4), two contacts held at the apex by weights of
    1e2-1e4: the cone solvers' forces within 5e-5 of the largest force of the native
    solve's (readings scaled to a largest entry of 1, they were 1.4e-4 off)."""
    gen = make_generator(1)
    B, m, n, mu = 40, 4, 6, 0.4
    P = torch.randn(B, n, 3 * m, generator=gen, dtype=F64)
    f = torch.zeros(B, m, 3, dtype=F64)
    f[..., 0] = 1 + 4 * torch.rand(B, m, generator=gen, dtype=F64)
    ang = 6.28 * torch.rand(B, m, generator=gen, dtype=F64)
    ratio = 1.5 * mu * torch.rand(B, m, generator=gen, dtype=F64)
    f[..., 1], f[..., 2] = f[..., 0] * ratio * ang.cos(), f[..., 0] * ratio * ang.sin()
    w = torch.zeros(B, m, dtype=F64)
    w[:, 2:] = 10 ** (2 + 2 * torch.rand(B, 2, generator=gen, dtype=F64))
    f[:, 2:] = 0
    gamma = (P @ f.reshape(B, -1, 1)).squeeze(-1) + 0.05 * torch.randn(B, n, generator=gen,
                                                                         dtype=F64)
    native = ContactForceLayer(m, n, mu)(P, gamma, w)
    out = ContactForceLayer(m, n, mu, solver=solver)(P, gamma, w)
    rel = (out - native).abs().amax(-1) / native.abs().amax(-1)
    assert float(rel.detach().max()) < 5e-5


@pytest.mark.parametrize("smoothing", [0.0, 1e-2])
def test_influence_trace_counts_the_force_fit_dof(smoothing):
    """trace(d (P f*) / d gamma) against central differences of the solve; without
    smoothing, 3 for a free contact and 0 at the apex, and under 2 for a sliding one (the
    cone's curvature takes some)."""
    gen = make_generator(52)
    P = torch.randn(1, 12, 9, generator=gen, dtype=F64)
    f = torch.tensor([3.0, 0.2, 0.1, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=F64)
    push = P[:, :, 3:6] @ torch.tensor([0.0, 3.0, 0.0], dtype=F64)  # contact 1 slides
    gamma = (P @ f.reshape(-1, 1)).squeeze(-1) + push
    gamma = gamma - P[:, :, 6:9] @ torch.tensor([2.0, 0.0, 0.0], dtype=F64)  # 2 at the apex
    w = torch.zeros(1, 3, dtype=F64)
    layer = ContactForceLayer(3, 12, MU, smoothing=smoothing)
    trace = layer.influence_trace(P, gamma, w)
    h, fd = 1e-6, 0.0
    for i in range(12):
        e = torch.zeros_like(gamma)
        e[:, i] = h
        up, down = ((P @ layer(P, g, w).unsqueeze(-1)).squeeze(-1)[:, i]
                    for g in (gamma + e, gamma - e))
        fd = fd + (up - down) / (2 * h)
    torch.testing.assert_close(trace, fd, rtol=1e-5, atol=1e-7)
    if smoothing == 0:
        assert 4.0 < float(trace) < 5.0
        free = (P @ torch.tensor([3.0, 0.2, 0.1, 0, 0, 0, 0, 0, 0], dtype=F64).reshape(-1, 1)
                ).squeeze(-1) - (P[:, :, 3:6] + P[:, :, 6:9]) @ torch.tensor([2.0, 0.0, 0.0],
                                                                              dtype=F64)
        torch.testing.assert_close(layer.influence_trace(P, free, w),
                                   torch.tensor([3.0], dtype=F64), rtol=0, atol=1e-6)

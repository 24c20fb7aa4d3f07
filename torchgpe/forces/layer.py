"""The low-level problem (paper eq. 10) as a differentiable layer."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .._optional import require
from .._status import SolverStatus
from .._validation import all_true, check_float_tensor, check_int, check_same_dtype_device
from ._native import ForceSolveError, NativeForces, _implicit_u, native_forces

__all__ = ["ContactForceLayer", "ForceSolveError", "ForceSolveInfo"]

SOLVERS = ("native", "MOREAU", "DIFFCP")


class ForceSolveInfo(NamedTuple):
    """Per-problem report of a force solve, shaped like the batch."""

    status: torch.Tensor  # (...) int64 SolverStatus
    iterations: torch.Tensor | None  # (...) solver iterations (native backend only)

    @property
    def converged(self) -> torch.Tensor:
        """(...) bool, ``status == int(SolverStatus.CONVERGED)``."""
        return self.status == int(SolverStatus.CONVERGED)


def covariance_whitener(covariance, n: int, dtype: torch.dtype) -> torch.Tensor | None:
    """``W = L^-1`` for ``Sigma = L L^T`` (n x n SPD), so ``||W r||^2 = r^T Sigma^-1 r``;
    None for no covariance."""
    if covariance is None:
        return None
    cov = torch.as_tensor(covariance, dtype=dtype)
    if cov.shape != (n, n):
        raise ValueError(f"covariance must have shape ({n}, {n}), got {tuple(cov.shape)}")
    L, info = torch.linalg.cholesky_ex(0.5 * (cov + cov.T))
    if int(info) != 0 or not bool(torch.isfinite(cov).all()):
        raise ValueError("covariance must be symmetric positive definite")
    return torch.linalg.inv(L)


class ContactForceLayer(nn.Module):
    r"""Contact forces in friction cones that best explain a measurement (eq. 10).

    For ``m`` contacts and an ``n``-dimensional measurement it solves, per batch element,

    .. math::
        \min_f \tfrac12 \|\gamma - P f\|^2_{\Sigma^{-1}} + \tfrac12 \sum_k w_k \|f_k\|^2
        + \tfrac{\epsilon}{2}\|f\|^2 \quad \text{s.t.} \quad \mu_k f_{k,n} \ge \|f_{k,t}\|

    with ``f_k = [f_n, f_t1, f_t2]``. The weights ``w_k >= 0`` are the quadratic-penalty form
    of the complementarity constraint ``(g_k)^+ f_k = 0`` (e.g. ``w_k = k2 * relu(g_k)^2``),
    ``Sigma`` a measurement noise covariance, and ``epsilon`` a tiny ridge that makes the
    optimum unique (hence differentiable) when ``P`` has fewer rows than ``3m``.

    Args:
        num_contacts: ``m``.
        num_measurements: ``n``.
        friction: ``mu > 0``, a float or ``m`` floats.
        solver: ``"native"`` (default: the fastest backend measured by
            ``benchmarks/bench_force_layer.py``, and the most accurate): a batched
            primal-dual interior-point solver with implicit derivatives, a C kernel built at
            install time for CPU tensors (the same algorithm in PyTorch on other devices,
            or where the kernels were not built); ``"MOREAU"`` or ``"DIFFCP"``: the
            cvxpylayers backends.
        smoothing: barrier weight of the smoothed friction cone; 0 solves the exact SOCP.
            Native and DIFFCP only (it adds ``-smoothing * sum_k log det`` of the cones).
        covariance: optional (n x n) SPD ``Sigma``; the problem is whitened by its Cholesky
            factor.
        regularization: ``epsilon`` (absolute).
        cone_solver: cone solver used by DIFFCP (default ``"CLARABEL"``).
        cone_solver_args: settings passed to that cone solver on every DIFFCP call, e.g.
            ``{"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}`` for
            Clarabel, which makes DIFFCP agree with the native backend to about 1e-6.
        max_iterations: interior-point iteration cap of the native backend.
        on_failure: ``"raise"`` (default): a problem whose solve fails raises
            :class:`ForceSolveError`; ``"flag"``: it is reported in its own status
            (``return_info=True``) and gets zero forces and zero derivatives, and the rest
            of the batch is unaffected (the estimators' models use this).

    Call ``layer(P, gamma, w)`` with ``P (..., n, 3m)``, ``gamma (..., n)``, ``w (..., m)``;
    leading dims broadcast. Returns ``f (..., 3m)`` in the input dtype (the solve runs in
    float64), or ``(f, ForceSolveInfo)`` with ``return_info=True`` (a per-problem
    :class:`~torchgpe.SolverStatus`). A solve that does not converge raises
    :class:`ForceSolveError`, or is flagged (``on_failure``). The native backend also takes
    ``initial_forces (..., 3m)``, a warm start (e.g. the forces of a nearby problem in an
    outer iteration); it changes the path, not the answer.
    """

    def __init__(self, num_contacts: int, num_measurements: int, friction, *,
                 solver: str = "native", smoothing: float = 0.0, covariance=None,
                 regularization: float = 1e-9, cone_solver: str = "CLARABEL",
                 cone_solver_args: dict | None = None, max_iterations: int = 300,
                 on_failure: str = "raise"):
        super().__init__()
        if on_failure not in ("raise", "flag"):
            raise ValueError(f"on_failure must be 'raise' or 'flag', got {on_failure!r}")
        self.on_failure = on_failure
        check_int("num_contacts", num_contacts, 1)
        check_int("num_measurements", num_measurements, 1)
        mu = torch.as_tensor(friction, dtype=torch.float64).reshape(-1)
        if mu.numel() == 1:
            mu = mu.expand(int(num_contacts)).clone()
        if mu.numel() != num_contacts:
            raise ValueError(f"friction must be a float or {num_contacts} floats, got {mu.numel()}")
        if not bool(torch.isfinite(mu).all()) or not bool((mu > 0).all()):
            raise ValueError(f"friction must be finite and > 0, got {mu.tolist()}")
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if not (smoothing >= 0 and smoothing < float("inf")):
            raise ValueError(f"smoothing must be finite and >= 0, got {smoothing}")
        if smoothing > 0 and solver == "MOREAU":
            raise ValueError("smoothing needs exponential cones: use solver='native' or 'DIFFCP'")
        if not regularization >= 0:
            raise ValueError(f"regularization must be >= 0, got {regularization}")
        self.m, self.n = int(num_contacts), int(num_measurements)
        self.solver, self.smoothing = solver, float(smoothing)
        self.regularization, self.cone_solver = float(regularization), cone_solver
        if cone_solver_args is not None and solver != "DIFFCP":
            raise ValueError("cone_solver_args applies to solver='DIFFCP' only")
        self.cone_solver_args = dict(cone_solver_args or {})
        check_int("max_iterations", max_iterations, 1)
        self.max_iterations = int(max_iterations)
        self.register_buffer("friction", mu)
        self.register_buffer("whitener", covariance_whitener(covariance, self.n, torch.float64))
        self._layer, self._layer_friction = None, None
        if solver != "native":
            self._cvxpy_layer()
        # state dicts saved before the cone scales were derived from `friction` hold them
        self._register_load_state_dict_pre_hook(_drop_cone_scale)

    # ------------------------------------------------------------------ friction cones
    def cone_scale(self) -> torch.Tensor:
        """(3m,) float64 ``D`` with ``g = D f`` in the unit cones: ``(mu_k, 1, 1)`` per
        contact, read from :attr:`friction` at every call (so that a friction changed in
        place or by ``load_state_dict`` is the one solved for)."""
        mu = self.friction.detach().to(torch.float64).reshape(-1)
        if mu.numel() != self.m or not all_true(torch.isfinite(mu) & (mu > 0)):
            raise ValueError(f"friction must be {self.m} finite numbers > 0, got "
                             f"{mu.tolist()}")
        return torch.stack((mu, torch.ones_like(mu), torch.ones_like(mu)), -1).reshape(-1)

    def cone_inverse(self) -> torch.Tensor:
        """(3m,) ``1 / D`` (:meth:`cone_scale`)."""
        return 1.0 / self.cone_scale()

    # ------------------------------------------------------------------ cvxpylayers
    def _cvxpy_layer(self):
        """The cvxpylayers layer for the current friction (built again when it changed)."""
        mu = self.friction.detach().to(torch.float64).cpu()
        if self._layer is None or not torch.equal(mu, self._layer_friction):
            self.cone_scale()  # (validates the friction)
            self._layer, self._layer_friction = self._build_cvxpy_layer(mu.numpy()), mu.clone()
        return self._layer

    def _build_cvxpy_layer(self, mu):
        # imported here, not at module level: cvxpy costs about 3 s to import, and the
        # default (native) backend does not need it
        cp = require("cvxpy", f"ContactForceLayer(solver={self.solver!r})")
        CvxpyLayer = require("cvxpylayers.torch",
                             f"ContactForceLayer(solver={self.solver!r})").CvxpyLayer
        if self.solver == "MOREAU":
            require("moreau", "ContactForceLayer(solver='MOREAU')")

        # A fresh Problem for every layer: two MOREAU layers built from one cp.Problem
        # silently return wrong answers (regression-tested).
        m, n = self.m, self.n
        f = cp.Variable(3 * m)
        P = cp.Parameter((n, 3 * m))
        gamma = cp.Parameter(n)
        sw = cp.Parameter(3 * m, nonneg=True)
        obj = 0.5 * cp.sum_squares(gamma - P @ f) + 0.5 * cp.sum_squares(cp.multiply(sw, f))
        cons = [cp.SOC(mu[k] * f[3 * k], f[3 * k + 1:3 * k + 3]) for k in range(m)]
        if self.smoothing > 0:
            barrier = 0
            for k in range(m):
                g0 = mu[k] * f[3 * k]
                # log(g0^2 - |g1|^2) = log(g0 - |g1|^2 / g0) + log(g0), both concave
                inner = cp.sum(g0 - cp.quad_over_lin(f[3 * k + 1:3 * k + 3], g0))  # scalar
                barrier += cp.log(inner) + cp.log(g0)
            obj = obj - self.smoothing * barrier
        problem = cp.Problem(cp.Minimize(obj), cons)
        if not problem.is_dpp():  # pragma: no cover - guarded by construction
            raise RuntimeError("internal error: the force problem is not DPP")
        return CvxpyLayer(problem, parameters=[P, gamma, sw], variables=[f], solver=self.solver)

    # ------------------------------------------------------------------ call
    def forward(self, P: torch.Tensor, gamma: torch.Tensor, w: torch.Tensor, *,
                initial_forces: torch.Tensor | None = None, return_info: bool = False):
        m3, n = 3 * self.m, self.n
        check_float_tensor("P", P, last_dims=(n, m3))
        check_float_tensor("gamma", gamma, last_dims=(n,))
        check_float_tensor("w", w, last_dims=(self.m,))
        check_same_dtype_device("P", P, gamma=gamma, w=w)
        if not all_true(w >= 0):
            raise ValueError("w must be >= 0 (penalty weights)")
        dtype = P.dtype
        try:
            batch = torch.broadcast_shapes(P.shape[:-2], gamma.shape[:-1], w.shape[:-1])
        except RuntimeError:
            raise ValueError(f"batch shapes of P {tuple(P.shape[:-2])}, gamma "
                             f"{tuple(gamma.shape[:-1])} and w {tuple(w.shape[:-1])} do not "
                             "broadcast") from None
        P64 = P.to(torch.float64).expand(batch + (n, m3)).reshape(-1, n, m3)
        g64 = gamma.to(torch.float64).expand(batch + (n,)).reshape(-1, n)
        w64 = w.to(torch.float64).expand(batch + (self.m,)).reshape(-1, self.m)
        if self.whitener is not None:  # (float64 whatever .to() made of the buffer)
            W = self.whitener.to(torch.float64)
            P64 = W @ P64
            g64 = (W @ g64.unsqueeze(-1)).squeeze(-1)
        w_rep = torch.neg(-self.regularization - w64.unsqueeze(-1).expand(-1, self.m, 3)
                          .reshape(-1, m3))  # w + eps, per force component
        if self.solver == "native":
            f0 = None
            if initial_forces is not None:
                check_float_tensor("initial_forces", initial_forces, last_dims=(m3,))
                try:
                    f0 = initial_forces.detach().to(torch.float64).expand(batch + (m3,))
                except RuntimeError:
                    raise ValueError(f"initial_forces of shape {tuple(initial_forces.shape)} does "
                                     f"not broadcast to the batch {tuple(batch)} + ({m3},)") from None
                f0 = f0.reshape(-1, m3)
            f, status, iters = self._solve_native(P64, g64, w_rep, f0)
        else:
            f, status, iters = self._solve_cvxpy(P64, g64, w_rep)
        self._check_status(status)
        f = f.reshape(batch + (m3,)).to(dtype)
        if return_info:
            return f, ForceSolveInfo(status.reshape(batch),
                                     None if iters is None else iters.reshape(batch))
        return f

    def _check_status(self, status):
        """Raise for failed problems unless failures are flagged (``on_failure="flag"``)."""
        if self.on_failure == "raise" and status.numel() and not all_true(
                status == int(SolverStatus.CONVERGED)):  # (not inspectable under vmap: skipped)
            bad = status != int(SolverStatus.CONVERGED)
            raise ForceSolveError(
                f"the {self.solver} force solve did not converge for {int(bad.sum())} of "
                f"{status.numel()} problems (statuses "
                f"{sorted({SolverStatus(int(v)).name for v in status[bad]})})")

    def linearize(self, P: torch.Tensor, gamma: torch.Tensor, w: torch.Tensor,
                  dP: torch.Tensor, dw: torch.Tensor, *,
                  initial_forces: torch.Tensor | None = None,
                  dgamma: torch.Tensor | None = None):
        """The forces and their directional derivatives along ``k`` tangents of ``(P, w)``
        (and of ``gamma`` if ``dgamma`` is given) in one pass (values only; native
        backend).

        Forward mode with ``k`` directions at once and no dual numbers: one solve, then the
        implicit rule of :class:`~torchgpe.forces._native.NativeForces` (``jvp``) for every
        direction. The Gauss-Newton estimator's Jacobian uses it.

        Args:
            P, gamma, w, initial_forces: as the call (here ``P (B..., n, 3m)``, ``gamma
                (B..., n)`` and ``w (B..., m)`` share the batch ``B...``).
            dP: (B..., k, n, 3m) tangents of ``P``.
            dw: (B..., k, m) tangents of ``w``.
            dgamma: optional (B..., k, n) tangents of ``gamma`` (default zero).

        Returns:
            ``(f (B..., 3m), df (B..., k, 3m), status (B...))``, the forces in the input
            dtype; failed problems raise, or with ``on_failure="flag"`` have zero forces
            and tangents.
        """
        if self.solver != "native":
            raise ValueError(f"linearize needs solver='native', this layer has {self.solver!r}")
        m3, n = 3 * self.m, self.n
        batch = P.shape[:-2]
        k = dP.shape[-3]
        if (dP.shape != batch + (k, n, m3) or gamma.shape != batch + (n,)
                or w.shape != batch + (self.m,) or dw.shape != batch + (k, self.m)
                or (dgamma is not None and dgamma.shape != batch + (k, n))):
            raise ValueError(f"linearize takes P {tuple(batch)} + ({n}, {m3}), gamma (n,), w (m,) "
                             f"and tangents dP (k, n, 3m), dw (k, m) on one batch; got P "
                             f"{tuple(P.shape)}, gamma {tuple(gamma.shape)}, w {tuple(w.shape)}, "
                             f"dP {tuple(dP.shape)}, dw {tuple(dw.shape)}")
        dtype, f64 = P.dtype, torch.float64
        with torch.no_grad():
            P64 = P.to(f64).reshape(-1, n, m3)
            g64 = gamma.to(f64).reshape(-1, n)
            dP64 = dP.to(f64).reshape(-1, k, n, m3)
            if self.whitener is not None:
                W = self.whitener.to(f64)
                P64, dP64 = W @ P64, W @ dP64
                g64 = (W @ g64.unsqueeze(-1)).squeeze(-1)
            B = P64.shape[0]
            w_rep = (w.to(f64).reshape(B, self.m, 1) + self.regularization).expand(
                B, self.m, 3).reshape(B, m3)
            dw_rep = dw.to(f64).reshape(B, k, self.m, 1).expand(B, k, self.m, 3).reshape(
                B, k, m3)
            g0 = None
            if initial_forces is not None:
                g0 = initial_forces.to(f64).reshape(B, m3) * self.cone_scale()
            D = self.cone_inverse()
            f, status, _, Q, z, tau = NativeForces.forward(
                P64, g64, w_rep, D, self.smoothing, self.max_iterations, g0)
            self._check_status(status)
            conv = status == int(SolverStatus.CONVERGED)
            # NativeForces.jvp for every direction: rhs = dP^T (gamma - P f) - P^T dP f - dw f
            res = g64 - (P64 @ f.unsqueeze(-1)).squeeze(-1)
            rhs = ((res[:, None, None, :] @ dP64).squeeze(-2)
                   - (dP64 @ f[:, None, :, None]).squeeze(-1) @ P64 - dw_rep * f.unsqueeze(1))
            if dgamma is not None:  # ... + P^T dgamma
                dg64 = dgamma.to(f64).reshape(B, k, n)
                if self.whitener is not None:
                    dg64 = dg64 @ self.whitener.to(f64).T
                rhs = rhs + dg64 @ P64

            def rep(t):  # (B, ...) -> (B k, ...)
                return t.unsqueeze(1).expand((B, k) + t.shape[1:]).reshape((B * k,) + t.shape[1:])

            df = _implicit_u(D, rep(Q), rep(f), rep(z), rep(conv), rep(tau),
                             (rhs * D).reshape(B * k, m3))
        return (f.reshape(batch + (m3,)).to(dtype), df.reshape(batch + (k, m3)).to(dtype),
                status.reshape(batch))

    def influence_trace(self, P: torch.Tensor, gamma: torch.Tensor,
                        w: torch.Tensor) -> torch.Tensor:
        """(B...) ``trace(d (P f*) / d gamma)``: the degrees of freedom the force fit takes
        from the readings, as in ridge regression (3 per free contact, none at the apex,
        under 2 for a sliding one, whose cone's curvature takes some, and between those
        under penalties or the cone's smoothing; a trace, so the same whitened or not).
        Values only; native backend. Arguments as :meth:`linearize`; zero where the solve
        failed."""
        m3, n = 3 * self.m, self.n
        batch = P.shape[:-2]
        eye = torch.eye(n, dtype=P.dtype, device=P.device).expand(batch + (n, n))
        zero_P = P.new_zeros(batch + (n, n, m3))
        zero_w = w.new_zeros(batch + (n, self.m))
        _, df, _ = self.linearize(P, gamma, w, zero_P, zero_w, dgamma=eye)  # (B..., n, 3m)
        return (P * df.to(P.dtype)).sum((-1, -2))  # sum_i (P df_i)_i

    def _solve_native(self, P, gamma, w_rep, f0=None):
        g0 = None if f0 is None else f0 * self.cone_scale()
        # (a warm start that does not centre quickly restarts cold inside the solver)
        f, status, iters, *_ = native_forces(P, gamma, w_rep, self.cone_inverse(),
                                             self.smoothing, self.max_iterations, g0)
        return f, status, iters

    def _solve_cvxpy(self, P, gamma, w_rep):
        if P.shape[0] == 0:  # an empty batch: nothing to solve (as the native backend)
            return (P.new_zeros(0, 3 * self.m), torch.zeros(0, dtype=torch.int64), None)
        args = ({"solve_method": self.cone_solver, **self.cone_solver_args}
                if self.solver == "DIFFCP" else {})
        needs_grad = torch.is_grad_enabled() and (P.requires_grad or gamma.requires_grad
                                                  or w_rep.requires_grad)
        if self.solver == "DIFFCP" and needs_grad:
            args["mode"] = "dense"  # the default lsqr backward is ~5e-4 inaccurate
        # Scale the data as the native solver does, so that the cone solvers' absolute
        # tolerances become relative: f = s C f' with c_k per contact (the norm of P's block)
        # and s the readings' scale, which maps the friction cones onto themselves and the
        # problem onto one in (P C, gamma / s, w c^2), with s the readings' largest entry
        # over _READING_SCALE (scaled readings of 1 left MOREAU 10-70x less accurate than
        # readings of 10: 1e-4 against 2e-6 of the forces, measured against the native
        # solve on problems with heavily weighted contacts; DIFFCP with tight Clarabel
        # settings is more accurate at 1). The barrier of the smoothed cone is invariant
        # under C but not under s, so s = 1 there. The scales are constants of the
        # reparametrisation (detached): the optimum does not depend on them.
        B = P.shape[0]
        with torch.no_grad():
            blocks = P.detach().reshape(B, self.n, self.m, 3).square().sum((1, 3)).sqrt()
            c = 1.0 / blocks.clamp_min(1e-300)  # (B, m)
            c = torch.where(torch.isfinite(c) & (blocks > 0), c, torch.ones_like(c))
            c3 = c.repeat_interleave(3, -1)  # (B, 3m)
            s_g = gamma.detach().abs().amax(-1).clamp_min(1e-300) / _READING_SCALE[self.solver]
            if self.smoothing > 0:
                s_g = torch.ones_like(s_g)
        Ps = P * c3.unsqueeze(-2)
        try:
            (fs,) = self._cvxpy_layer()(Ps, gamma / s_g.unsqueeze(-1),
                                        torch.sqrt(w_rep) * c3, solver_args=args)
        except Exception as err:  # cvxpy.SolverError, diffcp failures, ...
            raise ForceSolveError(f"the {self.solver} force solve failed: {err}") from err
        f = fs * c3 * s_g.unsqueeze(-1)
        conv = torch.isfinite(f).all(-1) & self._certified(P, gamma, w_rep, f.detach())
        status = torch.where(conv, int(SolverStatus.CONVERGED),
                             int(SolverStatus.NUMERICAL_FAILURE))
        f = torch.where(conv.unsqueeze(-1), f, torch.zeros_like(f))
        return f, status, None

    def _certified(self, P, gamma, w_rep, f, tol: float = 1e-2):
        """(B,) bool: ``f`` is a solution of eq. 10 to ``tol`` of the problem's scale, by an
        independent certificate (the cvxpylayers backends report no status). At their
        default settings they are accurate to about 1e-4 of the scale (tested), so the
        default ``tol`` of 1e-2 catches wrong answers, not loose ones.

        ``f`` must lie in the friction cones; for the exact problem (no smoothing) the
        optimality conditions must hold too: with ``g = D f`` and ``z = Q g - c`` (the
        dual), ``z`` in the cones and ``g . z = 0``.
        """
        with torch.no_grad():
            B = P.shape[0]
            P, gamma, w_rep, f = (t.detach().to(torch.float64) for t in (P, gamma, w_rep, f))
            # the problem's force scale: the solution's, or the data's (|gamma| / |P|) where
            # the solution sits at the cones' apex
            p_max = P.abs().amax((-1, -2)).clamp_min(1e-300)
            f_scale = torch.maximum(f.abs().amax(-1), gamma.abs().amax(-1) / p_max).clamp_min(
                1e-300)
            scale = p_max * f.abs().amax(-1) + gamma.abs().amax(-1)
            D = self.cone_scale()
            g = (f * D).reshape(B, self.m, 3)
            feasible = (g[..., 1:].norm(dim=-1) - g[..., 0]).amax(-1) <= tol * f_scale
            if self.smoothing > 0:
                return feasible
            Ps = P / D
            Q = Ps.transpose(-1, -2) @ Ps + torch.diag_embed(w_rep / (D * D))
            cvec = (gamma.unsqueeze(-2) @ Ps).squeeze(-2)
            z = ((Q @ (f * D).unsqueeze(-1)).squeeze(-1) - cvec).reshape(B, self.m, 3)
            zscale = scale * p_max
            dual = (z[..., 1:].norm(dim=-1) - z[..., 0]).amax(-1) <= tol * zscale
            gap = (g * z).sum((-1, -2)).abs() <= tol * zscale * f_scale
            return feasible & dual & gap

    def extra_repr(self) -> str:
        return (f"num_contacts={self.m}, num_measurements={self.n}, solver={self.solver!r}, "
                f"smoothing={self.smoothing}")


#: the largest scaled reading each cvxpylayers backend sees (see _solve_cvxpy)
_READING_SCALE = {"MOREAU": 10.0, "DIFFCP": 1.0}


def _drop_cone_scale(state_dict, prefix, *args):
    state_dict.pop(prefix + "_cone_scale", None)

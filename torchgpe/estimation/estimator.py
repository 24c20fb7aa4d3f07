"""Estimators for Problem 1: Gauss-Newton / Levenberg-Marquardt with multi-start (eq. 11).

Both estimators take a :class:`~torchgpe.estimation.model.ContactModel` and are called the
same way, ``estimator(frame_poses, gamma)``, so they are swapped by one argument (see
:func:`make_estimator`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.autograd.forward_ad as fwAD
from torch import nn

from .._status import SolverStatus
from ..backend import check_backend, select
from .._validation import as_tensor, check_float_tensor, check_int, numbers_tensor
from . import _lm
from .model import ContactModel, ModelOutput

__all__ = ["EstimationResult", "GaussNewtonEstimator", "model_jacobian", "cost_gradient",
           "cost_hessian", "implicit_estimate", "make_estimator", "uniform_prior",
           "offset_prior"]


@dataclass
class EstimationResult:
    """Estimates for a batch of problems, shaped ``batch (...)``.

    Attributes:
        xi: (..., n_xi) the estimate (differentiable, see :class:`GaussNewtonEstimator`).
        forces: (..., T, 3m) contact forces at the estimate.
        cost: (...) final high-level cost (eq. 11).
        status: (...) int64 :class:`~torchgpe.SolverStatus`. ``CONVERGED``: the chosen start
            met the stopping test within the budget (a particle filter: its best particle
            is trusted) and all its contact features and force solves converged;
            ``NUMERICAL_FAILURE``: they did not, at the estimate (its cost is not to be
            trusted); ``MAX_ITERATIONS``: the iteration cap came first. Converged says
            that the method ended as it should, not that the estimate is accurate: a
            local minimum, or a particle filter whose prior excludes the truth, converges.
        iterations: (...) int64 iterations of the chosen start (filter rounds for a
            particle filter).
        start_costs: (..., S) final cost of every start (or the particle costs).
        covariance: (..., n_xi, n_xi) the estimate's covariance, or None (not computed).
            Gauss-Newton: the Laplace approximation at ``xi*``, ``s^2 (J^T J)^-1`` from the
            residual Jacobian of eq. 11, penalty rows included. ``s^2 = 1`` when the
            model whitens its readings (a ``covariance``); otherwise ``s^2 = ||r_meas||^2
            / (T n - n_xi - force_dof)``, the readings' residual variance at the estimate
            (``force_dof``: the readings' degrees of freedom the force fits take,
            :meth:`ContactModel.force_dof`), which also absorbs model mismatch. It ignores
            what a local quadratic cannot see: other minima, and mismatch that biases
            rather than spreads. Where ``J^T J`` is
            singular (an unobservable direction) it is ``inf``. Particle filter: the
            weighted covariance of the final particles (their spread under the last,
            annealed likelihood, not a posterior).
        contact_pairs: the object/environment piece pairs the estimator evaluated: those
            the broad phase kept (:meth:`ContactModel.broad_phase`), or all of them.
            ``forces`` always has every pair, zero for those dropped.
        backend: the path the estimate took, ``"compiled"`` or ``"torch"``
            (:func:`torchgpe.backend.select`; the particle filter's model evaluations).
    """

    xi: torch.Tensor
    forces: torch.Tensor
    cost: torch.Tensor
    status: torch.Tensor
    iterations: torch.Tensor
    start_costs: torch.Tensor
    covariance: torch.Tensor | None = None
    contact_pairs: int | None = None
    backend: str | None = None

    @property
    def converged(self) -> torch.Tensor:
        """(...) bool, ``status == SolverStatus.CONVERGED``."""
        return self.status == SolverStatus.CONVERGED


def laplace_covariance(model, xi: torch.Tensor, frame_poses: torch.Tensor,
                       gamma: torch.Tensor) -> torch.Tensor:
    """(..., n_xi, n_xi) ``s^2 (J^T J)^-1`` at ``xi`` (see :class:`EstimationResult`)."""
    with torch.no_grad():
        out, J = model_jacobian(model, xi.detach(), frame_poses, gamma)
        return covariance_from_jacobian(model, J, out.residual, gamma.shape[-2],
                                        _force_dof(model, xi, frame_poses, gamma))


def _force_dof(model, xi, frame_poses, gamma):
    """:meth:`ContactModel.force_dof` where the covariance needs it (a model that does not
    whiten its readings), else None."""
    return None if model.whitener is not None else model.force_dof(xi.detach(), frame_poses,
                                                                   gamma)


def covariance_from_jacobian(model, J: torch.Tensor, residual: torch.Tensor,
                             num_steps: int, force_dof=None) -> torch.Tensor:
    """:func:`laplace_covariance` from the residual Jacobian ``J (..., R, n_xi)`` (terms'
    rows included) and the residuals ``(..., R)`` at the estimate, e.g. the estimator's
    own at its last iterate. Without a reading covariance, ``s^2 = ||r_meas||^2 / (T n -
    n_xi - force_dof)``, ``force_dof (...)`` the readings' degrees of freedom the force
    fits take (:meth:`ContactModel.force_dof`; None counts none)."""
    with torch.no_grad():
        n, dtype = J.shape[-1], J.dtype
        # the normal matrix in float64, scaled to a unit diagonal (D F D): its condition
        # then measures the directions' observability, not the units of xi
        J64 = J.to(torch.float64)
        F = J64.transpose(-1, -2) @ J64
        d = F.diagonal(dim1=-2, dim2=-1)
        s = torch.where(d > 0, d.clamp_min(1e-300).rsqrt(), torch.zeros_like(d))
        Fs = s.unsqueeze(-1) * F * s.unsqueeze(-2)
        eye = torch.eye(n, dtype=F.dtype, device=F.device).expand(F.shape)
        inv_s, info = torch.linalg.solve_ex(Fs, eye)
        inv = s.unsqueeze(-1) * inv_s * s.unsqueeze(-2)
        # a singular (or numerically singular) J^T J: an unobservable direction. J has
        # the relative accuracy of its dtype, so J^T J's condition may reach eps(J)^-2
        evals = torch.linalg.eigvalsh(Fs)
        floor = max(1e3 * torch.finfo(torch.float64).eps, (10 * torch.finfo(dtype).eps) ** 2)
        cond_ok = ((info == 0) & torch.isfinite(inv).all(-1).all(-1) & (d > 0).all(-1)
                   & (evals[..., 0] > evals[..., -1] * floor))
        inv = torch.where(cond_ok[..., None, None], inv, torch.full_like(inv, float("inf")))
        if model.whitener is None:
            T, m = num_steps, model.num_measurements
            r_meas = residual[..., :T * m].to(torch.float64)
            dof = torch.as_tensor(float(T * m - n), dtype=torch.float64)
            if force_dof is not None:
                dof = dof - torch.as_tensor(force_dof, dtype=torch.float64)
            inv = inv * ((r_meas * r_meas).sum(-1) / dof.clamp_min(1.0))[..., None, None]
        return inv.to(dtype)


def broad_phase_model(model: ContactModel, lower, upper, frame_poses, points):
    """The model an estimator solves: ``model`` culled to the environment pieces that can
    come within its horizon (:meth:`ContactModel.broad_phase`) anywhere in the box that
    holds the bounds ``[lower, upper]`` and the points ``points (..., n_xi)`` it evaluates
    outside them (its starts or initial particles). Without bounds, or with an infinite
    horizon, ``model`` itself."""
    if lower is None or model.horizon == float("inf") or not hasattr(
            model.parameterization, "reach"):
        return model
    flat = points.detach().reshape(-1, points.shape[-1]).to(lower.dtype)
    low = torch.minimum(lower, flat.amin(0)).cpu()
    high = torch.maximum(upper, flat.amax(0)).cpu()
    return model.culled(model.broad_phase(frame_poses, low, high))


def full_forces(model: ContactModel, culled: ContactModel, forces: torch.Tensor):
    """``forces (..., 3m')`` of the culled model's pairs in the full model's layout (zero
    for the pairs dropped, which take none)."""
    if culled is model:
        return forces
    piece_map = culled.piece_map.to(forces.device)  # (T, m')
    T, slots = piece_map.shape
    m_i, m_env = len(model.object_geometry), len(model.environment_geometry)
    f = forces.reshape(forces.shape[:-1] + (m_i, slots, 3))  # (..., T, m_i, m', 3)
    out = f.new_zeros(f.shape[:-2] + (m_env, 3))
    idx = piece_map.reshape(T, 1, slots, 1).expand(f.shape)
    return out.scatter(-2, idx, f).flatten(-3)


def estimation_status(done: torch.Tensor, features_converged: torch.Tensor) -> torch.Tensor:
    """The per-problem :class:`~torchgpe.SolverStatus` of an estimate."""
    return torch.where(~features_converged, int(SolverStatus.NUMERICAL_FAILURE),
                       torch.where(done, int(SolverStatus.CONVERGED),
                                   int(SolverStatus.MAX_ITERATIONS)))


def _as_box(name: str, value, dtype=torch.float64) -> torch.Tensor:
    """Finite numbers (a tensor, array or list) as a float tensor, or an error naming
    ``name``."""
    t = numbers_tensor(name, value, dtype)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    return t


def check_covariance_option(covariance):
    """The estimators' ``covariance`` argument, a bool or a ``CovarianceCalibration``:
    returns the calibration (or None), or raises a ``TypeError``."""
    from .uncertainty import CovarianceCalibration

    if not isinstance(covariance, (bool, CovarianceCalibration)):
        raise TypeError(f"covariance must be a bool or a CovarianceCalibration, got "
                        f"{type(covariance).__name__}")
    return covariance if isinstance(covariance, CovarianceCalibration) else None


def check_prior(prior, num_parameters: int):
    """``prior``, a sampler ``(shape, generator, dtype) -> (..., n_xi)``, or a
    ``TypeError`` (a ``(low, high)`` pair is not one: use ``uniform_prior(low, high)``)."""
    if not callable(prior):
        hint = (" (for a box, pass uniform_prior(low, high))"
                if isinstance(prior, (tuple, list)) else "")
        raise TypeError(f"prior must be a callable sampler (shape, generator, dtype) -> "
                        f"(..., {num_parameters}), got {type(prior).__name__}{hint}")
    return prior


def uniform_prior(low, high):
    """A sampler ``(shape, generator, dtype) -> (..., n_xi)`` uniform in the box [low, high]."""
    low, high = _as_box("low", low), _as_box("high", high)
    if low.shape != high.shape or low.ndim != 1 or not bool((high > low).all()):
        raise ValueError("low and high must be 1-D of equal length with high > low")

    def sample(shape, generator=None, dtype=torch.float64):
        u = torch.rand(tuple(shape) + low.shape, generator=generator, dtype=torch.float64)
        return (low + (high - low) * u).to(dtype)

    sample.low, sample.high = low, high
    return sample


def offset_prior(limits, *, bounds_factor: float = 3.0):
    """``(prior, bounds)`` for an offset known to within ``±limits (n_xi,)``: the prior
    uniform over the box (:func:`uniform_prior`), and the estimators' ``bounds``
    ``bounds_factor`` (>= 1) times wider. For a planar grasp offset known to 3 mm and
    3 deg: ``offset_prior([0.003, 0.003, math.radians(3)])``."""
    lim = _as_box("limits", limits)
    if lim.ndim != 1 or not lim.numel() or not bool((lim > 0).all()):
        raise ValueError(f"limits must be positive numbers, one per parameter, got "
                         f"{lim.tolist()}")
    if not (isinstance(bounds_factor, (int, float)) and 1 <= bounds_factor < float("inf")):
        raise ValueError(f"bounds_factor must be a finite number >= 1 (the bounds contain "
                         f"the prior), got {bounds_factor!r}")
    return uniform_prior(-lim, lim), (-bounds_factor * lim, bounds_factor * lim)


def register_bounds(module: nn.Module, bounds, num_parameters: int, dtype) -> None:
    """Register optional ``(low, high)`` box bounds as ``module.lower`` / ``module.upper``."""
    if bounds is None:
        module.lower = module.upper = None
        return
    if not isinstance(bounds, (tuple, list)) or len(bounds) != 2:
        raise TypeError(f"bounds must be a (low, high) pair, got {type(bounds).__name__}")
    lo, hi = _as_box("bounds low", bounds[0], dtype), _as_box("bounds high", bounds[1], dtype)
    if lo.shape != (num_parameters,) or hi.shape != lo.shape or not bool((hi > lo).all()):
        raise ValueError(f"bounds must be two ({num_parameters},) tensors with high > low")
    module.register_buffer("lower", lo)
    module.register_buffer("upper", hi)


_JACOBIAN_METHODS = ("auto", "lean", "forward-ad")


def model_jacobian(model: ContactModel, xi: torch.Tensor, frame_poses: torch.Tensor,
                   gamma: torch.Tensor, *, method: str = "auto",
                   **kwargs) -> tuple[ModelOutput, torch.Tensor]:
    """Residuals and their exact Jacobian ``J = dr/dxi`` (..., R, n_xi) by forward mode.

    Values only: the model's parameters enter detached (differentiate through the model
    itself, or :func:`implicit_estimate`). Two ways, which agree to rounding (tested):

    * ``"lean"``: :meth:`ContactModel.linearize`, all ``n_xi`` directions in one pass of
      closed-form tangents, no dual numbers; the native force backend only.
    * ``"forward-ad"``: forward-mode AD through the model's ``forward``, the ``n_xi``
      tangents riding on a replicated batch (any model; the reference).

    ``"auto"`` (default) takes ``"lean"`` wherever it applies. Returns the output and ``J``.
    """
    if method not in _JACOBIAN_METHODS:
        raise ValueError(f"method must be one of {_JACOBIAN_METHODS}, got {method!r}")
    lean_ok = model.force_layer.solver == "native"
    if method == "lean" and not lean_ok:
        raise ValueError("method='lean' needs the native force backend, the model has "
                         f"{model.force_layer.solver!r}")
    if method != "forward-ad" and lean_ok:
        return model.linearize(xi, frame_poses, gamma, **kwargs)
    n = model.num_parameters
    eye = torch.eye(n, dtype=xi.dtype, device=xi.device)
    xi_rep = xi.detach().unsqueeze(-2).expand(xi.shape[:-1] + (n, n)).contiguous()
    tangent = eye.expand(xi_rep.shape).contiguous()
    fp = frame_poses.unsqueeze(-3)
    g = gamma.unsqueeze(-3)
    init = kwargs.pop("initial_normal", None)
    if init is not None:
        init = init.unsqueeze(-5)
    f0 = kwargs.pop("initial_forces", None)
    if f0 is not None:
        kwargs["initial_forces"] = f0.unsqueeze(-3)
    k = xi.ndim - 1  # position of the tangent dimension in every output
    with fwAD.dual_level():
        # Every tensor enters as a dual number (zero tangents for the constants): in eager
        # PyTorch an op that mixes a dual and a plain tensor takes a slow path, about 0.2 ms
        # each (a peg-in-hole Jacobian call: 30 ms with plain buffers, 17 ms all dual).
        state = {name: _dual(t) for name, t in
                 list(model.named_parameters()) + list(model.named_buffers())}
        out = torch.func.functional_call(
            model, state, (fwAD.make_dual(xi_rep, tangent), _dual(fp), _dual(g)),
            {"initial_normal": init, **kwargs}, strict=False)
        dr = fwAD.unpack_dual(out.residual).tangent
        first = ModelOutput(*(fwAD.unpack_dual(t).primal.select(k, 0) for t in out))
    if dr is None:  # the residuals do not depend on xi
        dr = torch.zeros(out.residual.shape, dtype=xi.dtype, device=xi.device)
    return first, dr.transpose(-1, -2)  # (..., n_tangent, R) -> (..., R, n_xi)


def _dual(t):
    if t is None or not t.is_floating_point():
        return t
    return fwAD.make_dual(t.detach(), torch.zeros_like(t))


class GaussNewtonEstimator(nn.Module):
    """Levenberg-Marquardt (damped Gauss-Newton) on eq. 11 with multi-start.

    Every start of every problem runs in one batch: each iteration is one growth-distance
    call and one force solve for all ``problems x starts x steps x contacts`` at once, with
    the Jacobian from forward-mode implicit derivatives (:func:`model_jacobian`). The best
    final cost over the starts wins.

    Args:
        model: the :class:`ContactModel`.
        prior: sampler of initial ``xi`` (see :func:`uniform_prior`).
        num_starts: starts per problem (the paper uses 3); the first is the prior's centre
            when ``include_center``.
        max_iterations: LM iteration cap.
        tol: converged when the Gauss-Newton model can lower the cost by at most ``tol``
            relative (``1/2 g^T (J^T J)^-1 g <= tol * cost``, a gradient test in the
            problem's own metric), or an accepted step lowers it by less than that, or a
            step is below ``step_tol`` (max-norm, in ``xi`` units), or the damping
            saturates (no decrease is possible: a minimum to rounding).
        damping: initial LM damping (relative to ``diag(J^T J)``).
        include_center: start one of the starts at the prior's centre.
        bounds: optional ``(low, high)`` box for ``xi``; trial points are projected onto it
            (projected LM), e.g. a few times the prior's support.
        max_step: optional (n_xi,) largest step per coordinate (a box trust region); a
            longer step is shortened along its direction. Keeps trial points, and with them
            the contact solves, in plausible configurations; default: half the prior's
            width when the prior has bounds.
        damping_factors: the damping candidates per iteration, relative to the current
            damping ``lam``: each iteration tries the step of every ``lam * factor`` in one
            batched model call and keeps the best accepted one (``(1.0,)``: classic LM).
            ``"auto"``: ``(1/8, 1, 8)`` for at most 16 starts in all on the PyTorch loop
            (where a model call costs its overhead, so that three candidates cost little
            more than one and save iterations: 20-25% less time per peg-in-hole estimate),
            else ``(1.0,)``: a large batch, and the compiled estimator, cost by their size
            (there the candidates doubled the time per estimate; measured).
        drop_starts: stop a start once a converged start of the same problem has a cost
            below the start's own cost minus the most its Gauss-Newton model can still
            gain: locally it cannot win. Such a start keeps its cost in ``start_costs``
            and is never reported as converged.
        newton_polish: Newton steps on the exact gradient (with :func:`cost_hessian`) after
            LM, kept where they do not raise the cost (beyond its rounding). LM stops at the
            resolution of the cost; the polish drives the gradient to that of the solvers,
            which is what the implicit derivative of ``xi*`` assumes (stationarity).
        covariance: also return the estimate's Laplace covariance
            (``EstimationResult.covariance``): one more Jacobian at ``xi*`` (measured: 1.2
            ms on a 3.2 ms peg-in-hole estimate, so it is off by default), and for a model
            that does not whiten its readings the force fits' degrees of freedom
            (:meth:`ContactModel.force_dof`, about 3 ms more per call). A
            :class:`~torchgpe.estimation.CovarianceCalibration` (from
            :func:`~torchgpe.estimation.calibrate_covariance` on a calibration run with
            known truths) returns the calibrated covariance instead.
        broad_phase: where the model has a finite ``horizon`` and the estimator has
            ``bounds``, solve on the pairs that can come within the horizon inside them
            (:func:`broad_phase_model`): the same estimate, in time that follows the
            pieces near the touches. ``False`` solves on every pair.
        covariance_from_last_step: build it from the LM's own last Jacobian instead (the
            compiled estimator returns it): 0.1-0.15 ms instead of 1.2 ms, for a tracker's
            updates. That Jacobian comes from warm-started solves, so the covariance
            depends on the path to ``xi*`` at the solvers' tolerance (about 4e-6 relative
            measured); the default, a fresh Jacobian, is a function of ``xi*`` alone.
        backend: ``"auto"``, ``"compiled"`` or ``"torch"``: the path of the whole estimate
            (:func:`torchgpe.backend.select`, ``task="estimate"``); default: the model's
            ``backend``. The compiled estimate is one call for every start of every
            problem; the ``"torch"`` loop below is its specification, step for step.
            ``EstimationResult.backend`` says which ran.
    """

    def __init__(self, model: ContactModel, prior, *, num_starts: int = 3,
                 max_iterations: int = 100, tol: float = 1e-4, step_tol: float = 1e-8,
                 damping: float = 1e-1, include_center: bool = True, bounds=None,
                 newton_polish: int = 0, max_step=None, drop_starts: bool = True,
                 damping_factors="auto", covariance: bool = False,
                 covariance_from_last_step: bool = False, broad_phase: bool = True,
                 backend: str | None = None):
        super().__init__()
        self.backend = None if backend is None else check_backend(backend)
        self.broad_phase = bool(broad_phase)
        self.calibration = check_covariance_option(covariance)
        self.covariance = covariance is not False
        self.covariance_from_last_step = bool(covariance_from_last_step)
        check_int("num_starts", num_starts, 1)
        check_int("max_iterations", max_iterations, 1)
        if not (tol > 0 and step_tol > 0 and damping > 0):
            raise ValueError("tol, step_tol and damping must be positive")
        self.model, self.prior = model, check_prior(prior, model.num_parameters)
        self.num_starts, self.max_iterations = int(num_starts), int(max_iterations)
        self.tol, self.step_tol, self.damping = float(tol), float(step_tol), float(damping)
        self.include_center = bool(include_center)
        check_int("newton_polish", newton_polish, 0)
        self.newton_polish = int(newton_polish)
        self.drop_starts = bool(drop_starts)
        if isinstance(damping_factors, str) and damping_factors != "auto":
            raise ValueError(f"damping_factors must be 'auto' or positive numbers, got "
                             f"{damping_factors!r}")
        self.damping_factors = damping_factors
        for f in ((_SMALL_BATCH_FACTORS, (1.0,)) if isinstance(damping_factors, str)
                  else (damping_factors,)):
            f = torch.as_tensor(f, dtype=torch.float64).reshape(-1)
            if f.numel() < 1 or not bool((f > 0).all() & torch.isfinite(f).all()):
                raise ValueError(f"damping_factors must be 'auto' or positive numbers, got "
                                 f"{damping_factors}")
        if max_step is None and hasattr(prior, "low"):
            max_step = 0.5 * (prior.high - prior.low)
        if max_step is not None:
            max_step = torch.as_tensor(max_step, dtype=model.dtype)
            if max_step.shape != (model.num_parameters,) or not bool((max_step > 0).all()):
                raise ValueError(f"max_step must be {model.num_parameters} positive numbers")
            self.register_buffer("max_step", max_step)
        else:
            self.max_step = None
        register_bounds(self, bounds, model.num_parameters, model.dtype)

    def path(self, model: ContactModel | None = None) -> tuple[str, str]:
        """``("compiled" | "torch", reason)``: the path an estimate takes
        (:func:`torchgpe.backend.select`)."""
        model = self.model if model is None else model
        backend = model.backend if self.backend is None else self.backend
        return select(model, backend=backend, task="estimate")

    def initial_starts(self, batch, generator=None) -> torch.Tensor:
        device = self.model.environment_pose.device
        xi0 = self.prior(tuple(batch) + (self.num_starts,), generator, self.model.dtype)
        xi0 = xi0.to(device)  # drawn where the generator lives (the CPU)
        if self.include_center and hasattr(self.prior, "low"):
            centre = (0.5 * (self.prior.low + self.prior.high)).to(xi0.dtype).to(device)
            xi0[..., 0, :] = centre
        return xi0

    @torch.no_grad()
    def solve(self, frame_poses, gamma, xi0, *, return_jacobian: bool = False, model=None):
        """Run LM from ``xi0 (..., S, n_xi)``; returns per-start xi, output, iterations and
        done, and with ``return_jacobian`` the residual Jacobian at each start's last
        iterate (..., S, R, n_xi), terms' rows included. ``model``: the estimator's own
        (default) or its culled form (:func:`broad_phase_model`)."""
        model = self.model if model is None else model
        fp, g = frame_poses.unsqueeze(-3), gamma.unsqueeze(-3)
        xi = xi0.clone()
        if self.path(model)[0] == "compiled":
            res = self._solve_compiled(frame_poses, gamma, xi, self._factors(xi),
                                       return_jacobian, model)
            return res if return_jacobian else res[:4]
        out, J = model_jacobian(model, xi, fp, g)
        opts = _lm.Options(self.tol, self.step_tol, self._factors(xi), self.max_step,
                           self.lower, self.upper, self.drop_starts)
        fp_c, g_c = fp.unsqueeze(-3), g.unsqueeze(-3)  # against (..., S, C) trials

        def evaluate(trials, out_c, J_c, active):
            return self._trial(model, trials, fp_c, g_c, out_c, J_c, active)

        state = _lm.init(xi, out, J, self.damping)
        for _ in range(self.max_iterations):
            state = _lm.step(state, evaluate, opts)
            if bool(state.done.all()):
                break
        xi, out, iters, J = state.xi, state.out, state.iterations, state.J
        done, dropped = state.done, state.dropped
        if return_jacobian:
            return xi, out, iters, done & ~dropped, J
        return xi, out, iters, done & ~dropped

    def _factors(self, xi):
        factors = self.damping_factors
        if isinstance(factors, str):  # "auto": candidates pay where the solves are overhead-bound
            small = xi.numel() // xi.shape[-1] <= _SMALL_BATCH
            factors = _SMALL_BATCH_FACTORS if small and self.path()[0] != "compiled" else (1.0,)
        return torch.as_tensor(factors, dtype=torch.float64, device=xi.device).reshape(-1)

    def _solve_compiled(self, frame_poses, gamma, xi, factors, return_jacobian=False,
                        model=None):
        """:meth:`solve` as one call of the compiled estimator (``_model_kernel.c``,
        ``tg_lm_solve``): the same iteration, step for step, on the compiled model with a
        :class:`PoseOffset` (tested against the loop in :meth:`solve`)."""
        import ctypes

        from .. import _kernels
        from .model import _ptr, compiled_model_args, compiled_output, compiled_steps

        model, f64 = self.model if model is None else model, torch.float64
        batch, S, n = xi.shape[:-2], xi.shape[-2], xi.shape[-1]
        T, nr = frame_poses.shape[-2], model.num_measurements
        P = 1
        for d in batch:
            P *= d
        frames = frame_poses.expand(batch + frame_poses.shape[-2:])
        F = model.sensor.frame_pose(frames).to(f64).reshape(P, T, 7).contiguous()
        steps, keep = compiled_steps(model, frames, gamma.expand(batch + (T, nr)), P * T)
        a = compiled_model_args(model)
        m, E = a["m_i"] * a["m_j"], P * S
        R = T * (nr + m)
        param = model.parameterization
        nominal = param.nominal.to(f64).contiguous()
        basis = param.basis.to(f64).contiguous()
        xi = xi.to(f64).reshape(E, n).contiguous().clone()
        new = xi.new_empty
        res, cost, forces = new(E, R), new(E), new(E, T, 3 * m)
        pred, gaps, normals = new(E, T, nr), new(E, T, m), new(E, T, m, 3)
        conv, iters, done = (torch.empty(E, dtype=torch.int64) for _ in range(3))
        J = new(E, R, n) if return_jacobian else None
        max_step = None if self.max_step is None else self.max_step.to(f64).contiguous()
        lower = None if self.lower is None else self.lower.to(f64).contiguous()
        upper = None if self.upper is None else self.upper.to(f64).contiguous()
        factors = factors.to(f64).contiguous()
        prior_mean = prior_U = None
        if len(model.terms):  # one PriorTerm (torchgpe.backend)
            term = model.terms[0]
            if term.mean.shape != (n,) or term.sqrt_precision.shape != (n, n):
                raise ValueError(f"the model's PriorTerm must have mean ({n},) and precision "
                                 f"({n}, {n}), got {tuple(term.mean.shape)} and "
                                 f"{tuple(term.sqrt_precision.shape)}")
            prior_mean = term.mean.detach().to(f64).expand(P, n).contiguous()
            prior_U = term.sqrt_precision.to(f64).contiguous()
        options = _kernels.STRUCTS["tg_lm_options_t"](
            num_parameters=n, nominal=nominal.data_ptr(), basis=basis.data_ptr(),
            max_iterations=self.max_iterations, tol=self.tol, step_tol=self.step_tol,
            damping=self.damping, num_factors=factors.numel(), factors=factors.data_ptr(),
            max_step=_ptr(max_step), lower=_ptr(lower), upper=_ptr(upper),
            drop_starts=int(self.drop_starts), prior_mean=_ptr(prior_mean),
            prior_sqrt_precision=_ptr(prior_U))
        out = _kernels.STRUCTS["tg_lm_out_t"](*(_ptr(t) for t in (
            res, cost, forces, pred, gaps, normals, J, conv, iters, done)))
        _kernels.calls["lm_solve"] += 1
        rc = _kernels.library().tg_lm_solve(ctypes.byref(a["struct"]), ctypes.byref(options),
                                            P, S, T, F.data_ptr(), ctypes.byref(steps),
                                            xi.data_ptr(), ctypes.byref(out))
        if rc != 0:
            raise MemoryError("the compiled estimator could not allocate its workspace")
        lead = batch + (S,)
        out = compiled_output(model, res.reshape(lead + (R,)), forces.reshape(lead + (T, 3 * m)),
                              pred.reshape(lead + (T, nr)), gaps.reshape(lead + (T, m)),
                              normals.reshape(lead + (T, a["m_i"], a["m_j"], 3)),
                              conv.bool().reshape(lead))
        xi = xi.reshape(lead + (n,))
        if J is not None:
            J = J.reshape(lead + (R, n)).to(model.dtype)
        out, J = model._with_terms(xi, out, J)  # the terms' rows, and the cost with them
        return xi, out, iters.reshape(lead), done.bool().reshape(lead), J

    @staticmethod
    def _trial(model, xi, fp, g, out, J, active):
        """Model and Jacobian at ``xi`` for the active starts only (the rest keep ``out``).

        Stopped starts are left out of the solves: late iterations then cost what the
        slowest problems need, not what the whole batch does.
        """
        lead = xi.shape[:-1]
        if not bool(active.any()):
            return out, J
        if bool(active.all()):
            return model_jacobian(model, xi, fp, g, initial_normal=out.normals,
                                  initial_forces=out.forces)
        idx = active.reshape(-1).nonzero().squeeze(-1)

        def rows(t, tail: int):  # (lead..., *tail dims) -> (active, *tail dims)
            t = t.expand(lead + t.shape[t.ndim - tail:])
            return t.reshape((-1,) + t.shape[len(lead):])[idx]

        t_act, J_act = model_jacobian(model, rows(xi, 1), rows(fp, 2), rows(g, 2),
                                      initial_normal=rows(out.normals, 4),
                                      initial_forces=rows(out.forces, 2))

        def scatter(full, part):
            flat = full.reshape((-1,) + full.shape[len(lead):]).clone()
            flat[idx] = part
            return flat.reshape(full.shape)

        return (ModelOutput(*(scatter(a, b) for a, b in zip(out, t_act))), scatter(J, J_act))

    @torch.no_grad()
    def _polish(self, model, xi, cost, forces, frame_poses, gamma):
        for _ in range(self.newton_polish):
            g, _, _ = cost_gradient(model, xi, frame_poses, gamma)
            H = cost_hessian(model, xi, frame_poses, gamma)
            step = -torch.linalg.solve(H, g.unsqueeze(-1)).squeeze(-1)
            trial = model(xi + step, frame_poses, gamma)
            # at the optimum the cost changes below its rounding: allow that much
            ok = (trial.cost <= cost * (1 + 1e-10)) & torch.isfinite(trial.cost)
            xi = torch.where(ok.unsqueeze(-1), xi + step, xi)
            cost = torch.where(ok, trial.cost, cost)
            forces = torch.where(ok[..., None, None], trial.forces, forces)
        return xi, cost, forces

    def forward(self, frame_poses: torch.Tensor, gamma: torch.Tensor, *,
                initial_xi: torch.Tensor | None = None,
                generator: torch.Generator | None = None) -> EstimationResult:
        """Estimate ``xi`` for a batch of problems.

        Args:
            frame_poses: (..., T, 7) holding-frame (gripper) poses per step.
            gamma: (..., T, n) readings per step.
            initial_xi: optional (..., S, n_xi) starts (default: ``num_starts`` from the
                prior).
            generator: for the prior's samples.
        """
        model = self.model
        frame_poses, gamma, initial_xi = (as_tensor(t) for t in (frame_poses, gamma, initial_xi))
        model.check_data(frame_poses, gamma)
        batch = torch.broadcast_shapes(frame_poses.shape[:-2], gamma.shape[:-2])
        if initial_xi is None:
            xi0 = self.initial_starts(batch, generator)
        else:
            check_float_tensor("initial_xi", initial_xi, last_dims=(model.num_parameters,),
                               min_ndim=2)
            try:
                xi0 = initial_xi.detach().to(model.dtype).expand(batch + initial_xi.shape[-2:])
            except RuntimeError:
                raise ValueError(f"initial_xi of shape {tuple(initial_xi.shape)} does not "
                                 f"broadcast to the batch {tuple(batch)} + (S, "
                                 f"{model.num_parameters})") from None
        full = model
        if self.broad_phase:
            model = broad_phase_model(model, self.lower, self.upper, frame_poses, xi0)
        J = None
        if self.covariance and self.covariance_from_last_step and not self.newton_polish:
            xi, out, iters, done, J = self.solve(frame_poses, gamma, xi0, return_jacobian=True,
                                                 model=model)
        else:
            xi, out, iters, done = self.solve(frame_poses, gamma, xi0, model=model)
        trusted = out.trusted_cost
        best = torch.where(torch.isfinite(trusted.amin(-1)), trusted.argmin(-1),
                           out.cost.argmin(-1))  # (...)

        def pick(t):
            idx = best.reshape(best.shape + (1,) * (t.ndim - best.ndim))
            idx = idx.expand(best.shape + (1,) + t.shape[best.ndim + 1:])
            return t.gather(best.ndim, idx).squeeze(best.ndim)

        xi_best, cost, forces = pick(xi), pick(out.cost), pick(out.forces)
        if self.newton_polish:
            xi_best, cost, forces = self._polish(model, xi_best, cost, forces, frame_poses,
                                                 gamma)
        cov = None
        if self.covariance:
            if J is None:
                cov = laplace_covariance(model, xi_best, frame_poses, gamma)
            else:
                cov = covariance_from_jacobian(model, pick(J), pick(out.residual),
                                               gamma.shape[-2],
                                               _force_dof(model, xi_best, frame_poses, gamma))
        if cov is not None and self.calibration is not None:
            cov = self.calibration.apply(cov)
        xi_best = implicit_estimate(model, xi_best, frame_poses, gamma)
        return EstimationResult(xi=xi_best, forces=full_forces(full, model, forces), cost=cost,
                                status=estimation_status(pick(done), pick(out.converged)),
                                iterations=pick(iters), start_costs=out.cost, covariance=cov,
                                contact_pairs=model.num_contacts, backend=self.path(model)[0])


_SMALL_BATCH = 16  # starts in all, up to which damping_factors="auto" tries candidates
_SMALL_BATCH_FACTORS = (0.125, 1.0, 8.0)


def cost_gradient(model: ContactModel, xi, frame_poses, gamma, **kwargs):
    """Exact ``grad_xi`` of the high-level cost, ``J^T r`` (..., n_xi), the output and ``J``.

    Values only, like :func:`model_jacobian`.
    """
    out, J = model_jacobian(model, xi, frame_poses, gamma, **kwargs)
    return (J.transpose(-1, -2) @ out.residual.unsqueeze(-1)).squeeze(-1), out, J


def cost_hessian(model: ContactModel, xi, frame_poses, gamma, step: float = 1e-6):
    """``d^2 cost / d xi^2`` (..., n, n): central differences of the exact gradient.

    All ``2 n`` shifted points are evaluated in one batched call.
    """
    n = xi.shape[-1]
    eye = torch.eye(n, dtype=xi.dtype, device=xi.device)
    shifts = torch.cat((eye, -eye)) * step  # (2n, n)
    pts = xi.detach().unsqueeze(-2) + shifts
    g, _, _ = cost_gradient(model, pts, frame_poses.unsqueeze(-3), gamma.unsqueeze(-3))
    H = (g[..., :n, :] - g[..., n:, :]).transpose(-1, -2) / (2 * step)
    return 0.5 * (H + H.transpose(-1, -2))


class _ImplicitEstimate(torch.autograd.Function):
    """Identity on ``xi*`` whose backward is the implicit derivative of ``grad C(xi*) = 0``.

    ``d xi* / d theta = -H^{-1} d(grad C)/d theta`` for ``theta`` = the readings, the frame
    poses and every parameter of the model that requires grad (geometry vertices and
    ``p``, ...). With ``u = H^{-T} v`` the vector-Jacobian product is
    ``-d/d theta (u . grad_xi C)``, and ``u . grad_xi C`` is the directional derivative of
    ``C`` along ``u``, evaluated as a central difference of two *exact* cost evaluations, so
    that only first-order autograd through the solvers is needed. ``H`` comes from
    :func:`cost_hessian`.
    """

    @staticmethod
    def forward(xi_star, frame_poses, gamma, model, step, *params):
        return xi_star.clone()

    @staticmethod
    def setup_context(ctx, inputs, output):
        xi_star, frame_poses, gamma, model, step = inputs[:5]
        ctx.model, ctx.step = model, step  # a module and a float, no tensors on ctx
        ctx.save_for_backward(xi_star, frame_poses, gamma)

    @staticmethod
    def backward(ctx, v):
        xi, frame_poses, gamma = ctx.saved_tensors
        model, h = ctx.model, ctx.step
        with torch.no_grad():
            H = cost_hessian(model, xi, frame_poses, gamma, step=h)
            u = torch.linalg.solve(H, v.unsqueeze(-1)).squeeze(-1)
            scale = u.abs().amax(-1, keepdim=True).clamp_min(1e-300)
            pts = xi.unsqueeze(-2) + torch.stack((u, -u), -2) * (h / scale).unsqueeze(-1)
        fp = frame_poses.detach().requires_grad_(ctx.needs_input_grad[1])
        g = gamma.detach().requires_grad_(ctx.needs_input_grad[2])
        wanted = [t for t, need in ((fp, ctx.needs_input_grad[1]), (g, ctx.needs_input_grad[2]))
                  if need]
        # the inputs after ``step``: the model's parameters that require grad, in order
        params = [p for p in model.parameters() if p.requires_grad]
        with torch.enable_grad():
            out = model(pts, fp.unsqueeze(-3), g.unsqueeze(-3))
            directional = ((out.cost[..., 0] - out.cost[..., 1]) * (scale.squeeze(-1) / (2 * h)))
            grads = torch.autograd.grad(directional.sum(), wanted + params, allow_unused=True)
        grads = [None if gr is None else -gr for gr in grads]
        it = iter(grads)
        d_fp = next(it) if ctx.needs_input_grad[1] else None
        d_g = next(it) if ctx.needs_input_grad[2] else None
        return (None, d_fp, d_g, None, None) + tuple(it)


def implicit_estimate(model: ContactModel, xi_star, frame_poses, gamma, *, step: float = 1e-7):
    """``xi_star`` (value unchanged) carrying the implicit derivative of the optimum.

    Gradients flow to ``frame_poses``, ``gamma`` and the model's parameters that require
    grad, only when any of them does; otherwise ``xi_star`` is returned as is.

    ``step`` (in ``xi`` units) is the finite-difference step of the Hessian and of the
    directional derivative. Both difference *exact* first derivatives, so a small step
    costs little accuracy (rounding about ``1e-16 / step`` relative), and it must stay
    small: on simulated contact data the optimum often has a contact within a relative gap
    of 1e-5 of zero, where the penalties switch on, and a step that crosses that switch
    mixes two Hessians. Measured on 10 MuJoCo peg datasets (``d xi* / d`` geometry scale
    against re-estimation): off by up to 10x at ``step=1e-6``, equal to 2-3 digits at
    1e-7, 1e-8 and 1e-9.
    """
    params = [p for p in model.parameters() if p.requires_grad]
    if not torch.is_grad_enabled() or not (params or frame_poses.requires_grad
                                          or gamma.requires_grad):
        return xi_star
    return _ImplicitEstimate.apply(xi_star.detach(), frame_poses, gamma, model, step, *params)


def make_estimator(model: ContactModel, prior, method: str = "gauss-newton", **kwargs):
    """``"gauss-newton"`` (:class:`GaussNewtonEstimator`) or ``"particle-filter"``."""
    if method == "gauss-newton":
        return GaussNewtonEstimator(model, prior, **kwargs)
    if method == "particle-filter":
        from .particle_filter import ParticleFilterEstimator
        return ParticleFilterEstimator(model, prior, **kwargs)
    raise ValueError(f"method must be 'gauss-newton' or 'particle-filter', got {method!r}")

"""The bi-level estimator of Problem 1: Levenberg-Marquardt (damped Gauss-Newton) with
multi-start on eq. 11 (paper Sec. IV), on the compiled LM or the PyTorch one."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from .._validation import as_tensor, check_float_tensor, check_int
from ..backend import check_backend, select
from . import _lm
from .derivatives import cost_gradient, cost_hessian, implicit_estimate, model_jacobian
from .fit import (FitTest, check_noise, fit_test, noise_known, out_of_reach,
                  readings_at_zero, readings_statistic, tested_status)
from .model import (ContactModel, ModelOutput, _follow, _in_scope, _keep_in_scope,
                    _same_values, grown_within, one_call)
from .priors import check_prior, register_bounds
from .result import EstimationResult, broad_phase_model, estimation_status, full_forces
from .uncertainty import (_force_dof, check_covariance_option, covariance_from_jacobian,
                          laplace_covariance)

__all__ = ["GaussNewtonEstimator"]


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
        sharpen: the continuation after the estimate at the model's own bodies: stages
            ``(p_factor, smoothing_factor)``, each a model with every body at ``p *
            p_factor`` (capped at 1000, :meth:`ContactModel.sharpened`; refitted where the
            body was fitted to a polytope or a mesh) and the cones' smoothing times
            ``smoothing_factor``. Each stage starts from the last kept estimate (one start,
            damping ``sharpen_damping``) and is kept where its cost is at most
            ``sharpen_ratio`` of the last kept one: the readings are explained much better
            by the sharper model, as where the real bodies are sharp and the noise is low.
            Where the noise dominates the residual the cost hardly changes, and the
            smoother model, which regularises, is kept; with a known noise a stage is not
            tried once the residual is within what the noise explains. A stage's start
            stops as soon as its Gauss-Newton model cannot reach that cost.
            ``"auto"``: the sharp cones at the model's bodies (smoothing times 1e-4), then
            the sharp bodies with them (``p`` times 20/3: 150 becomes 1000). On Table I's
            data the low-noise median error falls from 0.36 mm / 0.40 deg to 0.03 mm /
            0.01 deg (rect), at about twice the time (``experiments/peg_in_hole.py``);
            readings made by the model itself keep its bodies. ``None``: no continuation.
            ``EstimationResult.stage`` and ``.schedule`` say which stage each estimate is
            from; its covariance and implicit derivative are taken at that stage's model.
        sharpen_ratio: see ``sharpen`` (0.5: a stage must halve the cost).
        sharpen_damping: the initial LM damping of a stage (its start is near).
        noise: the readings' standard deviation (a number, or one per reading channel)
            where the model has no ``covariance``. With either, the noise is known and the
            result carries its fit test (``EstimationResult.fit``,
            :class:`~torchgpe.estimation.FitTest`): the chi-square of the readings'
            residual in units of the noise, with ``T n - n_xi - force_dof`` degrees of
            freedom, and its p-value. An estimate whose p-value is below ``fit_level`` is
            escalated, and where it stays below, it is ``INCONSISTENT``
            (:class:`~torchgpe.SolverStatus`): the noise cannot explain it (a wrong
            minimum, or a model that does not match the readings). The test costs a
            force-dof computation (about 3 ms per call); ``fit_test=False`` skips it.
            Readings within the noise of zero at every step are ``NO_CONTACT``.
        fit_level: the fit test's level, and the no-contact test's (a step's readings are
            zero where their chi-square is below the ``1 - fit_level`` quantile).
        fit_test: run the fit test where the noise is known.
        escalation_draws: where an estimate is suspect (its fit test fails; without a
            known noise, where no other start ends within 1% of the best start's cost),
            this many draws from the prior are screened by their cost in one batched
            model call, the ``num_starts`` best are solved (with the continuation), and
            the problem keeps the better estimate by its cost at the model's bodies. 0:
            never.

    Whatever the noise, an estimate with no pair within the model's ``horizon`` at any
    step, or with readings that are exactly zero, is ``NO_CONTACT``: the readings say
    nothing of the pose. Where ``bounds`` bind at the estimate, the implicit derivative
    holds those coordinates fixed (the constrained optimum's).
    """

    def __init__(self, model: ContactModel, prior, *, num_starts: int = 3,
                 max_iterations: int = 100, tol: float = 1e-4, step_tol: float = 1e-8,
                 damping: float = 1e-1, include_center: bool = True, bounds=None,
                 newton_polish: int = 0, max_step=None, drop_starts: bool = True,
                 damping_factors="auto", covariance: bool = False,
                 covariance_from_last_step: bool = False, broad_phase: bool = True,
                 backend: str | None = None, sharpen="auto", sharpen_ratio: float = 0.5,
                 sharpen_damping: float = 1e-2, noise=None, fit_level: float = 1e-3,
                 fit_test: bool = True, escalation_draws: int = 32):
        super().__init__()
        self._stages = _check_stages(sharpen)
        self.sharpen = sharpen
        for name, v, lo, hi in (("sharpen_ratio", sharpen_ratio, 0.0, 1.0),
                                ("sharpen_damping", sharpen_damping, 0.0, float("inf")),
                                ("fit_level", fit_level, 0.0, 1.0)):
            if not (isinstance(v, (int, float)) and lo < v < hi):
                raise ValueError(f"{name} must be a number in ({lo}, {hi}), got {v!r}")
        self.sharpen_ratio, self.sharpen_damping = float(sharpen_ratio), float(sharpen_damping)
        self.fit_level, self.fit_test = float(fit_level), bool(fit_test)
        check_int("escalation_draws", escalation_draws, 0)
        self.escalation_draws = int(escalation_draws)
        self.noise = check_noise(noise, model)
        self.backend = None if backend is None else check_backend(backend)
        self.broad_phase = bool(broad_phase)
        self.calibration = check_covariance_option(covariance)
        self.covariance = covariance is not False
        self.covariance_from_last_step = bool(covariance_from_last_step)
        check_int("num_starts", num_starts, 1)
        check_int("max_iterations", max_iterations, 1)
        if not (tol > 0 and step_tol > 0 and damping > 0):
            raise ValueError("tol, step_tol and damping must be positive")
        self.model, self.prior = model, check_prior(prior, model.num_parameters, model.dtype)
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
        key = ("estimate path", id(self), id(model))  # one decision per model in a forward
        decision = _in_scope(key, (self, model))
        if decision is None:
            backend = model.backend if self.backend is None else self.backend
            decision = _keep_in_scope(key, (self, model),
                                      select(model, backend=backend, task="estimate"))
        return decision

    def initial_starts(self, batch, generator=None) -> torch.Tensor:
        device = self.model.environment_pose.device
        xi0 = self.prior(tuple(batch) + (self.num_starts,), generator, self.model.dtype)
        xi0 = xi0.to(device)  # drawn where the generator lives (the CPU)
        if self.include_center and hasattr(self.prior, "low"):
            centre = (0.5 * (self.prior.low + self.prior.high)).to(xi0.dtype).to(device)
            xi0[..., 0, :] = centre
        return xi0

    @torch.no_grad()
    def solve(self, frame_poses, gamma, xi0, *, return_jacobian: bool = False, model=None,
              damping: float | None = None, max_iterations: int | None = None,
              target: torch.Tensor | None = None):
        """Run LM from ``xi0 (..., S, n_xi)``; returns per-start xi, output, iterations and
        done, and with ``return_jacobian`` the residual Jacobian at each start's last
        iterate (..., S, R, n_xi), terms' rows included. ``model``: the estimator's own
        (default) or its culled form (:func:`broad_phase_model`); ``damping`` and
        ``max_iterations``: the initial damping and the iteration cap (default: the
        estimator's); ``target (...)``: per problem, the cost a start must be able to reach
        (its cost less its Gauss-Newton gain), or it is dropped."""
        model = self.model if model is None else model
        damping = self.damping if damping is None else float(damping)
        cap = self.max_iterations if max_iterations is None else int(max_iterations)
        fp, g = frame_poses.unsqueeze(-3), gamma.unsqueeze(-3)
        xi = xi0.clone()
        if self.path(model)[0] == "compiled":
            res = self._solve_compiled(frame_poses, gamma, xi, self._factors(xi),
                                       return_jacobian, model, damping, cap, target)
            return res if return_jacobian else res[:4]
        out, J = model_jacobian(model, xi, fp, g)
        opts = _lm.Options(self.tol, self.step_tol, self._factors(xi), self.max_step,
                           self.lower, self.upper, self.drop_starts,
                           None if target is None else target.to(xi.dtype).unsqueeze(-1))
        fp_c, g_c = fp.unsqueeze(-3), g.unsqueeze(-3)  # against (..., S, C) trials

        def evaluate(trials, out_c, J_c, active):
            return self._trial(model, trials, fp_c, g_c, out_c, J_c, active)

        state = _lm.init(xi, out, J, damping)
        for _ in range(cap):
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
                        model=None, damping=None, max_iterations=None, target=None):
        """:meth:`solve` as one call of the compiled estimator (``_model_kernel.c``,
        ``tg_lm_solve``): the same iteration, step for step, on the compiled model with a
        :class:`PoseOffset` (tested against the loop in :meth:`solve`)."""
        from ..ops.model import LMOptions, lm_solve
        from .model import compiled_model, compiled_output, compiled_steps

        model, f64 = self.model if model is None else model, torch.float64
        batch, S, n = xi.shape[:-2], xi.shape[-2], xi.shape[-1]
        T, nr = frame_poses.shape[-2], model.num_measurements
        P = 1
        for d in batch:
            P *= d
        frames = frame_poses.expand(batch + frame_poses.shape[-2:])
        F = model.sensor.frame_pose(frames).to(f64).reshape(P, T, 7)
        steps = compiled_steps(model, frames, gamma.expand(batch + (T, nr)), P * T)
        a = compiled_model(model)
        m_i, m_j = a.num_slots
        m, E = m_i * m_j, P * S
        R = T * (nr + m)
        nominal, basis = model.parameterization.pose_basis()
        if target is not None:
            target = target.to(f64).expand(batch).reshape(P)
        prior_mean = prior_U = None
        if len(model.terms):  # one PriorTerm (torchgpe.backend)
            term = model.terms[0]
            if term.mean.shape != (n,) or term.sqrt_precision.shape != (n, n):
                raise ValueError(f"the model's PriorTerm must have mean ({n},) and precision "
                                 f"({n}, {n}), got {tuple(term.mean.shape)} and "
                                 f"{tuple(term.sqrt_precision.shape)}")
            prior_mean = term.mean.detach().to(f64).expand(P, n)
            prior_U = term.sqrt_precision.detach().to(f64)

        def f(t):
            return None if t is None else t.detach().to(f64)

        options = LMOptions(
            f(nominal), f(basis), self.max_iterations if max_iterations is None else
            max_iterations, self.tol, self.step_tol, self.damping if damping is None else
            damping, f(factors), f(self.max_step), f(self.lower), f(self.upper),
            bool(self.drop_starts), prior_mean, prior_U, target)
        xi, res, cost, forces, pred, gaps, normals, J, conv, iters, done = lm_solve(
            a, steps, options, F, xi.to(f64).reshape(E, n), P, S, T, return_jacobian)
        if not return_jacobian:
            J = None
        lead = batch + (S,)
        out = compiled_output(model, res.reshape(lead + (R,)), forces.reshape(lead + (T, 3 * m)),
                              pred.reshape(lead + (T, nr)), gaps.reshape(lead + (T, m)),
                              normals.reshape(lead + (T, m_i, m_j, 3)),
                              conv.bool().reshape(lead))
        xi = xi.reshape(lead + (n,))
        if J is not None:
            J = J.reshape(lead + (R, n)).to(model.dtype)
        out, J = model._with_terms(xi, out, J)  # the terms' rows, and the cost with them
        return xi, out, iters.reshape(lead), done.bool().reshape(lead), J

    # ------------------------------------------------------------------ the stages
    def schedule(self) -> tuple:
        """The stages an estimate goes through: ``((1.0, 1.0),)`` for the model itself, then
        each sharpening stage's ``(p_factor, smoothing_factor)`` (:attr:`sharpen`)."""
        return ((1.0, 1.0),) + tuple(self._stages)

    def _stage_model(self, k: int) -> ContactModel:
        """The full model of stage ``k``: the estimator's own (0), or it sharpened
        (:meth:`ContactModel.sharpened`). Remembered while the bodies' values and the force
        layer's settings are unchanged, and made a view of the live model at each call
        (as its culled models are)."""
        live = self.model
        if k == 0:
            return live
        key = ("stage model", id(self), k)  # once per forward
        sharp = _in_scope(key, (self,))
        return sharp if sharp is not None else _keep_in_scope(key, (self,),
                                                              self._sharp_model(k))

    def _sharp_model(self, k: int) -> ContactModel:
        live = self.model
        p_factor, smoothing_factor = self._stages[k - 1]
        geometry = [t for compound in (live.object_geometry, live.environment_geometry)
                    for pc in compound.pieces for t in (pc.vertices, pc.p, pc.center)]
        if torch.is_grad_enabled() and any(t.requires_grad for t in geometry):
            return live.sharpened(p_factor, smoothing_factor)  # differentiable: built anew
        layer = live.force_layer
        key = (id(layer), layer.smoothing, layer.solver, layer.regularization,
               layer.max_iterations, layer.on_failure, tuple(layer.friction.tolist()),
               live.object_geometry, live.environment_geometry)
        cache = self.__dict__.setdefault("_sharp_cache", {})
        hit = cache.get(k)
        if hit is None or hit[0] != key or not _same_values(hit[1], geometry):
            sharp = live.sharpened(p_factor, smoothing_factor)
            cache[k] = hit = (key, [t.detach().clone() for t in geometry], sharp,
                              grown_within(sharp, live))
        sharp = hit[2]
        modules = dict(live._modules, object_geometry=sharp._modules["object_geometry"],
                       environment_geometry=sharp._modules["environment_geometry"],
                       force_layer=sharp._modules["force_layer"])
        state = dict(live.__dict__, _modules=modules, _buffers=dict(live._buffers),
                     _parameters=dict(live._parameters))
        sharp.__dict__.update(state)
        if sharp.force_layer is not layer:
            sharp.force_layer.whitener = layer.whitener
        return sharp

    def _rebuild(self, rec: "_Record"):
        """A function that builds the record's model anew from the estimator's model,
        differentiably (for the implicit derivative at a sharpened stage)."""
        def build():
            sharp = self.model.sharpened(*self._stages[rec.stage - 1])
            return sharp if rec.model.piece_map is None else _follow(rec.model, sharp)
        return build

    def _solve_stage(self, k: int, fp, g, xi0, damping: float,
                     target: torch.Tensor | None = None, memo: dict | None = None) -> "_Record":
        """LM at stage ``k`` from the starts ``xi0 (b, S, n)`` of problems with data ``fp
        (b, T, d)``, ``g (b, T, n)``: each problem's best start (``target``: see
        :meth:`solve`; ``memo``: the estimate's broad phases, :func:`broad_phase_model`)."""
        full = self._stage_model(k)
        model = full
        if self.broad_phase:  # a stage whose bodies the base's hold: the base's broad phase
            hit = self.__dict__.get("_sharp_cache", {}).get(k) if k else None
            source = self.model if hit is not None and hit[2] is full and hit[3] else None
            model = broad_phase_model(full, self.lower, self.upper, fp, xi0, memo, source)
        J = None
        if self.covariance and self.covariance_from_last_step and not self.newton_polish:
            xi, out, iters, done, J = self.solve(fp, g, xi0, return_jacobian=True,
                                                 model=model, damping=damping, target=target)
        else:
            xi, out, iters, done = self.solve(fp, g, xi0, model=model, damping=damping,
                                              target=target)
        trusted = out.trusted_cost
        best = torch.where(torch.isfinite(trusted.amin(-1)), trusted.argmin(-1),
                           out.cost.argmin(-1))  # (b,)
        rows = torch.arange(best.shape[0], device=best.device)
        return _Record(
            stage=k, model=model, full=full, xi=xi[rows, best], cost=out.cost[rows, best],
            forces=full_forces(full, model, out.forces[rows, best]), done=done[rows, best],
            converged=out.converged[rows, best], iterations=iters[rows, best],
            residual=out.residual[rows, best], gaps=out.gaps[rows, best],
            J=None if J is None else J[rows, best], start_costs=out.cost,
            start_done=done)

    def _estimate(self, fp, g, xi0, memo: dict | None = None) -> "_Run":
        """The estimate of problems ``(B, ...)`` from the starts ``xi0 (B, S, n)``: LM at
        the model's own bodies, then each sharpening stage from the last kept estimate,
        kept where it lowers the cost to at most ``sharpen_ratio`` of the last."""
        base = self._solve_stage(0, fp, g, xi0, self.damping, memo=memo)
        B = xi0.shape[0]
        run = _Run(records=[base], record=torch.zeros(B, dtype=torch.int64),
                   rows=[torch.arange(B)], xi=base.xi.clone(), cost=base.cost.clone(),
                   forces=base.forces.clone(), done=base.done.clone(),
                   converged=base.converged.clone(), iterations=base.iterations.clone(),
                   stage=torch.zeros(B, dtype=torch.int64), start_costs=base.start_costs,
                   start_done=base.start_done, base_cost=base.cost.clone())
        if not self._stages:
            return run
        active = run.done & run.converged
        if noise_known(self.model, self.noise):  # consistent with the noise already: stop
            T, n = g.shape[-2], self.model.num_measurements
            stat = readings_statistic(self.model, base.residual, T, self.noise)
            active = active & (stat > T * n - self.model.num_parameters)
        for k in range(1, len(self._stages) + 1):
            if not bool(active.any()):
                break
            idx = active.nonzero().squeeze(-1)
            # (a start that cannot reach the cost the stage must pay stops there)
            rec = self._solve_stage(k, fp[idx], g[idx], run.xi[idx].unsqueeze(-2),
                                    self.sharpen_damping, self.sharpen_ratio * run.cost[idx],
                                    memo)
            run.iterations[idx] += rec.iterations
            accept = rec.done & rec.converged & (rec.cost <= self.sharpen_ratio * run.cost[idx])
            run.records.append(rec)
            run.rows.append(idx)
            a = idx[accept]
            for name in ("xi", "cost", "forces", "done", "converged"):
                getattr(run, name)[a] = getattr(rec, name)[accept]
            run.stage[a] = k
            run.record[a] = len(run.records) - 1
        return run

    @staticmethod
    def _final(run: "_Run"):
        """Per record: ``(record, problems, at)``: the problems whose estimate it holds and
        their rows in it."""
        B = int(run.record.shape[0])
        for r, (rec, rows) in enumerate(zip(run.records, run.rows)):
            mine = (run.record == r).nonzero().squeeze(-1)
            if mine.numel():
                pos = torch.full((B,), -1, dtype=torch.int64)
                pos[rows] = torch.arange(rows.numel())
                yield rec, mine, pos[mine]

    def _out_of_reach(self, run: "_Run") -> torch.Tensor:
        far = torch.zeros(run.record.shape, dtype=torch.bool)
        for rec, mine, at in self._final(run):
            far[mine] = out_of_reach(rec.model, rec.gaps[at])
        return far

    def _fit_test(self, run: "_Run", fp, g) -> FitTest:
        """The fit test of every problem's estimate, on the model of its stage."""
        B = run.record.shape[0]
        stat, dof, p = (torch.full((B,), float("nan"), dtype=run.cost.dtype) for _ in range(3))
        for rec, mine, at in self._final(run):
            t = fit_test(rec.model, run.xi[mine], fp[mine], g[mine], rec.residual[at],
                         self.noise)
            stat[mine], dof[mine], p[mine] = t.statistic, t.dof, t.p_value
        return FitTest(stat, dof, p)

    def _suspect(self, run: "_Run", test: FitTest | None) -> torch.Tensor:
        """(B,) bool: the estimates to escalate. With a known noise, those the fit test
        rejects; without, those whose best start no other start confirms (another start
        that finished within ``1e-2`` of its cost at the model's own bodies)."""
        ok = run.done & run.converged
        if test is not None:
            return ok & (test.p_value < self.fit_level)
        costs, done = run.start_costs, run.start_done
        if costs.shape[-1] < 2:
            return torch.zeros_like(ok)
        best = run.base_cost.unsqueeze(-1)
        agree = done & torch.isfinite(costs) & (costs <= best * (1 + 1e-2) + 1e-300)
        return ok & (agree.sum(-1) < 2)

    @torch.no_grad()
    def _escalate(self, run: "_Run", test, suspect, fp, g, generator, memo=None):
        """More starts for the ``suspect`` problems: ``escalation_draws`` draws from the
        prior, screened by their cost in one batched model call, LM (and the sharpening)
        from the best ``num_starts`` of them; a problem keeps the better estimate (by its
        cost at the model's own bodies)."""
        idx = suspect.nonzero().squeeze(-1)
        b, K, model = idx.numel(), self.escalation_draws, self.model
        draws = self.prior((b, K), generator, model.dtype).to(fp.device)
        screen = model
        if self.broad_phase:
            screen = broad_phase_model(model, self.lower, self.upper, fp[idx], draws, memo)
        out = screen(draws, fp[idx].unsqueeze(-3), g[idx].unsqueeze(-3))
        keep = out.trusted_cost.topk(min(self.num_starts, K), -1, largest=False).indices
        starts = draws.gather(-2, keep.unsqueeze(-1).expand(keep.shape + (draws.shape[-1],)))
        more = self._estimate(fp[idx], g[idx], starts, memo)
        better = more.converged & more.done & (more.base_cost < run.base_cost[idx])
        if not bool(better.any()):
            return run, test
        won, lose = idx[better], better.nonzero().squeeze(-1)
        offset = len(run.records)
        for rec, rows in zip(more.records, more.rows):
            run.records.append(rec)
            run.rows.append(idx[rows])
        for name in ("xi", "cost", "forces", "done", "converged", "stage", "base_cost"):
            getattr(run, name)[won] = getattr(more, name)[lose]
        run.iterations[won] = run.iterations[won] + more.iterations[lose]
        run.record[won] = more.record[lose] + offset
        if more.start_costs.shape == run.start_costs[idx].shape:
            run.start_costs = run.start_costs.clone()
            run.start_costs[won] = more.start_costs[lose]
        if test is not None:
            test = self._fit_test(run, fp, g)
        return run, test

    def _finish(self, run: "_Run", fp, g):
        """The Newton polish, the covariance and the implicit derivative of every estimate,
        each on the model of its stage."""
        xi, cost, forces = run.xi.clone(), run.cost.clone(), run.forces.clone()
        n = xi.shape[-1]
        cov = None
        if self.covariance:
            cov = xi.new_full(xi.shape + (n,), float("nan"))
        out = xi
        for rec, mine, at in self._final(run):
            x, c, f = xi[mine], cost[mine], forces[mine]
            if self.newton_polish:
                x, c, f = self._polish(rec, x, c, f, fp[mine], g[mine])
                cost[mine], forces[mine] = c, f
            if self.covariance:
                if rec.J is None or self.newton_polish:
                    cv = laplace_covariance(rec.model, x, fp[mine], g[mine])
                else:
                    cv = covariance_from_jacobian(
                        rec.model, rec.J[at], rec.residual[at], g.shape[-2],
                        _force_dof(rec.model, x, fp[mine], g[mine]))
                if self.calibration is not None:
                    cv = self.calibration.apply(cv)
                cov[mine] = cv
            active = None  # the coordinates at a bound: fixed (the constrained optimum)
            if self.lower is not None:
                active = (x <= self.lower) | (x >= self.upper)
            if rec.stage == 0:
                x = implicit_estimate(rec.model, x, fp[mine], g[mine], active=active)
            else:  # the derivative at the stage's bodies, for the estimator's parameters
                x = implicit_estimate(rec.model, x, fp[mine], g[mine], source=self.model,
                                      rebuild=self._rebuild(rec), active=active)
            out = out.index_put((mine,), x)
        return out, cost, forces, cov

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
    def _polish(self, rec, xi, cost, forces, frame_poses, gamma):
        """Newton steps at the record's model; ``forces`` in the full model's layout."""
        model = rec.model
        for _ in range(self.newton_polish):
            g, _, _ = cost_gradient(model, xi, frame_poses, gamma)
            H = cost_hessian(model, xi, frame_poses, gamma)
            step = -torch.linalg.solve(H, g.unsqueeze(-1)).squeeze(-1)
            if self.lower is not None:  # a projected Newton step: the bounds hold
                step = (xi + step).clamp(self.lower, self.upper) - xi
            trial = model(xi + step, frame_poses, gamma)
            # at the optimum the cost changes below its rounding: allow that much
            ok = (trial.cost <= cost * (1 + 1e-10)) & torch.isfinite(trial.cost)
            xi = torch.where(ok.unsqueeze(-1), xi + step, xi)
            cost = torch.where(ok, trial.cost, cost)
            forces = torch.where(ok[..., None, None],
                                 full_forces(rec.full, model, trial.forces), forces)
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
            generator: for the prior's samples (the starts, and the escalation's draws).
        """
        with one_call():  # each model checked, each path decided once per estimate
            return self._forward(frame_poses, gamma, initial_xi, generator)

    def _forward(self, frame_poses, gamma, initial_xi, generator) -> EstimationResult:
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
        # every problem on one flat batch dimension (B, ...)
        B = batch.numel()
        fp = frame_poses.expand(batch + frame_poses.shape[-2:]).reshape(
            (B,) + frame_poses.shape[-2:])
        g = gamma.expand(batch + gamma.shape[-2:]).reshape((B,) + gamma.shape[-2:])
        xi0 = xi0.reshape((B,) + xi0.shape[-2:])
        noise = self.noise
        silent = readings_at_zero(model, g, noise, self.fit_level)
        memo: dict = {}  # the broad phase of each stage's model, box and data, once
        run = self._estimate(fp, g, xi0, memo)
        test = None
        if self.fit_test and noise_known(model, noise):
            test = self._fit_test(run, fp, g)
        if self.escalation_draws:
            suspect = self._suspect(run, test) & ~silent
            if bool(suspect.any()):
                run, test = self._escalate(run, test, suspect, fp, g, generator, memo)
        status = tested_status(estimation_status(run.done, run.converged),
                               silent | self._out_of_reach(run), test, self.fit_level)
        xi, cost, forces, cov = self._finish(run, fp, g)

        def shaped(t):
            return None if t is None else t.reshape(batch + t.shape[1:])

        return EstimationResult(
            xi=shaped(xi), forces=shaped(forces), cost=shaped(cost), status=shaped(status),
            iterations=shaped(run.iterations), start_costs=shaped(run.start_costs),
            covariance=shaped(cov), contact_pairs=run.records[0].model.num_contacts,
            backend=self.path(run.records[0].model)[0], stage=shaped(run.stage),
            schedule=self.schedule(),
            fit=None if test is None else FitTest(*(shaped(t) for t in (
                test.statistic, test.dof, test.p_value))))


#: ``sharpen="auto"``: one stage, the bodies at 20/3 of their p (p = 150 -> 1000, capped at
#: :data:`~torchgpe.estimation.model.MAX_SHARP_P`) and the cones' smoothing at 1e-4 of its
#: value
SHARPEN_AUTO = ((1.0, 1e-4), (20.0 / 3.0, 1e-4))


def _check_stages(sharpen) -> tuple:
    """``sharpen`` as a tuple of ``(p_factor, smoothing_factor)`` stages."""
    if sharpen is None or sharpen is False:
        return ()
    if isinstance(sharpen, str):
        if sharpen != "auto":
            raise ValueError(f"sharpen must be 'auto', None or (p_factor, smoothing_factor) "
                             f"pairs, got {sharpen!r}")
        return SHARPEN_AUTO
    try:
        stages = tuple((float(a), float(b)) for a, b in sharpen)
    except (TypeError, ValueError):
        raise ValueError(f"sharpen must be 'auto', None or (p_factor, smoothing_factor) "
                         f"pairs, got {sharpen!r}") from None
    for a, b in stages:
        if not (1.0 <= a < float("inf") and 0.0 <= b <= 1.0):
            raise ValueError(f"each sharpen stage needs p_factor >= 1 and smoothing_factor in "
                             f"[0, 1], got {(a, b)}")
    return stages


_SMALL_BATCH = 16  # starts in all, up to which damping_factors="auto" tries candidates
_SMALL_BATCH_FACTORS = (0.125, 1.0, 8.0)


class _Record(NamedTuple):
    """One stage's solve on some problems (``b`` rows): its model (culled, and the full
    one), each problem's best start and the start costs."""

    stage: int
    model: ContactModel
    full: ContactModel
    xi: torch.Tensor
    cost: torch.Tensor
    forces: torch.Tensor  # in the full model's layout
    done: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor
    residual: torch.Tensor
    gaps: torch.Tensor
    J: torch.Tensor | None
    start_costs: torch.Tensor
    start_done: torch.Tensor


@dataclass
class _Run:
    """Every problem's estimate over the stages: the records of the solves (``rows``: the
    problems each ran on), the record that holds each problem's estimate, and that
    estimate; ``base_cost``: its cost at the model's own bodies."""

    records: list
    record: torch.Tensor
    rows: list
    xi: torch.Tensor
    cost: torch.Tensor
    forces: torch.Tensor
    done: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor
    stage: torch.Tensor
    start_costs: torch.Tensor
    start_done: torch.Tensor
    base_cost: torch.Tensor

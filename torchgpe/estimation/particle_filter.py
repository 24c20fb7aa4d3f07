"""Particle-filter baseline (the paper's PF, after its ref. [7]).

Particles over ``xi`` are weighted by the likelihood of the readings under the same
measurement model as the Gauss-Newton estimator (the same growth distance and the same
low-level force solve per particle), then resampled and jittered. Every particle of every
problem is evaluated in one batched call per round.
"""

from __future__ import annotations

import torch
from torch import nn

from .._validation import as_tensor, check_float_tensor, check_int
from .fit import (FitTest, check_noise, fit_test, noise_known, out_of_reach,
                  readings_at_zero, tested_status)
from .model import ContactModel
from .priors import check_prior, register_bounds
from .result import EstimationResult, broad_phase_model, estimation_status, full_forces
from .uncertainty import check_covariance_option

__all__ = ["ParticleFilterEstimator"]


class ParticleFilterEstimator(nn.Module):
    """Sequential importance resampling over ``xi`` with annealed roughening.

    Round ``k`` weights the particles by ``exp(-cost / temperature_k)`` (cost of eq. 11),
    keeps the best particle seen so far, resamples systematically and jitters every
    particle with Gaussian noise of standard deviation ``bandwidth_k`` per coordinate. Both
    schedules shrink geometrically, from the prior's spread to ``final_fraction`` of it.

    Args:
        model: the :class:`ContactModel` (shared with :class:`GaussNewtonEstimator`).
        prior: sampler of initial particles (see :func:`uniform_prior`); its ``low`` and
            ``high`` set the initial bandwidth.
        num_particles: particles per problem (the paper compares 25 and 50).
        num_rounds: weighting/resampling rounds.
        temperature: initial likelihood temperature, relative to the median cost of the
            first round.
        final_fraction: bandwidth of the last round relative to the first.
        bounds: optional ``(low, high)`` box; particles are clipped to it.
        covariance: return the final particles' weighted covariance (``True``, the
            default), None (``False``), or that covariance calibrated by a
            :class:`~torchgpe.estimation.CovarianceCalibration`.
        broad_phase: with ``bounds`` and a model with a finite ``horizon``, weigh the
            particles on the pairs that can come within it (as
            :class:`~torchgpe.estimation.GaussNewtonEstimator`).
        noise, fit_level: the reading noise and the fit test's level, as for
            :class:`~torchgpe.estimation.GaussNewtonEstimator`: the best particle gets
            ``INCONSISTENT`` where the noise cannot explain its residual, and any
            estimate ``NO_CONTACT`` where the readings show none.
    """

    def __init__(self, model: ContactModel, prior, *, num_particles: int = 50,
                 num_rounds: int = 12, temperature: float = 1.0, final_fraction: float = 0.02,
                 bounds=None, covariance=True, broad_phase: bool = True, noise=None,
                 fit_level: float = 1e-3):
        super().__init__()
        if not (isinstance(fit_level, (int, float)) and 0 < fit_level < 1):
            raise ValueError(f"fit_level must be a number in (0, 1), got {fit_level!r}")
        self.fit_level = float(fit_level)
        self.noise = check_noise(noise, model)
        self.broad_phase = bool(broad_phase)
        check_covariance_option(covariance)
        self.covariance = covariance
        check_prior(prior, model.num_parameters, model.dtype)
        check_int("num_particles", num_particles, 2)
        check_int("num_rounds", num_rounds, 1)
        if not (temperature > 0 and 0 < final_fraction <= 1):
            raise ValueError("temperature must be > 0 and final_fraction in (0, 1]")
        if not hasattr(prior, "low"):
            raise ValueError("prior must carry low/high bounds (use uniform_prior)")
        self.model, self.prior = model, prior
        self.num_particles, self.num_rounds = int(num_particles), int(num_rounds)
        self.temperature, self.final_fraction = float(temperature), float(final_fraction)
        register_bounds(self, bounds, model.num_parameters, model.dtype)

    @torch.no_grad()
    def forward(self, frame_poses: torch.Tensor, gamma: torch.Tensor, *,
                initial_xi: torch.Tensor | None = None,
                generator: torch.Generator | None = None) -> EstimationResult:
        """Estimate ``xi``; same call and result as :class:`GaussNewtonEstimator`.

        ``initial_xi (..., N, n_xi)`` replaces the prior's initial particles.
        """
        model = self.model
        frame_poses, gamma, initial_xi = (as_tensor(t) for t in (frame_poses, gamma, initial_xi))
        model.check_data(frame_poses, gamma)
        batch = torch.broadcast_shapes(frame_poses.shape[:-2], gamma.shape[:-2])
        N, dtype = self.num_particles, model.dtype
        if initial_xi is None:
            xi = self.prior(tuple(batch) + (N,), generator, dtype).to(frame_poses.device)
        else:
            check_float_tensor("initial_xi", initial_xi, last_dims=(model.num_parameters,),
                               min_ndim=2)
            try:
                xi = initial_xi.detach().to(dtype).expand(batch + initial_xi.shape[-2:]).clone()
            except RuntimeError:
                raise ValueError(f"initial_xi of shape {tuple(initial_xi.shape)} does not "
                                 f"broadcast to the batch {tuple(batch)} + (N, "
                                 f"{model.num_parameters})") from None
            N = xi.shape[-2]
        full = model
        if self.broad_phase:
            model = broad_phase_model(model, self.lower, self.upper, frame_poses, xi)
        spread = (self.prior.high - self.prior.low).to(dtype=dtype, device=xi.device) / 12 ** 0.5
        decay = self.final_fraction ** (1.0 / max(self.num_rounds - 1, 1))
        fp, g = frame_poses.unsqueeze(-3), gamma.unsqueeze(-3)
        best_xi = best_cost = best_forces = None
        temp = None
        normals = forces = None
        for k in range(self.num_rounds):
            out = model(xi, fp, g, initial_normal=normals, initial_forces=forces)
            cost = out.trusted_cost
            if temp is None:
                med = cost.median(-1, keepdim=True).values
                med = torch.where(torch.isfinite(med), med, torch.ones_like(med))
                temp = self.temperature * med.clamp_min(1e-12)
            i_best = cost.argmin(-1, keepdim=True)
            c_best = cost.gather(-1, i_best).squeeze(-1)
            x_best = xi.gather(-2, i_best.unsqueeze(-1).expand(batch + (1, xi.shape[-1])))
            x_best = x_best.squeeze(-2)
            f_idx = i_best.unsqueeze(-1).unsqueeze(-1).expand(batch + (1,) + out.forces.shape[-2:])
            f_best = out.forces.gather(-3, f_idx).squeeze(-3)
            if best_cost is None:
                best_xi, best_cost, best_forces = x_best, c_best, f_best
            else:
                better = c_best < best_cost
                best_xi = torch.where(better.unsqueeze(-1), x_best, best_xi)
                best_forces = torch.where(better[..., None, None], f_best, best_forces)
                best_cost = torch.minimum(c_best, best_cost)
            if k == self.num_rounds - 1:
                # the final particles' weighted covariance (their spread, not a posterior)
                ok = torch.isfinite(cost)
                logw = torch.where(ok, -(cost - c_best.unsqueeze(-1)) / temp,
                                   torch.full_like(cost, float("-inf")))
                w = torch.where(ok.any(-1, keepdim=True), torch.softmax(logw, -1),
                                torch.full_like(cost, 1.0 / N))
                mean = (w.unsqueeze(-1) * xi).sum(-2, keepdim=True)
                dev = xi - mean
                cov = (w[..., None, None] * dev.unsqueeze(-1) * dev.unsqueeze(-2)).sum(-3)
                break
            # weights, systematic resampling, annealed roughening
            # particles whose contact features did not converge get no weight; a problem
            # with none converged resamples uniformly
            ok = torch.isfinite(cost)
            logw = torch.where(ok, -(cost - c_best.unsqueeze(-1)) / temp,
                               torch.full_like(cost, float("-inf")))
            w = torch.where(ok.any(-1, keepdim=True), torch.softmax(logw, -1),
                            torch.full_like(cost, 1.0 / N))
            # random draws on the CPU (where the generator lives), then to the data's device
            u0 = torch.rand(batch + (1,), generator=generator, dtype=dtype).to(xi.device)
            pos = (u0 + torch.arange(N, dtype=dtype, device=xi.device)) / N
            idx = torch.searchsorted(w.cumsum(-1).contiguous(), pos.contiguous()).clamp_max(N - 1)
            xi = xi.gather(-2, idx.unsqueeze(-1).expand(xi.shape))
            normals = out.normals.gather(
                -5, idx.reshape(idx.shape + (1, 1, 1, 1)).expand(out.normals.shape))
            forces = out.forces.gather(-3, idx[..., None, None].expand(out.forces.shape))
            bw = spread * decay ** k
            noise = torch.randn(xi.shape, generator=generator, dtype=dtype).to(xi.device)
            xi = xi + noise * bw
            if self.lower is not None:
                xi = xi.clamp(self.lower, self.upper)
            temp = temp * decay  # sharpen the likelihood as the particles concentrate
        iters = torch.full(batch, self.num_rounds, dtype=torch.int64, device=xi.device)
        if self.covariance is False:
            cov = None
        elif self.covariance is not True:
            cov = self.covariance.apply(cov)
        status = estimation_status(torch.ones_like(best_cost, dtype=torch.bool),
                                   torch.isfinite(best_cost))
        status, test = self._tested(model, status, best_xi, frame_poses, gamma, batch)
        return EstimationResult(xi=best_xi, forces=full_forces(full, model, best_forces),
                                cost=best_cost, contact_pairs=model.num_contacts,
                                status=status, iterations=iters, start_costs=cost,
                                covariance=cov, backend=model.path()[0], fit=test)

    def _tested(self, model, status, xi, frame_poses, gamma, batch):
        """The status with the no-contact test and, where the noise is known, the fit
        test at the best particle (:mod:`torchgpe.estimation.fit`); and the fit test."""
        B = batch.numel()
        fp = frame_poses.expand(batch + frame_poses.shape[-2:]).reshape(
            (B,) + frame_poses.shape[-2:])
        g = gamma.expand(batch + gamma.shape[-2:]).reshape((B,) + gamma.shape[-2:])
        x = xi.reshape(B, xi.shape[-1])
        out = model(x, fp, g)  # values only: one batched call
        no_contact = readings_at_zero(model, g, self.noise, self.fit_level) | out_of_reach(
            model, out.gaps)
        test = None
        if noise_known(model, self.noise):
            test = fit_test(model, x, fp, g, out.residual, self.noise)
        status = tested_status(status.reshape(B), no_contact, test, self.fit_level)
        if test is not None:
            test = FitTest(*(t.reshape(batch) for t in (test.statistic, test.dof,
                                                       test.p_value)))
        return status.reshape(batch), test

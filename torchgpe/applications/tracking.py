"""Tracking ``xi`` at sensor rate: recursive estimation with a motion prior (Sec. II).

Both trackers carry a Gaussian belief ``(xi, Sigma)`` and, at every sample, predict it by a
random walk (``Sigma + Q``) and correct it with the sample's readings:

* :class:`GaussNewtonTracker`: the MAP of eq. 11 on the new sample(s) plus the predicted
  belief as a :class:`~torchgpe.estimation.PriorTerm` (mean and precision), one LM start
  warm-started at the prediction; the new covariance is the update's Laplace covariance.
  On the compiled path an update is one C call.
* :class:`ParticleFilterTracker`: particles moved by the random walk and reweighted by
  ``exp(-cost)`` of the sample, resampled (and roughened) when the effective sample size
  halves.

Out of contact the readings carry no information on a grasp (and noise alone would pull
the estimate towards a contact that explains it), so a caller gates the updates:
``predict()`` where the sensed force is below a contact threshold.

The model should whiten its readings (a ``covariance``: the sensor's noise), so that its
cost is the negative log-likelihood and the Laplace covariance is in ``xi`` units (see
:func:`whitened_model`).
"""

from __future__ import annotations

import torch
from torch import nn

from .._validation import as_tensor, check_float_tensor, check_int
from ..estimation.gauss_newton import GaussNewtonEstimator
from ..estimation.model import ContactModel
from ..estimation.priors import uniform_prior
from ..estimation.result import EstimationResult
from ..estimation.terms import PriorTerm

__all__ = ["GaussNewtonTracker", "ParticleFilterTracker", "whitened_model"]


def whitened_model(model: ContactModel, reading_std: float) -> ContactModel:
    """``model`` with its readings whitened by ``reading_std`` (i.i.d. noise) and the
    penalties and the cone smoothing divided by ``reading_std^2``: the same estimates
    (the cost is divided by ``reading_std^2``), and a cost that is a negative
    log-likelihood."""
    if not reading_std > 0:
        raise ValueError(f"reading_std must be > 0, got {reading_std}")
    s2 = float(reading_std) ** 2
    n = model.num_measurements
    return ContactModel(model.object_geometry, model.environment_geometry,
                        model.parameterization, model.sensor,
                        friction=model.force_layer.friction.tolist(), k1=model.k1 / s2,
                        k2=model.k2 / s2, smoothing=model.force_layer.smoothing / s2,
                        covariance=s2 * torch.eye(n, dtype=model.dtype),
                        environment_pose=model.environment_pose, terms=list(model.terms),
                        horizon=model.horizon)


def _belief(xi0, covariance0, n, dtype):
    xi0, covariance0 = as_tensor(xi0), as_tensor(covariance0)
    check_float_tensor("xi0", xi0, last_dims=(n,))
    check_float_tensor("covariance0", covariance0, last_dims=(n, n))
    if xi0.ndim != 1 or covariance0.ndim != 2:
        raise ValueError("xi0 must be (n_xi,) and covariance0 (n_xi, n_xi)")
    if not bool((torch.linalg.eigvalsh(0.5 * (covariance0 + covariance0.T)) > 0).all()):
        raise ValueError("covariance0 must be symmetric positive definite")
    return xi0.detach().to(dtype).clone(), covariance0.detach().to(dtype).clone()


def _check_noise(Q, n, dtype):
    Q = as_tensor(Q)
    check_float_tensor("process_noise", Q, last_dims=(n, n))
    if Q.ndim != 2 or not bool((torch.linalg.eigvalsh(Q) > 0).all()):
        raise ValueError("process_noise must be an (n_xi, n_xi) positive definite matrix")
    return Q.detach().to(dtype)


class GaussNewtonTracker(nn.Module):
    """Recursive MAP tracking with the Gauss-Newton estimator (see the module docstring).

    Args:
        model: the :class:`ContactModel` (whitened, see :func:`whitened_model`; its own
            terms are kept, the motion prior is added).
        xi0, covariance0: (n_xi,), (n_xi, n_xi) the initial belief.
        process_noise: (n_xi, n_xi) ``Q``, the random walk's covariance per update.
        bounds: optional ``(low, high)`` box for ``xi``.
        max_iterations: LM iterations per update.
        max_sigmas: an update's LM steps are at most this many predicted standard
            deviations per coordinate (a trust region from the belief).
    """

    def __init__(self, model: ContactModel, xi0, covariance0, process_noise, *, bounds=None,
                 max_iterations: int = 20, max_sigmas: float = 3.0):
        super().__init__()
        if not max_sigmas > 0:
            raise ValueError(f"max_sigmas must be > 0, got {max_sigmas}")
        self.max_sigmas = float(max_sigmas)
        n, dtype = model.num_parameters, model.dtype
        self.xi, self.covariance = _belief(xi0, covariance0, n, dtype)
        self.process_noise = _check_noise(process_noise, n, dtype)
        self.motion = PriorTerm(self.xi, self._precision())
        self.model = model.with_terms(list(model.terms) + [self.motion])
        wide = torch.full((n,), 1e3, dtype=dtype)
        self.estimator = GaussNewtonEstimator(self.model, uniform_prior(-wide, wide),
                                              num_starts=1, max_iterations=max_iterations,
                                              bounds=bounds, covariance=True,
                                              covariance_from_last_step=True,
                                              max_step=torch.full((n,), 1e3, dtype=dtype),
                                              sharpen=None, fit_test=False,
                                              escalation_draws=0)

    def _precision(self):
        P = self.covariance + self.process_noise
        Lam = torch.linalg.inv(0.5 * (P + P.T))
        return 0.5 * (Lam + Lam.T)

    def reset(self, xi0, covariance0) -> None:
        self.xi, self.covariance = _belief(xi0, covariance0, self.model.num_parameters,
                                           self.model.dtype)

    def predict(self, process_noise: bool = False) -> None:
        """A step without readings (e.g. out of contact, where they carry no information
        on the grasp): the belief stays, widened by ``Q`` if ``process_noise``."""
        if process_noise:
            self.covariance = self.covariance + self.process_noise

    @torch.no_grad()
    def forward(self, frame_poses: torch.Tensor, gamma: torch.Tensor) -> EstimationResult:
        """One update from the new step(s) ``frame_poses (T, d)``, ``gamma (T, n)``;
        returns the estimate (its ``covariance`` the new belief's)."""
        # the estimator checks the data; a bad call leaves the belief (xi, covariance) as
        # it was, and the motion term is set from it again at every update
        frame_poses, gamma = as_tensor(frame_poses), as_tensor(gamma)
        self.motion.update(self.xi, self._precision())
        # a trust region from the belief: at most max_sigmas predicted standard deviations
        sd = (self.covariance + self.process_noise).diagonal().sqrt()
        self.estimator.max_step.copy_(self.max_sigmas * sd)
        r = self.estimator(frame_poses, gamma, initial_xi=self.xi.reshape(1, -1))
        cov = r.covariance
        if bool(torch.isfinite(cov).all()):
            self.covariance = 0.5 * (cov + cov.T)
        else:  # an unobservable update: keep the prediction
            self.covariance = self.covariance + self.process_noise
        self.xi = r.xi.detach().clone()
        return r


class ParticleFilterTracker(nn.Module):
    """A bootstrap particle filter over ``xi`` (see the module docstring).

    Args:
        model: the (whitened) :class:`ContactModel`; a particle's log-likelihood is
            minus its cost.
        xi0, covariance0: the initial belief the particles are drawn from.
        process_noise: ``Q`` of the random walk per update.
        num_particles: particles.
        roughening: ``K`` of the jitter after each resampling (0: none).
        generator: the random stream (kept).
    """

    def __init__(self, model: ContactModel, xi0, covariance0, process_noise, *,
                 num_particles: int = 200, roughening: float = 0.2,
                 generator: torch.Generator | None = None):
        super().__init__()
        n, dtype = model.num_parameters, model.dtype
        if not roughening >= 0:
            raise ValueError(f"roughening must be >= 0, got {roughening}")
        self.roughening = float(roughening)
        check_int("num_particles", num_particles, 2)
        self.model, self.num_particles = model, int(num_particles)
        self.generator = generator
        xi0, cov0 = _belief(xi0, covariance0, n, dtype)
        self.chol_q = torch.linalg.cholesky(_check_noise(process_noise, n, dtype))
        L0 = torch.linalg.cholesky(cov0)
        z = torch.randn(self.num_particles, n, generator=generator, dtype=dtype)
        self.particles = xi0 + z @ L0.T
        self.log_w = torch.full((self.num_particles,), -float(torch.log(
            torch.tensor(float(num_particles)))), dtype=dtype)

    @property
    def xi(self) -> torch.Tensor:
        """(n_xi,) the weighted mean of the particles."""
        return (self.log_w.exp().unsqueeze(-1) * self.particles).sum(0)

    @torch.no_grad()
    def predict(self, process_noise: bool = False) -> None:
        """A step without readings; the particles move by the random walk if
        ``process_noise``."""
        if process_noise:
            self._diffuse()

    def _diffuse(self):
        z = torch.randn(self.particles.shape, generator=self.generator,
                        dtype=self.particles.dtype)
        self.particles = self.particles + z @ self.chol_q.T

    @torch.no_grad()
    def forward(self, frame_poses: torch.Tensor, gamma: torch.Tensor) -> EstimationResult:
        """One update from the new step(s) ``frame_poses (T, d)``, ``gamma (T, n)``
        (checked before the belief moves). Its status is ``NUMERICAL_FAILURE`` where no
        particle has a trusted cost; the belief then only diffuses."""
        from .._status import SolverStatus

        frame_poses, gamma = as_tensor(frame_poses), as_tensor(gamma)
        self.model.check_data(frame_poses, gamma)
        self._diffuse()
        out = self.model(self.particles, frame_poses, gamma)
        cost = out.trusted_cost
        if not bool(torch.isfinite(cost).any()):
            return EstimationResult(xi=self.xi, forces=out.forces[0], cost=cost[0],
                                    status=torch.tensor(int(SolverStatus.NUMERICAL_FAILURE)),
                                    iterations=torch.tensor(1), start_costs=cost,
                                    covariance=None)
        self.log_w = self.log_w - torch.where(torch.isfinite(cost), cost,
                                              torch.full_like(cost, 1e30))
        self.log_w = self.log_w - torch.logsumexp(self.log_w, 0)
        w = self.log_w.exp()
        xi = (w.unsqueeze(-1) * self.particles).sum(0)
        d = self.particles - xi
        cov = (w[:, None, None] * d.unsqueeze(-1) * d.unsqueeze(-2)).sum(0)
        if float(1.0 / (w * w).sum()) < 0.5 * self.num_particles:  # systematic resampling
            u = (torch.rand((), generator=self.generator, dtype=w.dtype)
                 + torch.arange(self.num_particles, dtype=w.dtype)) / self.num_particles
            idx = torch.searchsorted(torch.cumsum(w, 0), u).clamp_max(self.num_particles - 1)
            # roughening (Gordon et al. 1993): jitter of the spread's scale against
            # impoverishment, std = K E N^(-1/d) with E the particles' range per axis
            # before the resampling
            n = self.particles.shape[-1]
            spread = self.particles.amax(0) - self.particles.amin(0)
            self.particles = self.particles[idx]
            z = torch.randn(self.particles.shape, generator=self.generator,
                            dtype=self.particles.dtype)
            self.particles = self.particles + (self.roughening * spread
                                               * self.num_particles ** (-1.0 / n)) * z
            self.log_w = torch.full_like(self.log_w, -float(torch.log(torch.tensor(
                float(self.num_particles)))))
        best = int(cost.argmin())
        return EstimationResult(xi=xi, forces=out.forces[best], cost=cost[best],
                                status=torch.tensor(int(SolverStatus.CONVERGED)),
                                iterations=torch.tensor(1), start_costs=cost, covariance=cov)

"""What an estimate returns, and what both estimators share: the result type, its status,
the broad-phase model an estimator solves and the forces in the full model's layout."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._status import SolverStatus
from .fit import FitTest
from .model import ContactModel

__all__ = ["EstimationResult"]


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
        stage: (...) int64, the stage of Gauss-Newton's continuation the estimate comes
            from (0: the model's own bodies; see ``sharpen``), or None.
        schedule: the stages, ``((1.0, 1.0), (p_factor, smoothing_factor), ...)``, or None.
        fit: the fit test of the estimate (:class:`~torchgpe.estimation.FitTest`) where the
            reading noise is known, else None.

    ``status`` may also be ``INCONSISTENT`` (the known noise cannot explain the
    estimate's residual) or ``NO_CONTACT`` (the readings show no contact).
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
    stage: torch.Tensor | None = None
    schedule: tuple | None = None
    fit: FitTest | None = None

    @property
    def converged(self) -> torch.Tensor:
        """(...) bool, ``status == int(SolverStatus.CONVERGED)``."""
        return self.status == int(SolverStatus.CONVERGED)


def cullable(model: ContactModel, lower) -> bool:
    """Whether the broad phase can drop pairs of ``model`` within bounds (``lower`` not
    None): a finite horizon, more than one environment piece and a parameterization that
    bounds its reach."""
    return lower is not None and model.horizon < float("inf") and len(
        model.environment_geometry) > 1 and hasattr(model.parameterization, "reach")


def region_model(model: ContactModel, low, high, frame_poses, memo: dict | None = None,
                 source: ContactModel | None = None):
    """``model`` culled to the pairs that can come within its horizon for some ``xi`` in
    the box ``[low, high]`` (:meth:`ContactModel.broad_phase`); ``memo``: a dict that
    remembers the pieces kept per model, box and data (an estimate's stages and its
    escalation share one); ``source``: a model whose broad phase keeps every pair this one
    can touch (its bodies, grown as the broad phase grows them, hold this one's), run
    instead."""
    source = model if source is None else source
    low, high = low.detach().cpu(), high.detach().cpu()
    if memo is None:
        return model.culled(source.broad_phase(frame_poses, low, high))
    fp = frame_poses.detach().cpu()
    key = (id(source), low.numpy().tobytes(), high.numpy().tobytes(), tuple(fp.shape),
           fp.numpy().tobytes())
    hit = memo.get(key)
    if hit is None or hit[0] is not source:
        hit = memo[key] = (source, source.broad_phase(frame_poses, low, high), {})
    done = hit[2].get(id(model))  # (the entry holds the model: its id is not reused)
    if done is None or done[0] is not model:
        done = hit[2][id(model)] = (model, model.culled(hit[1]))
    return done[1]


def broad_phase_model(model: ContactModel, lower, upper, frame_poses, points,
                      memo: dict | None = None, source: ContactModel | None = None):
    """The model an estimator solves over its whole bounds: ``model`` culled to the
    environment pieces that can come within its horizon anywhere in the box that holds
    the bounds ``[lower, upper]`` and the points ``points (..., n_xi)`` it evaluates
    outside them (its starts or initial particles), by :func:`region_model` (``memo``,
    ``source``: its). Where nothing can be dropped (:func:`cullable`), ``model`` itself."""
    if not cullable(model, lower):
        return model
    flat = points.detach().reshape(-1, points.shape[-1]).to(lower.dtype)
    return region_model(model, torch.minimum(lower, flat.amin(0)),
                        torch.maximum(upper, flat.amax(0)), frame_poses, memo, source)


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

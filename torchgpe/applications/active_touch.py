"""Active touch: which of a set of candidate touches tells the estimator most.

A candidate is a guarded move: the holding frame starts at a pose and moves along an
approach direction until the held object first touches the environment. For a belief over
the parameters ``xi`` (a Gaussian, or samples such as a particle filter's),
:func:`plan_next_touch` predicts, for every candidate and every sample of the belief,

1. where the move stops: the first ``s`` along the move where the growth distance of some
   object/environment pair reaches ``sigma = 1``, by conservative advancement with the
   growth distance's own tangent along the move (``sigma`` of a pair is convex along a
   straight move of convex bodies, so a Newton step from the left never passes the touch);
2. the reading there: the sensor's reading of a normal force of magnitude ``force`` at the
   touching pair (what a guarded move that stops at a force threshold reads);
3. that reading's Jacobian in ``xi`` (:func:`~torchgpe.estimation.model_jacobian`, the
   estimator's own, with the force fit re-solved), whitened by the readings' noise, and
   the posterior covariance after it, ``(Sigma^-1 + J^T J)^-1``.

A candidate's expected information gain is the mean over the belief's samples of
``1/2 log det(Sigma) - 1/2 log det(Sigma_post)``, counting zero for a sample under which the
move touches nothing within ``travel``: a candidate is judged at every plausible ``xi``,
not only at the estimate, so that a wrong estimate does not mislead the plan, and a
candidate that may miss scores by its probability of contact.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from .._validation import as_tensor, check_float_tensor
from ..estimation.derivatives import model_jacobian
from ..estimation.model import ContactModel
from ..estimation.readings import _first_contact
from ..estimation.result import EstimationResult

__all__ = ["TouchPlan", "plan_next_touch", "gaussian_belief"]

_CRITERIA = ("information", "trace")


class TouchPlan(NamedTuple):
    """Candidates for the next touch, scored; shaped ``(K, ...)`` for ``K`` candidates.

    Attributes:
        order: (K,) int64 candidate indices, best first.
        score: (K,) what ``order`` sorts by (descending): the expected information gain,
            or the expected reduction of the weighted trace of the covariance.
        information_gain: (K,) expected ``1/2 log det(Sigma) - 1/2 log det(Sigma_post)``
            (nats) over the belief's samples; 0 for a sample that touches nothing.
        contact_probability: (K,) the belief's weight of the samples under which the move
            touches something within ``travel``.
        covariance: (K, n_xi, n_xi) the expected posterior covariance (the belief's own
            for a sample that touches nothing).
        contact_frame_poses: (K, S, 7) the holding frame's predicted pose at the touch for
            each of the belief's ``S`` samples (the start pose where it touches nothing).
        hit: (K, S) bool, whether the move touches something under each sample.
        converged: (K, S) bool, whether every growth distance and force solve of the
            prediction converged; a sample where one did not adds no information (its
            posterior is the belief's own), and is flagged here rather than trusted.
        samples: (S, n_xi) the belief's samples, and ``weights`` (S,) theirs.
    """

    order: torch.Tensor
    score: torch.Tensor
    information_gain: torch.Tensor
    contact_probability: torch.Tensor
    covariance: torch.Tensor
    contact_frame_poses: torch.Tensor
    hit: torch.Tensor
    converged: torch.Tensor
    samples: torch.Tensor
    weights: torch.Tensor

    @property
    def best(self) -> int:
        """The index of the best candidate."""
        return int(self.order[0])


def gaussian_belief(mean, covariance) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean (n,), covariance (n, n))`` checked: finite, symmetric (to 1e-9 relative)
    and positive semi-definite, else a ``ValueError`` that names it."""
    mean, covariance = as_tensor(mean), as_tensor(covariance)
    check_float_tensor("belief mean", mean)
    check_float_tensor("belief covariance", covariance)
    if mean.ndim != 1:
        raise ValueError(f"belief mean must have shape (n_xi,), got {tuple(mean.shape)}")
    n = mean.shape[0]
    if covariance.shape != (n, n):
        raise ValueError(f"belief covariance must have shape ({n}, {n}), got "
                         f"{tuple(covariance.shape)}")
    C = covariance.detach().to(torch.float64)
    tol = 1e-9 * float(C.abs().max().clamp_min(torch.finfo(torch.float64).tiny))
    if float((C - C.T).abs().max()) > tol:
        raise ValueError("belief covariance is not symmetric")
    evals = torch.linalg.eigvalsh(0.5 * (C + C.T))
    if float(evals[0]) < -1e-9 * max(float(evals[-1]), 0.0) or float(evals[-1]) <= 0:
        raise ValueError("belief covariance is not positive semi-definite (smallest "
                         f"eigenvalue {float(evals[0]):.3g})")
    return mean.detach(), covariance.detach()


def _sqrt_psd(cov: torch.Tensor) -> torch.Tensor:
    """(n, n) float64 ``R`` with ``R R^T = cov``, by eigendecomposition (a singular ``cov``
    has one as well)."""
    C = cov.to(torch.float64)
    ev, V = torch.linalg.eigh(0.5 * (C + C.T))
    return V * ev.clamp_min(0).sqrt()


def _belief(belief, n: int, dtype):
    """``(samples (S, n), weights (S,), covariance (n, n), its root R)`` of a belief
    (:func:`_sqrt_psd`): a Gaussian (an :class:`EstimationResult` with a covariance, or
    ``(mean, covariance)``) as its ``2 n + 1`` sigma points, or samples ``(S, n)`` with
    equal weights (their covariance)."""
    if isinstance(belief, EstimationResult):
        if belief.covariance is None:
            raise ValueError("belief is an EstimationResult without a covariance: estimate "
                             "with covariance=True")
        if belief.xi.ndim != 1:
            raise ValueError(f"belief must be one estimate, got a batch {tuple(belief.xi.shape)}")
        belief = (belief.xi, belief.covariance)
    if isinstance(belief, (tuple, list)):
        if len(belief) != 2:
            raise ValueError("belief must be (mean, covariance), an EstimationResult, or "
                             f"samples (S, n_xi); got a sequence of {len(belief)}")
        mean, cov = gaussian_belief(*belief)
        if mean.shape[0] != n:
            raise ValueError(f"belief mean must have the model's {n} parameters, got "
                             f"{mean.shape[0]}")
        mean, cov = mean.to(dtype), cov.to(dtype)
        R = _sqrt_psd(cov)
        root = R.to(dtype)
        # sigma points with equal weights: mean and covariance exact
        c = math.sqrt(n + 0.5)
        samples = torch.cat((mean[None], mean + c * root.T, mean - c * root.T))
        weights = torch.full((2 * n + 1,), 1.0 / (2 * n + 1), dtype=dtype)
        return samples, weights, cov, R
    if isinstance(belief, torch.Tensor):
        check_float_tensor("belief samples", belief, last_dims=(n,))
        if belief.ndim != 2 or belief.shape[0] < 2:
            raise ValueError(f"belief samples must have shape (S >= 2, {n}), got "
                             f"{tuple(belief.shape)}")
        samples = belief.detach().to(dtype)
        weights = torch.full((samples.shape[0],), 1.0 / samples.shape[0], dtype=dtype)
        d = samples - samples.mean(0)
        cov = d.T @ d / (samples.shape[0] - 1)
        R = _sqrt_psd(cov)
        if not float(R.abs().max()) > 0:
            raise ValueError("belief samples are all equal: no uncertainty to reduce")
        return samples, weights, cov, R
    raise TypeError("belief must be an EstimationResult with a covariance, a (mean, "
                    f"covariance) pair or samples (S, n_xi); got {type(belief).__name__}")


def _check_candidates(candidates, approach, dtype):
    candidates = as_tensor(candidates)
    check_float_tensor("candidates", candidates, last_dims=(7,))
    if candidates.ndim != 2:
        raise ValueError(f"candidates must have shape (K, 7) (holding-frame poses at the "
                         f"start of each move), got {tuple(candidates.shape)}")
    K = candidates.shape[0]
    if K == 0:
        raise ValueError("candidates is empty: give at least one touch to score")
    if not bool((candidates[:, 3:].norm(dim=-1) > 0).all()):
        raise ValueError("candidates has a zero quaternion (entries 3:7 must be nonzero)")
    a = as_tensor(approach)
    check_float_tensor("approach", a, last_dims=(3,))
    if a.ndim > 2 or (a.ndim == 2 and a.shape[0] not in (1, K)):
        raise ValueError(f"approach must have shape (3,) or ({K}, 3), got {tuple(a.shape)}")
    norm = a.norm(dim=-1, keepdim=True)
    if not bool((norm > 0).all()):
        raise ValueError("approach must be non-zero directions")
    q = candidates[:, 3:] / candidates[:, 3:].norm(dim=-1, keepdim=True)
    frames = torch.cat((candidates[:, :3], q), -1).detach().to(dtype)
    return frames, (a / norm).detach().to(dtype).expand(K, 3)


def _noise_rows(model: ContactModel, noise_std, dtype):
    """(n,) standard deviations that whiten the reading rows (ones for a whitened model)."""
    from ..estimation.fit import whitens_noise

    n = model.num_measurements
    if whitens_noise(model):
        if noise_std is not None:
            raise ValueError("noise_std: the model already whitens its readings (it has a "
                             "covariance); leave noise_std out")
        return torch.ones(n, dtype=dtype)
    if noise_std is None:
        raise ValueError("noise_std is needed: the model has no reading covariance to "
                         "whiten the touch's readings with")
    std = torch.as_tensor(as_tensor(noise_std), dtype=dtype)
    if std.ndim > 1 or (std.ndim == 1 and std.shape[0] != n) or not bool(
            (torch.isfinite(std) & (std > 0)).all()):
        raise ValueError(f"noise_std must be a number or {n} standard deviations > 0, got "
                         f"{std.tolist()}")
    return std.expand(n)


#: how far inside the predicted touch (a fraction of ``travel``) the stop's evidence is read
_INSIDE = 1e-6


def plan_next_touch(model: ContactModel, belief, candidates, approach, *, force: float = 10.0,
                    noise_std=None, travel: float = 0.05, criterion: str = "information",
                    weights=None, stop_evidence: bool = False) -> TouchPlan:
    """Score candidate touches by what each is expected to tell about ``xi``.

    Args:
        model: the :class:`~torchgpe.estimation.ContactModel` the estimator uses (poses as
            the sensor's frames).
        belief: the current belief over ``xi``: an
            :class:`~torchgpe.estimation.EstimationResult` with a covariance, a ``(mean
            (n,), covariance (n, n))`` pair (taken as its ``2 n + 1`` sigma points), or
            samples ``(S, n)`` (e.g. a particle filter's particles, equally weighted).
        candidates: (K, 7) holding-frame poses where each guarded move starts.
        approach: (3,) or (K, 3) the moves' world directions.
        force: the normal force (N) a move stops at, for the predicted reading.
        noise_std: the readings' noise, a number or (n,) standard deviations; needed when
            the model has no reading covariance (otherwise left out).
        travel: how far (m) a move goes before it gives up.
        criterion: ``"information"`` (expected information gain, the default) or
            ``"trace"`` (expected reduction of ``trace(W Sigma)``, ``W = diag(weights)``,
            by default ``diag(1 / diag(Sigma))``: every parameter's variance relative).
        weights: (n,) the trace criterion's weights.
        stop_evidence: also count where the move stops, as the estimator's cost does: the
            touching pairs' penetration rows (eq. 11's ``sqrt(k1) relu(-g)``, in the
            readings' units), read just inside the predicted touch, where they are live.
            It is the model's own account of a touch's evidence, which a smoothed model
            overstates: in MuJoCo the plan it ranks chose worse touches than the readings
            alone (``experiments/active_touch.py``), so it is off by default; it serves
            bounds (the experiment's ``--bound-only``).

    Returns:
        :class:`TouchPlan`, the candidates ranked best first.

    The readings' noise is taken as independent from touch to touch, so a candidate
    already touched scores as fresh evidence. Where the model differs from the world
    (smoothed bodies, a mesh's approximation), a repeated touch repeats that mismatch
    exactly: leave the touches made out of ``candidates`` (in MuJoCo, allowed to repeat,
    the greedy plan took one touch up to six times in eight and its error stopped falling;
    ``experiments/active_touch.py``).
    """
    if not isinstance(model, ContactModel):
        raise TypeError(f"model must be a ContactModel, got {type(model).__name__}")
    if model.sensor.frame_dim != 7:
        raise ValueError("plan_next_touch moves poses: the model's sensor frames are not "
                         f"poses (frame_dim {model.sensor.frame_dim})")
    if not isinstance(stop_evidence, bool):
        raise TypeError(f"stop_evidence must be a bool, got {type(stop_evidence).__name__}")
    if criterion not in _CRITERIA:
        raise ValueError(f"criterion must be one of {_CRITERIA}, got {criterion!r}")
    for name, v in (("force", force), ("travel", travel)):
        if not (isinstance(v, (int, float)) and 0 < v < math.inf):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    dtype, n = model.dtype, model.num_parameters
    samples, w, Sigma, R = _belief(belief, n, dtype)
    frames, direction = _check_candidates(candidates, approach, dtype)
    std = _noise_rows(model, noise_std, dtype)
    W = None
    if criterion == "trace":
        if weights is None:
            W = 1.0 / Sigma.diagonal().clamp_min(torch.finfo(dtype).tiny)
        else:
            W = torch.as_tensor(as_tensor(weights), dtype=dtype)
            if W.shape != (n,) or not bool((torch.isfinite(W) & (W >= 0)).all()):
                raise ValueError(f"weights must be {n} finite numbers >= 0")
    K, S = frames.shape[0], samples.shape[0]
    with torch.no_grad():
        xi = samples.unsqueeze(0).expand(K, S, n).reshape(K * S, n)
        f0 = frames.unsqueeze(1).expand(K, S, 7).reshape(K * S, 7)
        d = direction.unsqueeze(1).expand(K, S, 3).reshape(K * S, 3)
        s, hit, pair, point, normal, ok = _first_contact(model, xi, f0, d, float(travel))
        fc = f0.clone()
        fc[:, :3] = f0[:, :3] + s[:, None] * d
        # the reading of a normal force at the touching pair
        m = model.num_contacts
        f = torch.zeros(K * S, m, 3, dtype=dtype)
        f[torch.arange(K * S), pair, 0] = float(force)
        f = (f * hit[:, None, None]).reshape(K * S, 1, 3 * m)
        P = model.sensor(point[:, None], -normal[:, None], fc[:, None, :])  # (KS, 1, n, 3m)
        gamma = (P @ f.unsqueeze(-1)).squeeze(-1)
        nm = model.num_measurements
        if stop_evidence:  # just inside the touch, where the touching pairs' rows are live
            inside = fc.clone()
            inside[:, :3] = fc[:, :3] + (_INSIDE * float(travel)) * d
            out, J = model_jacobian(model, xi, inside[:, None, :], gamma)
            # the reading rows, whitened, and the penetration rows in the readings' units
            Jr = torch.cat((J[:, :nm, :] / std[:, None],
                            J[:, nm:nm + m, :] / std.square().mean().sqrt()), -2)
        else:
            out, J = model_jacobian(model, xi, fc[:, None, :], gamma)
            Jr = J[:, :nm, :] / std[:, None]  # the reading rows, whitened
        ok = ok & out.converged & torch.isfinite(Jr).all(-1).all(-1)
        info = Jr.transpose(-1, -2) @ Jr  # (K S, n, n)
        info = torch.where((hit & ok)[:, None, None], info, torch.zeros_like(info))
        # posterior in the belief's square root: Sigma_post = R (I + R^T F R)^-1 R^T
        M = torch.eye(n, dtype=torch.float64) + R.T @ info.to(torch.float64) @ R
        M = 0.5 * (M + M.transpose(-1, -2))
        gain = 0.5 * torch.linalg.slogdet(M).logabsdet  # (K S,)
        post = R @ torch.linalg.solve(M, R.T.expand(M.shape))
        gain = gain.reshape(K, S)
        post = post.reshape(K, S, n, n)
        wk = w.to(torch.float64)
        hit_ks = hit.reshape(K, S)
        information_gain = (wk * gain * hit_ks).sum(-1)
        prob = (wk * hit_ks).sum(-1)
        cov = (wk[:, None, None] * post).sum(1)  # no-hit samples have Sigma_post = Sigma
        if criterion == "information":
            score = information_gain
        else:
            Wd = W.to(torch.float64)
            tr = (post.diagonal(dim1=-2, dim2=-1) * Wd).sum(-1)  # (K, S)
            score = (wk * ((Sigma.to(torch.float64).diagonal() * Wd).sum() - tr)).sum(-1)
        order = torch.argsort(score, descending=True, stable=True)
    return TouchPlan(order=order, score=score.to(dtype),
                     information_gain=information_gain.to(dtype),
                     contact_probability=prob.to(dtype), covariance=cov.to(dtype),
                     contact_frame_poses=fc.reshape(K, S, 7), hit=hit_ks,
                     converged=ok.reshape(K, S), samples=samples, weights=w)

"""Is an estimate's covariance honest? Coverage, and its calibration from known truths.

The Laplace covariance of :class:`~torchgpe.estimation.GaussNewtonEstimator` sees the
reading noise only. Where the model is wrong (smoothed edges, a soft simulator, penalty
gains) the estimate is biased by more than that noise explains, and the covariance is
overconfident: on the peg-in-hole data at low noise, by 8-310x in median ``d^2``. The remedy
here needs a calibration run, estimates whose truths are known (for example touches made
at measured grasp offsets), at the noise of the sensor that will be used:

    Sigma' = scale * (Sigma + model_error)

* ``model_error (n, n)`` is positive semi-definite: the part of the errors' second moment
  that the covariances do not explain, ``mean(e e^T) - mean(Sigma)`` clipped (in
  coordinates normalised by the errors' own spread, so that metres and radians mix
  well), or a floor ``lam mean(e e^T)`` where one makes the calibrated covariances
  clearly smaller (the smallest median determinant over a grid of ``lam``, if 10% or
  more below). A floor keeps a few estimates with a tiny ``Sigma`` and a large error from
  inflating every covariance;
* ``scale`` then puts the chosen ``level`` of the calibration errors inside its
  chi-square ellipsoid (a split-conformal step, which also absorbs heavy tails): the
  ``ceil((N + 1) level)``-th smallest squared distance of the ``N`` calibration errors, so
  that at least ``level`` of them, and of new errors like them, are covered.

It holds for data like the calibration's (the same protocol, sensor and noise); it cannot
make a local quadratic see another minimum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .._validation import check_float_tensor
from .derivatives import model_jacobian

__all__ = ["mahalanobis2", "coverage", "chi2_quantile", "CovarianceCalibration",
           "calibrate_covariance", "laplace_covariance",
           "covariance_from_jacobian"]


def _check_pair(error: torch.Tensor, covariance: torch.Tensor) -> int:
    check_float_tensor("error", error, min_ndim=1, finite=False)
    n = error.shape[-1]
    # an estimator marks an unobservable direction with an inf covariance
    check_float_tensor("covariance", covariance, last_dims=(n, n), finite=False)
    if covariance.shape[:-2] != error.shape[:-1]:
        raise ValueError(f"covariance must have shape {tuple(error.shape[:-1]) + (n, n)} "
                         f"(one per error), got {tuple(covariance.shape)}")
    if covariance.dtype != error.dtype:
        raise TypeError(f"covariance has dtype {covariance.dtype}, error {error.dtype}: "
                        "give both in one dtype")
    return n


def _check_level(level) -> float:
    try:
        ok = 0 < level < 1
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"level must be a number in (0, 1), got {level!r}")
    return float(level)


def mahalanobis2(error: torch.Tensor, covariance: torch.Tensor) -> torch.Tensor:
    """(...) squared Mahalanobis distances ``e^T Sigma^-1 e`` of ``error (..., n)`` under
    ``covariance (..., n, n)``; ``inf`` where ``Sigma`` is not finite or not positive
    definite (a singular or indefinite matrix is no covariance)."""
    _check_pair(error, covariance)
    e = error.unsqueeze(-1)
    finite = torch.isfinite(covariance).all(-1).all(-1)
    eye = torch.eye(error.shape[-1], dtype=covariance.dtype, device=covariance.device)
    safe = torch.where(finite[..., None, None], 0.5 * (covariance + covariance.mT),
                       eye.expand(covariance.shape))
    L, info = torch.linalg.cholesky_ex(safe)
    L = torch.where((info == 0)[..., None, None], L, eye.expand(L.shape))
    z = torch.linalg.solve_triangular(L, e, upper=False)
    d2 = (z * z).sum((-1, -2))
    bad = ~finite | (info != 0) | ~torch.isfinite(d2)
    return torch.where(bad, torch.full_like(d2, float("inf")), d2)


def chi2_quantile(level: float, dof: int) -> float:
    """The chi-square quantile ``P(d^2 <= q) = level`` with ``dof`` degrees of freedom."""
    from scipy.stats import chi2

    level = _check_level(level)
    try:
        ok = int(dof) == dof and dof >= 1
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError(f"dof must be a positive integer, got {dof!r}")
    return float(chi2.ppf(level, int(dof)))


def coverage(error: torch.Tensor, covariance: torch.Tensor, level: float) -> float:
    """Fraction of ``error (N, n)`` inside the ``level`` chi-square ellipsoid (n dof) of its
    ``covariance (N, n, n)``: ``level`` itself for a calibrated covariance."""
    n = _check_pair(error, covariance)
    d2 = mahalanobis2(error, covariance)
    return float((d2 <= chi2_quantile(level, n)).double().mean())


@dataclass(frozen=True)
class CovarianceCalibration:
    """``Sigma' = scale * (Sigma + model_error)``, fitted by :func:`calibrate_covariance`.

    Attributes:
        model_error: (n, n) positive semi-definite covariance of the model's bias.
        scale: positive factor from the conformal step.
        level: the coverage it was fitted for.
        num_samples: calibration estimates it was fitted on.
    """

    model_error: torch.Tensor
    scale: float
    level: float
    num_samples: int

    def apply(self, covariance: torch.Tensor) -> torch.Tensor:
        """(..., n, n) the calibrated covariance."""
        n = self.model_error.shape[-1]
        check_float_tensor("covariance", covariance, last_dims=(n, n), finite=False)
        return self.scale * (covariance + self.model_error.to(covariance))


#: model-error floors tried by calibrate_covariance (log-spaced from 1e-4 to 10 times the
#: errors' second moment)
_FLOOR_GRID = 31
#: the least gain in median log-determinant for which a floor replaces the unexplained
#: second moment (about 10% in determinant)
_FLOOR_GAIN = 0.1


def calibrate_covariance(error: torch.Tensor, covariance: torch.Tensor, *,
                         level: float = 0.95) -> CovarianceCalibration:
    """Fit :class:`CovarianceCalibration` on estimates with known truths.

    Args:
        error: (N, n) ``xi_estimate - xi_true`` of a calibration run.
        covariance: (N, n, n) the estimator's covariances of those estimates.
        level: coverage the ``scale`` is fitted for.

    Estimates whose covariance is not finite are left out (they are reported as such by
    the estimator); at least ``n + 1`` must remain.
    """
    n = _check_pair(error, covariance)
    level = _check_level(level)
    if error.ndim != 2:
        raise ValueError(f"error must have shape (N, n), got {tuple(error.shape)}")
    ok = torch.isfinite(covariance).all(-1).all(-1) & torch.isfinite(error).all(-1)
    error, covariance = error[ok].detach(), covariance[ok].detach()
    N = error.shape[0]
    # the split-conformal rank: the k-th smallest of N scores bounds a new one with
    # probability >= level when k = ceil((N + 1) level), which needs k <= N
    rank = math.ceil((N + 1) * level - 1e-9)
    need = max(n + 1, math.ceil(level / (1 - level) - 1e-9))
    if N < need or rank > N:
        raise ValueError(f"calibrate_covariance at level {level} needs at least {need} "
                         f"estimates with a finite covariance (error), got {N}")
    zero = (error == 0).all(0)
    if bool(zero.any()):
        raise ValueError(f"error column(s) {zero.nonzero().reshape(-1).tolist()} are all zero: "
                         "nothing to calibrate along them")
    # normalise by the errors' spread, so that the PSD clip treats every axis alike
    unit = error.pow(2).mean(0).sqrt().clamp_min(torch.finfo(error.dtype).tiny)
    U = unit[:, None] * unit[None, :]
    es, cs = error / unit, covariance / U
    second = (es.unsqueeze(-1) * es.unsqueeze(-2)).mean(0)
    excess = second - cs.mean(0)
    excess = 0.5 * (excess + excess.T)
    w, V = torch.linalg.eigh(excess)
    # candidates for model_error: the unexplained second moment, and a floor lam *
    # mean(e e^T) for lam on a log grid; each gets its conformal scale, and the one whose
    # calibrated covariances are smallest (median log-determinant) is kept
    candidates = [(V * w.clamp_min(0)) @ V.T, torch.zeros_like(second)] + [
        lam * second for lam in torch.logspace(-4, 1, _FLOOR_GRID, dtype=torch.float64).tolist()]
    fits = []  # (median log-determinant, model_error, scale), None where it fails
    for cand in candidates:
        model_error = cand * U
        d2 = mahalanobis2(error, covariance + model_error)
        fits.append(None)
        if not bool(torch.isfinite(d2).all()):
            continue
        # (a few ulps up, so that the rank-th error stays inside after the rounding of
        # the scaled covariance's solve)
        scale = float(torch.sort(d2).values[rank - 1]) / chi2_quantile(level, n) * (1 + 1e-12)
        if scale > 0:
            fits[-1] = (float(torch.logdet(scale * (covariance + model_error)).median()),
                        model_error, scale)
    valid = [f for f in fits if f is not None]
    if not valid:
        raise ValueError("covariance: some calibration covariances are not positive "
                         "definite, and no model error makes them so")
    best = min(valid, key=lambda f: f[0])
    # the unexplained moment unless a floor shrinks the covariances' median determinant by
    # 10% (near ties, e.g. a constant Sigma, calibrate to about the same covariances)
    if fits[0] is not None and not best[0] < fits[0][0] - _FLOOR_GAIN:
        best = fits[0]
    _, model_error, scale = best
    return CovarianceCalibration(model_error, scale, float(level), int(error.shape[0]))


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
    from .fit import whitens_noise

    return None if whitens_noise(model) else model.force_dof(xi.detach(), frame_poses, gamma)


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
        from .fit import whitens_noise

        if not whitens_noise(model):
            T, m = num_steps, model.num_measurements
            r_meas = residual[..., :T * m].to(torch.float64)
            dof = torch.as_tensor(float(T * m - n), dtype=torch.float64)
            if force_dof is not None:
                dof = dof - torch.as_tensor(force_dof, dtype=torch.float64)
            inv = inv * ((r_meas * r_meas).sum(-1) / dof.clamp_min(1.0))[..., None, None]
        return inv.to(dtype)


def check_covariance_option(covariance):
    """The estimators' ``covariance`` argument, a bool or a ``CovarianceCalibration``:
    returns the calibration (or None), or raises a ``TypeError``."""
    if not isinstance(covariance, (bool, CovarianceCalibration)):
        raise TypeError(f"covariance must be a bool or a CovarianceCalibration, got "
                        f"{type(covariance).__name__}")
    return covariance if isinstance(covariance, CovarianceCalibration) else None

"""Whether an estimate explains its readings: the fit test against a known reading noise,
and the no-contact test. Both estimators report them in their status
(:class:`~torchgpe.SolverStatus` ``INCONSISTENT`` and ``NO_CONTACT``)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from .._validation import as_tensor
from .model import ContactModel
from .uncertainty import chi2_quantile

__all__ = ["FitTest", "fit_test"]


@dataclass
class FitTest:
    """The chi-square test of an estimate's readings residual, shaped ``batch (...)``.

    Attributes:
        statistic: ``||r||^2`` of the readings' residual rows in units of the reading noise
            (whitened by the model's ``covariance``, or divided by the estimator's
            ``noise``); the penalty and prior rows are not part of it.
        dof: ``T n - n_xi - force_dof``: the readings, less the parameters and the degrees
            of freedom the force fits take (:meth:`ContactModel.force_dof`).
        p_value: ``P(chi2(dof) >= statistic)``: small where the noise cannot explain the
            residual; NaN where ``dof <= 0`` (nothing left to test).
    """

    statistic: torch.Tensor
    dof: torch.Tensor
    p_value: torch.Tensor


def check_noise(noise, model: ContactModel) -> torch.Tensor | None:
    """``noise`` as an (n,) tensor of the readings' standard deviations (a number, or one
    per reading channel), or None."""
    if noise is None:
        return None
    n = model.num_measurements
    t = as_tensor(noise)
    t = torch.as_tensor(t, dtype=model.dtype).reshape(-1) if not torch.is_tensor(t) else (
        t.detach().to(model.dtype).reshape(-1))
    if t.numel() == 1:
        t = t.expand(n).clone()
    if t.numel() != n or not bool((torch.isfinite(t) & (t > 0)).all()):
        raise ValueError(f"noise must be a positive number or {n} positive numbers (the "
                         f"readings' standard deviations), got {noise!r}")
    if whitens_noise(model):
        raise ValueError("noise is given twice: the model whitens its readings with its "
                         "covariance already; leave noise=None")
    return t.to(model.environment_pose.device)


def whitens_noise(model: ContactModel) -> bool:
    """Whether the model's whitener is the readings' noise (a ``covariance``), rather than
    their units (``reading_scale``) or nothing."""
    return model.whitener is not None and getattr(model, "whitens_noise", True)


def noise_known(model: ContactModel, noise) -> bool:
    """Whether the reading noise is known: the model's ``covariance`` or a ``noise``."""
    return whitens_noise(model) or noise is not None


def _whitened(model: ContactModel, rows: torch.Tensor, noise) -> torch.Tensor:
    """Readings-shaped ``rows (..., T, n)`` (the model's residual rows, whitened where it
    whitens) in units of the noise ``noise (n,)`` (None: they are already)."""
    if noise is None:
        return rows
    if model.whitener is not None:  # reading_scale units: back to the readings' own
        rows = torch.linalg.solve_triangular(model.whitener.to(rows.dtype),
                                             rows.unsqueeze(-1), upper=False).squeeze(-1)
    return rows / noise


def readings_statistic(model: ContactModel, residual: torch.Tensor, T: int, noise=None):
    """(...) ``||r_meas||^2`` of the readings' rows of ``residual (..., R)`` (its first
    ``T n``) in units of the noise: the fit test's statistic."""
    n = model.num_measurements
    rows = residual[..., :T * n].reshape(residual.shape[:-1] + (T, n))
    return _whitened(model, rows, noise).square().sum((-1, -2))


@torch.no_grad()
def fit_test(model: ContactModel, xi, frame_poses, gamma, residual, noise=None) -> FitTest:
    """The chi-square test of the readings' residual at ``xi`` (:class:`FitTest`).

    Args:
        model: the model the estimate was solved on (its whitener, if any, gives the
            noise).
        xi, frame_poses, gamma: the estimate and its data, ``(B, n_xi)``, ``(B, T, d)``,
            ``(B, T, n)``.
        residual: ``(B, R)`` the model's residual at ``xi`` (its first ``T n`` rows are
            the readings').
        noise: (n,) reading standard deviations where the model does not whiten.
    """
    T, n = gamma.shape[-2], model.num_measurements
    statistic = readings_statistic(model, residual, T, noise)
    dof = T * n - model.num_parameters - model.force_dof(xi, frame_poses, gamma)
    return FitTest(statistic, dof, chi2_sf(statistic, dof))


def chi2_sf(statistic: torch.Tensor, dof: torch.Tensor) -> torch.Tensor:
    """``P(chi2(dof) >= statistic)`` elementwise (NaN where ``dof <= 0``)."""
    from scipy.stats import chi2

    s = statistic.detach().cpu().double().numpy()
    d = dof.detach().cpu().double().numpy()
    with_dof = d > 0
    p = chi2.sf(s, d.clip(min=1e-12))
    p[~with_dof] = float("nan")
    return torch.as_tensor(p, dtype=statistic.dtype, device=statistic.device)


@torch.no_grad()
def readings_at_zero(model: ContactModel, gamma: torch.Tensor, noise=None, level=1e-3):
    """(...) bool: every step's readings ``gamma (..., T, n)`` are within the noise of zero
    (``||L^-1 gamma_t||^2`` at most the chi-square quantile ``1 - level``), or, with no
    known noise, zero to the last digit."""
    if not noise_known(model, noise):
        return (gamma == 0).all(-1).all(-1)
    if noise is None:
        z = (model.whitener.to(gamma.dtype) @ gamma.unsqueeze(-1)).squeeze(-1)
    else:
        z = gamma / noise
    return (z.square().sum(-1) <= _chi2_quantile(1.0 - level, model.num_measurements)).all(-1)


#: :func:`~torchgpe.estimation.chi2_quantile`, remembered (the no-contact test asks for
#: the same one at every call)
_chi2_quantile = functools.lru_cache(maxsize=64)(chi2_quantile)


def out_of_reach(model: ContactModel, gaps: torch.Tensor) -> torch.Tensor:
    """(...) bool: no pair comes within the model's horizon at any step (``gaps (..., T,
    m)`` all beyond it); never for an infinite horizon."""
    if model.horizon == float("inf"):
        return torch.zeros(gaps.shape[:-2], dtype=torch.bool, device=gaps.device)
    return (gaps >= model.horizon).all(-1).all(-1)


def tested_status(status: torch.Tensor, no_contact: torch.Tensor,
                  test: FitTest | None, level: float) -> torch.Tensor:
    """``status`` with the two tests applied: ``INCONSISTENT`` where a converged estimate's
    fit test has a p-value below ``level``, and ``NO_CONTACT`` where ``no_contact``
    (over every status but ``NUMERICAL_FAILURE``)."""
    from .._status import SolverStatus

    if test is not None:
        bad = (status == int(SolverStatus.CONVERGED)) & (test.p_value.to(status.device) < level)
        status = torch.where(bad, int(SolverStatus.INCONSISTENT), status)
    return torch.where(no_contact.to(status.device)
                       & (status != int(SolverStatus.NUMERICAL_FAILURE)),
                       int(SolverStatus.NO_CONTACT), status)

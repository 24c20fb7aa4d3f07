"""Choosing an estimator: both take a :class:`~torchgpe.estimation.ContactModel` and are
called the same way, ``estimator(frame_poses, gamma)``, so they are swapped by one
argument."""

from __future__ import annotations

from .gauss_newton import GaussNewtonEstimator
from .model import ContactModel
from .particle_filter import ParticleFilterEstimator

__all__ = ["make_estimator"]


def make_estimator(model: ContactModel, prior, method: str = "gauss-newton", **kwargs):
    """``"gauss-newton"`` (:class:`GaussNewtonEstimator`) or ``"particle-filter"``."""
    if method == "gauss-newton":
        return GaussNewtonEstimator(model, prior, **kwargs)
    if method == "particle-filter":
        return ParticleFilterEstimator(model, prior, **kwargs)
    raise ValueError(f"method must be 'gauss-newton' or 'particle-filter', got {method!r}")

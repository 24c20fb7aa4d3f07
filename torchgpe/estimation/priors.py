"""What is known before the touches: a prior sampler of starting offsets, and the box
bounds the estimators keep their iterates in."""

from __future__ import annotations

import torch
from torch import nn

from .._validation import numbers_tensor

__all__ = ["uniform_prior", "offset_prior"]


def _as_box(name: str, value, dtype=torch.float64) -> torch.Tensor:
    """Finite numbers (a tensor, array or list) as a float tensor, or an error naming
    ``name``."""
    t = numbers_tensor(name, value, dtype)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    return t


def check_prior(prior, num_parameters: int, dtype=torch.float64):
    """``prior``, a sampler ``(shape, generator, dtype) -> (..., n_xi)`` that draws
    ``num_parameters`` per sample, or a ``TypeError`` (a ``(low, high)`` pair is not one:
    use ``uniform_prior(low, high)``) or a ``ValueError`` that names both sizes. It is
    probed once, with a generator of its own (the global one is left as it was); a prior
    with ``low`` / ``high`` bounds must have ``num_parameters`` of each too."""
    if not callable(prior):
        hint = (" (for a box, pass uniform_prior(low, high))"
                if isinstance(prior, (tuple, list)) else "")
        raise TypeError(f"prior must be a callable sampler (shape, generator, dtype) -> "
                        f"(..., {num_parameters}), got {type(prior).__name__}{hint}")
    try:
        sample = prior((1,), torch.Generator().manual_seed(0), dtype)
    except (RuntimeError, TypeError, ValueError) as err:
        raise TypeError(f"prior must be a sampler (shape, generator, dtype) -> (..., "
                        f"{num_parameters}); prior((1,), generator, {dtype}) raised "
                        f"{type(err).__name__}: {err}") from err
    if not torch.is_tensor(sample) or tuple(sample.shape) != (1, num_parameters):
        got = (f"shape {tuple(sample.shape)}" if torch.is_tensor(sample)
               else type(sample).__name__)
        raise ValueError(f"prior must draw {num_parameters} parameters per sample (the "
                         f"model's num_parameters): prior((1,), ...) gave {got}, expected "
                         f"(1, {num_parameters})")
    for name in ("low", "high"):
        bound = getattr(prior, name, None)
        if bound is not None and tuple(torch.as_tensor(bound).shape) != (num_parameters,):
            raise ValueError(f"prior.{name} must have {num_parameters} entries (the model's "
                             f"num_parameters), got shape {tuple(torch.as_tensor(bound).shape)}")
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


def offset_prior(limits, *, bounds_factor: float = 1.0):
    """``(prior, bounds)`` for an offset known to within ``±limits (n_xi,)``: the prior
    uniform over the box (:func:`uniform_prior`), and the estimators' ``bounds``
    ``bounds_factor`` (>= 1) times wider. For a planar grasp offset known to 3 mm and
    3 deg: ``offset_prior([0.003, 0.003, math.radians(3)])``.

    The default bounds are the prior's support, so that an estimate is the MAP under the
    uniform prior: where the readings say little (high noise), an estimate without them
    leaves the box in which the truth lies (on Table I's pegs at noise 0.1, 18 and 29 of
    50 estimates with bounds 3 times wider), while a particle filter's particles never
    do. Wider bounds suit a prior that is a guess rather than a known support."""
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

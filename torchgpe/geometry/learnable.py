"""Learnable geometry that stays valid under any gradient step.

A :class:`SupportGeometry` needs ``p > 2`` and its growth centre strictly inside the hull of
its vertices (eq. 4). Plain ``nn.Parameter`` vertices and ``p`` lose both after a large
enough step. :func:`learnable_geometry` instead registers PyTorch parametrizations
(``torch.nn.utils.parametrize``) on a body, so that the optimiser steps unconstrained
tensors and the body reads valid ones:

- :class:`ExponentAbove`: ``p = p_min + (p_max - p_min) sigmoid(raw)``, in ``[p_min, p_max]``.
- :class:`ScaledAboutCenter`: the vertices are the base vertices scaled about the growth
  centre, per axis (``"axis"``: 3 scales, an affine map) or per vertex (``"radial"``: one
  scale per vertex along its ray from the centre). Each scale is bounded in
  ``[1 / (1 + max_change), 1 + max_change]``. Positive scales about the centre keep it
  strictly inside the hull, in both modes.

The unconstrained tensors are the body's parameters
(``body.parametrizations.vertices.original``, ``body.parametrizations.p.original``), so
``model.parameters()``, optimisers and :func:`torchgpe.estimation.implicit_estimate` see
them, and every read of ``body.vertices`` / ``body.p`` is differentiable in them.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn.utils import parametrize

from .support_geometry import SupportGeometry

__all__ = ["ExponentAbove", "ScaledAboutCenter", "learnable_geometry", "learned_scale"]


class ExponentAbove(nn.Module):
    """``p = minimum + (maximum - minimum) sigmoid(raw)``: any ``raw`` gives a valid,
    finite exponent in ``[minimum, maximum]`` (the ends where the sigmoid saturates in
    floating point), hence ``minimum > 2``."""

    def __init__(self, minimum: float = 2.5, maximum: float = 1000.0):
        super().__init__()
        if not (math.isfinite(minimum) and minimum > 2.0):
            raise ValueError(f"minimum must be a finite number > 2, got {minimum}")
        if not (math.isfinite(maximum) and maximum > minimum):
            raise ValueError(f"maximum must be finite and > minimum ({minimum}), got {maximum}")
        self.minimum, self.maximum = float(minimum), float(maximum)

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        return self.minimum + (self.maximum - self.minimum) * torch.sigmoid(raw)

    def right_inverse(self, p: torch.Tensor) -> torch.Tensor:
        if not bool(((p > self.minimum) & (p < self.maximum)).all()):
            raise ValueError(f"p must be in ({self.minimum}, {self.maximum}), got "
                             f"{p.detach().tolist()}")
        return torch.logit((p - self.minimum) / (self.maximum - self.minimum))


class ScaledAboutCenter(nn.Module):
    """Vertices ``c + (V0 - c) * a`` with bounded positive scales ``a = exp(b tanh(s / b))``,
    ``b = log(1 + max_change)``.

    Args:
        base: (n, 3) the vertices at ``s = 0``.
        center: (3,) the growth centre (fixed).
        mode: ``"axis"`` (``s`` is (3,), one scale per body axis) or ``"radial"`` (``s`` is
            (n, 1), one scale per vertex).
        max_change: the largest relative change of a scale, ``> 0``.
    """

    def __init__(self, base: torch.Tensor, center: torch.Tensor, mode: str = "axis",
                 max_change: float = 0.5):
        super().__init__()
        if mode not in ("axis", "radial"):
            raise ValueError(f"mode must be 'axis' or 'radial', got {mode!r}")
        if not (math.isfinite(max_change) and max_change > 0):
            raise ValueError(f"max_change must be a finite number > 0, got {max_change}")
        self.mode = mode
        self.bound = math.log1p(float(max_change))
        self.register_buffer("base", base.detach().clone())
        self.register_buffer("center", center.detach().clone())

    def scale(self, s: torch.Tensor) -> torch.Tensor:
        """The scales (3,) or (n, 1) of the unconstrained ``s``."""
        return torch.exp(self.bound * torch.tanh(s / self.bound))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.center + (self.base - self.center) * self.scale(s)

    def right_inverse(self, vertices: torch.Tensor) -> torch.Tensor:
        """The ``s`` that best gives ``vertices`` (least squares in log scale)."""
        offset, target = self.base - self.center, vertices.detach() - self.center
        tol = 1e-12 * float(offset.abs().max())
        used = (offset.abs() > tol) & (target * offset > 0)
        log_ratio = torch.where(used, torch.log(torch.where(used, target / offset, 1.0)), 0.0)
        if self.mode == "axis":
            log_a = log_ratio.sum(0) / used.sum(0).clamp_min(1)
        else:
            log_a = (log_ratio.sum(1) / used.sum(1).clamp_min(1)).unsqueeze(-1)
        x = (log_a / self.bound).clamp(-1 + 1e-12, 1 - 1e-12)
        return self.bound * torch.atanh(x)


def _as_parameter(body: nn.Module, name: str) -> None:
    t = getattr(body, name)
    if not isinstance(t, nn.Parameter):
        del body._buffers[name]
        setattr(body, name, nn.Parameter(t.detach().clone()))


def learnable_geometry(body: SupportGeometry, *, vertices: str | None = "axis",
                       p: bool = True, max_change: float = 0.5, p_min: float = 2.5,
                       p_max: float = 1000.0) -> SupportGeometry:
    """Make ``body``'s vertices and/or ``p`` learnable through valid-by-construction
    parametrizations (in place; returns ``body``).

    Args:
        body: a :class:`SupportGeometry` (a piece of a compound works too).
        vertices: ``"axis"`` or ``"radial"`` (see :class:`ScaledAboutCenter`), or None to
            keep the vertices fixed.
        p: learn ``p`` as ``p_min + (p_max - p_min) sigmoid(raw)``.
        max_change: bound of the relative change of each vertex scale.
        p_min, p_max: the bounds of ``p`` (``p_min > 2``, eq. 4; the support function is
            stable up to ``p`` of several hundred).

    Optimise ``body.parameters()`` (or the whole model's). The learned per-axis scales are
    :func:`learned_scale`.
    """
    if not isinstance(body, SupportGeometry):
        raise TypeError(f"body must be a SupportGeometry, got {type(body).__name__}")
    if parametrize.is_parametrized(body):
        raise ValueError("body already has parametrizations")
    if vertices is None and not p:
        raise ValueError("nothing to learn: vertices is None and p is False")
    if vertices not in (None, "axis", "radial"):
        raise ValueError(f"vertices must be 'axis', 'radial' or None, got {vertices!r}")
    # every argument is checked (by building the parametrizations and mapping the body's
    # current values through them) before the body is changed, so that a refused call
    # leaves it as it was
    scaled = None if vertices is None else ScaledAboutCenter(
        body.vertices.detach(), body.center, vertices, max_change)
    exponent = ExponentAbove(p_min, p_max) if p else None
    if exponent is not None:
        exponent.right_inverse(body.p.detach())
    for name, learn in (("vertices", vertices is not None), ("p", p)):
        if learn:
            _as_parameter(body, name)
        elif isinstance(getattr(body, name), nn.Parameter):
            getattr(body, name).requires_grad_(False)
    if scaled is not None:
        parametrize.register_parametrization(body, "vertices", scaled)
    if exponent is not None:
        parametrize.register_parametrization(body, "p", exponent)
    return body


def learned_scale(body: SupportGeometry) -> torch.Tensor:
    """The current scales of a body made learnable with :func:`learnable_geometry`:
    (3,) per axis or (n, 1) per vertex (detached)."""
    if not (parametrize.is_parametrized(body, "vertices")
            and isinstance(body.parametrizations.vertices[0], ScaledAboutCenter)):
        raise ValueError("body has no ScaledAboutCenter parametrization of its vertices")
    plist = body.parametrizations.vertices
    return plist[0].scale(plist.original).detach()

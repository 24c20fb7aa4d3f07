"""Additional cost terms on ``xi`` (the paper: "the framework can be extended by augmenting
it with additional cost terms on xi"), composable with any :class:`ContactModel`.

A term adds residual rows ``r(xi)`` to eq. 11, so the cost gains ``1/2 ||r(xi)||^2``. Both
estimators see it (the Gauss-Newton Jacobian gains its rows, the particle filter's cost its
value), and so does the implicit derivative of ``xi*``.
"""

from __future__ import annotations

import torch
from torch import nn

from .._validation import as_tensor, check_float_tensor

__all__ = ["PriorTerm"]


def _sqrt_precision(n: int, dtype, precision, std) -> torch.Tensor:
    """``U`` with ``Lambda = U^T U`` from a precision (n, n) or ``std`` (n,)."""
    if (precision is None) == (std is None):
        raise ValueError("give exactly one of precision and std")
    if std is not None:
        std = as_tensor(std)
        check_float_tensor("std", std, last_dims=(n,))
        if std.ndim != 1 or not bool((std > 0).all()):
            raise ValueError(f"std must be ({n},) positive numbers")
        return torch.diag(1.0 / std.to(dtype))
    precision = as_tensor(precision)
    check_float_tensor("precision", precision, last_dims=(n, n))
    if precision.ndim != 2:
        raise ValueError(f"precision must have shape ({n}, {n})")
    P = precision.detach().to(dtype)
    # symmetric to rounding: an inverse computed in this dtype is asymmetric at its eps
    rtol = 1e3 * torch.finfo(dtype).eps
    if not torch.allclose(P, P.T, rtol=0, atol=rtol * float(P.abs().max())):
        raise ValueError("precision must be symmetric")
    P = 0.5 * (P + P.T)
    L, info = torch.linalg.cholesky_ex(P)
    if int(info) != 0:
        raise ValueError("precision must be positive definite")
    return L.T.contiguous()  # Lambda = L L^T = U^T U


class PriorTerm(nn.Module):
    r"""A Gaussian prior on ``xi``: ``1/2 (xi - mean)^T Lambda (xi - mean)``.

    Its residual rows are ``U (xi - mean)`` with ``Lambda = U^T U`` (``U`` upper
    triangular), its Jacobian ``U``. For tracking, it is a motion prior: set ``mean`` to
    the previous estimate (or a prediction) before each update.

    Args:
        mean: (n_xi,) the prior's centre, shared by every problem of a call (per-problem
            means would have to follow the estimators' compaction of finished starts;
            not supported yet).
        precision: (n_xi, n_xi) symmetric positive definite ``Lambda``; or ``std``:
        std: (n_xi,) standard deviations (``Lambda = diag(1 / std^2)``).
        learnable: make ``mean`` an ``nn.Parameter`` (its gradient flows through the
            implicit derivative of ``xi*``).
    """

    def __init__(self, mean, precision=None, *, std=None, learnable: bool = False):
        super().__init__()
        mean = as_tensor(mean)
        check_float_tensor("mean", mean, min_ndim=1)
        if mean.ndim != 1:
            raise ValueError(f"mean must have shape (n_xi,), got {tuple(mean.shape)}")
        n = mean.shape[-1]
        U = _sqrt_precision(n, mean.dtype, precision, std)
        if learnable:
            self.mean = nn.Parameter(mean.detach().clone())
        else:
            self.register_buffer("mean", mean.detach().clone())
        self.register_buffer("sqrt_precision", U.contiguous())
        self.num_rows = n

    @torch.no_grad()
    def update(self, mean, precision=None, *, std=None) -> None:
        """Set ``mean`` (n_xi,) and the precision (or ``std``) in place: a tracker's motion
        prior before each update (the models that hold this term see it)."""
        mean = as_tensor(mean)
        n = self.num_rows
        check_float_tensor("mean", mean, last_dims=(n,))
        if mean.ndim != 1:
            raise ValueError(f"mean must have shape ({n},), got {tuple(mean.shape)}")
        U = _sqrt_precision(n, self.sqrt_precision.dtype, precision, std)
        self.mean.copy_(mean)
        self.sqrt_precision.copy_(U)

    def _check(self) -> None:
        n = self.num_rows
        if self.mean.shape != (n,) or self.sqrt_precision.shape != (n, n):
            raise ValueError(f"the PriorTerm must have mean ({n},) and precision ({n}, {n}), "
                             f"got {tuple(self.mean.shape)} and "
                             f"{tuple(self.sqrt_precision.shape)}")

    def residual(self, xi: torch.Tensor) -> torch.Tensor:
        """(..., n_xi) rows ``U (xi - mean)``."""
        self._check()
        d = xi - self.mean.to(xi.dtype)
        return d @ self.sqrt_precision.to(xi.dtype).T

    def jacobian(self, xi: torch.Tensor) -> torch.Tensor:
        """(..., n_xi, n_xi) ``d rows / d xi = U``."""
        self._check()
        U = self.sqrt_precision.to(xi.dtype)
        return U.expand(xi.shape[:-1] + U.shape)

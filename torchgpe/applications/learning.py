"""Learned components around the estimator: an initialiser, and learnable reading weights.

- :class:`LearnedInitializer`: a small MLP from the readings and the holding-frame poses
  to ``xi``, whose output starts :class:`~torchgpe.estimation.GaussNewtonEstimator`
  (``initial_xi=init.starts(frame_poses, gamma)``); :func:`train_initializer` fits it.
- :func:`learnable_noise`: the model's reading whitener ``W = diag(1 / std)`` with a
  learnable log standard deviation per channel, a parametrization like
  :func:`torchgpe.geometry.learnable_geometry`'s, so the estimate's implicit derivative
  reaches it.

The estimator's output ``EstimationResult.xi`` is differentiable in the readings, the
frame poses and every model parameter that requires grad (the implicit derivative of the
optimum, :func:`~torchgpe.estimation.implicit_estimate`), so a loss on the estimate trains
the model's learned parts end to end.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn.utils import parametrize

from .._validation import as_tensor, check_float_tensor, check_int, numbers_tensor

__all__ = ["LearnedInitializer", "train_initializer", "learnable_noise", "DiagonalWhitener"]


class LearnedInitializer(nn.Module):
    """MLP ``(frame_poses (..., T, d), gamma (..., T, n)) -> xi (..., n_xi)``.

    The inputs are flattened and standardised with the training set's mean and standard
    deviation (:meth:`fit_normalization`), the output is ``center + half_width * y``, so
    the network works in units of the prior's support.

    Args:
        num_steps: ``T``, the steps (touches) per problem.
        num_measurements: ``n`` per step.
        num_parameters: ``n_xi``.
        frame_dim: ``d`` per step (7 for poses).
        hidden: widths of the hidden layers (SiLU).
        low, high: (n_xi,) the prior's box, which sets ``center`` and ``half_width``.
        dtype: of the weights (float64, as the estimator).
    """

    def __init__(self, num_steps: int, num_measurements: int, num_parameters: int, *,
                 frame_dim: int = 7, hidden=(128, 128), low=None, high=None,
                 dtype=torch.float64):
        super().__init__()
        for name, v in (("num_steps", num_steps), ("num_measurements", num_measurements),
                        ("num_parameters", num_parameters), ("frame_dim", frame_dim)):
            check_int(name, v, 1)
        hidden = tuple(check_int("hidden", h, 1) for h in hidden)
        self.num_steps, self.num_measurements = int(num_steps), int(num_measurements)
        self.num_parameters, self.frame_dim = int(num_parameters), int(frame_dim)
        k = self.num_steps * (self.num_measurements + self.frame_dim)
        layers, width = [], k
        for h in hidden:
            layers += [nn.Linear(width, h, dtype=dtype), nn.SiLU()]
            width = h
        layers.append(nn.Linear(width, self.num_parameters, dtype=dtype))
        self.net = nn.Sequential(*layers)
        with torch.no_grad():  # start at the prior's centre
            self.net[-1].weight.mul_(0.1)
            self.net[-1].bias.zero_()
        low = torch.full((num_parameters,), -1.0, dtype=dtype) if low is None else \
            torch.as_tensor(low, dtype=dtype)
        high = torch.full((num_parameters,), 1.0, dtype=dtype) if high is None else \
            torch.as_tensor(high, dtype=dtype)
        if low.shape != (num_parameters,) or high.shape != (num_parameters,) or not bool(
                (high > low).all()):
            raise ValueError(f"low and high must be {num_parameters} numbers with high > low")
        self.register_buffer("center", 0.5 * (low + high))
        self.register_buffer("half_width", 0.5 * (high - low))
        self.register_buffer("in_mean", torch.zeros(k, dtype=dtype))
        self.register_buffer("in_std", torch.ones(k, dtype=dtype))

    def features(self, frame_poses: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
        """(..., T (n + d)) the flattened inputs, before standardisation."""
        check_float_tensor("frame_poses", frame_poses, last_dims=(self.frame_dim,), min_ndim=2)
        check_float_tensor("gamma", gamma, last_dims=(self.num_measurements,), min_ndim=2)
        if frame_poses.shape[-2] != self.num_steps or gamma.shape[-2] != self.num_steps:
            raise ValueError(f"frame_poses and gamma must have {self.num_steps} steps, got "
                             f"{frame_poses.shape[-2]} and {gamma.shape[-2]}")
        lead = torch.broadcast_shapes(frame_poses.shape[:-2], gamma.shape[:-2])
        x = torch.cat((gamma.expand(lead + gamma.shape[-2:]),
                       frame_poses.expand(lead + frame_poses.shape[-2:])), -1)
        return x.flatten(-2).to(self.in_mean.dtype)

    @torch.no_grad()
    def fit_normalization(self, frame_poses: torch.Tensor, gamma: torch.Tensor,
                          noise_std=0.0) -> None:
        """Set the input standardisation from training inputs (N, T, d), (N, T, n), whose
        readings will carry noise of ``noise_std`` (a float or per channel): its variance
        is added to theirs, so that a channel that is constant in the noise-free data (a
        force that symmetry keeps at zero) is not scaled up by 1/0."""
        x = self.features(frame_poses, gamma).reshape(-1, self.in_mean.numel())
        noise = _channel_std("noise_std", noise_std, self.num_measurements, x.dtype)
        noise = torch.cat((noise, torch.zeros(self.frame_dim, dtype=x.dtype)))
        var = x.var(0) + noise.repeat(self.num_steps) ** 2
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(var.sqrt().clamp_min(1e-9 * (1 + x.abs().amax(0))))

    def forward(self, frame_poses: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
        x = (self.features(frame_poses, gamma) - self.in_mean) / self.in_std
        return self.center + self.half_width * self.net(x)

    def starts(self, frame_poses: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
        """(..., 1, n_xi) the prediction as the estimator's ``initial_xi`` (detached)."""
        with torch.no_grad():
            return self(frame_poses, gamma).unsqueeze(-2)


def _channel_std(name: str, std, n: int, dtype) -> torch.Tensor:
    """``std`` (a number, or ``n`` of them) as an (n,) tensor of finite numbers >= 0."""
    t = numbers_tensor(name, std, dtype)
    if t.numel() not in (1, n) or t.ndim > 1:
        raise ValueError(f"{name} must be a number or {n} numbers (one per reading channel), "
                         f"got shape {tuple(t.shape)}")
    t = t.reshape(-1).expand(n)
    if not bool((torch.isfinite(t) & (t >= 0)).all()):
        raise ValueError(f"{name} must be finite and >= 0, got {t.tolist()}")
    return t


def _check_training_set(prefix: str, init, frame_poses, gamma, xi):
    """(N, T, d), (N, T, n), (N, n_xi) tensors for ``init``, or an error naming them."""
    frame_poses, gamma, xi = as_tensor(frame_poses), as_tensor(gamma), as_tensor(xi)
    check_float_tensor(prefix + "xi", xi, last_dims=(init.num_parameters,))
    check_float_tensor(prefix + "frame_poses", frame_poses,
                       last_dims=(init.num_steps, init.frame_dim))
    check_float_tensor(prefix + "gamma", gamma,
                       last_dims=(init.num_steps, init.num_measurements))
    if xi.ndim != 2 or frame_poses.ndim != 3 or gamma.ndim != 3:
        raise ValueError(f"{prefix}frame_poses, gamma and xi must have shapes (N, T, d), "
                         f"(N, T, n) and (N, n_xi), got {tuple(frame_poses.shape)}, "
                         f"{tuple(gamma.shape)} and {tuple(xi.shape)}")
    n = xi.shape[0]
    if frame_poses.shape[0] != n or gamma.shape[0] != n:
        raise ValueError(f"{prefix}frame_poses, gamma and xi must hold the same number of "
                         f"problems, got {frame_poses.shape[0]}, {gamma.shape[0]}, {n}")
    return frame_poses, gamma, xi


def train_initializer(init: LearnedInitializer, frame_poses: torch.Tensor, gamma: torch.Tensor,
                      xi: torch.Tensor, *, epochs: int = 200, batch_size: int = 128,
                      lr: float = 3e-3, weight_decay: float = 1e-5, noise_std=0.0,
                      validation=None, generator: torch.Generator | None = None,
                      progress: bool = False) -> dict:
    """Fit ``init`` to (N, T, d) frame poses, (N, T, n) noise-free readings and (N, n_xi)
    truths by Adam on the squared error in units of the prior's half-width, with a cosine
    learning-rate decay. Each epoch draws fresh reading noise of ``noise_std`` (a float or
    per channel), the noise the estimator will see.

    Args:
        validation: optional ``(frame_poses, gamma, xi)`` (already noisy); the weights of
            the epoch with the lowest validation error are kept.

    Returns ``{"train": [...], "validation": [...]}``, the losses per epoch.
    """
    check_int("epochs", epochs, 1)
    check_int("batch_size", batch_size, 1)
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr must be finite and > 0, got {lr}")
    frame_poses, gamma, xi = _check_training_set("", init, frame_poses, gamma, xi)
    n = xi.shape[0]
    if n < 2:
        raise ValueError(f"xi: train_initializer needs at least 2 problems, got {n}")
    if validation is not None:
        if not isinstance(validation, (tuple, list)) or len(validation) != 3:
            raise ValueError("validation must be a tuple (frame_poses, gamma, xi)")
        validation = _check_training_set("validation ", init, *validation)
    noise_std = _channel_std("noise_std", noise_std, init.num_measurements, gamma.dtype)
    init.fit_normalization(frame_poses, gamma, noise_std)
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    opt = torch.optim.AdamW(init.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs, eta_min=lr * 1e-2)
    std = noise_std  # (n,), broadcast over (N, T, n)
    history = {"train": [], "validation": []}
    best, best_state = math.inf, None
    it = range(epochs)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="initialiser epochs", leave=False)

    def loss_of(fp, g, x):
        return (((init(fp, g) - x) / init.half_width) ** 2).sum(-1).mean()

    for _ in it:
        perm = torch.randperm(n, generator=gen)
        noisy = gamma + std * torch.randn(gamma.shape, generator=gen, dtype=gamma.dtype)
        total = 0.0
        for b in range(0, n, batch_size):
            idx = perm[b:b + batch_size]
            opt.zero_grad()
            loss = loss_of(frame_poses[idx], noisy[idx], xi[idx])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        sched.step()
        history["train"].append(total / n)
        if validation is not None:
            with torch.no_grad():
                v = float(loss_of(*validation))
            history["validation"].append(v)
            if v < best:
                best = v
                best_state = {k: t.clone() for k, t in init.state_dict().items()}
    if best_state is not None:
        init.load_state_dict(best_state)
    return history


class DiagonalWhitener(nn.Module):
    """``W = diag(exp(-log_std))``, the whitener of independent readings with standard
    deviations ``exp(log_std)`` (any ``log_std`` gives a valid one)."""

    def forward(self, log_std: torch.Tensor) -> torch.Tensor:
        return torch.diag_embed(torch.exp(-log_std))

    def right_inverse(self, W: torch.Tensor) -> torch.Tensor:
        off = W - torch.diag_embed(torch.diagonal(W))
        if bool((off != 0).any()) or not bool((torch.diagonal(W) > 0).all()):
            raise ValueError("the whitener must be diagonal with a positive diagonal")
        return -torch.log(torch.diagonal(W))


def learnable_noise(model: nn.Module, std=None) -> nn.Module:
    """Make a :class:`~torchgpe.estimation.ContactModel`'s reading standard deviations
    learnable (in place; returns ``model``): its whitener becomes
    :class:`DiagonalWhitener` of a learnable (n,) ``log_std``, starting from ``std`` (a
    float or (n,); default: the model's diagonal covariance, or 1 without one).

    Only the ratios against the penalties ``k1`` and ``k2`` (and between channels) change
    the optimum ``xi*``.
    """
    if parametrize.is_parametrized(model, "whitener"):
        raise ValueError("the model's whitener is already learnable")
    n = int(model.num_measurements)
    W = model.whitener
    dtype = model.dtype
    if std is not None:
        std = _channel_std("std", std, n, dtype)
        if not bool((std > 0).all()):
            raise ValueError(f"std must be finite and > 0, got {std.tolist()}")
        W = torch.diag_embed(1.0 / std)
    elif W is None:
        W = torch.eye(n, dtype=dtype)
    elif bool((W - torch.diag_embed(torch.diagonal(W)) != 0).any()):
        raise ValueError("the model's covariance is not diagonal: pass std")
    del model._buffers["whitener"]
    model.whitener = nn.Parameter(W.detach().clone().to(dtype))
    parametrize.register_parametrization(model, "whitener", DiagonalWhitener())
    model.whitens_noise = True  # (the learned standard deviations are the noise's)
    return model

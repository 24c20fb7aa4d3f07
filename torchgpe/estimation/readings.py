"""Readings made by the model itself: touches placed at contact, forces, sensor readings.

:func:`simulate_readings` is the forward problem of the estimators: for a known ``xi`` and
the holding frame's poses it finds the contacts, puts forces in their friction cones and
returns what the sensor reads. It is how a user checks a model of their own (estimate
noise-free readings back to ``xi``) before any hardware or simulator is involved.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from .._validation import as_tensor, check_float_tensor

__all__ = ["SimulatedReadings", "simulate_readings"]


class SimulatedReadings(NamedTuple):
    """Readings of a model at a known ``xi``, shaped ``batch (..., T, ...)``.

    Attributes:
        gamma: (..., T, n) readings ``P f`` (plus the noise asked for), zero at a step
            without contact.
        frame_poses: (..., T, d) the holding frame's data: as given, or moved along the
            approach to the first contact.
        forces: (..., T, 3m) the contact forces ``[f_n, f_t1, f_t2]`` per pair.
        contacts: (..., T, m) bool, the pairs in contact (gap at most ``contact_gap``).
        gaps: (..., T, m) every pair's gap ``sigma - 1``.
    """

    gamma: torch.Tensor
    frame_poses: torch.Tensor
    forces: torch.Tensor
    contacts: torch.Tensor
    gaps: torch.Tensor


def _moved(frame_poses, direction, s):
    out = frame_poses.clone()
    out[..., :3] = frame_poses[..., :3] + s.unsqueeze(-1) * direction
    return out


@torch.no_grad()
def _guarded_move(model, xi, frame_poses, direction, travel: float):
    """Each step moved along ``direction`` to where its smallest gap is 0 (a guarded
    move) by conservative advancement (:func:`_first_contact`), which cannot step over a
    body however thin; ``hit (..., T)`` says where one was found within ``travel``."""
    lead = frame_poses.shape[:-1]
    start = model.gaps(xi, frame_poses).amin(-1)
    if bool((start <= 0).any()):
        raise ValueError("frame_poses already penetrate the environment at some step: "
                         "start the approach outside it")
    B = 1
    for d in lead:
        B *= d
    xi_b = xi.unsqueeze(-2).expand(lead + xi.shape[-1:]).reshape(B, -1)
    s, hit = _first_contact(model, xi_b, frame_poses.reshape(B, -1),
                            direction.reshape(B, 3), travel)[:2]
    return _moved(frame_poses, direction, s.reshape(lead)), hit.reshape(lead)


@torch.no_grad()
def _first_contact(model, xi, frames, direction, travel: float,
                   iterations: int = 60, gap_tol: float = 1e-10):
    """The guarded moves' stops: ``s (B,)`` along ``direction`` (B, 3) from ``frames``
    (B, 7) to the first touch at ``xi`` (B, n), ``hit (B,)``, the touching pair (B,),
    every pair's contact point and normal there (B, m, 3), and whether every growth
    distance of the last evaluation converged (B,).

    Conservative advancement: along a straight move a pair's ``sigma`` is the gauge of the
    bodies' Minkowski difference at an affine function of ``s``, so it is convex in ``s``,
    and each pair's Newton step from the left stops at or before its own first root. The
    smallest step over the pairs therefore never passes the first touch, and converges to
    it quadratically; a pair whose ``sigma`` does not fall never touches further on."""
    B = frames.shape[0]
    X0 = model._object_poses(xi, frames.unsqueeze(-2))  # (B, 1, 7)
    dX = torch.cat((direction, torch.zeros(B, 4, dtype=frames.dtype)), -1)[:, None, None, :]
    s = torch.zeros(B, dtype=frames.dtype)
    live = torch.ones(B, dtype=torch.bool)
    hit = torch.zeros(B, dtype=torch.bool)
    pair = torch.zeros(B, dtype=torch.int64)
    m = model.num_contacts
    point = torch.zeros(B, m, 3, dtype=frames.dtype)
    normal = torch.zeros(B, m, 3, dtype=frames.dtype)
    ok = torch.ones(B, dtype=torch.bool)
    scale = float(X0[..., :3].detach().abs().max()) + travel if B else travel
    resolution = 16 * torch.finfo(frames.dtype).eps * scale
    for _ in range(iterations):
        X = X0.clone()
        X[..., :3] = X0[..., :3] + s[:, None, None] * direction[:, None, :]
        feats, d_sigma, _, _ = model._features_tangent(X, dX)
        g = feats.sigma.reshape(B, -1) - 1.0  # (B, m)
        dg = d_sigma.reshape(B, -1)
        ok = torch.where(live, feats.converged.reshape(B, -1).all(-1), ok)
        gmin, k = g.min(-1)
        steps = torch.where(dg < 0, -g / torch.where(dg < 0, dg, -torch.ones_like(dg)),
                            torch.full_like(g, math.inf))
        step = steps.min(-1).values
        # at the touch: the gap is below gap_tol, or the step below the poses' rounding
        touch = live & ((gmin <= gap_tol) | (step <= resolution))
        hit = hit | touch
        pair = torch.where(touch, k, pair)
        point = torch.where(touch[:, None, None], feats.point.reshape(B, m, 3), point)
        normal = torch.where(touch[:, None, None], feats.normal.reshape(B, m, 3), normal)
        live = live & ~touch & torch.isfinite(step) & (s + step <= travel)
        if not bool(live.any()):
            break
        s = torch.where(live, s + step, s)
    # a move that touches nothing: any unit normal (its reading is zero, its force none)
    normal = torch.where(hit[:, None, None], normal, direction[:, None, :].expand(B, m, 3))
    return torch.where(hit, s, torch.zeros_like(s)), hit, pair, point, normal, ok


def simulate_readings(model, xi, frame_poses, forces=None, noise_std=0.0, generator=None, *,
                      approach=None, travel: float = 0.05, contact_gap: float = 1e-6,
                      force_range=(1.0, 5.0), friction_fraction: float = 0.8
                      ) -> SimulatedReadings:
    """Readings of ``model`` at ``xi``: the contacts at each step, forces on them and the
    sensor's reading of those forces.

    Args:
        model: a :class:`~torchgpe.estimation.ContactModel`.
        xi: (..., n_xi) the true parameters.
        frame_poses: (..., T, d) the holding frame's data per step (poses for d = 7).
        forces: optional (..., T, 3m) forces ``[f_n, f_t1, f_t2]`` per pair, used as given.
            Default: on every pair in contact, a normal force uniform in ``force_range``
            (N) and a tangential one uniform in the disc of ``friction_fraction`` times
            the friction cone; none elsewhere.
        noise_std: the readings' noise, a number or (n,) standard deviations (Gaussian).
        generator: a ``torch.Generator`` for the forces and the noise.
        approach: optional (3,) or (..., T, 3) world direction: each step is first moved
            along it, up to ``travel`` (m), to its first contact (a guarded move), so that
            the touch sits at gap 0 as a real one does; the moved poses are returned.
            A step that meets nothing within ``travel`` stays where it was and reads zero.
            Needs poses (d = 7).
        contact_gap: the gap at or below which a pair counts as in contact.

    Returns:
        :class:`SimulatedReadings`.
    """
    from .model import ContactModel

    if not isinstance(model, ContactModel):
        raise TypeError(f"model must be a ContactModel, got {type(model).__name__}")
    xi, frame_poses = model.check_pose_data(xi, frame_poses)
    for name, v in (("travel", travel), ("contact_gap", contact_gap)):
        if not (isinstance(v, (int, float)) and 0 < v < float("inf")):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    if not (isinstance(friction_fraction, (int, float)) and 0 <= friction_fraction < 1):
        raise ValueError(f"friction_fraction must be in [0, 1), got {friction_fraction!r}")
    try:
        f_lo, f_hi = (float(v) for v in force_range)
    except (TypeError, ValueError):
        raise ValueError(f"force_range must be a (low, high) pair of numbers, got "
                         f"{force_range!r}") from None
    if not (0 < f_lo <= f_hi < float("inf")):
        raise ValueError(f"force_range must have 0 < low <= high, got {force_range!r}")
    std = as_tensor(noise_std)
    std = torch.as_tensor(std, dtype=model.dtype)
    if std.ndim > 1 or (std.ndim == 1 and std.shape[0] != model.num_measurements) or not bool(
            (torch.isfinite(std) & (std >= 0)).all()):
        raise ValueError(f"noise_std must be a number or {model.num_measurements} "
                         f"standard deviations >= 0, got {std.tolist()}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
    lead = torch.broadcast_shapes(xi.shape[:-1], frame_poses.shape[:-2])
    T, m = frame_poses.shape[-2], model.num_contacts
    frame_poses = frame_poses.detach().expand(lead + frame_poses.shape[-2:])
    xi = xi.detach()
    hit = torch.ones(lead + (T,), dtype=torch.bool)
    if approach is not None:
        if model.sensor.frame_dim != 7:
            raise ValueError("approach moves poses: the sensor's frames are not poses "
                             f"(frame_dim {model.sensor.frame_dim})")
        a = as_tensor(approach)
        check_float_tensor("approach", a, last_dims=(3,))
        a = a.to(model.dtype)
        norm = a.norm(dim=-1, keepdim=True)
        if not bool((norm > 0).all()):
            raise ValueError("approach must be a non-zero direction")
        try:
            a = (a / norm).expand(lead + (T, 3))
        except RuntimeError:
            raise ValueError(f"approach of shape {tuple(a.shape)} does not broadcast to "
                             f"{tuple(lead + (T, 3))}") from None
        frame_poses, hit = _guarded_move(model, xi, frame_poses, a, float(travel))
    with torch.no_grad():
        feats = model.contacts(xi, frame_poses)
        gaps = feats.gap.reshape(lead + (T, m))
        normal = feats.normal.reshape(lead + (T, m, 3))
        point = feats.point.reshape(lead + (T, m, 3))
        contacts = (gaps <= contact_gap) & hit.unsqueeze(-1)
        if forces is None:
            shape = lead + (T, m)
            u = torch.rand(shape + (3,), generator=generator, dtype=model.dtype)
            fn = f_lo + (f_hi - f_lo) * u[..., 0]
            mu = model.force_layer.friction.to(model.dtype)
            radius = friction_fraction * mu * fn * u[..., 1].sqrt()
            angle = 2 * torch.pi * u[..., 2]
            f = torch.stack((fn, radius * torch.cos(angle), radius * torch.sin(angle)), -1)
            forces = (f * contacts.unsqueeze(-1)).flatten(-2)
        else:
            forces = as_tensor(forces)
            check_float_tensor("forces", forces, last_dims=(3 * m,), min_ndim=2)
            try:
                forces = forces.detach().to(model.dtype).expand(lead + (T, 3 * m))
            except RuntimeError:
                raise ValueError(f"forces of shape {tuple(forces.shape)} does not broadcast "
                                 f"to {tuple(lead + (T, 3 * m))}") from None
        P = model.sensor(point, -normal, frame_poses)  # (..., T, n, 3m)
        gamma = (P @ forces.unsqueeze(-1)).squeeze(-1)
        if bool((std > 0).any()):
            noise = torch.randn(gamma.shape, generator=generator, dtype=model.dtype)
            gamma = gamma + noise * std
    return SimulatedReadings(gamma, frame_poses, forces, contacts, gaps)

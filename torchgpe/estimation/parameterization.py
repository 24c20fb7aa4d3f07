"""Parameterizations ``xi -> object pose`` of the uncertain pose.

An estimator takes any ``nn.Module`` or callable mapping ``xi (..., n_xi)`` to an object pose
``(..., 7)`` *in the frame it is attached to* (for a grasp: the gripper frame). The object's
world pose at step ``t`` is then ``pose_compose(frame_pose[t], parameterization(xi))``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from torch import nn

from .._validation import as_tensor, check_float_tensor, check_quaternions
from ..geometry.pose import pose_apply, pose_compose, pose_compose_tangent

__all__ = ["PoseBasis", "PoseOffset", "PlanarGraspOffset"]

# below this rotation angle (rad) the exponential map's coefficients take their Taylor
# series (exact to rounding in float64 and float32)
_SMALL_ANGLE = 1e-3


def _exp_terms(w: torch.Tensor, derivative: bool = False):
    """``c = cos(theta/2)``, ``s = sin(theta/2)/theta`` and, with ``derivative``,
    ``c2 = (ds/dtheta)/theta`` (...,), ``theta = |w|``: finite, with finite derivatives,
    at ``w = 0`` (their Taylor series below ``_SMALL_ANGLE``)."""
    theta2 = (w * w).sum(-1)
    small = theta2 < _SMALL_ANGLE ** 2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    half = 0.5 * theta
    c = torch.where(small, 1 - theta2 / 8 + theta2 * theta2 / 384, torch.cos(half))
    s = torch.where(small, 0.5 - theta2 / 48 + theta2 * theta2 / 3840, torch.sin(half) / theta)
    if not derivative:
        return c, s, None
    c2_big = (half * torch.cos(half) - torch.sin(half)) / (theta * theta2.where(~small, 1))
    return c, s, torch.where(small, -1 / 24 + theta2 / 960, c2_big)


def exp_quaternion(w: torch.Tensor) -> torch.Tensor:
    """The unit quaternion (..., 4) (w-x-y-z) of the rotation vector ``w (..., 3)``."""
    c, s, _ = _exp_terms(w)
    return torch.cat((c.unsqueeze(-1), s.unsqueeze(-1) * w), -1)


@runtime_checkable
class PoseBasis(Protocol):
    """A parameterization that is an affine pose basis: the capability the compiled
    estimate reads (:mod:`torchgpe.backend`).

    ``pose_basis()`` returns ``(nominal (7,), basis (6, n))`` such that the
    parameterization maps ``xi (..., n)`` to ``nominal ∘ Trans(t) ∘ Rot(exp(w))`` with
    ``[t; w] = basis @ xi``: what :class:`PoseOffset` computes, and what the compiled
    Levenberg-Marquardt loop evaluates in C.
    """

    def pose_basis(self) -> tuple[torch.Tensor, torch.Tensor]: ...


class PoseOffset(nn.Module):
    r"""An offset of up to 6 DoF about a nominal pose: ``xi (..., n) -> (..., 7)``.

    ``[t; w] = basis @ xi`` (``t`` a translation, ``w`` a rotation vector, both in the
    nominal's frame), and the pose in the holding frame is::

        nominal ∘ Trans(t) ∘ Rot(exp(w))

    :meth:`full` is the 6-DoF offset (``basis = I``, ``xi = (t, w)``); :meth:`planar` the
    3-DoF grasp offset of a parallel gripper (:class:`PlanarGraspOffset`). Both run on the
    compiled path.

    Args:
        nominal: (7,) nominal pose in the holding frame (``xi = 0``).
        basis: (6, n) with ``1 <= n <= 6`` and full column rank: column ``a`` is the twist
            ``[t; w]`` (metres; radians) of ``xi[a]``.

    Call with ``xi (..., n)``; returns ``(..., 7)`` poses.
    """

    def __init__(self, nominal: torch.Tensor, basis: torch.Tensor):
        super().__init__()
        nominal, basis = as_tensor(nominal), as_tensor(basis)
        check_float_tensor("nominal", nominal, last_dims=(7,))
        if nominal.ndim != 1:
            raise ValueError(f"nominal must have shape (7,), got {tuple(nominal.shape)}")
        if not bool(torch.isfinite(nominal).all()):
            raise ValueError(f"nominal must be finite, got {nominal.tolist()}")
        check_quaternions("nominal", nominal)
        check_float_tensor("basis", basis)
        if basis.ndim != 2 or basis.shape[0] != 6 or not 1 <= basis.shape[1] <= 6:
            raise ValueError(f"basis must have shape (6, n) with 1 <= n <= 6, got "
                             f"{tuple(basis.shape)}")
        if not bool(torch.isfinite(basis).all()):
            raise ValueError("basis must be finite")
        n = basis.shape[1]
        rank = int(torch.linalg.matrix_rank(basis.detach().to(torch.float64)))
        if rank < n:
            raise ValueError(f"basis must have full column rank: its {n} columns span only "
                             f"{rank} dimensions (xi would not be identifiable)")
        self.register_buffer("nominal", nominal.detach().clone())
        self.register_buffer("basis", basis.detach().clone().to(nominal.dtype))
        self.num_parameters = n

    @classmethod
    def full(cls, nominal: torch.Tensor) -> "PoseOffset":
        """The 6-DoF offset ``xi = (t_x, t_y, t_z, w_x, w_y, w_z)``."""
        nominal = as_tensor(nominal)
        check_float_tensor("nominal", nominal, last_dims=(7,))
        return cls(nominal, torch.eye(6, dtype=nominal.dtype))

    @classmethod
    def planar(cls, nominal: torch.Tensor, closing_axis: int = 1) -> "PlanarGraspOffset":
        """The 3-DoF grasp offset of a parallel gripper (:class:`PlanarGraspOffset`)."""
        return PlanarGraspOffset(nominal, closing_axis)

    def pose_basis(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(nominal (7,), basis (6, n))``: this offset as an affine pose basis
        (:class:`PoseBasis`)."""
        return self.nominal, self.basis

    def _offset(self, xi: torch.Tensor) -> torch.Tensor:
        tw = xi @ self.basis.to(xi.dtype).T
        return torch.cat((tw[..., :3], exp_quaternion(tw[..., 3:])), -1)

    def forward(self, xi: torch.Tensor) -> torch.Tensor:
        check_float_tensor("xi", xi, last_dims=(self.num_parameters,))
        offset = self._offset(xi)
        return pose_compose(self.nominal.to(xi.dtype).expand(offset.shape), offset)

    def linearize(self, xi: torch.Tensor):
        """The poses (..., 7) and their derivatives (..., n, 7), row ``a`` along ``xi[a]``.

        Closed form (values only), for the estimator's lean Jacobian: with ``theta = |w|``
        and ``s = sin(theta/2)/theta``, ``d q / d w = [-s w^T / 2; s I + s' w w^T / theta]``.
        """
        check_float_tensor("xi", xi, last_dims=(self.num_parameters,))
        xi = xi.detach()
        B = self.basis.to(xi.dtype)
        tw = xi @ B.T
        w = tw[..., 3:]
        c, s, c2 = _exp_terms(w, derivative=True)
        offset = torch.cat((tw[..., :3], c.unsqueeze(-1), s.unsqueeze(-1) * w), -1)
        eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
        dqv = s[..., None, None] * eye + c2[..., None, None] * (w.unsqueeze(-1) * w.unsqueeze(-2))
        dq = torch.cat(((-0.5 * s).unsqueeze(-1).unsqueeze(-2) * w.unsqueeze(-2), dqv), -2)
        d_rot = (dq @ B[3:]).transpose(-1, -2)  # (..., n, 4)
        d_offset = torch.cat((B[:3].T.expand(d_rot.shape[:-1] + (3,)), d_rot), -1)
        return pose_compose_tangent(self.nominal.to(xi.dtype).expand(offset.shape), offset,
                                    d_offset)

    @torch.no_grad()
    def reach(self, low: torch.Tensor, high: torch.Tensor, points: torch.Tensor):
        """Balls that hold every object point ``points (k, 3)`` for all ``xi`` in the box
        ``[low, high]``: ``(centres (k, 3), radii (k,))`` in the holding frame. The broad
        phase (:meth:`ContactModel.broad_phase`) reads these.

        From the box's middle, the translation moves a point by at most
        ``sum_a |B_t[:, a]| half_a``, and the rotation turns it by at most
        ``sum_a |B_w[:, a]| half_a`` radians (the exponential map is 1-Lipschitz onto
        SO(3)), a chord of at most that times the point's distance from the origin."""
        low, high = as_tensor(low).to(points), as_tensor(high).to(points)
        mid = 0.5 * (low + high)
        centre = pose_apply(self.forward(mid).unsqueeze(-2), points)
        half = 0.5 * (high - low)
        B = self.basis.to(points)
        move = (B[:3].norm(dim=0) * half).sum()
        turn = (B[3:].norm(dim=0) * half).sum()
        r = points.norm(dim=-1)
        return centre, move + torch.minimum(r * turn, 2 * r)

    def extra_repr(self) -> str:
        return f"num_parameters={self.num_parameters}"


class PlanarGraspOffset(PoseOffset):
    r"""3-DoF grasp offset in a parallel gripper: ``xi = (t_a, t_b, theta)``.

    The fingers close along the gripper axis ``closing_axis`` (default y); the object can
    slide in the finger plane (the two other axes, in increasing index order: x and z for
    the default) and turn about the closing axis. Its pose in the gripper frame is::

        nominal ∘ Trans(t_a e_a + t_b e_b) ∘ Rot(closing_axis, theta)

    the :class:`PoseOffset` with basis ``[e_a, e_b, 0; 0, 0, e_closing]`` (also
    :meth:`PoseOffset.planar`).

    Args:
        nominal: (7,) nominal object pose in the gripper frame (``xi = 0``).
        closing_axis: 0, 1 or 2.

    Call with ``xi (..., 3)`` (metres, metres, radians); returns ``(..., 7)`` poses.
    """

    def __init__(self, nominal: torch.Tensor, closing_axis: int = 1):
        if closing_axis not in (0, 1, 2):
            raise ValueError(f"closing_axis must be 0, 1 or 2, got {closing_axis}")
        nominal = as_tensor(nominal)
        check_float_tensor("nominal", nominal, last_dims=(7,))
        plane_axes = tuple(a for a in range(3) if a != closing_axis)
        basis = torch.zeros(6, 3, dtype=nominal.dtype)
        basis[plane_axes[0], 0] = basis[plane_axes[1], 1] = 1.0
        basis[3 + closing_axis, 2] = 1.0
        super().__init__(nominal, basis)
        self.closing_axis = int(closing_axis)
        self.plane_axes = plane_axes

    @torch.no_grad()
    def reach(self, low: torch.Tensor, high: torch.Tensor, points: torch.Tensor):
        """Balls that hold every object point ``points (k, 3)`` for all ``xi`` in the box
        ``[low, high]``: ``(centres (k, 3), radii (k,))`` in the holding frame. The
        broad phase (:meth:`ContactModel.broad_phase`) reads these.

        A point at distance ``rho`` from the closing axis (through the object origin)
        sweeps an arc of ``rho |theta_hi - theta_lo|``, whose chord from the middle is at
        most half of it; the translation adds half the box's diagonal in the plane."""
        low, high = as_tensor(low).to(points), as_tensor(high).to(points)
        mid = 0.5 * (low + high)
        centre = pose_apply(self.forward(mid).unsqueeze(-2), points)
        half = 0.5 * (high - low)
        a = self.closing_axis
        rho = (points.square().sum(-1) - points[:, a].square()).clamp_min(0).sqrt()
        arc = torch.minimum(rho * half[2], 2 * rho)
        return centre, half[:2].norm() + arc

    def extra_repr(self) -> str:
        return f"closing_axis={self.closing_axis}"

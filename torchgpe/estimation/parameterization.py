"""Parameterizations ``xi -> object pose`` of the uncertain pose.

An estimator takes any ``nn.Module`` or callable mapping ``xi (..., n_xi)`` to an object pose
``(..., 7)`` *in the frame it is attached to* (for a grasp: the gripper frame). The object's
world pose at step ``t`` is then ``pose_compose(frame_pose[t], parameterization(xi))``.
"""

from __future__ import annotations

import torch
from torch import nn

from .._validation import as_tensor, check_float_tensor, scale
from ..geometry.pose import pose_apply, pose_compose, pose_compose_tangent

__all__ = ["PlanarGraspOffset"]


class PlanarGraspOffset(nn.Module):
    r"""3-DoF grasp offset in a parallel gripper: ``xi = (t_a, t_b, theta)``.

    The fingers close along the gripper axis ``closing_axis`` (default y); the object can
    slide in the finger plane (the two other axes, in increasing index order: x and z for
    the default) and turn about the closing axis. Its pose in the gripper frame is::

        nominal ∘ Trans(t_a e_a + t_b e_b) ∘ Rot(closing_axis, theta)

    Args:
        nominal: (7,) nominal object pose in the gripper frame (``xi = 0``).
        closing_axis: 0, 1 or 2.

    Call with ``xi (..., 3)`` (metres, metres, radians); returns ``(..., 7)`` poses.
    """

    num_parameters = 3

    def __init__(self, nominal: torch.Tensor, closing_axis: int = 1):
        super().__init__()
        nominal = as_tensor(nominal)
        check_float_tensor("nominal", nominal, last_dims=(7,))
        if nominal.ndim != 1:
            raise ValueError(f"nominal must have shape (7,), got {tuple(nominal.shape)}")
        if closing_axis not in (0, 1, 2):
            raise ValueError(f"closing_axis must be 0, 1 or 2, got {closing_axis}")
        self.register_buffer("nominal", nominal.detach().clone())
        self.closing_axis = int(closing_axis)
        self.plane_axes = tuple(a for a in range(3) if a != closing_axis)

    def forward(self, xi: torch.Tensor) -> torch.Tensor:
        check_float_tensor("xi", xi, last_dims=(3,))
        zero = torch.zeros_like(xi[..., 0])
        t = [zero, zero, zero]
        t[self.plane_axes[0]], t[self.plane_axes[1]] = xi[..., 0], xi[..., 1]
        half = scale(xi[..., 2], 0.5)
        q = [torch.cos(half), zero, zero, zero]
        q[1 + self.closing_axis] = torch.sin(half)
        offset = torch.stack(t + q, dim=-1)
        return pose_compose(self.nominal.to(xi.dtype).expand(offset.shape), offset)

    def linearize(self, xi: torch.Tensor):
        """The poses (..., 7) and their derivatives (..., 3, 7), row ``a`` along ``xi[a]``.

        Closed form (values only), for the estimator's lean Jacobian.
        """
        check_float_tensor("xi", xi, last_dims=(3,))
        xi = xi.detach()
        zero = torch.zeros_like(xi[..., 0])
        t = [zero, zero, zero]
        t[self.plane_axes[0]], t[self.plane_axes[1]] = xi[..., 0], xi[..., 1]
        half = 0.5 * xi[..., 2]
        c, s = torch.cos(half), torch.sin(half)
        q = [c, zero, zero, zero]
        q[1 + self.closing_axis] = s
        offset = torch.stack(t + q, dim=-1)
        d_offset = xi.new_zeros(xi.shape[:-1] + (3, 7))
        d_offset[..., 0, self.plane_axes[0]] = 1.0
        d_offset[..., 1, self.plane_axes[1]] = 1.0
        d_offset[..., 2, 3] = -0.5 * s
        d_offset[..., 2, 4 + self.closing_axis] = 0.5 * c
        return pose_compose_tangent(self.nominal.to(xi.dtype).expand(offset.shape), offset,
                                    d_offset)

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

"""Measurement models: contact features -> the matrices ``P_k`` of predicted readings."""

from __future__ import annotations

import torch
from torch import nn

from .._validation import check_float_tensor
from ..forces.maps import wrench_map
from ..geometry.pose import pose_compose

__all__ = ["WristForceTorqueSensor"]


class WristForceTorqueSensor(nn.Module):
    """A 6-axis force/torque sensor rigidly attached to the frame that holds the object.

    Its pose at each step is ``pose_compose(frame_pose, offset)``; readings follow MuJoCo's
    sign (:func:`torchgpe.forces.wrench_map`): force rows, then torque rows, in the sensor
    frame.

    Args:
        offset: (7,) sensor pose in the holding frame; default identity.
    """

    num_measurements = 6

    def __init__(self, offset: torch.Tensor | None = None):
        super().__init__()
        if offset is not None:
            check_float_tensor("offset", offset, last_dims=(7,))
            if offset.ndim != 1:
                raise ValueError(f"offset must have shape (7,), got {tuple(offset.shape)}")
            offset = offset.detach().clone()
        self.register_buffer("offset", offset)

    def sensor_pose(self, frame_pose: torch.Tensor) -> torch.Tensor:
        if self.offset is None:
            return frame_pose
        return pose_compose(frame_pose, self.offset.to(frame_pose.dtype).expand(frame_pose.shape))

    def forward(self, point: torch.Tensor, force_normal: torch.Tensor,
                frame_pose: torch.Tensor) -> torch.Tensor:
        """``P`` (..., 6, 3m) from points and normals (..., m, 3), frame poses (..., 7)."""
        s = self.sensor_pose(frame_pose).unsqueeze(-2)  # (..., 1, 7)
        Pk = wrench_map(point, force_normal, s.expand(point.shape[:-1] + (7,)))  # (..., m, 6, 3)
        return Pk.transpose(-3, -2).reshape(Pk.shape[:-3] + (6, 3 * Pk.shape[-3]))

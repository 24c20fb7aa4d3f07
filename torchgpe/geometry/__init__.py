"""Geometry: convex bodies from a prescribed support function, and SE(3) poses."""

from .decomposition import convex_decomposition
from .learnable import ExponentAbove, ScaledAboutCenter, learnable_geometry, learned_scale
from .pose import (axis_angle_to_quaternion, identity_pose, pose_apply, pose_compose,
                   pose_inverse, quaternion_multiply, quaternion_to_matrix, random_quaternion)
from .support_geometry import SupportCompound, SupportGeometry, fibonacci_sphere

__all__ = [
    "SupportGeometry",
    "SupportCompound",
    "fibonacci_sphere",
    "convex_decomposition",
    "learnable_geometry",
    "learned_scale",
    "ScaledAboutCenter",
    "ExponentAbove",
    "quaternion_to_matrix",
    "quaternion_multiply",
    "axis_angle_to_quaternion",
    "pose_apply",
    "pose_compose",
    "pose_inverse",
    "random_quaternion",
    "identity_pose",
]

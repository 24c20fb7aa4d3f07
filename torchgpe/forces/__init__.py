"""Contact forces: measurement maps and the differentiable low-level problem (eq. 10)."""

from .layer import ContactForceLayer, ForceSolveError, ForceSolveInfo
from .maps import contact_frame, joint_torque_map, wrench_map
from .robots import panda_urdf, serial_chain_from_urdf

__all__ = ["ContactForceLayer", "ForceSolveError", "ForceSolveInfo", "contact_frame",
           "wrench_map", "joint_torque_map", "panda_urdf",
           "serial_chain_from_urdf"]

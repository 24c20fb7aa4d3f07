"""Contact forces: measurement maps and the differentiable low-level problem (eq. 10)."""

from .layer import ContactForceLayer, ForceSolveError, ForceSolveInfo
from .maps import contact_frame, wrench_map

__all__ = ["ContactForceLayer", "ForceSolveError", "ForceSolveInfo", "contact_frame",
           "wrench_map"]

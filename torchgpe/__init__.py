"""torchgpe: differentiable contact features and uncertain-pose estimation during contact.

Data flow: ``geometry`` (support-function bodies) -> ``contact`` (growth distance) ->
``forces`` (measurement maps, the contact-force layer) -> ``estimation`` (the bi-level
estimator and its particle-filter baseline) -> ``applications`` (tracking, contact
localisation, learning through the estimator). ``backend`` chooses between the compiled
kernels and the PyTorch path; ``datasets`` makes MuJoCo touches.
"""

from importlib.metadata import PackageNotFoundError, version

from ._status import SolverStatus
from .contact import GrowthDistance, GrowthDistanceResult, growth_distance
from .estimation import (ContactModel, EstimationResult, GaussNewtonEstimator,
                         JointTorqueSensor, ParticleFilterEstimator, PlanarGraspOffset,
                         PoseOffset, PriorTerm, WristForceTorqueSensor, make_estimator, offset_prior,
                         simulate_readings, uniform_prior)
from .forces import ContactForceLayer, ForceSolveError, contact_frame, wrench_map
from .geometry import (SupportCompound, SupportGeometry, axis_angle_to_quaternion,
                       identity_pose, pose_apply, pose_compose, quaternion_to_matrix,
                       random_quaternion)

try:
    __version__ = version("torchgpe")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

__all__ = [
    "SupportGeometry",
    "SupportCompound",
    "growth_distance",
    "GrowthDistance",
    "GrowthDistanceResult",
    "ContactForceLayer",
    "ForceSolveError",
    "contact_frame",
    "wrench_map",
    "ContactModel",
    "PoseOffset",
    "PlanarGraspOffset",
    "PriorTerm",
    "WristForceTorqueSensor",
    "JointTorqueSensor",
    "GaussNewtonEstimator",
    "ParticleFilterEstimator",
    "EstimationResult",
    "make_estimator",
    "uniform_prior",
    "offset_prior",
    "simulate_readings",
    "quaternion_to_matrix",
    "axis_angle_to_quaternion",
    "pose_apply",
    "pose_compose",
    "random_quaternion",
    "identity_pose",
    "SolverStatus",
    "__version__",
]

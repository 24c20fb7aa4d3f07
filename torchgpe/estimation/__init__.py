"""Uncertain-pose estimation (paper Sec. IV): parameterizations, sensors, the model, the
estimators and their uncertainty.

Data flow: a parameterization ``xi -> object pose`` and a measurement model (a
:class:`Sensor`) make a :class:`ContactModel` (residuals of eq. 11, through
``growth_distance`` and ``ContactForceLayer``), which :class:`GaussNewtonEstimator` or the
:class:`ParticleFilterEstimator` baseline minimises over ``xi``; both return an
:class:`EstimationResult`.

Modules: ``parameterization``, ``sensors``, ``model``, ``readings`` (simulated readings),
``terms`` (extra cost terms), ``priors``, ``derivatives`` (Jacobians and the implicit
derivative of ``xi*``), ``gauss_newton``, ``particle_filter``, ``result``, ``fit`` (the fit and no-contact
tests), ``uncertainty`` and ``estimator`` (:func:`make_estimator`). Tracking, contact localisation and learning are
in :mod:`torchgpe.applications`.
"""

from .derivatives import cost_gradient, cost_hessian, implicit_estimate, model_jacobian
from .estimator import make_estimator
from .fit import FitTest
from .gauss_newton import GaussNewtonEstimator
from .model import DEFAULT_HORIZON, ContactModel, ModelOutput, contact_activity
from .parameterization import PlanarGraspOffset, PoseBasis, PoseOffset
from .particle_filter import ParticleFilterEstimator
from .priors import offset_prior, uniform_prior
from .readings import SimulatedReadings, simulate_readings
from .result import EstimationResult
from .sensors import (JointTorqueSensor, LinkContactJointTorqueSensor, Sensor,
                      WrenchReadout, WristForceTorqueSensor)
from .terms import PriorTerm
from .uncertainty import (CovarianceCalibration, calibrate_covariance, chi2_quantile, coverage,
                          mahalanobis2)

__all__ = ["PoseOffset", "PlanarGraspOffset", "PoseBasis", "Sensor", "WrenchReadout",
           "WristForceTorqueSensor",
           "JointTorqueSensor", "LinkContactJointTorqueSensor", "ContactModel",
           "ModelOutput", "DEFAULT_HORIZON", "contact_activity", "simulate_readings",
           "SimulatedReadings",
           "FitTest",
           "offset_prior", "uniform_prior",
           "GaussNewtonEstimator", "ParticleFilterEstimator", "EstimationResult",
           "make_estimator", "model_jacobian", "cost_gradient",
           "cost_hessian", "implicit_estimate", "PriorTerm", "CovarianceCalibration",
           "calibrate_covariance", "coverage", "mahalanobis2", "chi2_quantile"]

# the applications' names, importable from here as well (they live in torchgpe.applications,
# which imports this package, so they load on first use)
_APPLICATIONS = ("ContactParticleFilter", "ContactPointEstimate", "fit_planar_pose_to_points",
                 "GaussNewtonTracker", "ParticleFilterTracker", "whitened_model",
                 "LearnedInitializer", "train_initializer", "learnable_noise",
                 "DiagonalWhitener", "plan_next_touch", "TouchPlan", "gaussian_belief")


def __getattr__(name):
    if name in _APPLICATIONS:
        from .. import applications
        return getattr(applications, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

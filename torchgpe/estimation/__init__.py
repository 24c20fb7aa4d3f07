"""Uncertain-pose estimation (paper Sec. IV): parameterizations, the model, the estimators.

Data flow: a parameterization ``xi -> object pose`` and a measurement model
(:class:`WristForceTorqueSensor`) make a :class:`ContactModel` (residuals of eq. 11, through
``growth_distance`` and ``ContactForceLayer``), which :class:`GaussNewtonEstimator` or the
:class:`ParticleFilterEstimator` baseline minimise over ``xi``.
"""

from .contact_particle_filter import (ContactParticleFilter, ContactPointEstimate,
                                      fit_planar_pose_to_points)
from .estimator import (EstimationResult, GaussNewtonEstimator, cost_gradient, cost_hessian,
                        implicit_estimate, make_estimator, model_jacobian, offset_prior,
                        uniform_prior)
from .learning import DiagonalWhitener, LearnedInitializer, learnable_noise, train_initializer
from .model import ContactModel, ModelOutput, contact_activity
from .parameterization import PlanarGraspOffset, PoseOffset
from .particle_filter import ParticleFilterEstimator
from .readings import SimulatedReadings, simulate_readings
from .sensors import (JointTorqueSensor, LinkContactJointTorqueSensor, Sensor,
                      WristForceTorqueSensor)
from .terms import PriorTerm
from .tracking import GaussNewtonTracker, ParticleFilterTracker, whitened_model
from .uncertainty import (CovarianceCalibration, calibrate_covariance, chi2_quantile, coverage,
                          mahalanobis2)

__all__ = ["PoseOffset", "PlanarGraspOffset", "Sensor", "WristForceTorqueSensor", "JointTorqueSensor",
           "LinkContactJointTorqueSensor", "ContactModel",
           "ModelOutput", "contact_activity", "simulate_readings", "SimulatedReadings",
           "offset_prior",
           "GaussNewtonEstimator", "ParticleFilterEstimator", "EstimationResult",
           "make_estimator", "uniform_prior", "model_jacobian", "cost_gradient",
           "cost_hessian", "implicit_estimate", "PriorTerm", "CovarianceCalibration",
           "calibrate_covariance", "coverage", "mahalanobis2", "chi2_quantile",
           "ContactParticleFilter", "ContactPointEstimate", "fit_planar_pose_to_points",
           "GaussNewtonTracker", "ParticleFilterTracker", "whitened_model",
           "LearnedInitializer", "train_initializer", "learnable_noise", "DiagonalWhitener"]

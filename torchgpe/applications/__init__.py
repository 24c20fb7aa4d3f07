"""Applications built on the estimation core: tracking at sensor rate, external contact
localisation (and its particle-filter baseline), and learning through the estimator.

Data flow: ``geometry`` -> ``contact`` -> ``forces`` -> ``estimation`` -> ``applications``;
nothing in the core imports from here.
"""

from .learning import DiagonalWhitener, LearnedInitializer, learnable_noise, train_initializer
from .localisation import ContactParticleFilter, ContactPointEstimate, fit_planar_pose_to_points
from .tracking import GaussNewtonTracker, ParticleFilterTracker, whitened_model

__all__ = ["GaussNewtonTracker", "ParticleFilterTracker", "whitened_model",
           "ContactParticleFilter", "ContactPointEstimate", "fit_planar_pose_to_points",
           "LearnedInitializer", "train_initializer", "learnable_noise", "DiagonalWhitener"]

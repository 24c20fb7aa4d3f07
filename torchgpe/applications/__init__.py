"""Applications built on the estimation core: tracking at sensor rate, external contact
localisation (and its particle-filter baseline), learning through the estimator, and
active touch (which touch to make next).

Data flow: ``geometry`` -> ``contact`` -> ``forces`` -> ``estimation`` -> ``applications``;
nothing in the core imports from here.
"""

from .active_touch import TouchPlan, gaussian_belief, plan_next_touch
from .learning import DiagonalWhitener, LearnedInitializer, learnable_noise, train_initializer
from .localisation import ContactParticleFilter, ContactPointEstimate, fit_planar_pose_to_points
from .tracking import GaussNewtonTracker, ParticleFilterTracker, whitened_model

__all__ = ["GaussNewtonTracker", "ParticleFilterTracker", "whitened_model",
           "ContactParticleFilter", "ContactPointEstimate", "fit_planar_pose_to_points",
           "LearnedInitializer", "train_initializer", "learnable_noise", "DiagonalWhitener",
           "plan_next_touch", "TouchPlan", "gaussian_belief"]

"""Contact features: growth distance between support-function bodies (eq. 7-9)."""

from .growth_distance import GrowthDistance, GrowthDistanceResult, growth_distance

__all__ = ["GrowthDistance", "GrowthDistanceResult", "growth_distance"]

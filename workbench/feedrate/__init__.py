"""Feedrate planning along a path: kinematic profiles (conservative baseline) and, later, the LP."""

from workbench.feedrate.profile import FeedProfile, curvature_limited

__all__ = ["FeedProfile", "curvature_limited"]

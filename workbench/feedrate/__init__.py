"""Feedrate planning along a path: kinematic profiles (the conservative baseline), the windowed LP (`lp`), the closed loop (`closed_loop`) and the comparison (`compare`)."""

from workbench.feedrate.profile import FeedProfile, curvature_limited

__all__ = ["FeedProfile", "curvature_limited"]

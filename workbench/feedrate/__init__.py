"""Feedrate planning along a path: kinematic profiles (the conservative baseline), the windowed LP (`lp`), the closed loop (`closed_loop`) and the comparison (`compare`)."""

__all__ = ["FeedProfile", "curvature_limited"]


def __getattr__(name):  # imported on first use: `workbench.feedrate.settings` stays light (the CLI's flags)
    if name in __all__:
        from workbench.feedrate import profile

        return getattr(profile, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

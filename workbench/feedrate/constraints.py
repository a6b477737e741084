"""The limits of a feed plan, each defined once (issue 18).

A limit is a bound on a backward difference of a sampled signal: the feed (first difference of
the path position ``p L``), the axis accelerations and jerks (second and third differences of the
desired positions per axis), the path jerk (third difference of ``p L``). :func:`difference`
evaluates any of them; the LP rows
(:mod:`workbench.feedrate.lp`) are the same differences linearized in ``p``, and its
:func:`~workbench.feedrate.lp.audit`, the planner's true-path check
(:func:`true_path_violations`) and the run metrics (:func:`kinematic_maxima`) all evaluate them
here, so a limit means the same thing in all four.

Units: mm, s (``ts``: the control period); positions (N, axes) mm; ``p`` dimensionless.
"""

from __future__ import annotations

import numpy as np


def difference(x: np.ndarray, order: int, ts: float) -> np.ndarray:
    """``D^order x / ts^order`` along the first axis (samples): (N - order, ...) (mm/s^order)."""
    return np.diff(x, order, axis=0) / ts**order


def true_path_violations(xs: np.ndarray, limits, ts: float, *, tol: float = 0.01, contour_mm: np.ndarray | None = None, contour_allowed_mm: float | None = None) -> list[str]:
    """The axis limits on the true path ``xs = f([p_hist, p])`` ((3 + n_h, 2) mm: the three
    committed samples first, so every difference of the horizon is continued from them), held to
    ``1 + tol`` of each limit, and a predicted contour error ``contour_mm`` to ``contour_allowed_mm``.
    Returns the violations in words (empty if none)."""
    bad = []
    acc = np.abs(difference(xs, 2, ts)[1:])
    if acc.max() > limits.a_max_mm_s2 * (1 + tol):
        bad.append(f"true-path acceleration {acc.max():.0f} mm/s²")
    if limits.j_max_mm_s3 is not None:
        jerk = np.abs(difference(xs, 3, ts))
        if jerk.max() > limits.j_max_mm_s3 * (1 + tol):
            bad.append(f"true-path jerk {jerk.max():.0f} mm/s³")
    if contour_mm is not None and contour_mm.max() > contour_allowed_mm:
        bad.append(f"predicted contour error {contour_mm.max():.4f} mm")
    return bad


def kinematic_maxima(x_d: np.ndarray, ts: float) -> dict:
    """The largest feed (the norm of the axes' velocity, mm/s) and per-axis acceleration and jerk
    of desired positions ``x_d`` ((N, 2) mm, axes x, y) at the servo rate."""
    v = difference(x_d, 1, ts)
    a = difference(x_d, 2, ts)
    j = difference(x_d, 3, ts)
    return {
        "feed": float(np.linalg.norm(v, axis=1).max()),
        "acceleration": {ax: float(np.abs(a[:, i]).max()) for i, ax in enumerate("xy")},
        "jerk": {ax: float(np.abs(j[:, i]).max()) for i, ax in enumerate("xy")},
    }


def within(maxima: dict, limits, rtol: float = 0.01) -> bool:
    """Whether :func:`kinematic_maxima` hold ``limits`` (feed, axis acceleration, axis jerk) within ``rtol``."""
    ok = maxima["feed"] <= limits.v_max_mm_s * (1 + rtol) and max(maxima["acceleration"].values()) <= limits.a_max_mm_s2 * (1 + rtol)
    return ok and (limits.j_max_mm_s3 is None or max(maxima["jerk"].values()) <= limits.j_max_mm_s3 * (1 + rtol))

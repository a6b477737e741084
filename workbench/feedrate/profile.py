"""Kinematic feed profiles along an arc-length path: the curvature-limited trapezoidal profile.

``curvature_limited`` plans the path speed ``v(s)`` under a feed limit, a tangential acceleration
limit and a centripetal (curvature) limit ``v^2 kappa <= a_lat``, by the classic forward/backward
pass on a fine arc-length grid, starting and ending at rest; then samples it at the control period.
It is the starting point of the paper's conservative method (issue 7 adds jerk limits and the
tuning of the limits against the tolerance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.errors import WorkbenchError
from workbench.path.nurbs import ArcLengthPath


class FeedSettingsError(WorkbenchError, ValueError):
    """Feed-planning settings that cannot be met or make no sense."""


@dataclass(frozen=True)
class FeedProfile:
    """A planned motion along a path, on the controller grid.

    Attributes
    ----------
    t_s : (N,) time (s), ``k ts``.
    p : (N,) normalized arc length, non-decreasing from 0 to 1.
    feed_mm_s : (N,) planned path speed (mm/s).
    x_d : axis -> (N,) desired positions (mm).
    settings : the limits used.
    """

    t_s: np.ndarray
    p: np.ndarray
    feed_mm_s: np.ndarray
    x_d: dict[str, np.ndarray]
    settings: dict[str, float]

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])


def curvature_limited(
    path: ArcLengthPath,
    *,
    ts: float,
    v_max_mm_s: float,
    a_max_mm_s2: float,
    a_lat_mm_s2: float | None = None,
    ds_mm: float = 0.005,
    dwell_s: float = 0.2,
    axis_a_max_mm_s2: float | None = None,
    max_passes: int = 30,
) -> FeedProfile:
    """Trapezoidal (acceleration-limited) speed profile with curvature slow-downs.

    ``a_lat_mm_s2`` defaults to ``a_max_mm_s2``. ``dwell_s`` of rest is added before and after the
    motion (the machine starts and ends at rest). With ``axis_a_max_mm_s2``, each axis's
    acceleration is audited at the controller rate (second differences of the sampled positions,
    where sharp corners turn within a sample or two) and the speed limit is lowered around every
    violation until none is left (``max_passes`` at most).
    """
    for name, v in (("ts", ts), ("v_max_mm_s", v_max_mm_s), ("a_max_mm_s2", a_max_mm_s2), ("ds_mm", ds_mm)):
        if not (v > 0 and np.isfinite(v)):
            raise FeedSettingsError(f"{name}: expected a positive number, found {v}")
    a_lat = a_max_mm_s2 if a_lat_mm_s2 is None else a_lat_mm_s2
    L = path.length_mm
    n = max(int(np.ceil(L / ds_mm)), 2) + 1
    s = np.linspace(0.0, L, n)
    ds = s[1] - s[0]
    kappa = path.curvature(s / L)
    v_lim = np.minimum(v_max_mm_s, np.sqrt(a_lat / np.maximum(kappa, 1e-12)))
    for _ in range(max_passes if axis_a_max_mm_s2 else 1):
        s_all, feed, p = _plan(v_lim.copy(), s, a_max_mm_s2, ts, dwell_s, v_max_mm_s, L)
        xy = path.f(p)
        if not axis_a_max_mm_s2:
            break
        acc = np.abs(np.diff(xy, 2, axis=0)).max(axis=1) / ts**2
        bad = np.flatnonzero(acc > axis_a_max_mm_s2)
        if bad.size == 0:
            break
        for k in bad:  # lower the limit over the samples around the violation
            lo, hi = s_all[max(k - 2, 0)], s_all[min(k + 3, s_all.size - 1)]
            sel = (s >= lo - ds) & (s <= hi + ds)
            v_lim[sel] *= max(0.5, min(0.9, np.sqrt(axis_a_max_mm_s2 / acc[k])))
    t = np.arange(p.size) * ts
    settings = {"v_max_mm_s": v_max_mm_s, "a_max_mm_s2": a_max_mm_s2, "a_lat_mm_s2": a_lat, "ds_mm": ds, "dwell_s": dwell_s, "axis_a_max_mm_s2": axis_a_max_mm_s2}
    return FeedProfile(t_s=t, p=p, feed_mm_s=feed, x_d={"x": xy[:, 0], "y": xy[:, 1]}, settings=settings)


def _plan(v, s, a_max_mm_s2, ts, dwell_s, v_max_mm_s, L):
    """Forward/backward acceleration passes over the speed limit ``v`` on the grid ``s``, then time."""
    n = s.size
    ds = s[1] - s[0]
    v[0] = v[-1] = 0.0
    two_a_ds = 2.0 * a_max_mm_s2 * ds
    for i in range(1, n):  # forward: accelerate at most a_max
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + two_a_ds))
    for i in range(n - 2, -1, -1):  # backward: decelerate at most a_max
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + two_a_ds))
    # time along the path: constant acceleration within each step ds
    dt = 2.0 * ds / np.maximum(v[:-1] + v[1:], 1e-12)
    t_path = np.concatenate(([0.0], np.cumsum(dt)))
    k_dwell = int(round(dwell_s / ts))
    n_move = int(np.ceil(t_path[-1] / ts))
    t_move = np.arange(n_move + 1) * ts
    # position within each ds step from its constant acceleration, not linear interpolation
    i = np.clip(np.searchsorted(t_path, t_move, side="right") - 1, 0, n - 2)
    tau = np.minimum(t_move - t_path[i], dt[i])
    acc = (v[i + 1] ** 2 - v[i] ** 2) / (2.0 * ds)
    s_move = np.minimum(s[i] + v[i] * tau + 0.5 * acc * tau**2, L)
    feed_move = np.minimum(v[i] + acc * tau, v_max_mm_s)
    s_move[-1], feed_move[-1] = L, 0.0
    s_all = np.concatenate((np.zeros(k_dwell), s_move, np.full(k_dwell, L)))
    feed = np.concatenate((np.zeros(k_dwell), feed_move, np.zeros(k_dwell)))
    p = np.maximum.accumulate(s_all / L)
    return s_all, feed, p

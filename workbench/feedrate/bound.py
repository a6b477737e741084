"""The purely kinematic time-optimal bound on a path: the fastest any feed profile can go.

The classic convex formulation of time-optimal path following (Verscheure et al., 2009): on a grid
of ``n`` intervals of arc length ``s`` (mm), with ``b = ṡ²`` at the grid points and ``a = s̈``
constant on each interval (``b[k+1] - b[k] = 2 a[k] Δs``), the axis accelerations are
``q''(s) b + q'(s) a`` with ``q' = (cos θ, sin θ)`` the unit tangent and ``q'' = dθ/ds (-sin θ,
cos θ)``. Minimize the traversal time ``Σ 2 Δs / (√b[k] + √b[k+1])`` subject to

- ``b <= V_max²`` (feed, at the grid points);
- ``|q''_i b_mid + q'_i a| <= A_max`` per axis ``i``, at each interval's midpoint (``b_mid`` the
  mean of its ends);
- rest at both ends (``b[0] = b[n] = 0``).

It is a second-order cone program (solved by Clarabel through cvxpy). No servo dynamics, no
contour limit, no jerk limit, continuous time: the floor under every method of the comparison.
:func:`check_bound` re-checks a solution against every constraint without the solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.errors import WorkbenchError
from workbench.feedrate.settings import BOUND


class BoundError(WorkbenchError, ValueError):
    """Settings the bound cannot be computed for (e.g. no limits, a solver failure)."""


@dataclass(frozen=True)
class TimeOptimalBound:
    """The solution: ``s_mm`` (n+1,) grid, ``v_mm_s`` (n+1,) feed, ``a_axis_mm_s2`` (n, 2) axis
    accelerations at the midpoints, ``time_s`` the traversal time, and what it was solved for."""

    s_mm: np.ndarray
    v_mm_s: np.ndarray
    s_ddot_mm_s2: np.ndarray
    a_axis_mm_s2: np.ndarray
    time_s: float
    v_max_mm_s: float
    a_max_mm_s2: float
    intervals: int
    solve_s: float


def _geometry(path, n: int):
    """Grid ``s`` (n+1,), and at the n midpoints: unit tangent (n, 2) and q'' (n, 2) (1/mm)."""
    L = path.length_mm
    s = np.linspace(0.0, L, n + 1)
    theta = np.unwrap(path.theta(np.linspace(0.0, 1.0, 2 * n + 1)))  # grid points and midpoints
    th_mid = theta[1::2]
    ds = L / n
    dtheta = np.diff(theta[0::2]) / ds  # turning per mm over each interval (a chord's corner counts fully)
    t = np.column_stack([np.cos(th_mid), np.sin(th_mid)])
    nrm = np.column_stack([-np.sin(th_mid), np.cos(th_mid)])
    return s, t, dtheta[:, None] * nrm


def _axis_accel(t: np.ndarray, q2: np.ndarray, b: np.ndarray, ds: np.ndarray | float) -> np.ndarray:
    """(n, 2) axis accelerations at the midpoints from ``b = ṡ²`` at the grid points (mm/s²)."""
    return q2 * ((b[1:] + b[:-1]) / 2)[:, None] + t * (np.diff(b) / (2 * ds))[:, None]


def time_optimal_bound(path, *, v_max_mm_s: float, a_max_mm_s2: float, intervals: int = BOUND.intervals) -> TimeOptimalBound:
    """The time-optimal traversal of ``path`` (interface of :class:`~workbench.path.nurbs.ArcLengthPath`)
    from rest to rest under a feed limit and per-axis acceleration limits (see the module doc)."""
    import time

    import cvxpy as cp

    if not (np.isfinite(v_max_mm_s) and v_max_mm_s > 0 and np.isfinite(a_max_mm_s2) and a_max_mm_s2 > 0):
        raise BoundError(f"time-optimal bound: the limits must be finite and positive (V_max {v_max_mm_s} mm/s, A_max {a_max_mm_s2} mm/s²)")
    if intervals < 10:
        raise BoundError(f"time-optimal bound: {intervals} intervals are too few (at least 10)")
    n = int(intervals)
    s, t, q2 = _geometry(path, n)
    ds = s[1] - s[0]
    # scaled variables (b in units of V², a in units of A) keep the cone program well conditioned
    V2, A = v_max_mm_s**2, a_max_mm_s2
    b = cp.Variable(n + 1, nonneg=True)
    c = cp.Variable(n + 1, nonneg=True)  # c <= sqrt(b): the speed in units of V
    a = (b[1:] - b[:-1]) * V2 / (2 * ds) / A
    b_mid = (b[1:] + b[:-1]) / 2
    cons = [b <= 1.0, b[0] == 0, b[n] == 0, c <= cp.sqrt(b)]
    for i in range(2):
        acc = cp.multiply(q2[:, i] * V2 / A, b_mid) + cp.multiply(t[:, i], a)  # in units of A
        cons += [acc <= 1.0, acc >= -1.0]
    T = cp.sum(cp.multiply(2 * ds / v_max_mm_s, cp.inv_pos(c[:-1] + c[1:])))
    prob = cp.Problem(cp.Minimize(T), cons)
    t0 = time.perf_counter()
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.SolverError as exc:
        raise BoundError(f"time-optimal bound: the solver failed ({exc})") from None
    if prob.status not in ("optimal", "optimal_inaccurate") or b.value is None:
        raise BoundError(f"time-optimal bound: the solver ended {prob.status}")
    bv = np.clip(b.value, 0.0, 1.0) * V2
    bv[0] = bv[-1] = 0.0
    v = np.sqrt(bv)
    s_ddot = np.diff(bv) / (2 * ds)
    acc = _axis_accel(t, q2, bv, ds)
    return TimeOptimalBound(
        s_mm=s, v_mm_s=v, s_ddot_mm_s2=s_ddot, a_axis_mm_s2=acc, time_s=traversal_time(s, v), v_max_mm_s=v_max_mm_s, a_max_mm_s2=a_max_mm_s2,
        intervals=n, solve_s=time.perf_counter() - t0,
    )  # fmt: skip


def traversal_time(s_mm: np.ndarray, v_mm_s: np.ndarray) -> float:
    """Time along a grid with the speed linear in ``s`` per interval's ``√b`` ends: ``Σ 2Δs/(v_k + v_k+1)``."""
    den = v_mm_s[:-1] + v_mm_s[1:]
    with np.errstate(divide="ignore"):
        return float(np.sum(np.where(den > 0, 2 * np.diff(s_mm) / den, np.inf)))


def check_bound(path, sol: TimeOptimalBound, *, rtol: float = 1e-3) -> list[str]:
    """Every constraint of the bound, re-evaluated from the geometry and the solution's speeds
    (not from the solver's variables): the violations beyond ``rtol`` of a limit, in words."""
    s, t, q2 = _geometry(path, sol.intervals)
    bad = []
    v = sol.v_mm_s
    if v.max() > sol.v_max_mm_s * (1 + rtol):
        bad.append(f"feed {v.max():.6g} mm/s over {sol.v_max_mm_s:g}")
    if v[0] > 1e-6 or v[-1] > 1e-6:
        bad.append(f"not at rest at the ends ({v[0]:.3g}, {v[-1]:.3g} mm/s)")
    acc = _axis_accel(t, q2, v**2, np.diff(s))
    worst = np.abs(acc).max()
    if worst > sol.a_max_mm_s2 * (1 + rtol):
        k = int(np.argmax(np.abs(acc).max(axis=1)))
        bad.append(f"axis acceleration {worst:.6g} mm/s² over {sol.a_max_mm_s2:g} at s = {s[k]:.3f} mm")
    return bad

"""The time-optimal bound (workbench.feedrate.bound) against known answers and an independent
check of every constraint on the trajectory it implies."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.feedrate.bound import BoundError, check_bound, time_optimal_bound
from workbench.path.shapes import Circle, Polyline, line


def _replay(path, sol, dt=2e-4):
    """The bound's motion in time: s(t) from the speeds (v linear in t per interval, the
    constant-acceleration model), positions from the path, axis accelerations by finite differences."""
    s, v = sol.s_mm, sol.v_mm_s
    dts = 2 * np.diff(s) / np.maximum(v[:-1] + v[1:], 1e-12)
    t = np.concatenate([[0.0], np.cumsum(dts)])
    tt = np.arange(0.0, t[-1], dt)
    k = np.clip(np.searchsorted(t, tt, side="right") - 1, 0, len(dts) - 1)
    tau = tt - t[k]
    acc = (v[k + 1] - v[k]) / dts[k]
    st = s[k] + v[k] * tau + 0.5 * acc * tau**2
    q = path.f(st / path.length_mm)
    return tt, np.diff(q, 2, axis=0) / dt**2, np.linalg.norm(np.diff(q, axis=0), axis=1) / dt


@pytest.mark.parametrize("length", [100.0, 0.5])
def test_a_straight_line_takes_the_trapezoid_or_triangle_time(length):
    V, A = 30.0, 1000.0
    sol = time_optimal_bound(line(length), v_max_mm_s=V, a_max_mm_s2=A, intervals=2000)
    exact = length / V + V / A if length >= V**2 / A else 2 * np.sqrt(length / A)
    assert sol.time_s == pytest.approx(exact, rel=2e-3)
    assert check_bound(line(length), sol) == []


def test_a_diagonal_line_shares_the_acceleration_between_the_axes():
    V, A, D = 30.0, 1000.0, 50.0
    path = Polyline(np.array([[0.0, 0.0], [D / np.sqrt(2), D / np.sqrt(2)]]))
    sol = time_optimal_bound(path, v_max_mm_s=V, a_max_mm_s2=A, intervals=2000)
    assert sol.time_s == pytest.approx(D / V + V / (A * np.sqrt(2)), rel=2e-3)  # path acceleration √2 A
    assert np.abs(sol.a_axis_mm_s2).max() <= A * (1 + 1e-4)


def test_on_a_circle_the_centripetal_acceleration_limits_the_speed_and_every_limit_holds_in_time():
    V, A, R = 100.0, 1000.0, 5.0
    path = Circle(R)
    sol = time_optimal_bound(path, v_max_mm_s=V, a_max_mm_s2=A, intervals=3000)
    mid = sol.v_mm_s[len(sol.v_mm_s) // 4 : 3 * len(sol.v_mm_s) // 4]
    # at constant speed an axis sees v²/R |cos| and v²/R |sin|: between sqrt(A R) and sqrt(√2 A R)
    assert np.sqrt(A * R) * 0.99 <= mid.min() and mid.max() <= np.sqrt(np.sqrt(2) * A * R) * 1.01
    assert check_bound(path, sol) == []
    _, acc, speed = _replay(path, sol)
    assert np.abs(acc).max() <= A * 1.03  # the finite differences of the motion itself
    assert speed.max() <= V * 1.001


def test_the_bound_is_below_a_feasible_profile_on_the_butterfly():
    from workbench.feedrate.profile import curvature_limited
    from workbench.path.nurbs import butterfly

    path = butterfly()
    sol = time_optimal_bound(path, v_max_mm_s=30.0, a_max_mm_s2=1000.0, intervals=2000)
    assert check_bound(path, sol) == []
    # a profile that keeps every axis within A (sampled at 1 ms) cannot be faster, nor can anything
    # beat cruising the whole length at V after the shortest possible start and stop
    prof = curvature_limited(path, v_max_mm_s=30.0, a_max_mm_s2=1000.0, axis_a_max_mm_s2=1000.0, ts=0.001, dwell_s=0.0)
    assert path.length_mm / 30.0 + 30.0 / (np.sqrt(2) * 1000.0) < sol.time_s <= prof.duration_s * (1 + 1e-3)


@pytest.mark.parametrize("kw", [{"v_max_mm_s": 0.0, "a_max_mm_s2": 1.0}, {"v_max_mm_s": 1.0, "a_max_mm_s2": float("inf")}, {"v_max_mm_s": 1.0, "a_max_mm_s2": 1.0, "intervals": 3}])
def test_bad_settings_are_refused(kw):
    with pytest.raises(BoundError, match="time-optimal bound"):
        time_optimal_bound(line(10.0), **kw)

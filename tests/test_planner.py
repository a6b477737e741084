"""The window planner: where each window's LP is linearized (warm, tail, free, the sequence),
the priced band up to the tolerance, and a real controller's deadline."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from feedrate_helpers import TS, _models

from workbench.feedrate.lp import Limits
from workbench.feedrate.settings import LOOP
from workbench.path.shapes import Circle, line, square


def test_one_solve_at_the_free_run_where_it_holds_and_the_sequence_elsewhere(spec):
    """linearization = warm (where the plan will likely go: WindowPlanner.ahead), tail (the previous
    plan's tail), cruise (the entry speed held) or free (the free run): the one solve over the whole horizon (and its Newton step) is taken where it holds on
    the true path, so fewer solves per window than the sequence alone, every solution audited, the
    limits held on the true path, and the cycle within a few percent of the sequence's."""
    from workbench.errors import FeedrateError
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.plant import SimulatedPlant

    lim = Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None)
    out = {}
    for name, path in (("line", line(20.0)), ("square", square(10.0))):
        for lin in ("cruise", "warm", "tail", "free", "sequential"):
            r = ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=lim, loop=replace(LOOP, linearization=lin)).run("physics", audit_every=True, max_windows=2000)
            assert r.completed and not r.fallbacks and r.audit_failures == []
            v = np.linalg.norm(np.diff(r.x_d, axis=0), axis=1) / TS
            assert v.max() <= 30.0 * 1.01 and (np.abs(np.diff(r.x_d, 2, axis=0)) / TS**2).max() <= 1000.0 * 1.01
            out[name, lin] = (len(r.solve_ms) / (r.p.size // 30), r.p.size)
    # a line: the linearization is exact, one solve per window, the sequence's plan (measured: 1.0 against 2.1)
    assert out["line", "free"][0] == 1.0 and out["line", "free"][1] == out["line", "sequential"][1]
    # a square's corners: the one solve fails there more often (measured: 2.9 against 3.8), the cycle as long
    assert out["square", "free"][0] < out["square", "sequential"][0] and out["square", "free"][1] <= 1.02 * out["square", "sequential"][1]
    # warm: one solve per window on a line, also the first (its guess needs no previous plan); at the
    # square's corners its guess slows into the turn, so fewer solves than the tail's: 1.5 to 2.03
    # against 2.87 (the sequence's 3.84) under last-bit changes, a ratio of 0.52 to 0.71
    # (benchmarks/results/bench_variation.txt: the BLAS kernel decides), held at 0.8; the cycle
    # the same or one window (30 samples) longer (measured: 930 or 960 against 930)
    assert out["line", "warm"][0] == 1.0 and abs(out["line", "warm"][1] - out["line", "sequential"][1]) <= 2
    assert out["square", "warm"][0] < 0.8 * out["square", "tail"][0] and out["square", "warm"][1] <= out["square", "sequential"][1] + 30
    # tail and cruise: one solve per window on a line but at the start (the first has no previous
    # plan) and where it brakes into the end (measured: 1.11, 21 solves in 19 windows); fewer solves
    # than the sequence at corners (measured: 2.87 and 2.97: at a square's corner neither straight guess is close)
    assert out["line", "tail"][0] <= 1.15 and abs(out["line", "tail"][1] - out["line", "sequential"][1]) <= 2
    assert out["square", "tail"][0] < out["square", "sequential"][0] and out["square", "tail"][1] <= 1.02 * out["square", "sequential"][1]
    assert out["line", "cruise"][0] <= 1.15 and abs(out["line", "cruise"][1] - out["line", "sequential"][1]) <= 2
    assert out["square", "cruise"][0] < out["square", "sequential"][0] and out["square", "cruise"][1] <= 1.02 * out["square", "sequential"][1]
    print({k: (round(v[0], 2), v[1]) for k, v in out.items()})
    path = line(20.0)
    with pytest.raises(FeedrateError, match="linearization 'newton': expected warm"):
        ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=lim, loop=replace(LOOP, linearization="newton"))


def test_the_planner_prices_the_band_only_up_to_the_tolerance_and_only_where_asked():
    """The band the planner hands its LP: the tolerance less the window's limit (never negative),
    times the LP's aim (1 - aim_below), and none without a tolerance or with an infinite price (then
    the LP has no band columns: the exact penalty from the limit on)."""
    from workbench.feedrate.planner import WindowPlanner

    path = Circle(20.0)
    lim = Limits.from_settings(e_max_mm=0.12)

    def planner(**kw):
        priced = kw.pop("priced_to_mm", None)
        return WindowPlanner(path, ts=TS, limits=lim, n_w=30, n_rest=30, loop=replace(LOOP, **kw), priced_to_mm=priced)

    pl = planner(contour_price=10.0, priced_to_mm=0.15)
    assert pl.e_band == pytest.approx(0.03) and pl.lp.has_band
    pl.e_window = 0.09
    assert pl.e_band == pytest.approx(0.06)
    pl.e_window = 0.2  # a window limit above the tolerance: no band
    assert pl.e_band == 0.0
    for kw in ({"contour_price": 10.0, "priced_to_mm": None}, {"contour_price": np.inf, "priced_to_mm": 0.15}, {"contour_price": None, "priced_to_mm": 0.15}):
        pl = planner(**kw)
        assert pl.e_band == 0.0 and not pl.lp.has_band
    pl = planner(contour_price=10.0, priced_to_mm=0.15)
    pl.e_window = 0.1
    p_hist = np.zeros(3)
    p_e = np.linspace(0.0, 0.01, 60)
    maps = {a: (np.zeros((90, 60)), np.zeros(90), None) for a in "xy"}  # (T, T0, Tp): no feed harmonics
    data = pl.window_data(p_hist, p_e, maps)
    assert data.e_max_mm == pytest.approx(0.1 * 0.995) and data.e_band_mm == pytest.approx(0.05 * 0.995)


def test_the_warm_guess_is_reachable_follows_the_previous_plan_and_slows_into_turns():
    """WindowPlanner.ahead (the warm linearization point) against what it must be: on a line from
    rest, the feed limit reached and left within 90 % of the acceleration limit, its acceleration
    rising within the path jerk, at rest at the horizon's end; behind a previous plan, that plan's speeds up to where its
    final braking began, then held; in a circle whose radius asks for less than the feed limit, at
    most the speed at which the turn alone reaches the acceleration limit; before a square's corner,
    down to the corner's speed (before the corner: the guess slows early, see ``ahead``)."""
    from workbench.feedrate.planner import WindowPlanner

    lim = Limits.from_settings(e_max_mm=0.12)

    def guess(path, p_hist, previous=None):
        pl = WindowPlanner(path, ts=TS, limits=lim, n_w=30, n_rest=30)
        g = pl.ahead(previous, np.asarray(p_hist, dtype=float))
        assert g.shape == (60,) and np.all(np.diff(np.concatenate([p_hist[2:], g])) >= 0) and g[-1] == g[-2] == g[-3]
        return pl, g, np.diff(np.concatenate([p_hist, g])) * path.length_mm / TS  # feed per sample (mm/s)

    path = line(20.0)
    pl, g, v = guess(path, [0.0, 0.0, 0.0])
    a = np.diff(v) / TS
    assert v.max() == pytest.approx(30.0) and v[-2:].max() == 0.0
    # its acceleration rises (from rest, and out of its braking into rest) within the path jerk; the
    # greedy passes leave its drops (into the cruise, into the braking) free
    # (but at its last samples, where it is set at rest)
    assert np.abs(a).max() <= 0.9 * 1000.0 * pl.keep * (1 + 1e-9) and (np.diff(a[:-4]) / TS).max() <= 5e4 * (1 + 1e-9)
    # behind a previous plan: 20 mm/s over its window and tail but the last 8 samples, where it braked
    vs = 20.0 * TS / path.length_mm
    prev_v = np.concatenate([np.full(52, vs), np.linspace(vs, 0.0, 9)[1:]])
    previous = 0.1 + np.cumsum(prev_v)
    p_hist = previous[27:30]  # the committed window's last three samples
    pl, g, v = guess(path, p_hist, previous)
    np.testing.assert_allclose(v[3:25], 20.0, rtol=1e-9)  # its speeds, then held past its braking (not braking there)
    assert v[3:40].min() == pytest.approx(20.0)
    # a circle of 0.5 mm: the turn alone brings an axis to the acceleration limit at sqrt(a r) =
    # 22.3 mm/s where the normal is along it, at sqrt(a r sqrt 2) = 26.5 mm/s at 45°, and the guess
    # keeps to those (the change of speed between them on top of the turn takes the axes above the
    # limit, measured 1332 mm/s²: a guess, the LP holds the limit)
    circ = Circle(0.5)
    pl, g, v = guess(circ, [0.0, 0.0, 0.0])
    cap = np.sqrt(1000.0 * pl.keep * 0.5)
    assert 0.95 * cap <= v.max() <= np.sqrt(2.0) ** 0.5 * cap * 1.001 and np.median(v[20:40]) <= 1.05 * cap
    # a square's corner 0.8 mm ahead at the feed limit: a turn of 1 (per axis) within a grid
    # interval (the horizon's reach at the feed limit and 5 % over 4 n_h: 0.0158 mm), whose speed is
    # sqrt(a 0.0158 mm) = 4.0 mm/s. The guess comes down to it before the corner; the forward pass
    # sets the speeds at positions the backward pass then moves back (at that speed the turn takes
    # all of the acceleration, so the backward pass cannot brake into it), and it passes the corner
    # itself faster (measured 27 mm/s): it slows down for the corner earlier than a plan must. (A guess
    # faithful at the corner, braking along the path into each turn's speed, was tried: on
    # benchmarks/bench_dt_targets.py it met the targets in 17 and 18 of 24 cases, this in 23.)
    sq = square(10.0)
    p0 = (10.0 - 0.8) / sq.length_mm
    vs = 30.0 * TS / sq.length_mm
    pl, g, v = guess(sq, [p0 - 2 * vs, p0 - vs, p0])
    k = int(np.argmax(g >= 10.0 / sq.length_mm))
    corner = np.sqrt(1000.0 * pl.keep * 1.05 / 4 * 30.0 * TS)
    assert 0 < k < 60 and 0.99 * corner <= v[3 : 3 + k].min() <= 1.01 * corner and v[3 + k - 1 : 3 + k + 1].max() > 5 * corner


def test_warm_falls_back_to_the_tail_where_its_guess_fails():
    """Where the LP linearized at the guess (and its Newton step) fails, ``warm`` plans as ``tail``
    does, before the sequence: a guess three times the feed limit into a square's corner fails, and
    the plan is the tail planner's, in the tail's solves after the guess's."""
    from workbench.feedrate.planner import WindowPlanner

    path = square(10.0)
    lim = Limits.from_settings(e_max_mm=np.inf)
    v_step = 30.0 * TS / path.length_mm
    out = {}
    for lin in ("tail", "warm"):
        pl = WindowPlanner(path, ts=TS, limits=lim, n_w=30, n_rest=30, loop=replace(LOOP, linearization=lin))
        p0 = 9.0 / path.length_mm
        first, _ = pl.plan(0, np.full(3, p0), None, None, solve_ms=[], audits=[], audit_every=True)
        if lin == "warm":
            pl.ahead = lambda previous, p_hist: np.minimum(p_hist[2] + 3 * v_step * np.arange(1, 61), 1.0)
        solves, audits = [], []
        plan, why = pl.plan(1, first[27:30], first, None, solve_ms=solves, audits=audits, audit_every=True)
        out[lin] = (first, plan, len(solves), why, audits)
    (first_t, plan_t, n_t, why_t, aud_t), (first_w, plan_w, n_w, why_w, aud_w) = out["tail"], out["warm"]
    assert why_t is None and why_w is None and aud_t == [] and aud_w == []
    assert n_t <= 2 and n_t < n_w <= n_t + 2  # the guess's one or two solves, then the tail's
    np.testing.assert_allclose(first_w, first_t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(plan_w, plan_t, rtol=0, atol=1e-3 * v_step)


def test_the_sequence_windows_are_those_whose_one_solve_starts_all_failed(spec):
    """``window_sequence`` marks exactly the windows whose plan went past the one-solve starts: every
    window of the sequential linearization, none on a straight line at the warm guess (one solve a
    window there, tests above), and the marked windows hold every window of more than four solves."""
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.plant import SimulatedPlant

    lim = Limits.from_settings(e_max_mm=0.12, path_jerk_mm_s3=None)
    for path, lin, expect in ((line(20.0), "sequential", "all"), (line(20.0), "warm", "none"), (square(10.0), "warm", "some")):
        r = ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=lim, loop=replace(LOOP, linearization=lin)).run("physics", max_windows=400)
        seq = np.asarray(r.window_sequence)
        assert seq.size == len(r.window_compute_ms) == r.p.size // 30 and sum(r.window_solves) == len(r.solve_ms)
        if expect == "all":
            assert seq.all()
        elif expect == "none":
            assert not seq.any() and max(r.window_solves) == 1
        else:
            assert 0 < seq.sum() < seq.size and all(seq[np.asarray(r.window_solves) > 4])
            assert not seq[np.asarray(r.window_solves) <= 1].any()  # one solve: the guess held


def test_a_deadline_stops_the_sequence_at_its_first_plan_that_holds(spec):
    """``ClosedLoop(deadline_ms=...)``, a real controller's deadline for each window's plan: a
    deadline that never comes gives the run without one to the bit; one that has always passed stops
    each sequence at its first plan of its own that holds (fewer solves in the slowest window), never
    before a plan holds (the run completes, no fallback: the tail alone would stall at a corner),
    within the limits; the metrics count the windows it cut, all of them sequence windows. The
    sequence after a quick solve that holds starts no solve past the deadline (its plan is taken)."""
    from workbench.errors import FeedrateError
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.compare import run_metrics
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.path.distance import PathDistance

    lim = Limits.from_settings(e_max_mm=0.12, path_jerk_mm_s3=None)
    path = square(10.0)

    def run(deadline_ms):
        r = ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=lim, loop=replace(LOOP, deadline_ms=deadline_ms)).run("physics", max_windows=400, audit_every=True)
        r.contour_mm = PathDistance(path)(r.x_enc)
        return r, run_metrics(r, ts=spec.ts, tolerance_mm=0.15, limits=lim, length_mm=path.length_mm)

    free, m_free = run(None)
    never, m_never = run(1e6)
    assert np.array_equal(never.p, free.p) and np.array_equal(never.x_enc, free.x_enc)
    assert not any(never.window_deadline) and m_never["window_compute_ms"]["deadline_windows"] == 0 and m_never["deadline_ms"] == 1e6
    assert "deadline_windows" not in m_free["window_compute_ms"] and "deadline_ms" not in m_free  # a run without one reports none
    assert not any(free.window_deadline) and len(free.window_deadline) == len(free.window_solves)
    late, m_late = run(1e-3)
    cut = np.asarray(late.window_deadline)
    assert late.completed and not late.fallbacks and m_late["audit_failures"] == 0 and m_late["limits_within_1pct"]
    assert 0 < cut.sum() == m_late["window_compute_ms"]["deadline_windows"]
    assert np.asarray(late.window_sequence)[cut].all()  # only the sequence is cut
    assert max(late.window_solves) < max(free.window_solves)  # measured: 8 against 17
    assert m_late["cycle_time_s"] < 1.1 * m_free["cycle_time_s"]  # measured: 1.600 s against 1.560 s
    for bad in (0.0, -1.0, np.nan, np.inf, "30", True):
        with pytest.raises(FeedrateError, match="deadline_ms: expected a positive number of milliseconds"):
            ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=lim, loop=replace(LOOP, deadline_ms=bad))
    # the sequence itself: past the deadline, after a plan of its own that holds, no solve starts
    planner = ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(path_jerk_mm_s3=None)).planner
    p_hist, v = np.zeros(3), 30.0 * spec.ts / path.length_mm
    ref = planner.free_run(p_hist)
    for held, deadline, solves in ((True, 0.0, 0), (False, 0.0, 1), (True, None, 1)):  # perf_counter() >= 0: always past
        planner.deadline, solve_ms = deadline, []
        planner.slp(0, p_hist, ref, None, 4 * v, 1, solve_ms, [], False, feasible_start=True, held=held)
        assert len(solve_ms) == solves, (held, deadline)

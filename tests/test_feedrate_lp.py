"""The windowed feedrate LP and its closed loop (issue 7): the LP against an
independent audit of every constraint, the two solver paths against each other, kinematic limits at
the servo rate, and an infeasible request that ends with the machine at rest."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from workbench.feedrate.lp import Limits, MatrixLP, SplineLP, WindowData, WindowLP, audit, spline_basis
from workbench.feedrate.settings import LIMITS, LOOP
from workbench.path.shapes import Circle, line, square

TS = 0.002


@pytest.fixture(scope="module")
def spec():
    from workbench.machine import load_machine

    return load_machine()


def _models(spec):
    return {a: (np.array(spec.axes[a].nominal_num), np.array(spec.axes[a].nominal_den)) for a in "xy"}


def _window(path, n, p0, rng, contour: bool):
    vs = 30 * TS / path.length_mm
    ph = np.array([p0 - vs, p0 - 0.5 * vs, p0])
    pe = np.minimum(p0 + 0.5 * vs * np.arange(1, n + 1), 1.0)
    fp = path.df(pe)
    C = rng.normal(size=(n, n)) * 1e-3 if contour else None
    d = rng.normal(size=n) * 0.01 if contour else None
    return WindowData(p_hist=ph, x_hist=path.f(ph), fp=fp, a=path.f(pe) - fp * pe[:, None], C=C, d=d, p_lo=np.full(n, p0), p_hi=np.minimum(pe + 0.01, 1.0))


def _pair(form, n_h, **kw):
    """(the cvxpy reference, the HiGHS formulation) of ``form``: per sample or B-spline coefficients
    (without path-jerk smoothing unless given)."""
    kw.setdefault("smoothing", 0.0)
    if form == "samples":
        return WindowLP(n_h, **kw), MatrixLP(n_h, **kw)
    return WindowLP(n_h, knot_spacing=5, **kw), SplineLP(n_h, knot_spacing=5, **kw)


FORMS = ["samples", "spline"]


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("e_max", [np.inf, 0.12])
@pytest.mark.parametrize("j_max", [None, 2e6])
@pytest.mark.parametrize("path_jerk", [None, 5e4])
def test_matrix_lp_equals_the_cvxpy_model_and_passes_the_audit(form, e_max, j_max, path_jerk):
    path = Circle(20.0)
    lim = Limits.from_settings(j_max_mm_s3=j_max, e_max_mm=e_max, path_jerk_mm_s3=path_jerk)
    a, b = _pair(form, 60, ts=TS, length_mm=path.length_mm, limits=lim)
    rng = np.random.default_rng(0)
    for p0 in (0.1, 0.4, 0.7):
        data = _window(path, 60, p0, rng, np.isfinite(e_max))
        sa, sb = a.solve(data), b.solve(data)
        assert sa.status == sb.status == "optimal"
        # per sample: the same vertex; B-spline coefficients: the same optimum within HiGHS's
        # tolerances (the cost's range, 5 per coefficient to 8e4 per slack unit, leaves differences
        # of up to 2e-6 in p either way between the two models, measured)
        assert np.max(np.abs(sa.p - sb.p)) < (1e-7 if form == "samples" else 1e-2 * 30 * TS / path.length_mm)
        for s in (sa, sb):
            assert audit(s.p, data, ts=TS, length_mm=path.length_mm, limits=lim) == []
        # the audit is not a formality: it sees a plan that breaks the feed limit
        fast = sb.p.copy()
        fast[10:] += 1e-3
        assert any("feed" in v for v in audit(fast, data, ts=TS, length_mm=path.length_mm, limits=lim))
        if path_jerk is not None:  # the path jerk rows hold exactly (linear in p) and the audit sees a kink
            assert np.abs(np.diff(np.concatenate([data.p_hist, sb.p]), 3)).max() * path.length_mm / TS**3 <= path_jerk * (1 + 1e-6)
            kink = sb.p.copy()
            kink[20:] += 0.2 * (kink[20] - kink[19])
            assert any("path jerk" in v for v in audit(kink, data, ts=TS, length_mm=path.length_mm, limits=lim))


@pytest.mark.parametrize("form", FORMS)
def test_contour_rows_over_the_rest_after_the_horizon_agree_between_solvers(form):
    """Contour rows beyond the horizon (``n_contour`` > n_h: the error at rest after the plan's stop)
    in both formulations: the same optimum, audited, and binding rows there do change the plan."""
    path = Circle(20.0)
    lim = Limits.from_settings(e_max_mm=0.12, path_jerk_mm_s3=None)
    L = path.length_mm
    rng = np.random.default_rng(2)
    data = _window(path, 60, 0.3, rng, True)
    free = MatrixLP(60, ts=TS, length_mm=L, limits=lim, contour_slack=0.5, smoothing=0.0).solve(data)
    # rows at rest that hold the progress: |Σp - target| <= E_max (1 + slack), the target between the trust region's floor and the free plan's
    target = 0.5 * (free.p.sum() + data.p_lo.sum())
    rest = WindowData(**{**data.__dict__, "C": np.vstack([data.C, np.ones((30, 60))]), "d": np.concatenate([data.d, np.full(30, -target)])})
    ra, rb = _pair(form, 60, ts=TS, length_mm=L, limits=lim, contour_slack=0.5, n_contour=90)
    a, b = ra.solve(rest), rb.solve(rest)
    assert a.status == b.status == "optimal"
    # the rest rows fix only Σp here: the optimum is not unique, its value is
    assert abs(a.p.sum() - b.p.sum()) < 1e-7
    assert audit(a.p, rest, ts=TS, length_mm=L, limits=lim, contour_slack=0.5) == []
    assert audit(b.p, rest, ts=TS, length_mm=L, limits=lim, contour_slack=0.5) == []
    assert np.abs(rest.C[60:] @ free.p + rest.d[60:]).max() > 0.12 * 1.5  # without the rest rows the plan breaks them
    assert b.p.sum() < free.p.sum()


@pytest.mark.parametrize("form", FORMS)
def test_smoothing_and_soft_contour_rows_agree_between_solvers_and_do_what_they_say(form):
    path = Circle(20.0)
    lim = Limits.from_settings(e_max_mm=0.12, path_jerk_mm_s3=None)
    L = path.length_mm
    rng = np.random.default_rng(1)
    data = _window(path, 60, 0.3, rng, True)
    data.p_lo, data.p_hi = np.full(60, 0.3), np.full(60, 1.0)

    def jerk(p):
        return np.abs(np.diff(np.concatenate([data.p_hist, p]), 3)).sum()

    plans = {}
    for sm in (0.0, 3.0):
        for cs in (0.1, np.inf):
            ra, rb = _pair(form, 60, ts=TS, length_mm=L, limits=lim, contour_slack=cs, smoothing=sm)
            a, b = ra.solve(data), rb.solve(data)
            assert a.status == b.status == "optimal"
            # the same optimum within a hundredth of a sample's travel at the feed limit (the smoothing
            # cost makes it flat: HiGHS's Devex pricing stops elsewhere on it, measured 0.006, its
            # objective 0.016 of a sample's travel below the reference's)
            assert np.max(np.abs(a.p - b.p)) < 1e-2 * 30 * TS / L
            assert audit(b.p, data, ts=TS, length_mm=L, limits=lim, contour_slack=cs) == []
            plans[sm, cs] = b.p
    # the feasible contour rows are held by the soft (exact-penalty) LP as by the hard one
    assert np.max(np.abs(data.C @ plans[0.0, np.inf] + data.d)) <= 0.12 * 1.1 + 1e-9
    # smoothing can only lower the path jerk, for a little progress
    assert jerk(plans[3.0, np.inf]) <= jerk(plans[0.0, np.inf]) * (1 + 1e-9)
    assert plans[3.0, np.inf].sum() > 0.99 * plans[0.0, np.inf].sum()
    # contour rows nothing can hold: hard rows are infeasible, soft ones give the least violation
    bad = WindowData(**{**data.__dict__, "d": data.d + 1.0})
    assert _pair(form, 60, ts=TS, length_mm=L, limits=lim, contour_slack=0.1)[1].solve(bad).status != "optimal"
    soft = _pair(form, 60, ts=TS, length_mm=L, limits=lim, contour_slack=np.inf)[1].solve(bad)
    assert soft.status == "optimal" and audit(soft.p, bad, ts=TS, length_mm=L, limits=lim, contour_slack=np.inf) == []


@pytest.mark.parametrize("form", FORMS)
def test_the_priced_band_agrees_between_solvers_and_trades_excess_for_travel_only_within_it(form):
    """``contour_price`` with a window's ``e_band_mm``: the first ``e_band_mm`` of a contour row's
    excess costs travel at that price, beyond it the exact penalty. Rows whose error grows with the
    travel (the free plan's reaches 1.5 E_max), of alternating sign (both sides of each row), over
    the horizon and 30 rest samples after it, soft as the planner builds them: the exact LP holds
    them at E_max; the priced one goes into the band, up to its top, never past it; a band of 0 or
    a very high price is the exact LP; the cvxpy reference and the HiGHS formulation agree."""
    from workbench.feedrate.lp import _price_cost

    path = Circle(20.0)
    lim = Limits.from_settings(e_max_mm=0.12, path_jerk_mm_s3=None)
    L = path.length_mm
    v_step = 30 * TS / L
    # the price's unit: an excess of 1 % of E_max on one sample costs `price` samples of travel
    assert _price_cost(7.0, v_step, 0.12) * 0.01 * 0.12 == pytest.approx(7.0 * v_step)
    rng = np.random.default_rng(3)
    data = _window(path, 60, 0.3, rng, True)
    data.p_lo, data.p_hi = np.full(60, 0.3), np.full(60, 1.0)
    free = MatrixLP(60, ts=TS, length_mm=L, limits=Limits.from_settings(path_jerk_mm_s3=None), smoothing=0.0).solve(data)
    g = 0.1 / (free.p.max() - 0.3)  # |error| 0.08 mm at the start, 0.18 at the free plan's end
    sign = np.where(np.arange(90) % 2 == 0, 1.0, -1.0)
    C = np.vstack([np.eye(60), np.tile(np.eye(60)[-1], (30, 1))]) * (sign * g)[:, None]  # the rest rows: the horizon's last sample held
    rows = WindowData(**{**data.__dict__, "C": C, "d": sign * (0.08 - g * 0.3)})

    def solve(price, band):
        d = WindowData(**{**rows.__dict__, "e_band_mm": band})
        ra, rb = _pair(form, 60, ts=TS, length_mm=L, limits=lim, contour_price=price, contour_slack=np.inf, n_contour=90)
        a, b = ra.solve(d), rb.solve(d)
        assert a.status == b.status == "optimal"
        assert abs(a.p.sum() - b.p.sum()) < 5e-2 * v_step  # the same optimum (its value, to 5 % of a sample's travel)
        assert audit(b.p, d, ts=TS, length_mm=L, limits=lim, contour_slack=0.0) == []  # within the limit and the band
        return b.p

    err = lambda p: np.abs(rows.C @ p + rows.d).max()  # noqa: E731
    exact = solve(np.inf, 0.03)
    # every row's excess grows with the travel at once: a low price, at which the band pays to its top
    priced = solve(0.1, 0.03)
    assert err(exact) <= 0.12 + 1e-7 and 0.12 + 0.8 * 0.03 < err(priced) <= 0.15 + 1e-7
    assert priced.sum() > exact.sum() + v_step  # more than a sample's travel bought
    for same in (solve(0.1, 0.0), solve(1e9, 0.03)):
        assert abs(same.sum() - exact.sum()) < 5e-2 * v_step

def test_spline_basis_is_a_partition_of_unity_that_reproduces_cubics():
    """The B-spline basis over the horizon: rows sum to 1 (a constant p is a plan), and any cubic
    in the sample index is reproduced exactly (its third difference, the path jerk, is free)."""
    for n_h, h in ((60, 5), (60, 7), (17, 3)):
        B = spline_basis(n_h, h)
        assert B.shape == (n_h, 3 + int(np.ceil((n_h - 1) / h)))
        assert np.allclose(B.sum(axis=1), 1.0, atol=1e-12)
        k = np.arange(n_h, dtype=float)
        cubic = 0.3 + 0.01 * k - 2e-4 * k**2 + 3e-6 * k**3
        c, *_ = np.linalg.lstsq(B, cubic, rcond=None)
        assert np.max(np.abs(B @ c - cubic)) < 1e-10
    with pytest.raises(ValueError, match="knot_spacing"):
        spline_basis(60, 0)


def test_spline_lp_is_close_to_the_per_sample_lp():
    """The B-spline LP gives up little progress against the LP over every sample (its feasible set
    is a subset: every solution passes the per-sample audit)."""
    path = Circle(20.0)
    lim = Limits.from_settings(e_max_mm=0.12)
    L = path.length_mm
    vs = 30 * TS / L  # p per sample at the feed limit
    rng = np.random.default_rng(3)
    samples, spline = MatrixLP(60, ts=TS, length_mm=L, limits=lim, smoothing=3.0), SplineLP(60, ts=TS, length_mm=L, limits=lim, smoothing=3.0)
    for p0 in (0.1, 0.4, 0.7):
        data = _window(path, 60, p0, rng, True)
        a, b = samples.solve(data), spline.solve(data)
        assert a.status == b.status == "optimal"
        assert audit(b.p, data, ts=TS, length_mm=L, limits=lim) == []
        assert b.p.sum() <= a.p.sum() + 1e-9  # a subset of the plans
        progress = (a.p - data.p_hist[2]).sum()
        assert a.p.sum() - b.p.sum() < 0.02 * progress  # under 2 % of the horizon's progress (measured: 0.9 % at most here)
        assert progress > 10 * vs


def test_the_window_lps_hold_their_solver_from_the_start_and_copy_it_cold():
    """HiGHS is started with the LP (not in the first window's solve, which would pay 20-30 ms of
    import and start-up within its deadline); a copied or pickled LP gets a HiGHS of its own that
    starts cold, and solves as the original did from cold."""
    import copy
    import pickle

    path = Circle(20.0)
    lim = Limits.from_settings(e_max_mm=0.12)
    rng = np.random.default_rng(4)
    datas = [_window(path, 60, p0, rng, True) for p0 in (0.2, 0.21)]
    for cls in (MatrixLP, SplineLP):
        lp = cls(60, ts=TS, length_mm=path.length_mm, limits=lim, smoothing=3.0)
        assert lp._highs.h is not None and lp._highs.basis is None
        fresh = [copy.deepcopy(lp), pickle.loads(pickle.dumps(lp))]
        first = lp.solve(datas[0])
        assert lp._highs.basis is not None
        for other in fresh + [copy.deepcopy(lp)]:  # copied after a solve too: cold, its own HiGHS
            assert other._highs.h is not lp._highs.h and other._highs.basis is None
            assert np.array_equal(other.solve(datas[0]).p, first.p)


def test_smoothing_removes_the_bang_bang_jerk_of_the_closed_loop(spec):
    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.plant import SimulatedPlant

    out = {}
    for solver in ("highs", "spline"):
        for sm in (0.0, 3.0):
            # the sequence's trust-region LPs (the one-solve linearizations land on smoother vertices even without the cost)
            r = ClosedLoop(Circle(5.0), _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None), smoothing=sm, solver=solver, linearization="sequential").run("physics")
            jerk = np.abs(np.diff(r.x_d, 3, axis=0)).max(axis=1) / TS**3
            moving = np.flatnonzero(np.diff(r.p) > 0)
            out[solver, sm] = (np.percentile(jerk, 99), (moving[-1] - moving[0]) * TS)
    # per sample, measured: p99 axis jerk 396 -> 15 m/s³, cycle 1.12 -> 1.08 s (the accelerations switched sign every sample)
    assert out["highs", 3.0][0] < 0.1 * out["highs", 0.0][0]
    assert out["highs", 3.0][1] <= out["highs", 0.0][1]
    # on B-spline coefficients the plan cannot switch every sample even without the cost
    # (measured: 82 m/s³, 0.21 of the per-sample LP's), and the cost still lowers it (49 m/s³)
    assert out["spline", 0.0][0] < 0.25 * out["highs", 0.0][0]
    assert out["spline", 3.0][0] < out["spline", 0.0][0]


def test_lookahead_keeps_the_precompensated_commands_from_bursting(spec):
    """Without the look-ahead LPFBS pre-compensates the plan's braking tail, which then does not come:
    at the square's corners the commands catch up above the feed limit; with it they stay at the
    feed limit. Measured (commanded mm/s, encoder contour error µm, without / with): linearized at the
    previous plan's tail (``tail``), per sample 94 / 31 mm/s, 156 / 32 µm, on B-spline coefficients
    51 / 30 mm/s, 99 / 30 µm; at ``warm`` (whose guess slows down before the corners, so that its
    plans brake less late) per sample 37 / 31 mm/s, 57 / 26 µm, on B-spline coefficients 62 / 30 mm/s,
    144 / 32 µm."""
    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.path.distance import PathDistance

    path = square(10.0)
    out = {}
    for lin in ("tail", "warm"):
        for solver in ("highs", "spline"):
            for la in (False, True):
                r = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=0.12, path_jerk_mm_s3=None), lookahead=la, solver=solver, linearization=lin).run("physics")
                assert r.completed and r.p[-1] == pytest.approx(1.0)
                out[lin, solver, la] = (np.linalg.norm(np.diff(r.x_c, axis=0), axis=1).max() / TS, PathDistance(path)(r.x_enc).max())
    for lin in ("tail", "warm"):
        for solver in ("highs", "spline"):
            assert out[lin, solver, True][0] < 1.1 * 30.0
            assert out[lin, solver, False][0] > 1.1 * 30.0
    assert out["tail", "highs", False][0] > 2 * 30.0 and out["tail", "spline", False][0] > 1.5 * 30.0 and out["warm", "spline", False][0] > 1.5 * 30.0
    for key in (("tail", "highs"), ("tail", "spline"), ("warm", "spline")):
        assert out[(*key, True)][1] < 0.5 * out[(*key, False)][1]


@pytest.mark.parametrize("path", [line(20.0), Circle(5.0), square(10.0)], ids=["line", "circle", "square"])
def test_closed_loop_audits_every_lp_solution_and_holds_the_limits_at_the_servo_rate(path, spec):
    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.plant import SimulatedPlant

    lim = Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None)
    r = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=lim).run("physics", audit_every=True, max_windows=2000)
    assert r.completed and not r.fallbacks
    assert r.audit_failures == []  # every LP solution, re-checked by audit()
    assert r.p[-1] == pytest.approx(1.0)
    v = np.linalg.norm(np.diff(r.x_d, axis=0), axis=1) / TS
    acc = np.abs(np.diff(r.x_d, 2, axis=0)) / TS**2
    assert v.max() <= 30.0 * 1.01 and acc.max() <= 1000.0 * 1.01  # on the true path f(p), not the linearization


@pytest.mark.parametrize("contour_slack", [float("inf"), 0.1], ids=["soft-contour-rows", "bounded-contour-slack"])
def test_an_infeasible_contour_limit_stops_the_machine_with_a_clear_report(spec, contour_slack):
    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.twin.hybrid import HybridModel

    path = square(10.0)
    models = _models(spec)
    # the twin learns the machine's errors on a physics-based cycle; 1 nm is below what it predicts even at rest
    phys = ClosedLoop(path, models, plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(path_jerk_mm_s3=None)).run("physics")
    twins = {a: HybridModel(2, 30).fit(phys.x_pred[:, i], phys.x_enc[:, i]) for i, a in enumerate("xy")}
    r = ClosedLoop(path, models, plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=1e-6, path_jerk_mm_s3=None), twins=twins, contour_slack=contour_slack).run("dt", max_windows=400)
    assert not r.completed and r.message.startswith("stopped at p = ") and r.message.endswith("the machine was brought to rest")
    assert "the contour limit 1e-06 mm cannot be met (predicted " in r.message
    assert len(r.contour_exceeded) >= 10 and all(e["predicted_mm"] > e["limit_mm"] for e in r.contour_exceeded)
    if np.isfinite(contour_slack):  # hard rows beyond the slack: the LP is infeasible, each fallback recorded with its reason
        assert r.fallbacks and all(f["reason"].startswith("LP infeasible") for f in r.fallbacks)
    assert r.p[-1] < 1.0 and np.ptp(r.p[-30:]) == 0
    # at rest: over the last window the command moves by less than a tenth of the encoder's resolution
    assert np.ptp(r.x_c[-30:], axis=0).max() < 0.1 * spec.encoder.resolution_mm


def test_comparison_on_a_square_reports_every_method_with_audited_limits(spec):
    from workbench.feedrate.compare import run_comparison

    c = run_comparison(square(10.0), spec, _models(spec), scenario="air", limits=replace(LIMITS, e_max_mm=0.12, path_jerk_m_s3=math.inf), loop=replace(LOOP, bisection_steps=3))
    assert list(c.metrics) == ["conservative", "physics", "dt", "oracle"]
    for m in c.metrics.values():
        for key in ("cycle_time_s", "max_contour_error_mm", "p99_contour_error_mm", "rms_contour_error_mm", "tolerance_violation_samples",
                    "rms_prediction_error_mm", "max_feed_mm_s", "max_axis_accel_mm_s2", "lp_solve_ms", "compute_time_s", "motion_time_s", "fallbacks",
                    "feed_total_variation_mm_s", "path_jerk_p99_m_s3"):  # fmt: skip
            assert key in m
        assert m["limits_within_1pct"] and m["audit_failures"] == 0 and m["cycle_time_s"] > 0
    assert c.metrics["conservative"]["scale"] is not None and c.metrics["conservative"]["bisection"]
    # the twin, and the oracle's (the true linear dynamics under it), predict the measured positions
    # far better than the physics model alone; the misses of every planned contour prediction are recorded.
    # Between the twin and the oracle there is no order on this short square: under last-bit changes
    # (benchmarks/results/bench_variation.txt: BLAS kernels, numpy SIMD, threads) the oracle's largest
    # RMS prediction error spans 0.0064-0.0087 mm and the twin's 0.0067-0.0075 mm, either one lower;
    # both stay below 0.06 of the physics model's 0.167 mm, held here at 0.1
    physics = max(c.metrics["physics"]["rms_prediction_error_mm"].values())
    for m in ("dt", "oracle"):
        assert max(c.metrics[m]["rms_prediction_error_mm"].values()) < 0.1 * physics, m
    for m in ("physics", "dt", "oracle"):
        assert c.runs[m].contour_miss_mm.size == c.runs[m].p.size - 30  # every window run after the first
        assert set(c.metrics[m]["predicted_minus_measured_contour_mm"]) == {"min", "p1", "p50", "p99", "max"}
    assert {a: v["n2"] for a, v in c.runs["dt"].extra["twin_lags"].items()}.keys() == {"x", "y"}
    # each window's compute: one figure per window, summing to the run's, against the window's motion
    assert "window_compute_ms" not in c.metrics["conservative"]
    for m in ("physics", "dt", "oracle"):
        r, wc = c.runs[m], c.metrics[m]["window_compute_ms"]
        assert len(r.window_compute_ms) == r.p.size // 30 and np.isclose(sum(r.window_compute_ms) / 1e3, r.compute_s)
        assert wc["window_ms"] == pytest.approx(30 * spec.ts * 1e3) and wc["median"] <= wc["p99"] <= wc["max"] == pytest.approx(max(r.window_compute_ms))
        assert wc["max_over_window"] == pytest.approx(wc["max"] / wc["window_ms"]) and wc["over_window"] == sum(w > wc["window_ms"] for w in r.window_compute_ms)
        # each window's solves add up to the run's; a window past the one-solve starts (two starts, a Newton step each) ran the sequence
        assert sum(r.window_solves) == len(r.solve_ms) and wc["max_solves"] == max(r.window_solves)
        assert all(seq for n, seq in zip(r.window_solves, r.window_sequence) if n > 4) and wc["sequence_windows"] == sum(r.window_sequence)
        assert 0.0 <= wc["sequence_share"] <= 1.0
    # the adaptive margin holds every window of DT and oracle below the tolerance less the guard
    # (the measured spread between runs that differ in their last bits), and each run has a verdict
    assert c.settings["margin_guard"] == LOOP.margin_guard > 0
    for m in ("dt", "oracle"):
        assert c.metrics[m]["e_window_mm"]["max"] <= 0.15 * (1 - LOOP.margin_guard) + 1e-12, m
    tries = c.metrics["oracle"]["oracle_tries"]
    assert tries[0]["margin_guard"] == LOOP.margin_guard and c.metrics["oracle"]["oracle_margin_guard"] == tries[-1]["margin_guard"]
    assert c.metrics["oracle"]["oracle_holds"] == (c.metrics["oracle"]["tolerance_violation_samples"] == 0) and (len(tries) == 1 or tries[-2]["max_contour_error_mm"] > 0.15)
    for m, d in c.metrics.items():
        assert d["tolerance_headroom_mm"] == pytest.approx(0.15 - d["max_contour_error_mm"])
        assert d["verdict"] == ("over" if d["tolerance_violation_samples"] else "marginal" if d["tolerance_headroom_mm"] < LOOP.margin_guard * 0.15 else "holds"), m


def test_a_verdict_is_marginal_within_the_measured_spread_of_the_tolerance():
    from workbench.feedrate.compare import verdict

    assert verdict(0.149, 0.15, 0.0165) == "marginal" and verdict(0.1336, 0.15, 0.0165) == "marginal"
    assert verdict(0.1330, 0.15, 0.0165) == "holds" and verdict(0.1501, 0.15, 0.0165) == "over"
    assert verdict(0.15, 0.15, 0.0) == "holds"  # no spread: at the tolerance is within it


def test_the_oracle_raises_its_own_guard_until_it_holds():
    """Issue 37: the oracle's rule for its own margin, never from the DT's result: held, it stops;
    over, the guard rises by the overshoot and one measured spread, at most to 0.5."""
    from workbench.feedrate.compare import oracle_next_guard

    assert oracle_next_guard(0.11, 0.149, 0.15, 0.11) is None
    assert oracle_next_guard(0.11, 0.165, 0.15, 0.11) == pytest.approx(0.11 + 0.1 + 0.11)
    assert oracle_next_guard(0.45, 0.3, 0.15, 0.11) == 0.5 and oracle_next_guard(0.5, 0.3, 0.15, 0.11) is None
    assert oracle_next_guard(0.0, 0.151, 0.15, 0.0) == pytest.approx(0.0 + 0.001 / 0.15 + 0.01)  # no spread: at least 1 %


def test_the_margin_guard_is_checked():
    from workbench.errors import FeedrateError
    from workbench.feedrate.compare import run_comparison

    with pytest.raises(FeedrateError, match="margin_guard"):
        run_comparison(square(10.0), None, {}, scenario="air", limits=replace(LIMITS, e_max_mm=0.12, path_jerk_m_s3=math.inf), loop=replace(LOOP, margin_guard=0.9))


@pytest.mark.slow
def test_butterfly_air_pipeline_writes_the_comparison_metrics(tmp_path):
    import json
    from pathlib import Path

    from workbench.pipeline import load_pipeline, run_pipeline

    repo = Path(__file__).resolve().parent.parent
    result = run_pipeline(load_pipeline(repo / "pipelines" / "butterfly_air.toml"), tmp_path / "r", cache_dir=tmp_path / "c")
    m = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]["report"]
    assert m["tolerance_mm"] == 0.15 and m["e_max_mm"] == 0.12 and m["scenario"] == "air"
    assert m["settings"]["models"] == "identified"  # the analyst's chain: Ĝ from the machine's own feed-chirp test
    for method in ("conservative", "physics", "dt"):
        d = m[method]
        for key in ("cycle_time_s", "max_contour_error_mm", "p99_contour_error_mm", "rms_contour_error_mm", "tolerance_violation_samples",
                    "rms_prediction_error_mm", "max_feed_mm_s", "max_axis_accel_mm_s2", "lp_solve_ms", "compute_time_s", "motion_time_s", "fallbacks"):  # fmt: skip
            assert key in d
        assert d["limits_within_1pct"] and d["audit_failures"] == 0
    assert m["conservative"]["tolerance_violation_samples"] == 0  # the bisection's job
    assert m["dt"]["tolerance_violation_samples"] == 0  # the must-show (air): the DT-based run meets the tolerance at every sample


def test_one_solve_at_the_free_run_where_it_holds_and_the_sequence_elsewhere(spec):
    """linearization = warm (where the plan will likely go: WindowPlanner.ahead), tail (the previous
    plan's tail), cruise (the entry speed held) or free (the free run): the one solve over the whole horizon (and its Newton step) is taken where it holds on
    the true path, so fewer solves per window than the sequence alone, every solution audited, the
    limits held on the true path, and the cycle within a few percent of the sequence's."""
    from workbench.errors import FeedrateError
    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.plant import SimulatedPlant

    lim = Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None)
    out = {}
    for name, path in (("line", line(20.0)), ("square", square(10.0))):
        for lin in ("cruise", "warm", "tail", "free", "sequential"):
            r = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=lim, linearization=lin).run("physics", audit_every=True, max_windows=2000)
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
        ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=lim, linearization="newton")


def test_machining_on_a_machine_whose_tooth_passing_is_above_nyquist(tmp_path):
    """Issue 19: compliant_gantry spins 9000 rpm with 3 flutes: the tooth passing (450 Hz) shows at
    50 Hz on the 500 Hz controller. The machining comparison runs with the internal model at the
    spindle's 1x and its alias, the report says where each frequency came from, and the twin
    predicts the measured error far better than the physics model."""
    import json
    from pathlib import Path

    from workbench.pipeline import load_pipeline, run_pipeline

    repo = Path(__file__).resolve().parent.parent
    plan = load_pipeline(
        repo / "pipelines" / "butterfly_machining.toml",
        overrides=["comparison.spindle_harmonics=[1,3]", 'comparison.methods=["physics","dt"]'],
        machine=repo / "datasets" / "machines" / "compliant_gantry.toml",
    )
    result = run_pipeline(plan, tmp_path / "r", cache_dir=tmp_path / "c")
    m = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]["report"]
    assert sorted(round(f, 6) for f in m["settings"]["internal_model_hz"]) == [50.0, 150.0]
    text = (result.out_dir / "report.md").read_text()
    assert "3x spindle (450 Hz, above the Nyquist frequency: its alias)" in text and "1x spindle (150 Hz)" in text
    dt, ph = m["dt"], m["physics"]
    assert dt["audit_failures"] == 0 and max(dt["rms_prediction_error_mm"].values()) < 0.25 * min(ph["rms_prediction_error_mm"].values())


def test_machining_takes_its_internal_model_from_the_data_by_default(tmp_path):
    """Issue 19: without spindle_harmonics a machining comparison finds the cutting harmonics in the
    pre-training cycle's prediction error: on compliant_gantry the spindle's 150 Hz and the tooth
    passing's alias at 50 Hz, labelled with where they came from (a peak that is no spindle harmonic,
    such as a structural mode's ringing, is named and not used)."""
    import json
    from pathlib import Path

    from workbench.pipeline import load_pipeline, run_pipeline

    repo = Path(__file__).resolve().parent.parent
    text = (repo / "pipelines" / "butterfly_machining.toml").read_text()
    text = "\n".join(line for line in text.splitlines() if "spindle_harmonics" not in line).replace("../", (repo.as_posix() + "/"))
    f = tmp_path / "machining_data.toml"
    f.write_text(text)
    plan = load_pipeline(f, overrides=['comparison.methods=["physics","dt"]'], machine=repo / "datasets" / "machines" / "compliant_gantry.toml")
    assert plan.step("comparison").params["spindle_harmonics"] is None
    result = run_pipeline(plan, tmp_path / "r", cache_dir=tmp_path / "c")
    m = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]["report"]
    assert sorted(round(v, 6) for v in m["settings"]["internal_model_hz"]) == [50.0, 150.0]
    assert any("its alias), found in the pre-training cycle's prediction error" in s for s in m["settings"]["internal_model_sources"])
    assert m["dt"]["audit_failures"] == 0


def test_runs_on_different_seeds_differ_as_real_runs_do(spec):
    """The closed loop's outcome depends on its run's seed (issue 17's seeds): the spindle's angle
    and the gratings' offsets are drawn from it, so two seeds give two machining runs, down to the
    DT-based plan (its twin learns from the encoders); with ``vary = False`` the seed reaches only
    the accelerometer, which the loop does not read: the same plan to the bit."""
    import copy

    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.twin.hybrid import HybridModel

    lim = Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None)
    path = Circle(5.0)
    pre = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="machining", vary=False), limits=lim).run("physics", max_windows=400)
    twins = {a: HybridModel(2, 30).fit(pre.x_pred[:, i], pre.x_enc[:, i]) for i, a in enumerate("xy")}
    out = {}
    for vary in (True, False):
        for seed in (0, 1):
            r = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="machining", seed=seed, vary=vary), limits=lim, twins=copy.deepcopy(twins)).run("dt", max_windows=400)
            out[vary, seed] = r
    assert not np.array_equal(out[True, 0].x_enc, out[True, 1].x_enc)
    assert not np.array_equal(out[True, 0].p, out[True, 1].p)  # the plans themselves differ (measured: even their lengths)
    np.testing.assert_array_equal(out[False, 0].p, out[False, 1].p)
    np.testing.assert_array_equal(out[False, 0].x_enc, out[False, 1].x_enc)


def test_a_smoothing_cost_that_keeps_every_plan_at_rest_is_said(spec):
    """With a path-jerk cost so high that starting and stopping within the horizon costs more than
    the travel, every plan stays at rest: the run ends (brought to rest, not completed) with a
    message that names the setting, not a limit that cannot be met."""
    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.plant import SimulatedPlant

    r = ClosedLoop(line(20.0), _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=0.05), smoothing=30.0).run("physics", max_windows=400)
    assert not r.completed and r.p.max() < 1e-6
    assert "with smoothing = 30 the path-jerk cost" in r.message and "\n" not in r.message
    ok = ClosedLoop(line(20.0), _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=0.05)).run("physics", max_windows=400)
    assert ok.completed


def test_the_planner_prices_the_band_only_up_to_the_tolerance_and_only_where_asked():
    """The band the planner hands its LP: the tolerance less the window's limit (never negative),
    times the LP's aim (1 - aim_below), and none without a tolerance or with an infinite price (then
    the LP has no band columns: the exact penalty from the limit on)."""
    from workbench.feedrate.planner import WindowPlanner

    path = Circle(20.0)
    lim = Limits.from_settings(e_max_mm=0.12)

    def planner(**kw):
        return WindowPlanner(path, ts=TS, limits=lim, n_w=30, n_tail=30, n_rest=30, **kw)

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
    maps = {a: (np.zeros((90, 60)), np.zeros(90)) for a in "xy"}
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
        pl = WindowPlanner(path, ts=TS, limits=lim, n_w=30, n_tail=30, n_rest=30)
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
        pl = WindowPlanner(path, ts=TS, limits=lim, n_w=30, n_tail=30, n_rest=30, linearization=lin)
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


def test_each_windows_compute_is_held_to_the_windows_motion():
    from workbench.feedrate.compare import _window_compute

    wc = _window_compute([1.0, 2.0, 100.0, 3.0], motion_ms=200.0, solves=[1, 1, 17, 2], sequence=[False, False, True, False])  # four windows of 50 ms
    assert wc["window_ms"] == 50.0 and wc["median"] == 2.5 and wc["max"] == 100.0 and wc["first"] == 1.0
    assert _window_compute([], motion_ms=0.0) == {}
    assert wc["max_solves"] == 17 and wc["sequence_windows"] == 1 and wc["sequence_share"] == pytest.approx(100.0 / 106.0)
    assert wc["max_over_window"] == 2.0 and wc["over_window"] == 1
    assert _window_compute([50.0], motion_ms=50.0)["over_window"] == 0  # as long as the window is in time


def test_a_recorded_run_replayed_under_its_own_commands_gives_the_same_run_and_other_commands_are_refused(spec):
    """The plant behind its interface (issue 18): the DT-based loop run on the simulated machine,
    then on the replay of that run's commands and encoders, gives the same run to the bit (the loop
    depends on the plant only through it); a loop whose commands differ (another feed limit) is
    stopped at the first sample that differs, with a message naming it; the recording is not changed."""
    import copy

    from workbench.errors import PlantError
    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.plant import Plant, ReplayPlant, SimulatedPlant
    from workbench.twin.hybrid import HybridModel

    lim = Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None)
    path = Circle(5.0)
    pre = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="machining"), limits=lim).run("physics", max_windows=400)
    twins = {a: HybridModel(2, 30).fit(pre.x_pred[:, i], pre.x_enc[:, i]) for i, a in enumerate("xy")}
    real = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="machining"), limits=lim, twins=copy.deepcopy(twins)).run("dt", max_windows=400)
    replay = ReplayPlant.from_run(real, ts=spec.ts)
    assert isinstance(replay, Plant) and replay.samples == real.p.size
    again = ClosedLoop(path, _models(spec), plant=replay, limits=lim, twins=copy.deepcopy(twins)).run("dt", max_windows=400)
    for k in ("p", "x_d", "x_c", "x_enc", "x_pred"):
        assert np.array_equal(getattr(again, k), getattr(real, k)), k
    assert again.completed and len(again.solve_ms) == len(real.solve_ms)
    other = ClosedLoop(path, _models(spec), plant=ReplayPlant.from_run(real, ts=spec.ts), limits=Limits(20.0, 1000.0, e_max_mm=0.05), twins=copy.deepcopy(twins))
    with pytest.raises(PlantError, match=r"the recorded dt run: the commands differ from the recorded ones at sample \d+ \(axis [xy]: .* mm against .* mm, [+-]\S+ mm off, beyond 1e-09 mm\)"):
        other.run("dt", max_windows=400)
    with pytest.raises(PlantError, match="ts 0.001 s, but the run was recorded every 0.002 s"):
        ReplayPlant.from_run(real, ts=0.001)
    assert ReplayPlant.from_run(real).ts == spec.ts  # the run's own


def test_a_replay_keeps_its_recording_and_refuses_batches_it_cannot_answer():
    from workbench.errors import PlantError
    from workbench.feedrate.plant import ReplayPlant

    cmd, enc = {"x": np.array([0.0, 0.1, 0.2]), "y": np.zeros(3)}, {"x": np.array([0.0, 0.05, 0.15]), "y": np.zeros(3)}
    plant = ReplayPlant(cmd, enc, ts=0.002)
    cmd["x"][1], enc["x"][1] = 9.0, 9.0  # the caller's arrays change: the replay does not
    out = plant.step({"x": np.array([0.0, 0.1]), "y": np.zeros(2)})
    assert out["x"].tolist() == [0.0, 0.05]
    out["x"][0] = 7.0  # nor when what it returned is written to
    plant.reset({"x": 0.0, "y": 0.0})  # from the first sample again
    assert plant.step({"x": np.array([0.0, 0.1, 0.2]), "y": np.zeros(3)})["x"].tolist() == [0.0, 0.05, 0.15]
    plant.reset({"x": 0.0, "y": 0.0})
    with pytest.raises(PlantError, match=r"at sample 1 \(axis x: nan mm against 0.1 mm"):  # NaN commands differ
        plant.step({"x": np.array([0.0, np.nan]), "y": np.zeros(2)})
    with pytest.raises(PlantError, match=r"at sample 0 \(axis x: 1e-06 mm against 0 mm, \+1e-06 mm off, beyond 1e-09 mm\)"):
        plant.step({"x": np.array([1e-6]), "y": np.zeros(1)})
    with pytest.raises(PlantError, match=r"axis y: expected a 1-D batch of 2 commands \(as axis x\), found shape \(3,\)"):
        plant.step({"x": np.zeros(2), "y": np.zeros(3)})
    with pytest.raises(PlantError, match=r"axis x: expected a 1-D batch of 3 commands \(as axis x\), found shape \(3, 1\)"):
        plant.step({"x": np.zeros((3, 1)), "y": np.zeros(3)})
    with pytest.raises(PlantError, match="commands for axes"):
        plant.step({"x": np.zeros(1)})
    plant.step({"x": np.array([0.0, 0.1]), "y": np.zeros(2)})
    with pytest.raises(PlantError, match=r"it has 3 samples \(0 to 2\); the loop asked for samples 2 to 3"):
        plant.step({"x": np.zeros(2), "y": np.zeros(2)})
    # recordings and settings it cannot replay with
    with pytest.raises(PlantError, match="axis y encoder positions: non-finite sample at 1"):
        ReplayPlant({"x": [0.0, 0.1], "y": [0.0, 0.0]}, {"x": [0.0, 0.05], "y": [0.0, np.nan]}, ts=0.002)
    with pytest.raises(PlantError, match="expected the same axes"):
        ReplayPlant({"x": [0.0]}, {"y": [0.0]}, ts=0.002)
    with pytest.raises(PlantError, match="no axes"):
        ReplayPlant({}, {}, ts=0.002)
    with pytest.raises(PlantError, match=r"axis x encoder positions: expected a 1-D array of 2 samples, found shape \(3,\)"):
        ReplayPlant({"x": [0.0, 0.1]}, {"x": [0.0, 0.05, 0.1]}, ts=0.002)
    for bad in (None, "0.002", 0.0, -1.0, np.nan):
        with pytest.raises(PlantError, match="ts: expected a positive sample period"):
            ReplayPlant({"x": [0.0]}, {"x": [0.0]}, ts=bad)
    for bad in (-1e-9, np.nan, "0"):
        with pytest.raises(PlantError, match="atol_mm: expected a tolerance >= 0 mm"):
            ReplayPlant({"x": [0.0]}, {"x": [0.0]}, ts=0.002, atol_mm=bad)


def test_the_sequence_windows_are_those_whose_one_solve_starts_all_failed(spec):
    """``window_sequence`` marks exactly the windows whose plan went past the one-solve starts: every
    window of the sequential linearization, none on a straight line at the warm guess (one solve a
    window there, tests above), and the marked windows hold every window of more than four solves."""
    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.plant import SimulatedPlant

    lim = Limits.from_settings(e_max_mm=0.12, path_jerk_mm_s3=None)
    for path, lin, expect in ((line(20.0), "sequential", "all"), (line(20.0), "warm", "none"), (square(10.0), "warm", "some")):
        r = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=lim, linearization=lin).run("physics", max_windows=400)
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
    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.compare import run_metrics
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.path.distance import PathDistance

    lim = Limits.from_settings(e_max_mm=0.12, path_jerk_mm_s3=None)
    path = square(10.0)

    def run(deadline_ms):
        r = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=lim, deadline_ms=deadline_ms).run("physics", max_windows=400, audit_every=True)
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
            ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=lim, deadline_ms=bad)
    # the sequence itself: past the deadline, after a plan of its own that holds, no solve starts
    planner = ClosedLoop(path, _models(spec), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(path_jerk_mm_s3=None)).planner
    p_hist, v = np.zeros(3), 30.0 * spec.ts / path.length_mm
    ref = planner.free_run(p_hist)
    for held, deadline, solves in ((True, 0.0, 0), (False, 0.0, 1), (True, None, 1)):  # perf_counter() >= 0: always past
        planner.deadline, solve_ms = deadline, []
        planner.slp(0, p_hist, ref, None, 4 * v, 1, solve_ms, [], False, feasible_start=True, held=held)
        assert len(solve_ms) == solves, (held, deadline)

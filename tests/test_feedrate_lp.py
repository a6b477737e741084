"""The windowed feedrate LP (issue 7): each formulation against the cvxpy reference and an
independent audit of every constraint, the priced band and the smoothing, the B-spline basis."""

from __future__ import annotations

import numpy as np
import pytest
from feedrate_helpers import FORMS, TS, _pair, _window

from workbench.feedrate.lp import Limits, MatrixLP, SplineLP, WindowData, audit, spline_basis
from workbench.path.shapes import Circle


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


def test_each_limit_object_gives_rows_equal_to_its_values_on_the_linearized_positions():
    """The rows every LP form reads (``G p + k`` within ``[lo, hi]``) against the values the audit,
    the true-path check and the metrics read (plain differences of the positions), on one window:
    the same limit in both views, and the bounds its limit in the rows' units."""
    from workbench.feedrate.constraints import axis_limits, contour_limit, difference_matrix, feed_limit, path_jerk_limit

    path = Circle(20.0)
    L, n = path.length_mm, 60
    lim = Limits.from_settings(j_max_mm_s3=2e6, e_max_mm=0.12, path_jerk_mm_s3=5e4)
    rng = np.random.default_rng(3)
    data = _window(path, n, 0.3, rng, True)
    p = 0.3 + np.cumsum(rng.uniform(0, 1e-3, n))
    xs = np.concatenate([data.x_hist, data.a + data.fp * p[:, None]])
    pp = np.concatenate([data.p_hist, p])
    kinds = set()
    for c in axis_limits(lim):
        rows = c.matrix(data, difference_matrix(n, c.order)) @ p + c.offset(data, n)
        np.testing.assert_allclose(np.abs(rows) / TS**c.order, c.values(xs, TS), rtol=1e-6, atol=1e-6)
        assert c.bounds(TS) == (-c.limit * TS**c.order, c.limit * TS**c.order)
        kinds.add(c.name)
    assert kinds == {"acceleration x", "acceleration y", "jerk x", "jerk y"}
    for c in (feed_limit(lim), path_jerk_limit(lim)):
        rows = c.matrix(data, difference_matrix(n, c.order)) @ p + c.offset(data, n)
        np.testing.assert_allclose(rows * L / TS**c.order, c.values(pp, TS, L), rtol=1e-6, atol=1e-6)
        lo, hi = c.bounds(TS, L)
        assert hi * L / TS**c.order == pytest.approx(c.hi) and lo * L / TS**c.order == pytest.approx(c.lo)
    assert feed_limit(lim).hi == lim.v_max_mm_s and feed_limit(lim).lo == 0.0
    c = contour_limit(lim)
    np.testing.assert_array_equal(np.abs(c.matrix(data) @ p + c.offset(data)), c.values(p, data))
    assert c.bounds(data) == (-0.12, 0.12)
    # without a jerk, contour or path-jerk limit, those objects are absent
    bare = Limits.from_settings(path_jerk_mm_s3=None)
    assert [c.name for c in axis_limits(bare)] == ["acceleration x", "acceleration y"]
    assert contour_limit(bare) is None and path_jerk_limit(bare) is None

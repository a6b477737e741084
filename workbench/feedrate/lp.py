"""The windowed feedrate LP (seed Eqs. 10-13), built once with cvxpy parameters and solved by HiGHS.

Per window the decision is the path variable ``p`` over a horizon of ``n_h`` samples (the
committed window of ``n_w`` and a tail); maximize ``Σ p`` subject to

- monotonicity ``p(t-1) <= p(t) <= 1`` (from the last committed sample on);
- feed ``D[p] <= V_max Ts / L``;
- axis accelerations ``|D²[x_d]| <= A_max Ts²`` (and optionally jerk ``|D³[x_d]| <= J_max Ts³``)
  with ``x_d = f(p_e) + f'(p_e)(p - p_e)`` (Eq. 10) continued from the committed history, so that
  position, velocity and acceleration are continuous between windows;
- contour error ``|-sin θ ε̃x + cos θ ε̃y| <= E_max`` (Eqs. 12-13) where the servo model's
  affine map gives ``ε̃ = x_d - x̃ = M p + m`` per axis; ``E_max = inf`` leaves it out;
- a trust region ``p_lo <= p <= p_hi`` around the linearization point (sequential LP);
- terminal condition: the horizon ends at rest (its last three samples equal), so a plan can
  always be followed to a stop: the fallback when a later solve fails. The contour rows may go on
  past the horizon (``n_contour`` > ``n_h`` rows of ``C``): the caller's rows for samples at rest
  after it, so that the error the stop leaves behind (a lightly damped mode rings on) is held too.

The axis-acceleration (and jerk) rows have a bounded, heavily penalized slack of at most
``slack`` (1 %) of their limit: linearized at the previous plan (which held on the true path
within that 1 %), the LP stays feasible where the exact limit would make it infeasible by a hair.
The slack's bound is part of the audited constraint, and the limits' must-show tolerance. The
contour rows' slack is bounded by ``contour_slack`` (a fraction of E_max), or unbounded
(``contour_slack = inf``: soft rows, an exact penalty — a solution that can hold them does; the
caller records where a plan exceeds them). With a finite ``contour_price`` (None or inf: none) and a window's
``e_band_mm``, the first ``e_band_mm`` of a row's excess is priced instead, in travel (see
:func:`_price_cost`), and only the excess beyond it has the exact penalty: the closed loop's band is
the room between the window's limit and the tolerance.

``smoothing > 0`` subtracts a cost of the path jerk ``Σ|D³p|`` from the objective (see
:func:`_smoothing_cost`): without it the optimum is bang-bang at the sample rate.

Every limit's rows come from its object in :mod:`workbench.feedrate.constraints` (``lo <= G p + k
<= hi``), in each form: :class:`SplineLP` (the loop's default), :class:`MatrixLP` and the cvxpy
reference :class:`WindowLP`. The formulation is kept apart from the data of a window
(:class:`WindowData`); :func:`audit` re-checks a solution against every constraint
independently of the solver, from the positions (each object's ``values``), not from the rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from workbench.feedrate.constraints import (
    N_HIST,
    PathLimit,
    axis_limits,
    contour_limit,
    difference_matrix,
    feed_limit,
    path_jerk_limit,
    unit,
)
from workbench.feedrate.settings import LIMITS, LOOP, LimitSettings


def _soft_fraction(contour_slack: float) -> float:
    """The slack fraction a contour row's penalty is scaled by (an unbounded slack: as 10 %)."""
    return contour_slack if np.isfinite(contour_slack) else 0.1


def is_priced(contour_price: float | None) -> bool:
    """Whether ``contour_price`` asks for a priced band (None or inf: the exact penalty throughout)."""
    return contour_price is not None and bool(np.isfinite(contour_price))


def _price_cost(contour_price: float, v_step: float, e_max_mm: float) -> float:
    """Cost per mm of a contour row's excess in its priced band: an excess of 1 % of ``e_max_mm`` on
    one sample costs ``contour_price`` samples of travel at the feed limit (the objective counts
    progress in p, ``v_step`` per sample at the feed limit)."""
    return contour_price * v_step / (0.01 * e_max_mm)


def _smoothing_cost(smoothing: float, jerk_mm_s3: float, v_step: float, ts: float, length_mm: float) -> float:
    """Cost per unit of ``|D³p|``: a path jerk of ``jerk_mm_s3`` for one sample costs ``smoothing``
    samples of travel at the feed limit (the objective counts progress in p)."""
    return smoothing * v_step / (jerk_mm_s3 * ts**3 / length_mm)


@dataclass(frozen=True)
class Limits:
    """Kinematic and contour limits (internal units: mm, s). ``e_max_mm = inf``: no contour limit.

    ``j_max_mm_s3``: per-axis jerk (rows on the linearized positions); ``path_jerk_mm_s3``: jerk
    along the path, ``|D³p| L / Ts³`` (exact: linear in p, no linearization).
    """

    v_max_mm_s: float
    a_max_mm_s2: float
    j_max_mm_s3: float | None = None
    e_max_mm: float = float("inf")
    path_jerk_mm_s3: float | None = None

    @classmethod
    def from_settings(cls, settings: LimitSettings | None = None, **overrides) -> Limits:
        """The limits of ``settings`` (a :class:`~workbench.feedrate.settings.LimitSettings`, default
        the product's ``LIMITS``) in internal units: its m/s² and m/s³ in mm; its path jerk left out
        is the conservative profile's (A_max over its jerk time), inf is none; its E_max left out is
        none (inf). ``overrides``: fields of :class:`Limits` (internal units) that replace what the
        settings give."""
        s = LIMITS if settings is None else settings
        if s.path_jerk_m_s3 is None:
            path_jerk = s.a_max_m_s2 * 1e3 / s.jerk_time_s
        else:
            path_jerk = None if math.isinf(s.path_jerk_m_s3) else s.path_jerk_m_s3 * 1e3
        limits = cls(
            s.v_max_mm_s, s.a_max_m_s2 * 1e3, None if s.j_max_m_s3 is None else s.j_max_m_s3 * 1e3,
            float("inf") if s.e_max_mm is None else s.e_max_mm, path_jerk_mm_s3=path_jerk,
        )  # fmt: skip
        return replace(limits, **overrides)


@dataclass
class WindowData:
    """What one window's LP needs (arrays over the horizon ``n_h`` unless said otherwise).

    ``p_hist``: the last three committed p (oldest first); ``x_hist``: (3, 2) their positions;
    ``fp``: (n_h, 2) f'(p_e); ``a``: (n_h, 2) f(p_e) - f'(p_e) p_e; ``C``, ``d``: the contour rows
    ``C p + d`` ((n_c, n_h) and (n_c,): the horizon's samples, then those at rest after it; None
    without a contour limit).
    """

    p_hist: np.ndarray
    x_hist: np.ndarray
    fp: np.ndarray
    a: np.ndarray
    C: np.ndarray | None = None
    d: np.ndarray | None = None
    p_lo: np.ndarray | None = None  # trust region (None: none)
    p_hi: np.ndarray | None = None
    e_max_mm: float | None = None  # this window's contour limit (None: the LP's own)
    e_band_mm: float | None = None  # the excess over it that is priced, not penalized (mm; None: none; needs a finite contour_price)


@dataclass(frozen=True)
class Solution:
    """An LP outcome: ``status`` is cvxpy's (``"optimal"`` or what went wrong), ``p`` the plan (None if none)."""

    status: str
    p: np.ndarray | None
    solve_s: float


class WindowLP:
    """The LP of one window, built once (DPP); :meth:`solve` sets the parameters and solves."""

    def __init__(self, n_h: int, *, ts: float, length_mm: float, limits: Limits, slack: float = 0.01, contour_slack: float | None = None, smoothing: float, smoothing_jerk_mm_s3: float = 5e4, n_contour: int | None = None, knot_spacing: int | None = None, contour_price: float | None = None):
        import cvxpy as cp

        self.n_h, self.ts, self.length_mm, self.limits, self.slack = n_h, ts, length_mm, limits, slack
        self.contour_slack = slack if contour_slack is None else contour_slack
        self.has_contour = bool(np.isfinite(limits.e_max_mm))
        self.has_band = self.has_contour and is_priced(contour_price)  # the priced band (see _price_cost), before the penalized slack
        # ``knot_spacing``: the LP of :class:`SplineLP` (p = B c, the path-jerk cost bounded per knot
        # span), its reference
        self.knot_spacing = knot_spacing
        if knot_spacing is None:
            p = cp.Variable(n_h, name="p")
        else:
            B = spline_basis(n_h, knot_spacing)
            self.coef = cp.Variable(B.shape[1], name="c")
            p = B @ self.coef
        self.p_hist = cp.Parameter(N_HIST, name="p_hist")
        self.fp = [cp.Parameter(n_h, name=f"fp_{i}") for i in range(2)]
        self.a = [cp.Parameter(n_h, name=f"a_{i}") for i in range(2)]
        self.x_hist = [cp.Parameter(N_HIST, name=f"x_hist_{i}") for i in range(2)]
        feed = feed_limit(limits)
        v_lo, v_step = feed.bounds(ts, length_mm)
        pp = cp.hstack([self.p_hist, p])
        dp = feed.expression(pp)
        cons = {
            "monotone": dp >= v_lo,
            "end": p <= 1,
            "feed": dp <= v_step,
            "terminal": p[n_h - 3: n_h - 1] == p[n_h - 1],
        }
        penalty = 0
        for lim in axis_limits(limits):  # the linearized positions (Eq. 10) continued from the committed ones
            i = lim.axis
            xs = cp.hstack([self.x_hist[i], self.a[i] + cp.multiply(self.fp[i], p)])
            hi = lim.bounds(ts)[1]
            s_ = cp.Variable(n_h, nonneg=True, name=f"slack {lim.name}")
            cons[lim.name] = cp.abs(lim.expression(xs)) <= hi + s_
            cons[f"{lim.name} slack"] = s_ <= slack * hi
            penalty = penalty + cp.sum(s_) / (slack * hi)
        contour = contour_limit(limits)
        if contour is not None:
            n_c = n_h if n_contour is None else n_contour  # the horizon's rows and the rest after it
            self.C = cp.Parameter((n_c, n_h), name="C")
            self.d = cp.Parameter(n_c, name="d")
            sc = cp.Variable(n_c, nonneg=True, name="slack_contour")
            self.e_max = cp.Parameter(nonneg=True, name="e_max")
            band = 0
            if self.has_band:
                sb = cp.Variable(n_c, nonneg=True, name="band_contour")
                self.e_band = cp.Parameter(nonneg=True, name="e_band")
                cons["contour_band"] = sb <= self.e_band
                band = sb
            cons["contour"] = cp.abs(self.C @ p + self.d) <= self.e_max + sc + band
            if np.isfinite(self.contour_slack):
                cons["contour_slack"] = sc <= self.contour_slack * self.e_max
            penalty = penalty + cp.sum(sc) / (_soft_fraction(self.contour_slack) * limits.e_max_mm)
        self.p_lo = cp.Parameter(n_h, name="p_lo")
        self.p_hi = cp.Parameter(n_h, name="p_hi")
        cons["trust_lo"] = p >= self.p_lo
        cons["trust_hi"] = p <= self.p_hi
        self.constraints = cons
        self.p = p
        # a full slack on one row costs 1000: far more than the horizon's whole progress (< n_h)
        objective = cp.sum(p) - 1e3 * penalty
        if self.has_band:
            objective = objective - _price_cost(contour_price, v_step, limits.e_max_mm) * cp.sum(sb)
        self.smoothing = smoothing
        pj = path_jerk_limit(limits)
        path_jerk = (pj or PathLimit("path jerk", 3, -np.inf, np.inf)).expression(pp)
        if pj is not None:
            cons["path_jerk"] = cp.abs(path_jerk) <= pj.bounds(ts, length_mm)[1]
        if smoothing > 0:
            cost = _smoothing_cost(smoothing, smoothing_jerk_mm_s3, v_step, ts, length_mm)
            if knot_spacing is None:
                objective = objective - cost * cp.sum(cp.abs(path_jerk))
            else:  # one bound per knot span (as SplineLP)
                span = np.minimum(np.arange(n_h) // knot_spacing, B.shape[1] - 4)
                w = cp.Variable(int(span.max()) + 1, nonneg=True, name="w")
                cons["path_jerk_span"] = cp.abs(path_jerk) <= w[span]
                objective = objective - cost * (np.bincount(span) @ w)
        self.problem = cp.Problem(cp.Maximize(objective), list(cons.values()))
        if not self.problem.is_dpp():  # pragma: no cover - a formulation bug
            raise RuntimeError("the window LP is not DPP")

    def solve(self, data: WindowData) -> Solution:
        import time

        import cvxpy as cp

        self.p_hist.value = np.asarray(data.p_hist, dtype=float)
        for i in range(2):
            self.fp[i].value = np.ascontiguousarray(data.fp[:, i])
            self.a[i].value = np.ascontiguousarray(data.a[:, i])
            self.x_hist[i].value = np.ascontiguousarray(data.x_hist[:, i])
        if self.has_contour:
            self.C.value = data.C
            self.d.value = data.d
            self.e_max.value = self.limits.e_max_mm if data.e_max_mm is None else data.e_max_mm
            if self.has_band:
                self.e_band.value = data.e_band_mm or 0.0
        self.p_lo.value = np.full(self.n_h, -1.0) if data.p_lo is None else data.p_lo
        self.p_hi.value = np.full(self.n_h, 2.0) if data.p_hi is None else data.p_hi
        t0 = time.perf_counter()
        try:
            self.problem.solve(solver=cp.HIGHS, warm_start=True)
            status = self.problem.status
        except (cp.error.SolverError, ValueError) as exc:  # cvxpy raises ValueError on a solution it cannot unpack
            status = f"solver error: {exc}"
        dt = time.perf_counter() - t0
        if status != cp.OPTIMAL or self.p.value is None:
            return Solution(status=str(status), p=None, solve_s=dt)
        return Solution(status="optimal", p=np.array(self.p.value, dtype=float).reshape(-1), solve_s=dt)


def audit(p: np.ndarray, data: WindowData, *, ts: float, length_mm: float, limits: Limits, slack: float = 0.01, contour_slack: float | None = None, tol: float = 1e-7) -> list[str]:
    """Every constraint of the window LP re-checked on ``p`` with plain numpy (not the solver's word).

    Acceleration, jerk and contour rows are held to their limit times ``1 + slack`` (the LP's
    bounded slack). ``tol`` is the absolute tolerance of every row in its own units (HiGHS's
    primal feasibility tolerance is 1e-7). Returns the violations (empty if none).
    """
    bad = []
    p = np.asarray(p, dtype=float)
    pp = np.concatenate([data.p_hist, p])
    feed = feed_limit(limits)
    v = feed.values(pp, ts, length_mm)  # the path speed from the last committed sample on (mm/s)
    if (v < feed.lo - tol * length_mm / ts).any():
        bad.append(f"monotonicity: p decreases by {-v.min() * ts / length_mm:.3g}")
    if (p > 1 + tol).any():
        bad.append(f"p beyond 1 by {p.max() - 1:.3g}")
    pj = path_jerk_limit(limits)
    if pj is not None:
        j = np.abs(pj.values(pp, ts, length_mm))
        if (j > pj.hi + tol * length_mm / ts**3).any():
            bad.append(f"path jerk: {j.max():.6g} {unit(3)} > {pj.hi:g}")
    if (v > feed.hi + tol * length_mm / ts).any():
        bad.append(f"feed: {v.max():.6g} {unit(1)} > {feed.hi:g}")
    if data.p_lo is not None and ((p < data.p_lo - tol).any() or (p > data.p_hi + tol).any()):
        bad.append("trust region left")
    if abs(p[-1] - p[-2]) > tol or abs(p[-1] - p[-3]) > tol:
        bad.append("terminal: the horizon does not end at rest")
    xs = np.concatenate([data.x_hist, data.a + data.fp * p[:, None]])  # (3 + n, 2): the linearized positions (Eq. 10) continued from the committed ones
    for lim in sorted(axis_limits(limits), key=lambda c: c.axis):  # by axis: acceleration, jerk
        val = lim.values(xs, ts)
        if (val > lim.limit * (1 + slack) + tol / ts**lim.order).any():
            bad.append(f"{lim.name}: {val.max():.6g} {unit(lim.order)} > {lim.limit:g}")
    contour = contour_limit(limits)
    if contour is not None and data.C is not None:
        e, e_lim = contour.values(p, data), contour.limit(data)
        cs = slack if contour_slack is None else contour_slack
        if np.isfinite(cs) and (e > e_lim * (1 + cs) + (data.e_band_mm or 0.0) + tol).any():
            bad.append(f"contour: {e.max():.6g} mm > {e_lim:g}" + (f" + band {data.e_band_mm:g}" if data.e_band_mm else ""))
    return bad


def _quiet_highs():
    """``highspy.Highs()`` without its banner (printed on C-level stdout by the constructor)."""
    import os
    import sys

    import highspy

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            h = highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    h.setOptionValue("output_flag", False)
    # a warm-started window LP is solved from its basis: presolve would only rebuild the model it
    # then hands back (measured on the butterfly's window LPs: median 1.85 ms off, 2.51 ms on, the
    # same optima to 3e-7 of a sample's travel where degenerate)
    h.setOptionValue("presolve", "off")
    # and pricing by Devex instead of dual steepest edge (whose weights a new basis has to compute
    # afresh). Measured (the butterfly's window LPs of a comparison replayed in sequence, 955 in
    # air, 1198 machining; with the ranged rows of SplineLP): mean 1.03 -> 0.89 ms and 1.28 ->
    # 1.07 ms, p99 3.1 -> 2.5 and 3.9 -> 3.0 ms, the same optima as the cvxpy reference (to 0.4 of
    # a sample's travel in objective). (Not without scaling, though faster still: the penalized slacks' costs
    # are 1e3 over a slack of 4e-5 mm, and unscaled, HiGHS's tolerances let optima 968 samples of
    # travel above the cvxpy reference's through.)
    h.setOptionValue("simplex_dual_edge_weight_strategy", 1)
    return h


def _pass_arrays(h, cost, col_lo, col_up, row_lo, row_up, indptr, indices, values) -> None:
    """A column-wise LP (minimize) into the ``highspy.Highs`` ``h`` from numpy arrays as they are:
    passing a ``HighsLp`` converts each array element by element (measured: 0.7 ms per solve at
    this size, more than HiGHS's own work); HiGHS's infinity is ``inf``."""
    import highspy

    h.passModel(int(cost.size), int(row_lo.size), int(values.size), int(highspy.MatrixFormat.kColwise), int(highspy.ObjSense.kMinimize), 0.0,
                cost, col_lo, col_up, row_lo, row_up, indptr[:-1], indices, values, np.zeros(cost.size, dtype=np.int32))  # fmt: skip


def _template(n: int, n_contour: int, has_contour: bool) -> WindowData:
    """A window whose every structural entry is non-zero (f' = 1, contour rows of ones): the rows'
    fixed sparsity pattern is read off it once."""
    return WindowData(p_hist=np.zeros(3), x_hist=np.zeros((3, 2)), fp=np.ones((n, 2)), a=np.zeros((n, 2)),
                      C=np.ones((n_contour, n)) if has_contour else None, d=np.zeros(n_contour) if has_contour else None)  # fmt: skip


def _gather_pattern(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The column-wise pattern of ``mask`` (rows, columns): ``(indptr, indices, flat)``, ``flat`` the
    C-order positions of its entries in a dense buffer of that shape (``buffer.ravel()[flat]`` are
    the values, column by column)."""
    from scipy import sparse

    pattern = sparse.csc_matrix(mask)
    cols = np.repeat(np.arange(mask.shape[1]), np.diff(pattern.indptr))
    return pattern.indptr.astype(np.int32), pattern.indices.astype(np.int32), pattern.indices.astype(np.int64) * mask.shape[1] + cols


class _WarmHighs:
    """One HiGHS instance for a sequence of LPs of the same structure: each solve starts from the
    previous optimal basis (consecutive windows differ little) and, where that ends in neither an
    optimum nor a proof of infeasibility (HiGHS's "unknown", "not set", unbounded, a solve error),
    once more cold (and the next solve starts cold). A warm proof of infeasibility is taken: on the 24 runs of ``bench_dt_targets.py``
    (seeds 0-2), the cold solve after it proved infeasibility again 633 times of 636 (and ended in
    "not set" or a solve error the other 3, which now read "infeasible" in the fallbacks' reasons),
    the slowest solves of a run (40-130 iterations)."""

    def __init__(self):
        # built now, with the model that holds it: importing highspy and starting HiGHS take
        # 20-30 ms, which the first window of a run would otherwise pay within its deadline
        self.h = _quiet_highs()
        self.basis = None

    def __getstate__(self) -> dict:  # copied or pickled: a HiGHS of its own, starting cold
        return {}

    def __setstate__(self, state: dict) -> None:
        self.__init__()

    def solve(self, cost, col_lo, col_up, row_lo, row_up, indptr, indices, values, n_out: int) -> tuple[str, np.ndarray | None]:
        """``("optimal", the first n_out columns' values)`` or ``(HiGHS's status in words, None)``."""
        import highspy

        h = self.h

        def load():
            _pass_arrays(h, cost, col_lo, col_up, row_lo, row_up, indptr, indices, values)

        load()
        if self.basis is not None:
            h.setBasis(self.basis)
        h.run()
        status = h.getModelStatus()
        if status != highspy.HighsModelStatus.kOptimal and self.basis is not None:
            self.basis = None  # the next solve starts cold, as after a cold retry that failed
            if status != highspy.HighsModelStatus.kInfeasible:  # once more, cold
                load()
                h.run()
                status = h.getModelStatus()
        if status != highspy.HighsModelStatus.kOptimal:
            return h.modelStatusToString(status).lower(), None
        self.basis = h.getBasis()
        return "optimal", np.array(h.getSolution().col_value[:n_out])


class MatrixLP:
    """The same LP as :class:`WindowLP`, assembled as matrices and passed to HiGHS directly
    (``highspy``; the time includes assembling): the modelling layer costs more than the solve at
    this size (measured on one window: cvxpy 7-15 ms, this 5-10 ms; in the closed loop 2.4 ms median
    without contour rows, 5.8 ms with). Variables ``[p, slack_accel_x, slack_accel_y, (slack_jerk_x,
    _y), (slack_contour)]``."""

    def __init__(self, n_h: int, *, ts: float, length_mm: float, limits: Limits, slack: float = 0.01, contour_slack: float | None = None, smoothing: float, smoothing_jerk_mm_s3: float = 5e4, n_contour: int | None = None, contour_price: float | None = None):
        self.n_h, self.ts, self.length_mm, self.limits, self.slack = n_h, ts, length_mm, limits, slack
        self.contour_slack = slack if contour_slack is None else contour_slack
        self.has_contour = bool(np.isfinite(limits.e_max_mm))
        self.has_band = self.has_contour and is_priced(contour_price)  # the priced band's slack ``sb`` (see _price_cost)
        self.n_contour = n_h if n_contour is None else n_contour  # contour rows: the horizon, and the rest after it
        n = n_h
        self.feed, self.axis, self.contour = feed_limit(limits), axis_limits(limits), contour_limit(limits)
        # w >= |D³p + k| (k: the history's terms) bounds the path jerk's rows and carries its smoothing cost
        self.path_jerk = path_jerk_limit(limits) or PathLimit("path jerk", 3, -np.inf, np.inf)
        self.v_step = self.feed.bounds(ts, length_mm)[1]
        self.smoothing = smoothing
        self.has_w = smoothing > 0 or limits.path_jerk_mm_s3 is not None  # w >= |D³p|: the path jerk's rows
        # an axis limit's slack column block, in the order of axis_limits: acceleration x, y, (jerk x, y)
        self.slack_block = {c.name: f"s {c.name}" for c in self.axis}
        blocks = ["p", *self.slack_block.values()] + (["sc"] if self.has_contour else []) + (["sb"] if self.has_band else []) + (["w"] if self.has_w else [])
        sizes = [self.n_contour if b in ("sc", "sb") else n for b in blocks]
        starts = np.concatenate([[0], np.cumsum(sizes)])
        self.cols = {b: slice(int(starts[i]), int(starts[i + 1])) for i, b in enumerate(blocks)}
        self.n_var = int(starts[-1])
        # difference operators over the horizon (row k: p_k - p_{k-1}, etc.; the history enters the right-hand side)
        self.D = {k: difference_matrix(n, k) for k in (1, 2, 3)}
        c = np.zeros(self.n_var)
        c[self.cols["p"]] = -1.0
        if smoothing > 0:  # w >= |D³p| (path jerk, the history in the right-hand side), penalized
            c[self.cols["w"]] = _smoothing_cost(smoothing, smoothing_jerk_mm_s3, self.v_step, ts, length_mm)
        for lim in self.axis:  # a full slack on one row costs 1000
            c[self.cols[self.slack_block[lim.name]]] = 1e3 / (slack * lim.bounds(ts)[1])
        if self.has_contour:
            c[self.cols["sc"]] = 1e3 / (_soft_fraction(self.contour_slack) * limits.e_max_mm)
        if self.has_band:
            c[self.cols["sb"]] = _price_cost(contour_price, self.v_step, limits.e_max_mm)
        self.c = c
        self.A_eq = np.zeros((2, self.n_var))  # terminal: the horizon ends at rest
        self.A_eq[0, n - 1], self.A_eq[0, n - 2] = 1, -1
        self.A_eq[1, n - 1], self.A_eq[1, n - 3] = 1, -1
        n_blocks = 2 + 2 * len(self.axis) + (2 if self.has_w else 0)  # monotone, feed, ± each axis limit, ± path jerk
        self.n_ub = n_blocks * n + (2 * self.n_contour if self.has_contour else 0)
        # sparse assembly: the rows are written into one dense buffer (the entries outside the
        # blocks' patterns stay zero) and gathered into the constraint matrix's fixed column-wise
        # pattern, found once from a window whose every structural entry is non-zero (a zero that
        # a window has in that pattern is passed as an explicit zero, which HiGHS drops)
        self._A = np.zeros((self.n_ub + 2, self.n_var))
        self._A[self.n_ub:] = self.A_eq
        self._rows(_template(n, self.n_contour, self.has_contour))
        self._indptr, self._indices, self._flat = _gather_pattern(self._A != 0)
        self._highs = _WarmHighs()

    def _rows(self, data: WindowData):
        """``A_ub`` (a view of the dense buffer), ``b_ub`` (rows: monotone, feed, (±path jerk),
        ±accel x, (±jerk x), ±accel y, (±jerk y), (±contour)): each limit's rows ``lo <= G p + k <=
        hi`` as ``G p <= hi - k`` and ``-G p <= -(lo - k)``; the buffer's last two rows are the terminal rows."""
        n, ts = self.n_h, self.ts
        A = self._A
        b = np.empty(self.n_ub)
        P = self.cols["p"]
        r = 0

        def put(M, rhs, *slack_blocks):
            nonlocal r
            k = M.shape[0]
            A[r: r + k, P] = M
            for blk in slack_blocks:
                A[r: r + k, self.cols[blk]] = -np.eye(k)
            b[r: r + k] = rhs
            r += k

        G, k = self.feed.matrix(data, self.D[1]), self.feed.offset(data, n)
        lo, hi = self.feed.bounds(ts, self.length_mm)
        put(-G, -(lo - k))  # monotone
        put(G, hi - k)
        if self.has_w:  # w >= |D³p + k|: 0 <= D³p + k + w and D³p + k - w <= 0
            G, k = self.path_jerk.matrix(data, self.D[3]), self.path_jerk.offset(data, n)
            put(G, 0.0 - k, "w")
            put(-G, -(0.0 - k), "w")
        for lim in sorted(self.axis, key=lambda c: c.axis):  # by axis: acceleration, jerk
            G, k = lim.matrix(data, self.D[lim.order]), lim.offset(data, n)
            lo, hi = lim.bounds(ts)
            put(G, hi - k, self.slack_block[lim.name])
            put(-G, -(lo - k), self.slack_block[lim.name])
        if self.has_contour:
            G, k = self.contour.matrix(data), self.contour.offset(data)
            lo, hi = self.contour.bounds(data)
            band = ("sb",) if self.has_band else ()
            put(G, hi - k, "sc", *band)
            put(-G, -(lo - k), "sc", *band)
        return A[: self.n_ub], b

    def solve(self, data: WindowData) -> Solution:
        import time

        t0 = time.perf_counter()
        _, b_ub = self._rows(data)
        n = self.n_h
        lo = np.zeros(self.n_var)
        hi = np.zeros(self.n_var)
        lo[self.cols["p"]] = -1.0 if data.p_lo is None else data.p_lo
        hi[self.cols["p"]] = 1.0 if data.p_hi is None else np.minimum(data.p_hi, 1.0)
        for lim in self.axis:
            hi[self.cols[self.slack_block[lim.name]]] = self.slack * lim.bounds(self.ts)[1]
        if self.has_contour:
            hi[self.cols["sc"]] = self.contour_slack * self.contour.limit(data)
        if self.has_band:
            hi[self.cols["sb"]] = data.e_band_mm or 0.0
        if self.has_w:  # the path jerk's limit bounds w (inf: none); smoothing prices it
            hi[self.cols["w"]] = self.path_jerk.bounds(self.ts, self.length_mm)[1]
        row_lo = np.concatenate([np.full(b_ub.size, -np.inf), np.zeros(2)])
        row_up = np.concatenate([b_ub, np.zeros(2)])
        status, x = self._highs.solve(self.c, lo, hi, row_lo, row_up, self._indptr, self._indices, self._A.ravel()[self._flat], n)
        return Solution(status=status, p=x, solve_s=time.perf_counter() - t0)


def spline_basis(n_h: int, knot_spacing: int) -> np.ndarray:
    """(n_h, n_c) uniform cubic B-spline basis sampled at the horizon's samples 0 .. n_h-1:
    coefficient i's basis function starts at sample ``(i - 3) · knot_spacing``, and
    ``n_c = 3 + ceil((n_h - 1) / knot_spacing)`` of them cover the horizon."""
    from scipy.interpolate import BSpline

    h = int(knot_spacing)
    if h < 1:
        raise ValueError(f"knot_spacing: expected an integer >= 1 (samples), found {knot_spacing!r}")
    n_c = 3 + int(np.ceil((n_h - 1) / h))
    t = (np.arange(n_c + 4) - 3.0) * h
    return BSpline.design_matrix(np.arange(n_h, dtype=float), t, 3).toarray()


class SplineLP:
    """The window LP with ``p`` over the horizon as cubic B-spline coefficients (``p = B c``), to
    HiGHS directly: the same objective and rows as :class:`MatrixLP`, each sampled exactly at every
    sample of the horizon, so :func:`audit` holds its solutions as it holds :class:`MatrixLP`'s.

    Smaller than :class:`MatrixLP` where HiGHS's time goes (issue 18: with a warm basis a window LP
    takes a few simplex iterations, and HiGHS's fixed work grows with its rows and non-zeros):
    ``n_c`` coefficient columns (15 for 60 samples every 5) instead of ``n_h`` samples, and every
    two-sided limit one ranged row instead of two rows: monotonicity and feed, ``p <= 1`` and the
    trust region on ``B c``; each acceleration (and jerk) row ``M B c - u + l`` and each contour row
    ``C B c - u + l`` within its limit, with an upper and a lower slack column per row (``u`` relaxes
    the upper side, ``l`` the lower: at the optimum at most one is non-zero, so their sum is
    :class:`MatrixLP`'s one slack ``max(|r| - limit, 0)`` and the LP is the same); the path-jerk cost
    ``Σ|D³p|`` bounded above by one variable per knot span (the jerk of a cubic is constant inside a
    span); the terminal rows on the last three samples. Variables ``[c, (u, l) per acceleration
    block, (u, l) per jerk block, (u, l) contour, (w: spans)]``.
    """

    def __init__(self, n_h: int, *, ts: float, length_mm: float, limits: Limits, slack: float = 0.01, contour_slack: float | None = None, smoothing: float, smoothing_jerk_mm_s3: float = 5e4, n_contour: int | None = None, knot_spacing: int = LOOP.knot_spacing,
                 contour_price: float | None = None):  # fmt: skip
        self.n_h, self.ts, self.length_mm, self.limits, self.slack = n_h, ts, length_mm, limits, slack
        self.contour_slack = slack if contour_slack is None else contour_slack
        self.has_contour = bool(np.isfinite(limits.e_max_mm))
        self.has_band = self.has_contour and is_priced(contour_price)  # the contour rows' priced band (see _price_cost)
        self.n_contour = n_h if n_contour is None else n_contour
        self.knot_spacing = int(knot_spacing)
        self.B = spline_basis(n_h, self.knot_spacing)
        n, nc = n_h, self.B.shape[1]
        self.n_coef = nc
        self.feed, self.axis, self.contour = feed_limit(limits), axis_limits(limits), contour_limit(limits)
        self.path_jerk = path_jerk_limit(limits) or PathLimit("path jerk", 3, -np.inf, np.inf)  # its rows carry the smoothing's w
        self.v_step = self.feed.bounds(ts, length_mm)[1]
        self.smoothing = smoothing
        self.has_w = smoothing > 0
        # the span of each sample's D³ stencil (its last sample's span): one w per span
        self.span = np.minimum(np.arange(n) // self.knot_spacing, nc - 4)
        n_span = int(self.span.max()) + 1
        # the slack blocks (upper, lower) of the two-sided row blocks that change with the window:
        # (name, the limit, rows, its limit, its slack fraction), in the order of axis_limits and the contour last
        self._blocks = [(c.name, c, n, c.bounds(ts)[1], slack) for c in self.axis]
        if self.has_contour:
            self._blocks.append((self.contour.name, self.contour, self.n_contour, limits.e_max_mm, self.contour_slack))
        sizes = {"c": nc}
        for b, _, k, _, _ in self._blocks:
            sizes[b + " up"] = sizes[b + " low"] = k
        if self.has_band:
            sizes["bu"] = sizes["bl"] = self.n_contour
        if self.has_w:
            sizes["w"] = n_span
        starts = np.concatenate([[0], np.cumsum(list(sizes.values()))])
        self.cols = {b: slice(int(starts[i]), int(starts[i + 1])) for i, b in enumerate(sizes)}
        self.n_var = int(starts[-1])
        self.D = {k: difference_matrix(n, k) for k in (1, 2, 3)}
        self.D1B, self.D3B = self.feed.matrix(None, self.D[1]) @ self.B, self.path_jerk.matrix(None, self.D[3]) @ self.B
        cost = np.zeros(self.n_var)
        cost[self.cols["c"]] = -self.B.sum(axis=0)  # maximize Σ p = 1ᵀ B c
        if self.has_w:
            cost[self.cols["w"]] = _smoothing_cost(smoothing, smoothing_jerk_mm_s3, self.v_step, ts, length_mm) * np.bincount(self.span, minlength=n_span)
        for b, c, _, lim, frac in self._blocks:  # a full slack on one row costs 1000 (as MatrixLP)
            frac = _soft_fraction(frac) if c is self.contour else frac
            cost[self.cols[b + " up"]] = cost[self.cols[b + " low"]] = 1e3 / (frac * lim)
        if self.has_band:
            cost[self.cols["bu"]] = cost[self.cols["bl"]] = _price_cost(contour_price, self.v_step, limits.e_max_mm)
        self.c = cost
        # rows: [ranged: D1 B c (feed, monotone), B c (p <= 1, trust region), (D3 B c: path-jerk limit
        # without smoothing)], [path jerk ± w], [terminal], then the rows that change with the window:
        # [ranged accel per axis], [ranged jerk per axis], [ranged contour]
        self._ranged = 2 + (1 if limits.path_jerk_mm_s3 is not None and not self.has_w else 0)
        self.n_rows = self._ranged * n + (2 * n if self.has_w else 0) + 2 + sum(k for _, _, k, _, _ in self._blocks)
        self._A = np.zeros((self.n_rows, self.n_var))
        C = self.cols["c"]
        A = self._A
        A[0:n, C] = self.D1B
        A[n: 2 * n, C] = self.B
        r = 2 * n
        if self._ranged == 3:
            A[r: r + n, C] = self.D3B
            r += n
        if self.has_w:
            W = np.zeros((n, n_span))
            W[np.arange(n), self.span] = -1.0
            A[r: r + n, C], A[r: r + n, self.cols["w"]] = self.D3B, W
            A[r + n: r + 2 * n, C], A[r + n: r + 2 * n, self.cols["w"]] = -self.D3B, W
            r += 2 * n
        A[r, C] = self.B[-1] - self.B[-2]
        A[r + 1, C] = self.B[-1] - self.B[-3]
        self._r_var = r = r + 2  # the rows that change with the window start here
        self._block_rows = {}
        for b, _, k, _, _ in self._blocks:  # their slack columns (fixed): row - u + l
            A[r: r + k, self.cols[b + " up"]] = -np.eye(k)
            A[r: r + k, self.cols[b + " low"]] = np.eye(k)
            self._block_rows[b] = slice(r, r + k)
            r += k
        if self.has_band:  # the band's columns on the contour rows, beside their penalized slacks
            rows = self._block_rows[self.contour.name]
            A[rows, self.cols["bu"]] = -np.eye(self.n_contour)
            A[rows, self.cols["bl"]] = np.eye(self.n_contour)
        # the fixed sparsity pattern: the acceleration and jerk rows are D diag(f') B, structurally
        # |D| B (no cancellation); the contour rows C B, dense
        pat = A != 0
        for b, lim, _, _, _ in self._blocks:
            pat[self._block_rows[b], C] = (np.abs(self.D[lim.order]) @ self.B) > 0 if lim is not self.contour else True
        self._indptr, self._indices, self._flat = _gather_pattern(pat)
        self._highs = _WarmHighs()

    def _fill(self, data: WindowData):
        """The window's rows into the buffer (each limit's ``lo <= G B c + k <= hi`` as the ranged row
        ``[lo - k, hi - k]``); returns ``(row_lower, row_upper, col_lower, col_upper)``."""
        n, A, C, ts = self.n_h, self._A, self.cols["c"], self.ts
        inf = np.inf
        lo_r, up_r = np.full(self.n_rows, -inf), np.empty(self.n_rows)
        k = self.feed.offset(data, n)
        lo, hi = self.feed.bounds(ts, self.length_mm)
        lo_r[0:n], up_r[0:n] = lo - k, hi - k
        lo_r[n: 2 * n] = -1.0 if data.p_lo is None else data.p_lo
        up_r[n: 2 * n] = 1.0 if data.p_hi is None else np.minimum(data.p_hi, 1.0)
        r = 2 * n
        k3 = self.path_jerk.offset(data, n)
        lo, hi = self.path_jerk.bounds(ts, self.length_mm)
        if self._ranged == 3:
            lo_r[r: r + n], up_r[r: r + n] = lo - k3, hi - k3
            r += n
        if self.has_w:  # w >= |D³ B c + k|
            up_r[r: r + n], up_r[r + n: r + 2 * n] = 0.0 - k3, -(0.0 - k3)
            r += 2 * n
        lo_r[r: r + 2], up_r[r: r + 2] = 0.0, 0.0  # terminal
        lims = {}
        for b, lim, _, _, _ in self._blocks:
            rows = self._block_rows[b]
            if lim is self.contour:
                G, k, (lo, hi) = lim.matrix(data), lim.offset(data), lim.bounds(data)
            else:
                G, k, (lo, hi) = lim.matrix(data, self.D[lim.order]), lim.offset(data, n), lim.bounds(ts)
            A[rows, C] = G @ self.B
            lo_r[rows], up_r[rows] = lo - k, hi - k
            lims[b] = hi
        lo_c, up_c = np.zeros(self.n_var), np.zeros(self.n_var)
        lo_c[C], up_c[C] = -inf, inf
        for b, _, _, _, frac in self._blocks:
            up_c[self.cols[b + " up"]] = up_c[self.cols[b + " low"]] = frac * lims[b]
        if self.has_band:
            up_c[self.cols["bu"]] = up_c[self.cols["bl"]] = data.e_band_mm or 0.0
        if self.has_w:
            up_c[self.cols["w"]] = self.path_jerk.bounds(ts, self.length_mm)[1]  # inf: no path jerk limit
        return lo_r, up_r, lo_c, up_c

    def solve(self, data: WindowData) -> Solution:
        import time

        t0 = time.perf_counter()
        lo_r, up_r, lo_c, up_c = self._fill(data)
        status, coef = self._highs.solve(self.c, lo_c, up_c, lo_r, up_r, self._indptr, self._indices, self._A.ravel()[self._flat], self.n_coef)
        return Solution(status=status, p=None if coef is None else self.B @ coef, solve_s=time.perf_counter() - t0)

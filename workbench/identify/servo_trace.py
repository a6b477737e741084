"""Analysis of a recorded servo trace: commanded against actual axis positions (issue 36).

Works on plain arrays (the file readers and profiles live in ``workbench.ingest``): a time column
``t_s`` (N,) in s, uniform period ``T``; per axis the commanded and the actual position (N,) in mm.

- :func:`servo_metrics`: per axis the tracking error ``e = command - actual`` (rms over the
  samples where the axis moves, max and where) and the servo lag by two estimates: the
  cross-correlation of the command's and the actual's increments with parabolic sub-sample
  refinement, and the time constant ``tau_s`` of a fitted first-order lag
  ``actual = command * 1/(tau s + 1)``, discretized at ``T`` with a triangle (first-order) hold
  and fitted by output-error least squares.
- :func:`contour_error`: the distance of the actual XY path to the commanded XY polyline, with
  :func:`workbench.path.distance.lagged_path_distance` (time-local, so the S's "Up" and "Down"
  passes over the same curve, or a self-crossing, are never mistaken for each other).
- :func:`feed_comparison`: measured feed ``|d(x,y)/dt|`` (central differences) against the
  programmed feed, per run of constant programmed feed; idle and Z-only samples counted apart.
- :func:`trace_summary` / :func:`summary_row`: plain JSON-able numbers (``inspect --json``, a
  one-row-per-file fleet table); :func:`servo_trace_plot` / :func:`servo_trace_figure`: the figure.

Conventions: a positive lag means the actual position follows the command (is late). Values in
recorded traces are often rounded to a few significant figures (the SMART-lab CNC traces keep 3:
a position of 198 mm is known to 1 mm, 72.4 mm to 0.1 mm); :func:`position_quantum_mm` finds the
rounding step, and every result reports it, since it bounds what the trace can resolve.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from workbench.errors import IdentificationError, LogDataError

__all__ = [
    "ServoSettings",
    "LagEstimate",
    "ServoAxis",
    "ContourError",
    "FeedSegment",
    "FeedComparison",
    "significant_figures",
    "position_quantum_mm",
    "first_order_foh",
    "trace_breaks",
    "simulate_first_order",
    "servo_metrics",
    "contour_error",
    "feed_comparison",
    "trace_summary",
    "summary_row",
    "servo_trace_plot",
    "servo_trace_figure",
]


@dataclass(frozen=True)
class ServoSettings:
    """Settings of the servo-trace analysis (override one with ``dataclasses.replace``).

    - ``max_lag_s``: the cross-correlation searches lags in ``[-max_lag_s, max_lag_s]``;
    - ``tau_max_s``: the first-order fit searches ``tau_s`` in ``[0, tau_max_s]``;
    - ``moving_window_s``, ``min_speed_mm_s``: a sample "moves" when the displacement over each
      half of a centred window of ``moving_window_s`` (at least 2 periods) exceeds
      ``min_speed_mm_s`` times that half's span (a window, not one step: a 3 mm/s move on a 1 mm
      rounding step shows a zero increment on most single steps);
    - ``contour_window_s``: the time-local search window of the contour error (to either side;
      must cover the servo lag, and stay shorter than the time between two passes over the same place);
    - ``feed_half_window``: central difference over ``t[k+h] - t[k-h]`` for the measured feed;
    - ``break_factor``: a step of the commanded position longer than ``break_factor`` times both
      its neighbours (plus two rounding steps) is a break in the record (see :func:`trace_breaks`).
    """

    max_lag_s: float = 0.3
    tau_max_s: float = 2.0
    moving_window_s: float = 1.0
    min_speed_mm_s: float = 0.5
    contour_window_s: float = 0.5
    feed_half_window: int = 1
    break_factor: float = 2.0


DEFAULTS = ServoSettings()


@dataclass(frozen=True)
class LagEstimate:
    """Two estimates of an axis's servo lag (s; positive: the actual follows the command).

    - ``xcorr``: the peak of the cross-correlation of the increments of command and actual,
      refined to a fraction of a period by a parabola through the peak and its two neighbours;
    - ``first_order``: the time constant ``tau`` of the fitted ``1/(tau s + 1)`` (its lag for a
      ramp, i.e. at constant speed, is exactly ``tau``).
    NaN where the axis does not move enough to tell.

    Accuracy (tests/test_servo_trace.py, an S at 6 mm/s, T = 100 ms, tau 5-50 ms): unrounded,
    both within 2 % + 0.3 ms; rounded to 3 significant figures with a 0.1 mm step, within 15 % +
    1 ms. With a 1 mm step (positions of 100 mm and more), 10 times the lag at this speed, a single
    S gives anything from 0 to one period: the rounding of command and actual, being the same cell
    most of the time, pulls both estimates toward 0; only long traces (many rounding flips) say more.
    """

    xcorr: float
    first_order: float


@dataclass(frozen=True)
class ServoAxis:
    """Tracking of one axis (mm, s).

    ``tracking_rms_mm`` is over the ``n_moving`` samples where the command moves (idle samples
    would dilute it); ``tracking_max_mm`` is ``max |command - actual|`` over all samples, at
    ``tracking_max_t_s``. ``first_order_rms_mm``: rms residual of the first-order fit (to compare
    with ``tracking_rms_mm``, the residual of "no lag" on the same samples). ``position_quantum_mm``:
    the largest rounding step of the recorded positions (0 when they are not rounded).
    ``range_mm``: (min, max) of the commanded position.
    """

    axis: str
    tracking_rms_mm: float
    tracking_max_mm: float
    tracking_max_t_s: float
    lag_s: LagEstimate
    first_order_rms_mm: float
    n_moving: int
    position_quantum_mm: float
    range_mm: tuple[float, float]


@dataclass(frozen=True)
class ContourError:
    """Contour error of the actual XY path against the commanded XY polyline.

    ``error_mm`` (N,): per sample, mm. ``moving`` (N,) bool: the samples where the commanded XY
    moves; ``rms_mm``, ``max_mm``, ``p99_mm`` are over those (``n_moving``). The maximum is at
    sample ``max_index`` (time ``max_t_s``, actual point ``max_xy_mm``). ``window_samples``: the
    time-local search window (to either side).
    """

    error_mm: np.ndarray
    moving: np.ndarray
    rms_mm: float
    max_mm: float
    p99_mm: float
    max_index: int
    max_t_s: float
    max_xy_mm: tuple[float, float]
    n_moving: int
    window_samples: int
    n_breaks: int = 0


@dataclass(frozen=True)
class FeedSegment:
    """One run of constant programmed feed, samples ``[start, stop)``.

    ``n_xy``: samples moving in XY; ``n_z_only``: moving in Z only (plunges; no XY feed to
    compare); ``n_idle``: not moving. ``measured_median_mm_s``, ``measured_mean_mm_s``: the
    measured feed over the ``n_xy`` samples (NaN if none); ``ratio``: median / programmed,
    ``ratio_mean``: mean / programmed (NaN if the programmed feed is 0 or nothing moved in XY).
    """

    start: int
    stop: int
    t0_s: float
    t1_s: float
    programmed_mm_s: float
    n_xy: int
    n_z_only: int
    n_idle: int
    measured_median_mm_s: float
    measured_mean_mm_s: float
    ratio: float
    ratio_mean: float = float("nan")


@dataclass(frozen=True)
class FeedComparison:
    """Measured against programmed feed.

    ``speed_mm_s`` (N,): measured feed (|d(x,y)/dt|, or |d(x,y,z)/dt| when Z was given) by central
    differences; ``state`` (N,) str: ``"xy"``, ``"z_only"`` or ``"idle"``; ``segments``: per run
    of constant programmed feed. ``ratio_median``: median of measured / programmed over the XY
    samples with a programmed feed > 0. ``speed_quantum_mm_s``: the speed step the position rounding
    allows (the rounding step over the difference's time span): single central differences of
    rounded positions take few distinct values, so a median of them can sit a whole step from the
    true feed; the mean is the better estimate when the step is large against the feed.
    """

    speed_mm_s: np.ndarray
    state: np.ndarray
    segments: list[FeedSegment]
    ratio_median: float
    ratio_mean: float
    speed_quantum_mm_s: float
    three_d: bool = False
    n_breaks: int = 0
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------- validation and helpers


def _period_s(t_s: np.ndarray) -> float:
    """The uniform period (s) of ``t_s`` (N,); LogDataError if not 1-D, finite, increasing, uniform within 1 %."""
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or len(t) < 3:
        raise LogDataError(f"servo trace: expected a 1-D time column t_s of at least 3 samples, found shape {t.shape}; pass one time per row")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise LogDataError(f"servo trace: t_s is not finite at row {bad[0]}; drop or fill that row")
    dt = np.diff(t)
    back = np.flatnonzero(dt <= 0)
    if back.size:
        k = back[0]
        raise LogDataError(f"servo trace: t_s must increase strictly; rows {k} and {k + 1} go from {t[k]:g} s to {t[k + 1]:g} s; sort or de-duplicate the rows")
    period = float(np.median(dt))
    off = np.flatnonzero(np.abs(dt - period) > 0.01 * period)
    if off.size:
        k = off[0]
        raise LogDataError(f"servo trace: expected a uniform period ({period:g} s); rows {k} and {k + 1} are {dt[k]:g} s apart; resample the trace or split it at the gap")
    return period


def _column(x, n: int, what: str, ndim: int = 1) -> np.ndarray:
    """``x`` as a float array of length ``n`` (``ndim`` 1: (n,), 2: (n, 2)), finite; LogDataError otherwise."""
    a = np.asarray(x, dtype=float)
    shape = (n,) if ndim == 1 else (n, 2)
    if a.shape != shape:
        raise LogDataError(f"servo trace: {what}: expected shape {shape} (one value per row of t_s), found {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a).reshape(n, -1).all(axis=1))
    if bad.size:
        raise LogDataError(f"servo trace: {what} is not finite at row {bad[0]} ({bad.size} rows in all); drop or fill those rows")
    return a


def significant_figures(x: np.ndarray, *, max_digits: int = 8) -> int | None:
    """The fewest significant figures that reproduce every value of ``x`` (any shape), or None if
    more than ``max_digits`` are needed (the values are not visibly rounded)."""
    v = np.asarray(x, dtype=float).ravel()
    v = v[np.isfinite(v) & (v != 0)]
    if v.size == 0:
        return None
    exp = np.floor(np.log10(np.abs(v)))
    for n in range(1, max_digits + 1):
        q = 10.0 ** (exp - (n - 1))
        if np.all(np.abs(np.round(v / q) * q - v) <= 1e-9 * np.abs(v)):
            return n
    return None


def position_quantum_mm(x: np.ndarray) -> np.ndarray:
    """Per-value rounding step (same shape as ``x``, mm) of values rounded to
    :func:`significant_figures`: ``10**(floor(log10|x|) - (n - 1))``; zeros where not rounded."""
    a = np.asarray(x, dtype=float)
    n = significant_figures(a)
    if n is None:
        return np.zeros_like(a)
    with np.errstate(divide="ignore"):
        e = np.floor(np.log10(np.abs(a)))
    q = np.where(a != 0, 10.0 ** (e - (n - 1)), 0.0)
    return np.where(np.isfinite(q), q, 0.0)


def trace_breaks(command_mm: np.ndarray, *, settings: ServoSettings = DEFAULTS) -> np.ndarray:
    """Indices ``k`` (sorted, int) where the step from row ``k`` to ``k + 1`` of ``command_mm``
    ((N,) or (N, d), mm) is a break in the record, not motion: longer than ``break_factor`` times
    both neighbouring steps plus two rounding steps (a jump no feed or acceleration explains).

    Some recorded traces are stitched from short blocks (the SMART-lab ``experiment_11.csv`` is
    blocks of about 10 rows, 1 s, with jumps of 4-130 mm between them); everything that differences
    or filters in time (lags, the first-order fit, the feed, the time-local contour search) works
    within the pieces between breaks.
    """
    c = np.asarray(command_mm, dtype=float)
    c = c.reshape(len(c), -1)
    if len(c) < 2:
        return np.zeros(0, dtype=int)
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    prev = np.concatenate([[0.0], step[:-1]])
    nxt = np.concatenate([step[1:], [0.0]])
    q = np.linalg.norm(position_quantum_mm(c).max(axis=0))
    return np.flatnonzero(step > settings.break_factor * np.maximum(prev, nxt) + 2 * q)


def _pieces(n: int, breaks: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of the contiguous pieces of ``n`` rows between the ``breaks``."""
    edges = np.concatenate([[0], np.asarray(breaks, dtype=int) + 1, [n]])
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _piece_bounds(n: int, breaks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row (N,): the first and the last row of its piece."""
    lo, hi = np.empty(n, dtype=int), np.empty(n, dtype=int)
    for a, b in _pieces(n, breaks):
        lo[a:b], hi[a:b] = a, b - 1
    return lo, hi


def _window_half(window_s: float, period_s: float) -> int:
    """Half-width (samples, at least 1) of a centred window of ``window_s``."""
    return max(1, int(round(0.5 * window_s / period_s)))


def _moving(p: np.ndarray, period_s: float, settings: ServoSettings, breaks: np.ndarray) -> np.ndarray:
    """Samples (N,) bool where ``p`` ((N,) or (N, d), mm) moves: the displacement over each half
    of the centred window (cut at the piece's ends; a half of no span does not vote) is above
    ``min_speed_mm_s`` times its span. Both halves, so that the rest just before a start or just
    after a stop is not counted as motion; half a window, not one step, so that a slow move on a
    coarse rounding step (a zero increment on most single steps) is."""
    p2 = np.asarray(p, dtype=float).reshape(len(p), -1)
    h = _window_half(settings.moving_window_s, period_s)
    k = np.arange(len(p2))
    lo, hi = _piece_bounds(len(p2), breaks)
    i0, i1 = np.maximum(k - h, lo), np.minimum(k + h, hi)
    thr = settings.min_speed_mm_s * period_s
    back = np.linalg.norm(p2[k] - p2[i0], axis=1) > thr * (k - i0)
    fwd = np.linalg.norm(p2[i1] - p2[k], axis=1) > thr * (i1 - k)
    return (i1 > i0) & (back | (k == i0)) & (fwd | (k == i1))


def _central_velocity(p: np.ndarray, t_s: np.ndarray, h: int, breaks: np.ndarray) -> np.ndarray:
    """Central difference ``(p[k+h] - p[k-h]) / (t[k+h] - t[k-h])`` (one-sided at a piece's ends;
    NaN for a piece of one row), (N, d)."""
    p2 = np.asarray(p, dtype=float).reshape(len(p), -1)
    k = np.arange(len(p2))
    lo, hi = _piece_bounds(len(p2), breaks)
    i0, i1 = np.maximum(k - h, lo), np.minimum(k + h, hi)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = (p2[i1] - p2[i0]) / (t_s[i1] - t_s[i0])[:, None]
    v[i1 == i0] = np.nan
    return v


# ---------------------------------------------------------------- the first-order lag


def first_order_foh(tau_s: float, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(b, a)`` of ``1/(tau s + 1)`` discretized at ``period_s`` with a triangle (first-order) hold:
    ``y[k] = alpha y[k-1] + b0 u[k] + b1 u[k-1]``, ``alpha = exp(-T/tau)``,
    ``b0 = 1 - (tau/T)(1 - alpha)``, ``b1 = 1 - alpha - b0`` (exact for a command that is linear
    between samples; a ramp is followed with a lag of exactly ``tau``). ``tau_s = 0``: ``y = u``.

    The hold matters at this period: with a zero-order hold ``y[k]`` depends on ``u[k-1]`` only,
    a lag of at least one period for any ``tau``, while recorded actual positions trail their
    command by a fraction of one.
    """
    if not (tau_s >= 0 and np.isfinite(tau_s)):
        raise IdentificationError(f"first-order lag: tau_s must be a finite number >= 0, found {tau_s!r}")
    if tau_s == 0:
        return np.array([1.0, 0.0]), np.array([1.0, 0.0])
    alpha = math.exp(-period_s / tau_s)
    b0 = 1.0 - (tau_s / period_s) * (1.0 - alpha)
    return np.array([b0, 1.0 - alpha - b0]), np.array([1.0, -alpha])


def simulate_first_order(command_mm: np.ndarray, tau_s: float, period_s: float, *, y0_mm: float | None = None) -> np.ndarray:
    """The command (N,) mm through :func:`first_order_foh`, starting at ``y0_mm`` (default: the
    first command, at rest). Returns (N,) mm."""
    from scipy.signal import lfilter, lfiltic

    u = np.asarray(command_mm, dtype=float)
    y0 = float(u[0]) if y0_mm is None else float(y0_mm)
    b, a = first_order_foh(tau_s, period_s)
    out = np.empty_like(u)
    out[0] = y0
    if len(u) > 1:
        u0 = u[0]  # deviation variables: the filter is linear, unit gain
        zi = lfiltic(b, a, y=[y0 - u0], x=[0.0])
        out[1:] = lfilter(b, a, u[1:] - u0, zi=zi)[0] + u0
    return out


def _fit_tau(command: np.ndarray, actual: np.ndarray, period_s: float, weight: np.ndarray, tau_max_s: float, pieces: list[tuple[int, int]]) -> tuple[float, float]:
    """Output-error least squares of ``tau`` in ``[0, tau_max_s]``: each piece simulated from the
    actual position at its first row (that row left out of the cost), the squared residuals over
    the ``weight`` rows summed; a scan (0 and log-spaced) then a bounded refinement around the
    best point. Returns ``(tau_s, rms residual mm)``."""
    from scipy.optimize import minimize_scalar

    use = [(a, b, weight[a + 1 : b]) for a, b in pieces if b - a >= 2 and weight[a + 1 : b].any()]
    n_used = sum(int(w.sum()) for _, _, w in use)
    if n_used == 0:
        return float("nan"), float("nan")

    def cost(tau):
        tot = 0.0
        for a, b, w in use:
            r = actual[a + 1 : b] - simulate_first_order(command[a:b], max(tau, 0.0), period_s, y0_mm=actual[a])[1:]
            tot += float(np.sum(r[w] ** 2))
        return tot / n_used

    grid = np.concatenate([[0.0], np.geomspace(1e-3 * period_s, tau_max_s, 25)])
    costs = np.array([cost(g) for g in grid])
    i = int(np.argmin(costs))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    if hi > lo:
        res = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6 * max(period_s, hi)})
        if res.fun < costs[i]:
            return float(res.x), float(np.sqrt(res.fun))
    return float(grid[i]), float(np.sqrt(costs[i]))


def _xcorr_lag(command: np.ndarray, actual: np.ndarray, period_s: float, max_lag_s: float, pieces: list[tuple[int, int]], weight: np.ndarray) -> float:
    """Lag (s) where the command best matches the shifted actual: the minimum over integer ``m``,
    ``|m| <= max_lag_s / T``, of ``J[m] = sum_k (c[k] - a[k+m])**2 = sum c**2 + sum a[k+m]**2 -
    2 r_ca[m]`` (the cross-correlation ``r_ca`` with the shifted window's energy accounted for, so
    a piece of constant speed has a proper extremum; for a ramp ``J`` is a parabola with its
    minimum at the lag), refined by the parabola through the minimum and its neighbours. The sum
    runs, in each piece long enough, over the same rows ``k`` for every ``m``, and over the rows
    in ``weight`` (moving)."""
    m_max = max(1, int(math.ceil(max_lag_s / period_s)))
    lags = np.arange(-m_max - 1, m_max + 2)
    big = m_max + 1
    J = np.zeros(len(lags))
    used = 0
    for a, b in pieces:
        if b - a < 2 * big + 1:
            continue
        k = np.arange(a + big, b - big)
        k = k[weight[k]]
        if k.size == 0:
            continue
        used += k.size
        for i, m in enumerate(lags):
            J[i] += np.sum((command[k] - actual[k + m]) ** 2)
    if used == 0:
        return float("nan")
    inner = slice(1, len(lags) - 1)
    j = int(np.argmin(J[inner])) + 1
    den = J[j - 1] - 2 * J[j] + J[j + 1]
    delta = 0.5 * (J[j - 1] - J[j + 1]) / den if den > 0 else 0.0
    return float((lags[j] + np.clip(delta, -0.5, 0.5)) * period_s)


# ---------------------------------------------------------------- the public steps


def servo_metrics(
    t_s: np.ndarray,
    command_mm: dict[str, np.ndarray],
    actual_mm: dict[str, np.ndarray],
    *,
    breaks: np.ndarray | None = None,
    settings: ServoSettings = DEFAULTS,
) -> dict[str, ServoAxis]:
    """Tracking error and lag of each axis in ``command_mm`` (axis -> (N,) mm; ``actual_mm`` the same axes).

    ``t_s`` (N,) s, uniform period. ``breaks``: the record's breaks (:func:`trace_breaks`;
    default: found from all the commanded axes together). Returns axis -> :class:`ServoAxis`. An
    axis that does not move gets NaN lags. LogDataError for unusable samples or a missing actual axis.
    """
    period = _period_s(t_s)
    t = np.asarray(t_s, dtype=float)
    n = len(t)
    missing = sorted(set(command_mm) ^ set(actual_mm))
    if missing:
        raise LogDataError(f"servo trace: axes {missing} have a command or an actual position but not both; pass both for every axis")
    if not command_mm:
        raise LogDataError("servo trace: no axis given; pass command_mm and actual_mm as {axis: (N,) array}")
    cmd = {ax: _column(command_mm[ax], n, f"command position of axis {ax}") for ax in command_mm}
    act = {ax: _column(actual_mm[ax], n, f"actual position of axis {ax}") for ax in command_mm}
    if breaks is None:
        breaks = trace_breaks(np.column_stack(list(cmd.values())), settings=settings)
    pieces = _pieces(n, breaks)
    out: dict[str, ServoAxis] = {}
    for ax in command_mm:
        c, a = cmd[ax], act[ax]
        e = c - a
        moving = _moving(c, period, settings, breaks)
        n_mov = int(moving.sum())
        i_max = int(np.argmax(np.abs(e)))
        q = float(max(position_quantum_mm(c).max(), position_quantum_mm(a).max()))
        if n_mov >= 3:
            rms = float(np.sqrt(np.mean(e[moving] ** 2)))
            lag_x = _xcorr_lag(c, a, period, settings.max_lag_s, pieces, moving)
            tau, tau_rms = _fit_tau(c, a, period, moving, settings.tau_max_s, pieces)
        else:
            rms, lag_x, tau, tau_rms = float("nan"), float("nan"), float("nan"), float("nan")
        out[ax] = ServoAxis(
            axis=ax,
            tracking_rms_mm=rms,
            tracking_max_mm=float(abs(e[i_max])),
            tracking_max_t_s=float(t[i_max]),
            lag_s=LagEstimate(xcorr=lag_x, first_order=tau),
            first_order_rms_mm=tau_rms,
            n_moving=n_mov,
            position_quantum_mm=q,
            range_mm=(float(c.min()), float(c.max())),
        )
    return out


def contour_error(
    t_s: np.ndarray,
    command_xy: np.ndarray,
    actual_xy: np.ndarray,
    *,
    breaks: np.ndarray | None = None,
    settings: ServoSettings = DEFAULTS,
) -> ContourError:
    """Contour error (mm) of ``actual_xy`` (N, 2) against the polyline ``command_xy`` (N, 2).

    The measure is :func:`workbench.path.distance.lagged_path_distance`, the closed loop's distance
    to a dense polyline made time-local: the nearest commanded vertex within ``contour_window_s``
    of the same sample, then the exact distance to its two segments. Not :class:`PathDistance`
    (distance to the whole path): it needs a parametric path, and a recorded S is cut "Up" then
    "Down" over the same XY curve, so a whole-path distance may measure against the other pass.
    Statistics are over the samples where the commanded XY moves (Z-only plunges and idle
    samples excluded); ``error_mm`` keeps every sample. The search stays within each piece
    between ``breaks`` (default: :func:`trace_breaks` of ``command_xy``).
    """
    from workbench.path.distance import lagged_path_distance

    period = _period_s(t_s)
    t = np.asarray(t_s, dtype=float)
    n = len(t)
    c = _column(command_xy, n, "commanded XY", ndim=2)
    a = _column(actual_xy, n, "actual XY", ndim=2)
    window = max(1, int(math.ceil(settings.contour_window_s / period)))
    if breaks is None:
        breaks = trace_breaks(c, settings=settings)
    err = np.empty(n)
    for p0, p1 in _pieces(n, breaks):
        err[p0:p1] = lagged_path_distance(a[p0:p1], c[p0:p1], window=window)
    moving = _moving(c, period, settings, breaks)
    if not moving.any():
        raise IdentificationError(f"contour error: the commanded XY never moves faster than {settings.min_speed_mm_s:g} mm/s over {settings.moving_window_s:g} s; no contour to measure (lower ServoSettings.min_speed_mm_s?)")
    em = err[moving]
    idx = np.flatnonzero(moving)
    i_max = int(idx[np.argmax(em)])
    return ContourError(
        error_mm=err,
        moving=moving,
        rms_mm=float(np.sqrt(np.mean(em**2))),
        max_mm=float(err[i_max]),
        p99_mm=float(np.percentile(em, 99)),
        max_index=i_max,
        max_t_s=float(t[i_max]),
        max_xy_mm=(float(a[i_max, 0]), float(a[i_max, 1])),
        n_moving=int(moving.sum()),
        window_samples=window,
        n_breaks=int(len(breaks)),
    )


def feed_comparison(
    t_s: np.ndarray,
    actual_xy: np.ndarray,
    programmed_feed_mm_s: np.ndarray,
    *,
    actual_z_mm: np.ndarray | None = None,
    breaks: np.ndarray | None = None,
    settings: ServoSettings = DEFAULTS,
) -> FeedComparison:
    """Measured feed of the actual path against the programmed feed (N,) mm/s.

    ``actual_xy`` (N, 2) mm. Measured feed: ``|d(x,y)/dt|`` by central differences over
    ``feed_half_window`` samples to either side; with ``actual_z_mm`` (N,) it is
    ``|d(x,y,z)/dt|`` (a G1 feed is along the 3-D path: a move that goes down in Z while it
    crosses XY is fed at the programmed 3-D speed). Each sample is ``"xy"`` (moving in XY),
    ``"z_only"`` (only Z moves: a plunge between layers) or ``"idle"``; the measured feed of a
    segment is over its ``"xy"`` samples only. Differences stay within the pieces between
    ``breaks`` (default: :func:`trace_breaks` of the actual positions); a piece of one row has no
    speed (NaN, state ``"idle"``).
    """
    period = _period_s(t_s)
    t = np.asarray(t_s, dtype=float)
    n = len(t)
    xy = _column(actual_xy, n, "actual XY", ndim=2)
    f_prog = _column(programmed_feed_mm_s, n, "programmed feed")
    h = int(settings.feed_half_window)
    if h < 1:
        raise IdentificationError(f"feed comparison: ServoSettings.feed_half_window must be an integer >= 1, found {settings.feed_half_window!r}")
    pos = xy
    z = None
    if actual_z_mm is not None:
        z = _column(actual_z_mm, n, "actual Z")
        pos = np.column_stack([xy, z])
    if breaks is None:
        breaks = trace_breaks(pos, settings=settings)
    speed = np.linalg.norm(_central_velocity(pos, t, h, breaks), axis=1)
    mov_xy = _moving(xy, period, settings, breaks)
    mov_z = _moving(z, period, settings, breaks) if z is not None else np.zeros(n, bool)
    state = np.where(mov_xy, "xy", np.where(mov_z, "z_only", "idle"))
    q = float(position_quantum_mm(pos).max())
    notes = []
    if q > 0:
        notes.append(f"positions rounded to {significant_figures(pos)} significant figures (step up to {q:g} mm): single speeds come in steps of {q / (2 * h * period):.3g} mm/s")
    edges = np.flatnonzero(np.diff(f_prog)) + 1
    bounds = np.concatenate([[0], edges, [n]])
    segments = []
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        st = state[s0:s1]
        sel = st == "xy"
        v = speed[s0:s1][sel]
        prog = float(f_prog[s0])
        med = float(np.median(v)) if v.size else float("nan")
        mean = float(np.mean(v)) if v.size else float("nan")
        segments.append(
            FeedSegment(
                start=int(s0),
                stop=int(s1),
                t0_s=float(t[s0]),
                t1_s=float(t[s1 - 1]),
                programmed_mm_s=prog,
                n_xy=int(sel.sum()),
                n_z_only=int((st == "z_only").sum()),
                n_idle=int((st == "idle").sum()),
                measured_median_mm_s=med,
                measured_mean_mm_s=mean,
                ratio=med / prog if prog > 0 and v.size else float("nan"),
                ratio_mean=mean / prog if prog > 0 and v.size else float("nan"),
            )
        )
    use = mov_xy & (f_prog > 0)
    r = speed[use] / f_prog[use]
    return FeedComparison(
        speed_mm_s=speed,
        state=state,
        segments=segments,
        ratio_median=float(np.median(r)) if r.size else float("nan"),
        ratio_mean=float(np.mean(r)) if r.size else float("nan"),
        speed_quantum_mm_s=q / (2 * h * period),
        three_d=z is not None,
        n_breaks=int(len(breaks)),
        notes=notes,
    )


# ---------------------------------------------------------------- plain numbers


def _num(x):
    """A JSON-able number: float, or None for NaN/inf."""
    x = float(x)
    return x if math.isfinite(x) else None


def trace_summary(
    t_s: np.ndarray,
    command_mm: dict[str, np.ndarray],
    actual_mm: dict[str, np.ndarray],
    *,
    programmed_feed_mm_s: np.ndarray | None = None,
    xy_axes: tuple[str, str] = ("x", "y"),
    z_axis: str | None = "z",
    settings: ServoSettings = DEFAULTS,
) -> dict:
    """Plain JSON-able numbers of a servo trace (NaN written as None): ``n_samples``,
    ``period_s``, ``duration_s``, ``axes`` (per axis: tracking rms/max mm, lags s, quantum mm),
    ``contour`` (if both ``xy_axes`` are present), ``feed`` (if ``programmed_feed_mm_s`` is given;
    3-D when ``z_axis`` is present)."""
    period = _period_s(t_s)
    t = np.asarray(t_s, dtype=float)
    n = len(t)
    cmd_all = np.column_stack([_column(command_mm[ax], n, f"command position of axis {ax}") for ax in command_mm]) if command_mm else np.zeros((n, 0))
    breaks = trace_breaks(cmd_all, settings=settings)
    servo = servo_metrics(t, command_mm, actual_mm, breaks=breaks, settings=settings)
    out: dict = {"n_samples": int(n), "period_s": period, "duration_s": float(t[-1] - t[0]), "n_breaks": int(len(breaks)), "axes": {}}
    for ax, s in servo.items():
        out["axes"][ax] = {
            "tracking_rms_mm": _num(s.tracking_rms_mm),
            "tracking_max_mm": _num(s.tracking_max_mm),
            "tracking_max_t_s": _num(s.tracking_max_t_s),
            "lag_xcorr_s": _num(s.lag_s.xcorr),
            "lag_first_order_tau_s": _num(s.lag_s.first_order),
            "first_order_rms_mm": _num(s.first_order_rms_mm),
            "n_moving": s.n_moving,
            "position_quantum_mm": _num(s.position_quantum_mm),
            "range_mm": [_num(s.range_mm[0]), _num(s.range_mm[1])],
        }
    bx, by = xy_axes
    if bx in command_mm and by in command_mm:
        cxy = np.column_stack([command_mm[bx], command_mm[by]])
        axy = np.column_stack([actual_mm[bx], actual_mm[by]])
        try:
            ce = contour_error(t, cxy, axy, breaks=breaks, settings=settings)
            out["contour"] = {
                "rms_mm": _num(ce.rms_mm),
                "max_mm": _num(ce.max_mm),
                "p99_mm": _num(ce.p99_mm),
                "max_t_s": _num(ce.max_t_s),
                "max_xy_mm": [_num(ce.max_xy_mm[0]), _num(ce.max_xy_mm[1])],
                "n_moving": ce.n_moving,
            }
        except IdentificationError as exc:
            out["contour"] = {"error": str(exc)}
        if programmed_feed_mm_s is not None:
            z = actual_mm.get(z_axis) if z_axis else None
            fc = feed_comparison(t, axy, programmed_feed_mm_s, actual_z_mm=z, breaks=breaks, settings=settings)
            out["feed"] = {
                "three_d": fc.three_d,
                "ratio_median": _num(fc.ratio_median),
                "ratio_mean": _num(fc.ratio_mean),
                "speed_quantum_mm_s": _num(fc.speed_quantum_mm_s),
                "segments": [
                    {
                        "t0_s": _num(g.t0_s),
                        "t1_s": _num(g.t1_s),
                        "programmed_mm_s": _num(g.programmed_mm_s),
                        "measured_median_mm_s": _num(g.measured_median_mm_s),
                        "measured_mean_mm_s": _num(g.measured_mean_mm_s),
                        "ratio": _num(g.ratio),
                        "ratio_mean": _num(g.ratio_mean),
                        "n_xy": g.n_xy,
                        "n_z_only": g.n_z_only,
                        "n_idle": g.n_idle,
                    }
                    for g in fc.segments
                ],
                "notes": list(fc.notes),
            }
    return out


def summary_row(summary: dict) -> dict[str, float | int | None]:
    """One flat row of a fleet table from a :func:`trace_summary` (per-axis keys prefixed
    ``<axis>_``, contour keys ``contour_``, feed ratios ``feed_``)."""
    row: dict = {k: summary[k] for k in ("n_samples", "period_s", "duration_s", "n_breaks")}
    for ax, d in summary["axes"].items():
        for k in ("tracking_rms_mm", "tracking_max_mm", "lag_xcorr_s", "lag_first_order_tau_s", "position_quantum_mm"):
            row[f"{ax}_{k}"] = d[k]
    for k in ("rms_mm", "max_mm", "p99_mm"):
        row[f"contour_{k}"] = summary.get("contour", {}).get(k)
    for k in ("ratio_median", "ratio_mean"):
        row[f"feed_{k}"] = summary.get("feed", {}).get(k)
    return row


# ---------------------------------------------------------------- the figure


def servo_trace_plot(
    t_s: np.ndarray,
    command_mm: dict[str, np.ndarray],
    actual_mm: dict[str, np.ndarray],
    *,
    xy_axes: tuple[str, str] = ("x", "y"),
    settings: ServoSettings = DEFAULTS,
    title: str = "",
):
    """Figure (the caller saves and closes it): left, the commanded XY path (grey line) and the
    actual one (points coloured by contour error, mm; the maximum ringed); right, the tracking error
    ``command - actual`` (mm) of each axis against time, with the rounding step dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(t_s, dtype=float)
    breaks = trace_breaks(np.column_stack([np.asarray(command_mm[ax], float) for ax in command_mm]), settings=settings)
    servo = servo_metrics(t, command_mm, actual_mm, breaks=breaks, settings=settings)
    fig, (ax_p, ax_e) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1, 1.4]})
    bx, by = xy_axes
    if bx in command_mm and by in command_mm:
        cxy = np.column_stack([command_mm[bx], command_mm[by]])
        axy = np.column_stack([actual_mm[bx], actual_mm[by]])
        ce = contour_error(t, cxy, axy, breaks=breaks, settings=settings)
        cl = cxy.copy()
        if len(breaks):  # no line across a break of the record
            cl = np.insert(cl, breaks + 1, np.nan, axis=0)
        ax_p.plot(cl[:, 0], cl[:, 1], color="0.6", lw=0.8, label="commanded")
        sc = ax_p.scatter(axy[ce.moving, 0], axy[ce.moving, 1], c=ce.error_mm[ce.moving], s=6, cmap="viridis", label="actual (moving in XY)", rasterized=True)
        fig.colorbar(sc, ax=ax_p, label="contour error (mm)")
        ax_p.plot(*ce.max_xy_mm, "o", mfc="none", mec="C3", ms=10, label=f"max {ce.max_mm:.3g} mm at {ce.max_t_s:.1f} s")
        ax_p.set_aspect("equal", adjustable="datalim")
        ax_p.set_xlabel(f"{bx} (mm)")
        ax_p.set_ylabel(f"{by} (mm)")
        ax_p.set_title(f"XY path: contour error rms {ce.rms_mm:.3g} mm, p99 {ce.p99_mm:.3g} mm", fontsize=9)
        ax_p.legend(fontsize=7, loc="best")
    else:
        ax_p.set_axis_off()
    for i, (ax, s) in enumerate(servo.items()):
        e = np.asarray(command_mm[ax], float) - np.asarray(actual_mm[ax], float)
        ax_e.step(t, e, where="mid", lw=0.8, color=f"C{i}", label=f"{ax}: rms {s.tracking_rms_mm:.3g} mm, lag {1e3 * s.lag_s.xcorr:.3g} / tau {1e3 * s.lag_s.first_order:.3g} ms")
    q = max((s.position_quantum_mm for s in servo.values()), default=0.0)
    if q > 0:
        for sgn in (-1, 1):
            ax_e.axhline(sgn * q, color="0.5", lw=0.8, ls="--")
    ax_e.set_xlabel("time (s)")
    ax_e.set_ylabel("command - actual (mm)")
    ax_e.set_title("tracking error (dashed: the largest rounding step of the positions)", fontsize=9)
    ax_e.grid(True, lw=0.3)
    ax_e.legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def servo_trace_figure(path: str | os.PathLike, t_s: np.ndarray, command_mm: dict[str, np.ndarray], actual_mm: dict[str, np.ndarray], **kwargs) -> Path:
    """Draw :func:`servo_trace_plot` to ``path`` (``.svg`` or ``.png``), atomically."""
    import matplotlib.pyplot as plt

    from workbench.files import atomic_outputs

    p = Path(path)
    fmt = p.suffix.lower().lstrip(".")
    if fmt not in ("svg", "png"):
        from workbench.errors import OutputError

        raise OutputError(f"{p}: figure format {fmt!r}: expected .svg or .png")
    fig = servo_trace_plot(t_s, command_mm, actual_mm, **kwargs)
    with atomic_outputs(p) as (tmp,):
        fig.savefig(tmp, format=fmt, dpi=130)
    plt.close(fig)
    return p

"""The limits of a feed plan, each defined once as an object (issues 18 and 39).

A limit is a bound on a backward difference of a sampled signal: the feed (first difference of
the path position ``s = p L``), the path jerk (its third difference), the axis accelerations and
jerks (second and third differences of the desired positions per axis), and the contour error's
rows ``C p + d``. Each limit is one object (:class:`PathLimit`, :class:`AxisLimit`,
:class:`ContourLimit`), the pattern of toppra's constraint objects: it gives

- its **rows** in the window LP's variable ``p``, ``lo <= G p + k <= hi`` (``matrix``, ``offset``,
  ``bounds``), which every LP form of :mod:`workbench.feedrate.lp` reads (the cvxpy reference
  ``WindowLP`` through ``expression``, the same stencil on cvxpy expressions);
- its **values** on a plan, with plain numpy from the positions (:func:`difference`), which
  :func:`~workbench.feedrate.lp.audit` (the LP's solution checked apart from the solver), the
  planner's true-path check (:func:`true_path_violations`) and the run metrics
  (:func:`kinematic_maxima`) read.

So a limit means the same thing in the LP forms, the audit, the true-path check and the metrics,
and a new limit is one more object (see ``docs/develop.md``, "where do I add a new LP limit").

Units: mm, s (``ts``: the control period); positions (N, axes) mm; ``p`` dimensionless.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: backward-difference stencils, the newest sample first: ``D^k x_t = Σ_j c_j x_{t-j}``
STENCILS = {1: (1.0, -1.0), 2: (1.0, -2.0, 1.0), 3: (1.0, -3.0, 3.0, -1.0)}
#: the committed samples a window's differences continue from
N_HIST = 3
#: the axis limits' kinds and their difference orders
AXIS_KINDS = {"acceleration": 2, "jerk": 3}


def unit(order: int) -> str:
    """The unit of a position's ``order``-th derivative: mm/s, mm/s², mm/s³."""
    return "mm/s" + {1: "", 2: "²", 3: "³"}[order]


def difference(x: np.ndarray, order: int, ts: float) -> np.ndarray:
    """``D^order x / ts^order`` along the first axis (samples): (N - order, ...) (mm/s^order)."""
    return np.diff(x, order, axis=0) / ts**order


def difference_matrix(n: int, order: int) -> np.ndarray:
    """(n, n) ``D^order`` over a horizon of ``n`` samples, its history terms left out (they are the
    rows' offset, :func:`history_difference`)."""
    return sum(c * np.eye(n, k=-j) for j, c in enumerate(STENCILS[order]))


def history_difference(x_ext, order: int, n: int):
    """``D^order`` (not divided by ``ts^order``) at the last ``n`` samples of ``x_ext`` (``N_HIST + n``
    samples: the committed ones first): (n,). The same stencil on a numpy array or a cvxpy expression."""
    out = x_ext[N_HIST: N_HIST + n]  # the stencil's newest coefficient is 1
    for j, c in enumerate(STENCILS[order][1:], start=1):
        term = x_ext[N_HIST - j: N_HIST - j + n]
        term = term if abs(c) == 1 else abs(c) * term  # (cvxpy: no 1.0 * a parameter's expression)
        out = out + term if c > 0 else out - term
    return out


@dataclass(frozen=True)
class PathLimit:
    """``lo <= D^order s / ts^order <= hi`` on the path position ``s = p L`` (mm/s^order): the feed
    (order 1, ``lo = 0``: p never goes back) and the path jerk (order 3). Hard rows (no slack);
    exact in p (no linearization)."""

    name: str
    order: int
    lo: float
    hi: float

    def bounds(self, ts: float, length_mm: float) -> tuple[float, float]:
        """``(lo, hi)`` in p per sample^order."""
        return self.lo * ts**self.order / length_mm, self.hi * ts**self.order / length_mm

    def matrix(self, data, D: np.ndarray) -> np.ndarray:
        """``G``: the difference operator itself (the same for every window)."""
        return D

    def offset(self, data, n: int) -> np.ndarray:
        """``k`` (n,): the committed samples' terms."""
        return history_difference(np.concatenate([np.asarray(data.p_hist, dtype=float), np.zeros(n)]), self.order, n)

    def expression(self, p_ext):
        """``G p + k`` as a cvxpy expression of ``p_ext = [p_hist, p]``."""
        return history_difference(p_ext, self.order, p_ext.shape[0] - N_HIST)

    def values(self, p_ext: np.ndarray, ts: float, length_mm: float) -> np.ndarray:
        """The limited quantity (mm/s^order) at the horizon's samples, from ``p_ext = [p_hist, p]``
        with plain numpy."""
        return difference(np.asarray(p_ext, dtype=float) * length_mm, self.order, ts)[N_HIST - self.order:]


@dataclass(frozen=True)
class AxisLimit:
    """``|D^order x_axis| / ts^order <= limit`` (mm/s^order) on an axis's desired position: its
    acceleration (``kind``, order 2) or jerk (order 3). In the LP the positions are linearized,
    ``x = a + f'(p_e) p`` (Eq. 10) continued from the committed ones, and the rows carry a bounded,
    penalized slack."""

    kind: str
    order: int
    axis: int
    limit: float

    @property
    def name(self) -> str:
        return f"{self.kind} {'xy'[self.axis]}"

    def bounds(self, ts: float, length_mm: float | None = None) -> tuple[float, float]:
        """``(lo, hi)`` in mm per sample^order."""
        b = self.limit * ts**self.order
        return -b, b

    def matrix(self, data, D: np.ndarray) -> np.ndarray:
        """``G = D diag(f')`` (n, n)."""
        return D * data.fp[:, self.axis][None, :]

    def offset(self, data, n: int) -> np.ndarray:
        """``k`` (n,): the difference of the committed positions and of ``a``."""
        return history_difference(np.concatenate([data.x_hist[:, self.axis], data.a[:, self.axis]]), self.order, n)

    def expression(self, x_ext):
        """``G p + k`` as a cvxpy expression of ``x_ext = [x_hist, a + f' p]`` (one axis)."""
        return history_difference(x_ext, self.order, x_ext.shape[0] - N_HIST)

    def values(self, xs: np.ndarray, ts: float, *, committed: int = N_HIST) -> np.ndarray:
        """``|D^order x| / ts^order`` (mm/s^order) of positions ``xs`` ((N, 2) mm) at the samples after
        the first ``committed`` (a window's three committed ones; ``order`` for a whole run: every
        difference): (N - committed,)."""
        return np.abs(difference(xs[:, self.axis], self.order, ts)[committed - self.order:])


@dataclass(frozen=True)
class ContourLimit:
    """``|C p + d| <= E`` (mm): the contour error the servo model predicts (Eqs. 12-13), rows over
    the horizon and the rest after it; ``E`` the window's own limit (``data.e_max_mm``) or
    ``e_max_mm``. Soft rows: a bounded or unbounded penalized slack, and a priced band."""

    e_max_mm: float
    name: str = "contour"

    def limit(self, data) -> float:
        """This window's ``E`` (mm)."""
        return self.e_max_mm if data.e_max_mm is None else data.e_max_mm

    def bounds(self, data) -> tuple[float, float]:
        e = self.limit(data)
        return -e, e

    def matrix(self, data, D=None) -> np.ndarray:
        return data.C

    def offset(self, data, n: int | None = None) -> np.ndarray:
        return data.d

    def values(self, p: np.ndarray, data) -> np.ndarray:
        """``|C p + d|`` (mm) of a plan ``p`` (n_h,)."""
        return np.abs(data.C @ p + data.d)


def axis_limits(limits) -> list[AxisLimit]:
    """The axis limits of ``limits`` (a :class:`~workbench.feedrate.lp.Limits`), in the LP forms'
    column order: acceleration x, y, then jerk x, y (if any)."""
    out = [AxisLimit("acceleration", AXIS_KINDS["acceleration"], i, limits.a_max_mm_s2) for i in range(2)]
    if limits.j_max_mm_s3 is not None:
        out += [AxisLimit("jerk", AXIS_KINDS["jerk"], i, limits.j_max_mm_s3) for i in range(2)]
    return out


def feed_limit(limits) -> PathLimit:
    """The feed limit: ``0 <= D s / ts <= V_max`` (monotone p)."""
    return PathLimit("feed", 1, 0.0, limits.v_max_mm_s)


def path_jerk_limit(limits) -> PathLimit | None:
    """The path jerk limit ``|D³ s| / ts³ <= J_path`` (None: none)."""
    j = limits.path_jerk_mm_s3
    return None if j is None else PathLimit("path jerk", 3, -j, j)


def contour_limit(limits) -> ContourLimit | None:
    """The contour limit (None without one: ``e_max_mm = inf``)."""
    return ContourLimit(limits.e_max_mm) if np.isfinite(limits.e_max_mm) else None


def true_path_violations(xs: np.ndarray, limits, ts: float, *, tol: float = 0.01, contour_mm: np.ndarray | None = None, contour_allowed_mm: float | None = None) -> list[str]:
    """The axis limits on the true path ``xs = f([p_hist, p])`` ((3 + n_h, 2) mm: the three
    committed samples first, so every difference of the horizon is continued from them), held to
    ``1 + tol`` of each limit, and a predicted contour error ``contour_mm`` to ``contour_allowed_mm``.
    Returns the violations in words (empty if none)."""
    bad = []
    for kind, order in AXIS_KINDS.items():
        lims = [c for c in axis_limits(limits) if c.kind == kind]
        if lims:
            worst = max(c.values(xs, ts).max() for c in lims)
            if worst > lims[0].limit * (1 + tol):
                bad.append(f"true-path {kind} {worst:.0f} {unit(order)}")
    if contour_mm is not None and contour_mm.max() > contour_allowed_mm:
        bad.append(f"predicted contour error {contour_mm.max():.4f} mm")
    return bad


def kinematic_maxima(x_d: np.ndarray, ts: float) -> dict:
    """The largest feed (the norm of the axes' velocity, mm/s) and per-axis acceleration and jerk
    (every :class:`AxisLimit` kind, over the whole run) of desired positions ``x_d`` ((N, 2) mm,
    axes x, y) at the servo rate."""
    out = {"feed": float(np.linalg.norm(difference(x_d, 1, ts), axis=1).max())}
    for kind, order in AXIS_KINDS.items():
        out[kind] = {ax: float(AxisLimit(kind, order, i, np.inf).values(x_d, ts, committed=order).max()) for i, ax in enumerate("xy")}
    return out


def within(maxima: dict, limits, rtol: float = 0.01) -> bool:
    """Whether :func:`kinematic_maxima` hold ``limits`` (feed, each axis limit) within ``rtol``."""
    ok = maxima["feed"] <= limits.v_max_mm_s * (1 + rtol)
    return ok and all(maxima[c.kind]["xy"[c.axis]] <= c.limit * (1 + rtol) for c in axis_limits(limits))

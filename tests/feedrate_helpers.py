"""What the LP, planner, closed-loop and comparison tests share: the servo period, Eq. 16 models,
a window's LP data, the two formulations of the window LP beside their cvxpy reference."""

from __future__ import annotations

import numpy as np

from workbench.feedrate.lp import MatrixLP, SplineLP, WindowData, WindowLP

TS = 0.002


def _models(spec):
    return {a: spec.nominal(a) for a in "xy"}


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



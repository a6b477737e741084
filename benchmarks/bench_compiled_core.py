"""What a compiled core would buy the DT closed loop (issue 18's open decision): an estimate.

The loop's compute outside the LP is numpy calls on arrays of tens to hundreds of elements, where
each call's overhead is most of its cost. This benchmark compiles two of its parts with numba
(installed for this benchmark only: ``pip install numba``; the product does not use it) and runs
the comparison's DT-based run (the seed's settings on reference machine v2, the butterfly, as
``bench_feedrate.py``) with and without them, alternating, in one process:

- the path's evaluation ``f(p), f'(p)`` (the arc-length table's interval search and cubic, then
  the NURBS by de Boor's algorithm: 9 µs for 90 points against about 100 µs), and with it the loop
  without ``KeptPath`` (its lookups would cost more than evaluating);
- the look-ahead guess's two passes (``WindowPlanner.ahead``).

The compiled path agrees with the numpy one to about 1e-13 mm, not to the bit, so the runs differ
as any last-bit change moves this chaotic loop (their cycle times are printed): the compute is
compared between runs of about the same length, not the same run. The first compiled run in a
process pays numba's compilation (cached on disk after it): one run of each is made first and not
counted.

Run:  pip install numba && python benchmarks/bench_compiled_core.py [--scenarios air,machining] [--rounds 5]
"""

from __future__ import annotations

import argparse
import copy
import math
from dataclasses import replace

import numpy as np

from workbench.feedrate.settings import LIMITS

try:
    from numba import njit
except ImportError:  # the benchmark's own dependency
    raise SystemExit("error: this benchmark needs numba (pip install numba); the product does not use it") from None


@njit
def _pchip(x, c, p):
    n = p.size; m = x.size - 1
    out = np.empty(n)
    for j in range(n):
        v = min(max(p[j], 0.0), 1.0)
        lo, hi = 0, m
        while hi - lo > 1:
            mid = (lo + hi) >> 1
            if x[mid] <= v: lo = mid
            else: hi = mid
        s = v - x[lo]
        out[j] = ((c[lo, 0] * s + c[lo, 1]) * s + c[lo, 2]) * s + c[lo, 3]
    return out

@njit
def _deboor(t, c, k, u, out):
    """out[j, :] = sum_i c[i, :] B_{i,k}(u_j)."""
    n = t.size - k - 1  # (scipy pads a derivative's coefficients: the knots decide)
    N = np.empty(k + 1); left = np.empty(k + 1); right = np.empty(k + 1)
    for j in range(u.size):
        x = u[j]
        l = k
        lo, hi = k, n  # interval: t[l] <= x < t[l+1], l in [k, n-1]
        while hi - lo > 1:
            mid = (lo + hi) >> 1
            if t[mid] <= x: lo = mid
            else: hi = mid
        l = lo
        N[0] = 1.0
        for d in range(1, k + 1):
            left[d] = x - t[l + 1 - d]
            right[d] = t[l + d] - x
            saved = 0.0
            for r in range(d):
                den = right[r + 1] + left[d - r]
                tmp = N[r] / den if den != 0.0 else 0.0
                N[r] = saved + right[r + 1] * tmp
                saved = left[d - r] * tmp
            N[d] = saved
        for q in range(c.shape[1]):
            acc = 0.0
            for r in range(k + 1):
                acc += c[l - k + r, q] * N[r]
            out[j, q] = acc

@njit
def _f_df(x, cc, t0, c0, k0, t1, c1, k1, u0, u1, L, p):
    u = _pchip(x, cc, p)
    for j in range(u.size):
        u[j] = min(max(u[j], u0), u1)
    h0 = np.empty((u.size, 3)); h1 = np.empty((u.size, 3))
    _deboor(t0, c0, k0, u, h0); _deboor(t1, c1, k1, u, h1)
    f = np.empty((u.size, 2)); d = np.empty((u.size, 2))
    for j in range(u.size):
        w0 = h0[j, 2]; w1 = h1[j, 2]
        cx = h0[j, 0] / w0; cy = h0[j, 1] / w0
        dx = (h1[j, 0] - w1 * cx) / w0; dy = (h1[j, 1] - w1 * cy) / w0
        nrm = math.sqrt(dx * dx + dy * dy)
        f[j, 0] = cx; f[j, 1] = cy; d[j, 0] = L * dx / nrm; d[j, 1] = L * dy / nrm
    return f, d

@njit
def _guess(turn_p, v_follow, p0, v0, ak, dg, m, a_step, j_step, v_step, n_h):
    a2 = a_step * a_step
    vel = np.zeros(n_h); turns = np.zeros(n_h)
    pk, vk = p0, v0
    for k in range(n_h):
        i = int((pk - p0) / dg)
        turn_k = turn_p[m if m < i else i]
        a_turn = vk * vk * turn_k
        room = a2 - a_turn * a_turn
        dv_turn = 0.9 * math.sqrt(0.0 if room < 0.0 else room)
        dv_jerk = (0.0 if ak < 0.0 else ak) + j_step
        v_new = vk + (dv_jerk if dv_jerk < dv_turn else dv_turn)
        cap = v_follow[k]
        if cap < v_new: v_new = cap
        cap = math.sqrt(a_step / turn_k) if turn_k > 0.0 else v_step
        if cap < v_new: v_new = cap
        if v_step < v_new: v_new = v_step
        ak, vk = v_new - vk, v_new
        vel[k], turns[k] = vk, turn_k
        pk += vk
    vel[n_h - 1] = 0.0
    ak = 0.0
    v_next = 0.0
    for k in range(n_h - 2, -1, -1):
        a_turn = v_next * v_next * turns[k + 1]
        room = a2 - a_turn * a_turn
        dv_turn = 0.9 * math.sqrt(0.0 if room < 0.0 else room)
        dv_jerk = (0.0 if ak < 0.0 else ak) + j_step
        v_new = v_next + (dv_jerk if dv_jerk < dv_turn else dv_turn)
        v_new = v_new if v_new < vel[k] else vel[k]
        ak, vel[k], v_next = v_new - v_next, v_new, v_new
    return vel


def compiled_ahead(self, previous, p_hist):
    """``WindowPlanner.ahead`` with its two passes compiled (the same steps as the product's)."""
    from scipy.ndimage import maximum_filter1d
    n_w, n_h, L, ts = self.n_w, self.n_h, self.L, self.ts
    v_step = self.limits.v_max_mm_s * ts / L
    a_step = self.limits.a_max_mm_s2 * self.keep * ts**2 / L
    p0, v0 = float(p_hist[2]), float(p_hist[2] - p_hist[1])
    span = min(1.05 * n_h * v_step, 1.0 - p0)
    if span <= 0.0:
        return np.full(n_h, p0)
    if previous is not None:
        v = np.diff(np.concatenate([[p0], previous[n_w:]]))
        i_brake = v.size - 1
        while i_brake > 0 and v[i_brake - 1] >= v[i_brake]:
            i_brake -= 1
        v_follow = np.concatenate([v[:i_brake], np.full(n_h - i_brake, max(v[i_brake], v0))])
    else:
        v_follow = np.full(n_h, v_step)
    m = 4 * n_h
    grid = p0 + np.linspace(0.0, span, m + 1)
    turn_p = np.abs(np.diff(self.path.df(grid) / L, axis=0)).max(axis=1) * (m / span)
    w = int(min(m, np.ceil(v_step * m / span)))
    turn_p = maximum_filter1d(np.append(turn_p, turn_p[-1]), 2 * w + 1)
    dg = span / m
    j_step = self.limits.path_jerk_mm_s3 * ts**3 / L if self.limits.path_jerk_mm_s3 is not None and np.isfinite(self.limits.path_jerk_mm_s3) else math.inf
    vel = _guess(turn_p, np.ascontiguousarray(v_follow, dtype=float), p0, v0, float(p_hist[2] - 2 * p_hist[1] + p_hist[0]), dg, m, a_step, j_step, v_step, n_h)
    out = np.minimum(p0 + np.cumsum(vel), 1.0)
    out[-3:] = out[-1]
    return out


def compiled_path_f_df(path):
    """``f_df(p)`` of an :class:`~workbench.path.nurbs.ArcLengthPath` by the compiled kernels."""
    path.u_of_p(np.array([0.5]))  # builds the arc-length table's interpolant
    it = path._interp
    s0, s1 = path.nurbs._splines(1)
    u0, u1 = path.nurbs.domain
    args = (np.ascontiguousarray(it.x, dtype=float), np.ascontiguousarray(it.c.T, dtype=float), np.ascontiguousarray(s0.t, dtype=float), np.ascontiguousarray(s0.c, dtype=float), int(s0.k),
            np.ascontiguousarray(s1.t, dtype=float), np.ascontiguousarray(s1.c, dtype=float), int(s1.k), float(u0), float(u1), float(path.length_mm))  # fmt: skip
    return lambda p: _f_df(*args, np.ascontiguousarray(np.asarray(p, dtype=float).ravel()))


class CompiledPath:
    """The path with ``f``, ``df``, ``f_df`` compiled (everything else the wrapped path's)."""

    def __init__(self, path):
        self._path, self.f_df = path, compiled_path_f_df(path)

    def f(self, p):
        return self.f_df(p)[0]

    def df(self, p):
        return self.f_df(p)[1]

    def __getattr__(self, name):
        return getattr(self.__dict__["_path"], name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="air,machining")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()

    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.compare import Contest, run_comparison
    from workbench.feedrate.planner import WindowPlanner
    from workbench.machine import load_machine
    from workbench.path.nurbs import butterfly

    spec = load_machine()
    path = butterfly()
    fast_path = CompiledPath(path)
    q = np.concatenate([[0.0, 1.0], np.sort(np.random.default_rng(0).random(5000))])
    (f0, d0), (f1, d1) = path.f_df(q), fast_path.f_df(q)
    print(f"compiled path against numpy's at 5002 points: largest difference {np.abs(f1 - f0).max():.1e} mm in f, {np.abs(d1 - d0).max() / path.length_mm:.1e} of L in f'")
    models = {a: spec.nominal(a) for a in "xy"}
    limits = replace(LIMITS, e_max_mm=0.12)
    numpy_ahead = WindowPlanner.ahead
    for sc in args.scenarios.split(","):
        omegas = [2 * np.pi * k * spec.cutting.spindle_rpm / 60.0 for k in spec.cutting.harmonics] if sc == "machining" else None
        kept = {}
        run = ClosedLoop.run

        def keep(self, method, **k):  # the DT run's loop as the comparison built it (pre-trained twins, calibrated margin)
            if method == "dt":
                kept["loop"] = copy.deepcopy(self)
            return run(self, method, **k)

        ClosedLoop.run = keep
        try:
            run_comparison(Contest(path, spec, models, scenario=sc, omegas=omegas, methods=("physics", "dt")), limits=limits)
        finally:
            ClosedLoop.run = run

        def one(compiled: bool, max_windows: int = 100000):
            loop = copy.deepcopy(kept["loop"])
            WindowPlanner.ahead = compiled_ahead if compiled else numpy_ahead
            if compiled:
                loop.path = loop.planner.path = fast_path
            try:
                return loop.run("dt", max_windows=max_windows)
            finally:
                WindowPlanner.ahead = numpy_ahead

        one(True)  # numba compiles (or loads its cache) here, and the process warms up: not counted
        one(False)
        ratios = {False: [], True: []}
        cycles = {False: set(), True: set()}
        for _ in range(args.rounds):
            for compiled in (False, True):
                r = one(compiled)
                ratios[compiled].append(r.compute_s / (r.p.size * spec.ts))
                cycles[compiled].add(round(r.p.size * spec.ts, 3))
        med = {k: float(np.median(v)) for k, v in ratios.items()}
        pairs = np.array(ratios[True]) / np.array(ratios[False])
        for compiled, name in ((False, "numpy (the product)"), (True, "compiled path and guess")):
            v = ratios[compiled]
            print(f"{sc:10s} {name:24s} compute / motion median {med[compiled]:.4f} (rounds {min(v):.4f}-{max(v):.4f}); run length {', '.join(f'{c:.2f}' for c in sorted(cycles[compiled]))} s")
        print(f"{sc:10s} compiled / numpy: median of the rounds' ratios {np.median(pairs):.3f} (range {pairs.min():.3f}-{pairs.max():.3f})")


if __name__ == "__main__":
    main()

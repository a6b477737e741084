"""Feedrate optimization closed-loop on the simulated machine: conservative, physics-based, DT-based.

For the optimizing methods, window by window (``n_w`` samples): the LP (:mod:`workbench.feedrate.lp`)
plans ``p`` over a horizon of ``n_h = n_w + n_tail`` samples with the servo model's affine map
(physics: the LPFBS map of Ĥ = Ĝ·C; DT: the hybrid model's map on top of it), re-linearized
``n_relin`` times at its own solution; the window's desired positions ``f(p)`` go through LPFBS
to commands, the machine runs them, the encoders come back and (DT) the hybrid model learns from
them. A failed or non-optimal solve is recorded and the previous plan's tail (which ends at rest)
is followed instead. The conservative method plans a jerk-limited trapezoidal feed under scaled
limits, the scale found by bisection on the machine until the measured contour error meets the
tolerance.

Contour errors are measured: the distance from the encoder position to the path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from workbench.errors import WorkbenchError
from workbench.feedrate.lp import Limits, MatrixLP, SplineLP, WindowData, WindowLP, audit


class FeedrateError(WorkbenchError, ValueError):
    """Settings the feedrate optimization cannot work with."""


@dataclass
class RunRecord:
    """One method's run: signals on the controller grid (mm, s) and its events."""

    method: str
    t_s: np.ndarray
    p: np.ndarray
    x_d: np.ndarray  # (N, 2)
    x_c: np.ndarray  # (N, 2)
    x_enc: np.ndarray  # (N, 2)
    x_pred: np.ndarray  # (N, 2) the servo model's prediction (x̂ or x̃)
    contour_mm: np.ndarray  # (N,) measured
    solve_ms: list = field(default_factory=list)
    compute_s: float = 0.0
    fallbacks: list = field(default_factory=list)
    audit_failures: list = field(default_factory=list)
    contour_exceeded: list = field(default_factory=list)  # windows whose plan exceeds the contour limit in prediction
    twin_health: dict = field(default_factory=dict)  # axis -> (windows, 3): trace P, cond P, innovation RMS (mm) after each window
    contour_miss_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (windows run after the first, x n_w) measured distance - planned |ε̃| (adaptive margin)
    completed: bool = True
    message: str = ""
    extra: dict = field(default_factory=dict)

    def feed_mm_s(self, length_mm: float, ts: float) -> np.ndarray:
        """(N,) feed along the path, a backward difference of ``p`` (0 at the first sample)."""
        return np.concatenate([[0.0], np.diff(self.p)]) * length_mm / ts

    def axis_accel_mm_s2(self, ts: float) -> np.ndarray:
        """(N, 2) axis accelerations of the desired positions, a central second difference (0 at both ends)."""
        zero = np.zeros((1, self.x_d.shape[1]))
        return np.vstack([zero, np.diff(self.x_d, 2, axis=0) / ts**2, zero])


class PathDistance:
    """Distance from points to a path (dense polyline, nearest segment)."""

    def __init__(self, path, *, spacing_mm: float = 0.002):
        from scipy.spatial import cKDTree

        n = max(1000, int(np.ceil(path.length_mm / spacing_mm)))
        self.pts = path.f(np.linspace(0, 1, n + 1))
        self.tree = cKDTree(self.pts)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        _, i = self.tree.query(xy)
        best = np.full(len(xy), np.inf)
        for j0 in (i - 1, i):
            j0 = np.clip(j0, 0, len(self.pts) - 2)
            a, b = self.pts[j0], self.pts[j0 + 1]
            ab = b - a
            t = np.clip(np.einsum("ij,ij->i", xy - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30), 0, 1)
            d = np.linalg.norm(xy - (a + t[:, None] * ab), axis=1)
            best = np.minimum(best, d)
        return best


def _extend(x: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([x, np.full(n - x.size, x[-1])]) if n > x.size else x[:n]


class ClosedLoop:
    """The machine, the pre-compensation and (optionally) the twin of both axes, window by window."""

    def __init__(self, path, spec, models: dict, *, scenario: str, limits: Limits, n_w: int = 30, n_tail: int = 30, n_relin: int = 12, twins: dict | None = None, seed: int = 0, parts=None, solver: str = "highs", knot_spacing: int = 5, margin: float = 0.005, tolerance_mm: float | None = None, margin_windows: int = 20, contour_slack: float = float("inf"), smoothing: float = 3.0, infeasible_windows: int = 10, lookahead: bool = True, plant_models: dict | None = None, margin_quantile: float = 1.0, calibration_misses: np.ndarray | None = None, n_rest: int | None = None):
        from workbench.machine import Parts, SimulatedMachine
        from workbench.twin.lpfbs import Lpfbs

        self.path, self.spec, self.limits = path, spec, limits
        self.ts = spec.ts
        self.n_w, self.n_h, self.n_relin = n_w, n_w + n_tail, n_relin
        if n_tail < 3:
            raise FeedrateError(f"n_tail: expected >= 3 samples (the horizon ends at rest), found {n_tail}")
        self.L = path.length_mm
        # ``lookahead``: plan one window ahead of the machine, so that the pre-compensation of the
        # window being run sees a committed window of its future before the plan's braking tail
        # (without it, LPFBS pre-compensates a stop that then does not come, and the commands
        # catch up in bursts that ring the axes' modes)
        self.n_ahead = n_w if lookahead else 0
        # ``n_rest`` (default: the tail's length): the contour rows continue over this many samples
        # at rest after the horizon, so a plan is feasible only if the error its stop leaves (a
        # lightly damped mode rings on) also stays within the limit: the terminal set is "at rest
        # with the error settling", not only "at rest"
        self.n_rest = n_tail if n_rest is None else n_rest
        if self.n_rest < 0:
            raise FeedrateError(f"n_rest: expected >= 0 samples, found {self.n_rest}")
        n_pred = self.n_ahead + self.n_h + self.n_rest  # the servo maps' rows
        x0 = path.f(np.array([0.0]))[0]
        self.pre = {}
        # ``plant_models`` (the oracle): the servo prediction goes through these models (the
        # machine's true linear dynamics) while the pre-compensation C stays LPFBS from ``models``
        for i, a in enumerate(("x", "y")):
            num, den = models[a]
            plant = None if plant_models is None else plant_models[a]
            pre = Lpfbs(num, den, self.ts, window=n_w, plant=plant)
            if pre.preview < n_pred:
                pre = Lpfbs(num, den, self.ts, window=n_w, preview=n_pred, plant=plant)
            self.pre[a] = pre.start(x0[i])
        self.twins = twins
        # with ``tolerance_mm`` (the adaptive margin): the contour limit of each window is the
        # tolerance less an upper quantile (``margin_quantile``; 1: the largest) of the recent misses
        # of the contour prediction over ``margin_windows`` windows; a miss is the measured distance
        # from the encoders to the path less the |ε̃| that the plan predicted for that sample when
        # it was planned (so it covers the twin's error and Eq. 13's linear estimate alike).
        # Its history starts with ``calibration_misses`` where given; without any, the limit is
        # the fixed E_max until the first window is measured.
        self.tolerance_mm = tolerance_mm
        self.margin_windows = margin_windows
        self.margin_quantile = margin_quantile
        if tolerance_mm is not None and not (0.0 < margin_quantile <= 1.0):
            raise FeedrateError(f"margin_quantile: expected a quantile in (0, 1], found {margin_quantile!r}")
        self.distance = PathDistance(path) if np.isfinite(limits.e_max_mm) else None  # the misses are measured either way (reported)
        # ``calibration_misses``: misses measured before the run (e.g. the twin's validation on its
        # pre-training cycle), taken as the history of one window until the run has its own
        self.calibration = None if calibration_misses is None or not np.size(calibration_misses) else np.asarray(calibration_misses, dtype=float)
        self.keep = 1.0 - margin
        self.machine = SimulatedMachine(spec, parts=parts or Parts(), scenario=scenario, seed=seed)
        self.machine.reset({a: self.pre[a].u0 for a in ("x", "y")})
        if solver not in ("spline", "highs", "cvxpy"):
            raise FeedrateError(f"solver {solver!r}: expected spline (B-spline coefficients to HiGHS), highs (every sample to HiGHS) or cvxpy (the per-sample DPP model)")
        # the LP aims at the limits less a margin (room for its linearization error on the true path)
        # and may use a bounded slack up to the limits plus 1 % (the tolerance the true path is held to)
        from dataclasses import replace

        keep = self.keep
        self.lp_limits = replace(
            limits,
            a_max_mm_s2=limits.a_max_mm_s2 * keep,
            j_max_mm_s3=None if limits.j_max_mm_s3 is None else limits.j_max_mm_s3 * keep,
            e_max_mm=limits.e_max_mm * keep,
        )
        # the contour rows are soft (an exact penalty: a solution that can hold them does): the twin
        # learns every window, so the previous plan can miss the new prediction, and the errors of
        # the next few samples are already set by the past; a hard row made the LP infeasible there
        # and the fallback (braking to rest) excited the errors it was meant to avoid. Where a plan
        # exceeds the limit in prediction, it is recorded (``RunRecord.contour_exceeded``).
        # ``contour_slack`` finite: the slack is bounded at that fraction of E_max (hard beyond).
        # ``smoothing``: the LP's cost of path jerk (see ``lp._smoothing_cost``): without it the
        # solutions are bang-bang at the sample rate and ring the axes' structural modes
        self.contour_slack = contour_slack
        # a plan predicted over 1.5 E_max this many windows in a row ends the run (brought to rest)
        self.infeasible_windows = infeasible_windows
        lp_kw = {"knot_spacing": knot_spacing} if solver == "spline" else {}
        self.lp = {"spline": SplineLP, "highs": MatrixLP, "cvxpy": WindowLP}[solver](
            self.n_h, ts=self.ts, length_mm=self.L, limits=self.lp_limits, slack=1.01 / keep - 1.0, contour_slack=(1 + contour_slack) / keep - 1.0, smoothing=smoothing,
            n_contour=self.n_h + self.n_rest, **lp_kw,
        )
        # S: the horizon's desired positions, then its last one held over the rest samples
        self.S = np.vstack([np.eye(self.n_h), np.tile(np.eye(self.n_h)[-1], (self.n_rest, 1))])
        self.S_idx = np.concatenate([np.arange(self.n_h), np.full(self.n_rest, self.n_h - 1)])  # S as rows picked: S @ v == v[S_idx]
        # the path's speed limit in p per sample; the horizon's extension matrix for LPFBS
        n_k = self.n_ahead + self.n_h  # the known window (if any) and the horizon, extended by their last value
        self.E = {a: np.vstack([np.eye(n_k), np.tile(np.eye(n_k)[-1], (self.pre[a].preview - n_k, 1))]) for a in ("x", "y")}

    def _margin_limit(self, misses: list) -> float | None:
        """The adaptive margin's contour limit: the tolerance less the ``margin_quantile`` of the
        misses of the last ``margin_windows`` windows (the calibration counting as one), within
        [0.25, 1] × the tolerance; the fixed E_max while there is no history."""
        history = ([self.calibration] if self.calibration is not None else []) + misses
        if not history:
            return self.limits.e_max_mm
        q = float(np.quantile(np.concatenate(history[-self.margin_windows:]), self.margin_quantile))
        return float(np.clip(self.tolerance_mm - max(q, 0.0), 0.25 * self.tolerance_mm, self.tolerance_mm))

    def _free_run(self, p_hist) -> np.ndarray:
        """The horizon if only the feed limit and 90 % of the acceleration limit along the path
        acted: accelerate over the window from the entry speed, then brake to rest (p per sample)."""
        v_step = self.limits.v_max_mm_s * self.ts / self.L
        a_p = 0.9 * self.limits.a_max_mm_s2 * self.ts**2 / self.L
        v, p, out = p_hist[2] - p_hist[1], p_hist[2], np.empty(self.n_h)
        for k in range(self.n_h):
            v = min(v + a_p, v_step) if k < self.n_w else max(v - a_p, 0.0)
            p = min(p + v, 1.0)
            out[k] = p
        out[-3:] = out[-1]
        return out

    def _slp(self, j, p_hist, p_ref, maps, delta, iters, solve_ms, audits, audit_every, feasible_start=False):
        """Sequential LP with a trust region from ``p_ref``: ``(plan or None, why)``. A solution that
        fails on the true path shrinks the region; one that holds becomes the new reference."""
        v_step = self.limits.v_max_mm_s * self.ts / self.L
        sol, why = None, ""
        for it in range(iters):
            data = self.window_data(p_hist, p_ref, maps)
            data.p_lo = np.maximum(p_ref - delta, p_hist[2])
            data.p_hi = np.minimum(p_ref + delta, 1.0)
            s = self.lp.solve(data)
            solve_ms.append(s.solve_s * 1e3)
            if s.status != "optimal":
                why = f"LP {s.status} (iteration {it + 1})"
                break
            if audit_every:
                bad = audit(s.p, data, ts=self.ts, length_mm=self.L, limits=self.lp_limits, slack=self.lp.slack, contour_slack=self.lp.contour_slack)
                if bad:
                    audits.append({"window": j, "violations": bad})
            lin = float(np.abs(data.C @ s.p + data.d).max()) if data.C is not None else 0.0
            true_bad = self.true_violations(p_hist, s.p, maps, lin_contour_mm=lin)
            if true_bad:
                why = "; ".join(true_bad)
                if not feasible_start and sol is None:
                    break  # the quick try failed: leave it to the safe sequence
                delta *= 0.25
                continue
            moved = np.max(np.abs(s.p - p_ref))
            sol = p_ref = s.p
            if moved < 0.02 * v_step:  # under 2 % of a sample's travel: the linearization has settled
                break
            delta = min(2 * delta, self.n_h * v_step)
        return sol, why

    def true_violations(self, p_hist, p, maps=None, tol: float = 0.01, lin_contour_mm: float = 0.0) -> list[str]:
        """The plan on the true path ``f(p)`` (not the linearization): axis limits, and the predicted
        contour error with the servo maps ``maps`` (held to the contour limit with its bounded slack,
        or, where the LP had to exceed it, to the LP's own predicted maximum ``lin_contour_mm``,
        each plus 10 % of the limit for the linearization)."""
        xs = self.path.f(np.concatenate([p_hist, p]))
        acc = np.abs(np.diff(xs, 2, axis=0)[1:]) / self.ts**2
        bad = []
        if acc.max() > self.limits.a_max_mm_s2 * (1 + tol):
            bad.append(f"true-path acceleration {acc.max():.0f} mm/s²")
        if self.limits.j_max_mm_s3 is not None:
            jerk = np.abs(np.diff(xs, 3, axis=0)) / self.ts**3
            if jerk.max() > self.limits.j_max_mm_s3 * (1 + tol):
                bad.append(f"true-path jerk {jerk.max():.0f} mm/s³")
        if maps is not None and np.isfinite(self.limits.e_max_mm):
            e = self.predicted_contour(p, maps, xs[3:])
            e_lim = self.limits.e_max_mm if self.e_window is None else self.e_window
            allowed = max(e_lim * (1 + (self.contour_slack if np.isfinite(self.contour_slack) else 0.1)), lin_contour_mm + 0.1 * e_lim)
            if e.max() > allowed:
                bad.append(f"predicted contour error {e.max():.4f} mm")
        return bad

    def predicted_contour(self, p, maps, x=None) -> np.ndarray:
        """|ε̃| of the plan ``p`` (n_h) on the true path with the servo maps (linear contour estimate
        at θ(p)), over the horizon and the rest samples after it (n_h + n_rest), mm."""
        if x is None:
            x, fp = self.path.f_df(p)
        else:
            fp = self.path.df(p)
        x = x[self.S_idx]
        th = np.arctan2(fp[:, 1], fp[:, 0])[self.S_idx]
        eps = [x[:, i] - (maps[a][0] @ x[: self.n_h, i] + maps[a][1]) for i, a in enumerate(("x", "y"))]
        return np.abs(-np.sin(th) * eps[0] + np.cos(th) * eps[1])

    def _servo_maps(self, x_known=None):
        """Per axis ``(T, T0)``: the model's prediction over the horizon ``T x_d + T0``; with the
        look-ahead, the horizon starts after the queued window whose positions ``x_known``
        ((n_ahead, 2) mm) are known."""
        out = {}
        k, n = self.n_ahead, self.n_ahead + self.n_h + self.n_rest
        for i, a in enumerate(("x", "y")):
            wm = self.pre[a].window_map()
            M = (wm.Pi @ self.E[a])[:n]
            m0 = wm.b[:n]
            if self.twins is not None:
                A, c = self.twins[a].affine_map(n)
                M, m0 = A @ M, A @ m0 + c
            T0 = m0[k:] + (M[k:, :k] @ x_known[:, i] if k else 0.0)
            out[a] = (M[k:, k: k + self.n_h], T0)  # (n_h + n_rest, n_h): the rest samples hold the horizon's last position (E)
        return out

    def window_data(self, p_hist, p_e, maps) -> WindowData:
        fpe, fp = self.path.f_df(p_e)
        a = fpe - fp * p_e[:, None]
        x_hist = self.path.f(p_hist)
        C = d = None
        if np.isfinite(self.limits.e_max_mm):
            th = np.arctan2(fp[:, 1], fp[:, 0])[self.S_idx]  # θ(p_e), the rest samples at the horizon's last
            s, c = np.sin(th), np.cos(th)
            rows = []
            for i, ax in enumerate(("x", "y")):
                T, T0 = maps[ax]
                IT = self.S - T
                rows.append((IT * fp[:, i][None, :], IT @ a[:, i] - T0))  # ε̃ = (S - T)(a + F p) - T0
            C = -s[:, None] * rows[0][0] + c[:, None] * rows[1][0]
            d = -s * rows[0][1] + c * rows[1][1]
        return WindowData(p_hist=p_hist, x_hist=x_hist, fp=fp, a=a, C=C, d=d, e_max_mm=None if self.e_window is None else self.e_window * self.keep)

    def run(self, method: str, *, max_windows: int = 100000, audit_every: bool = False, settle_s: float = 0.2) -> RunRecord:
        ts, n_w, n_h = self.ts, self.n_w, self.n_h
        v_step = self.limits.v_max_mm_s * ts / self.L
        p_hist = np.zeros(3)  # the last three planned samples
        queued = np.zeros(self.n_ahead)  # planned, run next (look-ahead)
        exec_hist = np.zeros(3)  # the last three samples run
        plan = None  # the last plan over its horizon (ends at rest)
        misses: list[np.ndarray] = []  # per window run: measured distance to the path - the plan's predicted |ε̃|, per sample (mm)
        pred_queued = np.zeros(self.n_ahead)  # the plan's predicted |ε̃| of the queued window, when it was planned
        self.e_window = None if self.tolerance_mm is None else self._margin_limit(misses)
        e_windows = []
        logs = {k: [] for k in ("p", "xd", "xc", "xe", "xp")}
        solve_ms, fallbacks, audits, exceeded = [], [], [], []
        compute = 0.0
        stopped_windows = 0
        settle = int(np.ceil(settle_s / ts / n_w))
        done_at = None
        completed, message = True, ""
        over_run, abort = 0, False
        health_from = {a: len(t.health_) for a, t in self.twins.items()} if self.twins is not None else {}
        for j in range(max_windows):
            t0 = time.perf_counter()
            x_queued = self.path.f(queued) if self.n_ahead else None
            maps = self._servo_maps(x_queued) if np.isfinite(self.limits.e_max_mm) else None
            # sequential LP with a trust region, always linearized at a plan that holds on the
            # true path (first: the previous plan, then rest where it ends), so every LP is
            # feasible at its own linearization point; a step that fails on the true path shrinks
            # the region, one that holds is taken
            p_ref = np.concatenate([plan[n_w:], np.full(n_w, plan[-1])]) if plan is not None else np.full(n_h, p_hist[2])
            sol, why = None, ""
            # first try: linearized where the axis would go if nothing but the feed and the path's
            # acceleration limited it (accelerate over the window, brake to rest in the tail), in a small
            # trust region; if that holds on the true path and the region does not bind, done;
            # if it holds but binds, it is a feasible reference for the sequence
            p_x = self._free_run(p_hist)
            q = None if abort else self._slp(j, p_hist, p_x, maps, 4 * v_step, 1, solve_ms, audits, audit_every)[0]
            if abort:  # the contour limit cannot be met: brake to rest along the last plan
                sol = p_ref
            elif q is not None and np.max(np.abs(q - p_x)) < 3.6 * v_step:
                sol = q
            else:
                sol, why = self._slp(j, p_hist, q if q is not None else p_ref, maps, n_h * v_step, self.n_relin, solve_ms, audits, audit_every, feasible_start=True)
                if sol is None and q is not None:
                    sol = q
            if sol is None:  # fallback: follow the previous plan's tail (it ends at rest), else stay
                fallbacks.append({"window": j, "t_s": j * n_w * ts, "p": float(p_hist[2]), "reason": why})
                sol = np.concatenate([plan[n_w:], np.full(n_w, plan[-1])]) if plan is not None else np.full(n_h, p_hist[2])
            plan = np.clip(sol, p_hist[2], 1.0)
            plan = np.maximum.accumulate(plan)
            if maps is not None:  # the contour rows are soft: where the plan exceeds the limit, say so
                e_lim = self.limits.e_max_mm if self.e_window is None else self.e_window
                e_plan = self.predicted_contour(plan, maps)
                e_pred = float(e_plan.max())
                if e_pred > e_lim * (1 + (self.contour_slack if np.isfinite(self.contour_slack) else 0.0)) + 1e-9:
                    exceeded.append({"window": j, "t_s": j * n_w * ts, "p": float(p_hist[2]), "predicted_mm": e_pred, "limit_mm": e_lim})
                # far over the limit window after window: the request cannot be met (not a transient)
                over_run = over_run + 1 if e_pred > 1.5 * e_lim + 1e-6 else 0
                if over_run >= self.infeasible_windows and not abort:
                    abort = True
                    message = (
                        f"stopped at p = {p_hist[2]:.4f} ({p_hist[2] * self.L:.2f} mm of {self.L:.2f} mm): the contour limit {e_lim:.4g} mm cannot be met "
                        f"(predicted {e_pred:.4g} mm for {over_run} windows in a row); the machine was brought to rest"
                    )
            # the window run now: the queued one (look-ahead) or the plan's first; LPFBS sees it and
            # what follows it (the true desired positions, not the linearized ones)
            p_win = queued if self.n_ahead else plan[:n_w]
            xd_pre = self.path.f(np.concatenate([queued, plan]))
            xd_win = xd_pre[:n_w]
            xc_w, xp_w = np.empty((n_w, 2)), np.empty((n_w, 2))
            for i, a in enumerate(("x", "y")):
                xc_w[:, i], xp_w[:, i] = self.pre[a].step(_extend(xd_pre[:, i], self.pre[a].preview))
            pred_win = pred_queued if self.n_ahead else (e_plan[:n_w] if maps is not None else None)
            if self.n_ahead:
                queued = plan[:n_w].copy()
                pred_queued = e_plan[:n_w] if maps is not None else np.zeros(n_w)
            compute += time.perf_counter() - t0
            batch = self.machine.step({"x": xc_w[:, 0], "y": xc_w[:, 1]})
            xe_w = np.column_stack([batch.encoder_mm["x"], batch.encoder_mm["y"]])
            t1 = time.perf_counter()
            if self.twins is not None:
                pred = np.empty((n_w, 2))
                for i, a in enumerate(("x", "y")):
                    pred[:, i] = self.twins[a].predict(xp_w[:, i])
                    self.twins[a].partial_fit(xp_w[:, i], xe_w[:, i])
                xp_w = pred
            compute += time.perf_counter() - t1
            if self.distance is not None and (j > 0 or not self.n_ahead):  # with the look-ahead, window 0 runs the rest it started at
                misses.append(self.distance(xe_w) - pred_win)
            if self.tolerance_mm is not None:
                self.e_window = self._margin_limit(misses)
                e_windows.append(self.e_window)
            for k, v in zip(("p", "xd", "xc", "xe", "xp"), (p_win, xd_win, xc_w, xe_w, xp_w)):
                logs[k].append(v)
            p_hist = np.concatenate([p_hist, plan[:n_w]])[-3:]
            exec_hist = np.concatenate([exec_hist, p_win])[-3:]
            moving = exec_hist[2] - exec_hist[0] > 0 or (self.n_ahead and np.ptp(np.concatenate([exec_hist, queued])) > 0)
            stopped_windows = 0 if moving else stopped_windows + 1
            if (abort or exec_hist[2] >= 1.0 - 1e-12) and not moving:  # at rest: settle, then end
                done_at = done_at if done_at is not None else j
                if j - done_at >= settle:
                    completed = completed and not abort
                    break
            elif stopped_windows > 200:
                last = "no progress"
                if exceeded and (not fallbacks or exceeded[-1]["window"] > fallbacks[-1]["window"]):
                    last = f"predicted contour error {exceeded[-1]['predicted_mm']:.4g} mm > limit {exceeded[-1]['limit_mm']:.4g} mm"
                elif fallbacks:
                    last = fallbacks[-1]["reason"]
                completed, message = False, (
                    f"stopped at p = {p_hist[2]:.4f} ({p_hist[2] * self.L:.2f} mm of {self.L:.2f} mm): the limits cannot be met from there "
                    f"(last: {last}); the machine was brought to rest"
                )
                break
        else:
            completed, message = False, f"max_windows ({max_windows}) reached at p = {p_hist[2]:.4f}"
        cat = {k: np.concatenate(v) for k, v in logs.items()}
        n = cat["p"].size
        return RunRecord(
            method=method,
            t_s=np.arange(n) * ts,
            p=cat["p"],
            x_d=cat["xd"],
            x_c=cat["xc"],
            x_enc=cat["xe"],
            x_pred=cat["xp"],
            contour_mm=np.zeros(n),
            solve_ms=solve_ms,
            compute_s=compute,
            fallbacks=fallbacks,
            audit_failures=audits,
            completed=completed,
            message=message,
            contour_exceeded=exceeded,
            twin_health={a: np.array([[h.trace_p, h.cond_p, h.innovation_rms_mm] for h in self.twins[a].health_[k:]]).reshape(-1, 3) for a, k in health_from.items()},
            extra={"e_window_mm": {"min": min(e_windows), "median": float(np.median(e_windows)), "max": max(e_windows)}} if e_windows else {},
            contour_miss_mm=np.concatenate(misses) if misses else np.zeros(0),
        )


def conservative_run(path, spec, models: dict, *, scenario: str, v_max_mm_s: float, a_max_mm_s2: float, jerk_time_s: float = 0.02, seed: int = 0, parts=None, dwell_s: float = 0.2) -> RunRecord:
    """A jerk-limited trapezoidal feed (curvature slow-downs) through LPFBS on the machine."""
    from workbench.feedrate.profile import curvature_limited
    from workbench.machine import Parts, SimulatedMachine
    from workbench.twin.lpfbs import lpfbs_run

    t0 = time.perf_counter()
    prof = curvature_limited(path, ts=spec.ts, v_max_mm_s=v_max_mm_s, a_max_mm_s2=a_max_mm_s2, dwell_s=dwell_s, axis_a_max_mm_s2=0.99 * a_max_mm_s2)
    p = prof.p
    k = max(1, int(round(jerk_time_s / spec.ts)))
    if k > 1:  # jerk limit: the speed smoothed by a k-sample average (trapezoidal acceleration)
        dp = np.convolve(np.concatenate([np.diff(p), np.zeros(k)]), np.ones(k) / k)[: p.size - 1 + k]
        p = np.minimum(np.concatenate([[0.0], np.cumsum(dp)]), 1.0)
        p = np.concatenate([p, np.ones(int(round(dwell_s / spec.ts)))])
    xd = path.f(p)
    xc = np.empty_like(xd)
    xh = np.empty_like(xd)
    for i, a in enumerate(("x", "y")):
        xc[:, i], xh[:, i] = lpfbs_run(xd[:, i], *models[a], spec.ts)
    compute = time.perf_counter() - t0
    m = SimulatedMachine(spec, parts=parts or Parts(), scenario=scenario, seed=seed)
    # at rest under the command that holds x̂ at the path's start (LPFBS's u0 = x_d(0) / Ĝ(1))
    m.reset({a: xd[0, i] * np.polyval(models[a][1], 1.0) / np.polyval(models[a][0], 1.0) for i, a in enumerate(("x", "y"))})
    b = m.step({"x": xc[:, 0], "y": xc[:, 1]})
    xe = np.column_stack([b.encoder_mm["x"], b.encoder_mm["y"]])
    return RunRecord(method="conservative", t_s=np.arange(p.size) * spec.ts, p=p, x_d=xd, x_c=xc, x_enc=xe, x_pred=xh, contour_mm=np.zeros(p.size), compute_s=compute)


def lagged_path_distance(xy: np.ndarray, ref: np.ndarray, *, window: int = 25) -> np.ndarray:
    """Distance (N,) from each point ``xy[k]`` to the polyline ``ref`` (N, 2) near the same sample:
    the nearest vertex ``ref[k+o]`` for ``|o| <= window`` (50 ms at 500 Hz: the servo lag), then
    the exact distance to its two segments (the contour error of a recorded run whose desired
    positions are logged; time-local, so a self-crossing path is not mistaken for the nearby
    branch; O(N window))."""
    xy = np.asarray(xy, dtype=float)
    ref = np.asarray(ref, dtype=float)
    n = len(xy)
    if n < 2:
        return np.zeros(n)
    k = np.arange(n)
    rx, ry, x, y = ref[:, 0], ref[:, 1], xy[:, 0], xy[:, 1]
    best_d2 = np.full(n, np.inf)
    best_j = k.copy()
    for o in range(-window, window + 1):
        j = np.clip(k + o, 0, n - 1)
        d2 = (rx[j] - x) ** 2 + (ry[j] - y) ** 2
        better = d2 < best_d2
        best_d2[better] = d2[better]
        best_j[better] = j[better]
    out = np.sqrt(best_d2)
    for j0 in (best_j - 1, best_j):  # the segments on either side of the nearest vertex
        j0 = np.clip(j0, 0, n - 2)
        a, ab = ref[j0], ref[j0 + 1] - ref[j0]
        d = xy - a
        t = np.clip(np.einsum("ij,ij->i", d, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30), 0.0, 1.0)
        np.minimum(out, np.hypot(d[:, 0] - t * ab[:, 0], d[:, 1] - t * ab[:, 1]), out=out)
    return out

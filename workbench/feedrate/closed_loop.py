"""Feedrate optimization closed-loop: conservative, physics-based, DT-based (seed §3.3).

For the optimizing methods, window by window (``n_w`` samples), :class:`ClosedLoop` runs its parts:

    planner (window LP, linearization) ──► servo model: LPFBS commands ──► plant ──► encoders
        ▲                                                                            │
        └──── servo maps (physics, or the twin on top) ◄── twin learns (RLS) ◄───────┘
                  contour limit (fixed, or tolerance − recent misses) ◄── measured misses

- :class:`~workbench.feedrate.planner.WindowPlanner`: the LP over a horizon of ``n_h = n_w +
  n_tail`` samples with the servo model's affine map, linearized at the previous plan (else sequentially), held to the true
  path; a failed solve is recorded and the previous plan's tail (which ends at rest) followed;
- :class:`~workbench.feedrate.servo.ServoPredictor`: LPFBS (Ĥ = Ĝ·C) and the hybrid model;
- :class:`~workbench.feedrate.margin.ContourMargin`: each window's contour limit;
- a :class:`~workbench.feedrate.plant.Plant` (the simulated machine: ``SimulatedPlant``).

The conservative method (:func:`conservative_run`) plans a jerk-limited trapezoidal feed under
scaled limits, the scale found by bisection on the machine until the measured contour error meets
the tolerance (:func:`workbench.feedrate.compare.run_comparison`).

Contour errors are measured: the distance from the encoder position to the path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from workbench.errors import FeedrateError  # noqa: F401  (raised here; its home is workbench.errors, below every feedrate module)
from workbench.feedrate.lp import Limits
from workbench.feedrate.margin import Margin
from workbench.feedrate.servo import Servo
from workbench.feedrate.settings import LIMITS, LOOP, LoopSettings
from workbench.path.distance import PathDistance
from workbench.path.kept import KeptPath
from workbench.settings import check
from workbench.twin.settings import TWIN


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
    window_compute_ms: list = field(default_factory=list)  # per window: the loop's compute for it (plan, commands, the twin's update, the margin; not the machine), ms
    window_solves: list = field(default_factory=list)  # per window: the LPs its plan took
    window_sequence: list = field(default_factory=list)  # per window: whether its plan went on to the planner's sequence (no one-solve start held)
    window_deadline: list = field(default_factory=list)  # per window: whether its plan was cut short by the deadline (``ClosedLoop(loop=replace(LOOP, deadline_ms=...))``; all False without one)
    deadline_ms: float | None = None  # the deadline the run's plans had (None: none)
    fallbacks: list = field(default_factory=list)
    audit_failures: list = field(default_factory=list)
    contour_exceeded: list = field(default_factory=list)  # windows whose plan exceeds the window's contour limit in prediction (committed by the past, or priced up to the tolerance)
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


#: a run that has not moved for this many windows, or has moved at under CREEP_FEED_FRACTION of the
#: feed limit on average over them, is ended (brought to rest, ``completed = False``, a message)
STALL_WINDOWS = 200
CREEP_FEED_FRACTION = 0.01


def check_deadline(deadline_ms) -> float | None:
    """``deadline_ms`` as a float of milliseconds (None: none), else a one-line :class:`FeedrateError`."""
    if deadline_ms is None:
        return None
    if isinstance(deadline_ms, bool) or not isinstance(deadline_ms, (int, float, np.integer, np.floating)):
        raise FeedrateError(f"deadline_ms: expected a positive number of milliseconds (or None: no deadline), found {deadline_ms!r}")
    try:
        return float(check(LoopSettings, "deadline_ms", float(deadline_ms), error=FeedrateError))
    except FeedrateError:
        raise FeedrateError(f"deadline_ms: expected a positive number of milliseconds (or None: no deadline), found {deadline_ms!r}") from None


def one_blas_thread(fn):
    """``fn`` run with BLAS on one thread (``threadpoolctl``): the loop's matrices are small, and more
    threads only add synchronization; one thread also makes the runs the same on any core count."""
    import functools

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapped


class ClosedLoop:
    """The planner, the servo model (pre-compensation and twin) and a plant, window by window.

    Parts (issue 18): :class:`~workbench.feedrate.planner.WindowPlanner` (the window LP and its
    linearization), :class:`~workbench.feedrate.servo.ServoPredictor` (LPFBS and the twin),
    :class:`~workbench.feedrate.margin.ContourMargin` (each window's contour limit) and the
    ``plant`` (:class:`~workbench.feedrate.plant.Plant`: the simulated machine, or anything that
    takes a window of commands and returns the encoders; the loop never builds one).
    """

    def __init__(self, path, servo: Servo, *, plant, limits: Limits, loop: LoopSettings = LOOP, n_w: int = TWIN.n_w, contour: Margin = Margin()):
        """``servo``: Ĝ, and the twins and the oracle's plant models where they are
        (:class:`~workbench.feedrate.servo.Servo`); ``loop``: the loop's settings, whole (the
        planner's, the look-ahead, the adaptive margin's windows and quantile,
        ``infeasible_windows``, ``deadline_ms``); ``n_w``: the committed window (the twin's);
        ``contour``: how the contour limit is held, the fixed E_max or the adaptive margin, and the priced band
        (:class:`~workbench.feedrate.margin.Margin`)."""
        from workbench.feedrate.margin import ContourMargin
        from workbench.feedrate.plant import Plant
        from workbench.feedrate.planner import WindowPlanner
        from workbench.feedrate.servo import ServoPredictor

        if not isinstance(servo, Servo):
            raise FeedrateError(f"servo: expected a Servo (Ĝ per axis, and twins or plant models), found {type(servo).__name__}")
        twins = servo.twins

        n_tail, lookahead = loop.n_tail, loop.lookahead
        if not isinstance(plant, Plant):
            raise FeedrateError(f"plant: expected a Plant (ts, reset, step), found {type(plant).__name__}")
        # a real controller's deadline for each window's plan, from the window's start: past it the
        # planner's sequence stops at its plan that holds (planner's module doc); None keeps runs reproducible
        self.deadline_ms = check_deadline(loop.deadline_ms)
        self.path, self.limits, self.plant = path, limits, plant
        self.ts = plant.ts
        self.n_w, self.n_h = n_w, n_w + n_tail
        if n_tail < 3:
            raise FeedrateError(f"n_tail: expected >= 3 samples (the horizon ends at rest), found {n_tail}")
        self.L = path.length_mm
        # ``lookahead``: plan one window ahead of the machine, so that the pre-compensation of the
        # window being run sees a committed window of its future before the plan's braking tail
        # (without it, LPFBS pre-compensates a stop that then does not come, and the commands
        # catch up in bursts that ring the axes' modes)
        self.n_ahead = n_w if lookahead else 0
        # ``n_rest`` (the tail's length): the contour rows continue over this many samples
        # at rest after the horizon, so a plan is feasible only if the error its stop leaves (a
        # lightly damped mode rings on) also stays within the limit: the terminal set is "at rest
        # with the error settling", not only "at rest"
        self.n_rest = n_tail
        x0 = path.f(np.array([0.0]))[0]
        self.distance = PathDistance(path) if np.isfinite(limits.e_max_mm) else None  # the misses are measured either way (reported)
        # the planner's and the loop's evaluations of the path kept (each plan is evaluated several
        # times); the arrays they evaluate have up to n_ahead + n_h + 3 points, the look-ahead's
        # grid of the path's turns (4 n_h + 1, longer) is not kept
        self.path = path = KeptPath(path, max_size=self.n_ahead + self.n_h + 3)
        self.servo = ServoPredictor(servo.models, ts=self.ts, x0_mm=x0, n_w=n_w, n_h=self.n_h, n_rest=self.n_rest, n_ahead=self.n_ahead, twins=twins, plant_models=servo.plant_models, length_mm=self.L)
        self.twins = twins
        self.friction = any(t.friction_feature for t in (twins or {}).values())
        self.planner = WindowPlanner(path, ts=self.ts, limits=limits, n_w=n_w, n_rest=self.n_rest, loop=loop, priced_to_mm=contour.priced_to_mm)
        self.margin = ContourMargin(limits.e_max_mm, tolerance_mm=contour.tolerance_mm, windows=loop.margin_windows, quantile=loop.margin_quantile, calibration=contour.calibration_misses)
        self.contour_slack = loop.contour_slack
        # a plan predicted over 1.5 E_max this many windows in a row ends the run (brought to rest)
        self.infeasible_windows = loop.infeasible_windows
        self.plant.reset(self.servo.rest_commands)

    @one_blas_thread
    def run(self, method: str, *, max_windows: int = 100000, audit_every: bool = False, settle_s: float = 0.2, progress=None, every_s: float = 2.0) -> RunRecord:
        """Window by window until the path's end is reached and the axes have settled (or the run
        is stopped: the limits cannot be met, see ``RunRecord.message``).

        BLAS runs on one thread meanwhile: the loop's matrices are small (at most a few hundred
        rows), and more threads only add synchronization (measured on 2 cores: compute / motion
        0.28 on one thread, 0.46 on two), and one thread makes the runs the same on any core count.

        ``progress``: called with a line every ``every_s`` seconds of wall time (windows done, p,
        the windows to expect at the pace so far)."""
        ts, n_w = self.ts, self.n_w
        t_start = t_said = time.perf_counter()
        planner, servo, margin = self.planner, self.servo, self.margin
        p_hist = np.zeros(3)  # the last three planned samples
        queued = np.zeros(self.n_ahead)  # planned, run next (look-ahead)
        exec_hist = np.zeros(3)  # the last three samples run
        plan = None  # the last plan over its horizon (ends at rest)
        pred_queued = np.zeros(self.n_ahead)  # the plan's predicted |ε̃| of the queued window, when it was planned
        planner.e_window = margin.limit()
        e_windows = []
        logs = {k: [] for k in ("p", "xd", "xc", "xe", "xp")}
        # the run's record, its lists filled window by window (its signals at the end: _finish)
        rec = RunRecord(method, *[np.zeros(0)] * 7, deadline_ms=self.deadline_ms)
        solve_ms, fallbacks, exceeded = rec.solve_ms, rec.fallbacks, rec.contour_exceeded
        stopped_windows = 0
        settle = int(np.ceil(settle_s / ts / n_w))
        done_at = None
        completed, message = True, ""
        over_run, abort = 0, False
        margin.misses = []  # each run measures its own (the calibration stays)
        for twin in (self.twins or {}).values():  # and is a run of its own to the twins (their feed harmonics: the time from 0, the spindle's angle not known)
            twin.start_run()
        p_windows = []  # the path position run after each window
        health_from = {a: len(t.health_) for a, t in self.twins.items()} if self.twins is not None else {}
        for j in range(max_windows):
            t0 = time.perf_counter()
            solves_before, sequence_before, cut_before = len(solve_ms), planner.sequence_windows, planner.deadline_windows
            planner.deadline = None if self.deadline_ms is None else t0 + self.deadline_ms / 1e3
            x_queued = self.path.f(queued) if self.n_ahead else None
            # the p before the horizon: the last sample run and the queued window (look-ahead), else the last planned
            p_known = np.concatenate([exec_hist[2:], queued]) if self.n_ahead else p_hist[2:]
            # where a twin's friction feature is taken: the plan the loop expects, the last one's tail
            x_ref = self.path.f(planner.tail(plan, p_hist)) if self.friction else None
            maps = servo.maps(x_queued, p_known, x_ref) if np.isfinite(self.limits.e_max_mm) else None
            if abort:  # the contour limit cannot be met: brake to rest along the last plan
                plan = planner.monotone(planner.tail(plan, p_hist), p_hist)
            else:
                plan, why = planner.plan(j, p_hist, plan, maps, solve_ms=solve_ms, audits=rec.audit_failures, audit_every=audit_every)
                if why is not None:
                    fallbacks.append({"window": j, "t_s": j * n_w * ts, "p": float(p_hist[2]), "reason": why})
            if maps is not None:  # the contour rows are soft: where the plan exceeds the limit, say so
                e_lim = planner.e_limit
                e_plan = planner.predicted_contour(plan, maps)
                e_pred = float(e_plan.max())
                if e_pred > e_lim * (1 + (self.contour_slack if np.isfinite(self.contour_slack) else 0.0)) + 1e-9:
                    exceeded.append({"window": j, "t_s": j * n_w * ts, "p": float(p_hist[2]), "predicted_mm": e_pred, "limit_mm": e_lim})
                # far over the limit (and its priced band) window after window: the request cannot be met (not a transient)
                over_run = over_run + 1 if e_pred > 1.5 * e_lim + planner.e_band + 1e-6 else 0
                if over_run >= self.infeasible_windows and not abort:
                    abort = True
                    message = f"{self._stop_at(p_hist[2])}: the contour limit {e_lim:.4g} mm cannot be met (predicted {e_pred:.4g} mm for {over_run} windows in a row); the machine was brought to rest"
            # the window run now: the queued one (look-ahead) or the plan's first; LPFBS sees it and
            # what follows it (the true desired positions, not the linearized ones)
            p_win = queued if self.n_ahead else plan[:n_w]
            xd_pre = self.path.f(np.concatenate([queued, plan]))
            xd_win = xd_pre[:n_w]
            xc_w, xp_w = servo.commands(xd_pre)
            pred_win = pred_queued if self.n_ahead else (e_plan[:n_w] if maps is not None else None)
            if self.n_ahead:
                queued = plan[:n_w].copy()
                pred_queued = e_plan[:n_w] if maps is not None else np.zeros(n_w)
            spent = time.perf_counter() - t0
            enc = self.plant.step({"x": xc_w[:, 0], "y": xc_w[:, 1]})
            xe_w = np.column_stack([enc["x"], enc["y"]])
            t1 = time.perf_counter()
            xp_w = servo.learn(xp_w, xe_w, np.concatenate([exec_hist[2:], p_win]))
            if self.distance is not None and (j > 0 or not self.n_ahead):  # with the look-ahead, window 0 runs the rest it started at
                margin.record(self.distance(xe_w) - pred_win)
            if margin.adaptive:
                planner.e_window = margin.limit()
                e_windows.append(planner.e_window)
            spent += time.perf_counter() - t1  # the twin's update and the margin's measurement are the loop's work too
            rec.compute_s += spent
            rec.window_compute_ms.append(spent * 1e3)
            rec.window_solves.append(len(solve_ms) - solves_before)
            rec.window_sequence.append(planner.sequence_windows > sequence_before)
            rec.window_deadline.append(planner.deadline_windows > cut_before)
            for k, v in zip(("p", "xd", "xc", "xe", "xp"), (p_win, xd_win, xc_w, xe_w, xp_w)):
                logs[k].append(v)
            p_hist = np.concatenate([p_hist, plan[:n_w]])[-3:]
            exec_hist = np.concatenate([exec_hist, p_win])[-3:]
            if progress is not None and time.perf_counter() - t_said >= every_s:
                t_said = time.perf_counter()
                pace = f" of about {int(np.ceil((j + 1) / exec_hist[2]))}" if exec_hist[2] > 0.02 else ""
                progress(f"{method} run: window {j + 1}{pace}, p = {exec_hist[2]:.3f} of the path, {t_said - t_start:.0f} s into the run")
            moving = exec_hist[2] - exec_hist[0] > 0 or (self.n_ahead and np.ptp(np.concatenate([exec_hist, queued])) > 0)
            stopped_windows = 0 if moving else stopped_windows + 1
            p_windows.append(exec_hist[2])
            # creeping: moving, but for STALL_WINDOWS windows at under CREEP_FEED_FRACTION of the feed limit on average
            creeping = (moving and len(p_windows) > STALL_WINDOWS and exec_hist[2] < 1.0 - 1e-12
                        and (p_windows[-1] - p_windows[-1 - STALL_WINDOWS]) * self.L < CREEP_FEED_FRACTION * self.limits.v_max_mm_s * STALL_WINDOWS * n_w * ts)  # fmt: skip
            if (abort or exec_hist[2] >= 1.0 - 1e-12) and not moving:  # at rest: settle, then end
                done_at = done_at if done_at is not None else j
                if j - done_at >= settle:
                    completed = completed and not abort
                    break
            elif creeping and not abort:  # brake to rest along the last plan, then end (as a contour limit that cannot be met)
                abort, message = True, self._crept(p_hist[2], exceeded)
            elif stopped_windows > STALL_WINDOWS:
                completed, message = False, self._stalled(p_hist[2], exceeded, fallbacks)
                break
        else:
            completed, message = False, f"max_windows ({max_windows}) reached at p = {p_hist[2]:.4f}"
        rec.completed, rec.message = completed, message
        return self._finish(rec, logs, e_windows, health_from)

    def _stop_at(self, p: float) -> str:
        return f"stopped at p = {p:.4f} ({p * self.L:.2f} mm of {self.L:.2f} mm)"

    def _crept(self, p: float, exceeded: list) -> str:
        """Why a run that crept was ended (at ``p``; ``exceeded``: its plans over the limit in prediction)."""
        return (
            f"{self._stop_at(p)}: the plan crept at under {CREEP_FEED_FRACTION:.0%} of the feed limit for {STALL_WINDOWS} windows ({STALL_WINDOWS * self.n_w * self.ts:.0f} s"
            + (f"; last: predicted contour error {exceeded[-1]['predicted_mm']:.4g} mm > limit {exceeded[-1]['limit_mm']:.4g} mm" if exceeded else "")
            + "); the machine was brought to rest"
        )

    def _stalled(self, p: float, exceeded: list, fallbacks: list) -> str:
        """Why a run that stopped moving was ended: the last thing that held it (a predicted excess,
        a fallback's reason, or the objective's choice to stay at rest)."""
        planner = self.planner
        last = "no progress"
        if exceeded and (not fallbacks or exceeded[-1]["window"] > fallbacks[-1]["window"]):
            last = f"predicted contour error {exceeded[-1]['predicted_mm']:.4g} mm > limit {exceeded[-1]['limit_mm']:.4g} mm"
        elif fallbacks:
            last = fallbacks[-1]["reason"]
        elif planner.lp.smoothing > 0:  # every plan held on the true path and stayed where it was: the objective's choice
            last = (f"no progress: the LP's plans stay at rest; with smoothing = {planner.lp.smoothing:g} the path-jerk cost of starting "
                    f"and stopping within the {planner.n_h}-sample horizon outweighs the travel: lower smoothing or lengthen n_tail")
        return f"{self._stop_at(p)}: the limits cannot be met from there (last: {last}); the machine was brought to rest"

    def _finish(self, rec: RunRecord, logs: dict, e_windows: list, health_from: dict) -> RunRecord:
        """``rec`` with the run's signals (the windows' ``logs`` laid end to end), the twins' health
        since the run started (``health_from``: axis -> its first entry), the window limits' range
        and the margin's misses."""
        cat = {k: np.concatenate(v) for k, v in logs.items()}
        n = cat["p"].size
        rec.t_s, rec.p, rec.x_d, rec.x_c, rec.x_enc, rec.x_pred, rec.contour_mm = np.arange(n) * self.ts, cat["p"], cat["xd"], cat["xc"], cat["xe"], cat["xp"], np.zeros(n)
        rec.twin_health = {a: np.array([[h.trace_p, h.cond_p, h.innovation_rms_mm] for h in self.twins[a].health_[k:]]).reshape(-1, 3) for a, k in health_from.items()}
        if e_windows:
            rec.extra = {"e_window_mm": {"min": min(e_windows), "median": float(np.median(e_windows)), "max": max(e_windows)}}
        misses = self.margin.misses
        rec.contour_miss_mm = np.concatenate(misses) if misses else np.zeros(0)
        return rec


def conservative_run(path, spec, models: dict, *, scenario: str, v_max_mm_s: float, a_max_mm_s2: float, jerk_time_s: float = LIMITS.jerk_time_s, seed: int = 0, parts=None, dwell_s: float = 0.2) -> RunRecord:
    """A jerk-limited trapezoidal feed (curvature slow-downs) through LPFBS on the machine (a run
    on ``seed``: its conditions drawn from it as :class:`~workbench.feedrate.plant.SimulatedPlant`'s)."""
    from workbench.feedrate.profile import curvature_limited
    from workbench.machine import Parts, SimulatedMachine, run_conditions
    from workbench.twin.lpfbs import lpfbs_run

    for a in ("x", "y"):
        models[a].require_rate(spec.ts, f"the {a} axis model", "the machine", FeedrateError)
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
        xc[:, i], xh[:, i] = lpfbs_run(xd[:, i], models[a])
    compute = time.perf_counter() - t0
    m = SimulatedMachine(spec, parts=parts or Parts(), scenario=scenario, seed=seed, **run_conditions(spec, seed))
    # at rest under the command that holds x̂ at the path's start (LPFBS's u0 = x_d(0) / Ĝ(1))
    m.reset({a: models[a].rest_command(xd[0, i]) for i, a in enumerate(("x", "y"))})
    b = m.step({"x": xc[:, 0], "y": xc[:, 1]})
    xe = np.column_stack([b.encoder_mm["x"], b.encoder_mm["y"]])
    return RunRecord(method="conservative", t_s=np.arange(p.size) * spec.ts, p=p, x_d=xd, x_c=xc, x_enc=xe, x_pred=xh, contour_mm=np.zeros(p.size), compute_s=compute)

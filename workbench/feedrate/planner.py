"""The planner of the closed loop: the window LP and its linearization strategy (issue 18).

:class:`WindowPlanner` turns, once per window, the committed history and the servo model's
affine maps into a plan ``p`` over the horizon (``n_h = n_w + n_tail`` samples, ending at rest):

0. (``linearization = "warm"``, the default) one solve over the whole horizon linearized where
   the plan will likely go (:meth:`WindowPlanner.ahead`: the previous plan's tail without its
   final braking, slowed for the path's turns and made reachable, approximately),
   and where its plan fails on the true path one more linearized at that plan (a Newton step);
   where neither holds, the same at the previous plan's tail held at its end (where the last plan
   held); the first that holds is taken, else the steps below. ``"tail"``: at the tail alone (the
   MPC warm start). The tail is a straight line along the tangent at the last plan's stop, so
   a turn beyond it is not in the LP: its first solves failed on the true-path acceleration there,
   and in an exploratory run a window before one of the butterfly's sharp corners cost the sequence
   (13-15 solves); on the butterfly ``warm`` takes 1.2 solves per window against the tail's 1.7
   (``bench_feedrate.txt``), and met the DT targets
   in 23 of 24 runs against 22 (seeds 0-2; on seeds 3-5, 23 against 21), with no sample over the
   tolerance on seeds 0-2. ``"cruise"``: at the entry speed held over the window, then braking to
   rest in the tail (:meth:`WindowPlanner.cruise`). ``"free"``: at the free run (accelerate over
   the window, brake in the tail). Measured on four machine files, both scenarios, three seeds
   (``benchmarks/results/bench_dt_targets*.txt``, ``bench_feedrate.txt``): 1.2-1.7 solves per
   window against 3.7-5.0 for the sequence alone (``"sequential"``);
1. a quick solve linearized at the free run in a small trust region: taken if it holds on the
   true path and the region does not bind;
2. otherwise a sequential LP with a trust region, always linearized at a plan that holds on the
   true path (the quick solve's, else the previous plan's tail), re-linearized up to ``n_relin``
   times until a step moves the plan by under 2 % of a sample's travel; a step that fails on the
   true path shrinks the region;
3. where nothing holds: the previous plan's tail (it ends at rest), recorded as a fallback.

A deadline (:attr:`WindowPlanner.deadline`, set by the loop for each window where a real
controller's is given: ``ClosedLoop(loop=replace(LOOP, deadline_ms=...))``) stops the sequence once a plan of its own
holds on the true path (the quick solve's or a step's): past it no further solve starts and that
plan is taken. It never stops the search for a plan that holds: the previous plan's tail, the
plan that is always there, would stall the machine where every window is cut short (measured: a
square's corner from rest, with every window cut after its first solve, stops the run), so the
steps before the first plan that holds are not bounded by it. Without a deadline (the default)
the runs do not depend on the machine's speed.

The LP (:mod:`workbench.feedrate.lp`: :class:`~workbench.feedrate.lp.SplineLP` or
:class:`~workbench.feedrate.lp.MatrixLP`, by ``LoopSettings.lp``) aims at the limits less ``aim_below`` and may use a
bounded slack up to the limits plus 1 %: the tolerance the true path is held to
(:func:`workbench.feedrate.constraints.true_path_violations`). Its contour rows are soft: a
predicted excess over the window's limit (:attr:`WindowPlanner.e_limit`) up to ``priced_to_mm``
(the tolerance; :attr:`WindowPlanner.e_band`) costs travel at ``contour_price``, beyond it the
exact penalty.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from workbench.feedrate.constraints import true_path_violations
from workbench.feedrate.lp import Limits, MatrixLP, SplineLP, WindowData, audit, is_priced
from workbench.feedrate.settings import LOOP, LP_SOLVER, LoopSettings
from workbench.settings import specs

#: the solver names of LP_SOLVER (the loop's LP form -> its solver) -> the LP class; the cvxpy
#: reference (WindowLP) is the one the others are held to in the tests, not a form of the loop
SOLVERS = {"spline": SplineLP, "highs": MatrixLP}
LINEARIZATIONS = specs(LoopSettings)["linearization"].choices  # declared once, with the setting


class WindowPlanner:
    """The window LP over a path and its sequential linearization (see the module doc).

    ``e_window``: the contour limit of the window being planned (mm; None: ``limits.e_max_mm``),
    set by the loop before each :meth:`plan` (the adaptive margin's).
    """

    def __init__(self, path, *, ts: float, limits: Limits, n_w: int, n_rest: int, loop: LoopSettings = LOOP, priced_to_mm: float | None = None):
        """``loop``: the loop's settings, whole (the horizon ``n_tail``, the LP form ``lp``, its
        ``knot_spacing``, ``linearization``, ``n_relin``, ``aim_below``, ``contour_slack``,
        ``smoothing``, ``contour_price``); ``priced_to_mm``: where the priced band ends (the
        tolerance; None: no band)."""
        from workbench.errors import FeedrateError

        if loop.lp not in LP_SOLVER:
            raise FeedrateError(f"lp {loop.lp!r}: expected spline (B-spline coefficients to HiGHS) or samples (every sample to HiGHS)")
        linearization, aim_below, contour_slack, contour_price, n_tail = loop.linearization, loop.aim_below, loop.contour_slack, loop.contour_price, loop.n_tail
        if linearization not in LINEARIZATIONS:
            raise FeedrateError(f"linearization {linearization!r}: expected warm (one solve where the plan will likely go, a Newton step where it fails, the same at the previous plan's tail, then the sequence), tail (the same at the previous plan's tail alone), cruise (the same at the entry speed held), free (the same at the free run) or sequential (the sequence alone)")
        self.linearization = linearization
        self.sequence_windows = 0  # plans that went past the one-solve starts to the steps of the sequence
        self.deadline = None  # time.perf_counter() past which the sequence takes its plan that holds and starts no further solve (None: none)
        self.deadline_windows = 0  # plans cut short by their deadline
        self._cut = False  # whether the window being planned was cut short
        self.path, self.ts, self.limits = path, ts, limits
        self.L = path.length_mm
        self.n_w, self.n_h, self.n_rest, self.n_relin = n_w, n_w + n_tail, n_rest, loop.n_relin
        self.keep = 1.0 - aim_below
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
        # exceeds the limit in prediction, the loop records it (``RunRecord.contour_exceeded``).
        # ``contour_slack`` finite: the slack is bounded at that fraction of E_max (hard beyond).
        # ``smoothing``: the LP's cost of path jerk (see ``lp._smoothing_cost``): without it the
        # solutions are bang-bang at the sample rate and ring the axes' structural modes
        # ``contour_price`` and ``priced_to_mm`` (the tolerance): a predicted excess over the window's
        # limit up to the tolerance is priced in travel (lp._price_cost), not penalized exactly: with
        # an exact penalty the LP gives every bit of travel for a nanometre less of an excess the
        # past has committed (in machining about half the windows), and its feed then follows each
        # window's prediction at the path-jerk limit; beyond the tolerance the exact penalty stays
        self.contour_slack = contour_slack
        priced = priced_to_mm is not None and is_priced(contour_price)
        self.contour_price, self.priced_to_mm = (contour_price, priced_to_mm) if priced else (None, None)
        solver = LP_SOLVER[loop.lp]
        lp_kw = {"knot_spacing": loop.knot_spacing} if solver == "spline" else {}
        self.lp = SOLVERS[solver](
            self.n_h, ts=ts, length_mm=self.L, limits=self.lp_limits, slack=1.01 / keep - 1.0, contour_slack=(1 + contour_slack) / keep - 1.0, smoothing=loop.smoothing,
            n_contour=self.n_h + self.n_rest, contour_price=self.contour_price, **lp_kw,
        )
        # S: the horizon's desired positions, then its last one held over the rest samples
        self.S = np.vstack([np.eye(self.n_h), np.tile(np.eye(self.n_h)[-1], (self.n_rest, 1))])
        self.S_idx = np.concatenate([np.arange(self.n_h), np.full(self.n_rest, self.n_h - 1)])  # S as rows picked: S @ v == v[S_idx]
        self.e_window = None
        self.has_contour = bool(np.isfinite(limits.e_max_mm))

    @property
    def e_limit(self) -> float:
        """This window's contour limit (mm)."""
        return self.limits.e_max_mm if self.e_window is None else self.e_window

    @property
    def e_band(self) -> float:
        """The predicted excess over this window's limit that is priced, not penalized (mm): up to
        ``priced_to_mm``, 0 without it or with ``contour_price = inf``."""
        if self.priced_to_mm is None:
            return 0.0
        return max(self.priced_to_mm - self.e_limit, 0.0)

    def plan(self, j: int, p_hist, previous, maps, *, solve_ms: list, audits: list, audit_every: bool) -> tuple[np.ndarray, str | None]:
        """The plan of window ``j`` (n_h samples, monotone, from ``p_hist[2]``) and, where no LP
        solution held, the reason for following ``previous``'s tail (None otherwise).

        ``p_hist``: the last three planned samples; ``previous``: the last plan (None at the
        start); ``maps``: the servo maps (:meth:`ServoPredictor.maps`, None without a contour
        limit). LP solve times (ms) and audit failures are appended to ``solve_ms``, ``audits``."""
        n_w, n_h = self.n_w, self.n_h
        v_step = self.limits.v_max_mm_s * self.ts / self.L
        self._cut = False
        p_ref = self.tail(previous, p_hist)  # the plan that is always there (it ends at rest)
        why = ""
        # step 0 (module doc): one solve over the whole horizon and its Newton step, at each of the
        # linearization's points in turn (warm: the guess, then the tail, where the last plan held;
        # without a previous plan only the guess and the free run need none)
        ahead, at_tail = (lambda: self.ahead(previous, p_hist)), (lambda: p_ref)
        starts = {"warm": (ahead, at_tail), "tail": (at_tail,), "cruise": (lambda: self.cruise(p_hist),), "free": (lambda: self.free_run(p_hist),)}
        if previous is None:
            starts = {"warm": (ahead,), "free": starts["free"]}
        for start in starts.get(self.linearization, ()):
            q = self.direct(j, p_hist, start(), maps, solve_ms, audits, audit_every)
            if q is not None:
                return self.monotone(q, p_hist), None
        self.sequence_windows += 1  # the steps below run: a window the sequence may take (bench_feedrate shows their share)
        p_x = self.free_run(p_hist)  # only where the steps below run
        # step 1: linearized where the axis would go if nothing but the feed and the path's
        # acceleration limited it, in a small trust region; if that holds on the true path and the
        # region does not bind, done; if it holds but binds, it is a feasible reference for step 2:
        # the sequential LP, always linearized at a plan that holds on the true path (that one, else
        # the previous plan's tail), so every LP is feasible at its own linearization point; a step
        # that fails on the true path shrinks the region, one that holds is taken
        q = self.slp(j, p_hist, p_x, maps, 4 * v_step, 1, solve_ms, audits, audit_every)[0]
        if q is not None and (np.max(np.abs(q - p_x)) < 3.6 * v_step or self.late()):
            sol = q
        else:
            sol, why = self.slp(j, p_hist, q if q is not None else p_ref, maps, n_h * v_step, self.n_relin, solve_ms, audits, audit_every, feasible_start=True, held=q is not None)
            if sol is None and q is not None:
                sol = q
        fallback = None
        if sol is None:  # fallback: follow the previous plan's tail (it ends at rest), else stay
            fallback = why
            sol = p_ref
        return self.monotone(sol, p_hist), fallback

    def late(self) -> bool:
        """Whether this window's deadline has passed (asked only where the sequence has a plan of its
        own that holds: then it is taken, and the window counted in ``deadline_windows``; see the
        module doc)."""
        import time

        if self.deadline is None or time.perf_counter() < self.deadline:
            return False
        if not self._cut:
            self._cut = True
            self.deadline_windows += 1
        return True

    def tail(self, previous, p_hist) -> np.ndarray:
        """The previous plan's tail held at its end over a window (the plan that is always there)."""
        n_w = self.n_w
        return np.concatenate([previous[n_w:], np.full(n_w, previous[-1])]) if previous is not None else np.full(self.n_h, p_hist[2])

    #: how close to the path's end a plan is taken to be at it (mm): a tenth of the reference's encoder
    #: resolution; the step it leaves at rest is a path jerk of at most 25 m/s³ at 2 ms (on paths over
    #: 500 mm the bound is HiGHS's tolerance instead, 2e-7 of p: see monotone)
    END_MM = 1e-4

    def monotone(self, p, p_hist) -> np.ndarray:
        """``p`` clipped to ``[p_hist[2], 1]`` and made non-decreasing; within :attr:`END_MM` of the
        end, and never closer than twice HiGHS's feasibility tolerance (2e-7 of p, so that no LP's
        rounding decides it), at the end (an LP's rounding there would otherwise creep on at rest,
        window after window, and when the run ends would depend on the solver's last digits)."""
        p = np.maximum.accumulate(np.clip(p, p_hist[2], 1.0))
        p[p >= 1.0 - max(self.END_MM / self.L, 2e-7)] = 1.0
        return p

    def free_run(self, p_hist) -> np.ndarray:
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

    def cruise(self, p_hist) -> np.ndarray:
        """The horizon if the entry speed were held over the window and the tail braked to rest at
        90 % of the acceleration limit along the path (p per sample): where a plan goes when nothing
        new limits it, the one-solve linearization point of ``linearization = "cruise"``."""
        a_p = 0.9 * self.limits.a_max_mm_s2 * self.ts**2 / self.L
        v = p_hist[2] - p_hist[1]
        k = np.arange(1, self.n_h + 1)
        v_k = np.where(k <= self.n_w, v, np.maximum(v - a_p * (k - self.n_w), 0.0))
        out = np.minimum(p_hist[2] + np.cumsum(v_k), 1.0)
        out[-3:] = out[-1]
        return out

    def ahead(self, previous, p_hist) -> np.ndarray:
        """Where the plan of this window will likely go: its positions p over the horizon ((n_h,),
        the linearization point of ``linearization = "warm"``), from ``previous`` (the last plan,
        (n_h,) p, or None at the start) and ``p_hist`` (the last three committed samples, (3,) p).

        The previous plan's tail without its final braking (a window later the horizon ends
        later): its speeds, held from where that braking began; without a previous plan, the feed
        limit. Then, approximately, slowed for the path's turns and made reachable, forward from
        the entry speed and backward from rest at the horizon's end: a sample's speed at most the
        speed at which the turn there alone brings an axis to the acceleration limit less
        ``aim_below`` (the turn's largest over a sample's travel at the feed limit either side, so
        that a sharp corner between grid points is seen), a sample's gain (loss) of speed within
        90 % of the acceleration that turn leaves and within the previous sample's gain (loss) plus
        the path jerk. A guess, not a plan (the LP holds the limits), and not faithful where it
        matters least: the backward pass moves samples back from the positions the forward pass
        capped, so before a turn whose speed takes all of the acceleration it slows down early and
        passes the turn itself faster; the forward pass does not see the path's end (the guess is
        clipped there); the turns' axes' share and the change of speed together take the axes above
        the limit (tests/test_planner.py measures both). A guess faithful at the corners
        (braking along the path into each turn's speed) met the DT targets less often (17 and 18 of
        24 against 23 on ``bench_dt_targets.py``'s 24 runs, two variants, exploratory runs).
        Linearized at the previous plan's tail held at its end (a straight line beyond it:
        ``linearization = "tail"``), the LP does not see a corner past that end: its plan then
        fails on the true path, and the window costs a Newton step or the sequence (on the butterfly
        1.7 solves per window; at this guess 1.2, ``bench_feedrate.txt``)."""
        from scipy.ndimage import maximum_filter1d

        n_w, n_h, L, ts = self.n_w, self.n_h, self.L, self.ts
        v_step = self.limits.v_max_mm_s * ts / L
        a_step = self.limits.a_max_mm_s2 * self.keep * ts**2 / L  # the acceleration limit, p per sample²
        p0, v0 = float(p_hist[2]), float(p_hist[2] - p_hist[1])
        span = min(1.05 * n_h * v_step, 1.0 - p0)
        if span <= 0.0:
            return np.full(n_h, p0)
        if previous is not None:
            v = np.diff(np.concatenate([[p0], previous[n_w:]]))  # the tail's speeds (p per sample)
            i_brake = v.size - 1
            while i_brake > 0 and v[i_brake - 1] >= v[i_brake]:  # where its final braking began
                i_brake -= 1
            v_follow = np.concatenate([v[:i_brake], np.full(n_h - i_brake, max(v[i_brake], v0))]).tolist()
        else:
            v_follow = [v_step] * n_h
        # the tangent's turning per unit p, per axis (|dt/dp| L, the larger of the axes), on a grid of
        # a quarter of a sample's travel at the feed limit over the horizon's reach (turn_p, per unit p):
        # an axis's acceleration in a turn at speed v (p per sample) is v² times it (p per sample²)
        m = 4 * n_h
        grid = p0 + np.linspace(0.0, span, m + 1)
        turn_p = np.abs(np.diff(self.path.df(grid) / L, axis=0)).max(axis=1) * (m / span)
        w = int(min(m, np.ceil(v_step * m / span)))  # a sample's travel, in grid intervals
        turn_p = maximum_filter1d(np.append(turn_p, turn_p[-1]), 2 * w + 1).tolist()
        dg = span / m
        j_step = self.limits.path_jerk_mm_s3 * ts**3 / L if self.limits.path_jerk_mm_s3 is not None and np.isfinite(self.limits.path_jerk_mm_s3) else math.inf

        # the speed a sample may gain (forward) or lose (backward) at speed v in a turn turn_k:
        # min(0.9 sqrt(max(a² - (v² turn_k)², 0)), max(acceleration, 0) + jerk), written out in the
        # loops with comparisons in place of min and max (the same choices: a third of the time)
        sqrt, a2 = math.sqrt, a_step * a_step
        vel, turns_p = [0.0] * n_h, [0.0] * n_h
        pk, vk, ak = p0, v0, float(p_hist[2] - 2 * p_hist[1] + p_hist[0])
        for k in range(n_h):
            i = int((pk - p0) / dg)
            turn_k = turn_p[m if m < i else i]
            a_turn = vk * vk * turn_k
            room = a2 - a_turn * a_turn
            dv_turn, dv_jerk = 0.9 * sqrt(0.0 if room < 0.0 else room), (0.0 if ak < 0.0 else ak) + j_step
            v_new = vk + (dv_jerk if dv_jerk < dv_turn else dv_turn)
            cap = v_follow[k]
            if cap < v_new:
                v_new = cap
            cap = sqrt(a_step / turn_k) if turn_k > 0.0 else v_step
            if cap < v_new:
                v_new = cap
            if v_step < v_new:
                v_new = v_step
            ak, vk = v_new - vk, v_new
            vel[k], turns_p[k] = vk, turn_k
            pk += vk
        vel[-1] = 0.0
        ak = 0.0  # backward from rest (no acceleration there either)
        v_next = 0.0
        for k in range(n_h - 2, -1, -1):
            a_turn = v_next * v_next * turns_p[k + 1]
            room = a2 - a_turn * a_turn
            dv_turn, dv_jerk = 0.9 * sqrt(0.0 if room < 0.0 else room), (0.0 if ak < 0.0 else ak) + j_step
            v_new = v_next + (dv_jerk if dv_jerk < dv_turn else dv_turn)
            v_new = v_new if v_new < vel[k] else vel[k]
            ak, vel[k], v_next = v_new - v_next, v_new, v_new
        out = np.minimum(p0 + np.cumsum(vel), 1.0)
        out[-3:] = out[-1]  # the horizon ends at rest: its last three samples equal
        return out

    def direct(self, j, p_hist, p_ref, maps, solve_ms, audits, audit_every, steps: int = 2):
        """One solve over the whole horizon linearized at ``p_ref`` and, where its plan fails on the
        true path, up to ``steps - 1`` more, each linearized at the plan before (a Newton step: the
        plan moves little, so its own linearization is close); the first plan that holds, else None."""
        for _ in range(steps):
            s, true_bad = self.solve_checked(j, p_hist, p_ref, maps, np.full(self.n_h, p_hist[2]), np.ones(self.n_h), solve_ms, audits, audit_every)
            if s.status != "optimal":
                return None
            if not true_bad:
                return s.p
            p_ref = self.monotone(s.p, p_hist)
        return None

    def solve_checked(self, j, p_hist, p_ref, maps, p_lo, p_hi, solve_ms, audits, audit_every):
        """The LP linearized at ``p_ref`` within ``[p_lo, p_hi]``: ``(solution, its violations on the
        true path)`` (none where the LP failed); its time in ``solve_ms``, its audit in ``audits``."""
        data = self.window_data(p_hist, p_ref, maps)
        data.p_lo, data.p_hi = p_lo, p_hi
        s = self.lp.solve(data)
        solve_ms.append(s.solve_s * 1e3)
        if s.status != "optimal":
            return s, []
        if audit_every:
            bad = audit(s.p, data, ts=self.ts, length_mm=self.L, limits=self.lp_limits, slack=self.lp.slack, contour_slack=self.lp.contour_slack)
            if bad:
                audits.append({"window": j, "violations": bad})
        lin = float(np.abs(data.C @ s.p + data.d).max()) if data.C is not None else 0.0
        return s, self.true_violations(p_hist, s.p, maps, lin_contour_mm=lin)

    def slp(self, j, p_hist, p_ref, maps, delta, iters, solve_ms, audits, audit_every, feasible_start=False, held=False):
        """Sequential LP with a trust region from ``p_ref``: ``(plan or None, why)``. A solution that
        fails on the true path shrinks the region; one that holds becomes the new reference.
        ``held``: ``p_ref`` is a plan of the sequence's own that holds (the quick solve's), which the
        caller takes where this returns none: past the deadline, no further solve starts."""
        v_step = self.limits.v_max_mm_s * self.ts / self.L
        sol, why = None, ""
        for it in range(iters):
            if (sol is not None or held) and self.late():  # a plan of its own holds: past the deadline, taken
                break
            s, true_bad = self.solve_checked(j, p_hist, p_ref, maps, np.maximum(p_ref - delta, p_hist[2]), np.minimum(p_ref + delta, 1.0), solve_ms, audits, audit_every)
            if s.status != "optimal":
                why = f"LP {s.status} (iteration {it + 1})"
                break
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
        or, where the LP exceeded it (a priced or a committed excess), to the LP's own predicted
        maximum ``lin_contour_mm``, each plus 10 % of the limit for the linearization: the band is
        never added on top of the LP's own prediction)."""
        xs = self.path.f(np.concatenate([p_hist, p]))
        contour = allowed = None
        if maps is not None and self.has_contour:
            contour = self.predicted_contour(p, maps, xs[3:])
            e_lim = self.e_limit
            allowed = max(e_lim * (1 + (self.contour_slack if np.isfinite(self.contour_slack) else 0.1)), lin_contour_mm + 0.1 * e_lim)
        return true_path_violations(xs, self.limits, self.ts, tol=tol, contour_mm=contour, contour_allowed_mm=allowed)

    def predicted_contour(self, p, maps, x=None) -> np.ndarray:
        """|ε̃| of the plan ``p`` (n_h) on the true path with the servo maps (linear contour estimate
        at θ(p)), over the horizon and the rest samples after it (n_h + n_rest), mm."""
        if x is None:
            x, fp = self.path.f_df(p)
        else:
            fp = self.path.df(p)
        x = x[self.S_idx]
        th = np.arctan2(fp[:, 1], fp[:, 0])[self.S_idx]
        eps = [x[:, i] - (maps[a][0] @ x[: self.n_h, i] + maps[a][1] + (maps[a][2] @ p if maps[a][2] is not None else 0.0)) for i, a in enumerate(("x", "y"))]
        return np.abs(-np.sin(th) * eps[0] + np.cos(th) * eps[1])

    def window_data(self, p_hist, p_e, maps) -> WindowData:
        """The LP's data linearized at ``p_e`` (Eq. 10), its contour rows from the servo maps (Eqs. 12-13)."""
        fpe, fp = self.path.f_df(p_e)
        a = fpe - fp * p_e[:, None]
        x_hist = self.path.f(p_hist)
        C = d = None
        if self.has_contour:
            th = np.arctan2(fp[:, 1], fp[:, 0])[self.S_idx]  # θ(p_e), the rest samples at the horizon's last
            s, c = np.sin(th), np.cos(th)
            rows = []
            for i, ax in enumerate(("x", "y")):
                T, T0, Tp = maps[ax]
                IT = self.S - T
                M = IT * fp[:, i][None, :]
                rows.append((M if Tp is None else M - Tp, IT @ a[:, i] - T0))  # ε̃ = (S - T)(a + F p) - T0 (- Tp p: a twin's feed harmonics)
            C = -s[:, None] * rows[0][0] + c[:, None] * rows[1][0]
            d = -s * rows[0][1] + c * rows[1][1]
        return WindowData(p_hist=p_hist, x_hist=x_hist, fp=fp, a=a, C=C, d=d, e_max_mm=None if self.e_window is None else self.e_window * self.keep, e_band_mm=self.e_band * self.keep)

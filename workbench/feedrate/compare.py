"""The paper's comparison (seed §3.3): conservative vs physics-based vs DT-based, with metrics.

:func:`run_comparison` runs, on the simulated machine and one toolpath: the physics-based closed
loop (LP with Ĥ only); the DT-based closed loop, its hybrid model pre-trained on that physics-based
cycle (seed §3.3) and updated on-line; and the conservative profile, its limits scaled by
bisection until the measured contour error meets the tolerance. :func:`run_metrics` turns a
:class:`~workbench.feedrate.closed_loop.RunRecord` into the figures of ``metrics.json``.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import numpy as np

from workbench import seed as _seed
from workbench.feedrate.closed_loop import ClosedLoop, RunRecord, check_deadline, conservative_run, one_blas_thread
from workbench.path.distance import PathDistance
from workbench.feedrate.constraints import kinematic_maxima, within
from workbench.feedrate.lp import Limits
from workbench.feedrate.margin import Margin
from workbench.feedrate.plant import SimulatedPlant
from workbench.feedrate.servo import Servo
from workbench.feedrate.settings import LIMITS, LOOP, LP_SOLVER, METHODS, LimitSettings, LoopSettings
from workbench.settings import check, check_all
from workbench.twin.settings import TWIN, TwinSettings

#: seed §3.3: DT-based cycle time against the conservative method's, and the physics-based verdict
PAPER = {**{sc: {"dt_faster_than_conservative_pct": pct} for sc, pct in _seed.SEC33_DT_FASTER_PCT.items()}, "compute_s_machining": _seed.SEC33_COMPUTE_S_MACHINING}


def _motion_span(p: np.ndarray) -> tuple[int, int]:
    moving = np.flatnonzero(np.diff(p) > 0)
    if moving.size == 0:
        return 0, 0
    return int(moving[0]), int(moving[-1] + 1)


def _window_compute(per_window_ms, motion_ms: float, solves=None, sequence=None, deadline=None) -> dict:
    """Each window's compute (ms) against the window's motion (the motion over the windows): on a
    controller that queues one window ahead, a window's plan has to be ready within one window's
    motion (``over_window``: the windows that took longer; ``max_over_window``: the largest share).
    ``first``: the first window's (it pays for what a process does once: it can be the slowest).
    With each window's LP solves and whether its plan went on to the planner's sequence:
    ``max_solves``, ``sequence_windows`` and their share of the run's compute (``sequence_share``);
    with whether the deadline cut each window's plan short (only for a run that had one):
    ``deadline_windows``. No windows: ``{}``."""
    w = np.asarray(per_window_ms, dtype=float)
    if w.size == 0:
        return {}
    window_ms = motion_ms / w.size
    out = {"median": float(np.median(w)), "p99": float(np.percentile(w, 99)), "max": float(w.max()), "first": float(w[0]), "window_ms": window_ms,
           "max_over_window": float(w.max() / window_ms), "over_window": int((w > window_ms).sum())}  # fmt: skip
    if solves is not None and len(solves) == w.size:
        out["max_solves"] = int(np.max(solves))
    if sequence is not None and len(sequence) == w.size:
        seq = np.asarray(sequence, dtype=bool)
        out.update({"sequence_windows": int(seq.sum()), "sequence_share": float(w[seq].sum() / w.sum()) if w.sum() > 0 else 0.0})
    if deadline is not None and len(deadline) == w.size:
        out["deadline_windows"] = int(np.sum(deadline))
    return out


def verdict(max_contour_error_mm: float, tolerance_mm: float, spread_mm: float) -> str:
    """``"over"`` (the tolerance is missed), ``"marginal"`` (held, by less than ``spread_mm``: the
    largest error's spread between runs that differ in their last bits, so on another CPU it may
    not hold) or ``"holds"``."""
    if max_contour_error_mm > tolerance_mm:
        return "over"
    return "marginal" if tolerance_mm - max_contour_error_mm < spread_mm else "holds"


#: the oracle's runs at most (its first at the product's guard, then raised until it holds)
ORACLE_TRIES = 4


def oracle_next_guard(guard: float, peak_mm: float, tolerance_mm: float, spread: float) -> float | None:
    """The oracle's rule for its own margin (issue 37: the fastest plan known to hold the tolerance):
    None where its run at ``guard`` held; else the guard raised by the run's overshoot and one more
    measured spread (``spread``, a share of the tolerance: the peak moves that much between runs
    that differ in their last bits), at most 0.5 (the range of ``LoopSettings.margin_guard``)."""
    if peak_mm <= tolerance_mm or guard >= 0.5:
        return None
    return min(0.5, guard + (peak_mm - tolerance_mm) / tolerance_mm + max(spread, 0.01))


def run_metrics(r: RunRecord, *, ts: float, tolerance_mm: float, limits: Limits, length_mm: float, spread_mm: float | None = None) -> dict:
    """The figures of one run (see ``pipelines/README.md``); kinematics audited at the servo rate on x_d.

    ``spread_mm``: how much the largest contour error moves between runs that differ in their last
    bits (default: ``LoopSettings.margin_guard`` of the tolerance): the ``verdict``'s "marginal" band."""
    spread_mm = LOOP.margin_guard * tolerance_mm if spread_mm is None else spread_mm
    i0, i1 = _motion_span(r.p)
    ce = r.contour_mm
    over = ce > tolerance_mm
    ds = np.concatenate([[0.0], np.abs(np.diff(r.p))]) * length_mm
    km = kinematic_maxima(r.x_d, ts)
    pred = r.x_enc - r.x_pred
    sel = slice(i0, max(i1, i0 + 1))
    solve = np.asarray(r.solve_ms) if r.solve_ms else np.array([np.nan])
    feed = r.feed_mm_s(length_mm, ts)
    return {
        "cycle_time_s": (i1 - i0) * ts,
        "completed": r.completed,
        "message": r.message,
        "max_contour_error_mm": float(ce.max()),
        "p99_contour_error_mm": float(np.percentile(ce, 99)),
        "rms_contour_error_mm": float(np.sqrt(np.mean(ce[sel] ** 2))),
        "tolerance_violation_samples": int(over.sum()),
        "tolerance_headroom_mm": float(tolerance_mm - ce.max()),
        "verdict": verdict(float(ce.max()), tolerance_mm, spread_mm),
        "tolerance_violation_length_mm": float(ds[over].sum()),
        "rms_prediction_error_mm": {ax: float(np.sqrt(np.mean(pred[sel, i] ** 2))) for i, ax in enumerate("xy")},
        "max_feed_mm_s": km["feed"],
        "max_axis_accel_mm_s2": km["acceleration"],
        "max_axis_jerk_mm_s3": km["jerk"],
        "limits_within_1pct": bool(within(km, limits, rtol=0.01)),
        "lp_solve_ms": {"median": float(np.median(solve)), "p99": float(np.percentile(solve, 99)), "max": float(np.max(solve)), "solves": len(r.solve_ms)},
        "compute_time_s": r.compute_s,
        "motion_time_s": r.p.size * ts,
        "compute_over_motion": r.compute_s / (r.p.size * ts),
        **({"deadline_ms": r.deadline_ms} if r.deadline_ms is not None else {}),
        **({"window_compute_ms": _window_compute(r.window_compute_ms, r.p.size * ts * 1e3, r.window_solves, r.window_sequence, r.window_deadline if r.deadline_ms is not None else None)} if r.window_compute_ms else {}),
        "feed_total_variation_mm_s": float(np.abs(np.diff(feed[sel])).sum()),
        "path_jerk_p99_m_s3": float(np.percentile(np.abs(np.diff(r.p[sel], 3)), 99) * length_mm / ts**3 / 1e3) if i1 - i0 > 3 else 0.0,
        **({"predicted_minus_measured_contour_mm": {q: float(np.percentile(-r.contour_miss_mm, v)) for q, v in (("min", 0), ("p1", 1), ("p50", 50), ("p99", 99), ("max", 100))},
            "contour_miss_rms_mm": float(np.sqrt(np.mean(r.contour_miss_mm**2)))} if r.contour_miss_mm.size else {}),
        "fallbacks": len(r.fallbacks),
        "fallback_events": r.fallbacks[:20],
        "contour_limit_exceeded_windows": len(r.contour_exceeded),
        "audit_failures": len(r.audit_failures),
        **r.extra,
    }


@dataclass
class Comparison:
    """The three runs, their metrics and the settings."""

    scenario: str
    tolerance_mm: float
    limits: Limits
    runs: dict = field(default_factory=dict)  # method -> RunRecord
    metrics: dict = field(default_factory=dict)  # method -> dict
    settings: dict = field(default_factory=dict)
    path_points: np.ndarray | None = None


def internal_model_from_data(errors: np.ndarray, ts: float, spindle_rpm: float) -> tuple[list, list[str]]:
    """The internal model's frequencies from a run's prediction errors ``errors`` (N, axes) (mm): the
    spindle harmonics (or their aliases above the Nyquist frequency) that stand out of either axis's
    spectrum (:func:`~workbench.twin.evaluate.periodic_components`), each at the frequency the spindle
    speed gives it (folded), labelled with where it was found. Peaks that are no spindle harmonic are
    named but not used (the internal model is for the cutting forces). Returns ``(harmonics, sources)``."""
    from workbench.twin.evaluate import periodic_components
    from workbench.twin.internal_model import spindle_harmonics

    found: dict[int, float] = {}
    other: list[str] = []
    for i in range(errors.shape[1]):
        for c in periodic_components(errors[:, i], ts, spindle_rpm):
            if c.harmonic:
                found[c.harmonic] = max(found.get(c.harmonic, -np.inf), c.strength_db)
            else:
                other.append(f"{c.f_hz:.1f} Hz (no spindle harmonic: not used)")
    if not found:
        return [], sorted(set(other))
    harmonics, notes = spindle_harmonics(spindle_rpm, sorted(found), ts)
    sources = [f"{h.source}, found in the pre-training cycle's prediction error ({found[h.multiple]:.0f} dB over its spectrum)" for h in harmonics]
    return harmonics, sources + [f"dropped: {n}" for n in notes] + sorted(set(other))


def pretrained_twins(x_pred: np.ndarray, x_enc: np.ndarray, twin: TwinSettings, *, ts: float, omegas, lags: str, lead: int, feed_mm_s=None) -> tuple[dict, dict]:
    """Per axis a hybrid model fitted (ridge) on a recorded cycle (``x_pred``: the servo model's
    prediction, ``x_enc``: the encoders, (N, 2) mm), the DT's pre-training (seed §3.3). With
    ``lags = "validated"`` each axis's n2 is chosen by :func:`~workbench.twin.hybrid.select_n2` on
    that cycle (``lead``-sample predictions every ``twin.n_w``); with ``"fixed"`` it is ``twin.n2``.
    ``twin``: the hybrid model's settings, whole (its regression's λ, f0, n3, feature unit, feed
    harmonics: then ``feed_mm_s``, the cycle's path speed (N,) mm/s, is needed).
    Returns ``(twins, lag_choices)`` (the choices as plain dicts for the metrics)."""
    from workbench.errors import TwinError
    from workbench.errors import FeedrateError
    from workbench.twin.hybrid import N2_CANDIDATES, HybridModel, select_n2

    check(LoopSettings, "twin_lags", lags, error=FeedrateError)
    twins, choices = {}, {}
    for i, a in enumerate("xy"):
        model = HybridModel.from_settings(twin, omegas=omegas, ts=ts)
        try:
            ch = select_n2(x_pred[:, i], x_enc[:, i], model=model, lead=lead, n_w=twin.n_w, candidates=N2_CANDIDATES if lags == "validated" else (twin.n2,), feed_mm_s=feed_mm_s)
        except TwinError as exc:  # a cycle too short to validate on (a short toolpath): the given n2, no calibration
            choices[a] = {"n2": twin.n2, "rule": f"fixed ({exc})"}
            twins[a] = model.fit(x_pred[:, i], x_enc[:, i], feed_mm_s)
            continue
        choices[a] = {"n2": ch.n2, "rule": "one standard error" if lags == "validated" else "fixed", "lead_samples": ch.lead, "windows": ch.windows,
                      "rms_mm": {str(k): v for k, v in ch.rms_mm.items()}, "se_mm": {str(k): v for k, v in ch.se_mm.items()}, "_validation": ch}  # fmt: skip
        twins[a] = model.set_params(n2=ch.n2).fit(x_pred[:, i], x_enc[:, i], feed_mm_s)
    return twins, choices


def calibration_misses(path, run: RunRecord, choices: dict, *, lead: tuple[int, int], distance) -> np.ndarray:
    """The contour misses of the twins' validation predictions on the pre-training cycle ``run``
    (measured distance to the path less the predicted |ε̃| of Eq. 13, mm), at the leads
    ``lead = (first, end)`` the closed loop's plans have when they run: the adaptive margin's
    starting history (a conformal calibration set), before the run has measured its own. None
    where an axis could not be validated (too short a cycle)."""
    if not all("_validation" in choices[a] for a in ("x", "y")):
        return None
    vx, vy = choices["x"]["_validation"], choices["y"]["_validation"]
    k = (vx.starts[:, None] + np.arange(lead[0], lead[1])).ravel()
    xp = np.column_stack([vx.predictions[:, lead[0]: lead[1]].ravel(), vy.predictions[:, lead[0]: lead[1]].ravel()])
    th = path.theta(run.p[k])
    eps = run.x_d[k] - xp
    return distance(run.x_enc[k]) - np.abs(-np.sin(th) * eps[:, 0] + np.cos(th) * eps[:, 1])


def _public(choices: dict) -> dict:
    return {a: {k: v for k, v in c.items() if not k.startswith("_")} for a, c in choices.items()}


def true_linear_models(spec) -> dict:
    """Axis -> the machine's true linear dynamics (:class:`~workbench.lti.Discrete`; the oracle's physics model)."""
    from workbench.machine import true_linear_model

    return {a: true_linear_model(spec.axes[a], spec.ts) for a in ("x", "y")}


def raise_guard_until_held(one_try, guard: float, tolerance_mm: float, *, adaptive: bool, ts: float, say) -> tuple[RunRecord, dict, float, list]:
    """A feasible oracle (issue 37): ``one_try(guard)`` (a run and its twins) at the margin guard
    ``guard``, then again at a guard raised by its own overshoot (:func:`oracle_next_guard`, the
    first guard as the spread) until it holds, for at most :data:`ORACLE_TRIES` runs (only with the
    adaptive margin: the fixed one has no guard). Never from the DT's result. Returns the last run,
    its twins, its guard and every try (guard, largest error, cycle time, completed)."""
    spread, tries = guard, []
    while True:
        orc, twins = one_try(guard)
        peak = float(orc.contour_mm.max())
        i0, i1 = _motion_span(orc.p)
        tries.append({"margin_guard": guard, "max_contour_error_mm": peak, "cycle_time_s": (i1 - i0) * ts, "completed": orc.completed})
        nxt = oracle_next_guard(guard, peak, tolerance_mm, spread)
        if not adaptive or nxt is None or len(tries) >= ORACLE_TRIES:
            return orc, twins, guard, tries
        say(f"oracle: {1e3 * peak:.0f} µm over the {1e3 * tolerance_mm:g} µm tolerance at guard {guard:.3f}: again at {nxt:.3f}")
        guard = nxt


def conservative_bisection(path, spec, models: dict, *, scenario: str, limits: Limits, jerk_time_s: float, tolerance_mm: float, steps: int, seed: int, measure, say) -> RunRecord:
    """The conservative method: a jerk-limited trapezoidal feed under ``limits`` (mm) scaled, the
    scale found by bisection on the machine (``steps`` halvings from scale 1, which is kept where it
    meets ``tolerance_mm``) for the largest that meets it; where none tried does, the last, as it
    is. ``measure``: sets a run's measured contour error; ``say``: progress. Its record's extra holds
    the bisection's runs, the scale and whether it meets the tolerance."""
    say("conservative: bisection of the limits' scale on the machine")
    t0 = time.perf_counter()
    trials = []

    def attempt(scale):
        r = measure(conservative_run(path, spec, models, scenario=scenario, v_max_mm_s=limits.v_max_mm_s * scale, a_max_mm_s2=limits.a_max_mm_s2 * scale, jerk_time_s=jerk_time_s, seed=seed))
        i0, i1 = _motion_span(r.p)
        trials.append({"scale": scale, "max_contour_error_mm": float(r.contour_mm.max()), "cycle_time_s": (i1 - i0) * spec.ts})
        say(f"conservative: run {len(trials)} of at most {steps + 1}, scale {scale:.4f}: max contour error {1e3 * trials[-1]['max_contour_error_mm']:.0f} µm")
        return r

    best, best_scale = attempt(1.0), 1.0
    if best.contour_mm.max() > tolerance_mm:
        lo, hi, best, best_scale = 0.0, 1.0, None, None
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            r = attempt(mid)
            if r.contour_mm.max() <= tolerance_mm:
                lo, best, best_scale = mid, r, mid
            else:
                hi = mid
        if best is None:  # even the smallest scale tried misses the tolerance: report it as it is
            best, best_scale = r, mid
    best.compute_s = time.perf_counter() - t0
    best.extra["bisection"] = trials
    best.extra["scale"] = best_scale
    best.extra["meets_tolerance"] = bool(best.contour_mm.max() <= tolerance_mm)
    return best


def _settings_record(limits: LimitSettings, loop: LoopSettings, twin: TwinSettings, *, omegas, seed: int, ts: float, length_mm: float, deadline_ms) -> dict:
    """The comparison's settings as its metrics record them (the internal model's frequencies in
    Hz; an infinite contour slack or price by name; the LP form by its solver)."""
    solver = LP_SOLVER[loop.lp]
    out = {"n_w": twin.n_w, "n_tail": loop.n_tail, "n2": twin.n2, "n3": twin.n3, "ridge_lambda": twin.ridge_lambda, "forgetting": twin.forgetting, "feature_unit": twin.feature_unit, "feed_harmonics": twin.feed_harmonics, "friction_feature": twin.friction_feature,
           "internal_model_hz": [w / (2 * np.pi) for w in omegas] if omegas and not isinstance(omegas, str) else [], "seed": seed, "jerk_time_s": limits.jerk_time_s, "margin": loop.margin,
           "margin_quantile": loop.margin_quantile, "margin_guard": loop.margin_guard, "twin_lags": loop.twin_lags, "lp": solver, "knot_spacing": loop.knot_spacing if solver == "spline" else None, "linearization": loop.linearization, "smoothing": loop.smoothing, "lookahead": loop.lookahead, "contour_slack": loop.contour_slack if np.isfinite(loop.contour_slack) else "soft",
           "contour_price": loop.contour_price if np.isfinite(loop.contour_price) else "exact"}  # fmt: skip
    out.update({"ts_s": ts, "length_mm": length_mm, **({"deadline_ms": deadline_ms} if deadline_ms is not None else {})})
    return out


@dataclass(frozen=True, eq=False)
class Contest:
    """What a comparison runs, and on what: the toolpath ``path`` (an arc-length path), the
    simulated machine ``spec`` (:class:`~workbench.machine.spec.MachineSpec`), Ĝ ``models`` (axis ->
    :class:`~workbench.lti.Discrete`), the ``scenario`` (air or machining), the ``methods`` that run, the machine's noise
    ``seed``, and ``omegas``: the internal model's frequencies (rad/s; None: none), or ``"data"``:
    found in the pre-training cycle's prediction error."""

    path: object
    spec: object
    models: dict
    scenario: str
    methods: tuple = METHODS
    seed: int = 0
    omegas: object = None

    def plant(self, offset: int) -> SimulatedPlant:
        """The simulated machine with noise seed ``seed + offset`` (each method a seed of its own)."""
        return SimulatedPlant(self.spec, scenario=self.scenario, seed=self.seed + offset)


@one_blas_thread  # small matrices throughout (see ClosedLoop.run)
def run_comparison(contest: Contest, *, limits: LimitSettings = LIMITS, loop: LoopSettings = LOOP, twin: TwinSettings = TWIN, audit_every: bool = True, progress=None) -> Comparison:
    """The comparison of ``contest`` on the simulated machine (see the module doc).

    The settings travel whole: ``limits`` (the kinematic limits, the tolerance the runs are judged
    against, E_max), ``loop`` (the planner, the margin, the conservative bisection) and ``twin`` (the
    hybrid model), each checked against its declared ranges here; override fields with
    :func:`dataclasses.replace`.

    ``loop.margin``: ``"adaptive"`` holds each window of the DT-based and oracle runs below the
    tolerance less the recent misses of their contour prediction (``loop.margin_quantile`` of them over
    20 windows) and less ``loop.margin_guard`` of the tolerance (the spread between runs that differ
    in their last bits), starting from the misses of the twin's validation on the pre-training
    cycle (``limits.e_max_mm`` only where there are none); ``"fixed"`` keeps ``limits.e_max_mm``
    throughout (the seed's 25 % safety factor). ``loop.twin_lags``: see :func:`pretrained_twins`.
    ``loop.deadline_ms``: a real controller's deadline for each window's plan (see
    :class:`~workbench.feedrate.closed_loop.ClosedLoop`; None, the default: none, so that the
    comparison does not depend on the machine's speed).
    """
    from workbench.errors import FeedrateError

    for settings in (limits, loop, twin):
        check_all(settings, error=FeedrateError)
    deadline_ms = check_deadline(loop.deadline_ms)  # before any run
    tolerance_mm, adaptive = limits.tolerance_mm, loop.margin == "adaptive"
    limit_settings, limits = limits, Limits.from_settings(limits)
    if np.isfinite(limits.e_max_mm) and limits.e_max_mm > tolerance_mm:
        raise FeedrateError(f"e_max_mm {limits.e_max_mm:g}: above tolerance_mm {tolerance_mm:g}; the LP's contour limit would aim past the tolerance the runs are judged against (leave it out, or inf, for the purely kinematic optimum)")
    if unknown := [m for m in contest.methods if m not in METHODS]:
        raise FeedrateError(f"methods: unknown {unknown[0]!r}; expected some of {', '.join(METHODS)}")
    say = progress or (lambda m: None)
    path, spec, models, methods, omegas = contest.path, contest.spec, contest.models, contest.methods, contest.omegas
    dist = PathDistance(path)
    cmp = Comparison(scenario=contest.scenario, tolerance_mm=tolerance_mm, limits=limits)
    cmp.settings = _settings_record(limit_settings, loop, twin, omegas=omegas, seed=contest.seed, ts=spec.ts, length_mm=path.length_mm, deadline_ms=deadline_ms)
    cmp.path_points = path.f(np.linspace(0, 1, 4001))

    def measure(r):
        r.contour_mm = dist(r.x_enc)
        return r

    # the settings the optimizing methods share
    # the priced band (contour_price) is the adaptive margin's room for the prediction's misses: with
    # the fixed margin the seed's E_max keeps the exact penalty (its 25 % safety factor)
    # the adaptive margin holds the tolerance less the guard (margin_guard: the spread between runs
    # that differ in their last bits), and its priced band ends there
    held_mm = tolerance_mm * (1.0 - loop.margin_guard)
    loop_kw = {"limits": limits, "loop": loop, "n_w": twin.n_w}
    priced_to_mm = held_mm if adaptive else None
    n_ahead = twin.n_w if loop.lookahead else 0
    twin_kw = {"ts": spec.ts, "lags": loop.twin_lags, "lead": n_ahead + twin.n_w + loop.n_tail}
    lead = (n_ahead, n_ahead + twin.n_w)  # a plan's committed samples run this far after the twin's last measurement
    calibrated = adaptive and np.isfinite(limits.e_max_mm)  # the adaptive margin starts from the twin's misses on the pre-training cycle
    need_physics = any(m in methods for m in ("physics", "dt", "oracle"))
    if need_physics:
        say("physics-based closed loop")
        phys = measure(ClosedLoop(path, Servo(models), plant=contest.plant(0), contour=Margin(priced_to_mm=priced_to_mm), **loop_kw).run("physics", audit_every=audit_every, progress=say))
        phys_feed = phys.feed_mm_s(path.length_mm, spec.ts)  # the pre-training cycle's path speed (the twins' feed harmonics)
        if "physics" in methods:
            cmp.runs["physics"] = phys
    if isinstance(omegas, str) and omegas == "data" and need_physics:  # the internal model from the pre-training cycle's error
        harmonics, sources = internal_model_from_data(phys.x_enc - phys.x_pred, spec.ts, spec.cutting.spindle_rpm)
        omegas = [h.omega for h in harmonics] or None
        cmp.settings["internal_model_hz"] = [h.hz for h in harmonics]
        cmp.settings["internal_model_sources"] = sources
        say("internal model from the pre-training cycle: " + ("; ".join(sources) or "no spindle harmonic found"))
    if "dt" in methods:
        say("DT-based closed loop (hybrid model pre-trained on the physics-based cycle)")
        twins, lags = pretrained_twins(phys.x_pred, phys.x_enc, twin, omegas=omegas, feed_mm_s=phys_feed, **twin_kw)
        calib = calibration_misses(path, phys, lags, lead=lead, distance=dist) if calibrated else None
        margin = Margin(tolerance_mm=held_mm if adaptive else None, calibration_misses=calib, priced_to_mm=priced_to_mm)
        dt = measure(ClosedLoop(path, Servo(models, twins=twins), plant=contest.plant(1), contour=margin, **loop_kw).run("dt", audit_every=audit_every, progress=say))
        dt.extra["twin_resets"] = {a: len(t.resets_) for a, t in twins.items()}
        dt.extra["twin_lags"] = _public(lags)
        cmp.runs["dt"] = dt
    if "oracle" in methods:
        say("oracle closed loop (the DT-based loop on the true linear dynamics)")
        # the pre-training does not depend on the guard: done once
        twins_pretrained, lags, x_true_models = _oracle_twins(contest, phys, twin, omegas=omegas, feed_mm_s=phys_feed, **twin_kw)
        calib = calibration_misses(path, phys, lags, lead=lead, distance=dist) if calibrated else None

        def one_try(guard):  # each try starts from a copy of the pre-trained twins (a run updates its twins)
            twins = copy.deepcopy(twins_pretrained)
            held = tolerance_mm * (1.0 - guard) if adaptive else None
            servo = Servo(models, twins=twins, plant_models=x_true_models)
            return measure(ClosedLoop(path, servo, plant=contest.plant(1), contour=Margin(tolerance_mm=held, calibration_misses=calib, priced_to_mm=held), **loop_kw).run("oracle", audit_every=audit_every, progress=say)), twins

        orc, twins, guard, tries = raise_guard_until_held(one_try, loop.margin_guard, tolerance_mm, adaptive=adaptive, ts=spec.ts, say=say)
        orc.extra.update(twin_resets={a: len(t.resets_) for a, t in twins.items()}, twin_lags=_public(lags), oracle_margin_guard=guard, oracle_tries=tries,
                         oracle_holds=bool(tries[-1]["max_contour_error_mm"] <= tolerance_mm))  # fmt: skip
        cmp.runs["oracle"] = orc
    if "conservative" in methods:
        cmp.runs["conservative"] = conservative_bisection(path, spec, models, scenario=contest.scenario, limits=limits, jerk_time_s=limit_settings.jerk_time_s,
                                                          tolerance_mm=tolerance_mm, steps=loop.bisection_steps, seed=contest.seed + 2, measure=measure, say=say)  # fmt: skip
    for m in METHODS:  # in the order of METHODS, whatever order they ran in
        if m in cmp.runs:
            cmp.metrics[m] = run_metrics(cmp.runs[m], ts=spec.ts, tolerance_mm=tolerance_mm, limits=limits, length_mm=path.length_mm, spread_mm=loop.margin_guard * tolerance_mm)
    return cmp


def _oracle_twins(contest: Contest, phys: RunRecord, twin: TwinSettings, *, omegas, feed_mm_s, **twin_kw) -> tuple[dict, dict, dict]:
    """The oracle's pre-trained twins: the DT-based loop with the machine's true linear dynamics as
    its physics model (the same C, LPFBS from Ĝ; its prediction through the true plant), the twin
    pre-trained on that prediction of the physics-based cycle ``phys`` (it still has friction and
    cutting to learn). Returns ``(twins, their lag choices, the true models)``."""
    from workbench.identify.tffit import filter_from_rest

    true = true_linear_models(contest.spec)
    x0, models = phys.x_d[0], contest.models
    x_true = np.column_stack([filter_from_rest(true[a].num, true[a].den, phys.x_c[:, i], rest=models[a].rest_command(x0[i])) for i, a in enumerate("xy")])
    twins, lags = pretrained_twins(x_true, phys.x_enc, twin, omegas=omegas, feed_mm_s=feed_mm_s, **twin_kw)
    return twins, lags, true

"""The paper's comparison (seed §3.3): conservative vs physics-based vs DT-based, with metrics.

:func:`run_comparison` runs, on the simulated machine and one toolpath: the physics-based closed
loop (LP with Ĥ only); the DT-based closed loop, its hybrid model pre-trained on that physics-based
cycle (seed §3.3) and updated on-line; and the conservative profile, its limits scaled by
bisection until the measured contour error meets the tolerance. :func:`run_metrics` turns a
:class:`~workbench.feedrate.closed_loop.RunRecord` into the figures of ``metrics.json``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from workbench.feedrate.closed_loop import ClosedLoop, PathDistance, RunRecord, conservative_run
from workbench.feedrate.lp import Limits

METHODS = ("conservative", "physics", "dt")
#: seed §3.3: DT-based cycle time against the conservative method's, and the physics-based verdict
PAPER = {"air": {"dt_faster_than_conservative_pct": 35.0}, "machining": {"dt_faster_than_conservative_pct": 17.2}, "compute_s_machining": 2.04}


def _motion_span(p: np.ndarray) -> tuple[int, int]:
    moving = np.flatnonzero(np.diff(p) > 0)
    if moving.size == 0:
        return 0, 0
    return int(moving[0]), int(moving[-1] + 1)


def run_metrics(r: RunRecord, *, ts: float, tolerance_mm: float, limits: Limits, length_mm: float) -> dict:
    """The figures of one run (see ``pipelines/README.md``); kinematics audited at the servo rate on x_d."""
    i0, i1 = _motion_span(r.p)
    ce = r.contour_mm
    over = ce > tolerance_mm
    ds = np.concatenate([[0.0], np.abs(np.diff(r.p))]) * length_mm
    v = np.diff(r.x_d, axis=0) / ts
    a = np.diff(r.x_d, 2, axis=0) / ts**2
    jrk = np.diff(r.x_d, 3, axis=0) / ts**3
    pred = r.x_enc - r.x_pred
    sel = slice(i0, max(i1, i0 + 1))
    solve = np.asarray(r.solve_ms) if r.solve_ms else np.array([np.nan])
    return {
        "cycle_time_s": (i1 - i0) * ts,
        "completed": r.completed,
        "message": r.message,
        "max_contour_error_mm": float(ce.max()),
        "p99_contour_error_mm": float(np.percentile(ce, 99)),
        "rms_contour_error_mm": float(np.sqrt(np.mean(ce[sel] ** 2))),
        "tolerance_violation_samples": int(over.sum()),
        "tolerance_violation_length_mm": float(ds[over].sum()),
        "rms_prediction_error_mm": {ax: float(np.sqrt(np.mean(pred[sel, i] ** 2))) for i, ax in enumerate("xy")},
        "max_feed_mm_s": float(np.linalg.norm(v, axis=1).max()),
        "max_axis_accel_mm_s2": {ax: float(np.abs(a[:, i]).max()) for i, ax in enumerate("xy")},
        "max_axis_jerk_mm_s3": {ax: float(np.abs(jrk[:, i]).max()) for i, ax in enumerate("xy")},
        "limits_within_1pct": bool(
            np.linalg.norm(v, axis=1).max() <= limits.v_max_mm_s * 1.01 and np.abs(a).max() <= limits.a_max_mm_s2 * 1.01
            and (limits.j_max_mm_s3 is None or np.abs(jrk).max() <= limits.j_max_mm_s3 * 1.01)
        ),
        "lp_solve_ms": {"median": float(np.median(solve)), "p99": float(np.percentile(solve, 99)), "max": float(np.max(solve)), "solves": len(r.solve_ms)},
        "compute_time_s": r.compute_s,
        "motion_time_s": r.p.size * ts,
        "compute_over_motion": r.compute_s / (r.p.size * ts),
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


def run_comparison(
    path,
    spec,
    models: dict,
    *,
    scenario: str,
    limits: Limits,
    tolerance_mm: float,
    n_w: int = 30,
    n_tail: int = 30,
    n2: int = 2,
    n3: int = 30,
    ridge_lambda: float = 0.01,
    forgetting: float = 1.0,
    omegas=None,
    methods=METHODS,
    seed: int = 0,
    jerk_time_s: float = 0.02,
    bisection_steps: int = 8,
    audit_every: bool = True,
    adaptive_margin: bool = False,
    contour_slack: float = float("inf"),
    smoothing: float = 3.0,
    lookahead: bool = True,
    progress=None,
) -> Comparison:
    """The comparison on the simulated machine (see the module doc). ``models``: axis -> (num, den) of Ĝ."""
    from workbench.twin.hybrid import HybridModel

    say = progress or (lambda m: None)
    dist = PathDistance(path)
    cmp = Comparison(scenario=scenario, tolerance_mm=tolerance_mm, limits=limits)
    cmp.settings = {"n_w": n_w, "n_tail": n_tail, "n2": n2, "n3": n3, "ridge_lambda": ridge_lambda, "forgetting": forgetting,
                    "internal_model_hz": [w / (2 * np.pi) for w in omegas] if omegas else [], "seed": seed, "jerk_time_s": jerk_time_s, "adaptive_margin": adaptive_margin,
                    "smoothing": smoothing, "lookahead": lookahead, "contour_slack": contour_slack if np.isfinite(contour_slack) else "soft"}  # fmt: skip
    cmp.settings.update({"ts_s": spec.ts, "length_mm": path.length_mm})
    cmp.path_points = path.f(np.linspace(0, 1, 4001))

    def measure(r):
        r.contour_mm = dist(r.x_enc)
        return r

    # the settings both optimizing methods share
    loop = {"scenario": scenario, "limits": limits, "n_w": n_w, "n_tail": n_tail, "contour_slack": contour_slack, "smoothing": smoothing, "lookahead": lookahead}
    need_physics = "physics" in methods or "dt" in methods
    if need_physics:
        say("physics-based closed loop")
        phys = measure(ClosedLoop(path, spec, models, seed=seed, **loop).run("physics", audit_every=audit_every))
        if "physics" in methods:
            cmp.runs["physics"] = phys
    if "dt" in methods:
        say("DT-based closed loop (hybrid model pre-trained on the physics-based cycle)")
        twins = {}
        for i, a in enumerate("xy"):
            twins[a] = HybridModel(n2, n3, ridge_lambda=ridge_lambda, forgetting=forgetting, internal_model_omegas=omegas or None, ts=spec.ts).fit(phys.x_pred[:, i], phys.x_enc[:, i])
        dt = measure(
            ClosedLoop(path, spec, models, twins=twins, seed=seed + 1, tolerance_mm=tolerance_mm if adaptive_margin else None, **loop).run(
                "dt", audit_every=audit_every
            )
        )
        dt.extra["twin_resets"] = {a: len(t.resets_) for a, t in twins.items()}
        cmp.runs["dt"] = dt
    if "conservative" in methods:
        say("conservative: bisection of the limits' scale on the machine")
        t0 = time.perf_counter()
        trials = []

        def attempt(scale):
            r = measure(conservative_run(path, spec, models, scenario=scenario, v_max_mm_s=limits.v_max_mm_s * scale, a_max_mm_s2=limits.a_max_mm_s2 * scale, jerk_time_s=jerk_time_s, seed=seed + 2))
            i0, i1 = _motion_span(r.p)
            trials.append({"scale": scale, "max_contour_error_mm": float(r.contour_mm.max()), "cycle_time_s": (i1 - i0) * spec.ts})
            return r

        best, best_scale = attempt(1.0), 1.0
        if best.contour_mm.max() > tolerance_mm:
            lo, hi, best, best_scale = 0.0, 1.0, None, None
            for _ in range(bisection_steps):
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
        cmp.runs["conservative"] = best
    for m, r in cmp.runs.items():
        cmp.metrics[m] = run_metrics(r, ts=spec.ts, tolerance_mm=tolerance_mm, limits=limits, length_mm=path.length_mm)
    return cmp

"""Pipeline steps of the feedrate stage (see ``pipelines/README.md``)."""

from __future__ import annotations

from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param


@step(
    produces="feedrate_comparison",
    inputs={
        "machine": Input("file", "the simulated machine (machine file)", default="datasets/machines/reference_machine.toml"),
        "toolpath": Input("file", "the toolpath (NURBS JSON)", default="datasets/paths/butterfly_nurbs.json"),
        "models": Input("axis_model", "identified Ĝx, Ĝy (default: the machine file's nominal Eq. 16)", many=True, optional=True),
    },
    params={
        "scenario": Param("str", "air cutting or machining (cutting forces at the spindle harmonics)", default="air", choices=("air", "machining")),
        "v_max_mm_s": Param("float", "feed limit", default=30.0, unit="mm/s", min=1e-3),
        "a_max_m_s2": Param("float", "axis acceleration limit", default=1.0, unit="m/s²", min=1e-3),
        "j_max_m_s3": Param("float", "axis jerk limit (none: no jerk rows)", unit="m/s³", optional=True, min=1e-3),
        "path_jerk_m_s3": Param("float", "jerk limit along the path for the LP methods (default: the conservative profile's, A_max over its 20 ms jerk time: 50 m/s³ at 1 m/s², so every method runs under the same kinematic limits; inf: no such rows)", unit="m/s³", optional=True, min=1e-3, finite=False),
        "tolerance_mm": Param("float", "contour tolerance the measured error is judged against", default=0.15, unit="mm", min=0.0),
        "e_max_mm": Param("float", "contour limit of the LP (inf or left out: the purely kinematic optimum)", unit="mm", optional=True, min=0.0, finite=False),
        "n_w": Param("int", "committed window", default=30, min=3),
        "n_tail": Param("int", "horizon beyond the window (it ends at rest)", default=30, min=3),
        "n2": Param("int", "twin: past steps of x̂ (with twin_lags = fixed; the seed's 2; at most 1000)", default=2, min=0, max=1000),
        "n3": Param("int", "twin: past steps of e and ẽ (at most 1000: RLS's P has (n2 + 2 n3 + 2)² entries, 32 MB there)", default=30, min=1, max=1000),
        "ridge_lambda": Param("float", "twin: ridge λ", default=0.01, min=1e-12),
        "forgetting": Param("float", "twin: RLS forgetting factor f0", default=1.0, min=0.5, max=1.0),
        "feature_unit": Param("str", "twin: the length unit of the twin's regression (\"m\": the seed's SI; the ridge λ, the bias column and P weigh the position features differently in each)", default="mm", choices=("mm", "m")),
        "spindle_harmonics": Param("int[]", "internal model at these multiples of the machine file's spindle speed (an alias where above the Nyquist frequency); none: in machining, the spindle harmonics found in the pre-training cycle's prediction error; [] or air: none", optional=True, min=1),
        "methods": Param("str[]", "which methods run (oracle: the DT-based loop whose physics model is the machine's true linear dynamics, the ceiling of a perfect physics model with this C)", default=["conservative", "physics", "dt", "oracle"], choices=("conservative", "physics", "dt", "oracle")),
        "smoothing": Param("float", "LP cost of path jerk: a jerk of 50 m/s³ for one sample costs this many samples of travel at the feed limit (0: none; the solutions are then bang-bang)", default=3.0, min=0.0),
        "lookahead": Param("bool", "plan one window ahead of the machine, so that the pre-compensation sees a committed window of its future (without: command bursts at corners)", default=True),
        "margin": Param("str", "DT and oracle: adaptive holds each window below the tolerance less the recent misses of the contour prediction (measured distance to the path minus the planned magnitude of ε̃), starting from the misses of the twin's validation on the pre-training cycle; fixed keeps e_max_mm (the seed's 25 % safety factor)", default="adaptive", choices=("adaptive", "fixed")),
        "margin_quantile": Param("float", "adaptive margin: the quantile of the misses over the last 20 windows taken off the tolerance (1: the largest)", default=1.0, min=0.5, max=1.0),
        "twin_lags": Param("str", "DT and oracle: validated chooses each axis's n2 by the one-standard-error rule on the horizon-long prediction error over the second half of the pre-training cycle (among 1, 2, 3, 4, 6, 8, 12, 16); fixed uses n2", default="validated", choices=("validated", "fixed")),
        "lp": Param("str", "the window LP's decision variable: spline, the path variable as cubic B-spline coefficients (every knot_spacing samples; every row still sampled at every sample); samples, one per sample (the issue-7 formulation, about 3x the solve time)", default="spline", choices=("spline", "samples")),
        "knot_spacing": Param("int", "lp = spline: samples between knots (5: 15 coefficients over the 60-sample horizon, half the conservative profile's 20 ms jerk time)", default=5, min=1, max=30),
        "linearization": Param("str", "where each window's LP is linearized: sequential, a quick solve at the free run (accelerate over the window, brake in the tail) in a small trust region, then re-linearized at the plan until it settles (about 4 solves per window); free, first one solve at the free run over the whole horizon, taken where it holds on the true path (about 2 per window, half the compute; measured on three machines, benchmarks/results/bench_dt_targets_free.txt: the targets met in 5 of 6 cases as with the sequence, but more samples over where the sequence is marginal and cycles up to 2.7 % longer)", default="sequential", choices=("sequential", "free")),
        "bisection_steps": Param("int", "conservative: bisection steps of the limits' scale", default=8, min=1, max=20),
        "seed": Param("int", "seed of the machine's sensor noise", default=0, min=0),
    },
)
def feedrate_comparison(machine, toolpath, models=(), *, scenario, v_max_mm_s, a_max_m_s2, j_max_m_s3, path_jerk_m_s3, tolerance_mm, e_max_mm, n_w, n_tail, n2, n3, ridge_lambda, forgetting, spindle_harmonics, methods, smoothing, lookahead, margin, margin_quantile, twin_lags, lp, knot_spacing, linearization, bisection_steps, seed, feature_unit="mm", progress=None):
    """The seed's §3.3 comparison on the simulated machine: conservative, physics-based and DT-based runs with their metrics."""
    import numpy as np

    from workbench.feedrate.compare import run_comparison
    from workbench.feedrate.lp import Limits
    from workbench.machine import load_machine
    from workbench.path.nurbs import ArcLengthPath, load_nurbs

    spec = load_machine(machine)
    path = ArcLengthPath.from_nurbs(load_nurbs(toolpath))
    if models:
        g = {m.axis: (np.asarray(m.num), np.asarray(m.den)) for m in models}
    else:
        g = {a: (np.asarray(spec.axes[a].nominal_num), np.asarray(spec.axes[a].nominal_den)) for a in ("x", "y")}
    if set(g) != {"x", "y"}:
        from workbench.errors import FeedrateError

        raise FeedrateError(f"models: expected one model per axis x and y, found {sorted(g)}")
    harmonics = []
    if spindle_harmonics:
        from workbench.twin.internal_model import spindle_harmonics as fold

        harmonics, notes = fold(spec.cutting.spindle_rpm, spindle_harmonics, spec.ts)
        for note in notes:
            if progress:
                progress(f"warning: {note}")
    omegas = [h.omega for h in harmonics] or None
    if spindle_harmonics is None and scenario == "machining":
        omegas = "data"  # from the pre-training cycle's prediction error (run_comparison)
    jerk_time_s = 0.02  # the conservative profile's (run_comparison's default)
    if path_jerk_m_s3 is None:
        path_jerk_mm_s3 = a_max_m_s2 * 1e3 / jerk_time_s
    else:
        path_jerk_mm_s3 = None if np.isinf(path_jerk_m_s3) else path_jerk_m_s3 * 1e3
    limits = Limits(
        v_max_mm_s, a_max_m_s2 * 1e3, None if j_max_m_s3 is None else j_max_m_s3 * 1e3, float("inf") if e_max_mm is None else e_max_mm,
        path_jerk_mm_s3=path_jerk_mm_s3,
    )
    c = run_comparison(
        path, spec, g, scenario=scenario, limits=limits, tolerance_mm=tolerance_mm, n_w=n_w, n_tail=n_tail, n2=n2, n3=n3, ridge_lambda=ridge_lambda,
        forgetting=forgetting, feature_unit=feature_unit, omegas=omegas, methods=tuple(methods), seed=seed, jerk_time_s=jerk_time_s, bisection_steps=bisection_steps, margin=margin, margin_quantile=margin_quantile, twin_lags=twin_lags, smoothing=smoothing, lookahead=lookahead,
        solver="spline" if lp == "spline" else "highs", knot_spacing=knot_spacing, linearization=linearization, progress=progress,
    )  # fmt: skip
    from workbench.provenance import repo_path

    c.settings.update({"models": "identified" if models else "Eq. 16 (machine file)", "toolpath": repo_path(toolpath), "length_mm": path.length_mm})
    if spindle_harmonics:
        c.settings["internal_model_sources"] = [h.source for h in harmonics] + [f"dropped: {n}" for n in notes]
    return c


@step(
    produces="time_optimal_bound",
    inputs={"toolpath": Input("file", "the toolpath (NURBS JSON)", default="datasets/paths/butterfly_nurbs.json")},
    params={
        "v_max_mm_s": Param("float", "feed limit", default=30.0, unit="mm/s", min=1e-3),
        "a_max_m_s2": Param("float", "axis acceleration limit", default=1.0, unit="m/s²", min=1e-3),
        "intervals": Param("int", "arc-length intervals of the grid (the bound changes by < 0.01 % from 4000 to 16000 on the butterfly)", default=8000, min=10, max=200_000),
    },
)
def time_optimal_bound(toolpath, *, v_max_mm_s, a_max_m_s2, intervals):
    """The purely kinematic time-optimal traversal of the path (feed and axis-acceleration limits only): the floor under every method."""
    from workbench.feedrate.bound import BoundError, check_bound
    from workbench.feedrate.bound import time_optimal_bound as solve
    from workbench.path.nurbs import ArcLengthPath, load_nurbs

    path = ArcLengthPath.from_nurbs(load_nurbs(toolpath))
    sol = solve(path, v_max_mm_s=v_max_mm_s, a_max_mm_s2=a_max_m_s2 * 1e3, intervals=intervals)
    bad = check_bound(path, sol)
    if bad:
        raise BoundError(f"time-optimal bound: the solution fails its own check: {'; '.join(bad)}")
    return sol

"""Pipeline steps of the feedrate stage (see ``pipelines/README.md``)."""

from __future__ import annotations

from workbench.feedrate.settings import BOUND, LIMITS, LOOP, METHODS
from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param, params_from
from workbench.twin.settings import TWIN


@step(
    produces="feedrate_comparison",
    inputs={
        "machine": Input("file", "the simulated machine (machine file)", default="datasets/machines/reference_machine.toml"),
        "toolpath": Input("file", "the toolpath (NURBS JSON)", default="datasets/paths/butterfly_nurbs.json"),
        "models": Input("axis_model", "identified Ĝx, Ĝy (default: the machine file's nominal Eq. 16)", many=True, optional=True),
    },
    params={
        "scenario": Param("str", "air cutting or machining (cutting forces at the spindle harmonics)", default="air", choices=("air", "machining")),
        **params_from(LIMITS, ["v_max_mm_s", "a_max_m_s2", "j_max_m_s3", "path_jerk_m_s3", "tolerance_mm", "e_max_mm"]),
        **params_from(TWIN, ["n_w"]),
        **params_from(LOOP, ["n_tail"]),
        **params_from(TWIN, ["n2", "n3", "ridge_lambda", "forgetting", "feature_unit", "feed_harmonics", "friction_feature"], doc_prefix="twin: ", docs={"n2": "used with twin_lags = fixed"}),
        "spindle_harmonics": Param("int[]", "internal model at these multiples of the machine file's spindle speed (an alias where above the Nyquist frequency); none: in machining, the spindle harmonics found in the pre-training cycle's prediction error; [] or air: none", optional=True, min=1),
        "methods": Param("str[]", "which methods run (oracle: the DT-based loop whose physics model is the machine's true linear dynamics, the ceiling of a perfect physics model with this C)", default=list(METHODS), choices=METHODS),
        **params_from(LOOP, ["smoothing", "contour_price", "lookahead", "margin", "margin_quantile", "margin_guard", "twin_lags", "lp", "knot_spacing", "linearization", "bisection_steps"]),
        "seed": Param("int", "seed of the machine's sensor noise", default=0, min=0),
    },
)
def feedrate_comparison(machine, toolpath, models=(), *, scenario, v_max_mm_s, a_max_m_s2, j_max_m_s3, path_jerk_m_s3, tolerance_mm, e_max_mm, n_w, n_tail, n2, n3, ridge_lambda, forgetting, spindle_harmonics, methods, smoothing, contour_price, lookahead, margin, margin_quantile, margin_guard, twin_lags, lp, knot_spacing, linearization, bisection_steps, seed, feature_unit, feed_harmonics, friction_feature, progress=None):
    """The seed's §3.3 comparison on the simulated machine: conservative, physics-based and DT-based runs with their metrics."""
    from dataclasses import replace

    from workbench.feedrate.compare import Contest, run_comparison
    from workbench.machine import load_machine
    from workbench.path.nurbs import ArcLengthPath, load_nurbs

    spec = load_machine(machine)
    path = ArcLengthPath.from_nurbs(load_nurbs(toolpath))
    if models:
        g = {m.axis: m.lti for m in models}
    else:
        g = {a: spec.nominal(a) for a in ("x", "y")}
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
    # the step's parameters become the settings objects, which travel whole from here
    limits = replace(LIMITS, v_max_mm_s=v_max_mm_s, a_max_m_s2=a_max_m_s2, j_max_m_s3=j_max_m_s3, path_jerk_m_s3=path_jerk_m_s3, tolerance_mm=tolerance_mm, e_max_mm=e_max_mm)
    loop = replace(LOOP, n_tail=n_tail, smoothing=smoothing, contour_price=contour_price, lookahead=lookahead, margin=margin, margin_quantile=margin_quantile, margin_guard=margin_guard,
                   twin_lags=twin_lags, lp=lp, knot_spacing=knot_spacing, linearization=linearization, bisection_steps=bisection_steps)  # fmt: skip
    twin = replace(TWIN, n_w=n_w, n2=n2, n3=n3, ridge_lambda=ridge_lambda, forgetting=forgetting, feature_unit=feature_unit, feed_harmonics=feed_harmonics, friction_feature=friction_feature)
    c = run_comparison(Contest(path, spec, g, scenario=scenario, methods=tuple(methods), seed=seed, omegas=omegas), limits=limits, loop=loop, twin=twin, progress=progress)
    from workbench.provenance import repo_path

    c.settings.update({"models": "identified" if models else "Eq. 16 (machine file)", "toolpath": repo_path(toolpath), "length_mm": path.length_mm})
    if spindle_harmonics:
        c.settings["internal_model_sources"] = [h.source for h in harmonics] + [f"dropped: {n}" for n in notes]
    return c


@step(
    produces="time_optimal_bound",
    inputs={"toolpath": Input("file", "the toolpath (NURBS JSON)", default="datasets/paths/butterfly_nurbs.json")},
    params={
        **params_from(LIMITS, ["v_max_mm_s", "a_max_m_s2"]),
        **params_from(BOUND),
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

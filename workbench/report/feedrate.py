"""The report section of the feedrate comparison (a pipeline step; see ``pipelines/README.md``)."""

from __future__ import annotations

import numpy as np

from workbench.feedrate.settings import LOOP
from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param

LABELS = {"conservative": "conservative", "physics": "physics-based", "dt": "DT-based", "oracle": "oracle"}
COLORS = {"conservative": "0.45", "physics": "C3", "dt": "C0", "oracle": "C2"}
#: the order methods are drawn in (the DT-based run last, on top)
DRAW_ORDER = ("conservative", "physics", "oracle", "dt")


def _figures(c):
    """The seed's Fig. 7/8 analog: feed, axis accelerations, measured contour error (with the
    tolerance and E_max) and the prediction errors per axis, every method on the same scales,
    along the path (so the methods line up at the same place)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    L = c.settings.get("length_mm", 1.0)
    ts = c.settings["ts_s"]
    # the dense lines are an image in the SVG at 90 dpi (810 x 1035 pixels, the width of the report's
    # page; at 150 dpi the two chains' four of these made the report over 5 MB)
    fig, axes = plt.subplots(6, 1, figsize=(9, 11.5), sharex=True, layout="constrained", dpi=90)
    ax_f, ax_ax, ax_ay, ax_e, ax_px, ax_py = axes
    for m in [m for m in DRAW_ORDER if m in c.runs]:  # the DT-based run drawn last, on top
        r = c.runs[m]
        s = r.p * L
        feed = r.feed_mm_s(L, ts)
        acc = r.axis_accel_mm_s2(ts) / 1e3
        pred = (r.x_enc - r.x_pred) * 1e3
        kw = {"lw": 0.6, "color": COLORS[m], "rasterized": True}  # dense lines as an image in the SVG (axes and text stay vector)
        ax_f.plot(s, feed, label=LABELS[m], **kw)
        ax_ax.plot(s, acc[:, 0], **kw)
        ax_ay.plot(s, acc[:, 1], **kw)
        ax_e.plot(s, r.contour_mm * 1e3, label=f"{LABELS[m]}: max {r.contour_mm.max() * 1e3:.0f} µm", **kw)
        ax_px.plot(s, pred[:, 0], label=f"{LABELS[m]}: RMS {np.sqrt(np.mean(pred[:, 0] ** 2)):.1f} µm", **kw)
        ax_py.plot(s, pred[:, 1], label=f"{LABELS[m]}: RMS {np.sqrt(np.mean(pred[:, 1] ** 2)):.1f} µm", **kw)
    a_lim = c.limits.a_max_mm_s2 / 1e3
    for ax in (ax_ax, ax_ay):
        for sign in (1, -1):
            ax.axhline(sign * a_lim, color="k", ls="--", lw=0.6)
    ax_f.axhline(c.limits.v_max_mm_s, color="k", ls="--", lw=0.6)
    ax_e.axhline(c.tolerance_mm * 1e3, color="k", ls="--", lw=0.8, label=f"tolerance {c.tolerance_mm * 1e3:.0f} µm")
    if np.isfinite(c.limits.e_max_mm):
        ax_e.axhline(c.limits.e_max_mm * 1e3, color="k", ls=":", lw=0.8, label=f"E_max {c.limits.e_max_mm * 1e3:.0f} µm")
    ax_f.set_ylabel("feed (mm/s)")
    ax_ax.set_ylabel("accel. x (m/s²)")
    ax_ay.set_ylabel("accel. y (m/s²)")
    ax_e.set_ylabel("contour error (µm)")
    ax_px.set_ylabel("pred. error x (µm)")
    ax_py.set_ylabel("pred. error y (µm)")
    lim = max((np.abs(c.runs[m].x_enc - c.runs[m].x_pred).max() for m in c.runs), default=0.0) * 1e3 * 1.05
    for ax in (ax_px, ax_py):
        if lim > 0:
            ax.set_ylim(-lim, lim)  # one scale for both axes
    ax_py.set_xlabel("position along the path (mm)")
    for ax in axes:
        ax.grid(True, lw=0.3)
    for ax in (ax_f, ax_e, ax_px, ax_py):
        ax.legend(fontsize=7, loc="upper right")
    ax_f.set_title(f"{c.scenario}: feed, axis accelerations (desired), measured contour error and prediction errors (measured − predicted)", fontsize=9)
    return fig


def _twin_features(settings: dict) -> str:
    """The twin's opt-in features (issue 37) as the report's settings line says them ("" when off)."""
    parts = []
    if settings.get("feed_harmonics"):
        parts.append("feed-proportional harmonic features at those frequencies" if settings.get("internal_model_hz")
                     else "feed harmonics asked for, without effect: no internal model gives them a frequency")  # fmt: skip
    if settings.get("friction_feature"):
        parts.append("a Coulomb friction feature (tanh of the physics prediction's axis velocity over 1 mm/s)")
    return "; " + ", ".join(parts) if parts else ""


#: the goals for the closed loop's compute: compute / motion on average (issue 37's, which decided
#: the real-time question: no compiled core, at most 0.10; issue 18 had asked 0.05), the window
#: LP's median and p99 solve (ms; issue 18's)
GOAL_COMPUTE_OVER_MOTION, GOAL_LP_MEDIAN_MS, GOAL_LP_P99_MS = 0.10, 1.0, 3.0


def _compute_figure(c):
    """LP solve times (histogram per method), each window's compute along the run (per method, the
    windows that ran the planner's sequence marked) and, for the DT-based run, the twin's health
    after each window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    dt = c.runs.get("dt")
    health = getattr(dt, "twin_health", {}) if dt is not None else {}
    per_window = _per_window(c)
    ncol = 1 + (1 if per_window else 0) + (3 if health else 0)
    widths = [1.0] + ([1.8] if per_window else []) + ([1.0] * 3 if health else [])
    fig, axes = plt.subplots(1, ncol, figsize=(3.1 * sum(widths) + 0.5, 3.6 if per_window else 2.8), squeeze=False, layout="constrained", gridspec_kw={"width_ratios": widths})
    ax = axes[0][0]
    solves = {m: np.asarray(c.runs[m].solve_ms) for m in ("physics", "dt", "oracle") if m in c.runs and c.runs[m].solve_ms}
    if solves:
        hi = max(v.max() for v in solves.values())
        lo = max(min(v.min() for v in solves.values()), 1e-2)
        bins = np.geomspace(lo, max(hi, lo * 1.01), 40)
        for m, v in solves.items():
            ax.hist(v, bins=bins, histtype="step", color=COLORS[m], label=f"{LABELS[m]}: median {np.median(v):.1f} ms, p99 {np.percentile(v, 99):.1f} ms")
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.axvline(GOAL_LP_MEDIAN_MS, color="k", ls=":", lw=0.7, label=f"goal: median {GOAL_LP_MEDIAN_MS:g} ms")
        ax.axvline(GOAL_LP_P99_MS, color="k", ls="--", lw=0.7, label=f"goal: p99 {GOAL_LP_P99_MS:g} ms")
        ax.legend(fontsize=6)
    ax.set_xlabel("LP solve time (ms)")
    ax.set_ylabel("windows")
    ax.grid(True, lw=0.3)
    if per_window:  # each window's compute against its motion (a controller queuing one window ahead has that long)
        ax = axes[0][1]
        for m, (w, seq) in per_window.items():
            window_ms = c.runs[m].p.size * c.settings["ts_s"] * 1e3 / w.size  # (the same for every method: n_w samples)
            t = np.arange(1, w.size + 1) * window_ms / 1e3
            ax.plot(t, w, lw=0.6, color=COLORS[m], label=f"{LABELS[m]}: median {np.median(w):.1f} ms, max {w.max():.1f} ms")
            if seq.size == w.size and seq.any():  # the windows whose plan ran the planner's sequence
                ax.plot(t[seq], w[seq], "o", ms=3, mfc="none", color=COLORS[m], label=f"{LABELS[m]}: {int(seq.sum())} windows ran the sequence, {100 * w[seq].sum() / w.sum():.0f} % of the compute")
        goal = GOAL_COMPUTE_OVER_MOTION
        ax.axhline(goal * window_ms, color="k", ls=":", lw=0.7, label=f"{goal:g} of a window ({goal * window_ms:.1f} ms, the goal on average)")
        ax.axhline(window_ms, color="k", ls="--", lw=0.7, label=f"a window's motion ({window_ms:.0f} ms)")
        ax.set_yscale("log")
        ax.set_ylim(top=max(1.5 * window_ms, 1.2 * max(w.max() for w, _ in per_window.values())))  # the window's line and every window in view, the legend below
        ax.yaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("time (s)")
        ax.set_ylabel("compute per window (ms)")
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)
    if health:
        ts = c.settings["ts_s"]
        n = dt.p.size
        # columns of twin_health: trace P, cond P, innovation RMS (mm)
        panels = (("a-priori innovation RMS (µm)", lambda h: h[:, 2] * 1e3), ("log10 cond₁(P) (estimate)", lambda h: np.log10(np.maximum(h[:, 1], 1e-300))), ("trace(P)", lambda h: h[:, 0]))
        for a_, (name, value) in zip(axes[0][1 + (1 if per_window else 0):], panels):
            for i, (axis, hh) in enumerate(sorted(health.items())):
                t = np.arange(1, len(hh) + 1) * (n / max(len(hh), 1)) * ts
                a_.plot(t, value(hh), lw=0.7, color=f"C{i}", label=axis)
            a_.set_title(name, fontsize=8)
            a_.set_xlabel("time (s)")
            a_.grid(True, lw=0.3)
            a_.legend(fontsize=6)
    return fig


def _windows(n: int) -> str:
    """``n`` windows in words (one window in the singular)."""
    return f"{n} window" if n == 1 else f"{n} windows"


def _met(ok: bool) -> str:
    """A goal's verdict in a report's words."""
    return "met" if ok else "**not met**"


def _per_window(c) -> dict:
    """method -> (each window's compute (ms), whether its plan ran the planner's sequence) of the
    optimizing runs that recorded them (runs from before they were recorded: none)."""
    return {m: (np.asarray(c.runs[m].window_compute_ms), np.asarray(getattr(c.runs[m], "window_sequence", []), dtype=bool))
            for m in ("physics", "dt", "oracle") if m in c.runs and getattr(c.runs[m], "window_compute_ms", None)}  # fmt: skip


def _compute_caption(c) -> str:
    """The compute figure's caption, its panels as :func:`_compute_figure` draws them."""
    per_window = _per_window(c)
    return ("Left: the distribution of the LP's solve times per window (log scale; the goals: median 1 ms, p99 3 ms)."
            + (" Second: each window's compute (the plan, the commands, the twin's update and the margin; not the machine's simulation) along the run (circles: the windows whose plan ran the planner's sequence), against 0.05 of a window's motion (the goal on average) and a whole window's (what a controller that queues one window ahead has for it)." if per_window else "")
            + " Right: the DT-based run's twin after each window it learned from: the a-priori innovation RMS, the conditioning and the trace of the RLS covariance P, per axis.")


def _miss_figure(c):
    """Per method that planned with a contour limit: the distribution of the predicted minus the
    measured contour error (the planned |ε̃| of each sample against the measured distance to the
    path; negative: the prediction was short), and the window's contour limit along the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in ("physics", "dt", "oracle") if m in c.runs and c.runs[m].contour_miss_mm.size]
    if not methods:
        return None
    fig, ax = plt.subplots(1, 1, figsize=(6.5, 2.6), layout="constrained")
    lo = min(float(np.min(-c.runs[m].contour_miss_mm)) for m in methods) * 1e3
    hi = max(float(np.max(-c.runs[m].contour_miss_mm)) for m in methods) * 1e3
    bins = np.linspace(lo, max(hi, lo + 1.0), 80)
    for m in methods:
        v = -c.runs[m].contour_miss_mm * 1e3
        ax.hist(v, bins=bins, histtype="step", color=COLORS[m], label=f"{LABELS[m]}: p1 {np.percentile(v, 1):.0f}, median {np.median(v):.0f}, p99 {np.percentile(v, 99):.0f} µm")
    ax.axvline(0.0, color="k", lw=0.6)
    ax.set_yscale("log")
    ax.set_xlabel("predicted − measured contour error (µm)")
    ax.set_ylabel("samples")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=6)
    return fig


def _path_figure(c):
    """The toolpath and each method's measured positions colored by the measured contour error
    (the color scale ends at the tolerance; samples over it are marked), on the same axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    methods = [m for m in ("conservative", "physics", "dt", "oracle") if m in c.runs]
    fig, axes = plt.subplots(1, len(methods), figsize=(3.4 * len(methods) + 1.0, 2.6), sharex=True, sharey=True, squeeze=False, layout="constrained")
    norm = plt.Normalize(0.0, c.tolerance_mm * 1e3)
    for ax, m in zip(axes[0], methods):
        r = c.runs[m]
        if c.path_points is not None:
            ax.plot(c.path_points[:, 0], c.path_points[:, 1], color="0.8", lw=2.0, zorder=1)
        xy = r.x_enc
        segs = np.stack([xy[:-1], xy[1:]], axis=1)
        lc = LineCollection(segs, cmap="viridis", norm=norm, lw=1.2, zorder=2, rasterized=True)
        lc.set_array(r.contour_mm[1:] * 1e3)
        ax.add_collection(lc)
        over = r.contour_mm > c.tolerance_mm
        if over.any():
            ax.plot(xy[over, 0], xy[over, 1], "o", ms=3, mfc="none", color="C3", zorder=3)
        ax.set_title(f"{LABELS[m]}: max {r.contour_mm.max() * 1e3:.0f} µm, {int(over.sum())} samples over", fontsize=8)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.grid(True, lw=0.3)
    axes[0][0].set_ylabel("y (mm)")
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="viridis"), ax=axes[0].tolist(), shrink=0.9, label="contour error (µm)")
    return fig


def _settings_text(c) -> str:
    """The section's first paragraph: the scenario, the limits, the margin, Ĝ and the twin's settings, the conservative scale."""
    cons = c.metrics.get("conservative", {})
    text = (
        f"Scenario **{c.scenario}**; limits {c.limits.v_max_mm_s:g} mm/s, {c.limits.a_max_mm_s2 / 1e3:g} m/s² per axis"
        + (f", {c.limits.j_max_mm_s3 / 1e3:g} m/s³" if c.limits.j_max_mm_s3 else "")
        + (f", {c.limits.path_jerk_mm_s3 / 1e3:g} m/s³ along the path" if getattr(c.limits, "path_jerk_mm_s3", None) else "")
        + f"; LP smoothing {c.settings.get('smoothing', 0):g}"
        + f"; tolerance {c.tolerance_mm:g} mm, E_max {c.limits.e_max_mm:g} mm"
        + (f" for the physics-based run; the {' and '.join(LABELS[m] for m in ('dt', 'oracle') if m in c.metrics) or 'DT-based'} run{'s hold' if 'dt' in c.metrics and 'oracle' in c.metrics else ' holds'} each window below the tolerance less {100 * c.settings.get('margin_guard', 0):g} % (the spread between runs that differ in their last bits) and less the largest recent miss of {'their' if 'dt' in c.metrics and 'oracle' in c.metrics else 'its'} contour prediction (adaptive margin, quantile {c.settings.get('margin_quantile', 1):g} over {LOOP.margin_windows} windows, starting from the misses of the twin's validation on the pre-training cycle)" if c.settings.get("margin") == "adaptive" and np.isfinite(c.limits.e_max_mm) else " (fixed margin)")
        + f"; Ĝ: {c.settings.get('models', '')}; twin n_w {c.settings['n_w']}, "
        + (f"n2 per axis by validation on the pre-training cycle (the seed's {c.settings['n2']} among the candidates), " if c.settings.get("twin_lags") == "validated" else f"n2 {c.settings['n2']}, ")
        + f"n3 {c.settings['n3']}, λ {c.settings['ridge_lambda']:g}, f0 {c.settings['forgetting']:g}, features in {c.settings.get('feature_unit', 'mm')}, "
        + (
            f"internal model at {', '.join(f'{f:.2f}' for f in c.settings['internal_model_hz'])} Hz"
            + (f" ({'; '.join(c.settings['internal_model_sources'])})" if c.settings.get("internal_model_sources") else "")
            if c.settings["internal_model_hz"]
            else "no internal model"
        )
        + _twin_features(c.settings)
        + ". Contour errors are measured (encoders against the path). "
        + (f"The conservative limits' scale found by bisection: {cons.get('scale') if cons.get('scale') is None else format(cons['scale'], '.4g')} ({len(cons.get('bisection') or [])} runs on the machine); it {'meets' if cons.get('meets_tolerance') else 'does not meet'} the tolerance." if cons else "")
    )
    return text


def _verdicts(c, base, oracle_t, paper: dict) -> list[str]:
    """One line per method: the tolerance held (or how far not), against conservative and the
    oracle, its fallbacks, the oracle's own margin, its compute; then the seed's §3.3 beside it.
    ``base``, ``oracle_t``: the conservative and the oracle's cycle times (None where not run)."""
    verdicts = []
    for m in ("dt", "oracle", "physics", "conservative"):
        if m not in c.metrics:
            continue
        d = c.metrics[m]
        ok = d["tolerance_violation_samples"] == 0
        marginal = ok and d.get("verdict") == "marginal"
        spread_um = c.settings.get("margin_guard", LOOP.margin_guard) * c.tolerance_mm * 1e3
        held = (f"**marginal**: meets the tolerance at every sample, by {d['tolerance_headroom_mm'] * 1e3:.1f} µm, less than the {spread_um:.1f} µm its largest error moves between runs that differ in their last bits (another CPU may see it over)"
                if marginal else "meets the tolerance at every sample")
        v = (f"**{LABELS[m]}**: " + (held if ok else f"**does not meet the tolerance**: {d['tolerance_violation_samples']} sample{'s' if d['tolerance_violation_samples'] != 1 else ''} "
             f"({d['tolerance_violation_length_mm']:.2f} mm of path{'; the machine at rest for most of them' if d['tolerance_violation_length_mm'] < 0.01 * d['tolerance_violation_samples'] * c.limits.v_max_mm_s * c.settings.get('ts_s', 0.002) else ''}) over {c.tolerance_mm:g} mm") + f", max {d['max_contour_error_mm'] * 1e3:.0f} µm")  # fmt: skip
        if base and m != "conservative" and d.get("completed", True):
            pct = 100 * (1 - d["cycle_time_s"] / base)
            v += f"; {abs(pct):.1f} % {'faster' if pct >= 0 else 'slower'} than conservative ({d['cycle_time_s']:.2f} s against {base:.2f} s)"
        if not d.get("completed", True):
            v += f"; the run did not complete: {d['message']}"
        if d.get("fallbacks") or d.get("contour_limit_exceeded_windows"):
            v += f"; {d['fallbacks']} fallbacks, {d.get('contour_limit_exceeded_windows', 0)} windows whose plan exceeds the window's contour limit in prediction"
        if oracle_t and m in ("dt", "physics"):
            v += f"; {d['cycle_time_s'] / oracle_t:.3f} × the oracle's cycle time"
        if m == "oracle" and d.get("oracle_tries"):
            tries = d["oracle_tries"]
            v += (f"; its own margin: the guard {100 * d['oracle_margin_guard']:.1f} % of the tolerance"
                  + (f", raised from {100 * tries[0]['margin_guard']:.1f} % over {len(tries)} runs (" + ", ".join(f"{1e3 * t['max_contour_error_mm']:.0f} µm at {100 * t['margin_guard']:.1f} %" for t in tries) + ")" if len(tries) > 1 else ", its first run held")
                  + ("" if d.get("oracle_holds") else f" (**it did not hold after {len(tries)} runs**: no feasible plan of its kind was found)"))
        if m != "conservative" and d["lp_solve_ms"]["solves"]:
            lp_ = d["lp_solve_ms"]
            v += (f"; compute / motion {d['compute_over_motion']:.2f} (goal {GOAL_COMPUTE_OVER_MOTION:g}: {_met(d['compute_over_motion'] <= GOAL_COMPUTE_OVER_MOTION)}), LP median {lp_['median']:.1f} ms and p99 {lp_['p99']:.1f} ms"
                  f" (goals {GOAL_LP_MEDIAN_MS:g} and {GOAL_LP_P99_MS:g} ms: {_met(lp_['median'] <= GOAL_LP_MEDIAN_MS and lp_['p99'] <= GOAL_LP_P99_MS)})")  # fmt: skip
            wc = d.get("window_compute_ms")
            if wc:
                v += (f"; per window {wc['median']:.1f} ms median, {wc['p99']:.1f} ms p99, {wc['max']:.1f} ms at most" + (f" (the first window {wc['first']:.1f} ms)" if "first" in wc else "") + f", of a {wc['window_ms']:.0f} ms window"
                      + (f" (**{_windows(wc['over_window'])} took longer than {'its' if wc['over_window'] == 1 else 'their'} motion**)" if wc["over_window"] else "")
                      + (f"; {_windows(wc['sequence_windows'])} ran the planner's sequence (up to {wc['max_solves']} solves), {100 * wc['sequence_share']:.0f} % of the compute" if wc.get("sequence_windows") else "")
                      + (f"; the deadline of {d['deadline_ms']:g} ms for each window's plan cut {_windows(wc['deadline_windows'])} short" if "deadline_windows" in wc else ""))
        verdicts.append(v + ".")
    if "dt" in c.metrics and paper.get("dt_faster_than_conservative_pct") is not None:
        verdicts.append(f"Seed §3.3 ({c.scenario}): DT-based {paper['dt_faster_than_conservative_pct']:g} % faster than conservative, within the tolerance; physics-based violates it."
                        + (" The seed planned with Eq. 16, a model that does not know the machine's structural mode, so its conservative plan was slow and its physics-based plan went over;"
                           " with Ĝ identified from the machine's own test, as here, every method runs near the kinematic limits and the gap closes: the contest moves to tighter tolerances"
                           " and to machines that change after they were measured (README, \"The analyst's chain: where the contest is\")." if c.settings.get("models") == "identified" else ""))
    return verdicts


def _bisection_table(c, trials: list):
    """The conservative bisection's runs as a table."""
    from workbench.report.section import Table

    return Table(
        ("run", "scale of the limits", "feed limit (mm/s)", "acceleration limit (m/s²)", "max contour (µm)", "cycle time (s)", "meets the tolerance"),
        tuple(
            (str(i + 1), f"{t['scale']:.4g}", f"{t['scale'] * c.limits.v_max_mm_s:.3g}", f"{t['scale'] * c.limits.a_max_mm_s2 / 1e3:.3g}",
             f"{t['max_contour_error_mm'] * 1e3:.1f}", f"{t['cycle_time_s']:.2f}", "yes" if t["max_contour_error_mm"] <= c.tolerance_mm else "no")  # fmt: skip
            for i, t in enumerate(trials)
        ),
        caption="Conservative: the runs of the bisection of the limits' scale on the machine",
    )


@step(
    produces="section",
    inputs={"comparison": Input("feedrate_comparison", "the three runs")},
    params={
        "title": Param("str", "the section's title", default="Feedrate optimization: conservative vs physics-based vs DT-based vs oracle"),
        "recording": Param("str", "the Rerun recording: one file NAME.rrd, one file per method NAME_METHOD.rrd (parts of one recording, merged by the viewer; each a third of the size), or none", default="one", choices=("one", "per_method", "none")),
        "recording_name": Param("str", "the recording's file name, without .rrd", default="comparison"),
        "figures": Param("str", "all: the Fig. 7/8 analog, the toolpath, the misses and the compute figure; main: the Fig. 7/8 analog and the toolpath; none: the text and tables only (for secondary comparisons in a long report)", default="all", choices=("all", "main", "none")),
    },
)
def feedrate_section(comparison, *, title, recording, recording_name, figures="all"):
    """The comparison beside the seed's §3.3 figures: cycle times, contour errors, limits, compute; a feed and contour-error figure."""
    from workbench.feedrate.compare import PAPER
    from workbench.report.section import Section, Table, Text, fmt, svg_figure

    c = comparison
    base = c.metrics.get("conservative", {}).get("cycle_time_s")
    oracle_t = c.metrics.get("oracle", {}).get("cycle_time_s")
    rows = []
    for m in ("conservative", "physics", "dt", "oracle"):
        if m not in c.metrics:
            continue
        d = c.metrics[m]
        done = d.get("completed", True)
        faster = f"{100 * (1 - d['cycle_time_s'] / base):.1f} %" if base and m != "conservative" and done else "-"
        lags = c.runs[m].extra.get("twin_lags") if m in c.runs else None
        miss = d.get("predicted_minus_measured_contour_mm")
        rows.append(
            (
                LABELS[m],
                f"{d['cycle_time_s']:.2f}" if done else f"stopped after {d['cycle_time_s']:.2f}",
                faster,
                f"{d['cycle_time_s'] / oracle_t:.3f}" if oracle_t and done else "-",
                fmt(d["max_contour_error_mm"] * 1e3),
                str(d["tolerance_violation_samples"]),
                d.get("verdict", "-"),
                f"{d['rms_prediction_error_mm']['x'] * 1e3:.1f} / {d['rms_prediction_error_mm']['y'] * 1e3:.1f}",
                "-" if miss is None else f"{miss['p1'] * 1e3:.0f} / {miss['min'] * 1e3:.0f}",
                "-" if "e_window_mm" not in d else f"{d['e_window_mm']['median'] * 1e3:.0f} ({d['e_window_mm']['min'] * 1e3:.0f}-{d['e_window_mm']['max'] * 1e3:.0f})",
                "-" if not lags else " / ".join(str(lags[a]["n2"]) for a in ("x", "y")),
                f"{d['feed_total_variation_mm_s']:.0f}",
                f"{d['path_jerk_p99_m_s3']:.0f}",
                "yes" if d["limits_within_1pct"] else "**no**",
                f"{d['compute_over_motion']:.3f}",
            )
        )
    paper = PAPER.get(c.scenario, {})
    rows.append(("seed §3.3 (DT vs conservative)", "-", f"{paper.get('dt_faster_than_conservative_pct', float('nan')):g} %", *("-",) * 12))
    text = _settings_text(c)
    verdicts = _verdicts(c, base, oracle_t, paper)
    miss_fig = _miss_figure(c) if figures == "all" else None
    blocks = [
        Text(text),
        Text("\n".join(f"- {v}" for v in verdicts)),
        Table(
            ("method", "cycle time (s)", "faster than conservative", "× oracle", "max contour (µm)", "samples over tolerance", "verdict",
             "RMS prediction x / y (µm)", "predicted − measured contour, p1 / min (µm)", "contour limit, median (range) (µm)", "twin n2 x / y",
             "feed total variation (mm/s)", "path jerk p99 (m/s³)", "limits within 1 %", "compute / motion"),  # fmt: skip
            tuple(rows),
            caption="Measured on the simulated machine",
        ),
        *([] if figures == "none" else [svg_figure(_figures(c), name="feedrate", caption=f"The seed's Fig. {7 if c.scenario == 'air' else 8} analog: feed, axis accelerations, measured contour error and prediction errors along the path, every method on the same scales (dashed: the limits)."),
        svg_figure(_path_figure(c), name="feedrate-path", caption="The toolpath (gray) and the measured positions colored by the measured contour error (the scale ends at the tolerance; red circles: samples over it)."),
        *([svg_figure(miss_fig, name="feedrate-miss", caption="The contour prediction's misses: per sample, the |ε̃| the plan predicted when it was planned minus the measured distance to the path (negative: the prediction fell short; the adaptive margin takes the largest recent shortfall off the tolerance).")] if miss_fig is not None else []),
        *([svg_figure(_compute_figure(c), name="feedrate-compute", caption=_compute_caption(c))] if figures == "all" else []),
        ]),
    ]
    trials = c.metrics.get("conservative", {}).get("bisection") or []
    if trials:
        blocks.append(_bisection_table(c, trials))
    files = _recordings(c, recording, recording_name)
    if files:
        what = ("the toolpath with the measured positions colored by contour error, contour error, feed, tracking and prediction errors, "
                "axis accelerations and positions, the twin's health, on the timelines `time`, `sample` and `path_um` (arc length), events as text logs")  # fmt: skip
        links = ", ".join(f"[{f}]({f}) ({len(b) / 1e6:.1f} MB)" for f, b in files.items())
        how = f"`rerun {' '.join(files)}`" + (" (the parts of one recording: open them together)" if len(files) > 1 else "")
        blocks.insert(1, Text(f"Rerun recording of the runs: {links}; open it with {how} in the report folder: {what}."))
    metrics = {"tolerance_mm": c.tolerance_mm, "e_max_mm": c.limits.e_max_mm, "scenario": c.scenario, "paper": paper, "settings": c.settings, "recording": sorted(files)}
    for m, d in c.metrics.items():
        metrics[m] = d
    return Section(title=title, blocks=tuple(blocks), metrics=metrics, files=files)


def _recordings(c, mode: str, name: str) -> dict[str, bytes]:
    """The comparison's Rerun recording as report files (file name -> bytes)."""
    if mode == "none":
        return {}
    from workbench.viz.recording import comparison_recording

    kw = {"ts": c.settings["ts_s"], "length_mm": c.settings["length_mm"], "recording_id": f"feedrate_comparison:{name}"}
    if mode == "one":
        return {f"{name}.rrd": comparison_recording(c, **kw)}
    return {f"{name}_{m}.rrd": comparison_recording(c, only=[m], **kw) for m in ("conservative", "physics", "dt", "oracle") if m in c.runs}

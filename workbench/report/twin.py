"""Report sections of the twin (pipeline steps; see ``pipelines/README.md``).

``sec31_section``: the seed's §3.1 study, ours beside the paper's 27.7 %, a Fig.-3/Fig.-4-style
figure and the sensitivity of the result to the choices the paper leaves open.
``twin_section``: the twin's prediction errors on recorded runs, per axis, physics-only against
the hybrid model without and with the internal model.
"""

from __future__ import annotations

import numpy as np

from workbench import seed as _seed
from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param

PAPER_SEC31_REDUCTION_PCT = _seed.SEC31_IM_REDUCTION_PCT  # seed §3.1: "the RMS prediction error of x is reduced by 27.7 %"


def _short(physics: str) -> str:
    """A physics-model label for a figure title: "identified (frf, orders 3,4)" or "Eq. 16"."""
    return "Eq. 16" if "Eq. 16" in physics else physics


def _differences(base: dict, other: dict) -> str:
    diff = [f"{k} = {other[k]:g}" if isinstance(other[k], float) else f"{k} = {other[k]}" for k in other if other[k] != base.get(k)]
    return ", ".join(diff) or "(the base settings)"


def _sec31_figure(r):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = r.t_s - r.t_s[0]
    v = np.gradient(r.x_d, r.params["ts"])
    fig, (ax_v, ax_e) = plt.subplots(2, 1, figsize=(8.5, 6.2), sharex=True, gridspec_kw={"height_ratios": [1, 2]})
    ax_v.plot(t, v, color="k", lw=1)
    ax_v.set_ylabel("desired velocity (mm/s)")
    ax_v.set_title("test cycle: desired velocity (cf. Fig. 3) and prediction error x − x̃ (cf. Fig. 4)", fontsize=9)
    e0 = (r.x - r.pred_without_im) * 1e3
    e1 = (r.x - r.pred_with_im) * 1e3
    ax_e.plot(t, e0, color="C1", lw=0.9, label=f"without internal model, RMS {r.rms_without_im_mm * 1e3:.2f} µm")
    ax_e.plot(t, e1, color="C0", lw=0.9, label=f"with internal model, RMS {r.rms_with_im_mm * 1e3:.2f} µm")
    ax_e.set_ylabel("prediction error (µm)")
    ax_e.set_xlabel("time in the test cycle (s)")
    lim = 1.05 * max(np.abs(e0).max(), np.abs(e1).max())
    ax_e.set_ylim(-lim, lim)
    for ax in (ax_v, ax_e):
        ax.grid(True, lw=0.3)
    ax_e.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return fig


def _scan_figure(scan):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lam = np.asarray(scan.ridge_lambdas)
    base_lam = scan.base.get("ridge_lambda")
    fig, (ax_r, ax_e) = plt.subplots(1, 2, figsize=(9.5, 3.8))
    for i, u in enumerate(scan.feature_units):
        c = f"C{i}"
        ax_r.semilogx(lam, scan.reduction_pct[i], "o-", color=c, lw=1.2, label=f"features in {u}")
        ax_e.loglog(lam, scan.rms_without_im_mm[i] * 1e3, "o--", color=c, lw=1, label=f"{u}, without IM")
        ax_e.loglog(lam, scan.rms_with_im_mm[i] * 1e3, "o-", color=c, lw=1.2, label=f"{u}, with IM")
    ax_r.axhline(PAPER_SEC31_REDUCTION_PCT, color="k", ls=":", lw=1, label=f"seed: {PAPER_SEC31_REDUCTION_PCT} %")
    ax_e.axhline(scan.rms_physics_mm * 1e3, color="0.5", ls=":", lw=1, label="physics only")
    for ax in (ax_r, ax_e):
        if base_lam:
            ax.axvline(base_lam, color="0.6", lw=0.8)
        ax.set_xlabel("ridge λ (the seed's: the grey line)")
        ax.grid(True, lw=0.3, which="both")
    ax_r.set_ylabel("error cut by the internal model (%)")
    ax_e.set_ylabel("RMS prediction error (µm)")
    ax_r.legend(fontsize=7)
    ax_e.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


@step(
    produces="section",
    inputs={
        "base": Input("prediction_study", "the study with the paper's settings"),
        "variants": Input("prediction_study", "the same study with one or more settings changed (the sensitivity table)", many=True, optional=True),
        "scan": Input("prediction_scan", "the study over ridge λ and feature unit (a figure and table)", optional=True),
    },
    params={"title": Param("str", "the section's title", default="§3.1: prediction of cutting-force-induced errors with an internal model")},
)
def sec31_section(base, variants=(), scan=None, *, title):
    """The §3.1 section: ours beside the paper's 27.7 %, the Fig. 4-style figure, the sensitivity table."""
    from workbench.report.section import Section, Table, Text, fmt, svg_figure

    p = base.params
    blocks = [
        Text(
            f"Seed §3.1, rerun: Ĥ with ωn = {p['wn']:g} rad/s, ζ = {p['zeta']:g}; the true servo with ωn' = {p['wn_ratio']:g} ωn, "
            f"ζ' = {p['zeta_ratio']:g} ζ; x_f = {p['x_f_gain_s']:g} s · ẋ_m · sin(ω_f t), ω_f = {p['omega_f']:g} rad/s; twin n_w = {p['n_w']}, "
            f"n2 = {p['n2']}, n3 = {p['n3']}, λ = {p['ridge_lambda']:g}, f0 = {p['forgetting']:g}, features in {p.get('feature_unit', 'mm')}; trained on one cycle, tested on the next "
            f"window by window (predict with the weights so far, then learn from the window's measurements). Ts = {p['ts'] * 1e3:g} ms. "
            f"Fig. 3's trajectory is not in the paper: here a {p['trajectory_kind']} move of {p['travel_mm']:g} mm out and back at "
            f"{p['v_max_mm_s']:g} mm/s and {p['a_max_m_s2']:g} m/s² with {p['dwell_s']:g} s dwells; the table below shows how the result "
            "depends on that choice and on the others."
        ),
        Table(
            ("", "physics only (RMS, µm)", "hybrid without IM (µm)", "hybrid with IM (µm)", "reduction by the IM"),
            (
                ("ours", fmt(base.rms_physics_mm * 1e3), fmt(base.rms_without_im_mm * 1e3), fmt(base.rms_with_im_mm * 1e3), f"{base.reduction_pct:.1f} %"),
                ("seed §3.1", "-", "-", "-", f"{PAPER_SEC31_REDUCTION_PCT} %"),
            ),
            caption="RMS prediction error over the test cycle",
        ),
        svg_figure(_sec31_figure(base), name="sec31", caption="Prediction error x − x̃ over the test cycle, without and with the internal model (cf. the seed's Fig. 4)."),
    ]
    rows = [("base", fmt(base.rms_without_im_mm * 1e3), fmt(base.rms_with_im_mm * 1e3), f"{base.reduction_pct:.1f} %", str(base.resets))]
    for v in variants:
        rows.append(
            (_differences(base.params, v.params), fmt(v.rms_without_im_mm * 1e3), fmt(v.rms_with_im_mm * 1e3), f"{v.reduction_pct:.1f} %", str(v.resets))
        )
    if variants:
        blocks.append(Table(("settings changed", "without IM (µm)", "with IM (µm)", "reduction", "guard resets"), tuple(rows), caption="Sensitivity"))
        reds = [v.reduction_pct for v in (base, *variants)]
        text = f"Across these {len(reds)} runs the internal model changes the RMS prediction error by {-max(reds):+.1f} % to {-min(reds):+.1f} % (the seed: -{PAPER_SEC31_REDUCTION_PCT} %; negative: a cut)."
        one_lag = [v for v in variants if v.params.get("n3") == 1]
        if abs(base.reduction_pct) < 5 and one_lag and one_lag[0].rms_without_im_mm > 3 * base.rms_without_im_mm:
            text += (
                f" Why it adds little here: with n3 ≥ 2 the error lags already form an autoregressive predictor that continues a sinusoid "
                f"at ω_f (with one lag the hybrid model's error is {one_lag[0].rms_without_im_mm * 1e3:.0f} µm, with {p['n3']} lags "
                f"{base.rms_without_im_mm * 1e3:.0f} µm); what is left is where the envelope ẋ_m changes (the accelerations, see the figure), "
                "which neither block predicts linearly."
            )
        blocks.append(Text(text))
    if scan is not None:
        red = scan.reduction_pct
        best = {u: (float(red[i].max()), scan.ridge_lambdas[int(red[i].argmax())]) for i, u in enumerate(scan.feature_units)}
        blocks.append(
            svg_figure(_scan_figure(scan), name="sec31_scan", caption="The internal model's effect against the ridge λ and the twin's feature unit (the base settings otherwise): the error cut (left) and the hybrid model's RMS error without and with it (right).")
        )
        blocks.append(
            Table(
                ("ridge λ", *(f"cut in {u}" for u in scan.feature_units), *(f"with IM in {u} (µm)" for u in scan.feature_units)),
                tuple(
                    (f"{lam:g}", *(f"{red[i, j]:.1f} %" for i in range(len(scan.feature_units))), *(fmt(scan.rms_with_im_mm[i, j] * 1e3) for i in range(len(scan.feature_units))))
                    for j, lam in enumerate(scan.ridge_lambdas)
                ),
                caption="The internal model's effect against λ and the feature unit",
            )
        )
        blocks.append(
            Text(
                "Why the unit matters: the ridge penalty λ‖w‖² acts on weights whose size depends on the features' unit (in m each position "
                "feature is 1000 times smaller and its weight 1000 times larger, so the same λ holds it back 10⁶ times harder: mm at λ = 10⁴ "
                "behaves like m at λ = 10⁻², the bias column aside). Where the ridge holds the plain error lags back, the ẽ features, to which "
                "the internal model's poles give a large gain at ω_f, escape it and carry the prediction, and the internal model cuts the "
                "error; where the ridge is weak the error lags alone continue the sinusoid and it adds nothing. The large cuts sit where the ridge "
                "has already made the hybrid model several times worse than at a small λ (right): the internal model wins back part of what "
                "the ridge took. Measured: "
                + "; ".join(f"in {u} the largest cut is {v:.1f} % at λ = {lam:g}" for u, (v, lam) in best.items())
                + f" (the seed: {PAPER_SEC31_REDUCTION_PCT} % at λ = 0.01, which its SI implementation most likely had)."
            )
        )

    def summary(r):
        return {
            "params": r.params,
            "rms_physics_mm": r.rms_physics_mm,
            "rms_without_im_mm": r.rms_without_im_mm,
            "rms_with_im_mm": r.rms_with_im_mm,
            "reduction_pct": r.reduction_pct,
            "guard_resets": r.resets,
            "health": r.health,
        }

    metrics = {"paper_reduction_pct": PAPER_SEC31_REDUCTION_PCT, "base": summary(base), "variants": [summary(v) for v in variants]}
    if scan is not None:
        metrics["scan"] = {
            "ridge_lambdas": list(scan.ridge_lambdas),
            "feature_units": list(scan.feature_units),
            "rms_physics_mm": scan.rms_physics_mm,
            "reduction_pct": {u: [float(v) for v in scan.reduction_pct[i]] for i, u in enumerate(scan.feature_units)},
            "rms_without_im_mm": {u: [float(v) for v in scan.rms_without_im_mm[i]] for i, u in enumerate(scan.feature_units)},
            "rms_with_im_mm": {u: [float(v) for v in scan.rms_with_im_mm[i]] for i, u in enumerate(scan.feature_units)},
        }
    return Section(title=title, blocks=tuple(blocks), metrics=metrics)


# seed §3.3: how much the twin cuts the prediction error against the physics-based model
PAPER_SEC33_REDUCTION_PCT = _seed.SEC33_TWIN_REDUCTION_PCT


def _twin_figures(evals):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.signal import welch

    n = len(evals)
    fig, axes = plt.subplots(n, 1, figsize=(8.5, 2.2 * n + 0.6), sharex=True, squeeze=False, dpi=110)  # the rasterized error lines at 110 dpi (the report stays small)
    lim = 1.05 * max(max(np.abs(e.err_hybrid_mm).max(), np.abs(e.err_hybrid_im_mm).max()) for e in evals) * 1e3
    for ax, e in zip(axes[:, 0], evals):
        t = e.t_s - e.t_s[0]
        # dense lines drawn as an image inside the SVG (a tenth of the size; axes and text stay vector)
        ax.plot(t, e.err_hybrid_mm * 1e3, color="C1", lw=0.6, label=f"hybrid, RMS {e.rms_hybrid_mm * 1e3:.2f} µm", rasterized=True)
        ax.plot(t, e.err_hybrid_im_mm * 1e3, color="C0", lw=0.6, label=f"hybrid + internal model, RMS {e.rms_hybrid_im_mm * 1e3:.2f} µm", rasterized=True)
        ax.set_ylim(-lim, lim)
        ax.set_ylabel("error (µm)")
        ax.set_title(f"axis {e.axis}, {e.scenario}, Ĝ {_short(e.physics)}: prediction error x − x̃ (physics only: RMS {e.rms_physics_mm * 1e3:.1f} µm, off this scale)", fontsize=8)
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time in the evaluated part (s)")
    fig.tight_layout()
    fig2, ax = plt.subplots(figsize=(8.5, 3.6))
    for i, e in enumerate(evals):
        fs = 1.0 / float(np.median(np.diff(e.t_s)))
        f, p = welch(e.err_physics_mm, fs=fs, nperseg=min(e.err_physics_mm.size, int(4 * fs)), detrend="linear")
        ax.semilogy(f, np.sqrt(p) * 1e3, lw=0.8, color=f"C{i}", label=f"{e.axis}, {e.scenario}")
        for s in e.suggested:
            ax.axvline(s.f_hz, color=f"C{i}", lw=0.6, ls=":")
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("ASD of x − x̂ (µm/√Hz)")
    ax.set_title("physics-model error spectrum; dotted: internal-model frequencies suggested from the training part", fontsize=8)
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=7)
    fig2.tight_layout()
    fig3, (ax_i, ax_t) = plt.subplots(2, 1, figsize=(8.5, 4.8), sharex=True)
    for i, e in enumerate(evals):
        h = e.health.get("im") or e.health.get("hybrid") or []
        if len(h) < 2:
            continue
        b = np.arange(1, len(h))
        ax_i.semilogy(b, [x.innovation_rms_mm * 1e3 for x in h[1:]], lw=0.7, color=f"C{i}", label=f"{e.axis}, {e.scenario}, Ĝ {_short(e.physics)}")
        ax_t.semilogy(b, [x.trace_p for x in h[1:]], lw=0.7, color=f"C{i}")
        for x in h[1:]:
            if x.reset:
                ax_t.axvline(x.batch, color=f"C{i}", lw=0.8, ls="--")
    ax_i.set_ylabel("innovation RMS (µm)")
    ax_t.set_ylabel("trace of P")
    ax_t.set_xlabel("update (window)")
    ax_i.set_title("RLS health of the hybrid model with internal model, per update (dashed: guard resets)", fontsize=8)
    for ax in (ax_i, ax_t):
        ax.grid(True, which="both", lw=0.3)
    ax_i.legend(fontsize=6, ncol=2)
    fig3.tight_layout()
    return fig, fig2, fig3


@step(
    produces="section",
    inputs={"evaluations": Input("twin_evaluation", "the evaluated axes and runs", many=True)},
    params={"title": Param("str", "the section's title", default="The twin's prediction errors on recorded runs")},
)
def twin_section(evaluations, *, title):
    """The twin on recorded runs: RMS prediction errors per axis and run, the seed's §3.3 figures beside, error plots, spectra."""
    from workbench.identify.model_io import source_name
    from workbench.report.section import Section, Table, Text, fmt, svg_figure

    rows, metrics = [], {}
    for e in evaluations:
        paper = PAPER_SEC33_REDUCTION_PCT.get((e.axis, e.scenario))
        freqs = ", ".join(f"{w / (2 * np.pi):.2f}" + (f" (×{s.harmonic}{', alias' if s.alias else ''})" if s is not None and s.harmonic else "") for w, s in zip(e.omegas, list(e.suggested) + [None] * len(e.omegas)))
        rows.append(
            (
                f"{e.axis}, {e.scenario}",
                e.physics,
                fmt(e.rms_physics_mm * 1e3),
                fmt(e.rms_hybrid_mm * 1e3),
                fmt(e.rms_hybrid_im_mm * 1e3),
                f"{e.reduction_pct('hybrid'):.1f} %",
                f"{e.reduction_pct('im'):.1f} %",
                f"{paper:g} %" if paper is not None else "-",
                freqs or "-",
            )
        )
        key = f"{e.axis}_{e.scenario}" + ("" if e.physics.startswith("identified") else "_nominal")
        metrics[key] = {
            "physics": e.physics,
            "source": source_name(e.source),
            "rms_physics_mm": e.rms_physics_mm,
            "rms_hybrid_mm": e.rms_hybrid_mm,
            "rms_hybrid_im_mm": e.rms_hybrid_im_mm,
            "reduction_vs_physics_pct": e.reduction_pct("hybrid"),
            "reduction_by_im_pct": e.reduction_pct("im"),
            "paper_reduction_pct": paper,
            "internal_model_hz": [w / (2 * np.pi) for w in e.omegas],
            "suggested": [{"f_hz": s.f_hz, "strength_db": s.strength_db, "amplitude_mm": s.amplitude_mm, "harmonic": s.harmonic, "alias": s.alias} for s in e.suggested],
            "settings": e.settings,
            "n_train": e.n_train,
            "n_eval": e.n_eval,
            "guard_resets": e.resets,
            "health_last": {k: {"trace_p": v[-1].trace_p, "cond_p": v[-1].cond_p, "innovation_rms_mm": v[-1].innovation_rms_mm} for k, v in e.health.items() if v},
        }
    s0 = evaluations[0].settings
    blocks = [
        Text(
            f"Each axis's physics model x̂ = Ĝ x_c runs on the logged commands; the hybrid model (n_w = {s0['n_w']}, n2 = {s0['n2']}, n3 = {s0['n3']}, "
            f"λ = {s0['ridge_lambda']:g}, f0 = {s0['forgetting']:g}, features in {s0.get('feature_unit', 'mm')}) is fitted on the first {s0['train_fraction']:.0%} of each log and then runs on-line "
            "over the rest, window by window (predict, then learn). Errors are x − prediction over that rest. The seed's §3.3 column is its "
            "reduction by the twin against the physics-based model (its own machine and models)."
        ),
        Table(
            ("axis, run", "physics model Ĝ", "physics only (µm)", "hybrid (µm)", "hybrid + IM (µm)", "hybrid vs physics", "IM vs hybrid", "seed §3.3, twin vs physics", "internal model (Hz)"),
            tuple(rows),
            caption="RMS prediction error over the evaluated part of each log",
        ),
    ]
    f1, f2, f3 = _twin_figures(list(evaluations))
    blocks.append(svg_figure(f1, name="twin_errors", caption="Prediction errors of the hybrid model without and with the internal model (same scale for every panel)."))
    blocks.append(svg_figure(f2, name="twin_spectra", caption="Amplitude spectral density of the physics model's error, with the internal-model frequencies."))
    blocks.append(svg_figure(f3, name="twin_health", caption="RLS health per update: a-priori residual RMS and trace of the covariance P."))
    return Section(title=title, blocks=tuple(blocks), metrics=metrics)


@step(
    produces="section",
    inputs={"checks": Input("precompensation_check", "LPFBS checks (one per axis and physics model)", many=True)},
    params={"title": Param("str", "the section's title", default="Pre-compensation: limited-preview against full-preview FBS")},
)
def precompensation_section(checks, *, title):
    """LPFBS against full-preview FBS: tracking errors, their difference, the truncation's cost, and a figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from workbench.report.section import Section, Table, Text, fmt, svg_figure

    rows, metrics = [], {}
    for c in checks:
        rows.append(
            (
                c.axis,
                c.physics,
                f"{c.window} / {c.preview} / {c.n_trunc}",
                fmt(c.tracking_rms_uncompensated * 1e3),
                fmt(c.tracking_rms_full * 1e3),
                fmt(c.tracking_rms_limited * 1e3),
                fmt(c.xhat_diff_max * 1e3),
                fmt(c.truncation_max * 1e3),
                f"{c.wall_limited_s:.2f}",
            )
        )
        metrics[f"{c.axis}_{'identified' if c.physics.startswith('identified') else 'nominal'}"] = {
            k: getattr(c, k)
            for k in ("physics", "n_trunc", "window", "preview", "tracking_rms_uncompensated", "tracking_rms_full", "tracking_rms_limited", "tracking_max_limited",
                      "xhat_diff_max", "xc_diff_max", "truncation_max", "wall_full_s", "wall_limited_s")
        }  # fmt: skip
    fig, axes = plt.subplots(len(checks), 1, figsize=(8.5, 2.0 * len(checks) + 0.6), sharex=True, squeeze=False)
    for ax, c in zip(axes[:, 0], checks):
        ax.plot(c.t_s, c.err_uncompensated * 1e3, color="0.6", lw=0.6, label="no pre-compensation (x_c = x_d)")
        ax.plot(c.t_s, c.err_full * 1e3, color="C2", lw=0.8, label="full-preview FBS")
        ax.plot(c.t_s, c.err_limited * 1e3, color="C0", lw=0.8, ls="--", label="LPFBS")
        ax.set_ylabel("x_d − x̂ (µm)")
        ax.set_yscale("symlog", linthresh=0.1)
        ax.set_title(f"axis {c.axis}, Ĝ {_short(c.physics)} (symmetric log scale, linear within ±0.1 µm)", fontsize=8)
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    blocks = (
        Text(
            "The desired path of each axis (the logged butterfly commands) pre-compensated for the physics model Ĝ by filtered B-splines "
            "(degree 5, a knot every 8 samples): solved at once over the whole path (full preview) and window by window (LPFBS: "
            "window / preview / impulse-response length in samples). Tracking errors x_d − x̂ are predicted by Ĝ, so they measure the "
            "pre-compensation, not the machine."
        ),
        Table(
            ("axis", "Ĝ", "window / preview / n_trunc", "uncompensated RMS (µm)", "full FBS RMS (µm)", "LPFBS RMS (µm)", "max |x̂ LPFBS − x̂ FBS| (µm)", "truncation max (µm)", "LPFBS time (s)"),
            tuple(rows),
            caption="Predicted tracking error over the whole path",
        ),
        svg_figure(fig, name="lpfbs", caption="Predicted tracking error without pre-compensation, with full-preview FBS and with LPFBS."),
    )
    return Section(title=title, blocks=blocks, metrics=metrics)

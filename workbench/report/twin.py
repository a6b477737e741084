"""Report sections of the twin (pipeline steps; see ``pipelines/README.md``).

``sec31_section``: the seed's §3.1 study, ours beside the paper's 27.7 %, a Fig.-3/Fig.-4-style
figure and the sensitivity of the result to the choices the paper leaves open.
``twin_section``: the twin's prediction errors on recorded runs, per axis, physics-only against
the hybrid model without and with the internal model.
"""

from __future__ import annotations

import numpy as np

from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param

PAPER_SEC31_REDUCTION_PCT = 27.7  # seed §3.1: "the RMS prediction error of x is reduced by 27.7 %"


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


@step(
    produces="section",
    inputs={
        "base": Input("prediction_study", "the study with the paper's settings"),
        "variants": Input("prediction_study", "the same study with one or more settings changed (the sensitivity table)", many=True, optional=True),
    },
    params={"title": Param("str", "the section's title", default="§3.1: prediction of cutting-force-induced errors with an internal model")},
)
def sec31_section(base, variants=(), *, title):
    """The §3.1 section: ours beside the paper's 27.7 %, the Fig. 4-style figure, the sensitivity table."""
    from workbench.report.section import Section, Table, Text, fmt, svg_figure

    p = base.params
    blocks = [
        Text(
            f"Seed §3.1, rerun: Ĥ with ωn = {p['wn']:g} rad/s, ζ = {p['zeta']:g}; the true servo with ωn' = {p['wn_ratio']:g} ωn, "
            f"ζ' = {p['zeta_ratio']:g} ζ; x_f = {p['x_f_gain_s']:g} s · ẋ_m · sin(ω_f t), ω_f = {p['omega_f']:g} rad/s; twin n_w = {p['n_w']}, "
            f"n2 = {p['n2']}, n3 = {p['n3']}, λ = {p['ridge_lambda']:g}, f0 = {p['forgetting']:g}; trained on one cycle, tested on the next "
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
        blocks.append(Text(f"Across these {len(reds)} runs the internal model changes the RMS prediction error by {min(reds):.1f} % to {max(reds):.1f} % (the seed: {PAPER_SEC31_REDUCTION_PCT} %)."))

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
    return Section(title=title, blocks=tuple(blocks), metrics=metrics)

"""The report section of an identification (a pipeline step; see ``pipelines/README.md``).

``identification_section`` makes: a summary table of the identified axes, the comparison with a
reference model (the seed's Eq. 16) in words, Bode plots (measured H1, fitted, coherence,
relative error) on scales shared by every axis, poles and zeros beside the reference's, the order
scan (table and figure), and the model files.
"""

from __future__ import annotations

import json
import math

import numpy as np

from workbench.identify.steps import AxisOrderScan
from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param


# ----------------------------------------------------------------------------------------------
def _roots(roots) -> list[dict]:
    return [
        {"re": float(r.z.real), "im": float(r.z.imag), "f_hz": None if math.isnan(r.f_hz) else r.f_hz, "zeta": None if math.isnan(r.zeta) else r.zeta}
        for r in roots
    ]


def _root_cells(r) -> tuple[str, str, str]:
    z = f"{r.z.real:.5f} {'+' if r.z.imag >= 0 else '−'} {abs(r.z.imag):.5f}j" if abs(r.z.imag) > 0 else f"{r.z.real:.5f}"
    if math.isnan(r.f_hz):
        return z, "-", "-"
    return z, f"{r.f_hz:.2f}", f"{r.zeta:.4f}"


def _rel(g: np.ndarray, ref: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.abs(g - ref) / np.abs(ref)


def vs_reference(model, ref) -> tuple[float | None, float | None, float | None]:
    """The identified ``model`` against a reference model (e.g. Eq. 16) over the frequencies its fit
    used: relative error RMS and max, and the measured H1's RMS relative error against the
    reference (fractions); Nones if there is no reference or FRF."""
    if ref is None or model.frf is None or model.frf_fit is None:
        return None, None, None
    sel = model.frf_fit.used
    w = model.frf.omega[sel]
    g_ref = ref.response(w)
    e = _rel(model.response(w), g_ref)
    eh = _rel(model.frf.h1[sel], g_ref)
    return float(np.sqrt(np.mean(e**2))), float(e.max()), float(np.sqrt(np.mean(eh**2)))


def _pct(v) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v * 100:.2f} %"


def _coherent_band(model) -> tuple[float, float] | None:
    fit = model.frf_fit
    if fit is None or model.frf is None or not fit.used.any():
        return None
    f = model.frf.f_hz[fit.used]
    return float(f.min()), float(f.max())


def _shared_limits(models, references) -> tuple[tuple[float, float], tuple[float, float]]:
    """Magnitude (dB) and frequency (Hz) limits common to every axis's Bode plot."""
    lo_db, hi_db = np.inf, -np.inf
    f_lo = min(max(0.5 * m.band_hz[0], 0.5) for m in models)
    f_hi = max(0.5 / m.ts * 0.999 for m in models)
    for m in models:
        w = 2 * np.pi * np.geomspace(f_lo, 0.5 / m.ts * 0.999, 400)
        curves = [m.response(w)] + [r.response(w) for r in references if r.axis == m.axis]
        if m.frf is not None:
            sel = (m.frf.f_hz >= f_lo) & (m.frf.coherence >= float(m.settings.get("min_coherence", 0.8)))
            curves.append(m.frf.h1[sel])
        for g in curves:
            db = 20 * np.log10(np.abs(g[np.abs(g) > 0]))
            if db.size:
                lo_db, hi_db = min(lo_db, np.percentile(db, 0.5)), max(hi_db, db.max())
    pad = 0.08 * (hi_db - lo_db) + 3
    return (float(lo_db - pad), float(hi_db + pad)), (float(f_lo), float(f_hi))


def _scan_figure(scans: list[AxisOrderScan]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    for i, s in enumerate(scans):
        for kind, marker, ls in (("(n-1, n)", "o", "-"), ("(n, n)", "s", "--")):
            rows = [r for r in s.scan.rows if (r[0] == r[1] - 1) == (kind == "(n-1, n)")]
            if rows:
                ax.plot([r[1] for r in rows], [r[2] * 100 for r in rows], marker=marker, ls=ls, color=f"C{i}", label=f"axis {s.axis}, orders {kind}")
    ax.set_yscale("log")
    ax.set_xlabel("denominator order n")
    ax.set_ylabel("relative error RMS (%)")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=8)
    ax.set_title("FRF fit against H1 over the coherent band, by model order", fontsize=9)
    fig.tight_layout()
    return fig


def _one_model_per_axis(models) -> None:
    """Refuse two models of the same axis (an :class:`~workbench.errors.IdentificationError`)."""
    axes = [m.axis for m in models]
    if len(set(axes)) != len(axes):
        from workbench.errors import IdentificationError

        raise IdentificationError(f"models: one model per axis expected, found axes {axes}")


def _test_log_lines(models) -> list[str]:
    """One bullet per axis: the test log it was identified from (file and sha256, or simulated)."""
    from workbench.identify.model_io import source_name

    lines = []
    for m in models:
        src = source_name(m.source)
        if m.sha256:
            lines.append(f"- axis **{m.axis}**: test log `{src}` (sha256 `{next(iter(m.sha256.values()), '')[:12]}…`)")
        else:  # a test simulated within the pipeline: no file
            lines.append(f"- axis **{m.axis}**: test log `{src}` (simulated in this run: no file)" if src != "simulation" else f"- axis **{m.axis}**: test simulated in this run (no file)")
    return lines


def _method_text(models):
    """The paragraph on how the models were identified (feed-chirp or swept-sine), then the test logs."""
    from workbench.report.section import Text

    lines = _test_log_lines(models)
    feed_only = all(m.design == "feed-chirp" for m in models)
    return Text(
        (
            "Each axis model Ĝ(z) at the controller period is identified from a feed-chirp test: the sweep rides on a constant "
            "feed, back and forth in strokes, so that the axis does not reverse and friction stays constant while it is measured. "
            "Each constant-feed stretch is one transient-free analysis window (its DFT obeys Y = G U, no window function); the "
            "accelerometer's and the encoders' estimates, each with its standard error, are blended by inverse variance; the "
            "encoders measure the static gain at constant feed, held in the fit; the fit weights each point by its standard error "
            "(maximum likelihood), stable poles enforced. The estimate has the resolution of a window (1/12 s for 12 s strokes), so "
            "each point is noisy: the relative errors against H1 below are the noise's, and the model's distance to H1 in standard "
            "errors (1: within the noise) is the measure of the fit.\n\n" + "\n".join(lines)
        )
        if feed_only
        else
        "Each axis model Ĝ(z) at the controller period is identified from a swept-sine test: commanded acceleration in, "
        "measured gantry acceleration out (accelerometer clock aligned to the controller's first), Welch H1 and coherence, "
        "a Sanathanan–Koerner fit weighted by coherence inside the band, stable poles enforced; on drives whose acceleration "
        "is impulsive at the control instants, a sampled-data refinement of the continuous model behind the ZOH. "
        "Relative errors are |G − H1| / |H1| over the points of the band whose coherence passes the threshold."
        + (
            " A feed-chirp test (the chirp riding on a constant feed, so that the axis does not reverse and friction stays "
            "constant while it is measured) is analysed window by window: the DFT of each constant-feed stretch, accelerometer "
            "and encoder estimates blended by their inverse variance, the static gain measured by the encoders, and a "
            "maximum-likelihood fit (each point weighted by its standard error)."
            if any(m.design == "feed-chirp" for m in models)
            else ""
        )
        + "\n\n"
        + "\n".join(lines)
    )


def _band_and_reference(m, ref) -> tuple[tuple[float, float] | None, tuple[float | None, float | None, float | None]]:
    """Model ``m``'s coherent band (Hz) or None, and :func:`vs_reference` against ``ref`` (Nones
    without a coherent band)."""
    cb = _coherent_band(m)
    return cb, (vs_reference(m, ref) if cb is not None else (None, None, None))


def _summary_table(models, compared: dict):
    """The table of the identified models, one row per axis; ``compared``: axis -> :func:`_band_and_reference`."""
    from workbench.report.section import Table

    rows = []
    for m in models:
        cb, (vs_ref, _, h1_vs_ref) = compared[m.axis]
        enc = m.encoder_rms_mm.get(m.method)
        rows.append(
            (
                m.axis,
                f"{m.orders[0]},{m.orders[1]}",
                m.method,
                f"{cb[0]:.1f}–{cb[1]:.1f}" if cb else "-",
                _pct(m.rel_err_rms) + (f" ({m.noise_ratio_rms:.2f} σ)" if np.isfinite(m.noise_ratio_rms) else ""),
                _pct(m.rel_err_max),
                f"{enc * 1e3:.2f}" if enc is not None else "-",
                _pct(vs_ref),
                _pct(h1_vs_ref),
                f"{m.timings_s.get('total_s', float('nan')):.2f}",
            )
        )
    return Table(
        ("axis", "orders", "method", "coherent band (Hz)", "vs H1 RMS", "vs H1 max", "encoder prediction RMS (µm)", "vs Eq. 16 RMS", "H1 vs Eq. 16 RMS", "time (s)"),
        tuple(rows),
        caption="Identified models (errors over the coherent points of the band; σ: the model's distance to a windowed H1 in its standard errors, RMS)",
    )


def _axis_metrics(m, ref, cb, vs: tuple) -> dict:
    """The metrics of one identified axis ``m`` (``ref``: its reference or None; ``cb``, ``vs``: :func:`_band_and_reference`)."""
    vs_ref, vs_ref_max, h1_vs_ref = vs
    return {
        "orders": list(m.orders),
        "method": m.method,
        "band_hz": list(m.band_hz),
        "coherent_band_hz": list(cb) if cb else None,
        "rel_err_rms_vs_h1": m.rel_err_rms,
        "rel_err_max_vs_h1": m.rel_err_max,
        "noise_ratio_rms": m.noise_ratio_rms if np.isfinite(m.noise_ratio_rms) else None,
        "encoder_prediction_rms_mm": dict(m.encoder_rms_mm),
        "num": [float(v) for v in m.num],
        "den": [float(v) for v in m.den],
        "poles": _roots(m.poles),
        "zeros": _roots(m.zeros),
        "vs_reference": None if ref is None else {"label": ref.label, "rel_err_rms": vs_ref, "rel_err_max": vs_ref_max, "h1_rel_err_rms": h1_vs_ref},
        "warnings": list(m.frf_fit.warnings) if m.frf_fit is not None else [],
        "sampled_rejected": m.sampled_rejected,
        "design": m.design,
        "limits": list(m.limits),
        "static_gain_measured": m.static_gain_measured,
        "truth": None if m.truth is None else {k: v for k, v in m.truth.items() if k not in ("num", "den")},
        "timings_s": dict(m.timings_s),
        "input_sha256": dict(m.sha256),
    }


def _truth_row(m) -> tuple[str, ...]:
    """The row of a simulated axis ``m`` against its true dynamics (``m.truth``)."""
    t = m.truth
    mode = "-"
    if "mode_hz" in t:
        mode = f"{t['mode_hz']:.3f} ({t['mode_true_hz']:g}; {t['mode_hz_err'] * 100:+.2f} %)"
    damp = f"{t['mode_damping']:.4f} ({t['mode_true_damping']:g}; {t['mode_damping_err'] * 100:+.1f} %)" if "mode_damping" in t else "-"
    gain = f"{t['static_gain']:.5f} ({t['static_gain_true']:.5f}; {t['static_gain_err'] * 100:+.3f} %)"
    if m.static_gain_measured is not None:
        gain += ", measured"
    elif m.frf_fit is not None and m.frf_fit.settings.get("static_gain") is not None:
        gain += ", held"
    return (
        m.axis,
        m.design,
        f"{m.orders[0]},{m.orders[1]}",
        _pct(t["err_2_100"]),
        _pct(t.get("err_coherent")) + (f" ({t['coherent_share'] * 100:.0f} %)" if "coherent_share" in t else ""),
        mode,
        damp,
        gain,
    )


def _truth_table(models):
    """The models against the truth their simulated logs carry, or None if no log carries it."""
    from workbench.report.section import Table

    truth_rows = [_truth_row(m) for m in models if m.truth is not None]
    if not truth_rows:
        return None
    return Table(
        ("axis", "test", "orders", "‖G − G_true‖ / ‖G_true‖, 2–100 Hz", "same, coherence ≥ 0.9 (share of band)", "mode f (Hz) (true; error)", "mode ζ (true; error)", "static gain (true; error)"),
        tuple(truth_rows),
        caption="Against the truth: these logs are simulated, and their metadata carry the machine's true linear dynamics of the axis "
        "(nominal × structural mode × lag, ZOH-sampled); the mode is the model's pole nearest the true one",
    )


def _reference_line(m, v: dict, cb: list) -> str:
    """What the comparison of axis ``m`` with Eq. 16 says, in words (``v``: its ``vs_reference``
    metrics, ``cb``: its coherent band, Hz)."""
    band = f"{cb[0]:.1f}–{cb[1]:.1f} Hz"
    if v["rel_err_rms"] < 0.01:
        line = (
            f"- axis {m.axis}: the identified model is within {_pct(v['rel_err_rms'])} RMS ({_pct(v['rel_err_max'])} max) of Eq. 16 "
            f"over {band}"
        )
        if m.method == "sampled" and v["h1_rel_err_rms"] > 0.05:
            line += (
                f"; the measured H1 is {_pct(v['h1_rel_err_rms'])} RMS off Eq. 16, as H1 aliases the acceleration's impulses at the "
                "control instants, which the sampled-data model accounts for"
            )
        return line + "."
    if v["h1_rel_err_rms"] > 3 * m.rel_err_rms:
        return (
            f"- axis {m.axis}: the measured H1 departs from Eq. 16 by {_pct(v['h1_rel_err_rms'])} RMS over {band}, the identified model "
            f"from H1 by {_pct(m.rel_err_rms)}: the machine is not Eq. 16 there (whatever it adds to the nominal dynamics: on the "
            f"reference machine a structural mode, a lag and friction), and the model follows the machine."
        )
    return (
        f"- axis {m.axis}: over {band} the identified model is {_pct(v['rel_err_rms'])} RMS off Eq. 16 and {_pct(m.rel_err_rms)} "
        f"off the measured H1; H1 is {_pct(v['h1_rel_err_rms'])} off Eq. 16."
    )


def _reference_text(models, metrics: dict):
    """What the comparison with the reference says, in words, or None without a reference."""
    from workbench.report.section import Text

    said = []
    for m in models:
        v = metrics[m.axis]["vs_reference"]
        if v is None or v["h1_rel_err_rms"] is None:
            continue
        said.append(_reference_line(m, v, metrics[m.axis]["coherent_band_hz"]))
    if not said:
        return None
    return Text("Against the seed's Eq. 16 (the machine file's nominal model):\n\n" + "\n".join(said))


def _notes_text(models):
    """The fits' warnings, rejected sampled-data refinements and limits, or None if there are none."""
    from workbench.report.section import Text

    notes = []
    for m in models:
        for w in m.frf_fit.warnings if m.frf_fit is not None else ():
            notes.append(f"- axis {m.axis}: {w}")
        if m.sampled_rejected:
            notes.append(f"- axis {m.axis}: {m.sampled_rejected}")
        for line in m.limits:
            notes.append(f"- axis {m.axis}, {line}")
    if not notes:
        return None
    return Text("What to know about these fits:\n\n" + "\n".join(notes))


def _bode_figures(models, references, ref_of: dict, progress) -> list:
    """One Bode figure per axis, on magnitude and frequency scales shared by every axis."""
    from workbench.identify.plot import bode_plot
    from workbench.report.section import svg_figure

    mag_lim, f_lim = _shared_limits(models, references)
    figures = []
    for m in models:
        if progress:
            progress(f"Bode plot of {m.axis}")
        ref = ref_of.get(m.axis)
        fig = bode_plot(m, reference=(ref.label, ref.num, ref.den) if ref is not None else None, mag_lim_db=mag_lim, f_lim_hz=f_lim)
        figures.append(
            svg_figure(
                fig,
                name=f"bode_{m.axis}",
                caption=f"Axis {m.axis}: measured H1 (faint where the coherence is below the threshold), the identified model"
                + (", the FRF fit alone" if m.frf_fit is not None and m.method != "frf" else "")
                + (" and Eq. 16" if ref is not None else "")
                + "; coherence; relative error against H1. Same scales for every axis.",
            )
        )
    return figures


def _roots_table(m, ref, what: str):
    """Axis ``m``'s ``what`` (``"poles"`` or ``"zeros"``) beside its reference's (if ``ref``)."""
    from workbench.report.section import Table

    mine = getattr(m, what)
    theirs = getattr(ref, what) if ref is not None else []
    n = max(len(mine), len(theirs))
    trows = []
    for i in range(n):
        a = _root_cells(mine[i]) if i < len(mine) else ("", "", "")
        b = _root_cells(theirs[i]) if i < len(theirs) else ("", "", "")
        trows.append((*a, *b) if ref is not None else a)
    cols = ("identified z", "f (Hz)", "ζ") + (("Eq. 16 z", "f (Hz)", "ζ") if ref is not None else ())
    return Table(cols, tuple(trows), caption=f"Axis {m.axis}: {what}" + (" beside Eq. 16's" if ref is not None else ""))


def _order_scan_table(scans):
    """The order scans of every axis side by side: RMS and max relative error per (nb, na)."""
    from workbench.report.section import Table

    orders = sorted({(r[0], r[1]) for s in scans for r in s.scan.rows}, key=lambda o: (o[1], o[0]))
    cols = ["orders nb,na"]
    for s in scans:
        cols += [f"{s.axis} RMS", f"{s.axis} max"]
    trows = []
    for o in orders:
        row = [f"{o[0]},{o[1]}"]
        for s in scans:
            r = next((r for r in s.scan.rows if (r[0], r[1]) == o), None)
            row += [_pct(r[2]), _pct(r[3])] if r else ["-", "-"]
        trows.append(tuple(row))
    return Table(tuple(cols), tuple(trows), caption="Order scan: FRF fit (SK + LM) against H1, relative error over the coherent band")


def _order_scan_block(scans):
    """The figure of the order scans (:func:`_scan_figure`) as a report block."""
    from workbench.report.section import svg_figure

    return svg_figure(_scan_figure(list(scans)), name="order_scan", caption="Fit error against model order (log scale); the extra order stops paying where the curve flattens.")


def _add_order_scan_metrics(metrics: dict, scans) -> None:
    """Each scan's rows into ``metrics[axis]["order_scan"]`` (an axis without a model gets an entry)."""
    for s in scans:
        metrics.setdefault(s.axis, {})["order_scan"] = [
            {"nb": nb, "na": na, "rel_err_rms": rms, "rel_err_max": mx, "reflected_poles": refl} for nb, na, rms, mx, refl in s.scan.rows
        ]


def _model_files(models, scan_of: dict) -> dict[str, bytes]:
    """``model_<axis>.json`` of every model (with its order scan where there is one), as bytes."""
    from workbench.identify.model_io import model_to_dict

    files: dict[str, bytes] = {}
    for m in models:
        s = scan_of.get(m.axis)
        doc = model_to_dict(m, order_scan=s.scan if s else None)
        files[f"model_{m.axis}.json"] = (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode()
    return files


def _model_files_text(models):
    """The line naming the model files of the report folder."""
    from workbench.report.section import Text

    return Text("Model files (load with `workbench.identify.model_io.load_model`): " + ", ".join(f"`model_{m.axis}.json`" for m in models))


@step(
    produces="section",
    inputs={
        "models": Input("axis_model", "the identified axes", many=True),
        "scans": Input("order_scan", "order scans of those axes", many=True, optional=True),
        "references": Input("transfer_function", "reference models to compare with (matched by axis), e.g. Eq. 16", many=True, optional=True),
    },
    params={
        "title": Param("str", "the section's title", default="Identification of the axis models"),
        "model_files": Param("bool", "write each model file model_<axis>.json into the report folder", default=True),
    },
)
def identification_section(models, scans=(), references=(), *, title, model_files, progress=None):
    """The report section of an identification: summary, Bode plots, poles/zeros, order scan, Eq. 16."""
    from workbench.report.section import Section

    _one_model_per_axis(models)
    ref_of = {r.axis: r for r in references}
    scan_of = {s.axis: s for s in scans}
    compared = {m.axis: _band_and_reference(m, ref_of.get(m.axis)) for m in models}
    metrics: dict = {m.axis: _axis_metrics(m, ref_of.get(m.axis), *compared[m.axis]) for m in models}
    files: dict[str, bytes] = {}
    blocks: list = [_method_text(models), _summary_table(models, compared)]
    blocks += [b for b in (_truth_table(models), _reference_text(models, metrics), _notes_text(models)) if b is not None]
    blocks += _bode_figures(models, references, ref_of, progress)
    blocks += [_roots_table(m, ref_of.get(m.axis), what) for m in models for what in ("poles", "zeros")]
    if scans:
        if progress:
            progress("order scan figure")
        blocks += [_order_scan_table(scans), _order_scan_block(scans)]
        _add_order_scan_metrics(metrics, scans)
    if model_files:
        files = _model_files(models, scan_of)
        blocks.append(_model_files_text(models))
    return Section(title=title, blocks=tuple(blocks), metrics=metrics, files=files)

"""The report section of logs other tools wrote (issue 36): per file its inspection, its spectrum
and peaks, its FRF and modes, its servo tracking, lag, contour error and feed; the figures inline
and a Rerun recording per time series in the report folder."""

from __future__ import annotations

from pathlib import Path

from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param


def _g(v, digits: int = 4) -> str:
    from workbench.report.section import fmt

    return fmt(v, digits) if v is not None else "-"


def _inspection_rows(a) -> list[tuple[str, str]]:
    d = a.inspection
    s = d["sampling"]
    p = d["profile"]
    rows = [("profile", f"{p['name']} ({p['chosen']})"), ("sha256", next(iter(d["sha256"].values()))), ("rows", str(d["rows"]))]
    if s is not None:
        rows.append(("sampling", f"declared by the profile: every {s['period_s'] * 1e3:g} ms" if s["declared"] else
                     f"measured: {s['rate_hz']:.6g} Hz mean, jitter {s['jitter_rms'] * 100:.3g} % RMS, {len(s['gaps'])} gaps, {s['duration_s']:.4g} s"))  # fmt: skip
    else:
        rows.append(("frequencies", f"{d['index']['first']:g} .. {d['index']['last']:g} Hz"))
    rows.append(("channels", ", ".join(f"{n} ({c['role']}, {c['unit']})" for n, c in d["channels"].items())))
    if d["kept"]:
        rows.append(("kept, not mapped", ", ".join(d["kept"])))
    acc = d.get("accelerometer")
    if acc:
        rows.append(("quantization step", ", ".join(f"{k} {v * 1e3:.4g} mm/s²" if v is not None else f"{k} -" for k, v in acc["quantization_step"].items())))
        if acc.get("gravity"):
            g = acc["gravity"]
            rows.append(("gravity offset", f"|g| {g['magnitude']:.4g} m/s² along {g['down']}, tilt {g['tilt_deg']:.3g}°"))
    for w in d["warnings"]:
        rows.append(("warning", w))
    return rows


def _metrics(a) -> dict:
    d = a.inspection
    m = {"profile": d["profile"]["name"], "kind": d["kind"], "rows": d["rows"], "sha256": next(iter(d["sha256"].values()))}
    if d["sampling"] is not None:
        m["rate_hz"] = d["sampling"]["rate_hz"]
        m["rate_declared"] = d["sampling"]["declared"]
        m["jitter_rms"] = d["sampling"]["jitter_rms"]
    if a.spectrum is not None:
        sd = a.spectrum.doc()
        m["peaks"] = [{k: p[k] for k in ("channel", "f_hz", "damping_ratio", "amplitude")} for p in sd["peaks"]]
        if sd["peaks"]:
            m["dominant_peak_hz"] = sd["peaks"][0]["f_hz"]
            m["dominant_peak_channel"] = sd["peaks"][0]["channel"]
    if a.modal:
        md = a.modal[0].doc()
        m["modes"] = [{k: x[k] for k in ("f_hz", "damping_ratio")} for x in md["modes"]]
        m["peak_picking"] = [{k: x[k] for k in ("f_hz", "damping_ratio")} for x in md["peak_picking"]]
        m["modal_fit_error"] = md["fit_error"]
        m["n_modes"] = len(md["modes"])
    if "servo" in d:
        from workbench.identify.servo_trace import summary_row

        m["servo"] = d["servo"]
        m["contour"] = {k: v for k, v in d.get("contour", {}).items() if not isinstance(v, list)}
        if "feed" in d:
            m["feed_ratio_median"] = d["feed"]["ratio_median"]
        m["row"] = summary_row({"n_samples": d["rows"], "period_s": d.get("period_s"), "duration_s": d.get("duration_s"), "n_breaks": d.get("n_breaks"),
                                "axes": {ax: {"tracking_rms_mm": v["tracking_rms_mm"], "tracking_max_mm": v["tracking_max_mm"], "lag_xcorr_s": v["lag_s"]["xcorr"],
                                              "lag_first_order_tau_s": v["lag_s"]["first_order"], "position_quantum_mm": v.get("position_quantum_mm")} for ax, v in d["servo"].items()},
                                "contour": d.get("contour", {}), "feed": d.get("feed", {})})  # fmt: skip
    m["skipped"] = list(a.skipped)
    return m


@step(
    produces="section",
    inputs={"analyses": Input("log_analysis", "the analysed logs", many=True)},
    params={"title": Param("str", "the section's title", default="Logs other tools wrote, on real machines")},
)
def real_logs_section(analyses, *, title):
    """Per foreign log: its inspection, spectrum and peaks, FRF and modes, servo tracking, lag, contour error and feed (what applies), with figures and Rerun recordings."""
    import matplotlib

    matplotlib.use("Agg")
    from workbench.identify.spectrum import psd_figure
    from workbench.report.section import Section, Table, Text, svg_figure

    blocks = [Text("Each file below was written by another tool on a real machine and read through a log profile (`docs/profiles.md`): "
                   "the profile applied and how it was chosen, the channels it maps and the columns it keeps, the sampling as measured. "
                   "Then what applies to the file: the spectrum and resonance peaks of a recording with no command (a PSD another tool "
                   "computed goes straight to the peaks), the FRF and modal fit of an impact test or an FRF table (LSCF poles, LSFD "
                   "residues, continuous time; peak picking beside it), the tracking, lag, contour error and feed of a servo trace.")]  # fmt: skip
    metrics: dict = {}
    files: dict[str, bytes] = {}
    summary_rows = []
    for a in analyses:
        name = a.name
        if name in metrics:
            raise ValueError(f"two logs named {name}: rename one file")
        metrics[name] = m = _metrics(a)
        src = Path(a.inspection["file"]).name
        blocks.append(Text(f"**{src}** ({a.inspection['kind']}, profile `{m['profile']}`)"))
        blocks.append(Table(("", ""), tuple(_inspection_rows(a)), caption=f"{src}: inspection"))
        what = []
        if a.spectrum is not None:
            sp = a.spectrum
            sd = sp.doc()
            rows = tuple((p["channel"], _g(p["f_hz"], 5), _g(p["damping_ratio"], 3), _g(p["amplitude"], 4), _g(p["prominence_db"], 3)) for p in sd["peaks"])
            methods = sorted({p["method"] for p in sd["peaks"]})
            blocks.append(Table(("channel", "f (Hz)", "ζ", f"PSD at peak {sp.unit}", "prominence (dB)"), rows, caption=f"{src}: resonance peaks, largest first ({'; '.join(methods)})"))
            blocks.append(svg_figure(psd_figure((sp.f_hz, sp.psd), sp.peaks, unit=sp.signal_unit, title=src), name=f"psd_{name}", caption=f"{src}: PSD ({sp.unit}) with its peaks"))
            blocks.append(Text("\n".join(f"- {n}" for n in sp.notes)))
            if sp.kind == "timeseries":
                from workbench.viz.recording import rrd_bytes, spectrum_analysis_recording

                files[f"spectrum_{name}.rrd"] = rrd_bytes(lambda p, sp=sp: spectrum_analysis_recording(sp, p, recording_id=name))
                blocks.append(Text(f"Rerun recording with the spectrogram: [spectrum_{name}.rrd](spectrum_{name}.rrd)"))
            if sd["peaks"]:
                p = sd["peaks"][0]
                what.append(f"dominant peak {p['f_hz']:.4g} Hz ({p['channel']})")
        for f in a.modal:
            from workbench.identify.modal import modal_figure

            md = f.doc()
            pk = md["peak_picking"]
            rows = []
            for i, x in enumerate(md["modes"]):
                near = min(pk, key=lambda q: abs(q["f_hz"] - x["f_hz"])) if pk else None
                ok = near is not None and abs(near["f_hz"] / x["f_hz"] - 1) < 0.05
                r = x["residue"]
                rows.append((str(i + 1), _g(x["f_hz"], 5), _g(x["damping_ratio"], 3), _g(abs(complex(r["re"], r["im"])) if r else None, 4), str(x["orders_stable"]),
                             _g(near["f_hz"], 5) if ok else "-", _g(near["damping_ratio"], 3) if ok else "-"))  # fmt: skip
            blocks.append(Table(("mode", "f (Hz)", "ζ", f"|residue| ({md['residue_unit']})", "stable in (orders)", "peak picking f (Hz)", "peak picking ζ"), tuple(rows),
                                caption=f"{src}: {f.what}, {md['frf_kind']}, {md['band_hz'][0]:.5g}-{md['band_hz'][1]:.5g} Hz; fit error {md['fit_error'] * 100:.3g} %"))  # fmt: skip
            coh = f.coherence if f.coherence is not None and len(f.hits) != 1 else None
            blocks.append(svg_figure(modal_figure(f.fit, coherence=coh, reference=f.peaks, title=f"{src}: {f.what}"), name=f"frf_{name}", caption=f"{src}: FRF measured and fitted, modes marked (peak picking: the reference marks)"))
            if f.notes:
                blocks.append(Text("\n".join(f"- {n}" for n in f.notes)))
            freqs = ", ".join(f"{x['f_hz']:.4g} Hz" for x in md["modes"][:4])
            what.append(f"{len(md['modes'])} modes, {freqs}")
        d = a.inspection
        if "servo" in d:
            from workbench.identify.servo_trace import servo_trace_plot

            rows = tuple((ax, _g(v["tracking_rms_mm"]), _g(v["tracking_max_mm"]), _g(v["lag_s"]["xcorr"] * 1e3 if v["lag_s"]["xcorr"] is not None else None),
                          _g(v["lag_s"]["first_order"] * 1e3 if v["lag_s"]["first_order"] is not None else None), _g(v.get("position_quantum_mm"))) for ax, v in d["servo"].items())  # fmt: skip
            blocks.append(Table(("axis", "tracking rms (mm)", "tracking max (mm)", "lag, cross-correlation (ms)", "lag, first-order τ (ms)", "positions known to (mm)"), rows, caption=f"{src}: tracking and lag"))
            c = d.get("contour", {})
            if "rms_mm" in c:
                blocks.append(Text(f"Contour error of the actual XY path against the commanded one (the time-local distance of `workbench.path.distance`): rms {_g(c['rms_mm'])} mm, "
                                   f"p99 {_g(c['p99_mm'])} mm, max {_g(c['max_mm'])} mm at t = {_g(c['max_t_s'])} s."))  # fmt: skip
            if "feed" in d:
                fd = d["feed"]
                rows = tuple((_g(g["t0_s"]), _g(g["t1_s"]), _g(g["programmed_mm_s"]), _g(g["measured_median_mm_s"]), _g(g["ratio"], 3)) for g in fd["segments"])
                blocks.append(Table(("from (s)", "to (s)", "programmed feed (mm/s)", "measured feed, median (mm/s)", "ratio"), rows, caption=f"{src}: measured against programmed feed (median ratio {_g(fd['ratio_median'], 3)})"))
                if fd.get("notes"):
                    blocks.append(Text("\n".join(f"- {n}" for n in fd["notes"])))
            xy = a.servo_xy
            blocks.append(svg_figure(servo_trace_plot(xy["t_s"], xy["command_mm"], xy["actual_mm"], title=src), name=f"servo_{name}", caption=f"{src}: commanded and actual paths in 2-D, coloured by contour error; tracking error against time"))
            if a.run is not None:
                from workbench.viz.recording import run_log_recording

                from workbench.viz.recording import rrd_bytes

                files[f"trace_{name}.rrd"] = rrd_bytes(lambda p, run=a.run: run_log_recording(run, p))
                blocks.append(Text(f"Rerun recording of the commanded and actual paths: [trace_{name}.rrd](trace_{name}.rrd)"))
            if c.get("rms_mm") is not None:
                what.append(f"contour rms {c['rms_mm']:.3g} mm")
        if a.skipped:
            blocks.append(Text("Not applied: " + "; ".join(a.skipped) + "."))
        summary_rows.append((src, m["profile"], _g(m.get("rate_hz"), 6) + (" (declared)" if m.get("rate_declared") else "") if "rate_hz" in m else "-", "; ".join(what) or "-"))
    blocks.insert(1, Table(("file", "profile", "rate (Hz)", "result"), tuple(summary_rows), caption="The files"))
    return Section(title=title, blocks=tuple(blocks), metrics=metrics, files=files)

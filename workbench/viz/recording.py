"""Rerun recordings (``.rrd``): every ``rerun`` call of the workbench lives in this module.

:func:`comparison_recording` turns a feedrate comparison (:class:`~workbench.feedrate.compare.Comparison`:
conservative, physics-based and DT-based runs) into one recording, each method under its own
entity path, with a blueprint that shows the methods side by side on the same axes:

- ``path/desired`` (static): the toolpath, mm; ``settings`` (static): the comparison's settings;
  ``limits/tolerance_mm``, ``limits/e_max_mm``: the contour limits as lines;
- per method ``M``: ``M/path/measured`` (encoder positions, colored by the measured contour error,
  green at 0 to red at the tolerance), ``M/contour_mm``, ``M/feed_mm_s``, and per axis ``A``:
  ``M/position_mm`` (series x desired, command, measured, predicted, then y), ``M/error_mm`` (series x, y:
  measured − desired), ``M/prediction_error_mm`` (x, y: measured − predicted),
  ``M/accel_mm_s2`` (x, y: of the desired positions);
  ``M/events``: fallbacks and windows whose plan exceeds E_max in prediction, as text logs;
  ``M/twin/{trace_p,log10_cond_p,innovation_rms_mm}/A``: the twin's health after each window
  (DT-based run; timelines ``time`` and ``sample``).

Signals are sent with ``send_columns`` on three timelines: ``time`` (s, from the run's start),
``sample`` (controller samples) and ``path_um`` (arc length along the path in µm — Rerun
sequences are integers — so that runs of different speeds line up at the same place).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from workbench.feedrate.settings import LIMITS

APP_ID = "feedrate_twin"
METHOD_LABELS = {"conservative": "conservative", "physics": "physics-based", "dt": "DT-based", "oracle": "oracle"}
AXES = ("x", "y")


def rerun_executable() -> str | None:
    """The ``rerun`` CLI/viewer shipped with rerun-sdk: beside this Python's executable, else on PATH."""
    import shutil
    import sys

    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else shutil.which("rerun")


def _contour_colors(contour_mm: np.ndarray, tolerance_mm: float) -> np.ndarray:
    """RGB (N, 3) uint8: green at 0, yellow at half the tolerance, red at and over it."""
    f = np.clip(contour_mm / max(tolerance_mm, 1e-12), 0.0, 1.0)
    r = np.clip(2 * f, 0, 1)
    g = np.clip(2 * (1 - f), 0, 1)
    return (np.column_stack([r, g, np.zeros_like(f)]) * 230).astype(np.uint8)


def _history_ranges():
    """Visible ranges for the 2-D path views: everything up to the time cursor, on every timeline
    (so the measured path is drawn up to where the run is)."""
    import rerun.blueprint as rrb

    return [rrb.VisibleTimeRange(tl, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()) for tl in ("time", "sample", "path_um")]


#: the series of ``M/position_mm/A``, in this order
POSITION_SERIES = ("desired", "command", "measured", "predicted")


def _shades(rgb, k: int) -> list[list[int]]:
    """``k`` shades of one color, from dark to light (the series of one method)."""
    c = np.asarray(rgb, dtype=float)
    return [np.clip(c * (0.55 + 0.9 * j / max(k - 1, 1)), 0, 255).astype(int).tolist() for j in range(k)]


#: matplotlib's C0..C3 (series colors of the HTML reports)
PALETTE = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40]]
#: series colors per method, as in the HTML report (conservative gray, physics-based red, DT-based blue)
METHOD_COLORS = {"conservative": [140, 140, 140], "physics": [214, 39, 40], "dt": [31, 119, 180], "oracle": [44, 160, 44]}


def _blueprint(methods):
    import rerun.blueprint as rrb

    import rerun as rr

    def series(name, sub):
        return rrb.TimeSeriesView(name=name, origin="/", contents=[f"/{m}/{sub}" for m in methods] + (["/limits/**"] if sub == "contour_mm" else []))

    def per_axis(name, sub, a, k=1):
        """One axis of the entities ``M/sub`` (``k`` series per axis, x first): the others hidden (they stay in the legend)."""
        show = rr.SeriesLines.from_fields(visible_series=[b == a for b in AXES for _ in range(k)])
        return rrb.TimeSeriesView(name=name, origin="/", contents=[f"/{m}/{sub}" for m in methods], overrides={f"/{m}/{sub}": show for m in methods})

    path_view = rrb.Spatial2DView(name="toolpath: desired and measured", origin="/", contents=["/path/**"] + [f"/{m}/path/**" for m in methods], time_ranges=_history_ranges())
    signals = rrb.Vertical(
        series("measured contour error (mm)", "contour_mm"),
        series("feed (mm/s)", "feed_mm_s"),
        rrb.Tabs(
            rrb.Horizontal(*(per_axis(f"tracking error {a} (mm)", "error_mm", a) for a in AXES), name="tracking error"),
            rrb.Horizontal(*(per_axis(f"axis acceleration {a} (mm/s²)", "accel_mm_s2", a) for a in AXES), name="axis acceleration"),
            rrb.Horizontal(*(per_axis(f"position {a} (mm)", "position_mm", a, len(POSITION_SERIES)) for a in AXES), name="positions"),
        ),
        rrb.Horizontal(*(per_axis(f"twin prediction error {a} (mm)", "prediction_error_mm", a) for a in AXES)),
        rrb.Horizontal(
            rrb.TimeSeriesView(name="twin health: innovation RMS (mm)", origin="/", contents=[f"/{m}/twin/innovation_rms_mm/**" for m in methods]),
            rrb.TimeSeriesView(name="twin health: log10 cond₁(P) (estimate)", origin="/", contents=[f"/{m}/twin/log10_cond_p/**" for m in methods]),
        ),
    )
    side = rrb.Vertical(
        path_view,
        rrb.TextLogView(name="events", origin="/", contents=[f"/{m}/events" for m in methods]),
        rrb.TextDocumentView(name="settings", origin="/settings"),
        row_shares=[3, 1, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(side, signals, column_shares=[2, 3]), collapse_panels=True)


def comparison_recording(cmp, *, ts: float, length_mm: float, recording_id: str = "feedrate_comparison", only=None) -> bytes:
    """The comparison as the bytes of an ``.rrd`` file (recording and blueprint; see the module doc).

    ``ts``: control period (s); ``length_mm``: the path's length (for the ``path_um`` timeline).
    ``only``: log only these methods' runs (the static data and the blueprint of all of them are in
    every part): parts of one recording (same ``recording_id``), which the viewer merges when they
    are opened together (``rerun part1.rrd part2.rrd ...``), for files of a bounded size.
    """
    import rerun as rr

    methods = [m for m in ("conservative", "physics", "dt", "oracle") if m in cmp.runs]
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "recording.rrd"
        rec.save(str(path), default_blueprint=_blueprint(methods))
        if cmp.path_points is not None:
            rec.log("path/desired", rr.LineStrips2D([cmp.path_points], colors=[[150, 150, 150]], radii=[0.05]), static=True)
        lines = [f"# {cmp.scenario}: " + " vs ".join(METHOD_LABELS[m] for m in methods), "", f"- tolerance: {cmp.tolerance_mm:g} mm",
                 f"- E_max: {cmp.limits.e_max_mm:g} mm", f"- V_max: {cmp.limits.v_max_mm_s:g} mm/s, A_max: {cmp.limits.a_max_mm_s2:g} mm/s²"]  # fmt: skip
        lines += [f"- {k}: {v}" for k, v in cmp.settings.items()]
        rec.log("settings", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
        t_end = max(cmp.runs[m].p.size * ts for m in methods) if methods else 0.0
        for m in [m for m in methods if only is None or m in only]:
            r = cmp.runs[m]
            n = r.p.size
            idx = [
                rr.TimeColumn("time", duration=(np.arange(n) * round(ts * 1e9)).astype("timedelta64[ns]")),  # exact ns, not float seconds
                rr.TimeColumn("sample", sequence=np.arange(n)),
                rr.TimeColumn("path_um", sequence=np.round(r.p * length_mm * 1e3).astype(np.int64)),
            ]

            def send(entity, values, _idx=idx, _m=m):
                _send_series(rec, entity, _idx, values, [METHOD_LABELS[_m]], colors=[METHOD_COLORS[_m]])

            rec.log(f"{m}/path/measured", rr.Points2D.from_fields(radii=[0.08]), static=True)
            rec.send_columns(f"{m}/path/measured", indexes=idx, columns=rr.Points2D.columns(positions=r.x_enc, colors=_contour_colors(r.contour_mm, cmp.tolerance_mm)))
            send(f"{m}/contour_mm", r.contour_mm)
            send(f"{m}/feed_mm_s", r.feed_mm_s(length_mm, ts))
            acc = r.axis_accel_mm_s2(ts)
            label = METHOD_LABELS[m]
            # x and y in one entity each (the index columns stored once: a file a third smaller)
            pos = np.column_stack([sig[:, i] for i in range(len(AXES)) for sig in (r.x_d, r.x_c, r.x_enc, r.x_pred)])
            names = [f"{label} {a} {k}" for a in AXES for k in POSITION_SERIES]
            _send_series(rec, f"{m}/position_mm", idx, pos, names, colors=_shades(METHOD_COLORS[m], len(POSITION_SERIES)) * len(AXES))
            axis_colors = _shades(METHOD_COLORS[m], 2)
            for entity, sig in (("error_mm", r.x_enc - r.x_d), ("prediction_error_mm", r.x_enc - r.x_pred), ("accel_mm_s2", acc)):
                _send_series(rec, f"{m}/{entity}", idx, sig, [f"{label} {a}" for a in AXES], colors=axis_colors)
            for a, hh in getattr(r, "twin_health", {}).items():  # after each window the twin learned from
                if len(hh):
                    t_w = (np.arange(1, len(hh) + 1) * (n / len(hh))).round().astype(np.int64)
                    w_idx = [rr.TimeColumn("time", duration=(t_w * round(ts * 1e9)).astype("timedelta64[ns]")), rr.TimeColumn("sample", sequence=t_w)]
                    for k, name in enumerate(("trace_p", "cond_p", "innovation_rms_mm")):
                        v = np.log10(np.maximum(hh[:, k], 1e-300)) if name == "cond_p" else hh[:, k]
                        entity = f"{m}/twin/{'log10_cond_p' if name == 'cond_p' else name}/{a}"
                        _send_series(rec, entity, w_idx, v, [a], colors=[PALETTE[AXES.index(a) % len(PALETTE)]])
            events = [(f["t_s"], f"fallback at p = {f['p']:.4f}: {f['reason']}", "WARN") for f in r.fallbacks]
            events += [(e["t_s"], f"plan exceeds the contour limit in prediction: {e['predicted_mm']:.4g} mm > {e['limit_mm']:.4g} mm", "INFO") for e in r.contour_exceeded]
            if r.message:
                events.append((n * ts, r.message, "ERROR"))
            if events:
                events.sort(key=lambda e: e[0])
                rec.send_columns(
                    f"{m}/events", indexes=[rr.TimeColumn("time", duration=[e[0] for e in events])],
                    columns=rr.TextLog.columns(text=[e[1] for e in events], level=[e[2] for e in events]),
                )  # fmt: skip
        for name, value in (("tolerance_mm", cmp.tolerance_mm), ("e_max_mm", cmp.limits.e_max_mm)):
            if np.isfinite(value):
                color = [255, 190, 0] if name == "tolerance_mm" else [170, 170, 170]
                _send_series(rec, f"limits/{name}", [rr.TimeColumn("time", duration=[0.0, t_end])], [value, value], [name.replace("_mm", " (mm)")], colors=[color])
        rec.flush()
        rec.disconnect()
        return path.read_bytes()


def _log_blueprint(has_desired: bool, has_accel: bool, axes):
    import rerun.blueprint as rrb

    def series(name, contents):
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents)

    rows = []
    if has_desired:
        rows.append(series("contour error from the desired path (mm)", ["/log/contour_mm"]))
        rows.append(series("tracking error, measured − desired (mm)", ["/log/error_mm"]))
    rows.append(series("feed (mm/s)", ["/log/feed_mm_s"]))
    rows.append(rrb.Horizontal(*(series(f"position {a} (mm)", [f"/log/position_mm/{a}"]) for a in axes)))
    if has_accel:
        rows.append(series("gantry acceleration (m/s²)", ["/log/accel_m_s2"]))
    side = rrb.Vertical(
        rrb.Spatial2DView(name="toolpath: desired and measured", origin="/", contents=["/log/path/**"], time_ranges=_history_ranges()),
        rrb.TextDocumentView(name="run", origin="/log/run"),
        row_shares=[3, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(side, rrb.Vertical(*rows), column_shares=[2, 3]), collapse_panels=True)


def _send_series(rec, entity: str, indexes, values, names, *, colors=None) -> None:
    """Columns (N, k) as one entity with ``k`` named series (the index columns stored once); colors
    default to matplotlib's C0, C1, ... as in the HTML reports."""
    import rerun as rr

    v = np.asarray(values, dtype=float).reshape(len(values), -1)
    rec.log(entity, rr.SeriesLines(names=list(names), colors=colors or PALETTE[: v.shape[1]]), static=True)
    rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=v.ravel()).partition(lengths=[v.shape[1]] * v.shape[0]))


def run_log_recording(run, out, *, clock=None, tolerance_mm: float = LIMITS.tolerance_mm) -> int:
    """Write a recorded run log (:class:`~workbench.ingest.schema.RunLog`) as an ``.rrd`` at
    ``out`` (a path; the caller makes it atomic) and return its size in bytes.

    Entities under ``log/`` (series of one entity share its index columns): ``path/desired``
    (static, if logged) and ``path/measured`` (encoder positions, colored by the contour error,
    red at ``tolerance_mm``); ``position_mm/A`` (series desired, command, measured);
    ``error_mm`` (series per axis, measured − desired) and ``contour_mm`` (the distance to the
    desired path near the same sample, :func:`~workbench.path.distance.lagged_path_distance`),
    if desired positions are logged; ``feed_mm_s`` (of the desired positions, else of the
    encoders); ``spindle_rpm``; ``accel_m_s2`` (series per axis, on the controller clock if
    ``clock``, a :class:`~workbench.ingest.clock.ClockEstimate`, is given, else on the device
    clock); ``run`` (static: metadata, source, warnings). Timelines ``time``, ``sample`` and
    ``path_um`` (the accelerometer: ``time`` only).
    """
    import rerun as rr

    axes = tuple(run.axes)
    n = run.t_s.size
    ts = run.ts
    has_desired = all(a in run.desired_mm and run.desired_mm[a].size == n for a in axes)
    ref = np.column_stack([(run.desired_mm if has_desired else run.encoder_mm)[a] for a in axes[:2]]) if len(axes) >= 2 else None
    rec = rr.RecordingStream(APP_ID, recording_id=f"log:{Path(run.source).name or 'run'}")
    path = Path(out)
    rec.save(str(path), default_blueprint=_log_blueprint(has_desired, run.has_accel, axes))
    doc = [f"# {Path(run.source).name or 'run'}", "", f"- format: {run.format}, {n} controller samples at {1 / ts:g} Hz ({run.duration_s:.1f} s)"]
    doc += [f"- {k}: {v}" for k, v in run.meta.to_strings().items()]
    doc += [f"- clock: {clock.summary()}" if clock is not None else "- clock: the accelerometer on its own (device) clock"] if run.has_accel else []
    doc += [f"- warning: {w}" for w in run.warnings]
    rec.log("log/run", rr.TextDocument("\n".join(doc), media_type=rr.MediaType.MARKDOWN), static=True)
    t0 = run.t_s[0] if n else 0.0
    step = np.linalg.norm(np.diff(ref, axis=0), axis=1) if ref is not None else np.zeros(max(n - 1, 0))
    arc_mm = np.concatenate([[0.0], np.cumsum(step)])
    idx = [
        rr.TimeColumn("time", duration=np.round((run.t_s - t0) * 1e9).astype("timedelta64[ns]")),
        rr.TimeColumn("sample", sequence=np.arange(n)),
        rr.TimeColumn("path_um", sequence=np.round(arc_mm * 1e3).astype(np.int64)),
    ]
    for a in axes:
        names = (["desired"] if has_desired else []) + ["command", "measured"]
        cols = ([run.desired_mm[a]] if has_desired else []) + [run.command_mm[a], run.encoder_mm[a]]
        _send_series(rec, f"log/position_mm/{a}", idx, np.column_stack(cols), names)
    if has_desired:
        _send_series(rec, "log/error_mm", idx, np.column_stack([run.encoder_mm[a] - run.desired_mm[a] for a in axes]), axes)
    _send_series(rec, "log/feed_mm_s", idx, np.concatenate([[0.0], step / ts]), ["feed"])
    if run.spindle_rpm is not None:
        _send_series(rec, "log/spindle_rpm", idx, run.spindle_rpm, ["spindle"])
    if ref is not None:
        enc = np.column_stack([run.encoder_mm[a] for a in axes[:2]])
        if has_desired:
            from workbench.path.distance import lagged_path_distance

            contour = lagged_path_distance(enc, ref)
            _send_series(rec, "log/contour_mm", idx, contour, ["contour error"])
            rec.log("log/path/desired", rr.LineStrips2D([ref], colors=[[150, 150, 150]], radii=[0.05]), static=True)
            colors = _contour_colors(contour, tolerance_mm)
        else:
            colors = np.full((n, 3), 120, dtype=np.uint8)
        rec.send_columns("log/path/measured", indexes=idx, columns=rr.Points2D.columns(positions=enc, colors=colors))
    if run.has_accel:
        t_dev = run.accel_t_dev_s
        t_acc = clock.controller_time(t_dev) if clock is not None else t_dev
        acc_idx = [rr.TimeColumn("time", duration=np.round((t_acc - t0) * 1e9).astype("timedelta64[ns]"))]
        have = [a for a in axes if a in run.accel_m_s2]
        _send_series(rec, "log/accel_m_s2", acc_idx, np.column_stack([run.accel_m_s2[a] for a in have]), have)
    rec.flush()
    rec.disconnect()
    return path.stat().st_size


def _spectrum_blueprint(channels, spec_channels):
    import rerun.blueprint as rrb

    psd_views = [rrb.BarChartView(name=f"PSD {c} (dB re 1 unit²/Hz) against frequency (Hz)", origin=f"/spectrum/psd/{c}") for c in channels]
    rows = [
        rrb.TimeSeriesView(name="signal", origin="/spectrum/signal"),
        rrb.Tabs(*psd_views, name="PSD"),
    ]
    if spec_channels:
        rows.append(
            rrb.Tabs(
                *(rrb.TensorView(name=f"spectrogram {c} (dB): frequency × time", origin=f"/spectrum/spectrogram/{c}", scalar_mapping=rrb.TensorScalarMapping(colormap="viridis")) for c in spec_channels),
                name="spectrogram",
            )
        )
    side = rrb.Vertical(rrb.TextDocumentView(name="peaks and notes", origin="/spectrum/peaks"))
    return rrb.Blueprint(rrb.Horizontal(side, rrb.Vertical(*rows, row_shares=[1, 1, 1][: len(rows)]), column_shares=[1, 3]), collapse_panels=True)


def spectrum_recording(out_path, *, t_s, values, psd, peaks=(), spectrogram=None, notes=(), unit: str = "mm/s²", recording_id: str = "spectrum") -> int:
    """Write a spectrum analysis (:mod:`workbench.identify.spectrum`) as an ``.rrd`` at ``out_path``
    (a path; the caller makes it atomic) and return its size in bytes.

    ``t_s`` (N,) s and ``values`` ``{channel: (N,)}`` (``unit``): the signal, as ``spectrum/signal``
    (one series per channel, timeline ``time`` from the first sample, ``send_columns``);
    ``psd`` (:class:`~workbench.identify.spectrum.Psd`): ``spectrum/psd/C`` (static bar charts, x =
    ``f_hz``, y = 10·log10 PSD in dB re 1 unit²/Hz); ``spectrogram``
    (:class:`~workbench.identify.spectrum.Spectrogram`, optional): ``spectrum/spectrogram/C``
    (static tensors (F, T) in dB, dimensions ``frequency`` and ``time``, the highest frequency in
    the first row so that it is drawn on top; colors span the top 80 dB); ``peaks`` and ``notes``:
    ``spectrum/peaks`` (static markdown, with the spectrogram's axes).
    """
    import math

    import rerun as rr

    t = np.asarray(t_s, dtype=float)
    chans = list(values)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    path = Path(out_path)
    spec_channels = list(spectrogram.power_db) if spectrogram is not None else []
    rec.save(str(path), default_blueprint=_spectrum_blueprint(list(psd.psd), spec_channels))
    idx = [rr.TimeColumn("time", duration=np.round((t - t[0]) * 1e9).astype("timedelta64[ns]"))]
    _send_series(rec, "spectrum/signal", idx, np.column_stack([np.asarray(values[c], dtype=float) for c in chans]), [f"{c} ({unit})" for c in chans], colors=[PALETTE[i % len(PALETTE)] for i in range(len(chans))])
    for i, (c, p) in enumerate(psd.psd.items()):
        db = 10 * np.log10(np.maximum(np.asarray(p, dtype=float), 1e-30))
        rec.log(f"spectrum/psd/{c}", rr.BarChart(db, abscissa=np.asarray(psd.f_hz, dtype=float), color=PALETTE[i % len(PALETTE)]), static=True)
    if spectrogram is not None:
        for c, s in spectrogram.power_db.items():
            top = float(np.max(s))
            rec.log(f"spectrum/spectrogram/{c}", rr.Tensor(np.asarray(s[::-1], dtype=np.float32), dim_names=["frequency", "time"], value_range=(top - 80.0, top)), static=True)
    doc = [f"# spectrum ({recording_id})", "", f"- {t.size} samples over {t[-1] - t[0]:.3g} s; PSD: {psd.window} window, {psd.segment_n} samples per segment ({psd.df_hz:.4g} Hz bins), band {psd.band_hz[0]:.4g} to {psd.band_hz[1]:.4g} Hz", ""]
    if peaks:
        doc += ["| channel | f (Hz) | ζ | PSD at peak (unit²/Hz) | prominence (dB) |", "|---|---|---|---|---|"]
        doc += [f"| {p.channel} | {p.f_hz:.2f} | {p.damping_ratio:.3f} | {p.amplitude:.3g} | {p.prominence_db:.1f} |" if math.isfinite(p.damping_ratio) else f"| {p.channel} | {p.f_hz:.2f} | - | {p.amplitude:.3g} | {p.prominence_db:.1f} |" for p in peaks]
        doc += ["", f"method: {peaks[0].method}", ""]
    if spectrogram is not None:
        sg = spectrogram
        doc += [f"- spectrogram: rows {sg.f_hz[-1]:.4g} Hz (top) to {sg.f_hz[0]:.4g} Hz, columns {sg.t_s[0]:.3g} s to {sg.t_s[-1]:.4g} s, {sg.segment_n} samples per segment", ""]
    doc += [f"- {n}" for n in notes]
    rec.log("spectrum/peaks", rr.TextDocument("\n".join(doc), media_type=rr.MediaType.MARKDOWN), static=True)
    rec.flush()
    rec.disconnect()
    return path.stat().st_size


def spectrum_analysis_recording(a, out_path, *, recording_id: str = "spectrum") -> int:
    """:func:`spectrum_recording` of a :class:`~workbench.identify.real_logs.SpectrumAnalysis` of a time series."""
    return spectrum_recording(out_path, t_s=a.t_s, values=a.values, psd=a.welch, peaks=a.peaks, spectrogram=a.spectrogram, notes=a.notes, unit=a.signal_unit, recording_id=recording_id)


def rrd_bytes(write) -> bytes:
    """The bytes of the recording that ``write(path)`` saves, through a temporary file (for outputs
    written with others, atomically, by the caller)."""
    import os
    import tempfile

    fd, name = tempfile.mkstemp(suffix=".rrd")
    os.close(fd)
    try:
        write(name)
        return Path(name).read_bytes()
    finally:
        os.unlink(name)

"""Rerun recordings (``.rrd``): every ``rerun`` call of the workbench lives in this module.

:func:`comparison_recording` turns a feedrate comparison (:class:`~workbench.feedrate.compare.Comparison`:
conservative, physics-based and DT-based runs) into one recording, each method under its own
entity path, with a blueprint that shows the methods side by side on the same axes:

- ``path/desired`` (static): the toolpath, mm; ``settings`` (static): the comparison's settings;
  ``limits/tolerance_mm``, ``limits/e_max_mm``: the contour limits as lines;
- per method ``M``: ``M/path/measured`` (encoder positions, colored by the measured contour error,
  green at 0 to red at the tolerance), ``M/contour_mm``, ``M/feed_mm_s``, and per axis ``A``:
  ``M/position_mm/A/{desired,command,measured,predicted}``, ``M/error_mm/A`` (measured −
  desired), ``M/prediction_error_mm/A`` (measured − predicted), ``M/accel_mm_s2/A`` (desired);
  ``M/events``: fallbacks and windows whose plan exceeds E_max in prediction, as text logs.

Signals are sent with ``send_columns`` on three timelines: ``time`` (s, from the run's start),
``sample`` (controller samples) and ``path_um`` (arc length along the path in µm — Rerun
sequences are integers — so that runs of different speeds line up at the same place).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

APP_ID = "feedrate_twin"
METHOD_LABELS = {"conservative": "conservative", "physics": "physics-based", "dt": "DT-based"}
AXES = ("x", "y")


def _contour_colors(contour_mm: np.ndarray, tolerance_mm: float) -> np.ndarray:
    """RGB (N, 3) uint8: green at 0, yellow at half the tolerance, red at and over it."""
    f = np.clip(contour_mm / max(tolerance_mm, 1e-12), 0.0, 1.0)
    r = np.clip(2 * f, 0, 1)
    g = np.clip(2 * (1 - f), 0, 1)
    return (np.column_stack([r, g, np.zeros_like(f)]) * 230).astype(np.uint8)


def _blueprint(methods):
    import rerun.blueprint as rrb

    def series(name, sub):
        return rrb.TimeSeriesView(name=name, origin="/", contents=[f"/{m}/{sub}" for m in methods] + (["/limits/**"] if sub == "contour_mm" else []))

    path_view = rrb.Spatial2DView(name="toolpath: desired and measured", origin="/", contents=["/path/**"] + [f"/{m}/path/**" for m in methods])
    signals = rrb.Vertical(
        series("measured contour error (mm)", "contour_mm"),
        series("feed (mm/s)", "feed_mm_s"),
        rrb.Horizontal(*(series(f"tracking error {a} (mm)", f"error_mm/{a}") for a in AXES)),
        rrb.Horizontal(*(series(f"twin prediction error {a} (mm)", f"prediction_error_mm/{a}") for a in AXES)),
    )
    side = rrb.Vertical(
        path_view,
        rrb.TextLogView(name="events", origin="/", contents=[f"/{m}/events" for m in methods]),
        rrb.TextDocumentView(name="settings", origin="/settings"),
        row_shares=[3, 1, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(side, signals, column_shares=[2, 3]), collapse_panels=True)


def comparison_recording(cmp, *, ts: float, length_mm: float, recording_id: str = "feedrate_comparison") -> bytes:
    """The comparison as the bytes of an ``.rrd`` file (recording and blueprint; see the module doc).

    ``ts``: control period (s); ``length_mm``: the path's length (for the ``path_um`` timeline).
    """
    import rerun as rr

    methods = [m for m in ("conservative", "physics", "dt") if m in cmp.runs]
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "recording.rrd"
        rec.save(str(path), default_blueprint=_blueprint(methods))
        if cmp.path_points is not None:
            rec.log("path/desired", rr.LineStrips2D([cmp.path_points], colors=[[150, 150, 150]], radii=[0.05]), static=True)
        lines = [f"# {cmp.scenario}: conservative vs physics-based vs DT-based", "", f"- tolerance: {cmp.tolerance_mm:g} mm",
                 f"- E_max: {cmp.limits.e_max_mm:g} mm", f"- V_max: {cmp.limits.v_max_mm_s:g} mm/s, A_max: {cmp.limits.a_max_mm_s2:g} mm/s²"]  # fmt: skip
        lines += [f"- {k}: {v}" for k, v in cmp.settings.items()]
        rec.log("settings", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
        t_end = 0.0
        for m in methods:
            r = cmp.runs[m]
            n = r.p.size
            t_end = max(t_end, n * ts)
            idx = [
                rr.TimeColumn("time", duration=(np.arange(n) * round(ts * 1e9)).astype("timedelta64[ns]")),  # exact ns, not float seconds
                rr.TimeColumn("sample", sequence=np.arange(n)),
                rr.TimeColumn("path_um", sequence=np.round(r.p * length_mm * 1e3).astype(np.int64)),
            ]

            def send(entity, values, _idx=idx):
                rec.send_columns(entity, indexes=_idx, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))

            rec.send_columns(
                f"{m}/path/measured", indexes=idx,
                columns=rr.Points2D.columns(positions=r.x_enc, colors=_contour_colors(r.contour_mm, cmp.tolerance_mm), radii=np.full(n, 0.08)),
            )  # fmt: skip
            send(f"{m}/contour_mm", r.contour_mm)
            send(f"{m}/feed_mm_s", np.concatenate([[0.0], np.diff(r.p)]) * length_mm / ts)
            acc = np.vstack([np.zeros((1, 2)), np.diff(r.x_d, 2, axis=0) / ts**2, np.zeros((1, 2))])
            for i, a in enumerate(AXES):
                for name, sig in (("desired", r.x_d), ("command", r.x_c), ("measured", r.x_enc), ("predicted", r.x_pred)):
                    send(f"{m}/position_mm/{a}/{name}", sig[:, i])
                send(f"{m}/error_mm/{a}", r.x_enc[:, i] - r.x_d[:, i])
                send(f"{m}/prediction_error_mm/{a}", r.x_enc[:, i] - r.x_pred[:, i])
                send(f"{m}/accel_mm_s2/{a}", acc[:, i])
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
                rec.send_columns(f"limits/{name}", indexes=[rr.TimeColumn("time", duration=[0.0, t_end])], columns=rr.Scalars.columns(scalars=[value, value]))
        rec.flush()
        rec.disconnect()
        return path.read_bytes()

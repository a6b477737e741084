"""What the workbench makes of a log another tool wrote (issue 36): its inspection, its spectrum
and peaks, its FRF and modes, its servo tracking, as plain JSON-able documents.

The readers and profiles are :mod:`workbench.ingest.foreign`; the methods are
:mod:`~workbench.identify.spectrum`, :mod:`~workbench.identify.impact`,
:mod:`~workbench.identify.modal` and :mod:`~workbench.identify.servo_trace`. This module chooses,
for a :class:`~workbench.ingest.foreign.ForeignLog`, what applies (a servo trace has tracking, a
raw accelerometer log a quantization step and gravity, a PSD table goes straight to the peaks, an
impact test and an FRF table to the modal fit) and puts the results in the shape that
``workbench inspect --json``, ``spectrum --json``, ``modal --json``, the pipeline steps and the
report share. Numbers that are NaN are written as None (JSON null).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from workbench.errors import IdentificationError, LogDataError, LogSchemaError
from workbench.ingest.foreign import Channel, ForeignLog


def _num(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _stats(v: np.ndarray) -> dict:
    if np.iscomplexobj(v):
        m = np.abs(v)
        return {"abs_min": _num(m.min()), "abs_max": _num(m.max())}
    return {"min": _num(v.min()), "max": _num(v.max()), "mean": _num(v.mean()), "rms": _num(np.sqrt(np.mean(v * v)))}


# ----------------------------------------------------------------------------------------------
def sampling_doc(log: ForeignLog) -> dict | None:
    s = log.sampling
    if s is None:
        return None
    return {
        "samples": s.samples, "rate_hz": _num(s.rate_hz), "period_s": _num(s.period_s), "jitter_rms": _num(s.jitter_rms),
        "min_step_s": _num(s.min_step_s), "max_step_s": _num(s.max_step_s), "duration_s": _num(s.duration_s),
        "t_first_s": _num(s.t_first_s), "t_last_s": _num(s.t_last_s),
        "gaps": [{"index": i, "t_s": t, "length_s": d} for i, t, d in s.gaps], "declared": s.declared,
    }  # fmt: skip


def servo_doc(log: ForeignLog) -> dict | None:
    """Tracking, lag, contour error and feed of a servo trace (None if the log is not one).

    ``servo[axis]``: ``tracking_rms_mm``, ``tracking_max_mm``, ``lag_s`` (``xcorr``: the
    cross-correlation's lag; ``first_order``: the time constant of a fitted first-order lag),
    and the rest of :func:`~workbench.identify.servo_trace.trace_summary`'s per-axis numbers;
    ``contour``: the actual XY path's distance to the commanded one; ``feed``: measured feed
    against the programmed feed."""
    from workbench.identify.servo_trace import trace_summary

    axes = log.position_axes()
    if not axes:
        return None
    t = log.index - log.index[0]
    cmd = {a: log.position(a, "command") for a in axes}
    act = {a: log.position(a, "measurement") for a in axes}
    feed = next((c.values for c in log.by_role("programmed", "velocity").values()), None)
    xy = tuple(a for a in ("x", "y") if a in axes)
    summary = trace_summary(t, cmd, act, programmed_feed_mm_s=feed if len(xy) == 2 else None, xy_axes=xy if len(xy) == 2 else ("x", "y"), z_axis="z" if "z" in axes else None)
    servo = {}
    for a, d in summary["axes"].items():
        servo[a] = {"tracking_rms_mm": d["tracking_rms_mm"], "tracking_max_mm": d["tracking_max_mm"],
                    "lag_s": {"xcorr": d["lag_xcorr_s"], "first_order": d["lag_first_order_tau_s"]},
                    **{k: v for k, v in d.items() if k not in ("tracking_rms_mm", "tracking_max_mm", "lag_xcorr_s", "lag_first_order_tau_s")}}  # fmt: skip
    out = {"servo": servo, "period_s": summary["period_s"], "duration_s": summary["duration_s"], "n_breaks": summary.get("n_breaks")}
    if "contour" in summary:
        out["contour"] = summary["contour"]
    if "feed" in summary:
        out["feed"] = summary["feed"]
    return out


def accel_doc(log: ForeignLog) -> dict | None:
    """Quantization step per accelerometer channel and the gravity/orientation offset of a raw
    accelerometer recording (None without accelerations)."""
    from workbench.identify.spectrum import gravity_offset, quantization_step

    acc = {c.axis or n: c for n, c in log.by_role("measurement", "acceleration").items() if log.kind == "timeseries"}
    if not acc or log.position_axes():  # a servo trace's accelerations are the controller's, not a sensor's
        return None
    q = {}
    for a, c in acc.items():
        try:
            q[c.name] = _num(quantization_step(c.values))
        except Exception:  # noqa: BLE001 - a constant or ungridded channel has no step: reported as None
            q[c.name] = None
    doc = {"unit": "m/s^2", "quantization_step": q}
    if len(acc) >= 2 and abs(np.mean(np.linalg.norm([c.values.mean() for c in acc.values()]))) > 1.0:  # gravity seen (> 1 m/s²): not on two horizontal axes
        g = gravity_offset({a: c.values for a, c in acc.items()})
        doc["gravity"] = {"mean": {k: _num(v) for k, v in g.mean.items()}, "magnitude": _num(g.magnitude),
                          "angle_deg": {k: _num(v) for k, v in g.angle_deg.items()}, "tilt_deg": _num(g.tilt_deg), "down": g.down}  # fmt: skip
    return doc


def inspect_doc(log: ForeignLog, *, analyse: bool = True) -> dict:
    """The ``inspect --json`` document of a foreign log."""
    p = log.profile
    doc = {
        "file": log.source,
        "format": f"profile:{p.name}",
        "bytes": log.bytes,
        "sha256": {Path(log.source).name: log.sha256},
        "profile": {"name": p.name, "description": p.description, "origin": p.origin, "sha256": p.sha256, "chosen": log.detected},
        "kind": log.kind,
        "rows": log.rows,
        "index": {"name": "t_s" if log.kind == "timeseries" else "f_hz", "column": p.index_column, "unit": p.index_unit,
                  "period_s": p.period_s, "first": _num(log.index[0]), "last": _num(log.index[-1])},  # fmt: skip
        "sampling": sampling_doc(log),
        "channels": {n: {"kind": c.kind, "unit": c.unit, "declared_unit": c.declared_unit, "role": c.role, "axis": c.axis, "columns": list(c.columns), **_stats(c.values)}
                     for n, c in log.channels.items()},  # fmt: skip
        "kept": {n: ({"type": "number", **_stats(v)} if v.dtype.kind == "f" else {"type": "text", "distinct": int(len(set(v.tolist()))), "first": str(v[0]) if len(v) else None})
                 for n, v in log.kept.items()},  # fmt: skip
        "warnings": list(log.warnings),
    }
    cmd = {c.axis for c in log.by_role("command", "length").values()}
    meas = {c.axis for c in log.by_role("measurement", "length").values()}
    for a in sorted((cmd ^ meas) - {None}):
        has, lacks = ("a commanded", "measured") if a in cmd else ("a measured", "commanded")
        doc["warnings"].append(f"axis {a}: {has} position but no {lacks} one (no column the profile maps to it): no tracking or lag for it" + (", and no contour error" if a in ("x", "y") else ""))
    if analyse:
        servo = servo_doc(log)
        if servo is not None:
            doc.update(servo)
        acc = accel_doc(log)
        if acc is not None:
            doc["accelerometer"] = acc
    return doc


def inspect_text(doc: dict) -> list[str]:
    """The lines ``workbench inspect`` prints for a foreign log's :func:`inspect_doc`."""
    p = doc["profile"]
    out = [f"{doc['file']}: {doc['kind']} table read with profile {p['name']} ({p['origin']}; {p['chosen']}), {doc['bytes'] / 1e6:.2f} MB, sha256 {next(iter(doc['sha256'].values()))[:12]}"]
    if p["description"]:
        out.append(f"  profile: {p['description']}")
    s = doc["sampling"]
    if s is not None:
        if s["declared"]:
            out.append(f"  sampling: declared by the profile, not measured (the file has no time column): {s['samples']} rows every {s['period_s'] * 1e3:g} ms, {s['duration_s']:.6g} s")
        else:
            gaps = "no gaps" if not s["gaps"] else f"{len(s['gaps'])} gap{'s' if len(s['gaps']) > 1 else ''}, longest {max(g['length_s'] for g in s['gaps']) * 1e3:.4g} ms"
            out.append(f"  sampling (measured): {s['samples']} samples at {s['rate_hz']:.6g} Hz mean, median step {s['period_s'] * 1e3:.6g} ms, "
                       f"jitter {s['jitter_rms'] * 100:.3g} % RMS (steps {s['min_step_s'] * 1e3:.6g} .. {s['max_step_s'] * 1e3:.6g} ms), {s['duration_s']:.6g} s; {gaps}")  # fmt: skip
    else:
        ix = doc["index"]
        out.append(f"  {doc['rows']} rows, {ix['first']:g} .. {ix['last']:g} Hz")
    out.append("  channels:")
    for n, c in doc["channels"].items():
        conv = f" (declared {c['declared_unit']})" if c["declared_unit"] != c["unit"] else ""
        where = f" axis {c['axis']}" if c["axis"] else ""
        vals = f"min {c['min']:.6g}  max {c['max']:.6g}  rms {c['rms']:.6g}" if "min" in c and c["min"] is not None else f"|.| {c.get('abs_min', 0):.4g} .. {c.get('abs_max', 0):.4g}"
        out.append(f"    {n:<16} {c['role']:<11} {c['kind']}{where} [{c['unit']}]{conv}  <- {', '.join(c['columns'])}  {vals}")
    if doc["kept"]:
        text = [n for n, k in doc["kept"].items() if k["type"] == "text"]
        out.append(f"  kept, not mapped ({len(doc['kept'])}): {', '.join(doc['kept'])}" + (f" (text: {', '.join(text)})" if text else ""))
    for a, d in doc.get("servo", {}).items():
        lag = d["lag_s"]
        out.append(f"  servo {a}: tracking rms {_f(d['tracking_rms_mm'])} mm, max {_f(d['tracking_max_mm'])} mm; lag {_f(lag['xcorr'], 's')} (cross-correlation), "
                   f"{_f(lag['first_order'], 's')} (first-order fit); positions known to {_f(d.get('position_quantum_mm'))} mm")  # fmt: skip
    if "contour" in doc:
        c = doc["contour"]
        if "error" in c:
            out.append(f"  contour error: not computed: {c['error']}")
        else:
            out.append(f"  contour error (actual XY against the commanded path): rms {_f(c['rms_mm'])} mm, p99 {_f(c['p99_mm'])} mm, max {_f(c['max_mm'])} mm at t = {_f(c['max_t_s'], 's')}")
    if "feed" in doc:
        fd = doc["feed"]
        segs = [g for g in fd["segments"] if g["ratio"] is not None]
        out.append(f"  feed: measured / programmed, median {_f(fd['ratio_median'])} over {len(segs)} segment{'s' if len(segs) != 1 else ''} of constant programmed feed"
                   + "".join(f"; {g['programmed_mm_s']:g} mm/s -> {_f(g['measured_median_mm_s'])}" for g in segs[:4]))  # fmt: skip
    acc = doc.get("accelerometer")
    if acc:
        q = ", ".join(f"{k} {v * 1e3:.4g} mm/s²" if v is not None else f"{k}: none found (not on a grid)" for k, v in acc["quantization_step"].items())
        out.append(f"  accelerometer quantization step: {q}")
        g = acc.get("gravity")
        if g:
            out.append(f"  gravity: |g| {g['magnitude']:.4g} m/s², pointing {g['down']} (tilt {g['tilt_deg']:.3g}° from that axis): a static offset, removed per segment by the spectrum")
    for w in doc["warnings"]:
        out.append(f"  warning: {w}")
    return out


def _f(v, unit: str = "") -> str:
    if v is None:
        return "-"
    s = f"{v:.4g}"
    return f"{s} {unit}" if unit else s


# ----------------------------------------------------------------------------------------------
@dataclass
class SpectrumAnalysis:
    """A log's spectrum: the PSD (computed here, or read from a PSD table), its peaks, notes."""

    source: str
    kind: str  # timeseries | psd
    unit: str  # of the PSD
    f_hz: np.ndarray
    psd: dict[str, np.ndarray]
    peaks: list
    notes: list[str]
    rate_hz: float | None = None
    sampling: dict | None = None
    accelerometer: dict | None = None
    settings: dict = field(default_factory=dict)
    t_s: np.ndarray | None = None  # the time series (timeseries only), for the viewer
    values: dict[str, np.ndarray] | None = None
    spectrogram: object = None
    welch: object = None  # the :class:`~workbench.identify.spectrum.Psd` computed (timeseries only)

    @property
    def signal_unit(self) -> str:
        """The unit of the signal whose PSD this is (``m/s^2`` for ``(m/s^2)^2/Hz``)."""
        return self.unit.split(")")[0].lstrip("(")

    def doc(self) -> dict:
        return {
            "file": self.source, "kind": self.kind, "psd_unit": self.unit, "rate_hz": _num(self.rate_hz),
            "peaks": [{"channel": p.channel, "f_hz": _num(p.f_hz), "damping_ratio": _num(p.damping_ratio), "amplitude": _num(p.amplitude),
                       "prominence_db": _num(p.prominence_db), "half_power_hz": [_num(h) for h in p.half_power_hz], "method": p.method} for p in self.peaks],
            "notes": self.notes, "sampling": self.sampling, "accelerometer": self.accelerometer, "settings": self.settings,
            "band_hz": [_num(self.f_hz[0]), _num(self.f_hz[-1])] if self.f_hz.size else None,
        }  # fmt: skip


def _pick(chans: dict[str, Channel], channel: str | None, what: str, source: str) -> dict[str, Channel]:
    if channel is None:
        return chans
    if channel not in chans:
        raise LogSchemaError(f"{source}: --channel {channel}: no such {what} channel (channels: {', '.join(chans) or 'none'})")
    return {channel: chans[channel]}


def analyse_spectrum(log: ForeignLog, *, channel: str | None = None, band_hz: tuple[float, float] | None = None, segment_s: float | None = None, max_peaks: int = 5, with_spectrogram: bool = False, accelerometer: dict | None = None) -> SpectrumAnalysis:
    """Welch PSD and peaks of a time series' measured accelerations (or ``channel``, any numeric
    channel), or the peaks of a PSD table's spectra directly. ``accelerometer``: the log's
    :func:`accel_doc`, where the caller has it already (its quantization step costs a sort)."""
    from workbench.identify import spectrum as sp

    if log.kind == "frf":
        raise LogSchemaError(f"{log.source}: an FRF table, not a signal: its resonances come from `workbench modal {Path(log.source).name}`")
    if log.kind == "psd":
        chans = _pick(log.by_role("spectrum"), channel, "spectrum", log.source)
        if not chans:
            raise LogSchemaError(f"{log.source}: profile {log.profile.name} maps no spectrum channel")
        psd = {n: c.values for n, c in chans.items()}
        f = log.index
        if band_hz is not None:
            keep = (f >= band_hz[0]) & (f <= band_hz[1])
            if keep.sum() < 3:
                raise LogSchemaError(f"{log.source}: --band-hz {band_hz[0]:g},{band_hz[1]:g}: fewer than 3 bins of the table ({f[0]:g} .. {f[-1]:g} Hz) inside")
            f, psd = f[keep], {n: v[keep] for n, v in psd.items()}
        peaks = sp.find_peaks(f, psd, max_peaks=max_peaks)
        unit = next(iter(chans.values())).unit
        notes = [f"a PSD computed by another tool ({log.profile.name}): its peaks are read from its {f.size} bins ({f[0]:g} .. {f[-1]:g} Hz, about {np.median(np.diff(f)):.4g} Hz apart); "
                 "a damping ratio needs the half-power band resolved by those bins (None where it is not)."]  # fmt: skip
        return SpectrumAnalysis(log.source, "psd", unit, f, psd, peaks, notes, settings={"channels": list(psd), "band_hz": band_hz, "max_peaks": max_peaks})
    chans = log.by_role("measurement", "acceleration") if channel is None else _pick({n: c for n, c in log.channels.items() if not np.iscomplexobj(c.values)}, channel, "numeric", log.source)
    if not chans:
        raise LogSchemaError(f"{log.source}: no measured acceleration to analyse: pass --channel (channels: {', '.join(log.channels)})")
    units = {c.unit for c in chans.values()}
    if len(units) > 1:
        raise LogSchemaError(f"{log.source}: channels of different units ({', '.join(sorted(units))}): pass --channel")
    s = log.sampling
    # the mean rate, or the median step's where gaps would pull the mean down
    rate = 1.0 / s.period_s if s.gaps else s.rate_hz
    values = {n: c.values for n, c in chans.items()}
    try:
        psd = sp.welch_psd(values, rate_hz=rate, band_hz=band_hz, segment_s=segment_s)
    except (LogSchemaError, LogDataError) as exc:
        raise type(exc)(f"{log.source}: {exc}") from None
    if channel is None and len(values) >= 2:
        # the sum of the axes' PSDs: the total vibration, as Klipper's psd_xyz (what its shaper search
        # weighs); its peak is the dominant one whichever axis carries the resonance
        total = "accel_" + "".join(c.axis or "" for c in chans.values()) if all(c.axis for c in chans.values()) else "sum"
        psd = replace(psd, psd={**psd.psd, total: np.sum(list(psd.psd.values()), axis=0)})
    peaks = sp.find_peaks(psd.f_hz, psd.psd, max_peaks=max_peaks)
    notes = sp.notes(rate, psd)
    if s.declared:
        notes.insert(1, f"rate {rate:.6g} Hz declared by the profile ({log.profile.name}: the file has no time column), not measured.")
    elif s.jitter_rms > 0:
        notes.insert(1, f"time stamps: mean rate {rate:.6g} Hz measured from the file ({s.samples} stamps), jitter {s.jitter_rms * 100:.2g} % RMS; "
                        "the samples are taken as uniform at that rate, as Klipper does: the jitter is in the stamps (a sensor on its own clock stamped by a host, or stamps printed with few digits), not in the sampling.")  # fmt: skip
    if s.gaps:
        notes.insert(1, f"{len(s.gaps)} gap(s) in the time stamps (longest {max(g[2] for g in s.gaps) * 1e3:.4g} ms): the rate is the median step's, {rate:.6g} Hz (the mean, {s.rate_hz:.6g} Hz, counts the gaps); the PSD spans them as if uniform: cut the log at a gap for a clean spectrum.")
    spec = sp.spectrogram(values, rate_hz=rate, band_hz=band_hz) if with_spectrogram else None
    unit = next(iter(chans.values())).unit
    return SpectrumAnalysis(
        log.source, "timeseries", f"({unit})^2/Hz", psd.f_hz, psd.psd, peaks, notes, rate_hz=rate, sampling=sampling_doc(log),
        accelerometer=accelerometer if accelerometer is not None else accel_doc(log), settings={"channels": list(values), "band_hz": list(psd.band_hz), "segment_s": psd.segment_s, "window": psd.window,
                                                "n_segments": psd.n_segments, "max_peaks": max_peaks},
        t_s=log.index - log.index[0], values=values, spectrogram=spec, welch=psd,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------
@dataclass
class ModalAnalysis:
    """The FRF a log gives (measured here, or read from an FRF table) and its modal fits."""

    source: str
    what: str  # "frf table", "impact test", "servo trace <axis>"
    kind: str  # receptance | mobility | accelerance | y/u
    unit: str
    f_hz: np.ndarray
    h: np.ndarray
    coherence: np.ndarray | None
    fit: object  # ModalFit (LSCF)
    peaks: list  # peak-picking modes
    notes: list[str]
    hits: list = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    discrete: object = None  # control.TransferFunction at the controller period, where one applies

    def doc(self) -> dict:
        def mode(m):
            r = m.residue
            return {"f_hz": _num(m.f_hz), "damping_ratio": _num(m.damping_ratio),
                    "residue": None if not np.isfinite(r) else {"re": _num(r.real), "im": _num(r.imag)}, "orders_stable": m.orders_stable}  # fmt: skip

        out = {
            "file": self.source, "what": self.what, "frf_kind": self.kind, "frf_unit": self.unit, "residue_unit": f"{self.unit}·rad/s" if self.kind in ("receptance", "y/u") else "m/N·rad/s (the receptance's)",
            "band_hz": [_num(self.fit.band_hz[0]), _num(self.fit.band_hz[1])], "method": "LSCF poles (stabilization diagram), LSFD residues, continuous time",
            "modes": [mode(m) for m in self.fit.modes], "peak_picking": [mode(m) for m in self.peaks], "fit_error": _num(self.fit.fit_error),
            "exp_decay_1_s": _num(self.fit.exp_decay_1_s), "notes": self.notes, "settings": self.settings,
            "hits": [{"t_s": h["t_s"], "peak_n": h["peak_n"], "duration_ms": h["duration_ms"], "double": h["double"]} for h in self.hits],
        }  # fmt: skip
        if self.discrete is not None:
            g = self.discrete
            out["discrete"] = {"ts_s": _num(g.dt), "num": [_num(v) for v in np.ravel(g.num[0][0])], "den": [_num(v) for v in np.ravel(g.den[0][0])]}
        return out


def table_snr_db(h: np.ndarray, *, smooth_share: float = 0.02) -> np.ndarray:
    """(F,) dB: an exported FRF's level over its noise, for a table that carries no coherence.

    The noise is read from the bin-to-bin roughness: the second difference of complex white noise
    (σ per part) has parts of variance 6σ², so its modulus is Rayleigh with median
    1.1774·√6·σ, while a resonance spanning many bins (half-power band 2ζf ≫ the bin) has a second
    difference far below its level (-60 dB at 70 bins). The median over ``smooth_share`` of the grid
    makes the estimate robust to the few bins where a sharp feature does show;
    ``impact.usable_band_hz`` then applies the impact test's 20 dB rule to ``|h|`` over it."""
    from scipy.ndimage import median_filter

    h = np.asarray(h)
    d2 = np.zeros(h.shape, dtype=complex)
    d2[1:-1] = h[2:] - 2 * h[1:-1] + h[:-2]
    d2[0], d2[-1] = d2[1], d2[-2]
    w = max(5, int(smooth_share * h.size) | 1)
    noise = median_filter(np.abs(d2), size=w, mode="nearest") * math.sqrt(2) / (1.1774 * math.sqrt(6))  # |noise| of both parts
    return 20 * np.log10(np.maximum(np.abs(h), 1e-300) / np.maximum(noise, 1e-300))


def analyse_modal(log: ForeignLog, *, band_hz: tuple[float, float] | None = None, n_modes: int | None = None, output: str = "receptance", axis: str | None = None) -> list[ModalAnalysis]:
    """Modal fits of what the log measures: an FRF table directly; an impact test (an ``input``
    force and a measured acceleration) through hit detection, windows and H1; a servo trace's
    command -> actual position per axis (Welch H1), with the discrete model at its period."""
    from workbench.identify import impact as im
    from workbench.identify.modal import discrete_model, fit_modes, peak_picking

    if log.kind == "frf":
        out = []
        for n, c in log.by_role("frf").items():
            notes = [f"an FRF exported by another tool, {log.rows} bins of {np.median(np.diff(log.index)):.4g} Hz."]
            band = band_hz
            if band is None:
                band = im.usable_band_hz(log.index, table_snr_db(c.values))
                notes.append(f"band {band[0]:.4g} .. {band[1]:.4g} Hz chosen where the FRF stands 20 dB above its bin-to-bin noise, the rule of the impact test (pass --band-hz to choose).")
            fit = fit_modes(log.index, c.values, band_hz=band, n_modes=n_modes, kind=c.kind)
            pk = peak_picking(log.index, c.values, band_hz=fit.band_hz)
            out.append(ModalAnalysis(log.source, f"frf table ({n})", c.kind, c.unit, log.index, c.values, None, fit, pk, notes, settings={"band_hz": list(band), "n_modes": n_modes}))  # fmt: skip
        if not out:
            raise LogSchemaError(f"{log.source}: profile {log.profile.name} maps no FRF channel")
        return out
    if log.kind != "timeseries":
        raise LogSchemaError(f"{log.source}: a {log.kind} table has no input/output pair: use `workbench spectrum` for its peaks")
    forces = log.by_role("input", "force")
    accs = log.by_role("measurement", "acceleration")
    if forces and accs:
        f_ch = next(iter(forces.values()))
        a_ch = next(iter(accs.values())) if axis is None else next((c for c in accs.values() if c.axis == axis or c.name == axis), None)
        if a_ch is None:
            raise LogSchemaError(f"{log.source}: no measured acceleration {axis!r} (channels: {', '.join(accs)})")
        rate = log.sampling.rate_hz
        frf = im.impact_frf(f_ch.values, a_ch.values, rate_hz=rate, response_kind="acceleration", output=output)
        lo_hi = band_hz
        notes = []
        if lo_hi is None and frf.snr_db is not None:
            lo_hi = im.usable_band_hz(frf.f_hz, frf.snr_db)
            notes.append(f"band {lo_hi[0]:.4g} .. {lo_hi[1]:.4g} Hz chosen where the response stands 20 dB above its noise floor (pass --band-hz to choose).")
        single = len(frf.hits) == 1
        if single:
            notes.append("one hit: the coherence is identically 1 and says nothing; the noise floor (SNR) marks the usable band instead.")
        weights = None if single else frf.coherence
        fit = fit_modes(frf.f_hz, frf.h, band_hz=lo_hi, n_modes=n_modes, kind=output, weights=weights, exp_decay_1_s=frf.exp_decay_1_s)
        pk = peak_picking(frf.f_hz, frf.h, band_hz=fit.band_hz)
        hits = [{"t_s": _num(h.start / rate), "peak_n": _num(h.peak_n), "duration_ms": _num(h.duration_s * 1e3), "double": h.double} for h in frf.hits]
        return [ModalAnalysis(log.source, "impact test", output, frf.unit, frf.f_hz, frf.h, frf.coherence, fit, pk, notes, hits,
                              settings={"band_hz": list(fit.band_hz), "n_modes": n_modes, "output": output, **{k: v for k, v in frf.settings.items() if isinstance(v, (int, float, str, bool, type(None)))}})]  # fmt: skip
    axes = log.position_axes() if axis is None else (axis,)
    if not axes or (axis is not None and axis not in log.position_axes()):
        raise LogSchemaError(f"{log.source}: no input/output pair to fit: a modal fit needs an FRF table, an input force with a measured acceleration, or commanded and actual positions")
    out, failed = [], []
    ts = log.sampling.period_s
    for a in axes:
        u, y = log.position(a, "command"), log.position(a, "measurement")
        if np.ptp(u) == 0:
            continue
        frf = im.io_frf(np.diff(u), np.diff(y), rate_hz=1.0 / ts)  # increments: the trace's drift out of the FRF
        try:
            fit = fit_modes(frf.f_hz[1:], frf.h[1:], band_hz=band_hz, n_modes=n_modes, kind="receptance", weights=frf.coherence[1:])
        except IdentificationError as exc:
            failed.append(f"axis {a}: {exc}")
            continue
        pk = peak_picking(frf.f_hz[1:], frf.h[1:], band_hz=fit.band_hz)
        try:
            g = discrete_model(fit, ts)
        except Exception:  # noqa: BLE001 - an unstable or degenerate fit has no discrete model to show
            g = None
        keep = (frf.f_hz >= fit.band_hz[0]) & (frf.f_hz <= fit.band_hz[1])
        coh = float(np.median(frf.coherence[keep])) if keep.any() else float("nan")
        notes = [f"command -> actual position increments at the trace's period {ts * 1e3:g} ms (Nyquist {0.5 / ts:g} Hz): only what is slower than that shows.",
                 f"median coherence {coh:.2f} in the band: " + ("the command excites the band." if coh >= 0.9 else
                 "the command does not excite the band well (a program's moves are not a test signal): these modes are not to be trusted; a swept-sine or feed-chirp test is.")]  # fmt: skip
        q = _quantum(u)
        if q is not None and q > 0:
            notes.append(f"positions rounded to {q:.3g} mm: a step per sample of that size is noise the fit sees.")
        out.append(ModalAnalysis(log.source, f"servo trace, axis {a}", "y/u", "mm/mm", frf.f_hz, frf.h, frf.coherence, fit, pk, notes + [f"not fitted: {f}" for f in failed],
                                 settings={"band_hz": band_hz, "n_modes": n_modes}, discrete=g))  # fmt: skip
    if not out:
        raise IdentificationError(f"{log.source}: no mode on any axis: " + ("; ".join(failed) if failed else "no axis moves"))
    return out


def _quantum(v: np.ndarray) -> float | None:
    """The rounding step of recorded positions, where the servo-trace module finds one."""
    from workbench.identify.servo_trace import position_quantum_mm

    try:
        q = np.asarray(position_quantum_mm(v), dtype=float)
    except Exception:  # noqa: BLE001 - no grid: None
        return None
    q = q[np.isfinite(q)]
    return float(q.max()) if q.size else None


# ----------------------------------------------------------------------------------------------
def from_run(run) -> ForeignLog:
    """A workbench run log seen as a foreign log, for ``spectrum`` and ``modal``: its accelerometer
    stream (device clock) when it has one, else its controller stream (commands and encoders)."""
    from workbench.ingest.foreign import Profile, measure_sampling

    prof = Profile(name=f"run:{run.format}", kind="timeseries", channels=(), description="a run log of the workbench's own schema", origin="the run-log schema (datasets/README.md)")
    name = Path(run.source).name
    if run.has_accel:
        t = run.accel_t_dev_s
        chans = {f"accel_{a}": Channel(f"accel_{a}", v, "acceleration", "m/s^2", run.units.get(f"accel_{a}", "m/s^2"), (f"accel_{a}",), "measurement", a) for a, v in run.accel_m_s2.items()}
    else:
        t = run.t_s
        chans = {}
        for a in run.axes:
            chans[f"{a}_c"] = Channel(f"{a}_c", run.command_mm[a], "length", "mm", run.units.get(f"{a}_c", "mm"), (f"{a}_c",), "command", a)
            chans[f"{a}_enc"] = Channel(f"{a}_enc", run.encoder_mm[a], "length", "mm", run.units.get(f"{a}_enc", "mm"), (f"{a}_enc",), "measurement", a)
    return ForeignLog(run.source, run.sha256.get(name, ""), 0, prof, "a run log", "timeseries", t, measure_sampling(t), chans, {}, list(run.warnings))

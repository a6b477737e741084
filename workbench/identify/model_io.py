"""Axis-model files: the identified ``G(z)`` with everything needed to trust and reproduce it (JSON).

Layout (``format = "feedrate-twin.axis-model"``, ``version = 1``)::

    axis, ts_s, num, den (descending powers of z), orders [nb, na], band_hz, method
    metrics      rel. error against the measured H1, the FRF fit's and the refinement's figures
    poles, zeros [{re, im, f_hz, zeta}]
    continuous   {poles, residues} as [re, im] pairs (method "sampled")
    clock        the accelerometer clock (coarse estimate and refined)
    design       the test's design ("chirp" or "feed-chirp"); limits: what limited the fit, one line each
    static_gain_measured  {gain, std, samples}: the encoders' measurement (feed-chirp)
    truth        the model against a simulated log's truth (identify.axis.truth_check), if it had one
    frf          {f_hz, h1_re, h1_im, coherence[, std, accel_share]} the measured FRF (for plots and reports)
    order_scan   rows of {nb, na, rel_err_rms, rel_err_max, reflected} if a scan was run
    input        {path, sha256, format}
    settings, timings_s, provenance {created_utc, git_commit, versions}

:func:`load_model` gives back an :class:`~workbench.identify.axis.AxisModel` whose ``.tf`` is a
``control.TransferFunction``.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from workbench.errors import ModelFileError
from workbench.identify.axis import AxisModel
from workbench.identify.frf import Frf

FORMAT = "feedrate-twin.axis-model"
VERSION = 1



def source_name(source: str) -> str:
    """A run's or model's ``source`` as outputs name it: an existing file relative to the checkout
    (:func:`workbench.provenance.repo_path`), anything else ("simulation", a description) as it is."""
    from pathlib import Path

    from workbench.provenance import repo_path

    try:
        return repo_path(source) if source and Path(source).exists() else source
    except OSError:  # a description too long or odd to be a file name
        return source

def _roots_json(roots) -> list[dict]:
    return [
        {"re": float(r.z.real), "im": float(r.z.imag), "f_hz": None if math.isnan(r.f_hz) else r.f_hz, "zeta": None if math.isnan(r.zeta) else r.zeta}
        for r in roots
    ]


def _finite(x: float | None):
    return None if x is None or not math.isfinite(x) else float(x)


def model_to_dict(model: AxisModel, *, order_scan=None, input_format: str = "") -> dict:
    """The JSON-ready content of a model file (see the module doc)."""
    from workbench.provenance import provenance

    metrics: dict = {
        "rel_err_rms_vs_h1": _finite(model.rel_err_rms),
        "rel_err_max_vs_h1": _finite(model.rel_err_max),
        "encoder_prediction_rms_mm": {k: _finite(v) for k, v in model.encoder_rms_mm.items()},
        "sampled_rejected": model.sampled_rejected,
    }
    if model.frf_fit is not None:
        f = model.frf_fit
        metrics["frf_fit"] = {
            "num": f.num.tolist(),
            "den": f.den.tolist(),
            "rel_err_rms": f.rel_err_rms,
            "rel_err_max": f.rel_err_max,
            "points_used": int(f.used.sum()),
            "reflected_poles": f.reflected,
            "sk_iterations": f.iterations,
        }
    out: dict = {
        "format": FORMAT,
        "version": VERSION,
        "axis": model.axis,
        "ts_s": model.ts,
        "num": [float(v) for v in model.num],
        "den": [float(v) for v in model.den],
        "orders": list(model.orders),
        "band_hz": list(model.band_hz),
        "method": model.method,
        "metrics": metrics,
        "poles": _roots_json(model.poles),
        "zeros": _roots_json(model.zeros),
        "clock": dict(model.clock),
        "design": model.design,
        "limits": list(model.limits),
    }
    if np.isfinite(model.noise_ratio_rms):
        metrics["noise_ratio_rms"] = model.noise_ratio_rms
    if model.static_gain_measured is not None:
        out["static_gain_measured"] = dict(model.static_gain_measured)
    if model.truth is not None:
        out["truth"] = {k: [float(x) for x in v] if isinstance(v, list) else _finite(v) for k, v in model.truth.items()}
    if model.sampled is not None:
        s = model.sampled
        metrics["sampled"] = {
            "accel_residual_rms_m_s2": s.acc_rms_m_s2,
            "encoder_residual_rms_mm": s.enc_rms_mm,
            "bias_m_s2": s.bias_m_s2,
            "evaluations": s.nfev,
        }
        out["clock"]["refined_offset_s"] = s.offset_s
        out["clock"]["refined_drift_ppm"] = s.drift_ppm
        out["continuous"] = {
            "poles": [[float(p.real), float(p.imag)] for p in s.model.poles],
            "residues": [[float(r.real), float(r.imag)] for r in s.model.residues],
            "note": "G_c(s) = sum r/(s-p) (+ conjugate terms for complex p); num/den is its exact ZOH equivalent",
        }
    if model.frf is not None:
        fr = model.frf
        out["frf"] = {
            "f_hz": fr.f_hz.tolist(),
            "h1_re": [_finite(v) for v in fr.h1.real],  # null where the test gave no estimate
            "h1_im": [_finite(v) for v in fr.h1.imag],
            "coherence": fr.coherence.tolist(),
            "settings": fr.settings,
        }
        if fr.std is not None:
            out["frf"]["std"] = [_finite(v) for v in fr.std]
        if fr.accel_share is not None:
            out["frf"]["accel_share"] = [_finite(v) for v in fr.accel_share]
    if order_scan is not None:
        out["order_scan"] = [
            {"nb": nb, "na": na, "rel_err_rms": rms, "rel_err_max": mx, "reflected_poles": refl} for nb, na, rms, mx, refl in order_scan.rows
        ]
        if order_scan.noise_ratio:
            for row, nz in zip(out["order_scan"], order_scan.noise_ratio):
                row["noise_ratio_rms"] = nz
    out["input"] = {"path": source_name(model.source), "sha256": model.sha256, "format": input_format}
    out["settings"] = model.settings
    out["timings_s"] = model.timings_s
    out["provenance"] = provenance()
    return out


def save_model(model: AxisModel, path: str | os.PathLike, *, order_scan=None, input_format: str = "") -> Path:
    """Write the model file atomically (nothing is left at ``path`` on failure)."""
    from workbench.files import atomic_outputs

    p = Path(path)
    text = json.dumps(model_to_dict(model, order_scan=order_scan, input_format=input_format), indent=1, allow_nan=False)
    with atomic_outputs(p) as (tmp,):
        tmp.write_text(text + "\n")
    return p


def _need(d: dict, key: str, kind, where: str):
    if key not in d:
        raise ModelFileError(f"{where}: missing key {key!r}")
    v = d[key]
    if kind is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ModelFileError(f"{where}: {key}: expected a finite number, found {v!r}")
        return float(v)
    if kind is list:
        if not isinstance(v, list) or not v or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            raise ModelFileError(f"{where}: {key}: expected a non-empty list of finite numbers")
        return np.array(v, dtype=float)
    if not isinstance(v, kind):
        raise ModelFileError(f"{where}: {key}: expected {kind.__name__}, found {type(v).__name__}")
    return v


def load_model(path: str | os.PathLike) -> AxisModel:
    """Read a model file; raises :class:`ModelFileError` with the file and key for anything wrong."""
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"{p}: no such model file")
    try:
        d = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{p}: not a JSON model file ({exc})") from None
    where = str(p)
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ModelFileError(f"{where}: not an axis-model file (format {d.get('format') if isinstance(d, dict) else None!r}, expected {FORMAT!r})")
    if d.get("version") != VERSION:
        raise ModelFileError(f"{where}: model file version {d.get('version')!r}; this workbench reads version {VERSION}")
    ts = _need(d, "ts_s", float, where)
    if ts <= 0:
        raise ModelFileError(f"{where}: ts_s: expected > 0, found {ts}")
    num = _need(d, "num", list, where)
    den = _need(d, "den", list, where)
    if den[0] == 0:
        raise ModelFileError(f"{where}: den: the leading coefficient is 0")
    if num.size > den.size:
        raise ModelFileError(f"{where}: num has more coefficients than den (an improper model)")
    axis = _need(d, "axis", str, where)
    orders = d.get("orders", [num.size - 1, den.size - 1])
    band = d.get("band_hz", [float("nan"), float("nan")])
    frf = None
    if isinstance(d.get("frf"), dict):
        fr = d["frf"]
        try:
            f_hz = np.array(fr["f_hz"], dtype=float)
            h1 = np.array([np.nan if v is None else v for v in fr["h1_re"]], dtype=float) + 1j * np.array([np.nan if v is None else v for v in fr["h1_im"]], dtype=float)
            coh = np.array(fr["coherence"], dtype=float)
        except (KeyError, TypeError, ValueError):
            raise ModelFileError(f"{where}: frf: expected f_hz, h1_re, h1_im and coherence lists") from None
        extra = {}
        for key in ("std", "accel_share"):
            if isinstance(fr.get(key), list) and len(fr[key]) == f_hz.size:
                extra[key] = np.array([np.nan if v is None else v for v in fr[key]], dtype=float)
        frf = Frf(2 * np.pi * f_hz, h1, h1, coh, ts, settings=fr.get("settings", {}), **extra)
    metrics = d.get("metrics", {})
    inp = d.get("input", {})
    return AxisModel(
        axis=axis,
        num=num / den[0],
        den=den / den[0],
        ts=ts,
        orders=(int(orders[0]), int(orders[1])),
        band_hz=(float(band[0]), float(band[1])),
        method=str(d.get("method", "")),
        frf=frf,
        rel_err_rms=float(metrics.get("rel_err_rms_vs_h1") or float("nan")),
        rel_err_max=float(metrics.get("rel_err_max_vs_h1") or float("nan")),
        clock=dict(d.get("clock", {})),
        timings_s=dict(d.get("timings_s", {})),
        source=str(inp.get("path", "")),
        sha256=dict(inp.get("sha256") or {}),
        settings=dict(d.get("settings", {})),
        design=str(d.get("design", "chirp")),
        noise_ratio_rms=float(metrics.get("noise_ratio_rms") or float("nan")),
        static_gain_measured=d.get("static_gain_measured") if isinstance(d.get("static_gain_measured"), dict) else None,
        limits=tuple(str(v) for v in d.get("limits", []) if isinstance(v, str)),
        truth=d.get("truth") if isinstance(d.get("truth"), dict) else None,
    )

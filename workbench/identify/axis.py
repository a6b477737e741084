"""Identify one axis from a swept-sine test log: clock, FRF, transfer-function fit, sampled-data refinement.

Data flow (shapes: N controller samples at Ts, M accelerometer samples)::

    RunLog ──► estimate_clock ──► resample_accel ──► u = D2[x_c] / Ts^2, y (N-2,) m/s²
                                                      │
                                                      ├─► estimate_frf ──► Frf (H1, H2, coherence)
                                                      │                        │
                                                      │                        └─► fit_tf (SK + LM) ──► TfFit
                                                      │                                                  │
    commands (N,), encoders (N,), accelerometer (M,) ─┴──────────────► refine_sampled (starts: TfFit, ─┘
                                                                        encoder-FRF fit) ──► SampledFit
                                                                                                  │
                                                       AxisModel (num, den at Ts; FRF, fits, metrics) ◄┘

``method="sampled"`` (default when the orders are (n - 1, n), the class of Eq. 16, and the log has
an accelerometer): the final model is the ZOH equivalent of the refined continuous model; see
:mod:`workbench.identify.sampled` for why an FRF fit alone is biased on a relative-degree-1 drive.
``method="frf"``: the final model is the FRF fit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from workbench.errors import IdentificationError
from workbench.identify.frf import Frf, estimate_frf, second_difference
from workbench.identify.sampled import RefinementNotNeeded, SampledData, SampledFit, continuous_from_discrete, refine_sampled
from workbench.identify.tffit import DiscreteModel, TfFit, discrete_response, filter_from_rest, fit_tf

METHODS = ("auto", "sampled", "frf")


@dataclass(frozen=True)
class AxisModel(DiscreteModel):
    """An identified axis model ``G(z) = num / den`` at ``ts`` and how it was obtained.

    Attributes
    ----------
    axis : axis name.
    num, den : coefficients in descending powers of z (``den[0] == 1``).
    ts : sample period (s).
    orders : (nb, na).
    band_hz : the fitted band (Hz).
    method : ``"sampled"`` or ``"frf"``.
    frf : the measured FRF (accelerometer), or None for a model loaded from a file.
    frf_fit : the FRF fit (:class:`TfFit`), or None.
    sampled : the sampled-data refinement (:class:`SampledFit`), or None.
    rel_err_rms, rel_err_max : ``|G - H1| / |H1|`` of the final model against the measured FRF over the
        band's coherent points (on a relative-degree-1 drive this includes the aliasing bias of H1 itself).
    residual : (F,) complex ``(G - H1) / H1`` on the FRF grid (nan outside the band).
    encoder_rms_mm : method -> RMS of ``encoder - G(z) command`` (mm) for each candidate model; ``"auto"``
        keeps the one with the smaller (the encoders are exact at the control instants).
    sampled_rejected : why ``"auto"`` kept the FRF fit (refinement rejected or skipped), or None.
    clock : the coarse clock estimate's summary (offset, drift), dict.
    timings_s : wall time of each step (s).
    source, sha256 : the input log (file name -> sha256 of each file read).
    settings : every setting the identification used.
    """

    axis: str
    num: np.ndarray
    den: np.ndarray
    ts: float
    orders: tuple[int, int]
    band_hz: tuple[float, float]
    method: str
    frf: Frf | None = None
    frf_fit: TfFit | None = None
    sampled: SampledFit | None = None
    rel_err_rms: float = float("nan")
    rel_err_max: float = float("nan")
    residual: np.ndarray | None = None
    encoder_rms_mm: dict = field(default_factory=dict)
    sampled_rejected: str | None = None
    clock: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)
    source: str = ""
    sha256: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)


def encoder_prediction_rms(run, axis: str, num, den, *, skip_s: float = 0.1) -> float:
    """RMS of ``encoder - G(z) command`` (mm), with the model started at rest at the first command."""
    pred = filter_from_rest(num, den, run.command_mm[axis])
    y = run.encoder_mm[axis]
    k0 = int(np.ceil(skip_s / run.ts))
    return float(np.sqrt(np.mean((y[k0:] - pred[k0:]) ** 2)))


def _judge_sampled(sampled: SampledFit, clock, enc_rms: dict, *, drift_fixed: bool) -> str | None:
    """Why the sampled-data model should not replace the FRF fit, or None if it should.

    It must predict the encoders at least as well (they are exact at the control instants for any
    ZOH-driven axis), and its clock must agree with the coarse estimate (within one period in offset
    and 3 ppm plus five standard errors in drift): a clock that wanders off means the time-domain
    model is fitting something it does not contain (friction, modes), not the sampling.
    """
    if enc_rms["sampled"] > enc_rms["frf"]:
        return (
            f"it predicts the encoders better ({enc_rms['frf'] * 1e3:.3g} µm RMS against {enc_rms['sampled'] * 1e3:.3g} µm "
            "for the sampled-data model)"
        )
    d_off = abs(sampled.offset_s - clock.offset_s)
    d_drift = abs(sampled.drift_ppm - clock.drift_ppm)
    if d_off > clock.offset_std_s * 5 + 2e-3 or (not drift_fixed and d_drift > 3.0 + 5 * clock.drift_std_ppm):
        return (
            f"the sampled-data model's clock ({sampled.offset_s * 1e3:.3f} ms, {sampled.drift_ppm:.2f} ppm) disagrees with the "
            f"clock estimate ({clock.offset_s * 1e3:.3f} ms, {clock.drift_ppm:.2f} ppm): the time-domain model misses "
            "what the accelerometer sees (friction, structural modes)"
        )
    return None


def check_test_log(run, axis: str, *, segment_s: float = 4.0) -> None:
    """Refuse a log that cannot give an identification of ``axis``, before any long work.

    No such axis, no accelerometer on it, no excitation (a constant command), shorter than two
    Welch segments.
    """
    if axis not in run.axes:
        raise IdentificationError(f"{run.source}: no axis {axis!r} in the log (axes: {', '.join(run.axes)})")
    if not run.has_accel or axis not in run.accel_m_s2:
        raise IdentificationError(
            f"{run.source}: no accelerometer channel accel_{axis}; identification fits commanded to measured acceleration"
        )
    u_all = second_difference(run.command_mm[axis], run.ts) * 1e-3
    rms = float(np.sqrt(np.mean(u_all**2))) if u_all.size else 0.0
    if not np.isfinite(rms) or rms < 1e-6:
        moving = [a for a in run.axes if a != axis and np.ptp(run.command_mm[a]) > 0]
        hint = f"; the test moves {', '.join(moving)}" if moving else ""
        raise IdentificationError(f"{run.source}: no excitation on axis {axis}: its commanded acceleration is {rms:.3g} m/s² RMS{hint}")
    if run.duration_s < 2 * segment_s:
        raise IdentificationError(
            f"{run.source}: the test lasts {run.duration_s:.3g} s: too short for Welch averaging with {segment_s:g} s segments "
            f"(need at least {2 * segment_s:g} s)"
        )


def frf_signals(run, axis: str, *, clock=None, clock_drift_ppm: float | None = None):
    """Commanded acceleration ``u`` and measured acceleration ``y`` (m/s², same length) of ``axis``, and the clock.

    ``u[k] = D2[x_c][k] / Ts^2`` and ``y[k]`` the accelerometer resampled at ``t_k`` as the encoders
    would see it (:func:`~workbench.ingest.clock.resample_accel`), over the controller samples the
    accelerometer covers. Raises :class:`IdentificationError` if the axis is not excited.
    """
    from workbench.ingest.clock import estimate_clock, resample_accel

    check_test_log(run, axis, segment_s=0.0)
    ts = run.ts
    xc = run.command_mm[axis]
    u_all = second_difference(xc, ts) * 1e-3
    if clock is None:
        clock = estimate_clock(run, drift_ppm=clock_drift_ppm)
    rs = resample_accel(run, clock)
    lo, hi = max(rs.start, 1), min(rs.stop, xc.size - 1)
    u = u_all[lo - 1 : hi - 1]
    y = rs.accel_m_s2[axis][lo - rs.start : hi - rs.start]
    return u, y, clock


def identify_axis(
    run,
    axis: str,
    *,
    orders: tuple[int, int] = (3, 4),
    band_hz: tuple[float, float] = (2.0, 200.0),
    segment_s: float = 4.0,
    overlap: float = 0.5,
    window: str = "hann",
    min_coherence: float = 0.8,
    weighting: str = "coherence",
    method: str = "auto",
    clock_drift_ppm: float | None = None,
    encoder_resolution_mm: float = 1e-3,
    max_gap_s: float = 0.0,
    static_gain: float | None = None,
    progress=None,
) -> AxisModel:
    """Identify ``G_axis(z)`` of orders ``orders`` = (nb, na) from a swept-sine test log (see the module doc).

    Parameters
    ----------
    run : :class:`~workbench.ingest.schema.RunLog` with the axis's command, encoder and accelerometer.
    band_hz : fitted band (Hz); coherence below ``min_coherence`` leaves a point out.
    weighting : the FRF fit's weights, ``"coherence"`` (uniform relative error where coherent) or
        ``"inverse-variance"`` (favours the cleanest, usually lowest, frequencies).
    segment_s, overlap, window : Welch settings of the FRF.
    method : ``"auto"`` (sampled when possible), ``"sampled"`` or ``"frf"``.
    clock_drift_ppm : hold the accelerometer clock drift fixed (ppm) instead of estimating it.
    encoder_resolution_mm : the encoders' quantization step (their noise in the refinement).
    max_gap_s : longest gap allowed in either stream (default 0: none; the FRF and the ZOH
        recursion need every command).
    progress : optional callable ``progress(str)`` told about each step.
    """
    from workbench.ingest.schema import require_no_gaps

    if method not in METHODS:
        raise IdentificationError(f"method {method!r}: expected one of {', '.join(METHODS)}")
    nb, na = orders
    say = progress or (lambda msg: None)
    timings = {}
    t0 = time.perf_counter()
    check_test_log(run, axis, segment_s=segment_s)
    require_no_gaps(run, max_gap_s=max_gap_s, purpose="identification")
    say(f"{axis}: clock alignment")
    u, y, clock = frf_signals(run, axis, clock_drift_ppm=clock_drift_ppm)
    t1 = time.perf_counter()
    timings["clock_s"] = t1 - t0
    frf = estimate_frf(u, y, run.ts, segment_s=segment_s, overlap=overlap, window=window)
    fit = fit_tf(frf, nb, na, band_hz=band_hz, min_coherence=min_coherence, weighting=weighting, static_gain=static_gain)
    t2 = time.perf_counter()
    timings["frf_and_fit_s"] = t2 - t1
    say(f"{axis}: FRF fit, {fit.rel_err_rms * 100:.2f} % RMS relative error against H1")
    use_sampled = method == "sampled" or (method == "auto" and nb == na - 1)
    if method == "sampled" and nb != na - 1:
        raise IdentificationError(f"orders {nb},{na}: the sampled-data refinement gives ZOH models of orders (n-1, n)")
    sampled = None
    skipped = None
    num, den, used_method = fit.num, fit.den, "frf"
    if use_sampled:
        say(f"{axis}: sampled-data refinement (continuous model, ZOH, accelerometer front end, clock)")
        # starting models: the FRF fits of the accelerometer (inverse-variance weights: they favour the
        # clean low band, which suits a start) and of the encoders where their resolution allows
        starts = []
        enc = second_difference(run.encoder_mm[axis], run.ts) * 1e-3
        xc_u = second_difference(run.command_mm[axis], run.ts) * 1e-3
        for source, mc in (("accel", min_coherence), ("encoder", 0.5)):
            try:
                f_s = frf if source == "accel" else estimate_frf(xc_u, enc, run.ts, segment_s=segment_s, overlap=overlap, window=window)
                fs = fit_tf(f_s, nb, na, band_hz=band_hz, min_coherence=mc, weighting="inverse-variance", stabilize="reflect")
                starts.append(continuous_from_discrete(fs.num, fs.den, run.ts))
            except IdentificationError:
                pass
        if not starts:
            starts.append(continuous_from_discrete(fit.num, fit.den, run.ts))
        acc_t = run.accel_t_dev_s
        period = float(np.median(np.diff(acc_t)))
        data = SampledData(
            ts=run.ts,
            u_mm=run.command_mm[axis],
            y_enc_mm=run.encoder_mm[axis],
            enc_sigma_mm=encoder_resolution_mm / np.sqrt(12.0),
            t_dev_s=acc_t,
            acc_m_s2=run.accel_m_s2[axis],
            acc_period_s=period,
        )
        try:
            sampled = refine_sampled(
                data,
                starts,
                offset_s=clock.offset_s,
                drift_ppm=clock.drift_ppm if clock_drift_ppm is None else clock_drift_ppm,
                fit_drift=clock_drift_ppm is None,
                skip_if_smooth=method == "auto",
            )
        except RefinementNotNeeded as exc:
            skipped = f"sampled-data refinement skipped: {exc}"
            say(f"{axis}: {skipped}")
        timings["sampled_s"] = time.perf_counter() - t2
        if sampled is not None:
            say(f"{axis}: refined; accelerometer residual {sampled.acc_rms_m_s2:.4g} m/s² RMS")
    # both candidates predict the encoders (exact at the control instants for any ZOH-driven axis)
    enc_rms = {"frf": encoder_prediction_rms(run, axis, fit.num, fit.den)}
    if sampled is not None:
        enc_rms["sampled"] = encoder_prediction_rms(run, axis, sampled.num, sampled.den)
        verdict = _judge_sampled(sampled, clock, enc_rms, drift_fixed=clock_drift_ppm is not None)
        if method == "sampled" or verdict is None:
            num, den, used_method = sampled.num, sampled.den, "sampled"
        else:
            say(f"{axis}: keeping the FRF fit: {verdict}")
        rejected = verdict
    else:
        rejected = skipped
    if static_gain is not None and used_method == "sampled":  # the FRF fit holds it already; the refined model too
        num = np.asarray(num, dtype=float) * (static_gain / (np.sum(num) / np.sum(den)))
    # the final model against the measured FRF
    g = discrete_response(num, den, run.ts, frf.omega)
    with np.errstate(divide="ignore", invalid="ignore"):
        residual = np.where(fit.used | frf.band(*band_hz), (g - frf.h1) / frf.h1, np.nan)
    rel = np.abs(residual[fit.used])
    timings["total_s"] = time.perf_counter() - t0
    return AxisModel(
        axis=axis,
        num=np.asarray(num, dtype=float),
        den=np.asarray(den, dtype=float),
        ts=run.ts,
        orders=(int(nb), int(na)),
        band_hz=(float(band_hz[0]), float(band_hz[1])),
        method=used_method,
        frf=frf,
        frf_fit=fit,
        sampled=sampled,
        rel_err_rms=float(np.sqrt(np.mean(rel**2))),
        rel_err_max=float(rel.max()),
        residual=residual,
        encoder_rms_mm=enc_rms,
        sampled_rejected=rejected,
        clock={
            "offset_s": clock.offset_s,
            "drift_ppm": clock.drift_ppm,
            "offset_std_s": clock.offset_std_s,
            "drift_std_ppm": clock.drift_std_ppm,
            "method": clock.method,
        },
        timings_s=timings,
        source=str(run.source),
        sha256=dict(run.sha256),
        settings={
            "orders": [int(nb), int(na)],
            "band_hz": [float(band_hz[0]), float(band_hz[1])],
            "segment_s": segment_s,
            "overlap": overlap,
            "window": window,
            "min_coherence": min_coherence,
            "weighting": weighting,
            "method": method,
            "clock_drift_ppm": clock_drift_ppm,
            "encoder_resolution_mm": encoder_resolution_mm,
        },
    )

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
from typing import TYPE_CHECKING

import numpy as np

from workbench.errors import IdentificationError
from workbench.identify.settings import IDENTIFY
from workbench.identify.frf import Frf, blend_frf, estimate_frf, estimate_frf_windows, parse_windows, quantization_floor, second_difference
from workbench.identify.sampled import RefinementNotNeeded, SampledData, SampledFit, continuous_from_discrete, refine_sampled
from workbench.identify.tffit import WEIGHTINGS, DiscreteModel, TfFit, discrete_response, filter_from_rest, fit_tf, padded_numerator

if TYPE_CHECKING:
    from workbench.ingest.clock import ClockEstimate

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
    design : the test's design, ``"chirp"`` or ``"feed-chirp"`` (the log's ``frf_design``).
    noise_ratio_rms : for an FRF that carries its standard error, RMS of ``|G - H1| / std`` over the
        fitted points (1: the model is within the noise of the estimate); else nan.
    static_gain_measured : for a feed-chirp test, the static gain the encoders measured over the
        constant-feed stretches, ``{"gain", "std", "samples"}``; else None.
    limits : what limited the fit, one line each (band, coherence, friction, clock, transients).
    truth : for a simulated log that carries the truth (``truth_*`` metadata), the model against it
        (:func:`truth_check`); else None.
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
    design: str = "chirp"
    noise_ratio_rms: float = float("nan")
    static_gain_measured: dict | None = None
    limits: tuple[str, ...] = ()
    truth: dict | None = None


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


#: an identification test puts at least this share of its commanded acceleration's power (in the band)
#: into the band's upper half (log scale): a log sweep about 0.45, a feed-chirp 0.99, white noise 0.95;
#: the butterfly path 0.07-0.13 (its acceleration is the path's, concentrated low)
MIN_UPPER_SHARE = 0.25


def upper_band_share(run, axis: str, band_hz: tuple[float, float]) -> float:
    """Share of the commanded acceleration's power within ``band_hz`` that lies in its upper half
    (from the geometric mean of the band's ends up), from a Welch PSD with 4 s segments."""
    from scipy.signal import welch

    u = second_difference(run.command_mm[axis], run.ts)
    f, p = welch(u, fs=1.0 / run.ts, nperseg=min(int(round(4.0 / run.ts)), u.size))
    lo, hi = band_hz
    band = (f >= lo) & (f <= hi)
    total = float(p[band].sum())
    if not total > 0:
        return 0.0
    return float(p[band & (f >= np.sqrt(max(lo, f[1]) * hi))].sum() / total)


def check_test_log(run, axis: str, *, segment_s: float = IDENTIFY.segment_s, band_hz: tuple[float, float] | None = None) -> None:
    """Refuse a log that cannot give an identification of ``axis``, before any long work.

    No such axis, no accelerometer on it, no excitation (a constant command), shorter than two
    Welch segments, and (with ``band_hz``, i.e. before identifying) a log that is not an
    identification test of the band: one whose commanded acceleration puts less than
    :data:`MIN_UPPER_SHARE` of its in-band power into the band's upper half (a path such as the
    butterfly: identified as if it were a test, a model 93 % off).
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
    if band_hz is not None:
        share = upper_band_share(run, axis, band_hz)
        if share < MIN_UPPER_SHARE:
            test = f" ({run.meta.test})" if run.meta.test else ""
            mid = np.sqrt(band_hz[0] * band_hz[1]) if band_hz[0] > 0 else float("nan")
            raise IdentificationError(
                f"{run.source}{test}: not an identification test of axis {axis} over {band_hz[0]:g}-{band_hz[1]:g} Hz: its commanded acceleration "
                f"puts {share * 100:.0f} % of its power in the band into {mid:.3g}-{band_hz[1]:g} Hz (a swept-sine test about half; need "
                f"{MIN_UPPER_SHARE * 100:.0f} %): a path, not a test? (a test: workbench simulate frf; or a lower band, --band-hz)"
            )


def frf_signals(run, axis: str, *, clock=None, clock_drift_ppm: float | None = None, return_start: bool = False):
    """Commanded acceleration ``u`` and measured acceleration ``y`` (m/s², same length) of ``axis``, and the clock
    (and, with ``return_start``, the controller sample ``u[0]`` and ``y[0]`` belong to).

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
    if return_start:
        return u, y, clock, lo
    return u, y, clock


def identify_axis(
    run,
    axis: str,
    *,
    orders: tuple[int, int] = IDENTIFY.orders,
    band_hz: tuple[float, float] = IDENTIFY.band_hz,
    segment_s: float = IDENTIFY.segment_s,
    overlap: float = IDENTIFY.overlap,
    window: str = IDENTIFY.window,
    min_coherence: float = IDENTIFY.min_coherence,
    weighting: str = IDENTIFY.weighting,
    method: str = IDENTIFY.method,
    clock_drift_ppm: float | None = IDENTIFY.clock_drift_ppm,
    encoder_resolution_mm: float = IDENTIFY.encoder_resolution_mm,
    max_gap_s: float = IDENTIFY.max_gap_s,
    static_gain: float | None = IDENTIFY.static_gain,
    progress=None,
) -> AxisModel:
    """Identify ``G_axis(z)`` of orders ``orders`` = (nb, na) from an identification test log (see the module doc).

    Parameters
    ----------
    run : :class:`~workbench.ingest.schema.RunLog` with the axis's command, encoder and accelerometer.
    band_hz : fitted band (Hz); coherence below ``min_coherence`` leaves a point out.
    weighting : the FRF fit's weights, ``"coherence"`` (uniform relative error where coherent),
        ``"inverse-variance"`` (favours the cleanest, usually lowest, frequencies), ``"standard-error"``
        (the absolute error in units of the estimate's own standard error: maximum likelihood; only
        for the windowed estimate of a feed-chirp test) or ``"auto"`` (standard-error when the FRF
        carries one, else coherence).
    segment_s, overlap, window : Welch settings of the FRF (a plain chirp; a feed-chirp test is
        analysed window by window, :func:`~workbench.identify.frf.estimate_frf_windows`).
    method : ``"auto"`` (sampled when possible), ``"sampled"`` or ``"frf"``.
    clock_drift_ppm : hold the accelerometer clock drift fixed (ppm) instead of estimating it.
    encoder_resolution_mm : the encoders' quantization step (their noise in the refinement and the
        floor of their noise in a blended FRF).
    max_gap_s : longest gap allowed in either stream (default 0: none; the FRF and the ZOH
        recursion need every command).
    static_gain : hold the model's ``G(1)`` at this value; None: free for a plain chirp (which does
        not fix it), the encoders' measurement for a feed-chirp test.
    progress : optional callable ``progress(str)`` told about each step.

    A feed-chirp log (``frf_design = "feed-chirp"`` and ``frf_windows`` in its metadata) is analysed
    over its constant-feed windows: accelerometer and encoder FRFs (each with its standard error)
    blended by inverse variance, the static gain measured by the encoders, and the FRF fit as the
    final model (``method="auto"``; the sampled-data refinement models no friction, which the test
    holds constant within a window but not between windows).

    Stages, each giving a frozen record: :func:`_test_signals` (checks, clock), :func:`_frf_fit`,
    :func:`_refinement` (sampled data), :func:`_choice` (which model), :func:`_assessment` (against the FRF).
    """
    if method not in METHODS:
        raise IdentificationError(f"method {method!r}: expected one of {', '.join(METHODS)}")
    if weighting not in (*WEIGHTINGS, "auto"):  # before the long work
        raise IdentificationError(f"weighting {weighting!r}: expected one of auto, {', '.join(WEIGHTINGS)}")
    nb, na = orders
    say = progress or (lambda msg: None)
    timings = {}
    t0 = time.perf_counter()
    sig = _test_signals(run, axis, segment_s=segment_s, band_hz=band_hz, max_gap_s=max_gap_s, clock_drift_ppm=clock_drift_ppm, say=say)
    t1 = time.perf_counter()
    timings["clock_s"] = t1 - t0
    fitted = _frf_fit(
        run, axis, sig, orders=(nb, na), band_hz=band_hz, segment_s=segment_s, overlap=overlap, window=window, min_coherence=min_coherence,
        weighting=weighting, method=method, encoder_resolution_mm=encoder_resolution_mm, static_gain=static_gain, say=say,
    )  # fmt: skip
    t2 = time.perf_counter()
    timings["frf_and_fit_s"] = t2 - t1
    say(f"{axis}: FRF fit, {fitted.fit.rel_err_rms * 100:.2f} % RMS relative error against H1")
    refined = _refinement(
        run, axis, sig, fitted, orders=(nb, na), band_hz=band_hz, segment_s=segment_s, overlap=overlap, window=window, min_coherence=min_coherence,
        method=method, clock_drift_ppm=clock_drift_ppm, encoder_resolution_mm=encoder_resolution_mm, say=say,
    )  # fmt: skip
    if refined.attempted:
        timings["sampled_s"] = time.perf_counter() - t2
    chosen = _choice(run, axis, sig.clock, fitted, refined, method=method, clock_drift_ppm=clock_drift_ppm, say=say)
    frf, fit = fitted.frf, fitted.fit
    final = _assessment(frf, fit, chosen.num, chosen.den, run.ts, band_hz)
    clock_d = _clock_summary(sig.clock)
    limits = fit_limits(run, axis, frf, fit, band_hz, min_coherence, clock_d, windows=sig.windows, num=chosen.num, den=chosen.den, noise_ratio=final.noise_ratio_rms)
    timings["total_s"] = time.perf_counter() - t0
    model = AxisModel(
        axis=axis,
        num=np.asarray(chosen.num, dtype=float),
        den=np.asarray(chosen.den, dtype=float),
        ts=run.ts,
        orders=(int(nb), int(na)),
        band_hz=(float(band_hz[0]), float(band_hz[1])),
        method=chosen.method,
        frf=frf,
        frf_fit=fit,
        sampled=refined.sampled,
        rel_err_rms=final.rel_err_rms,
        rel_err_max=final.rel_err_max,
        residual=final.residual,
        encoder_rms_mm=chosen.encoder_rms_mm,
        sampled_rejected=chosen.rejected,
        clock=clock_d,
        timings_s=timings,
        source=str(run.source),
        sha256=dict(run.sha256),
        settings={
            "orders": [int(nb), int(na)], "band_hz": [float(band_hz[0]), float(band_hz[1])], "segment_s": segment_s, "overlap": overlap, "window": window,
            "min_coherence": min_coherence, "weighting": weighting, "method": method, "clock_drift_ppm": clock_drift_ppm, "encoder_resolution_mm": encoder_resolution_mm,
        },  # fmt: skip
        design=sig.design,
        noise_ratio_rms=final.noise_ratio_rms,
        static_gain_measured=fitted.static_gain_measured,
        limits=tuple(limits),
    )
    truth = truth_check(model, run)
    if truth is not None:
        from dataclasses import replace

        model = replace(model, truth=truth)
    return model


@dataclass(frozen=True)
class _TestSignals:
    """What :func:`_test_signals` gives: the checked test's signals on the controller grid.

    design : ``"chirp"`` or ``"feed-chirp"``; windows : the feed-chirp's analysis windows, controller
    samples ``(start, stop)`` (empty for a chirp); u, y : (N',) commanded and measured acceleration
    (m/s²) from controller sample ``start``; clock : the coarse clock estimate.
    """

    design: str
    windows: tuple[tuple[int, int], ...]
    u: np.ndarray
    y: np.ndarray
    clock: ClockEstimate
    start: int


def _test_signals(run, axis: str, *, segment_s: float, band_hz, max_gap_s: float, clock_drift_ppm: float | None, say) -> _TestSignals:
    """Refuse a log that cannot give an identification (:func:`check_test_log`, gaps, a feed-chirp
    without its windows), then align the accelerometer's clock (:func:`frf_signals`)."""
    from workbench.ingest.schema import require_no_gaps

    check_test_log(run, axis, segment_s=segment_s, band_hz=band_hz)
    require_no_gaps(run, max_gap_s=max_gap_s, purpose="identification")
    design = run.meta.extra.get("frf_design", "chirp")
    windows = parse_windows(run.meta.extra["frf_windows"], run.t_s.size) if design == "feed-chirp" and run.meta.extra.get("frf_windows") else ()
    if design == "feed-chirp" and not windows:
        raise IdentificationError(f"{run.source}: a feed-chirp test without its analysis windows (frf_windows in the log's metadata)")
    say(f"{axis}: clock alignment")
    u, y, clock, start = frf_signals(run, axis, clock_drift_ppm=clock_drift_ppm, return_start=True)
    return _TestSignals(design=design, windows=windows, u=u, y=y, clock=clock, start=start)


@dataclass(frozen=True)
class _FrfFit:
    """What :func:`_frf_fit` gives: the measured FRF, its fit, and the static gain the fit held
    (``static_gain``: the caller's, else the encoders' measurement for a feed-chirp test, else None)
    with the encoders' measurement itself (``static_gain_measured``: ``{"gain", "std", "samples"}``
    for a feed-chirp test, else None)."""

    frf: Frf
    fit: TfFit
    static_gain: float | None
    static_gain_measured: dict | None


def _frf_fit(
    run, axis: str, sig: _TestSignals, *, orders, band_hz, segment_s, overlap, window, min_coherence, weighting, method, encoder_resolution_mm, static_gain, say
) -> _FrfFit:
    """The FRF (Welch for a chirp; windowed, accelerometer and encoders blended, for a feed-chirp
    test, whose static gain the encoders measure) and its transfer-function fit (:func:`fit_tf`)."""
    nb, na = orders
    measured_gain = None
    if sig.windows:
        if method == "sampled":
            raise IdentificationError("method 'sampled': the sampled-data refinement is for a plain chirp test; a feed-chirp test's model is its FRF fit (method auto or frf)")
        say(f"{axis}: FRF over {len(sig.windows)} constant-feed windows, accelerometer and encoders blended")
        frf = _windowed_frf(run, axis, sig.u, sig.y, sig.start, sig.windows, encoder_resolution_mm)
        measured_gain = measure_static_gain(run, axis, sig.windows)
        if static_gain is None:
            static_gain = measured_gain["gain"]
    else:
        frf = estimate_frf(sig.u, sig.y, run.ts, segment_s=segment_s, overlap=overlap, window=window)
    fit = fit_tf(frf, nb, na, band_hz=band_hz, min_coherence=min_coherence, weighting=weighting, static_gain=static_gain)
    return _FrfFit(frf=frf, fit=fit, static_gain=static_gain, static_gain_measured=measured_gain)


@dataclass(frozen=True)
class _Refinement:
    """What :func:`_refinement` gives: whether the sampled-data refinement was tried (``attempted``),
    its result (``sampled``, or None) and, if it found nothing to correct, why (``skipped``)."""

    attempted: bool
    sampled: SampledFit | None = None
    skipped: str | None = None


def _refinement(
    run, axis: str, sig: _TestSignals, fitted: _FrfFit, *, orders, band_hz, segment_s, overlap, window, min_coherence, method, clock_drift_ppm, encoder_resolution_mm, say
) -> _Refinement:
    """The sampled-data refinement (:func:`refine_sampled`) where the method and orders call for it:
    ``"sampled"``, or ``"auto"`` with orders (n - 1, n), on a plain chirp test."""
    nb, na = orders
    use_sampled = not sig.windows and (method == "sampled" or (method == "auto" and nb == na - 1))
    if method == "sampled" and nb != na - 1:
        raise IdentificationError(f"orders {nb},{na}: the sampled-data refinement gives ZOH models of orders (n-1, n)")
    if not use_sampled:
        return _Refinement(attempted=False)
    say(f"{axis}: sampled-data refinement (continuous model, ZOH, accelerometer front end, clock)")
    starts = _refinement_starts(run, axis, fitted, orders=orders, band_hz=band_hz, segment_s=segment_s, overlap=overlap, window=window, min_coherence=min_coherence)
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
    clock = sig.clock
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
        return _Refinement(attempted=True, skipped=skipped)
    say(f"{axis}: refined; accelerometer residual {sampled.acc_rms_m_s2:.4g} m/s² RMS")
    return _Refinement(attempted=True, sampled=sampled)


def _refinement_starts(run, axis: str, fitted: _FrfFit, *, orders, band_hz, segment_s, overlap, window, min_coherence) -> list:
    """The refinement's starting models (continuous): the FRF fits of the accelerometer (inverse-variance
    weights: they favour the clean low band, which suits a start) and of the encoders where their
    resolution allows; the FRF fit itself if neither can be made."""
    nb, na = orders
    starts = []
    enc = second_difference(run.encoder_mm[axis], run.ts) * 1e-3
    xc_u = second_difference(run.command_mm[axis], run.ts) * 1e-3
    for source, mc in (("accel", min_coherence), ("encoder", 0.5)):
        try:
            f_s = fitted.frf if source == "accel" else estimate_frf(xc_u, enc, run.ts, segment_s=segment_s, overlap=overlap, window=window)
            fs = fit_tf(f_s, nb, na, band_hz=band_hz, min_coherence=mc, weighting="inverse-variance", stabilize="reflect")
            starts.append(continuous_from_discrete(fs.num, fs.den, run.ts))
        except IdentificationError:
            pass
    if not starts:
        starts.append(continuous_from_discrete(fitted.fit.num, fitted.fit.den, run.ts))
    return starts


@dataclass(frozen=True)
class _Choice:
    """What :func:`_choice` gives: the final model ``num``, ``den`` (descending powers of z), the
    method it comes from (``"frf"`` or ``"sampled"``), each candidate's encoder-prediction RMS (mm)
    and why the refinement was not used (``rejected``, or None)."""

    num: np.ndarray
    den: np.ndarray
    method: str
    encoder_rms_mm: dict
    rejected: str | None


def _choice(run, axis: str, clock: ClockEstimate, fitted: _FrfFit, refined: _Refinement, *, method: str, clock_drift_ppm: float | None, say) -> _Choice:
    """The FRF fit or the sampled-data model: both predict the encoders (exact at the control instants
    for any ZOH-driven axis); ``"auto"`` keeps the refinement unless :func:`_judge_sampled` finds
    against it, ``"sampled"`` keeps it always. A held static gain is imposed on a refined model."""
    fit, sampled = fitted.fit, refined.sampled
    num, den, used_method = fit.num, fit.den, "frf"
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
        rejected = refined.skipped
    static_gain = fitted.static_gain
    if static_gain is not None and used_method == "sampled":  # the FRF fit holds it already; the refined model too
        num = np.asarray(num, dtype=float) * (static_gain / (np.sum(num) / np.sum(den)))
    return _Choice(num=num, den=den, method=used_method, encoder_rms_mm=enc_rms, rejected=rejected)


@dataclass(frozen=True)
class _Assessment:
    """What :func:`_assessment` gives: the final model against the measured FRF.

    residual : (F,) complex ``(G - H1) / H1`` (nan outside the band and the fitted points);
    rel_err_rms, rel_err_max : of ``|residual|`` over the fitted points; noise_ratio_rms : RMS of
    ``|G - H1| / std`` there for an FRF that carries its standard error, else nan.
    """

    residual: np.ndarray
    rel_err_rms: float
    rel_err_max: float
    noise_ratio_rms: float


def _assessment(frf: Frf, fit: TfFit, num, den, ts: float, band_hz) -> _Assessment:
    """The final model ``num/den`` (at ``ts``) against the measured FRF over the points ``fit`` used."""
    g = discrete_response(num, den, ts, frf.omega)
    with np.errstate(divide="ignore", invalid="ignore"):
        residual = np.where(fit.used | frf.band(*band_hz), (g - frf.h1) / frf.h1, np.nan)
    rel = np.abs(residual[fit.used])
    noise_ratio = float(np.sqrt(np.mean(np.abs(g - frf.h1)[fit.used] ** 2 / frf.std[fit.used] ** 2))) if frf.std is not None else float("nan")
    return _Assessment(residual=residual, rel_err_rms=float(np.sqrt(np.mean(rel**2))), rel_err_max=float(rel.max()), noise_ratio_rms=noise_ratio)


def _clock_summary(clock: ClockEstimate) -> dict:
    """The coarse clock estimate as the model records it (offset, drift, their standard errors, method)."""
    return {
        "offset_s": clock.offset_s,
        "drift_ppm": clock.drift_ppm,
        "offset_std_s": clock.offset_std_s,
        "drift_std_ppm": clock.drift_std_ppm,
        "method": clock.method,
    }


def _windowed_frf(run, axis: str, u, y, start: int, windows, resolution_mm: float) -> Frf:
    """The blended FRF of a feed-chirp test: accelerometer (``u``, ``y`` from controller sample ``start``)
    and encoders (second differences of command and encoder) over the windows, on one grid."""
    ts = run.ts
    n_fft = max(b - a for a, b in windows)
    acc_w = [(a - start, b - start) for a, b in windows if a - start >= 0 and b - start <= u.size]
    if not acc_w:
        raise IdentificationError(f"{run.source}: the accelerometer covers none of the test's {len(windows)} analysis windows")
    frf_a = estimate_frf_windows(u, y, ts, acc_w, n_fft=n_fft)
    ue = second_difference(run.command_mm[axis], ts) * 1e-3  # ue[k] belongs to controller sample k + 1
    ye = second_difference(run.encoder_mm[axis], ts) * 1e-3
    enc_w = [(max(a - 1, 0), min(b - 1, ue.size)) for a, b in windows]
    floor = quantization_floor(resolution_mm, ts, frf_a.omega, n_fft)
    frf_e = estimate_frf_windows(ue, ye, ts, enc_w, n_fft=n_fft, noise_floor=floor)
    out = blend_frf(frf_a, frf_e)
    from dataclasses import replace

    return replace(out, settings={**out.settings, "accel_windows": len(acc_w), "encoder_windows": len(enc_w)})


def measure_static_gain(run, axis: str, windows, *, skip_s: float = 1.0) -> dict:
    """The static gain ``G(1)`` from the encoders over the constant-feed windows of a feed-chirp test.

    In steady state at a constant feed a linear axis follows ``x = G(1) x_c - v T`` (a constant lag),
    and friction adds a constant per direction: within each window (after ``skip_s``, the turnaround's
    ringing) the encoder position is regressed on the command with one intercept per window, and the
    common slope is ``G(1)``. The chirp on top is zero-mean and tiny beside the stroke, so it biases
    the slope by a part in 10^6. Returns ``{"gain", "std", "samples"}`` (``std``: the regression's
    standard error, from residuals that are not white: a lower bound).
    """
    k0 = int(round(skip_s / run.ts))
    xs, ys, groups = [], [], []
    for i, (a, b) in enumerate(windows):
        if b - a - k0 < 10:
            continue
        xs.append(run.command_mm[axis][a + k0 : b])
        ys.append(run.encoder_mm[axis][a + k0 : b])
        groups.append(np.full(b - a - k0, i))
    if not xs:
        raise IdentificationError(f"{run.source}: no constant-feed window is longer than {skip_s:g} s: the static gain cannot be measured")
    x, yv, g = np.concatenate(xs), np.concatenate(ys), np.concatenate(groups)
    # remove each window's mean (its intercept), then one slope
    for i in np.unique(g):
        m = g == i
        x[m] -= x[m].mean()
        yv[m] -= yv[m].mean()
    sxx = float(np.dot(x, x))
    if not sxx > 0:
        raise IdentificationError(f"{run.source}: the command does not move inside the constant-feed windows")
    gain = float(np.dot(x, yv) / sxx)
    r = yv - gain * x
    dof = max(x.size - 1 - len(xs), 1)
    std = float(np.sqrt(np.dot(r, r) / dof / sxx))
    return {"gain": gain, "std": std, "samples": int(x.size)}


def reversals(position_mm: np.ndarray, ts: float, *, step_mm: float = 1e-3, span_s: float = 0.01) -> np.ndarray:
    """Controller samples where the axis reverses: sign changes of its velocity over ``span_s``,
    counted only where it moved by more than two encoder steps ``step_mm`` either side (hysteresis)."""
    k = max(1, int(round(span_s / ts)))
    d = position_mm[k:] - position_mm[:-k]
    thr = 2 * step_mm
    sign = np.where(d > thr, 1, np.where(d < -thr, -1, 0))
    idx = np.flatnonzero(sign)
    if idx.size < 2:
        return np.zeros(0, dtype=int)
    flips = np.flatnonzero(np.diff(sign[idx]) != 0)
    return idx[flips + 1] + k // 2


def fit_limits(run, axis, frf, fit, band_hz, min_coherence, clock, *, windows, num, den, noise_ratio=float("nan")) -> list[str]:
    """What limited the fit, one line each: band, coherence, friction signature, clock, transients;
    and, where they say something, the model against the FRF's noise and poles the data do not place."""
    lines = []
    lo, hi = band_hz
    in_band = frf.band(lo, hi)
    share = float(fit.used.sum() / max(in_band.sum(), 1))
    f_ok = frf.f_hz[fit.used]
    lines.append(
        f"band: {lo:g}-{hi:g} Hz, {share * 100:.0f} % of it with coherence >= {min_coherence:g}"
        + (f" (coherent points {f_ok.min():.1f}-{f_ok.max():.1f} Hz)" if f_ok.size else "")
    )
    c = frf.coherence[in_band]
    fb = frf.f_hz[in_band]
    if c.size:
        bad = c < 0.9
        if bad.any():
            # the worst stretch, to say where the coherence is lost
            edges = np.linspace(lo, hi, 21)
            worst = max(range(20), key=lambda i: np.mean(bad[(fb >= edges[i]) & (fb < edges[i + 1])]) if np.any((fb >= edges[i]) & (fb < edges[i + 1])) else -1)
            lines.append(
                f"coherence: >= 0.9 on {np.mean(~bad) * 100:.0f} % of the band; lowest around {edges[worst]:.0f}-{edges[worst + 1]:.0f} Hz "
                f"(median {np.median(c[(fb >= edges[worst]) & (fb < edges[worst + 1])]):.2f} there)"
            )
        else:
            lines.append("coherence: >= 0.9 everywhere in the band")
    pos = run.encoder_mm[axis]
    rev = reversals(pos, run.ts)
    if windows:
        inside = sum(int(np.sum((rev >= a) & (rev < b))) for a, b in windows)
        lines.append(
            f"friction: the axis reverses {rev.size} times, {inside} of them inside the {len(windows)} analysed windows"
            + (" (the measured stretches see a constant friction)" if inside == 0 else ": there Coulomb friction jumps; lower the chirp velocity or raise the feed")
        )
    else:
        lines.append(
            f"friction: the axis reverses {rev.size} times during the test ({rev.size / max(run.duration_s, 1e-9):.0f} per second); "
            "at each reversal Coulomb friction jumps, which no linear model explains (a feed-chirp test, frf_test.design, keeps the axis moving one way)"
        )
    lines.append(
        f"clock: accelerometer offset {clock['offset_s'] * 1e3:.3f} ms (± {clock['offset_std_s'] * 1e3:.3f}), "
        f"drift {clock['drift_ppm']:.2f} ppm (± {clock['drift_std_ppm']:.2f}), {clock['method']}"
    )
    if np.isfinite(noise_ratio):
        lines.append(
            f"model: {noise_ratio:.2f} standard errors RMS from the FRF (1: within its noise)"
            + ("; it misses structure the data hold: a higher order (--scan) or a narrower band" if noise_ratio > 1.5 else "")
        )
    from workbench.identify.tffit import _R_MAX

    z = np.roots(np.asarray(den, dtype=float))
    pinned = z[np.abs(z) >= _R_MAX - 1e-4]
    if pinned.size:
        f_p = np.abs(np.angle(pinned)) / (2 * np.pi * run.ts)
        lines.append(
            f"poles: {pinned.size} on the fit's stability bound (|z| = {_R_MAX:g}, at {', '.join(f'{v:.0f}' for v in sorted(set(np.round(f_p))))} Hz): "
            + ("above the band, where no data hold the model: its response there is not to be trusted" if np.all(f_p > band_hz[1]) else "the fit pushed them there: try another order")
        )
    if windows:
        leak = edge_transients(run, axis, num, den, windows, band_hz)
        lines.append(
            f"transients: they make at most {leak * 100:.2g} % RMS error in a window's FRF over the band (ringing carried in or cut at its end)"
            + ("; lengthen settle_s" if leak > 0.01 else "")
        )
    return lines


def edge_transients(run, axis: str, num, den, windows, band_hz, *, tail_s: float = 10.0) -> float:
    """The largest error, over the windows, that transients make in a window's FRF over ``band_hz``,
    relative to the window's response there (RMS over the band): the response to earlier input
    carried into the window, and the response to the window's input that rings on past its end
    (what the transient-free analysis neglects). From the fitted model, noise-free."""
    from scipy.signal import lfilter

    xc = run.command_mm[axis]
    nt = int(round(tail_s / run.ts))
    b_pad = padded_numerator(num, den)
    worst = 0.0
    for a, b in windows:
        lo = max(a - nt, 0)
        seg = xc[lo : min(b + nt, xc.size)]
        uin = second_difference(np.concatenate([[seg[0]], seg, [seg[-1]]]), run.ts)  # uin[j]: centred on seg[j], as the FRF's u
        ka, kb = a - lo, b - lo
        inside = np.zeros_like(uin)
        inside[ka:kb] = uin[ka:kb]
        before = np.zeros_like(uin)
        before[:ka] = uin[:ka]
        y_in = lfilter(b_pad, den, inside)
        y_before = lfilter(b_pad, den, before)
        n = uin.size - ka
        f = np.fft.rfftfreq(n, run.ts)
        band = (f >= band_hz[0]) & (f <= band_hz[1])
        y_win = np.zeros(n)
        y_win[: kb - ka] = y_in[ka:kb]
        err = np.zeros(n)
        err[: kb - ka] = y_before[ka:kb]
        err[kb - ka :] -= y_in[kb:]
        ref = np.abs(np.fft.rfft(y_win)[band]) ** 2
        if not ref.sum() > 0:
            continue
        worst = max(worst, float(np.sqrt(np.sum(np.abs(np.fft.rfft(err)[band]) ** 2) / ref.sum())))
    return worst


def structural_modes(num, den, ts: float, *, max_damping: float = 0.3) -> list[tuple[float, float]]:
    """The model's lightly damped poles as ``(f_hz, zeta)`` pairs (one per complex pair), lightest first."""
    z = np.roots(np.asarray(den, dtype=float))
    s = np.log(z[np.imag(z) > 0].astype(complex)) / ts
    out = [(float(abs(v) / (2 * np.pi)), float(-v.real / abs(v))) for v in s]
    return sorted([m for m in out if m[1] < max_damping], key=lambda m: m[1])


def truth_check(model: AxisModel, run) -> dict | None:
    """The identified model against the truth a simulated log carries (``truth_*`` metadata), or None.

    ``num``, ``den``: the true model (descending powers of z).
    ``err_2_100``: ``||G - G_true|| / ||G_true||`` over 2-100 Hz (2000 points); ``err_coherent``: the
    same over the FRF's points of the band with coherence >= 0.9; the structural mode (the model's
    pole nearest the true mode pole): frequency and damping against the truth; the static gain of
    the model (and the encoders' measurement) against the truth.
    """
    import json

    extra = run.meta.extra
    if extra.get("truth_axis") != model.axis or "truth_num" not in extra:
        return None
    try:
        num_t = np.asarray(json.loads(extra["truth_num"]), dtype=float)
        den_t = np.asarray(json.loads(extra["truth_den"]), dtype=float)
    except (ValueError, TypeError):
        return None
    ts = model.ts
    hi = min(100.0, 0.5 / ts * 0.999)
    w = 2 * np.pi * np.linspace(2.0, hi, 2000)
    g_t = discrete_response(num_t, den_t, ts, w)
    g = model.response(w)
    out = {"num": [float(v) for v in num_t], "den": [float(v) for v in den_t], "err_2_100": float(np.linalg.norm(g - g_t) / np.linalg.norm(g_t))}
    if model.frf is not None:
        sel = model.frf.band(*model.band_hz) & (model.frf.coherence >= 0.9)
        if sel.any():
            gt_c = discrete_response(num_t, den_t, ts, model.frf.omega[sel])
            out["err_coherent"] = float(np.linalg.norm(model.response(model.frf.omega[sel]) - gt_c) / np.linalg.norm(gt_c))
            out["coherent_share"] = float(np.mean(model.frf.coherence[model.frf.band(*model.band_hz)] >= 0.9))
            b = model.frf.band(2.0, hi) & np.isfinite(model.frf.h1)  # where the test gave an estimate
            if b.any():
                g_b = discrete_response(num_t, den_t, ts, model.frf.omega[b])
                out["frf_err_2_100"] = float(np.linalg.norm(model.frf.h1[b] - g_b) / np.linalg.norm(g_b))
    top = model.band_hz[1]
    if top < 0.5 / ts * 0.99:  # above the band, where no data hold the model: to the Nyquist frequency
        w_up = 2 * np.pi * np.linspace(top, 0.5 / ts * 0.999, 200)
        g_up = discrete_response(num_t, den_t, ts, w_up)
        out["err_above_band"] = float(np.linalg.norm(model.response(w_up) - g_up) / np.linalg.norm(g_up))
    g1_t = float(np.sum(num_t) / np.sum(den_t))
    out["static_gain_true"] = g1_t
    out["static_gain"] = float(np.sum(model.num) / np.sum(model.den))
    out["static_gain_err"] = out["static_gain"] / g1_t - 1
    if model.static_gain_measured is not None:
        out["static_gain_measured_err"] = model.static_gain_measured["gain"] / g1_t - 1
    if "truth_mode_hz" in extra:
        f_t, z_t = float(extra["truth_mode_hz"]), float(extra["truth_mode_damping"])
        s_t = 2 * np.pi * f_t * complex(-z_t, np.sqrt(1 - z_t**2))
        z = np.roots(model.den)
        z = z[np.imag(z) > 0]
        out["mode_true_hz"], out["mode_true_damping"] = f_t, z_t
        if z.size:
            s = np.log(z.astype(complex)) / ts
            best = s[np.argmin(np.abs(s - s_t))]
            f_i, z_i = float(abs(best) / (2 * np.pi)), float(-best.real / abs(best))
            out |= {"mode_hz": f_i, "mode_damping": z_i, "mode_hz_err": f_i / f_t - 1, "mode_damping_err": z_i / z_t - 1}
    return out

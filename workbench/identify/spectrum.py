"""Spectra of recorded signals: sampling, Welch PSD, spectrogram, resonance peaks, notes (issue 36).

Works on plain arrays (the readers and their profiles are elsewhere): a time column ``t_s`` (N,)
in s and channels ``values`` as ``{name: (N,) array}`` in the channel's unit (for example mm/s²
for a Klipper accelerometer log). Frequencies are ``f_hz`` (F,); power spectral densities are
one-sided, in (unit)²/Hz, so that ``sum(psd) * df`` is the channel's variance.

- :func:`sampling`: the rate a log really has (real rates are not round: a Klipper LIS2DW log
  runs at about 394 Hz), its jitter and its gaps.
- :func:`welch_psd`: Welch's averaged periodogram (Hann window, 50 % overlap, mean removed per
  segment). **Time stamps:** the samples are taken as uniform at the measured mean rate
  (:func:`sampling`'s ``rate_hz``), as Klipper does. A sensor that samples on its own crystal and
  whose time stamps are reconstructed by a host carries jitter in the stamps, not in the samples;
  resampling onto a uniform grid by interpolation would then low-pass the signal and add nothing
  (linear interpolation onto another rate keeps ``2/3 + cos(2πf/rate)/3`` of a tone's power:
  −3.7 dB at 150 Hz for a 394 Hz log). :func:`resample_uniform` exists for the other case (samples really taken at irregular
  times); ``tests/test_spectrum.py`` measures both consequences. Gaps (:attr:`Sampling.gaps`) are
  not bridged: cut the log at a gap first.
- :func:`spectrogram`: time × frequency power in dB, for the viewer.
- :func:`find_peaks`: resonances in a PSD (ours or one another tool computed, e.g. Klipper's
  ``freq,psd_x,psd_y,psd_z,psd_xyz`` table): selected by prominence in dB; the frequency of the
  maximum refined by a least-squares parabola on the log-PSD; the damping ratio (and a natural
  frequency) by a single-degree-of-freedom fit to the log-PSD around the peak, started from the
  half-power bandwidth (the PSD of an acceleration is ``|H|²``: its half-power points are where
  it halves); NaN when the half-power band is not resolved by the frequency grid.
- :func:`notes`: Nyquist frequency, energy near Nyquist (aliasing risk), where content above
  Nyquist folds back (:func:`alias_frequency`), the band.
- :func:`quantization_step`, :func:`gravity_offset`: properties of raw accelerometer logs
  (an ADC step; gravity included, sensor possibly upside down).
- :func:`psd_figure`: the PSD on a log axis with the peaks marked (a matplotlib ``Figure``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from workbench.errors import LogDataError, LogSchemaError

#: the Welch window of :func:`welch_psd` and :func:`spectrogram`
WINDOW = "hann"
#: segment length when none is asked for (s): 2 s gives ~0.5 Hz bins, enough to resolve the
#: half-power band of a lightly damped (ζ ≥ 0.01) mode above ~25 Hz
DEFAULT_SEGMENT_S = 2.0
#: a time step longer than this many median periods is a gap
GAP_PERIODS = 1.5
#: the fewest samples a spectrum is computed from
MIN_SAMPLES = 32


# ----------------------------------------------------------------------------------------------
# sampling
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sampling:
    """How a time column is really sampled.

    ``rate_hz``: the mean rate ``(N − 1) / (t_last − t_first)``; ``period_s``: the median step;
    ``jitter``: RMS of ``(Δt − period_s) / period_s`` over the steps that are not gaps
    (dimensionless, 0.004 = 0.4 %); ``gaps``: ``(i, Δt_s)`` for each step ``t[i+1] − t[i]``
    longer than :data:`GAP_PERIODS` periods; ``n``: samples; ``duration_s``: ``t_last − t_first``.
    """

    n: int
    rate_hz: float
    period_s: float
    jitter: float
    gaps: tuple[tuple[int, float], ...]
    duration_s: float

    @property
    def nyquist_hz(self) -> float:
        """Half the mean rate (Hz)."""
        return 0.5 * self.rate_hz

    def summary(self) -> str:
        """One line, e.g. ``50544 samples over 128.3 s at 393.98 Hz (median period 2.539 ms, jitter 0.40 %), no gaps``."""
        gaps = f"{len(self.gaps)} gap{'s' if len(self.gaps) != 1 else ''} (longest {max(g[1] for g in self.gaps) * 1e3:.1f} ms)" if self.gaps else "no gaps"
        return f"{self.n} samples over {self.duration_s:.1f} s at {self.rate_hz:.2f} Hz (median period {self.period_s * 1e3:.4g} ms, jitter {self.jitter * 100:.2f} %), {gaps}"


def _finite_1d(name: str, v, *, where: str = "") -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim != 1:
        raise LogDataError(f"{where}{name}: expected a 1-D array (N,), found shape {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise LogDataError(f"{where}{name}: {'NaN' if np.isnan(a[bad[0]]) else 'inf'} at sample {bad[0]} ({bad.size} non-finite in all); drop or interpolate those samples first")
    return a


def sampling(t_s) -> Sampling:
    """Measure the sampling of a time column ``t_s`` (N,) in s.

    Raises :class:`LogDataError` for fewer than 2 samples, NaN/inf, or stamps that repeat or go
    backwards (the message gives the first such sample).
    """
    t = _finite_1d("t_s", t_s)
    if t.size < 2:
        raise LogDataError(f"t_s: {t.size} sample{'s' if t.size != 1 else ''}, need at least 2 to measure a rate")
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise LogDataError(f"t_s: time stamps {'repeat' if dt[i - 1] == 0 else 'go backwards'} at sample {i} (t[{i - 1}] = {t[i - 1]:.6f} s, t[{i}] = {t[i]:.6f} s); sort the rows or drop the duplicates")
    period = float(np.median(dt))
    gap = dt > GAP_PERIODS * period
    ok = dt[~gap]
    jitter = float(np.sqrt(np.mean(((ok - period) / period) ** 2))) if ok.size else 0.0
    gaps = tuple((int(i), float(dt[i])) for i in np.flatnonzero(gap))
    duration = float(t[-1] - t[0])
    return Sampling(n=int(t.size), rate_hz=(t.size - 1) / duration, period_s=period, jitter=jitter, gaps=gaps, duration_s=duration)


def resample_uniform(t_s, values: dict[str, np.ndarray], *, rate_hz: float | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Linear interpolation onto a uniform grid from ``t_s[0]`` at ``rate_hz`` (default: the mean rate).

    Returns ``(t_uniform_s (M,), {channel: (M,)})``. Only right when the samples were really taken
    at the irregular times ``t_s``; interpolation low-passes (PSD × up to sinc⁴(f/rate)).
    """
    s = sampling(t_s)
    t = np.asarray(t_s, dtype=float)
    rate = s.rate_hz if rate_hz is None else float(rate_hz)
    if not rate > 0:
        raise LogDataError(f"rate_hz: expected a rate > 0 Hz, found {rate_hz}")
    n = int(math.floor(s.duration_s * rate + 1e-9)) + 1
    tu = t[0] + np.arange(n) / rate
    chans = _channels(values, n=t.size)
    return tu, {k: np.interp(tu, t, v) for k, v in chans.items()}


# ----------------------------------------------------------------------------------------------
# PSD and spectrogram
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Psd:
    """One-sided power spectral densities of several channels on one frequency grid.

    ``f_hz`` (F,) in Hz; ``psd[channel]`` (F,) in (unit)²/Hz; ``rate_hz``: the sampling rate
    used; ``window``: the window's name; ``segment_n`` / ``overlap_n``: samples per segment and
    of overlap; ``n_segments``: segments averaged; ``band_hz``: the band kept (Hz).
    """

    f_hz: np.ndarray
    psd: dict[str, np.ndarray]
    rate_hz: float
    window: str
    segment_n: int
    overlap_n: int
    n_segments: int
    band_hz: tuple[float, float]

    @property
    def df_hz(self) -> float:
        """Bin spacing (Hz)."""
        return self.rate_hz / self.segment_n

    @property
    def segment_s(self) -> float:
        """Segment length (s)."""
        return self.segment_n / self.rate_hz


def _channels(values: dict[str, np.ndarray], *, n: int | None = None) -> dict[str, np.ndarray]:
    if not isinstance(values, dict) or not values:
        raise LogSchemaError(f"values: expected a non-empty dict {{channel: (N,) array}}, found {type(values).__name__}{' (empty)' if isinstance(values, dict) else ''}")
    out = {str(k): _finite_1d(f"channel {k}", v) for k, v in values.items()}
    sizes = {k: v.size for k, v in out.items()}
    want = n if n is not None else next(iter(sizes.values()))
    for k, m in sizes.items():
        if m != want:
            raise LogDataError(f"channel {k}: {m} samples but {'the time column has' if n is not None else 'the first channel has'} {want}; give every channel the same samples")
    return out


def _check_rate(rate_hz) -> float:
    r = float(rate_hz)
    if not (math.isfinite(r) and r > 0):
        raise LogDataError(f"rate_hz: expected a finite rate > 0 Hz, found {rate_hz!r}; measure it with spectrum.sampling(t_s).rate_hz")
    return r


def _check_band(band_hz, nyquist_hz: float, *, what: str = "band_hz") -> tuple[float, float]:
    if band_hz is None:
        return 0.0, nyquist_hz
    lo, hi = (float(b) for b in band_hz)
    if not (0 <= lo < hi):
        raise LogDataError(f"{what} = ({lo:g}, {hi:g}) Hz: expected 0 <= low < high")
    if hi > nyquist_hz * (1 + 1e-3):  # 0.1 %: a Nyquist frequency rounded when written down is accepted
        raise LogDataError(f"{what} = ({lo:g}, {hi:g}) Hz: the high edge is above the Nyquist frequency {nyquist_hz:.6g} Hz; nothing above it was measured (lower it, or record faster)")
    return lo, min(hi, nyquist_hz)


def _segment_n(n: int, rate: float, segment_s: float | None) -> int:
    if n < MIN_SAMPLES:
        raise LogDataError(f"{n} samples: too few for a spectrum, need at least {MIN_SAMPLES}")
    if segment_s is None:
        return int(min(round(DEFAULT_SEGMENT_S * rate), n // 4 if n // 4 >= 16 else n))
    seg = int(round(float(segment_s) * rate))
    if seg < 8:
        raise LogDataError(f"segment_s = {segment_s:g} s: {seg} samples at {rate:.4g} Hz, need at least 8; lengthen the segment")
    if seg > n:
        raise LogDataError(f"segment_s = {segment_s:g} s: {seg} samples but the log has {n} ({n / rate:.3g} s); shorten the segment")
    return seg


def welch_psd(values: dict[str, np.ndarray], *, rate_hz: float, band_hz: tuple[float, float] | None = None, segment_s: float | None = None) -> Psd:
    """Welch PSD of each channel (samples taken as uniform at ``rate_hz``; see the module doc).

    ``values``: ``{channel: (N,)}`` in the channel's unit; ``rate_hz``: the measured mean rate
    (:func:`sampling`); ``band_hz``: ``(low, high)`` kept, within ``[0, Nyquist]`` (0.1 % over is taken as Nyquist; default all);
    ``segment_s``: segment length in s (default :data:`DEFAULT_SEGMENT_S`, at most a quarter of
    the log). Hann window, 50 % overlap, each segment's mean removed (gravity does not leak).
    Returns a :class:`Psd` in (unit)²/Hz.
    """
    from scipy.signal import welch

    rate = _check_rate(rate_hz)
    chans = _channels(values)
    n = next(iter(chans.values())).size
    seg = _segment_n(n, rate, segment_s)
    lo, hi = _check_band(band_hz, 0.5 * rate)
    overlap = seg // 2
    out = {}
    f = None
    for k, v in chans.items():
        f, p = welch(v, fs=rate, window=WINDOW, nperseg=seg, noverlap=overlap, detrend="constant", scaling="density")
        out[k] = p
    keep = (f >= lo - 1e-12) & (f <= hi + 1e-12)
    return Psd(
        f_hz=f[keep], psd={k: p[keep] for k, p in out.items()}, rate_hz=rate, window=WINDOW, segment_n=seg, overlap_n=overlap,
        n_segments=(n - overlap) // (seg - overlap), band_hz=(lo, hi),
    )  # fmt: skip


@dataclass(frozen=True)
class Spectrogram:
    """Short-time power of each channel: ``t_s`` (T,) segment centres in s from the first sample,
    ``f_hz`` (F,), ``power_db[channel]`` (F, T) in dB re 1 (unit)²/Hz; ``segment_n`` samples per
    segment, ``overlap_n`` of overlap, at ``rate_hz``."""

    t_s: np.ndarray
    f_hz: np.ndarray
    power_db: dict[str, np.ndarray]
    rate_hz: float
    segment_n: int
    overlap_n: int


def spectrogram(values: dict[str, np.ndarray], *, rate_hz: float, band_hz: tuple[float, float] | None = None, segment_s: float = 0.5, overlap: float = 0.5) -> Spectrogram:
    """Time × frequency PSD in dB of each channel (Hann window, mean removed per segment).

    ``segment_s``: segment length (s, default 0.5 s: the time resolution of a sweep);
    ``overlap``: fraction of a segment shared with the next, in [0, 1). The floor is 1e-30 (unit)²/Hz
    (−300 dB) so that an all-zero segment stays finite.
    """
    from scipy.signal import spectrogram as _spec

    rate = _check_rate(rate_hz)
    chans = _channels(values)
    n = next(iter(chans.values())).size
    seg = _segment_n(n, rate, segment_s)
    if not 0 <= overlap < 1:
        raise LogDataError(f"overlap = {overlap:g}: expected a fraction in [0, 1)")
    lo, hi = _check_band(band_hz, 0.5 * rate)
    nov = int(round(overlap * seg))
    out = {}
    f = t = None
    for k, v in chans.items():
        f, t, s = _spec(v, fs=rate, window=WINDOW, nperseg=seg, noverlap=nov, detrend="constant", scaling="density", mode="psd")
        out[k] = s
    keep = (f >= lo - 1e-12) & (f <= hi + 1e-12)
    return Spectrogram(t_s=t, f_hz=f[keep], power_db={k: 10 * np.log10(np.maximum(s[keep], 1e-30)) for k, s in out.items()}, rate_hz=rate, segment_n=seg, overlap_n=nov)


# ----------------------------------------------------------------------------------------------
# peaks
# ----------------------------------------------------------------------------------------------

#: ``Peak.method`` of :func:`find_peaks`: ζ from a single-degree-of-freedom fit (the usual case)
PEAK_METHOD = "f: parabola on log-PSD; ζ, f_n: SDOF fit to log-PSD over ±2.5 half-power half-widths"
#: ... f from the fit, ζ NaN: the half-power band is narrower than :data:`MIN_BANDWIDTH_BINS` bins
METHOD_FIT_F_ONLY = "f: parabola on log-PSD; f_n: SDOF fit; ζ: not resolved (half-power band under 4 bins)"
#: ... ζ from the half-power crossings alone (the fit did not converge)
METHOD_HALF_POWER = "f: parabola on log-PSD; ζ: half-power bandwidth"
#: ... ζ not resolved by the grid (NaN), f from the parabola
METHOD_UNRESOLVED = "f: parabola on log-PSD; ζ: not resolved by the frequency grid"
#: the parabola of :func:`find_peaks` is fitted to the bins within this of the maximum (dB): near
#: its top a resonance is a parabola in dB (a single mode: −1 dB at a third of the half-power band)
TOP_DB = 1.0
#: the narrowest half-power band (in bins) a damping ratio is given for: a window's own width
#: (Hann: 1.5 bins equivalent noise bandwidth) widens a band of 2 bins by ~20-30 %, of 4 by < ~10 %
MIN_BANDWIDTH_BINS = 4.0
#: the SDOF fit's half-width, in half-power half-widths ζ·f_n (±2.5: down to about −8.6 dB)
FIT_HALF_WIDTHS = 2.5


def _sdof_db(ff: np.ndarray, a_db: float, fn: float, zeta: float, k: float) -> np.ndarray:
    """The local mode model in dB: ``A · r^k / ((1 − r²)² + (2ζr)²)``, ``r = f/f_n``."""
    r = ff / fn
    return a_db + 10 * k * np.log10(r) - 10 * np.log10((1 - r * r) ** 2 + (2 * zeta * r) ** 2)


def _sdof_fit(f: np.ndarray, y_db: np.ndarray, *, fp: float, y_peak_db: float, h_hz: float, left: int, right: int) -> tuple[float, float, float] | None:
    """A single mode ``A · r^k / ((1 − r²)² + (2ζr)²)``, ``r = f/f_n``, fitted in dB (least
    squares) to the bins within ±:data:`FIT_HALF_WIDTHS`·ζ·f_n of the mode (between bins ``left``
    and ``right``). The tilt ``k`` (free in [−8, 8]) takes the spectrum's slope: 4 for an
    acceleration response to a white force, 0 for a displacement, or a sloping background. The
    window follows the fit (3 passes, starting from the half-power half-width ``h_hz`` at ``fp``).
    Returns ``(ζ, f_n_hz, rms_db)``: the damping ratio, the natural frequency and the RMS of the
    fit's residual (dB: large when the peak is not one mode); None if fewer than 6 bins or the fit
    does not converge inside its bounds."""
    from scipy.optimize import least_squares

    zeta = h_hz / fp
    fn = fp
    a_db = y_peak_db + 10 * math.log10(4 * zeta * zeta)
    k = 0.0
    for _ in range(3):
        half = FIT_HALF_WIDTHS * zeta * fn
        sel = np.arange(left, right + 1)
        sel = sel[(np.abs(f[sel] - fn) <= half) & (f[sel] > 0)]  # r = f/f_n > 0: the model's log needs it (a table's 0 Hz bin)
        if sel.size < 6:
            return None
        ff, yy = f[sel], y_db[sel]

        def resid(p, ff=ff, yy=yy):
            return _sdof_db(ff, p[0], p[1], math.exp(p[2]), p[3]) - yy

        lo = [-np.inf, float(ff[0]), math.log(1e-4), -8.0]
        hi = [np.inf, float(ff[-1]), math.log(0.7), 8.0]
        x0 = [a_db, float(np.clip(fn, ff[0], ff[-1])), float(np.clip(math.log(zeta), lo[2], hi[2])), float(np.clip(k, -8, 8))]
        res = least_squares(resid, x0, bounds=(lo, hi))
        if not res.success:
            return None
        a_db, fn, zeta, k = float(res.x[0]), float(res.x[1]), float(math.exp(res.x[2])), float(res.x[3])
        if not (1.0001e-4 < zeta < 0.6999) or not (ff[0] < fn < ff[-1]):
            return None
    return zeta, fn, float(np.sqrt(np.mean(res.fun**2)))


@dataclass(frozen=True)
class Peak:
    """A resonance in a PSD: ``channel``; ``f_hz``: where the PSD is largest (Hz, refined by a
    parabola on the log-PSD: model-free); ``damping_ratio`` ζ (NaN when the grid does not resolve
    it); ``amplitude``: the PSD at ``f_hz`` ((unit)²/Hz, from the parabola); ``prominence_db``
    above the higher of its two bases; ``f_n_hz``: the natural frequency of the single-mode fit
    (Hz, NaN without a fit); ``fit_rms_db``: that fit's RMS residual (dB; a few dB means the peak
    is not one mode, and ζ and f_n describe a mixture); ``half_power_hz``: ``(f₁, f₂)`` where the
    PSD first falls to half (NaN if not found); ``method``: how f and ζ were found."""

    channel: str
    f_hz: float
    damping_ratio: float
    amplitude: float
    prominence_db: float
    f_n_hz: float = math.nan
    fit_rms_db: float = math.nan
    half_power_hz: tuple[float, float] = (math.nan, math.nan)
    method: str = METHOD_UNRESOLVED


def _half_power_side(f: np.ndarray, y_db: np.ndarray, i: int, level_db: float, peak_db: float, step: int, stop: int) -> float:
    """Frequency where ``y_db`` first falls below ``level_db`` walking from bin ``i`` by ``step``
    (linear interpolation in dB between the bracketing bins); NaN if it leaves ``[.., stop]`` or
    rises above the peak first (another, larger resonance)."""
    j = i
    while True:
        k = j + step
        if (step > 0 and k > stop) or (step < 0 and k < stop):
            return math.nan
        if y_db[k] > peak_db:
            return math.nan
        if y_db[k] < level_db:
            a = (y_db[j] - level_db) / (y_db[j] - y_db[k])
            return float(f[j] + a * (f[k] - f[j]))
        j = k


def find_peaks(
    f_hz,
    psd: dict[str, np.ndarray],
    *,
    band_hz: tuple[float, float] | None = None,
    max_peaks: int = 5,
    prominence_db: float = 6.0,
) -> list[Peak]:
    """Resonance peaks of each channel's PSD, largest PSD first (across channels).

    ``f_hz`` (F,) strictly increasing (need not be uniform: a table printed with rounded
    frequencies is fine); ``psd[channel]`` (F,) ≥ 0 in (unit)²/Hz; ``band_hz``: only peaks whose
    bin is inside, and the half-power search stays inside; ``max_peaks`` per channel;
    ``prominence_db``: a peak must stand this far above the higher of its two bases (10·log10), so
    that estimation ripple (about 4.3/√segments dB) is not a peak.

    Frequency ``f_hz``: vertex of a least-squares parabola in (f, dB) through the contiguous bins
    within :data:`TOP_DB` of the local maximum (at least the three around it): where the PSD is
    largest, whatever the peak's shape. Half-power points f₁, f₂: where the PSD first falls 3.01 dB
    (to half) below the vertex, walking out (dB-linear interpolation). Damping: a fit of one mode
    ``A·r^k / ((1 − r²)² + (2ζr)²)`` (``r = f/f_n``, tilt ``k`` free) in dB to the bins within
    ±2.5 ζ·f_n, started from the half-power band (raw crossings are pulled in by the estimate's
    ripple; the fit uses all bins). ``f_n_hz`` is the fit's natural frequency (below ``f_hz`` by
    about ζ²: 4 % at ζ = 0.2). NaN damping when a side is not found before the band's edge or a
    larger neighbour, when the half-power band is narrower than two bins (no fit tried), or when
    the fitted band ``2ζ·f_n`` is under :data:`MIN_BANDWIDTH_BINS` bins (the window's own width
    would dominate); the half-power bandwidth ``(f₂ − f₁) / (2 f_hz)`` is used only if the fit
    does not converge. ``Peak.method`` says which.
    """
    from scipy.signal import find_peaks as _find

    f = _finite_1d("f_hz", f_hz)
    if f.size < 3:
        raise LogDataError(f"f_hz: {f.size} frequencies, need at least 3 to find a peak")
    if np.any(np.diff(f) <= 0):
        i = int(np.flatnonzero(np.diff(f) <= 0)[0]) + 1
        raise LogDataError(f"f_hz: not strictly increasing at bin {i} ({f[i - 1]:g} Hz then {f[i]:g} Hz); sort the table")
    chans = _channels(psd, n=f.size)
    if max_peaks < 1:
        raise LogDataError(f"max_peaks = {max_peaks}: expected at least 1")
    lo, hi = _check_band(band_hz, math.inf) if band_hz is not None else (float(f[0]), float(f[-1]))
    if band_hz is not None and (hi < f[0] or lo > f[-1]):
        raise LogDataError(f"band_hz = ({lo:g}, {hi:g}) Hz: outside the spectrum's {f[0]:g} to {f[-1]:g} Hz")
    inside = np.flatnonzero((f >= lo) & (f <= hi))
    if inside.size < 3:
        raise LogDataError(f"band_hz = ({lo:g}, {hi:g}) Hz: {inside.size} bins inside, need at least 3")
    a, b = int(inside[0]), int(inside[-1])
    peaks: list[Peak] = []
    for ch, p in chans.items():
        if np.any(p < 0):
            raise LogDataError(f"channel {ch}: negative PSD at bin {int(np.flatnonzero(p < 0)[0])}; a PSD is ≥ 0")
        top = float(p[a : b + 1].max())
        if top <= 0:
            continue
        y = 10 * np.log10(np.maximum(p, top * 1e-15))
        idx, props = _find(y[a : b + 1], prominence=prominence_db)
        idx = idx + a
        order = np.argsort(-y[idx])[:max_peaks]
        for i, prom in zip(idx[order], props["prominences"][order]):
            i = int(i)
            f0, y0 = f[i], y[i]
            # least-squares parabola in (f, dB) through the contiguous bins within TOP_DB of the
            # maximum, at least the three around it (any grid spacing)
            j0, j1 = i - 1, i + 1
            while j0 - 1 >= a and y[j0 - 1] >= y0 - TOP_DB:
                j0 -= 1
            while j1 + 1 <= b and y[j1 + 1] >= y0 - TOP_DB:
                j1 += 1
            j0, j1 = max(j0, 0), min(j1, f.size - 1)
            xs = f[j0 : j1 + 1] - f0
            ca, cb, cc = np.polyfit(xs, y[j0 : j1 + 1], 2)
            if ca < 0:
                # the vertex stays between the maximum bin's neighbours: on a coarse grid with a
                # skewed top, a parabola through every bin within TOP_DB can put it bins away
                # from the maximum (measured: 2.6 bins on a Klipper table), where the PSD is lower
                xv = float(np.clip(-cb / (2 * ca), max(xs[0], f[max(i - 1, 0)] - f0), min(xs[-1], f[min(i + 1, f.size - 1)] - f0)))
                yv = float(max(cc + cb * xv + ca * xv * xv, y0))
            else:
                xv, yv = 0.0, float(y0)
            fp = float(f0 + xv)
            level = yv - 10 * math.log10(2.0)
            f1 = _half_power_side(f, y, i, level, yv + 1e-9, -1, a)
            f2 = _half_power_side(f, y, i, level, yv + 1e-9, +1, b)
            df = 0.5 * (f[i + 1] - f[i - 1])
            sides = [abs(x - fp) for x in (f1, f2) if math.isfinite(x)]
            h0 = float(np.mean(sides)) if sides else math.nan  # half the half-power bandwidth, Hz
            # the fit stays between this peak and its neighbours (half way), inside the band
            others = idx[idx != i]
            left = max(a, int((i + others[others < i].max()) // 2) if np.any(others < i) else a)
            right = min(b, int(-(-(i + others[others > i].min()) // 2)) if np.any(others > i) else b)
            zeta, method, f_n, rms_db = math.nan, METHOD_UNRESOLVED, math.nan, math.nan
            if math.isfinite(h0) and 2 * h0 >= 2 * df:
                fit = _sdof_fit(f, y, fp=fp, y_peak_db=yv, h_hz=h0, left=left, right=right)
                if fit is not None:
                    z_fit, f_n, rms_db = fit
                    if 2 * z_fit * f_n >= MIN_BANDWIDTH_BINS * df:
                        zeta, method = z_fit, PEAK_METHOD
                    else:
                        method = METHOD_FIT_F_ONLY
                elif len(sides) == 2 and f2 - f1 >= MIN_BANDWIDTH_BINS * df:
                    zeta, method = (f2 - f1) / (2 * fp), METHOD_HALF_POWER
            peaks.append(Peak(channel=ch, f_hz=fp, damping_ratio=float(zeta), amplitude=float(10 ** (yv / 10)), prominence_db=float(prom), f_n_hz=float(f_n), fit_rms_db=float(rms_db), half_power_hz=(f1, f2), method=method))
    peaks.sort(key=lambda pk: -pk.amplitude)
    return peaks


# ----------------------------------------------------------------------------------------------
# notes, aliasing
# ----------------------------------------------------------------------------------------------


def alias_frequency(f_hz: float, rate_hz: float) -> float:
    """Where a frequency ``f_hz`` appears after sampling at ``rate_hz``: ``|f − k·rate|`` folded into
    ``[0, rate/2]`` (Hz)."""
    rate = _check_rate(rate_hz)
    r = math.fmod(abs(float(f_hz)), rate)
    return float(min(r, rate - r))


def notes(rate_hz: float, psd: Psd, *, tones_hz=(), near_nyquist: float = 0.1, warn_fraction: float = 0.02) -> list[str]:
    """Plain-language notes on a spectrum's limits.

    The Nyquist frequency; per channel, the fraction of the PSD's energy in the top
    ``near_nyquist`` of the band below Nyquist (a warning, aliasing risk, when above
    ``warn_fraction``: content there probably continues above Nyquist and folds back); that
    content above Nyquist folds back, and where each of ``tones_hz`` (Hz, e.g. a motor or fan
    frequency) appears (:func:`alias_frequency`); the band and resolution of the PSD.
    """
    rate = _check_rate(rate_hz)
    nyq = 0.5 * rate
    out = [f"Nyquist frequency {nyq:.6g} Hz (half the rate {rate:.6g} Hz): nothing above it is measured."]
    f = psd.f_hz
    edge = (1 - near_nyquist) * nyq
    if f.size and f[-1] >= edge:
        df = np.gradient(f) if f.size > 1 else np.ones(1)
        for ch, p in psd.psd.items():
            total = float(np.sum(p * df))
            near = float(np.sum((p * df)[f >= edge]))
            frac = near / total if total > 0 else 0.0
            if frac > warn_fraction:
                out.append(f"channel {ch}: {frac * 100:.1f} % of the energy lies within {near_nyquist * 100:.0f} % of Nyquist ({edge:.4g} to {nyq:.4g} Hz): aliasing risk, content above Nyquist probably folds back into the spectrum unless the sensor filters it.")
            else:
                out.append(f"channel {ch}: {frac * 100:.2g} % of the energy within {near_nyquist * 100:.0f} % of Nyquist ({edge:.4g} to {nyq:.4g} Hz): little aliasing risk.")
    else:
        out.append(f"the spectrum stops at {f[-1]:.4g} Hz, below {edge:.4g} Hz: energy near Nyquist not assessed." if f.size else "empty spectrum")
    out.append(f"content above Nyquist is not lost but folds back: a frequency f appears at |f − k·{rate:.6g}| (e.g. {1.2 * nyq:.4g} Hz appears at {alias_frequency(1.2 * nyq, rate):.4g} Hz).")
    for tone in tones_hz:
        a = alias_frequency(tone, rate)
        out.append(f"{float(tone):.6g} Hz {'is below Nyquist: seen where it is' if abs(tone) <= nyq else f'is above Nyquist: appears at {a:.4g} Hz'}.")
    out.append(f"band {psd.band_hz[0]:.4g} to {psd.band_hz[1]:.4g} Hz, bins of {psd.df_hz:.4g} Hz ({psd.window} window, {psd.segment_s:.3g} s segments, {psd.n_segments} averaged).")
    return out


# ----------------------------------------------------------------------------------------------
# raw accelerometer logs
# ----------------------------------------------------------------------------------------------


def quantization_step(values) -> float:
    """The ADC step of a quantized channel (its unit): the step of which every difference between
    distinct values is an integer multiple.

    Distinct values closer than 1e-7 of the range are merged (float or print noise); the step is
    then refined over all differences that are within 0.1 of a multiple of the smallest,
    ``sum(d) / sum(round(d / d_min))``. NaN when the data are not on a grid (fewer than 90 % of
    the differences are such multiples). Raises :class:`LogDataError` for fewer than 2 distinct values.
    """
    v = _finite_1d("values", np.ravel(np.asarray(values, dtype=float)))
    u = np.unique(v)
    if u.size < 2:
        raise LogDataError(f"values: {u.size} distinct value{'s' if u.size != 1 else ''}, need at least 2 to measure a step")
    tol = 1e-7 * float(u[-1] - u[0])
    d = np.diff(u)
    # merge near-duplicates: keep only differences above the tolerance (adjacent merges add up)
    keep = np.concatenate([[True], d > tol])
    groups = np.cumsum(keep) - 1
    centres = np.bincount(groups, weights=u) / np.bincount(groups)
    if centres.size < 2:
        raise LogDataError("values: all values equal within float noise; no step to measure")
    d = np.diff(centres)
    d_min = float(d.min())
    m = np.round(d / d_min)
    ok = np.abs(d / d_min - m) < 0.1
    if ok.mean() < 0.9:
        return math.nan
    return float(d[ok].sum() / m[ok].sum())


@dataclass(frozen=True)
class Gravity:
    """Gravity seen by a resting (or slowly moving) accelerometer.

    ``mean[axis]``: the mean of each channel (its unit); ``magnitude``: ``|mean|`` over the axes
    given (e.g. ~9807 mm/s²); ``angle_deg[axis]``: angle between the axis and the measured
    gravity vector (0°: the axis points along it, 180°: against it, as a sensor hung upside down
    reads z); ``tilt_deg``: angle between the gravity vector and the nearest ±axis (how far the
    mounting is from axis-aligned); ``down``: that axis with its sign (e.g. ``"-z"``).
    """

    mean: dict[str, float]
    magnitude: float
    angle_deg: dict[str, float]
    tilt_deg: float
    down: str = field(default="")


def gravity_offset(accel: dict[str, np.ndarray]) -> Gravity:
    """Mean per axis, ``|g|`` and the sensor's orientation from a raw accelerometer log
    ``{axis: (N,)}`` (gravity included; any unit, kept). Two or three axes."""
    chans = _channels(accel)
    if len(chans) < 2:
        raise LogSchemaError(f"accel: {len(chans)} axis ({', '.join(chans)}), need 2 or 3 to find gravity's direction")
    mean = {k: float(v.mean()) for k, v in chans.items()}
    vec = np.array(list(mean.values()))
    mag = float(np.linalg.norm(vec))
    if mag == 0:
        raise LogDataError("accel: every axis has mean 0; no gravity in the log (already removed?)")
    ang = {k: float(np.degrees(np.arccos(np.clip(m / mag, -1, 1)))) for k, m in mean.items()}
    k = max(mean, key=lambda a: abs(mean[a]))
    tilt = float(np.degrees(np.arccos(np.clip(abs(mean[k]) / mag, -1, 1))))
    return Gravity(mean=mean, magnitude=mag, angle_deg=ang, tilt_deg=tilt, down=("-" if mean[k] < 0 else "+") + k)


# ----------------------------------------------------------------------------------------------
# figure
# ----------------------------------------------------------------------------------------------


def psd_figure(psd: Psd | tuple[np.ndarray, dict[str, np.ndarray]], peaks=(), *, unit: str = "mm/s²", title: str = "", f_lim_hz: tuple[float, float] | None = None):
    """The PSD of each channel on a log axis against frequency (Hz), the ``peaks`` marked and
    labelled with f and ζ, as a matplotlib ``Figure`` (the caller saves and closes it; the report
    turns it into SVG with ``svg_figure``). ``psd``: a :class:`Psd` or ``(f_hz, {channel: psd})``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f, chans = (psd.f_hz, psd.psd) if isinstance(psd, Psd) else psd
    fig, ax = plt.subplots(figsize=(8.5, 4.8))
    colors = {}
    for j, (ch, p) in enumerate(chans.items()):
        pos = np.where(np.asarray(p) > 0, p, np.nan)
        (line,) = ax.semilogy(f, pos, lw=1.1, color=f"C{j % 10}", label=ch)
        colors[ch] = line.get_color()
    for pk in peaks:
        if pk.channel not in colors:
            continue
        ax.plot([pk.f_hz], [pk.amplitude], "v", color=colors[pk.channel], ms=7, mec="k", mew=0.6)
        z = f", ζ {pk.damping_ratio:.3f}" if math.isfinite(pk.damping_ratio) else ""
        ax.annotate(f"{pk.f_hz:.1f} Hz{z}", (pk.f_hz, pk.amplitude), textcoords="offset points", xytext=(4, 6), fontsize=8, color=colors[pk.channel])
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel(f"PSD (({unit})²/Hz)")
    if f_lim_hz is not None:
        ax.set_xlim(*f_lim_hz)
    else:
        ax.set_xlim(float(f[0]), float(f[-1]))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig

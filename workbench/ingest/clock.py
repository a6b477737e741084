"""Accelerometer clock alignment and resampling to the controller grid.

The accelerometer is logged by a device with its own clock. The model is affine,
``t_dev = offset_s + (1 + drift_ppm 1e-6) t_s`` (the convention of the machine file), and both
parameters are estimated from the data by matching the accelerometer to the acceleration derived
from the encoders, ``a_enc[k] = (y[k+1] - 2 y[k] + y[k-1]) / Ts^2``:

1. both signals are band-passed with the same zero-phase filter (default 1–100 Hz; removes the
   accelerometer bias and the encoder quantization noise above the band). Both sensors see the
   same position through symmetric kernels (second differences, triangle means), so the only
   phase between them is the clock;
2. **coarse offset**: cross-correlation (FFT) of the two over the whole run, at the controller
   rate, refined to a fraction of a sample by a parabola through the peak;
3. **sliding segments** (default 10 s, half overlapping): Gauss–Newton on the delay of each
   segment, with a gain per axis; a weighted line through the segment delays gives offset and drift;
4. **refinement**: Gauss–Newton on (offset, drift, gain per axis) over all samples.

The accelerometer is evaluated between its samples by a cubic spline of the filtered signal (the
accelerometer rate is several times the band). The standard errors account for the band-limited
(correlated) residual by counting ``2 B / fs`` effective samples per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.errors import ClockAlignmentError
from workbench.ingest.schema import RunLog, validate_run


@dataclass(frozen=True)
class SegmentDelay:
    """Delay ``t_dev - t_s`` found in one segment of the run."""

    t_s: float  # segment centre, controller time (s)
    delay_s: float
    std_s: float
    snr: float  # RMS of the fitted signal over RMS of the residual
    used: bool  # kept for the line fit


@dataclass(frozen=True)
class ClockEstimate:
    """``t_dev = offset_s + (1 + drift_ppm 1e-6) t_s``, with standard errors and the evidence.

    ``segments`` holds the per-segment delays (for a plot of delay vs time); ``residual_rel`` is
    the RMS residual of the final fit relative to the RMS band-passed accelerometer signal.
    """

    offset_s: float
    drift_ppm: float
    offset_std_s: float
    drift_std_ppm: float
    residual_rel: float
    band_hz: tuple[float, float]
    gains: dict[str, float]
    segments: tuple[SegmentDelay, ...]
    samples_used: int
    notch_hz: tuple[float, ...] = ()
    drift_fixed: bool = False
    t_mean_s: float = 0.0  # mean controller time of the samples used
    delay_std_s: float = 0.0  # standard error of the delay at t_mean_s (smallest there)
    method: str = "sampled"  # how the accelerometer was made comparable with the encoders (see _Signals)

    @property
    def scale(self) -> float:
        return 1.0 + self.drift_ppm * 1e-6

    def device_time(self, t_s: np.ndarray) -> np.ndarray:
        return self.offset_s + self.scale * np.asarray(t_s)

    def controller_time(self, t_dev_s: np.ndarray) -> np.ndarray:
        return (np.asarray(t_dev_s) - self.offset_s) / self.scale

    def summary(self) -> str:
        used = sum(s.used for s in self.segments)
        return (
            f"offset {self.offset_s * 1e3:.4f} ms (± {self.offset_std_s * 1e3:.4f}), drift {self.drift_ppm:.3f} ppm "
            f"({'fixed' if self.drift_fixed else f'± {self.drift_std_ppm:.3f}'}); {used}/{len(self.segments)} segments, residual {self.residual_rel * 100:.1f} % "
            f"of the signal, band {self.band_hz[0]:g}-{self.band_hz[1]:g} Hz"
            + (f", notches at {', '.join(f'{f:.1f}' for f in self.notch_hz)} Hz" if self.notch_hz else "")
        )


def encoder_acceleration(run: RunLog) -> dict[str, np.ndarray]:
    """Second difference of the encoders, axis -> (N,) m/s² (the first and last sample are NaN)."""
    out = {}
    for a, y in run.encoder_mm.items():
        acc = np.full(y.size, np.nan)
        acc[1:-1] = (y[2:] - 2.0 * y[1:-1] + y[:-2]) * (1e-3 / run.ts**2)
        out[a] = acc
    return out


def _filter(x: np.ndarray, fs: float, band: tuple[float, float], notches: tuple[float, ...]) -> np.ndarray:
    """Zero-phase band-pass (Butterworth, 4th order) and notches (Q = 10), applied forward-backward."""
    from scipy.signal import butter, iirnotch, sosfiltfilt, tf2sos

    sos = [butter(4, band, btype="bandpass", fs=fs, output="sos")]
    for f0 in notches:
        if f0 < 0.45 * fs:
            b, a = iirnotch(f0, 10.0, fs=fs)
            sos.append(tf2sos(b, a))
    return sosfiltfilt(np.vstack(sos), x)


def _uniform(run: RunLog, where: str) -> tuple[np.ndarray, dict[str, np.ndarray], float]:
    """Accelerometer on a uniform device grid at its median rate (identity when already uniform)."""
    from scipy.interpolate import CubicSpline

    t = run.accel_t_dev_s
    period = float(np.median(np.diff(t)))
    n = int(np.floor((t[-1] - t[0]) / period)) + 1
    grid = t[0] + np.arange(n) * period
    if grid.size == t.size and np.allclose(grid, t, rtol=0, atol=1e-6 * period):
        return t, dict(run.accel_m_s2), period
    return grid, {a: CubicSpline(t, v)(grid) for a, v in run.accel_m_s2.items()}, period


def spindle_harmonics_hz(run: RunLog, top_hz: float) -> tuple[float, ...]:
    """Multiples of the spindle frequency below ``top_hz`` (none when the spindle is off)."""
    rpm = float(np.median(run.spindle_rpm)) if run.spindle_rpm is not None else (run.meta.spindle_rpm or 0.0)
    if run.meta.scenario != "machining" or rpm <= 0:
        return ()
    f = rpm / 60.0
    return tuple(k * f for k in range(1, int(top_hz / f) + 1))


#: upper band edges tried when ``band_hz`` is not given; the one with the smallest standard errors wins
BAND_CANDIDATES_HZ = (20.0, 50.0, 100.0)
COARSE_TOP_HZ = 20.0
COARSE_CANDIDATES = 8  # correlation peaks fitted before the coarse offset is chosen
COARSE_PEAK_FRACTION = 0.5  # of the tallest peak's height


def estimate_clock(
    run: RunLog,
    *,
    band_hz: tuple[float, float] | None = None,
    segment_s: float = 10.0,
    max_offset_s: float | None = None,
    notch_hz: tuple[float, ...] | None = None,
    drift_ppm: float | None = None,
) -> ClockEstimate:
    """Estimate the accelerometer clock's offset and drift against the controller clock.

    ``band_hz`` fixes the band; by default bands from 1 Hz up to each of :data:`BAND_CANDIDATES_HZ`
    are tried and the one with the smallest standard errors (relative to 0.2 ms and 5 ppm) is kept:
    slow runs have their motion low, and above it only encoder quantization noise. ``notch_hz``
    (default: the spindle harmonics of a machining run) are removed from both signals: periodic
    cutting vibration would make the correlation ambiguous by whole spindle periods.
    ``max_offset_s`` bounds the coarse search (default: any offset at which the records overlap).
    ``drift_ppm`` fixes the drift (e.g. measured on a long FRF test with the same device: a
    crystal's drift is stable for hours) and estimates the offset alone — the better choice for
    short runs with little motion, where the drift is poorly determined (see its standard error).
    Raises :class:`ClockAlignmentError` without an accelerometer stream, across controller gaps,
    or when the run has too little motion to see the clock.
    """
    where = run.source
    if not run.has_accel:
        raise ClockAlignmentError(f"{where}: no accelerometer stream to align")
    q_ctrl, _ = validate_run(run, where=where)
    if q_ctrl.gaps:
        g = q_ctrl.gaps[0]
        raise ClockAlignmentError(f"{where}: controller stream has a gap of {g.length_s * 1e3:.4g} ms at t = {g.t_s:.6f} s; align the parts either side separately")
    fs_c = 1.0 / run.ts
    t_dev, acc_dev, period_a = _uniform(run, where)
    fs_a = 1.0 / period_a
    top = 0.5 * min(fs_c, fs_a)
    bands = [tuple(band_hz)] if band_hz is not None else [(1.0, hi) for hi in BAND_CANDIDATES_HZ if hi < top]
    for lo, hi in bands:
        if not (0 < lo < hi < top):
            raise ClockAlignmentError(f"band_hz {(lo, hi)}: expected 0 < low < high < {top:g} Hz (half the slower rate)")
    notches = spindle_harmonics_hz(run, top) if notch_hz is None else tuple(notch_hz)
    t_c = run.t_s[1:-1]
    enc = {a: v[1:-1] for a, v in encoder_acceleration(run).items()}
    sig = _Signals(t_c, enc, t_dev, acc_dev, fs_c, fs_a, notches)

    # coarse offset in a low band: broad but unambiguous
    lo0 = min(b[0] for b in bands)
    coarse_band = (lo0, min(COARSE_TOP_HZ, max(b[1] for b in bands)))
    if t_c[-1] - t_c[0] <= LONG_RUN_S:
        offset0 = sig.coarse_offset(coarse_band, max_offset_s, where, drift_ppm)
        return _best_band(sig, bands, offset0, segment_s, where, drift_ppm, fixed_band=band_hz is not None)
    # a long run: over the whole of it the drift smears the correlation (20 ppm: 72 ms an hour), and
    # a program run again and again correlates as well at a whole repetition's lag; the first
    # HEAD_S of the run, records of the same span (a repetition's lag overlaps less), fix the offset
    # (where they show no motion: the whole run)
    i1 = int(np.searchsorted(t_c, t_c[0] + HEAD_S))
    j1 = int(np.searchsorted(t_dev, t_dev[0] + HEAD_S))
    head = _Signals(t_c[:i1], {a: v[:i1] for a, v in enc.items()}, t_dev[:j1], {a: v[:j1] for a, v in acc_dev.items()}, fs_c, fs_a, notches)
    try:
        offset0 = head.coarse_offset(coarse_band, max_offset_s, where, drift_ppm)
    except ClockAlignmentError:
        offset0 = sig.coarse_offset(coarse_band, max_offset_s, where, drift_ppm)
    return _long_run(sig, bands, offset0, segment_s, where, drift_ppm, fixed_band=band_hz is not None)


#: runs longer than this are aligned on :data:`LONG_RUN_WINDOWS` windows of :data:`LONG_RUN_WINDOW_S`
#: spread over the run (a line through their delays), not on every sample
LONG_RUN_S = 600.0
LONG_RUN_WINDOWS = 12
LONG_RUN_WINDOW_S = 30.0
HEAD_S = 120.0  # a long run's coarse offset from its first two minutes (150 ppm: 18 ms of drift there)


def _best_band(sig, bands, offset0, segment_s, where, drift_ppm, *, fixed_band) -> ClockEstimate:
    best = None
    for band in bands:
        try:
            est = sig.estimate(band, offset0, segment_s, where, drift_ppm)
        except ClockAlignmentError:
            if fixed_band or band == bands[-1] and best is None:
                raise
            continue
        score = (est.offset_std_s / 200e-6) ** 2 + (est.drift_std_ppm / 5.0) ** 2
        if best is None or score < best[0]:
            best = (score, est)
    return best[1]


def _long_run(sig, bands, offset0, segment_s, where, drift_ppm, *, fixed_band) -> ClockEstimate:
    """Delays of windows spread over a long run, each fitted with the drift held (0 or given),
    then a weighted line through them: the long baseline pins the drift."""
    t_c, t_dev = sig.t_c, sig.t_dev
    span = t_c[-1] - t_c[0]
    n_win = max(2, min(LONG_RUN_WINDOWS, int(span // LONG_RUN_WINDOW_S)))
    starts = t_c[0] + np.linspace(0.0, span - LONG_RUN_WINDOW_S, n_win)
    windows = []
    for w0 in starts:
        i0, i1 = np.searchsorted(t_c, [w0, w0 + LONG_RUN_WINDOW_S])
        j0, j1 = np.searchsorted(t_dev, [offset0 + t_c[i0] - 2.0, offset0 + t_c[i1 - 1] + 2.0])
        if j1 - j0 < 0.5 * LONG_RUN_WINDOW_S * sig.fs_a:  # the accelerometer's record does not cover this window
            continue
        sub = _Signals(t_c[i0:i1], {a: v[i0:i1] for a, v in sig.enc.items()}, t_dev[j0:j1], {a: v[j0:j1] for a, v in sig.acc.items()}, sig.fs_c, sig.fs_a, sig.notches)
        try:  # the whole-run coarse offset is smeared by the drift: search again in the window, near it
            lo0 = min(b[0] for b in bands)
            off_w = sub.coarse_offset((lo0, min(COARSE_TOP_HZ, max(b[1] for b in bands))), None, where, drift_ppm)
            est = _best_band(sub, bands, off_w, segment_s, where, drift_ppm, fixed_band=fixed_band)
        except ClockAlignmentError:
            continue
        delay = est.offset_s + est.drift_ppm * 1e-6 * est.t_mean_s
        windows.append((est.t_mean_s, delay, est))
    if len(windows) < 2:
        raise ClockAlignmentError(f"{where}: fewer than 2 of {n_win} windows of the run have enough motion to align the accelerometer clock")
    tt = np.array([w[0] for w in windows])
    dd = np.array([w[1] for w in windows])
    sd = np.array([max(w[2].delay_std_s, 1e-9) for w in windows])
    W = 1.0 / sd**2
    if drift_ppm is None:
        X = np.column_stack((np.ones_like(tt), tt))
        cov = np.linalg.inv(X.T @ (X * W[:, None]))
        coef = cov @ (X.T @ (W * dd))
        res = dd - X @ coef
        chi2 = float(np.sum(W * res**2) / max(len(tt) - 2, 1))
        cov = cov * max(chi2, 1.0)  # windows scatter more than their errors say: widen
        offset, drift = float(coef[0]), float(coef[1] * 1e6)
        off_std, drift_std = float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1]) * 1e6)
    else:
        slope = drift_ppm * 1e-6
        offset = float(np.sum(W * (dd - slope * tt)) / np.sum(W))
        off_std, drift, drift_std = float(np.sqrt(1.0 / np.sum(W))), float(drift_ppm), 0.0
    segs = tuple(SegmentDelay(t_s=w[0], delay_s=w[1], std_s=w[2].delay_std_s, snr=float(1.0 / max(w[2].residual_rel, 1e-12)), used=True) for w in windows)
    rel = float(np.mean([w[2].residual_rel for w in windows]))
    bands_used = sorted({w[2].band_hz for w in windows})
    gains = {a: float(np.mean([w[2].gains.get(a, np.nan) for w in windows])) for a in windows[0][2].gains}
    return ClockEstimate(
        offset_s=offset,
        drift_ppm=drift,
        offset_std_s=off_std,
        drift_std_ppm=drift_std,
        residual_rel=rel,
        band_hz=(min(b[0] for b in bands_used), max(b[1] for b in bands_used)),
        gains=gains,
        segments=segs,
        samples_used=int(sum(w[2].samples_used for w in windows)),
        notch_hz=sig.notches,
        drift_fixed=drift_ppm is not None,
        method=sig.mode,
    )


def cic_weights(ratio: int) -> np.ndarray:
    """(2r-1,) weights that turn triangle means of half-width h into one of half-width r h.

    ``tri_{rh} = sum_m w_m tri_h(. - m h)`` with ``w_m = (r - |m|) / r^2``: the second difference
    of the position over ``+-r h`` from second differences over ``+-h`` (a CIC-2 decimator).
    """
    return np.convolve(np.ones(ratio), np.ones(ratio)) / ratio**2


_KERNELS: dict = {}


def _kernel_table(half: int, beta: float, phases: int = 1024):
    """Kaiser-windowed sinc weights and their derivatives for ``phases + 1`` fractional offsets."""
    from scipy.special import i0, i1

    key = (half, beta, phases)
    if key not in _KERNELS:
        mu = np.arange(phases + 1) / phases
        k = np.arange(-half + 1, half + 1)
        d = mu[:, None] - k[None, :]
        root = np.sqrt(np.clip(1.0 - (d / half) ** 2, 0.0, None))
        win = i0(beta * root) / i0(beta)
        sc = np.sinc(d)
        with np.errstate(divide="ignore", invalid="ignore"):
            dsc = np.where(np.abs(d) > 1e-12, (np.cos(np.pi * d) - sc) / d, 0.0)
            dwin = np.where(root > 1e-12, -i1(beta * root) * beta * d / (half**2 * root) / i0(beta), 0.0)
        _KERNELS[key] = (k, sc * win, dsc * win + sc * dwin)
    return _KERNELS[key]


def bandlimited_interp(x: np.ndarray, t0: float, period: float, tq: np.ndarray, *, half: int = 16, beta: float = 8.0, derivative: bool = False):
    """Kaiser-windowed sinc interpolation of uniform samples ``x[i]`` at ``t0 + i period``, at times ``tq``.

    ``2 half`` taps, weights from a table of 1024 fractional offsets (linearly interpolated, error
    ~1e-6); flat to a few 1e-5 up to 0.8 of the Nyquist frequency. Returns the values (and their
    time derivative if ``derivative``); points whose kernel leaves the record use the edge samples
    (mark them unusable).
    """
    k, table, dtable = _kernel_table(half, beta)
    phases = table.shape[0] - 1
    u = (np.asarray(tq, dtype=float) - t0) / period
    out = np.empty(u.size)
    dout = np.empty(u.size) if derivative else None
    n_x = x.size
    for s in range(0, u.size, 32768):
        uu = u[s : s + 32768]
        n = np.floor(uu)
        pos = (uu - n) * phases
        p = np.minimum(pos.astype(np.int64), phases - 1)
        frac = (pos - p)[:, None]
        idx = np.clip(n.astype(np.int64)[:, None] + k[None, :], 0, n_x - 1)
        vals = x[idx]
        w = table[p] * (1.0 - frac) + table[p + 1] * frac
        out[s : s + 32768] = np.einsum("ij,ij->i", vals, w)
        if derivative:
            dw = dtable[p] * (1.0 - frac) + dtable[p + 1] * frac
            dout[s : s + 32768] = np.einsum("ij,ij->i", vals, dw) / period
    return (out, dout) if derivative else out


def _without_edges(x: np.ndarray, fs: float) -> np.ndarray:
    """``x`` with its first and last ``min(1 s, 10 %)`` set to zero (the samples the fits leave out).

    The zero-phase filter's start and end transients are not in the data: where a record starts or
    ends inside motion or vibration (the spindle's 22 m/s² on the v2 machining butterfly) they are
    the tallest thing in the band, and the two sensors' transients correlate at whatever lag lines
    up the records' ends (that log's correlation was -0.7 at the true offset with them, +0.77
    without).
    """
    n = min(int(fs), x.size // 10)
    out = x.copy()
    out[:n] = 0.0
    out[x.size - n :] = 0.0
    return out


class _Signals:
    """Encoder acceleration and the accelerometer made comparable, per band.

    ``mode = "sampled"`` (the device rate is an integer multiple ``r`` of the controller rate): the
    accelerometer is combined over ``+-r`` device samples (:func:`cic_weights`) into the second
    difference of the position over one control period, and that is interpolated (band-limited) at
    the controller instants: **the acceleration the encoders see**, including what sampling at the
    control rate folds into the band. Then both are filtered alike at the controller rate, so the
    only phase between them is the clock. ``mode = "continuous"`` (other rates) compares the
    band-passed accelerometer (cubic spline) with the encoder acceleration; folding then biases the
    delay by up to tens of microseconds on stiff axes.
    """

    def __init__(self, t_c, enc, t_dev, acc, fs_c, fs_a, notches):
        self.t_c, self.enc, self.t_dev, self.acc = t_c, enc, t_dev, acc
        self.fs_c, self.fs_a, self.notches = fs_c, fs_a, notches
        ratio = fs_a / fs_c
        self.ratio = int(round(ratio))
        self.mode = "sampled" if self.ratio >= 2 and abs(ratio - self.ratio) < 1e-3 else "continuous"
        if self.mode == "sampled":
            w = cic_weights(self.ratio)
            self.cic = {a: np.convolve(v, w, mode="same") for a, v in acc.items()}
        self._cache: dict = {}

    def filtered(self, band):
        from scipy.interpolate import CubicSpline

        if band not in self._cache:
            e_bp = {a: _filter(v, self.fs_c, band, self.notches) for a, v in self.enc.items()}
            if self.mode == "continuous":  # the band-passed accelerometer between its samples
                splines = {a: CubicSpline(self.t_dev, _filter(v, self.fs_a, band, self.notches)) for a, v in self.acc.items()}
                slopes = {a: sp.derivative() for a, sp in splines.items()}
            else:
                splines = slopes = {}
            rms = {a: float(np.sqrt(np.mean(v**2))) for a, v in e_bp.items()}
            top = max(rms.values())
            axes = [a for a in e_bp if top > 0 and rms[a] > 0.1 * top]  # an axis at rest only adds noise
            self._cache[band] = (e_bp, splines, slopes, axes)
        return self._cache[band]

    def model(self, band, offset, drift, tm):
        """Per axis: the accelerometer as compared (A), and dA/d offset, dA/d drift (per ppm), on the controller grid."""
        e_bp, splines, slopes, axes = self.filtered(band)
        t = self.t_c
        dev = offset + (1.0 + drift * 1e-6) * t
        out = {}
        for a in axes:
            if self.mode == "sampled":
                f, df = bandlimited_interp(self.cic[a], self.t_dev[0], 1.0 / self.fs_a, dev, derivative=True)
                flt = lambda v: _filter(v, self.fs_c, band, self.notches)  # noqa: E731
                out[a] = (flt(f), flt(df), flt(df * (t - tm) * 1e-6))
            else:
                df = slopes[a](dev)
                out[a] = (splines[a](dev), df, df * (t - tm) * 1e-6)
        return out

    def coarse_offset(self, band, max_offset_s, where, drift_ppm=None) -> float:
        """The offset among the cross-correlation's peaks whose fit leaves the smallest residual.

        A lightly damped structural mode that both sensors see (the 12 Hz mode of reference v2's x
        axis) makes the correlation nearly periodic: its peaks one, two, three mode periods away
        are as tall as the true one, and noise or cutting vibration decides which is tallest. At a
        whole period's error the fit of the whole band leaves most of the signal unexplained (95 %
        on the v2 machining butterfly, 3 % at the truth), so each of the tallest peaks
        (:data:`COARSE_CANDIDATES`, at least half the tallest) is fitted (offset and a gain per
        axis, the drift held at 0 or the given value); the smallest relative residual wins where it
        is under half the tallest peak's.
        """
        candidates = self.correlation_peaks(band, max_offset_s, where)
        if len(candidates) == 1:
            return candidates[0]
        tallest = self.residual_at(band, candidates[0], drift_ppm)
        best = min((self.residual_at(band, offset, drift_ppm) for offset in candidates[1:]), key=lambda r: r[0])
        # the tallest peak stands unless another fits clearly better: a program run again and again
        # fits as well at a repetition's lag, where the records overlap less (a lower peak)
        return float(best[1] if best[0] < 0.5 * tallest[0] else candidates[0])

    def usable(self, offset) -> np.ndarray:
        """Controller samples covered by the accelerometer at ``offset``, away from the filters' edges."""
        t_c, t_dev = self.t_c, self.t_dev
        edge = min(1.0, 0.1 * (t_c[-1] - t_c[0]))
        dev0 = offset + t_c
        return np.flatnonzero((dev0 > t_dev[0] + edge) & (dev0 < t_dev[-1] - edge) & (t_c > t_c[0] + edge) & (t_c < t_c[-1] - edge))

    def residual_at(self, band, offset, drift_ppm=None) -> tuple[float, float]:
        """(relative residual, fitted offset) of a few Gauss–Newton steps from ``offset``, the
        drift free from 0 (a drift held at 0 would favour lags where the records overlap less:
        150 ppm smears 18 ms over two minutes) or held at ``drift_ppm``.

        1.0 (nothing explained) where the records overlap for less than 2 s or the gains come out
        negative (the correlation peaks are positive ones: the sensors point the same way)."""
        idx = self.usable(offset)
        if idx.size < 2 * self.fs_c:
            return 1.0, offset
        drift = 0.0 if drift_ppm is None else float(drift_ppm)
        fitted, _, gains, _, _, _, rel = self.fit(band, idx, offset, drift, free_drift=drift_ppm is None, iters=4)
        if sum(gains.values()) <= 0 or not np.isfinite(rel):
            return 1.0, offset
        return float(rel), float(fitted)

    def correlation_peaks(self, band, max_offset_s, where) -> list[float]:
        """Offsets (s) of the cross-correlation's tallest peaks, tallest first, each refined by a
        parabola: at most :data:`COARSE_CANDIDATES`, each at least :data:`COARSE_PEAK_FRACTION`
        of the tallest, ``1 / (2 band[1])`` or more apart."""
        from scipy.signal import correlate, find_peaks

        e_bp, splines, _, axes = self.filtered(band)
        if not axes:
            raise ClockAlignmentError(f"{where}: the encoders show no motion in {band[0]:g}-{band[1]:g} Hz; the clock cannot be aligned")
        ts = 1.0 / self.fs_c
        t_c, t_dev = self.t_c, self.t_dev
        if self.mode == "sampled":  # every r-th combined sample: the encoders' view, on a device-time grid
            grid = t_dev[:: self.ratio]
        else:
            grid = t_dev[0] + np.arange(int((t_dev[-1] - t_dev[0]) / ts)) * ts
        score = np.zeros(grid.size + t_c.size - 1)
        for a in axes:
            if self.mode == "sampled":
                ag = _filter(self.cic[a][:: self.ratio], self.fs_c, band, self.notches)
            else:
                ag = splines[a](grid)
            ag, eg = _without_edges(ag, self.fs_c), _without_edges(e_bp[a], self.fs_c)
            score += correlate(ag, eg, mode="full", method="fft") / (np.std(ag) * np.std(eg) + 1e-300)
        lags = np.arange(score.size) - (t_c.size - 1)  # ag[k + lag] ~ e[k]
        offsets = grid[0] + lags * ts - t_c[0]
        if max_offset_s is not None:
            score = np.where(np.abs(offsets) <= max_offset_s, score, -np.inf)
        top = int(np.argmax(score))
        if not np.isfinite(score[top]):
            raise ClockAlignmentError(f"{where}: no overlap between the records within max_offset_s = {max_offset_s:g} s")
        if self.mode == "sampled":  # the decimated grid steps by r device periods, not exactly Ts
            ts = (grid[1] - grid[0]) if grid.size > 1 else ts
            offsets = grid[0] + lags * ts - t_c[0]
        finite = np.where(np.isfinite(score), score, -np.inf)
        peaks, _ = find_peaks(np.where(np.isfinite(finite), finite, np.nanmin(score[np.isfinite(score)]) - 1.0), distance=max(1, int(0.5 / band[1] / ts)))
        peaks = [int(i) for i in peaks if score[i] >= COARSE_PEAK_FRACTION * score[top]] or [top]
        peaks = sorted(set(peaks) | {top}, key=lambda i: -score[i])[:COARSE_CANDIDATES]
        out = []
        for i in peaks:
            frac = 0.0
            if 0 < i < score.size - 1 and np.all(np.isfinite(score[i - 1 : i + 2])):
                y0, y1, y2 = score[i - 1 : i + 2]
                den = y0 - 2 * y1 + y2
                frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
            out.append(float(offsets[i] + frac * ts))
        return out

    def solve(self, band, idx, m, *, free_drift):
        """One linearized least-squares step over samples ``idx`` about the model ``m`` (from :meth:`model`).

        The unknowns are the delay change at ``tm`` (and the drift change) and a gain per axis,
        all linear in the residual ``A + J step - g E``. Returns the step, its covariance, gains,
        SNR and relative residual.
        """
        e_bp, _, _, axes = self.filtered(band)
        n_axes = len(axes)
        cols_clock = 2 if free_drift else 1
        rows, rhs = [], []
        for j, a in enumerate(axes):
            A, dA, dAd = (v[idx] for v in m[a])
            E = e_bp[a][idx]
            block = np.zeros((idx.size, cols_clock + n_axes))
            block[:, 0] = dA
            if free_drift:
                block[:, 1] = dAd
            block[:, cols_clock + j] = -E
            rows.append(block)
            rhs.append(-A)
        J = np.vstack(rows)
        b = np.concatenate(rhs)
        x, *_ = np.linalg.lstsq(J, b, rcond=None)
        res = J @ x - b
        sig = -b
        sigma2 = float(np.mean(res**2))
        inflate = self.fs_c / (2.0 * (band[1] - band[0]))  # band-limited residual: fewer effective samples
        cov = sigma2 * inflate * np.linalg.pinv(J.T @ J)
        power = float(np.mean(sig**2))
        gains = {a: float(x[cols_clock + j]) for j, a in enumerate(axes)}
        return x[:cols_clock], cov[:cols_clock, :cols_clock], gains, float(np.sqrt(power / max(sigma2, 1e-300))), float(np.sqrt(sigma2 / max(power, 1e-300)))

    def fit(self, band, idx, offset, drift, *, free_drift, iters=8):
        """Gauss–Newton on (offset[, drift]) with a gain per axis over samples ``idx``."""
        tm = float(np.mean(self.t_c[idx]))
        for _ in range(iters):
            step, cov, gains, snr, rel = self.solve(band, idx, self.model(band, offset, drift, tm), free_drift=free_drift)
            if free_drift:
                drift += step[1]
                offset += step[0] - step[1] * 1e-6 * tm  # the step is about tm
            else:
                offset += step[0]
            if abs(step[0]) < 1e-10 and (not free_drift or abs(step[1]) < 1e-4):
                break
        return offset, drift, gains, cov, tm, snr, rel

    def segment_delays(self, band, idx_all, offset, drift, segment_s):
        """Delay of each sliding segment (half overlapping), linearized about (offset, drift)."""
        seg_n = max(int(segment_s * self.fs_c), int(2 * self.fs_c))
        tm_all = float(np.mean(self.t_c[idx_all]))
        m = self.model(band, offset, drift, tm_all)
        out = []
        for start in range(int(idx_all[0]), int(idx_all[-1]) - seg_n // 2 + 1, max(seg_n // 2, 1)):
            idx = idx_all[(idx_all >= start) & (idx_all < start + seg_n)]
            if idx.size < seg_n // 2:
                continue
            step, cov, _, snr, _ = self.solve(band, idx, m, free_drift=False)
            tm = float(np.mean(self.t_c[idx]))
            delay = offset + drift * 1e-6 * tm + float(step[0])
            out.append(SegmentDelay(t_s=tm, delay_s=delay, std_s=float(np.sqrt(cov[0, 0])), snr=snr, used=snr > 1.0))
        return out

    def estimate(self, band, offset0, segment_s, where, fixed_drift=None) -> ClockEstimate:
        lo, hi = band
        _, _, _, axes = self.filtered(band)
        if not axes:
            raise ClockAlignmentError(f"{where}: the encoders show no motion in {lo:g}-{hi:g} Hz; the clock cannot be aligned")
        t_c, t_dev, fs_c = self.t_c, self.t_dev, self.fs_c
        idx_all = self.usable(offset0)  # covered by the accelerometer, away from the filters' edges
        if idx_all.size < 2 * fs_c:
            raise ClockAlignmentError(f"{where}: the records overlap for less than 2 s at the best offset ({offset0 * 1e3:.3f} ms)")

        # sliding segments: delay vs time, a weighted line through them (twice: about the coarse
        # offset, then about the first line)
        offset1, drift1 = offset0, 0.0 if fixed_drift is None else float(fixed_drift)
        segments: list[SegmentDelay] = []
        for _ in range(2):
            segments = self.segment_delays(band, idx_all, offset1, drift1, segment_s)
            good = [s for s in segments if s.used]
            if not good:
                raise ClockAlignmentError(f"{where}: too little motion in {lo:g}-{hi:g} Hz to align the accelerometer clock (no segment with signal above noise)")
            tt = np.array([s.t_s for s in good])
            dd = np.array([s.delay_s for s in good])
            sd = np.array([max(s.std_s, 1e-9) for s in good])
            if fixed_drift is not None or len(good) == 1:
                slope = drift1 * 1e-6
                intercept = float(np.average(dd - slope * tt, weights=1.0 / sd**2))
                keep = np.ones(tt.size, bool)
            else:
                slope, intercept = np.polyfit(tt, dd, 1, w=1.0 / sd)
                keep = np.abs(dd - (intercept + slope * tt)) <= 5 * sd + 1e-7  # drop outliers, refit
                if keep.sum() >= 2 and not keep.all():
                    slope, intercept = np.polyfit(tt[keep], dd[keep], 1, w=1.0 / sd[keep])
            marks = iter(keep)
            segments = [SegmentDelay(s.t_s, s.delay_s, s.std_s, s.snr, bool(next(marks))) if s.used else s for s in segments]
            offset1, drift1 = float(intercept), float(slope * 1e6)

        # refinement over all usable samples
        offset, drift, gains, cov, tm, snr, rel = self.fit(band, idx_all, offset1, drift1, free_drift=fixed_drift is None)
        if snr < 1.0:
            raise ClockAlignmentError(f"{where}: the accelerometer does not match the encoders (signal/residual {snr:.2f}); is it on these axes?")
        if fixed_drift is None:
            var_d = cov[1, 1]  # cov is about tm: var(offset at 0) = var(o_tm) + tm^2 var(d) - 2 tm cov
            var_o = cov[0, 0] + (tm * 1e-6) ** 2 * var_d - 2 * tm * 1e-6 * cov[0, 1]
        else:
            var_d, var_o = 0.0, cov[0, 0]
        return ClockEstimate(
            offset_s=float(offset),
            drift_ppm=float(drift),
            offset_std_s=float(np.sqrt(max(var_o, 0.0))),
            drift_std_ppm=float(np.sqrt(var_d)),
            residual_rel=rel,
            band_hz=(float(lo), float(hi)),
            gains={a: float(g) for a, g in gains.items()},
            segments=tuple(segments),
            samples_used=int(idx_all.size),
            notch_hz=self.notches,
            drift_fixed=fixed_drift is not None,
            t_mean_s=tm,
            delay_std_s=float(np.sqrt(max(cov[0, 0], 0.0))),
            method=self.mode,
        )


@dataclass(frozen=True)
class ResampledAccel:
    """The accelerometer on the controller grid: samples ``start:stop`` of ``run.t_s``.

    ``accel_m_s2`` axis -> (stop - start,) m/s². ``method`` says what it is:

    - ``"encoder"``: the acceleration the encoders see, ``(y[k+1] - 2 y[k] + y[k-1]) / Ts^2`` of the
      true position at the control instants, including what sampling at Ts folds into the band —
      what a discrete model at Ts (Eq. 16) predicts from the commands;
    - ``"antialias"``: the continuous acceleration low-passed (zero phase, flat to ``cutoff_hz``,
      80 dB down at the controller's Nyquist frequency): nothing folds in.
    """

    start: int
    stop: int
    t_s: np.ndarray
    accel_m_s2: dict[str, np.ndarray]
    method: str
    cutoff_hz: float | None = None


def antialias_fir(fs_hz: float, cutoff_hz: float, transition_hz: float) -> np.ndarray:
    """Odd-length linear-phase low-pass (Kaiser window, 80 dB) for zero-phase use (centred)."""
    from scipy.signal import firwin, kaiserord

    numtaps, beta = kaiserord(80.0, transition_hz / (0.5 * fs_hz))
    numtaps |= 1
    return firwin(numtaps, cutoff_hz, window=("kaiser", beta), fs=fs_hz)


def resample_accel(run: RunLog, clock: ClockEstimate, *, method: str | None = None, cutoff_hz: float | None = None) -> ResampledAccel:
    """Map the accelerometer onto the controller instants ``t_dev = offset + (1 + drift) t_s`` with ``clock``.

    ``method="encoder"`` (the default when the accelerometer rate is an integer multiple ``r`` of the
    controller rate): the accelerometer's second differences over ``+-h`` are combined into one over
    ``+-Ts`` (:func:`cic_weights`) and interpolated band-limited at the control instants. Exact for
    motion whose acceleration is continuous (an axis of relative degree >= 2, any physical drive);
    the impulsive acceleration of a relative-degree-1 model is not resolved by the 2 kHz samples.
    ``method="antialias"``: a zero-phase FIR low-pass (flat to ``cutoff_hz``, default 0.86 of the
    controller's Nyquist frequency, 215 Hz at 500 Hz; 80 dB down at it), then band-limited interpolation.
    Controller samples not covered by the accelerometer (with the kernels' half lengths as margin)
    are left out: see ``start``/``stop``.
    """
    from scipy.signal import oaconvolve

    if not run.has_accel:
        raise ClockAlignmentError(f"{run.source}: no accelerometer stream to resample")
    t_dev, acc, period_a = _uniform(run, run.source)
    fs_a = 1.0 / period_a
    nyq_c = 0.5 / run.ts
    ratio = fs_a * run.ts
    integer = round(ratio) >= 2 and abs(ratio - round(ratio)) < 1e-3
    method = method or ("encoder" if integer else "antialias")
    margin = 17 * period_a  # the interpolation kernel's half length, plus one
    used_cut = None
    if method == "encoder":
        if not integer:
            raise ClockAlignmentError(
                f"{run.source}: method 'encoder' needs an accelerometer rate that is a multiple of the controller rate (found {ratio:.4g}x)"
            )
        w = cic_weights(int(round(ratio)))
        acc = {a: np.convolve(v, w, mode="same") for a, v in acc.items()}
        margin += (w.size // 2) * period_a
    elif method == "antialias":
        if fs_a > 2 * nyq_c * 1.01:
            used_cut = 0.86 * nyq_c if cutoff_hz is None else float(cutoff_hz)
            if not 0 < used_cut < nyq_c:
                raise ClockAlignmentError(f"cutoff_hz {cutoff_hz}: expected 0 < cutoff < {nyq_c:g} Hz")
            h = antialias_fir(fs_a, 0.5 * (used_cut + nyq_c), nyq_c - used_cut)
            half = h.size // 2
            acc = {a: oaconvolve(v, h, mode="full")[half : half + v.size] for a, v in acc.items()}
            margin += half * period_a
    else:
        raise ClockAlignmentError(f"method {method!r}: expected 'encoder' or 'antialias'")
    dev = clock.device_time(run.t_s)
    inside = np.flatnonzero((dev >= t_dev[0] + margin) & (dev <= t_dev[-1] - margin))
    if inside.size == 0:
        raise ClockAlignmentError(f"{run.source}: with this clock the accelerometer covers none of the controller samples")
    start, stop = int(inside[0]), int(inside[-1]) + 1
    out = {a: bandlimited_interp(v, t_dev[0], period_a, dev[start:stop]) for a, v in acc.items()}
    return ResampledAccel(start=start, stop=stop, t_s=run.t_s[start:stop], accel_m_s2=out, method=method, cutoff_hz=used_cut)

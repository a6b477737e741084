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
            f"(± {self.drift_std_ppm:.3f}); {used}/{len(self.segments)} segments, residual {self.residual_rel * 100:.1f} % "
            f"of the signal, band {self.band_hz[0]:g}-{self.band_hz[1]:g} Hz"
        )


def encoder_acceleration(run: RunLog) -> dict[str, np.ndarray]:
    """Second difference of the encoders, axis -> (N,) m/s² (the first and last sample are NaN)."""
    out = {}
    for a, y in run.encoder_mm.items():
        acc = np.full(y.size, np.nan)
        acc[1:-1] = (y[2:] - 2.0 * y[1:-1] + y[:-2]) * (1e-3 / run.ts**2)
        out[a] = acc
    return out


def _bandpass(x: np.ndarray, fs: float, band: tuple[float, float]) -> np.ndarray:
    from scipy.signal import butter, sosfiltfilt

    sos = butter(4, band, btype="bandpass", fs=fs, output="sos")
    return sosfiltfilt(sos, x)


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


def estimate_clock(
    run: RunLog,
    *,
    band_hz: tuple[float, float] = (1.0, 100.0),
    segment_s: float = 10.0,
    max_offset_s: float | None = None,
) -> ClockEstimate:
    """Estimate the accelerometer clock's offset and drift against the controller clock.

    ``max_offset_s`` bounds the coarse search (default: any offset at which the records overlap).
    Raises :class:`ClockAlignmentError` without an accelerometer stream, across controller gaps,
    or when the run has too little motion in the band to see the clock.
    """
    from scipy.interpolate import CubicSpline
    from scipy.signal import correlate

    where = run.source
    if not run.has_accel:
        raise ClockAlignmentError(f"{where}: no accelerometer stream to align")
    q_ctrl, q_acc = validate_run(run, where=where)
    if q_ctrl.gaps:
        g = q_ctrl.gaps[0]
        raise ClockAlignmentError(f"{where}: controller stream has a gap of {g.length_s * 1e3:.4g} ms at t = {g.t_s:.6f} s; align the parts either side separately")
    ts = run.ts
    fs_c = 1.0 / ts
    t_dev, acc_dev, period_a = _uniform(run, where)
    fs_a = 1.0 / period_a
    lo, hi = band_hz
    if not (0 < lo < hi < 0.5 * min(fs_c, fs_a)):
        raise ClockAlignmentError(f"band_hz {band_hz}: expected 0 < low < high < {0.5 * min(fs_c, fs_a):g} Hz (half the slower rate)")

    t_c = run.t_s[1:-1]
    enc = {a: v[1:-1] for a, v in encoder_acceleration(run).items()}
    e_bp = {a: _bandpass(v, fs_c, band_hz) for a, v in enc.items()}
    a_bp = {a: _bandpass(v, fs_a, band_hz) for a, v in acc_dev.items()}
    splines = {a: CubicSpline(t_dev, v) for a, v in a_bp.items()}
    slopes = {a: s.derivative() for a, s in splines.items()}
    # weight the axes by their motion: an axis at rest only adds noise
    rms_e = {a: float(np.sqrt(np.mean(v**2))) for a, v in e_bp.items()}
    top = max(rms_e.values())
    axes = [a for a in run.axes if rms_e[a] > 0.1 * top and top > 0]
    if not axes:
        raise ClockAlignmentError(f"{where}: the encoders show no motion in {lo:g}-{hi:g} Hz; the clock cannot be aligned")

    # 2. coarse offset by cross-correlation at the controller rate
    grid = t_dev[0] + np.arange(int((t_dev[-1] - t_dev[0]) / ts)) * ts
    score = np.zeros(grid.size + t_c.size - 1)
    for a in axes:
        ag = splines[a](grid)
        score += correlate(ag, e_bp[a], mode="full", method="fft") / (np.std(ag) * np.std(e_bp[a]) + 1e-300)
    lags = np.arange(score.size) - (t_c.size - 1)  # ag[k + lag] ~ e[k]
    offsets = grid[0] + lags * ts - t_c[0]
    if max_offset_s is not None:
        score = np.where(np.abs(offsets) <= max_offset_s, score, -np.inf)
    i = int(np.argmax(score))
    if not np.isfinite(score[i]):
        raise ClockAlignmentError(f"{where}: no overlap between the records within max_offset_s = {max_offset_s:g} s")
    frac = 0.0
    if 0 < i < score.size - 1 and np.all(np.isfinite(score[i - 1 : i + 2])):
        y0, y1, y2 = score[i - 1 : i + 2]
        den = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    offset0 = float(offsets[i] + frac * ts)

    # samples usable: accelerometer covers them (with a margin), away from the filters' edges
    edge = min(1.0, 0.1 * (t_c[-1] - t_c[0]))
    dev0 = offset0 + t_c
    usable = (dev0 > t_dev[0] + edge) & (dev0 < t_dev[-1] - edge) & (t_c > t_c[0] + edge) & (t_c < t_c[-1] - edge)
    if usable.sum() < 2 * fs_c:
        raise ClockAlignmentError(f"{where}: the records overlap for less than 2 s at the best offset ({offset0 * 1e3:.3f} ms)")

    def fit(idx: np.ndarray, offset: float, drift: float, *, free_drift: bool, iters: int = 6):
        """Gauss–Newton on (offset[, drift], gains) over samples ``idx``."""
        t = t_c[idx]
        tm = float(np.mean(t))
        gains = {a: 1.0 for a in axes}
        for _ in range(iters):
            dev = offset + (1.0 + drift * 1e-6) * t
            rows, res = [], []
            for a in axes:
                A, dA, E = splines[a](dev), slopes[a](dev), e_bp[a][idx]
                g = float(np.dot(A, E) / max(np.dot(E, E), 1e-300))
                gains[a] = g
                r = A - g * E
                res.append(r)
                cols = [dA] + ([dA * (t - tm) * 1e-6] if free_drift else [])
                rows.append(np.column_stack(cols))
            J = np.vstack(rows)
            r = np.concatenate(res)
            step, *_ = np.linalg.lstsq(J, -r, rcond=None)
            # the step is about the segment mean time tm: offset at t=0 moves with the drift step
            if free_drift:
                drift += step[1]
                offset += step[0] - step[1] * 1e-6 * tm
            else:
                offset += step[0]
            if abs(step[0]) < 1e-9:
                break
        dev = offset + (1.0 + drift * 1e-6) * t
        res = np.concatenate([splines[a](dev) - gains[a] * e_bp[a][idx] for a in axes])
        sig = np.concatenate([splines[a](dev) for a in axes])
        sigma2 = float(np.mean(res**2))
        J = np.vstack([np.column_stack([slopes[a](dev)] + ([slopes[a](dev) * (t - tm) * 1e-6] if free_drift else [])) for a in axes])
        inflate = fs_c / (2.0 * (hi - lo))  # correlated residual: fewer effective samples
        cov = sigma2 * inflate * np.linalg.pinv(J.T @ J)
        snr = float(np.sqrt(np.mean(sig**2) / max(sigma2, 1e-300)))
        return offset, drift, gains, cov, tm, snr, float(np.sqrt(sigma2 / max(np.mean(sig**2), 1e-300)))

    # 3. sliding segments
    idx_all = np.flatnonzero(usable)
    seg_n = max(int(segment_s * fs_c), int(2 * fs_c))
    segments = []
    for start in range(int(idx_all[0]), int(idx_all[-1]) - seg_n // 2 + 1, max(seg_n // 2, 1)):
        idx = idx_all[(idx_all >= start) & (idx_all < start + seg_n)]
        if idx.size < seg_n // 2:
            continue
        off, _, _, cov, tm, snr, _ = fit(idx, offset0, 0.0, free_drift=False)
        delay = off + 0.0 * tm  # drift held at 0 within a segment: the delay at its centre
        segments.append(SegmentDelay(t_s=tm, delay_s=float(delay), std_s=float(np.sqrt(cov[0, 0])), snr=snr, used=snr > 1.0))
    good = [s for s in segments if s.used]
    if len(good) >= 2:
        tt = np.array([s.t_s for s in good])
        dd = np.array([s.delay_s for s in good])
        w = 1.0 / np.array([max(s.std_s, 1e-9) for s in good]) ** 2
        slope, intercept = np.polyfit(tt, dd, 1, w=np.sqrt(w))
        offset1, drift1 = float(intercept), float(slope * 1e6)
        # drop outliers (more than 5 sigma from the line) and refit
        keep = np.abs(dd - (intercept + slope * tt)) <= 5 * np.sqrt(1 / w) + 1e-7
        if keep.sum() >= 2 and not keep.all():
            slope, intercept = np.polyfit(tt[keep], dd[keep], 1, w=np.sqrt(w[keep]))
            offset1, drift1 = float(intercept), float(slope * 1e6)
            marks = iter(keep)
            segments = [SegmentDelay(s.t_s, s.delay_s, s.std_s, s.snr, bool(next(marks))) if s.used else s for s in segments]
    elif len(good) == 1:
        offset1, drift1 = good[0].delay_s, 0.0
    else:
        raise ClockAlignmentError(
            f"{where}: too little motion in {lo:g}-{hi:g} Hz to align the accelerometer clock (no segment with signal above noise)"
        )

    # 4. refinement over all usable samples
    offset, drift, gains, cov, tm, snr, rel = fit(idx_all, offset1, drift1, free_drift=True, iters=8)
    if snr < 1.0:
        raise ClockAlignmentError(f"{where}: the accelerometer does not match the encoders (signal/residual {snr:.2f}); is it on these axes?")
    # cov is about tm: var(offset at 0) = var(o_tm) + tm^2 var(d) - 2 tm cov
    var_d = cov[1, 1]
    var_o = cov[0, 0] + (tm * 1e-6) ** 2 * var_d - 2 * tm * 1e-6 * cov[0, 1]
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
    )


@dataclass(frozen=True)
class ResampledAccel:
    """The accelerometer on the controller grid: samples ``start:stop`` of ``run.t_s``.

    ``accel_m_s2`` axis -> (stop - start,) m/s², low-passed at ``cutoff_hz`` (zero phase) before
    interpolation so nothing above the controller's Nyquist frequency folds in.
    """

    start: int
    stop: int
    t_s: np.ndarray
    accel_m_s2: dict[str, np.ndarray]
    cutoff_hz: float | None


def antialias_fir(fs_hz: float, cutoff_hz: float, transition_hz: float) -> np.ndarray:
    """Odd-length linear-phase low-pass (Kaiser window, 80 dB) for zero-phase use (centred)."""
    from scipy.signal import firwin, kaiserord

    numtaps, beta = kaiserord(80.0, transition_hz / (0.5 * fs_hz))
    numtaps |= 1
    return firwin(numtaps, cutoff_hz, window=("kaiser", beta), fs=fs_hz)


def resample_accel(run: RunLog, clock: ClockEstimate, *, cutoff_hz: float | None = None, antialias: bool = True) -> ResampledAccel:
    """Map the accelerometer onto the controller instants with ``clock`` and interpolate it there.

    With ``antialias`` (default) the accelerometer is first low-passed with a zero-phase FIR: flat
    to ``cutoff_hz`` (default 0.86 of the controller's Nyquist frequency, 215 Hz at 500 Hz) and
    80 dB down at the Nyquist frequency. Then a cubic spline is evaluated at
    ``t_dev = offset + (1 + drift) t_s``. Controller samples whose instant is not covered (with the
    filter's half length as margin) are left out: see ``start``/``stop``.
    """
    from scipy.interpolate import CubicSpline
    from scipy.signal import oaconvolve

    if not run.has_accel:
        raise ClockAlignmentError(f"{run.source}: no accelerometer stream to resample")
    t_dev, acc, period_a = _uniform(run, run.source)
    fs_a = 1.0 / period_a
    nyq_c = 0.5 / run.ts
    margin = 2 * period_a
    used_cut = None
    if antialias and fs_a > 2 * nyq_c * 1.01:
        used_cut = 0.86 * nyq_c if cutoff_hz is None else float(cutoff_hz)
        if not 0 < used_cut < nyq_c:
            raise ClockAlignmentError(f"cutoff_hz {cutoff_hz}: expected 0 < cutoff < {nyq_c:g} Hz")
        h = antialias_fir(fs_a, 0.5 * (used_cut + nyq_c), nyq_c - used_cut)
        half = h.size // 2
        acc = {a: oaconvolve(v, h, mode="full")[half : half + v.size] for a, v in acc.items()}
        margin += half * period_a
    dev = clock.device_time(run.t_s)
    inside = np.flatnonzero((dev >= t_dev[0] + margin) & (dev <= t_dev[-1] - margin))
    if inside.size == 0:
        raise ClockAlignmentError(f"{run.source}: with this clock the accelerometer covers none of the controller samples")
    start, stop = int(inside[0]), int(inside[-1]) + 1
    out = {a: CubicSpline(t_dev, v)(dev[start:stop]) for a, v in acc.items()}
    return ResampledAccel(start=start, stop=stop, t_s=run.t_s[start:stop], accel_m_s2=out, cutoff_hz=used_cut)

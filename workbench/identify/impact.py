"""FRF of a measured input/output pair: impact-hammer tests (force -> response) and any other pair.

An impact test is one or more hammer hits in a force trace ``force_n`` (N) with a response trace
(acceleration m/s², velocity m/s or displacement m) sampled on the same clock at ``rate_hz``:

1. :func:`detect_hits` finds the hits: threshold crossings of ``|force_n|`` above a robust noise
   floor (``8 * 1.4826 * MAD``, or 2 % of the largest force when the floor is zero, as in a force
   trace the acquisition software already windowed), grouped into pulses; a pulse that follows
   the previous one within ``double_hit_s`` (the hammer bouncing) marks both as a double hit.
2. :func:`impact_frf` cuts one record per hit (from a short pre-trigger before the pulse, ``record_s``
   long), applies the **force window** (rectangular: the force outside the pulse, plus a margin of
   half its duration either side, is set to zero) and, if asked, the **exponential window**
   ``w(t) = exp(-decay_1_s (t - t0))`` from the hit start ``t0`` to *both* force and response, then
   averages the DFTs over the hits: ``H1 = S_fy / S_ff``, ``H2 = S_yy / S_yf``, coherence
   ``|S_fy|^2 / (S_ff S_yy)`` (identically 1 with one hit: one record cannot show noise).

The exponential window's added damping (the relation :func:`added_damping_ratio` states): because
``exp(-a t) (f * g)(t) = (exp(-a t) f) * (exp(-a t) g)(t)`` (the convolution of the windowed force
with the windowed impulse response), the windowed FRF is exactly ``H(s + a)``: every pole ``s_r``
moves to ``s_r - a``, i.e. its real part grows by ``a = decay_1_s`` and its imaginary part (the
damped frequency) stays. A mode ``(omega_n, zeta)`` then looks like ``zeta' omega_n' = zeta omega_n + a``
with ``omega_n' sqrt(1 - zeta'^2) = omega_n sqrt(1 - zeta^2)``; for light damping
``zeta_added = a / omega_n``. :func:`workbench.identify.modal.fit_modes` undoes it exactly
(``s_r = s_r' + a``) when given ``exp_decay_1_s``.

Conversions: accelerance (m/s²/N) -> mobility (m/s/N) -> receptance (m/N), each a division by
``j omega`` (the response integrated once); the value at 0 Hz is nan.

With one hit, the quality measure is the signal-to-noise ratio ``snr_db`` of the response's DFT
against its noise floor, measured on the last half of the whole trace (where a hit's response
has died out; if it has not, the floor is over-estimated and the SNR conservative), not
detrended: an accelerometer whose offset shifts at the hit (a common artefact) shows it there
too, and the low frequencies it spoils drop out of the band.
:func:`usable_band_hz` turns it into a band.

:func:`io_frf` is the Welch H1/H2/coherence of any other pair (e.g. a servo trace's command ->
actual position), :func:`workbench.identify.frf.estimate_frf` with the segment set from the
record length.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.errors import IdentificationError, LogDataError

__all__ = [
    "Hit",
    "ImpactFrf",
    "added_damping_ratio",
    "convert_frf",
    "detect_hits",
    "impact_frf",
    "io_frf",
    "usable_band_hz",
]

KINDS = {"displacement": 0, "velocity": 1, "acceleration": 2}  # powers of j omega in the response
OUTPUTS = {"receptance": 0, "mobility": 1, "accelerance": 2}
UNITS = {"receptance": "m/N", "mobility": "m/s/N", "accelerance": "m/s²/N"}


@dataclass(frozen=True)
class Hit:
    """One hammer hit in a force trace.

    Attributes
    ----------
    start : index of the first sample above the threshold.
    stop : index one past the last sample above the threshold.
    peak_index : index of the largest ``|force|`` of the pulse.
    peak_n : the signed force at ``peak_index`` (N).
    duration_s : ``(stop - start) / rate_hz`` (s).
    double : True when another pulse comes within ``double_hit_s`` of this one (a bounce).
    """

    start: int
    stop: int
    peak_index: int
    peak_n: float
    duration_s: float
    double: bool = False


@dataclass(frozen=True)
class ImpactFrf:
    """The FRF of an impact test (or any pair :func:`io_frf` measured), on a one-sided grid.

    Attributes
    ----------
    f_hz : (F,) Hz.
    h : (F,) complex, the chosen estimator (``estimator``), in ``unit``.
    h1, h2 : (F,) complex, ``S_fy / S_ff`` and ``S_yy / S_yf`` in ``unit``.
    coherence : (F,) in [0, 1]; identically 1 for a single hit.
    snr_db : (F,) response DFT power over its noise floor (dB), or None (``io_frf``).
    unit : ``"m/N"``, ``"m/s/N"``, ``"m/s²/N"`` (or ``"y/u"`` for ``io_frf``).
    output : ``"receptance"``, ``"mobility"``, ``"accelerance"`` (or ``"y/u"``).
    hits : the hits averaged (``impact_frf``), else empty.
    exp_decay_1_s : the exponential window's rate ``a`` (1/s); 0 without one. Poles moved by ``-a``.
    settings : the windows and records used.
    """

    f_hz: np.ndarray
    h: np.ndarray
    h1: np.ndarray
    h2: np.ndarray
    coherence: np.ndarray
    snr_db: np.ndarray | None
    unit: str
    output: str
    hits: tuple[Hit, ...] = ()
    exp_decay_1_s: float = 0.0
    settings: dict = field(default_factory=dict)

    @property
    def omega(self) -> np.ndarray:
        """(F,) rad/s."""
        return 2 * np.pi * self.f_hz


def added_damping_ratio(decay_1_s: float, f_hz) -> np.ndarray:
    """Damping ratio an exponential window ``exp(-decay_1_s t)`` adds to a lightly damped mode at ``f_hz``:
    ``decay_1_s / (2 pi f_hz)`` (the exact change is a shift of the pole's real part by ``-decay_1_s``)."""
    return float(decay_1_s) / (2 * np.pi * np.asarray(f_hz, dtype=float))


def _finite_1d(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise LogDataError(f"{name}: expected a 1-D array of samples, found shape {x.shape}")
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        raise LogDataError(f"{name}: {bad.size} NaN/inf samples (first at index {bad[0]}); drop or interpolate them before the FRF")
    return x


def detect_hits(
    force_n,
    *,
    rate_hz: float,
    threshold: float | None = None,
    double_hit_s: float = 0.02,
) -> list[Hit]:
    """The hammer hits of a force trace ``force_n`` ((N,) N) sampled at ``rate_hz``.

    ``threshold`` (N, on ``|force|``) defaults to ``max(8 sigma, 0.02 max|force|)`` with
    ``sigma = 1.4826 * median|force - median|`` (the noise floor: hits occupy a tiny share of a
    trace, so the median ignores them); ``max|force|`` sets a floor for a trace whose noise is zero.
    Samples above the threshold less than 1 ms apart are one pulse. A pulse starting within
    ``double_hit_s`` of the previous pulse's end flags both as ``double``.
    Raises :class:`LogDataError` for NaN/inf and :class:`IdentificationError` when there is no hit.
    """
    f = _finite_1d(force_n, "force_n")
    if rate_hz <= 0:
        raise IdentificationError(f"rate_hz = {rate_hz}: expected a sampling rate > 0 Hz")
    mag = np.abs(f - np.median(f))
    if threshold is None:
        sigma = 1.4826 * float(np.median(mag))
        threshold = max(8.0 * sigma, 0.02 * float(mag.max()))
    above = np.flatnonzero(mag > threshold)
    if above.size == 0 or threshold <= 0:
        raise IdentificationError(f"force_n: no sample above the hit threshold {threshold:.3g} N (largest |force| {mag.max():.3g} N); is this the hammer channel?")
    gap = max(1, int(round(1e-3 * rate_hz)))
    breaks = np.flatnonzero(np.diff(above) > gap)
    starts = np.concatenate([[above[0]], above[breaks + 1]])
    stops = np.concatenate([above[breaks], [above[-1]]]) + 1
    hits = []
    for a, b in zip(starts, stops):
        k = a + int(np.argmax(mag[a:b]))
        hits.append(Hit(int(a), int(b), int(k), float(f[k]), (b - a) / rate_hz))
    close = int(round(double_hit_s * rate_hz))
    flags = [False] * len(hits)
    for i in range(1, len(hits)):
        if hits[i].start - hits[i - 1].stop <= close:
            flags[i] = flags[i - 1] = True
    return [Hit(h.start, h.stop, h.peak_index, h.peak_n, h.duration_s, d) for h, d in zip(hits, flags)]


def convert_frf(h, f_hz, *, source: str, target: str) -> np.ndarray:
    """An FRF ``h`` ((F,) complex) at ``f_hz`` ((F,) Hz) from one kind to another: each step from
    accelerance to mobility to receptance divides by ``j omega`` (nan at 0 Hz)."""
    if source not in OUTPUTS or target not in OUTPUTS:
        raise IdentificationError(f"FRF kind {source!r} -> {target!r}: expected one of {', '.join(OUTPUTS)}")
    p = OUTPUTS[target] - OUTPUTS[source]
    jw = 1j * 2 * np.pi * np.asarray(f_hz, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.asarray(h, dtype=complex) * jw**p
    if p < 0:
        out = np.where(jw == 0, np.nan + 0j, out)
    return out


def impact_frf(
    force_n,
    response,
    *,
    rate_hz: float,
    response_kind: str = "acceleration",
    output: str = "accelerance",
    force_window: str | None = "force",
    exp_decay_1_s: float | None = None,
    estimator: str = "H1",
    record_s: float | None = None,
    pretrigger_s: float = 2e-3,
    hits: list[Hit] | None = None,
    use_double_hits: bool = False,
) -> ImpactFrf:
    """FRF of ``response`` ((N,) in ``response_kind``'s SI unit) against ``force_n`` ((N,) N), both at ``rate_hz``.

    One record per hit (``hits`` default :func:`detect_hits`; double hits are left out unless
    ``use_double_hits``): from ``pretrigger_s`` before the pulse, ``record_s`` long (default: up to
    the next hit's record, or the trace's end; the same length for every hit). ``force_window="force"``
    zeroes the force outside the pulse (plus half its duration either side); ``exp_decay_1_s`` applies
    ``exp(-a (t - t_hit))`` to force and response (see the module docstring: poles shift by ``-a``).
    ``output`` is the FRF kind returned, ``estimator`` which of H1/H2 is ``h``.
    """
    f = _finite_1d(force_n, "force_n")
    y = _finite_1d(response, "response")
    if f.shape != y.shape:
        raise LogDataError(f"force_n has {f.size} samples and response {y.size}: expected the same clock and length")
    if response_kind not in KINDS:
        raise IdentificationError(f"response_kind = {response_kind!r}: expected one of {', '.join(KINDS)}")
    if output not in OUTPUTS:
        raise IdentificationError(f"output = {output!r}: expected one of {', '.join(OUTPUTS)}")
    if estimator not in ("H1", "H2"):
        raise IdentificationError(f"estimator = {estimator!r}: expected 'H1' or 'H2'")
    if force_window not in ("force", None):
        raise IdentificationError(f"force_window = {force_window!r}: expected 'force' or None")
    if exp_decay_1_s is not None and exp_decay_1_s < 0:
        raise IdentificationError(f"exp_decay_1_s = {exp_decay_1_s}: expected a decay rate >= 0 1/s")
    found = detect_hits(f, rate_hz=rate_hz) if hits is None else list(hits)
    used = [h for h in found if use_double_hits or not h.double]
    if not used:
        raise IdentificationError(f"all {len(found)} hits are double hits (the hammer bounced); repeat the test or pass use_double_hits=True")
    pre = int(round(pretrigger_s * rate_hz))
    begins = [max(0, h.start - pre) for h in used]
    if record_s is None:
        ends = [b for b in begins[1:]] + [f.size]
        n = min(e - b for b, e in zip(begins, ends))
    else:
        n = int(round(record_s * rate_hz))
    if n < 16:
        raise IdentificationError(f"record of {n} samples per hit: too short for an FRF; the hits are too close or record_s too small")
    if begins[-1] + n > f.size:
        raise IdentificationError(f"record_s = {n / rate_hz:.4g} s runs past the trace's end ({f.size / rate_hz:.4g} s) for the last hit; shorten record_s")
    a = float(exp_decay_1_s or 0.0)
    s_ff = s_yy = 0.0
    s_fy = 0j
    windows, biases = [], []
    for h, b in zip(used, begins):
        fs = f[b : b + n].copy()
        ys = y[b : b + n].copy()
        if h.start - b >= 8:  # a bias of the response (accelerometer offset): the pre-trigger mean
            bias = float(ys[: h.start - b].mean())
            ys -= bias
            biases.append(bias)
        if force_window == "force":
            margin = max(1, (h.stop - h.start) // 2)
            lo, hi = max(0, h.start - margin - b), min(n, h.stop + margin - b)
            fs[:lo] = 0.0
            fs[hi:] = 0.0
            windows.append((b + lo, b + hi))
        if a > 0:
            t = (np.arange(n) - (h.start - b)) / rate_hz
            w = np.exp(-a * t)
            fs *= w
            ys *= w
        F = np.fft.rfft(fs)
        Y = np.fft.rfft(ys)
        s_ff = s_ff + np.abs(F) ** 2
        s_yy = s_yy + np.abs(Y) ** 2
        s_fy = s_fy + np.conj(F) * Y
    f_hz = np.fft.rfftfreq(n, 1.0 / rate_hz)
    with np.errstate(divide="ignore", invalid="ignore"):
        h1 = s_fy / s_ff
        h2 = s_yy / np.conj(s_fy)
        coh = np.nan_to_num(np.clip(np.abs(s_fy) ** 2 / (s_ff * s_yy), 0.0, 1.0))
    src = {0: "receptance", 1: "mobility", 2: "accelerance"}[KINDS[response_kind]]
    h1 = convert_frf(h1, f_hz, source=src, target=output)
    h2 = convert_frf(h2, f_hz, source=src, target=output)
    snr = _response_snr_db(y, s_yy / len(used), n, rate_hz, float(np.mean(biases)) if biases else 0.0)
    return ImpactFrf(
        f_hz=f_hz,
        h=h1 if estimator == "H1" else h2,
        h1=h1,
        h2=h2,
        coherence=np.ones_like(coh) if len(used) == 1 else coh,
        snr_db=snr,
        unit=UNITS[output],
        output=output,
        hits=tuple(used),
        exp_decay_1_s=a,
        settings={
            "estimator": estimator,
            "record_s": n / rate_hz,
            "pretrigger_s": pre / rate_hz,
            "force_window": force_window,
            "force_window_samples": tuple(windows),
            "exp_decay_1_s": a,
            "hits_found": len(found),
            "hits_used": len(used),
        },
    )


def _response_snr_db(y: np.ndarray, p_yy: np.ndarray, n: int, rate_hz: float, bias: float) -> np.ndarray:
    """``10 log10(|Y|^2 / E|N|^2)``: the mean record power ``p_yy`` ((F,), |rfft|^2 of ``n`` samples)
    against what the response holds without a hit: the trace's last half, less the same ``bias``
    the records had removed and *not* detrended (an offset or drift the sensor shows after the
    hit is in the records too), as a Welch PSD of 4 segments scaled to an ``n``-sample rfft."""
    from scipy.signal import welch

    tail = y[y.size // 2 :] - bias
    nper = max(16, min(tail.size, n) // 4)
    fw, psd = welch(tail, fs=rate_hz, nperseg=nper, detrend=False)
    f_hz = np.fft.rfftfreq(n, 1.0 / rate_hz)
    noise = np.interp(f_hz, fw, psd) * n * rate_hz / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        return 10.0 * np.log10(np.where(noise > 0, p_yy / noise, np.inf))


def usable_band_hz(f_hz, quality_db, *, min_db: float = 20.0, smooth_share: float = 0.02) -> tuple[float, float]:
    """The band an impact excites: the first (lowest) run of frequencies above 0 Hz whose quality
    (``snr_db``, or ``10 log10(coh / (1 - coh))``) stays at or above ``min_db`` (20 dB: signal 10 times
    the noise in amplitude), after a running median over ``smooth_share`` of the grid (so that an
    antiresonance, where the response is small by nature, does not cut the band). The first run,
    because a hammer's force spectrum falls with frequency: a later run (e.g. in the anti-aliasing
    filter's stop band, where the noise floor vanishes too) is not excitation. Returns ``(lo_hz, hi_hz)``."""
    from scipy.ndimage import median_filter

    f_hz = np.asarray(f_hz, dtype=float)
    q = np.nan_to_num(np.asarray(quality_db, dtype=float), nan=-np.inf, posinf=1e9)
    if q.shape != f_hz.shape:
        raise IdentificationError(f"quality_db: expected shape {f_hz.shape}, found {q.shape}")
    width = max(3, int(smooth_share * f_hz.size) | 1)
    ok = (median_filter(q, size=width, mode="nearest") >= min_db) & (f_hz > 0)
    if not ok.any():
        raise IdentificationError(f"no frequency reaches {min_db:g} dB of signal over noise; the test needs more force or more hits")
    a = int(np.argmax(ok))
    b = a + int(np.argmin(ok[a:])) if not ok[a:].all() else ok.size
    return float(f_hz[a]), float(f_hz[b - 1])


def io_frf(u, y, *, rate_hz: float, segment_s: float | None = None, overlap: float = 0.5, window: str = "hann", estimator: str = "H1") -> ImpactFrf:
    """Welch H1/H2/coherence of ``y`` against ``u`` (both (N,), any units, at ``rate_hz``): e.g. a
    servo trace's command -> actual position. ``segment_s`` defaults to an eighth of the record
    (about 15 averages at 50 % overlap). ``unit`` is ``"y/u"``: the caller knows the channels' units."""
    from workbench.identify.frf import estimate_frf

    u = _finite_1d(u, "u")
    y = _finite_1d(y, "y")
    if u.shape != y.shape:
        raise LogDataError(f"u has {u.size} samples and y {y.size}: expected the same clock and length")
    if estimator not in ("H1", "H2"):
        raise IdentificationError(f"estimator = {estimator!r}: expected 'H1' or 'H2'")
    seg = u.size / rate_hz / 8 if segment_s is None else segment_s
    frf = estimate_frf(u, y, 1.0 / rate_hz, segment_s=seg, overlap=overlap, window=window)
    return ImpactFrf(
        f_hz=frf.f_hz,
        h=frf.h1 if estimator == "H1" else frf.h2,
        h1=frf.h1,
        h2=frf.h2,
        coherence=frf.coherence,
        snr_db=None,
        unit="y/u",
        output="y/u",
        settings={**frf.settings, "estimator": estimator},
    )

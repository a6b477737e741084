"""Frequency-response estimation from a swept-sine test log: H1, H2 and coherence by Welch averaging.

Input is the commanded acceleration ``u = D2[x_c] / Ts^2`` and output the measured gantry
acceleration on the controller grid (the accelerometer, clock-aligned and resampled as the
encoders would see it, :func:`workbench.ingest.clock.resample_accel`), so that the FRF is the one of
the discrete model at Ts from commanded to actual position (Eq. 16): second differences on both
sides cancel.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.errors import IdentificationError
from workbench.identify.settings import IDENTIFY

__all__ = ["Frf", "IdentificationError", "estimate_frf", "second_difference"]


@dataclass(frozen=True)
class Frf:
    """A measured frequency response on a one-sided frequency grid.

    Attributes
    ----------
    omega : (F,) rad/s.
    h1, h2 : (F,) complex: ``S_uy / S_uu`` and ``S_yy / S_yu``.
    coherence : (F,) in [0, 1].
    ts : sample period of u and y (s).
    settings : window, segment length, overlap, number of segments.
    std : (F,) standard error of ``h1`` (same unit), when the estimator gives one (the windowed
        estimate of a feed-chirp test), else None.
    accel_share : (F,) in [0, 1], the accelerometer's weight in a blended estimate (the rest: the
        encoders), else None.
    averages : (F,) how many windows each point of a windowed estimate averages, else None.
    """

    omega: np.ndarray
    h1: np.ndarray
    h2: np.ndarray
    coherence: np.ndarray
    ts: float
    settings: dict = field(default_factory=dict)
    std: np.ndarray | None = None
    accel_share: np.ndarray | None = None
    averages: np.ndarray | None = None

    @property
    def f_hz(self) -> np.ndarray:
        return self.omega / (2 * np.pi)

    def band(self, lo_hz: float, hi_hz: float) -> np.ndarray:
        """Boolean mask of the grid points in ``[lo_hz, hi_hz]``."""
        return (self.f_hz >= lo_hz) & (self.f_hz <= hi_hz)


def estimate_frf(
    u: np.ndarray,
    y: np.ndarray,
    ts: float,
    *,
    segment_s: float = IDENTIFY.segment_s,
    overlap: float = IDENTIFY.overlap,
    window: str = IDENTIFY.window,
) -> Frf:
    """H1, H2 and coherence of ``y`` against ``u`` (both (N,), uniform at ``ts``), Welch-averaged.

    Defaults: Hann window, 4 s segments (0.25 Hz resolution), 50 % overlap. The mean is removed per
    segment (``detrend="constant"``), which also removes an accelerometer bias.
    """
    from scipy.signal import csd, welch

    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise IdentificationError(f"input and output must be 1-D arrays of the same length, found {u.shape} and {y.shape}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise IdentificationError("input or output contains NaN or inf")
    fs = 1.0 / ts
    nper = int(round(segment_s * fs))
    if nper < 16:
        raise IdentificationError(f"segment_s = {segment_s:g} s is {nper} samples at {fs:g} Hz; need at least 16")
    if u.size < 2 * nper:
        raise IdentificationError(f"the test has {u.size} samples ({u.size * ts:.3g} s): too short for Welch averaging with {segment_s:g} s segments (need at least {2 * segment_s:g} s)")
    if not 0 <= overlap < 1:
        raise IdentificationError(f"overlap = {overlap}: expected 0 <= overlap < 1")
    from scipy.signal import get_window

    try:
        get_window(window, nper)
    except (ValueError, TypeError) as exc:
        raise IdentificationError(f"window {window!r}: not a scipy.signal window ({exc}); e.g. hann, hamming, blackman, boxcar") from None
    kw = dict(fs=fs, window=window, nperseg=nper, noverlap=int(round(overlap * nper)), detrend="constant")
    f, s_uu = welch(u, **kw)
    _, s_yy = welch(y, **kw)
    _, s_uy = csd(u, y, **kw)
    with np.errstate(divide="ignore", invalid="ignore"):
        h1 = s_uy / s_uu
        h2 = s_yy / np.conj(s_uy)
        coh = np.clip(np.abs(s_uy) ** 2 / (s_uu * s_yy), 0.0, 1.0)
    n_seg = 1 + (u.size - nper) // (nper - kw["noverlap"])
    return Frf(
        omega=2 * np.pi * f,
        h1=h1,
        h2=h2,
        coherence=np.nan_to_num(coh),
        ts=ts,
        settings={"window": window, "segment_s": segment_s, "overlap": overlap, "segments": int(n_seg)},
    )


def second_difference(x: np.ndarray, ts: float) -> np.ndarray:
    """``(x[k+1] - 2 x[k] + x[k-1]) / ts^2`` for k = 1..N-2 (length N-2)."""
    return (x[2:] - 2.0 * x[1:-1] + x[:-2]) / ts**2


def parse_windows(text: str, n: int) -> tuple[tuple[int, int], ...]:
    """The analysis windows of a log's ``frf_windows`` metadata (``"k0:k1,k0:k1"``, controller samples,
    end excluded) over a log of ``n`` samples. Raises :class:`IdentificationError` naming the problem."""
    out = []
    for part in text.split(","):
        try:
            a, b = (int(v) for v in part.split(":"))
        except ValueError:
            raise IdentificationError(f"frf_windows: {part!r} is not a sample range k0:k1") from None
        if not 0 <= a < b <= n:
            raise IdentificationError(f"frf_windows: {a}:{b} is not a range inside the log's {n} samples")
        out.append((a, b))
    if any(b0 > a1 for (_, b0), (a1, _) in zip(out, out[1:])):
        raise IdentificationError("frf_windows: the windows overlap or are out of order")
    return tuple(out)


def estimate_frf_windows(
    u: np.ndarray,
    y: np.ndarray,
    ts: float,
    windows,
    *,
    bins: int = 4,
    select: float = 0.01,
    noise_floor=None,
    n_fft: int | None = None,
) -> Frf:
    """FRF of ``y`` against ``u`` (both (N,) at ``ts``) from whole analysis windows, with its standard error.

    For a test whose every window starts and ends with the input at zero and the response died out
    (the feed-chirp's constant-feed stretches), the DFT of each window obeys ``Y = G U`` exactly (no
    leakage, no window function): ``U_s, Y_s`` are the windows' DFTs (zero-padded to the longest),
    and at each frequency ``H = sum_s conj(U_s) Y_s / sum_s |U_s|^2`` over the windows that excite it
    (``|U_s|^2`` within ``select`` of the largest, over ``+-bins`` neighbouring bins: a swept sine
    excites each frequency in one or two windows, and the others would only add noise); a bin that
    no window excites (its largest ``|U_s|^2`` below 1e-4 of the median bin's: outside the sweep)
    is nan with coherence 0.

    The noise power per bin ``sigma^2`` is estimated from the residual of a local model: over
    ``+-bins`` neighbouring bins, ``Y = (h0 + h1 d + h2 d^2) U`` fitted by least squares (the local
    polynomial idea of Pintelon and Schoukens, without the transient term the design makes
    unnecessary), its residual divided by its degrees of freedom; ``noise_floor`` ((F,) per-bin noise
    power, e.g. the encoders' quantization) bounds it from below; ``n_fft`` fixes the DFT length (default:
    the longest window), so that two estimates share one grid. Then ``std = sigma / sqrt(sum |U|^2)``
    and the coherence ``|H|^2 sum|U|^2 / (|H|^2 sum|U|^2 + n sigma^2)`` (the share of the output power
    the input explains, ``n`` the windows used). ``h2`` is ``sum |Y|^2 / sum conj(Y) U`` over the same windows.
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise IdentificationError(f"input and output must be 1-D arrays of the same length, found {u.shape} and {y.shape}")
    windows = [(int(a), int(b)) for a, b in windows if 0 <= a < b <= u.size]
    if not windows:
        raise IdentificationError("no analysis window lies inside the signals")
    seg = np.concatenate([u[a:b] for a, b in windows] + [y[a:b] for a, b in windows])
    if not np.all(np.isfinite(seg)):
        raise IdentificationError("input or output contains NaN or inf inside an analysis window")
    nfft = n_fft or max(b - a for a, b in windows)
    U = np.stack([np.fft.rfft(u[a:b], n=nfft) for a, b in windows])
    Y = np.stack([np.fft.rfft(y[a:b], n=nfft) for a, b in windows])
    pu = np.abs(U) ** 2
    k = int(bins)
    # the windows that excite each bin: the largest |U|^2 of the bin's neighbourhood, against the best window's
    near = pu.copy()
    for sh in range(1, k + 1):
        near[:, sh:] = np.maximum(near[:, sh:], pu[:, :-sh])
        near[:, :-sh] = np.maximum(near[:, :-sh], pu[:, sh:])
    peak = near.max(axis=0)
    keep = near >= select * peak[None, :]
    keep &= near > 0
    # a bin no window excites (outside the sweep's range: its input is leakage, 1e-6 of the rest) holds
    # no estimate: nan, coherence 0
    excited = peak >= 1e-4 * np.median(peak[peak > 0]) if np.any(peak > 0) else np.zeros(peak.shape, dtype=bool)
    keep &= excited[None, :]
    suu = np.sum(pu * keep, axis=0)
    suy = np.sum(np.conj(U) * Y * keep, axis=0)
    syy = np.sum(np.abs(Y) ** 2 * keep, axis=0)
    n_used = keep.sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        h1 = np.where(excited, suy / suu, np.nan)
        h2 = np.where(excited, syy / np.conj(suy), np.nan)
    sigma2 = _local_noise(U, Y, keep, k)
    if noise_floor is not None:
        sigma2 = np.fmax(sigma2, np.asarray(noise_floor, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        std = np.sqrt(sigma2 / suu)
        p_sig = np.abs(h1) ** 2 * suu
        coh = p_sig / (p_sig + n_used * sigma2)
    f = np.fft.rfftfreq(nfft, ts)
    return Frf(
        omega=2 * np.pi * f,
        h1=h1,
        h2=h2,
        coherence=np.nan_to_num(np.clip(coh, 0.0, 1.0)),
        ts=ts,
        settings={"estimator": "windows", "windows": len(windows), "window_s": nfft * ts, "bins": k, "select": select},
        std=std,
        averages=n_used,
    )


def _local_noise(U: np.ndarray, Y: np.ndarray, keep: np.ndarray, k: int) -> np.ndarray:
    """Per-bin noise power: residual of ``Y = (h0 + h1 d + h2 d^2) U`` over ``+-k`` bins and the kept windows."""
    S, F = U.shape
    d = np.arange(-k, k + 1)
    basis = np.vander(d, 3, increasing=True).astype(complex)  # (2k+1, 3)
    out = np.full(F, np.nan)
    for j in range(k, F - k):
        ws = np.flatnonzero(keep[:, j])
        if ws.size == 0:
            continue
        a = (U[ws, j - k : j + k + 1, None] * basis[None]).reshape(-1, 3)
        b = Y[ws, j - k : j + k + 1].reshape(-1)
        dof = a.shape[0] - 3
        if dof < 1:
            continue
        x, *_ = np.linalg.lstsq(a, b, rcond=None)
        out[j] = float(np.sum(np.abs(b - a @ x) ** 2)) / dof
    # the edges: the nearest estimate
    first, last = k, F - k - 1
    if F > 2 * k:
        out[:first] = out[first]
        out[last + 1 :] = out[last]
    return out


def quantization_floor(resolution_mm: float, ts: float, omega: np.ndarray, n: int) -> np.ndarray:
    """Per-bin noise power of the encoders' second difference ``D2[x] / ts^2`` (m/s²) in an ``n``-sample
    DFT: quantization as white noise of variance ``q^2 / 12``, shaped by ``|1 - 2 z^-1 + z^-2|^2``."""
    shape = (2.0 - 2.0 * np.cos(np.asarray(omega) * ts)) ** 2
    return n * resolution_mm**2 / 12.0 * shape * (1e-3 / ts**2) ** 2


def blend_frf(accel: Frf, encoder: Frf) -> Frf:
    """The accelerometer's and the encoders' estimates of the same FRF (same grid) combined by their
    inverse variance at each frequency: the encoders where they resolve the motion (low frequencies),
    the accelerometer where they do not. ``accel_share`` says how much the accelerometer weighs."""
    if accel.std is None or encoder.std is None or accel.omega.shape != encoder.omega.shape:
        raise IdentificationError("blend: both estimates need a standard error on the same frequency grid")
    with np.errstate(divide="ignore", invalid="ignore"):
        wa = np.where(np.isfinite(accel.std) & (accel.std > 0), 1.0 / accel.std**2, 0.0)
        we = np.where(np.isfinite(encoder.std) & (encoder.std > 0), 1.0 / encoder.std**2, 0.0)
        total = wa + we
        share = np.where(total > 0, wa / total, np.nan)
        ha = np.where(wa > 0, accel.h1, 0)
        he = np.where(we > 0, encoder.h1, 0)
        h = np.where(total > 0, (wa * ha + we * he) / total, np.nan)
        var = np.where(total > 0, 1.0 / total, np.nan)
        # coherence from the combined noise: |H|^2 / (|H|^2 + n var), n the windows behind the estimate
        n = np.fmax(*(f.averages if f.averages is not None else np.ones(h.shape) for f in (accel, encoder)))
        coh = np.abs(h) ** 2 / (np.abs(h) ** 2 + n * var)
    return Frf(
        omega=accel.omega,
        h1=h,
        h2=h,
        coherence=np.nan_to_num(np.clip(coh, 0.0, 1.0)),
        ts=accel.ts,
        settings={**accel.settings, "blend": "inverse variance of the accelerometer and encoder estimates"},
        std=np.sqrt(var),
        accel_share=share,
        averages=accel.averages,
    )

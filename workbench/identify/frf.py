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
    """

    omega: np.ndarray
    h1: np.ndarray
    h2: np.ndarray
    coherence: np.ndarray
    ts: float
    settings: dict = field(default_factory=dict)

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
    segment_s: float = 4.0,
    overlap: float = 0.5,
    window: str = "hann",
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

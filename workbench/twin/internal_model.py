"""The internal model of the cutting-force harmonics: ``L(s) = Σ ωi² / (s² + ωi²)`` (seed Eq. 3).

Each term is discretized on its own by the bilinear (Tustin) transform pre-warped at its ωi,
``s = (ωi / tan(ωi Ts / 2)) (z - 1) / (z + 1)``, which puts its poles exactly at ``exp(±j ωi Ts)``
(on the unit circle: the filter's gain is infinite at ωi, as in continuous time), and the terms
are summed in parallel. The filter is kept as second-order sections in scipy's transposed direct
form II, so that a whole batch is filtered by ``lfilter`` with carried state ``zi``; the same
filter as one rational function (:meth:`InternalModel.transfer_function`) enters the predictor's
recursion, and its state space (:meth:`InternalModel.state_space`) steps one sample at a time in
the tests' reference of that recursion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InternalModel:
    """``L(z)`` as parallel sections: ``b``, ``a`` of shape (m, 3) (a[:, 0] == 1), ``omegas`` in rad/s."""

    omegas: tuple[float, ...]
    ts: float
    b: np.ndarray
    a: np.ndarray

    @classmethod
    def design(cls, omegas, ts: float) -> InternalModel:
        """Discretize ``L(s)`` for ``omegas`` (rad/s, each in (0, π/Ts))."""
        from workbench.errors import TwinError

        om = tuple(float(w) for w in np.atleast_1d(np.asarray(omegas, dtype=float)))
        if not om:
            raise TwinError("internal model: expected at least one frequency omega (rad/s)")
        b, a = [], []
        for w in om:
            if not np.isfinite(w) or w <= 0 or w * ts >= np.pi:
                raise TwinError(f"internal model: omega {w:g} rad/s is outside (0, pi/Ts) = (0, {np.pi / ts:.6g}) rad/s")
            c = w / np.tan(w * ts / 2)  # pre-warped bilinear constant
            # w^2 / (s^2 + w^2) with s = c (z - 1)/(z + 1):  w^2 (z + 1)^2 / (c^2 (z - 1)^2 + w^2 (z + 1)^2)
            num = w**2 * np.array([1.0, 2.0, 1.0])
            den = c**2 * np.array([1.0, -2.0, 1.0]) + w**2 * np.array([1.0, 2.0, 1.0])
            b.append(num / den[0])
            a.append(den / den[0])
        return cls(omegas=om, ts=float(ts), b=np.array(b), a=np.array(a))

    @property
    def order(self) -> int:
        """The number of states (2 per frequency)."""
        return 2 * len(self.omegas)

    def poles(self) -> np.ndarray:
        """The discrete poles (2 per frequency), complex."""
        return np.concatenate([np.roots(a) for a in self.a])

    def filter(self, e: np.ndarray, zi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(L e, final state)`` of a batch; ``zi`` (order,) is the state carried from the previous batch."""
        from scipy.signal import lfilter

        e = np.asarray(e, dtype=float)
        z = np.zeros(self.order) if zi is None else np.asarray(zi, dtype=float)
        out = np.zeros_like(e)
        zf = np.empty(self.order)
        for i in range(len(self.omegas)):
            y, zf[2 * i: 2 * i + 2] = lfilter(self.b[i], self.a[i], e, zi=z[2 * i: 2 * i + 2])
            out += y
        return out, zf

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(A, B, C, D)`` on :meth:`filter`'s state: ``s' = A s + B e``, ``L e = C s + D e``."""
        n = self.order
        A = np.zeros((n, n))
        B = np.zeros(n)
        C = np.zeros(n)
        D = 0.0
        for i in range(len(self.omegas)):
            b0, b1, b2 = self.b[i]
            _, a1, a2 = self.a[i]
            j = 2 * i
            A[j: j + 2, j: j + 2] = [[-a1, 1.0], [-a2, 0.0]]
            B[j: j + 2] = [b1 - a1 * b0, b2 - a2 * b0]
            C[j] = 1.0
            D += b0
        return A, B, C, D

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` of ``L`` as one rational filter in ``z⁻¹`` (``lfilter``'s convention, den[0] == 1):
        the parallel sections over their common denominator. Computed once (the predictor's
        recursion asks for it every window): read-only arrays."""
        kept = self.__dict__.get("_transfer_function")
        if kept is not None:
            return kept
        den = np.array([1.0])
        for a in self.a:
            den = np.convolve(den, a)
        num = np.zeros(den.size)
        for i, b in enumerate(self.b):
            t = b
            for j, a in enumerate(self.a):
                if j != i:
                    t = np.convolve(t, a)
            num[: t.size] += t
        num.flags.writeable = den.flags.writeable = False
        object.__setattr__(self, "_transfer_function", (num, den))
        return num, den

    def response(self, omega: np.ndarray) -> np.ndarray:
        """``L(exp(j omega Ts))`` (omega in rad/s), complex."""
        z = np.exp(1j * np.asarray(omega, dtype=float) * self.ts)
        return sum(np.polyval(b, z) / np.polyval(a, z) for b, a in zip(self.b, self.a))


@dataclass(frozen=True)
class Harmonic:
    """One frequency of an internal model and where it came from.

    ``hz``: the frequency the controller's samples see (in (0, 1/(2 Ts))); ``source``: e.g.
    ``"2x spindle (233.3 Hz)"`` or ``"3x spindle (450 Hz, above Nyquist: its alias)"``.
    """

    hz: float
    source: str
    omega: float  # rad/s (for a harmonic below the Nyquist frequency: 2 pi k rpm / 60, as it was always computed)
    multiple: int | None = None  # of the spindle speed


def fold_hz(f_hz: float, ts: float) -> float:
    """The frequency in [0, 1/(2 Ts)] that a sinusoid of ``f_hz`` shows at the sample period ``ts``
    (the frequency itself when it is below the Nyquist frequency, exactly)."""
    fs = 1.0 / ts
    if 0 <= f_hz <= fs / 2:
        return float(f_hz)
    r = float(np.mod(f_hz, fs))
    return r if r <= fs / 2 else fs - r


def spindle_harmonics(rpm: float, multiples, ts: float, *, tol_hz: float = 0.5) -> tuple[list[Harmonic], list[str]]:
    """The internal model's frequencies for these ``multiples`` of the spindle speed ``rpm``, as the
    controller sees them: a harmonic above the Nyquist frequency does not vanish from the encoders,
    it shows at its alias (450 Hz tooth passing at 500 Hz sampling: 50 Hz), so it is folded into
    (0, 1/(2 Ts)) and labelled so. One that folds within ``tol_hz`` of 0 or of the Nyquist
    frequency cannot be modelled (L's poles would sit on the real axis) and is dropped, as is one
    that folds onto a frequency already there; each drop is a one-line warning.
    Returns ``(harmonics, warnings)``."""
    nyq = 0.5 / ts
    out: list[Harmonic] = []
    warnings: list[str] = []
    for k in multiples:
        f = k * rpm / 60.0
        fa = fold_hz(f, ts)
        if fa < tol_hz or nyq - fa < tol_hz:
            edge = "0 Hz" if fa < tol_hz else f"the Nyquist frequency ({nyq:g} Hz)"
            warnings.append(f"internal model: harmonic {k} of {rpm:g} rpm ({f:.4g} Hz) shows at {fa:.4g} Hz, on {edge}, at Ts = {ts:g} s: dropped")
            continue
        twin = next((h for h in out if abs(h.hz - fa) < tol_hz), None)
        if twin is not None:
            warnings.append(f"internal model: harmonic {k} of {rpm:g} rpm ({f:.4g} Hz) shows at {fa:.4g} Hz, where {twin.source} is already: dropped")
            continue
        if fa == f:
            out.append(Harmonic(fa, f"{k}x spindle ({f:.4g} Hz)", 2 * np.pi * k * rpm / 60.0, k))
        else:
            out.append(Harmonic(fa, f"{k}x spindle ({f:.4g} Hz, above the Nyquist frequency: its alias)", 2 * np.pi * fa, k))
    return out, warnings

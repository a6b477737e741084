"""One small value type for the discrete systems that cross a module boundary (issue 39).

A model Ĝ(z) goes from the identification (or the machine file's nominal Eq. 16) to the twin's
LPFBS and the feedrate loop; the machine's true linear dynamics go to the oracle. Each travels as
one :class:`Discrete`: its coefficients exactly as they were written or fitted (python-control's
``TransferFunction`` strips a numerator's leading zeros, which the recursions here read as the
model's delay), its sample period with it, and ``tf`` for python-control where its tools are
wanted. Inside a module the arrays are taken out (``model.num``, ``model.den``) for the numerical
kernels (``scipy.signal.lfilter``'s convention: descending powers of z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Discrete:
    """``G(z) = num(z) / den(z)``, coefficients in descending powers of z ((nb+1,) and (na+1,)),
    sample period ``ts`` (s). The coefficients are held as float arrays; nothing is normalized."""

    num: np.ndarray
    den: np.ndarray
    ts: float

    def __post_init__(self):
        num = np.asarray(self.num, dtype=float).reshape(-1)
        den = np.asarray(self.den, dtype=float).reshape(-1)
        if num.size == 0 or den.size == 0 or not (np.isfinite(num).all() and np.isfinite(den).all()):
            raise ValueError(f"a discrete model needs finite coefficients, found num {num.tolist()}, den {den.tolist()}")
        if den[0] == 0:
            raise ValueError(f"a discrete model's denominator must lead with a non-zero coefficient, found {den.tolist()}")
        if not (np.isfinite(self.ts) and self.ts > 0):
            raise ValueError(f"a discrete model's sample period must be > 0 s, found {self.ts!r}")
        object.__setattr__(self, "num", num)
        object.__setattr__(self, "den", den)
        object.__setattr__(self, "ts", float(self.ts))

    @classmethod
    def from_tf(cls, tf) -> Discrete:
        """From a SISO discrete ``control.TransferFunction`` (its ``dt`` the sample period)."""
        if tf.ninputs != 1 or tf.noutputs != 1 or not tf.dt or tf.dt is True:
            raise ValueError(f"expected a SISO discrete transfer function with a sample period, found {tf!r}")
        return cls(np.asarray(tf.num[0][0]), np.asarray(tf.den[0][0]), float(tf.dt))

    @property
    def tf(self):
        """The model as a ``control.TransferFunction`` with ``dt = ts``."""
        import control

        return control.TransferFunction(self.num, self.den, self.ts)

    def require_rate(self, ts: float, what: str, against: str, error: type[Exception] = ValueError) -> Discrete:
        """This model, if it is sampled at ``ts`` (s); else ``error``: "``what`` is sampled at …
        ms, ``against`` at … ms" (e.g. "the x axis model", "the loop")."""
        if self.ts != ts:
            raise error(f"{what} is sampled at {self.ts * 1e3:g} ms, {against} at {ts * 1e3:g} ms")
        return self

    def rest_command(self, x_mm: float) -> float:
        """The constant input that holds the output at ``x_mm`` (``x / G(1)``)."""
        return x_mm * np.polyval(self.den, 1.0) / np.polyval(self.num, 1.0)

    def __repr__(self) -> str:
        return f"Discrete(num={self.num.tolist()}, den={self.den.tolist()}, ts={self.ts:g})"

"""The contour limit of each window: fixed (the seed's E_max) or adaptive (issue 17).

With a tolerance (the adaptive margin), the contour limit of each window is the tolerance less an
upper quantile (``quantile``; 1: the largest) of the recent misses of the contour prediction over
``windows`` windows; a miss is the measured distance from the encoders to the path less the |ε̃|
that the plan predicted for that sample when it was planned (so it covers the twin's error, the
look-ahead and Eq. 13's linear estimate alike). Its history starts with ``calibration`` misses
where given (measured before the run, e.g. on the twin's validation predictions of its
pre-training cycle: a conformal calibration set, counted as one window); without any, the limit is
the fixed E_max until the first window is measured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.feedrate.settings import LOOP


@dataclass(frozen=True, eq=False)
class Margin:
    """How a closed loop holds its contour limit: ``tolerance_mm`` (None: the fixed E_max
    throughout; else the adaptive margin below it) and its ``calibration_misses`` (mm; the history
    it starts from, see the module doc), and ``priced_to_mm``, where the LP's priced band ends
    (None: no band)."""

    tolerance_mm: float | None = None
    calibration_misses: np.ndarray | None = None
    priced_to_mm: float | None = None


class ContourMargin:
    """The contour limit (mm) window by window; :meth:`record` adds a window's misses."""

    def __init__(self, e_max_mm: float, *, tolerance_mm: float | None = None, windows: int = LOOP.margin_windows, quantile: float = LOOP.margin_quantile, calibration: np.ndarray | None = None):
        from workbench.errors import FeedrateError

        from workbench.feedrate.settings import LoopSettings
        from workbench.settings import check

        if tolerance_mm is not None:  # the range of LoopSettings.margin_quantile
            check(LoopSettings, "margin_quantile", quantile, error=FeedrateError)
        self.e_max_mm, self.tolerance_mm, self.windows, self.quantile = e_max_mm, tolerance_mm, windows, quantile
        self.calibration = None if calibration is None or not np.size(calibration) else np.asarray(calibration, dtype=float)
        self.misses: list[np.ndarray] = []  # per window run: measured distance - planned |ε̃| (mm)

    @property
    def adaptive(self) -> bool:
        return self.tolerance_mm is not None

    def record(self, miss_mm: np.ndarray) -> None:
        self.misses.append(miss_mm)

    def limit(self) -> float | None:
        """This window's limit: None (the LP's own E_max) without a tolerance; else the tolerance
        less the quantile of the misses of the last ``windows`` windows (the calibration counting as
        one), within [0.25, 1] × the tolerance; E_max while there is no history."""
        if self.tolerance_mm is None:
            return None
        history = ([self.calibration] if self.calibration is not None else []) + self.misses
        if not history:
            return self.e_max_mm
        recent = np.concatenate(history[-self.windows:])
        # the largest (the default quantile, 1) by max: np.quantile's to the bit for finite misses,
        # at a tenth of its time (an infinite miss: inf, so the limit's floor, where np.quantile's
        # interpolation gives nan)
        q = float(recent.max() if self.quantile == 1.0 else np.quantile(recent, self.quantile))
        return float(np.clip(self.tolerance_mm - max(q, 0.0), 0.25 * self.tolerance_mm, self.tolerance_mm))

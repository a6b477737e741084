"""A path whose evaluations are kept: the closed loop evaluates the same plan several times.

Window by window the loop evaluates the path at the same positions again and again: a plan on
the true path (the planner's check), its predicted contour error (the loop's), its desired
positions (the pre-compensation's), then its first window as the queued one and as the next
window's history. :class:`KeptPath` evaluates each position once (``f`` and ``f'`` together) and
looks it up after that: the values are the wrapped path's to the bit (its evaluation is point by
point), and about half of the loop's points are found again (measured on the butterfly's DT run).
"""

from __future__ import annotations

import numpy as np


class KeptPath:
    """``path`` (``length_mm``, ``f``, ``df``, ``f_df``; everything else passed through) with the
    values at every position evaluated in arrays of up to ``max_size`` points kept (larger arrays,
    a dense grid, are evaluated and not kept); at ``max_points`` kept the store starts again."""

    def __init__(self, path, *, max_size: int, max_points: int = 100_000):
        self.path = path
        self.max_size, self.max_points = int(max_size), max(int(max_points), int(max_size))
        self._rows_kept = np.empty((self.max_points, 4))  # [x, y, x', y'] (mm, mm per unit p) per position kept
        self._index: dict[float, int] = {}  # p -> its row (ints: nothing for the garbage collector to walk)

    def __getattr__(self, name):  # length_mm, theta, curvature, ...: the path's own
        return getattr(self.path, name)

    def _rows(self, p) -> np.ndarray | None:
        """(n, 4) ``[f(p), f'(p)]`` of a 1-D ``p`` of up to ``max_size`` finite points, else None."""
        p = np.asarray(p, dtype=float)
        if p.ndim != 1 or p.size > self.max_size or not np.isfinite(p).all():
            return None
        vals = p.tolist()
        index = self._index
        new = list(set(vals).difference(index))  # (any order: each point's values are its own)
        if new:
            if len(index) + len(new) > self.max_points:
                index.clear()
            x, d = self.path.f_df(np.array(new))
            at = len(index)
            self._rows_kept[at: at + len(new), :2], self._rows_kept[at: at + len(new), 2:] = x, d
            index.update(zip(new, range(at, at + len(new))))
        return self._rows_kept[list(map(index.__getitem__, vals))]

    def f(self, p) -> np.ndarray:
        """(len(p), 2) points on the path (mm)."""
        r = self._rows(p)
        return self.path.f(p) if r is None else np.ascontiguousarray(r[:, :2])

    def df(self, p) -> np.ndarray:
        """(len(p), 2) ``df/dp`` (mm per unit p)."""
        r = self._rows(p)
        return self.path.df(p) if r is None else np.ascontiguousarray(r[:, 2:])

    def f_df(self, p) -> tuple[np.ndarray, np.ndarray]:
        """``(f(p), df/dp)``."""
        r = self._rows(p)
        return self.path.f_df(p) if r is None else (np.ascontiguousarray(r[:, :2]), np.ascontiguousarray(r[:, 2:]))

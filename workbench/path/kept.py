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
        self._index: dict[int, int] = {}  # a position's bits (int64: 0.0 and -0.0 apart) -> its row

    def __getattr__(self, name):  # length_mm, theta, curvature, ...: the path's own
        path = self.__dict__.get("path")  # (absent while copy or pickle builds the object)
        if path is None or name.startswith("__"):
            raise AttributeError(name)
        return getattr(path, name)

    def __getstate__(self) -> dict:  # copied or pickled: the path and the sizes, not what was kept
        return {"path": self.path, "max_size": self.max_size, "max_points": self.max_points}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], max_size=state["max_size"], max_points=state["max_points"])

    def _rows(self, p) -> np.ndarray | None:
        """(n, 4) ``[f(p), f'(p)]`` of a 1-D float64 ``p`` of up to ``max_size`` finite points,
        else None (the caller asks the path itself)."""
        p = np.asarray(p)
        if p.dtype != np.float64 or p.ndim != 1 or p.size > self.max_size or not np.isfinite(p).all():
            return None
        keys = np.ascontiguousarray(p).view(np.int64).tolist()
        index = self._index
        new = set(keys).difference(index)  # (in any order: each point's values are its own)
        if new:
            if len(index) + len(new) > self.max_points:  # full: start again, with this array's points
                index.clear()
                new = set(keys)
            new = list(new)
            x, d = self.path.f_df(np.array(new, dtype=np.int64).view(np.float64))
            at = len(index)
            self._rows_kept[at: at + len(new), :2], self._rows_kept[at: at + len(new), 2:] = x, d
            index.update(zip(new, range(at, at + len(new))))
        return self._rows_kept[list(map(index.__getitem__, keys))]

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

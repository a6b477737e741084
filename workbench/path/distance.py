"""Distance from measured points to a path: the contour error.

- :class:`PathDistance`: to the whole path (a dense polyline, the nearest segment): the closed
  loop's and the comparison's measured contour error;
- :func:`lagged_path_distance`: to a recorded run's own desired positions near the same sample
  (time-local, so a self-crossing path is not mistaken for the nearby branch).
"""

from __future__ import annotations

import numpy as np


class PathDistance:
    """Distance from points to a path (dense polyline, nearest segment)."""

    def __init__(self, path, *, spacing_mm: float = 0.002):
        from scipy.spatial import cKDTree

        n = max(1000, int(np.ceil(path.length_mm / spacing_mm)))
        self.pts = path.f(np.linspace(0, 1, n + 1))
        self.tree = cKDTree(self.pts)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        _, i = self.tree.query(xy)
        best = np.full(len(xy), np.inf)
        for j0 in (i - 1, i):
            j0 = np.clip(j0, 0, len(self.pts) - 2)
            a, b = self.pts[j0], self.pts[j0 + 1]
            ab = b - a
            t = np.clip(np.einsum("ij,ij->i", xy - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30), 0, 1)
            d = np.linalg.norm(xy - (a + t[:, None] * ab), axis=1)
            best = np.minimum(best, d)
        return best


def lagged_path_distance(xy: np.ndarray, ref: np.ndarray, *, window: int = 25) -> np.ndarray:
    """Distance (N,) from each point ``xy[k]`` to the polyline ``ref`` (N, 2) near the same sample:
    the nearest vertex ``ref[k+o]`` for ``|o| <= window`` (50 ms at 500 Hz: the servo lag), then
    the exact distance to its two segments (the contour error of a recorded run whose desired
    positions are logged; time-local, so a self-crossing path is not mistaken for the nearby
    branch; O(N window))."""
    xy = np.asarray(xy, dtype=float)
    ref = np.asarray(ref, dtype=float)
    n = len(xy)
    if n < 2:
        return np.zeros(n)
    k = np.arange(n)
    rx, ry, x, y = ref[:, 0], ref[:, 1], xy[:, 0], xy[:, 1]
    best_d2 = np.full(n, np.inf)
    best_j = k.copy()
    for o in range(-window, window + 1):
        j = np.clip(k + o, 0, n - 1)
        d2 = (rx[j] - x) ** 2 + (ry[j] - y) ** 2
        better = d2 < best_d2
        best_d2[better] = d2[better]
        best_j[better] = j[better]
    out = np.sqrt(best_d2)
    for j0 in (best_j - 1, best_j):  # the segments on either side of the nearest vertex
        j0 = np.clip(j0, 0, n - 2)
        a, ab = ref[j0], ref[j0 + 1] - ref[j0]
        d = xy - a
        t = np.clip(np.einsum("ij,ij->i", d, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30), 0.0, 1.0)
        np.minimum(out, np.hypot(d[:, 0] - t * ab[:, 0], d[:, 1] - t * ab[:, 1]), out=out)
    return out

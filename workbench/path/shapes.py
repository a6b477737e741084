"""Simple toolpaths for tests and examples: a line, a circle, a square with sharp corners.

Each has the interface of :class:`~workbench.path.nurbs.ArcLengthPath`: ``length_mm``, ``f(p)``,
``df(p)`` (``= L`` times the unit tangent), ``theta(p)``, ``curvature(p)``, with ``p`` the
normalized arc length in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Polyline:
    """Straight segments through ``points`` (K, 2) mm, by arc length (corners are sharp)."""

    points: np.ndarray

    @property
    def _s(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))])

    @property
    def length_mm(self) -> float:
        return float(self._s[-1])

    def _seg(self, p):
        s = np.clip(np.asarray(p, dtype=float), 0, 1) * self.length_mm
        k = np.clip(np.searchsorted(self._s, s, side="right") - 1, 0, len(self.points) - 2)
        return s, k

    def f(self, p):
        s, k = self._seg(p)
        a, b = self.points[k], self.points[k + 1]
        t = ((s - self._s[k]) / (self._s[k + 1] - self._s[k]))[:, None]
        return a + t * (b - a)

    def df(self, p):
        _, k = self._seg(p)
        d = self.points[k + 1] - self.points[k]
        return self.length_mm * d / np.linalg.norm(d, axis=1, keepdims=True)

    def f_df(self, p):
        """``(f(p), df/dp)`` (the interface of :meth:`workbench.path.nurbs.ArcLengthPath.f_df`)."""
        return self.f(p), self.df(p)

    def theta(self, p):
        d = self.df(p)
        return np.arctan2(d[:, 1], d[:, 0])

    def curvature(self, p):
        return np.zeros(np.asarray(p).shape)


@dataclass(frozen=True)
class Circle:
    """A circle of ``radius_mm`` about ``center`` starting at angle 0, counter-clockwise."""

    radius_mm: float
    center: tuple[float, float] = (0.0, 0.0)

    @property
    def length_mm(self) -> float:
        return float(2 * np.pi * self.radius_mm)

    def f(self, p):
        a = 2 * np.pi * np.clip(np.asarray(p, dtype=float), 0, 1)
        return np.column_stack([self.center[0] + self.radius_mm * np.cos(a), self.center[1] + self.radius_mm * np.sin(a)])

    def df(self, p):
        a = 2 * np.pi * np.clip(np.asarray(p, dtype=float), 0, 1)
        return self.length_mm * np.column_stack([-np.sin(a), np.cos(a)])

    def f_df(self, p):
        """``(f(p), df/dp)`` (the interface of :meth:`workbench.path.nurbs.ArcLengthPath.f_df`)."""
        return self.f(p), self.df(p)

    def theta(self, p):
        d = self.df(p)
        return np.arctan2(d[:, 1], d[:, 0])

    def curvature(self, p):
        return np.full(np.asarray(p).shape, 1.0 / self.radius_mm)


def line(length_mm: float = 20.0) -> Polyline:
    return Polyline(np.array([[0.0, 0.0], [length_mm, 0.0]]))


def square(side_mm: float = 10.0) -> Polyline:
    return Polyline(np.array([[0.0, 0.0], [side_mm, 0.0], [side_mm, side_mm], [0.0, side_mm], [0.0, 0.0]]))

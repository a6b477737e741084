"""Toolpaths: NURBS curves and their arc-length parametrization ``f(p)``, ``p`` in [0, 1].

``p`` is normalized arc length (``shared/DESIGN.md``, "The path"): path speed is ``L dp/dt`` and a
feed limit is linear in ``p``. The reparametrization is done once: the NURBS is sampled densely
(adaptively refined where the chord deviates from the arc), the cumulative chord length gives
``s(u)``, and a monotone (PCHIP) interpolant gives ``u(p)``. Points ``f(p) = C(u(p))`` always lie on
the exact curve; only the speed along it carries the (tiny) chord error.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.errors import WorkbenchError

BUTTERFLY = Path(__file__).resolve().parents[2] / "datasets" / "paths" / "butterfly_nurbs.json"


class PathFileError(WorkbenchError, ValueError):
    """A toolpath file is missing or not a valid NURBS description."""


@dataclass(frozen=True)
class Nurbs:
    """A planar NURBS curve on ``u`` in ``[knots[degree], knots[-degree-1]]``.

    Attributes
    ----------
    degree : polynomial degree.
    control_points : (n, 2) mm.
    weights : (n,) positive.
    knots : (n + degree + 1,) non-decreasing.
    """

    name: str
    degree: int
    control_points: np.ndarray
    weights: np.ndarray
    knots: np.ndarray

    def _splines(self, order: int = 0) -> list:
        """The homogeneous spline and its derivatives up to ``order``, built once (a hot path: the
        feedrate LP evaluates the path several times per window)."""
        from scipy.interpolate import BSpline

        cache = self.__dict__.setdefault("_spline_cache", [])
        if not cache:
            c = np.column_stack((self.control_points * self.weights[:, None], self.weights))
            cache.append(BSpline(self.knots, c, self.degree, extrapolate=False))
        while len(cache) <= order:
            cache.append(cache[0].derivative(len(cache)))
        return cache[: order + 1]

    @property
    def domain(self) -> tuple[float, float]:
        return float(self.knots[self.degree]), float(self.knots[-self.degree - 1])

    def derivatives(self, u: np.ndarray, order: int = 2) -> list[np.ndarray]:
        """[C(u), C'(u), C''(u)] (each (len(u), 2), mm and mm per unit u) up to ``order``."""
        u = np.clip(np.asarray(u, dtype=float), *self.domain)
        h = [spl(u) for spl in self._splines(order)]
        A = [d[:, :2] for d in h]
        w = [d[:, 2:] for d in h]
        C = A[0] / w[0]
        out = [C]
        if order >= 1:
            C1 = (A[1] - w[1] * C) / w[0]
            out.append(C1)
        if order >= 2:
            out.append((A[2] - 2 * w[1] * C1 - w[2] * C) / w[0])
        return out


def load_nurbs(path: str | os.PathLike | None = None) -> Nurbs:
    """Read a NURBS JSON file (keys ``degree``, ``control_points``, ``weights``, ``knots``)."""
    p = Path(path) if path is not None else BUTTERFLY
    try:
        d = json.loads(p.read_text())
        deg = int(d["degree"])
        P = np.asarray(d["control_points"], dtype=float)
        w = np.asarray(d["weights"], dtype=float)
        k = np.asarray(d["knots"], dtype=float)
    except FileNotFoundError:
        raise PathFileError(f"{p}: no such file") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise PathFileError(f"{p}: not a NURBS file ({type(exc).__name__}: {exc})") from None
    n = P.shape[0]
    if P.ndim != 2 or P.shape[1] != 2:
        raise PathFileError(f"{p}: control_points: expected a list of [x, y] pairs, found shape {P.shape}")
    if w.shape != (n,) or np.any(w <= 0):
        raise PathFileError(f"{p}: weights: expected {n} positive numbers")
    if k.shape != (n + deg + 1,) or np.any(np.diff(k) < 0):
        raise PathFileError(f"{p}: knots: expected {n + deg + 1} non-decreasing numbers, found {k.size}")
    return Nurbs(name=str(d.get("name", p.stem)), degree=deg, control_points=P, weights=w, knots=k)


@dataclass(frozen=True)
class ArcLengthPath:
    """A curve by normalized arc length: ``f(p)``, ``f'(p)``, ``theta(p)``, curvature.

    ``length_mm`` is ``L``; ``f'(p) = L t(p)`` with ``t`` the unit tangent.
    """

    nurbs: Nurbs
    length_mm: float
    _p: np.ndarray  # (K,) dense samples of p
    _u: np.ndarray  # (K,) matching u

    @classmethod
    def from_nurbs(cls, nurbs: Nurbs, *, samples: int = 200_001, tol_mm: float = 1e-7) -> ArcLengthPath:
        """Reparametrize: dense chord lengths, refined until the chord sum changes by < ``tol_mm``."""
        from scipy.integrate import cumulative_simpson

        u0, u1 = nurbs.domain
        u = np.linspace(u0, u1, samples)
        # speed |C'(u)|, integrated by Simpson on a dense grid: the arc length s(u)
        for _ in range(4):
            speed = np.linalg.norm(nurbs.derivatives(u, order=1)[1], axis=1)
            s = cumulative_simpson(speed, x=u, initial=0.0)
            u2 = np.linspace(u0, u1, 2 * u.size - 1)
            speed2 = np.linalg.norm(nurbs.derivatives(u2, order=1)[1], axis=1)
            s2 = cumulative_simpson(speed2, x=u2, initial=0.0)
            if abs(s2[-1] - s[-1]) < tol_mm:
                u, s = u2, s2
                break
            u = u2
        s = np.maximum.accumulate(s)
        L = float(s[-1])
        return cls(nurbs=nurbs, length_mm=L, _p=s / L, _u=u)

    def u_of_p(self, p: np.ndarray) -> np.ndarray:
        from scipy.interpolate import PchipInterpolator

        interp = getattr(self, "_interp", None)
        if interp is None:
            keep = np.concatenate(([True], np.diff(self._p) > 0))
            interp = PchipInterpolator(self._p[keep], self._u[keep])
            object.__setattr__(self, "_interp", interp)
        return interp(np.clip(np.asarray(p, dtype=float), 0.0, 1.0))

    def f(self, p: np.ndarray) -> np.ndarray:
        """(len(p), 2) points on the curve (mm)."""
        return self.nurbs.derivatives(self.u_of_p(p), order=0)[0]

    def df(self, p: np.ndarray) -> np.ndarray:
        """(len(p), 2) ``df/dp = L * unit tangent`` (mm per unit p)."""
        d1 = self.nurbs.derivatives(self.u_of_p(p), order=1)[1]
        return self.length_mm * d1 / np.linalg.norm(d1, axis=1, keepdims=True)

    def f_df(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(f(p), df/dp)`` in one evaluation of the curve (the same values as :meth:`f`, :meth:`df`)."""
        c, d1 = self.nurbs.derivatives(self.u_of_p(p), order=1)
        return c, self.length_mm * d1 / np.linalg.norm(d1, axis=1, keepdims=True)

    def theta(self, p: np.ndarray) -> np.ndarray:
        """Inclination of the tangent (rad)."""
        d = self.df(p)
        return np.arctan2(d[:, 1], d[:, 0])

    def curvature(self, p: np.ndarray) -> np.ndarray:
        """Unsigned curvature (1/mm)."""
        _, d1, d2 = self.nurbs.derivatives(self.u_of_p(p), order=2)
        cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
        return np.abs(cross) / np.linalg.norm(d1, axis=1) ** 3


def butterfly() -> ArcLengthPath:
    """The butterfly benchmark toolpath (``datasets/paths/butterfly_nurbs.json``), by arc length."""
    return ArcLengthPath.from_nurbs(load_nurbs(BUTTERFLY))

"""Discrete transfer-function fit to FRF data: Sanathanan–Koerner iterations, then Gauss–Newton.

Model (descending powers of z, as Eq. 16 is written)::

    G(z) = (b_0 z^nb + ... + b_nb) / (z^na + a_1 z^(na-1) + ... + a_na),    nb <= na

1. **Linearized least squares** ``B(z_k) - H_k A(z_k) ~ 0`` on the unit circle ``z_k = exp(j w_k Ts)``,
   weighted by ``w_k / |H_k|`` (relative error) with ``w_k`` the coherence ``gamma^2`` inside the band
   (points below the coherence threshold and outside the band: 0).
2. **Sanathanan–Koerner**: repeat with the weights divided by ``|A_prev(z_k)|`` until the
   coefficients settle (the linearization's bias toward high-gain ``A`` goes away).
3. **Gauss–Newton** (``scipy.optimize.least_squares``) on the weighted relative error itself.
4. **Stability enforced**: a pole outside the unit circle is reflected to ``1 / conj(p)`` (same
   magnitude response up to a constant), the numerator refitted with the denominator fixed (a
   linear problem), and then numerator and poles refined together with every pole constrained
   inside the unit circle (radius ``0.9995 tanh``/``sigmoid`` parametrization). The fit reports how
   many poles were reflected.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.identify.frf import Frf, IdentificationError
from workbench.identify.settings import IDENTIFY


@dataclass(frozen=True)
class Root:
    """A pole or zero in z, with its continuous equivalent ``s = ln(z) / Ts``."""

    z: complex
    f_hz: float  # natural frequency |s| / 2 pi
    zeta: float  # damping -Re(s) / |s| (nan for z <= 0 on the real axis)

    @classmethod
    def of(cls, z: complex, ts: float) -> Root:
        z = complex(z)
        if abs(z) < 1e-12 or (abs(z.imag) < 1e-12 and z.real < 0):
            return cls(z, float("nan"), float("nan"))
        s = np.log(z) / ts
        wn = abs(s)
        return cls(z, float(wn / (2 * np.pi)), float(-s.real / wn) if wn > 0 else float("nan"))


def padded_numerator(num, den) -> np.ndarray:
    """``num`` padded with leading zeros to ``den``'s length: what ``scipy.signal.lfilter`` reads (powers of z⁻¹)."""
    num = np.asarray(num, dtype=float)
    den = np.asarray(den, dtype=float)
    return np.concatenate([np.zeros(den.size - num.size), num]) if num.size < den.size else num


def filter_from_rest(num, den, u, *, rest: float | None = None) -> np.ndarray:
    """``num/den`` driven by ``u``, at rest before sample 0 under the held input ``rest`` (default ``u[0]``)."""
    from scipy.signal import lfilter, lfiltic

    u = np.asarray(u, dtype=float)
    den = np.asarray(den, dtype=float)
    b = padded_numerator(num, den)
    u0 = float(u[0]) if rest is None else float(rest)
    dc = np.sum(b) / np.sum(den) if abs(np.sum(den)) > 1e-12 else 0.0
    zi = lfiltic(b, den, y=np.full(den.size - 1, dc * u0), x=np.full(b.size - 1, u0))
    return lfilter(b, den, u, zi=zi)[0]


def discrete_response(num, den, ts: float, omega) -> np.ndarray:
    """``num/den`` (descending powers of z) at ``z = exp(j omega ts)``, omega in rad/s: (F,) complex."""
    z = np.exp(1j * np.asarray(omega, dtype=float) * ts)
    return np.polyval(num, z) / np.polyval(den, z)


def roots_of(poly, ts: float) -> list[Root]:
    """The roots of a polynomial in z as :class:`Root`, by natural frequency (roots at or left of 0 last)."""
    p = np.trim_zeros(np.asarray(poly, dtype=float), "f")
    if p.size < 2:
        return []
    return sorted((Root.of(r, ts) for r in np.roots(p)), key=lambda r: (np.nan_to_num(r.f_hz, nan=1e9), r.z.imag))


class DiscreteModel:
    """What every discrete model here offers from its ``num``, ``den`` (descending powers of z) and ``ts``."""

    num: np.ndarray
    den: np.ndarray
    ts: float

    @property
    def tf(self):
        """The model as a ``control.TransferFunction`` with ``dt = ts``."""
        import control

        return control.TransferFunction(self.num, self.den, self.ts)

    @property
    def lti(self):
        """The model as the value type systems cross module boundaries as (:class:`~workbench.lti.Discrete`)."""
        from workbench.lti import Discrete

        return Discrete(self.num, self.den, self.ts)

    def response(self, omega: np.ndarray) -> np.ndarray:
        """``G(exp(j omega Ts))`` (omega in rad/s), (F,) complex."""
        return discrete_response(self.num, self.den, self.ts, omega)

    @property
    def poles(self) -> list[Root]:
        return roots_of(self.den, self.ts)

    @property
    def zeros(self) -> list[Root]:
        return roots_of(self.num, self.ts)


@dataclass(frozen=True)
class TfFit(DiscreteModel):
    """A fitted discrete transfer function and how well it fits.

    Attributes
    ----------
    num, den : coefficients in descending powers of z (``den[0] == 1``).
    ts : sample period (s).
    orders : (nb, na).
    band_hz : the fitted band.
    rel_err_rms, rel_err_max : relative FRF error ``|G - H| / |H|`` over the band's points with
        enough coherence (RMS and max).
    residual : (F,) complex ``(G - H) / H`` on the whole FRF grid (nan outside the band).
    used : (F,) bool, the points that entered the fit.
    reflected : poles reflected into the unit circle.
    iterations : SK iterations done.
    warnings : what the user should know (e.g. the coherent part of the band is narrower).
    """

    num: np.ndarray
    den: np.ndarray
    ts: float
    orders: tuple[int, int]
    band_hz: tuple[float, float]
    rel_err_rms: float
    rel_err_max: float
    residual: np.ndarray
    used: np.ndarray
    reflected: int
    iterations: int
    settings: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()


WEIGHTINGS = ("coherence", "inverse-variance", "standard-error")


def coherence_weights(coherence: np.ndarray, *, floor: float = 0.0, kind: str = "coherence") -> np.ndarray:
    """The coherence itself (``gamma^2``) as the weight; 0 below ``floor``.

    The inverse variance of H1, ``gamma^2 / (1 - gamma^2)``, was tried first: it is right for noise
    but lets a few near-perfect low-frequency points outweigh a whole band whose coherence is lowered
    by a nonlinearity (friction on the reference machine: a 2000:1 weight ratio between 3 Hz and
    20 Hz on y), and the fit then ignores that band.
    """
    if kind == "inverse-variance":
        g = np.clip(coherence, 0.0, 0.9999)
        return np.where(coherence >= floor, np.minimum(g / (1.0 - g), 1e4), 0.0)
    g = np.clip(coherence, 0.0, 1.0)
    return np.where(coherence >= floor, g, 0.0)


def check_orders(nb: int, na: int, n_points: int) -> None:
    if not (isinstance(nb, (int, np.integer)) and isinstance(na, (int, np.integer))):
        raise IdentificationError(f"orders {nb},{na}: expected two integers (numerator, denominator)")
    if na < 1 or nb < 0:
        raise IdentificationError(f"orders {nb},{na}: expected a denominator order >= 1 and a numerator order >= 0")
    if nb > na:
        raise IdentificationError(f"orders {nb},{na}: the numerator order exceeds the denominator's (an improper model cannot be causal)")
    if 2 * n_points < 2 * (nb + 1 + na):
        raise IdentificationError(f"orders {nb},{na}: {nb + 1 + na} coefficients from {n_points} frequency points; use lower orders or a wider band")


def fit_tf(
    frf: Frf,
    nb: int,
    na: int,
    *,
    band_hz: tuple[float, float] = IDENTIFY.band_hz,
    min_coherence: float = IDENTIFY.min_coherence,
    estimator: str = "h1",
    sk_iterations: int = 20,
    refine: bool = True,
    min_share: float = 0.05,
    weighting: str = IDENTIFY.weighting,
    stabilize: str = "constrain",
    static_gain: float | None = None,
) -> TfFit:
    """Fit ``G(z)`` of orders (``nb``, ``na``) to ``frf`` over ``band_hz`` (see the module doc).

    Points with coherence below ``min_coherence`` are left out; if fewer than ``min_share`` of the
    band's points remain, :class:`IdentificationError` (the axis is not excited or not measured).
    ``weighting``: ``"coherence"`` (gamma^2), ``"inverse-variance"`` (gamma^2 / (1 - gamma^2)),
    ``"standard-error"`` (``1 / std`` of an FRF that carries it: maximum likelihood) or ``"auto"``
    (standard-error when ``frf.std`` is there, else coherence); the fit's settings record the one used.
    ``stabilize``: ``"constrain"`` (reflect, then refine with the poles held inside the unit circle)
    or ``"reflect"`` (reflect and refit the numerator only).
    ``static_gain``: hold ``G(1)`` at this value (e.g. 1 for a position loop with integral action,
    which an acceleration FRF above its lowest frequency does not fix): a point at z = 1 carrying
    the weight of the whole band in every stage of the fit, then the numerator scaled so that the
    gain is exact. The metrics stay those of the measured points.
    """
    if weighting == "auto":
        weighting = "standard-error" if frf.std is not None else "coherence"
    h, in_band, ok, warnings = _fit_points(frf, band_hz, min_coherence=min_coherence, estimator=estimator, min_share=min_share)
    check_orders(nb, na, int(ok.sum()))
    if weighting not in WEIGHTINGS:
        raise IdentificationError(f"weighting {weighting!r}: expected one of {', '.join(WEIGHTINGS)}")
    prob = _FitProblem(*_weighted_points(frf, h, ok, weighting=weighting, static_gain=static_gain), nb, na)
    x, iterations = _sanathanan_koerner(prob, sk_iterations)
    if refine:
        x = _refine_lm(prob, x)
    num, den, reflected = _stabilized(prob, x, frf.ts, constrain=refine and stabilize == "constrain")
    num_full = _held_static_gain(num, den, static_gain)
    # metrics on the whole grid
    g_all = discrete_response(num_full, den, frf.ts, frf.omega)
    with np.errstate(divide="ignore", invalid="ignore"):
        residual = np.where(in_band, (g_all - h) / h, np.nan)
    rel = np.abs(residual[ok])
    lo, hi = band_hz
    return TfFit(
        num=num_full,
        den=den,
        ts=frf.ts,
        orders=(int(nb), int(na)),
        band_hz=(float(lo), float(hi)),
        rel_err_rms=float(np.sqrt(np.mean(rel**2))),
        rel_err_max=float(rel.max()),
        residual=residual,
        used=ok,
        reflected=reflected,
        iterations=iterations,
        settings={"min_coherence": min_coherence, "estimator": estimator, "refine": refine, "weighting": weighting, "stabilize": stabilize, "static_gain": static_gain},
        warnings=tuple(warnings),
    )


def _fit_points(frf: Frf, band_hz: tuple[float, float], *, min_coherence: float, estimator: str, min_share: float):
    """The FRF points a fit uses: ``(h, in_band, ok, warnings)``.

    ``h``: (F,) complex, the estimator's FRF (H1 or H2); ``in_band``: (F,) bool, its finite, non-zero
    points in ``band_hz`` (Hz); ``ok``: (F,) bool, those with coherence >= ``min_coherence``;
    ``warnings``: list of str. Raises :class:`IdentificationError` for a bad threshold or band, or
    when fewer than ``min_share`` of the band's points are coherent.
    """
    if not 0.0 <= min_coherence < 1.0:
        raise IdentificationError(f"min_coherence = {min_coherence:g}: expected 0 <= min_coherence < 1")
    lo, hi = band_hz
    nyq = 0.5 / frf.ts
    if not (0 <= lo < hi <= nyq):
        raise IdentificationError(f"band {lo:g}-{hi:g} Hz: expected 0 <= low < high <= {nyq:g} Hz (the Nyquist frequency)")
    h = frf.h1 if estimator == "h1" else frf.h2
    in_band = frf.band(lo, hi) & np.isfinite(h) & (np.abs(h) > 0)
    if not in_band.any():
        raise IdentificationError(f"band {lo:g}-{hi:g} Hz holds no frequency point of the FRF")
    ok = in_band & (frf.coherence >= min_coherence)
    share = ok.sum() / in_band.sum()
    if share < min_share:
        raise IdentificationError(
            f"coherence too low: {share * 100:.0f} % of the {lo:g}-{hi:g} Hz band has coherence >= {min_coherence:g} "
            f"(median {np.median(frf.coherence[in_band]):.2f}); is the axis excited, is the accelerometer on it?"
        )
    warnings = []
    if share < 0.9:
        f_ok = frf.f_hz[ok]
        warnings.append(
            f"coherence >= {min_coherence:g} on {share * 100:.0f} % of the {lo:g}-{hi:g} Hz band "
            f"(coherent points span {f_ok.min():.1f}-{f_ok.max():.1f} Hz); the fit uses those points only"
        )
    return h, in_band, ok, warnings


def _weighted_points(frf: Frf, h: np.ndarray, ok: np.ndarray, *, weighting: str, static_gain: float | None):
    """The points the fit matches and their weights: ``(zk, H, w)``, (K,) complex ``z_k`` on the unit
    circle, (K,) complex ``H_k`` and (K,) float weights, K = ``ok.sum()`` (+ 1: the point z = 1 of a
    held ``static_gain``, as heavy as the whole band)."""
    # relative error: 1/|H|, floored so that a point at a zero of H (an antiresonance measured at
    # noise level) cannot take all the weight
    mag = np.abs(h[ok])
    if weighting == "standard-error":
        # maximum likelihood for an FRF that carries its standard error: the absolute error in units of
        # the estimate's own noise (floored at 0.1 % of |H| so that no point takes all the weight)
        if frf.std is None:
            raise IdentificationError("weighting 'standard-error': the FRF carries no standard error (only the windowed estimate of a feed-chirp test does)")
        w = 1.0 / np.maximum(frf.std[ok], 1e-3 * mag)
    else:
        w = coherence_weights(frf.coherence[ok], kind=weighting) / np.maximum(mag, 1e-3 * np.median(mag))
    zk = np.exp(1j * frf.omega[ok] * frf.ts)
    H = h[ok]
    if static_gain is not None:
        if not (np.isfinite(static_gain) and static_gain != 0):
            raise IdentificationError(f"static_gain = {static_gain!r}: expected a finite, non-zero gain")
        # the static gain as one more "measured" point, as heavy as the whole band
        w = np.append(w, np.sqrt(np.sum(w**2)) / abs(static_gain))
        zk = np.append(zk, 1.0 + 0j)
        H = np.append(H, complex(static_gain))
    return zk, H, w


class _FitProblem:
    """The weighted points of an FRF fit of orders (``nb``, ``na``) and the model on them.

    ``zk``, ``H``, ``w``: (K,) as :func:`_weighted_points` gives them. A coefficient vector ``x`` is
    ``[b_0..b_nb, a_1..a_na]`` (descending powers of z, ``a_0 = 1``); ``M`` (K, nb + 1 + na) complex is
    the linearized problem ``B(z_k) - H_k A(z_k)`` (divided by ``z^na``), ``Pb`` its numerator columns.
    """

    def __init__(self, zk: np.ndarray, H: np.ndarray, w: np.ndarray, nb: int, na: int):
        self.zk, self.H, self.w, self.nb, self.na = zk, H, w, nb, na
        self.zinv = zinv = 1.0 / zk
        # columns: b_i z^-(na - nb + i), i = 0..nb ; a_i (-H z^-i), i = 1..na ; rhs H  (all divided by z^na)
        self.Pb = np.stack([zinv ** (na - nb + i) for i in range(nb + 1)], axis=1)
        Pa = np.stack([-H * zinv**i for i in range(1, na + 1)], axis=1)
        self.M = np.hstack((self.Pb, Pa))
        self.zpow_b = np.stack([zk ** (nb - i) for i in range(nb + 1)], axis=1)
        self.zpow_a = np.stack([zk ** (na - i) for i in range(1, na + 1)], axis=1)

    def solve(self, weights: np.ndarray) -> np.ndarray:
        """The linearized least-squares solution ``x`` under ``weights`` (K,), columns scaled to unit norm."""
        Mw = self.M * weights[:, None]
        rhs = self.H * weights
        A = np.vstack((Mw.real, Mw.imag))
        b = np.concatenate((rhs.real, rhs.imag))
        scale = np.linalg.norm(A, axis=0)
        scale[scale == 0] = 1.0
        x, *_ = np.linalg.lstsq(A / scale, b, rcond=None)
        return x / scale

    def split(self, xv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) of a coefficient vector ``[b_0..b_nb, a_1..a_na]``."""
        return xv[: self.nb + 1], np.concatenate(([1.0], xv[self.nb + 1 :]))

    def cost_of(self, num, den) -> float:
        """The weighted squared relative error that every stage minimizes (inf if not finite)."""
        zk = self.zk
        with np.errstate(all="ignore"):
            c = float(np.sum(np.abs((np.polyval(num, zk) / np.polyval(den, zk) - self.H) * self.w) ** 2))
        return c if np.isfinite(c) else np.inf

    def true_cost(self, xv: np.ndarray) -> float:
        return self.cost_of(*self.split(xv))

    def model(self, xv: np.ndarray) -> np.ndarray:
        """(K,) complex ``G(z_k)`` of the coefficient vector ``xv``."""
        num, den = self.split(xv)
        return np.polyval(num, self.zk) / np.polyval(den, self.zk)

    def resid(self, xv: np.ndarray) -> np.ndarray:
        """(2K,) the weighted error, real parts then imaginary parts."""
        e = (self.model(xv) - self.H) * self.w
        return np.concatenate((e.real, e.imag))

    def jac(self, xv: np.ndarray) -> np.ndarray:
        """(2K, nb + 1 + na) the Jacobian of :meth:`resid`."""
        nb, zk = self.nb, self.zk
        A = np.polyval(np.concatenate(([1.0], xv[nb + 1 :])), zk)
        G = np.polyval(xv[: nb + 1], zk) / A
        J = np.hstack((self.zpow_b / A[:, None], -(G / A)[:, None] * self.zpow_a)) * self.w[:, None]
        return np.vstack((J.real, J.imag))


def _sanathanan_koerner(prob: _FitProblem, sk_iterations: int) -> tuple[np.ndarray, int]:
    """The linearized solution, then up to ``sk_iterations`` SK reweightings: the best-fitting
    iterate ``x`` and the number of iterations done."""
    nb, na, zinv, w = prob.nb, prob.na, prob.zinv, prob.w
    x = prob.solve(w)
    best_x, best_cost = x, prob.true_cost(x)
    iterations = 0
    for iterations in range(1, sk_iterations + 1):
        a_poly = 1.0 + sum(x[nb + 1 + i] * zinv ** (i + 1) for i in range(na))
        x_new = prob.solve(w / np.maximum(np.abs(a_poly), 1e-12))
        change = np.linalg.norm(x_new - x) / max(np.linalg.norm(x), 1e-300)
        x = x_new
        cost = prob.true_cost(x)
        if cost < best_cost:
            best_x, best_cost = x, cost
        if change < 1e-10:
            break
    return best_x, iterations  # SK can wander off (e.g. repeated poles); keep the iterate that fits best


def _refine_lm(prob: _FitProblem, x: np.ndarray) -> np.ndarray:
    """Levenberg-Marquardt on the weighted relative error from ``x`` (``x`` kept if it diverges)."""
    from scipy.optimize import least_squares

    sol = least_squares(prob.resid, x, jac=prob.jac, method="lm", xtol=1e-12, ftol=1e-12, max_nfev=200 * (x.size + 1))
    if np.all(np.isfinite(sol.x)):
        x = sol.x
    return x


def _stabilized(prob: _FitProblem, x: np.ndarray, ts: float, *, constrain: bool):
    """``(num, den, reflected)`` of ``x`` with its poles outside the unit circle reflected in and the
    numerator refitted with the denominator fixed; with ``constrain``, then refined with every pole
    held inside (:func:`_constrained_refit`)."""
    nb, na, zk, H, w = prob.nb, prob.na, prob.zk, prob.H, prob.w
    num = np.asarray(x[: nb + 1], dtype=float)
    den = np.concatenate(([1.0], x[nb + 1 :]))
    # stability: reflect poles outside the unit circle, refit the numerator with the denominator fixed
    poles = np.roots(den)
    outside = np.abs(poles) >= 1.0
    reflected = int(outside.sum())
    if reflected:
        poles = np.where(outside, 1.0 / np.conj(poles), poles)
        den = np.real(np.poly(poles))
        Aden = np.polyval(den, zk) / zk**na
        Pn = prob.Pb / Aden[:, None] * w[:, None]
        rhs = H * w
        A = np.vstack((Pn.real, Pn.imag))
        bb = np.concatenate((rhs.real, rhs.imag))
        num, *_ = np.linalg.lstsq(A, bb, rcond=None)
        if constrain:
            num, den = _constrained_refit(prob, poles, bb, ts, cost_free=prob.true_cost(x))
    return num, den, reflected


def _constrained_refit(prob: _FitProblem, poles: np.ndarray, bb: np.ndarray, ts: float, *, cost_free: float):
    """Constrained refinement (:func:`_stable_refit`) from the reflected ``poles`` and from generic
    stable starts (poles spread over the fitted band, damping 0.3/0.7); the best fit's ``(num, den)``.

    ``bb``: (2K,) the weighted right-hand side ``H w`` (real parts, then imaginary); ``cost_free``:
    the unconstrained optimum's cost, a floor: a start within 1.5 times it ends the search.
    """
    na, zk, H, w = prob.na, prob.zk, prob.H, prob.w
    best = None
    f_ok = np.angle(zk) / (2 * np.pi * ts)
    starts = [poles]
    for zeta in (0.3, 0.7):
        fz = np.geomspace(max(f_ok.min(), 0.5), f_ok.max(), max(1, na // 2))
        sp = []
        for f0 in fz:
            s0 = 2 * np.pi * f0 * complex(-zeta, np.sqrt(1 - zeta**2))
            sp += [np.exp(s0 * ts), np.exp(np.conj(s0) * ts)]
        if na % 2:
            sp.append(np.exp(-2 * np.pi * f_ok.max() * ts))
        starts.append(np.array(sp[:na]))
    for st in starts:
        if best is not None and best[0] <= 1.5 * cost_free:
            break  # close enough to the unconstrained optimum: no need for the generic starts
        den_st = np.real(np.poly(st))
        Pn = prob.Pb / (np.polyval(den_st, zk) / zk**na)[:, None] * w[:, None]
        num_st = np.linalg.lstsq(np.vstack((Pn.real, Pn.imag)), bb, rcond=None)[0]
        n_i, d_i = _stable_refit(num_st, st, zk, H, w)
        cost = prob.cost_of(n_i, d_i)
        if best is None or cost < best[0]:
            best = (cost, n_i, d_i)
    return best[1], best[2]


def _held_static_gain(num, den: np.ndarray, static_gain: float | None) -> np.ndarray:
    """``num`` as floats, scaled so that ``num / den`` has the gain ``static_gain`` at z = 1 (None: unscaled)."""
    num_full = np.asarray(num, dtype=float)
    if static_gain is not None:
        g1 = np.sum(num_full) / np.sum(den)
        if not np.isfinite(g1) or g1 == 0:
            raise IdentificationError(f"static_gain: the fit's gain at z = 1 is {g1!r}; the gain cannot be held")
        num_full = num_full * (static_gain / g1)
    return num_full


_R_MAX = 0.9995  # largest pole radius the constrained refit allows


def _stable_refit(num: np.ndarray, poles: np.ndarray, zk: np.ndarray, H: np.ndarray, w: np.ndarray, *, budget: int = 20):
    """Gauss-Newton on (numerator, poles) with every pole held inside the unit circle.

    Poles are parametrized as ``r e^(+-j phi)`` per conjugate pair and ``r`` per real pole, with
    ``r = R_MAX * tanh(rho)`` (real) or ``R_MAX * sigmoid(rho)`` (pair radius): stable by
    construction. Starts from the reflected poles.
    """
    from scipy.optimize import least_squares
    from scipy.special import expit

    pairs = [p for p in poles if p.imag > 1e-12]
    reals = [p.real for p in poles if abs(p.imag) <= 1e-12]
    x0 = list(num)
    for p in pairs:
        r = min(abs(p), 0.999 * _R_MAX) / _R_MAX
        x0 += [np.log(r / (1 - r)), np.angle(p)]
    for p in reals:
        x0.append(np.arctanh(np.clip(p / _R_MAX, -0.999, 0.999)))
    nb1 = len(num)

    def den_of(x):
        ps = []
        i = nb1
        for _ in pairs:
            r = _R_MAX * expit(x[i])
            ps += [r * np.exp(1j * x[i + 1]), r * np.exp(-1j * x[i + 1])]
            i += 2
        for _ in reals:
            ps.append(_R_MAX * np.tanh(x[i]))
            i += 1
        return np.real(np.poly(np.array(ps)))

    def resid(x):
        e = (np.polyval(x[:nb1], zk) / np.polyval(den_of(x), zk) - H) * w
        return np.concatenate((e.real, e.imag))

    zpow = np.stack([zk ** (nb1 - 1 - i) for i in range(nb1)], axis=1)

    def jac(x):
        A = np.polyval(den_of(x), zk)
        G = np.polyval(x[:nb1], zk) / A
        cols = list((zpow / A[:, None]).T)
        i = nb1
        for _ in pairs:
            r = _R_MAX * expit(x[i])
            phi = x[i + 1]
            quad = zk**2 - 2 * r * np.cos(phi) * zk + r**2
            d_r = -G * (-2 * np.cos(phi) * zk + 2 * r) / quad * (r * (1 - r / _R_MAX))
            d_phi = -G * (2 * r * np.sin(phi) * zk) / quad
            cols += [d_r, d_phi]
            i += 2
        for _ in reals:
            t = np.tanh(x[i])
            cols.append(G / (zk - _R_MAX * t) * _R_MAX * (1 - t**2))
            i += 1
        J = np.stack(cols, axis=1) * w[:, None]
        return np.vstack((J.real, J.imag))

    sol = least_squares(resid, np.array(x0, dtype=float), jac=jac, method="lm", xtol=1e-10, ftol=1e-10, max_nfev=budget * (len(x0) + 1))
    return np.asarray(sol.x[:nb1], dtype=float), den_of(sol.x)


@dataclass(frozen=True)
class OrderScan:
    """Fit error against model order: rows of (nb, na, rel_err_rms, rel_err_max, reflected), and for
    an FRF that carries its standard error, each fit's distance to it in standard errors RMS
    (``noise_ratio``, one per row; 1: within the noise), the measure that picks an order there:
    the relative error against a noisy windowed H1 is the noise's."""

    rows: list[tuple[int, int, float, float, int]]
    noise_ratio: tuple[float, ...] | None = None

    def table(self) -> str:
        lines = ["  nb  na   rel. error RMS   max      reflected" + ("   standard errors RMS" if self.noise_ratio else "")]
        for i, (nb, na, rms, mx, refl) in enumerate(self.rows):
            extra = f"   {self.noise_ratio[i]:10.2f}" if self.noise_ratio else ""
            lines.append(f"  {nb:2d}  {na:2d}   {rms * 100:8.3f} %   {mx * 100:8.3f} %   {refl:9d}{extra}")
        return "\n".join(lines)


def scan_candidates(max_order: int) -> list[tuple[int, int]]:
    """The orders an order scan fits: (n-1, n) and (n, n) for n = 1 .. ``max_order``, by denominator then numerator order."""
    return sorted({(n - 1, n) for n in range(1, max_order + 1)} | {(n, n) for n in range(1, max_order + 1)}, key=lambda o: (o[1], o[0]))


def scan_orders(frf: Frf, orders: list[tuple[int, int]], **kw) -> OrderScan:
    """Fit each (nb, na) and tabulate the errors (orders that cannot be fitted are skipped)."""
    rows, noise = [], []
    for nb, na in orders:
        try:
            f = fit_tf(frf, nb, na, **kw)
        except IdentificationError:
            continue
        rows.append((nb, na, f.rel_err_rms, f.rel_err_max, f.reflected))
        if frf.std is not None:
            g = discrete_response(f.num, f.den, frf.ts, frf.omega[f.used])
            noise.append(float(np.sqrt(np.mean(np.abs(g - frf.h1[f.used]) ** 2 / frf.std[f.used] ** 2))))
    return OrderScan(rows, tuple(noise) if frf.std is not None else None)

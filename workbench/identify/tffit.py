"""Discrete transfer-function fit to FRF data: Sanathanan–Koerner iterations, then Gauss–Newton.

Model (descending powers of z, as Eq. 16 is written)::

    G(z) = (b_0 z^nb + ... + b_nb) / (z^na + a_1 z^(na-1) + ... + a_na),    nb <= na

1. **Linearized least squares** ``B(z_k) - H_k A(z_k) ~ 0`` on the unit circle ``z_k = exp(j w_k Ts)``,
   weighted by ``w_k / |H_k|`` (relative error) with ``w_k`` from the coherence
   (``gamma^2 / (1 - gamma^2)``, the inverse variance of H1) inside the band, 0 outside.
2. **Sanathanan–Koerner**: repeat with the weights divided by ``|A_prev(z_k)|`` until the
   coefficients settle (the linearization's bias toward high-gain ``A`` goes away).
3. **Gauss–Newton** (``scipy.optimize.least_squares``) on the weighted relative error itself.
4. **Stability enforced by reflection**: a pole outside the unit circle is replaced by
   ``1 / conj(p)`` (same magnitude response up to a constant) and the numerator refitted with the
   denominator fixed (a linear problem); the fit reports how many poles were reflected.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.identify.frf import Frf, IdentificationError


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


@dataclass(frozen=True)
class TfFit:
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

    @property
    def tf(self):
        """The model as a ``control.TransferFunction`` with ``dt = ts``."""
        import control

        return control.TransferFunction(self.num, self.den, self.ts)

    def response(self, omega: np.ndarray) -> np.ndarray:
        """G at ``exp(j omega Ts)`` (omega in rad/s)."""
        z = np.exp(1j * np.asarray(omega) * self.ts)
        return np.polyval(self.num, z) / np.polyval(self.den, z)

    @property
    def poles(self) -> list[Root]:
        return sorted((Root.of(p, self.ts) for p in np.roots(self.den)), key=lambda r: (np.nan_to_num(r.f_hz, nan=1e9), r.z.imag))

    @property
    def zeros(self) -> list[Root]:
        return sorted((Root.of(p, self.ts) for p in np.roots(self.num)), key=lambda r: (np.nan_to_num(r.f_hz, nan=1e9), r.z.imag))


def coherence_weights(coherence: np.ndarray, *, floor: float = 0.0) -> np.ndarray:
    """``gamma^2 / (1 - gamma^2)`` (inverse variance of H1 up to a constant), capped at 1e4; 0 below ``floor``."""
    g = np.clip(coherence, 0.0, 0.9999)
    w = g / (1.0 - g)
    return np.where(coherence >= floor, np.minimum(w, 1e4), 0.0)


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
    band_hz: tuple[float, float] = (2.0, 200.0),
    min_coherence: float = 0.8,
    estimator: str = "h1",
    sk_iterations: int = 20,
    refine: bool = True,
    min_share: float = 0.1,
) -> TfFit:
    """Fit ``G(z)`` of orders (``nb``, ``na``) to ``frf`` over ``band_hz`` (see the module doc).

    Points with coherence below ``min_coherence`` are left out; if fewer than ``min_share`` of the
    band's points remain, :class:`IdentificationError` (the axis is not excited or not measured).
    """
    from scipy.optimize import least_squares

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
    check_orders(nb, na, int(ok.sum()))
    w = coherence_weights(frf.coherence[ok]) / np.abs(h[ok])
    zk = np.exp(1j * frf.omega[ok] * frf.ts)
    H = h[ok]
    zinv = 1.0 / zk
    # columns: b_i z^-(na - nb + i), i = 0..nb ; a_i (-H z^-i), i = 1..na ; rhs H  (all divided by z^na)
    Pb = np.stack([zinv ** (na - nb + i) for i in range(nb + 1)], axis=1)
    Pa = np.stack([-H * zinv**i for i in range(1, na + 1)], axis=1)
    M = np.hstack((Pb, Pa))

    def solve(weights):
        Mw = M * weights[:, None]
        rhs = H * weights
        A = np.vstack((Mw.real, Mw.imag))
        b = np.concatenate((rhs.real, rhs.imag))
        scale = np.linalg.norm(A, axis=0)
        scale[scale == 0] = 1.0
        x, *_ = np.linalg.lstsq(A / scale, b, rcond=None)
        return x / scale

    x = solve(w)
    iterations = 0
    for iterations in range(1, sk_iterations + 1):
        a_poly = 1.0 + sum(x[nb + 1 + i] * zinv ** (i + 1) for i in range(na))
        x_new = solve(w / np.maximum(np.abs(a_poly), 1e-12))
        change = np.linalg.norm(x_new - x) / max(np.linalg.norm(x), 1e-300)
        x = x_new
        if change < 1e-10:
            break

    def model(xv):
        num = xv[: nb + 1]
        den = np.concatenate(([1.0], xv[nb + 1 :]))
        return np.polyval(num, zk) / np.polyval(den, zk)

    def resid(xv):
        e = (model(xv) - H) * w
        return np.concatenate((e.real, e.imag))

    if refine:
        sol = least_squares(resid, x, method="lm", xtol=1e-12, ftol=1e-12, max_nfev=200 * (x.size + 1))
        if np.all(np.isfinite(sol.x)):
            x = sol.x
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
        Pn = Pb / Aden[:, None] * w[:, None]
        rhs = H * w
        A = np.vstack((Pn.real, Pn.imag))
        bb = np.concatenate((rhs.real, rhs.imag))
        num, *_ = np.linalg.lstsq(A, bb, rcond=None)
    num_full = np.asarray(num, dtype=float)
    fit_den = den
    # metrics on the whole grid
    zall = np.exp(1j * frf.omega * frf.ts)
    g_all = np.polyval(num_full, zall) / np.polyval(fit_den, zall)
    with np.errstate(divide="ignore", invalid="ignore"):
        residual = np.where(in_band, (g_all - h) / h, np.nan)
    rel = np.abs(residual[ok])
    return TfFit(
        num=num_full,
        den=fit_den,
        ts=frf.ts,
        orders=(int(nb), int(na)),
        band_hz=(float(lo), float(hi)),
        rel_err_rms=float(np.sqrt(np.mean(rel**2))),
        rel_err_max=float(rel.max()),
        residual=residual,
        used=ok,
        reflected=reflected,
        iterations=iterations,
        settings={"min_coherence": min_coherence, "estimator": estimator, "refine": refine},
        warnings=tuple(warnings),
    )


@dataclass(frozen=True)
class OrderScan:
    """Fit error against model order: rows of (nb, na, rel_err_rms, rel_err_max, reflected)."""

    rows: list[tuple[int, int, float, float, int]]

    def table(self) -> str:
        lines = ["  nb  na   rel. error RMS   max      reflected"]
        for nb, na, rms, mx, refl in self.rows:
            lines.append(f"  {nb:2d}  {na:2d}   {rms * 100:8.3f} %   {mx * 100:8.3f} %   {refl}")
        return "\n".join(lines)


def scan_orders(frf: Frf, orders: list[tuple[int, int]], **kw) -> OrderScan:
    """Fit each (nb, na) and tabulate the errors (orders that cannot be fitted are skipped)."""
    rows = []
    for nb, na in orders:
        try:
            f = fit_tf(frf, nb, na, **kw)
        except IdentificationError:
            continue
        rows.append((nb, na, f.rel_err_rms, f.rel_err_max, f.reflected))
    return OrderScan(rows)

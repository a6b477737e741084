"""Modal fit of a measured FRF: LSCF poles with a stabilization diagram, LSFD residues, peak picking.

Model (continuous time, one FRF ``h`` of kind ``receptance`` / ``mobility`` / ``accelerance``,
``p = 0 / 1 / 2`` the power of ``j omega`` that turns a receptance into it)::

    h(omega) = (j omega)^p [ sum_r ( R_r / (j omega - s_r) + conj(R_r) / (j omega - conj(s_r)) )
                             + LR / (j omega)^2 + UR ]

with poles ``s_r = -zeta_r omega_r + j omega_r sqrt(1 - zeta_r^2)`` (rad/s), complex residues
``R_r`` (unit of ``h`` times rad/s, divided by ``(j omega)^p``: m/N rad/s for any kind), and the
lower and upper residual terms ``LR`` (m/N rad²/s² = 1/kg: a mass line) and ``UR`` (m/N: a
compliance) for the modes below and above the band.

1. **Poles: LSCF** (least-squares complex frequency, Guillaume et al. 2003; the single-FRF form of
   PolyMAX). ``h ~ B(z) / A(z)`` with real polynomial coefficients in ``z = exp(j omega dt)``,
   ``dt = 1 / (2 f_hi)`` (the band's top at ``z = -1``); the linearized error
   ``w_k (B(z_k) - h_k A(z_k))`` minimized over the band, ``B`` eliminated by the reduced normal
   equations, ``A``'s leading coefficient fixed to 1; the poles are ``ln(roots(A)) / dt``. Orders
   ``1 .. max_modes`` (denominator degree ``2 n``) come from one pair of normal matrices (their
   leading blocks). Weights ``w_k``: 1 (``weighting="uniform"``, the classic LSCF) or the coherence.
2. **Stabilization diagram**: a pole of order ``n`` (``Re s < 0``, ``Im s > 0``, inside the band) is
   *stable* when order ``n - 1`` has a pole within 1 % in frequency and 10 % in damping. The classic
   chart thresholds are 1 % / 5 %; 10 % was chosen on synthetic truth (``benchmarks/bench_modal_pyema.py``
   prints the study: FRFs of 6-8 known modes, 3 to 20 % noise), where at 10 % noise it finds
   markedly more of the modes than 5 % does and no spurious one. Stable poles are grouped in frequency
   (single linkage, neighbours within 1 %): a group is a *column* of the diagram.
3. **Choice of modes** (``n_modes=None``): every column that is stable in at least a fifth of the
   orders scanned (6 of 30; 3 at least) is a candidate: a noise pole may be stable between two
   orders, but does not stay put over many, while a mode, once the order can hold it, stays. The
   count does not depend on the most stable column: an earlier rule kept the columns stable in half
   as many orders as the best one, so that a dominant mode hid every broad or weak one beside it (on
   the shared tool-tip FRF it kept 4 of 9 columns and left 42 % of the FRF unexplained). Then the
   *gain test*: the candidate whose absence raises the band's squared LSFD misfit least is dropped
   while that rise is below ``MIN_GAIN`` (10 %), so that a column that is stable but explains
   nothing (a pole of the out-of-band modes' shape, of the sampling's phase) is not a mode. Both
   figures come from synthetic truth, the 8 FRFs of ``benchmarks/bench_modal_pyema.py``'s study
   (which prints this rule against the earlier one): without the gain test, 4 orders added 8, 12,
   15 spurious modes at 3, 10, 20 % noise, 8 orders found 37 of 56 modes at 20 % noise where 6 found
   43 (a one-off comparison, not in the record); the spurious columns the gain test drops (in
   ``tests/test_modal.py``) raise the misfit by 0.1-1.5 % when left out, the modes of the shared FRF
   by 38 % at least. With
   ``n_modes`` given: the ``n_modes`` columns with the most orders, no gain test. The mode's pole: at
   each order, the column's pole nearest the column's median frequency; then the median of their
   real and imaginary parts.
4. **Residues: LSFD**: with the poles fixed, ``R_r``, ``LR``, ``UR`` are a linear least-squares
   problem over the band (real and imaginary parts stacked; same weights).
   **Refinement** (the last step of LSCF/PolyMAX tools): poles, residues and residual terms
   together by nonlinear least squares on the complex FRF (Levenberg-Marquardt, analytic
   Jacobian) from the LSCF poles and the LSFD residues. Each damped frequency is held within
   ``REFINE_F_RANGE`` (1 %, the stabilization tolerance) and each ``-Re s`` within a factor
   ``REFINE_ZETA_FACTOR`` (2) of its start (smooth maps, not bounds), so that it polishes the
   diagram's poles and cannot walk one into its neighbour's place; a pole that ends at the edge of
   that range is put back and the others refined again. It is the least-squares estimate only
   when the model holds, so by default (``refine_poles=None``) it runs when the LSFD misfit's rms is
   within ``REFINE_NOISE_FACTOR`` (2) of the noise's (:func:`noise_rms`): on synthetic truth at
   3-10 % noise it then divides the damping and residue errors by 2-4 (the LSCF pole is a median
   over orders of a linearized fit). Where the misfit is the model's (modes beyond the band that
   ``LR`` and ``UR`` do not describe; the shared tool-tip FRF, whose misfit is 8 times its noise),
   the refinement moves the poles to absorb it: on a synthetic FRF with strong out-of-band modes
   it made the in-band damping 10 % worse while the misfit fell from 24.7 to 23.7 %; on the shared
   FRF it lowers the error from 6.3 to 5.3 %, but 4 of its 9 poles (295, 792, 1811, 2054 Hz) run to
   the edge of their range and are put back, and the broad 1934 Hz mode moves to 1954 Hz (without
   the hold, the light 1811 Hz mode became a broad one at 1830 Hz). Hence not by default there.
   **Driving-point sign**: a driving-point receptance of a structure with real (proportional)
   modes has ``R_r = phi_r^2 / (2 j m_r omega_d)``, i.e. ``Im R_r < 0`` (``-Im h > 0`` at every
   resonance; the shared tool-tip FRF has ``-Im h > 0`` on 97 % of its band). ``driving_point=True``
   drops the modes whose residue breaks it (two columns sharing one resonance, a noise pole) and
   fits again. Off by default (a transfer FRF has residues of either sign);
   ``settings["nonphysical_residues"]`` counts such modes either way (0 of 9 on the shared FRF).
5. **Exponential window** (:mod:`workbench.identify.impact`): a window ``exp(-a t)`` moved every
   pole to ``s_r - a``; with ``exp_decay_1_s = a`` the modes are reported at ``s_r + a`` (the
   structure's), while ``h_fit`` reproduces the measured (windowed) FRF.

:func:`peak_picking` is the simple second estimate: local maxima of ``|h|`` whose half-power points
(``|h| = peak / sqrt 2``) are both found before ``|h|`` climbs above the peak again; damping
``zeta = (f_2 - f_1) / (2 f_n)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.errors import IdentificationError

__all__ = [
    "ModalFit",
    "Mode",
    "StabilizationDiagram",
    "discrete_model",
    "fit_modes",
    "lsfd",
    "modal_figure",
    "peak_picking",
    "refine",
    "synthesize",
]

POWERS = {"receptance": 0, "mobility": 1, "accelerance": 2}
F_TOL = 0.01  # relative frequency change between orders for a stable pole
ZETA_TOL = 0.10  # relative damping change between orders for a stable pole (see the module docstring)
CLUSTER_TOL = 0.01  # relative frequency gap that separates two columns of the diagram
MIN_ORDERS_SHARE = 0.2  # share of the orders scanned a column must be stable in to be a mode (see the module docstring)
MIN_ORDERS = 3  # and never fewer orders than this
MIN_GAIN = 0.10  # a mode stays when leaving it out raises the band's squared misfit by this share or more
REFINE_NOISE_FACTOR = 2.0  # refine (by default) only when the LSFD misfit is within this factor of the noise's rms
REFINE_F_RANGE = 0.01  # the refinement keeps each damped frequency within this share of its LSCF value
REFINE_ZETA_FACTOR = 2.0  # and each -Re(s) within this factor of its LSCF value


@dataclass(frozen=True)
class Mode:
    """One mode in continuous time.

    Attributes
    ----------
    f_hz : undamped natural frequency ``|s| / 2 pi`` (Hz).
    damping_ratio : ``-Re(s) / |s|``.
    residue : complex ``R`` (receptance unit m/N times rad/s; nan when not estimated).
    pole : ``s`` (rad/s), ``Im s > 0``.
    orders_stable : in how many orders of the stabilization diagram the mode is stable (0: peak picking).
    damping_spread : interquartile range of the damping ratio over those orders, relative to
        ``damping_ratio`` (how well the diagram fixes it; nan for peak picking).
    """

    f_hz: float
    damping_ratio: float
    residue: complex
    pole: complex
    orders_stable: int = 0
    damping_spread: float = float("nan")

    @classmethod
    def of_pole(cls, s: complex, residue: complex = complex("nan"), orders_stable: int = 0, damping_spread: float = float("nan")) -> Mode:
        s = complex(s)
        wn = abs(s)
        return cls(float(wn / (2 * np.pi)), float(-s.real / wn), complex(residue), s, int(orders_stable), float(damping_spread))

    @classmethod
    def of_f_zeta(cls, f_hz: float, damping_ratio: float, residue: complex = complex("nan")) -> Mode:
        wn = 2 * np.pi * f_hz
        s = complex(-damping_ratio * wn, wn * np.sqrt(max(0.0, 1.0 - damping_ratio**2)))
        return cls(float(f_hz), float(damping_ratio), complex(residue), s, 0, float("nan"))


@dataclass(frozen=True)
class StabilizationDiagram:
    """Poles per model order. ``orders`` (P,) modes per order; ``poles[i]`` (K_i,) complex rad/s (in the
    band, ``Im > 0``); ``stable[i]`` (K_i,) bool."""

    orders: np.ndarray
    poles: tuple
    stable: tuple


@dataclass(frozen=True)
class ModalFit:
    """A modal fit of one FRF.

    Attributes
    ----------
    modes : the structure's modes (exponential window removed), by frequency.
    f_hz : (F,) Hz, the grid given; ``h`` (F,) complex the FRF fitted; ``h_fit`` (F,) the model on it
        (with the measured poles: what ``h`` shows).
    band_hz : (lo, hi) fitted.
    kind : ``receptance`` / ``mobility`` / ``accelerance``.
    lower_residual, upper_residual : ``LR`` (1/kg), ``UR`` (m/N).
    fit_error : ``||h - h_fit|| / ||h||`` over the band (relative rms: the largest values dominate).
    fit_error_median : the median over the band of ``|h - h_fit| / |h|`` (pointwise relative).
    stabilization : the diagram, or None (peak picking).
    exp_decay_1_s : the window rate removed (1/s).
    settings : method, orders, tolerances, weighting.
    """

    modes: list
    f_hz: np.ndarray
    h: np.ndarray
    h_fit: np.ndarray
    band_hz: tuple
    kind: str
    lower_residual: float
    upper_residual: float
    fit_error: float
    fit_error_median: float
    stabilization: StabilizationDiagram | None
    exp_decay_1_s: float = 0.0
    settings: dict = field(default_factory=dict)

    def synthesize(self, f_hz, *, kind: str | None = None, windowed: bool = False) -> np.ndarray:
        """The fitted model at ``f_hz`` ((F,) Hz) as ``kind`` (default the fit's): the structure's
        FRF, or with ``windowed`` the one measured through the exponential window."""
        a = self.exp_decay_1_s if windowed else 0.0
        poles = [m.pole - a for m in self.modes]
        return synthesize(f_hz, poles, [m.residue for m in self.modes], kind=kind or self.kind, lower_residual=self.lower_residual, upper_residual=self.upper_residual)


def synthesize(f_hz, poles, residues, *, kind: str = "receptance", lower_residual: float = 0.0, upper_residual: float = 0.0) -> np.ndarray:
    """The modal model of the module docstring at ``f_hz`` ((F,) Hz): (F,) complex in ``kind``'s unit."""
    p = _power(kind)
    jw = 1j * 2 * np.pi * np.asarray(f_hz, dtype=float)
    h = np.zeros(jw.shape, dtype=complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        for s, r in zip(poles, residues):
            h += r / (jw - s) + np.conj(r) / (jw - np.conj(s))
        if lower_residual:
            h += lower_residual / jw**2
        h += upper_residual
        return h * jw**p


def _power(kind: str) -> int:
    if kind not in POWERS:
        raise IdentificationError(f"kind = {kind!r}: expected one of {', '.join(POWERS)}")
    return POWERS[kind]


def _band(f_hz: np.ndarray, h: np.ndarray, band_hz) -> np.ndarray:
    """Mask of the usable grid points inside ``band_hz`` (default: all with f > 0 and h finite)."""
    ok = np.isfinite(h) & (f_hz > 0)
    if band_hz is not None:
        lo, hi = band_hz
        if not lo < hi:
            raise IdentificationError(f"band_hz = {band_hz}: expected (lo, hi) with lo < hi")
        ok &= (f_hz >= lo) & (f_hz <= hi)
    if ok.sum() < 8:
        raise IdentificationError(f"band_hz = {band_hz}: only {int(ok.sum())} finite FRF points inside; widen the band or check the frequency grid")
    return ok


def _inputs(f_hz, h, weights):
    f_hz = np.asarray(f_hz, dtype=float)
    h = np.asarray(h, dtype=complex)
    if f_hz.ndim != 1 or h.shape != f_hz.shape:
        raise IdentificationError(f"f_hz and h must be 1-D arrays of the same length, found {f_hz.shape} and {h.shape}")
    if np.any(np.diff(f_hz) <= 0):
        raise IdentificationError("f_hz must be strictly increasing")
    w = np.ones(f_hz.shape) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != f_hz.shape:
        raise IdentificationError(f"weights: expected shape {f_hz.shape}, found {w.shape}")
    return f_hz, h, w


def lscf_poles(f_hz, h, *, max_modes: int, weights=None, f_tol: float = F_TOL, zeta_tol: float = ZETA_TOL) -> StabilizationDiagram:
    """LSCF poles of ``h`` ((F,) complex, on ``f_hz`` (F,) Hz: pass the band only) for 1..``max_modes``
    modes; returns the diagram with every order's in-band underdamped stable poles and their
    stability flags (``f_tol``, ``zeta_tol``: the relative changes allowed from one order to the next)."""
    f_hz, h, w = _inputs(f_hz, h, weights)
    lo, hi = float(f_hz[0]), float(f_hz[-1])
    dt = 1.0 / (2.0 * hi)
    n = 2 * int(max_modes)
    if n + 1 > 2 * f_hz.size:
        raise IdentificationError(f"max_modes = {max_modes}: {n + 1} coefficients from {f_hz.size} FRF points; lower max_modes")
    z = np.exp(1j * 2 * np.pi * f_hz * dt)
    scale = np.sqrt(np.mean(np.abs(w * h) ** 2)) or 1.0
    basis = z[:, None] ** np.arange(n + 1)[None, :]  # (F, n+1)
    x = w[:, None] * basis
    y = -(w * h / scale)[:, None] * basis
    r_mat = np.real(x.conj().T @ x)
    s_mat = np.real(x.conj().T @ y)
    t_mat = np.real(y.conj().T @ y)
    orders, all_poles, all_stable = [], [], []
    prev = np.zeros(0, dtype=complex)
    for m in range(1, int(max_modes) + 1):
        d = 2 * m
        rr, ss, tt = r_mat[: d + 1, : d + 1], s_mat[: d + 1, : d + 1], t_mat[: d + 1, : d + 1]
        mm = tt - ss.T @ np.linalg.lstsq(rr, ss, rcond=None)[0]
        a = np.linalg.lstsq(mm[:d, :d], -mm[:d, d], rcond=None)[0]
        roots = np.roots(np.append(a, 1.0)[::-1])
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.log(roots.astype(complex)) / dt
        s = s[np.isfinite(s)]
        s = s[(s.imag > 0) & (s.real < 0)]
        fn = np.abs(s) / (2 * np.pi)
        s = s[(fn >= lo) & (fn <= hi)]
        s = s[np.argsort(np.abs(s))]
        stable = np.zeros(s.size, dtype=bool)
        if prev.size:
            fp, zp = np.abs(prev), -prev.real / np.abs(prev)
            for i, si in enumerate(s):
                fi, zi = abs(si), -si.real / abs(si)
                ok = (np.abs(fi - fp) <= f_tol * fp) & (np.abs(zi - zp) <= zeta_tol * zp)
                stable[i] = bool(ok.any())
        orders.append(m)
        all_poles.append(s)
        all_stable.append(stable)
        prev = s
    return StabilizationDiagram(np.asarray(orders), tuple(all_poles), tuple(all_stable))


def choose_poles(diagram: StabilizationDiagram, *, n_modes: int | None = None) -> list[tuple[complex, int, float]]:
    """``(pole, orders_stable, damping_spread)`` of the diagram's physical columns (rule 3 of the module docstring), by frequency."""
    pts = [(abs(s) / (2 * np.pi), s, o) for o, ps, st in zip(diagram.orders, diagram.poles, diagram.stable) for s, k in zip(ps, st) if k]
    if not pts:
        return []
    pts.sort(key=lambda t: t[0])
    columns, cur = [], [pts[0]]
    for p in pts[1:]:
        if p[0] - cur[-1][0] <= CLUSTER_TOL * cur[-1][0]:
            cur.append(p)
        else:
            columns.append(cur)
            cur = [p]
    columns.append(cur)
    scored = []
    for col in columns:
        f_med = np.median([c[0] for c in col])
        per_order = {}
        for f, s, o in col:
            if o not in per_order or abs(f - f_med) < abs(abs(per_order[o]) / (2 * np.pi) - f_med):
                per_order[o] = s
        ss = np.array(list(per_order.values()))
        pole = complex(np.median(ss.real), np.median(ss.imag))
        zetas = -ss.real / np.abs(ss)
        q1, q3 = np.percentile(zetas, [25, 75])
        scored.append((pole, len(per_order), float((q3 - q1) / (-pole.real / abs(pole)))))
    if n_modes is None:
        need = min_orders(len(diagram.orders))
        keep = [c for c in scored if c[1] >= need]
    else:
        keep = sorted(scored, key=lambda c: -c[1])[: int(n_modes)]
    return sorted(keep, key=lambda c: abs(c[0]))


def min_orders(n_orders: int) -> int:
    """How many orders a column must be stable in to be a mode, of ``n_orders`` scanned (rule 3)."""
    return max(MIN_ORDERS, int(np.ceil(MIN_ORDERS_SHARE * n_orders - 1e-9)))


def lsfd(f_hz, h, poles, *, kind: str = "receptance", weights=None, lower_residual: bool = True, upper_residual: bool = True):
    """Residues of fixed ``poles`` (rad/s, ``Im > 0``) in ``h`` ((F,) complex at ``f_hz`` (F,) Hz: the band)
    by linear least squares: returns ``(residues (R,) complex, LR, UR)``."""
    f_hz, h, w = _inputs(f_hz, h, weights)
    p = _power(kind)
    jw = 1j * 2 * np.pi * f_hz
    cols = []
    for s in poles:
        g1 = 1.0 / (jw - s) + 1.0 / (jw - np.conj(s))
        g2 = 1j / (jw - s) - 1j / (jw - np.conj(s))
        cols += [g1, g2]
    if lower_residual:
        cols.append(1.0 / jw**2)
    if upper_residual:
        cols.append(np.ones_like(jw))
    if not cols:
        return np.zeros(0, dtype=complex), 0.0, 0.0
    a = np.stack(cols, axis=1) * (jw**p)[:, None] * w[:, None]
    b = h * w
    scale = np.sqrt(np.mean(np.abs(b) ** 2)) or 1.0
    a_ri = np.concatenate([a.real, a.imag])
    b_ri = np.concatenate([b.real, b.imag]) / scale
    cn = np.linalg.norm(a_ri, axis=0)
    cn[cn == 0] = 1.0
    x = np.linalg.lstsq(a_ri / cn, b_ri, rcond=None)[0] / cn * scale
    nr = len(poles)
    res = x[0 : 2 * nr : 2] + 1j * x[1 : 2 * nr : 2]
    k = 2 * nr
    lr = float(x[k]) if lower_residual else 0.0
    k += int(lower_residual)
    ur = float(x[k]) if upper_residual else 0.0
    return res, lr, ur


def refine(
    f_hz,
    h,
    poles,
    *,
    kind: str = "receptance",
    weights=None,
    lower_residual: bool = True,
    upper_residual: bool = True,
    f_range: float = REFINE_F_RANGE,
    zeta_factor: float = REFINE_ZETA_FACTOR,
):
    """Poles, residues and residual terms of ``h`` ((F,) complex at ``f_hz`` (F,) Hz: the band) by
    nonlinear least squares on the complex FRF, from ``poles`` (rad/s, ``Im > 0``) and their LSFD
    residues (rule 4 of the module docstring). Each damped frequency ``Im s`` moves by at most
    ``f_range`` of its start, each ``-Re s`` by at most a factor ``zeta_factor``; a pole that ends
    at (within a tenth of) the edge of that range is not fixed by the data: it is put back at its
    start, and the others refined again with it held.
    Returns ``(poles (R,), residues (R,), LR, UR, held (R,) bool)``; the start when nothing fits better."""
    from scipy.optimize import least_squares

    f_hz, h, w = _inputs(f_hz, h, weights)
    p = _power(kind)
    poles = np.asarray(poles, dtype=complex)
    r0, lr0, ur0 = lsfd(f_hz, h, poles, kind=kind, weights=w, lower_residual=lower_residual, upper_residual=upper_residual)
    nr = poles.size
    held = np.zeros(nr, dtype=bool)
    if nr == 0:
        return poles, r0, lr0, ur0, held
    jw = 1j * 2 * np.pi * f_hz
    gain = jw**p * w  # the model's columns times (j omega)^p and the weights
    hw = h * w
    scale = np.sqrt(np.mean(np.abs(hw) ** 2)) or 1.0
    wd0, sg0 = poles.imag, -poles.real
    rs = np.where(np.abs(r0) > 0, np.abs(r0), 1.0)
    extra = []  # the residual terms' columns and start values
    if lower_residual:
        extra.append((1.0 / jw**2, lr0))
    if upper_residual:
        extra.append((np.ones_like(jw), ur0))
    ex_cols = [c * gain for c, _ in extra]
    ex_sc = np.array([scale / (np.sqrt(np.mean(np.abs(c) ** 2)) or 1.0) for c in ex_cols])
    lz = np.log(zeta_factor)

    def solve(free):
        nf = int(free.sum())

        def unpack(x):
            u, v = np.zeros(nr), np.zeros(nr)
            u[free], v[free] = x[:nf], x[nf : 2 * nf]
            wd = wd0 * (1.0 + f_range * np.tanh(u))
            sg = sg0 * np.exp(lz * np.tanh(v))
            k = 2 * nf
            r = (x[k : k + nr] + 1j * x[k + nr : k + 2 * nr]) * rs
            return -sg + 1j * wd, r, x[k + 2 * nr :] * ex_sc, (wd0 * f_range / np.cosh(u) ** 2)[free], (sg * lz / np.cosh(v) ** 2)[free], u, v

        def parts(x):
            s, r, ex, *_ = unpack(x)
            a = gain[:, None] / (jw[:, None] - s[None, :])
            b = gain[:, None] / (jw[:, None] - np.conj(s)[None, :])
            model = (a * r + b * np.conj(r)).sum(axis=1)
            for c, e in zip(ex_cols, ex):
                model = model + e * c
            return s, a, b, model

        def fun(x):
            e = (parts(x)[3] - hw) / scale
            return np.concatenate([e.real, e.imag])

        def jac(x):
            _, r, _, dwd_du, dsg_dv, *_ = unpack(x)
            s, a, b, _ = parts(x)
            a2, b2 = a / (jw[:, None] - s[None, :]), b / (jw[:, None] - np.conj(s)[None, :])
            cols = [
                ((1j * r * a2 - 1j * np.conj(r) * b2)[:, free]) * dwd_du,  # d/d Im s
                -((r * a2 + np.conj(r) * b2)[:, free]) * dsg_dv,  # d/d (-Re s)
                (a + b) * rs,
                (1j * a - 1j * b) * rs,
            ]
            cols += [(c * sc)[:, None] for c, sc in zip(ex_cols, ex_sc)]
            jm = np.concatenate(cols, axis=1) / scale
            return np.concatenate([jm.real, jm.imag])

        x0 = np.concatenate([np.zeros(2 * nf), r0.real / rs, r0.imag / rs, np.array([v for _, v in extra]) / ex_sc])
        start = float(np.sum(fun(x0) ** 2))
        with np.errstate(over="ignore"):  # cosh of a far-out u: its derivative is 0, as it should be
            sol = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac")
            if not np.all(np.isfinite(sol.x)) or np.sum(sol.fun**2) >= start:
                return None
            s, r, ex, _, _, u, v = unpack(sol.x)
        edge = free & ((np.abs(np.tanh(u)) > 0.9) | (np.abs(np.tanh(v)) > 0.9))
        return s, r, ex, edge

    got = solve(~held)
    if got is not None and got[3].any():
        held = got[3]
        got = solve(~held) if (~held).any() else None
    if got is None:
        return poles, r0, lr0, ur0, held
    s, r, ex, _ = got
    ex = list(ex)
    lr = float(ex.pop(0)) if lower_residual else 0.0
    ur = float(ex.pop(0)) if upper_residual else 0.0
    return s, r, lr, ur, held


def noise_rms(h) -> float:
    """The rms of the white part of ``h`` ((F,) complex on a uniform grid), from its second
    differences: ``|h[k+1] - 2 h[k] + h[k-1]|^2`` has mean ``6 sigma^2`` for white noise of rms
    ``sigma``, while a smooth FRF's second differences are small (a resonance narrower than a few bins
    adds to it: then the estimate is high)."""
    h = np.asarray(h, dtype=complex)
    d2 = h[2:] - 2 * h[1:-1] + h[:-2]
    return float(np.sqrt(np.mean(np.abs(d2) ** 2) / 6.0)) if d2.size else 0.0


def _carrying(f_hz, h, poles, *, kind, weights, lower_residual, upper_residual) -> list[int]:
    """Indices of ``poles`` that carry part of the fit (rule 3's gain test): repeatedly leave out the
    pole whose absence raises the squared LSFD misfit over the band least, while that rise is below
    ``MIN_GAIN``. The misfits come from one Gram matrix of the LSFD columns (scaled to unit norm)."""
    p = _power(kind)
    jw = 1j * 2 * np.pi * f_hz
    cols = []
    for s in poles:
        cols += [1.0 / (jw - s) + 1.0 / (jw - np.conj(s)), 1j / (jw - s) - 1j / (jw - np.conj(s))]
    fixed = [1.0 / jw**2] * bool(lower_residual) + [np.ones_like(jw)] * bool(upper_residual)
    a = np.stack(cols + fixed, axis=1) * (jw**p * weights)[:, None]
    b = h * weights
    a = np.concatenate([a.real, a.imag])
    b = np.concatenate([b.real, b.imag])
    a = a / np.where(np.linalg.norm(a, axis=0) > 0, np.linalg.norm(a, axis=0), 1.0)
    b = b / (np.linalg.norm(b) or 1.0)
    gram, proj = a.T @ a, a.T @ b
    nf = len(fixed)

    def rss(idx):
        k = [c for i in idx for c in (2 * i, 2 * i + 1)] + list(range(2 * len(poles), 2 * len(poles) + nf))
        if not k:
            return 1.0
        x = np.linalg.lstsq(gram[np.ix_(k, k)], proj[k], rcond=None)[0]
        return max(float(1.0 - proj[k] @ x), 1e-300)

    keep = list(range(len(poles)))
    while len(keep) > 1:
        base = rss(keep)
        rises = [rss(keep[:j] + keep[j + 1 :]) / base - 1.0 for j in range(len(keep))]
        j = int(np.argmin(rises))
        if rises[j] >= MIN_GAIN:
            break
        del keep[j]
    return keep


def fit_modes(
    f_hz,
    h,
    *,
    band_hz: tuple[float, float] | None = None,
    n_modes: int | None = None,
    kind: str = "receptance",
    method: str = "lscf",
    max_modes: int = 30,
    weights=None,
    exp_decay_1_s: float = 0.0,
    lower_residual: bool = True,
    upper_residual: bool = True,
    f_tol: float = F_TOL,
    zeta_tol: float = ZETA_TOL,
    refine_poles: bool | None = None,
    driving_point: bool = False,
) -> ModalFit:
    """Modes of one FRF ``h`` ((F,) complex in ``kind``'s unit on ``f_hz`` (F,) Hz) inside ``band_hz``.

    ``method="lscf"``: the LSCF/stabilization/LSFD chain of the module docstring (orders
    1..``max_modes``); ``method="peak"``: :func:`peak_picking`, its residues by LSFD.
    ``weights`` ((F,), e.g. the coherence) weigh both the pole and the residue fits.
    ``exp_decay_1_s``: the exponential window's rate to remove (:class:`workbench.identify.impact.ImpactFrf`).
    ``f_tol``, ``zeta_tol``: the stabilization thresholds (relative change between orders).
    ``refine_poles``: the nonlinear least-squares refinement of rule 4 (LSCF only; peak picking's
    poles stay as picked): None (default) when the LSFD misfit is within ``REFINE_NOISE_FACTOR`` of
    the noise (rule 4), True always, False never. ``driving_point``: drop the modes whose residue has ``Im R >= 0``
    (not physical for a driving-point receptance; rule 4) and fit again.
    Raises :class:`IdentificationError` when no mode is found.
    """
    f_hz, h, w = _inputs(f_hz, h, weights)
    _power(kind)
    m = _band(f_hz, h, band_hz)
    fb, hb, wb = f_hz[m], h[m], w[m]
    band = (float(fb[0]), float(fb[-1]))
    if method == "lscf":
        if max_modes < 1:
            raise IdentificationError(f"max_modes = {max_modes}: expected >= 1")
        diagram = lscf_poles(fb, hb, max_modes=max_modes, weights=wb, f_tol=f_tol, zeta_tol=zeta_tol)
        chosen = choose_poles(diagram, n_modes=n_modes)
        poles = [c[0] for c in chosen]
        counts = [c[1] for c in chosen]
        spreads = [c[2] for c in chosen]
    elif method == "peak":
        diagram = None
        picked = peak_picking(fb, hb, n_modes=n_modes)
        poles = [pm.pole for pm in picked]
        counts = [0] * len(poles)
        spreads = [float("nan")] * len(poles)
    else:
        raise IdentificationError(f"method = {method!r}: expected 'lscf' or 'peak'")
    if not poles:
        raise IdentificationError(f"no mode found in {band[0]:g}-{band[1]:g} Hz: no column of the stabilization diagram is stable in {min_orders(max_modes)} orders or more; check the band and the FRF's quality")

    held = []  # the refinement's held poles (Hz, measured)
    noise = noise_rms(hb * wb)
    refined = [method == "lscf" and bool(refine_poles)]
    if method == "lscf" and refine_poles is None:
        r0, lr0, ur0 = lsfd(fb, hb, poles, kind=kind, weights=wb, lower_residual=lower_residual, upper_residual=upper_residual)
        misfit = np.sqrt(np.mean(np.abs(wb * (hb - synthesize(fb, poles, r0, kind=kind, lower_residual=lr0, upper_residual=ur0))) ** 2))
        refined[0] = bool(misfit <= REFINE_NOISE_FACTOR * noise)

    def residues(poles):
        if refined[0]:
            got = refine(fb, hb, poles, kind=kind, weights=wb, lower_residual=lower_residual, upper_residual=upper_residual)
            held[:] = [float(abs(q) / (2 * np.pi)) for q, k in zip(got[0], got[4]) if k]
            return [complex(q) for q in got[0]], *got[1:4]
        return poles, *lsfd(fb, hb, poles, kind=kind, weights=wb, lower_residual=lower_residual, upper_residual=upper_residual)

    poles, res, lr, ur = residues(poles)
    if method == "lscf" and n_modes is None:  # rule 3's last test: each mode must carry part of the fit
        keep = _carrying(fb, hb, poles, kind=kind, weights=wb, lower_residual=lower_residual, upper_residual=upper_residual)
        if len(keep) < len(poles):
            counts, spreads = [counts[i] for i in keep], [spreads[i] for i in keep]
            poles, res, lr, ur = residues([poles[i] for i in keep])
    nonphysical = int(np.sum(np.imag(res) >= 0))
    if driving_point and nonphysical:
        keep = [i for i, r in enumerate(res) if r.imag < 0]
        if not keep:
            raise IdentificationError(f"no mode found in {band[0]:g}-{band[1]:g} Hz with a driving point's residue (Im R < 0): is the FRF a transfer FRF, or of the opposite sign?")
        counts, spreads = [counts[i] for i in keep], [spreads[i] for i in keep]
        poles, res, lr, ur = residues([poles[i] for i in keep])
    h_fit = synthesize(f_hz, poles, res, kind=kind, lower_residual=lr, upper_residual=ur)
    err = float(np.linalg.norm(hb - h_fit[m]) / np.linalg.norm(hb))
    a = float(exp_decay_1_s)
    modes = [Mode.of_pole(s + a, r, c, q) for s, r, c, q in zip(poles, res, counts, spreads)]
    return ModalFit(
        modes=modes,
        f_hz=f_hz,
        h=h,
        h_fit=h_fit,
        band_hz=band,
        kind=kind,
        lower_residual=lr,
        upper_residual=ur,
        fit_error=err,
        fit_error_median=float(np.median(np.abs(hb - h_fit[m]) / np.abs(hb))),
        stabilization=diagram,
        exp_decay_1_s=a,
        settings={"method": method, "max_modes": max_modes, "n_modes": n_modes, "f_tol": f_tol, "zeta_tol": zeta_tol, "cluster_tol": CLUSTER_TOL,
                  "min_orders": min_orders(max_modes) if method == "lscf" else None, "refined": refined[0], "refine_poles": refine_poles,
                  "refine_f_range": REFINE_F_RANGE, "refine_zeta_factor": REFINE_ZETA_FACTOR, "refine_held_hz": held, "noise_rms": noise, "driving_point": driving_point,
                  "min_gain": MIN_GAIN, "nonphysical_residues": nonphysical, "weighted": weights is not None},
    )


def peak_picking(f_hz, h, *, band_hz: tuple[float, float] | None = None, n_modes: int | None = None) -> list[Mode]:
    """Modes of ``h`` ((F,) complex on ``f_hz`` (F,) Hz) by peak picking and half-power bandwidth.

    A local maximum of ``|h|`` is a mode when, walking away from it on both sides, ``|h|`` falls to
    ``peak / sqrt(2)`` before it climbs above the peak (the half-power points exist); the crossings
    are interpolated linearly, ``zeta = (f_2 - f_1) / (2 f_n)``. Residue estimate of the dominant
    term (receptance-like): ``R ~ h(f_n) zeta omega_n``. With ``n_modes``: the highest peaks.
    """
    f_hz, h, _ = _inputs(f_hz, h, None)
    m = _band(f_hz, h, band_hz)
    fb, mag, hb = f_hz[m], np.abs(h[m]), h[m]
    found = []
    for k in range(1, fb.size - 1):
        if not (mag[k] > mag[k - 1] and mag[k] >= mag[k + 1]):
            continue
        half = mag[k] / np.sqrt(2.0)
        f1 = _crossing(fb, mag, k, -1, half)
        f2 = _crossing(fb, mag, k, +1, half)
        if f1 is None or f2 is None:
            continue
        fn = fb[k]
        zeta = (f2 - f1) / (2.0 * fn)
        found.append((mag[k], Mode.of_f_zeta(float(fn), float(zeta), complex(hb[k] * zeta * 2 * np.pi * fn))))
    if n_modes is not None:
        found = sorted(found, key=lambda t: -t[0])[: int(n_modes)]
    return sorted((md for _, md in found), key=lambda md: md.f_hz)


def _crossing(f: np.ndarray, mag: np.ndarray, k: int, step: int, level: float) -> float | None:
    """Frequency where ``mag`` first falls below ``level`` walking from ``k`` by ``step``, or None when it
    climbs above ``mag[k]`` first or the band ends."""
    j = k
    while 0 <= j + step < mag.size:
        j += step
        if mag[j] > mag[k]:
            return None
        if mag[j] <= level:
            i0, i1 = j - step, j
            t = (mag[i0] - level) / (mag[i0] - mag[i1]) if mag[i0] != mag[i1] else 0.0
            return float(f[i0] + t * (f[i1] - f[i0]))
    return None


def discrete_model(fit: ModalFit, ts: float, *, kind: str = "receptance"):
    """The fitted modes (and ``UR``; not ``LR``, a double integrator) as a continuous
    ``control.TransferFunction`` of ``kind``, sampled at ``ts`` (s) with a zero-order hold."""
    import control

    p = _power(kind)
    num = np.array([fit.upper_residual])
    den = np.array([1.0])
    for md in fit.modes:
        s, r = md.pole, md.residue
        # R/(s - p) + conj(R)/(s - conj p) = (2 Re R s - 2 Re(R conj p)) / (s^2 - 2 Re p s + |p|^2)
        n2 = np.array([2 * r.real, -2 * (r * np.conj(s)).real])
        d2 = np.array([1.0, -2 * s.real, abs(s) ** 2])
        num = np.polyadd(np.polymul(num, d2), np.polymul(n2, den))
        den = np.polymul(den, d2)
    num = np.polymul(num, np.concatenate([[1.0], np.zeros(p)]))
    g = control.tf(num, den)
    return control.sample_system(g, ts, method="zoh")


def modal_figure(fit: ModalFit, *, coherence=None, reference: list | None = None, title: str = ""):
    """Figure of a fit: magnitude (measured and fitted, modes marked, the stabilization diagram on a
    second axis), phase, and the coherence ((F,) on ``fit.f_hz``) when given; ``reference`` modes
    (e.g. another method's) marked too.
    Returns a ``matplotlib.figure.Figure``."""
    from matplotlib.figure import Figure

    rows = 3 if coherence is not None else 2
    fig = Figure(figsize=(8, 2.4 * rows + 0.6))
    axs = fig.subplots(rows, 1, sharex=True)
    m = (fit.f_hz >= fit.band_hz[0]) & (fit.f_hz <= fit.band_hz[1])
    f = fit.f_hz
    axs[0].semilogy(f, np.abs(fit.h), color="0.6", lw=0.8, label="measured")
    axs[0].semilogy(f[m], np.abs(fit.h_fit[m]), color="C0", lw=1.2, label=f"fit ({fit.settings.get('method')}, error {fit.fit_error:.1%})")
    axs[1].plot(f, np.degrees(np.angle(fit.h)), color="0.6", lw=0.8)
    axs[1].plot(f[m], np.degrees(np.angle(fit.h_fit[m])), color="C0", lw=1.2)
    for md in fit.modes:
        for ax in axs[:2]:
            ax.axvline(md.f_hz, color="C3", lw=0.7, ls="--")
        axs[0].annotate(f"{md.f_hz:.0f} Hz\nζ={md.damping_ratio:.2%}", (md.f_hz, np.nanmax(np.abs(fit.h[m]))), fontsize=7, color="C3", va="top")
    for md in reference or []:
        axs[0].axvline(md.f_hz, color="C2", lw=0.7, ls=":")
    if fit.stabilization is not None:  # the diagram behind the magnitude: order against pole frequency
        twin = axs[0].twinx()
        for o, ps, st in zip(fit.stabilization.orders, fit.stabilization.poles, fit.stabilization.stable):
            fp = np.abs(ps) / (2 * np.pi)
            twin.plot(fp[~st], np.full((~st).sum(), o), ".", color="0.8", ms=2)
            twin.plot(fp[st], np.full(st.sum(), o), "+", color="C1", ms=3)
        twin.set_ylabel("order (modes); + stable", fontsize=7)
    mag = np.abs(fit.h[m])
    mag = mag[np.isfinite(mag) & (mag > 0)]
    if mag.size:
        axs[0].set_ylim(mag.min() / 3, mag.max() * 3)
    axs[0].set_ylabel(f"|h| ({fit.kind})")
    axs[0].legend(fontsize=7, loc="lower left")
    axs[1].set_ylabel("phase (deg)")
    if coherence is not None:
        axs[2].plot(f, coherence, color="C1", lw=0.8)
        axs[2].set_ylabel("coherence")
        axs[2].set_ylim(0, 1.05)
    axs[-1].set_xlabel("frequency (Hz)")
    axs[0].set_xlim(max(0.0, fit.band_hz[0] - 0.1 * (fit.band_hz[1] - fit.band_hz[0])), fit.band_hz[1] + 0.1 * (fit.band_hz[1] - fit.band_hz[0]))
    if title:
        fig.suptitle(title)
    return fig

"""Sampled-data output-error refinement: the continuous axis, its ZOH input, and the accelerometer's sampling.

Why: an FRF from the resampled accelerometer is the discrete model's only when the acceleration is
continuous. A drive whose discrete model has relative degree 1 (Eq. 16, nominal) jumps in velocity at
every command step; its acceleration carries an impulse train that a 2 kHz accelerometer integrates
but cannot resolve, and its ZOH images alias into the samples. A discrete fit to that FRF comes out
wrong by tens of percent (measured: 23 % on x, 85-300 % on y). So we model what is measured:

* the axis as a continuous model ``G_c(s) = sum_j r_j / (s - p_j)`` driven by the commands held for one
  period (ZOH). Inside period ``k`` (``t = k Ts + tau``) each modal state is exactly
  ``xi(t) = e^(p tau) xi_k + (e^(p tau) - 1) / p u_k`` and the position is ``sum_j r_j xi_j(t)``;
* the accelerometer as the reference machine's front end (two-stage integrating, CIC-2): sample ``i``
  is ``(y(c_(i+1)) - 2 y(c_i) + y(c_(i-1))) / h^2`` at its instants ``c = (t_dev - offset) / (1 + drift)``
  in controller time, ``h`` the sample spacing, plus a bias;
* optionally the encoders, ``y(k Ts)`` with their quantization as noise (``resolution / sqrt(12)``).

The residues and the bias enter linearly and are solved by least squares for given poles and clock
(variable projection); the poles (``omega_n, zeta`` per pair, ``a`` per real pole) and the clock
(offset, drift) are found by ``scipy.optimize.least_squares``. The identified discrete model is the
exact ZOH equivalent of ``G_c``: orders (na - 1, na), the class of Eq. 16.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.identify.frf import IdentificationError


class RefinementNotNeeded(Exception):
    """The data show no sign of what the refinement corrects (see :func:`refine_sampled`)."""


@dataclass(frozen=True)
class ContinuousModel:
    """``G_c(s) = sum_j Re-paired r_j / (s - p_j)``: real poles once, complex poles once per pair (Im > 0).

    ``residues`` pair with ``poles``; a complex pole stands for itself and its conjugate (residue
    conjugated), so ``G_c`` is real.
    """

    poles: np.ndarray  # (P,) complex, rad/s
    residues: np.ndarray  # (P,) complex, 1/s (position per position)

    def all_poles(self) -> tuple[np.ndarray, np.ndarray]:
        """Every pole and its residue, conjugates included."""
        p, r = [], []
        for pj, rj in zip(self.poles, self.residues):
            p.append(pj)
            r.append(rj)
            if abs(pj.imag) > 0:
                p.append(np.conj(pj))
                r.append(np.conj(rj))
        return np.array(p, dtype=complex), np.array(r, dtype=complex)

    def response(self, omega: np.ndarray) -> np.ndarray:
        s = 1j * np.asarray(omega, dtype=float)
        p, r = self.all_poles()
        return np.sum(r[None, :] / (s[:, None] - p[None, :]), axis=1)

    def zoh(self, ts: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact ZOH equivalent: ``(num, den)`` in descending powers of z, orders (n - 1, n)."""
        p, r = self.all_poles()
        zp = np.exp(p * ts)
        rho = r * (zp - 1.0) / p  # discrete residues of rho / (z - zp)
        den = np.poly(zp)
        num = np.zeros(p.size, dtype=complex)
        for j in range(p.size):
            num += rho[j] * np.poly(np.delete(zp, j))
        return np.real(num), np.real(den)


def continuous_from_discrete(num: np.ndarray, den: np.ndarray, ts: float) -> ContinuousModel:
    """The continuous model whose ZOH equivalent is ``num/den`` (strictly proper, distinct poles).

    A discrete pole on the negative real axis (``z = -a``, no continuous equivalent; a fit puts one
    there to bend the response near the Nyquist frequency) is mapped to the real pole
    ``ln(a) / Ts``; the result is then a starting point, not an equivalent.
    """
    zp = np.roots(den)
    if num.size >= den.size and abs(num[0]) > 1e-12 * np.max(np.abs(num)):
        raise IdentificationError("a ZOH equivalent is strictly proper; the model has a direct term")
    if zp.size > 1 and np.min(np.abs(zp[:, None] - zp[None, :]) + np.eye(zp.size)) < 1e-8:
        raise IdentificationError("repeated discrete poles: no partial-fraction continuous model")
    from scipy.signal import residue

    rho, zr, k = residue(num, den)  # num/den = sum rho / (z - zr) + k
    poles, residues = [], []
    for rj, zj in zip(rho, zr):
        if zj.imag < -1e-12:
            continue
        if abs(zj.imag) <= 1e-12:
            pj = complex(np.log(max(abs(zj), 1e-6)) / ts, 0.0)
        else:
            pj = np.log(zj) / ts
        poles.append(pj)
        residues.append(rj * pj / (np.exp(pj * ts) - 1.0))
    return ContinuousModel(np.array(poles, dtype=complex), np.array(residues, dtype=complex))


@dataclass(frozen=True)
class SampledData:
    """What the refinement fits: commands on the controller grid, accelerometer samples on the device clock.

    Attributes
    ----------
    ts : controller period (s).
    u_mm : (N,) commanded position, held over ``[k Ts, (k+1) Ts)``.
    y_enc_mm : (N,) encoder positions at ``k Ts``, or None.
    enc_sigma_mm : encoder noise (quantization ``resolution / sqrt(12)``).
    t_dev_s : (M,) accelerometer stamps (device clock).
    acc_m_s2 : (M,) accelerometer samples.
    acc_period_s : device sample period (s); the second difference spans one period each side.
    """

    ts: float
    u_mm: np.ndarray
    y_enc_mm: np.ndarray | None
    enc_sigma_mm: float
    t_dev_s: np.ndarray
    acc_m_s2: np.ndarray
    acc_period_s: float


@dataclass(frozen=True)
class SampledFit:
    """The refined continuous model, its ZOH equivalent and the fitted clock.

    Attributes
    ----------
    model : :class:`ContinuousModel`.
    num, den : the ZOH equivalent at ``ts`` (descending powers of z).
    offset_s, drift_ppm : the accelerometer clock ``t_dev = offset + (1 + drift 1e-6) t``.
    bias_m_s2 : accelerometer bias.
    acc_rms_m_s2 : RMS of the accelerometer residual (the noise floor, if the model is right).
    enc_rms_mm : RMS of the encoder residual (None if the encoders were not used).
    nfev : model evaluations.
    """

    model: ContinuousModel
    num: np.ndarray
    den: np.ndarray
    ts: float
    offset_s: float
    drift_ppm: float
    bias_m_s2: float
    acc_rms_m_s2: float
    enc_rms_mm: float | None
    nfev: int
    scan: "ClockScan | None" = None
    acc_residual: np.ndarray = field(repr=False, default=None)


class _Problem:
    """Regressors for given poles and clock; residues and bias by least squares (variable projection).

    ``theta`` = per real pole ``ln(-p)``; per pair ``ln(omega_n), ln(zeta)`` (``zeta >= 1`` splits the
    pair into two real poles); then the clock offset (ms) and drift (ppm).
    """

    def __init__(self, data: SampledData, blocks: list[str], *, use_encoder: bool, skip_s: float):
        self.d = data
        self.blocks = blocks
        n = data.u_mm.size
        self.t_end = (n - 1) * data.ts
        self.use_encoder = use_encoder and data.y_enc_mm is not None
        self.skip_k = int(np.ceil(skip_s / data.ts))
        self.sigma_acc = 1.0
        self.sigma_enc = data.enc_sigma_mm
        self.row_select: np.ndarray | None = None  # accelerometer rows (indices) to use, None = all
        self.enc_select = np.arange(self.skip_k, n)
        self._cache: dict = {}

    def poles(self, theta) -> list[tuple[str, complex, complex | None]]:
        out, i = [], 0
        for kind in self.blocks:
            if kind == "real":
                out.append(("real", complex(-np.exp(theta[i]), 0.0), None))
                i += 1
            else:
                wn, zeta = np.exp(theta[i]), np.exp(theta[i + 1])
                i += 2
                if zeta < 1.0:
                    out.append(("pair", complex(-zeta * wn, wn * np.sqrt(1 - zeta**2)), None))
                else:
                    r = wn * np.sqrt(zeta**2 - 1)
                    out.append(("split", complex(-zeta * wn + r, 0.0), complex(-zeta * wn - r, 0.0)))
        return out

    @staticmethod
    def clock(theta):
        return theta[-2] * 1e-3, theta[-1]  # offset (ms -> s), drift (ppm)

    def _states(self, p: complex) -> tuple[np.ndarray, np.ndarray]:
        """Modal state ``xi_k`` at ``k Ts`` and ``w_k = xi_k + u_k / p`` (so ``xi(kTs + tau) = e^(p tau) w_k - u_k / p``)."""
        key = complex(p)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        from scipy.signal import lfilter

        ts, u = self.d.ts, self.d.u_mm
        real = key.imag == 0.0
        pp = key.real if real else key
        zp = np.exp(pp * ts)
        g = (zp - 1.0) / pp
        x0 = -u[0] / pp  # at rest at the first command
        # direct form II transposed, first order: v[k] = g u[k] + zp v[k-1] with v[-1] = x0, so v[k] = xi[k+1]
        v, _ = lfilter([g], [1.0, -zp], u, zi=np.array([zp * x0]))
        xi = np.concatenate(([x0], v[:-1]))
        out = (xi, xi + u / pp)
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = out
        return out

    def _dstates(self, p: complex, xi: np.ndarray) -> np.ndarray:
        """``d xi_k / d p`` from ``xi_(k+1) = zp xi_k + g u_k``: ``dxi_(k+1) = zp dxi_k + Ts zp xi_k + g' u_k``."""
        from scipy.signal import lfilter

        ts, u = self.d.ts, self.d.u_mm
        pp = p.real if p.imag == 0.0 else p
        zp = np.exp(pp * ts)
        dg = (ts * zp * pp - (zp - 1.0)) / pp**2
        d0 = u[0] / pp**2
        v, _ = lfilter([1.0], [1.0, -zp], ts * zp * xi + dg * u, zi=np.array([zp * d0]))
        return np.concatenate(([d0], v[:-1]))

    def _instants(self, theta):
        d = self.d
        off, drift = self.clock(theta)
        scale = 1.0 + drift * 1e-6
        t_dev = d.t_dev_s if self.row_select is None else d.t_dev_s[self.row_select]
        t_mid = (t_dev - off) / scale
        h = d.acc_period_s / scale
        # rows whose kernel leaves the commanded span keep their place (for a residual of fixed size) with weight 0
        valid = (t_mid - h >= self.skip_k * d.ts) & (t_mid + h < self.t_end)
        k, tau = self._periods(np.stack((t_mid - h, t_mid, t_mid + h)))  # (3, M)
        idx = np.arange(t_dev.size) if self.row_select is None else self.row_select
        return k, tau, h, idx, valid

    def _periods(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hold period ``k`` (clipped to the log) and time into it ``tau`` of controller times ``t`` (any shape)."""
        ts = self.d.ts
        k = np.clip(np.floor(t / ts).astype(np.int64), 0, self.d.u_mm.size - 1)
        return k, t - k * ts

    def _accel_columns(self, theta, k: np.ndarray, tau: np.ndarray, c2: float) -> list[np.ndarray]:
        """Accelerometer regressors, one per real pole and two (Re, -Im) per pair, shaped like ``k[0]``.

        ``k``, ``tau``: (3, ...) hold periods and times into them of each sample's three instants;
        each column is the second difference ``c2 (phi(t+) - 2 phi(t) + phi(t-))`` of the modal
        response ``phi(kTs + tau) = e^(p tau) w_k - u_k / p``.
        """
        u = self.d.u_mm
        du = u[k[2]] - 2.0 * u[k[1]] + u[k[0]]
        cols = []
        for kind, p1, p2 in self.poles(theta):
            for p in (p1,) if p2 is None else (p1, p2):
                _, w = self._states(p)
                pp = p if kind == "pair" else p.real
                a = (np.exp(pp * tau[2]) * w[k[2]] - 2.0 * np.exp(pp * tau[1]) * w[k[1]] + np.exp(pp * tau[0]) * w[k[0]] - du / pp) * c2
                cols += [a.real, -a.imag] if kind == "pair" else [a]
        return cols

    def columns(self, theta):
        """Accelerometer regressors (M', C), encoder regressors (N', C) and the accelerometer rows used."""
        k, tau, h, idx, valid = self._instants(theta)
        A = np.stack(self._accel_columns(theta, k, tau, 1e-3 / h**2), axis=1)
        E = None
        if self.use_encoder:
            kk = self.enc_select
            enc_cols = []
            for kind, p1, p2 in self.poles(theta):
                for p in (p1,) if p2 is None else (p1, p2):
                    xi = self._states(p)[0][kk]
                    enc_cols += [xi.real, -xi.imag] if kind == "pair" else [xi.real]
            E = np.stack(enc_cols, axis=1)
        return A, E, idx, valid

    def solve(self, theta, *, jac: bool = False):
        """Coefficients (residue columns, bias), weighted residual, accelerometer residual (m/s²), rows.

        With ``jac=True`` also the Jacobian of the weighted residual in ``theta`` (Kaufman's
        variable-projection form: the model's derivative at fixed coefficients, with its part in the
        regressors' span projected out).
        """
        A, E, idx, valid = self.columns(theta)
        wv = valid / self.sigma_acc
        A1 = np.hstack((np.nan_to_num(A), np.ones((A.shape[0], 1)))) * wv[:, None]
        rhs = self.d.acc_m_s2[idx] * wv
        if E is not None:
            E1 = np.hstack((E, np.zeros((E.shape[0], 1)))) / self.sigma_enc
            M = np.vstack((A1, E1))
            rhs = np.concatenate((rhs, self.d.y_enc_mm[self.enc_select] / self.sigma_enc))
        else:
            M = A1
        scale = np.linalg.norm(M, axis=0)
        scale[scale == 0] = 1.0
        q, rr = np.linalg.qr(M / scale)
        try:
            c = np.linalg.solve(rr, q.T @ rhs) / scale
        except np.linalg.LinAlgError:
            c = np.linalg.lstsq(rr, q.T @ rhs, rcond=None)[0] / scale
        r = M @ c - rhs
        ra = r[: A.shape[0]] * self.sigma_acc
        if not jac:
            return c, r, ra[valid], idx[valid]
        D = self._model_derivative(theta, c, wv, E is not None)
        J = D - q @ (q.T @ D)
        return c, r, ra[valid], idx[valid], J

    def _model_derivative(self, theta, c, wv, with_enc: bool) -> np.ndarray:
        """``d(weighted prediction) / d theta`` at fixed coefficients ``c``: (rows, len(theta))."""
        d = self.d
        k, tau, h, idx, valid = self._instants(theta)
        off, drift = self.clock(theta)
        scale = 1.0 + drift * 1e-6
        u = d.u_mm
        c2 = 1e-3 / h**2
        du = u[k[2]] - 2.0 * u[k[1]] + u[k[0]]
        t_inst = tau + k * d.ts  # (3, M) instants in controller time
        coef = (1.0, -2.0, 1.0)
        n_acc = k.shape[1]
        kk = self.enc_select
        n_rows = n_acc + (kk.size if with_enc else 0)
        D = np.zeros((n_rows, theta.size))
        dacc_dt_off = np.zeros(n_acc)
        dacc_dt_drift = np.zeros(n_acc)
        i_th, i_c = 0, 0
        for kind, p1, p2 in self.poles(theta):
            ps = (p1,) if p2 is None else (p1, p2)
            if kind == "pair":
                r_coef = [complex(c[i_c], c[i_c + 1])]
                i_c += 2
            else:
                r_coef = [complex(c[i_c + j], 0.0) for j in range(len(ps))]
                i_c += len(ps)
            # dp / d theta for this block's parameters
            if kind == "real":
                dps = [[p1.real]]
            else:
                wn, zeta = np.exp(theta[i_th]), np.exp(theta[i_th + 1])
                if kind == "pair":
                    dp_dlz = zeta * wn * complex(-1.0, -zeta / np.sqrt(1.0 - zeta**2))
                    dps = [[p1, dp_dlz]]
                else:
                    sq = np.sqrt(zeta**2 - 1.0)
                    dps = [[p1.real, zeta * wn * (-1.0 + zeta / sq)], [p2.real, zeta * wn * (-1.0 - zeta / sq)]]
            n_par = len(dps[0])
            for j, p in enumerate(ps):
                pair = kind == "pair"
                pp = p if pair else p.real
                xi, w = self._states(p)
                dxi = self._dstates(p, xi)
                e = np.exp(pp * tau)
                wk = w[k]
                da_dp = (np.sum([cf * e[m] * (tau[m] * wk[m] + dxi[k[m]] - u[k[m]] / pp**2) for m, cf in enumerate(coef)], axis=0) + du / pp**2) * c2
                rc = r_coef[j]
                for q_i in range(n_par):
                    g = rc * da_dp * dps[j][q_i]
                    D[:n_acc, i_th + q_i] += (g.real if pair else g.real) * wv
                    if with_enc:
                        ge = rc * dxi[kk] * dps[j][q_i]
                        D[n_acc:, i_th + q_i] += ge.real / self.sigma_enc
                # clock: every instant t moves by dt; d/dt of the modal state is p e^(p tau) w_k
                pe = [pp * e[m] * wk[m] for m in range(3)]
                g_off = np.sum([cf * pe[m] for m, cf in enumerate(coef)], axis=0) * c2 * rc
                g_drift = np.sum([cf * pe[m] * t_inst[m] for m, cf in enumerate(coef)], axis=0) * c2 * rc
                dacc_dt_off += g_off.real
                dacc_dt_drift += g_drift.real
            i_th += n_par
        D[:n_acc, -2] = dacc_dt_off * (-1e-3 / scale) * wv
        D[:n_acc, -1] = dacc_dt_drift * (-1e-6 / scale) * wv
        return D

    def scan_rms(self, theta, offsets_s: np.ndarray) -> np.ndarray:
        """Accelerometer residual RMS for each clock offset (drift 0), poles of ``theta``, rows ``row_select``.

        Vectorized over the offsets: (G, M, C) regressors and a batched QR.
        """
        d = self.d
        idx = np.arange(d.t_dev_s.size) if self.row_select is None else self.row_select
        t_dev = d.t_dev_s[idx]
        h = d.acc_period_s
        t_mid = t_dev[None, :] - np.asarray(offsets_s, dtype=float)[:, None]  # (G, M)
        valid = (t_mid - h >= self.skip_k * d.ts) & (t_mid + h < self.t_end)
        k, tau = self._periods(np.stack((t_mid - h, t_mid, t_mid + h)))  # (3, G, M)
        cols = self._accel_columns(theta, k, tau, 1e-3 / h**2)
        cols.append(np.ones_like(t_mid))
        A = np.stack(cols, axis=-1) * valid[..., None]  # (G, M, C)
        b = d.acc_m_s2[idx][None, :] * valid
        scale = np.linalg.norm(A, axis=1, keepdims=True)
        scale[scale == 0] = 1.0
        q, _ = np.linalg.qr(np.nan_to_num(A / scale))
        fit = np.einsum("gmc,gc->gm", q, np.einsum("gmc,gm->gc", q, b))
        n = np.maximum(valid.sum(axis=1), 1)
        return np.sqrt(np.sum((b - fit) ** 2, axis=1) / n)

    def model(self, theta, c) -> ContinuousModel:
        poles, res, i = [], [], 0
        for kind, p1, p2 in self.poles(theta):
            if kind == "pair":
                # columns Re(phi), -Im(phi) with coefficients (alpha, beta): y = Re((alpha + j beta) phi)
                # = (r phi + conj(r phi)) / 2 with r = alpha + j beta: residue r / 2 at p and at its conjugate
                poles.append(p1)
                res.append(0.5 * complex(c[i], c[i + 1]))
                i += 2
            else:
                for p in (p1,) if p2 is None else (p1, p2):
                    poles.append(p)
                    res.append(complex(c[i], 0.0))
                    i += 1
        return ContinuousModel(np.array(poles), np.array(res))


def _bounds(blocks: list[str], ts: float, with_drift: bool) -> tuple[np.ndarray, np.ndarray]:
    """Parameter bounds: poles between 0.01 Hz and 20 Nyquist frequencies, damping 1e-4..20, clock free."""
    lo_w, hi_w = np.log(2 * np.pi * 0.01), np.log(2 * np.pi * 20 * 0.5 / ts)
    lo, hi = [], []
    for kind in blocks:
        if kind == "real":
            lo.append(lo_w)
            hi.append(hi_w)
        else:
            lo += [lo_w, np.log(1e-4)]
            hi += [hi_w, np.log(20.0)]
    lo += [-np.inf] + ([-np.inf] if with_drift else [])
    hi += [np.inf] + ([np.inf] if with_drift else [])
    return np.array(lo), np.array(hi)


def _theta0(model: ContinuousModel, offset_s: float, drift_ppm: float) -> tuple[list[str], np.ndarray]:
    blocks, th = [], []
    for p in model.poles:
        if p.real >= 0:
            raise IdentificationError(f"the starting model has an unstable continuous pole {p.real:.4g}{p.imag:+.4g}j rad/s")
        if abs(p.imag) > 0:
            wn = abs(p)
            blocks.append("pair")
            th += [np.log(wn), np.log(-p.real / wn)]
        else:
            blocks.append("real")
            th.append(np.log(-p.real))
    th += [offset_s * 1e3, drift_ppm]
    return blocks, np.array(th, dtype=float)


@dataclass(frozen=True)
class ClockScan:
    """The fine clock search: local offsets found on short windows, and the line through them."""

    window_t_s: np.ndarray  # (W,) window centres, controller time
    offset_s: np.ndarray  # (W,) best local offset per window
    rms_m_s2: np.ndarray  # (W,) residual RMS at it
    contrast: np.ndarray  # (W,) median RMS over the grid / best RMS (how sharp the minimum is)
    fitted_offset_s: float
    fitted_drift_ppm: float


def scan_clock(
    prob: _Problem,
    theta: np.ndarray,
    *,
    half_width_s: float,
    step_s: float = 25e-6,
    windows: int = 5,
    window_s: float = 0.5,
    fixed_drift_ppm: float | None = None,
) -> ClockScan:
    """Grid-search the accelerometer offset on ``windows`` short windows with the poles of ``theta`` fixed.

    A drive of relative degree 1 makes the misfit a sharp, narrow valley in the offset (measured
    on the reference machine's y axis: < 0.1 ms wide, with local minima every few tenths of a ms),
    which a gradient method started from the coarse clock estimate does not find. The local offsets
    of the windows give offset and drift by a straight line.
    """
    d = prob.d
    off0, drift0 = prob.clock(theta)
    t_dev = d.t_dev_s
    span = t_dev[-1] - t_dev[0]
    centres = t_dev[0] + span * (np.arange(windows) + 0.5) / windows
    grid = np.arange(-half_width_s, half_width_s + step_s / 2, step_s)
    saved = prob.row_select, prob.use_encoder
    prob.use_encoder = False
    best_off, best_rms, contrast, t_c = [], [], [], []
    try:
        for c in centres:
            prob.row_select = np.flatnonzero(np.abs(t_dev - c) <= window_s / 2)
            t_local = (c - off0) / (1 + drift0 * 1e-6)
            local0 = off0 + drift0 * 1e-6 * t_local
            def misfit(offsets):
                return prob.scan_rms(theta, local0 + offsets)

            rms = misfit(grid)
            # then a fine grid around the coarse minimum
            fine = grid[int(np.argmin(rms))] + np.arange(-1.0, 1.0 + 1e-9, 0.1) * step_s
            rms_f = misfit(fine)
            j = int(np.argmin(rms_f))
            coarse_median = float(np.median(rms))
            grid_f, step_f = fine, 0.1 * step_s
            # parabola through the best fine point and its neighbours
            if 0 < j < grid_f.size - 1:
                y0, y1, y2 = rms_f[j - 1] ** 2, rms_f[j] ** 2, rms_f[j + 1] ** 2
                den = y0 - 2 * y1 + y2
                frac = float(np.clip(0.5 * (y0 - y2) / den, -1, 1)) if den > 0 else 0.0
            else:
                frac = 0.0
            best_off.append(local0 + grid_f[j] + frac * step_f)
            best_rms.append(rms_f[j])
            contrast.append(coarse_median / max(rms_f[j], 1e-300))
            t_c.append(t_local)
    finally:
        prob.row_select, prob.use_encoder = saved
    t_c, best_off = np.array(t_c), np.array(best_off)
    keep = np.ones(t_c.size, dtype=bool)
    if fixed_drift_ppm is not None:
        # the drift is known: the offset is the (robust) mean of the windows' offsets less the drift
        slope = fixed_drift_ppm * 1e-6
        icpts = best_off - slope * t_c
        icpt = float(np.median(icpts))
    elif windows >= 2:
        # a straight line, refitted without windows more than 3 grid steps off it (a wrong valley)
        for _ in range(2):
            slope, icpt = np.polyfit(t_c[keep], best_off[keep], 1)
            off_line = np.abs(best_off - (icpt + slope * t_c))
            new_keep = off_line <= max(3 * step_s, np.median(off_line[keep]) * 3)
            if new_keep.sum() < 2 or np.array_equal(new_keep, keep):
                break
            keep = new_keep
    else:
        slope, icpt = drift0 * 1e-6, best_off[0] - drift0 * 1e-6 * t_c[0]
    return ClockScan(t_c, best_off, np.array(best_rms), np.array(contrast), float(icpt), float(slope * 1e6))


def refine_sampled(
    data: SampledData,
    starts: list[ContinuousModel],
    *,
    offset_s: float,
    drift_ppm: float,
    use_encoder: bool = True,
    fit_drift: bool = True,
    skip_s: float = 0.1,
    search_stride: int = 4,
    scan_half_width_s: float | None = None,
    max_nfev: int = 40,
    min_contrast: float = 3.0,
    skip_if_smooth: bool = True,
    max_rounds: int = 3,
) -> SampledFit:
    """Refine the best of ``starts`` (and the clock) on the samples themselves (see the module doc).

    Steps: for each start, the fine clock scan (:func:`scan_clock`, offset grid of ``+-scan_half_width_s``,
    default ``1.5 Ts``, around the coarse ``offset_s``; its result is used only where the misfit has a
    sharp minimum, median contrast >= ``min_contrast``); the start with the lowest misfit is refined
    by ``least_squares`` on every ``search_stride``-th accelerometer sample (and all encoder samples);
    the residues and the bias are then solved on every sample.

    The refinement exists for drives whose acceleration is impulsive at the control instants
    (relative degree 1), which make the misfit a sharp valley in the clock offset. If no start shows
    one (median contrast below ``min_contrast``) and ``skip_if_smooth``, :class:`RefinementNotNeeded`
    is raised: the FRF fit is then unbiased by the sampling and the refinement would only fit
    whatever else the model lacks.
    """
    if not starts:
        raise IdentificationError("no starting model for the sampled-data refinement")
    half = 1.5 * data.ts if scan_half_width_s is None else scan_half_width_s
    stride = max(1, int(search_stride))
    steps = _RefineSteps(data, drift_ppm=drift_ppm, fit_drift=fit_drift, min_contrast=min_contrast)
    tried = _coarse_descents(
        steps, starts, offset_s=offset_s, use_encoder=use_encoder, skip_s=skip_s, half_width_s=half, n_max=max_nfev // 2, every=2 * stride, skip_if_smooth=skip_if_smooth
    )
    # from the best start first: the clock again with its better poles, then the full descent,
    # repeated while the misfit still falls by 5 % or more (pole errors shift the valley: poles
    # and clock are coupled). Every start gets this (the encoders cannot tell a right model from a
    # wrong one at high frequency: measured, 0.40 µm RMS for a model 18 % off Eq. 16 against 0.29 µm).
    finals = []
    for rms, prob, th in sorted(tried, key=lambda t: t[0]):
        best_round = _refined_rounds(steps, prob, th, rms, half_width_s=min(half, 0.25 * data.ts), n_max=max_nfev, every=stride, max_rounds=max_rounds)
        finals.append((*best_round, prob))
    rms, th, scan, prob = min(finals, key=lambda t: t[0])
    return _sampled_fit(prob, th, scan, nfev=steps.nfev)


class _RefineSteps:
    """The two moves of the refinement on a :class:`_Problem`: the clock scan (:meth:`rescan`) and the
    descent (:meth:`descend`), with the drift held at ``drift_ppm`` unless ``fit_drift``; ``nfev``
    counts the model evaluations of every descent."""

    def __init__(self, data: SampledData, *, drift_ppm: float, fit_drift: bool, min_contrast: float):
        self.data = data
        self.drift_ppm = drift_ppm
        self.fit_drift = fit_drift
        self.min_contrast = min_contrast
        self.nfev = 0
        self._prob: _Problem | None = None
        self._last: dict = {}

    def _evaluate(self, th: np.ndarray) -> dict:
        """Residual, Jacobian and accelerometer residual at ``th`` (the descent's parameters), solved once per ``th``."""
        last = self._last
        key = th.tobytes()
        if last.get("key") != key:
            full = th if self.fit_drift else np.concatenate((th, [self.drift_ppm]))
            self.nfev += 1
            _, r, ra, _, J = self._prob.solve(full, jac=True)
            last.update(key=key, r=r, J=J if self.fit_drift else J[:, :-1], ra=ra)
        return last

    def _residual(self, th: np.ndarray) -> np.ndarray:
        return self._evaluate(th)["r"]

    def _jacobian(self, th: np.ndarray) -> np.ndarray:
        return self._evaluate(th)["J"]

    def descend(self, prob: _Problem, th0: np.ndarray, n_max: int, every: int) -> tuple[np.ndarray, float]:
        """Trust-region Gauss-Newton on every ``every``-th sample; returns theta and the accelerometer residual RMS (m/s²)."""
        from scipy.optimize import least_squares

        data, fit_drift = self.data, self.fit_drift
        prob.row_select = np.arange(0, data.t_dev_s.size, every)
        prob.enc_select = np.arange(prob.skip_k, data.u_mm.size, every)
        self._prob, self._last = prob, {}
        x0 = th0 if fit_drift else th0[:-1]
        lo, hi = _bounds(prob.blocks, data.ts, fit_drift)
        x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
        sol = least_squares(
            self._residual,
            x0,
            jac=self._jacobian,
            bounds=(lo, hi),
            method="trf",
            x_scale="jac",
            max_nfev=n_max,
            xtol=1e-9,
            ftol=1e-9,
        )
        th = sol.x if fit_drift else np.concatenate((sol.x, [self.drift_ppm]))
        ra = prob.solve(th)[2]
        prob.row_select = None
        prob.enc_select = np.arange(prob.skip_k, data.u_mm.size)
        return th, float(np.sqrt(np.mean(ra**2)))

    def rescan(self, prob: _Problem, th: np.ndarray, width: float) -> tuple[np.ndarray, ClockScan]:
        """The fine clock scan (:func:`scan_clock`, ``+-width`` s) with the poles of ``th``; ``th`` with its
        clock moved to the scan's line where the misfit has a sharp minimum, and the scan."""
        scan = scan_clock(prob, th, half_width_s=width, fixed_drift_ppm=None if self.fit_drift else self.drift_ppm)
        if np.median(scan.contrast) >= self.min_contrast:
            th = th.copy()
            th[-2] = scan.fitted_offset_s * 1e3
            if self.fit_drift:
                th[-1] = scan.fitted_drift_ppm
        # else: no sharp valley (a drive of relative degree >= 2, or disturbances the model lacks):
        # the clock stays where it was
        return th, scan


def _coarse_descents(steps: _RefineSteps, starts, *, offset_s, use_encoder, skip_s, half_width_s, n_max, every, skip_if_smooth) -> list:
    """Every start: the fine clock with its poles, then a coarse descent (``n_max`` evaluations on every
    ``every``-th sample); ``[(rms, problem, theta)]`` of the starts that show a sharp clock minimum (all
    of them unless ``skip_if_smooth``). Raises :class:`RefinementNotNeeded` if none does."""
    data = steps.data
    tried = []
    contrasts = []
    for start in starts:
        blocks, th = _theta0(start, offset_s, steps.drift_ppm)
        prob = _Problem(data, blocks, use_encoder=use_encoder, skip_s=skip_s)
        th, scan = steps.rescan(prob, th, half_width_s)
        contrasts.append(float(np.median(scan.contrast)))
        if skip_if_smooth and contrasts[-1] < steps.min_contrast:
            continue
        prob.sigma_acc = max(float(np.min(scan.rms_m_s2)), 1e-9)
        th, rms = steps.descend(prob, th, n_max, every)
        tried.append((rms, prob, th))
    if not tried:
        raise RefinementNotNeeded(
            f"no sharp minimum of the misfit in the clock offset (median contrast {max(contrasts):.2f} < {steps.min_contrast:g}): "
            "the acceleration shows no impulses at the control instants, so the FRF is not biased by them"
        )
    return tried


def _refined_rounds(steps: _RefineSteps, prob: _Problem, th: np.ndarray, rms: float, *, half_width_s, n_max, every, max_rounds) -> tuple:
    """Rounds of clock scan (``+-half_width_s``) and full descent from ``th`` while the misfit falls by
    5 % or more a round, until the scan agrees with the descent's clock; the best round's
    ``(rms, theta, scan)``."""
    best_round = None
    for _ in range(max_rounds):
        prob.sigma_acc = max(rms, 1e-9)
        th_r, scan_r = steps.rescan(prob, th, half_width_s)
        if best_round is not None and abs(th_r[-2] - th[-2]) < 2e-3 and abs(th_r[-1] - th[-1]) < 0.05:
            break  # the scan agrees with the descent's clock (within 2 us, 0.05 ppm): converged
        th_r, rms_r = steps.descend(prob, th_r, n_max, every)
        improved = best_round is None or rms_r <= 0.95 * best_round[0]
        if best_round is None or rms_r < best_round[0]:
            best_round = (rms_r, th_r, scan_r)
        if not improved:
            break
        th, rms = th_r, rms_r
    return best_round


def _sampled_fit(prob: _Problem, th: np.ndarray, scan: ClockScan, *, nfev: int) -> SampledFit:
    """The residues and the bias solved on every sample for the poles and clock of ``th``, as a :class:`SampledFit`."""
    data = prob.d
    prob.row_select = None
    prob.enc_select = np.arange(prob.skip_k, data.u_mm.size)
    c, r_all, r_acc, idx = prob.solve(th)
    model = prob.model(th, c)
    num, den = model.zoh(data.ts)
    off, drift = prob.clock(th)
    enc_rms = None
    if prob.use_encoder:
        enc_rms = float(np.sqrt(np.mean((r_all[r_acc.size :] * prob.sigma_enc) ** 2)))
    return SampledFit(
        model=model,
        num=num,
        den=den,
        ts=data.ts,
        offset_s=float(off),
        drift_ppm=float(drift),
        bias_m_s2=float(c[-1]),
        acc_rms_m_s2=float(np.sqrt(np.mean(r_acc**2))),
        enc_rms_mm=enc_rms,
        nfev=nfev,
        scan=scan,
        acc_residual=r_acc,
    )

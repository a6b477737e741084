"""The physics-based model Ĥ = Ĝ·C: limited-preview filtered B-spline (LPFBS) pre-compensation.

The command is a uniform B-spline ``x_c = u0 + N γ`` (degree ``degree``, a knot every
``knot_spacing`` samples); each basis function passed through Ĝ (impulse response truncated at
``n_trunc`` samples) gives the filtered basis ``Ñ``, so the predicted position is
``x̂ = Ĝ(1) u0 + Ñ γ``. The coefficients
minimize ``‖x_d - x̂‖² + ρ‖γ‖²``; at rest before sample 0 the command is
``u0 = x_d(0) / Ĝ(1)`` (so that x̂ starts at x_d(0)):

- **full preview** (:func:`fbs_full`): over the whole trajectory at once (sparse normal equations);
- **limited preview** (:class:`Lpfbs`): window by window (``window`` samples), over a horizon of
  ``preview`` samples starting at the window; coefficients whose support starts before the
  window's end are then committed (history ``γ_P``), the others are solved again with the next
  window (default preview: the window, plus the impulse-response length or the spline support,
  plus what zeros outside the unit circle need, :func:`nmp_preview`). Per window ``x̂ = Π x_d + b`` over the horizon (``Π = Ñ_C K``, ``K = (Ñ_CᵀÑ_C + ρI)⁻¹Ñ_Cᵀ``,
  ``b = (I - Π)(Ĝ(1) u0 + Ñ_P γ_P)``): affine in x_d, which the feedrate LP needs
  (:meth:`Lpfbs.window_map`).

Coefficient i's basis function starts at sample ``s_i = (i - degree) · knot_spacing``.

``plant`` (a :class:`~workbench.lti.Discrete`): the same pre-compensation C (from Ĝ), but the prediction goes through
another model G_p (the oracle's: the machine's true linear dynamics). The coefficients stay
``γ = K (x_d - base)``; the prediction is ``x̂_p = base_p + F_p γ`` with ``F_p`` the basis filtered
by G_p and ``base_p`` G_p's response to the committed command (carried in a filter state, exact
however long G_p rings), so the map stays affine: ``Π_p = F_p K``, ``b_p = base_p - Π_p base``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.errors import TwinError
from workbench.lti import Discrete
from workbench.twin.settings import LPFBS


def bspline_samples(degree: int, spacing: int) -> np.ndarray:
    """One uniform B-spline of ``degree`` with knots every ``spacing`` samples, at samples 0 .. (degree+1)·spacing."""
    from scipy.interpolate import BSpline

    knots = np.arange(degree + 2, dtype=float) * spacing
    k = np.arange((degree + 1) * spacing + 1, dtype=float)
    b = BSpline.basis_element(knots, extrapolate=False)(k)
    return np.nan_to_num(b)


def impulse_response(num, den, n: int) -> np.ndarray:
    """The first ``n`` samples of the impulse response of ``num/den`` (descending powers of z)."""
    from scipy.signal import lfilter

    from workbench.identify.tffit import padded_numerator

    u = np.zeros(n)
    u[0] = 1.0
    return lfilter(padded_numerator(num, den), np.asarray(den, dtype=float), u)


def truncation_length(num, den, *, tail: float = 1e-7, n_min: int = 20, n_max: int = 4000) -> int:
    """The shortest impulse-response length whose tail beyond it holds < ``tail`` of ``Σ|g|``
    (so a command of amplitude X is mispredicted by at most ``tail · Σ|g| · X`` by the truncation)."""
    g = impulse_response(num, den, n_max)
    e = np.cumsum(np.abs(g[::-1]))[::-1]  # sum of |g| from n on
    if e[0] == 0 or not np.isfinite(e[0]):
        raise TwinError("the physics model's impulse response is zero or not finite")
    n = int(np.argmax(e / e[0] < tail)) if (e / e[0] < tail).any() else n_max
    return max(n_min, n)


def nmp_preview(num, *, tail: float = 1e-9) -> int:
    """Extra preview (samples) for zeros outside the unit circle: their stable inverse is
    anti-causal and decays as ``|1/z|^n``; this is where it falls below ``tail`` (0 if none)."""
    z = np.roots(np.trim_zeros(np.asarray(num, dtype=float), "f"))
    r = np.abs(z[np.abs(z) > 1.0 + 1e-9])
    if r.size == 0:
        return 0
    return int(np.ceil(np.log(tail) / np.log(1.0 / r.min())))


@dataclass(frozen=True)
class WindowMap:
    """``x̂ = Pi @ x_d + b`` over the horizon (``preview`` samples from ``start``); the first
    ``window`` rows are what the window commits."""

    start: int
    window: int
    Pi: np.ndarray
    b: np.ndarray


class _Basis:
    def __init__(self, num, den, degree: int, spacing: int, n_trunc: int):
        if not (isinstance(degree, int) and 1 <= degree <= 9):
            raise TwinError(f"degree: expected an integer in [1, 9], found {degree!r}")
        if not (isinstance(spacing, int) and spacing >= 1):
            raise TwinError(f"knot_spacing: expected an integer >= 1 (samples), found {spacing!r}")
        self.degree, self.spacing = degree, spacing
        self.b = bspline_samples(degree, spacing)
        g = impulse_response(num, den, n_trunc)
        self.f = np.convolve(self.b, g)[: self.b.size + n_trunc - 1]
        self.dc = float(np.polyval(num, 1.0) / np.polyval(den, 1.0))

    def start(self, i):
        return (np.asarray(i) - self.degree) * self.spacing

    def columns(self, rows: np.ndarray, coeffs: np.ndarray, filtered: bool = True) -> np.ndarray:
        """The (filtered) basis matrix, rows = samples, columns = coefficients."""
        shape = self.f if filtered else self.b
        rows = np.asarray(rows)
        starts = np.atleast_1d(self.start(coeffs))
        if rows.size > 1 and np.all(np.diff(rows) == 1):  # contiguous rows: each column is the shape shifted (slices, no index arrays)
            out = np.zeros((rows.size, starts.size))
            r0 = int(rows[0])
            for j, st in enumerate(starts):
                lo, hi = max(int(st), r0), min(int(st) + shape.size, r0 + rows.size)
                if hi > lo:
                    out[lo - r0: hi - r0, j] = shape[lo - st: hi - st]
            return out
        lag = rows[:, None] - starts[None, :]
        ok = (lag >= 0) & (lag < shape.size)
        return np.where(ok, shape[np.clip(lag, 0, shape.size - 1)], 0.0)


def fbs_full(x_d, num, den, *, degree: int = LPFBS.degree, knot_spacing: int = LPFBS.knot_spacing, n_trunc: int | None = None, ridge: float = LPFBS.ridge) -> tuple[np.ndarray, np.ndarray]:
    """Full-preview FBS of a whole trajectory: ``(x_c, x̂)`` (mm), coefficients solved at once."""
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    x_d = np.asarray(x_d, dtype=float)
    n = x_d.size
    nt = n_trunc or truncation_length(num, den)
    B = _Basis(num, den, degree, knot_spacing, nt)
    u0 = x_d[0] / B.dc  # the rest command that holds x̂ at x_d(0)
    m = int(np.ceil(n / knot_spacing)) + degree + 1
    rows, cols, vals, vals_b = [], [], [], []
    for i in range(m):
        s = int(B.start(i))
        k = np.arange(max(0, s), min(n, s + B.f.size))
        rows.append(k)
        cols.append(np.full(k.size, i))
        vals.append(B.f[k - s])
        vals_b.append(np.where(k - s < B.b.size, B.b[np.clip(k - s, 0, B.b.size - 1)], 0.0))
    r, c = np.concatenate(rows), np.concatenate(cols)
    F = sparse.csr_matrix((np.concatenate(vals), (r, c)), shape=(n, m))
    Nb = sparse.csr_matrix((np.concatenate(vals_b), (r, c)), shape=(n, m))
    target = x_d - B.dc * u0
    scale = max(1.0, float(F.multiply(F).sum() / m))
    G = (F.T @ F + ridge * scale * sparse.identity(m)).tocsc()
    gamma = spsolve(G, F.T @ target)
    return u0 + Nb @ gamma, B.dc * u0 + F @ gamma


#: above this many entries of a basis matrix (samples × coefficients), LPFBS works without explicit
#: matrices: slice sums for the committed history, a Cholesky factor for the least squares (a
#: lightly damped identified model: 9000 samples × 1100 coefficients); below, the explicit matrices
LONG = 1_000_000


class _Gain:
    """``K = (FᵀF + λ I)⁻¹ Fᵀ`` of one knot phase: explicit, or (``long``) as the Cholesky factor
    of ``FᵀF + λ I`` (K is coefficients × preview: 80 MB and a 9000-column solve per phase there)."""

    def __init__(self, F: np.ndarray, ridge: float, *, long: bool):
        A = F.T @ F + ridge * np.eye(F.shape[1])
        if long:
            from scipy.linalg import cho_factor

            self.K, self.F, self.cho = None, F, cho_factor(A)
        else:
            self.K = np.linalg.solve(A, F.T)

    def apply(self, v: np.ndarray) -> np.ndarray:
        """``K v``: the coefficients for a horizon's desired positions (less the base)."""
        if self.K is not None:
            return self.K @ v
        from scipy.linalg import cho_solve

        return cho_solve(self.cho, self.F.T @ v)

    def rows(self, G: np.ndarray) -> np.ndarray:
        """``G K`` for a few rows ``G`` (n, coefficients): rows of Π (or of the plant's Π)."""
        if self.K is not None:
            return G @ self.K
        from scipy.linalg import cho_solve

        return cho_solve(self.cho, G.T).T @ self.F.T


class Lpfbs:
    """Streaming LPFBS of one axis (see the module doc): :meth:`start` at rest, then per window
    :meth:`window_map` (the affine map) and :meth:`step` (commit the window)."""

    def __init__(self, model: Discrete, *, degree: int = LPFBS.degree, knot_spacing: int = LPFBS.knot_spacing, window: int = LPFBS.window, preview: int | None = None, n_trunc: int | None = None, ridge: float = LPFBS.ridge, plant: Discrete | None = None):
        self.num, self.den, self.ts = model.num, model.den, model.ts
        self.n_trunc = n_trunc or truncation_length(self.num, self.den)
        self.basis = _Basis(self.num, self.den, degree, knot_spacing, self.n_trunc)
        if not (isinstance(window, int) and window >= 1):
            raise TwinError(f"window: expected an integer >= 1, found {window!r}")
        self.window = window
        self.preview = preview if preview is not None else window + max(self.n_trunc, (degree + 1) * knot_spacing) + nmp_preview(self.num)
        if self.preview < window:
            raise TwinError(f"preview ({self.preview}) must be at least the window ({window})")
        self.ridge = ridge
        self._cache: dict = {}
        self.plant = None
        if plant is not None:  # predict through G_p (see the module doc); lags up to the preview plus a support suffice for F_p
            from workbench.identify.tffit import padded_numerator

            p_num, p_den = plant.num, plant.den
            self.plant = (padded_numerator(p_num, p_den), p_den)
            self.plant_basis = _Basis(p_num, p_den, degree, knot_spacing, self.preview + self.basis.b.size)

    def start(self, x0: float) -> Lpfbs:
        """Start at rest with x̂ at ``x0`` (mm) at sample 0 (the command at ``x0 / Ĝ(1)``)."""
        self.u0 = float(x0) / self.basis.dc
        self.k = 0
        self._gamma = np.zeros(64)  # the committed coefficients in its first n_gamma entries (grown by doubling)
        self.n_gamma = 0
        if self.plant is not None:
            from scipy.signal import lfilter_zi

            self.plant_zi = lfilter_zi(*self.plant) * self.u0  # G_p at rest under u0
        return self

    def _plant_base(self, rows: np.ndarray) -> np.ndarray:
        """G_p's response over ``rows`` to the committed command (u0 and the committed coefficients)."""
        from scipy.signal import lfilter

        return lfilter(*self.plant, self.u0 + self._history(rows, filtered=False), zi=self.plant_zi)[0]

    def _plant_columns(self, a: int, free: np.ndarray) -> np.ndarray:
        key = ("plant", self._phase(a, free))
        if key not in self._cache:
            self._cache[key] = self.plant_basis.columns(np.arange(self.preview) + a, free)
        return self._cache[key]

    def _free(self, a: int) -> np.ndarray:
        d, kappa = self.basis.degree, self.basis.spacing
        first = self.n_gamma
        last = int(np.ceil((a + self.preview) / kappa)) + d  # s_i < a + preview
        return np.arange(first, last)

    @property
    def gamma(self) -> np.ndarray:
        """The committed coefficients, index 0 .. (a read-only view)."""
        g = self._gamma[: self.n_gamma]
        g.flags.writeable = False
        return g

    def _phase(self, a: int, free: np.ndarray) -> tuple[int, int]:
        """The knot phase of the window starting at ``a``: ``start(free) - a`` is
        ``start(free[0]) - a + spacing · (0 .. free.size - 1)``, so these two integers are it."""
        return (int(self.basis.start(int(free[0]))) - a if free.size else 0, int(free.size))

    #: up to this many entries (samples × coefficients), the committed history's basis matrix is
    #: kept per knot phase (it depends only on where the rows start against the coefficients' knots)
    HISTORY_CACHED = 100_000

    def _history(self, rows: np.ndarray, filtered: bool = True) -> np.ndarray:
        """The committed coefficients' contribution over ``rows`` (contiguous samples)."""
        n_g = self.n_gamma
        if not n_g:
            return np.zeros(rows.size)
        shape = self.basis.f if filtered else self.basis.b
        i_lo = max(0, int(np.floor((rows[0] - shape.size) / self.basis.spacing)) + self.basis.degree)
        g = self.gamma
        size = rows.size * (n_g - i_lo)
        if size <= LONG:
            if size > self.HISTORY_CACHED:
                return self.basis.columns(rows, np.arange(i_lo, n_g), filtered) @ g[i_lo:]
            # the matrix of the same phase is the same array: built once (a per-window hot path)
            key = ("history", filtered, rows.size, int(rows[0]) - int(self.basis.start(i_lo)), n_g - i_lo)
            N = self._cache.get(key)
            if N is None:
                N = self._cache[key] = self.basis.columns(rows, np.arange(i_lo, n_g), filtered)
            return N @ g[i_lo:]
        idx = np.arange(i_lo, n_g)
        out = np.zeros(rows.size)  # a long preview: the shifted shapes summed slice by slice (no rows × coefficients matrix)
        r0, r1 = int(rows[0]), int(rows[-1]) + 1
        for i, st in zip(idx, self.basis.start(idx)):
            lo, hi = max(int(st), r0), min(int(st) + shape.size, r1)
            if hi > lo:
                out[lo - r0: hi - r0] += g[i] * shape[lo - st: hi - st]
        return out

    def _solve_parts(self, a: int):
        """``(free, F, gain)`` of the window starting at ``a`` (cached per knot phase)."""
        free = self._free(a)
        key = self._phase(a, free)
        if key not in self._cache:
            rows_rel = np.arange(self.preview)
            F = self.basis.columns(rows_rel + a, free)
            scale = max(1.0, float((F**2).sum() / max(1, free.size)))
            self._cache[key] = (F, _Gain(F, self.ridge * scale, long=F.size > LONG))
        return free, *self._cache[key]

    def _pi_rows(self, a: int, free, F, gain, n: int) -> np.ndarray:
        """The first ``n`` rows of ``Π = F K`` for this knot phase, cached: the whole ``Π`` is
        preview² (a 9000-sample preview: 650 MB and 90 GFLOP per phase), the loop needs its horizon's rows."""
        key = ("pi", n, self._phase(a, free))
        if key not in self._cache:
            self._cache[key] = gain.rows(F[:n])
        return self._cache[key]

    def window_map(self, rows: int | None = None) -> WindowMap:
        """The affine map of the next window's horizon: ``x̂ = Pi @ x_d + b`` (see the module doc).

        ``rows``: only the first ``rows`` samples of the prediction (``Pi``: (rows, preview)); the
        closed loop needs the horizon's, and a long preview (a lightly damped identified model:
        4000 samples) would otherwise cost a preview² product per window."""
        a = self.k
        n = self.preview if rows is None else min(int(rows), self.preview)
        idx = np.arange(a, a + self.preview)
        free, F, gain = self._solve_parts(a)
        base = self.basis.dc * self.u0 + self._history(idx)
        if self.plant is not None:
            key = ("plant_pi", n, self._phase(a, free))  # per knot phase, as Π
            if key not in self._cache:
                self._cache[key] = gain.rows(self._plant_columns(a, free)[:n])
            Pi_p = self._cache[key]
            return WindowMap(start=a, window=self.window, Pi=Pi_p, b=self._plant_base(idx[:n]) - Pi_p @ base)
        Pi = self._pi_rows(a, free, F, gain, n)
        return WindowMap(start=a, window=self.window, Pi=Pi, b=base[:n] - Pi @ base)

    def step(self, x_d_horizon) -> tuple[np.ndarray, np.ndarray]:
        """Solve the horizon for ``x_d_horizon`` (``preview`` samples, mm), commit the window and
        return its ``(x_c, x̂)`` (``window`` samples each)."""
        x_d_h = np.asarray(x_d_horizon, dtype=float)
        if x_d_h.shape != (self.preview,):
            raise TwinError(f"x_d over the horizon: expected {self.preview} samples, found shape {x_d_h.shape}")
        a = self.k
        rows = np.arange(a, a + self.preview)
        free, F, gain = self._solve_parts(a)
        base = self.basis.dc * self.u0 + self._history(rows)
        g = gain.apply(x_d_h - base)
        # commit the coefficients whose support starts before the window's end
        s0, n_free = self._phase(a, free)  # the count of start(free) - a = s0 + spacing·j below the window's end
        n_commit = min(max(-((s0 - self.window) // self.basis.spacing), 0), n_free)
        n0, self.n_gamma = self.n_gamma, self.n_gamma + n_commit
        if self.n_gamma > self._gamma.size:
            self._gamma = np.concatenate([self._gamma, np.zeros(max(self._gamma.size, n_commit))])
        self._gamma[n0: self.n_gamma] = g[:n_commit]
        w = np.arange(a, a + self.window)
        x_hat = base[: self.window] + F[: self.window] @ g
        x_c = self.u0 + self._history(w, filtered=False)
        if self.plant is not None:  # the prediction through G_p: its response to the commands run
            from scipy.signal import lfilter

            x_hat, self.plant_zi = lfilter(*self.plant, x_c, zi=self.plant_zi)
        self.k += self.window
        return x_c, x_hat


def lpfbs_run(x_d, model: Discrete, **kw) -> tuple[np.ndarray, np.ndarray]:
    """Streaming LPFBS of ``model`` (Ĝ) over a whole trajectory ``x_d`` (N,) mm (the end padded with
    its last value): ``(x_c, x̂)``, each (N,) mm."""
    x_d = np.asarray(x_d, dtype=float)
    L = Lpfbs(model, **kw).start(x_d[0])
    n = x_d.size
    pad = np.concatenate([x_d, np.full(L.preview + L.window, x_d[-1])])
    xc, xh = [], []
    while L.k < n:
        c, h = L.step(pad[L.k: L.k + L.preview])
        xc.append(c)
        xh.append(h)
    return np.concatenate(xc)[:n], np.concatenate(xh)[:n]


@dataclass(frozen=True)
class LpfbsCheck:
    """LPFBS against full-preview FBS on one trajectory (mm; ``*_rms``/``*_max`` of ``x_d - x̂``)."""

    axis: str
    physics: str
    n_trunc: int
    window: int
    preview: int
    tracking_rms_uncompensated: float
    tracking_rms_full: float
    tracking_rms_limited: float
    tracking_max_limited: float
    xhat_diff_max: float
    xc_diff_max: float
    truncation_max: float
    wall_full_s: float
    wall_limited_s: float
    t_s: np.ndarray | None = None
    err_uncompensated: np.ndarray | None = None
    err_limited: np.ndarray | None = None
    err_full: np.ndarray | None = None


def check_lpfbs(x_d, model: Discrete, *, axis: str = "", physics: str = "", **kw) -> LpfbsCheck:
    """Run LPFBS and full-preview FBS of ``model`` (Ĝ) on ``x_d`` (N,) mm and compare (see :class:`LpfbsCheck`)."""
    import time

    from workbench.identify.tffit import filter_from_rest

    x_d = np.asarray(x_d, dtype=float)
    L = Lpfbs(model, **kw)
    num, den = model.num, model.den
    t0 = time.perf_counter()
    xc_f, xh_f = fbs_full(x_d, num, den, degree=L.basis.degree, knot_spacing=L.basis.spacing, n_trunc=L.n_trunc, ridge=L.ridge)
    t1 = time.perf_counter()
    xc_l, xh_l = lpfbs_run(x_d, model, **kw)
    t2 = time.perf_counter()
    def rms(v):
        return float(np.sqrt(np.mean(v**2)))

    e_unc = x_d - filter_from_rest(num, den, x_d)  # x_c = x_d, at rest at x_d(0)
    return LpfbsCheck(
        axis=axis,
        physics=physics,
        n_trunc=L.n_trunc,
        window=L.window,
        preview=L.preview,
        tracking_rms_uncompensated=rms(e_unc),
        tracking_rms_full=rms(x_d - xh_f),
        tracking_rms_limited=rms(x_d - xh_l),
        tracking_max_limited=float(np.max(np.abs(x_d - xh_l))),
        xhat_diff_max=float(np.max(np.abs(xh_l - xh_f))),
        xc_diff_max=float(np.max(np.abs(xc_l - xc_f))),
        truncation_max=float(np.max(np.abs(filter_from_rest(num, den, xc_l, rest=x_d[0] / L.basis.dc) - xh_l))),
        wall_full_s=t1 - t0,
        wall_limited_s=t2 - t1,
        t_s=np.arange(x_d.size) * model.ts,
        err_uncompensated=e_unc,
        err_limited=x_d - xh_l,
        err_full=x_d - xh_f,
    )

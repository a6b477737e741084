"""The data-driven half of the twin: the hybrid model of seed Eqs. 1-6 and 9.

Per axis, the measured position x(t) is predicted from the physics-based prediction x̂ and the
past prediction errors ``e = x - x̂`` by a linear model ``x̃(t) = ψ_t W`` with the row features

    ψ_t = [1, x̂(t-n2) … x̂(t), e(t-n3) … e(t-1), ẽ(t-n3) … ẽ(t-1)]      (seed Eq. 2)

where ``ẽ = L e`` is the error filtered by the internal model (:mod:`workbench.twin.internal_model`;
that block is absent without one). With ``feed_harmonics`` (issue 37) the row also holds, per
internal-model frequency ωi, ``(F(t) / 30) sin(ωi t)`` and ``(F(t) / 30) cos(ωi t)``: F the path
speed (mm/s, the plan's), t the time since the run started. A cutting force's harmonics grow with
the chip, that is with the feed (the machine file's ``periodic (F / 30) Σ a_k sin(k Ω t + φ_k)``
is that model), so their weights are the harmonics' amplitudes at 30 mm/s; the internal model's ẽ
lags only extrapolate the harmonic at the amplitude of the past, which the feedrate LP cannot trade
feed for. The spindle's angle at a run's start is not known, so :meth:`HybridModel.start_run` sets
t to 0 and forgets those weights (their covariance back to the ridge prior). With
``friction_feature`` (issue 37) the row also holds ``tanh(v̂(t) / v_s)``, v̂ the physics prediction's
axis velocity and v_s :attr:`HybridModel.FRICTION_SPEED_MM_S`: Coulomb friction's sign, which the
e lags can only extrapolate once it has shown (at the start of a motion, at each reversal: too
late). It is not linear in x̂: :meth:`HybridModel.affine_map` takes it at a reference x̂ (the plan
the loop expects), and :meth:`HybridModel.predict` from the batch's own.

``W`` and its covariance ``P`` are initialized by ridge
regression (λ) on a first batch (:meth:`HybridModel.fit`, Eq. 4) and updated sample by sample by
recursive least squares with forgetting factor f0 (:meth:`HybridModel.partial_fit`, Eq. 5).
:meth:`HybridModel.predict` predicts the next batch with the weights of the last update; lagged
errors not measured yet are replaced by ``x̃ - x̂`` (Eq. 6), and ẽ is filtered from that sequence.

Everything is linear, so over a batch ``x̃ = A x̂ + c`` exactly: the recursion of Eqs. 2 and 6 is
one rational filter of the current weights (the internal model's too), run by ``lfilter`` in
:meth:`HybridModel.predict`, and :meth:`HybridModel.affine_map` gives A (its impulse response as
a Toeplitz matrix) and c (its response to the history), not by holding the other features at a
linearization point as the seed's Eq. 9 does; with the physics model's ``x̂ = Π x_d + b`` it gives
``x̃ = T x_d + T0`` (:func:`window_map`).

Conventions: before the first sample the axis is at rest (x̂ lags equal x̂(0), e and ẽ lags are 0).
Health: every update records trace and condition number of P and the RMS of the a-priori
residuals (the innovations); a guard resets P to its value after :meth:`fit` when it winds up
(trace or condition number over their limits) or turns non-finite, and samples with non-finite
measurements are not learned from (their errors are replaced by Eq. 6); each such event is
recorded in ``resets_``. A prediction is never NaN: non-finite x̂ is refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.errors import TwinError
from workbench.twin.internal_model import InternalModel
from workbench.settings import check
from workbench.twin.settings import FEATURE_UNITS, TWIN, TwinSettings


@dataclass(frozen=True)
class Health:
    """One update: ``batch`` index, samples learned from, trace and condition number of P after it
    (the 1-norm estimate of :func:`_cond_sym`), RMS of the a-priori residuals (mm), and the reset
    reason if the guard acted."""

    batch: int
    samples: int
    trace_p: float
    cond_p: float
    innovation_rms_mm: float
    reset: str | None = None


def _as_batch(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim != 1 or a.size == 0:
        raise TwinError(f"{name}: expected a non-empty 1-D array (one axis, samples at Ts), found shape {a.shape}")
    return a


def _cond_sym(P: np.ndarray) -> float:
    """The condition number of a symmetric positive definite matrix, LAPACK's 1-norm estimate from
    its Cholesky factor (``dpocon``: within a factor of the dimension of the exact 2-norm one, and
    at 64 features 34 µs against the eigenvalues' 123); inf where it is not positive definite or
    not finite."""
    from scipy.linalg import lapack

    if not np.isfinite(P).all():
        return float("inf")
    c, info = lapack.dpotrf(P, lower=0, clean=0)
    if info:
        return float("inf")
    rcond, info = lapack.dpocon(c, float(np.abs(P).sum(axis=0).max()))
    return float(1.0 / rcond) if info == 0 and rcond > 0 else float("inf")


def _lower_toeplitz(h: np.ndarray) -> np.ndarray:
    """The (n, n) lower-triangular Toeplitz matrix of ``h`` (n,): ``T[i, j] = h[i - j]`` for
    ``i >= j``, else 0 (``scipy.linalg.toeplitz(h, zeros(n))``, its values copied the same way,
    without its checks: a fifth of its time at the loop's n = 120)."""
    n = h.size
    z = np.concatenate([np.zeros(n - 1), h])
    return np.lib.stride_tricks.as_strided(z[n - 1:], shape=(n, n), strides=(z.strides[0], -z.strides[0])).copy()


class HybridModel:
    """Hybrid servo-error model of one axis (scikit-learn style; see the module doc).

    Parameters
    ----------
    n2 : past steps of x̂ in the features (plus the current one).
    n3 : past steps of e (and of ẽ) in the features.
    ridge_lambda : λ of the ridge initialization.
    forgetting : RLS forgetting factor f0 in (0, 1].
    internal_model_omegas : frequencies ωi (rad/s) of the internal model, or None for none.
    ts : sample period (s); needed with an internal model.
    max_trace, max_cond : the guard's limits on trace(P) and cond(P).
    feature_unit : the length unit the regression works in, ``"mm"`` or ``"m"`` (the API is in mm
        either way). The regression is not scale-free: λ, the bias column "1" and P's initial size
        weigh the position features differently in each unit; the seed's SI implementation
        regressed in metres.
    friction_feature : a Coulomb friction feature ``tanh(v̂ / v_s)`` (see the module doc).
    feed_harmonics : feed-proportional harmonic features at the internal model's frequencies (see
        the module doc; needs them). Then :meth:`fit`, :meth:`partial_fit` and :meth:`predict` take
        the batch's path speed ``feed_mm_s`` and :meth:`feed_map` gives its part of the prediction.
    """

    #: mm per unit of the regression's features
    UNITS = FEATURE_UNITS

    def __init__(
        self,
        n2: int = TWIN.n2,
        n3: int = TWIN.n3,
        *,
        ridge_lambda: float = TWIN.ridge_lambda,
        forgetting: float = TWIN.forgetting,
        internal_model_omegas=None,
        ts: float | None = None,
        max_trace: float = 1e8,
        max_cond: float = 1e15,
        feature_unit: str = TWIN.feature_unit,
        feed_harmonics: bool = TWIN.feed_harmonics,
        friction_feature: bool = TWIN.friction_feature,
    ):
        self.n2 = n2
        self.n3 = n3
        self.ridge_lambda = ridge_lambda
        self.forgetting = forgetting
        self.internal_model_omegas = internal_model_omegas
        self.ts = ts
        self.max_trace = max_trace
        self.max_cond = max_cond
        self.feature_unit = feature_unit
        self.feed_harmonics = feed_harmonics
        self.friction_feature = friction_feature

    #: the path speed the feed-proportional harmonic features are scaled by (mm/s): their weights are
    #: the harmonics' amplitudes at this feed, the machine file's convention
    FEED_SCALE_MM_S = 30.0

    #: the axis speed over which the friction feature goes from -0.76 to 0.76, tanh(v̂ / v_s) (mm/s):
    #: two encoder counts of the reference machine per 2 ms sample, so that the feature is the
    #: velocity's sign wherever the encoders see motion (not the machine file's friction_v0_mm_s)
    FRICTION_SPEED_MM_S = 1.0

    #: the constructor's parameters, in its order (scikit-learn's get_params / set_params)
    _PARAMS = ("n2", "n3", "ridge_lambda", "forgetting", "internal_model_omegas", "ts", "max_trace", "max_cond", "feature_unit", "feed_harmonics", "friction_feature")

    @classmethod
    def from_settings(cls, twin: TwinSettings = TWIN, *, omegas=None, ts: float | None = None) -> HybridModel:
        """An unfitted model with the twin's settings ``twin`` (a :class:`~workbench.twin.settings.TwinSettings`,
        whole), the internal model at ``omegas`` (rad/s; None or empty: none) and the sample period ``ts`` (s)."""
        return cls(twin.n2, twin.n3, ridge_lambda=twin.ridge_lambda, forgetting=twin.forgetting, internal_model_omegas=omegas or None, ts=ts, feature_unit=twin.feature_unit,
                   feed_harmonics=twin.feed_harmonics and bool(omegas), friction_feature=twin.friction_feature)

    def get_params(self, deep: bool = True) -> dict:
        """The constructor's parameters by name (scikit-learn's convention; ``deep`` is accepted and changes nothing: no sub-estimators)."""
        return {k: getattr(self, k) for k in self._PARAMS}

    def set_params(self, **params) -> HybridModel:
        """Set constructor parameters (scikit-learn's convention); returns the model. An unknown name is a :class:`TwinError`."""
        unknown = sorted(set(params) - set(self._PARAMS))
        if unknown:
            raise TwinError(f"HybridModel.set_params: unknown parameters {unknown} (parameters: {', '.join(self._PARAMS)})")
        for k, v in params.items():
            setattr(self, k, v)
        return self

    def clone(self, **params) -> HybridModel:
        """A new unfitted model with this one's parameters, ``params`` replacing some (scikit-learn's ``clone`` and ``set_params``)."""
        return type(self)(**self.get_params()).set_params(**params)

    @property
    def _k(self) -> float:
        """Feature units per mm."""
        return 1.0 / self.UNITS[self.feature_unit]

    # ------------------------------------------------------------------ set-up
    def _check_params(self) -> InternalModel | None:
        if not (isinstance(self.n2, int) and isinstance(self.n3, int)):
            raise TwinError(f"n2 and n3: expected integers, found n2={self.n2!r}, n3={self.n3!r}")
        for name in ("n2", "n3", "ridge_lambda", "forgetting", "feature_unit"):  # the ranges of TwinSettings
            check(TwinSettings, name, getattr(self, name), error=TwinError)
        for name in ("feed_harmonics", "friction_feature"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise TwinError(f"{name}: expected true or false, found {getattr(self, name)!r}")
        if self.internal_model_omegas is None or len(np.atleast_1d(self.internal_model_omegas)) == 0:
            if self.feed_harmonics:
                raise TwinError("feed_harmonics: needs the internal model's frequencies (internal_model_omegas), the harmonics it scales by the feed")
            return None
        if self.ts is None:
            raise TwinError("an internal model needs ts (the sample period, s)")
        return InternalModel.design(self.internal_model_omegas, self.ts)

    @property
    def _n_im(self) -> int:
        """The internal model's frequencies (0: none)."""
        return 0 if self.internal_model_omegas is None else len(np.atleast_1d(self.internal_model_omegas))

    @property
    def n_features(self) -> int:
        n_im = self._n_im
        return 1 + (self.n2 + 1) + self.n3 * (2 if n_im else 1) + int(self.friction_feature) + (2 * n_im if self.feed_harmonics else 0)

    @property
    def _n_feed(self) -> int:
        """The feed-proportional harmonic features (the last of a row; 0 without them)."""
        return 2 * self._n_im if self.feed_harmonics else 0

    def _tail(self) -> tuple[slice, slice, slice]:
        """Where a row's last blocks are, written once: the ẽ lags, the friction feature (before the
        feed harmonics) and the feed harmonics; each an empty slice where absent."""
        d, h, f = self.n_features, self._n_feed, int(self.friction_feature)
        return slice(self.n2 + 2 + self.n3, d - h - f), slice(d - h - f, d - h), slice(d - h, d)

    def _friction(self, x_hat: np.ndarray) -> np.ndarray:
        """(n,) the friction feature ``tanh(v̂ / v_s)`` of a batch ``x_hat`` (feature units) after the
        last x̂ of the history (``xhat_last_``)."""
        v = np.diff(np.concatenate([[self.xhat_last_], x_hat])) / (self._k * self.ts)  # mm/s
        return np.tanh(v / self.FRICTION_SPEED_MM_S)

    def _feed_basis(self, n: int) -> np.ndarray:
        """(n, 2 H) ``[sin ωi t, cos ωi t]`` over the next ``n`` samples from the run's time ``t_``."""
        t = (self.t_ + np.arange(n)) * self.ts
        wt = np.outer(t, np.atleast_1d(np.asarray(self.internal_model_omegas, dtype=float)))
        return np.concatenate([np.sin(wt), np.cos(wt)], axis=1)

    def _feed_batch(self, feed_mm_s, n: int, where: str) -> np.ndarray | None:
        """The batch's path speed checked (None without feed harmonics, where it is ignored)."""
        if not self.feed_harmonics:
            return None
        if feed_mm_s is None:
            raise TwinError(f"{where}: this model has feed_harmonics: give the batch's path speed feed_mm_s (mm/s)")
        f = _as_batch(feed_mm_s, "feed_mm_s")
        if f.size != n or not np.isfinite(f).all():
            raise TwinError(f"{where}: feed_mm_s: expected {n} finite path speeds (mm/s), found {f.size}" + ("" if f.size != n else " with non-finite ones"))
        return f

    def start_run(self) -> HybridModel:
        """A new run starts (the closed loop's): the time of the feed harmonics back to 0 and their
        weights forgotten (the spindle's angle at the start is not known: their covariance back to
        the ridge prior, uncorrelated with the rest). Nothing to do without feed harmonics."""
        self._require_fitted()
        self.t_ = 0
        feed = self._tail()[2]
        if self._n_feed:
            self.W_[feed] = 0.0
            self.P_[feed, :] = 0.0
            self.P_[:, feed] = 0.0
            self.P_[feed, feed] = np.eye(self._n_feed) / self.ridge_lambda
        return self

    def _require_fitted(self) -> None:
        if not hasattr(self, "W_"):
            raise TwinError("this HybridModel is not fitted yet: call fit(x_hat, x) on a first batch before predict or partial_fit")

    def _features(self, x_hat: np.ndarray, e: np.ndarray, et: np.ndarray, feed=None) -> np.ndarray:
        """Rows ψ for a batch whose errors ``e`` (and ``et`` = L e) are known; uses the history.

        Row ``k`` is ``[1, X[k .. k+n2], E[k .. k+n3-1], Ẽ[k .. k+n3-1]]`` (then, with feed
        harmonics, ``F[k] / 30 [sin ωi t_k, cos ωi t_k]``) over the history and the
        batch laid end to end; gathered by index into one preallocated array (per batch of 30,
        a third of the time of sliding windows and a stack)."""
        n = x_hat.size
        n2, n3 = self.n2, self.n3
        out = np.empty((n, self.n_features))
        out[:, 0] = 1.0
        rows = np.arange(n)[:, None]
        out[:, 1 : n2 + 2] = np.concatenate([self.xhat_hist_, x_hat])[rows + np.arange(n2 + 1)]
        lag = rows + np.arange(n3)
        out[:, n2 + 2 : n2 + 2 + n3] = np.concatenate([self.e_hist_, e])[lag]
        tilde, friction, harmonics = self._tail()
        if self.im_ is not None:
            out[:, tilde] = np.concatenate([self.et_hist_, et])[lag]
        if self.friction_feature:
            out[:, friction] = self._friction(x_hat)[:, None]
        if self.feed_harmonics:
            out[:, harmonics] = (feed / self.FEED_SCALE_MM_S)[:, None] * self._feed_basis(n)
        return out

    def _advance(self, x_hat: np.ndarray, e: np.ndarray, filtered=None) -> np.ndarray:
        """Filter ``e`` through the internal model and move the history to the batch's end; returns ẽ.
        ``filtered``: ``(ẽ, final state)`` when the batch was filtered already (from the same state)."""
        et = np.zeros(0)
        if self.im_ is not None:
            et, self.zi_ = self.im_.filter(e, self.zi_) if filtered is None else filtered
            self.et_hist_ = np.concatenate([self.et_hist_, et])[-self.n3:]
        self.xhat_hist_ = np.concatenate([self.xhat_hist_, x_hat])[len(x_hat):] if self.n2 else np.zeros(0)
        self.xhat_last_ = float(x_hat[-1])
        self.e_hist_ = np.concatenate([self.e_hist_, e])[-self.n3:]
        self.t_ += x_hat.size  # the run's time (the feed harmonics' phase)
        return et

    def _health(self, batch: int, samples: int, innov: np.ndarray, reset: str | None, cond: float | None = None) -> None:
        tr = float(np.trace(self.P_))
        cond = _cond_sym(self.P_) if cond is None else cond
        with np.errstate(over="ignore", invalid="ignore"):
            rms = float(np.sqrt(np.mean(innov**2))) / self._k if innov.size else float("nan")  # mm
        self.health_.append(Health(batch, samples, tr, cond, rms, reset))

    # ------------------------------------------------------------------ estimator API
    def fit(self, x_hat, x, feed_mm_s=None) -> HybridModel:
        """Ridge initialization (Eq. 4) on a first batch: ``x_hat`` physics prediction, ``x`` measured
        (mm); ``feed_mm_s`` the path speed (mm/s, with feed harmonics only). The run's time starts at it."""
        self.im_ = self._check_params()
        x_hat = _as_batch(x_hat, "x_hat")
        x = _as_batch(x, "x")
        if x.size != x_hat.size:
            raise TwinError(f"x_hat and x: expected the same length, found {x_hat.size} and {x.size}")
        feed = self._feed_batch(feed_mm_s, x.size, "fit")
        self.t_ = 0
        if not (np.isfinite(x_hat).all() and np.isfinite(x).all()):
            raise TwinError("fit: the first batch has non-finite samples (NaN or inf); initialize on clean data")
        x_hat, x = x_hat * self._k, x * self._k
        d = self.n_features
        self.xhat_hist_ = np.full(self.n2, x_hat[0])
        self.xhat_last_ = float(x_hat[0])  # at rest before the first sample
        self.e_hist_ = np.zeros(self.n3)
        self.et_hist_ = np.zeros(self.n3 if self.im_ is not None else 0)
        self.zi_ = np.zeros(self.im_.order) if self.im_ is not None else np.zeros(0)
        e = x - x_hat
        et = self.im_.filter(e, self.zi_)[0] if self.im_ is not None else np.zeros(0)
        Psi = self._features(x_hat, e, et, feed)
        G = self.ridge_lambda * np.eye(d) + Psi.T @ Psi
        self.P_ = np.linalg.inv(G)
        self.P_ = 0.5 * (self.P_ + self.P_.T)
        self.W_ = np.linalg.solve(G, Psi.T @ x)
        self.P_init_ = self.P_.copy()
        self.health_: list[Health] = []
        self.resets_: list[Health] = []
        self.n_updates_ = 0
        self._advance(x_hat, e)
        self._health(0, x.size, x - Psi @ self.W_, None)
        return self

    def partial_fit(self, x_hat, x, feed_mm_s=None) -> HybridModel:
        """RLS update (Eq. 5) over a measured batch (``x`` may hold NaN: those samples are not learned;
        ``feed_mm_s``: the path speed, mm/s, with feed harmonics only)."""
        self._require_fitted()
        x_hat = _as_batch(x_hat, "x_hat")
        x = _as_batch(x, "x")
        if x.size != x_hat.size:
            raise TwinError(f"x_hat and x: expected the same length, found {x_hat.size} and {x.size}")
        if not np.isfinite(x_hat).all():
            raise TwinError("partial_fit: x_hat (the physics prediction) has non-finite samples")
        feed = self._feed_batch(feed_mm_s, x.size, "partial_fit")
        batch = len(self.health_)
        reasons = []
        good = np.isfinite(x)
        if not good.all():
            x = np.where(good, x, self.predict(x_hat, feed))  # Eq. 6 for what was not measured
            reasons.append(f"{int((~good).sum())} non-finite measurements not learned from (first at sample {int(np.argmin(good))})")
        x_hat, x = x_hat * self._k, x * self._k
        e = x - x_hat
        filtered = self.im_.filter(e, self.zi_) if self.im_ is not None else None
        et = filtered[0] if filtered is not None else np.zeros(0)
        Psi = self._features(x_hat, e, et, feed)
        W0 = self.W_.copy()
        W, P, f0 = self.W_, self.P_, self.forgetting
        innov = np.empty(int(good.sum()))
        with np.errstate(over="ignore", invalid="ignore"):  # the guard below handles what overflows
            W, P, innov = self._rls(Psi, x, good, W, P, f0, innov)
            P = 0.5 * (P + P.T)
            tr = np.trace(P)
        if not (np.isfinite(W).all() and np.isfinite(P).all()):
            reasons.append("non-finite weights or covariance: state before the batch kept, P reset")
            W, P = W0, self.P_init_.copy()
        elif tr > self.max_trace or (cond := _cond_sym(P)) > self.max_cond:
            reasons.append(f"covariance wind-up (trace {tr:.3g}, limit {self.max_trace:.3g}): P reset to its initial value")
            P = self.P_init_.copy()
            cond = None
        self.W_, self.P_ = W, P
        self.n_updates_ += int(good.sum())
        self._advance(x_hat, e, filtered)
        self._health(batch, int(good.sum()), innov, "; ".join(reasons) or None, cond=None if reasons else cond)
        if reasons:
            self.resets_.append(self.health_[-1])
        return self

    #: rows per exact block update (the block's Gram matrix is this size squared)
    RLS_BLOCK = 64

    @classmethod
    def _rls(cls, Psi, x, good, W, P, f0, innov):
        """Eq. 5 over the rows of ``Psi`` whose target is measured; returns ``(W, P, innovations)``.

        Exact block updates of up to :attr:`RLS_BLOCK` rows (see :meth:`_rls_block`); where a block's
        Gram matrix is not positive definite (non-finite or overflowing state), the sample-by-sample
        recursion :meth:`_rls_sequential` (and then the guard in :meth:`partial_fit`)."""
        R, y = Psi[good], x[good]
        i = 0
        for j in range(0, y.size, cls.RLS_BLOCK):
            Rb, yb = R[j: j + cls.RLS_BLOCK], y[j: j + cls.RLS_BLOCK]
            try:
                W, P, e = cls._rls_block(Rb, yb, W, P, f0)
            except np.linalg.LinAlgError:
                e = np.empty(yb.size)
                W, P, e = cls._rls_sequential(Rb, yb, np.ones(yb.size, dtype=bool), W, P, f0, e)
            innov[i: i + e.size] = e
            i += e.size
        return W, P, innov

    @staticmethod
    def _rls_block(R, y, W, P, f0):
        """``n`` sequential RLS steps (Eq. 5, forgetting ``f0``) at once, exactly: they are the
        posterior of the weights under the prior ``(W, P)`` with sample ``i``'s noise variance
        ``f0^i`` (i = 1..n), so with ``S = R P Rᵀ + diag(f0^i) = G Gᵀ`` (Cholesky),
        ``W' = W + P Rᵀ S⁻¹ (y - R W)``, ``P' = f0⁻ⁿ (P - P Rᵀ S⁻¹ R P)`` (Woodbury), and the
        sequential a-priori errors are the innovations ``diag(G) G⁻¹ (y - R W)``.
        ``R``: (n, d) feature rows, ``y``: (n,); returns ``(W', P', innovations (n,))``."""
        from scipy.linalg.lapack import dtrtrs  # LAPACK's triangular solve without scipy's wrapper (most of its time here)

        n = y.size
        if n == 0:
            return W, P, np.zeros(0)
        Q = P @ R.T  # (d, n)
        S = R @ Q
        S[np.diag_indices(n)] += f0 ** np.arange(1, n + 1) if f0 != 1.0 else 1.0
        if not np.isfinite(S).all():  # overflowing features: the recursion (and the guard) decide
            raise np.linalg.LinAlgError("non-finite Gram matrix")
        G = np.linalg.cholesky(S)  # LinAlgError where S is not positive definite
        Z, info = dtrtrs(G, Q.T, lower=1)  # (n, d) = G⁻¹ R P, bit for bit what solve_triangular gives
        if info:
            raise np.linalg.LinAlgError(f"triangular solve failed (info {info})")
        # G⁻¹ (y - R W) as scipy's solve_triangular(G, ·, lower=True) solves it (G is C-ordered: the
        # transposed upper system; the same LAPACK call, so the weights are the same to the bit)
        u, info = dtrtrs(G.T, y - R @ W, lower=0, trans=1)
        if info:
            raise np.linalg.LinAlgError(f"triangular solve failed (info {info})")
        W = W + Z.T @ u
        P = P - Z.T @ Z
        if f0 != 1.0:
            P = P / f0**n
        return W, P, np.diag(G) * u

    @staticmethod
    def _rls_sequential(Psi, x, good, W, P, f0, innov):
        """Eq. 5 sample by sample (the reference the block update is held to)."""
        i = 0
        for row, y, ok in zip(Psi, x, good):
            if not ok:
                continue
            Pr = P @ row
            k = Pr / (f0 + row @ Pr)
            r = y - row @ W
            W = W + k * r
            P = (P - np.outer(k, Pr)) / f0
            innov[i] = r
            i += 1
        return W, P, innov

    def _weight_blocks(self):
        """``W_`` split as the features are: bias, x̂ lags, e lags, ẽ lags (empty without internal
        model); the friction feature's and the feed harmonics' weights: :meth:`_tail`."""
        n2, n3, W = self.n2, self.n3, self.W_
        return W[0], W[1: n2 + 2], W[n2 + 2: n2 + 2 + n3], W[self._tail()[0]]

    def _friction_weight(self) -> float:
        """The friction feature's weight (feature units; 0 without it)."""
        return float(self.W_[self._tail()[1]].sum())

    def _feed_gain(self, n: int) -> np.ndarray | None:
        """(n,) the feed harmonics' part of the drive per mm/s of path speed over the next ``n``
        samples (feature units; None without them)."""
        if not self.feed_harmonics:
            return None
        return self._feed_basis(n) @ self.W_[self._tail()[2]] / self.FEED_SCALE_MM_S

    def _filter(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The prediction recursion (Eqs. 2 and 6) as one rational filter of the current weights.

        Over a batch, ``e = x̃ - x̂`` obeys ``e = u + W_e e + W_t L e`` where ``W_e``, ``W_t`` are the
        strictly causal FIR filters of the e and ẽ lags and ``u`` (:meth:`_drive`) holds the bias, the
        x̂ lags, ``-x̂`` and everything the history sets; with ``L = N / D`` (the internal model),
        ``e = lfilter(D, a, u)``, ``a = D (1 - W_e) - W_t N``. Returns ``(wx_d, D, a)``, ``wx_d``
        the x̂ lags as a filter (delay 0 .. n2)."""
        _, wx, we, wt = self._weight_blocks()
        lag_e = np.concatenate([[1.0], -we[::-1]])  # 1 - W_e (delays 0 .. n3)
        if self.im_ is None:
            return wx[::-1], np.array([1.0]), lag_e
        num, den = self.im_.transfer_function()
        one = np.convolve(den, lag_e)
        two = np.convolve(np.concatenate([[0.0], wt[::-1]]), num)
        a = np.zeros(max(one.size, two.size))
        a[: one.size] += one
        a[: two.size] -= two
        return wx[::-1], den, a

    def _drive(self, x_hat: np.ndarray, feed=None, x_hat_friction=None) -> np.ndarray:
        """``u`` of :meth:`_filter` for a batch ``x_hat`` (feature units): bias, x̂ lags and ``-x̂``, the
        e and ẽ lags of the history, the internal model's response to its state (the batch's e
        not included: the filter adds it) and, given the batch's path speed ``feed``, the feed
        harmonics (without it their part is left to :meth:`feed_map`); the friction feature from
        ``x_hat_friction`` (feature units: the batch itself in :meth:`predict`, the reference in
        :meth:`affine_map`)."""
        n, n2, n3 = x_hat.size, self.n2, self.n3
        w0, wx, we, wt = self._weight_blocks()

        def lags(z, w):  # row k: z[k .. k + len(w) - 1] @ w, as a correlation
            return np.convolve(z, w[::-1], "valid")[:n]

        u = w0 + lags(np.concatenate([self.xhat_hist_, x_hat]), wx) - x_hat
        u += lags(np.concatenate([self.e_hist_, np.zeros(n)]), we)
        if self.im_ is not None:
            et_free = self.im_.filter(np.zeros(n), self.zi_)[0]  # L's response to its state alone
            u += lags(np.concatenate([self.et_hist_, et_free]), wt)
        if feed is not None:
            u += self._feed_gain(n) * feed
        if self.friction_feature and x_hat_friction is not None:
            u += self._friction_weight() * self._friction(x_hat_friction)
        return u

    def predict(self, x_hat, feed_mm_s=None) -> np.ndarray:
        """x̃ for the next batch (after the last fit/partial_fit) from its physics prediction ``x_hat``
        (mm) and, with feed harmonics, its path speed ``feed_mm_s`` (mm/s)."""
        from scipy.signal import lfilter

        self._require_fitted()
        x_hat = _as_batch(x_hat, "x_hat")
        if not np.isfinite(x_hat).all():
            raise TwinError("predict: x_hat (the physics prediction) has non-finite samples")
        feed = self._feed_batch(feed_mm_s, x_hat.size, "predict")
        x_hat = x_hat * self._k
        _, den, a = self._filter()
        return (x_hat + lfilter(den, a, self._drive(x_hat, feed, x_hat))) / self._k

    def affine_map(self, n: int, x_hat_ref=None) -> tuple[np.ndarray, np.ndarray]:
        """``(A, c)`` with ``predict(x_hat) == A @ x_hat + c`` for every batch ``x_hat`` of length ``n``:
        ``A`` (n, n) the lower-triangular Toeplitz matrix of the recursion's impulse response (its
        weights are constant over a batch), ``c`` (n,) its response to the history alone (mm).
        With the friction feature (not linear in x̂) ``c`` also holds its part at ``x_hat_ref`` ((n,)
        mm, needed then): exact for ``x_hat == x_hat_ref``, and where the batch's axis moves in the
        same direction as the reference's at each sample."""
        from scipy.signal import lfilter

        self._require_fitted()
        wx_d, den, a = self._filter()
        u = np.zeros(n)
        m = min(n, wx_d.size)
        u[:m] = wx_d[:m]
        u[0] -= 1.0
        h = lfilter(den, a, u)
        h[0] += 1.0
        if self.friction_feature and x_hat_ref is None:
            raise TwinError("affine_map: this model has a friction feature: give x_hat_ref, the reference x̂ (mm) it is taken at")
        ref = None if x_hat_ref is None or not self.friction_feature else _as_batch(x_hat_ref, "x_hat_ref") * self._k
        c = lfilter(den, a, self._drive(np.zeros(n), None, ref))
        return _lower_toeplitz(h), c / self._k  # A is unit-free; the constant back in mm

    def feed_map(self, n: int) -> np.ndarray | None:
        """``B`` (n, n) with ``predict(x_hat, feed) == A @ x_hat + B @ feed + c`` over the next ``n``
        samples (:meth:`affine_map`'s A and c; mm per mm/s), the feed harmonics' part: the
        recursion's impulse response (lower-triangular Toeplitz) times each sample's gain. None
        without feed harmonics."""
        from scipy.signal import lfilter

        self._require_fitted()
        g = self._feed_gain(n)
        if g is None:
            return None
        _, den, a = self._filter()
        impulse = np.zeros(n)
        impulse[0] = 1.0
        return _lower_toeplitz(lfilter(den, a, impulse)) * g[None, :] / self._k


def window_map(model: HybridModel, Pi: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(T, T0)`` with ``x̃ = T x_d + T0`` over a window whose physics prediction is ``x̂ = Π x_d + b`` (seed Eq. 9).

    ``Π`` is (n, m): n window samples, m desired samples (e.g. the rows of :class:`~workbench.twin.lpfbs.WindowMap`
    that the window commits, over the whole horizon).
    """
    A, c = model.affine_map(Pi.shape[0])
    return A @ Pi, A @ b + c


def _window(feed, sl):
    return None if feed is None else feed[sl]


def streamed_predictions(model: HybridModel, x_hat, x, n_w: int, feed_mm_s=None) -> np.ndarray:
    """Run a fitted ``model`` on-line over ``x_hat``, ``x`` window by window (n_w samples): predict
    the window with the weights so far, then learn from its measurements. Returns x̃ (same length).
    ``feed_mm_s``: the path speed (mm/s), for a model with feed harmonics."""
    x_hat = _as_batch(x_hat, "x_hat")
    x = _as_batch(x, "x")
    if n_w < 1:
        raise TwinError(f"n_w: expected >= 1, found {n_w}")
    out = np.empty_like(x_hat)
    for j in range(0, x_hat.size, n_w):
        sl = slice(j, j + n_w)
        out[sl] = model.predict(x_hat[sl], _window(feed_mm_s, sl))
        model.partial_fit(x_hat[sl], x[sl], _window(feed_mm_s, sl))
    return out


#: the numbers of past x̂ steps :func:`select_n2` chooses from (the seed's 2 among them)
N2_CANDIDATES = (1, 2, 3, 4, 6, 8, 12, 16)


@dataclass(frozen=True)
class LagChoice:
    """:func:`select_n2`'s outcome: the chosen ``n2`` and, per candidate, the RMS of the
    multi-step prediction error (mm) and its standard error over the validation windows."""

    n2: int
    rms_mm: dict
    se_mm: dict
    lead: int
    windows: int
    starts: np.ndarray | None = None  # (windows,) the first sample of each validation prediction
    predictions: np.ndarray | None = None  # (windows, lead) the chosen n2's predictions (mm)


def select_n2(x_hat, x, *, lead: int, n_w: int, candidates=N2_CANDIDATES, train_fraction: float = 0.5, model: HybridModel | None = None, feed_mm_s=None, **model_kw) -> LagChoice:
    """The number of past x̂ steps ``n2`` by validation on a recorded cycle (e.g. the pre-training one).

    The candidates are ``model`` (an unfitted :class:`HybridModel`: its settings, whole) with each
    ``n2`` of ``candidates``; without one, a model made of ``model_kw`` (``n3``, ``ridge_lambda``...).
    ``feed_mm_s``: the cycle's path speed (mm/s), for a model with feed harmonics.

    Each candidate is fitted (ridge) on the first ``train_fraction`` of ``x_hat``, ``x`` (mm), then
    run on-line over the rest as the closed loop runs it: every ``n_w`` samples it predicts the next
    ``lead`` samples (Eq. 6, what the feedrate LP's horizon needs) and then learns from the window.
    The score is the mean squared error over those predictions; the choice is the smallest ``n2``
    within one standard error of the best (the one-standard-error rule of cross-validation).

    Why: the x̂ lags are the model's only input; the structural dynamics Ĝ leaves out act on x̂
    over several samples, which two lags cannot represent over a horizon even when they predict
    one step ahead well (measured on reference machine v2: 29 µm RMS over 90 samples with n2 = 2
    against 14 µm with 6).
    """
    template = model if model is not None else HybridModel(**model_kw)
    n3 = template.n3
    x_hat = _as_batch(x_hat, "x_hat")
    x = _as_batch(x, "x")
    n1 = int(round(train_fraction * x_hat.size))
    if n1 < n3 + max(candidates) + 1 or x_hat.size - n1 < lead + n_w:
        raise TwinError(f"select_n2: {x_hat.size} samples are too few to fit on {train_fraction:.0%} and validate {lead}-sample predictions on the rest")
    mse: dict = {}
    preds: dict = {}
    starts = np.arange(n1, x_hat.size - lead + 1, n_w)
    for n2 in candidates:
        m = template.clone(n2=n2).fit(x_hat[:n1], x[:n1], _window(feed_mm_s, slice(0, n1)))
        preds[n2] = np.empty((starts.size, lead))
        for w, k in enumerate(starts):
            preds[n2][w] = m.predict(x_hat[k: k + lead], _window(feed_mm_s, slice(k, k + lead)))
            m.partial_fit(x_hat[k: k + n_w], x[k: k + n_w], _window(feed_mm_s, slice(k, k + n_w)))
        mse[n2] = np.mean((preds[n2] - x[starts[:, None] + np.arange(lead)]) ** 2, axis=1)
    mean = {n2: float(v.mean()) for n2, v in mse.items()}
    se = {n2: float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else 0.0 for n2, v in mse.items()}
    best = min(mean, key=mean.get)
    chosen = min(n2 for n2 in candidates if mean[n2] <= mean[best] + se[best])
    rms = {n2: float(np.sqrt(v)) for n2, v in mean.items()}
    return LagChoice(
        n2=chosen, rms_mm=rms, se_mm={n2: se[n2] / (2 * np.sqrt(mean[n2])) if mean[n2] > 0 else 0.0 for n2 in candidates}, lead=lead, windows=int(starts.size),
        starts=starts, predictions=preds[chosen],
    )

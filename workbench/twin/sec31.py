"""The seed's §3.1 simulation: does the internal model help predict cutting-force-induced errors?

Set-up (seed §3.1, Eqs. 14-15): an x-axis trajectory of at most 100 mm/s and 1 m/s²; the twin's
physics model Ĥ = (2ζωn s + ωn²) / (s² + 2ζωn s + ωn²) with ωn = 157 rad/s, ζ = 0.05; the "true"
servo H the same with ωn' = 1.1 ωn, ζ' = 0.9 ζ; the measured position ``x = H x_d + x_f`` with
``x_f(t) = 0.01 s · ẋ_m(t) sin(ω_f t)``, ω_f = 523.6 rad/s (5000 rpm). The twin (n_w = 20,
n2 = 2, n3 = 20, λ = 0.01, f0 = 1; internal model at ω_f) is trained on one cycle and tested on the
next, window by window (predict, then learn), with and without the internal model.

Choices the paper leaves open, made here: Ts = 2 ms (the paper's controller rate, §3.2); both
systems are driven through a zero-order hold and ẋ_m is the exact derivative at the sample
instants; Fig. 3's trajectory is not given, so it is a parameter (:func:`trajectory`): by default
a trapezoidal-velocity move of 50 mm out and back with 0.1 s dwells (one cycle 1.4 s).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.errors import TwinError
from workbench.settings import setting, settings
from workbench.twin.settings import TwinSettings

TRAJECTORIES = ("trapezoid", "scurve", "sine")


@settings
class Sec31Settings:
    """The §3.1 study's set-up (seed §3.1, Eqs. 14-15; the choices the paper leaves open as in the
    module doc). The twin's settings are :data:`SEC31_TWIN`."""

    trajectory: str = setting("trapezoid", "the x-axis trajectory (Fig. 3 is not given: see workbench/twin/sec31.py)", choices=TRAJECTORIES)
    travel_mm: float = setting(50.0, "travel out and back (trapezoid, scurve)", unit="mm", min=1e-3)
    dwell_s: float = setting(0.1, "rest at each end", unit="s", min=0.0)
    v_max_mm_s: float = setting(100.0, "maximum velocity of the trajectory", unit="mm/s", min=1e-3)
    a_max_m_s2: float = setting(1.0, "maximum acceleration of the trajectory", unit="m/s²", min=1e-3)
    ts: float = setting(0.002, "sample period", unit="s", min=1e-5)
    wn: float = setting(157.0, "ωn of the physics model Ĥ", unit="rad/s", min=1e-3)
    zeta: float = setting(0.05, "ζ of Ĥ", min=1e-4)
    wn_ratio: float = setting(1.1, "ωn' / ωn of the true servo H", min=1e-3)
    zeta_ratio: float = setting(0.9, "ζ' / ζ of H", min=1e-3)
    omega_f: float = setting(523.6, "cutting-force frequency ω_f", unit="rad/s", min=1e-3)
    x_f_gain_s: float = setting(0.01, "x_f = gain · ẋ_m · sin(ω_f t)", unit="s", min=0.0)
    omega_error: float = setting(0.0, "relative error of the internal model's ω (0.05: 5 % high)", min=-0.5, max=0.5)
    noise_mm: float = setting(0.0, "white measurement noise, standard deviation", unit="mm", min=0.0)


#: the seed's §3.1 set-up
SEC31 = Sec31Settings()
#: the seed's §3.1 twin (its n_w = 20 and n3 = 20; §3.3 has 30 and 30)
SEC31_TWIN = TwinSettings(n_w=20, n3=20)


def trajectory(kind: str, *, ts: float, v_max_mm_s: float = SEC31.v_max_mm_s, a_max_m_s2: float = SEC31.a_max_m_s2, travel_mm: float = SEC31.travel_mm, dwell_s: float = SEC31.dwell_s, jerk_time_s: float = 0.03) -> np.ndarray:
    """One cycle of x_d (mm) at ``ts``: out by ``travel_mm`` and back, starting and ending at rest.

    ``trapezoid``: trapezoidal velocity (acceleration steps of ±a_max); ``scurve``: the same velocity
    smoothed by a ``jerk_time_s`` moving average (jerk-limited, trapezoidal acceleration);
    ``sine``: ``x = A (1 - cos ω t)`` with ``A ω = v_max`` and ``A ω² = a_max`` (travel ignored).
    Each ends with a ``dwell_s`` rest.
    """
    a = a_max_m_s2 * 1e3
    v = v_max_mm_s
    if kind not in TRAJECTORIES:
        raise TwinError(f"trajectory {kind!r}: expected one of {', '.join(TRAJECTORIES)}")
    if min(v, a, ts, travel_mm) <= 0 or dwell_s < 0:
        raise TwinError("trajectory: v_max, a_max, ts and travel must be > 0 and the dwell >= 0")
    if kind == "sine":
        w = a / v
        t = np.arange(0.0, 2 * np.pi / w, ts)
        x = (v / w) * (1 - np.cos(w * t))
        return np.concatenate([x, np.zeros(int(round(dwell_s / ts)))])
    t_acc = v / a
    if a * t_acc**2 > travel_mm:  # triangular profile: v_max not reached
        t_acc = np.sqrt(travel_mm / a)
        v = a * t_acc
    t_cruise = (travel_mm - a * t_acc**2) / v
    t_move = 2 * t_acc + t_cruise
    t = np.arange(0.0, t_move, ts)
    vel = np.minimum.reduce([a * t, np.full_like(t, v), a * (t_move - t)]).clip(min=0)
    dwell = np.zeros(int(round(dwell_s / ts)))
    vel_cycle = np.concatenate([vel, dwell, -vel, dwell])
    if kind == "scurve":
        k = max(1, int(round(jerk_time_s / ts)))
        vel_cycle = np.convolve(np.concatenate([vel_cycle, np.zeros(k)]), np.ones(k) / k)[: vel_cycle.size + k]
    x = np.concatenate([[0.0], np.cumsum(vel_cycle[:-1]) * ts])
    return x  # out and back: ends at rest at 0


def second_order(wn: float, zeta: float, ts: float):
    """ZOH model of ``(2ζωn s + ωn²) / (s² + 2ζωn s + ωn²)``: ``(Ad, Bd, C, A, B)`` (continuous A, B kept for ẏ)."""
    from scipy.linalg import expm

    A = np.array([[0.0, 1.0], [-(wn**2), -2 * zeta * wn]])
    B = np.array([0.0, 1.0])
    C = np.array([wn**2, 2 * zeta * wn])
    M = expm(np.block([[A, B[:, None]], [np.zeros((1, 3))]]) * ts)
    return M[:2, :2], M[:2, 2], C, A, B


def simulate_second_order(wn: float, zeta: float, ts: float, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Output y and its derivative ẏ at the sample instants for input ``u`` held per period (at rest before)."""
    Ad, Bd, C, A, B = second_order(wn, zeta, ts)
    x = np.zeros(2)
    # start at rest at u[0]: the state with y = u[0], ẏ = 0
    x[0] = u[0] / wn**2
    y = np.empty(u.size)
    yd = np.empty(u.size)
    for k, uk in enumerate(u):
        y[k] = C @ x
        yd[k] = C @ (A @ x + B * uk)
        x = Ad @ x + Bd * uk
    return y, yd


@dataclass(frozen=True)
class Sec31Result:
    """One run of the study: the test cycle's signals (mm) and the RMS prediction errors (mm)."""

    params: dict
    t_s: np.ndarray
    x_d: np.ndarray
    x: np.ndarray
    x_hat: np.ndarray
    pred_without_im: np.ndarray
    pred_with_im: np.ndarray
    rms_physics_mm: float
    rms_without_im_mm: float
    rms_with_im_mm: float
    resets: int = 0
    health: dict = field(default_factory=dict)

    @property
    def reduction_pct(self) -> float:
        """How much the internal model cuts the RMS prediction error (%; the seed reports 27.7 %)."""
        return 100.0 * (1.0 - self.rms_with_im_mm / self.rms_without_im_mm)


def run_sec31(
    *,
    trajectory_kind: str = SEC31.trajectory,
    travel_mm: float = SEC31.travel_mm,
    dwell_s: float = SEC31.dwell_s,
    v_max_mm_s: float = SEC31.v_max_mm_s,
    a_max_m_s2: float = SEC31.a_max_m_s2,
    ts: float = SEC31.ts,
    wn: float = SEC31.wn,
    zeta: float = SEC31.zeta,
    wn_ratio: float = SEC31.wn_ratio,
    zeta_ratio: float = SEC31.zeta_ratio,
    omega_f: float = SEC31.omega_f,
    x_f_gain_s: float = SEC31.x_f_gain_s,
    n_w: int = SEC31_TWIN.n_w,
    n2: int = SEC31_TWIN.n2,
    n3: int = SEC31_TWIN.n3,
    ridge_lambda: float = SEC31_TWIN.ridge_lambda,
    forgetting: float = SEC31_TWIN.forgetting,
    feature_unit: str = SEC31_TWIN.feature_unit,
    omega_error: float = SEC31.omega_error,
    noise_mm: float = SEC31.noise_mm,
    seed: int = 0,
) -> Sec31Result:
    """The study with these settings (defaults: the paper's); see the module doc."""
    params = dict(locals())  # the settings, before any other local name exists
    from workbench.twin.hybrid import HybridModel, streamed_predictions

    cycle = trajectory(trajectory_kind, ts=ts, v_max_mm_s=v_max_mm_s, a_max_m_s2=a_max_m_s2, travel_mm=travel_mm, dwell_s=dwell_s)
    x_d = np.concatenate([cycle, cycle])
    n1 = cycle.size
    t = np.arange(x_d.size) * ts
    x_m, v_m = simulate_second_order(wn * wn_ratio, zeta * zeta_ratio, ts, x_d)
    x_f = x_f_gain_s * v_m * np.sin(omega_f * t)
    x = x_m + x_f + (np.random.default_rng(seed).normal(0.0, noise_mm, x_d.size) if noise_mm > 0 else 0.0)
    x_hat, _ = simulate_second_order(wn, zeta, ts, x_d)
    preds = {}
    resets = 0
    health = {}
    for label, om in (("without", None), ("with", [omega_f * (1 + omega_error)])):
        m = HybridModel(n2, n3, ridge_lambda=ridge_lambda, forgetting=forgetting, internal_model_omegas=om, ts=ts, feature_unit=feature_unit).fit(x_hat[:n1], x[:n1])
        preds[label] = streamed_predictions(m, x_hat[n1:], x[n1:], n_w)
        resets += len(m.resets_)
        h = m.health_[-1]
        health[label] = {"trace_p": h.trace_p, "cond_p": h.cond_p, "innovation_rms_mm": h.innovation_rms_mm}
    xt = x[n1:]

    def rms(v):
        return float(np.sqrt(np.mean(v**2)))

    return Sec31Result(
        params=params,
        t_s=t[n1:],
        x_d=x_d[n1:],
        x=xt,
        x_hat=x_hat[n1:],
        pred_without_im=preds["without"],
        pred_with_im=preds["with"],
        rms_physics_mm=rms(xt - x_hat[n1:]),
        rms_without_im_mm=rms(xt - preds["without"]),
        rms_with_im_mm=rms(xt - preds["with"]),
        resets=resets,
        health=health,
    )


@dataclass(frozen=True)
class Sec31Scan:
    """The study at one set of settings (``base``) over a grid of ridge λ × feature unit.

    ``reduction_pct``, ``rms_without_im_mm``, ``rms_with_im_mm``: (units, lambdas) arrays (%, mm)."""

    base: dict
    ridge_lambdas: tuple
    feature_units: tuple
    rms_physics_mm: float
    rms_without_im_mm: np.ndarray
    rms_with_im_mm: np.ndarray

    @property
    def reduction_pct(self) -> np.ndarray:
        """(units, lambdas): how much the internal model cuts the RMS prediction error (%)."""
        return 100.0 * (1.0 - self.rms_with_im_mm / self.rms_without_im_mm)


def scan_sec31(base: dict, *, ridge_lambdas, feature_units=("mm", "m")) -> Sec31Scan:
    """:func:`run_sec31` with the settings ``base`` (a :class:`Sec31Result`'s ``params``) at every
    ridge λ of ``ridge_lambdas`` in every unit of ``feature_units``: the internal model's effect against
    λ and the unit (issue 19)."""
    lams, units = tuple(float(v) for v in ridge_lambdas), tuple(feature_units)
    if not lams or not units:
        raise TwinError("sec31 scan: expected at least one ridge λ and one feature unit")
    without = np.empty((len(units), len(lams)))
    with_im = np.empty_like(without)
    physics = None
    for i, u in enumerate(units):
        for j, lam in enumerate(lams):
            r = run_sec31(**{**base, "ridge_lambda": lam, "feature_unit": u})
            without[i, j], with_im[i, j], physics = r.rms_without_im_mm, r.rms_with_im_mm, r.rms_physics_mm
    return Sec31Scan(base=dict(base), ridge_lambdas=lams, feature_units=units, rms_physics_mm=physics, rms_without_im_mm=without, rms_with_im_mm=with_im)

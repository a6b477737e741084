"""The twin on recorded runs: its prediction errors, and the disturbance frequencies it should model.

:func:`physics_prediction` is the physics-only model on a log: ``x̂ = Ĝ x_c`` (the log's commands
already carry whatever pre-compensation the machine used, so Ĥ's C is the identity here).
:func:`suggest_internal_model` finds the dominant periodic components of the prediction error
``e = x - x̂`` (Welch spectrum against its median-filtered floor), labelled with their spindle
harmonic when the log has a spindle speed. :func:`evaluate_twin` runs physics-only, hybrid without
and with the internal model on one axis, on-line window by window after a training part.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.errors import TwinError
from workbench.lti import Discrete
from workbench.twin.settings import TWIN


@dataclass(frozen=True)
class SuggestedFrequency:
    """A periodic component of the prediction error: ``omega`` (rad/s), ``f_hz``, how far it stands
    above the spectrum's floor (dB), its amplitude (mm), and its spindle harmonic (or None);
    ``alias``: that harmonic lies above the Nyquist frequency and this is where it shows."""

    omega: float
    f_hz: float
    strength_db: float
    amplitude_mm: float
    harmonic: int | None = None
    alias: bool = False


def physics_prediction(run, axis: str, model: Discrete) -> np.ndarray:
    """``Ĝ x_c`` of ``model`` (Ĝ) on the controller grid, (N,) mm, starting at rest at the first command."""
    from workbench.identify.tffit import filter_from_rest

    if axis not in run.axes:
        raise TwinError(f"{run.source}: no axis {axis!r} (axes: {', '.join(run.axes)})")
    return filter_from_rest(model.num, model.den, run.command_mm[axis])


#: the spindle harmonics whose aliases a suggestion may name (a cutter's tooth passing and its first multiples)
ALIAS_HARMONICS = 12


def suggest_internal_model(run, axis: str, model: Discrete, *, n_max: int = 4, min_strength_db: float = 15.0, f_min_hz: float = 5.0, segment_s: float = 4.0) -> list[SuggestedFrequency]:
    """The dominant periodic components of ``encoder - Ĝ x_c`` on one axis, strongest first.

    The spectrum averages at least 7 Welch segments (``segment_s`` long, or shorter on short logs).
    A peak counts if it stands ``min_strength_db`` above the median-filtered spectrum (±2.5 Hz);
    its amplitude is from the power in ±2 bins. With the log's spindle speed, each peak gets the
    nearest spindle harmonic if within 1 % (or one bin), or else the harmonic above the Nyquist
    frequency whose alias it is (``alias``).
    """
    e = run.encoder_mm[axis] - physics_prediction(run, axis, model)
    return periodic_components(e, run.ts, run.meta.spindle_rpm, n_max=n_max, min_strength_db=min_strength_db, f_min_hz=f_min_hz, segment_s=segment_s, where=str(run.source))


def periodic_components(e, ts: float, spindle_rpm: float | None, *, n_max: int = 4, min_strength_db: float = 15.0, f_min_hz: float = 5.0, segment_s: float = 4.0, where: str = "") -> list[SuggestedFrequency]:
    """:func:`suggest_internal_model` on a prediction error ``e`` (N,) at ``ts`` itself (mm), with the
    spindle speed (rpm, or None/0) that labels the peaks."""
    from scipy.ndimage import median_filter
    from scipy.signal import find_peaks, welch

    from workbench.twin.internal_model import fold_hz

    e = np.asarray(e, dtype=float)
    fs = 1.0 / ts
    nper = int(min(e.size // 4, round(segment_s * fs)))  # at least 7 Welch averages: single-segment peaks are noise
    if nper < 64:
        raise TwinError(f"{where or 'the prediction error'}: {e.size} samples are too few for a spectrum of the prediction error")
    f, pxx = welch(e, fs=fs, nperseg=nper, detrend="linear")
    df = f[1] - f[0]
    width = max(3, int(round(5.0 / df)) | 1)
    floor = median_filter(pxx, size=width, mode="nearest")
    with np.errstate(divide="ignore", invalid="ignore"):
        excess_db = 10 * np.log10(pxx / floor)
    excess_db[(f < f_min_hz) | ~np.isfinite(excess_db)] = -np.inf
    peaks, _ = find_peaks(np.where(np.isfinite(excess_db), excess_db, -1e9), height=min_strength_db, distance=max(1, int(round(1.0 / df))))
    f_sp = spindle_rpm / 60.0 if spindle_rpm else 0.0
    out = []
    for i in sorted(peaks, key=lambda i: -excess_db[i])[:n_max]:
        lo, hi = max(0, i - 2), min(pxx.size, i + 3)
        amp = float(np.sqrt(2 * np.sum(pxx[lo:hi] - floor[lo:hi]).clip(min=0) * df))
        # the peak's frequency by a parabola through the log power around it
        if 0 < i < pxx.size - 1:
            y0, y1, y2 = np.log(pxx[i - 1: i + 2])
            d = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2) if (y0 - 2 * y1 + y2) != 0 else 0.0
        else:
            d = 0.0
        fh = float(f[i] + d * df)
        harm, alias = None, False
        if f_sp > 0:
            k = int(round(fh / f_sp))
            if k >= 1 and abs(fh - k * f_sp) <= max(0.01 * k * f_sp, df):
                harm = k
            else:  # a harmonic above the Nyquist frequency shows at its alias
                for k in range(1, ALIAS_HARMONICS + 1):  # folding multiplies a speed error by k: a tight tolerance
                    if k * f_sp > fs / 2 and abs(fold_hz(k * f_sp, ts) - fh) <= max(1e-3 * k * f_sp, df):
                        harm, alias = k, True
                        break
        out.append(SuggestedFrequency(omega=2 * np.pi * fh, f_hz=fh, strength_db=float(excess_db[i]), amplitude_mm=amp, harmonic=harm, alias=alias))
    return out


@dataclass(frozen=True)
class TwinEvaluation:
    """Prediction errors on one axis of a run (mm RMS over the evaluated part) and what was used."""

    axis: str
    source: str
    scenario: str
    n_train: int
    n_eval: int
    rms_physics_mm: float
    rms_hybrid_mm: float
    rms_hybrid_im_mm: float
    omegas: tuple[float, ...]
    suggested: tuple[SuggestedFrequency, ...]
    settings: dict = field(default_factory=dict)
    resets: int = 0
    physics: str = "Ĝ"
    health: dict = field(default_factory=dict)  # "hybrid" / "im" -> list of Health, one per update
    t_s: np.ndarray | None = None
    err_physics_mm: np.ndarray | None = None
    err_hybrid_mm: np.ndarray | None = None
    err_hybrid_im_mm: np.ndarray | None = None

    def reduction_pct(self, which: str = "im") -> float:
        """Cut of the RMS prediction error against physics only (``"hybrid"``) or by the IM over the hybrid (``"im"``)."""
        if which == "hybrid":
            return 100.0 * (1 - self.rms_hybrid_mm / self.rms_physics_mm)
        return 100.0 * (1 - self.rms_hybrid_im_mm / self.rms_hybrid_mm)


#: the share of a log the twin is fitted on before it runs on-line over the rest
TRAIN_FRACTION = 0.2


def evaluate_twin(run, axis: str, model: Discrete, *, n_w: int = TWIN.n_w, n2: int = TWIN.n2, n3: int = TWIN.n3, ridge_lambda: float = TWIN.ridge_lambda, forgetting: float = TWIN.forgetting,
                  train_fraction: float = TRAIN_FRACTION, omegas=None, feature_unit: str = TWIN.feature_unit) -> TwinEvaluation:  # fmt: skip
    """Physics-only, hybrid, and hybrid with internal model on one axis of ``run``, the physics
    model Ĝ ``model``.

    The models are fitted (ridge) on the first ``train_fraction`` of the log, then run on-line over
    the rest window by window (predict with the weights so far, then learn). ``omegas`` (rad/s): the
    internal model; ``None`` takes :func:`suggest_internal_model`'s frequencies (computed on the
    training part only, so the evaluated part stays unseen).
    """
    from workbench.twin.hybrid import HybridModel, streamed_predictions

    if not 0 < train_fraction < 1:
        raise TwinError(f"train_fraction: expected a fraction in (0, 1), found {train_fraction}")
    x = run.encoder_mm[axis]
    xh = physics_prediction(run, axis, model)
    n1 = int(round(train_fraction * x.size))
    if n1 < 4 * (1 + n2 + 2 * n3) or x.size - n1 < n_w:
        raise TwinError(f"{run.source}: {x.size} samples are too few to train on {train_fraction:.0%} and evaluate the rest (n3 = {n3})")
    suggested: tuple = ()
    if omegas is None:
        from dataclasses import replace

        head = replace(run, command_mm={a: v[:n1] for a, v in run.command_mm.items()}, encoder_mm={a: v[:n1] for a, v in run.encoder_mm.items()})
        suggested = tuple(suggest_internal_model(head, axis, model, segment_s=min(4.0, n1 * run.ts)))
        omegas = [s.omega for s in suggested]
    omegas = tuple(float(w) for w in omegas)
    errs = {}
    health = {}
    resets = 0
    for label, om in (("hybrid", None), ("im", list(omegas) or None)):
        m = HybridModel(n2, n3, ridge_lambda=ridge_lambda, forgetting=forgetting, internal_model_omegas=om, ts=run.ts, feature_unit=feature_unit).fit(xh[:n1], x[:n1])
        errs[label] = x[n1:] - streamed_predictions(m, xh[n1:], x[n1:], n_w)
        resets += len(m.resets_)
        health[label] = list(m.health_)
    e_phys = x[n1:] - xh[n1:]

    def rms(v):
        return float(np.sqrt(np.mean(v**2)))

    return TwinEvaluation(
        axis=axis,
        source=str(run.source),
        scenario=run.meta.scenario,
        n_train=n1,
        n_eval=x.size - n1,
        rms_physics_mm=rms(e_phys),
        rms_hybrid_mm=rms(errs["hybrid"]),
        rms_hybrid_im_mm=rms(errs["im"]),
        omegas=omegas,
        suggested=suggested,
        settings={"n_w": n_w, "n2": n2, "n3": n3, "ridge_lambda": ridge_lambda, "forgetting": forgetting, "feature_unit": feature_unit, "train_fraction": train_fraction},
        resets=resets,
        health=health,
        t_s=run.t_s[n1:],
        err_physics_mm=e_phys,
        err_hybrid_mm=errs["hybrid"],
        err_hybrid_im_mm=errs["im"],
    )

"""Pipeline steps of the twin stage (see ``pipelines/README.md``)."""

from __future__ import annotations

from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param, params_from
from workbench.twin.evaluate import TRAIN_FRACTION
from workbench.twin.sec31 import SEC31, SEC31_TWIN
from workbench.twin.settings import LPFBS, TWIN

#: the twin's settings these steps take: the feed harmonics need the plan's path speed, which the
#: §3.1 study (its disturbance is not a cutting force) and a single axis's log do not have; the
#: friction feature is the closed loop's for now
_TWIN_FIELDS = ["n_w", "n2", "n3", "ridge_lambda", "forgetting", "feature_unit"]


@step(
    produces="prediction_study",
    params={
        **params_from(SEC31, ["trajectory", "travel_mm", "dwell_s", "v_max_mm_s", "a_max_m_s2", "ts", "wn", "zeta", "wn_ratio", "zeta_ratio", "omega_f", "x_f_gain_s"]),
        **params_from(SEC31_TWIN, _TWIN_FIELDS),
        **params_from(SEC31, ["omega_error", "noise_mm"]),
        "seed": Param("int", "seed of the noise", default=0, min=0),
    },
)
def sec31_run(*, trajectory, travel_mm, dwell_s, v_max_mm_s, a_max_m_s2, ts, wn, zeta, wn_ratio, zeta_ratio, omega_f, x_f_gain_s, n_w, n2, n3, ridge_lambda, forgetting, omega_error, noise_mm, seed, feature_unit):
    """One run of the seed's §3.1 study: trained on one cycle, tested on the next, without and with the internal model."""
    from workbench.twin.sec31 import run_sec31

    return run_sec31(
        trajectory_kind=trajectory, travel_mm=travel_mm, dwell_s=dwell_s, v_max_mm_s=v_max_mm_s, a_max_m_s2=a_max_m_s2, ts=ts, wn=wn, zeta=zeta,
        wn_ratio=wn_ratio, zeta_ratio=zeta_ratio, omega_f=omega_f, x_f_gain_s=x_f_gain_s, n_w=n_w, n2=n2, n3=n3, ridge_lambda=ridge_lambda,
        forgetting=forgetting, feature_unit=feature_unit, omega_error=omega_error, noise_mm=noise_mm, seed=seed,
    )  # fmt: skip


@step(
    produces="prediction_scan",
    inputs={"base": Input("prediction_study", "the study whose settings are scanned")},
    params={
        "ridge_lambdas": Param("float[]", "the ridge λ values of the scan", default=(1e-6, 1e-4, 1e-2, 1.0, 1e2, 1e4, 1e6), min=1e-12),
        "feature_units": Param("str[]", "the twin's feature units of the scan", default=("mm", "m"), choices=("mm", "m")),
    },
)
def sec31_scan(base, *, ridge_lambdas, feature_units):
    """The §3.1 study at ``base``'s settings over ridge λ × feature unit: the internal model's effect against both."""
    from workbench.twin.sec31 import scan_sec31

    return scan_sec31(base.params, ridge_lambdas=ridge_lambdas, feature_units=feature_units)


def _physics_model(step_name: str, model, nominal, ts: float):
    """The one physics model Ĝ a step was given (identified or reference), sampled at the log's
    ``ts`` (s), and its label."""
    from workbench.errors import TwinError

    if (model is None) == (nominal is None):
        raise TwinError(f"{step_name}: give exactly one physics model, inputs.model (identified) or inputs.nominal (reference)")
    g = model if model is not None else nominal
    if g.ts != ts:
        raise TwinError(f"the physics model's Ts ({g.ts:g} s) is not the log's ({ts:g} s)")
    return g, f"identified ({model.method}, orders {model.orders[0]},{model.orders[1]})" if model is not None else nominal.label


_PHYSICS_INPUTS = {
    "model": Input("axis_model", "the physics model Ĝ as identified (give this or nominal)", optional=True),
    "nominal": Input("transfer_function", "the physics model Ĝ as a reference model, e.g. Eq. 16 (give this or model)", optional=True),
}


@step(
    produces="twin_evaluation",
    inputs={
        "run": Input("run_log", "a recorded run (commands and encoders of the axis)"),
        **_PHYSICS_INPUTS,
    },
    params={
        "axis": Param("str", "the axis"),
        **params_from(TWIN, _TWIN_FIELDS),
        "train_fraction": Param("float", "part of the log the models are fitted on before running on-line over the rest", default=TRAIN_FRACTION, min=0.01, max=0.9),
        "omegas_hz": Param("float[]", "internal-model frequencies (default: suggested from the training part's prediction error)", unit="Hz", optional=True, min=0.0),
        "spindle_harmonics": Param("int[]", "internal model at these multiples of the log's spindle speed instead", optional=True, min=1),
    },
)
def twin_evaluation(run, model=None, nominal=None, *, axis, n_w, n2, n3, ridge_lambda, forgetting, train_fraction, omegas_hz, spindle_harmonics, feature_unit):
    """The twin's RMS prediction errors on one axis of a run: physics only, hybrid, hybrid with internal model."""
    import numpy as np

    from workbench.errors import TwinError
    from workbench.twin.evaluate import evaluate_twin

    g, label = _physics_model("twin_evaluation", model, nominal, run.ts)
    omegas = None
    if omegas_hz is not None and spindle_harmonics is not None:
        raise TwinError("twin_evaluation: give omegas_hz or spindle_harmonics, not both")
    from workbench.twin.internal_model import fold_hz
    from workbench.twin.internal_model import spindle_harmonics as fold

    if omegas_hz is not None:  # typed in: as the samples see them (an alias where above the Nyquist frequency)
        omegas = [2 * np.pi * fold_hz(f, run.ts) for f in omegas_hz]
    elif spindle_harmonics is not None:
        if not run.meta.spindle_rpm:
            raise TwinError(f"{run.source}: spindle_harmonics: the log has no spindle speed (air cutting?)")
        harmonics, _ = fold(run.meta.spindle_rpm, spindle_harmonics, run.ts)
        omegas = [h.omega for h in harmonics] or None
    from dataclasses import replace

    ev = evaluate_twin(run, axis, g.lti, n_w=n_w, n2=n2, n3=n3, ridge_lambda=ridge_lambda, forgetting=forgetting, feature_unit=feature_unit, train_fraction=train_fraction, omegas=omegas)
    return replace(ev, physics=label)


@step(
    produces="precompensation_check",
    inputs={
        "run": Input("run_log", "a run whose commanded positions serve as the desired path x_d"),
        **_PHYSICS_INPUTS,
    },
    params={
        "axis": Param("str", "the axis"),
        **params_from(LPFBS, ["degree", "knot_spacing", "window"]),
        "preview": Param("int", "horizon solved per window (default: window + impulse-response length)", optional=True, min=1),
        "n_trunc": Param("int", "impulse-response truncation (default: where the tail of Σ|g| falls below 1e-7)", optional=True, min=2),
    },
)
def precompensation_check(run, model=None, nominal=None, *, axis, degree, knot_spacing, window, preview, n_trunc):
    """LPFBS (limited preview) against full-preview FBS on one axis of a run's path."""
    from workbench.errors import TwinError
    from workbench.twin.lpfbs import check_lpfbs

    g, label = _physics_model("precompensation_check", model, nominal, run.ts)
    if axis not in run.axes:
        raise TwinError(f"{run.source}: no axis {axis!r} (axes: {', '.join(run.axes)})")
    return check_lpfbs(run.command_mm[axis], g.lti, axis=axis, physics=label, degree=degree, knot_spacing=knot_spacing, window=window, preview=preview, n_trunc=n_trunc)

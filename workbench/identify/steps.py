"""Pipeline steps of the identification stage (see ``pipelines/README.md``).

``axis_model`` identifies one axis, ``order_scan`` tabulates the fit error against model order,
``nominal_model`` gives the machine file's nominal model (the seed's Eq. 16) to compare with, and
the report section of an identification is ``identification_section`` in
:mod:`workbench.report.identification` (a module of its own, so that editing the report leaves
the cached identifications valid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.identify.settings import IDENTIFY, ORDER_SCAN
from workbench.identify.tffit import DiscreteModel, OrderScan
from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param, params_from


@dataclass(frozen=True)
class AxisOrderScan:
    """The order scan of one axis's FRF: rows of (nb, na, rel_err_rms, rel_err_max, reflected)."""

    axis: str
    band_hz: tuple[float, float]
    scan: OrderScan


@dataclass(frozen=True)
class NominalModel(DiscreteModel):
    """A reference model to compare identified ones with (e.g. the machine file's Eq. 16)."""

    num: np.ndarray
    den: np.ndarray
    ts: float
    axis: str = ""
    label: str = ""
    source: str = ""


@step(
    produces="axis_model",
    inputs={"run": Input("run_log", "the swept-sine test log of the axis (commands, encoders, accelerometer)")},
    params={
        "axis": Param("str", "the axis to identify, e.g. \"x\""),
        **params_from(IDENTIFY),
    },
)
def axis_model(run, *, axis, orders, band_hz, segment_s, overlap, window, min_coherence, weighting, method, clock_drift_ppm, encoder_resolution_mm, max_gap_s, static_gain, progress=None):
    """The identified axis model Ĝ(z) at the controller period (`workbench identify` as a step)."""
    from workbench.identify.axis import identify_axis

    return identify_axis(
        run,
        axis,
        orders=tuple(orders),
        band_hz=tuple(band_hz),
        segment_s=segment_s,
        overlap=overlap,
        window=window,
        min_coherence=min_coherence,
        weighting=weighting,
        method=method,
        clock_drift_ppm=clock_drift_ppm,
        encoder_resolution_mm=encoder_resolution_mm,
        max_gap_s=max_gap_s,
        static_gain=static_gain,
        progress=progress,
    )


@step(
    produces="order_scan",
    inputs={"model": Input("axis_model", "the identified axis (its measured FRF and fit settings are used)")},
    params={
        **params_from(ORDER_SCAN),
        **params_from(IDENTIFY, ["band_hz"], unset=("band_hz",), docs={"band_hz": "default: the model's"}),
    },
)
def order_scan(model, *, max_order, band_hz, progress=None):
    """The FRF-fit error (relative, against H1) for each model order, on one axis."""
    from workbench.identify.tffit import scan_candidates, scan_orders

    if model.frf is None:
        from workbench.errors import IdentificationError

        raise IdentificationError(f"axis {model.axis}: the model holds no measured FRF to scan")
    band = tuple(band_hz) if band_hz is not None else tuple(model.band_hz)
    cand = scan_candidates(max_order)
    if progress:
        progress(f"{len(cand)} fits, orders up to {max_order}")
    scan = scan_orders(
        model.frf,
        cand,
        band_hz=band,
        min_coherence=float(model.settings.get("min_coherence", IDENTIFY.min_coherence)),
        weighting=model.frf_fit.settings["weighting"] if model.frf_fit is not None else model.settings.get("weighting", "coherence"),
        static_gain=model.frf_fit.settings.get("static_gain") if model.frf_fit is not None else None,
    )
    return AxisOrderScan(axis=model.axis, band_hz=(float(band[0]), float(band[1])), scan=scan)


@step(
    produces="transfer_function",
    inputs={
        "machine": Input("file", "a machine file (schema of the reference machine)", default="datasets/machines/reference_machine.toml"),
    },
    params={"axis": Param("str", "the axis, e.g. \"x\"")},
)
def nominal_model(machine, *, axis):
    """The machine file's nominal model of an axis: the seed's Eq. 16 for the reference machine."""
    from workbench.errors import MachineFileError
    from workbench.machine import load_machine

    spec = load_machine(machine)
    if axis not in spec.axes:
        raise MachineFileError(f"{machine}: no axis {axis!r} (axes: {', '.join(spec.axes)})")
    from workbench.provenance import repo_path

    ax = spec.axes[axis]
    return NominalModel(
        num=np.asarray(ax.nominal_num, dtype=float),
        den=np.asarray(ax.nominal_den, dtype=float),
        ts=spec.ts,
        axis=axis,
        label=f"nominal model (Eq. 16), {spec.name}",
        source=repo_path(machine),
    )

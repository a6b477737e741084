"""Pipeline steps for logs other tools wrote (issue 36): ``log_analysis`` makes of one
:class:`~workbench.ingest.foreign.ForeignLog` what applies to it (:mod:`workbench.identify.real_logs`);
its report section is ``real_logs_section`` in :mod:`workbench.report.real_logs`."""

from __future__ import annotations

from dataclasses import dataclass, field

from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param


@dataclass
class LogAnalysis:
    """One foreign log analysed: ``inspection`` (the ``inspect --json`` document), ``spectrum``
    (:class:`~workbench.identify.real_logs.SpectrumAnalysis` or None), ``modal`` (a list of
    :class:`~workbench.identify.real_logs.ModalAnalysis`, empty where none applies), the servo
    trace's positions for the figure (``servo_xy``), and ``skipped``: what did not apply, and why."""

    name: str
    inspection: dict
    spectrum: object = None
    modal: list = field(default_factory=list)
    servo_xy: dict | None = None
    run: object = None  # the servo trace as a RunLog (for its recording)
    skipped: list[str] = field(default_factory=list)


def analyse_log(log, *, band_hz=None, max_peaks: int = 5, n_modes: int | None = None, name: str | None = None) -> LogAnalysis:
    """What applies to the log: its inspection always; the spectrum of a recording with measured
    accelerations and no command, or of a PSD table; the modal fit of an FRF table or an impact test
    (an input force and a measured acceleration); tracking, lag, contour and feed of a servo trace."""
    from pathlib import Path

    from workbench.identify.real_logs import analyse_modal, analyse_spectrum, inspect_doc

    out = LogAnalysis(name=name or Path(log.source).stem, inspection=inspect_doc(log))
    servo = bool(log.position_axes())
    impact = bool(log.by_role("input", "force")) and bool(log.by_role("measurement", "acceleration"))
    if log.kind == "psd" or (log.kind == "timeseries" and not servo and log.by_role("measurement", "acceleration")):
        out.spectrum = analyse_spectrum(log, band_hz=band_hz, max_peaks=max_peaks, with_spectrogram=True, accelerometer=out.inspection.get("accelerometer"))
    else:
        out.skipped.append("spectrum: " + ("an FRF table (its modes below)" if log.kind == "frf" else "a servo trace (tracking below)" if servo else "no measured acceleration"))
    if log.kind == "frf" or impact:
        out.modal = analyse_modal(log, band_hz=band_hz, n_modes=n_modes)
    else:
        out.skipped.append("modal fit: " + ("a servo trace sampled at the controller's trace rate (`workbench modal` fits its command -> actual FRF on demand)" if servo else "no input/output pair"))
    if servo:
        axes = log.position_axes()
        out.servo_xy = {"t_s": log.index - log.index[0], "command_mm": {a: log.position(a, "command") for a in axes}, "actual_mm": {a: log.position(a, "measurement") for a in axes}}
        out.run = log.to_run()
    return out


@step(
    produces="log_analysis",
    inputs={"log": Input("foreign_log", "a table another tool wrote")},
    params={
        "band_hz": Param("float[2]", "the frequency band of the spectrum and the modal fit (default: all of it; for an impact test or an FRF table, where it stands 20 dB above its noise)", unit="Hz", optional=True),
        "max_peaks": Param("int", "resonance peaks per channel at most", default=5, min=1),
        "n_modes": Param("int", "modes of the modal fit (default: chosen from the stabilization diagram)", optional=True, min=1),
        "name": Param("str", "the name of the log in the report and its metrics (default: the file's name without its suffix; a fleet sweep gives every file the same, so that its metrics share columns)", optional=True),
    },
)
def log_analysis(log, *, band_hz, max_peaks, n_modes, name):
    """A foreign log's inspection, and its spectrum and peaks, FRF and modes, or servo tracking, lag, contour and feed (what applies)."""
    return analyse_log(log, band_hz=tuple(band_hz) if band_hz else None, max_peaks=max_peaks, n_modes=n_modes, name=name)

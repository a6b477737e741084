"""What a step accepts: typed parameters (with defaults and units) and typed inputs.

A parameter's ``kind`` is one of::

    int  float  str  bool            a single value
    int[2]  float[2]                 a list of exactly 2 (e.g. orders, a band)
    int[]  float[]  str[]            a list of any length

``float`` accepts integers (``4`` is 4.0); ``int`` does not accept booleans or floats. A
parameter without a default is required unless ``optional=True`` (then omitting it gives
``None``: TOML has no null). ``choices`` lists the allowed values; ``min``/``max`` bound numbers
(inclusive) and every element of a numeric list.

An input names where a value comes from: ``Input("file")`` is a path to a file (relative paths
resolve against the pipeline file's directory), any other kind names the type an earlier step
produces (``Input("run_log")`` takes the name of a step that produces a ``run_log``);
``many=True`` takes a list of such names.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from workbench.settings import Param, SchemaViolation, specs

__all__ = ["TYPES", "Input", "Param", "SchemaViolation", "StepSpec", "params_from"]

#: Types that steps produce and take, with what they are (for the step reference).
TYPES: dict[str, str] = {
    "file": "a path to a file (relative to the pipeline file's directory)",
    "run_log": "a validated run log (`RunLog`: controller and accelerometer streams, metadata)",
    "axis_model": "an identified axis model Ĝ(z) (`AxisModel`: coefficients, measured FRF, fits, metrics)",
    "order_scan": "FRF-fit error against model order on one axis (`AxisOrderScan`)",
    "transfer_function": "a reference transfer function (`NominalModel`: num, den, Ts, label)",
    "prediction_study": "one run of the seed's §3.1 study (`Sec31Result`: test-cycle signals, RMS prediction errors with and without the internal model)",
    "prediction_scan": "the §3.1 study over a grid of ridge λ and feature unit (`Sec31Scan`: RMS prediction errors without and with the internal model)",
    "twin_evaluation": "the twin's prediction errors on one axis of a run log (`TwinEvaluation`: physics-only, hybrid without and with the internal model)",
    "precompensation_check": "LPFBS against full-preview FBS on one axis of a path (`LpfbsCheck`)",
    "feedrate_comparison": "conservative vs physics-based vs DT-based on one toolpath (`Comparison`: runs, metrics, settings)",
    "time_optimal_bound": "the purely kinematic time-optimal traversal of a path (`TimeOptimalBound`: speed along the path, axis accelerations, time)",
    "foreign_log": "a table another tool wrote, read through a profile (`ForeignLog`: channels in internal units, kept columns, measured sampling, the profile, the file's sha256)",
    "log_analysis": "what the workbench makes of one foreign log (`LogAnalysis`: its inspection, spectrum and peaks, FRF and modes, servo tracking)",
    "section": "a report section (`Section`: text, tables, figures, metrics, files)",
}


@dataclass(frozen=True)
class Input:
    """A step input: ``kind`` is ``"file"`` or a type an earlier step produces (see :data:`TYPES`)."""

    kind: str
    doc: str
    many: bool = False
    optional: bool = False
    #: for ``"file"`` inputs: a default path relative to the workbench's repository (e.g. the reference machine)
    default: str | None = None

    def __post_init__(self):
        if self.kind not in TYPES:
            raise TypeError(f"input kind {self.kind!r}: expected one of {', '.join(TYPES)}")

    @property
    def required(self) -> bool:
        return not self.optional and self.default is None

    def expected(self) -> str:
        if self.kind == "file":
            return "a list of file paths" if self.many else "a file path"
        return f"a list of names of steps that produce {self.kind}" if self.many else f"the name of a step that produces {self.kind}"


@dataclass(frozen=True)
class StepSpec:
    """A registered step: its function, what it produces, its inputs and parameters."""

    name: str
    func: Any
    produces: str
    doc: str
    inputs: dict[str, Input] = field(default_factory=dict)
    params: dict[str, Param] = field(default_factory=dict)
    takes_progress: bool = False


def params_from(settings, names=None, *, doc_prefix: str = "", docs: dict | None = None, unset=()) -> dict[str, Param]:
    """Pipeline parameters generated from a settings class or instance (:mod:`workbench.settings`):
    each field's kind, default (an instance's value), unit, range and help, so that a step declares
    none of them again. ``names``: the fields to take, in this order (default: all); ``doc_prefix``
    goes before each help text (e.g. ``"twin: "``); ``docs``: help texts of a step's own, by name,
    appended after the setting's; ``unset``: names whose parameter defaults to none (optional: the
    step then takes a value of its own, which its ``docs`` entry says)."""
    all_specs = specs(settings)
    out = {}
    for name in names if names is not None else all_specs:
        s = all_specs[name]  # the setting's own Param: the one schema type
        default = None if name in unset else (list(s.default) if isinstance(s.default, tuple) else s.default)
        doc = doc_prefix + s.doc + (f" ({docs[name]})" if docs and name in docs else "")
        out[name] = replace(s, doc=doc, default=default, optional=s.optional or name in unset)
    return out

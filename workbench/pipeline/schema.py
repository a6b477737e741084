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

import math
import re
from dataclasses import dataclass, field
from typing import Any

_KIND = re.compile(r"^(int|float|str|bool)(\[(\d*)\])?$")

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


class SchemaViolation(ValueError):
    """A value breaks a parameter's schema; the message says what was expected and found (no place)."""


def _describe(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    return repr(value)


@dataclass(frozen=True)
class Param:
    """A step parameter: kind (see the module doc), default, unit, doc and bounds."""

    kind: str
    doc: str
    default: Any = None
    unit: str = ""
    optional: bool = False
    choices: tuple = ()
    min: float | None = None
    max: float | None = None
    finite: bool = True  # False: a float may be inf (e.g. "no contour limit")

    def __post_init__(self):
        if not _KIND.match(self.kind):
            raise TypeError(f"parameter kind {self.kind!r}: expected int, float, str, bool, with [] or [N]")
        if self.default is not None:
            self.check(self.default)  # a bad default is a bug in the step's declaration

    @property
    def required(self) -> bool:
        return self.default is None and not self.optional

    @property
    def base(self) -> str:
        return _KIND.match(self.kind).group(1)

    @property
    def length(self) -> int | None:
        """``None`` for a single value, ``-1`` for a list of any length, N for ``[N]``."""
        m = _KIND.match(self.kind)
        if not m.group(2):
            return None
        return int(m.group(3)) if m.group(3) else -1

    def expected(self) -> str:
        names = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false"}
        plural = {"int": "integers", "float": "numbers", "str": "strings", "bool": "booleans"}
        n = self.length
        what = names[self.base] if n is None else (f"a list of {n} {plural[self.base]}" if n > 0 else f"a list of {plural[self.base]}")
        if self.unit:
            what += f" ({self.unit})"
        return what

    def _scalar(self, v: Any) -> Any:
        b = self.base
        ok = (
            (b == "bool" and isinstance(v, bool))
            or (b == "int" and isinstance(v, int) and not isinstance(v, bool))
            or (b == "float" and isinstance(v, (int, float)) and not isinstance(v, bool))
            or (b == "str" and isinstance(v, str))
        )
        if not ok:
            raise SchemaViolation(f"expected {self.expected()}, found {_describe(v)}")
        if b == "float":
            v = float(v)
            if math.isnan(v) or (self.finite and not math.isfinite(v)):
                raise SchemaViolation(f"expected a finite number, found {v}")
        if b in ("int", "float"):
            if self.min is not None and v < self.min:
                raise SchemaViolation(f"expected {self.expected()} >= {self.min:g}, found {v if isinstance(v, int) else format(v, 'g')}")
            if self.max is not None and v > self.max:
                raise SchemaViolation(f"expected {self.expected()} <= {self.max:g}, found {v if isinstance(v, int) else format(v, 'g')}")
        if self.choices and v not in self.choices:
            raise SchemaViolation(f"expected one of {', '.join(map(str, self.choices))}; found {_describe(v)}")
        return v

    def check(self, value: Any) -> Any:
        """The value as the step receives it (floats as float, lists as tuples), or :class:`SchemaViolation`."""
        n = self.length
        if n is None:
            return self._scalar(value)
        if not isinstance(value, list | tuple):
            raise SchemaViolation(f"expected {self.expected()}, found {_describe(value)}")
        if n > 0 and len(value) != n:
            raise SchemaViolation(f"expected {self.expected()}, found {_describe(list(value))}")
        out = []
        for v in value:
            try:
                out.append(self._scalar(v))
            except SchemaViolation:
                raise SchemaViolation(f"expected {self.expected()}, found {_describe(list(value))}") from None
        return tuple(out)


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
    from workbench.settings import specs

    all_specs = specs(settings)
    out = {}
    for name in names if names is not None else all_specs:
        s = all_specs[name]
        default = None if name in unset else (list(s.default) if isinstance(s.default, tuple) else s.default)
        doc = doc_prefix + s.doc + (f" ({docs[name]})" if docs and name in docs else "")
        out[name] = Param(s.kind, doc, default=default, unit=s.unit, optional=s.optional or name in unset, choices=s.choices, min=s.min, max=s.max, finite=s.finite)
    return out

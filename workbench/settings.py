"""Settings declared once (issue 22): each stage's settings as a frozen dataclass whose fields carry
their default, unit, range and help.

A stage declares its settings in its own ``settings`` module::

    @settings
    class TwinSettings:
        n2: int = setting(2, "past steps of x̂ in the features", min=0, max=1000)

and everything else reads them from there: library functions take their defaults from an instance
(``TWIN = TwinSettings()``; ``def f(*, n2: int = TWIN.n2)``) and check a value with :func:`check`;
pipeline steps generate their parameters with :func:`workbench.pipeline.schema.params_from`;
the command line generates its flags with ``workbench.cli.common.add_setting_flags``. So a setting's
default and range are written once in the package (``tests/test_settings.py`` says so).

One schema type, :class:`Param`, describes a setting and a step parameter alike, and one check,
:meth:`Param.check`, judges a value for the library (:func:`check`, :func:`check_all`), a pipeline
file and a CLI flag: the same kinds, ranges and words everywhere.

This module is in the base layer: it imports nothing of the package but its errors.
"""

from __future__ import annotations

import copy
import math
import re
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from typing import Any

from workbench.errors import WorkbenchError

_KIND = re.compile(r"^(int|float|str|bool)(\[(\d*)\])?$")

#: every settings class, in the order their modules were imported
REGISTRY: list[type] = []


class SettingError(WorkbenchError):
    """A setting's value is outside its declared range or choices."""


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
    """One setting or step parameter, the one schema type: its kind (``int``, ``float``, ``str``,
    ``bool``, with ``[]`` or ``[N]`` for lists), help, default, unit, range and choices; ``optional``:
    None is allowed (and means what the help says); ``finite``: False lets a float be inf; ``name``:
    the setting's name (a step's parameters are named by their table)."""

    kind: str
    doc: str
    default: Any = None
    unit: str = ""
    optional: bool = False
    choices: tuple = ()
    min: float | None = None
    max: float | None = None
    finite: bool = True  # False: a float may be inf (e.g. "no contour limit")
    name: str = ""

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


def _kind(default) -> str:
    for t, k in ((bool, "bool"), (int, "int"), (float, "float"), (str, "str")):
        if isinstance(default, t):
            return k
    raise TypeError(f"setting default {default!r}: give its kind (int, float, str, bool, with [] or [N])")


def setting(default, doc: str, *, unit: str = "", min: float | None = None, max: float | None = None, choices=(), kind: str | None = None, optional: bool = False, finite: bool = True):
    """A settings field: ``default`` and its description (see :class:`Param`)."""
    if kind is None and default is None:
        raise TypeError("a setting whose default is None needs its kind")
    meta = {"kind": kind or _kind(default), "doc": doc, "unit": unit, "min": min, "max": max, "choices": tuple(choices), "optional": optional or default is None, "finite": finite}
    return field(default=default, metadata={"setting": meta})


def settings(cls):
    """Make ``cls`` a frozen settings dataclass (every field made by :func:`setting`), registered and
    with its defaults checked against their own ranges."""
    dc = dataclass(frozen=True)(cls)
    for f in fields(dc):
        if "setting" not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name}: declare it with setting(...)")
        if f.default is MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: a setting needs a default")
    REGISTRY.append(dc)
    inst = dc()
    for name in specs(dc):
        check(inst, name, getattr(inst, name))
    return dc


_CLASS_SPECS: dict[type, dict[str, Param]] = {}


def _class_specs(cls: type) -> dict[str, Param]:
    """Name -> :class:`Param` of a settings class, made once (a default outside its own range is a
    :class:`SettingError` naming the class and the field)."""
    if cls not in _CLASS_SPECS:
        out = {}
        for f in fields(cls):
            meta = f.metadata["setting"]
            try:
                out[f.name] = Param(meta["kind"], meta["doc"], default=f.default, unit=meta["unit"], optional=meta["optional"], choices=meta["choices"], min=meta["min"], max=meta["max"], finite=meta["finite"], name=f.name)
            except SchemaViolation as exc:
                raise SettingError(f"{cls.__name__}.{f.name}: {exc}") from None
        _CLASS_SPECS[cls] = out
    return _CLASS_SPECS[cls]


def specs(obj) -> dict[str, Param]:
    """Name -> :class:`Param` of a settings class or instance (an instance's values as the defaults)."""
    if not is_dataclass(obj):
        raise TypeError(f"expected a settings class or instance, found {obj!r}")
    cls = obj if isinstance(obj, type) else type(obj)
    out = dict(_class_specs(cls))
    if obj is not cls:
        for name, spec in out.items():
            value = getattr(obj, name)
            if value is not spec.default:  # an instance's value, which check() judges: not a declaration to refuse here
                spec = copy.copy(spec)
                object.__setattr__(spec, "default", value)
                out[name] = spec
    return out


def check_all(obj, *, error: type[Exception] = SettingError):
    """``obj`` (a settings instance) if every field is within its declared range and choices, else
    ``error`` for the first that is not (an instance made by :func:`dataclasses.replace` is not checked
    when it is made: a function that takes settings whole checks them with this)."""
    for name in specs(obj):
        check(obj, name, getattr(obj, name), error=error)
    return obj


def check(obj, name: str, value, *, error: type[Exception] = SettingError):
    """``value`` as the setting takes it (floats as float, lists as tuples) if it is of setting
    ``name``'s kind and within its declared range and choices (of the settings class or instance
    ``obj``), else ``error`` with a one-line message (``name: expected ..., found ...``): the one
    check, :meth:`Param.check`, that step parameters and CLI flags go through too."""
    s = specs(obj)[name]
    if value is None:
        if s.optional:
            return value
        raise error(f"{name}: expected a value, found none")
    try:
        return s.check(value)
    except SchemaViolation as exc:
        raise error(f"{name}: {exc}") from None

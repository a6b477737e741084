"""Settings declared once (issue 22): each stage's settings as a frozen dataclass whose fields carry
their default, unit, range and help.

A stage declares its settings in its own ``settings`` module::

    @settings
    class TwinSettings:
        n2: int = setting(2, "past steps of x̂ in the features", min=0, max=1000)

and everything else reads them from there: library functions take their defaults from an instance
(``TWIN = TwinSettings()``; ``def f(*, n2: int = TWIN.n2)``) and check a value with :func:`check`;
pipeline steps generate their ``Param`` specs with :func:`workbench.pipeline.schema.params_from`;
the command line generates its flags with ``workbench.cli.add_setting_flags``. So a setting's
default and range are written once in the package (``tests/test_settings.py`` says so).

This module is in the base layer: it imports nothing of the package but its errors.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields, is_dataclass

from workbench.errors import WorkbenchError

#: every settings class, in the order their modules were imported
REGISTRY: list[type] = []


class SettingError(WorkbenchError):
    """A setting's value is outside its declared range or choices."""


@dataclass(frozen=True)
class Spec:
    """One setting: its name, kind (``int``, ``float``, ``str``, ``bool``, with ``[]`` or ``[N]`` for
    lists), default, help, unit and range; ``optional``: None is allowed (and means what the help says);
    ``finite``: False lets a float be inf."""

    name: str
    kind: str
    default: object
    doc: str
    unit: str = ""
    min: float | None = None
    max: float | None = None
    choices: tuple = ()
    optional: bool = False
    finite: bool = True


def _kind(default) -> str:
    for t, k in ((bool, "bool"), (int, "int"), (float, "float"), (str, "str")):
        if isinstance(default, t):
            return k
    raise TypeError(f"setting default {default!r}: give its kind (int, float, str, bool, with [] or [N])")


def setting(default, doc: str, *, unit: str = "", min: float | None = None, max: float | None = None, choices=(), kind: str | None = None, optional: bool = False, finite: bool = True):
    """A settings field: ``default`` and its description (see :class:`Spec`)."""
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


def specs(obj) -> dict[str, Spec]:
    """Name -> :class:`Spec` of a settings class or instance (an instance's values as the defaults)."""
    if not is_dataclass(obj):
        raise TypeError(f"expected a settings class or instance, found {obj!r}")
    out = {}
    for f in fields(obj):
        meta = f.metadata["setting"]
        default = f.default if isinstance(obj, type) else getattr(obj, f.name)
        out[f.name] = Spec(name=f.name, default=default, **meta)
    return out


def check_all(obj, *, error: type[Exception] = SettingError):
    """``obj`` (a settings instance) if every field is within its declared range and choices, else
    ``error`` for the first that is not (an instance made by :func:`dataclasses.replace` is not checked
    when it is made: a function that takes settings whole checks them with this)."""
    for name in specs(obj):
        check(obj, name, getattr(obj, name), error=error)
    return obj


def check(obj, name: str, value, *, error: type[Exception] = SettingError):
    """``value`` if it is within setting ``name``'s declared range and choices (of the settings class
    or instance ``obj``), else ``error`` with a one-line message (``name: expected ..., found ...``)."""
    s = specs(obj)[name]
    if value is None:
        if s.optional:
            return value
        raise error(f"{name}: expected a value, found none")
    items = value if s.kind.endswith("]") else (value,)
    for v in items:
        if s.choices and v not in s.choices:
            raise error(f"{name}: expected one of {', '.join(map(str, s.choices))}, found {v!r}")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if isinstance(v, float) and (math.isnan(v) or (s.finite and math.isinf(v))):
                raise error(f"{name}: expected a finite number, found {v}")
            if s.min is not None and v < s.min:
                raise error(f"{name}: expected >= {s.min:g}, found {v:g}")
            if s.max is not None and v > s.max:
                raise error(f"{name}: expected <= {s.max:g}, found {v:g}")
    return value

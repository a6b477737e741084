"""Logs that other tools wrote: **profiles** that map a foreign table to the run schema, and the reader.

A profile is a small TOML file (the format: ``docs/profiles.md``; the built-in ones:
``workbench/ingest/profiles/*.toml``) that states

- the text conventions: delimiter, comment sign, header (a row of names, a commented first line,
  or none with the names given);
- how to recognize the file from its content (``[detect]``), so that no ``--profile`` is needed
  where that is unambiguous;
- the index: a time column (and its unit), a fixed sample period when there is none, or the
  frequency column of a spectrum or FRF table;
- channels: a column, or a pattern whose group ``axis`` names the axis, mapped to a channel name,
  a quantity kind, the declared unit and scale, and a role (``command``, ``measurement``,
  ``input``, ``programmed``, ``spectrum``, ``frf``).

Rules the reader holds to:

- The file is read once, with pyarrow's CSV reader; the mapping happens afterwards on the columns
  (no second pass), and the file's sha256 is of the very bytes parsed.
- Columns that no channel maps are kept (:attr:`ForeignLog.kept`), numbers and text alike.
- Sampling is measured (mean rate, median period, RMS jitter, gaps), never assumed; a period that
  a profile declares (no time column) is reported as declared.
- The source file is never written to.
- Bad input is one :class:`~workbench.errors.LogError` line naming the file, the column and the
  row: a column the profile names that is missing, text where a number is mapped, empty cells,
  NaN, time going backwards, a file cut mid-line, two profiles that both match.

Internal units: mm, s, mm/s, m/s², N, rpm (as the run schema), and SI for what the run schema
does not have (FRFs in m/N, m/s/N, m/s²/N; PSDs of acceleration in (m/s²)²/Hz).
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from workbench.errors import LogDataError, LogFormatError, LogSchemaError

PROFILE_DIR = Path(__file__).resolve().parent / "profiles"
WHITESPACE = "whitespace"  # format.delimiter: fields separated by tabs or runs of spaces (DAQ exports)
BOM = b"\xef\xbb\xbf"  # a UTF-8 byte-order mark some Windows tools write first: skipped
KINDS_OF_LOG = ("timeseries", "psd", "frf")
ROLES = ("command", "measurement", "input", "programmed", "spectrum", "frf", "other")
PARTS = ("real", "imag", "magnitude", "phase")
FOREIGN_METADATA = "feedrate_twin.foreign"  # Parquet schema-metadata key of a converted foreign log

#: quantity kind -> (internal unit, {declared unit: factor to the internal unit})
QUANTITIES: dict[str, tuple[str, dict[str, float]]] = {
    "time": ("s", {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9, "min": 60.0}),
    "frequency": ("Hz", {"Hz": 1.0, "hz": 1.0, "kHz": 1e3, "rad/s": 1.0 / (2.0 * math.pi)}),
    "length": ("mm", {"mm": 1.0, "um": 1e-3, "µm": 1e-3, "m": 1e3, "in": 25.4}),
    "velocity": ("mm/s", {"mm/s": 1.0, "mm/min": 1.0 / 60.0, "m/s": 1e3, "m/min": 1e3 / 60.0, "in/s": 25.4, "in/min": 25.4 / 60.0}),
    "acceleration": ("m/s^2", {"m/s^2": 1.0, "m/s2": 1.0, "mm/s^2": 1e-3, "mm/s2": 1e-3, "g": 9.80665}),
    "force": ("N", {"N": 1.0, "kN": 1e3, "lbf": 4.4482216152605}),
    "rotation": ("rpm", {"rpm": 1.0, "Hz": 60.0, "rad/s": 60.0 / (2.0 * math.pi)}),
    "current": ("A", {"A": 1.0, "mA": 1e-3}),
    "voltage": ("V", {"V": 1.0, "mV": 1e-3}),
    "power": ("W", {"W": 1.0, "kW": 1e3}),
    "psd_acceleration": ("(m/s^2)^2/Hz", {"(m/s^2)^2/Hz": 1.0, "(mm/s^2)^2/Hz": 1e-6, "g^2/Hz": 9.80665**2}),
    "receptance": ("m/N", {"m/N": 1.0, "mm/N": 1e-3, "um/N": 1e-6, "µm/N": 1e-6}),
    "mobility": ("m/s/N", {"m/s/N": 1.0, "mm/s/N": 1e-3}),
    "accelerance": ("m/s^2/N", {"m/s^2/N": 1.0, "g/N": 9.80665, "mm/s^2/N": 1e-3}),
    "phase": ("rad", {"rad": 1.0, "deg": math.pi / 180.0}),
    "dimensionless": ("1", {"1": 1.0, "": 1.0, "%": 0.01}),
}


def quantity_factor(kind: str, unit: str, *, where: str) -> float:
    """Factor from ``unit`` to the internal unit of quantity ``kind``; a one-line error otherwise."""
    if kind not in QUANTITIES:
        raise LogSchemaError(f"{where}: unknown quantity kind {kind!r}; expected one of {', '.join(QUANTITIES)}")
    table = QUANTITIES[kind][1]
    u = str(unit).strip()
    if u in table:
        return table[u]
    for other, (_, t) in QUANTITIES.items():
        if u in t and other != kind:
            raise LogSchemaError(f"{where}: unit {unit!r} is a unit of {other}, not of {kind} ({', '.join(table)})")
    raise LogSchemaError(f"{where}: unknown unit {unit!r} for {kind}; expected one of {', '.join(u for u in table if u)}")


# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ChannelRule:
    """One ``[[channel]]`` of a profile: which column(s) it takes and what they become."""

    name: str  # the channel's name in the log; ``{axis}`` is replaced by the axis
    kind: str  # a key of QUANTITIES
    unit: str  # as declared in the file
    column: str | None = None  # an exact column name ...
    pattern: str | None = None  # ... or a regular expression (full match; group ``axis``)
    scale: float = 1.0  # applied before the unit (e.g. counts per mm: 1/1000 with unit "mm")
    axis: str | None = None  # the axis, when neither the pattern nor the name says it
    role: str = "measurement"
    part: str | None = None  # FRF tables: real, imag, magnitude or phase
    phase_unit: str = "deg"  # for part = "phase"
    required: bool = True


@dataclass(frozen=True)
class Detect:
    """How a profile recognizes a file from its content (every given test must hold)."""

    first_line: str | None = None  # a regular expression searched in the first line
    columns: tuple[str, ...] = ()  # regular expressions; each must fully match some column name
    numeric_columns: int | None = None  # headerless: exactly this many numeric fields per row
    uniform_first_column: bool = False  # the first column is a uniform increasing grid
    step_min: float | None = None  # ... stepping by at least this
    step_max: float | None = None  # ... by less than this

    def empty(self) -> bool:
        return self == Detect()


@dataclass(frozen=True)
class Profile:
    """A mapping from a foreign table to the run schema (see the module doc and ``docs/profiles.md``)."""

    name: str
    kind: str  # timeseries | psd | frf
    channels: tuple[ChannelRule, ...]
    description: str = ""
    delimiter: str = ","
    comment: str | None = "#"
    header: str = "row"  # row | commented | none
    names: tuple[str, ...] = ()
    index_column: str | None = None  # the time (timeseries) or frequency (psd, frf) column ...
    index_pattern: str | None = None  # ... or a regular expression matching exactly one column name
    index_unit: str = "s"
    period_s: float | None = None  # timeseries without a time column
    scenario: str = "air"
    detect: Detect = field(default_factory=Detect)
    origin: str = "built-in"  # "built-in" or the profile file's path
    text: str = ""  # the TOML source (recorded with every conversion)

    @property
    def sha256(self) -> str:
        import hashlib

        return hashlib.sha256(self.text.encode()).hexdigest()


_TOP_KEYS = {"profile", "format", "detect", "time", "frequency", "channel"}
_KEYS = {
    "profile": {"name", "description", "kind", "scenario"},
    "format": {"delimiter", "comment", "header", "names"},
    "detect": {"first_line", "columns", "numeric_columns", "uniform_first_column", "step_min", "step_max"},
    "time": {"column", "pattern", "unit", "period_s"},
    "frequency": {"column", "pattern", "unit"},
    "channel": {"name", "kind", "unit", "column", "pattern", "scale", "axis", "role", "part", "phase_unit", "required"},
}


def parse_profile(text: str, *, origin: str) -> Profile:
    """A :class:`Profile` from TOML text; every key checked (one line naming ``origin`` and the key)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise LogSchemaError(f"{origin}: not a readable profile ({exc})") from None
    where = f"profile {origin}"

    def table(key: str, required: bool = False) -> dict:
        v = doc.get(key, None)
        if v is None:
            if required:
                raise LogSchemaError(f"{where}: missing table [{key}]")
            return {}
        if not isinstance(v, dict):
            raise LogSchemaError(f"{where}: [{key}] must be a table")
        unknown = set(v) - _KEYS[key]
        if unknown:
            raise LogSchemaError(f"{where}: [{key}] unknown key {sorted(unknown)[0]!r} (expected {', '.join(sorted(_KEYS[key]))})")
        return v

    unknown = set(doc) - _TOP_KEYS
    if unknown:
        raise LogSchemaError(f"{where}: unknown table {sorted(unknown)[0]!r} (expected {', '.join(sorted(_TOP_KEYS))})")

    def typed(d: dict, key: str, types, what: str, default=None):
        v = d.get(key, default)
        if v is not None and not isinstance(v, types) or isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
            raise LogSchemaError(f"{where}: {what}.{key}: expected {getattr(types, '__name__', None) or ' or '.join(t.__name__ for t in types)}, found {v!r}")
        return v

    head = table("profile", required=True)
    name = typed(head, "name", str, "profile")
    if not name or not re.fullmatch(r"[A-Za-z][A-Za-z0-9_.-]*", name):
        raise LogSchemaError(f"{where}: profile.name: expected a name of letters, digits, _ . - (found {name!r})")
    kind = typed(head, "kind", str, "profile", "timeseries")
    if kind not in KINDS_OF_LOG:
        raise LogSchemaError(f"{where}: profile.kind: expected one of {', '.join(KINDS_OF_LOG)}, found {kind!r}")
    scenario = typed(head, "scenario", str, "profile", "air")
    if scenario not in ("air", "machining"):
        raise LogSchemaError(f"{where}: profile.scenario: expected air or machining, found {scenario!r}")
    fmt = table("format")
    delimiter = typed(fmt, "delimiter", str, "format", ",")
    if len(delimiter) != 1 and delimiter != WHITESPACE:
        raise LogSchemaError(f"{where}: format.delimiter: expected one character (e.g. ',' or '\\t') or \"{WHITESPACE}\" (tabs or runs of spaces), found {delimiter!r}")
    comment = typed(fmt, "comment", str, "format", "#") or None
    header = typed(fmt, "header", str, "format", "row")
    if header not in ("row", "commented", "none"):
        raise LogSchemaError(f"{where}: format.header: expected row, commented or none, found {header!r}")
    names = tuple(typed(fmt, "names", list, "format", []))
    if header == "none" and not names:
        raise LogSchemaError(f"{where}: format.header = 'none' needs format.names (the column names, in order)")
    det = table("detect")
    cols = tuple(typed(det, "columns", list, "detect", []))
    for c in cols:
        _regex(c, f"{where}: detect.columns")
    if det.get("first_line") is not None:
        _regex(typed(det, "first_line", str, "detect"), f"{where}: detect.first_line")
    detect = Detect(
        first_line=det.get("first_line"),
        columns=cols,
        numeric_columns=typed(det, "numeric_columns", int, "detect"),
        uniform_first_column=bool(typed(det, "uniform_first_column", bool, "detect", False)),
        step_min=_opt_float(typed(det, "step_min", (int, float), "detect")),
        step_max=_opt_float(typed(det, "step_max", (int, float), "detect")),
    )
    index_key = "time" if kind == "timeseries" else "frequency"
    other = "frequency" if kind == "timeseries" else "time"
    if other in doc:
        raise LogSchemaError(f"{where}: a {kind} profile has a [{index_key}] table, not [{other}]")
    idx = table(index_key, required=True)
    index_column = typed(idx, "column", str, index_key)
    index_pattern = typed(idx, "pattern", str, index_key)
    if index_pattern is not None:
        _regex(index_pattern, f"{where}: {index_key}.pattern")
        if index_column is not None:
            raise LogSchemaError(f"{where}: [{index_key}] gives both a column and a pattern: keep one")
    period = _opt_float(typed(idx, "period_s", (int, float), index_key))
    if index_column is None and index_pattern is None and period is None:
        raise LogSchemaError(f"{where}: [{index_key}] needs a column" + (" or period_s (a fixed sample period when the file has no time column)" if kind == "timeseries" else ""))
    if (index_column is not None or index_pattern is not None) and period is not None:
        raise LogSchemaError(f"{where}: [time] gives both a column and period_s: keep one")
    if period is not None and not (period > 0 and math.isfinite(period)):
        raise LogSchemaError(f"{where}: time.period_s: expected a positive period in seconds, found {period!r}")
    index_unit = typed(idx, "unit", str, index_key, "s" if kind == "timeseries" else "Hz")
    quantity_factor("time" if kind == "timeseries" else "frequency", index_unit, where=f"{where}: [{index_key}]")
    rules = []
    raw = doc.get("channel", [])
    if not isinstance(raw, list) or not raw:
        raise LogSchemaError(f"{where}: no [[channel]]: a profile maps at least one column")
    for i, ch in enumerate(raw):
        rules.append(_channel_rule(ch, i, where=where, kind=kind, typed=typed))
    return Profile(
        name=name, kind=kind, channels=tuple(rules), description=typed(head, "description", str, "profile", ""), delimiter=delimiter,
        comment=comment, header=header, names=names, index_column=index_column, index_pattern=index_pattern, index_unit=index_unit, period_s=period,
        scenario=scenario, detect=detect, origin=origin, text=text,
    )  # fmt: skip


def _channel_rule(ch, i: int, *, where: str, kind: str, typed) -> ChannelRule:
    """Profile channel ``i`` (its ``[[channel]]`` table ``ch``) checked key by key, as a
    :class:`ChannelRule`; ``typed``: :func:`parse_profile`'s typed lookup, ``kind``: the profile's."""
    if not isinstance(ch, dict):
        raise LogSchemaError(f"{where}: channel {i + 1}: expected a table")
    unknown = set(ch) - _KEYS["channel"]
    if unknown:
        raise LogSchemaError(f"{where}: channel {i + 1}: unknown key {sorted(unknown)[0]!r} (expected {', '.join(sorted(_KEYS['channel']))})")
    what = f"channel {i + 1}"
    for k in ("name", "kind", "unit"):
        if not isinstance(ch.get(k), str):
            raise LogSchemaError(f"{where}: {what}: missing {k} (a string)")
    column, pattern = typed(ch, "column", str, what), typed(ch, "pattern", str, what)
    if (column is None) == (pattern is None):
        raise LogSchemaError(f"{where}: {what} ({ch['name']}): give exactly one of column or pattern")
    if pattern is not None:
        _regex(pattern, f"{where}: {what}.pattern")
    role = typed(ch, "role", str, what, "measurement")
    if role not in ROLES:
        raise LogSchemaError(f"{where}: {what}.role: expected one of {', '.join(ROLES)}, found {role!r}")
    part = typed(ch, "part", str, what)
    if part is not None and part not in PARTS:
        raise LogSchemaError(f"{where}: {what}.part: expected one of {', '.join(PARTS)}, found {part!r}")
    if (kind == "frf") != (part is not None):
        raise LogSchemaError(f"{where}: {what}.part: " + ("an FRF table's channels say which part they are (real, imag, magnitude, phase)" if kind == "frf" else "only FRF tables have parts"))
    scale = typed(ch, "scale", (int, float), what, 1.0)
    if not (math.isfinite(scale) and scale != 0):
        raise LogSchemaError(f"{where}: {what}.scale: expected a finite non-zero number, found {scale!r}")
    rule = ChannelRule(
        name=ch["name"], kind=ch["kind"], unit=ch["unit"], column=column, pattern=pattern, scale=float(scale),
        axis=typed(ch, "axis", str, what), role=role, part=part, phase_unit=typed(ch, "phase_unit", str, what, "deg"),
        required=bool(typed(ch, "required", bool, what, True)),
    )  # fmt: skip
    if part != "phase":
        quantity_factor(rule.kind, rule.unit, where=f"{where}: {what} ({rule.name})")
    else:
        quantity_factor("phase", rule.phase_unit, where=f"{where}: {what} ({rule.name})")
    if "{axis}" in rule.name and rule.axis is None and (pattern is None or "(?P<axis>" not in pattern):
        raise LogSchemaError(f"{where}: {what}: name {rule.name!r} has {{axis}} but neither axis nor a pattern group (?P<axis>...) gives one")
    return rule


def _regex(text: str, where: str) -> None:
    try:
        re.compile(text)
    except re.error as exc:
        raise LogSchemaError(f"{where}: {text!r} is not a regular expression ({exc})") from None


def _opt_float(v) -> float | None:
    return None if v is None else float(v)


def builtin_profiles() -> dict[str, Profile]:
    """The profiles shipped with the workbench, by name (``workbench/ingest/profiles/*.toml``)."""
    out = {}
    for p in sorted(PROFILE_DIR.glob("*.toml")):
        prof = parse_profile(p.read_text(encoding="utf-8"), origin=f"built-in {p.stem}")
        out[prof.name] = prof
    return out


def load_profile(spec: str | os.PathLike | Profile) -> Profile:
    """A profile by built-in name, or from a TOML file (a path, or anything ending in ``.toml``)."""
    if isinstance(spec, Profile):
        return spec
    text = str(spec)
    builtins = builtin_profiles()
    if text in builtins:
        return builtins[text]
    path = Path(text)
    if path.suffix.lower() == ".toml" or path.exists():
        if not path.is_file():
            raise LogSchemaError(f"{path}: no such profile file")
        try:
            body = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise LogSchemaError(f"{path}: not a text (TOML) profile file") from None
        return parse_profile(body, origin=str(path))
    raise LogSchemaError(f"--profile {text}: no built-in profile of that name (built-in: {', '.join(builtins)}) and no such .toml file")


# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Sampling:
    """What the index column of a time series shows: measured (or, with ``declared``, the profile's period)."""

    samples: int
    t_first_s: float
    t_last_s: float
    rate_hz: float  # mean rate: (samples - 1) / (t_last - t_first)
    period_s: float  # median step
    jitter_rms: float  # RMS of the step deviations from the median outside gaps, relative to the period
    max_step_s: float
    min_step_s: float
    gaps: tuple[tuple[int, float, float], ...]  # (sample after the gap, time before it, its length), steps > 1.5 periods
    declared: bool = False  # the period was declared by the profile (no time column), not measured

    @property
    def duration_s(self) -> float:
        return self.t_last_s - self.t_first_s


def measure_sampling(t_s: np.ndarray, *, declared: bool = False, dt: np.ndarray | None = None) -> Sampling:
    """Rate, jitter and gaps of strictly increasing time stamps (N,) s (see :class:`Sampling`);
    ``dt``: their steps (N-1,), where the caller has them already."""
    n = t_s.size
    dt = np.diff(t_s) if dt is None else dt
    med = float(np.median(dt[:: max(1, dt.size // 200_000)]))
    gap_at = np.flatnonzero(dt > 1.5 * med)
    dev = dt - med
    dev[gap_at] = 0.0
    inside = dt.size - gap_at.size
    jitter = float(np.sqrt(np.dot(dev, dev) / inside) / med) if inside else 0.0
    gaps = tuple((int(i) + 1, float(t_s[i]), float(dt[i])) for i in gap_at[:1000])
    return Sampling(n, float(t_s[0]), float(t_s[-1]), float((n - 1) / (t_s[-1] - t_s[0])), med, jitter, float(dt.max()), float(dt.min()), gaps, declared)


@dataclass
class Channel:
    """One mapped channel: values in the internal unit of its kind."""

    name: str
    values: np.ndarray  # (N,) float64, or complex128 for an FRF
    kind: str
    unit: str  # internal
    declared_unit: str
    columns: tuple[str, ...]  # the source column(s)
    role: str
    axis: str | None = None
    scale: float = 1.0


@dataclass
class ForeignLog:
    """A foreign table read through a profile.

    Attributes
    ----------
    source : the file read; ``sha256`` of its bytes; ``bytes`` its size.
    profile : the :class:`Profile` applied; ``detected`` says how it was chosen.
    kind : ``"timeseries"`` (index ``t_s``, s), ``"psd"`` or ``"frf"`` (index ``f_hz``, Hz).
    index : (N,) the time stamps (s) or frequencies (Hz).
    sampling : :class:`Sampling` of a time series (None for spectra).
    channels : name -> :class:`Channel`, in the profile's order.
    kept : the columns no channel maps, by their name: (N,) float64, or str for text columns.
    warnings : what the reader had to tolerate.
    """

    source: str
    sha256: str
    bytes: int
    profile: Profile
    detected: str
    kind: str
    index: np.ndarray
    sampling: Sampling | None
    channels: dict[str, Channel]
    kept: dict[str, np.ndarray]
    warnings: list[str] = field(default_factory=list)

    @property
    def rows(self) -> int:
        return int(self.index.size)

    def by_role(self, role: str, kind: str | None = None) -> dict[str, Channel]:
        return {n: c for n, c in self.channels.items() if c.role == role and (kind is None or c.kind == kind)}

    def position_axes(self) -> tuple[str, ...]:
        """Axes with both a commanded and a measured position (a servo trace)."""
        cmd = {c.axis for c in self.by_role("command", "length").values()}
        meas = {c.axis for c in self.by_role("measurement", "length").values()}
        return tuple(a for a in _axis_order(cmd & meas))

    def is_run(self) -> bool:
        return self.kind == "timeseries" and bool(self.position_axes())

    def position(self, axis: str, role: str) -> np.ndarray:
        for c in self.by_role(role, "length").values():
            if c.axis == axis:
                return c.values
        raise LogSchemaError(f"{self.source}: no {role} position of axis {axis}")

    def to_run(self):
        """The servo trace as a :class:`~workbench.ingest.schema.RunLog` (commands and encoders per axis).

        Only the positions (and a spindle speed channel named ``spindle``) are carried: the run
        schema has no slot for the rest, which stays in this ForeignLog. The run's metadata names
        the source file, its sha256 and the profile (with its sha256)."""
        from workbench.ingest.schema import RunMeta, from_columns

        axes = self.position_axes()
        if not axes:
            what = ", ".join(sorted({f"{c.role} {c.kind}" for c in self.channels.values()})) or "none"
            raise LogSchemaError(
                f"{self.source}: not a run: profile {self.profile.name} maps no axis with both a commanded and a measured position "
                f"(it gives {what}); use `workbench inspect`, `spectrum` or `modal` on it"
            )
        s = self.sampling
        period = self.profile.period_s if s.declared else s.period_s
        meta = RunMeta(
            ts=period, scenario=self.profile.scenario, axes=axes, test=f"profile:{self.profile.name}",
            description=f"{Path(self.source).name} read with profile {self.profile.name}",
            extra={"source_file": Path(self.source).name, "source_sha256": self.sha256, "profile": self.profile.name,
                   "profile_sha256": self.profile.sha256, "profile_origin": self.profile.origin,
                   "sampling": "declared" if s.declared else "measured"},
        )  # fmt: skip
        ctrl = {}
        for a in axes:
            ctrl[f"{a}_c"] = self.position(a, "command")
            ctrl[f"{a}_enc"] = self.position(a, "measurement")
        if "spindle" in self.channels and self.channels["spindle"].kind == "rotation":
            ctrl["spindle"] = self.channels["spindle"].values
        t = self.index - self.index[0]
        run = from_columns(meta, t, ctrl, units={f"{a}_{r}": self.channels[n].declared_unit for a in axes for r, n in (("c", _name(self, a, "command")), ("enc", _name(self, a, "measurement")))}, where=self.source)  # fmt: skip
        run.format = f"profile:{self.profile.name}"
        run.sha256 = {Path(self.source).name: self.sha256}
        run.warnings = list(self.warnings)
        return run


def _name(log: ForeignLog, axis: str, role: str) -> str:
    return next(n for n, c in log.by_role(role, "length").items() if c.axis == axis)


def _axis_order(axes) -> list[str]:
    order = {"x": 0, "y": 1, "z": 2}
    return sorted((a for a in axes if a), key=lambda a: (order.get(a, 9), a))


# ----------------------------------------------------------------------------------------------
HEAD_BYTES = 1 << 16


def _lines(head: bytes, limit: int = 200) -> list[str]:
    text = head.decode("utf-8", errors="replace")
    lines = text.splitlines()
    if not head.endswith((b"\n", b"\r")) and len(head) >= HEAD_BYTES and lines:
        lines = lines[:-1]  # the last one is cut by the head's size
    return lines[:limit]


def _split(line: str, delimiter: str) -> list[str]:
    if delimiter == WHITESPACE:
        return line.split()
    return [f.strip() for f in line.split(delimiter)]


def _floats(fields: list[str]) -> list[float] | None:
    try:
        return [float(f) for f in fields]
    except ValueError:
        return None


def matches(profile: Profile, head: bytes) -> str | None:
    """Why ``profile`` recognizes a file starting with ``head``, or None. A profile without
    ``[detect]`` tests is never chosen by content."""
    d = profile.detect
    if d.empty():
        return None
    lines = [ln for ln in _lines(head) if ln.strip()]
    if not lines:
        return None
    why = []
    if d.first_line is not None:
        if not re.search(d.first_line, lines[0]):
            return None
        why.append(f"its first line matches {d.first_line}")
    body = [ln for ln in lines if not (profile.comment and ln.lstrip().startswith(profile.comment))]
    if d.columns:
        names = _header_names(profile, lines)
        if names is None:
            return None
        for c in d.columns:
            if not any(re.fullmatch(c, n) for n in names):
                return None
        why.append("columns matching " + ", ".join(d.columns))
        if profile.header == "row":
            body = body[1:]
    if d.numeric_columns is not None or d.uniform_first_column:
        rows = [_floats(_split(ln, profile.delimiter)) for ln in body[:64]]
        if len(rows) < 3 or any(r is None for r in rows):
            return None
        if d.numeric_columns is not None:
            if any(len(r) != d.numeric_columns for r in rows):
                return None
            why.append(f"{d.numeric_columns} numeric columns")
        if d.uniform_first_column:
            first = np.array([r[0] for r in rows])
            step = np.diff(first)
            if not (step.min() > 0 and np.ptp(step) <= 1e-3 * np.median(step) + 1e-12 * abs(first).max()):
                return None
            h = float(np.median(step))
            if d.step_min is not None and not h >= d.step_min:
                return None
            if d.step_max is not None and not h < d.step_max:
                return None
            why.append(f"a uniform first column stepping by {h:.6g}")
    return "; ".join(why)


def _header_names(profile: Profile, lines: list[str]) -> list[str] | None:
    if profile.header == "none":
        return list(profile.names)
    if profile.header == "commented":
        first = lines[0].lstrip()
        if not (profile.comment and first.startswith(profile.comment)):
            return None
        return _split(first[len(profile.comment):], profile.delimiter)
    body = [ln for ln in lines if not (profile.comment and ln.lstrip().startswith(profile.comment))]
    return _split(body[0], profile.delimiter) if body else None


def detect_profile(path: str | os.PathLike, *, candidates: dict[str, Profile] | None = None, head: bytes | None = None) -> tuple[Profile, str]:
    """The one built-in profile (or one of ``candidates``) that recognizes the file, and why;
    ``head``: the file's first bytes where the caller has read them already.

    None recognizing it, or two, is a one-line error that says to pass ``--profile``."""
    p = Path(path)
    if head is None:
        with open(p, "rb") as f:
            head = f.read(HEAD_BYTES)
    head = head[:HEAD_BYTES]
    head = head[len(BOM):] if head.startswith(BOM) else head
    if b"\0" in head:
        raise LogFormatError(f"{p}: not a text table (binary bytes) and not a run log: expected MCAP, Parquet, a CSV run log or a table a profile reads")
    if not head.strip():
        raise LogDataError(f"{p}: an empty file ({p.stat().st_size} bytes{', blank' if p.stat().st_size else ''}): nothing to read")
    cands = candidates if candidates is not None else builtin_profiles()
    found = [(prof, why) for prof in cands.values() if (why := matches(prof, head)) is not None]
    if not found:
        raise LogFormatError(
            f"{p}: no profile recognizes this file (built-in: {', '.join(cands)}); "
            "pass --profile NAME or --profile FILE.toml (the format: docs/profiles.md)"
        )
    if len(found) > 1:
        raise LogSchemaError(f"{p}: profiles {' and '.join(f[0].name for f in found)} both match this file: pass --profile with the one it is")
    return found[0]


# ----------------------------------------------------------------------------------------------
def read_foreign(path: str | os.PathLike, profile: str | os.PathLike | Profile | None = None) -> ForeignLog:
    """Read a foreign table through ``profile`` (a name, a TOML file, a :class:`Profile`), or the
    built-in profile that recognizes it. The file is only read. See the module doc."""
    import hashlib
    import threading

    p = Path(path)
    if not p.exists():
        raise LogFormatError(f"{p}: no such file")
    if p.is_dir():
        raise LogFormatError(f"{p}: is a directory, expected a log file")
    data = p.read_bytes()
    if data[:4] == b"PAR1":
        return _read_converted(p, data)
    if profile is not None and (data[:8] == b"\x89MCAP0\r\n" or b"\0" in data[:4096]):
        what = "an MCAP file" if data[:8] == b"\x89MCAP0\r\n" else "a binary file"
        raise LogFormatError(f"{p}: {what}, not a text table: a profile reads tables other tools wrote; leave out --profile for the workbench's own run logs")
    if profile is None:
        prof, why = detect_profile(p, head=data[:HEAD_BYTES])
        detected = f"detected from the content ({why})"
    else:
        prof = load_profile(profile)
        detected = f"given ({prof.origin})"
    digest: list[str] = []
    hasher = threading.Thread(target=lambda: digest.append(hashlib.sha256(data).hexdigest()))  # hashlib drops the GIL
    hasher.start()
    try:
        text = data[len(BOM):] if data.startswith(BOM) else data  # the hash is of the file's bytes, BOM and all
        if prof.delimiter == WHITESPACE:  # tabs or runs of spaces -> one tab; leading and trailing blanks off
            import re as _re

            text = _re.sub(rb"[ \t]+", b"\t", _re.sub(rb"(?m)^[ \t]+|[ \t]+(?=\r?$)", b"", text))
        table, warnings = _parse(p, text, prof)
    finally:
        hasher.join()
    log = _map(p, table, prof, warnings)
    log.sha256, log.bytes, log.detected = digest[0], len(data), detected
    return log


def _parse(path: Path, data: bytes, prof: Profile):
    """The table (pyarrow) of the file's text under the profile's conventions; warnings."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    warnings: list[str] = []
    # leading comment (and blank) lines; a commented header is the first of them
    off, leading = 0, []
    c = prof.comment.encode() if prof.comment else None
    while off < len(data):
        end = data.find(b"\n", off)
        end = len(data) if end < 0 else end + 1
        line = data[off:end]
        if (c and line.lstrip().startswith(c)) or not line.strip():
            leading.append(line)
            off = end
            if len(leading) > 10_000:
                break
            continue
        break
    try:
        head_text = [ln.decode("utf-8") for ln in leading]
    except UnicodeDecodeError:
        raise LogFormatError(f"{path}: not a text table (its header is not UTF-8)") from None
    if prof.header == "commented":
        named = [ln for ln in head_text if ln.strip()]
        if not named:
            raise LogSchemaError(f"{path}: profile {prof.name}: expected the column names on a first line starting with {prof.comment!r}")
        names = _split(named[0].strip()[len(prof.comment):], prof.delimiter)
    elif prof.header == "none":
        names = list(prof.names)
    else:
        names = None
    body = memoryview(data)[off:]
    # the loop above stops at the first line that is neither a comment nor blank: the body is empty
    # only if it reached the end (stripping a copy of the body costs a pass and the file's size)
    if off >= len(data) or (len(leading) > 10_000 and not bytes(body).strip()):
        raise LogDataError(f"{path}: no rows after the header")
    cut = _check_cut(path, data, prof)
    if cut:
        warnings.append(cut)
    bad_rows: list[str] = []

    def invalid(row):
        text = row.text or ""
        if c and text.lstrip().startswith(prof.comment):
            return "skip"
        bad_rows.append(f"a row has {row.actual_columns} fields where the header has {row.expected_columns} ({text[:60]!r})")
        return "error"

    read = pcsv.ReadOptions(column_names=names, block_size=1 << 24)
    convert = pcsv.ConvertOptions(null_values=[""], strings_can_be_null=False)  # "nan" is a NaN, an empty cell a null
    # A Python row handler (comment lines inside the body, and the diagnosis of a bad row) only
    # where it is needed: pyarrow calls it from its reader threads.
    inner_comments = bool(c) and _has_line_starting(data, off, c)
    try:
        parse = pcsv.ParseOptions(delimiter=_pa_delimiter(prof), invalid_row_handler=invalid if inner_comments else None)
        table = pcsv.read_csv(pa.py_buffer(body), read_options=read, parse_options=parse, convert_options=convert)
    except (pa.ArrowInvalid, pa.ArrowException) as exc:
        msg = str(exc).splitlines()[0]
        if not inner_comments:  # read again, single-threaded, to name the bad row
            try:
                pcsv.read_csv(pa.py_buffer(body), read_options=pcsv.ReadOptions(column_names=names, use_threads=False),
                              parse_options=pcsv.ParseOptions(delimiter=_pa_delimiter(prof), invalid_row_handler=invalid), convert_options=convert)  # fmt: skip
            except (pa.ArrowInvalid, pa.ArrowException):
                pass
        if bad_rows:
            msg = bad_rows[0]
        raise LogFormatError(f"{path}: not readable with profile {prof.name}: {msg[:200]}") from None
    if prof.header == "none" and table.num_columns != len(names):
        raise LogSchemaError(f"{path}: profile {prof.name} names {len(names)} columns, the file has {table.num_columns}")
    return table, warnings


def _has_line_starting(data: bytes, off: int, prefix: bytes) -> bool:
    """Whether a line after byte ``off`` of ``data`` starts with ``prefix``: a memchr pass for the
    prefix (``bytes in memoryview`` compares the bytes object with each int element: never true,
    and about 25 ns a byte)."""
    i = data.find(prefix, off)
    while i >= 0:
        if i > off and data[i - 1] == 0x0A:
            return True
        i = data.find(prefix, i + 1)
    return False


def _pa_delimiter(prof: Profile) -> str:
    """The one character pyarrow splits on (a whitespace-separated text is made tab-separated first)."""
    return "\t" if prof.delimiter == WHITESPACE else prof.delimiter


def _check_cut(path: Path, data: bytes, prof: Profile) -> str | None:
    """A file whose last line has no line end: an error if that line is shorter than its column's
    narrowest field in the lines before (cut mid-line), else a warning."""
    if data.endswith((b"\n", b"\r")):
        return None
    start = data.rfind(b"\n", 0, len(data)) + 1
    last = data[start:].decode("utf-8", errors="replace")
    prev = data[max(0, start - 200 * 120): start].decode("utf-8", errors="replace").splitlines()[-100:]
    prev = [ln for ln in prev if ln.strip() and not (prof.comment and ln.lstrip().startswith(prof.comment))]
    f_last = last.split(_pa_delimiter(prof))
    if prev:
        widths = [[len(f.strip()) for f in ln.split(_pa_delimiter(prof))] for ln in prev]
        n = len(widths[-1])
        if len(f_last) < n:
            raise LogFormatError(f"{path}: cut mid-line: its last line has {len(f_last)} of {n} fields and no line end ({last[:60]!r})")
        narrow = min(w[len(f_last) - 1] for w in widths if len(w) >= len(f_last))
        if len(f_last[-1].strip()) < narrow:
            raise LogFormatError(f"{path}: cut mid-line: its last line has no line end and its last field {f_last[-1].strip()!r} is shorter than any before it in that column")
    return f"{path}: the last line has no line end (a file cut short?); its values were read as they are"


def _row_of(mask: np.ndarray) -> int:
    return int(np.argmax(mask))


def _numbers(path: Path, table, name: str, why: str) -> np.ndarray:
    """A column as float64, or a one-line error naming the column and the first row that is not a number."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if name not in table.column_names:
        raise LogSchemaError(f"{path}: {why}: no column {name!r} (columns: {', '.join(table.column_names[:12])}{', ...' if table.num_columns > 12 else ''})")
    col = table.column(name)
    if pa.types.is_floating(col.type) or pa.types.is_integer(col.type):
        if col.null_count:
            i = _row_of(pc.is_null(col).to_numpy(zero_copy_only=False))
            raise LogDataError(f"{path}: column {name} ({why}): empty cell at row {i + 1}")
        v = col.to_numpy().astype(np.float64, copy=False)
        if not np.isfinite(np.sum(v)):
            bad = ~np.isfinite(v)
            if bad.any():
                i = _row_of(bad)
                raise LogDataError(f"{path}: column {name} ({why}): {v[i]} at row {i + 1}")
        return v
    if pa.types.is_null(col.type):
        raise LogDataError(f"{path}: column {name} ({why}): empty")
    text = col.to_numpy(zero_copy_only=False)
    for i, s in enumerate(text):
        try:
            float(s)
        except (TypeError, ValueError):
            hint = " (a header row? a profile with header = \"row\" reads it: docs/profiles.md)" if i == 0 else ""
            raise LogSchemaError(f"{path}: column {name} ({why}): row {i + 1}: expected a number, found {str(s)[:40]!r}{hint}") from None
    raise LogSchemaError(f"{path}: column {name} ({why}): not read as numbers")


def _map(path: Path, table, prof: Profile, warnings: list[str]) -> ForeignLog:
    """Apply the profile's channels and index to the parsed table."""
    names = list(table.column_names)
    used: set[str] = set()
    channels: dict[str, Channel] = {}
    parts: dict[str, dict[str, tuple[np.ndarray, str, ChannelRule]]] = {}
    for rule in prof.channels:
        if rule.column is not None:
            cols = [(rule.column, rule.axis)] if rule.column in names else []
        else:
            cols = []
            for n in names:
                m = re.fullmatch(rule.pattern, n)
                if m:
                    ax = rule.axis or (m.groupdict().get("axis") or None)
                    cols.append((n, ax.lower() if ax else None))
        if not cols:
            if rule.required:
                what = f"column {rule.column!r}" if rule.column else f"a column matching {rule.pattern!r}"
                raise LogSchemaError(f"{path}: profile {prof.name} maps {what} to {rule.name}, but the file has none (columns: {', '.join(names[:12])}{', ...' if len(names) > 12 else ''})")
            continue
        for col, ax in cols:
            if col in used and rule.part is None:
                raise LogSchemaError(f"{path}: profile {prof.name}: column {col} is mapped twice")
            used.add(col)
            name = rule.name.replace("{axis}", ax or "")
            v = _numbers(path, table, col, f"channel {name}")
            if rule.part is not None:
                parts.setdefault(name, {})[rule.part] = (v, col, rule)
                continue
            if name in channels:
                raise LogSchemaError(f"{path}: profile {prof.name}: channel {name} comes from two columns ({channels[name].columns[0]}, {col})")
            f = quantity_factor(rule.kind, rule.unit, where=f"{path}: channel {name}")
            vals = v * (rule.scale * f) if rule.scale * f != 1.0 else v
            channels[name] = Channel(name, vals, rule.kind, QUANTITIES[rule.kind][0], rule.unit, (col,), rule.role, ax, rule.scale)
    for name, got in parts.items():
        rule = next(iter(got.values()))[2]
        f = quantity_factor(rule.kind, rule.unit, where=f"{path}: channel {name}") * rule.scale
        if {"real", "imag"} <= set(got):
            h = (got["real"][0] + 1j * got["imag"][0]) * f
        elif {"magnitude", "phase"} <= set(got):
            ph = got["phase"][0] * quantity_factor("phase", got["phase"][2].phase_unit, where=f"{path}: channel {name}")
            h = got["magnitude"][0] * f * np.exp(1j * ph)
        else:
            raise LogSchemaError(f"{path}: profile {prof.name}: channel {name} has parts {', '.join(got)}; an FRF needs real and imag, or magnitude and phase")
        channels[name] = Channel(name, h, rule.kind, QUANTITIES[rule.kind][0], rule.unit, tuple(g[1] for g in got.values()), rule.role, rule.axis, rule.scale)
    if not channels:
        raise LogSchemaError(f"{path}: profile {prof.name} maps none of the file's columns ({', '.join(names[:12])})")
    n = table.num_rows
    if n < 2:
        raise LogDataError(f"{path}: {n} row{'s' if n != 1 else ''}, need at least 2")
    sampling = None
    index_column = prof.index_column
    if prof.index_pattern is not None:
        hits = [n for n in names if re.fullmatch(prof.index_pattern, n)]
        if len(hits) != 1:
            raise LogSchemaError(f"{path}: profile {prof.name}: {len(hits)} columns match the {'time' if prof.kind == 'timeseries' else 'frequency'} pattern {prof.index_pattern!r} ({', '.join(hits) or 'none'}); expected one")
        index_column = hits[0]
    if index_column is not None:
        used.add(index_column)
        what = "time" if prof.kind == "timeseries" else "frequency"
        idx = _numbers(path, table, index_column, what) * quantity_factor("time" if prof.kind == "timeseries" else "frequency", prof.index_unit, where=f"{path}: {what}")
        d = np.diff(idx)
        if d.min() <= 0:
            i = _row_of(d <= 0) + 1
            how = "repeats" if d[i - 1] == 0 else f"goes backwards by {-d[i - 1]:.6g} {'s' if what == 'time' else 'Hz'}"
            raise LogDataError(f"{path}: column {index_column} ({what}) {how} at row {i + 1} ({idx[i - 1]:.9g} then {idx[i]:.9g})")
        if prof.kind == "timeseries":
            sampling = measure_sampling(idx, dt=d)
    else:
        idx = np.arange(n, dtype=np.float64) * prof.period_s
        sampling = measure_sampling(idx, declared=True)
    kept = {}
    for name in names:
        if name in used:
            continue
        col = table.column(name)
        import pyarrow as pa

        if pa.types.is_floating(col.type) or pa.types.is_integer(col.type):
            kept[name] = col.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
        else:
            kept[name] = col.to_numpy(zero_copy_only=False).astype(str)
    return ForeignLog(
        source=str(path), sha256="", bytes=0, profile=prof, detected="", kind=prof.kind, index=idx, sampling=sampling,
        channels=channels, kept=kept, warnings=warnings,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------
def write_foreign_parquet(log: ForeignLog, path: str | os.PathLike) -> Path:
    """Write ``log`` as one Parquet table, atomically: the index, every channel (internal units;
    an FRF as ``<name>.re``/``<name>.im``) and every kept column, with schema metadata
    ``feedrate_twin.foreign``: the source file's name and sha256, the profile (name, origin, sha256,
    its TOML text) and each channel's kind, unit, declared unit, role and axis."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from workbench.files import atomic_outputs

    path = Path(path)
    index_name = "t_s" if log.kind == "timeseries" else "f_hz"
    cols: dict[str, np.ndarray] = {index_name: log.index}
    meta_ch = {}
    for name, c in log.channels.items():
        if np.iscomplexobj(c.values):
            cols[f"{name}.re"], cols[f"{name}.im"] = c.values.real, c.values.imag
        else:
            cols[name] = c.values
        meta_ch[name] = {"kind": c.kind, "unit": c.unit, "declared_unit": c.declared_unit, "role": c.role, "axis": c.axis, "columns": list(c.columns), "complex": bool(np.iscomplexobj(c.values))}
    for name, v in log.kept.items():
        cols[f"kept:{name}"] = v
    meta = {
        "source_file": Path(log.source).name, "source_sha256": log.sha256, "source_bytes": log.bytes, "kind": log.kind,
        "index": index_name, "declared_period": bool(log.sampling is not None and log.sampling.declared),
        "profile": {"name": log.profile.name, "origin": log.profile.origin, "sha256": log.profile.sha256, "text": log.profile.text},
        "channels": meta_ch, "warnings": log.warnings,
    }  # fmt: skip
    table = pa.table(cols).replace_schema_metadata({FOREIGN_METADATA: json.dumps(meta)})
    with atomic_outputs(path) as (tmp,):
        pq.write_table(table, tmp, compression="zstd")
    return path


def _read_converted(path: Path, data: bytes) -> ForeignLog:
    """A Parquet table written by :func:`write_foreign_parquet`."""
    import hashlib
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(pa.py_buffer(data))
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise LogFormatError(f"{path}: not a readable Parquet file ({str(exc).splitlines()[0][:160]})") from None
    raw = (table.schema.metadata or {}).get(FOREIGN_METADATA.encode())
    if raw is None:
        raise LogFormatError(f"{path}: a Parquet file without {FOREIGN_METADATA} metadata: read it as a run log (workbench inspect without --profile)")
    meta = json.loads(raw)
    prof = parse_profile(meta["profile"]["text"], origin=meta["profile"]["origin"])
    idx = table.column(meta["index"]).to_numpy()
    channels = {}
    for name, m in meta["channels"].items():
        v = table.column(f"{name}.re").to_numpy() + 1j * table.column(f"{name}.im").to_numpy() if m["complex"] else table.column(name).to_numpy()
        channels[name] = Channel(name, v, m["kind"], m["unit"], m["declared_unit"], tuple(m["columns"]), m["role"], m["axis"])
    kept = {n[5:]: table.column(n).to_numpy(zero_copy_only=False) for n in table.column_names if n.startswith("kept:")}
    sampling = measure_sampling(idx, declared=bool(meta["declared_period"])) if meta["kind"] == "timeseries" else None
    log = ForeignLog(str(path), hashlib.sha256(data).hexdigest(), len(data), prof, f"converted from {meta['source_file']} (sha256 {meta['source_sha256'][:12]})",
                     meta["kind"], idx, sampling, channels, kept, list(meta.get("warnings", [])))  # fmt: skip
    return log

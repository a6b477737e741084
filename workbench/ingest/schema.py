"""The run-log schema: channels, units, metadata, the in-memory :class:`RunLog`, and its validation.

A run has two streams, each on its own clock:

- the **controller stream**, one sample per control period ``Ts`` (controller clock ``t_s``):
  per axis ``<axis>_d`` desired position (optional), ``<axis>_c`` position command and
  ``<axis>_enc`` encoder position (required), plus ``spindle`` speed (optional);
- the **accelerometer stream** (optional), on the acquisition device's own clock ``t_dev_s``:
  ``accel_<axis>`` per axis.

Every channel declares its unit in the file; readers convert to the internal units (mm, m/s²,
rpm, s) and keep what was declared in :attr:`RunLog.units`. The file layouts are documented in
``datasets/README.md``; this module is the single place that knows channel names and units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from workbench.errors import LogDataError, LogSchemaError

SCHEMA_ID = "feedrate-twin-run/1"
#: name of the MCAP metadata record (and the Parquet schema-metadata key) holding :class:`RunMeta`
METADATA_NAME = "feedrate_twin.run"
SCENARIOS = ("air", "machining")

#: unit kind -> {declared unit: factor to the internal unit}; internal units first
UNITS: dict[str, dict[str, float]] = {
    "length": {"mm": 1.0, "um": 1e-3, "µm": 1e-3, "m": 1e3, "in": 25.4},
    "acceleration": {
        "m/s^2": 1.0, "m/s2": 1.0, "m_s2": 1.0,
        "g": 9.80665,
        "mm/s^2": 1e-3, "mm/s2": 1e-3, "mm_s2": 1e-3,
    },
    "rotation": {"rpm": 1.0, "hz": 60.0, "rad/s": 60.0 / (2.0 * math.pi), "rad_s": 60.0 / (2.0 * math.pi)},
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9},
}
INTERNAL_UNIT = {"length": "mm", "acceleration": "m/s^2", "rotation": "rpm", "time": "s"}
#: unit tokens used as column-name suffixes in CSV and Parquet (``x_enc_mm``, ``accel_x_g``)
COLUMN_TOKENS: dict[str, tuple[str, str]] = {
    "mm": ("length", "mm"), "um": ("length", "um"), "m": ("length", "m"), "in": ("length", "in"),
    "m_s2": ("acceleration", "m/s^2"), "g": ("acceleration", "g"), "mm_s2": ("acceleration", "mm/s^2"),
    "rpm": ("rotation", "rpm"), "hz": ("rotation", "hz"), "rad_s": ("rotation", "rad/s"),
    "s": ("time", "s"), "ms": ("time", "ms"), "us": ("time", "us"), "ns": ("time", "ns"),
}
INTERNAL_TOKEN = {"length": "mm", "acceleration": "m_s2", "rotation": "rpm", "time": "s"}


def unit_factor(unit: str, kind: str, *, where: str) -> float:
    """Factor that converts a value declared in ``unit`` to the internal unit of ``kind``.

    Raises :class:`LogSchemaError` for an unknown unit or one of another kind (e.g. ``g`` for a
    position), naming ``where`` (file and channel).
    """
    u = str(unit).strip()
    table = UNITS[kind]
    if u in table:
        return table[u]
    if u.lower() in table:
        return table[u.lower()]
    for other, t in UNITS.items():
        if u in t or u.lower() in t:
            raise LogSchemaError(f"{where}: unit {unit!r} is a unit of {other}, expected a unit of {kind} ({', '.join(table)})")
    raise LogSchemaError(f"{where}: unknown unit {unit!r}; expected one of {', '.join(table)}")


def controller_channels(axes: tuple[str, ...]) -> dict[str, tuple[str, bool]]:
    """Controller-stream channel name -> (unit kind, required)."""
    out: dict[str, tuple[str, bool]] = {}
    for a in axes:
        out[f"{a}_d"] = ("length", False)
        out[f"{a}_c"] = ("length", True)
        out[f"{a}_enc"] = ("length", True)
    out["spindle"] = ("rotation", False)
    return out


def accel_channels(axes: tuple[str, ...]) -> dict[str, tuple[str, bool]]:
    """Accelerometer-stream channel name -> (unit kind, required if the stream exists)."""
    return {f"accel_{a}": ("acceleration", True) for a in axes}


# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunMeta:
    """Run metadata (the MCAP metadata record ``feedrate_twin.run``; all values stored as strings).

    Attributes
    ----------
    ts : control period (s); the controller stream must step by it. Key ``ts_s``.
    scenario : ``"air"`` (air cutting, or a test without cutting) or ``"machining"``.
    axes : axis names, key ``axes`` as ``"x,y"`` (default).
    machine, tool, test, description : free text (``test`` e.g. ``"frf:x"`` or ``"butterfly"``).
    spindle_rpm : nominal spindle speed (rpm), or None.
    tolerance_mm : contour tolerance of the run (mm), or None.
    extra : any other keys, kept as strings and written back unchanged.
    """

    ts: float
    scenario: str
    axes: tuple[str, ...] = ("x", "y")
    machine: str = ""
    tool: str = ""
    test: str = ""
    description: str = ""
    spindle_rpm: float | None = None
    tolerance_mm: float | None = None
    extra: dict[str, str] = field(default_factory=dict)

    _KNOWN = ("schema", "ts_s", "scenario", "axes", "machine", "tool", "test", "description", "spindle_rpm", "tolerance_mm")

    def to_strings(self) -> dict[str, str]:
        d = {"schema": SCHEMA_ID, "ts_s": repr(float(self.ts)), "scenario": self.scenario, "axes": ",".join(self.axes)}
        for k in ("machine", "tool", "test", "description"):
            if getattr(self, k):
                d[k] = getattr(self, k)
        if self.spindle_rpm is not None:
            d["spindle_rpm"] = repr(float(self.spindle_rpm))
        if self.tolerance_mm is not None:
            d["tolerance_mm"] = repr(float(self.tolerance_mm))
        d.update({k: str(v) for k, v in self.extra.items() if k not in self._KNOWN})
        return d

    @classmethod
    def from_strings(cls, d: dict[str, str], *, where: str) -> RunMeta:
        if "schema" in d and d["schema"] != SCHEMA_ID:
            raise LogSchemaError(f"{where}: metadata schema {d['schema']!r} is not {SCHEMA_ID!r}")
        for key in ("ts_s", "scenario"):
            if key not in d:
                raise LogSchemaError(f"{where}: metadata {METADATA_NAME}: missing key {key!r} (see datasets/README.md)")
        ts = _number(d["ts_s"], "ts_s", where)
        if not (ts > 0 and math.isfinite(ts)):
            raise LogSchemaError(f"{where}: metadata ts_s: expected a positive period in seconds, found {d['ts_s']!r}")
        scenario = d["scenario"].strip()
        if scenario not in SCENARIOS:
            raise LogSchemaError(f"{where}: metadata scenario: expected one of {', '.join(SCENARIOS)}, found {scenario!r}")
        axes = tuple(a.strip() for a in d.get("axes", "x,y").split(",") if a.strip())
        if not axes or len(set(axes)) != len(axes) or not all(a.isidentifier() for a in axes):
            raise LogSchemaError(f"{where}: metadata axes: expected distinct names like 'x,y', found {d.get('axes')!r}")
        opt = {k: (_number(d[k], k, where) if d.get(k, "").strip() else None) for k in ("spindle_rpm", "tolerance_mm")}
        return cls(
            ts=ts,
            scenario=scenario,
            axes=axes,
            machine=d.get("machine", ""),
            tool=d.get("tool", ""),
            test=d.get("test", ""),
            description=d.get("description", ""),
            extra={k: v for k, v in d.items() if k not in cls._KNOWN},
            **opt,
        )


def _number(text: str, key: str, where: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        raise LogSchemaError(f"{where}: metadata {key}: expected a number, found {text!r}") from None


# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Gap:
    """A step between consecutive time stamps longer than 1.5 periods."""

    index: int  # sample after the gap
    t_s: float  # time stamp before the gap (s)
    length_s: float  # the step (s)
    missing: int  # about how many samples are missing


@dataclass(frozen=True)
class StreamQuality:
    """What validation found on one stream (controller or accelerometer)."""

    name: str
    samples: int
    t_first_s: float
    t_last_s: float
    period_s: float  # median step
    jitter_rms: float  # RMS of the step deviations outside gaps, relative to the period
    max_step_s: float
    gaps: tuple[Gap, ...]

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.period_s if self.period_s > 0 else float("nan")

    @property
    def duration_s(self) -> float:
        return self.t_last_s - self.t_first_s


@dataclass
class RunLog:
    """A recorded (or simulated) run, in internal units.

    Attributes
    ----------
    meta : :class:`RunMeta`.
    t_s : (N,) controller time stamps (s), strictly increasing, step ``meta.ts``.
    command_mm, encoder_mm : axis -> (N,) position command and encoder position (mm).
    desired_mm : axis -> (N,) desired position (mm); empty if not logged.
    spindle_rpm : (N,) spindle speed (rpm), or None if not logged.
    accel_t_dev_s : (M,) accelerometer time stamps on the device clock (s), or None.
    accel_m_s2 : axis -> (M,) gantry accelerations (m/s²); empty without an accelerometer stream.
    units : channel -> the unit declared in the source (before conversion).
    source, format, sha256 : where it was read from (path, ``"mcap"``/``"csv"``/...), file hash(es).
    warnings : what the reader had to tolerate (salvaged prefix, ignored channels).
    """

    meta: RunMeta
    t_s: np.ndarray
    command_mm: dict[str, np.ndarray]
    encoder_mm: dict[str, np.ndarray]
    desired_mm: dict[str, np.ndarray] = field(default_factory=dict)
    spindle_rpm: np.ndarray | None = None
    accel_t_dev_s: np.ndarray | None = None
    accel_m_s2: dict[str, np.ndarray] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    source: str = ""
    format: str = ""
    sha256: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def axes(self) -> tuple[str, ...]:
        return self.meta.axes

    @property
    def ts(self) -> float:
        return self.meta.ts

    @property
    def has_accel(self) -> bool:
        return self.accel_t_dev_s is not None and self.accel_t_dev_s.size > 0

    @property
    def duration_s(self) -> float:
        return float(self.t_s.size * self.meta.ts)

    def controller_columns(self) -> dict[str, np.ndarray]:
        """Controller channels by file name (``x_c``, ``x_enc``, ...), internal units, schema order."""
        cols: dict[str, np.ndarray] = {}
        for a in self.axes:
            if a in self.desired_mm:
                cols[f"{a}_d"] = self.desired_mm[a]
            cols[f"{a}_c"] = self.command_mm[a]
            cols[f"{a}_enc"] = self.encoder_mm[a]
        if self.spindle_rpm is not None:
            cols["spindle"] = self.spindle_rpm
        return cols

    def accel_columns(self) -> dict[str, np.ndarray]:
        return {f"accel_{a}": self.accel_m_s2[a] for a in self.axes if a in self.accel_m_s2}

    def with_accel(self, t_dev_s: np.ndarray, accel_m_s2: dict[str, np.ndarray], units: dict[str, str], source: str) -> RunLog:
        """A copy with the accelerometer stream replaced (e.g. by a Klipper accelerometer log)."""
        out = replace(self, accel_t_dev_s=t_dev_s, accel_m_s2=dict(accel_m_s2), units={**self.units, **units})
        out.warnings = [*self.warnings, f"accelerometer stream from {source}"]
        validate_run(out, where=source)
        return out


def from_columns(
    meta: RunMeta,
    t_s: np.ndarray,
    controller: dict[str, np.ndarray],
    *,
    accel_t_dev_s: np.ndarray | None = None,
    accel: dict[str, np.ndarray] | None = None,
    units: dict[str, str] | None = None,
    where: str,
) -> RunLog:
    """Assemble a :class:`RunLog` from channel arrays already in internal units; checks required channels."""
    axes = meta.axes
    missing = [c for c, (_, req) in controller_channels(axes).items() if req and c not in controller]
    if missing:
        raise LogSchemaError(f"{where}: missing required channel{'s' if len(missing) > 1 else ''} {', '.join(missing)} (axes {','.join(axes)})")
    accel = accel or {}
    if accel_t_dev_s is not None and accel_t_dev_s.size:
        missing = [c for c in accel_channels(axes) if c not in accel]
        if missing:
            raise LogSchemaError(f"{where}: accelerometer stream: missing channel{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    f64 = lambda v: np.ascontiguousarray(v, dtype=np.float64)  # noqa: E731
    run = RunLog(
        meta=meta,
        t_s=f64(t_s),
        command_mm={a: f64(controller[f"{a}_c"]) for a in axes},
        encoder_mm={a: f64(controller[f"{a}_enc"]) for a in axes},
        desired_mm={a: f64(controller[f"{a}_d"]) for a in axes if f"{a}_d" in controller},
        spindle_rpm=f64(controller["spindle"]) if "spindle" in controller else None,
        accel_t_dev_s=f64(accel_t_dev_s) if accel_t_dev_s is not None and accel_t_dev_s.size else None,
        accel_m_s2={a: f64(accel[f"accel_{a}"]) for a in axes if f"accel_{a}" in accel} if accel_t_dev_s is not None and accel_t_dev_s.size else {},
        units=dict(units or {}),
        source=where,
    )
    validate_run(run, where=where)
    return run


# ----------------------------------------------------------------------------------------------
#: relative RMS step jitter above which a stream is refused (controller, accelerometer)
MAX_JITTER = {"controller": 0.10, "accelerometer": 0.25}


def validate_run(run: RunLog, *, where: str) -> tuple[StreamQuality, StreamQuality | None]:
    """Refuse unusable samples with a one-line :class:`LogDataError`; return what was found.

    Checks, per stream: equal channel lengths, finite values (NaN/inf named by channel, sample and
    time), strictly increasing time stamps, and sample-rate jitter (RMS step deviation outside
    gaps at most :data:`MAX_JITTER` of the period); the controller stream must step by ``ts_s``
    (1 %). Gaps (steps longer than 1.5 periods) are reported, not refused: see :func:`require_no_gaps`.
    """
    ctrl = run.controller_columns()
    if not run.has_accel:
        return check_stream("controller", run.t_s, ctrl, where=where, period_s=run.meta.ts), None
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:  # the two streams at once (numpy drops the GIL)
        acc = pool.submit(check_stream, "accelerometer", run.accel_t_dev_s, run.accel_columns(), where=where)
        try:
            q_ctrl = check_stream("controller", run.t_s, ctrl, where=where, period_s=run.meta.ts)
        finally:
            q_acc_or_error = acc.exception() or acc.result()
    if isinstance(q_acc_or_error, BaseException):
        raise q_acc_or_error
    return q_ctrl, q_acc_or_error


def check_stream(name: str, t: np.ndarray, channels: dict[str, np.ndarray], *, where: str, period_s: float | None = None) -> StreamQuality:
    """Validate one stream (see :func:`validate_run`) and measure its period, jitter and gaps."""
    n = t.size
    if n < 2:
        raise LogDataError(f"{where}: {name} stream: {n} sample{'s' if n != 1 else ''}, need at least 2")
    for ch, v in channels.items():
        if v.shape != t.shape:
            raise LogDataError(f"{where}: {name} channel {ch}: {v.size} samples but {n} time stamps")
    for ch, v in {"time stamps": t, **channels}.items():
        if np.isfinite(np.sum(v)):  # fast path: a NaN or inf makes the sum non-finite
            continue
        bad = ~np.isfinite(v)
        if bad.any():
            i = int(np.argmax(bad))
            at = f" (t = {t[i]:.6f} s)" if ch != "time stamps" and np.isfinite(t[i]) else ""
            raise LogDataError(f"{where}: {name} {'' if ch == 'time stamps' else 'channel '}{ch}: {_kind(v[i])} at sample {i}{at}")
    dt = np.diff(t)
    if dt.min() <= 0:
        nonpos = dt <= 0
        i = int(np.argmax(nonpos)) + 1
        what = "repeat" if dt[i - 1] == 0 else f"go backwards by {(-dt[i - 1]) * 1e3:.6g} ms"
        raise LogDataError(f"{where}: {name} time stamps {what} at sample {i} (t[{i - 1}] = {t[i - 1]:.6f} s, t[{i}] = {t[i]:.6f} s)")
    med = float(np.median(dt[:: max(1, dt.size // 200_000)]))  # of up to 200k steps: the period

    def wrong_period() -> LogDataError:
        hint = ""
        ratio = med / period_s
        for unit, f in (("ms", 1e3), ("us", 1e6), ("ns", 1e9)):
            if abs(ratio / f - 1) < 0.01:
                hint = f": time stamps in {unit} instead of s?"
        return LogDataError(f"{where}: {name} time stamps step by {med:.6g} s (median) but metadata ts_s = {period_s:g} s{hint}")

    if period_s is not None and not 0.67 < med / period_s < 1.5:
        raise wrong_period()
    period = period_s if period_s is not None else med
    gap_at = np.flatnonzero(dt > 1.5 * period)
    gap = np.zeros(dt.size, bool)
    gap[gap_at] = True
    gaps = tuple(Gap(index=int(i) + 1, t_s=float(t[i]), length_s=float(dt[i]), missing=int(round(dt[i] / period)) - 1) for i in gap_at)
    dev = dt - period
    dev[gap_at] = 0.0
    inside = dt.size - gap_at.size
    jitter = float(np.sqrt(np.dot(dev, dev) / inside) / period) if inside else 0.0
    if jitter > MAX_JITTER[name]:
        i = int(np.argmax(np.abs(dev)))
        raise LogDataError(
            f"{where}: {name} sample-rate jitter: RMS {jitter * 100:.1f} % of the {period * 1e3:.4g} ms period "
            f"(limit {MAX_JITTER[name] * 100:.0f} %); worst step {dt[i] * 1e3:.4g} ms at sample {i + 1} (t = {t[i + 1]:.6f} s)"
        )
    if period_s is not None and abs(med / period_s - 1.0) > 0.01:
        raise wrong_period()
    return StreamQuality(name, n, float(t[0]), float(t[-1]), med, jitter, float(dt.max()), gaps)


def _kind(v: float) -> str:
    return "NaN" if np.isnan(v) else "inf" if v > 0 else "-inf"


def require_no_gaps(run: RunLog, *, max_gap_s: float, purpose: str) -> None:
    """Raise :class:`GapError` if either stream has a gap longer than ``max_gap_s`` (e.g. for identification)."""
    from workbench.errors import GapError

    q_ctrl, q_acc = validate_run(run, where=run.source)
    for q in (q_ctrl, q_acc):
        if q is None:
            continue
        long = [g for g in q.gaps if g.length_s > max_gap_s]
        if long:
            g = long[0]
            more = f" (and {len(long) - 1} more)" if len(long) > 1 else ""
            raise GapError(
                f"{run.source}: {q.name} stream has a gap of {g.length_s * 1e3:.4g} ms at t = {g.t_s:.6f} s (sample {g.index}){more}; "
                f"{purpose} allows at most {max_gap_s * 1e3:g} ms"
            )

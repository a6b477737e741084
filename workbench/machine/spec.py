"""Machine files: load and validate the TOML description of a simulated feed drive.

The schema is the one of ``datasets/machines/reference_machine.toml`` (copied from
``shared/data/reference_machine.toml``). Any file with the same keys loads; a missing, unknown or
mistyped key raises :class:`~workbench.errors.MachineFileError` with a one-line message naming the
file and the key, e.g.::

    bad.toml: axis.x.nominal_num[2]: expected a number, found 'abc'

Units are the file's: mm, s, rad/s unless the key says otherwise (``_hz``, ``_rpm``, ``_m_s2``,
``_ppm``). The loaded :class:`MachineSpec` keeps them and names them the same way.
"""

from __future__ import annotations

import difflib
import hashlib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from workbench.errors import MachineFileError

#: The machine every benchmark, example and report runs on (a copy of shared/data).
REFERENCE_MACHINE = Path(__file__).resolve().parents[2] / "datasets" / "machines" / "reference_machine.toml"


@dataclass(frozen=True)
class AxisSpec:
    """One feed-drive axis.

    ``nominal_num``/``nominal_den``: the nominal discrete model from commanded to actual position
    at ``MachineSpec.control_period_s``, descending powers of z (seed Eq. 16). The true axis is its
    continuous-time equivalent in series with a structural mode (pole/zero pair, ``_hz`` and
    damping ratios) and a lag ``1/(lag_tau_s s + 1)``; Coulomb friction adds the position error
    ``-coulomb_mm * tanh(v / friction_v0_mm_s)`` through a first-order low-pass.
    """

    name: str
    nominal_num: tuple[float, ...]
    nominal_den: tuple[float, ...]
    mode_pole_hz: float
    mode_pole_damping: float
    mode_zero_hz: float
    mode_zero_damping: float
    lag_tau_s: float
    coulomb_mm: float
    friction_v0_mm_s: float


@dataclass(frozen=True)
class CuttingSpec:
    """Cutting-force disturbance (machining runs only).

    Per axis, with v the axis velocity and F the path speed (mm/s)::

        static   -static_mm_per_30mm_s * v / 30
        periodic (F / 30) * sum_k amplitude_mm_at_30mm_s[k] * sin(harmonics[k] * w_spindle * t + phase[axis][k])
    """

    spindle_rpm: float
    flutes: int
    static_mm_per_30mm_s: float
    harmonics: tuple[float, ...]
    amplitude_mm_at_30mm_s: tuple[float, ...]
    phase_rad: Mapping[str, tuple[float, ...]]

    @property
    def spindle_omega(self) -> float:
        """Spindle speed in rad/s."""
        return self.spindle_rpm * 2.0 * math.pi / 60.0


@dataclass(frozen=True)
class EncoderSpec:
    """Linear encoders, sampled with the controller clock."""

    resolution_mm: float


@dataclass(frozen=True)
class AccelerometerSpec:
    """Gantry accelerometers logged by a device with its own clock.

    The device's time stamps relate to controller time ``t_s`` as
    ``t_dev_s = clock_offset_s + (1 + clock_drift_ppm * 1e-6) * t_s``.
    """

    sample_rate_hz: float
    noise_rms_m_s2: float
    bias_m_s2: float
    clock_offset_s: float
    clock_drift_ppm: float


#: the identification test designs of ``[frf_test]``: the seed's plain chirp, and the chirp riding on a feed
FRF_DESIGNS = ("chirp", "feed-chirp")


@dataclass(frozen=True)
class FrfTestSpec:
    """Swept-sine identification test of one axis (``[frf_test]``; see :mod:`workbench.machine.signals`).

    ``design = "chirp"`` (the default, the seed's): a logarithmic chirp of acceleration about rest,
    amplitude ``accel_amplitude_m_s2``; the axis reverses every half period, so on a machine with
    Coulomb friction the friction's jumps dominate its response above a few tens of Hz.
    ``design = "feed-chirp"``: the chirp rides on a constant feed ``feed_mm_s``, back and forth in
    strokes of ``stroke_mm``, so that the axis does not reverse while it is measured: each stroke's
    constant feed holds a piece of the sweep that starts ``settle_s`` after the turnaround and ends
    ``settle_s`` before the next; the analysis window runs from the piece's start to the turnaround,
    so that the input is zero and the response (nearly) died out at both of its ends. The acceleration amplitude grows with frequency,
    ``min(accel_amplitude, chirp_velocity_mm_s * omega)`` (a commanded velocity amplitude of at most
    ``chirp_velocity_mm_s``: keep it below the feed divided by the largest resonant gain you expect);
    the constant-feed stretches fix the static gain from the encoders. The optional keys default as below.
    """

    f_start_hz: float
    f_stop_hz: float
    duration_s: float
    accel_amplitude_m_s2: float
    design: str = "chirp"
    feed_mm_s: float = 20.0
    stroke_mm: float = 240.0
    chirp_velocity_mm_s: float = 1.0
    settle_s: float = 2.0

    @property
    def pre_settle_s(self) -> float:
        """Constant feed before each piece of the sweep (s), outside its analysis window: the
        turnaround's ringing dies out there (as the piece's own does in the ``settle_s`` after it)."""
        return self.settle_s

    @property
    def turn_s(self) -> float:
        """Duration of a turnaround (s): a raised-cosine reversal of the feed with a peak acceleration of a tenth of the chirp's."""
        return max(0.5, math.pi * self.feed_mm_s / (0.1 * self.accel_amplitude_m_s2 * 1e3))

    @property
    def stroke_s(self) -> float:
        """Duration of one stroke's constant-feed window (s)."""
        return self.stroke_mm / self.feed_mm_s

    @property
    def chirp_per_stroke_s(self) -> float:
        """The sweep's time inside one stroke (s)."""
        return self.stroke_s - self.settle_s - self.pre_settle_s

    def strokes(self, duration_s: float | None = None) -> int:
        """Number of strokes of a feed-chirp test of ``duration_s`` (default: this test's)."""
        d = self.duration_s if duration_s is None else duration_s
        return int((d - self.turn_s - 0.5) // (self.stroke_s + self.turn_s))

    def length_s(self, duration_s: float | None = None) -> float:
        """The test's actual length (s): ``duration_s`` for a chirp; for a feed-chirp the whole strokes
        that fit in it, with the ramps and the half second at rest at the end."""
        d = self.duration_s if duration_s is None else duration_s
        if self.design != "feed-chirp":
            return d
        return self.strokes(d) * (self.stroke_s + self.turn_s) + self.turn_s + 0.5

    def problems(self, duration_s: float | None = None) -> list[tuple[str, str]]:
        """What makes this test impossible, as ``(key, message)`` pairs (empty when it can run)."""
        out = []
        if self.design not in FRF_DESIGNS:
            out.append(("design", f"expected one of {', '.join(FRF_DESIGNS)}, found {self.design!r}"))
            return out
        if self.design != "feed-chirp":
            return out
        for key in ("feed_mm_s", "stroke_mm", "chirp_velocity_mm_s"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                out.append((key, f"expected a number > 0, found {v!r}"))
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            out.append(("settle_s", f"expected a number >= 0, found {self.settle_s!r}"))
        if out:
            return out
        if self.chirp_velocity_mm_s >= self.feed_mm_s:
            out.append(("chirp_velocity_mm_s", f"{self.chirp_velocity_mm_s:g} mm/s is not below the feed ({self.feed_mm_s:g} mm/s): the axis would reverse and friction would jump"))
        if self.chirp_per_stroke_s < 1.0:
            out.append(
                ("stroke_mm", f"{self.stroke_mm:g} mm at {self.feed_mm_s:g} mm/s is a {self.stroke_s:.3g} s stroke, which leaves {self.chirp_per_stroke_s:.3g} s of sweep "
                 f"after the settling ({self.pre_settle_s:g} s + {self.settle_s:g} s); need at least 1 s: a longer stroke or a shorter settle_s")
            )
        elif self.strokes(duration_s) < 1:
            d = self.duration_s if duration_s is None else duration_s
            out.append(("duration_s", f"{d:g} s holds no stroke of {self.stroke_s:.3g} s (with its {self.turn_s:.3g} s turnaround); need at least {self.stroke_s + 2 * self.turn_s + 0.5:.3g} s"))
        return out


@dataclass(frozen=True)
class MachineSpec:
    """A validated machine file. ``axes`` keeps the file's order (``"x"``, ``"y"``)."""

    name: str
    control_period_s: float
    axes: Mapping[str, AxisSpec]
    cutting: CuttingSpec
    encoder: EncoderSpec
    accelerometer: AccelerometerSpec
    frf_test: FrfTestSpec
    source: str
    sha256: str

    @property
    def ts(self) -> float:
        """Control period Ts in s (commands are held for one period; encoders sampled at 1/Ts)."""
        return self.control_period_s

    def nominal(self, axis: str):
        """Nominal model of ``axis`` (:class:`~workbench.lti.Discrete`, sampled at ``ts``)."""
        from workbench.lti import Discrete

        ax = self.axes[axis]
        return Discrete(ax.nominal_num, ax.nominal_den, self.ts)

    def nominal_tf(self, axis: str):
        """Nominal model of ``axis`` as a ``control.TransferFunction`` with ``dt = ts``."""
        import control

        ax = self.axes[axis]
        return control.TransferFunction(list(ax.nominal_num), list(ax.nominal_den), self.ts)


# --------------------------------------------------------------------------------------------
# Schema. Each field: key -> (kind, check). Kinds: "str", "num", "int", "numlist".
# Checks are (predicate, text) where text completes "expected a number ...".
# --------------------------------------------------------------------------------------------
_POS = (lambda v: v > 0, "> 0")
_NONNEG = (lambda v: v >= 0, ">= 0")
_ANY = (lambda v: True, "")

_TOP = {"name": ("str", _ANY), "control_period_s": ("num", _POS)}
_AXIS = {
    "nominal_num": ("numlist", _ANY),
    "nominal_den": ("numlist", _ANY),
    "mode_pole_hz": ("num", _POS),
    "mode_pole_damping": ("num", _POS),
    "mode_zero_hz": ("num", _POS),
    "mode_zero_damping": ("num", _NONNEG),
    "lag_tau_s": ("num", _NONNEG),
    "coulomb_mm": ("num", _NONNEG),
    "friction_v0_mm_s": ("num", _POS),
}
_CUTTING = {
    "spindle_rpm": ("num", _NONNEG),
    "flutes": ("int", _POS),
    "static_mm_per_30mm_s": ("num", _ANY),
    "harmonics": ("numlist", (lambda v: v > 0, "> 0")),
    "amplitude_mm_at_30mm_s": ("numlist", _NONNEG),
}
_ENCODER = {"resolution_mm": ("num", _POS)}
_ACCEL = {
    "sample_rate_hz": ("num", _POS),
    "noise_rms_m_s2": ("num", _NONNEG),
    "bias_m_s2": ("num", _ANY),
    "clock_offset_s": ("num", _ANY),
    "clock_drift_ppm": ("num", (lambda v: abs(v) < 1e5, "with |value| < 1e5")),
}
#: the longest swept-sine test (s): four hours at 500 Hz and the accelerometer's 2 kHz are ~2 GB of samples
MAX_TEST_S = 14400.0
_FRF = {
    "f_start_hz": ("num", _POS),
    "f_stop_hz": ("num", _POS),
    "duration_s": ("num", (lambda v: 0 < v <= MAX_TEST_S, f"in (0, {MAX_TEST_S:g}] s (a test of at most four hours: its samples are held in memory)")),
    "accel_amplitude_m_s2": ("num", _POS),
}
#: the feed-chirp keys' defaults (where a file has none), for help texts
FEED_CHIRP_DEFAULTS = {k: FrfTestSpec.__dataclass_fields__[k].default for k in ("feed_mm_s", "stroke_mm", "chirp_velocity_mm_s", "settle_s")}
#: optional keys of [frf_test] (the feed-chirp design; defaults in :class:`FrfTestSpec`)
_FRF_OPTIONAL = {
    "design": ("str", _ANY),
    "feed_mm_s": ("num", _POS),
    "stroke_mm": ("num", _POS),
    "chirp_velocity_mm_s": ("num", _POS),
    "settle_s": ("num", _NONNEG),
}
_TABLES = {"cutting": _CUTTING, "encoder": _ENCODER, "accelerometer": _ACCEL, "frf_test": _FRF}


class _Checker:
    """Reads values out of the parsed TOML, raising one-line errors that name file and key."""

    def __init__(self, label: str):
        self.label = label

    def fail(self, key: str, what: str) -> None:
        raise MachineFileError(f"{self.label}: {key}: {what}")

    def table(self, parent: Mapping[str, Any], key: str, path: str) -> Mapping[str, Any]:
        full = f"{path}.{key}" if path else key
        if key not in parent:
            self.fail(full, "missing table")
        value = parent[key]
        if not isinstance(value, Mapping):
            self.fail(full, f"expected a table [{full}], found {_show(value)}")
        return value

    def no_unknown(self, table: Mapping[str, Any], allowed: set[str], path: str) -> None:
        for key in table:
            if key not in allowed:
                close = difflib.get_close_matches(key, sorted(allowed), n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else f" (known keys: {', '.join(sorted(allowed))})"
                self.fail(f"{path}.{key}" if path else key, f"unknown key{hint}")

    def fields(self, table: Mapping[str, Any], schema: Mapping[str, tuple], path: str) -> dict[str, Any]:
        out = {}
        for key, (kind, (ok, text)) in schema.items():
            full = f"{path}.{key}" if path else key
            if key not in table:
                self.fail(full, f"missing key (expected {_kind_text(kind)})")
            out[key] = self.value(table[key], kind, ok, text, full)
        return out

    def value(self, raw: Any, kind: str, ok, text: str, full: str) -> Any:
        if kind == "str":
            if not isinstance(raw, str) or not raw.strip():
                self.fail(full, f"expected a non-empty string, found {_show(raw)}")
            return raw
        if kind == "numlist":
            if not isinstance(raw, list) or not raw:
                self.fail(full, f"expected a non-empty list of numbers, found {_show(raw)}")
            return tuple(self.value(v, "num", ok, text, f"{full}[{i}]") for i, v in enumerate(raw))
        if kind == "int":
            if isinstance(raw, bool) or not isinstance(raw, int):
                self.fail(full, f"expected an integer {text}".rstrip() + f", found {_show(raw)}")
        elif isinstance(raw, bool) or not isinstance(raw, int | float):
            self.fail(full, f"expected a number {text}".rstrip() + f", found {_show(raw)}")
        value = float(raw) if kind == "num" else int(raw)
        if not math.isfinite(value):
            self.fail(full, f"expected a finite number, found {raw!r}")
        if not ok(value):
            self.fail(full, f"expected a number {text}, found {raw!r}")
        return value


def _kind_text(kind: str) -> str:
    return {"str": "a string", "num": "a number", "int": "an integer", "numlist": "a list of numbers"}[kind]


def _show(value: Any) -> str:
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    return repr(value)


def parse_machine(data: Mapping[str, Any], *, label: str = "<machine>", sha256: str = "") -> MachineSpec:
    """Validate an already parsed machine description (the TOML as a dict).

    Raises :class:`MachineFileError` naming ``label`` and the key on the first problem found.
    """
    c = _Checker(label)
    c.no_unknown(data, set(_TOP) | {"axis"} | set(_TABLES), "")
    top = c.fields(data, _TOP, "")
    axes_table = c.table(data, "axis", "")
    if not axes_table:
        c.fail("axis", "expected at least one axis table such as [axis.x]")
    tables = {name: c.table(data, name, "") for name in _TABLES}
    for name, schema in _TABLES.items():
        allowed = set(schema) | ({f"phase_{a}_rad" for a in axes_table} if name == "cutting" else set()) | (set(_FRF_OPTIONAL) if name == "frf_test" else set())
        c.no_unknown(tables[name], allowed, name)

    axes: dict[str, AxisSpec] = {}
    for axis_name in axes_table:
        path = f"axis.{axis_name}"
        if not axis_name.isidentifier():
            c.fail(path, "axis names must be identifiers such as x or y")
        table = c.table(axes_table, axis_name, "axis")
        c.no_unknown(table, set(_AXIS), path)
        f = c.fields(table, _AXIS, path)
        _check_nominal(c, path, f["nominal_num"], f["nominal_den"])
        axes[axis_name] = AxisSpec(name=axis_name, **f)

    cut = c.fields(tables["cutting"], _CUTTING, "cutting")
    n_harm = len(cut["harmonics"])
    if len(cut["amplitude_mm_at_30mm_s"]) != n_harm:
        c.fail("cutting.amplitude_mm_at_30mm_s", f"expected {n_harm} values (one per harmonic), found {len(cut['amplitude_mm_at_30mm_s'])}")
    phases = {}
    for axis_name in axes:
        key = f"phase_{axis_name}_rad"
        phase = c.fields(tables["cutting"], {key: ("numlist", _ANY)}, "cutting")[key]
        if len(phase) != n_harm:
            c.fail(f"cutting.{key}", f"expected {n_harm} values (one per harmonic), found {len(phase)}")
        phases[axis_name] = phase

    frf = c.fields(tables["frf_test"], _FRF, "frf_test")
    present = {k: v for k, v in _FRF_OPTIONAL.items() if k in tables["frf_test"]}
    frf.update(c.fields(tables["frf_test"], present, "frf_test"))
    nyquist_hz = 0.5 / top["control_period_s"]
    if frf["f_stop_hz"] <= frf["f_start_hz"]:
        c.fail("frf_test.f_stop_hz", f"expected a number > f_start_hz = {frf['f_start_hz']}, found {frf['f_stop_hz']}")
    if frf["f_stop_hz"] >= nyquist_hz:
        c.fail("frf_test.f_stop_hz", f"expected a number below the controller's Nyquist frequency {nyquist_hz:g} Hz, found {frf['f_stop_hz']}")

    return MachineSpec(
        name=top["name"],
        control_period_s=top["control_period_s"],
        axes=axes,
        cutting=CuttingSpec(
            spindle_rpm=cut["spindle_rpm"],
            flutes=cut["flutes"],
            static_mm_per_30mm_s=cut["static_mm_per_30mm_s"],
            harmonics=cut["harmonics"],
            amplitude_mm_at_30mm_s=cut["amplitude_mm_at_30mm_s"],
            phase_rad=phases,
        ),
        encoder=EncoderSpec(**c.fields(tables["encoder"], _ENCODER, "encoder")),
        accelerometer=AccelerometerSpec(**c.fields(tables["accelerometer"], _ACCEL, "accelerometer")),
        frf_test=_frf_test(c, frf),
        source=label,
        sha256=sha256,
    )


def _frf_test(c: _Checker, fields: dict) -> FrfTestSpec:
    test = FrfTestSpec(**fields)
    for key, what in test.problems():
        c.fail(f"frf_test.{key}", what)
    return test


def _check_nominal(c: _Checker, path: str, num: tuple[float, ...], den: tuple[float, ...]) -> None:
    """The nominal model must be a stable, strictly proper position model."""
    import numpy as np

    if den[0] == 0.0:
        c.fail(f"{path}.nominal_den[0]", "the leading coefficient must be non-zero")
    num_trim = np.trim_zeros(np.asarray(num), "f")
    if num_trim.size == 0:
        c.fail(f"{path}.nominal_num", "all coefficients are zero")
    if num_trim.size >= len(den):
        c.fail(
            f"{path}.nominal_num",
            f"the model must be strictly proper (a position cannot jump with the command): numerator degree "
            f"{num_trim.size - 1} is not below denominator degree {len(den) - 1}",
        )
    poles = np.roots(den)
    if poles.size and np.max(np.abs(poles)) >= 1.0:
        worst = poles[np.argmax(np.abs(poles))]
        c.fail(f"{path}.nominal_den", f"the model must be stable: pole at z = {worst:.4g} has |z| = {abs(worst):.4g} >= 1")
    on_neg_axis = poles[(np.abs(poles.imag) < 1e-9) & (poles.real <= 0.0) & (np.abs(poles) > 1e-12)]
    if on_neg_axis.size:
        c.fail(
            f"{path}.nominal_den",
            f"pole at z = {on_neg_axis[0].real:.4g} on the negative real axis has no continuous-time ZOH equivalent",
        )
    if np.any(np.abs(poles) <= 1e-12):
        c.fail(f"{path}.nominal_den", "pole at z = 0 (a pure delay) has no continuous-time ZOH equivalent")


def load_machine(path: str | Path | None = None) -> MachineSpec:
    """Load and validate a machine file (default: the reference machine).

    Raises :class:`MachineFileError` if the file is missing, not TOML, or breaks the schema.
    The file is only read, never modified. ``MachineSpec.sha256`` is the file's hash.
    """
    p = Path(path) if path is not None else REFERENCE_MACHINE
    label = p.name
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise MachineFileError(f"{p}: machine file not found") from None
    except OSError as exc:
        raise MachineFileError(f"{p}: cannot read machine file: {exc.strerror}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise MachineFileError(f"{label}: not a UTF-8 text file (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise MachineFileError(f"{label}: not valid TOML: {exc}") from None
    return parse_machine(data, label=label, sha256=hashlib.sha256(raw).hexdigest())

"""Read and write run logs in any supported format; turn simulated runs into run logs."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from workbench.errors import LogSchemaError, OutputError
from workbench.ingest.files import sniff_format
from workbench.ingest.schema import RunLog, RunMeta

FORMATS = ("mcap", "parquet", "csv")
_SUFFIX = {".mcap": "mcap", ".parquet": "parquet", ".csv": "csv"}


def read_run(path: str | os.PathLike, *, accel: str | os.PathLike | None = None, salvage: bool = False, profile=None) -> RunLog:
    """Read a run log (MCAP, CSV or Parquet, recognized by content) and validate it.

    ``accel`` joins a separate accelerometer log (Klipper CSV, or an ``.accel.csv``/``.accel.parquet``
    table): it replaces the run's accelerometer stream. ``salvage`` keeps the valid prefix of a
    truncated or damaged MCAP file. ``profile`` (a built-in profile's name, a profile TOML file, or a
    :class:`~workbench.ingest.foreign.Profile`) reads a table another tool wrote, such as a CNC
    controller trace (:mod:`workbench.ingest.foreign`); a file that is no run log of the workbench's
    own is tried against the built-in profiles. The input files are only read.
    """
    from workbench.errors import LogFormatError

    if profile is not None:
        return _foreign_run(path, profile, accel)
    try:
        fmt = sniff_format(path)
    except LogFormatError:
        if Path(path).suffix.lower() == ".mcap" or not Path(path).is_file():
            raise
        return _foreign_run(path, None, accel)
    if fmt == "mcap":
        from workbench.ingest.mcap_io import read_mcap

        run = read_mcap(path, salvage=salvage)
    elif fmt in ("csv", "parquet"):
        from workbench.ingest.tabular import read_table_run

        run = read_table_run(path, fmt)
    else:
        raise LogSchemaError(
            f"{path}: a Klipper accelerometer log has no commands, so it is not a run on its own: join it to a run log with "
            f"--accel {Path(path).name}, or look at it with `workbench inspect` / `workbench spectrum`"
        )
    if accel is not None:
        run = join_accel(run, accel)
    return run


def _foreign_run(path, profile, accel) -> RunLog:
    """A table another tool wrote, read through a profile, as a run (commands and encoders)."""
    from workbench.ingest.foreign import read_foreign

    run = read_foreign(path, profile).to_run()
    if accel is not None:
        run = join_accel(run, accel)
    return run


def join_accel(run: RunLog, path: str | os.PathLike) -> RunLog:
    """Replace the accelerometer stream of ``run`` by the one in ``path`` (Klipper CSV or accel table)."""
    from workbench.files import sha256_file
    from workbench.ingest.schema import accel_channels
    from workbench.ingest.tabular import _table_channels, read_klipper, read_table

    fmt = sniff_format(path)
    where = str(path)
    warnings, digest = [], None
    if fmt == "klipper":
        t, acc, units = read_klipper(path, run.axes)
    elif fmt in ("csv", "parquet"):
        _, cols, warnings, digest = read_table(path, fmt)
        t, chans, units, _ = _table_channels(where, cols, accel_channels(run.axes), "t_dev_s")
        acc = {a: chans[f"accel_{a}"] for a in run.axes if f"accel_{a}" in chans}
    else:
        raise LogSchemaError(f"{where}: expected an accelerometer log (Klipper CSV or a table with t_dev_s), found {fmt}")
    missing = [a for a in run.axes if a not in acc]
    if missing:
        raise LogSchemaError(f"{where}: no accelerometer channel for axis {', '.join(missing)}")
    out = run.with_accel(np.asarray(t, dtype=np.float64), acc, units, where)
    out.sha256 = {**run.sha256, Path(path).name: digest or sha256_file(path)}  # a table's hash comes with its read
    out.warnings = warnings + out.warnings
    return out


def write_run(run: RunLog, path: str | os.PathLike, *, format: str | None = None, encoding: str = "block") -> list[Path]:
    """Write ``run`` atomically; the format comes from ``format`` or the suffix. Returns the files written."""
    path = Path(path)
    fmt = format or _SUFFIX.get(path.suffix.lower())
    if fmt not in FORMATS:
        raise OutputError(f"{path}: cannot tell the output format; use a suffix {', '.join(_SUFFIX)} or give one of {', '.join(FORMATS)}")
    if fmt == "mcap":
        from workbench.ingest.mcap_io import write_mcap

        write_mcap(run, path, encoding=encoding)
        return [path]
    from workbench.ingest.tabular import write_csv, write_parquet

    return (write_csv if fmt == "csv" else write_parquet)(run, path)


def from_simulated(
    sim,
    *,
    desired_mm: Mapping[str, np.ndarray] | None = None,
    spindle_rpm: float | None = None,
    test: str = "",
    tool: str = "",
    tolerance_mm: float | None = None,
    description: str = "",
    extra: Mapping[str, str] | None = None,
) -> RunLog:
    """A :class:`RunLog` of a :class:`~workbench.machine.SimulatedRun` (what a recorder on the machine would log).

    The logged channels are the ones a real machine has: commands, encoders, the accelerometer on
    its own clock. The simulation's truths (actual positions, accelerometer instants in controller
    time) are not in the log; the clock truth is kept in the metadata (``truth_clock_offset_s``,
    ``truth_clock_drift_ppm``) so that alignment can be checked against it.
    """
    spec = sim.machine
    axes = tuple(sim.command_mm)
    rpm = spindle_rpm if spindle_rpm is not None else (spec.cutting.spindle_rpm if sim.scenario == "machining" else 0.0)
    acc = spec.accelerometer
    on = sim.parts.clock_error
    meta = RunMeta(
        ts=spec.ts,
        scenario=sim.scenario,
        axes=axes,
        machine=spec.name,
        tool=tool,
        test=test,
        description=description,
        spindle_rpm=rpm,
        tolerance_mm=tolerance_mm,
        extra={
            "machine_sha256": spec.sha256,
            "simulated": "true",
            "seed": str(sim.seed),
            "parts": ",".join(sim.parts.enabled()) or "none",
            "truth_clock_offset_s": repr(acc.clock_offset_s if on else 0.0),
            "truth_clock_drift_ppm": repr(acc.clock_drift_ppm if on else 0.0),
            "accel_rate_hz": repr(acc.sample_rate_hz),
            **dict(extra or {}),
        },
    )
    n = sim.t_s.size
    run = RunLog(
        meta=meta,
        t_s=sim.t_s,
        command_mm={a: sim.command_mm[a] for a in axes},
        encoder_mm={a: sim.encoder_mm[a] for a in axes},
        desired_mm={a: np.asarray(desired_mm[a], dtype=np.float64) for a in axes} if desired_mm is not None else {},
        spindle_rpm=np.full(n, float(rpm)),
        accel_t_dev_s=sim.accel_t_dev_s,
        accel_m_s2={a: sim.accel_m_s2[a] for a in axes},
        units={},
        source="simulation",
        format="simulation",
    )
    from workbench.ingest.schema import validate_run

    validate_run(run, where="simulation")
    return run

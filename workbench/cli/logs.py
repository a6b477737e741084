"""``workbench inspect | view | convert``: what run logs hold, a Rerun recording of one, another format.

A table another tool wrote goes through :mod:`workbench.cli.foreign`."""

from __future__ import annotations

import sys

from workbench.cli.common import add_accel_flag, add_force_flag, add_profile_flag, add_salvage_flag, add_setting_flags, catalog_run, write_log
from workbench.cli.foreign import convert_foreign, inspect_foreign, is_foreign, view_foreign


def add_parsers(sub) -> None:
    """``inspect``, ``view`` and ``convert``."""
    from workbench.feedrate.settings import LIMITS

    inspect = sub.add_parser(
        "inspect",
        help="show what run logs hold: channels, rates, gaps, clock, metadata",
        description="Read run logs (MCAP, CSV, Parquet; recognized by content), validate them and print their "
        "channels, rates, duration, gaps and jitter, the accelerometer clock estimate and the metadata. A table another "
        "tool wrote (Klipper, a DAQ export, an FRF table, a CNC controller trace) is read through a profile (--profile, or "
        "recognized from the content; docs/profiles.md): the profile applied, the channels it maps and the columns it keeps, "
        "the measured sampling, and for a servo trace its tracking, lag, contour error and feed.",
    )
    inspect.add_argument("logs", nargs="+", metavar="LOG", help="run log files, or tables other tools wrote (read through a profile)")
    add_profile_flag(inspect)
    add_accel_flag(inspect)
    add_salvage_flag(inspect)
    inspect.add_argument("--no-clock", action="store_true", help="skip the accelerometer clock estimate")
    inspect.add_argument("--clock-drift-ppm", type=float, metavar="PPM", help="fix the clock drift (known from a longer run) and estimate the offset only")
    inspect.add_argument("--json", action="store_true", help="print one JSON document per log instead of text")
    inspect.set_defaults(func=_cmd_inspect)

    view = sub.add_parser(
        "view",
        help="turn a run log into a Rerun recording (.rrd) with a ready layout",
        description="Read a run log (MCAP, CSV, Parquet; validated), align the accelerometer clock, and write a Rerun "
        "recording with a blueprint: the toolpath desired and measured (colored by contour error), positions, errors, "
        "feed, accelerations, on the timelines time, sample and path_um. Written atomically; the input is never modified.",
    )
    view.add_argument("log", metavar="RUN|LOG", help="run log file, or the name of a run of datasets/catalog.toml (e.g. butterfly_air), or a table another tool wrote")
    add_profile_flag(view)
    view.add_argument("--save", metavar="FILE.rrd", help="output recording (default: beside the input, suffix .rrd)")
    view.add_argument("--spawn", action="store_true", help="also open the Rerun viewer (needs a display)")
    add_setting_flags(view, LIMITS, ["tolerance_mm"])  # the contour error shown red from here on
    add_accel_flag(view)
    add_salvage_flag(view)
    add_force_flag(view, "an existing output file")
    view.set_defaults(func=_cmd_view)

    convert = sub.add_parser(
        "convert",
        help="convert a run log to parquet, mcap or csv",
        description="Read a run log (validated) and write it in another format, atomically. The input is never modified.",
    )
    convert.add_argument("log", metavar="LOG", help="run log file, or a table another tool wrote (parquet keeps all of it; mcap and csv its commands and encoders)")
    add_profile_flag(convert)
    convert.add_argument("--to", required=True, choices=("parquet", "mcap", "csv"), help="output format")
    convert.add_argument("--encoding", choices=("block", "sample"), default="block", help="MCAP encoding (default block)")
    convert.add_argument("--out", metavar="FILE", help="output file (default: beside the input, new suffix)")
    add_accel_flag(convert)
    add_salvage_flag(convert)
    add_force_flag(convert, "an existing output file")
    convert.set_defaults(func=_cmd_convert)


def _cmd_inspect(args) -> int:
    import json
    from pathlib import Path

    from workbench.errors import ClockAlignmentError
    from workbench.ingest import read_run, validate_run
    from workbench.ingest.clock import estimate_clock

    for i, path in enumerate(args.logs):
        if args.accel is None and is_foreign(path, args.profile):
            if i and not args.json:
                print()
            inspect_foreign(path, args)
            continue
        run = read_run(path, accel=args.accel, salvage=args.salvage, profile=args.profile)
        q_ctrl, q_acc = validate_run(run, where=str(path))
        clock = clock_error = None
        if run.has_accel and not args.no_clock:
            try:
                clock = estimate_clock(run, drift_ppm=args.clock_drift_ppm)
            except ClockAlignmentError as exc:
                clock_error = str(exc)
        named = {Path(path).name: Path(path)} | ({Path(args.accel).name: Path(args.accel)} if args.accel else {})
        size = sum(named.get(n, Path(path).parent / n).stat().st_size for n in run.sha256)  # a joined log may lie elsewhere
        if args.json:
            print(json.dumps(_inspect_doc(path, run, q_ctrl, q_acc, clock, clock_error, size)))
            continue
        if i:
            print()
        _print_inspect(path, run, q_ctrl, q_acc, clock, clock_error, size)
    return 0


def _channel_stats(v):
    import numpy as np

    return {"min": float(np.min(v)), "max": float(np.max(v)), "rms": float(np.sqrt(np.mean(v**2)))}


def _inspect_doc(path, run, q_ctrl, q_acc, clock, clock_error, size) -> dict:
    from dataclasses import asdict

    from workbench.ingest.schema import INTERNAL_UNIT, accel_channels, controller_channels

    kinds = {c: k for c, (k, _) in {**controller_channels(run.axes), **accel_channels(run.axes)}.items()}

    def stream(q, cols):
        if q is None:
            return None
        d = asdict(q)
        d["gaps"] = [asdict(g) for g in q.gaps]
        d["rate_hz"] = q.rate_hz
        d["channels"] = {c: {"unit": INTERNAL_UNIT[kinds[c]], "declared_unit": run.units.get(c, INTERNAL_UNIT[kinds[c]]), **_channel_stats(v)} for c, v in cols.items()}
        return d

    doc = {
        "file": str(path),
        "format": run.format,
        "bytes": size,
        "sha256": run.sha256,
        "metadata": run.meta.to_strings(),
        "controller": stream(q_ctrl, run.controller_columns()),
        "accelerometer": stream(q_acc, run.accel_columns()),
        "clock": None if clock is None else {k: v for k, v in asdict(clock).items() if k != "segments"} | {"segments": [asdict(s) for s in clock.segments]},
        "clock_error": clock_error,
        "warnings": run.warnings,
    }
    return doc


def _print_inspect(path, run, q_ctrl, q_acc, clock, clock_error, size) -> None:
    from workbench.ingest.schema import INTERNAL_UNIT, accel_channels, controller_channels

    kinds = {c: k for c, (k, _) in {**controller_channels(run.axes), **accel_channels(run.axes)}.items()}
    m = run.meta
    files = ", ".join(f"{n} sha256 {h[:12]}" for n, h in run.sha256.items())
    print(f"{path}: {run.format} run log, {size / 1e6:.2f} MB ({files})")
    desc = [f"scenario {m.scenario}", f"Ts {m.ts * 1e3:g} ms", f"axes {','.join(m.axes)}"]
    for label, val in (("machine", m.machine), ("test", m.test), ("tool", m.tool)):
        if val:
            desc.append(f"{label} {val}")
    if m.spindle_rpm is not None:
        desc.append(f"spindle {m.spindle_rpm:g} rpm")
    if m.tolerance_mm is not None:
        desc.append(f"tolerance {m.tolerance_mm:g} mm")
    print("  run: " + "; ".join(desc))
    if m.description:
        print(f"  description: {m.description}")
    for q, cols, clock_name in ((q_ctrl, run.controller_columns(), "controller clock"), (q_acc, run.accel_columns(), "device clock")):
        if q is None:
            print("  accelerometer stream: none")
            continue
        gaps = "no gaps" if not q.gaps else f"{len(q.gaps)} gap{'s' if len(q.gaps) > 1 else ''}, longest {max(g.length_s for g in q.gaps) * 1e3:.4g} ms at t = {max(q.gaps, key=lambda g: g.length_s).t_s:.6f} s"
        print(
            f"  {q.name} stream: {q.samples} samples at {q.rate_hz:.6g} Hz ({clock_name}), {q.t_first_s:.6f} .. {q.t_last_s:.6f} s "
            f"({q.duration_s:.3f} s); jitter {q.jitter_rms * 100:.4f} % RMS; {gaps}"
        )
        for c, v in cols.items():
            st = _channel_stats(v)
            unit = INTERNAL_UNIT[kinds[c]]
            declared = run.units.get(c, unit)
            conv = f" (declared {declared})" if declared != unit else ""
            print(f"    {c:<10} [{unit}]{conv}  min {st['min']:.6g}  max {st['max']:.6g}  rms {st['rms']:.6g}")
    if clock is not None:
        print(f"  accelerometer clock: t_dev = offset + (1 + drift) t_s: {clock.summary()}")
        truth = (m.extra.get("truth_clock_offset_s"), m.extra.get("truth_clock_drift_ppm"))
        if all(truth):
            print(
                f"    simulation truth: offset {float(truth[0]) * 1e3:.4f} ms, drift {float(truth[1]):.3f} ppm "
                f"(errors {(clock.offset_s - float(truth[0])) * 1e6:+.1f} us, {clock.drift_ppm - float(truth[1]):+.2f} ppm)"
            )
    elif clock_error:
        print(f"  accelerometer clock: not estimated: {clock_error}")
    extra = {k: v for k, v in m.extra.items() if not k.startswith("truth_")}
    if extra:
        print("  metadata: " + ", ".join(f"{k}={v}" for k, v in extra.items()))
    for w in run.warnings:
        print(f"  warning: {w}")


def _cmd_view(args) -> int:
    import os
    import subprocess
    import time
    from pathlib import Path

    from workbench.errors import ClockAlignmentError, OutputError
    from workbench.files import atomic_outputs
    from workbench.ingest import read_run
    from workbench.ingest.clock import estimate_clock

    t0 = time.perf_counter()
    src = Path(args.log)
    if not src.exists() and src.suffix == "" and len(src.parts) == 1:  # a run of the catalogue by name
        src = catalog_run(args.log)
    out = Path(args.save) if args.save else src.with_suffix(".rrd")
    if out.suffix != ".rrd":
        raise OutputError(f"{out}: a Rerun recording needs the suffix .rrd")
    if out.exists() and not args.force:
        raise OutputError(f"{out} exists: --force replaces it, --save FILE.rrd writes elsewhere")
    if out.resolve() == src.resolve():
        raise OutputError(f"{out}: the output would replace the input")

    if args.accel is None and is_foreign(src, args.profile):
        with atomic_outputs(out) as (tmp,):
            size, seconds = view_foreign(src, tmp, args)
        print(f"wrote {out} ({size / 1e6:.1f} MB, {seconds:.1f} s of log, in {time.perf_counter() - t0:.1f} s); open it with: rerun {out}")
        return 0
    run = read_run(src, accel=args.accel, salvage=args.salvage)
    clock = None
    if run.has_accel:
        try:
            clock = estimate_clock(run)
        except ClockAlignmentError as exc:
            print(f"note: accelerometer left on its own clock: {exc}", file=sys.stderr)
    from workbench.viz.recording import run_log_recording

    with atomic_outputs(out) as (tmp,):
        size = run_log_recording(run, tmp, clock=clock, tolerance_mm=args.tolerance_mm)
    import shutil

    from workbench.viz.recording import rerun_executable

    exe = rerun_executable()
    viewer = "rerun" if exe is None or shutil.which("rerun") == exe else exe  # the venv's viewer when it is not on PATH
    print(f"wrote {out} ({size / 1e6:.1f} MB, {run.duration_s:.1f} s of run, in {time.perf_counter() - t0:.1f} s); open it with: {viewer} {out}")
    if args.spawn:
        from workbench.viz.recording import rerun_executable

        exe = rerun_executable()
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or not exe:
            print("note: no display (or no rerun viewer) here: open the file on a machine with one", file=sys.stderr)
        else:
            subprocess.Popen([exe, str(out)])
    return 0


def _cmd_convert(args) -> int:
    from pathlib import Path

    from workbench.errors import OutputError
    from workbench.ingest import read_run

    src = Path(args.log)

    if args.accel is None and is_foreign(src, args.profile):
        return convert_foreign(src, args)
    run = read_run(src, accel=args.accel, salvage=args.salvage)
    out = Path(args.out) if args.out else src.with_suffix("." + args.to)
    inputs = {src.resolve()} | {(src.parent / n).resolve() for n in run.sha256}
    from workbench.ingest.tabular import companion

    targets = [out] + ([companion(out)] if args.to != "mcap" and run.has_accel else [])
    for t in targets:
        if t.resolve() in inputs:
            raise OutputError(f"{t}: is an input of this conversion; choose another --out (inputs are never modified)")
    for w in run.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"read {src} ({run.format}, {run.duration_s:.3f} s, {run.t_s.size} controller samples"
          f"{f', {run.accel_t_dev_s.size} accelerometer samples' if run.has_accel else ''})")
    write_log(run, out, args.to, args.encoding, args.force)
    return 0

"""The ``workbench`` command.

Argument parsing imports nothing heavy (``--help`` and ``--version`` are instant); each command
imports what it needs when it runs. A :class:`~workbench.errors.WorkbenchError` becomes a one-line
``error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import math
import sys

from workbench import __version__

PART_NAMES = ("mode", "lag", "friction", "cutting", "accel_noise", "accel_bias", "clock_error", "quantization")


class _Parser(argparse.ArgumentParser):
    """Argument errors in one line (what is wrong, and where the help is), exit status 2."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see `{self.prog} --help`)\n")


def _build_parser() -> argparse.ArgumentParser:
    from workbench.cli_logs import add_parsers as add_log_parsers
    from workbench.cli_logs import add_profile_flag
    from workbench.feedrate.settings import LIMITS
    from workbench.identify.settings import IDENTIFY
    from workbench.machine.spec import FEED_CHIRP_DEFAULTS, FRF_DESIGNS

    parser = _Parser(
        prog="workbench",
        description="feedrate-twin workbench: digital twin of CNC feed drives for feedrate optimization.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    machine = sub.add_parser("machine", help="inspect simulated-machine files")
    msub = machine.add_subparsers(dest="machine_command", metavar="SUBCOMMAND")
    check = msub.add_parser(
        "check",
        help="validate a machine file and print its axis dynamics",
        description="Validate a machine file (schema of datasets/machines/reference_machine.toml) and print "
        "the poles of each axis: nominal model, continuous equivalent, structural mode and lag.",
    )
    check.add_argument("file", nargs="?", help="machine file (default: the reference machine)")
    check.set_defaults(func=_cmd_machine_check)

    simulate = sub.add_parser("simulate", help="run test signals on the simulated machine")
    ssub = simulate.add_subparsers(dest="simulate_command", metavar="SUBCOMMAND")
    frf = ssub.add_parser(
        "frf",
        help="swept-sine FRF test of each axis; prints a summary",
        description="Simulate the swept-sine identification test ([frf_test] of the machine file) on each axis "
        "in turn, with the encoders and accelerometers as specified, and print a summary.",
    )
    frf.add_argument("--machine", metavar="FILE", help="machine file (default: the reference machine)")
    frf.add_argument("--axis", action="append", metavar="AXIS", help="axis to test (repeatable; default: every axis)")
    frf.add_argument("--nominal-only", action="store_true", help="switch every non-nominal part off")
    frf.add_argument(
        "--without",
        metavar="PART[,PART]",
        default="",
        help=f"switch parts off: {', '.join(PART_NAMES)}",
    )
    frf.add_argument("--duration-s", type=float, metavar="S", help="test length (default: the file's frf_test.duration_s)")
    frf.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    frf.add_argument("--design", choices=FRF_DESIGNS, help="test design (default: the file's frf_test.design, chirp if it has none): "
                     "feed-chirp rides the chirp on a constant feed so that the axis does not reverse (a machine with friction)")
    frf.add_argument("--feed-mm-s", type=float, metavar="V", help=f"feed-chirp: the feed (default: the file's, else {FEED_CHIRP_DEFAULTS['feed_mm_s']:g})")
    frf.add_argument("--stroke-mm", type=float, metavar="L", help=f"feed-chirp: travel of a stroke (default: the file's, else {FEED_CHIRP_DEFAULTS['stroke_mm']:g})")
    frf.add_argument("--chirp-velocity-mm-s", type=float, metavar="V",
                     help=f"feed-chirp: the chirp's commanded velocity amplitude (default: the file's, else {FEED_CHIRP_DEFAULTS['chirp_velocity_mm_s']:g}); "
                     "keep it below the feed over the largest resonant gain")
    frf.add_argument("--settle-s", type=float, metavar="S", help=f"feed-chirp: constant feed before and after each piece of the sweep (default: the file's, else {FEED_CHIRP_DEFAULTS['settle_s']:g})")
    _output_args(frf, what="write each axis's test as a run log frf_<axis>.<format> into DIR (created if needed)", dir_=True)
    frf.set_defaults(func=_cmd_simulate_frf)

    bfly = ssub.add_parser(
        "butterfly",
        help="the butterfly toolpath at a curvature-limited feed; writes a run log",
        description="Plan a curvature-limited trapezoidal feed along the butterfly toolpath "
        "(datasets/paths/butterfly_nurbs.json), run it on the simulated machine (command = desired), "
        "print a summary and optionally write the run log.",
    )
    bfly.add_argument("--machine", metavar="FILE", help="machine file (default: the reference machine)")
    bfly.add_argument("--scenario", choices=("air", "machining"), default="air", help="air cutting or machining (default air)")
    bfly.add_argument("--v-max-mm-s", type=_positive_float, default=15.0, help="feed limit (default 15 mm/s)")
    bfly.add_argument("--a-max-m-s2", type=_positive_float, default=0.5, help="tangential and centripetal acceleration limit (default 0.5 m/s2)")
    bfly.add_argument("--nominal-only", action="store_true", help="switch every non-nominal part off")
    bfly.add_argument("--seed", type=int, default=1, help="seed of the sensor noise (default 1)")
    _output_args(bfly, what="write the run log to FILE (format from the suffix, or --format)", dir_=False)
    bfly.set_defaults(func=_cmd_simulate_butterfly)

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
    inspect.add_argument("--accel", metavar="FILE", help="separate accelerometer log to join (Klipper CSV or .accel table)")
    inspect.add_argument("--salvage", action="store_true", help="keep the readable prefix of a truncated or damaged MCAP file")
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
    view.add_argument("--accel", metavar="FILE", help="separate accelerometer log to join (Klipper CSV or .accel table)")
    view.add_argument("--salvage", action="store_true", help="keep the readable prefix of a truncated or damaged MCAP file")
    view.add_argument("--force", action="store_true", help="replace an existing output file")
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
    convert.add_argument("--accel", metavar="FILE", help="separate accelerometer log to join (Klipper CSV or .accel table)")
    convert.add_argument("--salvage", action="store_true", help="keep the readable prefix of a truncated or damaged MCAP file")
    convert.add_argument("--force", action="store_true", help="replace an existing output file")
    convert.set_defaults(func=_cmd_convert)

    ident = sub.add_parser(
        "identify",
        help="identify axis models G(z) from a swept-sine test log",
        description="Identify the discrete axis model G(z) at the controller period from a swept-sine test log "
        "(commanded acceleration in, measured gantry acceleration out): clock alignment, Welch FRF (H1, coherence), "
        "Sanathanan-Koerner fit, and a sampled-data refinement of the continuous model behind the ZOH. Writes the model "
        "(JSON) and a Bode figure beside it.",
    )
    ident.add_argument("log", metavar="LOG", help="run log file (MCAP, CSV, Parquet), or a table another tool wrote with commands and encoders")
    add_profile_flag(ident)
    ident.add_argument("--axis", default="auto", metavar="AXIS", help="axis to identify, 'all', or 'auto' (default: every axis the test excites)")
    add_setting_flags(ident, IDENTIFY, ["orders", "band_hz"])
    ident.add_argument("--out", metavar="FILE", help="model file (default model.json; with several axes model_<axis>.json)")
    ident.add_argument("--plot", choices=("svg", "png", "none"), default="svg", help="Bode figure beside the model (default svg)")
    ident.add_argument("--scan", action="store_true", help="also fit orders (n-1,n) and (n,n), n = 1..8, and print the fit error against order")
    add_setting_flags(ident, IDENTIFY, ["method", "segment_s", "overlap", "window", "min_coherence", "weighting", "encoder_resolution_mm", "static_gain"])
    ident.add_argument("--max-gap-ms", type=float, default=IDENTIFY.max_gap_s * 1e3, help=f"longest gap allowed in either stream, ms (default {IDENTIFY.max_gap_s * 1e3:g})")
    add_setting_flags(ident, IDENTIFY, ["clock_drift_ppm"])
    ident.add_argument("--accel", metavar="FILE", help="separate accelerometer log to join (Klipper CSV or .accel table)")
    ident.add_argument("--force", action="store_true", help="replace existing output files")
    ident.set_defaults(func=_cmd_identify)

    run = sub.add_parser(
        "run",
        help="run a declarative pipeline (pipelines/*.toml) and write its report",
        description="Validate a pipeline file (format: pipelines/README.md), run its steps in order with a step cache "
        "(an unchanged step is not run again), and write DIR/index.html, DIR/report.md and DIR/metrics.json. "
        "Nothing is written if the file is invalid or a step fails.",
    )
    run.add_argument("pipeline", metavar="PIPELINE.toml", help="pipeline file")
    run.add_argument("--out", metavar="DIR", help="report folder (default reports/<pipeline name>; a previous report there is replaced)")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="STEP.KEY=VALUE", help="override a parameter or input of a step (TOML value; repeatable)")
    run.add_argument("--machine", metavar="FILE.toml", help="a machine file that replaces the machine of every step that has one (the simulated tests, the nominal models, "
                     "the plans and the truth behind the oracle); schema: datasets/machines/reference_machine.toml")
    run.add_argument("--no-cache", action="store_true", help="recompute every step (the cache is refreshed)")
    run.add_argument("--cache-dir", metavar="DIR", help="step cache (default $WORKBENCH_CACHE_DIR, else ~/.cache/feedrate-twin)")
    run.add_argument("--check", action="store_true", help="validate the pipeline and print its steps in run order; run nothing")
    run.add_argument("--jobs", type=_positive_int, metavar="N", help="steps computed at once, each in a process of its own (default: one per core; "
                     "1: all in this process). The results are the same for any N but for the last digits of ill-conditioned fits "
                     "(the order scan's highest orders differ between runs, N = 1 too: docs/develop.md)")
    run.set_defaults(func=_cmd_run)

    sweep = sub.add_parser(
        "sweep",
        help="run a pipeline over a grid of settings or a set of logs, as Dask tasks",
        description="Run the pipeline of SWEEP.toml once per point of its [grid] (or per file of its [logs]) as Dask tasks, "
        "on a local cluster (one worker per core) or on an existing one (--scheduler), through the same runner and step "
        "cache: a failing point is recorded with its error, a sweep run again resumes from the cache. Writes "
        "DIR/results.parquet (one row per point) and a summary report DIR/index.html, report.md, metrics.json. "
        "Format: pipelines/README.md, \"Sweeps\".",
    )
    sweep.add_argument("sweep", metavar="SWEEP.toml", help="sweep file")
    sweep.add_argument("--out", metavar="DIR", help="output folder (default reports/<sweep name>; a previous sweep's output there is replaced)")
    sweep.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786 (default: a local cluster)")
    sweep.add_argument("--workers", type=int, metavar="N", help="workers of the local cluster (default: one per core)")
    sweep.add_argument("--memory-limit", metavar="SIZE", help="memory per worker of the local cluster, e.g. 2GiB (default: the machine's memory shared out)")
    sweep.add_argument("--serial", action="store_true", help="run the points one after the other in this process (no engine)")
    sweep.add_argument("--no-cache", action="store_true", help="recompute every step of every point")
    sweep.add_argument("--cache-dir", metavar="DIR", help="step cache (default $WORKBENCH_CACHE_DIR, else ~/.cache/feedrate-twin); on a cluster: storage every worker sees")
    sweep.add_argument("--check", action="store_true", help="validate the sweep file and print its points; run nothing")
    sweep.set_defaults(func=_cmd_sweep)

    add_log_parsers(sub, _band)

    steps = sub.add_parser(
        "steps",
        help="list the pipeline step functions, their inputs and parameters",
        description="List the step functions a pipeline file can name, with their inputs, parameters (type, default, unit) and what they produce.",
    )
    steps.add_argument("name", nargs="?", help="show one step function")
    steps.set_defaults(func=_cmd_steps)

    datasets = sub.add_parser("datasets", help="the example logs of datasets/ and their catalog")
    dsub = datasets.add_subparsers(dest="datasets_command", metavar="SUBCOMMAND")
    dbuild = dsub.add_parser("build", help="regenerate the example logs and datasets/catalog.toml (deterministic)")
    dbuild.add_argument("--out", metavar="DIR", help="directory (default: the repository's datasets/)")
    dbuild.set_defaults(func=_cmd_datasets_build)
    dcheck = dsub.add_parser("check", help="verify the example logs against datasets/catalog.toml")
    dcheck.add_argument("--dir", metavar="DIR", help="directory (default: the repository's datasets/)")
    dcheck.set_defaults(func=_cmd_datasets_check)
    return parser


def _output_args(p: argparse.ArgumentParser, *, what: str, dir_: bool) -> None:
    p.add_argument("--out", metavar="DIR" if dir_ else "FILE", help=what)
    p.add_argument("--format", choices=("mcap", "parquet", "csv"), help="log format (default mcap" + (")" if dir_ else ", or from the suffix)"))
    p.add_argument("--encoding", choices=("block", "sample"), default="block", help="MCAP encoding (default block)")
    p.add_argument("--force", action="store_true", help="replace existing output files")


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        # a group without its subcommand: show that group's help
        target = {"machine": "machine", "simulate": "simulate", "datasets": "datasets"}.get(args.command or "")
        if target:
            parser.parse_args([target, "--help"])
        parser.print_help()
        return 0
    from workbench.errors import WorkbenchError

    try:
        return func(args) or 0
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `workbench inspect LOG | head`: stop quietly (before OSError: it is one)
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except OSError as exc:  # a file or folder the user named that the system refuses: one line
        import errno

        if exc.errno not in (errno.EACCES, errno.EPERM, errno.ENOENT, errno.EISDIR, errno.ENOTDIR, errno.ENAMETOOLONG, errno.EROFS, errno.ENOSPC, errno.EEXIST):
            raise
        name = str(exc.filename) if exc.filename is not None else ""
        print(f"error: {name[:120] + '…' if len(name) > 120 else name}: {exc.strerror or exc}", file=sys.stderr)
        return 2


# ----------------------------------------------------------------------------------------------
def _cmd_machine_check(args) -> int:
    import numpy as np

    from workbench.machine import build_axis, load_machine

    spec = load_machine(args.file)
    print(f"{spec.source}: valid machine file {spec.name!r} (sha256 {spec.sha256[:12]})")
    print(f"  Ts = {spec.ts * 1e3:g} ms, axes: {', '.join(spec.axes)}")
    for name, ax in spec.axes.items():
        nominal = build_axis(ax, spec.ts, mode=False, lag=False)
        full = build_axis(ax, spec.ts)
        print(f"  axis {name}:")
        print(f"    nominal (Eq. 16) poles |z|: {_fmt(np.sort(np.abs(np.roots(ax.nominal_den))))}; DC gain {nominal.dc_gain:.5f}")
        print(f"    continuous equivalent (inverse ZOH): {_modes(nominal.s)}")
        print(
            f"    structural mode {ax.mode_pole_hz:g} Hz (zeta {ax.mode_pole_damping:g}) / zero {ax.mode_zero_hz:g} Hz "
            f"(zeta {ax.mode_zero_damping:g}); lag tau {ax.lag_tau_s * 1e3:g} ms; Coulomb {ax.coulomb_mm:g} mm"
        )
        print(f"    true axis: {full.order} modes, relative degree {_relative_degree(full)}; DC gain {full.dc_gain:.5f}")
    c = spec.cutting
    harmonics = ", ".join(f"{h:g}x = {h * c.spindle_rpm / 60:.2f} Hz" for h in c.harmonics)
    print(f"  cutting (machining runs): {c.spindle_rpm:g} rpm, harmonics {harmonics}")
    a = spec.accelerometer
    print(
        f"  accelerometer: {a.sample_rate_hz:g} Hz, noise {a.noise_rms_m_s2:g} m/s2 RMS, bias {a.bias_m_s2:g} m/s2, "
        f"clock offset {a.clock_offset_s * 1e3:g} ms, drift {a.clock_drift_ppm:g} ppm"
    )
    return 0


def _fmt(values) -> str:
    return ", ".join(f"{v:.4g}" for v in values)


def _modes(s) -> str:
    import numpy as np

    parts = []
    for si in sorted(s, key=abs):
        wn = abs(si)
        if abs(si.imag) > 1e-9 * wn:
            parts.append(f"{wn / (2 * np.pi):.1f} Hz (zeta {-si.real / wn:.3f})")
        else:
            parts.append(f"real {wn / (2 * np.pi):.1f} Hz")
    return ", ".join(parts)


def _relative_degree(m) -> int:
    return 1 if abs(m.cb) > 1e-9 else 2 if abs(m.cab) > 1e-6 else 3


def _cmd_simulate_frf(args) -> int:
    import time
    from pathlib import Path

    import numpy as np

    from workbench.errors import OutputError, SimulationInputError
    from workbench.ingest.simulated import frf_test_spec, simulated_frf_test
    from workbench.machine import Parts, load_machine

    t_start = time.perf_counter()
    spec = load_machine(args.machine)
    parts = Parts.nominal_only() if args.nominal_only else Parts()
    without = [p.strip() for p in args.without.split(",") if p.strip()]
    parts = parts.without(*without)
    axes = args.axis or list(spec.axes)
    for a in axes:
        if a not in spec.axes:
            raise SimulationInputError(f"--axis {a}: not an axis of {spec.source} (axes: {', '.join(spec.axes)})")
    test = frf_test_spec(spec, design=args.design, feed_mm_s=args.feed_mm_s, stroke_mm=args.stroke_mm, chirp_velocity_mm_s=args.chirp_velocity_mm_s, settle_s=args.settle_s)
    duration = test.duration_s if args.duration_s is None else args.duration_s
    from workbench.machine.spec import MAX_TEST_S

    if not (0 < duration <= MAX_TEST_S):  # before anything is printed or simulated
        raise SimulationInputError(f"--duration-s {duration:g}: expected a test length in (0, {MAX_TEST_S:g}] s (at most four hours: its samples are held in memory)")
    for key, what in test.problems(duration):
        raise SimulationInputError(f"{'--' + key.replace('_', '-') if key != 'duration_s' else '--duration-s'}: {what}")
    feed_flags = [f"--{k.replace('_', '-')}" for k in ("feed_mm_s", "stroke_mm", "chirp_velocity_mm_s", "settle_s") if getattr(args, k) is not None]
    if feed_flags and test.design != "feed-chirp":
        print(f"warning: {', '.join(feed_flags)} only shape a feed-chirp test; this one is a {test.design} (--design feed-chirp)", file=sys.stderr)
    fmt = args.format or "mcap"
    out = Path(args.out) if args.out else None
    if out is not None:
        _check_out_dir(out, "--out")
        from workbench.ingest.tabular import companion

        targets = [out / f"frf_{a}.{fmt}" for a in axes]
        targets += [companion(t) for t in targets] if fmt != "mcap" else []
        existing = [str(t) for t in targets if t.exists()]
        if existing and not args.force:
            raise OutputError(f"{existing[0]}: exists; use --force to replace it")
    print(f"machine {spec.name!r} ({spec.source}, sha256 {spec.sha256[:12]}), Ts = {spec.ts * 1e3:g} ms")
    print(f"parts on: {', '.join(parts.enabled()) or 'none (nominal only)'}")
    if test.design == "feed-chirp":
        print(
            f"feed-chirp test: {test.f_start_hz:g}-{test.f_stop_hz:g} Hz sweep riding on {test.feed_mm_s:g} mm/s, {test.strokes(duration)} stroke{'s' if test.strokes(duration) != 1 else ''} of "
            f"{test.stroke_mm:g} mm ({test.chirp_per_stroke_s:.3g} s of sweep each, settle {test.settle_s:g} s), chirp velocity {test.chirp_velocity_mm_s:g} mm/s "
            f"(acceleration up to {test.accel_amplitude_m_s2:g} m/s2), {test.length_s(duration):.4g} s per axis (the whole strokes in {duration:g} s), seed {args.seed}"
        )
    else:
        print(f"swept-sine test: {test.f_start_hz:g}-{test.f_stop_hz:g} Hz log chirp, {test.accel_amplitude_m_s2:g} m/s2, {duration:g} s per axis, seed {args.seed}")
    logs = []
    for a in axes:  # every axis first: nothing is written unless all succeed
        t0 = time.perf_counter()
        command, log = simulated_frf_test(spec, a, parts=parts, seed=args.seed, duration_s=args.duration_s, test=test, name=f"frf:{a}")
        wall = time.perf_counter() - t0
        acc = log.accel_m_s2[a]
        cmd = log.command_mm[a]
        err = log.encoder_mm[a] - cmd
        dt_dev = np.diff(log.accel_t_dev_s)
        print(f"\naxis {a}: {log.duration_s:g} s simulated in {wall:.2f} s ({log.duration_s / wall:.0f}x real time)")
        print(f"  command      {np.min(cmd):.3f} to {np.max(cmd):.3f} mm, commanded accel peak {np.max(np.abs(command.accel_mm_s2)) * 1e-3:.3f} m/s2")
        print(f"  encoder      {log.t_s.size} samples at {1 / spec.ts:g} Hz, tracking error RMS {np.sqrt(np.mean(err**2)) * 1e3:.1f} um, peak {np.max(np.abs(err)) * 1e3:.1f} um")
        print(
            f"  accelerometer {acc.size} samples, RMS {np.sqrt(np.mean(acc**2)):.3f} m/s2, peak {np.max(np.abs(acc)):.3f} m/s2; "
            f"stamps {log.accel_t_dev_s[0] * 1e3:.2f} ms..{log.accel_t_dev_s[-1]:.4f} s (device clock, step {np.median(dt_dev) * 1e3:.3f} ms), "
            f"true rate {spec.accelerometer.sample_rate_hz * (1 + float(log.meta.extra['truth_clock_drift_ppm']) * 1e-6):.4f} Hz"
        )
        if command.windows:
            print(f"  {len(command.windows)} analysis windows at constant feed, {np.mean([b - a0 for a0, b in command.windows]) * spec.ts:.3g} s each")
            from workbench.identify.axis import reversals

            rev = reversals(log.encoder_mm[a], spec.ts, step_mm=spec.encoder.resolution_mm)
            inside = sum(int(np.sum((rev >= a0) & (rev < b))) for a0, b in command.windows)
            if inside:
                print(
                    f"warning: axis {a} reverses {inside} times inside the analysis windows (friction jumps there): its response at a resonance "
                    f"outruns the feed; lower --chirp-velocity-mm-s ({test.chirp_velocity_mm_s:g}) below the feed over the resonant gain, or raise the feed",
                    file=sys.stderr,
                )
        for b in spec.axes:
            if b != a:
                print(f"  axis {b} (held at 0): accelerometer RMS {np.sqrt(np.mean(log.accel_m_s2[b] ** 2)):.3f} m/s2")
        logs.append((a, log))
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for a, log in logs:
            _write_log(log, out / f"frf_{a}.{fmt}", fmt, args.encoding, args.force)
    print(f"\ndone in {time.perf_counter() - t_start:.1f} s")
    return 0


def _check_out_dir(folder, flag: str) -> None:
    """Before any long work: ``folder`` can be created (its first existing ancestor is a folder)."""
    from pathlib import Path

    from workbench.errors import OutputError

    p = Path(folder)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{flag} {folder}: exists and is not a directory")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"{flag} {folder}: {parent} is a file, not a directory")
            break


def _write_log(log, path, fmt, encoding, force) -> None:
    from pathlib import Path

    from workbench.errors import OutputError
    from workbench.ingest import write_run
    from workbench.ingest.tabular import companion

    path = Path(path)
    targets = [path] + ([companion(path)] if fmt != "mcap" and log.has_accel else [])
    existing = [str(t) for t in targets if t.exists()]
    if existing and not force:
        raise OutputError(f"{existing[0]}: exists; use --force to replace it")
    files = write_run(log, path, format=fmt, encoding=encoding)
    for f in files:
        print(f"  wrote {f} ({f.stat().st_size / 1e6:.2f} MB{', ' + encoding + ' encoding' if fmt == 'mcap' else ''})")


def _cmd_simulate_butterfly(args) -> int:
    import time

    import numpy as np

    from workbench.feedrate import curvature_limited
    from workbench.ingest import from_simulated
    from workbench.machine import Parts, load_machine, simulate_run
    from workbench.path.nurbs import butterfly

    t0 = time.perf_counter()
    spec = load_machine(args.machine)
    path = butterfly()
    a = args.a_max_m_s2 * 1e3
    prof = curvature_limited(path, ts=spec.ts, v_max_mm_s=args.v_max_mm_s, a_max_mm_s2=a, a_lat_mm_s2=a)
    parts = Parts.nominal_only() if args.nominal_only else Parts()
    sim = simulate_run(spec, prof.x_d, parts=parts, scenario=args.scenario, seed=args.seed)
    print(f"butterfly toolpath: {path.length_mm:.3f} mm; feed <= {args.v_max_mm_s:g} mm/s, accel <= {args.a_max_m_s2:g} m/s2 (tangential and centripetal)")
    print(f"motion {prof.duration_s:.3f} s ({sim.t_s.size} samples), simulated in {sim.wall_s:.2f} s; scenario {args.scenario}")
    for ax in spec.axes:
        err = sim.encoder_mm[ax] - prof.x_d[ax]
        print(f"  axis {ax}: tracking error (encoder - desired) RMS {np.sqrt(np.mean(err**2)) * 1e3:.1f} um, peak {np.max(np.abs(err)) * 1e3:.1f} um")
    ex = sim.encoder_mm["x"] - prof.x_d["x"]
    ey = sim.encoder_mm["y"] - prof.x_d["y"]
    th = path.theta(prof.p)
    contour = np.abs(-np.sin(th) * ex + np.cos(th) * ey)
    print(f"  contour error (normal to the path, first order) peak {contour.max() * 1e3:.1f} um")
    if args.out:
        log = from_simulated(
            sim, desired_mm=prof.x_d, test="butterfly", tolerance_mm=0.15,
            description=f"butterfly, {args.scenario}, curvature-limited feed V {args.v_max_mm_s:g} mm/s A {args.a_max_m_s2:g} m/s2",
        )
        from pathlib import Path

        out = Path(args.out)
        fmt = args.format or {".parquet": "parquet", ".csv": "csv"}.get(out.suffix.lower(), "mcap")
        _write_log(log, out, fmt, args.encoding, args.force)
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


# ----------------------------------------------------------------------------------------------
def _cmd_inspect(args) -> int:
    import json
    from pathlib import Path

    from workbench.errors import ClockAlignmentError
    from workbench.ingest import read_run, validate_run
    from workbench.ingest.clock import estimate_clock

    from workbench.cli_logs import inspect_foreign, is_foreign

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
    from workbench.ingest import read_run
    from workbench.ingest.clock import estimate_clock
    from workbench.files import atomic_outputs

    t0 = time.perf_counter()
    src = Path(args.log)
    if not src.exists() and src.suffix == "" and len(src.parts) == 1:  # a run of the catalogue by name
        src = _catalog_run(args.log)
    out = Path(args.save) if args.save else src.with_suffix(".rrd")
    if out.suffix != ".rrd":
        raise OutputError(f"{out}: a Rerun recording needs the suffix .rrd")
    if out.exists() and not args.force:
        raise OutputError(f"{out} exists: --force replaces it, --save FILE.rrd writes elsewhere")
    if out.resolve() == src.resolve():
        raise OutputError(f"{out}: the output would replace the input")
    from workbench.cli_logs import is_foreign, view_foreign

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


def _catalog_run(name: str):
    """The log file of the run ``name`` in datasets/catalog.toml."""
    from workbench.errors import WorkbenchError
    from workbench.catalog import DATASETS_DIR, load_catalog

    runs = {d["name"]: DATASETS_DIR / d["file"] for d in load_catalog().get("dataset", [])}
    if name not in runs:
        known = ", ".join(sorted(runs)) or "none"
        raise WorkbenchError(f"{name}: no such file, and no run of that name in the catalogue (runs: {known})")
    return runs[name]


def _cmd_convert(args) -> int:
    from pathlib import Path

    from workbench.errors import OutputError
    from workbench.ingest import read_run

    src = Path(args.log)
    from workbench.cli_logs import convert_foreign, is_foreign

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
    _write_log(run, out, args.to, args.encoding, args.force)
    return 0


def _positive_float(text: str) -> float:
    """A flag's positive finite number, refused as the user typed it (argparse names the flag)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, found {text}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, found {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, found {v}")
    return v


def add_setting_flags(parser, settings, names, *, skip_help_default: bool = False) -> None:
    """Flags ``--NAME-WITH-DASHES`` for the fields ``names`` of a settings class or instance
    (:mod:`workbench.settings`): type, default, choices and help from the one declaration; a value
    outside the setting's range is refused by argparse (one line, exit 2). A list setting is given as
    ``A,B`` and reaches the command as that text (see :func:`_pair`)."""
    from workbench.settings import SettingError, check, specs

    all_specs = specs(settings)
    for name in names:
        s = all_specs[name]
        base = s.kind.split("[")[0]
        is_list = s.kind.endswith("]")
        conv = {"int": int, "float": float, "str": str}[base]

        def typed(text, s=s, conv=conv):
            try:
                v = conv(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected {'an integer' if conv is int else 'a number'}, found {text!r}") from None
            try:
                return check(settings, s.name, v)
            except SettingError as exc:
                raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[1]) from None

        default = ",".join(f"{v:g}" for v in s.default) if is_list and s.default is not None else s.default
        shown = "" if default is None or skip_help_default else f" (default {default})"
        unit = f", {s.unit}" if s.unit else ""
        kw = {"default": default, "help": f"{s.doc}{unit}{shown}"}
        if is_list:
            kw["metavar"] = "A,B" if s.kind.endswith("[2]") else "A,..."
        elif s.choices:
            kw["choices"] = s.choices
        else:
            kw["type"] = typed
            kw["metavar"] = name.upper().split("_")[-1] if base != "str" else None
        parser.add_argument("--" + name.replace("_", "-"), **{k: v for k, v in kw.items() if v is not None or k == "default"})


def _band(text: str) -> tuple[float, float]:
    """``A,B`` (Hz) with 0 <= A < B, for argparse (its error is one line and exit status 2)."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected two frequencies in Hz separated by a comma, e.g. 20,200") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
        raise argparse.ArgumentTypeError(f"{text!r}: expected 0 <= A < B (Hz)")
    return lo, hi


def _pair(text: str, what: str, kind):
    from workbench.errors import IdentificationError

    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return kind(parts[0]), kind(parts[1])
    except ValueError:
        raise IdentificationError(f"--{what} {text!r}: expected two {'integers' if kind is int else 'numbers'} separated by a comma") from None


def _cmd_identify(args) -> int:
    import time
    from pathlib import Path

    import numpy as np

    from workbench.errors import IdentificationError, OutputError
    from workbench.identify.axis import identify_axis
    from workbench.identify.model_io import save_model
    from workbench.identify.tffit import scan_orders
    from workbench.ingest import read_run

    orders = _pair(args.orders, "orders", int)
    band = _pair(args.band_hz, "band-hz", float)
    src = Path(args.log)
    run = read_run(src, accel=args.accel, profile=args.profile)
    for w in run.warnings:
        print(f"warning: {w}", file=sys.stderr)
    # which axes
    if args.axis in ("auto", "all"):
        excited = [a for a in run.axes if np.ptp(run.command_mm[a]) > 0]
        axes = list(run.axes) if args.axis == "all" else excited
        if not axes:
            raise IdentificationError(f"{src}: no axis is excited (every command is constant)")
    else:
        if args.axis not in run.axes:
            raise IdentificationError(f"{src}: no axis {args.axis!r} in the log (axes: {', '.join(run.axes)})")
        axes = [args.axis]
    out = Path(args.out) if args.out else Path("model.json")
    if out.suffix.lower() != ".json":
        raise OutputError(f"{out}: a model file is JSON; give --out a .json name")
    models_out = {a: out if len(axes) == 1 else out.with_name(f"{out.stem}_{a}{out.suffix}") for a in axes}
    figs_out = {a: (p.with_suffix("." + args.plot) if args.plot != "none" else None) for a, p in models_out.items()}
    inputs = {src.resolve()} | {(src.parent / n).resolve() for n in run.sha256}
    for t in [*models_out.values(), *(f for f in figs_out.values() if f)]:
        if t.resolve() in inputs:
            raise OutputError(f"{t}: is an input; choose another --out (inputs are never modified)")
        if t.exists() and not args.force:
            raise OutputError(f"{t}: exists; use --force to replace it")
        _check_out_dir(t.parent, "--out")
    reference = _nominal_reference(run)
    print(f"read {src} ({run.format}, {run.duration_s:.3f} s, axes {', '.join(run.axes)}); identifying {', '.join(axes)}")
    results = []
    for a in axes:  # identify every axis first: no file is written unless all succeed
        t0 = time.perf_counter()
        model = identify_axis(
            run,
            a,
            orders=orders,
            band_hz=band,
            segment_s=args.segment_s,
            overlap=args.overlap,
            window=args.window,
            min_coherence=args.min_coherence,
            weighting=args.weighting,
            static_gain=args.static_gain,
            encoder_resolution_mm=args.encoder_resolution_mm,
            method=args.method,
            clock_drift_ppm=args.clock_drift_ppm,
            max_gap_s=args.max_gap_ms * 1e-3,
            progress=(lambda msg: print(f"  {msg}", file=sys.stderr)) if sys.stderr.isatty() else None,
        )
        scan = None
        if args.scan:
            frf = model.frf
            cand = [(n - 1, n) for n in range(1, 9)] + [(n, n) for n in range(1, 9)]
            scan = scan_orders(frf, sorted(cand, key=lambda o: (o[1], o[0])), band_hz=band, min_coherence=args.min_coherence,
                               weighting=model.frf_fit.settings["weighting"], static_gain=model.frf_fit.settings.get("static_gain"))
        results.append((a, model, scan, time.perf_counter() - t0))
    for a, model, scan, wall in results:
        for w in model.frf_fit.warnings if model.frf_fit is not None else ():
            print(f"warning: axis {a}: {w}", file=sys.stderr)
        _print_model(model, reference.get(a), wall)
        if scan is not None:
            print("  order scan (FRF fit against H1 over the band):")
            print("\n".join("  " + line for line in scan.table().splitlines()))
        models_out[a].parent.mkdir(parents=True, exist_ok=True)
        path = save_model(model, models_out[a], order_scan=scan, input_format=run.format)
        print(f"  wrote {path}")
        if figs_out[a] is not None:
            from workbench.identify.plot import bode_figure

            ref = reference.get(a)
            fig = bode_figure(model, figs_out[a], reference=("nominal Eq. 16 (machine file)", *ref) if ref else None)
            print(f"  wrote {fig}")
    return 0


def _nominal_reference(run) -> dict:
    """Axis -> (num, den) of the machine file's nominal model, for a simulated log of a machine we have."""
    extra = run.meta.extra
    if extra.get("simulated") != "true" or not extra.get("machine_sha256"):
        return {}
    from workbench.errors import WorkbenchError
    from workbench.machine import load_machine

    try:
        spec = load_machine()
    except (WorkbenchError, OSError):  # a reference is optional
        return {}
    if spec.sha256 != extra["machine_sha256"]:
        return {}
    return {a: (list(ax.nominal_num), list(ax.nominal_den)) for a, ax in spec.axes.items()}


def _print_model(model, reference, wall_s: float) -> None:
    import numpy as np

    print(f"axis {model.axis}: G(z) orders {model.orders[0]},{model.orders[1]} at Ts = {model.ts * 1e3:g} ms, method {model.method}, {wall_s:.2f} s")
    print(f"  num {np.array2string(model.num, precision=5, separator=', ')}")
    print(f"  den {np.array2string(model.den, precision=5, separator=', ')}")
    print(f"  against measured H1, {model.band_hz[0]:g}-{model.band_hz[1]:g} Hz: {model.rel_err_rms * 100:.2f} % RMS, {model.rel_err_max * 100:.2f} % max relative error")
    if np.isfinite(model.noise_ratio_rms):
        res = model.frf.f_hz[1] - model.frf.f_hz[0]
        print(f"    (H1 at {res:.3g} Hz resolution, each point with its standard error: the model's distance to it is {model.noise_ratio_rms:.2f} "
              "standard errors RMS, where a model within the noise gives 1)")
    if model.frf_fit is not None and model.method != "frf":
        why = ("on this drive H1 aliases the impulsive acceleration at the control instants, so judge the sampled-data model by the lines below"
               if not model.sampled_rejected else "the sampled-data model was forced by --method sampled")
        print(f"  (the FRF fit alone: {model.frf_fit.rel_err_rms * 100:.2f} % RMS against H1; {why})")
    if model.sampled is not None:
        s = model.sampled
        print(f"  sampled-data fit: accelerometer residual {s.acc_rms_m_s2:.4g} m/s² RMS, bias {s.bias_m_s2:.4g} m/s², "
              f"clock offset {s.offset_s * 1e3:.4f} ms, drift {s.drift_ppm:.3f} ppm")
    if len(model.encoder_rms_mm) > 1:
        e = model.encoder_rms_mm
        print(f"  encoder prediction (encoder - G(z) command, RMS): sampled {e['sampled'] * 1e3:.3g} µm, FRF fit {e['frf'] * 1e3:.3g} µm; kept {model.method}")
    if model.sampled_rejected:
        if model.method == "sampled":
            print(f"  warning: --method sampled kept the sampled-data model, although for 'auto' the FRF fit would win: {model.sampled_rejected}")
        elif model.sampled is not None:
            print(f"  kept the FRF fit: {model.sampled_rejected}")
        else:
            print(f"  {model.sampled_rejected}")
    if reference is not None:
        f = np.linspace(model.band_hz[0], model.band_hz[1], 2000)
        from workbench.identify.tffit import discrete_response

        w = 2 * np.pi * f
        g0 = discrete_response(reference[0], reference[1], model.ts, w)
        e = np.abs(model.response(w) - g0) / np.abs(g0)
        print(f"  against the machine file's nominal Eq. 16: {np.sqrt(np.mean(e**2)) * 100:.3f} % RMS, {e.max() * 100:.3f} % max relative error")
    print("  poles:  " + "; ".join(_root_text(r) for r in model.poles))
    print("  zeros:  " + "; ".join(_root_text(r) for r in model.zeros))
    if model.static_gain_measured is not None:
        g = model.static_gain_measured
        print(f"  static gain measured by the encoders at constant feed: {g['gain']:.6f} (± {g['std']:.1g}), held in the fit")
    print("  what limited the fit:")
    for line in model.limits:
        print(f"    {line}")
    t = model.truth
    if t is not None:
        print("  against the truth (the simulator's linear dynamics of the axis, from the log's metadata):")
        line = f"    normalized error ||G - G_true|| / ||G_true||: {t['err_2_100'] * 100:.2f} % over 2-100 Hz"
        if "err_coherent" in t:
            line += f", {t['err_coherent'] * 100:.2f} % over the points of the band with coherence >= 0.9 ({t['coherent_share'] * 100:.0f} % of it)"
        print(line)
        if "mode_hz" in t:
            print(
                f"    structural mode: {t['mode_hz']:.3f} Hz, zeta {t['mode_damping']:.4f} (true {t['mode_true_hz']:g} Hz, {t['mode_true_damping']:g}: "
                f"{t['mode_hz_err'] * 100:+.2f} %, {t['mode_damping_err'] * 100:+.1f} %)"
            )
        elif "mode_true_hz" in t:
            print(f"    structural mode: none in the model (true {t['mode_true_hz']:g} Hz, zeta {t['mode_true_damping']:g})")
        print(f"    static gain: {t['static_gain']:.6f} (true {t['static_gain_true']:.6f}: {t['static_gain_err'] * 100:+.3f} %)")
        if "err_above_band" in t:
            print(f"    above the band, to the Nyquist frequency (no data there): {t['err_above_band'] * 100:.1f} % normalized error")


def _root_text(r) -> str:
    import math

    z = f"{r.z.real:.4f}{r.z.imag:+.4f}j" if abs(r.z.imag) > 0 else f"{r.z.real:.4f}"
    if math.isnan(r.f_hz):
        return z
    return f"{z} ({r.f_hz:.2f} Hz, zeta {r.zeta:.4f})"


def _cmd_run(args) -> int:
    from pathlib import Path

    from workbench.errors import StepFailed
    from workbench.pipeline import load_pipeline, run_pipeline
    from workbench.pipeline.progress import reporter_for

    if args.machine is not None and Path(args.machine).is_file():  # a machine file that does not load stops the run before any step
        from workbench.errors import PipelineError, WorkbenchError
        from workbench.machine import load_machine

        try:
            load_machine(args.machine)
        except WorkbenchError as exc:
            raise PipelineError(f"--machine {args.machine}: not a machine file: {exc}") from None
    plan = load_pipeline(args.pipeline, overrides=args.overrides, machine=args.machine)
    out = Path(args.out) if args.out else Path("reports") / plan.name
    from workbench.pipeline.runner import check_out_dir

    check_out_dir(out.resolve(), plan)
    if args.check:
        print(f"{args.pipeline}: valid; {len(plan.steps)} steps in run order:")
        for s in plan.steps:
            ins = ", ".join(f"{k}={'/'.join(v) if isinstance(v, tuple) and v and isinstance(v[0], str) else v}" for k, v in s.inputs.items() if v not in (None, ()))
            print(f"  {s.name} = {s.spec.name}({ins}) -> {s.spec.produces}")
        return 0
    print(f"running {args.pipeline} ({len(plan.steps)} steps) -> {out}", file=sys.stderr)
    try:
        from workbench.pipeline.runner import default_jobs

        result = run_pipeline(plan, out, cache_dir=args.cache_dir, use_cache=not args.no_cache, reporter=reporter_for(sys.stderr), jobs=args.jobs or default_jobs())
    except StepFailed as exc:
        if exc.internal:
            import traceback

            traceback.print_exception(exc.__cause__, file=sys.stderr)
            print(f"error: {exc} (a bug: please report it with the traceback above); nothing was written", file=sys.stderr)
            return 1
        print(f"error: {exc}; nothing was written", file=sys.stderr)
        return 2
    n = len(result.outcomes)
    ran = result.computed
    if not ran:
        print(f"all {n} steps from the cache: nothing to recompute (--no-cache forces); report rewritten in {result.wall_s:.2f} s")
    else:
        print(f"{len(ran)} of {n} steps computed ({', '.join(ran)}), {n - len(ran)} from the cache, in {result.wall_s:.1f} s")
    print(f"wrote {result.out_dir / 'index.html'}, report.md, metrics.json")
    return 0


def _cmd_sweep(args) -> int:
    from pathlib import Path

    from workbench.pipeline.sweep import load_sweep, run_sweep

    sw = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("reports") / sw.name
    if args.check:
        print(f"{args.sweep}: valid; pipeline {sw.pipeline.name}, {len(sw.points)} points over {', '.join(sw.axes)}:")
        for pt in sw.points:
            print(f"  {pt.id}  " + " ".join(f"--set {o}" for o in pt.overrides))
        return 0
    if args.workers is not None and args.workers < 1:
        from workbench.errors import PipelineError

        raise PipelineError(f"--workers {args.workers}: expected at least 1")
    print(f"sweep {args.sweep}: {len(sw.points)} points of {sw.pipeline.name} -> {out}", file=sys.stderr)
    res = run_sweep(
        sw, out, scheduler=args.scheduler, workers=args.workers, serial=args.serial, memory_limit=args.memory_limit,
        cache_dir=args.cache_dir, use_cache=not args.no_cache, progress=lambda m: print(m, file=sys.stderr, flush=True),
    )  # fmt: skip
    t = res.table
    bad = int((t["status"] != "ok").sum())
    print(f"{len(t)} points in {res.wall_s:.1f} s on {res.engine} ({res.workers} workers): {len(t) - bad} ok, {bad} failed; "
          f"{int(t['steps_computed'].sum())} steps computed, {int(t['steps_cached'].sum())} from the cache")  # fmt: skip
    print(f"wrote {res.out_dir / 'results.parquet'}, index.html, report.md, metrics.json")
    return 0 if not bad else 1


def _cmd_steps(args) -> int:
    from workbench.errors import PipelineError
    from workbench.pipeline.docs import step_reference
    from workbench.pipeline.registry import registry

    reg = registry()
    if args.name and args.name not in reg:
        import difflib

        close = difflib.get_close_matches(args.name, list(reg), n=1)
        raise PipelineError(f"no step function {args.name!r}" + (f" (did you mean {close[0]!r}?)" if close else "") + f"; steps: {', '.join(reg)}")
    print(step_reference([args.name] if args.name else None), end="")
    return 0


def _cmd_datasets_build(args) -> int:
    import time

    from workbench.catalog import DATASETS_DIR, build

    t0 = time.perf_counter()
    out = args.out or DATASETS_DIR
    print(f"building the example logs into {out}")
    build(out, progress=lambda msg: print("  " + msg))
    print(f"wrote {out}/catalog.toml in {time.perf_counter() - t0:.1f} s")
    return 0


def _cmd_datasets_check(args) -> int:
    from workbench.catalog import DATASETS_DIR, check, load_catalog

    d = args.dir or DATASETS_DIR
    problems = check(d)
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    if problems:
        print(f"error: {len(problems)} problem{'s' if len(problems) > 1 else ''}; regenerate with: workbench datasets build", file=sys.stderr)
        return 1
    print(f"{d}: {len(load_catalog(d).get('dataset', []))} example logs match catalog.toml")
    return 0

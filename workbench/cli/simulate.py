"""``workbench simulate frf | butterfly``: test signals run on the simulated machine, written as run logs."""

from __future__ import annotations

import sys

from workbench.cli.common import check_out_dir, output_args, positive_float, write_log

PART_NAMES = ("mode", "lag", "friction", "cutting", "accel_noise", "accel_bias", "clock_error", "quantization")


def add_machine_flag(parser) -> None:
    """``--machine FILE``: the simulated machine a test runs on."""
    parser.add_argument("--machine", metavar="FILE", help="machine file (default: the reference machine)")


def add_parsers(sub) -> None:
    """``simulate frf`` and ``simulate butterfly``."""
    from workbench.feedrate.settings import BUTTERFLY_EXAMPLE_FEED
    from workbench.machine.spec import FEED_CHIRP_DEFAULTS, FRF_DESIGNS

    simulate = sub.add_parser("simulate", help="run test signals on the simulated machine")
    ssub = simulate.add_subparsers(dest="simulate_command", metavar="SUBCOMMAND")
    frf = ssub.add_parser(
        "frf",
        help="swept-sine FRF test of each axis; prints a summary",
        description="Simulate the swept-sine identification test ([frf_test] of the machine file) on each axis "
        "in turn, with the encoders and accelerometers as specified, and print a summary.",
    )
    add_machine_flag(frf)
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
    output_args(frf, what="write each axis's test as a run log frf_<axis>.<format> into DIR (created if needed)", dir_=True)
    frf.set_defaults(func=_cmd_simulate_frf)

    bfly = ssub.add_parser(
        "butterfly",
        help="the butterfly toolpath at a curvature-limited feed; writes a run log",
        description="Plan a curvature-limited trapezoidal feed along the butterfly toolpath "
        "(datasets/paths/butterfly_nurbs.json), run it on the simulated machine (command = desired), "
        "print a summary and optionally write the run log.",
    )
    add_machine_flag(bfly)
    bfly.add_argument("--scenario", choices=("air", "machining"), default="air", help="air cutting or machining (default air)")
    feed = BUTTERFLY_EXAMPLE_FEED  # the examples' feed (datasets/), written once
    bfly.add_argument("--v-max-mm-s", type=positive_float, metavar="V", default=feed["v_max_mm_s"], help=f"feed limit (default {feed['v_max_mm_s']:g} mm/s)")
    bfly.add_argument("--a-max-m-s2", type=positive_float, metavar="A", default=feed["a_max_mm_s2"] / 1e3, help=f"tangential and centripetal acceleration limit (default {feed['a_max_mm_s2'] / 1e3:g} m/s2)")
    bfly.add_argument("--nominal-only", action="store_true", help="switch every non-nominal part off")
    bfly.add_argument("--seed", type=int, default=1, help="seed of the sensor noise (default 1)")
    output_args(bfly, what="write the run log to FILE (format from the suffix, or --format)", dir_=False)
    bfly.set_defaults(func=_cmd_simulate_butterfly)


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
        check_out_dir(out, "--out")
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
            write_log(log, out / f"frf_{a}.{fmt}", fmt, args.encoding, args.force)
    print(f"\ndone in {time.perf_counter() - t_start:.1f} s")
    return 0


def _cmd_simulate_butterfly(args) -> int:
    """The catalogue's butterfly run (``catalog.butterfly_run``) at the flags' feed, machine, parts and seed."""
    import time

    import numpy as np

    from workbench.catalog import butterfly_run
    from workbench.machine import Parts, load_machine

    t0 = time.perf_counter()
    spec = load_machine(args.machine)
    a = args.a_max_m_s2 * 1e3
    feed = {"v_max_mm_s": args.v_max_mm_s, "a_max_mm_s2": a, "a_lat_mm_s2": a}
    path, prof, sim, log = butterfly_run(spec, scenario=args.scenario, seed=args.seed, feed=feed, parts=Parts.nominal_only() if args.nominal_only else Parts())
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
        from pathlib import Path

        out = Path(args.out)
        fmt = args.format or {".parquet": "parquet", ".csv": "csv"}.get(out.suffix.lower(), "mcap")
        write_log(log, out, fmt, args.encoding, args.force)
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0

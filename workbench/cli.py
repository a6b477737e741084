"""The ``workbench`` command.

Argument parsing imports nothing heavy (``--help`` and ``--version`` are instant); each command
imports what it needs when it runs. A :class:`~workbench.errors.WorkbenchError` becomes a one-line
``error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys

from workbench import __version__

PART_NAMES = ("mode", "lag", "friction", "cutting", "accel_noise", "accel_bias", "clock_error", "quantization")


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
    frf.set_defaults(func=_cmd_simulate_frf)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        # a group without its subcommand: show that group's help
        target = {"machine": "machine", "simulate": "simulate"}.get(args.command or "")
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

    import numpy as np

    from workbench.errors import SimulationInputError
    from workbench.machine import Parts, frf_test_run, load_machine

    t_start = time.perf_counter()
    spec = load_machine(args.machine)
    parts = Parts.nominal_only() if args.nominal_only else Parts()
    without = [p.strip() for p in args.without.split(",") if p.strip()]
    parts = parts.without(*without)
    axes = args.axis or list(spec.axes)
    for a in axes:
        if a not in spec.axes:
            raise SimulationInputError(f"--axis {a}: not an axis of {spec.source} (axes: {', '.join(spec.axes)})")
    frf = spec.frf_test
    duration = frf.duration_s if args.duration_s is None else args.duration_s
    print(f"machine {spec.name!r} ({spec.source}, sha256 {spec.sha256[:12]}), Ts = {spec.ts * 1e3:g} ms")
    print(f"parts on: {', '.join(parts.enabled()) or 'none (nominal only)'}")
    print(
        f"swept-sine test: {frf.f_start_hz:g}-{frf.f_stop_hz:g} Hz log chirp, {frf.accel_amplitude_m_s2:g} m/s2, "
        f"{duration:g} s per axis, seed {args.seed}"
    )
    for a in axes:
        test, run = frf_test_run(spec, a, parts=parts, seed=args.seed, duration_s=args.duration_s)
        acc = run.accel_m_s2[a]
        cmd = run.command_mm[a]
        err = run.encoder_mm[a] - cmd
        dt_dev = np.diff(run.accel_t_dev_s)
        rate_true = (run.accel_t_s.size - 1) / (run.accel_t_s[-1] - run.accel_t_s[0]) if run.accel_t_s.size > 1 else float("nan")
        print(f"\naxis {a}: {run.duration_s:g} s simulated in {run.wall_s:.2f} s ({run.duration_s / run.wall_s:.0f}x real time)")
        print(f"  command      peak {np.max(np.abs(cmd)):.3f} mm, commanded accel peak {np.max(np.abs(test.accel_mm_s2)) * 1e-3:.3f} m/s2")
        print(f"  encoder      {run.t_s.size} samples at {1 / spec.ts:g} Hz, tracking error RMS {np.sqrt(np.mean(err**2)) * 1e3:.1f} um, peak {np.max(np.abs(err)) * 1e3:.1f} um")
        print(
            f"  accelerometer {acc.size} samples, RMS {np.sqrt(np.mean(acc**2)):.3f} m/s2, peak {np.max(np.abs(acc)):.3f} m/s2; "
            f"stamps {run.accel_t_dev_s[0] * 1e3:.2f}..{run.accel_t_dev_s[-1]:.4f} s (device clock, step {np.median(dt_dev) * 1e3:.3f} ms), "
            f"true rate {rate_true:.4f} Hz"
        )
        quiet = [b for b in spec.axes if b != a]
        for b in quiet:
            print(f"  axis {b} (held at 0): accelerometer RMS {np.sqrt(np.mean(run.accel_m_s2[b] ** 2)):.3f} m/s2")
    print(f"\ndone in {time.perf_counter() - t_start:.1f} s")
    return 0

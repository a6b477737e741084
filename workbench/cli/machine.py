"""``workbench machine check``: a machine file validated and its axis dynamics printed."""

from __future__ import annotations


def add_parsers(sub) -> None:
    """``machine check``."""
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

"""``workbench identify``: axis models Ĝ(z) from a test log, written as JSON with a Bode figure."""

from __future__ import annotations

import sys

from workbench.cli.common import add_accel_flag, add_force_flag, add_profile_flag, add_setting_flags, check_out_dir, pair


def add_parsers(sub) -> None:
    """``identify``."""
    from workbench.identify.settings import IDENTIFY, ORDER_SCAN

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
    ident.add_argument("--scan", action="store_true", help=f"also fit orders (n-1,n) and (n,n), n = 1..{ORDER_SCAN.max_order}, and print the fit error against order")
    add_setting_flags(ident, IDENTIFY, ["method", "segment_s", "overlap", "window", "min_coherence", "weighting", "encoder_resolution_mm", "static_gain"])
    ident.add_argument("--max-gap-ms", type=float, metavar="MS", default=IDENTIFY.max_gap_s * 1e3, help=f"longest gap allowed in either stream, ms (default {IDENTIFY.max_gap_s * 1e3:g})")
    add_setting_flags(ident, IDENTIFY, ["clock_drift_ppm"])
    add_accel_flag(ident)
    add_force_flag(ident)
    ident.set_defaults(func=_cmd_identify)


def _cmd_identify(args) -> int:
    import time
    from pathlib import Path

    import numpy as np

    from workbench.errors import IdentificationError, OutputError
    from workbench.identify.axis import identify_axis
    from workbench.identify.model_io import save_model
    from workbench.identify.settings import ORDER_SCAN
    from workbench.identify.tffit import scan_candidates, scan_orders
    from workbench.ingest import read_run

    orders = pair(args.orders, "orders", int)
    band = pair(args.band_hz, "band-hz", float)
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
        check_out_dir(t.parent, "--out")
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
            scan = scan_orders(frf, scan_candidates(ORDER_SCAN.max_order), band_hz=band, min_coherence=args.min_coherence,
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

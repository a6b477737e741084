"""The ``workbench`` commands for logs other tools wrote (issue 36): ``spectrum``, ``modal``, and the
foreign-log paths of ``inspect``, ``view`` and ``convert`` (profiles: ``docs/profiles.md``).

Parsing imports nothing heavy; each command imports what it needs when it runs. Outputs are written
atomically, the inputs are only read, and a :class:`~workbench.errors.WorkbenchError` is one line
and exit status 2 (:func:`workbench.cli.main`).
"""

from __future__ import annotations

import sys
from pathlib import Path

from workbench.cli.common import add_profile_flag, band, write_log


def add_parsers(sub) -> None:
    """The ``spectrum`` and ``modal`` subcommands."""
    spectrum = sub.add_parser(
        "spectrum",
        help="Welch PSD and resonance peaks of a log with no command (accelerometer recordings, PSD tables)",
        description="Compute the Welch PSD of a log's measured accelerations (or --channel), find its resonance peaks "
        "(frequency, half-power damping ratio, amplitude) and say what the sampling allows (Nyquist, aliasing); for a raw "
        "accelerometer log also its quantization step and gravity offset. A PSD table another tool computed (Klipper's) goes "
        "straight to the peaks. Writes DIR/psd.svg (figure), DIR/psd.csv (table), DIR/spectrum.json and DIR/spectrum.rrd "
        "(Rerun, with a spectrogram). The input is only read.",
    )
    spectrum.add_argument("log", metavar="LOG", help="log file (any profile's, or a run log of the workbench)")
    add_profile_flag(spectrum)
    spectrum.add_argument("--channel", metavar="C", help="the channel to analyse (default: every measured acceleration, or every spectrum of a PSD table)")
    spectrum.add_argument("--band-hz", type=band, metavar="A,B", help="frequency band (Hz) of the PSD and the peaks (default: all of it)")
    spectrum.add_argument("--segment-s", type=float, metavar="S", help="Welch segment length (s; default 2 s, at most a quarter of the record)")
    spectrum.add_argument("--peaks", type=int, default=5, metavar="N", help="peaks per channel at most (default 5)")
    spectrum.add_argument("--json", action="store_true", help="print one JSON document (peaks largest first) instead of text")
    spectrum.add_argument("--out", metavar="DIR", help="output folder (default reports/spectrum/<log name>)")
    spectrum.add_argument("--no-files", action="store_true", help="print only; write no figure, table or recording")
    spectrum.set_defaults(func=cmd_spectrum)

    modal = sub.add_parser(
        "modal",
        help="FRF and modal fit (f, damping, residue per mode) from an impact test, an FRF table or a servo trace",
        description="Estimate the FRF of a measured input/output pair (an impact test: hit detection, force and exponential "
        "windows, H1/H2 and coherence; a servo trace: command -> actual position) or read an exported FRF table, and fit its "
        "modes in continuous time (LSCF poles with a stabilization diagram, LSFD residues), beside peak picking. Writes "
        "DIR/frf.svg, DIR/modes.csv and DIR/modal.json. The input is only read.",
    )
    modal.add_argument("log", metavar="LOG|FRF_TABLE", help="impact-test export, FRF table, or servo trace")
    add_profile_flag(modal)
    modal.add_argument("--band-hz", type=band, metavar="A,B", help="frequency band of the fit (Hz; default: where the response stands above its noise, or the whole table)")
    modal.add_argument("--modes", type=int, metavar="N", help="number of modes (default: chosen from the stabilization diagram)")
    modal.add_argument("--output", choices=("receptance", "mobility", "accelerance"), default="receptance", help="FRF kind of an impact test (default receptance, as FRF exports are)")
    modal.add_argument("--json", action="store_true", help="print one JSON document instead of text")
    modal.add_argument("--out", metavar="DIR", help="output folder (default reports/modal/<log name>)")
    modal.add_argument("--no-files", action="store_true", help="print only; write no figure or table")
    modal.set_defaults(func=cmd_modal)


# ----------------------------------------------------------------------------------------------
def is_foreign(path, profile) -> bool:
    """True when ``path`` is to be read through a profile: one is given, or the file is none of the
    workbench's own run-log formats (a Klipper CSV, too, when read on its own)."""
    from workbench.errors import LogFormatError
    from workbench.ingest.files import sniff_format

    if profile is not None:
        return True
    try:
        fmt = sniff_format(path)
    except LogFormatError:
        return Path(path).suffix.lower() != ".mcap" and Path(path).is_file()
    if fmt == "parquet":
        import pyarrow.parquet as pq

        from workbench.ingest.foreign import FOREIGN_METADATA

        try:
            return FOREIGN_METADATA.encode() in (pq.read_schema(path).metadata or {})
        except Exception:  # noqa: BLE001 - a damaged Parquet file: the run-log reader says what is wrong
            return False
    return fmt == "klipper"


def read_any(path, profile):
    """A :class:`~workbench.ingest.foreign.ForeignLog` of a foreign file, or of a workbench run log
    (its accelerometer stream, or its controller stream without one)."""
    from workbench.ingest.foreign import read_foreign

    if is_foreign(path, profile):
        return read_foreign(path, profile)
    from workbench.identify.real_logs import from_run
    from workbench.ingest import read_run

    return from_run(read_run(path))


def inspect_foreign(path, args) -> None:
    import json

    from workbench.identify.real_logs import inspect_doc, inspect_text
    from workbench.ingest.foreign import read_foreign

    log = read_foreign(path, args.profile)
    doc = inspect_doc(log)
    if args.json:
        print(json.dumps(doc))
    else:
        print("\n".join(inspect_text(doc)))


def _out_dir(args, what: str) -> Path:
    from workbench.errors import OutputError

    out = Path(args.out) if args.out else Path("reports") / what / Path(args.log).stem
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    src = Path(args.log).resolve()
    if out.resolve() == src.parent and not args.out:
        raise OutputError(f"{out}: is the input's folder; choose another --out")
    return out


def _write_files(out: Path, files: dict[str, bytes]) -> None:
    """Write every file into ``out`` (made if missing) atomically, all renamed together."""
    from workbench.files import atomic_outputs

    out.mkdir(parents=True, exist_ok=True)
    with atomic_outputs(*(out / n for n in files)) as temps:
        for tmp, data in zip(temps, files.values()):
            Path(tmp).write_bytes(data)


def _svg(fig, name: str) -> bytes:
    """A figure as SVG bytes, as the reports write them (:func:`workbench.report.section.svg_figure`)."""
    from workbench.report.section import svg_figure

    return svg_figure(fig, name=name).svg.encode()


def _emit(args, out: Path | None, doc: dict, print_text, make_files) -> None:
    """The command's answer: ``doc`` as JSON (``--json``) or its text, then its files into ``out``
    (none with ``--no-files``), written together; what was written goes to stderr beside JSON."""
    import json

    if args.json:
        print(json.dumps(doc))
    else:
        print_text()
    if out is not None:
        files = make_files()
        _write_files(out, files)
        print(f"wrote {', '.join(str(out / n) for n in files)}", file=sys.stderr if args.json else sys.stdout)


def cmd_spectrum(args) -> int:
    from workbench.errors import SimulationInputError
    from workbench.identify.real_logs import analyse_spectrum

    if args.peaks < 1:
        raise SimulationInputError(f"--peaks {args.peaks}: expected at least 1")
    if args.segment_s is not None and not args.segment_s > 0:
        raise SimulationInputError(f"--segment-s {args.segment_s:g}: expected a positive length in s")
    out = None if args.no_files else _out_dir(args, "spectrum")
    log = read_any(args.log, args.profile)
    a = analyse_spectrum(log, channel=args.channel, band_hz=args.band_hz, segment_s=args.segment_s, max_peaks=args.peaks, with_spectrogram=not args.no_files)
    doc = a.doc()
    doc["profile"] = log.profile.name
    doc["sha256"] = log.sha256
    _emit(args, out, doc, lambda: _print_spectrum(doc), lambda: _spectrum_files(a, doc))
    return 0


def _print_spectrum(doc: dict) -> None:
    print(f"{doc['file']}: {'PSD table' if doc['kind'] == 'psd' else 'Welch PSD'} ({doc['psd_unit']}), profile {doc['profile']}"
          + (f", rate {doc['rate_hz']:.6g} Hz ({'declared by the profile' if doc['sampling'] and doc['sampling']['declared'] else 'measured'})" if doc["rate_hz"] else ""))  # fmt: skip
    if not doc["peaks"]:
        print("  no resonance peak found (none stands out of its surroundings)")
    else:
        print(f"  {'channel':<10} {'f (Hz)':>9} {'zeta':>7} {'PSD at peak':>12} {'prominence':>11}")
        for p in doc["peaks"]:
            z = f"{p['damping_ratio']:.4f}" if p["damping_ratio"] is not None else "-"
            print(f"  {p['channel']:<10} {p['f_hz']:>9.2f} {z:>7} {p['amplitude']:>12.4g} {p['prominence_db']:>8.1f} dB")
    acc = doc.get("accelerometer")
    if acc:
        print("  quantization step: " + ", ".join(f"{k} {v * 1e3:.4g} mm/s²" if v is not None else f"{k}: none found (not on a grid)" for k, v in acc["quantization_step"].items()))
        if acc.get("gravity"):
            g = acc["gravity"]
            print(f"  gravity offset: |g| {g['magnitude']:.4g} m/s² along {g['down']} (tilt {g['tilt_deg']:.3g}°); removed from each segment (mean) before the PSD")
    for n in doc["notes"]:
        print(f"  note: {n}")


def _spectrum_files(a, doc) -> dict[str, bytes]:
    import io
    import json

    from workbench.identify.spectrum import psd_figure

    buf = io.StringIO()
    chans = list(a.psd)
    buf.write(f"# PSD of {Path(a.source).name} in {a.unit}; frequency in Hz\n")
    buf.write(",".join(["f_hz", *chans]) + "\n")
    for i, f in enumerate(a.f_hz):
        buf.write(",".join([repr(float(f)), *(repr(float(a.psd[c][i])) for c in chans)]) + "\n")
    files = {"psd.csv": buf.getvalue().encode(), "spectrum.json": json.dumps(doc, indent=1).encode()}
    files["psd.svg"] = _svg(psd_figure((a.f_hz, a.psd), a.peaks, unit=a.signal_unit, title=Path(a.source).name), "psd")
    if a.kind == "timeseries":
        from workbench.viz.recording import rrd_bytes, spectrum_analysis_recording

        files["spectrum.rrd"] = rrd_bytes(lambda p: spectrum_analysis_recording(a, p, recording_id=Path(a.source).stem))
    return files


def cmd_modal(args) -> int:
    from workbench.errors import SimulationInputError
    from workbench.identify.real_logs import analyse_modal

    if args.modes is not None and args.modes < 1:
        raise SimulationInputError(f"--modes {args.modes}: expected at least 1")
    out = None if args.no_files else _out_dir(args, "modal")
    log = read_any(args.log, args.profile)
    fits = analyse_modal(log, band_hz=args.band_hz, n_modes=args.modes, output=args.output)
    docs = [f.doc() for f in fits]
    doc = {**docs[0], "profile": log.profile.name, "sha256": log.sha256} if len(docs) == 1 else {"file": log.source, "profile": log.profile.name, "sha256": log.sha256, "fits": docs, "modes": docs[0]["modes"]}
    _emit(args, out, doc, lambda: [_print_modal(d) for d in docs], lambda: _modal_files(fits, doc))
    return 0


def _print_modal(d: dict) -> None:
    print(f"{d['file']}: {d['what']}, {d['frf_kind']} ({d['frf_unit']}), band {d['band_hz'][0]:.5g} .. {d['band_hz'][1]:.5g} Hz; {d['method']}; fit error {d['fit_error'] * 100:.3g} %")
    if d["hits"]:
        print(f"  hits: {len(d['hits'])}" + "".join(f"; t = {h['t_s']:.4f} s, {h['peak_n']:.4g} N, {h['duration_ms']:.3g} ms{' (double)' if h['double'] else ''}" for h in d["hits"][:4]))
    print(f"  {'mode':>4} {'f (Hz)':>10} {'zeta':>8} {'|residue|':>11} {'stable in':>9}   peak picking: f (Hz), zeta")
    pk = d["peak_picking"]
    for i, m in enumerate(d["modes"]):
        r = m["residue"]
        near = min(pk, key=lambda p: abs(p["f_hz"] - m["f_hz"])) if pk else None
        near_s = f"{near['f_hz']:.5g}, {near['damping_ratio']:.4f}" if near and abs(near["f_hz"] / m["f_hz"] - 1) < 0.05 else "-"
        print(f"  {i + 1:>4} {m['f_hz']:>10.5g} {m['damping_ratio']:>8.4f} {abs(complex(r['re'], r['im'])) if r else float('nan'):>11.4g} {m['orders_stable']:>6} ord.   {near_s}")
    for n in d["notes"]:
        print(f"  note: {n}")


def _modal_files(fits, doc) -> dict[str, bytes]:
    import json

    from workbench.identify.modal import modal_figure

    rows = ["what,method,mode,f_hz,damping_ratio,residue_re,residue_im"]
    files: dict[str, bytes] = {}
    for k, f in enumerate(fits):
        for method, modes in (("lscf", f.fit.modes), ("peak_picking", f.peaks)):
            for i, m in enumerate(modes):
                rows.append(f"{f.what},{method},{i + 1},{m.f_hz!r},{m.damping_ratio!r},{m.residue.real!r},{m.residue.imag!r}")
        name = "frf.svg" if len(fits) == 1 else f"frf_{k + 1}.svg"
        files[name] = _svg(modal_figure(f.fit, coherence=f.coherence if f.coherence is not None and not f.hits or len(f.hits) > 1 else None, reference=f.peaks, title=f"{Path(f.source).name}: {f.what}"), name[:-4])
    files["modes.csv"] = ("\n".join(rows) + "\n").encode()
    files["modal.json"] = json.dumps(doc, indent=1).encode()
    return files


# ----------------------------------------------------------------------------------------------
def view_foreign(src: Path, out: Path, args) -> tuple[int, float]:
    """Write the recording of a foreign log to the temporary ``out``: a servo trace as a run (the
    commanded and actual paths in 2-D), a time series with no command as its spectrum and
    spectrogram. Returns (bytes, seconds of log)."""
    from workbench.errors import LogSchemaError
    from workbench.ingest.foreign import read_foreign

    log = read_foreign(src, args.profile)
    if log.is_run():
        from workbench.viz.recording import run_log_recording

        run = log.to_run()
        return run_log_recording(run, out, clock=None, tolerance_mm=args.tolerance_mm), run.duration_s
    if log.kind != "timeseries":
        raise LogSchemaError(f"{src}: a {log.kind} table has no time to view: `workbench {'spectrum' if log.kind == 'psd' else 'modal'} {src.name}` writes its figure")
    from workbench.identify.real_logs import analyse_spectrum
    from workbench.viz.recording import spectrum_analysis_recording

    channel = None if log.by_role("measurement", "acceleration") else next(iter(log.channels))
    a = analyse_spectrum(log, channel=channel, with_spectrogram=True)
    return spectrum_analysis_recording(a, out, recording_id=src.stem), float(log.sampling.duration_s)


def convert_foreign(src: Path, args) -> int:
    """``convert`` of a foreign log: Parquet keeps every channel and kept column; MCAP and CSV
    write the servo trace as a run log (commands and encoders); both record the source's sha256
    and the profile."""
    from workbench.errors import OutputError
    from workbench.ingest.foreign import read_foreign, write_foreign_parquet

    log = read_foreign(src, args.profile)
    out = Path(args.out) if args.out else src.with_suffix("." + args.to)
    if out.suffix.lower() != "." + args.to:
        raise OutputError(f"{out}: --to {args.to} writes {args.to}: give --out a .{args.to} name")
    if out.resolve() == src.resolve():
        raise OutputError(f"{out}: is the input of this conversion; choose another --out (inputs are never modified)")
    if out.exists() and not args.force:
        raise OutputError(f"{out} exists: --force replaces it, --out FILE writes elsewhere")
    print(f"read {src} with profile {log.profile.name} ({log.kind}, {log.rows} rows, {len(log.channels)} channels, {len(log.kept)} kept columns)")
    for w in log.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.to == "parquet":
        write_foreign_parquet(log, out)
        print(f"wrote {out} (every channel in internal units and the {len(log.kept)} kept columns; source sha256 {log.sha256[:12]} and profile {log.profile.name} in its metadata)")
        return 0
    run = log.to_run()
    left = [n for n in log.channels if not n.endswith(("_c", "_enc"))] + list(log.kept)
    if left:
        print(f"note: a {args.to} run log carries the commands and encoders; {len(left)} other channels and columns stay out ({', '.join(left[:6])}{', ...' if len(left) > 6 else ''}): --to parquet keeps them", file=sys.stderr)
    write_log(run, out, args.to, args.encoding, args.force)
    return 0

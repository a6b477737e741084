"""What every command family shares: the parser that refuses in one line, flag types, the flags
several commands take (``--accel``, ``--salvage``, ``--force``, ``--profile``, a log's ``--out``),
setting flags generated from a settings class, and writing a run log."""

from __future__ import annotations

import argparse
import math


class Parser(argparse.ArgumentParser):
    """Argument errors in one line (what is wrong, and where the help is), exit status 2."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see `{self.prog} --help`)\n")


PROFILE_HELP = "log profile: a built-in name (klipper_accel, klipper_psd, daq_impact, frf_table, frf_mag_phase, cnc_trace) or a FILE.toml (docs/profiles.md); default: recognized from the content"


def add_profile_flag(parser) -> None:
    """``--profile``: how a table another tool wrote is read."""
    parser.add_argument("--profile", metavar="NAME|FILE.toml", help=PROFILE_HELP)


def add_accel_flag(parser) -> None:
    """``--accel FILE``: a separate accelerometer log joined to the run log."""
    parser.add_argument("--accel", metavar="FILE", help="separate accelerometer log to join (Klipper CSV or .accel table)")


def add_salvage_flag(parser) -> None:
    """``--salvage``: read what can be read of a damaged MCAP file."""
    parser.add_argument("--salvage", action="store_true", help="keep the readable prefix of a truncated or damaged MCAP file")


def add_force_flag(parser, what: str = "existing output files") -> None:
    """``--force``: replace what the command would otherwise refuse to overwrite."""
    parser.add_argument("--force", action="store_true", help=f"replace {what}")


def output_args(p: argparse.ArgumentParser, *, what: str, dir_: bool) -> None:
    p.add_argument("--out", metavar="DIR" if dir_ else "FILE", help=what)
    p.add_argument("--format", choices=("mcap", "parquet", "csv"), help="log format (default mcap" + (")" if dir_ else ", or from the suffix)"))
    p.add_argument("--encoding", choices=("block", "sample"), default="block", help="MCAP encoding (default block)")
    add_force_flag(p)


def positive_float(text: str) -> float:
    """A flag's positive finite number, refused as the user typed it (argparse names the flag)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, found {text}")
    return v


def positive_int(text: str) -> int:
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
    ``A,B`` and reaches the command as that text (see :func:`pair`)."""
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
        if s.min is not None or s.max is not None:  # the range the value is checked against, said before it is refused
            unit += ", " + (f"{s.min:g} to {s.max:g}" if s.min is not None and s.max is not None else f">= {s.min:g}" if s.min is not None else f"<= {s.max:g}")
        kw = {"default": default, "help": f"{s.doc}{unit}{shown}"}
        if is_list:
            kw["metavar"] = "A,B" if s.kind.endswith("[2]") else "A,..."
        elif s.choices:
            kw["choices"] = s.choices
        else:
            kw["type"] = typed
            kw["metavar"] = name.upper().split("_")[-1] if base != "str" else None
        parser.add_argument("--" + name.replace("_", "-"), **{k: v for k, v in kw.items() if v is not None or k == "default"})


def band(text: str) -> tuple[float, float]:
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


def pair(text: str, what: str, kind):
    from workbench.errors import IdentificationError

    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return kind(parts[0]), kind(parts[1])
    except ValueError:
        raise IdentificationError(f"--{what} {text!r}: expected two {'integers' if kind is int else 'numbers'} separated by a comma") from None


def check_out_dir(folder, flag: str) -> None:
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


def write_log(log, path, fmt, encoding, force) -> None:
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


def catalog_run(name: str):
    """The log file of the run ``name`` in datasets/catalog.toml."""
    from workbench.catalog import DATASETS_DIR, load_catalog
    from workbench.errors import WorkbenchError

    runs = {d["name"]: DATASETS_DIR / d["file"] for d in load_catalog().get("dataset", [])}
    if name not in runs:
        known = ", ".join(sorted(runs)) or "none"
        raise WorkbenchError(f"{name}: no such file, and no run of that name in the catalogue (runs: {known})")
    return runs[name]

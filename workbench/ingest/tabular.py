"""Run logs as CSV or Parquet tables, and Klipper-style accelerometer CSV logs.

A tabular run is one table per stream: the controller table ``<name>.csv`` / ``<name>.parquet``
(column ``t_s``) and, if the run has accelerometers, the companion ``<name>.accel.csv`` /
``<name>.accel.parquet`` (column ``t_dev_s``) beside it. Column names carry the unit:
``<channel>_<unit>`` (``x_enc_mm``, ``x_c_um``, ``accel_x_g``, ``spindle_rpm``; tokens in
:data:`~workbench.ingest.schema.COLUMN_TOKENS`). Metadata: CSV header lines ``# key = value``;
Parquet schema metadata ``feedrate_twin.run`` (a JSON object of strings).

Integrity: every table the workbench writes carries a record of what it wrote (CSV: a header line
``# table_check = ...``; Parquet: schema metadata ``feedrate_twin.check``): its row count and a
crc32 of the metadata and of each block of rows (:data:`BLOCK_LINES` lines of CSV text,
:data:`BLOCK_ROWS` values of each Parquet column). The reader checks it: a table cut short, an
edited value or metadata line is a :class:`~workbench.errors.CorruptLogError` naming the file and
the rows; a table without the record (written by another tool) is read with a warning that its
contents could not be verified.

Klipper's raw accelerometer dumps (``#time,accel_x,accel_y,accel_z``; seconds, mm/s²) are read
as an accelerometer stream to join to a run (:func:`read_klipper`).
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

import numpy as np

from workbench.errors import CorruptLogError, LogDataError, LogFormatError, LogSchemaError
from workbench.files import atomic_outputs, sha256_file
from workbench.ingest.schema import (
    COLUMN_TOKENS,
    INTERNAL_TOKEN,
    METADATA_NAME,
    RunLog,
    RunMeta,
    accel_channels,
    controller_channels,
    from_columns,
    unit_factor,
)

ACCEL_FILE_KEY = "accel_file"  # metadata key naming the companion table (tabular layer only)
CHECK_KEY = "table_check"  # CSV header key of the integrity record
CHECK_NAME = "feedrate_twin.check"  # Parquet schema metadata key of the integrity record
BLOCK_LINES = 4096  # CSV: lines (the column names, then rows) per crc32
BLOCK_ROWS = 65536  # Parquet: values of a column per crc32
UNVERIFIED = "no integrity record ({}): written by another tool? its contents could not be verified"


def _csv_exact() -> dict:
    """read_csv options that parse floats exactly (pandas 3 does by default and deprecates the option)."""
    import pandas as pd

    return {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}


def companion(path: Path) -> Path:
    """``run.csv`` -> ``run.accel.csv`` (same for ``.parquet``)."""
    return path.with_name(f"{path.stem}.accel{path.suffix}")


# ----------------------------------------------------------------------------------------------
def _columns_out(run: RunLog, key: str) -> tuple[str, np.ndarray, dict[str, np.ndarray]]:
    if key == "controller":
        kinds = controller_channels(run.axes)
        t_name, t, cols = "t_s", run.t_s, run.controller_columns()
    else:
        kinds = accel_channels(run.axes)
        t_name, t, cols = "t_dev_s", run.accel_t_dev_s, run.accel_columns()
    return t_name, t, {f"{c}_{INTERNAL_TOKEN[kinds[c][0]]}": v for c, v in cols.items()}


def write_csv(run: RunLog, path: str | os.PathLike) -> list[Path]:
    """Write ``path`` (and its ``.accel.csv`` companion if the run has accelerometers), atomically."""
    import pandas as pd

    path = Path(path)
    outs = [path] + ([companion(path)] if run.has_accel else [])
    meta = run.meta.to_strings()
    if run.has_accel:
        meta[ACCEL_FILE_KEY] = companion(path).name
    bad = [k for k, v in meta.items() if "\n" in v or "\r" in v or "\n" in k or "\r" in k or " = " in k or k.startswith(" ")]
    if bad:
        raise LogSchemaError(f"{path}: metadata {bad[0]!r}: a line break (or ' = ' in a key) cannot be written to a CSV header line; write MCAP or Parquet, or change the value")
    with atomic_outputs(*outs) as temps:
        for key, tmp in zip(("controller", "accel"), temps):
            t_name, t, cols = _columns_out(run, key)
            head = "".join(f"# {k} = {v}\n" for k, v in meta.items()).encode() if key == "controller" else b""
            body = pd.DataFrame({t_name: t, **cols}).to_csv(index=False, float_format="%.17g", lineterminator="\n").encode()
            rows, crcs = _line_blocks(body)
            record = f"# {CHECK_KEY} = rows {rows - 1}; header {zlib.crc32(head):08x}; crc32 per {BLOCK_LINES} lines {','.join(f'{c:08x}' for c in crcs)}\n"
            with open(tmp, "wb") as f:
                f.write(head + record.encode() + body)
    return outs


def _line_blocks(body: bytes) -> tuple[int, list[int]]:
    """``(lines, crc32 of each block of BLOCK_LINES lines)`` of CSV text (the last line may lack its newline)."""
    ends = np.flatnonzero(np.frombuffer(body, dtype=np.uint8) == 10) + 1
    if body and not body.endswith(b"\n"):
        ends = np.append(ends, len(body))
    cuts = np.concatenate([[0], ends[BLOCK_LINES - 1:: BLOCK_LINES], [] if ends.size % BLOCK_LINES == 0 else [ends[-1]]]).astype(np.int64) if ends.size else np.zeros(1, dtype=np.int64)
    view = memoryview(body)
    return int(ends.size), [zlib.crc32(view[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]


def _check_csv(path: Path, head: bytes, record: str | None, body: bytes) -> list[str]:
    """Hold the text against its integrity record; the warnings (none, or: no record)."""
    if record is None:
        if b"crc32 per " in head or CHECK_KEY[1:].encode() in head:  # a record line damaged out of shape: not another tool's table
            raise CorruptLogError(f"{path}: its integrity record ({CHECK_KEY}) is damaged: the table cannot be verified")
        return [f"{path}: " + UNVERIFIED.format(f"a '# {CHECK_KEY} = ...' header line")]
    import re

    m = re.fullmatch(r"rows (\d+); header ([0-9a-f]{8}); crc32 per (\d+) lines ((?:[0-9a-f]{8})(?:,[0-9a-f]{8})*)", record)
    if m is None or int(m.group(3)) != BLOCK_LINES:
        raise CorruptLogError(f"{path}: its integrity record ({CHECK_KEY}) is damaged: the table cannot be verified")
    rows, header, crcs = int(m.group(1)), int(m.group(2), 16), [int(c, 16) for c in m.group(4).split(",")]
    if zlib.crc32(head) != header:
        raise CorruptLogError(f"{path}: the metadata header lines were changed or damaged (their crc32 does not match the integrity record)")
    lines, got = _line_blocks(body)
    if lines - 1 < rows:
        raise CorruptLogError(f"{path}: truncated: {max(lines - 1, 0)} of the {rows} rows its integrity record counts (the last one read may be cut short)")
    if lines - 1 > rows:
        raise CorruptLogError(f"{path}: {lines - 1} rows where its integrity record counts {rows}: rows were added or split")
    for i, (a, b) in enumerate(zip(crcs, got)):
        if a != b:
            lo = max(0, i * BLOCK_LINES - 1)
            hi = min(rows, (i + 1) * BLOCK_LINES - 1) - 1
            raise CorruptLogError(f"{path}: " + ("the column names were" if i == 0 and hi < 0 else f"rows {lo} to {hi} were") + " changed or damaged (their crc32 does not match the integrity record)")
    if len(crcs) != len(got):
        raise CorruptLogError(f"{path}: its integrity record ({CHECK_KEY}) is damaged: the table cannot be verified")
    return []


def write_parquet(run: RunLog, path: str | os.PathLike) -> list[Path]:
    """Write ``path`` (and its ``.accel.parquet`` companion if the run has accelerometers), atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    outs = [path] + ([companion(path)] if run.has_accel else [])
    meta = run.meta.to_strings()
    if run.has_accel:
        meta[ACCEL_FILE_KEY] = companion(path).name
    with atomic_outputs(*outs) as temps:
        for key, tmp in zip(("controller", "accel"), temps):
            t_name, t, cols = _columns_out(run, key)
            table = pa.table({t_name: t, **cols})
            schema_meta = {METADATA_NAME: json.dumps(meta)} if key == "controller" else {}
            check = {"rows": table.num_rows, "block_rows": BLOCK_ROWS, "metadata_crc32": zlib.crc32(schema_meta.get(METADATA_NAME, "").encode()),
                     "columns": {n: _column_blocks(np.asarray(v, dtype=np.float64)) for n, v in {t_name: t, **cols}.items()}}  # fmt: skip
            table = table.replace_schema_metadata({**schema_meta, CHECK_NAME: json.dumps(check)})
            pq.write_table(table, tmp, compression="zstd")
    return outs


def _column_blocks(v: np.ndarray) -> list[int]:
    """crc32 of each block of BLOCK_ROWS values of a float64 column."""
    b = memoryview(np.ascontiguousarray(v, dtype=np.float64)).cast("B")
    step = BLOCK_ROWS * 8
    return [zlib.crc32(b[i: i + step]) for i in range(0, max(len(b), 1), step)]


def _check_parquet(path: Path, schema_meta: dict, cols: dict[str, np.ndarray]) -> list[str]:
    """Hold the columns and metadata against the integrity record; the warnings (none, or: no record)."""
    raw = schema_meta.get(CHECK_NAME.encode())
    if raw is None:
        return [f"{path}: " + UNVERIFIED.format(f"schema metadata {CHECK_NAME}")]
    try:
        check = json.loads(raw)
        rows, block, meta_crc, crcs = int(check["rows"]), int(check["block_rows"]), int(check["metadata_crc32"]), dict(check["columns"])
    except (ValueError, KeyError, TypeError):
        raise CorruptLogError(f"{path}: its integrity record ({CHECK_NAME}) is damaged: the table cannot be verified") from None
    if zlib.crc32(schema_meta.get(METADATA_NAME.encode(), b"")) != meta_crc:
        raise CorruptLogError(f"{path}: the run metadata ({METADATA_NAME}) was changed or damaged (its crc32 does not match the integrity record)")
    n = len(next(iter(cols.values()))) if cols else 0
    if n < rows:
        raise CorruptLogError(f"{path}: truncated: {n} of the {rows} rows its integrity record counts")
    if n > rows:
        raise CorruptLogError(f"{path}: {n} rows where its integrity record counts {rows}: rows were added")
    if sorted(crcs) != sorted(cols):
        raise CorruptLogError(f"{path}: columns {sorted(set(crcs) ^ set(cols))} differ from the integrity record's")
    for name, v in cols.items():
        for i, (a, b) in enumerate(zip(crcs[name], _column_blocks(v) if block == BLOCK_ROWS else [])):
            if a != b:
                raise CorruptLogError(f"{path}: column {name}: rows {i * block} to {min(rows, (i + 1) * block) - 1} were changed or damaged (their crc32 does not match the integrity record)")
    return []


# ----------------------------------------------------------------------------------------------
def _split_column(name: str, known: dict[str, tuple[str, bool]], where: str) -> tuple[str, str] | None:
    """``x_enc_mm`` -> (``x_enc``, ``mm``); None for a column that is not a channel."""
    for token in sorted(COLUMN_TOKENS, key=len, reverse=True):
        if name.endswith("_" + token) and name[: -len(token) - 1] in known:
            ch = name[: -len(token) - 1]
            kind, unit = COLUMN_TOKENS[token]
            unit_factor(unit, known[ch][0], where=f"{where}: column {name}")  # wrong kind -> error
            return ch, unit
    if name in known:
        raise LogSchemaError(f"{where}: column {name}: no unit in the name (e.g. {name}_{INTERNAL_TOKEN[known[name][0]]})")
    for ch in sorted(known, key=len, reverse=True):
        if name.startswith(ch + "_"):
            raise LogSchemaError(
                f"{where}: column {name}: unknown unit {name[len(ch) + 1:]!r} for channel {ch} "
                f"(expected one of {', '.join(t for t, (k, _) in COLUMN_TOKENS.items() if k == known[ch][0])})"
            )
    return None


def _table_channels(where: str, columns: dict[str, np.ndarray], known, time_col: str):
    if time_col not in columns:
        raise LogSchemaError(f"{where}: no {time_col} column (columns: {', '.join(columns)})")
    out: dict[str, np.ndarray] = {}
    units: dict[str, str] = {}
    ignored = []
    for name, v in columns.items():
        if name == time_col:
            continue
        split = _split_column(name, known, where)
        if split is None:
            ignored.append(name)
            continue
        ch, unit = split
        if ch in out:
            raise LogSchemaError(f"{where}: channel {ch} appears in two columns")
        out[ch] = v * unit_factor(unit, known[ch][0], where=f"{where}: column {name}")
        units[ch] = unit
    return np.asarray(columns[time_col], dtype=np.float64), out, units, ignored


def _numeric(where: str, df) -> dict[str, np.ndarray]:
    if len(df) == 0:
        raise LogDataError(f"{where}: no samples: the table has {len(df.columns)} columns but no rows")
    cols = {}
    for name in df.columns:
        s = df[name]
        if s.dtype.kind not in "fiu":
            import pandas as pd

            bad = pd.to_numeric(s, errors="coerce").isna() & s.notna()
            i = int(np.argmax(bad.to_numpy())) if bad.any() else 0
            raise LogSchemaError(f"{where}: column {name}: row {i}: expected a number, found {s.iloc[i]!r}")
        cols[str(name)] = s.to_numpy(dtype=np.float64)
    return cols


def _read_csv_table(path: Path) -> tuple[dict[str, str], dict[str, np.ndarray], list[str], str]:
    """``(metadata, columns, warnings, sha256)`` of one CSV table, held to its integrity record
    (the file is read once: the hash is of the bytes parsed)."""
    import hashlib
    import io

    import pandas as pd

    meta: dict[str, str] = {}
    data = path.read_bytes()
    head, record, off = [], None, 0
    while off < len(data) and data[off: off + 1] == b"#":
        end = data.find(b"\n", off)
        end = len(data) if end < 0 else end + 1
        line = data[off:end]
        off = end
        try:
            text = line.decode("utf-8")[1:].strip()
        except UnicodeDecodeError:
            raise LogFormatError(f"{path}: not a text CSV file") from None
        if " = " in text:
            k, v = text.split(" = ", 1)
            if k.strip() == CHECK_KEY and record is None:
                record = v.strip()
                continue
            meta[k.strip()] = v.strip()
        head.append(line)
    body = data[off:]
    warnings = _check_csv(path, b"".join(head), record, body)
    try:
        df = pd.read_csv(io.BytesIO(body), **_csv_exact())
    except UnicodeDecodeError:
        raise LogFormatError(f"{path}: not a text CSV file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise LogFormatError(f"{path}: not a readable CSV table ({str(exc).splitlines()[0]})") from None
    return meta, _numeric(str(path), df), warnings, hashlib.sha256(data).hexdigest()


def _read_parquet_table(path: Path) -> tuple[dict[str, str], dict[str, np.ndarray], list[str], str]:
    """``(metadata, columns, warnings, sha256)`` of one Parquet table, held to its integrity record."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError, ValueError, IndexError) as exc:  # whatever damaged bytes make pyarrow raise
        raise LogFormatError(f"{path}: not a readable Parquet file ({str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__})") from None
    raw = (table.schema.metadata or {}).get(METADATA_NAME.encode())
    meta = {}
    if raw is not None:
        try:
            meta = {str(k): str(v) for k, v in json.loads(raw).items()}
        except (ValueError, AttributeError):
            raise LogSchemaError(f"{path}: Parquet metadata {METADATA_NAME}: not a JSON object of strings") from None
    cols = {}
    for name in table.column_names:
        col = table.column(name)
        if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
            raise LogSchemaError(f"{path}: column {name}: expected numbers, found {col.type}")
        cols[name] = col.to_numpy().astype(np.float64, copy=False)
    warnings = _check_parquet(path, table.schema.metadata or {}, cols)
    if table.num_rows == 0:
        raise LogDataError(f"{path}: no samples: the table has {table.num_columns} columns but no rows")
    return meta, cols, warnings, sha256_file(path)


def read_table(path: str | os.PathLike, kind: str) -> tuple[dict[str, str], dict[str, np.ndarray], list[str], str]:
    """One CSV (``kind="csv"``) or Parquet table: ``(metadata strings, columns as float64, warnings,
    the file's sha256)``, held to its integrity record (see the module doc)."""
    return (_read_csv_table if kind == "csv" else _read_parquet_table)(Path(path))


def read_table_run(path: str | os.PathLike, kind: str) -> RunLog:
    """Read a CSV (``kind="csv"``) or Parquet run log and its accelerometer companion, if any."""
    path = Path(path)
    meta_strings, columns, warnings, digest = read_table(path, kind)
    where = str(path)
    if "t_dev_s" in columns and "t_s" not in columns:
        raise LogSchemaError(f"{where}: this is an accelerometer table (column t_dev_s); read its run log and join it with --accel {path.name}")
    if not meta_strings:
        raise LogSchemaError(f"{where}: no run metadata ({'# key = value header lines' if kind == 'csv' else 'schema metadata ' + METADATA_NAME}; see datasets/README.md)")
    accel_name = meta_strings.pop(ACCEL_FILE_KEY, None)
    meta = RunMeta.from_strings(meta_strings, where=where)
    t, ctrl, units, ignored = _table_channels(where, columns, controller_channels(meta.axes), "t_s")
    hashes = {path.name: digest}
    t_a = acc = None
    if accel_name:
        if accel_name in (".", "..") or "/" in accel_name or "\\" in accel_name or "\0" in accel_name:
            raise LogSchemaError(f"{where}: metadata {ACCEL_FILE_KEY} = {accel_name!r}: expected the name of a file beside it (no folders)")
        apath = path.with_name(accel_name)
        if not apath.exists():
            raise LogSchemaError(f"{where}: its accelerometer table {accel_name} is missing (expected beside it)")
        _, acols, awarn, adigest = read_table(apath, kind)
        if awarn and not warnings:  # the workbench wrote the run table with its record, so it wrote the companion's too
            raise CorruptLogError(f"{apath}: its integrity record is missing or damaged, while {path.name}'s is intact: the table cannot be verified")
        warnings += awarn
        t_a, acc, aunits, aignored = _table_channels(str(apath), acols, accel_channels(meta.axes), "t_dev_s")
        units.update(aunits)
        ignored += aignored
        hashes[apath.name] = adigest
    run = from_columns(meta, t, ctrl, accel_t_dev_s=t_a, accel=acc, units=units, where=where)
    run.format = kind
    run.sha256 = hashes
    run.warnings = warnings + run.warnings + [f"ignored column {c}" for c in ignored]
    return run


# ----------------------------------------------------------------------------------------------
def read_klipper(path: str | os.PathLike, axes: tuple[str, ...] = ("x", "y")) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, str]]:
    """Klipper raw accelerometer CSV -> (device time stamps (M,) s, axis -> (M,) m/s², declared units).

    Format: a first line ``#time,accel_x,accel_y,accel_z``, then one row per sample: device time (s)
    and accelerations in mm/s². Columns ``accel_<axis>`` map to the run's axes; others are ignored.
    """
    import pandas as pd

    path = Path(path)
    where = str(path)
    with open(path, "rb") as f:
        first = f.readline().decode("utf-8", errors="replace").strip()
    if not first.startswith("#time,"):
        raise LogFormatError(f"{where}: not a Klipper accelerometer log (first line {first[:40]!r}, expected '#time,accel_x,accel_y,accel_z')")
    names = [c.strip() for c in first[1:].split(",")]
    try:
        df = pd.read_csv(path, skiprows=1, header=None, names=names, comment="#", **_csv_exact())
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise LogFormatError(f"{where}: not a readable CSV table ({str(exc).splitlines()[0]})") from None
    cols = _numeric(where, df)
    missing = [f"accel_{a}" for a in axes if f"accel_{a}" not in cols]
    if missing:
        raise LogSchemaError(f"{where}: missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)} for axes {','.join(axes)}")
    factor = unit_factor("mm/s^2", "acceleration", where=where)
    return cols["time"], {a: cols[f"accel_{a}"] * factor for a in axes}, {f"accel_{a}": "mm/s^2" for a in axes}

"""Run logs as CSV or Parquet tables, and Klipper-style accelerometer CSV logs.

A tabular run is one table per stream: the controller table ``<name>.csv`` / ``<name>.parquet``
(column ``t_s``) and, if the run has accelerometers, the companion ``<name>.accel.csv`` /
``<name>.accel.parquet`` (column ``t_dev_s``) beside it. Column names carry the unit:
``<channel>_<unit>`` (``x_enc_mm``, ``x_c_um``, ``accel_x_g``, ``spindle_rpm``; tokens in
:data:`~workbench.ingest.schema.COLUMN_TOKENS`). Metadata: CSV header lines ``# key = value``;
Parquet schema metadata ``feedrate_twin.run`` (a JSON object of strings).

Klipper's raw accelerometer dumps (``#time,accel_x,accel_y,accel_z``; seconds, mm/s²) are read
as an accelerometer stream to join to a run (:func:`read_klipper`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from workbench.errors import LogDataError, LogFormatError, LogSchemaError
from workbench.ingest.files import atomic_outputs, sha256_file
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
    with atomic_outputs(*outs) as temps:
        for key, tmp in zip(("controller", "accel"), temps):
            t_name, t, cols = _columns_out(run, key)
            with open(tmp, "w", newline="") as f:
                if key == "controller":
                    for k, v in meta.items():
                        f.write(f"# {k} = {_one_line(v)}\n")
                pd.DataFrame({t_name: t, **cols}).to_csv(f, index=False, float_format="%.17g")
    return outs


def _one_line(v: str) -> str:
    return v.replace("\r", " ").replace("\n", " ")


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
            if key == "controller":
                table = table.replace_schema_metadata({METADATA_NAME: json.dumps(meta)})
            pq.write_table(table, tmp, compression="zstd")
    return outs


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


def _read_csv_table(path: Path) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    import pandas as pd

    meta: dict[str, str] = {}
    skip = 0
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if not line.startswith("#"):
                    break
                skip += 1
                body = line[1:].strip()
                if " = " in body:
                    k, v = body.split(" = ", 1)
                    meta[k.strip()] = v.strip()
        df = pd.read_csv(path, skiprows=skip, **_csv_exact())
    except UnicodeDecodeError:
        raise LogFormatError(f"{path}: not a text CSV file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise LogFormatError(f"{path}: not a readable CSV table ({str(exc).splitlines()[0]})") from None
    return meta, _numeric(str(path), df)


def _read_parquet_table(path: Path) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise LogFormatError(f"{path}: not a readable Parquet file ({str(exc)[:160]})") from None
    raw = (table.schema.metadata or {}).get(METADATA_NAME.encode())
    meta = {}
    if raw is not None:
        try:
            meta = {str(k): str(v) for k, v in json.loads(raw).items()}
        except (ValueError, AttributeError):
            raise LogSchemaError(f"{path}: Parquet metadata {METADATA_NAME}: not a JSON object of strings") from None
    if table.num_rows == 0:
        raise LogDataError(f"{path}: no samples: the table has {table.num_columns} columns but no rows")
    cols = {}
    for name in table.column_names:
        col = table.column(name)
        if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
            raise LogSchemaError(f"{path}: column {name}: expected numbers, found {col.type}")
        cols[name] = col.to_numpy().astype(np.float64, copy=False)
    return meta, cols


def read_table_run(path: str | os.PathLike, kind: str) -> RunLog:
    """Read a CSV (``kind="csv"``) or Parquet run log and its accelerometer companion, if any."""
    path = Path(path)
    read = _read_csv_table if kind == "csv" else _read_parquet_table
    meta_strings, columns = read(path)
    where = str(path)
    if "t_dev_s" in columns and "t_s" not in columns:
        raise LogSchemaError(f"{where}: this is an accelerometer table (column t_dev_s); read its run log and join it with --accel {path.name}")
    if not meta_strings:
        raise LogSchemaError(f"{where}: no run metadata ({'# key = value header lines' if kind == 'csv' else 'schema metadata ' + METADATA_NAME}; see datasets/README.md)")
    accel_name = meta_strings.pop(ACCEL_FILE_KEY, None)
    meta = RunMeta.from_strings(meta_strings, where=where)
    t, ctrl, units, ignored = _table_channels(where, columns, controller_channels(meta.axes), "t_s")
    hashes = {path.name: sha256_file(path)}
    t_a = acc = None
    if accel_name:
        if accel_name in (".", "..") or "/" in accel_name or "\\" in accel_name or "\0" in accel_name:
            raise LogSchemaError(f"{where}: metadata {ACCEL_FILE_KEY} = {accel_name!r}: expected the name of a file beside it (no folders)")
        apath = path.with_name(accel_name)
        if not apath.exists():
            raise LogSchemaError(f"{where}: its accelerometer table {accel_name} is missing (expected beside it)")
        _, acols = read(apath)
        t_a, acc, aunits, aignored = _table_channels(str(apath), acols, accel_channels(meta.axes), "t_dev_s")
        units.update(aunits)
        ignored += aignored
        hashes[apath.name] = sha256_file(apath)
    run = from_columns(meta, t, ctrl, accel_t_dev_s=t_a, accel=acc, units=units, where=where)
    run.format = kind
    run.sha256 = hashes
    run.warnings += [f"ignored column {c}" for c in ignored]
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

"""Run logs as MCAP files: the per-sample (JSON) and block (ros1) encodings, written and read.

Layout (``datasets/README.md`` is the reference a writer needs):

- metadata record ``feedrate_twin.run``: :class:`~workbench.ingest.schema.RunMeta` as strings;
- topic ``/controller``: the controller stream; topic ``/accel``: the accelerometer stream;
- channel metadata ``unit.<field>`` declares each field's unit (``mm``, ``m/s^2``, ``g``, ``rpm``, ...);
- **per-sample** encoding: message encoding ``json`` with a ``jsonschema`` schema, one message per
  sample ``{"t": <s>, "x_c": ..., ...}`` (``t`` may be omitted: then ``log_time`` is the stamp), so
  Foxglove plots ``/controller.x_c`` as it is;
- **block** encoding: message encoding ``ros1`` with a ``ros1msg`` schema, many samples per message:
  ``float64 t0, float64 period, uint64 index0, float64[] t, float64[] <field>...``; sample ``i`` of a
  block is at ``t0 + (index0 + i) * period`` unless ``t`` is non-empty (explicit stamps).
  Binary arrays, so a reader maps them without parsing text (about 10x faster than base64 in JSON).

Chunks are zstd-compressed with CRCs; the writer also stores the data-section CRC and a crc32 of
the metadata record, and the reader checks all three, so damage is found rather than read as data.
Writing uses the ``mcap`` library; reading scans the data section itself (:class:`_Records`: the
library's reader builds a Python object per record, 5x slower on per-sample logs) and parses
schema, channel and metadata records with the library's record classes.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from workbench import __version__
from workbench.errors import CorruptLogError, LogFormatError, LogSchemaError, OutputError
from workbench.files import atomic_outputs
from workbench.ingest.files import MCAP_MAGIC
from workbench.ingest.schema import (
    INTERNAL_UNIT,
    METADATA_NAME,
    RunLog,
    RunMeta,
    accel_channels,
    controller_channels,
    from_columns,
    unit_factor,
)

TOPICS = {"controller": "/controller", "accel": "/accel"}
ENCODINGS = ("block", "sample")
LIBRARY = f"feedrate-twin-workbench {__version__}"
#: samples per block message (5 s of each stream on the reference machine)
BLOCK_SECONDS = 5.0

_ROS1_TYPES = {
    "float64": "<f8", "float32": "<f4", "int64": "<i8", "uint64": "<u8", "int32": "<i4",
    "uint32": "<u4", "int16": "<i2", "uint16": "<u2", "int8": "i1", "uint8": "u1", "bool": "u1",
}
_BLOCK_TIME_FIELDS = ("t0", "period", "index0", "t")
METADATA_CRC_KEY = "crc32"


# ----------------------------------------------------------------------------------------------
# writing
def write_mcap(
    run: RunLog, path: str | os.PathLike, *, encoding: str = "block", block_s: float = BLOCK_SECONDS, chunk_bytes: int = 1 << 20
) -> None:
    """Write ``run`` to ``path`` atomically (nothing is left there if writing fails).

    ``block_s``: seconds of samples per block message; ``chunk_bytes``: uncompressed bytes per
    zstd chunk (the unit that a damaged file loses and ``salvage`` keeps or drops).
    """
    from mcap.writer import CompressionType, Writer

    if encoding not in ENCODINGS:
        raise OutputError(f"MCAP encoding {encoding!r}: expected one of {', '.join(ENCODINGS)}")
    streams = _streams(run)
    with atomic_outputs(path) as (tmp,):
        with open(tmp, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD, chunk_size=chunk_bytes, enable_crcs=True, enable_data_crcs=True)
            w.start(profile="", library=LIBRARY)
            w.add_metadata(METADATA_NAME, _with_crc(run.meta.to_strings()))
            producers = []
            origin = log_time_origin(streams)
            for key, (t, cols, period, desc) in streams.items():
                units = {f"unit.{c}": INTERNAL_UNIT[kind] for c, kind in _kinds(run, key).items() if c in cols}
                if encoding == "block":
                    sid = w.register_schema(f"feedrate_twin.{desc}Block", "ros1msg", _ros1_schema(desc, cols).encode())
                    cid = w.register_channel(TOPICS[key], "ros1", sid, metadata=units)
                    n_block = max(1, int(round(block_s / period)))
                    producers.append(_block_messages(cid, t, cols, period, n_block, origin))
                else:
                    sid = w.register_schema(f"feedrate_twin.{desc}Sample", "jsonschema", _json_schema(desc, cols, units).encode())
                    cid = w.register_channel(TOPICS[key], "json", sid, metadata=units)
                    producers.append(_sample_messages(cid, t, cols, origin))
            _write_in_time_order(w, producers)
            w.finish()


def _metadata_crc(meta: dict[str, str]) -> str:
    import zlib

    return f"{zlib.crc32(json.dumps(meta, sort_keys=True).encode()):08x}"


def _with_crc(meta: dict[str, str]) -> dict[str, str]:
    """The metadata plus ``crc32`` of its canonical JSON: damage to the record is found even in a
    truncated file, where the data-section CRC is never reached."""
    return {**meta, METADATA_CRC_KEY: _metadata_crc(meta)}


def _streams(run: RunLog) -> dict[str, tuple[np.ndarray, dict[str, np.ndarray], float, str]]:
    out = {"controller": (run.t_s, run.controller_columns(), run.meta.ts, "Controller")}
    if run.has_accel:
        t = run.accel_t_dev_s
        med = float(np.median(np.diff(t)))
        out["accel"] = (t, run.accel_columns(), 1.0 / round(1.0 / med, 6), "Accel")
    return out


def log_time_origin(streams) -> float:
    """The time (s) that MCAP ``log_time`` 0 stands for: 0, or the earliest stamp of any stream when
    one starts before 0 (an accelerometer whose clock runs ahead of the controller's). MCAP log times
    are unsigned; the messages carry the stamps themselves, so the origin only shifts the index."""
    starts = [float(t[0]) for t, *_ in streams.values() if t.size]
    return min([0.0, *starts])


def _kinds(run: RunLog, key: str) -> dict[str, str]:
    chans = controller_channels(run.axes) if key == "controller" else accel_channels(run.axes)
    return {c: kind for c, (kind, _) in chans.items()}


def _ros1_schema(desc: str, cols: dict[str, np.ndarray]) -> str:
    lines = [
        f"# feedrate_twin.{desc}Block: samples i = 0..n-1 at t0 + (index0 + i) * period (s), or at t[i] if t is not empty",
        "float64 t0",
        "float64 period",
        "uint64 index0",
        "float64[] t",
    ]
    lines += [f"float64[] {c}" for c in cols]
    return "\n".join(lines) + "\n"


def _json_schema(desc: str, cols: dict[str, np.ndarray], units: dict[str, str]) -> str:
    props = {"t": {"type": "number", "description": "time stamp (s)"}}
    props.update({c: {"type": "number", "description": f"unit {units[f'unit.{c}']}"} for c in cols})
    return json.dumps({"title": f"feedrate_twin.{desc}Sample", "type": "object", "properties": props, "required": list(props)})


def _block_time(t: np.ndarray, period: float) -> tuple[float, float, int, np.ndarray | None]:
    """(t0, period, index0, explicit stamps or None) that reproduce ``t`` bit for bit."""
    n = t.size
    for t0, index0, per in ((0.0, int(round(t[0] / period)), period), (float(t[0]), 0, period)):
        if index0 >= 0 and np.array_equal(t0 + (index0 + np.arange(n)) * per, t):
            return t0, per, index0, None
    return float(t[0]), period, 0, t


def _block_messages(cid: int, t: np.ndarray, cols: dict[str, np.ndarray], period: float, n_block: int, origin: float = 0.0):
    for start in range(0, t.size, n_block):
        seg = slice(start, start + n_block)
        tt = t[seg]
        t0, per, index0, explicit = _block_time(tt, period)
        parts = [struct.pack("<ddQ", t0, per, index0)]
        stamps = explicit if explicit is not None else np.zeros(0)
        for arr in (stamps, *(c[seg] for c in cols.values())):
            parts.append(struct.pack("<I", arr.size))
            parts.append(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        yield int(round((tt[0] - origin) * 1e9)), cid, b"".join(parts)


def _sample_messages(cid: int, t: np.ndarray, cols: dict[str, np.ndarray], origin: float = 0.0, batch: int = 20000):
    names = ["t", *cols]
    template = "{" + ",".join(f'"{c}":%r' for c in names) + "}"
    for start in range(0, t.size, batch):
        seg = slice(start, start + batch)
        for row in zip(t[seg].tolist(), *(c[seg].tolist() for c in cols.values())):
            yield int(round((row[0] - origin) * 1e9)), cid, (template % row).encode()


def _write_in_time_order(w, producers) -> None:
    """Merge the streams' messages by log time (each stream is already in time order)."""
    import heapq

    for log_time, cid, data in heapq.merge(*producers, key=lambda m: m[0]):
        w.add_message(cid, log_time=log_time, data=data, publish_time=log_time)


# ----------------------------------------------------------------------------------------------
# reading
def read_mcap(path: str | os.PathLike, *, salvage: bool = False) -> RunLog:
    """Read a run log written in either encoding (or both, per topic).

    Raises :class:`LogFormatError` (not MCAP), :class:`CorruptLogError` (truncated or damaged; says
    how many messages were readable), :class:`LogSchemaError` (metadata, channels, units) or
    :class:`~workbench.errors.LogDataError` (samples). With ``salvage=True`` a truncated or
    damaged file yields the messages of its intact chunks before the damage, with a warning in
    :attr:`RunLog.warnings`.
    """
    p = Path(path)
    where = str(p)
    with open(p, "rb") as f:
        data = f.read()
    if not data.startswith(MCAP_MAGIC):
        raise LogFormatError(f"{where}: not an MCAP file (it does not start with the MCAP magic bytes)")
    from concurrent.futures import ThreadPoolExecutor

    records = _Records()
    damage = None
    with ThreadPoolExecutor(max_workers=max(2, min(8, os.cpu_count() or 2))) as pool:
        digest = pool.submit(_sha256_bytes, data)  # provenance hash, beside the scan (hashlib drops the GIL)
        try:
            records.scan(data, pool)
        except _Damage as exc:
            damage = str(exc)
        except Exception as exc:  # noqa: BLE001 -- any failure of parsing damaged bytes is damage, said as such
            damage = f"corrupt MCAP file: {type(exc).__name__} near byte {records.pos}: {str(exc)[:120]}"
        sha = digest.result()
    schemas, channels, messages, metadata, count = records.schemas, records.channels, records.messages, records.metadata, records.count
    if damage is not None and damage.startswith("corrupt MCAP file: data-section CRC mismatch"):
        # found only at the end, over the whole data section: the damage cannot be located (a
        # flipped opcode can hide a chunk, so the chunks read are not a prefix): nothing to keep
        raise CorruptLogError(f"{where}: {damage}; its place cannot be located, so nothing can be salvaged", messages_read=0)
    if damage is not None:
        if not salvage or not count:
            keep = "--salvage keeps them" if count else "nothing to salvage"
            raise CorruptLogError(f"{where}: {damage}; {count} messages were readable before it ({keep})", messages_read=count)
    checked = METADATA_CRC_KEY in metadata.get(METADATA_NAME, {})
    if damage is not None and not checked and not damage.startswith("truncated MCAP file"):
        # damaged bytes (not a clean cut) and a metadata record that cannot vouch for itself: it may
        # be damaged too (a flipped length can even swallow its crc32), so keep nothing. A file cut
        # short keeps its metadata intact and is salvaged with a warning (third-party writers
        # carry no crc32)
        raise CorruptLogError(
            f"{where}: {damage}, and the metadata record {METADATA_NAME} carries no crc32 to show it is intact: nothing salvaged",
            messages_read=0,
        )
    run = _assemble(where, schemas, channels, messages, metadata)
    run.format = "mcap"
    run.sha256 = {p.name: sha}
    if damage is None and not checked and not records.data_crc:
        # neither the record's own crc32 nor a data-section CRC covers the metadata (the mcap
        # library's writer stores neither by default): a flipped byte there reads as other values
        run.warnings.insert(0, f"the metadata record {METADATA_NAME} carries no crc32 and the file no data-section CRC: its values could not be verified (check them)")
    if damage is not None:
        run.warnings.insert(
            0,
            f"salvaged: {damage}; kept the {count} messages before it ({run.duration_s:.3f} s of controller samples); "
            + ("metadata verified by its crc32" if checked else "the metadata record has no crc32 and could not be verified: check it"),
        )
    return run


def _sha256_bytes(data: bytes) -> str:
    import hashlib

    return hashlib.sha256(data).hexdigest()


class _Damage(Exception):
    """Found while scanning: truncation, a CRC mismatch, an impossible record."""


class _Records:
    """A sequential scan of an MCAP file's data section (the summary section is not needed).

    The mcap library's stream reader builds a Python object per record, which is slow for
    per-sample logs (9 M messages an hour), so messages are cut out of each chunk here; schema,
    channel and metadata records (a handful) are parsed by the library. Chunks are decompressed,
    length- and CRC-checked, and their messages kept only when the whole chunk is sound: a damaged
    file yields exactly the messages of the intact chunks before the damage.
    """

    def __init__(self) -> None:
        self.schemas: dict = {}
        self.channels: dict = {}
        self.data_crc = False  # the data-section CRC was present and matched
        self.metadata: dict[str, dict[str, str]] = {}
        self.messages: dict[int, list[tuple[int, bytes]]] = {}
        self.count = 0
        self.pos = 0

    def _inner(self, op: int, body, where: str) -> None:
        from io import BytesIO

        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Metadata, Schema

        stream = ReadDataStream(BytesIO(bytes(body)))
        if op == 0x03:
            rec = Schema.read(stream)
            self.schemas.setdefault(rec.id, rec)
        elif op == 0x04:
            rec = Channel.read(stream)
            self.channels.setdefault(rec.id, rec)
        elif op == 0x0C:
            rec = Metadata.read(stream)
            self.metadata.setdefault(rec.name, dict(rec.metadata))

    def scan(self, data: bytes, pool) -> None:
        """Walk the records in order; chunks are inflated and checked in ``pool``, used in file order."""
        import zlib

        size = len(data)
        head = struct.Struct("<BQ").unpack_from
        off = len(MCAP_MAGIC)
        items: list = []  # in file order: ("chunk", at, future) | ("message", ch, t, data) | ("record", op, body)
        crc_check = None
        try:
            while True:
                self.pos = off
                if off == size:
                    raise _Damage(f"truncated MCAP file: it ends after {off} bytes, before the DataEnd record")
                if off + 9 > size:
                    raise _Damage(f"truncated MCAP file: it ends inside a record (at byte {size})")
                op, length = head(data, off)
                start, end = off + 9, off + 9 + length
                if end > size:
                    if length > size:
                        raise _Damage(f"truncated or corrupt MCAP file: a record at byte {off} claims {length} bytes, more than the file holds")
                    raise _Damage(f"truncated MCAP file: it ends inside a record (at byte {size})")
                if op == 0x06:
                    items.append(("chunk", off, pool.submit(_inflate, memoryview(data)[start:end], off)))
                elif op == 0x05:
                    if length < 22:
                        raise _Damage(f"corrupt MCAP file: a message at byte {off} is {length} bytes long")
                    ch, _, log_time, _ = struct.unpack_from("<HIQQ", data, start)
                    items.append(("message", ch, log_time, data[start + 22 : end]))
                elif op in (0x03, 0x04, 0x0C):
                    items.append(("record", op, memoryview(data)[start:end]))
                elif op == 0x0F:  # DataEnd: the CRC of everything before it
                    (crc,) = struct.unpack_from("<I", data, start)
                    if crc:
                        crc_check = (crc, off)
                    break
                elif op == 0x02:
                    raise _Damage(f"corrupt MCAP file: footer at byte {off} before the DataEnd record")
                off = end
        finally:
            self._use(items)  # what came before the damage (a damaged chunk stops it first)
        # The data-section CRC guards the records outside the chunks, and the record structure
        # itself: a flipped opcode can turn a chunk into a record that is skipped, and every
        # chunk read is still sound. Always checked (zlib: 0.35 ms per MB here).
        if crc_check is not None:
            if zlib.crc32(memoryview(data)[: crc_check[1]]) != crc_check[0]:
                raise _Damage("corrupt MCAP file: data-section CRC mismatch: a record outside the CRC-checked chunks is damaged")
            self.data_crc = True

    def _use(self, items: list) -> None:
        head = struct.Struct("<BQ").unpack_from
        msg = struct.Struct("<HIQQ").unpack_from
        for item in items:
            if item[0] == "message":
                _, ch, log_time, payload = item
                self.messages.setdefault(ch, []).append((log_time, payload))
                self.count += 1
                continue
            if item[0] == "record":
                self._inner(item[1], item[2], "")
                continue
            _, at, future = item
            self.pos = at
            out = future.result()  # raises _Damage for a damaged chunk
            found: list[tuple[int, int, memoryview]] = []
            inner: list = []
            view = memoryview(out)  # message payloads are views into the chunk, not copies
            off, n = 0, len(out)
            while off < n:
                if off + 9 > n:
                    raise _Damage(f"corrupt MCAP file: chunk at byte {at} ends inside a record")
                op, length = head(out, off)
                start, end = off + 9, off + 9 + length
                if end > n:
                    raise _Damage(f"corrupt MCAP file: a record in the chunk at byte {at} runs past the chunk's end")
                if op == 0x05:
                    if length < 22:
                        raise _Damage(f"corrupt MCAP file: a message in the chunk at byte {at} is {length} bytes long")
                    ch, _, log_time, _ = msg(out, start)
                    found.append((ch, log_time, view[start + 22 : end]))
                elif op in (0x03, 0x04):
                    inner.append((op, view[start:end]))
                off = end
            for op, body in inner:
                self._inner(op, body, "")
            for ch, log_time, payload in found:  # the whole chunk was sound: keep its messages
                self.messages.setdefault(ch, []).append((log_time, payload))
            self.count += len(found)


def _inflate(body: memoryview, at: int) -> bytes:
    """Decompress one chunk record's records and check their length and CRC (runs in a worker thread)."""
    import zlib

    _, _, usize, ucrc, clen = struct.unpack_from("<QQQII", body, 0)
    if 32 + clen + 8 > len(body):
        raise _Damage(f"corrupt MCAP file: chunk at byte {at} has an impossible header")
    compression = bytes(body[32 : 32 + clen]).decode("utf-8", errors="replace")
    (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
    payload = body[40 + clen : 40 + clen + rlen]
    if len(payload) != rlen:
        raise _Damage(f"corrupt MCAP file: chunk at byte {at} is shorter than it says")
    if compression == "zstd":
        import zstandard

        if usize > 64 * max(rlen, 1) + (1 << 20):
            raise _Damage(f"corrupt MCAP file: chunk at byte {at} claims {usize} bytes uncompressed from {rlen}")
        try:
            out = zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
        except zstandard.ZstdError as exc:
            raise _Damage(f"corrupt MCAP file: chunk at byte {at} does not decompress ({exc})") from None
    elif compression == "lz4":
        import lz4.frame

        try:
            out = lz4.frame.decompress(bytes(payload))
        except RuntimeError as exc:
            raise _Damage(f"corrupt MCAP file: chunk at byte {at} does not decompress ({exc})") from None
    elif compression == "":
        out = bytes(payload)
    else:
        raise _Damage(f"corrupt MCAP file: chunk at byte {at} has unknown compression {compression!r}")
    if len(out) != usize:
        raise _Damage(f"corrupt MCAP file: chunk at byte {at} holds {len(out)} bytes, its header says {usize}")
    if ucrc and zlib.crc32(out) != ucrc:
        raise _Damage(f"corrupt MCAP file: CRC mismatch in the chunk at byte {at}")
    return out


def _assemble(where, schemas, channels, messages, metadata) -> RunLog:
    if METADATA_NAME not in metadata:
        raise LogSchemaError(f"{where}: no metadata record {METADATA_NAME!r} (see datasets/README.md)")
    strings = dict(metadata[METADATA_NAME])
    crc = strings.pop(METADATA_CRC_KEY, None)
    if crc is not None and crc != _metadata_crc(strings):
        raise CorruptLogError(f"{where}: corrupt MCAP file: metadata record {METADATA_NAME} damaged (its crc32 does not match)")
    meta = RunMeta.from_strings(strings, where=where)
    by_topic: dict[str, object] = {}
    warnings = []
    for cid, ch in channels.items():
        if ch.topic in by_topic:
            raise LogSchemaError(f"{where}: two channels on topic {ch.topic}")
        by_topic[ch.topic] = ch
    for topic in by_topic:
        if topic not in TOPICS.values():
            warnings.append(f"ignored topic {topic}")
    if TOPICS["controller"] not in by_topic:
        raise LogSchemaError(f"{where}: no {TOPICS['controller']} channel: the controller stream is required")
    units: dict[str, str] = {}
    decoded = {}
    for key, topic in TOPICS.items():
        ch = by_topic.get(topic)
        if ch is None or not messages.get(ch.id):
            continue
        schema = schemas.get(ch.schema_id)
        if schema is None and ch.schema_id != 0:
            raise LogSchemaError(f"{where}: {topic}: schema {ch.schema_id} missing")
        kinds = {c: k for c, (k, _) in (controller_channels(meta.axes) if key == "controller" else accel_channels(meta.axes)).items()}
        t, cols = _decode_channel(where, topic, ch, schema, messages[ch.id])
        conv = {}
        for name, arr in cols.items():
            if name not in kinds:
                warnings.append(f"{topic}: ignored field {name}")
                continue
            unit = ch.metadata.get(f"unit.{name}")
            if unit is None:
                raise LogSchemaError(f"{where}: {topic} field {name}: no unit declared (channel metadata 'unit.{name}', e.g. {INTERNAL_UNIT[kinds[name]]!r})")
            factor = unit_factor(unit, kinds[name], where=f"{where}: {topic} field {name}")
            conv[name] = arr * factor if factor != 1.0 else arr
            units[name] = unit
        decoded[key] = (t, conv)
    if "controller" not in decoded:
        raise LogSchemaError(f"{where}: {TOPICS['controller']} has no messages")
    t_c, ctrl = decoded["controller"]
    t_a, acc = decoded.get("accel", (None, None))
    run = from_columns(meta, t_c, ctrl, accel_t_dev_s=t_a, accel=acc, units=units, where=where)
    run.warnings.extend(warnings)
    return run


def _decode_channel(where, topic, ch, schema, msgs) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    if ch.message_encoding == "json":
        return _decode_json(where, topic, msgs)
    if ch.message_encoding == "ros1":
        if schema is None or schema.encoding != "ros1msg":
            raise LogSchemaError(f"{where}: {topic}: ros1 messages need a ros1msg schema")
        return _decode_ros1(where, topic, _parse_ros1msg(where, topic, schema.data), msgs)
    raise LogSchemaError(f"{where}: {topic}: message encoding {ch.message_encoding!r} not supported (expected json or ros1)")


def _decode_json(where, topic, msgs) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    try:
        rows = json.loads(b"[" + b",".join(m[1] for m in msgs) + b"]")
    except (ValueError, UnicodeDecodeError):
        for i, m in enumerate(msgs):
            try:
                json.loads(bytes(m[1]))
            except (ValueError, UnicodeDecodeError) as exc:
                raise LogSchemaError(f"{where}: {topic} message {i}: not valid JSON ({exc})") from None
        raise LogSchemaError(f"{where}: {topic}: messages are not valid JSON") from None
    if not all(isinstance(r, dict) for r in rows):
        i = next(i for i, r in enumerate(rows) if not isinstance(r, dict))
        raise LogSchemaError(f"{where}: {topic} message {i}: expected a JSON object, found {type(rows[i]).__name__}")
    names = list(rows[0])
    cols: dict[str, np.ndarray] = {}
    for name in names:
        try:
            vals = [r[name] for r in rows]
        except KeyError:
            i = next(i for i, r in enumerate(rows) if name not in r)
            raise LogSchemaError(f"{where}: {topic} message {i} (t = {_stamp(msgs[i]):.6f} s): field {name} missing") from None
        if not set(map(type, vals)) <= {int, float}:  # JSON numbers only: not "1.0", true or null (numpy would take them)
            i = next(i for i, v in enumerate(vals) if type(v) not in (int, float))
            raise LogSchemaError(f"{where}: {topic} message {i} field {name}: expected a number, found {json.dumps(vals[i])}")
        try:
            cols[name] = np.array(vals, dtype=np.float64)
        except OverflowError:
            i = next(i for i, v in enumerate(vals) if abs(v) > 1.7e308)
            raise LogSchemaError(f"{where}: {topic} message {i} field {name}: {str(vals[i])[:20]}... is out of a float's range") from None
    extra = [i for i, r in enumerate(rows) if len(r) != len(names)]
    if extra:
        raise LogSchemaError(f"{where}: {topic} message {extra[0]}: fields {sorted(rows[extra[0]])} differ from the first message's {sorted(names)}")
    t = cols.pop("t") if "t" in cols else np.array([m[0] for m in msgs], dtype=np.float64) * 1e-9
    return t, cols


def _stamp(m) -> float:
    return m[0] * 1e-9


def _parse_ros1msg(where, topic, data: bytes) -> list[tuple[str, str, bool]]:
    """ros1msg text -> [(name, numpy dtype, is variable-length array)]; constants skipped."""
    fields = []
    for raw in data.decode("utf-8", errors="replace").splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line or "=" in line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise LogSchemaError(f"{where}: {topic}: cannot parse ros1msg line {raw.strip()!r}")
        typ, name = parts
        array = typ.endswith("[]")
        base = typ[:-2] if array else typ
        if base not in _ROS1_TYPES or ("[" in base):
            raise LogSchemaError(f"{where}: {topic}: field {name}: type {typ!r} not supported (numeric scalars and variable-length arrays)")
        fields.append((name, _ROS1_TYPES[base], array))
    names = [f[0] for f in fields]
    for req, is_array in (("t0", False), ("period", False), ("index0", False), ("t", True)):
        if req not in names:
            raise LogSchemaError(f"{where}: {topic}: block schema lacks field {req} (fields t0, period, index0, t come first; see datasets/README.md)")
        if dict((f[0], f[2]) for f in fields)[req] != is_array:
            raise LogSchemaError(f"{where}: {topic}: block field {req} must be {'an array' if is_array else 'a scalar'}")
    return fields


def _decode_ros1(where, topic, fields, msgs) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    data_names = [f[0] for f in fields if f[0] not in _BLOCK_TIME_FIELDS]
    parts: dict[str, list[np.ndarray]] = {n: [] for n in data_names}
    times: list[np.ndarray] = []
    count_of = struct.Struct("<I").unpack_from
    plan = [(name, np.dtype(dt), np.dtype(dt).itemsize, array, struct.Struct("<" + np.dtype(dt).char).unpack_from) for name, dt, array in fields]
    for i, m in enumerate(msgs):
        buf = m[1]
        size = len(buf)
        off = 0
        vals: dict[str, object] = {}
        try:
            for name, dtype, itemsize, array, scalar in plan:
                if array:
                    (count,) = count_of(buf, off)
                    off += 4
                    end = off + count * itemsize
                    if end > size:
                        raise struct.error("array runs past the end of the message")
                    vals[name] = np.frombuffer(buf, dtype=dtype, count=count, offset=off)
                    off = end
                else:
                    (vals[name],) = scalar(buf, off)
                    off += itemsize
        except struct.error as exc:
            raise LogSchemaError(f"{where}: {topic} block message {i}: does not match its schema ({exc})") from None
        lengths = {n: vals[n].size for n in data_names}
        n = lengths[data_names[0]] if data_names else 0
        if any(v != n for v in lengths.values()):
            raise LogSchemaError(f"{where}: {topic} block message {i}: arrays of different lengths {lengths}")
        stamps = vals["t"]
        if stamps.size:
            if stamps.size != n:
                raise LogSchemaError(f"{where}: {topic} block message {i}: {stamps.size} time stamps for {n} samples")
            times.append(stamps.astype(np.float64))
        else:
            period, t0 = float(vals["period"]), float(vals["t0"])
            if not (period > 0 and np.isfinite(period) and np.isfinite(t0)):
                raise LogSchemaError(f"{where}: {topic} block message {i}: period {period!r} and t0 {t0!r} do not define time stamps")
            times.append(t0 + (int(vals["index0"]) + np.arange(n)) * period)
        for name in data_names:
            parts[name].append(vals[name])
    from concurrent.futures import ThreadPoolExecutor

    def join(chunks: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(chunks).astype(np.float64, copy=False) if chunks else np.zeros(0)

    with ThreadPoolExecutor(max_workers=2) as pool:  # numpy copies without the GIL
        joined = list(pool.map(join, [times, *parts.values()]))
    return joined[0], dict(zip(parts, joined[1:]))

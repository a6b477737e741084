"""Random truncations and byte flips thrown at the MCAP reader (hypothesis).

The reader must never hang, never raise anything but a LogError, and never return wrong data:
a read either fails with a LogError, or returns exactly the original run; with salvage it returns a
prefix of the original (and says so), or fails.
"""

import signal
from contextlib import contextmanager

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from workbench.errors import LogError
from workbench.ingest import read_run

from conftest import FIXTURES

LOGS = FIXTURES / "logs"
ORIGINALS = {name: (LOGS / name).read_bytes() for name in ("good_block.mcap", "good_sample.mcap")}


REFERENCES = {name: read_run(LOGS / name) for name in ORIGINALS}


@contextmanager
def time_limit(seconds: int):
    def handler(signum, frame):
        raise TimeoutError(f"reader still busy after {seconds} s")

    old = signal.signal(signal.SIGALRM, handler)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def is_prefix(run, ref) -> bool:
    n, m = run.t_s.size, (run.accel_t_dev_s.size if run.has_accel else 0)
    if n > ref.t_s.size or not np.array_equal(run.t_s, ref.t_s[:n]):
        return False
    if any(not np.array_equal(v, ref.controller_columns()[k][:n]) for k, v in run.controller_columns().items()):
        return False
    if m and not np.array_equal(run.accel_t_dev_s, ref.accel_t_dev_s[:m]):
        return False
    return all(np.array_equal(v, ref.accel_columns()[k][:m]) for k, v in run.accel_columns().items())


def check(tmp_path, name, data: bytes, ref):
    path = tmp_path / "damaged.mcap"
    path.write_bytes(data)
    for salvage in (False, True):
        with time_limit(20):
            try:
                run = read_run(path, salvage=salvage)
            except LogError:
                continue
        assert is_prefix(run, ref), "returned data that is not (a prefix of) the original"
        complete = run.t_s.size == ref.t_s.size and (run.accel_t_dev_s.size == ref.accel_t_dev_s.size)
        salvaged = bool(run.warnings) and run.warnings[0].startswith("salvaged")
        if not salvage:
            assert complete and not salvaged, "a damaged read without salvage returned partial data"
        assert run.meta == ref.meta, "metadata changed"  # our files carry a crc32 of the metadata record


@settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(sorted(ORIGINALS)), cut=st.floats(0.0, 1.0))
def test_truncation(tmp_path, name, cut):
    data = ORIGINALS[name]
    check(tmp_path, name, data[: int(cut * len(data))], REFERENCES[name])


@settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    name=st.sampled_from(sorted(ORIGINALS)),
    flips=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=4),
)
def test_byte_flips(tmp_path, name, flips):
    data = bytearray(ORIGINALS[name])
    for where, mask in flips:
        data[int(where * len(data))] ^= mask
    check(tmp_path, name, bytes(data), REFERENCES[name])


def test_a_chunk_hidden_by_a_flipped_opcode_is_found(tmp_path):
    """Found by the thorough profile: a chunk's opcode 0x06 flipped to 0x07 (message index) made the
    reader skip the chunk while every chunk it read was sound, and return data with a gap."""
    import struct

    import pytest

    from workbench.errors import CorruptLogError

    data = bytearray(ORIGINALS["good_block.mcap"])
    off, chunks = 8, []
    while True:
        op, length = struct.unpack_from("<BQ", data, off)
        if op == 0x06:
            chunks.append(off)
        if op == 0x0F:
            break
        off += 9 + length
    assert len(chunks) >= 3
    data[chunks[1]] ^= 0x01  # 0x06 -> 0x07
    path = tmp_path / "hidden_chunk.mcap"
    path.write_bytes(bytes(data))
    for salvage in (False, True):
        with pytest.raises(CorruptLogError, match="data-section CRC mismatch.*nothing can be salvaged"):
            read_run(path, salvage=salvage)


# ---- the tables the workbench writes (issue 21): CSV and Parquet, the controller table and its companion
TABLES = {}
for _fmt in ("csv", "parquet"):
    import tempfile
    from pathlib import Path

    from workbench.ingest import write_run

    _dir = Path(tempfile.mkdtemp(prefix="fuzz_tables_"))
    _files = write_run(REFERENCES["good_block.mcap"], _dir / f"run.{_fmt}")
    TABLES[_fmt] = ({f.name: f.read_bytes() for f in _files}, read_run(_files[0]))


def same_run(run, ref) -> bool:
    return run.meta == ref.meta and run.t_s.size == ref.t_s.size and is_prefix(run, ref) and run.accel_t_dev_s.size == ref.accel_t_dev_s.size


def check_table(tmp_path, fmt: str, target: str, data: bytes):
    """One mutated file of a written table (the other as written): a LogError (and the input not
    modified), or exactly the original run (a mutation the format does not see, e.g. in padding)."""
    files, ref = TABLES[fmt]
    for name, original in files.items():
        (tmp_path / name).write_bytes(data if name == target else original)
    path = tmp_path / f"run.{fmt}"
    with time_limit(20):
        try:
            run = read_run(path)
        except LogError:
            assert (tmp_path / target).read_bytes() == data  # never modified
            return
    assert same_run(run, ref), f"a damaged {target} was read without an error and with different data"


@settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fmt=st.sampled_from(["csv", "parquet"]), accel=st.booleans(), cut=st.floats(0.0, 1.0, exclude_max=True))
def test_table_truncation(tmp_path, fmt, accel, cut):
    target = f"run.accel.{fmt}" if accel else f"run.{fmt}"
    data = TABLES[fmt][0][target]
    check_table(tmp_path, fmt, target, data[: int(cut * len(data))])


@settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    fmt=st.sampled_from(["csv", "parquet"]),
    accel=st.booleans(),
    flips=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=4),
)
def test_table_byte_flips(tmp_path, fmt, accel, flips):
    target = f"run.accel.{fmt}" if accel else f"run.{fmt}"
    data = bytearray(TABLES[fmt][0][target])
    for where, mask in flips:
        data[int(where * len(data))] ^= mask
    check_table(tmp_path, fmt, target, bytes(data))


@settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(accel=st.booleans(), row=st.floats(0.0, 1.0, exclude_max=True), digit=st.integers(0, 9))
def test_csv_digit_edits(tmp_path, accel, row, digit):
    """The silent corruptions of issue 21: one digit of one value changed to another digit."""
    target = "run.accel.csv" if accel else "run.csv"
    text = bytearray(TABLES["csv"][0][target])
    digits = [i for i, c in enumerate(text) if 48 <= c <= 57]
    i = digits[int(row * len(digits))]
    if text[i] == 48 + digit:
        digit = (digit + 1) % 10
    text[i] = 48 + digit
    check_table(tmp_path, "csv", target, bytes(text))

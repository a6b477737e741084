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

"""Each bad input gives its exact one-line error (fixtures in tests/fixtures/logs/, made by make_fixtures.py)."""

import json
import shutil

import numpy as np
import pytest

from workbench.errors import CorruptLogError, GapError, LogDataError, LogFormatError, LogSchemaError
from workbench.ingest import read_run, require_no_gaps, write_run
from workbench.files import sha256_file

from conftest import FIXTURES

LOGS = FIXTURES / "logs"

CASES = [
    ("not_mcap.mcap", LogFormatError, "not an MCAP file (it does not start with the MCAP magic bytes 89 4D 43 41 50 30 0D 0A)"),
    ("truncated.mcap", CorruptLogError, "truncated MCAP file: it ends inside a record (at byte 13703); 10 messages were readable before it (--salvage keeps them)"),
    ("corrupt.mcap", CorruptLogError, "corrupt MCAP file: CRC mismatch in the chunk at byte 7111; 6 messages were readable before it (--salvage keeps them)"),
    ("missing_channel.csv", LogSchemaError, "missing required channel y_enc (axes x,y)"),
    ("nan.csv", LogDataError, "controller channel x_enc: NaN at sample 100 (t = 0.200000 s)"),
    ("backwards.csv", LogDataError, "controller time stamps go backwards by 2 ms at sample 121 (t[120] = 0.242000 s, t[121] = 0.240000 s)"),
    ("repeated.csv", LogDataError, "controller time stamps repeat at sample 130 (t[129] = 0.258000 s, t[130] = 0.258000 s)"),
    ("jitter.csv", LogDataError, "controller sample-rate jitter: RMS 32.3 % of the 2 ms period (limit 10 %); worst step 0.4748 ms at sample 93 (t = 0.185224 s)"),
    ("unknown_unit.csv", LogSchemaError, "column x_c_furlong: unknown unit 'furlong' for channel x_c (expected one of mm, um, m, in)"),
    ("wrong_unit.csv", LogSchemaError, "column x_c_g: unit 'g' is a unit of acceleration, expected a unit of length (mm, um, µm, m, in)"),
    ("ms_timestamps.csv", LogDataError, "controller time stamps step by 2 s (median) but metadata ts_s = 0.002 s: time stamps in ms instead of s?"),
    ("no_ts.csv", LogSchemaError, "metadata feedrate_twin.run: missing key 'ts_s' (see datasets/README.md)"),
    ("klipper_accel.csv", LogSchemaError, "a Klipper accelerometer log has no commands, so it is not a run on its own: join it to a run log with --accel klipper_accel.csv, or look at it with `workbench inspect` / `workbench spectrum`"),
]


@pytest.mark.parametrize("name, error, message", CASES, ids=[c[0] for c in CASES])
def test_bad_input_exact_error(name, error, message):
    path = LOGS / name
    before = sha256_file(path)
    with pytest.raises(error) as info:
        read_run(path)
    assert str(info.value) == f"{path}: {message}"
    assert "\n" not in str(info.value)
    assert sha256_file(path) == before  # the input is never modified


def test_salvage_keeps_the_valid_prefix():
    good = read_run(LOGS / "good_block.mcap")
    for name in ("truncated.mcap", "corrupt.mcap"):
        run = read_run(LOGS / name, salvage=True)
        assert run.warnings[0].startswith("salvaged: ")
        n = run.t_s.size
        assert 0 < n < good.t_s.size
        assert np.array_equal(run.t_s, good.t_s[:n]) and np.array_equal(run.encoder_mm["x"], good.encoder_mm["x"][:n])
        m = run.accel_t_dev_s.size
        assert np.array_equal(run.accel_m_s2["x"], good.accel_m_s2["x"][:m])


def test_gap_reported_then_refused_for_identification():
    run = read_run(LOGS / "gap.csv")
    from workbench.ingest import validate_run

    q, _ = validate_run(run, where="gap.csv")
    assert [(g.index, g.t_s, round(g.length_s, 6), g.missing) for g in q.gaps] == [(150, 0.298, 0.022, 10)]
    require_no_gaps(run, max_gap_s=0.05, purpose="identification")  # a 22 ms gap is within 50 ms
    with pytest.raises(GapError) as info:
        require_no_gaps(run, max_gap_s=0.01, purpose="identification")
    assert str(info.value).endswith("controller stream has a gap of 22 ms at t = 0.298000 s (sample 150); identification allows at most 10 ms")


def test_positions_in_um_are_converted():
    a = read_run(LOGS / "good.csv")
    b = read_run(LOGS / "positions_um.csv")
    assert b.units["x_enc"] == "um"
    np.testing.assert_allclose(b.encoder_mm["x"], a.encoder_mm["x"], rtol=1e-15, atol=1e-18)


def test_klipper_accelerometer_joins_a_run():
    run = read_run(LOGS / "good.csv", accel=LOGS / "klipper_accel.csv")
    ref = read_run(LOGS / "good_block.mcap")
    assert run.units["accel_x"] == "mm/s^2" and set(run.sha256) == {"good.csv", "klipper_accel.csv"}
    np.testing.assert_array_equal(run.accel_t_dev_s, ref.accel_t_dev_s)
    np.testing.assert_allclose(run.accel_m_s2["x"], ref.accel_m_s2["x"], rtol=1e-15)


def mcap_with(tmp_path, *, units=None, meta=None, topic="/controller", drop_field=None):
    """A one-second per-sample log with something changed, written with the mcap library."""
    from mcap.writer import Writer

    path = tmp_path / "x.mcap"
    fields = ["x_c", "x_enc", "y_c", "y_enc"]
    u = {f"unit.{f}": "mm" for f in fields} if units is None else units
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("feedrate_twin.run", meta if meta is not None else {"ts_s": "0.002", "scenario": "air"})
        sid = w.register_schema("C", "jsonschema", b"{}")
        ch = w.register_channel(topic, "json", sid, metadata=u)
        for k in range(500):
            msg = {"t": k * 0.002, **{f: 0.0 for f in fields if f != drop_field}}
            w.add_message(ch, log_time=k * 2_000_000, publish_time=k * 2_000_000, data=json.dumps(msg).encode())
        w.finish()
    return path


def test_mcap_schema_errors(tmp_path):
    for kw, error, message in [
        ({"units": {"unit.x_c": "mm", "unit.x_enc": "mm", "unit.y_c": "mm"}}, LogSchemaError, "/controller field y_enc: no unit declared (channel metadata 'unit.y_enc', e.g. 'mm')"),
        ({"units": {"unit.x_c": "parsec", "unit.x_enc": "mm", "unit.y_c": "mm", "unit.y_enc": "mm"}}, LogSchemaError, "/controller field x_c: unknown unit 'parsec'; expected one of mm, um, µm, m, in"),
        ({"meta": {"ts_s": "0.002", "scenario": "underwater"}}, LogSchemaError, "metadata scenario: expected one of air, machining, found 'underwater'"),
        ({"meta": {"ts_s": "two ms", "scenario": "air"}}, LogSchemaError, "metadata ts_s: expected a number, found 'two ms'"),
        ({"topic": "/ctrl"}, LogSchemaError, "no /controller channel: the controller stream is required"),
        ({"drop_field": "x_enc"}, LogSchemaError, "missing required channel x_enc (axes x,y)"),
    ]:
        path = mcap_with(tmp_path, **kw)
        with pytest.raises(error) as info:
            read_run(path)
        assert str(info.value) == f"{path}: {message}", kw


def test_mcap_without_metadata(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "nometa.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(LogSchemaError, match=r"no metadata record 'feedrate_twin.run' \(see datasets/README.md\)$"):
        read_run(path)


def test_shuffled_mcap_messages_refused(tmp_path):
    """Per-sample messages written out of time order: the reader says where, it does not sort silently."""
    from mcap.writer import Writer

    path = tmp_path / "shuffled.mcap"
    order = list(range(300))
    order[200], order[201] = order[201], order[200]
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("feedrate_twin.run", {"ts_s": "0.002", "scenario": "air"})
        sid = w.register_schema("C", "jsonschema", b"{}")
        ch = w.register_channel("/controller", "json", sid, metadata={f"unit.{c}": "mm" for c in ("x_c", "x_enc", "y_c", "y_enc")})
        for k in order:
            msg = {"t": k * 0.002, "x_c": 0.0, "x_enc": 0.0, "y_c": 0.0, "y_enc": 0.0}
            w.add_message(ch, log_time=k * 2_000_000, publish_time=k * 2_000_000, data=json.dumps(msg).encode())
        w.finish()
    with pytest.raises(LogDataError, match=r"controller time stamps go backwards by 2 ms at sample 201 \(t\[200\] = 0.402000 s, t\[201\] = 0.400000 s\)$"):
        read_run(path)


def test_output_format_errors(tmp_path):
    from workbench.errors import OutputError

    run = read_run(LOGS / "good.csv")
    with pytest.raises(OutputError, match=r"cannot tell the output format"):
        write_run(run, tmp_path / "x.txt")
    with pytest.raises(OutputError, match=r"directory .* does not exist"):
        write_run(run, tmp_path / "nowhere" / "x.mcap")
    shutil.copy(LOGS / "good.csv", tmp_path / "g.csv")
    assert read_run(tmp_path / "g.csv").t_s.size == 250


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_a_table_with_its_header_but_no_rows_is_one_line(tmp_path, fmt, capsys):
    """A run log whose table has its columns but no samples (issue 21: an IndexError traceback, exit 1)."""
    from workbench.cli import main

    run = read_run(LOGS / "good.csv")
    full = tmp_path / f"full.{fmt}"
    write_run(run, full)
    empty = tmp_path / f"empty.{fmt}"
    cut = tmp_path / f"cut.{fmt}"
    if fmt == "csv":
        lines = full.read_text().splitlines(keepends=True)
        head = [ln for ln in lines if ln.startswith("#")]
        cut.write_text("".join(head) + lines[len(head)])  # the metadata and the column names, no row
        empty.write_text("".join(ln for ln in head if not ln.startswith("# table_check")) + lines[len(head)])  # as another tool writes it
    else:
        import pyarrow.parquet as pq

        t = pq.read_table(full)
        pq.write_table(t.slice(0, 0), cut)
        meta = {k: v for k, v in t.schema.metadata.items() if k != b"feedrate_twin.check"}
        pq.write_table(t.slice(0, 0).replace_schema_metadata(meta), empty)
    with pytest.raises(CorruptLogError, match=r"cut\.\w+: truncated: 0 of the \d+ rows its integrity record counts"):
        read_run(cut)  # what the workbench wrote: its record counts the rows
    before = sha256_file(empty)
    with pytest.raises(LogDataError, match=r": no samples: the table has \d+ columns but no rows$"):
        read_run(empty)
    assert main(["inspect", str(empty)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no samples" in err and "Traceback" not in err
    assert sha256_file(empty) == before


@pytest.mark.parametrize("name", ["../elsewhere/run.accel.csv", "sub/run.accel.csv", ".."])
def test_an_accel_file_outside_the_folder_is_one_line(tmp_path, name):
    """The metadata key naming the accelerometer table must name a file beside the log (issue 21: a
    ValueError traceback from Path.with_name)."""
    full = tmp_path / "run.csv"
    write_run(read_run(LOGS / "good.csv"), full)
    lines = [ln for ln in full.read_text().splitlines(keepends=True) if not ln.startswith(("# accel_file", "# table_check"))]  # edited: as another tool writes it
    bad = tmp_path / "bad.csv"
    bad.write_text(lines[0] + f"# accel_file = {name}\n" + "".join(lines[1:]))
    with pytest.raises(LogSchemaError) as info:
        read_run(bad)
    assert str(info.value) == f"{bad}: metadata accel_file = {name!r}: expected the name of a file beside it (no folders)"


def test_outputs_the_file_system_refuses_are_one_line(tmp_path, capsys):
    """An output that is a folder (with --force) and a file name over the system's limit: one line,
    exit 2, nothing written (issue 21: IsADirectoryError and ENAMETOOLONG tracebacks)."""
    from workbench.cli import main

    src = tmp_path / "run.csv"
    write_run(read_run(LOGS / "good.csv"), src)
    folder = tmp_path / "out"
    folder.mkdir()
    assert main(["convert", str(src), "--to", "mcap", "--out", str(folder), "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"error: {folder}: is a folder; the output is a file (give its name)"
    assert main(["convert", str(src), "--to", "mcap", "--out", str(tmp_path / ("a" * 300 + ".mcap"))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and err[-1].endswith(": File name too long") and "Traceback" not in "\n".join(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "run.csv"] and not any(folder.iterdir())

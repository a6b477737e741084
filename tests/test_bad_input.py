"""Issue 21's classes of bad input, table-driven through the command line: each case is one line
on stderr with its exact message, exit status 2, no output written and the input unchanged; the
cases a reader can only warn about (a table or log with nothing to verify it by) are read with
their exact warning."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import FIXTURES

from workbench.cli import main
from workbench.feedrate.settings import LIMITS
from workbench.files import sha256_file
from workbench.ingest import read_run, write_run

LOGS = FIXTURES / "logs"
REPO = FIXTURES.parent.parent


def _written(tmp_path, fmt):
    """good_block.mcap as the workbench writes it (``run.<fmt>`` and its companion)."""
    return write_run(read_run(LOGS / "good_block.mcap"), tmp_path / f"run.{fmt}")


def _csv_digit(tmp_path):
    main_, acc = _written(tmp_path, "csv")
    lines = main_.read_text().splitlines(keepends=True)
    i = sum(ln.startswith("#") for ln in lines) + 1 + 10  # data row 10
    digit = next(c for c in lines[i] if c.isdigit())
    lines[i] = lines[i].replace(digit, str((int(digit) + 1) % 10), 1)
    main_.write_text("".join(lines))
    return main_, ["inspect", str(main_)], "rows 0 to 249 were changed or damaged (their crc32 does not match the integrity record)"


def _csv_cut(tmp_path):
    main_, acc = _written(tmp_path, "csv")
    text = acc.read_text()
    acc.write_text(text[: len(text) // 2 + 7])  # in mid-number
    return acc, ["inspect", str(main_)], "truncated: 506 of the 998 rows its integrity record counts (the last one read may be cut short)"


def _csv_meta(tmp_path):
    main_, _ = _written(tmp_path, "csv")
    main_.write_text(main_.read_text().replace("# seed = 3", "# seed = 4"))
    return main_, ["inspect", str(main_)], "the metadata header lines were changed or damaged (their crc32 does not match the integrity record)"


def _parquet_meta(tmp_path):
    main_, _ = _written(tmp_path, "parquet")
    t = pq.read_table(main_)
    md = dict(t.schema.metadata)
    meta = json.loads(md[b"feedrate_twin.run"])
    meta["seed"] = "4"
    md[b"feedrate_twin.run"] = json.dumps(meta).encode()
    pq.write_table(t.replace_schema_metadata(md), main_)
    return main_, ["inspect", str(main_)], "the run metadata (feedrate_twin.run) was changed or damaged (its crc32 does not match the integrity record)"


def _parquet_value(tmp_path):
    main_, _ = _written(tmp_path, "parquet")
    t = pq.read_table(main_)
    col = t.column("x_enc_mm").to_numpy().copy()
    col[123] += 1.0
    pq.write_table(t.set_column(t.column_names.index("x_enc_mm"), "x_enc_mm", pa.array(col)).replace_schema_metadata(t.schema.metadata), main_)
    return main_, ["inspect", str(main_)], "column x_enc_mm: rows 0 to 249 were changed or damaged (their crc32 does not match the integrity record)"


def _json_log(tmp_path, value):
    from mcap.writer import Writer

    path = tmp_path / "hand.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("feedrate_twin.run", {"ts_s": "0.002", "scenario": "air"})
        schema = w.register_schema("Controller", "jsonschema", json.dumps({"type": "object"}).encode())
        ch = w.register_channel("/controller", "json", schema, metadata={f"unit.{c}": "mm" for c in ("x_c", "x_enc", "y_c", "y_enc")})
        for k in range(100):
            msg = {"t": k * 0.002, "x_c": 0.0, "x_enc": value if k == 42 else 0.0, "y_c": 0.0, "y_enc": 0.0}
            w.add_message(ch, log_time=k * 2_000_000, publish_time=k * 2_000_000, data=json.dumps(msg).encode())
        w.finish()
    return path


def _json_types(value, shown):
    def make(tmp_path):
        path = _json_log(tmp_path, value)
        return path, ["inspect", str(path)], f"/controller message 42 field x_enc: expected a number, found {shown}"

    return make


def _csv_newline_meta(tmp_path):
    import dataclasses

    run = read_run(LOGS / "good_block.mcap")
    run.meta = dataclasses.replace(run.meta, description="two\nlines")
    src = tmp_path / "src.mcap"
    write_run(run, src)
    out = tmp_path / "out.csv"
    return out, ["convert", str(src), "--to", "csv", "--out", str(out)], "metadata 'description': a line break (or ' = ' in a key) cannot be written to a CSV header line; write MCAP or Parquet, or change the value", out


def _machine_duration(tmp_path):
    src = (REPO / "datasets" / "machines" / "reference_machine.toml").read_text()
    path = tmp_path / "long.toml"
    path.write_text(src.replace("\nduration_s = 60.0", "\nduration_s = 1e12"))
    return path, ["machine", "check", str(path)], "frf_test.duration_s: expected a number in (0, 14400] s (a test of at most four hours: its samples are held in memory), found 1000000000000.0"


CASES = {
    "csv-digit-edited": _csv_digit,
    "csv-companion-cut-in-mid-number": _csv_cut,
    "csv-metadata-edited": _csv_meta,
    "parquet-metadata-edited": _parquet_meta,
    "parquet-value-edited": _parquet_value,
    "json-number-as-string": _json_types("1.0", '"1.0"'),
    "json-number-as-bool": _json_types(True, "true"),
    "json-number-as-null": _json_types(None, "null"),
    "json-number-out-of-range": None,  # below: its message has the number
    "csv-metadata-with-a-newline": _csv_newline_meta,
    "machine-test-of-1e12-s": _machine_duration,
}


@pytest.mark.parametrize("case", [c for c, f in CASES.items() if f is not None])
def test_bad_input_is_one_line_exit_2_nothing_written_input_unchanged(tmp_path, capsys, case):
    made = CASES[case](tmp_path)
    target, argv, message = made[:3]
    out = made[3] if len(made) > 3 else None
    before = {p.name: sha256_file(p) for p in tmp_path.iterdir() if p.is_file()}
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    where = f"{target.name}: " if case.startswith("machine") else f"{target}: "
    assert err == f"error: {where}{message}\n"
    assert {p.name: sha256_file(p) for p in tmp_path.iterdir() if p.is_file()} == before  # nothing written, nothing modified
    assert out is None or not out.exists()


def test_a_json_number_beyond_a_float_is_one_line(tmp_path, capsys):
    path = _json_log(tmp_path, 10**400)
    assert main(["inspect", str(path)]) == 2
    assert capsys.readouterr().err == f"error: {path}: /controller message 42 field x_enc: 10000000000000000000... is out of a float's range\n"


def test_simulate_frf_refuses_a_test_longer_than_four_hours_before_it_starts(tmp_path, capsys):
    assert main(["simulate", "frf", "--duration-s", "1e12", "--out", str(tmp_path / "frf")]) == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err == "error: --duration-s 1e+12: expected a test length in (0, 14400] s (at most four hours: its samples are held in memory)\n"
    assert not (tmp_path / "frf").exists()


@pytest.mark.parametrize("fmt, record", [("csv", "a '# table_check = ...' header line"), ("parquet", "schema metadata feedrate_twin.check")])
def test_a_table_another_tool_wrote_is_read_with_a_warning(tmp_path, fmt, record):
    """No integrity record: read, and said that it could not be verified."""
    src = LOGS / "good.csv"
    if fmt == "csv":
        path = src
    else:
        path = tmp_path / "foreign.parquet"
        run = read_run(src)
        written = write_run(run, tmp_path / "ours.parquet")[0]
        t = pq.read_table(written)
        pq.write_table(t.replace_schema_metadata({k: v for k, v in t.schema.metadata.items() if k != b"feedrate_twin.check"}), path)
    run = read_run(path)
    assert f"{path}: no integrity record ({record}): written by another tool? its contents could not be verified" in run.warnings
    assert run.t_s.size == 250


def test_an_mcap_log_with_nothing_that_verifies_its_metadata_is_read_with_a_warning(tmp_path):
    """As datasets/README.md shows with the mcap library alone: no crc32 in the record, no data-section CRC."""
    run = read_run(_json_log(tmp_path, 0.0))
    assert run.warnings[0] == "the metadata record feedrate_twin.run carries no crc32 and the file no data-section CRC: its values could not be verified (check them)"
    ours = read_run(LOGS / "good_block.mcap")  # the workbench's writer stores both
    assert not any("could not be verified" in w for w in ours.warnings)


def test_the_integrity_record_costs_little_and_round_trips_exactly(tmp_path):
    """Written and read back, every value and the metadata are the run's (CSV at 17 digits, Parquet as binary)."""
    ref = read_run(LOGS / "good_block.mcap")
    for fmt in ("csv", "parquet"):
        back = read_run(_written(tmp_path, fmt)[0])
        assert back.meta == ref.meta and not any("integrity" in w or "verified" in w for w in back.warnings)
        for k, v in ref.controller_columns().items():
            assert np.array_equal(back.controller_columns()[k], v)
        assert np.array_equal(back.accel_t_dev_s, ref.accel_t_dev_s)


@pytest.mark.parametrize("fmt", ["mcap", "csv", "parquet"])
def test_a_file_the_system_will_not_let_us_read_is_one_line(tmp_path, capsys, monkeypatch, fmt):
    """Unreadable (issue 21: a PermissionError traceback). The tests run as root, whom chmod does not
    stop, so the refusal is the system's answer made by hand: the same exception, errno and file."""
    import builtins
    import errno
    import io
    import pathlib

    path = _written(tmp_path, fmt)[0] if fmt != "mcap" else LOGS / "good_block.mcap"
    real_open, real_read = builtins.open, pathlib.Path.read_bytes

    def refuse(name):
        raise PermissionError(errno.EACCES, "Permission denied", str(name))

    monkeypatch.setattr(builtins, "open", lambda f, *a, **k: refuse(f) if str(f) == str(path) else real_open(f, *a, **k))
    monkeypatch.setattr(io, "open", builtins.open)
    monkeypatch.setattr(pathlib.Path, "read_bytes", lambda self: refuse(self) if str(self) == str(path) else real_read(self))
    if fmt == "parquet":
        import pyarrow.parquet as pq

        real_table = pq.read_table
        monkeypatch.setattr(pq, "read_table", lambda f, *a, **k: refuse(f) if str(f) == str(path) else real_table(f, *a, **k))
    assert main(["inspect", str(path)]) == 2
    assert capsys.readouterr().err == f"error: {path}: Permission denied\n"


@pytest.mark.parametrize("flag, value, message", [("--a-max-m-s2", "-0.5", "expected a positive finite number, found -0.5"), ("--v-max-mm-s", "abc", "expected a number, found 'abc'"),
                                                   ("--v-max-mm-s", "inf", "expected a positive finite number, found inf")])  # fmt: skip
def test_simulate_butterfly_refuses_a_limit_as_it_was_typed(tmp_path, capsys, flag, value, message):
    """The flag and the value the user typed, not the library's internal name or unit."""
    out = tmp_path / "run.mcap"
    with pytest.raises(SystemExit) as e:
        main(["simulate", "butterfly", flag, value, "--out", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}: {message}" in err and err.count("\n") == 1 and "mm_s2" not in err
    assert not out.exists()


def test_a_tolerance_no_run_can_be_judged_by_and_an_e_max_above_it_are_refused(tmp_path, capsys):
    """A tolerance below the encoder count is refused before anything runs (``--check`` too); an
    E_max above the tolerance (the LP would aim past it) in the step, with nothing written."""
    from workbench.errors import FeedrateError
    from workbench.feedrate.compare import Contest, run_comparison
    from workbench.machine import load_machine
    from workbench.path.shapes import square

    src = (REPO / "pipelines" / "butterfly_air.toml").read_text()
    assert "params.tolerance_mm = 0.15" in src
    zero = tmp_path / "zero.toml"
    zero.write_text(src.replace("params.tolerance_mm = 0.15", "params.tolerance_mm = 0.0"))
    assert main(["run", str(zero), "--check"]) == 2
    assert capsys.readouterr().err == f"error: {zero}: steps.comparison.params.tolerance_mm: expected a number (mm) >= 0.001, found 0\n"
    spec = load_machine()
    models = {a: spec.nominal(a) for a in "xy"}
    high = tmp_path / "high.toml"
    high.write_text(src.replace("params.e_max_mm = 0.12", "params.e_max_mm = 0.5"))
    out = tmp_path / "out"
    assert main(["run", str(high), "--out", str(out), "--cache-dir", str(tmp_path / "cache"), "--jobs", "1"]) == 2
    errors = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]  # (after the progress lines)
    assert len(errors) == 1 and "e_max_mm 0.5: above tolerance_mm 0.15; the LP's contour limit would aim past the tolerance" in errors[0] and errors[0].endswith("nothing was written")
    assert not out.exists()
    with pytest.raises(FeedrateError, match=r"^e_max_mm 0.5: above tolerance_mm 0.15; the LP's contour limit would aim past the tolerance"):
        run_comparison(Contest(square(10.0), spec, models, scenario="air"), limits=replace(LIMITS, e_max_mm=0.5, path_jerk_m_s3=math.inf))
    with pytest.raises(FeedrateError, match=r"^tolerance_mm: expected a number \(mm\) >= 0.001, found 0"):
        run_comparison(Contest(square(10.0), spec, models, scenario="air"), limits=replace(LIMITS, e_max_mm=0.12, path_jerk_m_s3=math.inf, tolerance_mm=0.0))

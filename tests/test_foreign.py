"""Logs other tools wrote, read through profiles (issue 36): the real files of datasets/real/, a
user's own profile, and the bad inputs (one line, nothing read wrongly, the file untouched)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from workbench.errors import LogDataError, LogError, LogFormatError, LogSchemaError
from workbench.ingest.foreign import builtin_profiles, detect_profile, load_profile, parse_profile, read_foreign, write_foreign_parquet

REAL = Path(__file__).resolve().parents[1] / "datasets" / "real"

# file -> (the profile that must recognize it, rows) as the files are (SOURCES.md)
EXPECTED = {
    "klipper/belt_20231128_221505_A.csv": ("klipper_accel", 50544),
    "klipper/belt_20231128_221505_B.csv": ("klipper_accel", 50579),
    "klipper/resonances_x_20220317_143228.csv": ("klipper_psd", 131),
    "klipper/resonances_y_20220317_143943.csv": ("klipper_psd", 131),
    "impact/impact_tool_tip_time_series.txt": ("daq_impact", 51200),
    "impact/frf_tool_tip_point1.txt": ("frf_table", 5001),
    "cnc/experiment_01.csv": ("cnc_trace", 1055),
    "cnc/experiment_11.csv": ("cnc_trace", 2314),
}


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_every_real_file_is_recognized_by_its_profile_and_left_untouched(name):
    path = REAL / name
    before, mtime = _digest(path), path.stat().st_mtime_ns
    log = read_foreign(path)
    profile, rows = EXPECTED[name]
    assert log.profile.name == profile and log.detected.startswith("detected from the content")
    assert log.rows == rows and log.sha256 == before and log.bytes == path.stat().st_size
    assert _digest(path) == before and path.stat().st_mtime_ns == mtime
    for c in log.channels.values():
        assert c.values.shape == (rows,) and np.all(np.isfinite(c.values))


def test_klipper_rate_is_measured_not_assumed():
    log = read_foreign(REAL / "klipper/belt_20231128_221505_A.csv")
    s = log.sampling
    assert not s.declared
    # (rows - 1) / (t_last - t_first) from the file's own time stamps; not a round number
    t = np.loadtxt(REAL / "klipper/belt_20231128_221505_A.csv", delimiter=",", comments="#", usecols=0)
    assert s.rate_hz == pytest.approx((t.size - 1) / (t[-1] - t[0]), rel=1e-12)
    assert 390 < s.rate_hz < 400 and abs(s.rate_hz - round(s.rate_hz)) > 0.01
    assert 0 < s.jitter_rms < 0.05
    # mm/s² in the file -> m/s² inside; gravity on z (the sensor hangs upside down)
    assert log.channels["accel_z"].unit == "m/s^2" and log.channels["accel_z"].declared_unit == "mm/s^2"
    assert np.median(log.channels["accel_z"].values) == pytest.approx(-9.92, abs=0.05)


def test_cnc_trace_keeps_every_column_and_becomes_a_run():
    log = read_foreign(REAL / "cnc/experiment_01.csv")
    import pandas as pd

    df = pd.read_csv(REAL / "cnc/experiment_01.csv")
    mapped = {col for c in log.channels.values() for col in c.columns}
    assert mapped | set(log.kept) == set(df.columns) and not mapped & set(log.kept)
    assert log.kept["Machining_Process"][0] == "Starting" and "Layer 1 Up" in set(log.kept["Machining_Process"])
    np.testing.assert_array_equal(log.kept["S1_OutputPower"], df["S1_OutputPower"].to_numpy())
    assert log.sampling.declared and log.sampling.period_s == pytest.approx(0.1)
    np.testing.assert_array_equal(log.channels["x_enc"].values, df["X1_ActualPosition"].to_numpy())
    assert log.channels["feed_programmed"].role == "programmed"
    run = log.to_run()
    assert run.axes == ("x", "y", "z") and run.ts == pytest.approx(0.1) and run.meta.scenario == "machining"
    assert run.meta.extra["source_sha256"] == log.sha256 and run.meta.extra["profile"] == "cnc_trace"
    np.testing.assert_array_equal(run.command_mm["y"], df["Y1_CommandPosition"].to_numpy())


def test_frf_table_is_complex_receptance():
    log = read_foreign(REAL / "impact/frf_tool_tip_point1.txt")
    raw = np.loadtxt(REAL / "impact/frf_tool_tip_point1.txt")
    h = log.channels["h"]
    assert h.kind == "receptance" and h.unit == "m/N" and np.iscomplexobj(h.values)
    np.testing.assert_array_equal(h.values, raw[:, 1] + 1j * raw[:, 2])
    np.testing.assert_array_equal(log.index, raw[:, 0])
    assert log.sampling is None and log.kind == "frf"


def test_accel_only_and_impact_logs_are_not_runs_and_say_what_to_do():
    for name in ("impact/impact_tool_tip_time_series.txt", "klipper/belt_20231128_221505_A.csv"):
        with pytest.raises(LogSchemaError, match="not a run"):
            read_foreign(REAL / name).to_run()


def test_builtin_profiles_parse_and_none_claims_another_kind_of_file():
    profiles = builtin_profiles()
    assert set(profiles) >= {"klipper_accel", "klipper_psd", "daq_impact", "frf_table", "cnc_trace"}
    for name, (expected, _) in EXPECTED.items():
        head = (REAL / name).read_bytes()[:65536]
        from workbench.ingest.foreign import matches

        claim = [p for p, prof in profiles.items() if matches(prof, head) is not None]
        assert claim == [expected], name


# ----------------------------------------------------------------------------------------------
USER_PROFILE = """
[profile]
name = "bench_logger"
description = "a bench logger's CSV: ms time stamps, positions in um"
kind = "timeseries"

[format]
delimiter = ";"
comment = "%"
header = "row"

[time]
column = "stamp"
unit = "ms"

[[channel]]
column = "cmd"
name = "x_c"
axis = "x"
kind = "length"
unit = "um"
role = "command"

[[channel]]
column = "pos"
name = "x_enc"
axis = "x"
kind = "length"
unit = "um"
role = "measurement"
"""


def _bench_log(tmp_path, rows=None) -> Path:
    t = np.arange(200) * 2.0 + 0.013 * np.sin(np.arange(200))  # 2 ms steps with jitter
    cmd = 1000 * np.sin(t / 100)
    rows = rows if rows is not None else [f"{a:.3f};{b:.3f};{b - 1:.3f};ok" for a, b in zip(t, cmd)]
    f = tmp_path / "bench.csv"
    f.write_text("% logger v2\n% operator: A\nstamp;cmd;pos;status\n" + "\n".join(rows) + "\n")
    return f


def test_a_users_profile_file_maps_their_table(tmp_path):
    prof_file = tmp_path / "bench_logger.toml"
    prof_file.write_text(USER_PROFILE)
    f = _bench_log(tmp_path)
    log = read_foreign(f, prof_file)
    assert log.profile.origin == str(prof_file) and log.detected.startswith("given")
    assert log.sampling.rate_hz == pytest.approx(500, rel=1e-3) and log.sampling.jitter_rms > 0
    assert log.index[1] == pytest.approx(0.002, abs=1e-4)  # ms -> s
    assert log.channels["x_c"].values[10] == pytest.approx(np.sin(20.0 / 100 + 0.013 * np.sin(10) / 100) * 1.0, abs=1e-5)  # um -> mm
    assert list(log.kept) == ["status"] and log.kept["status"][0] == "ok"
    run = log.to_run()
    assert run.axes == ("x",) and run.ts == pytest.approx(0.002, rel=1e-3)
    with pytest.raises(LogFormatError, match="no profile recognizes"):  # no [detect]: never chosen by content
        read_foreign(f)


def test_the_documented_profile_example_parses():
    text = (Path(__file__).resolve().parents[1] / "docs" / "profiles.md").read_text()
    blocks = text.split("```toml")[1:]
    assert blocks, "docs/profiles.md has no ```toml example"
    for b in blocks:
        parse_profile(b.split("```")[0], origin="docs/profiles.md")


def test_parquet_conversion_records_the_source_and_profile_and_reads_back(tmp_path):
    src = REAL / "impact/frf_tool_tip_point1.txt"
    log = read_foreign(src)
    out = write_foreign_parquet(log, tmp_path / "frf.parquet")
    back = read_foreign(out)
    assert back.profile.name == "frf_table" and back.profile.text == log.profile.text
    assert log.sha256[:12] in back.detected
    np.testing.assert_array_equal(back.channels["h"].values, log.channels["h"].values)
    cnc = read_foreign(REAL / "cnc/experiment_01.csv")
    back = read_foreign(write_foreign_parquet(cnc, tmp_path / "cnc.parquet"))
    assert list(back.kept["Machining_Process"]) == list(cnc.kept["Machining_Process"]) and back.sampling.declared


# ----------------------------------------------------------------------------------------------
def _raises(exc, match, *args):
    with pytest.raises(exc, match=match) as info:
        read_foreign(*args)
    assert "\n" not in str(info.value)
    return info


def test_a_profile_that_names_a_missing_column(tmp_path):
    prof = tmp_path / "p.toml"
    prof.write_text(USER_PROFILE.replace('column = "pos"', 'column = "position"'))
    f = _bench_log(tmp_path)
    before = _digest(f)
    _raises(LogSchemaError, "maps column 'position' to x_enc, but the file has none", f, prof)
    assert _digest(f) == before


def test_a_text_column_mapped_as_a_number(tmp_path):
    prof = tmp_path / "p.toml"
    prof.write_text(USER_PROFILE.replace('column = "pos"', 'column = "status"'))
    _raises(LogSchemaError, r"column status \(channel x_enc\): row 1: expected a number, found 'ok'", _bench_log(tmp_path), prof)


def test_time_going_backwards(tmp_path):
    prof = tmp_path / "p.toml"
    prof.write_text(USER_PROFILE)
    rows = [f"{t};{t};{t};ok" for t in (0.0, 2.0, 4.0, 3.0, 8.0)]
    _raises(LogDataError, r"column stamp \(time\) goes backwards by 0.001 s at row 4", _bench_log(tmp_path, rows), prof)


def test_a_file_cut_mid_line(tmp_path):
    src = (REAL / "klipper/belt_20231128_221505_A.csv").read_bytes()
    for cut in (len(src) - 20, len(src) - 5, 100_003):
        f = tmp_path / f"cut{cut}.csv"
        f.write_bytes(src[:cut])
        _raises(LogFormatError, "cut mid-line", f)


def test_two_profiles_that_both_match(tmp_path):
    twin = builtin_profiles()["klipper_accel"].text.replace('name = "klipper_accel"', 'name = "klipper_twin"')
    cands = {**builtin_profiles(), "klipper_twin": parse_profile(twin, origin="test")}
    with pytest.raises(LogSchemaError, match="profiles klipper_accel and klipper_twin both match this file: pass --profile"):
        detect_profile(REAL / "klipper/belt_20231128_221505_A.csv", candidates=cands)


def test_nan_empty_cells_and_bad_profiles(tmp_path):
    prof = tmp_path / "p.toml"
    prof.write_text(USER_PROFILE)
    _raises(LogDataError, r"column pos \(channel x_enc\): nan at row 2", _bench_log(tmp_path, ["0;1;2;a", "2;1;nan;b", "4;1;2;c"]), prof)
    _raises(LogDataError, r"column cmd \(channel x_c\): empty cell at row 3", _bench_log(tmp_path, ["0;1;2;a", "2;1;2;b", "4;;2;c"]), prof)
    _raises(LogFormatError, "a row has 3 fields where the header has 4", _bench_log(tmp_path, ["0;1;2;a", "2;1;2", "4;1;2;c"]), prof)
    for bad, match in (
        ("[profile]\nname='x'\nkind='timeseries'\ncolour='red'\n", "unknown key 'colour'"),
        (USER_PROFILE.replace('unit = "um"', 'unit = "g"', 1), "unit 'g' is a unit of acceleration, not of length"),
        (USER_PROFILE.replace('column = "stamp"\n', ""), r"\[time\] needs a column or period_s"),
        (USER_PROFILE.replace('role = "command"', 'role = "setpoint"'), "role: expected one of"),
        (USER_PROFILE.replace('column = "pos"', 'column = "pos"\npattern = "p.*"'), r"channel 2 \(x_enc\): give exactly one of column or pattern"),
        (USER_PROFILE.replace('role = "measurement"', 'role = "measurement"\nscale = 0'), r"channel 2\.scale: expected a finite non-zero number, found 0"),
        (USER_PROFILE.replace('role = "command"', 'role = "command"\npart = "real"'), r"channel 1\.part: only FRF tables have parts"),
    ):
        prof.write_text(bad)
        with pytest.raises(LogSchemaError, match=match):
            load_profile(prof)
    with pytest.raises(LogSchemaError, match="no built-in profile of that name"):
        load_profile("klipper")


def test_a_table_no_profile_recognizes():
    _raises(LogFormatError, "no profile recognizes this file .*--profile", REAL / "cnc/train.csv")


def test_every_error_is_a_log_error():
    assert issubclass(LogSchemaError, LogError) and issubclass(LogDataError, LogError) and issubclass(LogFormatError, LogError)


def test_a_magnitude_phase_table_with_a_header_is_recognized(tmp_path):
    """frf_mag_phase: names like 'Frequency (Hz)', 'Magnitude (m/N)', 'Phase (deg)'; the complex FRF
    comes back from magnitude and phase (a known SDOF receptance, 700 Hz, ζ 0.03)."""
    f = np.arange(0, 2000.0, 1.0)
    wn, z, w = 2 * np.pi * 700, 0.03, 2 * np.pi * f
    h = wn**2 / (1e6 * (wn**2 - w**2 + 2j * z * wn * w))
    src = tmp_path / "export.csv"
    src.write_text("Frequency (Hz),Magnitude (m/N),Phase (deg)\n" + "".join(f"{a},{abs(b):.9e},{np.degrees(np.angle(b)):.7f}\n" for a, b in zip(f, h)))
    log = read_foreign(src)
    assert log.profile.name == "frf_mag_phase" and log.kind == "frf"
    np.testing.assert_allclose(log.channels["h"].values, h, rtol=1e-6)
    from workbench.identify.real_logs import analyse_modal

    [fit] = analyse_modal(log)
    [m] = fit.fit.modes
    assert m.f_hz == pytest.approx(700, rel=1e-3) and m.damping_ratio == pytest.approx(0.03, rel=0.02)


def test_comment_lines_inside_the_body_are_skipped(tmp_path):
    """A '#' line between rows (a logger's note mid-run) is skipped, not read as a row."""
    src = tmp_path / "k.csv"
    src.write_text("#time,accel_x,accel_y,accel_z\n0.000,1,2,3\n0.001,1,2,3\n# paused here\n0.002,1,2,3\n0.003,1,2,3\n")
    log = read_foreign(src)
    assert log.rows == 4 and log.index[-1] == pytest.approx(0.003)


def test_windows_line_ends_a_byte_order_mark_and_space_separated_exports(tmp_path):
    """What other tools write around the same tables: CRLF line ends, a UTF-8 BOM first (the hash
    stays the file's), and a DAQ export separated by runs of spaces instead of tabs."""
    klipper = (REAL / "klipper/belt_20231128_221505_A.csv").read_bytes()[:100_000]
    klipper = klipper[: klipper.rfind(b"\n") + 1]
    ref = read_foreign(_write(tmp_path / "ref.csv", klipper))
    for name, data in (("crlf.csv", klipper.replace(b"\n", b"\r\n")), ("bom.csv", b"\xef\xbb\xbf" + klipper)):
        log = read_foreign(_write(tmp_path / name, data))
        assert log.profile.name == "klipper_accel" and log.rows == ref.rows, name
        np.testing.assert_array_equal(log.channels["accel_x"].values, ref.channels["accel_x"].values)
        assert log.sha256 == hashlib.sha256(data).hexdigest()
    impact = (REAL / "impact/impact_tool_tip_time_series.txt").read_bytes()[:200_000]
    impact = impact[: impact.rfind(b"\n") + 1]
    spaced = b"\n".join(b"  " + b"   ".join(line.split(b"\t")) + b" " for line in impact.splitlines()) + b"\n"
    a, b = read_foreign(_write(tmp_path / "tabs.txt", impact)), read_foreign(_write(tmp_path / "spaces.txt", spaced))
    assert a.profile.name == b.profile.name == "daq_impact" and a.rows == b.rows
    np.testing.assert_array_equal(a.channels["force"].values, b.channels["force"].values)


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path

"""The commands on logs other tools wrote (issue 36), as a user runs them on datasets/real/:
inspect (text and --json with the servo object), spectrum --json, modal --json, convert and view
through a profile; bad input is one line, exit 2, nothing written, the input untouched."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from workbench.cli import main

REAL = Path(__file__).resolve().parents[1] / "datasets" / "real"


def _cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_inspect_a_cnc_trace_gives_the_profile_kept_columns_and_the_servo_object(capsys):
    src = REAL / "cnc/experiment_01.csv"
    rc, out, err = _cli(capsys, "inspect", src)
    assert rc == 0, err
    assert "read with profile cnc_trace (built-in cnc_trace; detected from the content" in out
    assert "sampling: declared by the profile, not measured" in out and "kept, not mapped (29)" in out and "(text: Machining_Process)" in out
    assert "servo x: tracking rms" in out and "contour error (actual XY against the commanded path)" in out
    rc, out, _ = _cli(capsys, "inspect", "--json", src)
    doc = json.loads(out)
    assert doc["profile"]["name"] == "cnc_trace" and doc["sha256"] == {"experiment_01.csv": _sha(src)}
    for a in ("x", "y", "z"):
        s = doc["servo"][a]
        assert 0 <= s["tracking_rms_mm"] <= s["tracking_max_mm"] <= 5  # positions known to 1 mm (3 significant figures)
        assert 0 < s["lag_s"]["first_order"] < 0.3  # a fraction of the 100 ms period, up to a few
        assert s["lag_s"]["xcorr"] is not None
    assert 0 < doc["contour"]["rms_mm"] <= doc["contour"]["p99_mm"] <= doc["contour"]["max_mm"]
    assert 0.5 < doc["feed"]["ratio_median"] < 1.5  # measured against programmed feed (mm/s)
    assert doc["kept"]["Machining_Process"]["type"] == "text"


def test_inspect_a_klipper_log_measures_its_rate_quantization_and_gravity(capsys):
    rc, out, _ = _cli(capsys, "inspect", "--json", REAL / "klipper/belt_20231128_221505_B.csv")
    doc = json.loads(out)
    assert rc == 0 and doc["profile"]["name"] == "klipper_accel" and not doc["sampling"]["declared"]
    assert 393 < doc["sampling"]["rate_hz"] < 395 and doc["sampling"]["jitter_rms"] > 0
    acc = doc["accelerometer"]
    assert acc["gravity"]["down"] == "-z" and acc["gravity"]["magnitude"] == pytest.approx(9.9, abs=0.2)
    assert acc["quantization_step"]["accel_x"] == pytest.approx(0.01914, rel=0.01)  # LIS2DW ±16 g, 14 bit: 1.952 mg


@pytest.mark.parametrize("name", ["klipper/belt_20231128_221505_A.csv", "klipper/resonances_x_20220317_143228.csv"])
def test_spectrum_json_lists_peaks_largest_first(capsys, tmp_path, name):
    rc, out, err = _cli(capsys, "spectrum", REAL / name, "--json", "--out", tmp_path / "s")
    assert rc == 0, err
    doc = json.loads(out)
    peaks = doc["peaks"]
    assert peaks and all(set(p) >= {"channel", "f_hz", "damping_ratio", "amplitude"} for p in peaks)
    assert [p["amplitude"] for p in peaks] == sorted((p["amplitude"] for p in peaks), reverse=True)
    assert all(0 < p["f_hz"] < 200 for p in peaks)
    written = sorted(p.name for p in (tmp_path / "s").iterdir())
    assert written == (["psd.csv", "psd.svg", "spectrum.json", "spectrum.rrd"] if "belt" in name else ["psd.csv", "psd.svg", "spectrum.json"])
    assert any("Nyquist" in n for n in doc["notes"]) or doc["kind"] == "psd"


def test_modal_json_of_the_frf_table_and_the_impact_test_agree(capsys):
    rc, out, _ = _cli(capsys, "modal", REAL / "impact/frf_tool_tip_point1.txt", "--json", "--no-files")
    table = json.loads(out)
    rc2, out2, _ = _cli(capsys, "modal", REAL / "impact/impact_tool_tip_time_series.txt", "--json", "--no-files")
    impact = json.loads(out2)
    assert rc == rc2 == 0 and table["modes"] and impact["modes"]
    for m in table["modes"] + impact["modes"]:
        assert set(m) >= {"f_hz", "damping_ratio", "residue"} and 0 < m["damping_ratio"] < 0.2
    # the same tool tip measured twice (the export, and the raw hit): the dominant mode agrees
    f_table = [m["f_hz"] for m in table["modes"]]
    for f in f_table[:1]:
        assert min(abs(m["f_hz"] / f - 1) for m in impact["modes"]) < 0.02
    assert impact["hits"] and len(impact["hits"]) == 1


def test_convert_keeps_everything_in_parquet_and_writes_a_run_to_mcap(capsys, tmp_path):
    src = tmp_path / "trace.csv"
    shutil.copy(REAL / "cnc/experiment_01.csv", src)
    before = _sha(src)
    rc, out, _ = _cli(capsys, "convert", src, "--to", "parquet")
    assert rc == 0 and "29 kept columns" in out
    from workbench.ingest.foreign import read_foreign

    back = read_foreign(tmp_path / "trace.parquet")
    assert back.profile.name == "cnc_trace" and before[:12] in back.detected and "Machining_Process" in back.kept
    rc, out, err = _cli(capsys, "convert", src, "--to", "mcap")
    assert rc == 0 and "--to parquet keeps them" in err
    from workbench.ingest import read_run

    run = read_run(tmp_path / "trace.mcap")
    assert run.meta.extra["source_sha256"] == before and run.meta.extra["profile"] == "cnc_trace" and run.axes == ("x", "y", "z")
    assert _sha(src) == before


def test_view_draws_a_trace_and_a_recording_with_no_command(capsys, tmp_path):
    rc, out, _ = _cli(capsys, "view", REAL / "cnc/experiment_11.csv", "--save", tmp_path / "t.rrd")
    assert rc == 0 and (tmp_path / "t.rrd").stat().st_size > 10_000
    rc, out, _ = _cli(capsys, "view", REAL / "impact/impact_tool_tip_time_series.txt", "--save", tmp_path / "i.rrd")
    assert rc == 0 and (tmp_path / "i.rrd").stat().st_size > 10_000


def test_the_pipeline_steps_take_a_profile(tmp_path):
    from workbench.pipeline.registry import call_step

    run = call_step("run_log", REAL / "cnc/experiment_01.csv", profile="cnc_trace")
    assert run.axes == ("x", "y", "z")
    log = call_step("foreign_log", REAL / "klipper/resonances_y_20220317_143943.csv")
    a = call_step("log_analysis", log)
    assert a.spectrum is not None and a.spectrum.peaks and not a.modal
    sec = call_step("real_logs_section", [a])
    assert sec.metrics["resonances_y_20220317_143943"]["dominant_peak_hz"] > 0


# ----------------------------------------------------------------------------------------------
def test_bad_input_one_line_exit_2_nothing_written(tmp_path):
    """As a user gets it: through the real process, stderr one line, exit status 2."""
    cut = tmp_path / "cut.csv"
    cut.write_bytes((REAL / "klipper/belt_20231128_221505_A.csv").read_bytes()[:200_005])
    bad_profile = tmp_path / "p.toml"
    bad_profile.write_text('[profile]\nname = "p"\n[time]\ncolumn = "time"\n[[channel]]\ncolumn = "accel_q"\nname = "a"\nkind = "acceleration"\nunit = "mm/s^2"\n')
    before = {p: _sha(p) for p in (cut, bad_profile)}
    for argv, what in (
        (["spectrum", cut, "--out", tmp_path / "o1"], "cut mid-line"),
        (["inspect", REAL / "klipper/belt_20231128_221505_A.csv", "--profile", bad_profile], "maps column 'accel_q' to a, but the file has none"),
        (["modal", REAL / "klipper/belt_20231128_221505_A.csv", "--out", tmp_path / "o2"], "no input/output pair"),
        (["inspect", REAL / "cnc/train.csv"], "no profile recognizes this file"),
        (["spectrum", REAL / "klipper/belt_20231128_221505_A.csv", "--band-hz", "100,300", "--out", tmp_path / "o3"], "Nyquist"),
    ):
        proc = subprocess.run([sys.executable, "-m", "workbench", *map(str, argv)], capture_output=True, text=True)
        assert proc.returncode == 2, (argv, proc.stderr)
        assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1 and what in proc.stderr, proc.stderr
    assert not any((tmp_path / o).exists() for o in ("o1", "o2", "o3"))
    assert {p: _sha(p) for p in before} == before


def test_a_shaper_table_from_a_newer_klipper_keeps_its_extra_columns(tmp_path, capsys):
    """calibrate_shaper writes freq,psd_x,psd_y,psd_z,psd_xyz then one column per shaper: kept, never dropped."""
    f = np.arange(0, 200, 1.5625)
    psd = 1e3 / ((1 - (f / 48.0) ** 2) ** 2 + (2 * 0.08 * f / 48.0) ** 2)
    lines = ["freq,psd_x,psd_y,psd_z,psd_xyz,mzv(47.6),ei(55.2)"] + [f"{a:.1f},{b:.3e},{b / 3:.3e},{b / 9:.3e},{b * 13 / 9:.3e},0.5,0.3" for a, b in zip(f, psd)]
    src = tmp_path / "calibration_data_x.csv"
    src.write_text("\n".join(lines) + "\n")
    rc, out, _ = _cli(capsys, "spectrum", src, "--json", "--no-files")
    doc = json.loads(out)
    assert rc == 0 and doc["profile"] == "klipper_psd"
    assert doc["peaks"][0]["f_hz"] == pytest.approx(48.0 * np.sqrt(1 - 2 * 0.08**2), rel=0.02)
    rc, out, _ = _cli(capsys, "inspect", "--json", src)
    assert set(json.loads(out)["kept"]) == {"mzv(47.6)", "ei(55.2)"}

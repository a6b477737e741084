"""The run-log commands: inspect, convert, simulate ... --out, datasets check."""

import json
import subprocess
import sys

import numpy as np

from workbench.ingest import read_run
from workbench.catalog import DATASETS_DIR
from workbench.files import sha256_file

from conftest import FIXTURES

LOGS = FIXTURES / "logs"


def run_cli(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "workbench", *map(str, argv)], capture_output=True, text=True, cwd=cwd)


def test_inspect_text_and_json():
    proc = run_cli("inspect", DATASETS_DIR / "frf_x.mcap")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "controller stream: 30000 samples at 500 Hz (controller clock)" in out
    assert "accelerometer stream: 120000 samples at 2000 Hz (device clock)" in out
    assert "accelerometer clock: t_dev = offset + (1 + drift) t_s: offset 3.70" in out
    assert "simulation truth: offset 3.7000 ms, drift 20.000 ppm" in out
    proc = run_cli("inspect", "--json", "--no-clock", LOGS / "gap.csv")
    doc = json.loads(proc.stdout)
    assert doc["controller"]["gaps"] == [{"index": 150, "t_s": 0.298, "length_s": doc["controller"]["gaps"][0]["length_s"], "missing": 10}]
    assert doc["controller"]["channels"]["x_enc"]["unit"] == "mm" and doc["clock"] is None


def test_inspect_bad_file_one_line_exit_2():
    proc = run_cli("inspect", LOGS / "nan.csv")
    assert proc.returncode == 2
    assert proc.stderr == f"error: {LOGS / 'nan.csv'}: controller channel x_enc: NaN at sample 100 (t = 0.200000 s)\n"
    proc = run_cli("inspect", "--salvage", "--no-clock", LOGS / "truncated.mcap")
    assert proc.returncode == 0 and "warning: salvaged: truncated MCAP file" in proc.stdout


def test_convert_all_formats_and_back(tmp_path):
    src = tmp_path / "frf.mcap"
    src.write_bytes((LOGS / "good_block.mcap").read_bytes())
    before = sha256_file(src)
    for fmt in ("parquet", "csv"):
        proc = run_cli("convert", src, "--to", fmt)
        assert proc.returncode == 0, proc.stderr
        assert (tmp_path / f"frf.{fmt}").exists() and (tmp_path / f"frf.accel.{fmt}").exists()
    proc = run_cli("convert", tmp_path / "frf.csv", "--to", "mcap", "--encoding", "sample", "--out", tmp_path / "back.mcap")
    assert proc.returncode == 0, proc.stderr
    a, b = read_run(src), read_run(tmp_path / "back.mcap")
    assert np.array_equal(a.t_s, b.t_s) and np.array_equal(a.accel_m_s2["x"], b.accel_m_s2["x"]) and a.meta == b.meta
    assert sha256_file(src) == before
    # refuses to overwrite without --force, and never writes onto an input
    proc = run_cli("convert", src, "--to", "csv")
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and "exists; use --force to replace it" in proc.stderr
    proc = run_cli("convert", src, "--to", "mcap", "--out", src, "--force")
    assert proc.returncode == 2 and "is an input of this conversion" in proc.stderr
    assert sha256_file(src) == before


def test_simulate_writes_logs(tmp_path):
    proc = run_cli("simulate", "frf", "--duration-s", "2", "--axis", "y", "--out", tmp_path)
    assert proc.returncode == 0, proc.stderr
    run = read_run(tmp_path / "frf_y.mcap")
    assert run.meta.test == "frf:y" and run.t_s.size == 1000
    proc = run_cli("simulate", "butterfly", "--v-max-mm-s", "30", "--a-max-m-s2", "1", "--out", tmp_path / "b.parquet")
    assert proc.returncode == 0, proc.stderr
    assert "contour error" in proc.stdout
    b = read_run(tmp_path / "b.parquet")
    assert b.meta.test == "butterfly" and set(b.desired_mm) == {"x", "y"}


def test_datasets_check():
    proc = run_cli("datasets", "check")
    assert proc.returncode == 0, proc.stderr
    assert "4 example logs match catalog.toml" in proc.stdout

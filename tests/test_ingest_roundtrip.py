"""Run logs round trip through every format and encoding with identical arrays and metadata."""

import numpy as np
import pytest

from workbench.ingest import from_simulated, read_run, write_run
from workbench.ingest.mcap_io import write_mcap
from workbench.machine import frf_test_run, simulate_run


@pytest.fixture(scope="module")
def run(spec):
    _, sim = frf_test_run(spec, "y", duration_s=3.0, seed=5)
    desired = {a: v + 0.25 for a, v in sim.command_mm.items()}
    return from_simulated(sim, desired_mm=desired, test="frf:y", tool="probe", tolerance_mm=0.15, extra={"operator": "a = b, c"})


def assert_same(a, b):
    assert a.meta == b.meta
    for x, y in ((a.t_s, b.t_s), (a.accel_t_dev_s, b.accel_t_dev_s)):
        assert x.dtype == y.dtype == np.float64 and np.array_equal(x, y)
    for cols in ("controller_columns", "accel_columns"):
        ca, cb = getattr(a, cols)(), getattr(b, cols)()
        assert list(ca) == list(cb)
        for k in ca:
            assert np.array_equal(ca[k], cb[k]), k


@pytest.mark.parametrize(
    "name, kw",
    [("run.mcap", {"encoding": "block"}), ("run_s.mcap", {"encoding": "sample"}), ("run.csv", {}), ("run.parquet", {})],
)
def test_round_trip_identical(tmp_path, run, name, kw):
    files = write_run(run, tmp_path / name, **kw)
    back = read_run(tmp_path / name)
    assert_same(run, back)
    assert back.warnings == []
    assert set(back.sha256) == {f.name for f in files}
    assert len(files) == (1 if name.endswith(".mcap") else 2)  # tables: the .accel companion


def test_block_encoding_stores_uniform_time_implicitly(tmp_path, run):
    """Uniform stamps are stored as t0 + (index0 + i) period: the block file is smaller than with stamps."""
    write_mcap(run, tmp_path / "a.mcap", encoding="block")
    r2 = read_run(tmp_path / "a.mcap")
    r2.accel_t_dev_s = r2.accel_t_dev_s + np.random.default_rng(0).uniform(-1e-6, 1e-6, r2.accel_t_dev_s.size)
    write_mcap(r2, tmp_path / "b.mcap", encoding="block")
    assert np.array_equal(read_run(tmp_path / "b.mcap").accel_t_dev_s, r2.accel_t_dev_s)  # explicit stamps, exact
    grow = (tmp_path / "b.mcap").stat().st_size - (tmp_path / "a.mcap").stat().st_size
    assert grow > 0.5 * r2.accel_t_dev_s.size * 8


def test_machining_run_with_spindle_and_desired(tmp_path, spec):
    cmd = {"x": np.linspace(0, 3, 600), "y": np.linspace(0, -2, 600)}
    sim = simulate_run(spec, cmd, scenario="machining", seed=2)
    run = from_simulated(sim, desired_mm=cmd, test="line")
    assert run.meta.spindle_rpm == 7000 and np.all(run.spindle_rpm == 7000)
    for name in ("m.mcap", "m.csv", "m.parquet"):
        write_run(run, tmp_path / name)
        assert_same(run, read_run(tmp_path / name))


def test_declared_units_are_converted(tmp_path, run):
    """A writer that logs positions in um and accelerations in g gets mm and m/s^2 back."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from workbench.ingest.schema import METADATA_NAME

    write_run(run, tmp_path / "r.parquet")
    ctrl = pq.read_table(tmp_path / "r.parquet")
    acc = pq.read_table(tmp_path / "r.accel.parquet")
    ctrl2 = pa.table({("x_enc_um" if n == "x_enc_mm" else n): (pa.array(ctrl[n].to_numpy() * 1e3) if n == "x_enc_mm" else ctrl[n]) for n in ctrl.column_names})
    meta = json.loads(ctrl.schema.metadata[METADATA_NAME.encode()])
    meta["accel_file"] = "u.accel.parquet"
    pq.write_table(ctrl2.replace_schema_metadata({METADATA_NAME: json.dumps(meta)}), tmp_path / "u.parquet")
    acc2 = pa.table({"t_dev_s": acc["t_dev_s"], "accel_x_g": pa.array(acc["accel_x_m_s2"].to_numpy() / 9.80665), "accel_y_m_s2": acc["accel_y_m_s2"]})
    pq.write_table(acc2, tmp_path / "u.accel.parquet")
    back = read_run(tmp_path / "u.parquet")
    assert back.units["x_enc"] == "um" and back.units["accel_x"] == "g"
    np.testing.assert_allclose(back.encoder_mm["x"], run.encoder_mm["x"], rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(back.accel_m_s2["x"], run.accel_m_s2["x"], rtol=1e-14)


def test_reading_never_modifies_the_input(tmp_path, run):
    from workbench.files import sha256_file

    write_run(run, tmp_path / "r.mcap")
    before = sha256_file(tmp_path / "r.mcap")
    mtime = (tmp_path / "r.mcap").stat().st_mtime_ns
    read_run(tmp_path / "r.mcap")
    assert sha256_file(tmp_path / "r.mcap") == before and (tmp_path / "r.mcap").stat().st_mtime_ns == mtime


def test_failed_write_leaves_nothing(tmp_path, run, monkeypatch):
    """A writer that fails midway leaves no partial file, and an existing file unchanged."""
    import workbench.ingest.mcap_io as mio

    target = tmp_path / "r.mcap"
    target.write_bytes(b"old")

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(mio, "_write_in_time_order", boom)
    with pytest.raises(RuntimeError):
        write_run(run, target)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["r.mcap"]
    target.unlink()
    with pytest.raises(RuntimeError):
        write_run(run, target)
    assert list(tmp_path.iterdir()) == []

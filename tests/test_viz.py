"""Rerun recordings (issue 8, first part): a comparison recording read back with
``rerun.chunk.RrdReader`` against its source arrays, and checked by ``rerun rrd verify``."""

from __future__ import annotations

import math
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from workbench.feedrate.settings import LIMITS, LOOP
from workbench.path.shapes import square
from workbench.viz.recording import rerun_executable


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    from workbench.feedrate.compare import Contest, run_comparison
    from workbench.machine import load_machine

    spec = load_machine()
    models = {a: spec.nominal(a) for a in "xy"}
    c = run_comparison(Contest(square(10.0), spec, models, scenario="air"), limits=replace(LIMITS, e_max_mm=0.12, path_jerk_m_s3=math.inf), loop=replace(LOOP, bisection_steps=2))
    return c


@pytest.fixture(scope="module")
def rrd(comparison, tmp_path_factory):
    from workbench.viz.recording import comparison_recording

    path = tmp_path_factory.mktemp("rrd") / "comparison.rrd"
    path.write_bytes(comparison_recording(comparison, ts=comparison.settings["ts_s"], length_mm=comparison.settings["length_mm"]))
    return path


def _read(path: Path) -> dict:
    """entity path -> list of record batches (recording store)."""
    from rerun.chunk import RrdReader

    out: dict = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def _scalars(chunks) -> tuple[np.ndarray, dict]:
    """The Scalars column and the timelines of an entity's chunks, in sample order."""
    vals, times = [], {}
    for ch in chunks:
        rb = ch.to_record_batch()
        names = rb.schema.names
        if "Scalars:scalars" not in names:  # the static series style (name, color)
            continue
        rows = rb.column(names.index("Scalars:scalars")).to_pylist()
        vals.append(np.array([v[0] if len(v) == 1 else v for v in rows]))
        for tl in ("time", "sample", "path_um"):
            if tl in names:
                col = rb.column(names.index(tl))
                times.setdefault(tl, []).append(col.cast("int64").to_numpy() if tl == "time" else col.to_numpy())
    order = np.argsort(np.concatenate(times["sample"]), kind="stable")
    return np.concatenate(vals)[order], {k: np.concatenate(v)[order] for k, v in times.items()}


def test_the_comparison_recording_holds_every_signal_of_every_method(comparison, rrd):
    ents = _read(rrd)
    ts, L = comparison.settings["ts_s"], comparison.settings["length_mm"]
    for m, r in comparison.runs.items():
        n = r.p.size
        checks = {
            f"/{m}/contour_mm": r.contour_mm,
            f"/{m}/feed_mm_s": np.concatenate([[0.0], np.diff(r.p)]) * L / ts,
            f"/{m}/position_mm": np.column_stack([s[:, i] for i in (0, 1) for s in (r.x_d, r.x_c, r.x_enc, r.x_pred)]),
            f"/{m}/error_mm": r.x_enc - r.x_d,
            f"/{m}/prediction_error_mm": r.x_enc - r.x_pred,
            f"/{m}/accel_mm_s2": np.vstack([np.zeros((1, 2)), np.diff(r.x_d, 2, axis=0) / ts**2, np.zeros((1, 2))]),
        }
        for entity, truth in checks.items():
            assert entity in ents, f"{entity} missing"
            vals, tl = _scalars(ents[entity])
            assert vals.shape == truth.shape and len(vals) == n, entity
            np.testing.assert_allclose(vals, truth, rtol=0, atol=1e-12, err_msg=entity)
            assert set(tl) == {"time", "sample", "path_um"}
            np.testing.assert_array_equal(tl["sample"], np.arange(n))
            np.testing.assert_array_equal(tl["time"], np.round(np.arange(n) * ts * 1e9).astype(np.int64))
            np.testing.assert_array_equal(tl["path_um"], np.round(r.p * L * 1e3).astype(np.int64))
        # the measured path, one point per sample
        assert sum(c.num_rows for c in ents[f"/{m}/path/measured"] if not c.is_static) == n
    # the DT-based run's twin health, one row per window the twin learned from
    for a in "xy":
        hh = comparison.runs["dt"].twin_health[a]
        assert len(hh) > 10
        vals, tl = _scalars(ents[f"/dt/twin/innovation_rms_mm/{a}"])
        np.testing.assert_allclose(vals, hh[:, 2], rtol=0, atol=1e-15)
        assert set(tl) == {"time", "sample"} and np.all(np.diff(tl["sample"]) > 0)
    assert "/path/desired" in ents and all(c.is_static for c in ents["/path/desired"])
    assert "/limits/tolerance_mm" in ents


def test_the_recording_stores_its_blueprint_and_passes_rerun_rrd_verify(rrd):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    blueprint = reader.stream(store=reader.blueprints()[0]).to_chunks()
    assert any("view" in c.entity_path.lower() for c in blueprint)  # the views of the layout
    exe = rerun_executable()
    assert exe, "the rerun CLI (shipped with rerun-sdk) is not installed"
    out = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "verified without error" in (out.stdout + out.stderr)


def test_a_recorded_log_becomes_a_recording_with_its_channels(tmp_path):
    """`workbench view LOG`: the example log's channels come back from the .rrd, on the controller
    clock (accelerometer aligned), and the file passes `rerun rrd verify`; bad input is refused."""
    from rerun.chunk import RrdReader

    from workbench.cli import main
    from workbench.ingest import read_run

    repo = Path(__file__).resolve().parent.parent
    src = tmp_path / "butterfly_air.mcap"
    src.write_bytes((repo / "datasets" / "butterfly_air.mcap").read_bytes())
    before = src.read_bytes()
    assert main(["view", str(src)]) == 0
    out = tmp_path / "butterfly_air.rrd"
    assert out.exists() and src.read_bytes() == before  # the input is never modified
    assert main(["view", str(src)]) == 2  # exists: refused without --force
    assert main(["view", str(tmp_path / "missing.mcap")]) == 2 and not (tmp_path / "missing.rrd").exists()
    assert main(["view", "nosuchrun"]) == 2
    by_name = tmp_path / "by_name.rrd"
    assert main(["view", "butterfly_air", "--save", str(by_name)]) == 0 and by_name.stat().st_size > 1e6  # a run of the catalogue

    run = read_run(src)
    ents: dict = {}
    for ch in RrdReader(str(out)).stream().to_chunks():
        ents.setdefault(ch.entity_path, []).append(ch)
    n = run.t_s.size
    for a in run.axes:
        rows = []
        for ch in ents[f"/log/position_mm/{a}"]:
            rb = ch.to_record_batch()
            if "Scalars:scalars" in rb.schema.names:
                assert {"time", "sample", "path_um"} <= set(rb.schema.names)
                rows += rb.column(rb.schema.names.index("Scalars:scalars")).to_pylist()
        v = np.array(rows)
        assert v.shape == (n, 3)  # desired, command, measured
        np.testing.assert_allclose(v[:, 0], run.desired_mm[a], rtol=0, atol=1e-12)
        np.testing.assert_allclose(v[:, 2], run.encoder_mm[a], rtol=0, atol=1e-12)
    acc = sum(ch.num_rows for ch in ents["/log/accel_m_s2"] if not ch.is_static)
    assert acc == run.accel_t_dev_s.size
    assert sum(ch.num_rows for ch in ents["/log/path/measured"]) == n
    exe = rerun_executable()
    assert subprocess.run([exe, "rrd", "verify", str(out)], capture_output=True, timeout=120).returncode == 0


def test_lagged_path_distance_against_the_exact_distance_to_a_circle():
    from workbench.path.distance import lagged_path_distance

    t = np.linspace(0, 2 * np.pi, 5001)
    ref = np.column_stack([10 * np.cos(t), 10 * np.sin(t)])
    lag = 7  # the measured point trails the desired one, off the path by a known radius error
    r = 10 + 0.05 * np.sin(5 * t)
    xy = np.column_stack([r * np.cos(t - 0.001 * lag), r * np.sin(t - 0.001 * lag)])
    d = lagged_path_distance(xy, ref)
    # the polyline's chords are within 10 (1 - cos(dt/2)) of the circle: 2e-6 mm here; the first
    # `lag` points trail the polyline's start (nothing to project on before it)
    np.testing.assert_allclose(d[lag:], np.abs(r - 10)[lag:], atol=5e-6)
    assert d[lag:].max() > 0.049  # the radius error is seen, not the lag along the path (7 samples: 0.07 mm)


def _viewer_screenshot(rrd: Path, png: Path) -> str | None:
    """Render ``rrd`` in the Rerun viewer (Xvfb + a Vulkan software driver) to ``png``; the reason if it cannot."""
    exe = rerun_executable()
    if not shutil.which("xvfb-run") or not exe:
        return "xvfb-run or the rerun viewer is not installed (.ci/run installs xvfb and mesa-vulkan-drivers)"
    out = subprocess.run(
        ["xvfb-run", "-a", "-s", "-screen 0 1600x1000x24", exe, "--renderer", "vulkan", "--window-size", "1600x1000", "--screenshot-to", str(png), str(rrd)],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    if out.returncode != 0 or not png.exists():
        return f"the viewer could not render here: {(out.stderr or out.stdout).strip().splitlines()[-1:]}"
    return None


def test_the_recording_opens_in_the_viewer_on_its_layout(rrd, tmp_path):
    """The viewer renders the blueprint: the three methods' series appear in their colors."""
    from PIL import Image

    from workbench.viz.recording import METHOD_COLORS

    png = tmp_path / "viewer.png"
    why = _viewer_screenshot(rrd, png)
    if why:
        pytest.skip(why)
    im = np.asarray(Image.open(png).convert("RGB")).astype(int)
    for m, color in METHOD_COLORS.items():
        pixels = int((np.abs(im - np.array(color)).sum(axis=2) < 30).sum())
        # on the 10 mm square the contour limit never binds: the oracle's run is the DT-based one
        # sample for sample (measured: 1.552 s, 31 µm each), its lines lie under the DT's, and only
        # its legend entries show (measured 215 pixels)
        assert pixels > (100 if m == "oracle" else 2000), f"{m}: {pixels} pixels of its series color: the layout did not show it"


def test_the_report_writes_the_recording_whole_or_in_parts_per_method(comparison):
    """feedrate_section: one .rrd, or one per method (parts of one recording: the same recording
    id, the static data and blueprint in each, each method's entities in its own part only)."""
    from rerun.chunk import RrdReader

    from workbench.report.feedrate import feedrate_section

    kw = {"title": "t", "recording_name": "air"}
    whole = feedrate_section(comparison, recording="one", **kw)
    parts = feedrate_section(comparison, recording="per_method", **kw)
    assert set(whole.files) == {"air.rrd"} and whole.metrics["recording"] == ["air.rrd"]
    assert set(parts.files) == {f"air_{m}.rrd" for m in ("conservative", "physics", "dt", "oracle")}
    assert "rerun air_conservative.rrd air_physics.rrd air_dt.rrd air_oracle.rrd" in "".join(b.markdown for b in parts.blocks if hasattr(b, "markdown"))
    assert feedrate_section(comparison, recording="none", **kw).files == {}
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        ids, entities = set(), {}
        for name, data in {**whole.files, **parts.files}.items():
            f = Path(tmp) / name
            f.write_bytes(data)
            reader = RrdReader(str(f))
            assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
            ids.add(str(reader.recordings()[0]))
            entities[name] = {c.entity_path for c in reader.stream().to_chunks() if not c.is_static}
        assert len(ids) == 1, ids  # one recording
        for m in ("conservative", "physics", "dt", "oracle"):
            own = {e for e in entities[f"air_{m}.rrd"] if not e.startswith("/limits")}
            assert own and all(e.startswith(f"/{m}/") for e in own)
        assert set().union(*(entities[f"air_{m}.rrd"] for m in ("conservative", "physics", "dt", "oracle"))) == entities["air.rrd"]

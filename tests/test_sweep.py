"""Sweeps on Dask (issue 10): the same table as a serial run, failures recorded, resume from the
cache, fleet re-analysis over logs, bad sweep files refused."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from workbench.errors import PipelineError
from workbench.pipeline.sweep import load_sweep, run_sweep

FIX = Path(__file__).resolve().parent / "fixtures" / "sweeps"
REPO = Path(__file__).resolve().parent.parent


def _sweep_file(tmp_path, grid: str, name="s", extra="") -> Path:
    f = tmp_path / f"{name}.toml"
    f.write_text(f'[sweep]\nname = "{name}"\npipeline = "{FIX / "sec31_small.toml"}"\n{extra}\n[grid]\n{grid}\n')
    return f


def _metrics(t: pd.DataFrame) -> pd.DataFrame:
    return t[["point", *[c for c in t.columns if c.startswith(("axis.", "m.")) or c in ("status", "error")]]]


def test_a_two_worker_cluster_gives_the_serial_table(tmp_path):
    sw = load_sweep(FIX / "grid.toml")
    assert len(sw.points) == 6 and sw.axes == ("base.n3", "noise")
    serial = run_sweep(sw, None, serial=True, cache_dir=tmp_path / "c1")
    dask = run_sweep(sw, tmp_path / "out", workers=2, processes=False, cache_dir=tmp_path / "c2")
    assert dask.workers == 2 and dask.engine.startswith("dask")
    pd.testing.assert_frame_equal(_metrics(serial.table), _metrics(dask.table))  # bit for bit, in point order
    assert (dask.table["status"] == "ok").all() and (dask.table["steps_computed"] == 2).all()
    back = pd.read_parquet(tmp_path / "out" / "results.parquet")
    pd.testing.assert_frame_equal(_metrics(back), _metrics(dask.table))
    html = (tmp_path / "out" / "index.html").read_text()
    assert "6 ok, 0 failed" in html and "<svg" in html
    # the values are the pipeline's own: one point against a direct run of its step
    from workbench.twin.steps import sec31_run

    direct = sec31_run(**{**{k: p.default for k, p in __import__("workbench.pipeline.registry", fromlist=["registry"]).registry()["sec31_run"].params.items()}, "travel_mm": 20.0, "n3": 40})
    row = dask.table.set_index("point").loc[sw.points[4].id]
    assert row["m.section.base.rms_with_im_mm"] == pytest.approx(direct.rms_with_im_mm, rel=1e-12)


def test_a_failing_point_is_recorded_and_the_sweep_finishes(tmp_path):
    f = _sweep_file(tmp_path, '"base.n3" = [5, 0, 20]')
    res = run_sweep(load_sweep(f), tmp_path / "out", workers=2, processes=False, cache_dir=tmp_path / "c")
    t = res.table.set_index("axis.base.n3")
    assert list(t["status"]) == ["ok", "failed", "ok"]
    assert t.loc[0, "error"] == "--set base.n3=0: expected an integer >= 1, found 0"
    assert pd.isna(t.loc[0, "m.section.base.reduction_pct"]) and t.loc[5, "m.section.base.reduction_pct"] == t.loc[5, "m.section.base.reduction_pct"]
    assert "Failed points" in (tmp_path / "out" / "report.md").read_text()
    # the CLI: exit 1 when a point failed, the outputs written
    from workbench.cli import main

    assert main(["sweep", str(f), "--out", str(tmp_path / "cli"), "--serial", "--cache-dir", str(tmp_path / "c")]) == 1
    assert (tmp_path / "cli" / "results.parquet").is_file()


@pytest.mark.parametrize("grid", ['"base.n3" = [5, 0, "abc"]', '"base.n3" = [5, true]'], ids=["int-and-text", "int-and-bool"])
def test_a_grid_of_mixed_types_keeps_every_point_row(tmp_path, grid):
    """Settings that cannot share a column type are stored as text: every point's row is written
    (a mixed column made the Parquet writer fail after every point had run)."""
    f = _sweep_file(tmp_path, grid)
    res = run_sweep(load_sweep(f), tmp_path / "out", serial=True, cache_dir=tmp_path / "c")
    back = pd.read_parquet(tmp_path / "out" / "results.parquet")
    assert len(back) == len(res.table) == len(load_sweep(f).points)
    assert list(back["status"])[0] == "ok" and (back["status"][1:] == "failed").all()
    assert back["axis.base.n3"].map(type).eq(str).all() and back["axis.base.n3"].iloc[0] == "5"


def test_an_interrupted_sweep_resumes_without_redoing_finished_points(tmp_path):
    f = _sweep_file(tmp_path, '"base.n3" = [3, 6, 9, 12, 15, 18]')
    sw = load_sweep(f)
    done: list[str] = []

    def stop_after_two(pt, row):
        done.append(pt.id)
        if len(done) == 2:
            raise KeyboardInterrupt  # as a user's Ctrl-C half-way

    with pytest.raises(KeyboardInterrupt):
        run_sweep(sw, tmp_path / "out", workers=2, processes=False, cache_dir=tmp_path / "c", on_row=stop_after_two)
    assert not (tmp_path / "out").exists()  # nothing half-written
    again = run_sweep(sw, tmp_path / "out", workers=2, processes=False, cache_dir=tmp_path / "c")
    t = again.table.set_index("point")
    assert (t.loc[done, "steps_computed"] == 0).all()  # finished before the interruption: from the cache
    assert t["steps_computed"].sum() <= 2 * (len(sw.points) - 2)
    assert (t["status"] == "ok").all()


def test_fleet_reanalysis_over_recorded_logs(tmp_path):
    logs = tmp_path / "fleet"
    logs.mkdir()
    for name in ("butterfly_air.mcap", "butterfly_machining.mcap"):
        (logs / name).write_bytes((REPO / "datasets" / name).read_bytes())
    (logs / "notes.txt").write_text("not a log")
    f = tmp_path / "fleet.toml"
    f.write_text(f'[sweep]\nname = "fleet"\npipeline = "{FIX / "twin_log.toml"}"\nmetrics = ["section.x_air_nominal.rms_hybrid_mm", "section.x_air_nominal.rms_physics_mm"]\n'
                 '[logs]\nglob = "fleet/*.mcap"\ninput = "log.path"\n')  # fmt: skip
    sw = load_sweep(f)
    assert [pt.label["log"] for pt in sw.points] == ["butterfly_air.mcap", "butterfly_machining.mcap"]
    res = run_sweep(sw, None, serial=True, cache_dir=tmp_path / "c")
    t = res.table
    # the machining log's section key is x_machining: asking for x_air's metrics fails that point, with the reason
    assert list(t["status"]) == ["ok", "failed"] and "section.x_air_nominal.rms_hybrid_mm" in t["error"][1]
    assert 0 < t["m.section.x_air_nominal.rms_hybrid_mm"][0] < t["m.section.x_air_nominal.rms_physics_mm"][0]


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('[grid]\n"nostep.n3" = [1]\n', "expected STEP.KEY with STEP a step of sec31_small.toml"),
        ('[grid]\n"base.nokey" = [1]\n', "has no parameter or input 'nokey'"),
        ('[grid]\n"base.n3" = []\n', "expected a non-empty list"),
        ("[grid]\nnamed = [1, 2]\n", "the values of a named axis are tables"),
        ("", "give either [grid] (settings) or [logs] (recorded runs), not neither"),
        ('[logs]\nglob = "nothing/*.mcap"\ninput = "base.n3"\n', "is not a file input"),
    ],
)
def test_bad_sweep_files_are_refused_with_the_place(tmp_path, body, message):
    f = tmp_path / "bad.toml"
    f.write_text(f'[sweep]\npipeline = "{FIX / "sec31_small.toml"}"\n{body}')
    with pytest.raises(PipelineError, match=None) as exc:
        load_sweep(f)
    assert message in str(exc.value) and str(f) in str(exc.value)


def test_an_unreachable_scheduler_is_one_line(tmp_path):
    with pytest.raises(PipelineError, match="cannot connect"):
        run_sweep(load_sweep(FIX / "grid.toml"), None, scheduler="tcp://127.0.0.1:9", cache_dir=tmp_path / "c")

"""datasets/: the example logs match their catalog and are regenerated deterministically."""

import json

from workbench.ingest import read_run
from workbench.catalog import DATASETS_DIR, EXAMPLES, MAX_BYTES, REGEN_ATOL, build, check, content_hash, diff_runs, load_catalog


def test_catalog_lists_every_example_and_files_match():
    cat = load_catalog()
    assert [e["name"] for e in cat["dataset"]] == [ex.name for ex in EXAMPLES]
    assert check() == []
    for e in cat["dataset"]:
        assert e["bytes"] < MAX_BYTES


def test_examples_are_what_the_catalog_says():
    frf = read_run(DATASETS_DIR / "frf_x.mcap")
    assert frf.meta.test == "frf:x" and frf.duration_s == 60.0 and frf.has_accel
    m = read_run(DATASETS_DIR / "butterfly_machining.mcap")
    assert m.meta.scenario == "machining" and m.meta.spindle_rpm == 7000 and m.desired_mm
    assert m.meta.tolerance_mm == 0.15


def test_regeneration_gives_the_committed_logs(tmp_path):
    """The generator still makes the committed logs: every decoded array within REGEN_ATOL (the
    content hash cannot tolerate last-bit drift between machines: 8.7e-14 mm seen on a fresh clone)."""
    entries = build(tmp_path)
    for e in entries:
        assert diff_runs(read_run(tmp_path / e["file"]), read_run(DATASETS_DIR / e["file"])) == [], e["name"]
    assert check(tmp_path) == []  # the freshly built folder is consistent with its own catalog


def test_diff_runs_sees_a_micrometre_and_ignores_float_drift():
    run = read_run(DATASETS_DIR / "frf_x.mcap")
    drift = read_run(DATASETS_DIR / "frf_x.mcap")
    drift.command_mm["x"] = drift.command_mm["x"] * (1 + 1e-15)
    assert diff_runs(run, drift) == []
    moved = read_run(DATASETS_DIR / "frf_x.mcap")
    moved.encoder_mm["y"] = moved.encoder_mm["y"].copy()
    moved.encoder_mm["y"][123] += 0.001
    (problem,) = diff_runs(run, moved)
    assert problem.startswith("y_enc: 1 samples differ") and "sample 123" in problem and REGEN_ATOL < 0.001


def test_diff_runs_takes_metadata_numbers_within_the_tolerance_and_text_exactly():
    from dataclasses import replace

    run = read_run(DATASETS_DIR / "frf_x.mcap")
    extra = dict(run.meta.extra)
    num = json.loads(extra["truth_num"])
    drift = replace(run.meta, extra={**extra, "truth_num": json.dumps([v * (1 + 5e-14) for v in num]), "truth_static_gain": repr(float(extra["truth_static_gain"]) + 1e-11)})
    assert diff_runs(run, replace(run, meta=drift)) == []  # last bits of a computed truth: not a difference
    moved = replace(run.meta, extra={**extra, "truth_num": json.dumps([num[0] + 1e-6, *num[1:]])})
    assert diff_runs(run, replace(run, meta=moved)) == ["metadata differs: truth_num"]
    renamed = replace(run.meta, extra={**extra, "truth_axis": "y"})
    assert diff_runs(run, replace(run, meta=renamed)) == ["metadata differs: truth_axis"]


def test_check_finds_a_changed_file(tmp_path):
    import shutil

    for p in DATASETS_DIR.glob("*.mcap"):
        shutil.copy(p, tmp_path / p.name)
    shutil.copy(DATASETS_DIR / "catalog.toml", tmp_path / "catalog.toml")
    run = read_run(tmp_path / "frf_y.mcap")
    run.encoder_mm["y"] = run.encoder_mm["y"] + 0.001
    from workbench.ingest import write_run

    write_run(run, tmp_path / "frf_y.mcap")
    problems = check(tmp_path)
    assert any("frf_y.mcap: sha256 differs" in p for p in problems) and any("frf_y.mcap: content differs" in p for p in problems)
    assert content_hash(run) != content_hash(read_run(DATASETS_DIR / "frf_y.mcap"))

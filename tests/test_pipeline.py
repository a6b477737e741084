"""Declarative pipelines: checks before running, the step cache, failures, reports, the identify pipeline.

Broken pipelines are fixtures in tests/fixtures/pipelines/ (each with its exact error). The
pipeline of `test_pipeline_written_from_the_readme` is written here from pipelines/README.md,
not copied from pipelines/.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import shutil
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest

from workbench import cli
from workbench.pipeline import load_pipeline, run_pipeline
from workbench.pipeline.docs import BEGIN, END, step_reference
from workbench.pipeline.registry import _REGISTRY, code_version, module_closure, registry

REPO = Path(__file__).resolve().parent.parent
FIX = Path(__file__).parent / "fixtures" / "pipelines"
DATASETS = REPO / "datasets"


def run(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# ---------------------------------------------------------------------------------------------- checks
BROKEN = {
    "unknown_step": "steps.model.step: unknown step function 'axis_modle' (did you mean 'axis_model'?); `workbench steps` lists them",
    "cycle": "steps: cycle: model -> scan -> model (each step's output feeds the next)",
    "missing_input": f"steps.frf.inputs.path: no such file: ../../../datasets/frf_z.mcap (looked for {DATASETS / 'frf_z.mcap'})",
    "bad_type": "steps.model.params.orders: expected a list of 2 integers, found '3,4'",
    "unknown_param": "steps.model.params.oders: unknown parameter of axis_model (did you mean 'orders'?); expected one of axis, orders, band_hz, "
    "segment_s, overlap, window, min_coherence, weighting, method, clock_drift_ppm, encoder_resolution_mm, max_gap_s, static_gain",
    "wrong_input_type": "steps.scan.inputs.model: step 'frf' produces run_log; this input of order_scan takes axis_model",
    "unknown_reference": "steps.model.inputs.run: no step named 'frf_x' in this pipeline",
    "missing_param": 'steps.model.params.axis: missing; axis_model needs a string: the axis to identify, e.g. "x"',
    "out_of_range": "steps.model.params.min_coherence: expected a number <= 0.999, found 1.5",
    "not_toml": "not valid TOML: Expected ']' at the end of a table declaration (at line 1, column 11)",
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_broken_pipeline_is_refused_with_its_exact_error(name, tmp_path, capsys):
    path = FIX / f"{name}.toml"
    before = path.read_bytes()
    out, cache = tmp_path / "report", tmp_path / "cache"
    rc, stdout, err = run(["run", path, "--out", out, "--cache-dir", cache], capsys)
    assert rc == 2
    assert err.splitlines()[-1] == f"error: {path}: {BROKEN[name]}"
    assert len([line for line in err.splitlines() if line.startswith("error")]) == 1
    assert not out.exists() and not cache.exists() and list(tmp_path.iterdir()) == []
    assert path.read_bytes() == before


@pytest.mark.parametrize(
    "override, message",
    [
        ("model.orders=[3]", "--set model.orders=[3]: expected a list of 2 integers, found [3]"),
        ("modl.axis=x", "--set modl.axis=x: no step 'modl' in {f} (did you mean 'model'?)"),
        ("model.axes=x", "--set model.axes=x: step model (axis_model) has no parameter or input 'axes' (did you mean 'axis'?); it has axis, orders, band_hz, "
         "segment_s, overlap, window, min_coherence, weighting, method, clock_drift_ppm, encoder_resolution_mm, max_gap_s, static_gain, run"),
        ("model.method=fast", "--set model.method=fast: expected one of auto, sampled, frf; found 'fast'"),
        ("model", "--set model: expected STEP.KEY=VALUE (e.g. --set model_x.orders=[5,6])"),
        ("frf.path=nowhere.mcap", "--set frf.path=nowhere.mcap: no such file: nowhere.mcap (looked for {cwd}/nowhere.mcap)"),
    ],
)
def test_bad_override_is_refused(override, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    f = FIX / "no_excitation.toml"
    rc, _, err = run(["run", f, "--set", override, "--out", tmp_path / "r", "--cache-dir", tmp_path / "c"], capsys)
    assert rc == 2
    assert err.strip() == "error: " + message.format(f=f, cwd=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_a_setting_past_its_range_is_refused_by_the_check(capsys):
    """The twin's lags have an upper bound (issue 21: n3 = 2**63 - 1 passed --check and failed at run)."""
    rc, _, err = run(["run", REPO / "pipelines" / "butterfly_air.toml", "--check", "--set", f"comparison.n3={2**63 - 1}"], capsys)
    assert rc == 2 and err.strip() == f"error: --set comparison.n3={2**63 - 1}: expected an integer <= 1000, found {2**63 - 1}"


def test_one_machine_flag_replaces_the_machine_of_every_step(tmp_path, capsys):
    """Issue 37: ``--machine FILE`` replaces the ``machine`` input of every step that has one (the
    tests, the nominal models, the plans), over what the pipeline and ``--set`` say; nothing else."""
    soft = (REPO / "tests" / "fixtures" / "machines" / "soft_machine.toml").resolve()
    plan = load_pipeline(REPO / "pipelines" / "own_machine.toml", overrides=["machining.machine=../datasets/machines/reference_machine.toml"], machine=soft)
    with_machine = [s for s in plan.steps if "machine" in s.spec.inputs]
    assert {s.spec.name for s in with_machine} == {"frf_test_log", "nominal_model", "feedrate_comparison"} and len(with_machine) == 6
    assert all(s.inputs["machine"] == soft for s in with_machine) and plan.machine == soft
    plain = load_pipeline(REPO / "pipelines" / "own_machine.toml")
    assert [s.inputs for s in plain.steps if "machine" not in s.spec.inputs] == [s.inputs for s in plan.steps if "machine" not in s.spec.inputs]
    assert plain.machine is None and all(s.inputs["machine"].name == "compliant_gantry.toml" for s in plain.steps if "machine" in s.spec.inputs)
    # a file that is not there, or not a machine file: one line, exit status 2, nothing written
    bad = tmp_path / "bad.toml"
    bad.write_text("[machine]\nname = 'x'\n")
    for f, why in ((tmp_path / "none.toml", "no such file"), (bad, "not a machine file: ")):
        rc, out, err = run(["run", REPO / "pipelines" / "butterfly_air.toml", "--machine", f, "--out", tmp_path / "r", "--cache-dir", tmp_path / "c"], capsys)
        assert rc == 2 and err.startswith(f"error: --machine {f}: {why}") and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "r").exists() and not (tmp_path / "c").exists()


def test_override_values_are_toml_or_bare_strings():
    p = load_pipeline(FIX / "no_excitation.toml", overrides=["model.orders=[5, 6]", "model.method=sampled", "model.min_coherence=0.7", "model.axis='x'"])
    m = p.step("model")
    assert m.params["orders"] == (5, 6) and m.params["method"] == "sampled" and m.params["min_coherence"] == 0.7 and m.params["axis"] == "x"
    assert p.overrides == ("model.orders=[5, 6]", "model.method=sampled", "model.min_coherence=0.7", "model.axis='x'")


def test_booleans_are_not_numbers_and_integers_are_floats():
    from workbench.errors import PipelineError

    with pytest.raises(PipelineError, match=r"expected a number \(s\), found true"):
        load_pipeline(FIX / "no_excitation.toml", overrides=["model.segment_s=true"])
    assert load_pipeline(FIX / "no_excitation.toml", overrides=["model.segment_s=2"]).step("model").params["segment_s"] == 2.0


# ---------------------------------------------------------------------------------------------- registry, docs
def test_every_step_is_documented_and_the_readme_reference_is_current():
    reg = registry()
    assert list(reg) == [
        "frf_test_log", "run_log", "foreign_log", "axis_model", "order_scan", "nominal_model", "log_analysis", "sec31_run", "sec31_scan",
        "twin_evaluation", "precompensation_check", "feedrate_comparison", "time_optimal_bound", "identification_section", "sec31_section",
        "twin_section", "precompensation_section", "feedrate_section", "paper_summary", "tolerance_sweep_section", "real_logs_section",
    ]  # fmt: skip
    for s in reg.values():
        assert s.doc, s.name
        assert all(p.doc for p in s.params.values()) and all(i.doc for i in s.inputs.values())
    text = (REPO / "pipelines" / "README.md").read_text()
    between = text[text.index(BEGIN) + len(BEGIN): text.index(END)].strip()
    assert between == step_reference().strip(), "pipelines/README.md's step reference is stale: paste `workbench steps` between its markers"


def test_import_scan_finds_what_a_full_parse_finds():
    import ast

    from workbench.pipeline.registry import _import_statements

    for f in sorted((REPO / "workbench").rglob("*.py")):
        text = f.read_text()
        full = sorted(ast.dump(n) for n in ast.walk(ast.parse(text)) if isinstance(n, ast.Import | ast.ImportFrom))
        assert sorted(ast.dump(n) for n in _import_statements(text)) == full, f


def test_part_names_of_the_machine_step_are_the_simulators():
    from workbench.machine.simulator import Parts
    from workbench.ingest.simulated import PART_NAMES

    assert PART_NAMES == Parts.names()


def test_code_version_covers_every_module_a_step_imports():
    mods = module_closure("workbench.identify.steps")
    for m in ("workbench.identify.axis", "workbench.identify.tffit", "workbench.identify.sampled", "workbench.ingest.clock"):
        assert m in mods
    assert "workbench.machine.simulator" not in module_closure("workbench.ingest.steps")
    # the report's code is not the identification's: editing a report keeps the identifications cached
    assert "workbench.report.identification" not in mods and "workbench.identify.axis" in module_closure("workbench.report.identification")
    assert code_version("axis_model") != code_version("run_log")


# ---------------------------------------------------------------------------------------------- a pipeline from the README
README_PIPELINE = """
[pipeline]
name = "y-only"
title = "y axis, four poles and four zeros"

[steps.log]
step = "run_log"
inputs.path = "{log}"

[steps.model]
step = "axis_model"
doc = "the FRF fit only"
inputs.run = "log"
params = {{ axis = "y", orders = [4, 4], band_hz = [2, 100], method = "frf" }}

[steps.eq16]
step = "nominal_model"
params.axis = "y"

[steps.section]
step = "identification_section"
inputs.models = ["model"]
inputs.references = ["eq16"]
params.title = "The y axis"
"""


@pytest.fixture()
def readme_pipeline(tmp_path):
    shutil.copy(DATASETS / "frf_y.mcap", tmp_path / "frf_y.mcap")
    f = tmp_path / "y.toml"
    f.write_text(README_PIPELINE.format(log="frf_y.mcap"))  # relative to the pipeline file's folder
    return f


def test_pipeline_written_from_the_readme(readme_pipeline, tmp_path, capsys):
    out = tmp_path / "reports" / "y-only"
    rc, stdout, err = run(["run", readme_pipeline, "--out", out, "--cache-dir", tmp_path / "cache"], capsys)
    assert rc == 0, err
    assert "4 of 4 steps computed" in stdout
    for line in ("[1/4] log (run_log): computed in", "[2/4] model (axis_model): computed in", "[4/4] section (identification_section): computed in"):
        assert line in err
    assert {p.name for p in out.iterdir()} == {"index.html", "report.md", "metrics.json", "figures", "model_y.json"}
    doc = json.loads((out / "metrics.json").read_text())
    # provenance
    assert doc["pipeline"]["sha256"] == hashlib.sha256(readme_pipeline.read_bytes()).hexdigest()
    assert doc["pipeline"]["name"] == "y-only" and doc["pipeline"]["title"] == "y axis, four poles and four zeros"
    log_sha = hashlib.sha256((tmp_path / "frf_y.mcap").read_bytes()).hexdigest()
    assert {i["path"]: i["sha256"] for i in doc["inputs"]}[str(tmp_path / "frf_y.mcap")] == log_sha
    assert doc["provenance"]["git_commit"] and re.match(r"\d{4}-\d\d-\d\dT", doc["provenance"]["created_utc"])
    assert {"numpy", "scipy", "control", "matplotlib", "python"} <= set(doc["provenance"]["versions"])
    env = doc["provenance"]["environment"]  # the tested environment: its file, hash and what differs from it
    assert env["constraints"] == "constraints.txt" and len(env["sha256"]) == 64 and env["pinned"] > 20 and isinstance(env["differs"], dict) and isinstance(env["not_installed"], list)
    # the report folder gets the user's umask (mkdtemp alone made it owner-only)
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~umask
    assert list(doc["steps"]) == ["log", "model", "eq16", "section"]
    assert doc["steps"]["model"]["params"]["orders"] == [4, 4] and doc["steps"]["model"]["params"]["segment_s"] == 4.0
    assert all(s["wall_s"] > 0 and not s["cached"] for s in doc["steps"].values())
    # the section's metrics
    y = doc["metrics"]["section"]["y"]
    assert y["orders"] == [4, 4] and y["method"] == "frf" and y["rel_err_rms_vs_h1"] < 0.12  # measured 7.5 % on reference machine v2 (its 30 Hz mode)
    assert y["vs_reference"]["label"].startswith("nominal model (Eq. 16)")
    # the model file loads back as a transfer function
    from workbench.identify.model_io import load_model

    m = load_model(out / "model_y.json")
    assert m.tf.dt == 0.002 and np.allclose(m.num, y["num"])
    # self-contained HTML: figures inline, nothing fetched
    html = (out / "index.html").read_text()
    assert html.count("<svg") == 1 and "The y axis" in html
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)|url\(\s*["']?https?:|@import""", html)
    md = (out / "report.md").read_text()
    for ref in re.findall(r"\]\((figures/[^)]+)\)", md):
        assert (out / ref).is_file()


def test_cache_second_run_hits_every_step_and_one_parameter_reruns_only_what_follows(readme_pipeline, tmp_path, capsys):
    out, cache = tmp_path / "r", tmp_path / "cache"
    base = ["run", readme_pipeline, "--out", out, "--cache-dir", cache]
    rc, stdout, _ = run(base, capsys)
    assert rc == 0 and "4 of 4 steps computed" in stdout
    first = json.loads((out / "metrics.json").read_text())
    rc, stdout, err = run(base, capsys)
    assert rc == 0
    assert "all 4 steps from the cache: nothing to recompute" in stdout
    assert err.count("from the cache") == 4
    again = json.loads((out / "metrics.json").read_text())
    assert all(s["cached"] for s in again["steps"].values())
    assert again["metrics"] == first["metrics"]
    assert {k: s["key"] for k, s in again["steps"].items()} == {k: s["key"] for k, s in first["steps"].items()}
    # one parameter of the model: the model and the section after it, nothing before or beside it
    plan = load_pipeline(readme_pipeline, overrides=["model.min_coherence=0.7"])
    result = run_pipeline(plan, out, cache_dir=cache)
    assert result.computed == ["model", "section"]
    assert json.loads((out / "metrics.json").read_text())["steps"]["model"]["params"]["min_coherence"] == 0.7
    # the section's title only: the section alone
    result = run_pipeline(load_pipeline(readme_pipeline, overrides=["section.title=Another title"]), out, cache_dir=cache)
    assert result.computed == ["section"]
    assert "Another title" in (out / "index.html").read_text()
    # --no-cache recomputes everything
    rc, stdout, _ = run([*base, "--no-cache"], capsys)
    assert rc == 0 and "4 of 4 steps computed" in stdout
    # a changed input file is a new key for the step that reads it and those after it
    log = tmp_path / "frf_y.mcap"
    shutil.copy(DATASETS / "frf_x.mcap", log)
    result = run_pipeline(load_pipeline(readme_pipeline, overrides=["model.axis=x"]), out, cache_dir=cache)
    assert result.computed == ["log", "model", "section"]


def test_a_damaged_cache_entry_is_recomputed(readme_pipeline, tmp_path):
    cache = tmp_path / "cache"
    plan = load_pipeline(readme_pipeline)
    run_pipeline(plan, tmp_path / "r", cache_dir=cache)
    for p in cache.rglob("*.pkl"):
        p.write_bytes(p.read_bytes()[:20])  # truncated
    assert run_pipeline(plan, tmp_path / "r", cache_dir=cache).computed == ["log", "model", "eq16", "section"]


# ---------------------------------------------------------------------------------------------- failures
def test_failing_step_is_named_and_nothing_is_written(tmp_path, capsys):
    out, cache = tmp_path / "reports" / "r", tmp_path / "cache"
    f = FIX / "no_excitation.toml"
    rc, _, err = run(["run", f, "--out", out, "--cache-dir", cache], capsys)
    assert rc == 2
    assert err.splitlines()[-1] == (
        f"error: step model (axis_model) failed: {DATASETS / 'frf_x.mcap'}: no excitation on axis y: its commanded acceleration is 0 m/s² RMS; "
        "the test moves x; nothing was written"
    )
    assert not out.exists() and not (tmp_path / "reports").exists()


def test_a_failed_run_leaves_the_previous_report_as_it_was(tmp_path, capsys):
    out, cache = tmp_path / "r", tmp_path / "cache"
    f = FIX / "no_excitation.toml"
    rc, _, err = run(["run", f, "--out", out, "--cache-dir", cache, "--set", "model.axis=x"], capsys)
    assert rc == 0, err
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    rc, _, _ = run(["run", f, "--out", out, "--cache-dir", cache], capsys)  # axis y: fails
    assert rc == 2
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "r"]  # no temporary folder left


def test_an_output_folder_that_is_not_a_report_is_refused(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    rc, _, err = run(["run", FIX / "no_excitation.toml", "--out", out, "--cache-dir", tmp_path / "c"], capsys)
    assert rc == 2 and err.strip() == f"error: {out}: exists, is not empty and is not a report of `workbench run`; choose another --out"
    assert (out / "notes.txt").read_text() == "keep me" and not (tmp_path / "c").exists()


def test_an_internal_error_in_a_step_is_named_with_its_traceback(tmp_path, capsys, monkeypatch):
    from workbench.pipeline.registry import step

    monkeypatch.setattr("workbench.pipeline.registry._REGISTRY", dict(_REGISTRY))

    @step(produces="section", params={"n": __import__("workbench.pipeline.schema", fromlist=["Param"]).Param("int", "a number", default=0)})
    def broken_section(*, n):
        """A step with a bug."""
        return 1 // n

    f = tmp_path / "p.toml"
    f.write_text('[steps.s]\nstep = "broken_section"\n')
    rc, _, err = run(["run", f, "--out", tmp_path / "r", "--cache-dir", tmp_path / "c"], capsys)
    assert rc == 1
    assert "ZeroDivisionError" in err and "Traceback" in err
    assert err.splitlines()[-1].startswith("error: step s (broken_section) failed with an internal error: ZeroDivisionError: integer division or modulo by zero")
    assert not (tmp_path / "r").exists()


def _close(a, b, rtol=1e-6) -> bool:
    """Nested metrics equal, numbers to ``rtol`` (another process's LAPACK may differ in the last
    bits of an ill-conditioned fit: the §3.1 study with n3 = 60 by 1e-8)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], rtol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(u, v, rtol) for u, v in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or abs(a - b) <= rtol * max(abs(a), abs(b)) or (a != a and b != b)
    return a == b


def test_a_parallel_run_gives_the_serial_run_s_results_and_names_a_failing_step(tmp_path):
    """`jobs` > 1 (the CLI's default: one per core): steps in worker processes as their inputs are
    done; the same metrics, cache and report as one process; a step failing in a worker is named
    as in one process and nothing is written."""
    import io

    from workbench.errors import StepFailed
    from workbench.pipeline.progress import LineReporter

    plan = load_pipeline(REPO / "pipelines" / "sec31.toml")
    one = run_pipeline(plan, tmp_path / "one", cache_dir=tmp_path / "c1", jobs=1)
    lines = io.StringIO()
    two = run_pipeline(plan, tmp_path / "two", cache_dir=tmp_path / "c2", jobs=2, reporter=LineReporter(lines))
    metrics = [json.loads((r.out_dir / "metrics.json").read_text())["metrics"] for r in (one, two)]
    assert _close(metrics[0], metrics[1]) and [o.name for o in one.outcomes] == [o.name for o in two.outcomes] and not two.outcomes[0].cached
    assert [o.key for o in one.outcomes] == [o.key for o in two.outcomes]
    assert sorted(p.name for p in (tmp_path / "c1").rglob("*.pkl")) == sorted(p.name for p in (tmp_path / "c2").rglob("*.pkl"))
    text = lines.getvalue()
    assert all(f"{o.name} (" in text for o in two.outcomes) and text.count("computed in") == len(plan.steps)
    bad = load_pipeline(FIX / "no_excitation.toml")
    with pytest.raises(StepFailed, match=r"^step model \(axis_model\) failed: ") as exc:
        run_pipeline(bad, tmp_path / "bad", cache_dir=tmp_path / "c3", jobs=2)
    assert exc.value.step == "model" and not (tmp_path / "bad").exists()


def test_steps_do_not_mutate_their_inputs():
    from workbench.identify.steps import axis_model, order_scan
    from workbench.report.identification import identification_section
    from workbench.ingest.steps import run_log

    log = run_log(DATASETS / "frf_y.mcap", salvage=False)
    frozen = pickle.dumps(log)
    params = dict(registry()["axis_model"].params)
    kw = {k: (p.default if not isinstance(p.default, list) else tuple(p.default)) for k, p in params.items()}
    kw.update(axis="y", method="frf", orders=(2, 3))
    model = axis_model(log, **kw)
    assert pickle.dumps(log) == frozen
    m_frozen = pickle.dumps(model)
    scan = order_scan(model, max_order=3, band_hz=None)
    identification_section((model,), (scan,), (), title="t", model_files=False)
    assert pickle.dumps(model) == m_frozen


# ---------------------------------------------------------------------------------------------- the identify pipeline
@pytest.fixture(scope="module")
def identify_report(tmp_path_factory):
    d = tmp_path_factory.mktemp("identify")
    plan = load_pipeline(REPO / "pipelines" / "identify.toml")
    result = run_pipeline(plan, d / "identify", cache_dir=d / "cache")
    return result


def test_identify_pipeline_reports_both_axes_against_eq16(identify_report):
    out = identify_report.out_dir
    doc = json.loads((out / "metrics.json").read_text())
    x, y = doc["metrics"]["identification"]["x"], doc["metrics"]["identification"]["y"]
    # full reference machine v2: each axis's structural mode (machine file: x 12 Hz, y 30 Hz; lightly
    # damped) is found within 2 % (measured 12.05 Hz, zeta 0.023; 30.02 Hz, zeta 0.020), in coherent
    # bands from 2 Hz to above it (measured 44 / 32 Hz), fitted to H1 within 15 % RMS (measured 11.9 / 9.2 %)
    from workbench.machine import load_machine

    spec = load_machine()
    for m, ax in ((x, "x"), (y, "y")):
        f_mode = spec.axes[ax].mode_pole_hz
        assert any(p["f_hz"] and abs(p["f_hz"] - f_mode) < 0.02 * f_mode and p["zeta"] < 0.05 for p in m["poles"]), ax
        assert m["coherent_band_hz"][1] > f_mode and m["rel_err_rms_vs_h1"] < 0.15, ax
    # the order scan: six poles fit the band to a few percent (measured 6.0 % / 1.2 %)
    assert min(r["rel_err_rms"] for r in x["order_scan"] if r["na"] >= 6) < 0.08
    assert min(r["rel_err_rms"] for r in y["order_scan"] if r["na"] >= 6) < 0.03
    for ax in (x, y):
        assert ax["vs_reference"]["label"].startswith("nominal model (Eq. 16)")
    html = (out / "index.html").read_text()
    assert html.count("<svg") == 3  # Bode x, Bode y, order scan
    for text in ("Axis x: poles beside Eq. 16", "Order scan", "Provenance", "Package versions"):
        assert text in html
    assert {s["function"] for s in doc["steps"].values()} == {"run_log", "axis_model", "order_scan", "nominal_model", "identification_section"}


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def _screenshot(browser: str, html: Path, png: Path, profile: Path) -> np.ndarray:
    cmd = [
        browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}", "--hide-scrollbars", "--window-size=1100,3000",
        f"--screenshot={png}", html.as_uri(),
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert png.is_file(), f"chromium wrote no screenshot (exit {proc.returncode}): {proc.stderr[-2000:]}"
    import matplotlib.image

    return (matplotlib.image.imread(png)[..., :3] * 255).astype(int)


def _colour_pixels(img: np.ndarray, rgb) -> int:
    return int((np.abs(img - np.array(rgb)).sum(axis=-1) < 40).sum())


def test_html_report_renders_its_figures_in_headless_chromium(identify_report, tmp_path):
    browser = _chromium()
    if browser is None:
        pytest.skip("headless Chromium not found (Debian package 'chromium', which .ci/run installs): the report's screenshot test did not run")
    out = identify_report.out_dir
    img = _screenshot(browser, out / "index.html", tmp_path / "report.png", tmp_path / "profile")
    # matplotlib's C0 (the identified model) and C3 (measured H1) are in the figures and nowhere else on the page
    blue, red = _colour_pixels(img, (31, 119, 180)), _colour_pixels(img, (214, 39, 40))
    assert blue > 1500 and red > 500, (blue, red)
    # the same page without its figures shows neither: the check above sees the figures, not the page
    bare = tmp_path / "bare.html"
    bare.write_text(re.sub(r"<svg.*?</svg>", "", (out / "index.html").read_text(), flags=re.S))
    img0 = _screenshot(browser, bare, tmp_path / "bare.png", tmp_path / "profile2")
    assert _colour_pixels(img0, (31, 119, 180)) < 50 and _colour_pixels(img0, (214, 39, 40)) < 50


def test_frf_test_log_simulates_the_test_with_the_parts_asked_for():
    from workbench.ingest.simulated import frf_test_log

    run = frf_test_log(REPO / "datasets" / "machines" / "reference_machine.toml", axis="y", parts_off=("mode", "lag", "friction"), duration_s=2.0, seed=3)
    assert run.meta.extra["parts"] == "cutting,accel_noise,accel_bias,clock_error,quantization" and run.meta.extra["seed"] == "3"
    assert run.duration_s == pytest.approx(2.0, abs=0.01) and np.ptp(run.command_mm["y"]) > 0 and np.ptp(run.command_mm["x"]) == 0
    nominal = frf_test_log(REPO / "datasets" / "machines" / "reference_machine.toml", axis="x", parts_off=("all",), duration_s=2.0, seed=0)
    assert nominal.meta.extra["parts"] == "none"


@pytest.mark.slow
def test_identify_nominal_pipeline_gives_eq16_back(tmp_path):
    result = run_pipeline(load_pipeline(REPO / "pipelines" / "identify_nominal.toml"), tmp_path / "r", cache_dir=tmp_path / "c")
    doc = json.loads((result.out_dir / "metrics.json").read_text())
    for axis in ("x", "y"):
        m = doc["metrics"]["identification"][axis]
        assert m["method"] == "sampled"
        assert m["vs_reference"]["rel_err_max"] < 0.005  # issue 4: 0.08-0.46 % (x), 0.035-0.25 % (y) over 2-200 Hz, 8 seeds


def test_a_report_that_fails_half_written_leaves_nothing(readme_pipeline, tmp_path, monkeypatch):
    from workbench.report import render

    out = tmp_path / "r"
    plan = load_pipeline(readme_pipeline)
    run_pipeline(plan, out, cache_dir=tmp_path / "c")
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    real = render.write_report

    def half(dest, record, sections):
        real(dest, record, sections)
        (dest / "index.html").write_text("<html>HALF-WRITTEN")
        raise OSError(28, "No space left on device")

    from workbench.pipeline import registry as reg

    monkeypatch.setitem(reg._INSTALLED["hooks"], "write_report", half)  # the hook the driver installed
    with pytest.raises(OSError, match="No space left"):
        run_pipeline(plan, out, cache_dir=tmp_path / "c")
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c", "frf_y.mcap", "r", "y.toml"]


def test_call_step_fills_the_declared_defaults_and_refuses_unknown_parameters():
    from workbench.pipeline.registry import call_step, registry

    spec = registry()["feedrate_comparison"]
    seen = {}
    orig = spec.func
    try:
        object.__setattr__(spec, "func", lambda *a, **k: seen.update(k) or "ran")
        assert call_step("feedrate_comparison", "m.toml", "p.json", seed=3) == "ran"
    finally:
        object.__setattr__(spec, "func", orig)
    assert seen["seed"] == 3 and seen["linearization"] == spec.params["linearization"].default and seen["e_max_mm"] is None
    with pytest.raises(TypeError, match=r"unknown parameters \['sede'\]"):
        call_step("feedrate_comparison", "m.toml", "p.json", sede=3)


def test_defaults_of_a_step_function_are_resolved_into_each_step_as_if_written_there(tmp_path):
    """[defaults.FUNCTION] (issue 22): the steps of that function take its parameters unless they
    set their own; --set overrides either; the resolved parameters (the cache key) are the same as
    with every value written in the step."""
    from workbench.errors import PipelineError

    frf = (REPO / "datasets" / "frf_x.mcap").as_posix()
    head = f'[steps.frf]\nstep = "run_log"\ninputs.path = "{frf}"\n'
    written = tmp_path / "written.toml"
    written.write_text(head + '[steps.a]\nstep = "axis_model"\ninputs.run = "frf"\nparams.axis = "x"\nparams.min_coherence = 0.7\n'
                       '[steps.b]\nstep = "axis_model"\ninputs.run = "frf"\nparams.axis = "x"\nparams.min_coherence = 0.5\n')  # fmt: skip
    shared = tmp_path / "shared.toml"
    shared.write_text('[defaults.axis_model]\naxis = "x"\nmin_coherence = 0.7\n\n' + head + '[steps.a]\nstep = "axis_model"\ninputs.run = "frf"\n'
                      '[steps.b]\nstep = "axis_model"\ninputs.run = "frf"\nparams.min_coherence = 0.5\n')  # fmt: skip
    w, s = load_pipeline(written), load_pipeline(shared)
    for name in ("a", "b"):
        assert s.step(name).params == w.step(name).params
    assert s.step("a").params["min_coherence"] == 0.7 and s.step("b").params["min_coherence"] == 0.5
    assert load_pipeline(shared, overrides=["a.min_coherence=0.6"]).step("a").params["min_coherence"] == 0.6
    bad = tmp_path / "bad.toml"
    bad.write_text('[defaults.axis_modl]\naxis = "x"\n\n' + head)
    with pytest.raises(PipelineError, match=r"bad\.toml: defaults\.axis_modl: unknown step function 'axis_modl' \(did you mean 'axis_model'\?\)"):
        load_pipeline(bad)
    bad.write_text('[defaults.axis_model]\naxes = "x"\n\n' + head)
    with pytest.raises(PipelineError, match=r"bad\.toml: defaults\.axis_model\.axes: unknown parameter of axis_model \(did you mean 'axis'\?\)"):
        load_pipeline(bad)
    bad.write_text('[defaults.axis_model]\nmin_coherence = 2.0\n\n' + head + '[steps.a]\nstep = "axis_model"\ninputs.run = "frf"\nparams.axis = "x"\n')
    with pytest.raises(PipelineError, match=r"bad\.toml: defaults\.axis_model\.min_coherence \(for steps\.a\): expected a number <= 0\.999, found 2$"):
        load_pipeline(bad)


def test_identify_feed_chirp_pipeline_reports_both_tests_against_the_truth(tmp_path):
    """The feed-chirp's models within 3 % of the truth over 2-100 Hz, the plain chirp's far off; the
    report's truth table and the limits are there (a 60 s test here; the file's 150 s: the benchmark)."""
    plan = load_pipeline(REPO / "pipelines" / "identify_feed_chirp.toml", overrides=["feed_x.duration_s=60", "feed_y.duration_s=60"])
    result = run_pipeline(plan, tmp_path / "r", cache_dir=tmp_path / "c")
    doc = json.loads((result.out_dir / "metrics.json").read_text())
    for axis in ("x", "y"):
        feed = doc["metrics"]["feed_chirp"][axis]
        chirp = doc["metrics"]["chirp"][axis]
        assert feed["design"] == "feed-chirp" and chirp["design"] == "chirp"
        assert feed["truth"]["err_2_100"] < 0.03 and abs(feed["truth"]["mode_hz_err"]) < 0.01, axis
        assert chirp["truth"]["err_2_100"] > 0.5, axis
        assert any(line.startswith("friction:") for line in feed["limits"])
    text = (result.out_dir / "report.md").read_text()
    assert text.count("Against the truth") == 2 and "Feed-chirp test" in text


def test_own_machine_pipeline_runs_the_chain_on_a_machine_that_is_not_the_reference(tmp_path):
    """Issue 19, item 3: pipelines/own_machine.toml on compliant_gantry (9000 rpm, 3 flutes, a 1 kHz
    accelerometer 5 ms ahead): identification from its feed-chirp test, the machining comparison with
    the internal model from the data (150 Hz and the tooth passing's alias at 50 Hz, labelled), the
    report (about 30 s)."""
    result = run_pipeline(load_pipeline(REPO / "pipelines" / "own_machine.toml"), tmp_path / "r", cache_dir=tmp_path / "c")
    m = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]
    for axis in ("x", "y"):
        assert m["identification"][axis]["design"] == "feed-chirp" and m["identification"][axis]["truth"]["err_2_100"] < 0.05, axis
    for name in ("machining_report", "identified_report"):
        rep = m[name]
        assert sorted(round(f, 3) for f in rep["settings"]["internal_model_hz"]) == [50.0, 150.0], name
        assert rep["dt"]["audit_failures"] == 0 and rep["dt"]["completed"] and rep["dt"]["limits_within_1pct"], name
    text = (result.out_dir / "report.md").read_text()
    assert "3x spindle (450 Hz, above the Nyquist frequency: its alias), found in the pre-training cycle's prediction error" in text


@pytest.mark.slow
def test_a_loop_that_creeps_is_ended_with_a_message_instead_of_running_on(tmp_path):
    """Found on own_machine.toml with 60 s tests: Ĝ identified from them is poor enough that every
    plan creeps (p 0.002 after 4000 windows, 100000 allowed: hours). A run at under 1 % of the feed
    limit for 200 windows is brought to rest and ends, not completed, saying why."""
    plan = load_pipeline(REPO / "pipelines" / "own_machine.toml", overrides=["test_x.duration_s=60", "test_y.duration_s=60"])
    result = run_pipeline(plan, tmp_path / "r", cache_dir=tmp_path / "c")
    rep = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]["identified_report"]
    for meth in ("physics", "dt"):
        assert not rep[meth]["completed"] and "crept at under 1% of the feed limit for 200 windows" in rep[meth]["message"], meth


def test_a_step_with_each_is_one_step_per_element_as_if_written_out(tmp_path):
    """`each` (issue 22): a list of inline tables, one step per element, its parameters and inputs
    over the group's shared ones, in the group's place; the group's name is not a step."""
    from workbench.errors import PipelineError

    frf = (REPO / "datasets" / "frf_x.mcap").as_posix()
    head = f'[steps.frf]\nstep = "run_log"\ninputs.path = "{frf}"\n'
    written = tmp_path / "written.toml"
    written.write_text(head + '[steps.a]\nstep = "axis_model"\ninputs.run = "frf"\nparams.axis = "x"\nparams.min_coherence = 0.7\n'
                       '[steps.b]\nstep = "axis_model"\ninputs.run = "frf"\nparams.axis = "x"\nparams.min_coherence = 0.5\ndoc = "the low one"\n'
                       '[steps.s]\nstep = "order_scan"\ninputs.model = "b"\n')  # fmt: skip
    grouped = tmp_path / "grouped.toml"
    grouped.write_text(head + '[steps.fits]\nstep = "axis_model"\ninputs.run = "frf"\nparams = { axis = "x", min_coherence = 0.7 }\n'
                       'each = [{ name = "a" }, { name = "b", min_coherence = 0.5, doc = "the low one" }]\n'
                       '[steps.s]\nstep = "order_scan"\ninputs.model = "b"\n')  # fmt: skip
    w, g = load_pipeline(written), load_pipeline(grouped)
    assert [s.name for s in g.steps] == [s.name for s in w.steps] == ["frf", "a", "b", "s"]
    for s in w.steps:
        assert g.step(s.name).params == s.params and g.step(s.name).inputs == s.inputs and g.step(s.name).doc == s.doc
    assert load_pipeline(grouped, overrides=["b.min_coherence=0.6"]).step("b").params["min_coherence"] == 0.6
    bad = tmp_path / "bad.toml"
    for body, message in [
        ('each = []\n', r"steps\.fits\.each: expected a non-empty list of inline tables"),
        ('each = [{ axis = "x" }]\n', r"steps\.fits\.each\[0\]\.name: expected a step name"),
        ('each = [{ name = "a" }, { name = "a" }]\n', r"steps\.fits\.each\[1\]\.name: 'a' names another step too"),
        ('each = [{ name = "frf" }]\n', r"steps\.fits\.each\[0\]\.name: 'frf' names another step too"),
        ('each = [{ name = "a", min_coherense = 0.5 }]\n', r"steps\.fits\.each\[0\]\.min_coherense: unknown parameter of axis_model \(did you mean 'min_coherence'\?\)"),
        ('each = [{ name = "a", min_coherence = 2.0 }]\n', r"steps\.fits\.each\[0\]\.min_coherence: expected a number <= 0\.999, found 2$"),
    ]:
        bad.write_text(head + f'[steps.fits]\nstep = "axis_model"\ninputs.run = "frf"\nparams.axis = "x"\n{body}')
        with pytest.raises(PipelineError, match=message):
            load_pipeline(bad)
    bad.write_text(grouped.read_text().replace('inputs.model = "b"', 'inputs.model = "fits"'))
    with pytest.raises(PipelineError, match=r"steps\.s\.inputs\.model: 'fits' is a group of steps \(each\), not a step: name one of a, b"):
        load_pipeline(bad)


def test_the_run_record_keeps_a_non_finite_parameter_apart_from_a_left_out_one():
    """The run record (strict JSON) writes ``inf`` as the string, not as ``null`` (a parameter left
    out): ``e_max_mm = inf`` and no ``e_max_mm`` are different requests."""
    import json

    from workbench.pipeline.runner import _recorded

    doc = _recorded({"e_max_mm": float("inf"), "j_max_m_s3": None, "x": [1.0, float("-inf")], "t": (1, 2), "n": float("nan"), "sub": {"p": float("inf")}})
    assert doc == {"e_max_mm": "inf", "j_max_m_s3": None, "x": [1.0, "-inf"], "t": [1, 2], "n": "nan", "sub": {"p": "inf"}}
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc

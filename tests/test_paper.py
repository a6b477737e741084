"""The main job (issue 9): ``pipelines/paper.toml`` and its committed report ``reports/committed/paper/``.

The committed ``metrics.json`` must match what the pipeline produces now, so that the report a
visitor reads cannot drift from the code: in CI the cheap parts are rerun (identification, the
twin on the recorded logs, §3.1, the kinematic bounds); the whole pipeline is the ``slow`` case.
Tolerances (``_close``): 1 % relative (or 1e-6 absolute) on every number (25 % on the order
scan's fits of orders up to 8, which are ill-conditioned: their errors move by up to 20 % between
environments), 2 samples (or 2 %) on counts, equality on text and flags; the closed-loop runs'
figures to their measured variation between CPUs (``CLOSED_LOOP_*``), a marginal verdict free;
compute and wall times are not compared (they are the machine's, not the method's).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
REPORT = REPO / "reports" / "committed" / "paper"
#: keys whose values are the machine's speed, not the method's result
TIMING = re.compile(r"(^|_)(wall|compute|solve|timings|created|computed)(_|$)|_ms$|^lp_solve_ms$|^compute_over_motion$|^solve_s$")
#: keys that name files or places (they differ between a checkout and a temporary folder)
PLACES = {"source", "toolpath", "input_sha256"}


#: a closed-loop run under last-bit changes (measured, issue 38: BLAS kernel types and numpy's SIMD
#: paths, benchmarks/results/bench_variation_comparisons.txt, the reference machine's seed 0 as in
#: the main job): cycle times move by up to 6.8 % (the oracle in machining, 17.26-18.43 s), samples
#: over by up to 35 (the physics-based plan in machining, 135-170: 26 %; in air 68-93: 37 %), peaks
#: by up to 48 µm (the oracle in air, 115-163 µm, where it flips between holding and 7 over); the
#: comparisons' figures are held to that (10 %, 3 samples or 40 %, 50 µm on a peak), not to 1 %
CLOSED_LOOP = re.compile(r"\.(air|machining|sweep_\d+|\w+_report|sweep|summary)\b")
CLOSED_LOOP_RTOL, CLOSED_LOOP_COUNT, CLOSED_LOOP_COUNT_RTOL, CLOSED_LOOP_PEAK_MM = 0.10, 3, 0.4, 0.05


def _committed() -> dict:
    return json.loads((REPORT / "metrics.json").read_text())


def _close(now, then, where="metrics") -> list[str]:
    """Differences between two metrics documents beyond the module's tolerances, with their paths."""
    out = []
    if isinstance(then, dict):
        if not isinstance(now, dict):
            return [f"{where}: {type(now).__name__} instead of a table"]
        for k in then:
            if TIMING.search(k) or k in PLACES:
                continue
            if k not in now:
                out.append(f"{where}.{k}: missing now")
            elif isinstance(then[k], bool) and (k == "marginal" or k.endswith("_marginal") or _marginal_sibling(k, now, then)):
                continue  # a verdict the summary calls marginal may go either way (and so may the flag: the peak is compared as a number)
            elif k == "verdict" and "marginal" in (now[k], then[k]):
                continue  # a run's verdict (holds / marginal / over): marginal on either side may be either neighbour on the other
            else:
                out += _close(now[k], then[k], f"{where}.{k}")
        out += [f"{where}.{k}: new" for k in now if k not in then and not TIMING.search(k) and k not in PLACES]
    elif isinstance(then, list):
        if not isinstance(now, list) or len(now) != len(then):
            return [f"{where}: {len(now) if isinstance(now, list) else now!r} items instead of {len(then)}"]
        for i, (a, b) in enumerate(zip(now, then)):
            out += _close(a, b, f"{where}[{i}]")
    elif isinstance(then, bool) or then is None or isinstance(then, str):
        if now != then and not (isinstance(then, str) and isinstance(now, str) and _same_text(now, then)):
            out.append(f"{where}: {now!r} instead of {then!r}")
    elif isinstance(then, int) and isinstance(now, int):
        loop = bool(CLOSED_LOOP.search(where))
        if abs(now - then) > max(CLOSED_LOOP_COUNT if loop else 2, (CLOSED_LOOP_COUNT_RTOL if loop else 0.02) * abs(then)):
            out.append(f"{where}: {now} instead of {then}")
    elif isinstance(then, (int, float)):
        rtol = 0.25 if ".order_scan[" in where else (CLOSED_LOOP_RTOL if CLOSED_LOOP.search(where) else 0.01)  # order scans: fits up to order 8, ill-conditioned, they move with the BLAS
        # the §3.1 scan's reductions are differences of two RMS errors (%); in mm features at λ = 1e-6
        # the ridge is ill-conditioned and the BLAS kernel moves the reduction by 0.05 points
        # (benchmarks/results/bench_variation.txt: -0.472 to -0.522 %), by 0.06 against the committed
        # run's -0.532 %: held to 0.25 points, absolute
        atol = 0.25 if ".scan.reduction_pct" in where else 1e-6
        if CLOSED_LOOP.search(where) and re.search(r"contour_error_mm$|headroom_mm$", where):
            atol = CLOSED_LOOP_PEAK_MM  # a run's peak: where it falls moves by up to 48 µm (above)
        if not isinstance(now, (int, float)) or not abs(now - then) <= atol + rtol * abs(then):
            out.append(f"{where}: {now!r} instead of {then!r}")
    return out


def _marginal_sibling(key: str, now: dict, then: dict) -> bool:
    """Whether the verdict ``key`` (e.g. ``ours`` or ``dt_meets``) has a ``marginal`` sibling set in either document."""
    names = ("marginal", key.replace("_meets", "_marginal")) if key.endswith("_meets") else ("marginal",)
    return any(bool(d.get(n)) for d in (now, then) for n in names if n != key)


def _same_text(a: str, b: str) -> bool:
    """Messages that differ only in their numbers, by the tolerance (e.g. 'stopped at p = 0.2834')."""
    num = re.compile(r"-?\d+(?:\.\d+)?(?:e-?\d+)?")
    if num.sub("#", a) != num.sub("#", b):
        return False
    return all(abs(float(x) - float(y)) <= 1e-6 + 0.01 * abs(float(y)) for x, y in zip(num.findall(a), num.findall(b)))


def _subplan(names: set[str]):
    """paper.toml reduced to ``names`` and everything upstream of them."""
    from workbench.pipeline.plan import load_pipeline

    plan = load_pipeline(REPO / "pipelines" / "paper.toml")
    keep, todo = set(), list(names)
    while todo:
        n = todo.pop()
        if n not in keep:
            keep.add(n)
            todo += plan.step(n).upstream()
    return replace(plan, steps=[s for s in plan.steps if s.name in keep])


def test_the_main_job_leaves_the_tree_clean():
    """The README's main command writes ``reports/<name>/`` in the checkout: git ignores it and
    tracks nothing there, so a run modifies no tracked file; the committed report lives apart."""
    import shutil
    import subprocess

    from workbench.pipeline.plan import load_pipeline

    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    out = Path("reports") / load_pipeline(REPO / "pipelines" / "paper.toml").name
    tracked = subprocess.run(["git", "-C", str(REPO), "ls-files", "--", str(out)], capture_output=True, text=True, check=True).stdout
    assert tracked == "", f"tracked files where the main job writes: {tracked.split()[:3]}"
    for name in ("index.html", "metrics.json", "air_dt.rrd", "figures/x.svg"):
        assert subprocess.run(["git", "-C", str(REPO), "check-ignore", "-q", str(out / name)]).returncode == 0, f"{out / name} is not ignored"
    assert REPO / out != REPORT and (REPORT / "index.html").is_file()


def test_the_committed_report_names_no_folder_of_the_machine_that_wrote_it():
    """Every file of the committed report names files relative to the repository."""
    leaks = re.compile(rb"(/tmp/|/root/|/work/|/home/)[A-Za-z0-9_.-]+/")
    found = {p.name: leaks.search(p.read_bytes()).group(0).decode() for p in REPORT.rglob("*") if p.is_file() and leaks.search(p.read_bytes())}
    assert not found, found


def test_the_committed_report_is_complete_and_small():
    doc = _committed()
    assert doc["pipeline"]["name"] == "paper"
    for section in ("summary", "identification", "air_report", "machining_report", "twin", "sec31", "sweep"):
        assert section in doc["metrics"], section
    files = [p for p in REPORT.rglob("*") if p.is_file()]
    big = [f"{p.name}: {p.stat().st_size / 1e6:.1f} MB" for p in files if p.stat().st_size > 5e6]
    assert not big, big
    for sc in ("air", "machining"):
        assert sorted(doc["metrics"][f"{sc}_report"]["recording"]) == sorted(f"{sc}_{m}.rrd" for m in ("conservative", "dt", "oracle", "physics"))
        for name in doc["metrics"][f"{sc}_report"]["recording"]:
            assert (REPORT / name).is_file(), name
    html = (REPORT / "index.html").read_text()
    md = (REPORT / "report.md").read_text()
    figures = sorted(p.name for p in (REPORT / "figures").glob("*.svg"))
    assert len(figures) >= 14
    assert html.count("<figure>") == len(figures) == len(re.findall(r"!\[[^\]]*\]\(figures/", md))
    for f in figures:
        assert f"(figures/{f})" in md
    # every paper figure the issue names is in the summary's table
    from workbench import seed

    figures_of_the_seed = [f"{seed.SEC31_IM_REDUCTION_PCT:g} %", *(f"{v:g} %" for v in seed.SEC33_TWIN_REDUCTION_PCT.values()),
                           *(f"{v:g} %" for v in seed.SEC33_DT_FASTER_PCT.values()), f"{seed.SEC33_COMPUTE_S_MACHINING:g} s"]  # fmt: skip
    for text in figures_of_the_seed:
        assert text in md, text


def test_the_committed_recordings_pass_rerun_rrd_verify():
    from workbench.viz.recording import rerun_executable

    exe = rerun_executable()
    assert exe, "the rerun CLI (shipped with rerun-sdk) is not installed"
    rrds = sorted(REPORT.glob("*.rrd"))
    assert len(rrds) == 8  # four methods, air and machining
    out = subprocess.run([exe, "rrd", "verify", *map(str, rrds)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]


def test_the_committed_metrics_match_the_cheap_parts_rerun_now(tmp_path):
    """Identification, the twin on the recorded logs, §3.1 and the kinematic bounds, rerun now, against
    the committed metrics.json (the closed-loop comparisons: the slow case below)."""
    from workbench.pipeline.runner import run_pipeline

    plan = _subplan({"identification", "twin", "sec31", "bound", "kinematic"})
    result = run_pipeline(plan, tmp_path / "r", cache_dir=tmp_path / "c")
    now = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]
    then = _committed()["metrics"]
    diffs = []
    for section in ("identification", "twin", "sec31"):
        diffs += _close(now[section], then[section], section)
    assert not diffs, "\n".join(diffs[:30])
    assert result.values["bound"].time_s == pytest.approx(then["sweep"]["time_optimal_bound_s"], rel=1e-4)
    # the LP's kinematic optimum closed loop: 13.05 s committed, 13.08 s with OpenBLAS's Prescott or
    # Sandybridge kernels (benchmarks/results/sensitive_tests_by_kernel.txt): held to 0.06 s, twice that spread
    assert result.values["kinematic"].metrics["physics"]["cycle_time_s"] == pytest.approx(then["sweep"]["kinematic_optimum_s"], abs=0.06)


def _unequal(now, then, where="metrics") -> list[str]:
    """Differences between two metrics documents to the bit, apart from timings, places and the order
    scan's fits of denominator order 7 and 8 (ill-conditioned: they differ between runs of the same
    code on the same machine, `workbench run --help`; measured: (6,7) of x, (7,7) to (8,8) of y)."""
    if isinstance(then, dict) and isinstance(now, dict):
        if ".order_scan[" in where and then.get("na", 0) >= 7:
            return []
        keys = [k for k in then.keys() | now.keys() if not TIMING.search(k) and k not in PLACES]
        return [d for k in sorted(keys) for d in (_unequal(now[k], then[k], f"{where}.{k}") if k in now and k in then else [f"{where}.{k}: on one side only"])]
    if isinstance(then, list) and isinstance(now, list) and len(now) == len(then):
        return [d for i, (a, b) in enumerate(zip(now, then)) for d in _unequal(a, b, f"{where}[{i}]")]
    same = now == then or (isinstance(now, float) and isinstance(then, float) and now != now and then != then)
    return [] if same else [f"{where}: {now!r} instead of {then!r}"]


def test_the_bit_check_sees_one_bit_and_passes_over_timings_and_the_ill_conditioned_fits():
    then = {"a": {"cycle_time_s": 13.05, "compute_s": 1.0, "order_scan": [{"nb": 7, "na": 8, "rel_err_rms": 0.1}, {"nb": 2, "na": 3, "rel_err_rms": 0.2}]}}
    now = {"a": {"cycle_time_s": 13.05, "compute_s": 2.0, "order_scan": [{"nb": 7, "na": 8, "rel_err_rms": 0.11}, {"nb": 2, "na": 3, "rel_err_rms": 0.2}]}}
    assert _unequal(now, then) == []
    now["a"]["order_scan"][1]["rel_err_rms"] = 0.2 + 2.8e-17
    now["a"]["cycle_time_s"] = 13.050000000000002
    assert _unequal(now, then) == ["metrics.a.cycle_time_s: 13.050000000000002 instead of 13.05", "metrics.a.order_scan[1].rel_err_rms: 0.20000000000000004 instead of 0.2"]


@pytest.mark.slow
def test_the_committed_metrics_match_the_whole_pipeline_rerun_now(tmp_path):
    """The main job rerun now: within the measured spread of another CPU's last bits anywhere, and on a
    machine like the one that wrote the committed report (the same CPU, kernels and package versions,
    as its provenance records them) equal to the bit apart from timings and the ill-conditioned fits:
    a change to the code that is not meant to change a result (issue 39's redesign) is held to that."""
    from workbench.pipeline.plan import load_pipeline
    from workbench.pipeline.runner import run_pipeline
    from workbench.provenance import provenance

    result = run_pipeline(load_pipeline(REPO / "pipelines" / "paper.toml"), tmp_path / "r", cache_dir=tmp_path / "c")
    now = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]
    committed = _committed()
    diffs = _close(now, committed["metrics"])
    assert not diffs, "\n".join(diffs[:40])
    here, there = provenance(), committed["provenance"]
    if (here["cpu"], here["versions"]) == (there.get("cpu"), there["versions"]):
        diffs = _unequal(now, committed["metrics"])
        assert not diffs, "\n".join(diffs[:40])


def test_the_drift_check_sees_a_drift():
    then = {"a": {"cycle_time_s": 13.0, "samples": 100, "ok": True, "compute_time_s": 5.0, "message": "stopped at p = 0.2834"}}
    same = {"a": {"cycle_time_s": 13.05, "samples": 101, "ok": True, "compute_time_s": 50.0, "message": "stopped at p = 0.2836"}}
    assert _close(same, then) == []
    assert _close({"a": {**same["a"], "cycle_time_s": 13.5}}, then) == ["metrics.a.cycle_time_s: 13.5 instead of 13.0"]
    assert _close({"a": {**same["a"], "ok": False}}, then) == ["metrics.a.ok: False instead of True"]
    assert _close({"a": {**same["a"], "samples": 110}}, then) == ["metrics.a.samples: 110 instead of 100"]
    assert _close({"a": {k: v for k, v in same["a"].items() if k != "samples"}}, then) == ["metrics.a.samples: missing now"]
    # the comparisons' figures: held to the measured closed-loop variation (10 %, 3 samples or 40 %, 50 µm on a peak), marginal verdicts free
    loop = {"air_report": {"dt": {"cycle_time_s": 14.09, "tolerance_violation_samples": 0, "max_contour_error_mm": 0.12}, "physics": {"tolerance_violation_samples": 87}}, "summary": {"x": {"ours": True, "marginal": True}}}
    moved = {"air_report": {"dt": {"cycle_time_s": 15.4, "tolerance_violation_samples": 3, "max_contour_error_mm": 0.165}, "physics": {"tolerance_violation_samples": 68}}, "summary": {"x": {"ours": False, "marginal": False}}}
    assert _close(moved, loop) == []
    far = {"air_report": {"dt": {"cycle_time_s": 15.6, "tolerance_violation_samples": 9, "max_contour_error_mm": 0.19}, "physics": {"tolerance_violation_samples": 40}}, "summary": {"x": {"ours": False, "marginal": False}}}
    assert _close({"r": {"verdict": "marginal"}}, {"r": {"verdict": "holds"}}) == [] and _close({"r": {"verdict": "over"}}, {"r": {"verdict": "marginal"}}) == []
    assert _close({"r": {"verdict": "over"}}, {"r": {"verdict": "holds"}}) == ["metrics.r.verdict: 'over' instead of 'holds'"]
    assert _close(far, loop) == ["metrics.air_report.dt.cycle_time_s: 15.6 instead of 14.09", "metrics.air_report.dt.tolerance_violation_samples: 9 instead of 0",
                                 "metrics.air_report.dt.max_contour_error_mm: 0.19 instead of 0.12", "metrics.air_report.physics.tolerance_violation_samples: 40 instead of 87"]


def test_the_report_renders_with_every_figure_in_headless_chromium(tmp_path):
    browser = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if browser is None:
        pytest.skip("headless Chromium not found (Debian package 'chromium', which .ci/run installs): the report's screenshot test did not run")
    from tests.test_pipeline import _colour_pixels, _screenshot

    html = (REPORT / "index.html").read_text()
    # one page per figure: each figure alone on the report's page (its CSS), rendered, must show ink
    head = html[: html.index("<main>") + len("<main>")]
    figs = re.findall(r"<figure>.*?</figure>", html, flags=re.S)
    assert len(figs) >= 14
    blank = tmp_path / "blank.html"
    blank.write_text(head + "</main></body></html>")
    img0 = _screenshot(browser, blank, tmp_path / "blank.png", tmp_path / "p0")
    empty = int((img0.sum(axis=-1) < 600).sum())
    analogs = 0
    for i, fig in enumerate(figs):
        page = tmp_path / f"fig{i}.html"
        page.write_text(head + fig + "</main></body></html>")
        img = _screenshot(browser, page, tmp_path / f"fig{i}.png", tmp_path / f"p{i + 1}")
        ink = int((img.sum(axis=-1) < 600).sum()) - empty
        assert ink > 2000, f"figure {i + 1} of {len(figs)} shows almost nothing ({ink} dark pixels)"
        if "Fig. 7 analog" in fig or "Fig. 8 analog" in fig:  # the DT-based (C0) and physics-based (C3) runs are drawn
            assert _colour_pixels(img, (31, 119, 180)) > 1000 and _colour_pixels(img, (214, 39, 40)) > 300, f"figure {i + 1}"
            analogs += 1
    assert analogs == 4  # air and machining, the analyst's chain and the seed's


def test_agreement_words_follow_the_numbers():
    from workbench.report.paper import _pct_agreement

    assert _pct_agreement(30.0, 27.7) == "reproduced (close)"
    assert _pct_agreement(86.6, 47.3) == "same direction, larger"
    assert _pct_agreement(0.7, 35.0) == "same direction, smaller"
    assert _pct_agreement(-0.4, 27.7) == "**not reproduced**"
    assert _pct_agreement(float("nan"), 27.7) == "not measured"


def test_the_main_job_resolves_to_the_parameters_of_the_committed_report():
    """Every step of ``pipelines/paper.toml`` (its ``[defaults]`` resolved) has the parameters its
    committed report records: saying a setting once changes no run."""
    import json

    from workbench.pipeline import load_pipeline

    committed = json.loads((REPO / "reports" / "committed" / "paper" / "metrics.json").read_text())["steps"]
    plan = load_pipeline(REPO / "pipelines" / "paper.toml")
    assert sorted(s.name for s in plan.steps) == sorted(committed)
    for s in plan.steps:
        resolved = json.loads(json.dumps(s.params, default=list))  # tuples as lists, as the report writes them
        # a parameter added to a step since the report was written, and left unset (none: e.g.
        # run_log's profile, issue 36), changes no run
        resolved = {k: v for k, v in resolved.items() if not (v is None and k not in committed[s.name]["params"])}
        assert resolved == committed[s.name]["params"], s.name

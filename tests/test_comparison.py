"""The comparison: conservative, physics-based, DT-based and oracle on one path, their metrics and
verdicts, the oracle's own guard, machining with the internal model, the butterfly pipeline."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from feedrate_helpers import _models

from workbench.feedrate.settings import LIMITS, LOOP
from workbench.path.shapes import square


def test_comparison_on_a_square_reports_every_method_with_audited_limits(spec):
    from workbench.feedrate.compare import Contest, run_comparison

    c = run_comparison(Contest(square(10.0), spec, _models(spec), scenario="air"), limits=replace(LIMITS, e_max_mm=0.12, path_jerk_m_s3=math.inf), loop=replace(LOOP, bisection_steps=3))
    assert list(c.metrics) == ["conservative", "physics", "dt", "oracle"]
    for m in c.metrics.values():
        for key in ("cycle_time_s", "max_contour_error_mm", "p99_contour_error_mm", "rms_contour_error_mm", "tolerance_violation_samples",
                    "rms_prediction_error_mm", "max_feed_mm_s", "max_axis_accel_mm_s2", "lp_solve_ms", "compute_time_s", "motion_time_s", "fallbacks",
                    "feed_total_variation_mm_s", "path_jerk_p99_m_s3"):  # fmt: skip
            assert key in m
        assert m["limits_within_1pct"] and m["audit_failures"] == 0 and m["cycle_time_s"] > 0
    assert c.metrics["conservative"]["scale"] is not None and c.metrics["conservative"]["bisection"]
    # the twin, and the oracle's (the true linear dynamics under it), predict the measured positions
    # far better than the physics model alone; the misses of every planned contour prediction are recorded.
    # Between the twin and the oracle there is no order on this short square: under last-bit changes
    # (benchmarks/results/bench_variation.txt: BLAS kernels, numpy SIMD, threads) the oracle's largest
    # RMS prediction error spans 0.0064-0.0087 mm and the twin's 0.0067-0.0075 mm, either one lower;
    # both stay below 0.06 of the physics model's 0.167 mm, held here at 0.1
    physics = max(c.metrics["physics"]["rms_prediction_error_mm"].values())
    for m in ("dt", "oracle"):
        assert max(c.metrics[m]["rms_prediction_error_mm"].values()) < 0.1 * physics, m
    for m in ("physics", "dt", "oracle"):
        assert c.runs[m].contour_miss_mm.size == c.runs[m].p.size - 30  # every window run after the first
        assert set(c.metrics[m]["predicted_minus_measured_contour_mm"]) == {"min", "p1", "p50", "p99", "max"}
    assert {a: v["n2"] for a, v in c.runs["dt"].extra["twin_lags"].items()}.keys() == {"x", "y"}
    # each window's compute: one figure per window, summing to the run's, against the window's motion
    assert "window_compute_ms" not in c.metrics["conservative"]
    for m in ("physics", "dt", "oracle"):
        r, wc = c.runs[m], c.metrics[m]["window_compute_ms"]
        assert len(r.window_compute_ms) == r.p.size // 30 and np.isclose(sum(r.window_compute_ms) / 1e3, r.compute_s)
        assert wc["window_ms"] == pytest.approx(30 * spec.ts * 1e3) and wc["median"] <= wc["p99"] <= wc["max"] == pytest.approx(max(r.window_compute_ms))
        assert wc["max_over_window"] == pytest.approx(wc["max"] / wc["window_ms"]) and wc["over_window"] == sum(w > wc["window_ms"] for w in r.window_compute_ms)
        # each window's solves add up to the run's; a window past the one-solve starts (two starts, a Newton step each) ran the sequence
        assert sum(r.window_solves) == len(r.solve_ms) and wc["max_solves"] == max(r.window_solves)
        assert all(seq for n, seq in zip(r.window_solves, r.window_sequence) if n > 4) and wc["sequence_windows"] == sum(r.window_sequence)
        assert 0.0 <= wc["sequence_share"] <= 1.0
    # the adaptive margin holds every window of DT and oracle below the tolerance less the guard
    # (the measured spread between runs that differ in their last bits), and each run has a verdict
    assert c.settings["margin_guard"] == LOOP.margin_guard > 0
    for m in ("dt", "oracle"):
        assert c.metrics[m]["e_window_mm"]["max"] <= 0.15 * (1 - LOOP.margin_guard) + 1e-12, m
    tries = c.metrics["oracle"]["oracle_tries"]
    assert tries[0]["margin_guard"] == LOOP.margin_guard and c.metrics["oracle"]["oracle_margin_guard"] == tries[-1]["margin_guard"]
    assert c.metrics["oracle"]["oracle_holds"] == (c.metrics["oracle"]["tolerance_violation_samples"] == 0) and (len(tries) == 1 or tries[-2]["max_contour_error_mm"] > 0.15)
    for m, d in c.metrics.items():
        assert d["tolerance_headroom_mm"] == pytest.approx(0.15 - d["max_contour_error_mm"])
        assert d["verdict"] == ("over" if d["tolerance_violation_samples"] else "marginal" if d["tolerance_headroom_mm"] < LOOP.margin_guard * 0.15 else "holds"), m


def test_a_verdict_is_marginal_within_the_measured_spread_of_the_tolerance():
    from workbench.feedrate.compare import verdict

    assert verdict(0.149, 0.15, 0.0165) == "marginal" and verdict(0.1336, 0.15, 0.0165) == "marginal"
    assert verdict(0.1330, 0.15, 0.0165) == "holds" and verdict(0.1501, 0.15, 0.0165) == "over"
    assert verdict(0.15, 0.15, 0.0) == "holds"  # no spread: at the tolerance is within it


def test_the_oracle_raises_its_own_guard_until_it_holds():
    """Issue 37: the oracle's rule for its own margin, never from the DT's result: held, it stops;
    over, the guard rises by the overshoot and one measured spread, at most to 0.5."""
    from workbench.feedrate.compare import oracle_next_guard

    assert oracle_next_guard(0.11, 0.149, 0.15, 0.11) is None
    assert oracle_next_guard(0.11, 0.165, 0.15, 0.11) == pytest.approx(0.11 + 0.1 + 0.11)
    assert oracle_next_guard(0.45, 0.3, 0.15, 0.11) == 0.5 and oracle_next_guard(0.5, 0.3, 0.15, 0.11) is None
    assert oracle_next_guard(0.0, 0.151, 0.15, 0.0) == pytest.approx(0.0 + 0.001 / 0.15 + 0.01)  # no spread: at least 1 %


def test_the_oracle_tries_until_it_holds_and_only_with_the_adaptive_margin():
    """raise_guard_until_held: a try over the tolerance is run again at the guard its own overshoot
    gives, until one holds or ORACLE_TRIES ran; with the fixed margin one try (a fake run whose
    largest error falls as the guard rises)."""
    from types import SimpleNamespace

    from workbench.feedrate.compare import ORACLE_TRIES, oracle_next_guard, raise_guard_until_held

    def one_try(guard):
        peak = 0.165 if guard < 0.3 else 0.14
        return SimpleNamespace(contour_mm=np.array([0.0, peak]), p=np.array([0.0, 0.5, 1.0]), completed=True, extra={}), {"x": guard}

    said = []
    orc, twins, guard, tries = raise_guard_until_held(one_try, 0.11, 0.15, adaptive=True, ts=0.002, say=said.append)
    assert [t["margin_guard"] for t in tries] == [0.11, pytest.approx(oracle_next_guard(0.11, 0.165, 0.15, 0.11))] and guard == tries[-1]["margin_guard"]
    assert twins == {"x": guard} and orc.contour_mm.max() == 0.14 and len(said) == 1
    assert len(raise_guard_until_held(one_try, 0.11, 0.15, adaptive=False, ts=0.002, say=said.append)[3]) == 1
    never = raise_guard_until_held(lambda g: one_try(0.0), 0.11, 0.15, adaptive=True, ts=0.002, say=said.append)[3]
    # one that never holds: tries until the guard's cap (0.5) or ORACLE_TRIES, each over, reported as it is
    assert 1 < len(never) <= ORACLE_TRIES and all(t["max_contour_error_mm"] > 0.15 for t in never)
    assert never[-1]["margin_guard"] == 0.5 or len(never) == ORACLE_TRIES


def test_the_margin_guard_is_checked():
    from workbench.errors import FeedrateError
    from workbench.feedrate.compare import Contest, run_comparison

    with pytest.raises(FeedrateError, match="margin_guard"):
        run_comparison(Contest(square(10.0), None, {}, scenario="air"), limits=replace(LIMITS, e_max_mm=0.12, path_jerk_m_s3=math.inf), loop=replace(LOOP, margin_guard=0.9))


def test_the_whole_comparison_runs_blas_on_one_thread(monkeypatch):
    """Every run and the twins' pre-training between them see one BLAS thread: the same results on
    any core count (a multi-threaded reduction sums in another order). The loop is replaced by a
    stand-in that records the thread count and stops the comparison. (threadpoolctl limits the
    libraries loaded when the limit is set: numpy's and scipy's BLAS are both loaded first.)"""
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info

    from workbench.feedrate import compare
    from workbench.machine import load_machine

    seen = []

    class Stop(Exception):
        pass

    class Loop:
        def __init__(self, *a, **k):
            seen.append({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})

        def run(self, *a, **k):
            raise Stop

    monkeypatch.setattr(compare, "ClosedLoop", Loop)
    spec = load_machine()
    with pytest.raises(Stop):
        compare.run_comparison(compare.Contest(square(10.0), spec, _models(spec), scenario="air"), limits=replace(LIMITS, e_max_mm=0.12, path_jerk_m_s3=math.inf))
    assert seen == [{1}]


@pytest.mark.slow
def test_butterfly_air_pipeline_writes_the_comparison_metrics(tmp_path):
    import json
    from pathlib import Path

    from workbench.pipeline import load_pipeline, run_pipeline

    repo = Path(__file__).resolve().parent.parent
    result = run_pipeline(load_pipeline(repo / "pipelines" / "butterfly_air.toml"), tmp_path / "r", cache_dir=tmp_path / "c")
    m = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]["report"]
    assert m["tolerance_mm"] == 0.15 and m["e_max_mm"] == 0.12 and m["scenario"] == "air"
    assert m["settings"]["models"] == "identified"  # the analyst's chain: Ĝ from the machine's own feed-chirp test
    for method in ("conservative", "physics", "dt"):
        d = m[method]
        for key in ("cycle_time_s", "max_contour_error_mm", "p99_contour_error_mm", "rms_contour_error_mm", "tolerance_violation_samples",
                    "rms_prediction_error_mm", "max_feed_mm_s", "max_axis_accel_mm_s2", "lp_solve_ms", "compute_time_s", "motion_time_s", "fallbacks"):  # fmt: skip
            assert key in d
        assert d["limits_within_1pct"] and d["audit_failures"] == 0
    assert m["conservative"]["tolerance_violation_samples"] == 0  # the bisection's job
    assert m["dt"]["tolerance_violation_samples"] == 0  # the must-show (air): the DT-based run meets the tolerance at every sample


def test_machining_on_a_machine_whose_tooth_passing_is_above_nyquist(tmp_path):
    """Issue 19: compliant_gantry spins 9000 rpm with 3 flutes: the tooth passing (450 Hz) shows at
    50 Hz on the 500 Hz controller. The machining comparison runs with the internal model at the
    spindle's 1x and its alias, the report says where each frequency came from, and the twin
    predicts the measured error far better than the physics model."""
    import json
    from pathlib import Path

    from workbench.pipeline import load_pipeline, run_pipeline

    repo = Path(__file__).resolve().parent.parent
    plan = load_pipeline(
        repo / "pipelines" / "butterfly_machining.toml",
        overrides=["comparison.spindle_harmonics=[1,3]", 'comparison.methods=["physics","dt"]'],
        machine=repo / "datasets" / "machines" / "compliant_gantry.toml",
    )
    result = run_pipeline(plan, tmp_path / "r", cache_dir=tmp_path / "c")
    m = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]["report"]
    assert sorted(round(f, 6) for f in m["settings"]["internal_model_hz"]) == [50.0, 150.0]
    text = (result.out_dir / "report.md").read_text()
    assert "3x spindle (450 Hz, above the Nyquist frequency: its alias)" in text and "1x spindle (150 Hz)" in text
    dt, ph = m["dt"], m["physics"]
    assert dt["audit_failures"] == 0 and max(dt["rms_prediction_error_mm"].values()) < 0.25 * min(ph["rms_prediction_error_mm"].values())


def test_machining_takes_its_internal_model_from_the_data_by_default(tmp_path):
    """Issue 19: without spindle_harmonics a machining comparison finds the cutting harmonics in the
    pre-training cycle's prediction error: on compliant_gantry the spindle's 150 Hz and the tooth
    passing's alias at 50 Hz, labelled with where they came from (a peak that is no spindle harmonic,
    such as a structural mode's ringing, is named and not used)."""
    import json
    from pathlib import Path

    from workbench.pipeline import load_pipeline, run_pipeline

    repo = Path(__file__).resolve().parent.parent
    text = (repo / "pipelines" / "butterfly_machining.toml").read_text()
    text = "\n".join(line for line in text.splitlines() if "spindle_harmonics" not in line).replace("../", (repo.as_posix() + "/"))
    f = tmp_path / "machining_data.toml"
    f.write_text(text)
    plan = load_pipeline(f, overrides=['comparison.methods=["physics","dt"]'], machine=repo / "datasets" / "machines" / "compliant_gantry.toml")
    assert plan.step("comparison").params["spindle_harmonics"] is None
    result = run_pipeline(plan, tmp_path / "r", cache_dir=tmp_path / "c")
    m = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]["report"]
    assert sorted(round(v, 6) for v in m["settings"]["internal_model_hz"]) == [50.0, 150.0]
    assert any("its alias), found in the pre-training cycle's prediction error" in s for s in m["settings"]["internal_model_sources"])
    assert m["dt"]["audit_failures"] == 0


def test_the_twins_features_reach_the_loop_and_predict_the_machining_error_better(spec):
    """Issue 37: with ``feed_harmonics`` and with ``friction_feature`` the DT's twin (pre-trained, then
    on-line) carries its features through the closed loop: its runs complete with every LP
    constraint audited, the settings say so, and its prediction of the measured positions in
    machining is better than the seed's twin's (the same runs but for those features)."""
    from workbench.feedrate.compare import Contest, run_comparison
    from workbench.report.feedrate import _twin_features
    from workbench.twin.internal_model import spindle_harmonics
    from workbench.twin.settings import TWIN

    harmonics, _ = spindle_harmonics(spec.cutting.spindle_rpm, [1, 2], spec.ts)
    omegas = [h.omega for h in harmonics]
    rms = {}
    for fh, fr in ((False, False), (True, False), (False, True)):
        c = run_comparison(Contest(square(20.0), spec, _models(spec), scenario="machining", omegas=omegas, methods=("physics", "dt")), limits=replace(LIMITS, e_max_mm=0.12, path_jerk_m_s3=math.inf), twin=replace(TWIN, feed_harmonics=fh, friction_feature=fr))  # fmt: skip
        d = c.metrics["dt"]
        assert (c.settings["feed_harmonics"], c.settings["friction_feature"]) == (fh, fr) and d["audit_failures"] == 0 and c.runs["dt"].completed
        rms[fh, fr] = max(d["rms_prediction_error_mm"].values())
        said = _twin_features(c.settings)  # the report's settings line says which are on
        assert ("feed-proportional harmonic features" in said) == fh and ("Coulomb friction feature" in said) == fr
    # measured: 7.8 µm (feed harmonics) and 8.5 µm (friction) against 10.2 µm (the variation of
    # such a figure between CPUs: about 1 µm, benchmarks/results/bench_variation.txt)
    assert rms[True, False] < rms[False, False] and rms[False, True] < rms[False, False], rms
    # without an internal model (air, or spindle_harmonics = []) the feed harmonics have no frequency: the report says so
    assert "without effect" in _twin_features({"feed_harmonics": True, "internal_model_hz": []})

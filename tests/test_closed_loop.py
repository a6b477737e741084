"""The closed loop: kinematic limits at the servo rate, the look-ahead and smoothing, an
infeasible contour limit that ends with the machine at rest, seeds, compute per window, replays."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from feedrate_helpers import TS, _models

from workbench.feedrate.lp import Limits
from workbench.feedrate.settings import LOOP
from workbench.path.shapes import Circle, line, square


def test_smoothing_removes_the_bang_bang_jerk_of_the_closed_loop(spec):
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.plant import SimulatedPlant

    out = {}
    for solver in ("samples", "spline"):
        for sm in (0.0, 3.0):
            # the sequence's trust-region LPs (the one-solve linearizations land on smoother vertices even without the cost)
            r = ClosedLoop(Circle(5.0), Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None), loop=replace(LOOP, smoothing=sm, lp=solver, linearization="sequential")).run("physics")
            jerk = np.abs(np.diff(r.x_d, 3, axis=0)).max(axis=1) / TS**3
            moving = np.flatnonzero(np.diff(r.p) > 0)
            out[solver, sm] = (np.percentile(jerk, 99), (moving[-1] - moving[0]) * TS)
    # per sample, measured: p99 axis jerk 396 -> 15 m/s³, cycle 1.12 -> 1.08 s (the accelerations switched sign every sample)
    assert out["samples", 3.0][0] < 0.1 * out["samples", 0.0][0]
    assert out["samples", 3.0][1] <= out["samples", 0.0][1]
    # on B-spline coefficients the plan cannot switch every sample even without the cost
    # (measured: 82 m/s³, 0.21 of the per-sample LP's), and the cost still lowers it (49 m/s³)
    assert out["spline", 0.0][0] < 0.25 * out["samples", 0.0][0]
    assert out["spline", 3.0][0] < out["spline", 0.0][0]


def test_lookahead_keeps_the_precompensated_commands_from_bursting(spec):
    """Without the look-ahead LPFBS pre-compensates the plan's braking tail, which then does not come:
    at the square's corners the commands catch up above the feed limit; with it they stay at the
    feed limit. Measured (commanded mm/s, encoder contour error µm, without / with): linearized at the
    previous plan's tail (``tail``), per sample 94 / 31 mm/s, 156 / 32 µm, on B-spline coefficients
    51 / 30 mm/s, 99 / 30 µm; at ``warm`` (whose guess slows down before the corners, so that its
    plans brake less late) per sample 37 / 31 mm/s, 57 / 26 µm, on B-spline coefficients 62 / 30 mm/s,
    144 / 32 µm."""
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.path.distance import PathDistance

    path = square(10.0)
    out = {}
    for lin in ("tail", "warm"):
        for solver in ("samples", "spline"):
            for la in (False, True):
                r = ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=0.12, path_jerk_mm_s3=None), loop=replace(LOOP, lookahead=la, lp=solver, linearization=lin)).run("physics")
                assert r.completed and r.p[-1] == pytest.approx(1.0)
                out[lin, solver, la] = (np.linalg.norm(np.diff(r.x_c, axis=0), axis=1).max() / TS, PathDistance(path)(r.x_enc).max())
    for lin in ("tail", "warm"):
        for solver in ("samples", "spline"):
            assert out[lin, solver, True][0] < 1.1 * 30.0
            assert out[lin, solver, False][0] > 1.1 * 30.0
    assert out["tail", "samples", False][0] > 2 * 30.0 and out["tail", "spline", False][0] > 1.5 * 30.0 and out["warm", "spline", False][0] > 1.5 * 30.0
    for key in (("tail", "samples"), ("tail", "spline"), ("warm", "spline")):
        assert out[(*key, True)][1] < 0.5 * out[(*key, False)][1]


@pytest.mark.parametrize("path", [line(20.0), Circle(5.0), square(10.0)], ids=["line", "circle", "square"])
def test_closed_loop_audits_every_lp_solution_and_holds_the_limits_at_the_servo_rate(path, spec):
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.plant import SimulatedPlant

    lim = Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None)
    r = ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=lim).run("physics", audit_every=True, max_windows=2000)
    assert r.completed and not r.fallbacks
    assert r.audit_failures == []  # every LP solution, re-checked by audit()
    assert r.p[-1] == pytest.approx(1.0)
    v = np.linalg.norm(np.diff(r.x_d, axis=0), axis=1) / TS
    acc = np.abs(np.diff(r.x_d, 2, axis=0)) / TS**2
    assert v.max() <= 30.0 * 1.01 and acc.max() <= 1000.0 * 1.01  # on the true path f(p), not the linearization


@pytest.mark.parametrize("contour_slack", [float("inf"), 0.1], ids=["soft-contour-rows", "bounded-contour-slack"])
def test_an_infeasible_contour_limit_stops_the_machine_with_a_clear_report(spec, contour_slack):
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.twin.hybrid import HybridModel

    path = square(10.0)
    models = _models(spec)
    # the twin learns the machine's errors on a physics-based cycle; 1 nm is below what it predicts even at rest
    phys = ClosedLoop(path, Servo(models), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(path_jerk_mm_s3=None)).run("physics")
    twins = {a: HybridModel(2, 30).fit(phys.x_pred[:, i], phys.x_enc[:, i]) for i, a in enumerate("xy")}
    r = ClosedLoop(path, Servo(models, twins=twins), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=1e-6, path_jerk_mm_s3=None), loop=replace(LOOP, contour_slack=contour_slack)).run("dt", max_windows=400)
    assert not r.completed and r.message.startswith("stopped at p = ") and r.message.endswith("the machine was brought to rest")
    assert "the contour limit 1e-06 mm cannot be met (predicted " in r.message
    assert len(r.contour_exceeded) >= 10 and all(e["predicted_mm"] > e["limit_mm"] for e in r.contour_exceeded)
    if np.isfinite(contour_slack):  # hard rows beyond the slack: the LP is infeasible, each fallback recorded with its reason
        assert r.fallbacks and all(f["reason"].startswith("LP infeasible") for f in r.fallbacks)
    assert r.p[-1] < 1.0 and np.ptp(r.p[-30:]) == 0
    # at rest: over the last window the command moves by less than a tenth of the encoder's resolution
    assert np.ptp(r.x_c[-30:], axis=0).max() < 0.1 * spec.encoder.resolution_mm


def test_runs_on_different_seeds_differ_as_real_runs_do(spec):
    """The closed loop's outcome depends on its run's seed (issue 17's seeds): the spindle's angle
    and the gratings' offsets are drawn from it, so two seeds give two machining runs, down to the
    DT-based plan (its twin learns from the encoders); with ``vary = False`` the seed reaches only
    the accelerometer, which the loop does not read: the same plan to the bit."""
    import copy

    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.twin.hybrid import HybridModel

    lim = Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None)
    path = Circle(5.0)
    pre = ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="machining", vary=False), limits=lim).run("physics", max_windows=400)
    twins = {a: HybridModel(2, 30).fit(pre.x_pred[:, i], pre.x_enc[:, i]) for i, a in enumerate("xy")}
    out = {}
    for vary in (True, False):
        for seed in (0, 1):
            r = ClosedLoop(path, Servo(_models(spec), twins=copy.deepcopy(twins)), plant=SimulatedPlant(spec, scenario="machining", seed=seed, vary=vary), limits=lim).run("dt", max_windows=400)
            out[vary, seed] = r
    assert not np.array_equal(out[True, 0].x_enc, out[True, 1].x_enc)
    assert not np.array_equal(out[True, 0].p, out[True, 1].p)  # the plans themselves differ (measured: even their lengths)
    np.testing.assert_array_equal(out[False, 0].p, out[False, 1].p)
    np.testing.assert_array_equal(out[False, 0].x_enc, out[False, 1].x_enc)


def test_a_smoothing_cost_that_keeps_every_plan_at_rest_is_said(spec):
    """With a path-jerk cost so high that starting and stopping within the horizon costs more than
    the travel, every plan stays at rest: the run ends (brought to rest, not completed) with a
    message that names the setting, not a limit that cannot be met."""
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.plant import SimulatedPlant

    r = ClosedLoop(line(20.0), Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=0.05), loop=replace(LOOP, smoothing=30.0)).run("physics", max_windows=400)
    assert not r.completed and r.p.max() < 1e-6
    assert "with smoothing = 30 the path-jerk cost" in r.message and "\n" not in r.message
    ok = ClosedLoop(line(20.0), Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="air"), limits=Limits.from_settings(e_max_mm=0.05)).run("physics", max_windows=400)
    assert ok.completed


def test_each_windows_compute_is_held_to_the_windows_motion():
    from workbench.feedrate.compare import _window_compute

    wc = _window_compute([1.0, 2.0, 100.0, 3.0], motion_ms=200.0, solves=[1, 1, 17, 2], sequence=[False, False, True, False])  # four windows of 50 ms
    assert wc["window_ms"] == 50.0 and wc["median"] == 2.5 and wc["max"] == 100.0 and wc["first"] == 1.0
    assert _window_compute([], motion_ms=0.0) == {}
    assert wc["max_solves"] == 17 and wc["sequence_windows"] == 1 and wc["sequence_share"] == pytest.approx(100.0 / 106.0)
    assert wc["max_over_window"] == 2.0 and wc["over_window"] == 1
    assert _window_compute([50.0], motion_ms=50.0)["over_window"] == 0  # as long as the window is in time


def test_a_recorded_run_replayed_under_its_own_commands_gives_the_same_run_and_other_commands_are_refused(spec):
    """The plant behind its interface (issue 18): the DT-based loop run on the simulated machine,
    then on the replay of that run's commands and encoders, gives the same run to the bit (the loop
    depends on the plant only through it); a loop whose commands differ (another feed limit) is
    stopped at the first sample that differs, with a message naming it; the recording is not changed."""
    import copy

    from workbench.errors import PlantError
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.plant import Plant, ReplayPlant, SimulatedPlant
    from workbench.twin.hybrid import HybridModel

    lim = Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None)
    path = Circle(5.0)
    pre = ClosedLoop(path, Servo(_models(spec)), plant=SimulatedPlant(spec, scenario="machining"), limits=lim).run("physics", max_windows=400)
    twins = {a: HybridModel(2, 30).fit(pre.x_pred[:, i], pre.x_enc[:, i]) for i, a in enumerate("xy")}
    real = ClosedLoop(path, Servo(_models(spec), twins=copy.deepcopy(twins)), plant=SimulatedPlant(spec, scenario="machining"), limits=lim).run("dt", max_windows=400)
    replay = ReplayPlant.from_run(real, ts=spec.ts)
    assert isinstance(replay, Plant) and replay.samples == real.p.size
    again = ClosedLoop(path, Servo(_models(spec), twins=copy.deepcopy(twins)), plant=replay, limits=lim).run("dt", max_windows=400)
    for k in ("p", "x_d", "x_c", "x_enc", "x_pred"):
        assert np.array_equal(getattr(again, k), getattr(real, k)), k
    assert again.completed and len(again.solve_ms) == len(real.solve_ms)
    other = ClosedLoop(path, Servo(_models(spec), twins=copy.deepcopy(twins)), plant=ReplayPlant.from_run(real, ts=spec.ts), limits=Limits(20.0, 1000.0, e_max_mm=0.05))
    with pytest.raises(PlantError, match=r"the recorded dt run: the commands differ from the recorded ones at sample \d+ \(axis [xy]: .* mm against .* mm, [+-]\S+ mm off, beyond 1e-09 mm\)"):
        other.run("dt", max_windows=400)
    with pytest.raises(PlantError, match="ts 0.001 s, but the run was recorded every 0.002 s"):
        ReplayPlant.from_run(real, ts=0.001)
    assert ReplayPlant.from_run(real).ts == spec.ts  # the run's own


def test_a_replay_keeps_its_recording_and_refuses_batches_it_cannot_answer():
    from workbench.errors import PlantError
    from workbench.feedrate.plant import ReplayPlant

    cmd, enc = {"x": np.array([0.0, 0.1, 0.2]), "y": np.zeros(3)}, {"x": np.array([0.0, 0.05, 0.15]), "y": np.zeros(3)}
    plant = ReplayPlant(cmd, enc, ts=0.002)
    cmd["x"][1], enc["x"][1] = 9.0, 9.0  # the caller's arrays change: the replay does not
    out = plant.step({"x": np.array([0.0, 0.1]), "y": np.zeros(2)})
    assert out["x"].tolist() == [0.0, 0.05]
    out["x"][0] = 7.0  # nor when what it returned is written to
    plant.reset({"x": 0.0, "y": 0.0})  # from the first sample again
    assert plant.step({"x": np.array([0.0, 0.1, 0.2]), "y": np.zeros(3)})["x"].tolist() == [0.0, 0.05, 0.15]
    plant.reset({"x": 0.0, "y": 0.0})
    with pytest.raises(PlantError, match=r"at sample 1 \(axis x: nan mm against 0.1 mm"):  # NaN commands differ
        plant.step({"x": np.array([0.0, np.nan]), "y": np.zeros(2)})
    with pytest.raises(PlantError, match=r"at sample 0 \(axis x: 1e-06 mm against 0 mm, \+1e-06 mm off, beyond 1e-09 mm\)"):
        plant.step({"x": np.array([1e-6]), "y": np.zeros(1)})
    with pytest.raises(PlantError, match=r"axis y: expected a 1-D batch of 2 commands \(as axis x\), found shape \(3,\)"):
        plant.step({"x": np.zeros(2), "y": np.zeros(3)})
    with pytest.raises(PlantError, match=r"axis x: expected a 1-D batch of 3 commands \(as axis x\), found shape \(3, 1\)"):
        plant.step({"x": np.zeros((3, 1)), "y": np.zeros(3)})
    with pytest.raises(PlantError, match="commands for axes"):
        plant.step({"x": np.zeros(1)})
    plant.step({"x": np.array([0.0, 0.1]), "y": np.zeros(2)})
    with pytest.raises(PlantError, match=r"it has 3 samples \(0 to 2\); the loop asked for samples 2 to 3"):
        plant.step({"x": np.zeros(2), "y": np.zeros(2)})
    # recordings and settings it cannot replay with
    with pytest.raises(PlantError, match="axis y encoder positions: non-finite sample at 1"):
        ReplayPlant({"x": [0.0, 0.1], "y": [0.0, 0.0]}, {"x": [0.0, 0.05], "y": [0.0, np.nan]}, ts=0.002)
    with pytest.raises(PlantError, match="expected the same axes"):
        ReplayPlant({"x": [0.0]}, {"y": [0.0]}, ts=0.002)
    with pytest.raises(PlantError, match="no axes"):
        ReplayPlant({}, {}, ts=0.002)
    with pytest.raises(PlantError, match=r"axis x encoder positions: expected a 1-D array of 2 samples, found shape \(3,\)"):
        ReplayPlant({"x": [0.0, 0.1]}, {"x": [0.0, 0.05, 0.1]}, ts=0.002)
    for bad in (None, "0.002", 0.0, -1.0, np.nan):
        with pytest.raises(PlantError, match="ts: expected a positive sample period"):
            ReplayPlant({"x": [0.0]}, {"x": [0.0]}, ts=bad)
    for bad in (-1e-9, np.nan, "0"):
        with pytest.raises(PlantError, match="atol_mm: expected a tolerance >= 0 mm"):
            ReplayPlant({"x": [0.0]}, {"x": [0.0]}, ts=0.002, atol_mm=bad)

"""Servo-trace analysis (issue 36): tracking error, lag, contour error and feed of recorded
command/actual positions, against known truth (synthetic traces through a known first-order lag)
and on the SMART-lab CNC traces (properties, not copied numbers)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import cont2discrete, lsim

from workbench.errors import IdentificationError, LogDataError
from workbench.identify.servo_trace import (
    ServoSettings,
    contour_error,
    feed_comparison,
    first_order_foh,
    position_quantum_mm,
    servo_metrics,
    servo_trace_figure,
    servo_trace_plot,
    significant_figures,
    simulate_first_order,
    summary_row,
    trace_breaks,
    trace_summary,
)

CNC = Path(__file__).resolve().parents[1] / "datasets" / "real" / "cnc"
PERIOD_S = 0.1  # the SMART-lab traces: one row every 100 ms


def round_sig(x, digits=3):
    """Round to ``digits`` significant figures, as the SMART-lab CSV files are (``1.98E+02``)."""
    x = np.asarray(x, dtype=float)
    with np.errstate(divide="ignore"):
        e = np.floor(np.log10(np.abs(x)))
    q = np.where(x != 0, 10.0 ** (e - (digits - 1)), 1.0)
    return np.round(x / q) * q


def s_path(t_s, *, feed_mm_s=6.0, radius_mm=10.0, x0_mm=40.0, y0_mm=60.0, t_start_s=2.0):
    """An "S" of two semicircles (radius ``radius_mm``) at constant ``feed_mm_s``, at rest before
    ``t_start_s`` and after its end. Returns x, y (N,) mm."""
    th = np.clip(feed_mm_s * (np.asarray(t_s) - t_start_s), 0, 2 * np.pi * radius_mm) / radius_mm
    first = th <= np.pi
    x = np.where(first, x0_mm + radius_mm - radius_mm * np.cos(th), x0_mm + 3 * radius_mm - radius_mm * np.cos(th - np.pi))
    y = np.where(first, y0_mm + radius_mm * np.sin(th), y0_mm - radius_mm * np.sin(th - np.pi))
    return x, y


def lagged_trace(tau_s, *, seed=0, duration_s=30.0, noise_mm=0.002, rounded=True, **path):
    """A trace at PERIOD_S: the S commanded, the actual its continuous response through
    1/(tau s + 1) (scipy's lsim on a 1 ms grid, independent of the module's discretization),
    seeded white noise added, both rounded to 3 significant figures."""
    rng = np.random.default_rng(seed)
    dt = 1e-3
    tf = np.arange(0.0, duration_s, dt)
    xf, yf = s_path(tf, **path)
    step = int(round(PERIOD_S / dt))
    t = tf[::step]
    cmd, act = {}, {}
    for ax, u in (("x", xf), ("y", yf)):
        _, y, _ = lsim(([1.0], [tau_s, 1.0]), u - u[0], tf)
        cmd[ax] = u[::step]
        act[ax] = y[::step] + u[0] + noise_mm * rng.standard_normal(len(t))
    if rounded:
        cmd = {k: round_sig(v) for k, v in cmd.items()}
        act = {k: round_sig(v) for k, v in act.items()}
    return t, cmd, act


# ---------------------------------------------------------------- the first-order lag


def test_foh_discretization_matches_scipy():
    for tau in (0.003, 0.02, 0.5):
        b, a = first_order_foh(tau, PERIOD_S)
        num, den, _ = cont2discrete(([1.0], [tau, 1.0]), PERIOD_S, method="foh")
        np.testing.assert_allclose(b, np.ravel(num)[-2:] if np.ravel(num).size > 2 else np.ravel(num), atol=1e-12)
        np.testing.assert_allclose(a, np.ravel(den), atol=1e-12)


def test_first_order_follows_a_ramp_with_a_lag_of_exactly_tau():
    t = np.arange(200) * PERIOD_S
    for tau in (0.0, 0.008, 0.05, 0.3):
        y = simulate_first_order(5.0 * t, tau, PERIOD_S)
        lag_s = (5.0 * t[-1] - y[-1]) / 5.0
        assert lag_s == pytest.approx(tau, abs=1e-9)
    with pytest.raises(IdentificationError, match="tau_s"):
        first_order_foh(-0.01, PERIOD_S)


@pytest.mark.parametrize("tau_s", [0.005, 0.02, 0.05])
def test_known_lag_recovered_without_rounding(tau_s):
    # tau a fraction of the 100 ms period; 2 um noise: both estimates within 2 % + 0.3 ms
    t, cmd, act = lagged_trace(tau_s, rounded=False, seed=1)
    for ax, s in servo_metrics(t, cmd, act).items():
        assert abs(s.lag_s.first_order - tau_s) < 0.02 * tau_s + 3e-4, (ax, s.lag_s)
        assert abs(s.lag_s.xcorr - tau_s) < 0.02 * tau_s + 3e-4, (ax, s.lag_s)
        assert s.first_order_rms_mm < 0.01  # the noise (2 um) and the S's curvature between samples
        assert s.position_quantum_mm == 0


@pytest.mark.parametrize("tau_s", [0.005, 0.02, 0.05])
def test_known_lag_recovered_from_3_significant_figures(tau_s):
    # positions 40-80 mm rounded to 3 s.f.: a 0.1 mm step, 10 to 30 times the lag at 6 mm/s
    # (0.03-0.3 mm); both estimates within 15 % (+ 1 ms) over three seeds
    for seed in range(3):
        t, cmd, act = lagged_trace(tau_s, seed=seed)
        for ax, s in servo_metrics(t, cmd, act).items():
            assert s.position_quantum_mm == pytest.approx(0.1)
            assert abs(s.lag_s.first_order - tau_s) < 0.15 * tau_s + 1e-3, (ax, seed, s.lag_s)
            assert abs(s.lag_s.xcorr - tau_s) < 0.15 * tau_s + 1e-3, (ax, seed, s.lag_s)
            assert s.tracking_max_mm < 6.0 * tau_s + 0.1 + 1e-9  # speed * tau + one rounding step


def test_coarse_rounding_still_gives_a_plausible_lag():
    # X about 150 mm: rounded to 1 mm, 50 times the lag (0.02 s * 6 mm/s = 0.12 mm); the
    # estimates scatter (documented) but stay within [0, one period]
    t, cmd, act = lagged_trace(0.02, x0_mm=150.0, y0_mm=150.0)
    for s in servo_metrics(t, cmd, act).values():
        assert s.position_quantum_mm == 1.0
        assert 0 <= s.lag_s.first_order <= PERIOD_S
        assert 0 <= s.lag_s.xcorr <= PERIOD_S
        assert s.tracking_max_mm <= 1.0


def test_still_axis_has_no_lag():
    t, cmd, act = lagged_trace(0.02)
    cmd["z"] = np.full(len(t), 27.5)
    act["z"] = cmd["z"].copy()
    s = servo_metrics(t, cmd, act)["z"]
    assert s.n_moving == 0 and np.isnan(s.lag_s.xcorr) and np.isnan(s.lag_s.first_order)
    assert s.tracking_max_mm == 0


# ---------------------------------------------------------------- breaks (stitched records)


def test_stitched_blocks_are_found_and_do_not_spoil_the_lag():
    t, cmd, act = lagged_trace(0.02, duration_s=40.0, seed=2)
    n = len(t)
    rows = np.concatenate([np.arange(i, min(i + 10, n)) for i in range(0, n, 20)])  # every other 1-s block
    tb = np.arange(len(rows)) * PERIOD_S
    cb = {k: v[rows] for k, v in cmd.items()}
    ab = {k: v[rows] for k, v in act.items()}
    br = trace_breaks(np.column_stack([cb["x"], cb["y"]]))
    jumps = np.flatnonzero(np.diff(rows) > 1)
    step = np.hypot(np.diff(cb["x"]), np.diff(cb["y"]))
    assert set(br) <= set(jumps)  # no break inside a block
    assert set(jumps[step[jumps] > 3.0]) <= set(br)  # every jump of 3 mm or more found (5 feed-steps)
    for s in servo_metrics(tb, cb, ab).values():
        assert abs(s.lag_s.first_order - 0.02) < 0.15 * 0.02 + 1e-3
    fc = feed_comparison(tb, np.column_stack([cb["x"], cb["y"]]), np.full(len(tb), 6.0))
    assert fc.n_breaks == len(br)
    assert np.nanmax(fc.speed_mm_s) < 8.0  # no speed across a break


# ---------------------------------------------------------------- contour error


def test_contour_error_of_an_offset_circle_is_the_offset():
    t = np.arange(400) * PERIOD_S
    th = 2 * np.pi * t / t[-1]
    r_mm, off_mm = 20.0, 0.3
    cmd = np.column_stack([100 + r_mm * np.cos(th), 50 + r_mm * np.sin(th)])
    act = np.column_stack([100 + (r_mm + off_mm) * np.cos(th), 50 + (r_mm + off_mm) * np.sin(th)])
    ce = contour_error(t, cmd, act)
    np.testing.assert_allclose(ce.error_mm, off_mm, atol=1e-9)  # the nearest point is the vertex itself
    assert ce.rms_mm == pytest.approx(off_mm) and ce.max_mm == pytest.approx(off_mm) and ce.p99_mm == pytest.approx(off_mm)


def test_contour_error_ignores_the_lag_along_the_path_and_the_other_pass():
    # out along y = 0 and back along y = 0.5 (two passes 0.5 mm apart, like the S's Up and Down);
    # the actual trails by 2 samples along the path and sits 0.2 mm to the left of it
    n = 200
    t = np.arange(2 * n) * PERIOD_S
    x_out = np.linspace(0, 60, n)
    cmd = np.column_stack([np.concatenate([x_out, x_out[::-1]]), np.concatenate([np.zeros(n), np.full(n, 0.5)])])
    lagged = np.vstack([cmd[:1], cmd[:1], cmd[:-2]])
    normal = np.where(np.arange(2 * n)[:, None] < n, [0.0, 0.2], [0.0, -0.2])  # left of travel
    act = lagged + normal
    ce = contour_error(t, cmd, act)
    inner = np.r_[5 : n - 5, n + 5 : 2 * n - 5]  # away from the turn
    np.testing.assert_allclose(ce.error_mm[inner], 0.2, atol=1e-9)  # the whole-path nearest would give 0.3 on the return
    track = np.hypot(*(cmd - act)[inner].T)
    assert track.min() > 0.2  # the tracking error counts the lag along the path, the contour error does not


# ---------------------------------------------------------------- feed


def test_feed_comparison_of_a_known_run():
    # 2 s rest (programmed 0), a 3 mm/s plunge in Z only, then the S in XY at 6 mm/s, then rest
    t = np.arange(400) * PERIOD_S
    z = np.where(t < 2, 40.0, np.maximum(40.0 - 3.0 * (t - 2.0), 28.0))  # plunge 2 s .. 6 s
    x, y = s_path(t, t_start_s=7.0)
    t_end_s = 7.0 + 2 * np.pi * 10 / 6.0
    feed = np.where(t < 2, 0.0, np.where(t < 6.5, 3.0, 6.0))
    fc = feed_comparison(t, np.column_stack([x, y]), feed, actual_z_mm=z)
    seg = {g.programmed_mm_s: g for g in fc.segments}
    assert seg[0.0].n_xy == 0 and np.isnan(seg[0.0].ratio)
    assert seg[3.0].n_xy == 0 and seg[3.0].n_z_only >= 30  # the plunge is Z-only: no XY feed to compare
    s6 = seg[6.0]
    assert s6.ratio == pytest.approx(1.0, abs=0.01) and s6.ratio_mean == pytest.approx(1.0, abs=0.03)
    assert s6.n_xy == pytest.approx((t_end_s - 7.0) / PERIOD_S, abs=6)
    assert fc.ratio_median == pytest.approx(1.0, abs=0.01)
    assert fc.speed_quantum_mm_s == 0 and fc.three_d
    # rounded to 3 s.f. at 150 mm the speed comes in 5 mm/s steps; the note says so
    fr = feed_comparison(t, round_sig(np.column_stack([x + 110, y + 90])), feed)
    assert fr.speed_quantum_mm_s == pytest.approx(5.0) and "5 mm/s" in fr.notes[0]


# ---------------------------------------------------------------- helpers and bad input


def test_significant_figures_and_quantum():
    assert significant_figures(np.array([198.0, 72.4, 0.595, -6.25])) == 3
    assert significant_figures(np.array([np.pi])) is None
    np.testing.assert_allclose(position_quantum_mm(np.array([198.0, 72.4, 0.595])), [1.0, 0.1, 0.001])


def test_bad_traces_are_refused_with_the_row():
    t, cmd, act = lagged_trace(0.02, duration_s=5.0)
    t_bad = t.copy()
    t_bad[10] = t_bad[9]
    with pytest.raises(LogDataError, match="rows 9 and 10"):
        servo_metrics(t_bad, cmd, act)
    t_gap = t.copy()
    t_gap[20:] += 0.05
    with pytest.raises(LogDataError, match="uniform period"):
        servo_metrics(t_gap, cmd, act)
    act_nan = dict(act, x=act["x"].copy())
    act_nan["x"][7] = np.nan
    with pytest.raises(LogDataError, match="row 7"):
        servo_metrics(t, cmd, act_nan)
    with pytest.raises(LogDataError, match="not both"):
        servo_metrics(t, cmd, {"x": act["x"]})
    with pytest.raises(LogDataError, match="shape"):
        contour_error(t, np.column_stack([cmd["x"], cmd["y"]])[:-1], np.column_stack([act["x"], act["y"]]))
    still = np.full((len(t), 2), 50.0)
    with pytest.raises(IdentificationError, match="never moves"):
        contour_error(t, still, still)
    with pytest.raises(IdentificationError, match="feed_half_window"):
        feed_comparison(t, still, np.zeros(len(t)), settings=ServoSettings(feed_half_window=0))


# ---------------------------------------------------------------- the real traces


@pytest.fixture(scope="module")
def real():
    """Both SMART-lab traces, read with pandas: (name, frame, t_s, command, actual) per file."""
    pd = pytest.importorskip("pandas")
    out = []
    for name in ("experiment_01", "experiment_11"):
        d = pd.read_csv(CNC / f"{name}.csv")
        t = PERIOD_S * np.arange(len(d))
        cmd = {a.lower(): d[f"{a}1_CommandPosition"].to_numpy(float) for a in "XYZ"}
        act = {a.lower(): d[f"{a}1_ActualPosition"].to_numpy(float) for a in "XYZ"}
        out.append((name, d, t, cmd, act))
    return out


def test_real_programmed_feed_is_in_mm_per_s(real):
    import pandas as pd

    train = pd.read_csv(CNC / "train.csv")
    for name, d, _, _, _ in real:
        feed = d["M1_CURRENT_FEEDRATE"].to_numpy(float)
        v_cmd = np.sqrt(sum(d[f"{a}1_CommandVelocity"].to_numpy(float) ** 2 for a in "XYZ"))  # logged in mm/s
        for f in np.unique(feed):
            moving = (feed == f) & (v_cmd > 0.5)
            # the commanded 3-D speed equals the column while moving: mm/s (mm/min would be 60 times less)
            assert np.median(v_cmd[moving]) == pytest.approx(f, rel=0.01), (name, f)
        cutting = float(pd.Series(feed[d["Machining_Process"].str.startswith("Layer")]).mode()[0])
        number = int(name.split("_")[1])
        assert train.loc[train["No"] == number, "feedrate"].item() == cutting  # train.csv's feed, mm/s


def test_real_traces_give_plausible_numbers(real):
    for name, d, t, cmd, act in real:
        s = trace_summary(t, cmd, act, programmed_feed_mm_s=d["M1_CURRENT_FEEDRATE"].to_numpy(float))
        json.dumps(s, allow_nan=False)  # plain JSON
        row = summary_row(s)
        assert all(v is None or isinstance(v, (int, float)) for v in row.values())
        for ax, a in s["axes"].items():
            lo, hi = a["range_mm"]
            q = a["position_quantum_mm"]
            assert q == 1.0  # 3 s.f. on positions of 100 mm and more
            assert 0 < a["tracking_rms_mm"] <= a["tracking_max_mm"] <= min(hi - lo, 2 * q)  # agree to the rounding
            for lag in (a["lag_xcorr_s"], a["lag_first_order_tau_s"]):
                assert -0.1 * PERIOD_S <= lag <= 3 * PERIOD_S, (name, ax, lag)  # 0 to a few periods
            assert 0 < a["first_order_rms_mm"] <= a["tracking_max_mm"]
        c = s["contour"]
        assert 0 < c["rms_mm"] <= c["p99_mm"] <= c["max_mm"] <= np.sqrt(2) * 2.0
        f = s["feed"]
        assert f["three_d"] and 0.9 < f["ratio_mean"] < 1.1, (name, f["ratio_mean"])
        cutting = [g for g in f["segments"] if g["programmed_mm_s"] < 10 and g["n_xy"] >= 100]
        assert cutting and all(0.8 < g["ratio_mean"] < 1.3 for g in cutting), name


def test_real_breaks(real):
    (_, _, _, c1, _), (_, _, _, c11, _) = real
    assert len(trace_breaks(np.column_stack(list(c1.values())))) == 0  # experiment_01 is one record
    br = trace_breaks(np.column_stack(list(c11.values())))  # experiment_11 is stitched from ~1 s blocks
    assert len(br) > 100 and np.median(np.diff(br)) == 10


def test_figure(real, tmp_path):
    name, _, t, cmd, act = real[0]
    fig = servo_trace_plot(t, cmd, act, title=name)
    assert len(fig.axes) == 3  # the path, its colour bar, the tracking error
    import matplotlib.pyplot as plt

    plt.close(fig)
    n = 300  # the first 30 s are enough to draw
    out = servo_trace_figure(tmp_path / "servo.png", t[:n], {k: v[:n] for k, v in cmd.items()}, {k: v[:n] for k, v in act.items()}, settings=replace(ServoSettings(), contour_window_s=0.3))
    assert out.stat().st_size > 10_000

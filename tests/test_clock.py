"""Accelerometer clock alignment against the simulation's truth, and resampling to the controller grid."""

import dataclasses

import numpy as np
import pytest

from workbench.errors import ClockAlignmentError
from workbench.ingest import from_simulated, read_run
from workbench.catalog import DATASETS_DIR
from workbench.ingest.clock import ClockEstimate, estimate_clock, resample_accel
from workbench.machine import Parts, frf_test_run, parse_machine, simulate_run

# the bar: within 0.2 ms and 5 ppm of the truth on the reference machine's logs
OFFSET_TOL_S, DRIFT_TOL_PPM = 0.2e-3, 5.0


@pytest.mark.parametrize("name", ["frf_x", "frf_y", "butterfly_air", "butterfly_machining"])
def test_reference_logs_within_tolerance(name):
    run = read_run(DATASETS_DIR / f"{name}.mcap")
    truth_offset = float(run.meta.extra["truth_clock_offset_s"])
    truth_drift = float(run.meta.extra["truth_clock_drift_ppm"])
    c = estimate_clock(run)
    assert abs(c.offset_s - truth_offset) < OFFSET_TOL_S
    assert abs(c.drift_ppm - truth_drift) < DRIFT_TOL_PPM
    if name.startswith("frf"):  # 60 s of broadband motion: much better than the bar (measured 3-6 us, 0.16-0.25 ppm)
        assert abs(c.offset_s - truth_offset) < 20e-6 and abs(c.drift_ppm - truth_drift) < 1.0
        assert c.method == "sampled"
    if name == "butterfly_machining":  # the spindle harmonics are notched out of both signals
        assert c.notch_hz == pytest.approx((7000 / 60, 2 * 7000 / 60))
        # issue 38's bar, 0.1 ms (measured -12.6 us; before the fix, -253.7 ms: three periods of the
        # 12 Hz mode, from the filters' edge transients of the spindle's 22 m/s² vibration)
        assert abs(c.offset_s - truth_offset) < 0.1e-3


def test_coarse_offset_chooses_among_the_modes_periodic_peaks_by_the_fit():
    """On the v2 machining butterfly the 12 Hz mode makes the correlation nearly periodic; with
    every peak a candidate (not only those at half the tallest), the fit still picks the truth."""
    from workbench.ingest import clock

    run = read_run(DATASETS_DIR / "butterfly_machining.mcap")
    truth = float(run.meta.extra["truth_clock_offset_s"])
    t_dev, acc, period = clock._uniform(run, "")
    enc = {a: v[1:-1] for a, v in clock.encoder_acceleration(run).items()}
    sig = clock._Signals(run.t_s[1:-1], enc, t_dev, acc, 1 / run.ts, 1 / period, clock.spindle_harmonics_hz(run, 0.25 / run.ts))
    import unittest.mock

    with unittest.mock.patch.object(clock, "COARSE_PEAK_FRACTION", -np.inf):
        peaks = sig.correlation_peaks((1.0, 20.0), None, "")
        assert len(peaks) == clock.COARSE_CANDIDATES
        periods = sorted(round((p - truth) * 12.0) for p in peaks)  # in periods of the 12 Hz mode
        assert len(set(periods)) >= 5  # the mode's peaks, some periods either side
        assert abs(sig.coarse_offset((1.0, 20.0), None, "") - truth) < 2e-3


def test_fixed_drift_estimates_the_offset_only():
    run = read_run(DATASETS_DIR / "butterfly_air.mcap")
    c = estimate_clock(run, drift_ppm=20.0)
    assert c.drift_fixed and c.drift_ppm == 20.0 and c.drift_std_ppm == 0.0
    assert abs(c.offset_s - 0.0037) < 40e-6


def machine_with_clock(offset_s, drift_ppm):
    import tomllib

    from workbench.machine.spec import REFERENCE_MACHINE

    raw = tomllib.loads(REFERENCE_MACHINE.read_text())
    raw["accelerometer"]["clock_offset_s"] = offset_s
    raw["accelerometer"]["clock_drift_ppm"] = drift_ppm
    return parse_machine(raw, label="clock-test")


@pytest.mark.parametrize("offset_s, drift_ppm", [(0.25, -80.0), (-0.0123, 150.0), (1.5, 0.0)])
def test_other_clocks_recovered(spec, offset_s, drift_ppm):
    """Large offsets (coarse search over the whole overlap) and drifts of either sign."""
    m = machine_with_clock(offset_s, drift_ppm)
    _, sim = frf_test_run(m, "x", seed=4, duration_s=30.0)
    run = from_simulated(sim)
    c = estimate_clock(run)
    assert abs(c.offset_s - offset_s) < 50e-6
    assert abs(c.drift_ppm - drift_ppm) < 2.0


def test_noise_free_estimate_is_tight(spec):
    """Without sensor noise the estimate is limited only by what the two sensors see differently."""
    for axis in "xy":
        _, sim = frf_test_run(spec, axis, seed=0, duration_s=30.0, parts=Parts().without("accel_noise", "quantization"))
        c = estimate_clock(from_simulated(sim))
        assert abs(c.offset_s - 0.0037) < 5e-6 and abs(c.drift_ppm - 20.0) < 0.5  # measured 1.0-1.6 us, 0.10-0.33 ppm


def test_errors(spec):
    _, sim = frf_test_run(spec, "x", seed=0, duration_s=5.0)
    run = from_simulated(sim)
    no_accel = dataclasses.replace(run, accel_t_dev_s=None, accel_m_s2={})
    with pytest.raises(ClockAlignmentError, match="no accelerometer stream to align"):
        estimate_clock(no_accel)
    still = from_simulated(simulate_run(spec, {"x": np.zeros(5000), "y": np.zeros(5000)}, seed=1))
    with pytest.raises(ClockAlignmentError, match="too little motion|no motion"):
        estimate_clock(still)
    with pytest.raises(ClockAlignmentError, match=r"band_hz \(1.0, 400.0\): expected 0 < low < high < 250 Hz"):
        estimate_clock(run, band_hz=(1.0, 400.0))


def second_difference(y, ts):
    out = np.full(y.size, np.nan)
    out[1:-1] = (y[2:] - 2 * y[1:-1] + y[:-2]) / ts**2 * 1e-3
    return out


def test_resampled_accelerometer_is_what_the_encoders_see(spec):
    """With the true clock, the drifting accelerometer resampled by the 'encoder' method equals the
    second difference of the true positions at the control instants (known truth of the simulation).
    Friction is off: the machine file applies it per control period, as a position error with kinks
    at the control instants, whose impulsive acceleration a 2 kHz accelerometer cannot resolve."""
    parts = Parts().without("accel_noise", "accel_bias", "friction")
    truth = ClockEstimate(0.0037, 20.0, 0, 0, 0, (1, 100), {}, (), 0)
    for axis in "xy":
        _, sim = frf_test_run(spec, axis, seed=0, duration_s=60.0, parts=parts)
        r = resample_accel(from_simulated(sim), truth)
        assert r.method == "encoder" and r.start < 20 and r.stop > sim.t_s.size - 20
        e = second_difference(sim.position_mm[axis], spec.ts)[r.start : r.stop]
        f_hz = 2.0 * 100.0 ** (sim.t_s[r.start : r.stop] / 60.0)  # the chirp's frequency
        for (lo, hi), tol in (((2, 20), 1e-3), ((20, 100), 5e-3), ((100, 200), 2e-2)):  # measured 5e-5..2e-3, 2e-4..2e-3, 5e-3..9e-3
            m = (f_hz >= lo) & (f_hz < hi)
            rel = np.sqrt(np.mean((r.accel_m_s2[axis][m] - e[m]) ** 2) / np.mean(e[m] ** 2))
            assert rel < tol, (axis, lo, hi, rel)


def test_antialias_resampling_of_a_pure_tone():
    """The 'antialias' method: a 150 Hz tone sampled at 2 kHz on a drifting clock comes back on the
    500 Hz grid to 1e-4, and a 400 Hz tone (above the controller's Nyquist frequency) is removed."""
    from workbench.ingest import RunMeta
    from workbench.ingest.schema import RunLog

    n = 5000
    t = np.arange(n) * 0.002
    clock = ClockEstimate(0.0051, -35.0, 0, 0, 0, (1, 100), {}, (), 0)
    t_dev = np.arange(4 * n + 40) * 0.0005
    t_ctrl_of_dev = clock.controller_time(t_dev)
    zeros = {a: np.zeros(n) for a in "xy"}
    for f_hz, expect in ((150.0, 1.0), (400.0, 0.0)):
        run = RunLog(
            meta=RunMeta(ts=0.002, scenario="air"), t_s=t, command_mm=zeros, encoder_mm=zeros,
            accel_t_dev_s=t_dev, accel_m_s2={"x": np.sin(2 * np.pi * f_hz * t_ctrl_of_dev), "y": np.zeros(t_dev.size)},
        )
        r = resample_accel(run, clock, method="antialias")
        want = expect * np.sin(2 * np.pi * f_hz * r.t_s)
        assert np.sqrt(np.mean((r.accel_m_s2["x"] - want) ** 2)) < 1e-4 * np.sqrt(0.5) + (2e-4 if expect == 0 else 0)
        assert r.cutoff_hz == pytest.approx(215.0)


def test_a_long_run_of_one_program_repeated_finds_its_clock(spec):
    """Found by benchmarks/bench_viz.py: an hour of one 60 s test run again and again correlates as
    well at a repetition's lag, and over the whole run the drift smears the lag-0 peak: the coarse
    offset came out 840 s off and the estimate failed (ValueError). A long run's offset now comes
    from its first 600 s, records of the same span. Here 12 minutes (past the 600 s of a long run)
    with a clock drifting 150 ppm (108 ms over the run, an hour's smear at 20 ppm and more)."""
    from workbench.machine import frf_test_command

    m = machine_with_clock(0.0037, 150.0)
    test = frf_test_command(m, "x")
    n = int(round(720.0 / m.ts))
    x = np.tile(test.x_c, 12)[:n]
    sim = simulate_run(m, {"x": x, "y": -0.5 * x}, seed=0, batch_size=30_000)
    c = estimate_clock(from_simulated(sim, desired_mm={"x": x, "y": -0.5 * x}, test="repeated"))
    assert abs(c.offset_s - 0.0037) < 20e-6 and abs(c.drift_ppm - 150.0) < 0.05

"""Sensors and disturbances of the simulated machine against the machine file's numbers."""

import numpy as np
import pytest
import scipy.signal

from workbench.machine import Parts, SimulatedMachine, frf_test_command, simulate_run

from reference_sim import ReferenceAxis, axis_model

SENSORS_ONLY = Parts(mode=False, lag=False, friction=False, cutting=False, quantization=False)  # noise, bias, clock on


def eq16(spec, axis, u):
    ax = spec.axes[axis]
    return scipy.signal.lfilter(np.r_[np.zeros(len(ax.nominal_den) - len(ax.nominal_num)), ax.nominal_num], ax.nominal_den, u)


def undo_clock(spec, t_dev):
    acc = spec.accelerometer
    return (t_dev - acc.clock_offset_s) / (1 + acc.clock_drift_ppm * 1e-6)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_accelerometer_is_second_difference_of_true_position(spec, axis):
    """Nominal machine, sensors as specified. Once the clock error is undone (offset 3.7 ms, drift
    20 ppm from the file), accelerometer - bias equals the second difference of the encoder-free
    position (independent expm simulation) at the device's instants, step h: the residual is the
    specified noise (RMS 0.02 m/s^2 within 5 %, mean within 4 sigma/sqrt(n))."""
    acc = spec.accelerometer
    u = frf_test_command(spec, axis, duration_s=3.0).x_c
    run = simulate_run(spec, {"x": u, "y": u}, parts=SENSORS_ONLY, initial_command_mm={}, seed=2)
    t = undo_clock(spec, run.accel_t_dev_s)
    h = 1 / (acc.sample_rate_hz * (1 + acc.clock_drift_ppm * 1e-6))
    ref = ReferenceAxis(axis_model(spec.axes[axis], spec.ts, mode=False, lag=False), spec.ts, u)
    d2_m_s2 = (ref.position(t + h) - 2 * ref.position(t) + ref.position(t - h)) / h**2 * 1e-3
    resid = run.accel_m_s2[axis] - acc.bias_m_s2 - d2_m_s2
    sigma = acc.noise_rms_m_s2
    assert abs(resid.mean()) < 4 * sigma / np.sqrt(resid.size)
    assert resid.std() == pytest.approx(sigma, rel=0.05)
    assert np.sqrt(np.mean(d2_m_s2**2)) > 100 * sigma  # the comparison is not trivially small

    # The check is sensitive to the clock: a 0.1 ms error in the offset shows far above the noise.
    ref_t = ref.position(t + 1e-4)
    d2_shift = (ref.position(t + 1e-4 + h) - 2 * ref_t + ref.position(t + 1e-4 - h)) / h**2 * 1e-3
    assert np.std(run.accel_m_s2[axis] - acc.bias_m_s2 - d2_shift) > 5 * sigma


def test_accelerometer_time_stamps_show_offset_and_drift(spec):
    acc = spec.accelerometer
    run = simulate_run(spec, {"x": np.zeros(5000), "y": np.zeros(5000)}, parts=SENSORS_ONLY, initial_command_mm={})
    # device stamps: a uniform grid of the device's own period
    np.testing.assert_allclose(np.diff(run.accel_t_dev_s), 1 / acc.sample_rate_hz, rtol=1e-9)
    # against controller time: t_dev = offset + (1 + drift) t
    slope, intercept = np.polyfit(run.accel_t_s, run.accel_t_dev_s, 1)
    assert (slope - 1) * 1e6 == pytest.approx(acc.clock_drift_ppm, abs=1e-3)
    assert intercept == pytest.approx(acc.clock_offset_s, abs=1e-9)
    assert run.accel_t_s[0] >= 1 / acc.sample_rate_hz  # the first kernel starts at t >= 0
    # with the clock error off, stamps are controller time on the device grid
    ideal = simulate_run(spec, {"x": np.zeros(500), "y": np.zeros(500)}, parts=Parts.nominal_only())
    np.testing.assert_array_equal(ideal.accel_t_dev_s, ideal.accel_t_s)
    assert ideal.accel_t_s[0] == pytest.approx(1 / acc.sample_rate_hz)


def test_accelerometer_bias_and_noise_at_rest(spec):
    acc = spec.accelerometer
    run = simulate_run(spec, {"x": np.zeros(15000), "y": np.zeros(15000)}, parts=SENSORS_ONLY, seed=11)
    for a in ("x", "y"):
        n = run.accel_m_s2[a].size
        assert run.accel_m_s2[a].mean() == pytest.approx(acc.bias_m_s2, abs=4 * acc.noise_rms_m_s2 / np.sqrt(n))
        assert run.accel_m_s2[a].std() == pytest.approx(acc.noise_rms_m_s2, rel=0.02)
    # independent streams per axis, seeded
    assert abs(np.corrcoef(run.accel_m_s2["x"], run.accel_m_s2["y"])[0, 1]) < 0.02
    again = simulate_run(spec, {"x": np.zeros(15000), "y": np.zeros(15000)}, parts=SENSORS_ONLY, seed=11)
    np.testing.assert_array_equal(again.accel_m_s2["x"], run.accel_m_s2["x"])
    other = simulate_run(spec, {"x": np.zeros(15000), "y": np.zeros(15000)}, parts=SENSORS_ONLY, seed=12)
    assert not np.allclose(other.accel_m_s2["x"], run.accel_m_s2["x"])
    quiet = simulate_run(spec, {"x": np.zeros(500), "y": np.zeros(500)}, parts=Parts.nominal_only())
    assert np.all(quiet.accel_m_s2["x"] == 0.0)


def test_encoder_quantization(spec):
    u = frf_test_command(spec, "x", duration_s=2.0).x_c
    run = simulate_run(spec, {"x": u, "y": 0.3 * u}, parts=Parts())
    res = spec.encoder.resolution_mm
    for a in ("x", "y"):
        counts = run.encoder_mm[a] / res
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
        assert np.max(np.abs(run.encoder_mm[a] - run.position_mm[a])) <= res / 2 + 1e-12
        assert np.std(run.encoder_mm[a] - run.position_mm[a]) == pytest.approx(res / np.sqrt(12), rel=0.1)
    off = simulate_run(spec, {"x": u, "y": 0.3 * u}, parts=Parts().without("quantization"))
    np.testing.assert_array_equal(off.encoder_mm["x"], off.position_mm["x"])


def _ramp_to_speed(n, speed_mm_s, ts=0.002, t_ramp=0.5, reverse_at=None):
    """Position command accelerating smoothly to a constant speed (and optionally back)."""
    t = np.arange(n) * ts
    v = speed_mm_s * np.clip(t / t_ramp, 0, 1) ** 2 * (3 - 2 * np.clip(t / t_ramp, 0, 1))
    if reverse_at is not None:
        r = np.clip((t - reverse_at) / t_ramp, 0, 1)
        v = v * (1 - 2 * r**2 * (3 - 2 * r))
    return np.concatenate(([0.0], np.cumsum(v[:-1]) * ts))


@pytest.mark.parametrize("axis", ["x", "y"])
def test_friction_amplitude_and_filter(spec, axis):
    """Friction error = 0.2/(1-0.8 z^-1) of -coulomb tanh(v/v0), v the axis velocity over the last
    control period (backward difference of the actual position)."""
    ax = spec.axes[axis]
    u = _ramp_to_speed(2500, 20.0, reverse_at=2.0)
    cmd = {"x": np.zeros_like(u), "y": np.zeros_like(u), axis: u}
    run = simulate_run(spec, cmd, parts=Parts(**{**{p: False for p in Parts.names()}, "friction": True}), initial_command_mm={})
    err = run.position_mm[axis] - eq16(spec, axis, u)
    ref = ReferenceAxis(axis_model(ax, spec.ts, mode=False, lag=False), spec.ts, u)
    v_mean = np.diff(ref.samples(), prepend=0.0) / spec.ts
    expect = scipy.signal.lfilter([0.2], [1, -0.8], -ax.coulomb_mm * np.tanh(v_mean / ax.friction_v0_mm_s))
    np.testing.assert_allclose(err, expect, atol=1e-9)
    # amplitude as in the file: full Coulomb value at speed, sign following the motion
    t = np.arange(u.size) * spec.ts
    assert err[(t > 1.0) & (t < 1.9)] == pytest.approx(-ax.coulomb_mm, abs=1e-9)
    assert err[t > 2.8] == pytest.approx(ax.coulomb_mm, abs=1e-9)


def _fit_lines(x, t, freqs_hz):
    """Least-squares amplitudes and phases (of sin) of lines at freqs_hz, plus a constant."""
    cols = [np.ones_like(t)]
    for f in freqs_hz:
        cols += [np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)]
    coef, *_ = np.linalg.lstsq(np.stack(cols, axis=1), x, rcond=None)
    sin_c, cos_c = coef[1::2], coef[2::2]
    return np.hypot(sin_c, cos_c), np.arctan2(cos_c, sin_c)  # a sin(wt + p) = a cos p sin wt + a sin p cos wt


@pytest.mark.parametrize("speed", [30.0, 15.0])
def test_cutting_spectrum_at_spindle_harmonics(spec, speed):
    """Machining at constant feed on x: the error of both axes has lines at 7000 rpm x {1, 2}
    (116.67 and 233.33 Hz) of amplitude (F/30) * [0.02, 0.03] mm with the file's phases, plus the
    static deflection -0.05 v/30 on x; air cutting has none."""
    u = _ramp_to_speed(2000, speed)
    cmd = {"x": u, "y": np.zeros_like(u)}
    parts = Parts(**{**{p: False for p in Parts.names()}, "cutting": True})
    run = simulate_run(spec, cmd, parts=parts, scenario="machining", initial_command_mm={})
    t = run.t_s
    window = t >= 1.0  # 3 s = 350 and 700 whole periods
    c = spec.cutting
    for axis in ("x", "y"):
        err = run.position_mm[axis] - eq16(spec, axis, cmd[axis])
        e, tw = err[window], t[window]
        freqs = [h * c.spindle_rpm / 60 for h in c.harmonics]
        amps, phases = _fit_lines(e, tw, freqs)
        np.testing.assert_allclose(amps, speed / 30 * np.array(c.amplitude_mm_at_30mm_s), rtol=1e-6)
        np.testing.assert_allclose(np.angle(np.exp(1j * (phases - np.array(c.phase_rad[axis])))), 0.0, atol=1e-6)
        # nothing else periodic: the residual after the lines is the (constant) static deflection
        static = -c.static_mm_per_30mm_s * (speed if axis == "x" else 0.0) / 30
        assert np.mean(e) == pytest.approx(static, abs=1e-6)
        f_axis = np.fft.rfftfreq(e.size, spec.ts)
        spectrum = np.abs(np.fft.rfft(e - e.mean())) * 2 / e.size
        peaks = f_axis[np.argsort(spectrum)[-2:]]
        assert sorted(np.round(peaks, 2)) == [116.67, 233.33]
    air = simulate_run(spec, cmd, parts=parts, scenario="air", initial_command_mm={})
    np.testing.assert_allclose(air.position_mm["x"], eq16(spec, "x", u), atol=1e-9)


def test_run_conditions_shift_the_spindle_phase_and_the_encoder_grating(spec):
    """A run's conditions (the spindle's angle at the start, each grating's offset) drawn from its
    seed: harmonic k's phase moves by k times the angle; the encoder reading stays unbiased and
    quantized in steps of its resolution around the offset; another seed, other conditions; the
    defaults are the machine file as written."""
    from workbench.machine import run_conditions

    a, b = run_conditions(spec, 0), run_conditions(spec, 1)
    assert a == run_conditions(spec, 0) and a != b
    res = spec.encoder.resolution_mm
    assert 0.0 <= a["spindle_angle_rad"] < 2 * np.pi and all(abs(o) <= res / 2 for o in a["encoder_offset_mm"].values())
    u = _ramp_to_speed(2000, 30.0)
    cmd = {"x": u, "y": np.zeros_like(u)}
    parts = Parts(**{**{p: False for p in Parts.names()}, "cutting": True})
    c = spec.cutting
    freqs = [h * c.spindle_rpm / 60 for h in c.harmonics]
    for cond in (a, b):
        m = SimulatedMachine(spec, parts=parts, scenario="machining", **cond)
        batch = m.step(cmd)
        t = batch.t_s
        window = t >= 1.0
        err = batch.position_mm["x"] - eq16(spec, "x", u)
        _, phases = _fit_lines(err[window], t[window], freqs)
        shift = np.array(c.harmonics) * cond["spindle_angle_rad"]
        np.testing.assert_allclose(np.angle(np.exp(1j * (phases - np.array(c.phase_rad["x"]) - shift))), 0.0, atol=1e-6)
    q = SimulatedMachine(spec, parts=Parts(), **b).step({"x": u, "y": 0.3 * u})
    for ax in ("x", "y"):
        o = b["encoder_offset_mm"][ax]
        counts = (q.encoder_mm[ax] + o) / res
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
        assert np.max(np.abs(q.encoder_mm[ax] - q.position_mm[ax])) <= res / 2 + 1e-12
    m0 = SimulatedMachine(spec, parts=Parts(), scenario="machining").step(cmd)
    mf = SimulatedMachine(spec, parts=Parts(), scenario="machining", spindle_angle_rad=0.0, encoder_offset_mm={"x": 0.0, "y": 0.0}).step(cmd)
    np.testing.assert_array_equal(m0.encoder_mm["x"], mf.encoder_mm["x"])
    with pytest.raises(Exception, match="encoder_offset_mm: unknown axis 'z'"):
        SimulatedMachine(spec, encoder_offset_mm={"z": 0.0})


def test_machining_accelerometer_sees_the_tooth_passing(spec):
    """The accelerometer (2 kHz) sees the cutting vibration at both harmonics with the amplitude of
    the position disturbance times omega^2 times the front end's sinc^2 gain."""
    u = _ramp_to_speed(2000, 30.0)
    parts = Parts(**{**{p: False for p in Parts.names()}, "cutting": True})
    run = simulate_run(spec, {"x": u, "y": np.zeros_like(u)}, parts=parts, scenario="machining", initial_command_mm={})
    h = 1 / spec.accelerometer.sample_rate_hz
    sel = run.accel_t_s >= 1.0
    y_acc, t_acc = run.accel_m_s2["y"][sel], run.accel_t_s[sel]
    c = spec.cutting
    freqs = np.array([harm * c.spindle_rpm / 60 for harm in c.harmonics])
    amps, phases = _fit_lines(y_acc, t_acc, freqs)
    h_true = h / (1 + spec.accelerometer.clock_drift_ppm * 1e-6)
    expect = np.array(c.amplitude_mm_at_30mm_s) * (2 * np.pi * freqs) ** 2 * 1e-3 * np.sinc(freqs * h_true) ** 2
    np.testing.assert_allclose(amps, expect, rtol=1e-3)
    np.testing.assert_allclose(np.angle(np.exp(1j * (phases - np.array(c.phase_rad["y"]) - np.pi))), 0.0, atol=2e-3)


def test_bad_commands_are_refused(spec):
    from workbench.errors import SimulationInputError

    m = SimulatedMachine(spec)
    with pytest.raises(SimulationInputError, match=r"commands\['x'\]: non-finite value nan at sample 3 \(t = 0.0060 s\)"):
        m.step({"x": [0, 0, 0, np.nan], "y": [0, 0, 0, 0]})
    with pytest.raises(SimulationInputError, match="missing axis 'y'"):
        m.step({"x": [0.0]})
    with pytest.raises(SimulationInputError, match="axes have different lengths x=2, y=1"):
        m.step({"x": [0.0, 0.0], "y": [0.0]})
    with pytest.raises(SimulationInputError, match="unknown scenario 'wet'"):
        SimulatedMachine(spec, scenario="wet")
    with pytest.raises(SimulationInputError, match="unknown machine part 'spindle'"):
        Parts().without("spindle")
    assert m.k == 0  # a refused batch changes nothing

"""Axis dynamics: nominal-only equals seed Eq. 16; batches equal one shot; modal form equals an
independent expm simulation, including inside the hold periods."""

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from workbench.machine import Parts, SimulatedMachine, build_axis, inverse_zoh, simulate_run

from reference_sim import ReferenceAxis, axis_model

EQ16 = {  # seed Eq. 16, Ts = 2 ms
    "x": ([0.487, -0.8471, 0.7827, -0.3768], [1.0, -2.149, 2.037, -0.9917, 0.1495]),
    "y": ([0.4378, 0.4994, -0.0569, 0.0128], [1.0, -0.1282, 0.0217, -0.001, 0.0001]),
}


def eq16_lfilter(axis, u):
    num, den = EQ16[axis]
    return scipy.signal.lfilter(np.r_[np.zeros(len(den) - len(num)), num], den, u)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_inverse_zoh_round_trip_with_scipy(axis):
    """ZOH-sampling the continuous equivalent (scipy's cont2discrete) gives back Eq. 16."""
    num, den = EQ16[axis]
    a, b, c, d = inverse_zoh(num, den, 0.002)
    ad, bd, cd, dd, _ = scipy.signal.cont2discrete((a, b, c, d), 0.002, method="zoh")
    num_back, den_back = scipy.signal.ss2tf(ad, bd, cd, dd)
    np.testing.assert_allclose(den_back, den, atol=1e-11)
    np.testing.assert_allclose(num_back[0], np.r_[0.0, num], atol=1e-11)


@settings(max_examples=30, deadline=None)
@given(
    u=arrays(np.float64, st.integers(1, 3000), elements=st.floats(-500, 500, allow_nan=False)),
    axis=st.sampled_from(["x", "y"]),
)
def test_nominal_only_equals_eq16(spec, u, axis):
    """With every non-nominal part off, the encoders equal lfilter of Eq. 16 to 1e-9 mm, any input."""
    other = "y" if axis == "x" else "x"
    run = simulate_run(spec, {axis: u, other: np.zeros_like(u)}, parts=Parts.nominal_only(), initial_command_mm={})
    np.testing.assert_allclose(run.encoder_mm[axis], eq16_lfilter(axis, u), rtol=0, atol=1e-9)
    assert np.all(run.encoder_mm[other] == 0.0)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_nominal_only_long_chirp(spec, axis):
    from workbench.machine import frf_test_command

    u = frf_test_command(spec, axis).x_c
    run = simulate_run(spec, {"x": u, "y": u}, parts=Parts.nominal_only(), initial_command_mm={})
    np.testing.assert_allclose(run.encoder_mm[axis], eq16_lfilter(axis, u), rtol=0, atol=1e-9)


def _commands(n, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.002
    return {
        "x": 20 * np.sin(2 * np.pi * 0.7 * t) + np.cumsum(rng.normal(0, 0.05, n)),
        "y": 15 * np.sin(2 * np.pi * 1.3 * t + 0.4) + np.cumsum(rng.normal(0, 0.05, n)),
    }


# The accelerometer is a second difference of positions at h = 0.5 ms: position round-off of
# ~4e-14 mm becomes ~2e-10 m/s^2, and the 1e-12 mm criterion of the positions means 4e-9 m/s^2.
ACCEL_ATOL_M_S2 = 1e-9


def _assert_runs_equal(r1, r2, atol=1e-12):
    for a in ("x", "y"):
        np.testing.assert_allclose(r1.position_mm[a], r2.position_mm[a], rtol=0, atol=atol)
        np.testing.assert_array_equal(r1.encoder_mm[a], r2.encoder_mm[a])
        np.testing.assert_allclose(r1.accel_m_s2[a], r2.accel_m_s2[a], rtol=0, atol=ACCEL_ATOL_M_S2)
    np.testing.assert_array_equal(r1.accel_t_dev_s, r2.accel_t_dev_s)


@pytest.mark.parametrize("scenario", ["air", "machining"])
def test_one_shot_equals_batches_of_30(spec, scenario):
    cmd = _commands(3000)
    one = simulate_run(spec, cmd, scenario=scenario, seed=7)
    batched = simulate_run(spec, cmd, scenario=scenario, seed=7, batch_size=30)
    _assert_runs_equal(one, batched)
    # samples whose kernel [t - h, t + h] lies in [0, 6 s) of controller time, from the clock model
    acc = spec.accelerometer
    scale = 1 + acc.clock_drift_ppm * 1e-6
    j_first = int(np.ceil(acc.clock_offset_s * acc.sample_rate_hz))  # first instant at t >= 0
    j_last = int(np.ceil((6.0 * scale + acc.clock_offset_s) * acc.sample_rate_hz)) - 1  # last instant before 6 s
    assert one.accel_t_dev_s.size == j_last - j_first - 1 == 11998  # samples j_first+1 .. j_last-1
    assert one.accel_t_dev_s[0] == (j_first + 1) * (1.0 / acc.sample_rate_hz)  # stamps j * period: exact in block logs


@settings(max_examples=15, deadline=None)
@given(cuts=st.lists(st.integers(0, 700), min_size=1, max_size=12))
def test_any_batch_split_gives_the_same_run(spec, cuts):
    cmd = _commands(700, seed=3)
    one = simulate_run(spec, cmd, scenario="machining", seed=1)
    m = SimulatedMachine(spec, scenario="machining", seed=1, initial_command_mm={a: v[0] for a, v in cmd.items()})
    edges = [0, *sorted(cuts), 700]
    batches = [m.step({a: v[lo:hi] for a, v in cmd.items()}) for lo, hi in zip(edges[:-1], edges[1:])]
    for a in ("x", "y"):
        np.testing.assert_allclose(np.concatenate([b.position_mm[a] for b in batches]), one.position_mm[a], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.concatenate([b.accel_m_s2[a] for b in batches]), one.accel_m_s2[a], rtol=0, atol=ACCEL_ATOL_M_S2)
    np.testing.assert_array_equal(np.concatenate([b.accel_t_dev_s for b in batches]), one.accel_t_dev_s)


@pytest.mark.parametrize("axis", ["x", "y"])
@pytest.mark.parametrize(("mode", "lag"), [(False, False), (True, False), (True, True)])
def test_modal_model_matches_independent_simulation(spec, axis, mode, lag):
    """Encoder-free positions at k Ts, and the accelerometer's second differences of the position at
    instants inside the hold periods, equal an independent expm simulation (series built by hand)."""
    n = 600
    u = _commands(n, seed=5)[axis]
    parts = Parts(**{**{p: False for p in Parts.names()}, "mode": mode, "lag": lag})
    run = simulate_run(spec, {"x": u, "y": u}, parts=parts, initial_command_mm={})
    ref = ReferenceAxis(axis_model(spec.axes[axis], spec.ts, mode=mode, lag=lag), spec.ts, u)
    np.testing.assert_allclose(run.position_mm[axis], ref.samples(), rtol=0, atol=1e-9)
    # accelerometer sample i = (y(t + h) - 2 y(t) + y(t - h)) / h^2, h = 0.5 ms (no clock error here)
    h = 1 / spec.accelerometer.sample_rate_hz
    t = run.accel_t_s[:300]
    expect = (ref.position(t + h) - 2 * ref.position(t) + ref.position(t - h)) / h**2 * 1e-3
    np.testing.assert_allclose(run.accel_m_s2[axis][:300], expect, rtol=0, atol=1e-7 * np.max(np.abs(expect)))


def test_relative_degree_of_the_reference_axes(spec):
    """Eq. 16 alone has relative degree 1 (the velocity jumps at each command step); the lag makes it 2."""
    for a in ("x", "y"):
        assert abs(build_axis(spec.axes[a], spec.ts, mode=False, lag=False).cb) > 100
        full = build_axis(spec.axes[a], spec.ts)
        assert abs(full.cb) < 1e-6 * abs(full.cab)


def test_full_model_zoh_equals_scipy(spec):
    """The modal ZOH discretization of the full axis equals scipy's cont2discrete of the hand-built model."""
    import control

    for a in ("x", "y"):
        m = build_axis(spec.axes[a], spec.ts)
        ad, bd, cd, dd, _ = scipy.signal.cont2discrete(axis_model(spec.axes[a], spec.ts), spec.ts, method="zoh")
        ref = control.ss(ad, bd, cd, dd, spec.ts)
        w = np.linspace(1, np.pi / spec.ts * 0.99, 200)
        np.testing.assert_allclose(
            control.frequency_response(m.discrete_tf(), w).complex.ravel(),
            control.frequency_response(ref, w).complex.ravel(),
            rtol=1e-9,
            atol=1e-12,
        )


def test_rest_state_is_an_equilibrium(spec):
    m = SimulatedMachine(spec, parts=Parts(cutting=False), initial_command_mm={"x": 12.5, "y": -3.0})
    b = m.step({"x": np.full(500, 12.5), "y": np.full(500, -3.0)})
    np.testing.assert_allclose(b.position_mm["x"], 12.5 * m.models["x"].dc_gain, atol=1e-9)
    np.testing.assert_allclose(b.position_mm["y"], -3.0 * m.models["y"].dc_gain, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("axis", ["x", "y"])
def test_full_frf_test_batches_equal_one_shot(spec, axis):
    """The full 60 s swept-sine test, every part on: batches of 30 equal one shot (reduced
    version: test_one_shot_equals_batches_of_30)."""
    from workbench.machine import frf_test_run

    _, one = frf_test_run(spec, axis, seed=9)
    _, batched = frf_test_run(spec, axis, seed=9, batch_size=30)
    _assert_runs_equal(one, batched)
